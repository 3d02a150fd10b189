//! `vocam eval`: the planners in the MuJoCo closed loop over the same random episodes, in
//! parallel (rayon; each episode depends on the seed alone, not on the thread that ran it),
//! with a progress bar; the figures as a markdown table, JSON and plots (the final errors'
//! distributions, the error against time).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use learning::datagen::GoalRegion;
use mujoco_rs::prelude::MjModel;
use perception::colour_locator::ColourTarget;
use planner::config::PlannerConfig;
use planner::goal::TaskKind;
use planner::mpc::MpcStep;
use planner::plausibility::PlausibilitySettings;
use planner::qpnet::QpNet;
use planner::surfaces::SupportSurfaces;
use plant_sim::scene::{SceneConfig, scene_model};
use rayon::prelude::*;
use robot_model::Model;
use rt_controller::config::ControllerConfig;
use serde::Serialize;
use trajectory_qp::qp::QpSpec;

use crate::closed_loop::{
    CubeEstimator, Episode, EpisodeOutcome, EpisodeSettings, VisionInput, run_episode, scenario_of,
};
use crate::episodes::{EpisodeExtras, draw_episodes};
use crate::figures::{PlannerFigures, detail_table, main_table, nearest_rank};
use crate::planners::{EvalPlanner, PlannerKind, PlannerTuning, Refinement, ViaRule};
use crate::reachable::Reachability;

/// Everything an evaluation reads once: the robot, the planner's and controller's
/// settings, the scene.
pub struct EvalSetup {
    pub urdf: PathBuf,
    pub robot: Model,
    pub planner: PlannerConfig,
    pub controller: ControllerConfig,
    pub scene: SceneConfig,
    pub spec: QpSpec,
    pub surfaces: SupportSurfaces,
}

impl EvalSetup {
    pub fn load(
        urdf: &Path,
        planner_config: &Path,
        controller_config: &Path,
        scene: &Path,
    ) -> anyhow::Result<Self> {
        let robot = Model::from_urdf_file(urdf)?;
        let mut planner = PlannerConfig::from_file(planner_config)?;
        // The plant's scene and robot are the planner's too (its surfaces, its joint names).
        planner.scene = scene.to_path_buf();
        planner.urdf = urdf.to_path_buf();
        let spec = planner.qp_spec(&robot)?;
        let surfaces = planner.support_surfaces()?;
        Ok(Self {
            urdf: urdf.to_path_buf(),
            controller: ControllerConfig::from_file(controller_config)?,
            scene: SceneConfig::from_file(scene)?,
            robot,
            planner,
            spec,
            surfaces,
        })
    }

    /// The planner's step with the network at `model` (checked against the QP and task).
    pub fn mpc_step(&self, model: &Path, task: TaskKind) -> anyhow::Result<MpcStep> {
        let mut net = QpNet::load(model, &self.spec, task.name())
            .with_context(|| format!("loading the network {}", model.display()))?;
        self.planner.hold_weights(&mut net);
        Ok(MpcStep::with_safety(
            net,
            self.spec.clone(),
            self.planner.workspace,
            self.surfaces,
            self.robot.clone(),
            self.planner.safety,
        )?)
    }
}

/// One worker's plant scene and planner.
struct Worker {
    /// The scene without an obstacle (obstacle episodes build their own).
    model: MjModel,
    planner: EvalPlanner,
}

/// Set by SIGINT: the episodes not yet started are skipped.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigint(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Runs `episodes` with one planner (`vision`: the vision planner's camera input); `bar`
/// ticks per episode.
#[allow(clippy::too_many_arguments)]
pub fn run_planner(
    setup: &EvalSetup,
    kind: PlannerKind,
    model: &Path,
    task: TaskKind,
    tuning: PlannerTuning,
    episodes: &[Episode],
    settings: &EpisodeSettings,
    vision: Option<VisionInput>,
    bar: &ProgressBar,
) -> anyhow::Result<Vec<EpisodeOutcome>> {
    anyhow::ensure!(
        kind.uses_camera() == vision.is_some(),
        "the camera planners (vision, colour, encoder-goal), and only they, need the camera's sensor"
    );
    let make_worker = || -> anyhow::Result<Worker> {
        Ok(Worker {
            model: scene_model(&setup.urdf, &setup.scene)?,
            planner: EvalPlanner::new(
                kind,
                setup.mpc_step(model, task)?,
                setup.robot.clone(),
                setup.surfaces,
                tuning,
            )?,
        })
    };
    let outcomes: anyhow::Result<Vec<Option<EpisodeOutcome>>> = episodes
        .par_iter()
        .map_init(make_worker, |worker, episode| {
            if INTERRUPTED.load(Ordering::SeqCst) {
                return Ok(None);
            }
            let worker = worker.as_mut().map_err(|e| anyhow::anyhow!("{e:#}"))?;
            // An obstacle episode has its own scene (the sphere placed) and model of it.
            let own = match episode.goal.obstacle {
                Some(_) => {
                    let scene = scenario_of(episode, &setup.scene).apply_to_scene(&setup.scene);
                    Some((scene_model(&setup.urdf, &scene)?, scene))
                }
                None => None,
            };
            let (model, scene) = match &own {
                Some((model, scene)) => (model, scene),
                None => (&worker.model, &setup.scene),
            };
            let outcome = run_episode(
                model,
                scene,
                &setup.robot,
                &setup.controller,
                settings,
                &mut worker.planner,
                episode,
                vision,
            )
            .with_context(|| format!("episode {}", episode.index))?;
            bar.inc(1);
            Ok(Some(outcome))
        })
        .collect();
    Ok(outcomes?.into_iter().flatten().collect())
}

/// An evaluation's results.
#[derive(Debug, Serialize)]
pub struct EvalReport {
    pub task: &'static str,
    pub region: GoalRegion,
    pub episodes: usize,
    /// The expert and the refined planner ran only the first this many episodes
    /// (`--expert-targets`).
    pub expert_targets: Option<usize>,
    /// The refined planner's bound, if it ran.
    pub refinement: Option<Refinement>,
    /// How the obstacle expert chose its via point.
    pub via_rule: ViaRule,
    pub seed: u64,
    pub pushes: bool,
    pub moving: bool,
    pub moving_cube: bool,
    pub planner_rate_hz: f64,
    pub model: PathBuf,
    pub settings: EpisodeSettings,
    pub interrupted: bool,
    pub planners: Vec<PlannerFigures>,
    /// Per planner, the distance every `settings.trace_every` steps, per episode (m).
    #[serde(skip)]
    pub traces: Vec<Vec<Vec<f32>>>,
    /// Per planner, each episode's outcome.
    pub outcomes: Vec<Vec<EpisodeOutcome>>,
}

impl EvalReport {
    pub fn to_markdown(&self) -> String {
        let task = TaskKind::parse(self.task).expect("a task's own name");
        format!(
            "`vocam eval --task {} --targets {}{}{}{} --seed {} --region {}{}{}{}`: planner at {} Hz, {} s per episode, model {}{}\n\n{}\n{}",
            self.task,
            self.episodes,
            self.expert_targets
                .map(|n| format!(" --expert-targets {n}"))
                .unwrap_or_default(),
            self.refinement.map(|r| r.arguments()).unwrap_or_default(),
            self.via_rule.arguments(),
            self.seed,
            self.region.name(),
            if self.pushes { " --pushes" } else { "" },
            if self.moving { " --moving" } else { "" },
            if self.moving_cube {
                " --moving-cube"
            } else {
                ""
            },
            self.planner_rate_hz,
            self.settings.seconds,
            self.model.display(),
            if self.interrupted {
                " (interrupted: only the episodes finished)"
            } else {
                ""
            },
            main_table(task, &self.planners),
            detail_table(task, &self.planners),
        )
    }

    /// The final errors' cumulative distributions, one line per planner.
    pub fn plot_errors(&self, path: &Path) -> anyhow::Result<()> {
        let worst = self
            .planners
            .iter()
            .map(|p| p.final_error.max)
            .fold(0.05, f64::max);
        let series: Vec<_> = self
            .planners
            .iter()
            .zip(PALETTE)
            .map(|(r, color)| (r.label, r.final_errors.as_slice(), color))
            .collect();
        report::svg::plot_error_distributions(
            path,
            &format!(
                "Final flange error, {} task, {} episodes, MuJoCo closed loop",
                self.task, self.episodes
            ),
            "episodes",
            &series,
            (100.0 * worst).min(60.0),
        )
    }

    /// The distance against time: median (solid) and 90th percentile (thin) over the
    /// episodes, one colour per planner.
    pub fn plot_error_against_time(&self, path: &Path) -> anyhow::Result<()> {
        use plotters::prelude::*;
        let dt = self.settings.trace_every as f64 * 1e-3;
        type Line = Vec<(f64, f64)>;
        let quantile_lines: Vec<(Line, Line)> = self
            .traces
            .iter()
            .map(|episodes| {
                let len = episodes.iter().map(Vec::len).min().unwrap_or(0);
                let mut median = Vec::with_capacity(len);
                let mut p90 = Vec::with_capacity(len);
                let mut column = Vec::with_capacity(episodes.len());
                for k in 0..len {
                    column.clear();
                    column.extend(episodes.iter().map(|e| e[k] as f64));
                    column.sort_by(f64::total_cmp);
                    median.push((k as f64 * dt, 100.0 * nearest_rank(&column, 0.5)));
                    p90.push((k as f64 * dt, 100.0 * nearest_rank(&column, 0.9)));
                }
                (median, p90)
            })
            .collect();
        let top = quantile_lines
            .iter()
            .flat_map(|(_, p90)| p90.iter().map(|p| p.1))
            .fold(5.0, f64::max)
            .min(80.0);
        report::svg::write_svg(path, (900, 540), |root| {
            let mut chart = ChartBuilder::on(root)
                .caption(
                    format!(
                        "Distance to the goal, {} task, {} episodes (median, 90th percentile)",
                        self.task, self.episodes
                    ),
                    ("sans-serif", 22),
                )
                .margin(12)
                .x_label_area_size(44)
                .y_label_area_size(64)
                .build_cartesian_2d(0.0f64..self.settings.seconds, 0.0f64..top * 1.02)
                .map_err(report::svg::plot_error)?;
            chart
                .configure_mesh()
                .x_desc("time (s)")
                .y_desc("flange distance to the goal (cm)")
                .draw()
                .map_err(report::svg::plot_error)?;
            for ((median, p90), (r, color)) in
                quantile_lines.iter().zip(self.planners.iter().zip(PALETTE))
            {
                let clip = |p: &(f64, f64)| (p.0, p.1.min(top));
                chart
                    .draw_series(LineSeries::new(
                        median.iter().map(clip),
                        color.stroke_width(2),
                    ))
                    .map_err(report::svg::plot_error)?
                    .label(r.label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
                chart
                    .draw_series(LineSeries::new(p90.iter().map(clip), color.stroke_width(1)))
                    .map_err(report::svg::plot_error)?;
            }
            report::svg::draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
            Ok(())
        })
    }
}

/// One colour per planner kind, so that no planner of a run drops out of its plots.
const PALETTE: [plotters::style::RGBColor; 7] = [
    plotters::style::BLUE,
    plotters::style::RED,
    plotters::style::RGBColor(0, 150, 0),
    plotters::style::RGBColor(200, 120, 0),
    plotters::style::RGBColor(130, 0, 160),
    plotters::style::RGBColor(0, 150, 170),
    plotters::style::RGBColor(90, 90, 90),
];

/// Runs the closed-loop evaluation of a task's planners in MuJoCo.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    #[arg(long, value_enum, default_value = "reach")]
    task: TaskArg,
    /// Episodes (one random target each).
    #[arg(long, default_value_t = 200)]
    targets: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where the goals are drawn: the training region, or only beyond it.
    #[arg(long, value_enum, default_value = "training")]
    region: GoalRegion,
    /// The planners to compare, in this order.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "network,expert,fixed"
    )]
    planners: Vec<PlannerKind>,
    /// The bi-level optimiser online (the expert, several ms per plan, and the refined
    /// planner) on only the first this many of the episodes; the other planners run all
    /// of them.
    #[arg(long)]
    expert_targets: Option<usize>,
    /// The refined planner's bound: bi-level iterations per plan from the network's cost.
    #[arg(long, default_value_t = Refinement::default().iterations)]
    refine_iterations: usize,
    /// The refined planner's Adam step size.
    #[arg(long, default_value_t = Refinement::default().learning_rate)]
    refine_learning_rate: f64,
    /// How the obstacle expert chooses its via point.
    #[arg(long, value_enum, default_value = "rollouts")]
    via_rule: ViaRule,
    /// One random push per episode while the arm should be holding at the goal.
    #[arg(long)]
    pushes: bool,
    /// Reaching: the goal jumps once, while the arm is on its way, to a second goal of the
    /// region (`episodes::GOAL_MOVE_S`); the episode is judged on the second goal.
    #[arg(long)]
    moving: bool,
    /// Reaching: the cube itself glides, while the arm is on its way, to a second goal of
    /// the region (the same goals as `--moving`; at `episodes::CUBE_SPEED_M_S`, arriving
    /// within `episodes::CUBE_GLIDE_MAX_S`): the camera planners see it move, the
    /// motion-capture ones are given its position; judged on the second goal.
    #[arg(long, conflicts_with = "moving")]
    moving_cube: bool,
    /// The network (default: the planner config's model for the task).
    #[arg(long)]
    model: Option<PathBuf>,
    /// The vision planner's network (`--planners ...,vision`).
    #[arg(long, default_value = planner::config::VISION_MODEL)]
    vision_model: PathBuf,
    /// The encoder of the vision planner's camera frames.
    #[arg(long, default_value = perception::config::DEFAULT_ENCODER)]
    encoder: PathBuf,
    /// The perception settings (the visibility threshold of a valid embedding).
    #[arg(long, default_value = "assets/perception.toml")]
    perception_config: PathBuf,
    /// Plans per second (default: the planner config's `loop.rate_hz`); must divide 1000.
    #[arg(long)]
    rate_hz: Option<f64>,
    /// Simulated time per episode (s).
    #[arg(long, default_value_t = 6.0)]
    seconds: f64,
    #[command(flatten)]
    files: SetupArgs,
    /// Write `eval.md`, `eval.json`, `errors.svg` and `error-time.svg` into this folder
    /// (with `--all`: the results file, e.g. RESULTS.md, its figures in `<name>-figures/`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Every task (reach on the training region and beyond it, with pushes and with a
    /// moving goal; pose with and without pushes; obstacle), each with the planners, into one results
    /// file.
    #[arg(long)]
    all: bool,
}

/// The files of the closed loop, shared by `vocam eval` and `vocam dagger`.
#[derive(Debug, clap::Args)]
pub(crate) struct SetupArgs {
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: PathBuf,
    #[arg(long, default_value = "assets/planner.toml")]
    planner_config: PathBuf,
    #[arg(long, default_value = "assets/controller.toml")]
    controller_config: PathBuf,
    #[arg(long, default_value = "assets/scene.toml")]
    scene: PathBuf,
}

impl SetupArgs {
    pub(crate) fn load(&self) -> anyhow::Result<EvalSetup> {
        EvalSetup::load(
            &self.urdf,
            &self.planner_config,
            &self.controller_config,
            &self.scene,
        )
    }
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub(crate) enum TaskArg {
    Reach,
    Obstacle,
    Pose,
}

impl TaskArg {
    pub(crate) fn kind(self) -> TaskKind {
        match self {
            TaskArg::Reach => TaskKind::Reach,
            TaskArg::Obstacle => TaskKind::Obstacle,
            TaskArg::Pose => TaskKind::Pose,
        }
    }
}

/// The plant steps between plans at `rate_hz` (1 kHz plant), if it divides evenly.
pub fn plan_period_steps(rate_hz: f64) -> anyhow::Result<u64> {
    let steps = 1000.0 / rate_hz;
    anyhow::ensure!(
        rate_hz > 0.0
            && rate_hz.is_finite()
            && (steps - steps.round()).abs() < 1e-9
            && steps >= 1.0,
        "--rate-hz {rate_hz}: the plant steps at 1 kHz, so the rate must divide 1000 (e.g. 5, 10, 50, 100, 500)"
    );
    Ok(steps.round() as u64)
}

/// One evaluation's choices (what `vocam eval` runs once, and `--all` runs per row).
#[derive(Debug, Clone)]
pub struct EvalPlan {
    pub task: TaskKind,
    pub region: GoalRegion,
    pub targets: usize,
    /// The online optimisers' episodes (the expert's, the refined planner's): the first
    /// this many (all when `None`).
    pub expert_targets: Option<usize>,
    /// The fixed cost's weights and the refinement's bound.
    pub tuning: PlannerTuning,
    pub seed: u64,
    pub pushes: bool,
    /// The goal jumps once (reaching).
    pub moving: bool,
    /// The cube glides to a second goal (reaching).
    pub moving_cube: bool,
    pub model: PathBuf,
    pub rate_hz: f64,
    pub seconds: f64,
    pub planners: Vec<PlannerKind>,
    /// The vision planner's network and encoder (`PlannerKind::Vision`).
    pub vision: Option<VisionFiles>,
}

/// The files of the vision planner.
#[derive(Debug, Clone)]
pub struct VisionFiles {
    pub model: PathBuf,
    pub encoder: PathBuf,
    /// The perception process's settings: the visibility below which an embedding is not
    /// valid, and how long a hidden target is remembered.
    pub perception_config: PathBuf,
}

/// The vision planner's camera side, loaded: the encoder and perception's judgement.
pub struct VisionSensorFiles {
    pub encoder: perception::encoder::Encoder,
    pub min_visibility: f32,
    pub remember_hidden_ns: u64,
}

impl VisionSensorFiles {
    /// The vision planner's sensor: the encoder, its estimates judged by `plausibility`.
    pub fn input(&self, plausibility: PlausibilitySettings) -> VisionInput<'_> {
        VisionInput {
            estimator: CubeEstimator::Encoder(&self.encoder),
            min_visibility: self.min_visibility,
            remember_hidden_ns: self.remember_hidden_ns,
            plausibility,
        }
    }

    /// The classical baseline's sensor: the cube of `scene` found by its colour, judged
    /// and remembered as the encoder's sightings are.
    pub fn colour_input(
        &self,
        scene: &SceneConfig,
        plausibility: PlausibilitySettings,
    ) -> VisionInput<'_> {
        let t = &scene.target;
        VisionInput {
            estimator: CubeEstimator::Colour(ColourTarget::new(
                [t.rgba[0], t.rgba[1], t.rgba[2]],
                t.half_size as f32,
            )),
            min_visibility: self.min_visibility,
            remember_hidden_ns: self.remember_hidden_ns,
            plausibility,
        }
    }
}

impl VisionFiles {
    /// The encoder and the perception settings' visibility threshold and memory time.
    pub fn load_sensor(&self) -> anyhow::Result<VisionSensorFiles> {
        let config = perception::config::PerceptionConfig::load(&self.perception_config)?;
        Ok(VisionSensorFiles {
            encoder: perception::encoder::Encoder::load(&self.encoder)?,
            min_visibility: config.frames.min_visibility as f32,
            remember_hidden_ns: config.remember_hidden_ns(),
        })
    }
}

/// Per episode, whether some posture holds its (last) goal with every margin kept
/// (`reachable`), searched on every core.
pub fn reachable_goals(setup: &EvalSetup, episodes: &[Episode]) -> anyhow::Result<Vec<bool>> {
    episodes
        .par_iter()
        .map_init(
            || Reachability::new(setup),
            |search, e| {
                let search = search.as_mut().map_err(|e| anyhow::anyhow!("{e:#}"))?;
                let goal = e.goal_move.as_ref().map_or(&e.goal, |m| &m.goal);
                Ok(search
                    .holding_posture(&setup.robot, goal, &e.start_q, e.seed)
                    .is_some())
            },
        )
        .collect()
}

/// Runs `plan` with a progress bar.
pub fn evaluate(setup: &EvalSetup, plan: &EvalPlan) -> anyhow::Result<EvalReport> {
    let settings = EpisodeSettings {
        seconds: plan.seconds,
        plan_period_steps: plan_period_steps(plan.rate_hz)?,
        ..EpisodeSettings::default()
    };
    let episodes = draw_episodes(
        plan.task,
        plan.region,
        plan.targets,
        plan.seed,
        EpisodeExtras {
            pushes: plan.pushes,
            moving: plan.moving,
            moving_cube: plan.moving_cube,
        },
        &setup.robot,
        &setup.surfaces,
    );
    let episodes_of = |kind: PlannerKind| match (kind, plan.expert_targets) {
        (PlannerKind::Expert | PlannerKind::Refined, Some(n)) => &episodes[..n.min(episodes.len())],
        _ => &episodes[..],
    };
    let bar = ProgressBar::new(
        plan.planners
            .iter()
            .map(|&kind| episodes_of(kind).len() as u64)
            .sum(),
    );
    bar.set_style(
        ProgressStyle::with_template(
            "eval {msg} [{bar:30}] {human_pos}/{human_len} episodes {per_sec} ETA {eta}",
        )
        .expect("constant template")
        .progress_chars("=> "),
    );
    let mut report = EvalReport {
        task: plan.task.name(),
        region: plan.region,
        episodes: episodes.len(),
        expert_targets: plan.expert_targets.filter(|_| {
            plan.planners
                .iter()
                .any(|p| matches!(p, PlannerKind::Expert | PlannerKind::Refined))
        }),
        refinement: plan
            .planners
            .contains(&PlannerKind::Refined)
            .then_some(plan.tuning.refinement),
        via_rule: plan.tuning.via_rule,
        seed: plan.seed,
        pushes: plan.pushes,
        moving: plan.moving,
        moving_cube: plan.moving_cube,
        planner_rate_hz: plan.rate_hz,
        model: plan.model.clone(),
        settings,
        interrupted: false,
        planners: Vec::new(),
        traces: Vec::new(),
        outcomes: Vec::new(),
    };
    let cameras = plan.planners.iter().any(|p| p.uses_camera());
    let sensor = match (&plan.vision, cameras) {
        (Some(files), true) => {
            anyhow::ensure!(
                plan.task == TaskKind::Reach && !plan.moving,
                "the camera planners (vision, colour, encoder-goal) reach the cube the camera sees: --task reach, and --moving-cube rather than --moving (a jumping goal leaves the cube where it was)"
            );
            Some(files.load_sensor()?)
        }
        (None, true) => anyhow::bail!(
            "the camera planners need the vision model, encoder and perception settings"
        ),
        _ => None,
    };
    bar.set_message(format!("{}: which goals can be held", plan.task.name()));
    let reachable = reachable_goals(setup, &episodes)?;
    for &kind in &plan.planners {
        bar.set_message(format!("{} {}", plan.task.name(), kind.name()));
        let (model, vision) = match (kind, &plan.vision, &sensor) {
            (PlannerKind::Vision, Some(files), Some(sensor)) => {
                (&files.model, Some(sensor.input(setup.planner.vision)))
            }
            (PlannerKind::EncoderGoal, _, Some(sensor)) => {
                (&plan.model, Some(sensor.input(setup.planner.vision)))
            }
            (PlannerKind::Colour, _, Some(sensor)) => (
                &plan.model,
                Some(sensor.colour_input(&setup.scene, setup.planner.vision)),
            ),
            _ => (&plan.model, None),
        };
        let episodes = episodes_of(kind);
        let mut outcomes = run_planner(
            setup,
            kind,
            model,
            plan.task,
            plan.tuning,
            episodes,
            &settings,
            vision,
            &bar,
        )?;
        for o in &mut outcomes {
            o.reachable = reachable[o.index];
        }
        report.interrupted |= outcomes.len() < episodes.len();
        report
            .planners
            .push(PlannerFigures::of(kind, plan.task, &outcomes, &settings));
        report
            .traces
            .push(outcomes.iter().map(|o| o.trace.clone()).collect());
        report.outcomes.push(outcomes);
    }
    bar.finish_and_clear();
    Ok(report)
}

impl EvalReport {
    /// Writes `eval.md`, `eval.json`, `errors.svg` and `error-time.svg` into `dir`.
    pub fn write_to(&self, dir: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        realtime::report::write_atomically(&dir.join("eval.md"), self.to_markdown().as_bytes())
            .with_context(|| format!("writing {}", dir.join("eval.md").display()))?;
        realtime::cli::write_json_to(Some(&dir.join("eval.json")), self)?;
        self.plot_errors(&dir.join("errors.svg"))?;
        self.plot_error_against_time(&dir.join("error-time.svg"))
    }
}

/// The rows of `--all`: each task on the training region, reaching beyond it, and
/// reaching with pushes.
fn all_plans(args: &EvalArgs, rate_hz: f64) -> Vec<(&'static str, EvalPlan)> {
    let plan = |task: TaskKind, region, pushes, moving: bool| EvalPlan {
        task,
        region,
        targets: args.targets,
        expert_targets: args.expert_targets,
        tuning: args.tuning(),
        seed: args.seed,
        pushes,
        moving,
        moving_cube: false,
        model: task.default_model(),
        rate_hz,
        seconds: args.seconds,
        planners: args
            .planners
            .iter()
            .copied()
            // The camera planners read the cube, which stays where the first goal was.
            .filter(|&p| !p.uses_camera() || (task == TaskKind::Reach && !moving))
            .collect(),
        vision: Some(VisionFiles {
            model: args.vision_model.clone(),
            encoder: args.encoder.clone(),
            perception_config: args.perception_config.clone(),
        }),
    };
    use GoalRegion::{Training, Wide};
    vec![
        ("reach", plan(TaskKind::Reach, Training, false, false)),
        ("reach-wide", plan(TaskKind::Reach, Wide, false, false)),
        ("reach-pushes", plan(TaskKind::Reach, Training, true, false)),
        ("reach-moving", plan(TaskKind::Reach, Training, false, true)),
        ("pose", plan(TaskKind::Pose, Training, false, false)),
        ("pose-pushes", plan(TaskKind::Pose, Training, true, false)),
        ("obstacle", plan(TaskKind::Obstacle, Training, false, false)),
    ]
}

impl EvalArgs {
    fn tuning(&self) -> PlannerTuning {
        PlannerTuning {
            refinement: Refinement {
                iterations: self.refine_iterations,
                learning_rate: self.refine_learning_rate,
            },
            via_rule: self.via_rule,
            ..PlannerTuning::default()
        }
    }

    pub fn run(self) -> anyhow::Result<()> {
        anyhow::ensure!(self.targets > 0, "--targets must be > 0");
        anyhow::ensure!(
            self.expert_targets != Some(0),
            "--expert-targets must be > 0 (leave the expert out of --planners instead)"
        );
        anyhow::ensure!(
            self.refine_iterations > 0,
            "--refine-iterations must be > 0 (the first evaluates the network's own cost)"
        );
        anyhow::ensure!(
            self.refine_learning_rate.is_finite() && self.refine_learning_rate > 0.0,
            "--refine-learning-rate {} must be > 0",
            self.refine_learning_rate
        );
        anyhow::ensure!(
            self.seconds.is_finite() && self.seconds > 0.0,
            "--seconds {} must be > 0",
            self.seconds
        );
        anyhow::ensure!(!self.planners.is_empty(), "--planners names none");
        realtime::cli::warn_if_debug_build();
        let setup = self.files.load()?;
        let rate_hz = self.rate_hz.unwrap_or(setup.planner.timing.rate_hz);
        // SAFETY: the handler only stores to an atomic.
        unsafe {
            libc::signal(libc::SIGINT, on_sigint as *const () as libc::sighandler_t);
        }
        if self.all {
            let out = self
                .out
                .clone()
                .context("--all writes a results file: give --out (e.g. RESULTS.md)")?;
            anyhow::ensure!(
                self.model.is_none(),
                "--all evaluates models/qpnet-<task>.safetensors: no --model"
            );
            let figures_dir = out.with_extension("").with_file_name(format!(
                "{}-figures",
                out.file_stem()
                    .and_then(|s| s.to_str())
                    .unwrap_or("results")
                    .to_lowercase()
            ));
            let mut reports = Vec::new();
            for (name, plan) in all_plans(&self, rate_hz) {
                let report = evaluate(&setup, &plan)?;
                report.write_to(&figures_dir.join(name))?;
                eprintln!("eval --all: {name} done");
                reports.push((name, report));
            }
            let bound = crate::results::AccelerationBound {
                plans: setup.spec.a_max.iter().copied().fold(0.0, f64::max),
                hold: setup
                    .controller
                    .hold
                    .max_deceleration
                    .iter()
                    .copied()
                    .fold(0.0, f64::max),
                overspeed: setup
                    .controller
                    .hold
                    .overspeed_deceleration
                    .iter()
                    .copied()
                    .fold(0.0, f64::max),
            };
            let text = crate::results::results_markdown(
                &self.command_line(),
                &figures_dir,
                &out,
                &reports,
                bound,
            );
            realtime::report::write_atomically(&out, text.as_bytes())
                .with_context(|| format!("writing {}", out.display()))?;
            println!("{text}");
            return Ok(());
        }
        let task = self.task.kind();
        let model = self.model.clone().unwrap_or_else(|| {
            if setup.planner.task == task {
                setup.planner.model.clone()
            } else {
                task.default_model()
            }
        });
        let plan = EvalPlan {
            task,
            region: self.region,
            targets: self.targets,
            expert_targets: self.expert_targets,
            tuning: self.tuning(),
            seed: self.seed,
            pushes: self.pushes,
            moving: self.moving,
            moving_cube: self.moving_cube,
            model,
            rate_hz,
            seconds: self.seconds,
            planners: self.planners.clone(),
            vision: Some(VisionFiles {
                model: self.vision_model.clone(),
                encoder: self.encoder.clone(),
                perception_config: self.perception_config.clone(),
            }),
        };
        let report = evaluate(&setup, &plan)?;
        println!("{}", report.to_markdown());
        if let Some(dir) = &self.out {
            report.write_to(dir)?;
            eprintln!(
                "eval: wrote {}/eval.md, eval.json, errors.svg, error-time.svg",
                dir.display()
            );
        }
        Ok(())
    }

    /// The command as typed, for the results file.
    fn command_line(&self) -> String {
        format!(
            "vocam eval --all --targets {}{}{}{} --seed {} --planners {} --seconds {}{} --out {}",
            self.targets,
            self.expert_targets
                .map(|n| format!(" --expert-targets {n}"))
                .unwrap_or_default(),
            if self.planners.contains(&PlannerKind::Refined) {
                self.tuning().refinement.arguments()
            } else {
                String::new()
            },
            self.via_rule.arguments(),
            self.seed,
            self.planners
                .iter()
                .map(|p| p.name())
                .collect::<Vec<_>>()
                .join(","),
            self.seconds,
            self.rate_hz
                .map(|r| format!(" --rate-hz {r}"))
                .unwrap_or_default(),
            self.out
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_default()
        )
    }
}
