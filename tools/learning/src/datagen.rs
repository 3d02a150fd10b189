//! `vocam datagen`: the QPNet data set from the bi-level problem, as in the reference:
//! random goals in the workspace (r ~ U(0.5, 0.9) m, theta ~ U(0.15 pi, 0.9 pi),
//! z ~ U(0.15, 0.6) m) that lie the planner's margin above the table top or the floor
//! under them, tasks run in MPC fashion (20 solves) on the planner's QP (its joint limits)
//! with the surfaces' barrier in the loss, kept when they end within 5 cm, each solve one
//! sample. A task starts from a fresh random state (the nominal
//! posture +-0.3 rad, joint 1 +-0.8, joint 3 +-0.6, velocities +-0.7 rad/s) with
//! probability 1/3, otherwise where the previous task of its chain ended.
//!
//! The other tasks ([`sample_goal`]):
//! - `obstacle`: a sphere of radius U(0.1, 0.15) m placed on the way, at 35-65% of the
//!   straight line from the flange to the goal (+-3 cm), clear of the start posture's links
//!   by 5 cm and of the goal by [`FLANGE_CLEARANCE_M`]; the solves aim at a via point that
//!   far above the sphere until the flange passes it (the reference's help), and a task is
//!   kept only if no watched link ever enters the sphere (the evaluation's expert chooses
//!   among more via points, [`via_candidates`]);
//! - `pose`: the pose of the flange at a random posture (nominal +-0.6 rad, joint 1
//!   +-1.2), so that every goal is reachable, drawn until its position lies in the
//!   reaching workspace; kept within 5 cm and 0.2 rad.
//!
//! The work is split into `chains`, each with its own seeded generator and run in order,
//! the chains in parallel (rayon): the result depends on the seed and the chain count, not
//! on the thread count. SIGINT stops the chains after their current task and the samples
//! finished so far are written (marked interrupted); the file is always written whole.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use crate::bilevel::{BilevelConfig, BilevelSolver, TaskLoss};
use crate::dataset::{Dataset, DatasetMeta};
use crate::task::ObstacleBarrier;
use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use planner::goal::{Goal, Sphere, TaskKind};
use planner::surfaces::SupportSurfaces;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use robot_model::{Data, Model, forward_kinematics};
use trajectory_qp::qp::QpSpec;

/// The reference's nominal posture.
pub const Q_NOMINAL: [f64; 7] = [0.0218, 0.3321, -0.0001, -0.8714, 0.6033, -0.0014, 0.0001];

#[derive(Debug, Clone)]
pub struct DatagenConfig {
    pub task: TaskKind,
    pub samples: usize,
    pub seed: u64,
    pub chains: usize,
    /// The planner's QP (its joint limits: [`planner::config::PlannerConfig::qp_spec`]).
    pub spec: QpSpec,
    /// The scene's table top and floor with the planner's margin: goals lie above them, and
    /// the task losses keep every knot above them.
    pub surfaces: SupportSurfaces,
    pub bilevel: BilevelConfig,
}

#[derive(Debug, Clone, Default)]
pub struct DatagenSummary {
    pub accepted_tasks: usize,
    pub rejected_tasks: usize,
    pub mean_final_distance: f64,
    pub seconds: f64,
    pub interrupted: bool,
}

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigint(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// A goal from the reference's workspace distribution (r ~ U(0.5, 0.9) m, theta ~
/// U(0.15 pi, 0.9 pi), z ~ U(0.15, 0.6) m), drawn again until it lies the surfaces' margin
/// above the table top or the floor under it, as the planner requires of goals.
pub fn random_goal(surfaces: &SupportSurfaces, rng: &mut impl Rng) -> [f64; 3] {
    loop {
        let r = rng.random_range(0.5..0.9);
        let theta = rng.random_range(0.15 * std::f64::consts::PI..0.9 * std::f64::consts::PI);
        let z = rng.random_range(0.15..0.6);
        let goal = [r * theta.sin(), r * theta.cos(), z];
        if surfaces.is_clear(&goal.into()) {
            return goal;
        }
    }
}

/// Where goals are drawn: the training distribution, or beyond it (the paper's "including
/// outside the training region"; [`wide_goal`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum GoalRegion {
    /// As in data generation ([`random_goal`]; pose goals from postures near the nominal).
    Training,
    /// Only outside the training region, and still inside the reach of the arm.
    Wide,
}

impl GoalRegion {
    pub fn name(self) -> &'static str {
        match self {
            GoalRegion::Training => "training",
            GoalRegion::Wide => "wide",
        }
    }
}

/// Height of the iiwa's shoulder (joint 2) above the base (m).
const SHOULDER_Z: f64 = 0.36;
/// Wide goals lie at most this far from the shoulder: the flange reaches 0.946 m with the
/// arm straight, and a bent arm needs some room.
const WIDE_MAX_FROM_SHOULDER: f64 = 0.85;

/// A goal outside the training region (r in [0.5, 0.9] m, theta in [0.15 pi, 0.9 pi],
/// z in [0.15, 0.6] m; [`in_training_region`]) from r ~ U(0.3, 0.95) m, theta ~ U(0, pi),
/// z ~ U(0.1, 1.1) m, within [`WIDE_MAX_FROM_SHOULDER`] of the shoulder and the surfaces'
/// margin above the table or floor.
pub fn wide_goal(surfaces: &SupportSurfaces, rng: &mut impl Rng) -> [f64; 3] {
    loop {
        let r = rng.random_range(0.3..0.95);
        let theta = rng.random_range(0.0..std::f64::consts::PI);
        let z = rng.random_range(0.1..1.1);
        let goal = [r * theta.sin(), r * theta.cos(), z];
        let p = nalgebra::Vector3::from(goal);
        if wide_reachable(&p) && !in_training_region(&p) && surfaces.is_clear(&p) {
            return goal;
        }
    }
}

fn wide_reachable(p: &nalgebra::Vector3<f64>) -> bool {
    let r = (p.x * p.x + p.y * p.y).sqrt();
    (r * r + (p.z - SHOULDER_Z).powi(2)).sqrt() <= WIDE_MAX_FROM_SHOULDER && r >= 0.3
}

/// Whether `p` lies in the training goals' region (that of [`random_goal`]).
pub fn in_training_region(p: &nalgebra::Vector3<f64>) -> bool {
    in_sector(p, 0.5..=0.9, 0.15..=0.6)
}

/// Whether `p` lies `r` from the base's axis, at height `z`, and in the goals' azimuths
/// (0.15 pi to 0.9 pi from +y towards +x).
fn in_sector(
    p: &nalgebra::Vector3<f64>,
    r: std::ops::RangeInclusive<f64>,
    z: std::ops::RangeInclusive<f64>,
) -> bool {
    let azimuth = p.x.atan2(p.y);
    r.contains(&(p.x * p.x + p.y * p.y).sqrt())
        && z.contains(&p.z)
        && (0.15 * std::f64::consts::PI..=0.9 * std::f64::consts::PI).contains(&azimuth)
}

/// A goal position of `region`.
pub fn goal_position(
    region: GoalRegion,
    surfaces: &SupportSurfaces,
    rng: &mut impl Rng,
) -> [f64; 3] {
    match region {
        GoalRegion::Training => random_goal(surfaces, rng),
        GoalRegion::Wide => wide_goal(surfaces, rng),
    }
}

/// The nominal posture moved by U(-spread, spread) per joint (`spreads` per joint),
/// within the joint limits.
fn random_posture(model: &Model, spreads: [f64; 7], rng: &mut impl Rng) -> Vec<f64> {
    (0..7)
        .map(|j| {
            let l = &model.limits[j];
            (Q_NOMINAL[j] + rng.random_range(-spreads[j]..spreads[j])).clamp(l.lower, l.upper)
        })
        .collect()
}

/// A start state from the reference's distribution, within the joint limits.
pub fn random_start(model: &Model, rng: &mut impl Rng) -> (Vec<f64>, Vec<f64>) {
    let q = random_posture(model, [0.8, 0.3, 0.6, 0.3, 0.3, 0.3, 0.3], rng);
    let v = (0..7).map(|_| rng.random_range(-0.7..0.7)).collect();
    (q, v)
}

/// Whether a point lies in the reference's goal workspace (a little wider in r and z).
fn in_workspace(p: &nalgebra::Vector3<f64>) -> bool {
    in_sector(p, 0.45..=0.9, 0.1..=0.65)
}

/// A goal of `kind` for a task starting at posture `q` (see the module doc), and for an
/// obstacle task the via point above the obstacle.
pub fn sample_goal(
    kind: TaskKind,
    model: &Model,
    surfaces: &SupportSurfaces,
    q: &[f64],
    rng: &mut impl Rng,
) -> (Goal, Option<[f64; 3]>) {
    sample_goal_in(GoalRegion::Training, kind, model, surfaces, q, rng)
}

/// As [`sample_goal`], with the goal positions drawn from `region` (wide pose goals from
/// postures up to twice as far from the nominal, kept outside the training region).
pub fn sample_goal_in(
    region: GoalRegion,
    kind: TaskKind,
    model: &Model,
    surfaces: &SupportSurfaces,
    q: &[f64],
    rng: &mut impl Rng,
) -> (Goal, Option<[f64; 3]>) {
    match kind {
        TaskKind::Reach => (Goal::reach(goal_position(region, surfaces, rng)), None),
        TaskKind::Pose => {
            let mut data = Data::new(model);
            let scale = match region {
                GoalRegion::Training => 1.0,
                GoalRegion::Wide => 2.0,
            };
            loop {
                let spreads = [1.2, 0.6, 0.6, 0.6, 0.6, 0.6, 0.6].map(|s| s * scale);
                let posture = random_posture(model, spreads, rng);
                forward_kinematics(model, &mut data, &posture);
                let pose = data.frame_in_world[model.tip_frame().0];
                let p = &pose.translation;
                let inside = match region {
                    GoalRegion::Training => in_workspace(p),
                    GoalRegion::Wide => wide_reachable(p) && !in_workspace(p),
                };
                if inside && surfaces.is_clear(p) {
                    return (Goal::pose(pose.translation.into(), pose.rotation), None);
                }
            }
        }
        TaskKind::Obstacle => {
            let mut data = Data::new(model);
            forward_kinematics(model, &mut data, q);
            let start = data.frame_in_world[model.tip_frame().0].translation;
            loop {
                let goal = nalgebra::Vector3::from(goal_position(region, surfaces, rng));
                let radius = rng.random_range(0.1..0.15);
                let along = rng.random_range(0.35..0.65);
                let jitter = nalgebra::Vector3::from_fn(|_, _| rng.random_range(-0.03..0.03));
                let centre = start + (goal - start) * along + jitter;
                let sphere = Sphere {
                    centre: centre.into(),
                    radius,
                };
                let mut barrier = ObstacleBarrier::new(model, vec![(sphere.centre, [radius; 3])])
                    .expect("the iiwa model has the barrier frames");
                let via = [centre.x, centre.y, centre.z + radius + FLANGE_CLEARANCE_M];
                if (goal - centre).norm() > radius + FLANGE_CLEARANCE_M
                    && barrier.clearance(model, q) > 0.05
                    && surfaces.is_clear(&via.into())
                {
                    return (Goal::avoiding(goal.into(), sphere), Some(via));
                }
            }
        }
    }
}

/// Via points an obstacle task from the flange at `start` to `goal` around `sphere` may
/// aim at, for the expert to choose from by rolling each out
/// ([`crate::bilevel::BilevelSolver::best_via`]): first the reference's, straight over the
/// sphere, then eight square to the line from start to goal, every 45 degrees around it
/// (where the line is steep, e.g. from above the sphere to below it, going over it leads
/// nowhere). Each [`FLANGE_CLEARANCE_M`] outside the sphere; only points clear of the
/// support surfaces and within the arm's reach are given.
pub fn via_candidates(
    start: &nalgebra::Vector3<f64>,
    goal: &nalgebra::Vector3<f64>,
    sphere: &Sphere,
    surfaces: &SupportSurfaces,
) -> Vec<[f64; 3]> {
    use nalgebra::Vector3;
    const SIDES: usize = 8;
    let centre = Vector3::from(sphere.centre);
    let mut sides = vec![Vector3::z()];
    if let Some(line) = (goal - start).try_normalize(1e-9) {
        let helper = if line.z.abs() < 0.9 {
            Vector3::z()
        } else {
            Vector3::x()
        };
        let across = line.cross(&helper).normalize();
        let across2 = line.cross(&across);
        sides.extend((0..SIDES).map(|k| {
            let angle = k as f64 * std::f64::consts::TAU / SIDES as f64;
            across * angle.cos() + across2 * angle.sin()
        }));
    }
    sides
        .into_iter()
        .map(|side| centre + side * (sphere.radius + FLANGE_CLEARANCE_M))
        .filter(|p| surfaces.is_clear(p) && wide_reachable(p))
        .map(Into::into)
        .collect()
}

/// The point the flange at `flange` aims at now to go around `sphere` on its way to
/// `goal`, from the present positions alone (so that a network, which sees only those,
/// can learn what it leads to; the roll-outs of [`crate::bilevel::BilevelSolver::best_via`]
/// depend on the episode's start): none while the straight way keeps
/// [`DETOUR_CLEAR_M`] off the sphere; otherwise a point on the circle
/// [`FLANGE_CLEARANCE_M`] outside the sphere, in the plane of its centre, the flange and
/// the goal, [`DETOUR_LEAD_RAD`] ahead of the flange round the side it is on. As the
/// flange follows it the point moves on, until the way to the goal is clear. If that side
/// is not clear of the support surfaces (under the sphere, towards the table) or out of
/// reach, the point goes over the sphere instead; none if that is blocked too.
pub fn detour_point(
    flange: &nalgebra::Vector3<f64>,
    goal: &nalgebra::Vector3<f64>,
    sphere: &Sphere,
    surfaces: &SupportSurfaces,
) -> Option<[f64; 3]> {
    use nalgebra::Vector3;
    let centre = Vector3::from(sphere.centre);
    let way = goal - flange;
    let along = ((centre - flange).dot(&way) / way.norm_squared().max(1e-12)).clamp(0.0, 1.0);
    if (flange + way * along - centre).norm() >= sphere.radius + DETOUR_CLEAR_M {
        return None;
    }
    let to_goal = (goal - centre).try_normalize(1e-9)?;
    let from_centre = flange - centre;
    let across = |side: Vector3<f64>| (side - to_goal * side.dot(&to_goal)).try_normalize(1e-3);
    let radius = sphere.radius + FLANGE_CLEARANCE_M;
    // The flange's angle from the goal's direction, seen from the centre (the same in
    // either plane, so that going over instead still makes progress).
    let angle = from_centre
        .try_normalize(1e-9)?
        .dot(&to_goal)
        .clamp(-1.0, 1.0)
        .acos();
    let point_on = |side: Vector3<f64>| {
        let ahead = (angle - DETOUR_LEAD_RAD).max(0.0);
        let p = centre + (to_goal * ahead.cos() + side * ahead.sin()) * radius;
        (surfaces.is_clear(&p) && wide_reachable(&p)).then_some(p)
    };
    let upwards = across(Vector3::z()).or_else(|| across(Vector3::x()))?;
    across(from_centre)
        .and_then(point_on)
        .or_else(|| point_on(upwards))
        .map(Into::into)
}

/// [`detour_point`]: the straight way to the goal counts as clear this far outside the
/// sphere (m); a little inside the detour's circle, so that from a point on the circle the
/// way clears before the point reaches the goal's side.
pub const DETOUR_CLEAR_M: f64 = 0.10;

/// [`detour_point`]: how far ahead of the flange, round the sphere, the point lies (rad).
pub const DETOUR_LEAD_RAD: f64 = std::f64::consts::FRAC_PI_4;

/// How far outside an obstacle sphere the flange's goal and the via points lie
/// (m): the spheres covering link 7 and the flange reach about 6 cm from the flange (their
/// collision cylinders), and 6 cm more keep them off the sphere.
pub const FLANGE_CLEARANCE_M: f64 = 0.12;

struct ChainResult {
    inputs: Vec<f64>,
    targets: Vec<f64>,
    accepted: usize,
    rejected: usize,
    distance_sum: f64,
}

fn run_chain(
    model: &Model,
    cfg: &DatagenConfig,
    chain: usize,
    quota: usize,
    bar: &ProgressBar,
) -> anyhow::Result<ChainResult> {
    let mut rng =
        StdRng::seed_from_u64(cfg.seed ^ (chain as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15));
    let mut solver =
        BilevelSolver::new(model, cfg.spec.clone(), cfg.surfaces, cfg.bilevel.clone())?;
    let mut out = ChainResult {
        inputs: Vec::new(),
        targets: Vec::new(),
        accepted: 0,
        rejected: 0,
        distance_sum: 0.0,
    };
    let (mut q, mut v) = random_start(model, &mut rng);
    let max_attempts = 10 * quota + 10;
    for attempt in 0..max_attempts {
        if out.accepted >= quota || INTERRUPTED.load(Ordering::SeqCst) {
            break;
        }
        if attempt > 0 && rng.random_bool(1.0 / 3.0) {
            (q, v) = random_start(model, &mut rng);
        }
        let (goal, via_point) = sample_goal(cfg.task, model, &cfg.surfaces, &q, &mut rng);
        let mut task = TaskLoss::for_goal(&goal, model, cfg.surfaces)?;
        task.via_point = via_point;
        let result = solver.run_task(model, &mut task, &q, &v, &mut rng)?;
        if result.accepted {
            out.accepted += 1;
            out.distance_sum += result.final_distance;
            let mut features = vec![0.0; cfg.task.goal_width()];
            goal.write_features(&mut features);
            for (sq, sv, step) in &result.steps {
                out.inputs.extend(sq.iter().chain(sv).chain(&features));
                out.targets.extend(step.w.iter().chain(&step.x_nom));
            }
            bar.inc(result.steps.len() as u64);
        } else {
            out.rejected += 1;
        }
        // The next task continues from where this one ended (unless it draws a new start).
        let spec = solver.spec();
        let last = &result.steps.last().expect("mpc_steps > 0").2.x;
        q = last[spec.q(spec.steps, 0)..spec.q(spec.steps, 0) + 7].to_vec();
        v = last[spec.v(spec.steps, 0)..spec.v(spec.steps, 0) + 7].to_vec();
    }
    Ok(out)
}

/// Generates the data set and writes it to `out`.
pub fn datagen(model: &Model, cfg: &DatagenConfig, out: &Path) -> anyhow::Result<DatagenSummary> {
    anyhow::ensure!(cfg.samples > 0, "--samples must be > 0");
    anyhow::ensure!(cfg.chains > 0, "--chains must be > 0");
    anyhow::ensure!(cfg.bilevel.mpc_steps > 0, "the MPC step count must be > 0");
    cfg.spec.validate()?;
    INTERRUPTED.store(false, Ordering::SeqCst);
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    let previous =
        unsafe { libc::signal(libc::SIGINT, on_sigint as *const () as libc::sighandler_t) };
    let started = Instant::now();
    let per_task = cfg.bilevel.mpc_steps;
    let quota = cfg.samples.div_ceil(per_task * cfg.chains);
    let bar = ProgressBar::new(cfg.samples as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg} [{bar:30}] {human_pos}/{human_len} samples {per_sec} ETA {eta}",
        )
        .expect("constant template")
        .progress_chars("=> "),
    );
    bar.set_message("datagen");
    let results: Vec<anyhow::Result<ChainResult>> = (0..cfg.chains)
        .into_par_iter()
        .map(|chain| run_chain(model, cfg, chain, quota, &bar))
        .collect();
    bar.finish_and_clear();
    // SAFETY: restores the handler found above.
    unsafe { libc::signal(libc::SIGINT, previous) };
    let interrupted = INTERRUPTED.load(Ordering::SeqCst);
    let mut summary = DatagenSummary {
        interrupted,
        ..Default::default()
    };
    let (mut inputs, mut targets) = (Vec::new(), Vec::new());
    let mut distance_sum = 0.0;
    for r in results {
        let r = r?;
        summary.accepted_tasks += r.accepted;
        summary.rejected_tasks += r.rejected;
        distance_sum += r.distance_sum;
        inputs.extend(r.inputs);
        targets.extend(r.targets);
    }
    let input_width = cfg.task.input_width(cfg.spec.joints);
    let target_width = 2 * cfg.spec.vars();
    let samples = (inputs.len() / input_width).min(cfg.samples);
    inputs.truncate(samples * input_width);
    targets.truncate(samples * target_width);
    summary.mean_final_distance = distance_sum / summary.accepted_tasks.max(1) as f64;
    summary.seconds = started.elapsed().as_secs_f64();
    let b = &cfg.bilevel;
    let meta = DatasetMeta {
        samples,
        accepted_tasks: summary.accepted_tasks,
        rejected_tasks: summary.rejected_tasks,
        mean_final_distance: Some(summary.mean_final_distance),
        interrupted,
        generation: serde_json::json!({
            "samples_asked": cfg.samples,
            "chains": cfg.chains,
            "learning_rate": b.learning_rate,
            "max_iterations": b.max_iterations,
            "loss_stop": b.loss_stop,
            "change_stop": b.change_stop,
            "mpc_steps": b.mpc_steps,
            "accept_distance": b.accept_distance,
            "x_nom_init": b.x_nom_init,
            "w_init": b.w_init,
            "accept_rotation": b.accept_rotation,
            "via_reached": b.via_reached,
        }),
        ..DatasetMeta::new(cfg.task.name(), &cfg.spec, cfg.seed)
    };
    Dataset {
        meta,
        inputs,
        targets,
    }
    .save(out)
    .with_context(|| format!("writing {}", out.display()))?;
    if samples < cfg.samples && !interrupted {
        bail!(
            "only {samples} of {} samples: too many tasks were rejected ({} rejected, {} accepted); what was made is in {}",
            cfg.samples,
            summary.rejected_tasks,
            summary.accepted_tasks,
            out.display()
        );
    }
    Ok(summary)
}

/// Generate the QPNet data set by solving the bi-level problem (tasks in MPC fashion).
#[derive(Debug, clap::Args)]
pub struct DatagenArgs {
    /// reach, obstacle or pose.
    #[arg(long, default_value = "reach")]
    task: TaskKind,
    #[arg(long, default_value_t = 10_000)]
    samples: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Independent chains of tasks (the result depends on it, not on the threads).
    #[arg(long, default_value_t = 32)]
    chains: usize,
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: std::path::PathBuf,
    /// The planner's settings: the QP's joint-limit margins, the scene file and the margin
    /// over its table and floor come from here, so the data fits the planner.
    #[arg(long, default_value = "assets/planner.toml")]
    planner_config: std::path::PathBuf,
    /// Default: runs/dataset-<task>.safetensors.
    #[arg(long)]
    out: Option<std::path::PathBuf>,
    /// Start every bi-level solve from w = this value instead of the reference's
    /// uniform random w, so that each sample's target is a function of its input.
    #[arg(long)]
    w_init: Option<f64>,
}

impl DatagenArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let DatagenArgs {
            task,
            samples,
            seed,
            chains,
            urdf,
            planner_config,
            out,
            w_init,
        } = self;
        realtime::cli::warn_if_debug_build();
        let model = Model::from_urdf_file(&urdf)?;
        let planner = planner::config::PlannerConfig::from_file(&planner_config)?;
        let surfaces = planner.support_surfaces()?;
        let out = out.unwrap_or_else(|| {
            std::path::PathBuf::from(format!("runs/dataset-{}.safetensors", task.name()))
        });
        if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let cfg = DatagenConfig {
            task,
            samples,
            seed,
            chains,
            spec: planner.qp_spec(&model)?,
            surfaces,
            bilevel: BilevelConfig {
                w_init,
                safety: planner.safety,
                ..Default::default()
            },
        };
        let s = datagen(&model, &cfg, &out)?;
        println!(
            "{}: {} tasks accepted, {} rejected, mean final distance {:.4} m, {:.1} s ({:.1} samples/s){}",
            out.display(),
            s.accepted_tasks,
            s.rejected_tasks,
            s.mean_final_distance,
            s.seconds,
            (s.accepted_tasks * cfg.bilevel.mpc_steps).min(samples) as f64 / s.seconds.max(1e-9),
            if s.interrupted {
                "; INTERRUPTED, the samples finished are written"
            } else {
                ""
            }
        );
        Ok(())
    }
}
