//! imaging: labelled RGB-D images for the perception encoder, rendered by the plant's own
//! camera code (`plant_sim::camera`, the renderer plant-sim publishes from) with the live
//! depth noise and dropouts, and with what a real scene varies: the cube anywhere over the
//! workspace, the arm in random postures (so it sometimes hides the cube), distractor
//! objects of other colours and shapes (a red sphere and a red cylinder among them, so the
//! cube is not the only red thing), the light's colour and strength, and the camera's pose
//! off by a few mm and mrad; and, with `--near-hand-fraction`, a share of the images with the
//! cube put by the hand, as the closed loop sees it at the end of a reach (the hand hiding
//! part of it). Each image is labelled with the cube's true position and the share of it
//! that is visible.
//!
//! `vocam datagen images --count N --seed S --out FILE`: parallel (rayon), and image `i`
//! depends on the seed and `i` only, not on the threads. `vocam datagen vision`
//! ([`vision_set`]) renders and encodes a reaching data set's scenes for the vision QPNet.

pub mod vision_set;

use std::path::{Path, PathBuf};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Vector3;
use planner::surfaces::SupportSurfaces;
use plant_sim::camera::{Appearance, RgbdCamera, SNAPSHOT_MOCAP_MAX, SceneSnapshot};
use plant_sim::scene::{
    Distractor, DistractorShape, SceneConfig, TARGET_BODY, distractor_body,
    scene_model_with_distractors,
};
use plotters::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use robot_model::{Data, Model, forward_kinematics};
use shm_schema::messages::{CameraFrame, JOINTS};

use learning::datagen::{random_goal, wide_goal};
use learning::image_set::{IMAGE_SET_FORMAT, ImageSet, ImageSetMeta};

/// The distractors of every training scene. Two share the cube's red, one its shape and
/// size; each is in view in about half the images.
#[rustfmt::skip]
pub const DISTRACTORS: [Distractor; 6] = [
    distractor(DistractorShape::Sphere, [0.03, 0.0, 0.0], [0.85, 0.15, 0.12, 1.0]),
    distractor(DistractorShape::Cylinder, [0.02, 0.05, 0.0], [0.8, 0.2, 0.15, 1.0]),
    distractor(DistractorShape::Box, [0.025, 0.025, 0.025], [0.15, 0.7, 0.2, 1.0]),
    distractor(DistractorShape::Box, [0.06, 0.02, 0.015], [0.95, 0.8, 0.1, 1.0]),
    distractor(DistractorShape::Sphere, [0.04, 0.0, 0.0], [0.2, 0.35, 0.9, 1.0]),
    distractor(DistractorShape::Cylinder, [0.03, 0.02, 0.0], [0.9, 0.9, 0.9, 1.0]),
];

/// One of [`DISTRACTORS`]: its shape, size (MuJoCo's geom sizes, m) and colour.
const fn distractor(shape: DistractorShape, size: [f64; 3], rgba: [f32; 4]) -> Distractor {
    Distractor { shape, size, rgba }
}

/// How the images vary (see the module doc). The defaults are the committed encoder's but
/// for `near_hand_fraction`: 0 here (the held-out sets), 0.35 for its training set
/// (MODELS.md).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Variation {
    /// Share of cube positions drawn beyond the training region (the rest inside it).
    pub wide_goal_fraction: f64,
    /// Probability that each distractor is in view.
    pub distractor_probability: f64,
    /// Standard deviations of the camera's position (m) and rotation (rad) offsets.
    pub camera_position_sigma_m: f64,
    pub camera_rotation_sigma_rad: f64,
    /// Ranges of the ambient light share and of the light's gain per channel.
    pub ambient: (f32, f32),
    pub light_gain: (f32, f32),
    /// Share of the images whose cube is put near the hand (within
    /// [`NEAR_HAND_MAX_M`] of the flange) instead of anywhere: the closed loop's view at
    /// the end of a reach, where the hand and the cube meet and the hand hides it in part.
    pub near_hand_fraction: f64,
}

/// The farthest a near-hand cube is from the flange (m).
pub const NEAR_HAND_MAX_M: f64 = 0.25;

impl Default for Variation {
    fn default() -> Self {
        Self {
            wide_goal_fraction: 0.2,
            distractor_probability: 0.5,
            camera_position_sigma_m: 0.003,
            camera_rotation_sigma_rad: 0.003,
            ambient: (0.15, 0.45),
            light_gain: (0.75, 1.15),
            near_hand_fraction: 0.0,
        }
    }
}

pub struct ImageConfig {
    pub count: usize,
    pub seed: u64,
    pub scene_path: PathBuf,
    pub scene: SceneConfig,
    pub urdf: PathBuf,
    pub surfaces: SupportSurfaces,
    pub variation: Variation,
}

/// One scene to render: where everything is and how it looks.
struct SceneDraw {
    snapshot: SceneSnapshot,
    appearance: Appearance,
    cube: [f64; 3],
}

/// Below the floor: where a distractor waits when it is not in the image.
const PARKED: [f64; 3] = [0.0, 0.0, -5.0];

fn gaussian(rng: &mut impl Rng) -> f64 {
    // Box-Muller; 1 - u keeps the logarithm finite.
    let (u, v): (f64, f64) = (rng.random(), rng.random());
    (-2.0 * (1.0 - u).ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

/// A posture whose link frames all stay above the table and the floor (the arm never
/// goes through them live, so neither does it in the images).
fn random_clear_posture(
    robot: &Model,
    data: &mut Data,
    surfaces: &SupportSurfaces,
    rng: &mut impl Rng,
) -> [f64; JOINTS] {
    loop {
        let q: [f64; JOINTS] = std::array::from_fn(|j| {
            let l = &robot.limits[j];
            // Near the nominal half the time (the postures of reaching), anywhere the
            // joints go the other half.
            if rng.random_bool(0.5) {
                let nominal = learning::datagen::Q_NOMINAL[j];
                (nominal + rng.random_range(-0.8..0.8)).clamp(l.lower, l.upper)
            } else {
                rng.random_range(0.8 * l.lower..0.8 * l.upper)
            }
        });
        forward_kinematics(robot, data, &q);
        // The base column stands on the floor: only frames out from it are checked.
        let clear = |p: &Vector3<f64>| p.xy().norm() < 0.15 || surfaces.clearance(p) > 0.03;
        if data.frame_in_world.iter().all(|f| clear(&f.translation)) {
            return q;
        }
    }
}

/// A clear posture and a cube in the training goals' region within [`NEAR_HAND_MAX_M`] of
/// its flange, in any direction, nearer more often (the distance's square root uniform: half
/// within a quarter of the range), as the closed loop spends much of an episode with the
/// hand at the cube. The posture is drawn first and the cube put by it, which needs no
/// inverse kinematics.
fn posture_with_cube_near_hand(
    robot: &Model,
    data: &mut Data,
    surfaces: &SupportSurfaces,
    rng: &mut impl Rng,
) -> ([f64; JOINTS], [f64; 3]) {
    loop {
        let q = random_clear_posture(robot, data, surfaces, rng);
        // random_clear_posture leaves `data` at q.
        let flange = data.frame_in_world[robot.tip_frame().0].translation;
        let direction = Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng));
        if direction.norm() < 1e-9 {
            continue;
        }
        let cube = flange
            + direction.normalize() * NEAR_HAND_MAX_M * rng.random_range(0.0..1.0f64).powi(2);
        if learning::datagen::in_training_region(&cube) && surfaces.is_clear(&cube) {
            return (q, cube.into());
        }
    }
}

fn draw_scene(
    i: usize,
    cfg: &ImageConfig,
    robot: &Model,
    data: &mut Data,
    mocap_of: &[usize],
) -> SceneDraw {
    let mut rng = StdRng::seed_from_u64(cfg.seed ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
    let v = &cfg.variation;
    // Drawn only when asked for, so that a set without near-hand cubes is the same image
    // for image as before they existed (the held-out sets stay reproducible).
    let near_hand = v.near_hand_fraction > 0.0 && rng.random_bool(v.near_hand_fraction);
    let (qpos, cube) = if near_hand {
        posture_with_cube_near_hand(robot, data, &cfg.surfaces, &mut rng)
    } else {
        let qpos = random_clear_posture(robot, data, &cfg.surfaces, &mut rng);
        let cube = if rng.random_bool(v.wide_goal_fraction) {
            wide_goal(&cfg.surfaces, &mut rng)
        } else {
            random_goal(&cfg.surfaces, &mut rng)
        };
        (qpos, cube)
    };
    let mut snapshot = SceneSnapshot {
        sim_time_ns: 0,
        qpos,
        mocap_pos: [PARKED; SNAPSHOT_MOCAP_MAX],
        mocap_quat: [[1.0, 0.0, 0.0, 0.0]; SNAPSHOT_MOCAP_MAX],
    };
    snapshot.mocap_pos[mocap_of[0]] = cube;
    for &mocap in &mocap_of[1..] {
        if rng.random_bool(v.distractor_probability) {
            // Anywhere the cube could be, or on the table top.
            let p = if rng.random_bool(0.3) {
                let t = &cfg.scene.table;
                [
                    t.center[0] + rng.random_range(-0.9..0.9) * t.half_size[0],
                    t.center[1] + rng.random_range(-0.9..0.9) * t.half_size[1],
                    t.center[2] + t.half_size[2] + 0.03,
                ]
            } else {
                random_goal(&cfg.surfaces, &mut rng)
            };
            snapshot.mocap_pos[mocap] = p;
            let (axis, angle) = (
                Vector3::new(gaussian(&mut rng), gaussian(&mut rng), gaussian(&mut rng)),
                rng.random_range(0.0..std::f64::consts::PI),
            );
            let axis = axis.normalize() * (0.5 * angle).sin();
            snapshot.mocap_quat[mocap] = [(0.5 * angle).cos(), axis.x, axis.y, axis.z];
        }
    }
    let sigma_p = v.camera_position_sigma_m;
    let sigma_r = v.camera_rotation_sigma_rad;
    let gain = |rng: &mut StdRng| rng.random_range(v.light_gain.0..v.light_gain.1);
    let appearance = Appearance {
        camera_offset_m: std::array::from_fn(|_| sigma_p * gaussian(&mut rng)),
        camera_rotation_rad: std::array::from_fn(|_| sigma_r * gaussian(&mut rng)),
        ambient: rng.random_range(v.ambient.0..v.ambient.1),
        light_rgb: [gain(&mut rng), gain(&mut rng), gain(&mut rng)],
        background_rgb: std::array::from_fn(|_| rng.random_range(0.05..0.25)),
    };
    SceneDraw {
        snapshot,
        appearance,
        cube,
    }
}

/// Renders the image set of `cfg`; `progress` is called once per image.
pub fn render_images(cfg: &ImageConfig, progress: impl Fn() + Sync) -> anyhow::Result<ImageSet> {
    let model = scene_model_with_distractors(&cfg.urdf, &cfg.scene, &DISTRACTORS)?;
    let robot = Model::from_urdf_file(&cfg.urdf)?;
    // Mocap indices: the target first, then the distractors in order.
    let mocap_index = |body: &str| -> anyhow::Result<usize> {
        let id = model
            .name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_BODY, body)
            .with_context(|| format!("scene has no body '{body}'"))?;
        let mocap = model.body_mocapid()[id];
        anyhow::ensure!(mocap >= 0, "body '{body}' is not a mocap body");
        Ok(mocap as usize)
    };
    let mut mocap_of = vec![mocap_index(TARGET_BODY)?];
    for d in 0..DISTRACTORS.len() {
        mocap_of.push(mocap_index(&distractor_body(d))?);
    }
    let (w, h) = (
        cfg.scene.camera.width as usize,
        cfg.scene.camera.height as usize,
    );
    let n = w * h;
    const CHUNK: usize = 64;
    let chunks: Vec<_> = (0..cfg.count.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| -> anyhow::Result<_> {
            // One camera and one frame per chunk: the renderer's buffers are per thread.
            let mut camera = RgbdCamera::new(&model, &cfg.scene.camera, cfg.seed)?;
            let mut frame = CameraFrame::boxed();
            let mut data = Data::new(&robot);
            let range = c * CHUNK..((c + 1) * CHUNK).min(cfg.count);
            let mut rgb = Vec::with_capacity(range.len() * 3 * n);
            let mut depth = Vec::with_capacity(range.len() * n);
            let mut labels = Vec::with_capacity(range.len());
            for i in range {
                let draw = draw_scene(i, cfg, &robot, &mut data, &mocap_of);
                camera.render_with(&draw.snapshot, i as u64, &draw.appearance, &mut frame);
                let visible = camera.target_pixels().visible_fraction() as f32;
                rgb.extend_from_slice(&frame.rgb[..3 * n]);
                depth.extend_from_slice(&frame.depth_m[..n]);
                labels.push((
                    draw.cube.map(|x| x as f32),
                    visible,
                    draw.snapshot.qpos.map(|x| x as f32),
                ));
                progress();
            }
            Ok((rgb, depth, labels))
        })
        .collect::<anyhow::Result<_>>()?;
    let mut set = ImageSet {
        meta: ImageSetMeta {
            format: IMAGE_SET_FORMAT.into(),
            count: cfg.count,
            width: w,
            height: h,
            seed: cfg.seed,
            generation: serde_json::json!({
                "scene": cfg.scene_path,
                "urdf": cfg.urdf,
                "variation": cfg.variation,
                "distractors": DISTRACTORS.len(),
                "renderer": "plant_sim::camera::RgbdCamera::render_with",
                "camera": nominal_camera(&cfg.scene),
            }),
        },
        rgb: Vec::with_capacity(cfg.count * 3 * n),
        depth_m: Vec::with_capacity(cfg.count * n),
        cube_position: Vec::with_capacity(cfg.count),
        visible_fraction: Vec::with_capacity(cfg.count),
        qpos: Vec::with_capacity(cfg.count),
    };
    for (rgb, depth, labels) in chunks {
        set.rgb.extend(rgb);
        set.depth_m.extend(depth);
        for (cube, visible, qpos) in labels {
            set.cube_position.push(cube);
            set.visible_fraction.push(visible);
            set.qpos.push(qpos);
        }
    }
    Ok(set)
}

/// The nominal camera of `scene` as training projects the cube with it
/// (`learning::encoder_train::PinholeCamera`).
pub fn nominal_camera(scene: &SceneConfig) -> learning::encoder_train::PinholeCamera {
    let c = &scene.camera;
    let axes = plant_sim::scene::camera_xy_axes(c.position, c.look_at);
    let k =
        plant_sim::camera::Intrinsics::from_fovy(c.width as usize, c.height as usize, c.fovy_deg);
    learning::encoder_train::PinholeCamera {
        position: c.position,
        x_axis: [axes[0], axes[1], axes[2]],
        y_axis: [axes[3], axes[4], axes[5]],
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
    }
}

/// `vocam datagen images`: labelled RGB-D images for the encoder.
#[derive(clap::Args, Debug)]
pub struct ImageDatagenArgs {
    #[arg(long, default_value_t = 20_000)]
    count: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value = "assets/scene.toml")]
    scene: PathBuf,
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: PathBuf,
    /// The planner's settings: the surface margin of the cube positions (as for goals).
    #[arg(long, default_value = "assets/planner.toml")]
    planner_config: PathBuf,
    #[arg(long, default_value = "runs/images.safetensors")]
    out: PathBuf,
    /// Contact sheet of the first images (colour above depth, PNG); default: the output's
    /// name with `.preview.png`.
    #[arg(long)]
    preview: Option<PathBuf>,
    /// Share of the images with the cube near the hand (within 25 cm of the flange), as
    /// the closed loop sees it at the end of a reach; the rest anywhere in the workspace.
    #[arg(long, default_value_t = 0.0)]
    near_hand_fraction: f64,
}

impl ImageDatagenArgs {
    pub fn run(self) -> anyhow::Result<()> {
        realtime::cli::warn_if_debug_build();
        anyhow::ensure!(self.count > 0, "--count must be at least 1");
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.near_hand_fraction),
            "--near-hand-fraction {} is not a share between 0 and 1",
            self.near_hand_fraction
        );
        let scene = SceneConfig::from_file(&self.scene)?;
        let planner = planner::config::PlannerConfig::from_file(&self.planner_config)?;
        let cfg = ImageConfig {
            count: self.count,
            seed: self.seed,
            scene_path: self.scene.clone(),
            scene,
            urdf: self.urdf.clone(),
            surfaces: planner.support_surfaces()?,
            variation: Variation {
                near_hand_fraction: self.near_hand_fraction,
                ..Variation::default()
            },
        };
        if let Some(dir) = self.out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let bar = ProgressBar::new(self.count as u64);
        bar.set_style(
            ProgressStyle::with_template(
                "images [{bar:30}] {human_pos}/{human_len} {per_sec} ETA {eta}",
            )
            .expect("constant template")
            .progress_chars("=> "),
        );
        let started = std::time::Instant::now();
        let set = render_images(&cfg, || bar.inc(1))?;
        bar.finish_and_clear();
        set.save(&self.out)?;
        let preview = self
            .preview
            .unwrap_or_else(|| self.out.with_extension("preview.png"));
        write_preview(&set, 8, &preview)?;
        eprintln!("preview: {}", preview.display());
        summarise(&set, &self.out, started.elapsed().as_secs_f64());
        Ok(())
    }
}

fn summarise(set: &ImageSet, out: &Path, seconds: f64) {
    let hidden = set.visible_fraction.iter().filter(|&&f| f < 0.5).count();
    let gone = set.visible_fraction.iter().filter(|&&f| f == 0.0).count();
    eprintln!(
        "vocam datagen images: {} images of {}x{} in {seconds:.1} s -> {}; the cube is less than half visible in {hidden} ({:.1}%), not at all in {gone}",
        set.meta.count,
        set.meta.width,
        set.meta.height,
        out.display(),
        100.0 * hidden as f64 / set.meta.count as f64,
    );
}

/// A contact sheet of the first `columns` x 2 images: each colour image above its depth
/// (near bright, far dark, no return magenta), 3 screen pixels per camera pixel. Written to
/// a temporary name, then renamed.
pub fn write_preview(set: &ImageSet, columns: usize, out: &Path) -> anyhow::Result<()> {
    const SCALE: usize = 3;
    const GAP: usize = 4;
    let (w, h) = (set.meta.width, set.meta.height);
    let shown = set.meta.count.min(2 * columns);
    let rows = shown.div_ceil(columns);
    let size = (
        (columns * (w * SCALE + GAP)) as u32,
        (rows * (2 * h * SCALE + GAP)) as u32,
    );
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // The .png extension stays on the temporary name: the encoder picks the format from it.
    let tmp = out.with_file_name(format!(".{name}.partial.png"));
    {
        let root = BitMapBackend::new(&tmp, size).into_drawing_area();
        let draw_err = |e| anyhow::anyhow!("drawing {}: {e:?}", out.display());
        root.fill(&WHITE).map_err(draw_err)?;
        for i in 0..shown {
            let (rgb, depth) = set.image(i);
            let (x0, y0) = (
                (i % columns) * (w * SCALE + GAP),
                (i / columns) * (2 * h * SCALE + GAP),
            );
            for p in 0..w * h {
                let d = depth[p];
                let g = (255.0 * (1.0 - ((d - 0.5) / 2.5).clamp(0.0, 1.0))) as u8;
                let colours = [
                    RGBColor(rgb[3 * p], rgb[3 * p + 1], rgb[3 * p + 2]),
                    if d > 0.0 {
                        RGBColor(g, g, g)
                    } else {
                        RGBColor(255, 0, 255)
                    },
                ];
                for (k, colour) in colours.into_iter().enumerate() {
                    let x = (x0 + (p % w) * SCALE) as i32;
                    let y = (y0 + k * h * SCALE + (p / w) * SCALE) as i32;
                    root.draw(&Rectangle::new(
                        [(x, y), (x + SCALE as i32, y + SCALE as i32)],
                        colour.filled(),
                    ))
                    .map_err(draw_err)?;
                }
            }
        }
        root.present().map_err(draw_err)?;
    }
    std::fs::rename(&tmp, out).with_context(|| format!("writing {}", out.display()))
}
