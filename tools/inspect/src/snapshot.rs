//! `vocam snapshot`: renders what the plant's RGB-D camera sees at one moment of a scenario
//! and writes it as a PNG: colour on the left, depth on the right (near bright, far dark,
//! invalid pixels magenta), each pixel drawn as a square block so a 64x64 image is legible.

use std::path::{Path, PathBuf};

use anyhow::Context;
use plant_sim::camera::{RgbdCamera, SceneSnapshot};
use plant_sim::plant::Plant;
use plant_sim::scenario::Scenario;
use plant_sim::scene::{SceneConfig, scene_model};
use plotters::prelude::*;
use shm_schema::messages::CameraFrame;

/// What the snapshot saw, for the caller to report.
#[derive(Debug, Clone, Copy)]
pub struct SnapshotSummary {
    pub width: u32,
    pub height: u32,
    pub valid_depth_pixels: usize,
    pub min_depth_m: f32,
    pub max_depth_m: f32,
}

/// Renders the scene at simulated time `t` of `scenario` (arm at its start posture) with
/// the camera's noise model and `seed`, and writes the PNG to `out` (atomically).
pub fn snapshot(
    urdf: &Path,
    scene: &SceneConfig,
    scenario: &Scenario,
    t: f64,
    seed: u64,
    scale: u32,
    out: &Path,
) -> anyhow::Result<SnapshotSummary> {
    let scene = scenario.apply_to_scene(scene);
    let model = scene_model(urdf, &scene)?;
    let robot = robot_model::Model::from_urdf_file(urdf)?;
    let mut at_t = scenario.clone();
    let (position, orientation) = scenario.target_at(t);
    at_t.targets.truncate(1);
    at_t.targets[0].position = position;
    at_t.targets[0].orientation_wxyz = orientation;
    let plant = Plant::new(&model, &scene.plant, at_t, &robot.limits)?;
    let mut camera = RgbdCamera::new(&model, &scene.camera, seed)?;
    let mut frame = CameraFrame::boxed();
    let sim_ns = (t * 1e9).round() as u64;
    camera.render(&SceneSnapshot::capture(plant.data(), sim_ns), 0, &mut frame);

    let (w, h) = (frame.width, frame.height);
    let n = frame.pixels();
    let valid: Vec<f32> = frame.depth_m[..n]
        .iter()
        .copied()
        .filter(|d| *d > 0.0)
        .collect();
    let min = valid.iter().copied().fold(f32::INFINITY, f32::min);
    let max = valid.iter().copied().fold(0.0, f32::max);

    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // Keep the .png extension on the temporary file: the encoder picks the format from it.
    let tmp = out.with_file_name(format!(".{}.partial.png", name));
    {
        let root = BitMapBackend::new(&tmp, (2 * w * scale + scale, h * scale)).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
        for v in 0..h {
            for u in 0..w {
                let i = (v * w + u) as usize;
                let rgb = RGBColor(frame.rgb[3 * i], frame.rgb[3 * i + 1], frame.rgb[3 * i + 2]);
                let d = frame.depth_m[i];
                let depth = if d > 0.0 {
                    let g = (255.0 * (1.0 - (d - min) / (max - min).max(1e-6))) as u8;
                    RGBColor(g, g, g)
                } else {
                    RGBColor(255, 0, 255)
                };
                for (x0, color) in [(0, rgb), (w * scale + scale, depth)] {
                    let x = (x0 + u * scale) as i32;
                    let y = (v * scale) as i32;
                    root.draw(&Rectangle::new(
                        [(x, y), (x + scale as i32, y + scale as i32)],
                        color.filled(),
                    ))
                    .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
                }
            }
        }
        root.present()
            .map_err(|e| anyhow::anyhow!("writing {}: {e:?}", tmp.display()))?;
    }
    std::fs::rename(&tmp, out).with_context(|| format!("writing {}", out.display()))?;
    Ok(SnapshotSummary {
        width: w,
        height: h,
        valid_depth_pixels: valid.len(),
        min_depth_m: min,
        max_depth_m: max,
    })
}

/// Render what the plant's RGB-D camera sees at one moment of a scenario, as a PNG
/// (colour left, depth right).
#[derive(Debug, clap::Args)]
pub struct SnapshotArgs {
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: PathBuf,
    #[arg(long, default_value = "assets/scene.toml")]
    scene: PathBuf,
    /// Scenario (default: the scene's cube, holding still).
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Simulated time in the scenario (s).
    #[arg(long, default_value_t = 0.0)]
    t: f64,
    /// Seed of the depth noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Screen pixels per camera pixel.
    #[arg(long, default_value_t = 6)]
    scale: u32,
    #[arg(long, default_value = "runs/snapshot.png")]
    out: PathBuf,
}

impl SnapshotArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let SnapshotArgs {
            urdf,
            scene,
            scenario,
            t,
            seed,
            scale,
            out,
        } = self;
        anyhow::ensure!(t.is_finite() && t >= 0.0, "--t must be finite and >= 0");
        anyhow::ensure!((1..=32).contains(&scale), "--scale must be 1..=32");
        let scene = SceneConfig::from_file(&scene)?;
        let scenario = match scenario {
            Some(path) => Scenario::from_file(path, &scene)?,
            None => Scenario::hold(&scene),
        };
        if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let s = snapshot(&urdf, &scene, &scenario, t, seed, scale, &out)?;
        println!(
            "{}: {}x{} frame, {} valid depth pixels, depth {:.3}..{:.3} m",
            out.display(),
            s.width,
            s.height,
            s.valid_depth_pixels,
            s.min_depth_m,
            s.max_depth_m
        );
        Ok(())
    }
}
