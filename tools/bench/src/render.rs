//! `vocam bench render`: time to render one ray-cast RGB-D frame at several resolutions,
//! beside the time of one physics step of the same scene measured in the same run (the
//! reference: how many plant steps a frame costs).

use std::path::Path;

use indicatif::{ProgressBar, ProgressStyle};
use plant_sim::camera::{RgbdCamera, SceneSnapshot};
use plant_sim::plant::Plant;
use plant_sim::scenario::Scenario;
use plant_sim::scene::{SceneConfig, scene_model};
use realtime::clock::monotonic_ns;
use realtime::{Percentiles, histogram, percentiles};
use serde::Serialize;
use shm_schema::messages::CameraFrame;

#[derive(Debug, Clone, Serialize)]
pub struct RenderRow {
    pub what: String,
    pub samples: usize,
    pub time_ns: Percentiles,
}

pub fn bench_render(
    urdf: &Path,
    scene: &SceneConfig,
    sizes: &[u32],
    frames: usize,
    steps: usize,
) -> anyhow::Result<Vec<RenderRow>> {
    let robot = robot_model::Model::from_urdf_file(urdf)?;
    let bar = ProgressBar::new((sizes.len() * frames + steps) as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:14} [{bar:30}] {human_pos}/{human_len} {per_sec} ETA {eta}",
        )
        .expect("constant template")
        .progress_chars("=> "),
    );
    let mut rows = Vec::new();

    // Reference: physics steps of the scene (brakes holding, as before any command).
    bar.set_message("physics step");
    let model = scene_model(urdf, scene)?;
    let mut plant = Plant::new(&model, &scene.plant, Scenario::hold(scene), &robot.limits)?;
    let mut h = histogram();
    for _ in 0..steps {
        let t0 = monotonic_ns();
        plant.step(None, &mut |_| {});
        h.saturating_record((monotonic_ns() - t0).max(1));
        bar.inc(1);
    }
    rows.push(RenderRow {
        what: "physics step (reference)".into(),
        samples: steps,
        time_ns: percentiles(&h),
    });

    let mut frame = CameraFrame::boxed();
    for &size in sizes {
        bar.set_message(format!("render {size}x{size}"));
        let mut scene = scene.clone();
        scene.camera.width = size;
        scene.camera.height = size;
        let model = scene_model(urdf, &scene)?;
        let plant = Plant::new(&model, &scene.plant, Scenario::hold(&scene), &robot.limits)?;
        let snapshot = SceneSnapshot::capture(plant.data(), 0);
        let mut camera = RgbdCamera::new(&model, &scene.camera, 1)?;
        let mut h = histogram();
        for k in 0..frames {
            let t0 = monotonic_ns();
            camera.render(&snapshot, k as u64, &mut frame);
            h.saturating_record((monotonic_ns() - t0).max(1));
            bar.inc(1);
        }
        rows.push(RenderRow {
            what: format!("render {size}x{size} ({} rays)", size * size),
            samples: frames,
            time_ns: percentiles(&h),
        });
    }
    bar.finish_and_clear();
    Ok(rows)
}

pub fn to_markdown(rows: &[RenderRow]) -> String {
    let us = |ns: u64| format!("{:.1}", ns as f64 / 1000.0);
    let reference = rows.first().map_or(1.0, |r| r.time_ns.p50 as f64);
    let mut out = String::from(
        "| what | samples | p50 us | p99 us | max us | p50 / physics step |\n|---|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        out += &format!(
            "| {} | {} | {} | {} | {} | {:.1} |\n",
            r.what,
            r.samples,
            us(r.time_ns.p50),
            us(r.time_ns.p99),
            us(r.time_ns.max),
            r.time_ns.p50 as f64 / reference
        );
    }
    out
}

/// Ray-cast RGB-D render time per frame, with a physics step as the reference.
#[derive(Debug, clap::Args)]
pub struct RenderBenchArgs {
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: std::path::PathBuf,
    #[arg(long, default_value = "assets/scene.toml")]
    scene: std::path::PathBuf,
    /// Square image sizes, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "32,64,128")]
    sizes: Vec<u32>,
    #[arg(long, default_value_t = 500)]
    frames: usize,
    #[arg(long, default_value_t = 5000)]
    steps: usize,
    /// Also write the figures as JSON here.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
}

impl RenderBenchArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let (frames, steps) = (self.frames, self.steps);
        anyhow::ensure!(frames > 0 && steps > 0, "--frames and --steps must be > 0");
        realtime::cli::warn_if_debug_build();
        let scene = SceneConfig::from_file(&self.scene)?;
        let rows = bench_render(&self.urdf, &scene, &self.sizes, frames, steps)?;
        println!("bench render: {frames} frames per size, {steps} physics steps\n");
        print!("{}", to_markdown(&rows));
        Ok(realtime::cli::write_json_to(self.json.as_deref(), &rows)?)
    }
}
