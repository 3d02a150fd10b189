//! The planner process: [`MpcStep`] on the stack's channels, on its own real-time thread.
//!
//! Threads:
//! - loop: pinned, SCHED_FIFO below the controller, memory locked (as far as the OS grants
//!   it). Each trigger (the rate's clock, a new measurement, or in lockstep the simulated
//!   clock) it takes the newest robot state, target measurement and obstacle description,
//!   or in vision mode the newest image embedding (non-blocking), refuses what is stale, not finite or outside the workspace, plans,
//!   and publishes the plan only if it passed its checks within the budget. It counts
//!   every refusal in atomics and hands one timing sample per plan to the main thread
//!   through a bounded queue it only `try_send`s to; it allocates, locks and formats
//!   nothing. Its body is [`crate::planning_loop::PlanningLoop::step`].
//! - main: records the samples into HdrHistograms and appends them once a second to
//!   `planner.hlog` in the run folder; logs refusals at most once a second per reason,
//!   with their counts; publishes the heartbeat; turns SIGINT/SIGTERM into an orderly
//!   stop; at the end writes `planner-summary.json`.

use std::convert::Infallible;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use realtime::metrics::{log_grown_counts, nonzero_counts};
use realtime::process::prelude::*;
use serde::Serialize;
use shm_schema::prelude::*;

use crate::config::{GoalSource, PlannerConfig};
use crate::mpc::MpcStep;
use crate::planning_loop::{OVER_BUDGET, PlannerLink, PlannerPorts, PlanningLoop};
pub use crate::planning_loop::{PLANNER_METRICS, SKIP_REASONS};
pub use crate::plausibility::IMPLAUSIBLE_REASONS;
use crate::qpnet::{QpNet, QpNetError};
use crate::safety::SOLVE_COUNTS;

#[derive(Debug, Clone)]
pub struct PlannerOptions {
    pub config: PlannerConfig,
    pub names: StackNames,
    /// Plan on the simulated clock of a lockstep plant (every 1/rate of simulated time,
    /// or every new measurement) instead of the wall clock.
    pub lockstep: bool,
    /// The measurements' publication times are another host's clock (see
    /// [`PlanningLoop::with_foreign_clock`]).
    pub foreign_clock: bool,
    /// Stop after this many published plans.
    pub max_plans: Option<u64>,
    /// Folder for the interval log and the summary.
    pub run_dir: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum PlannerProcessError {
    #[error(transparent)]
    Model(#[from] QpNetError),
    #[error(transparent)]
    Mpc(#[from] crate::mpc::MpcError),
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error(transparent)]
    Surfaces(#[from] crate::surfaces::SurfacesError),
    /// The URDF (its errors name the file).
    #[error(transparent)]
    Robot(#[from] Box<robot_model::ModelError>),
    #[error("the model {path} was trained for the {found} task; the settings ask for {expected}")]
    WrongTask {
        path: PathBuf,
        found: &'static str,
        expected: &'static str,
    },
    #[error(
        "the model {path} is a {found} network; the settings' goal_source is {expected}: give `model` a {expected} network"
    )]
    WrongGoalSource {
        path: PathBuf,
        found: &'static str,
        expected: &'static str,
    },
    #[error(transparent)]
    Channel(#[from] ChannelError),
    #[error(transparent)]
    Transfer(#[from] TransferError),
    #[error(transparent)]
    Process(#[from] ProcessError),
}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct PlannerReport {
    pub task: &'static str,
    pub triggers: u64,
    pub plans: u64,
    /// Triggers without a plan, by reason (only reasons that occurred).
    pub skipped: Vec<(&'static str, u64)>,
    /// Vision: embeddings whose estimate the plausibility check refused (the plans went on
    /// to the last accepted goal), by reason (only reasons that occurred).
    pub implausible: Vec<(&'static str, u64)>,
    /// What the plans' QPs did with their Cartesian rows (every counter, 0 too).
    pub cartesian: Vec<(&'static str, u64)>,
    pub budget_ns: u64,
    pub missed_deadlines: MissedDeadlines,
    /// Lockstep vision: plans made without waiting out their frame's embedding.
    pub embedding_waits_timed_out: u64,
    /// Samples lost, transfers survived, real-time refusals, metrics.
    #[serde(flatten)]
    pub totals: ProcessTotals,
}

/// Loads the configured model and builds the planning step.
pub fn load_step(config: &PlannerConfig) -> Result<MpcStep, PlannerProcessError> {
    let robot = robot_model::Model::from_urdf_file(&config.urdf).map_err(Box::new)?;
    let spec = config.qp_spec(&robot)?;
    let mut net = QpNet::load_any_task(&config.model, &spec)?;
    config.hold_weights(&mut net);
    if net.task() != config.task {
        return Err(PlannerProcessError::WrongTask {
            path: config.model.clone(),
            found: net.task().name(),
            expected: config.task.name(),
        });
    }
    let kind = |vision: bool| if vision { "vision" } else { "motion_capture" };
    let model_vision = net.meta.embedding.is_some();
    let config_vision = config.goal_source == GoalSource::Vision;
    if model_vision != config_vision {
        return Err(PlannerProcessError::WrongGoalSource {
            path: config.model.clone(),
            found: kind(model_vision),
            expected: kind(config_vision),
        });
    }
    let surfaces = config.support_surfaces()?;
    Ok(MpcStep::with_safety(
        net,
        spec,
        config.workspace,
        surfaces,
        robot,
        config.safety,
    )?)
}

/// The planner's part of the skeleton's supervision: its heartbeat, its rate-limited
/// refusal lines.
struct PlannerHooks<'a> {
    link: &'a PlannerLink,
    lockstep: bool,
    logged_skips: [u64; SKIP_REASONS.len()],
    logged_implausible: [u64; IMPLAUSIBLE_REASONS.len()],
}

impl LoopHooks<Infallible> for PlannerHooks<'_> {
    fn describe(&mut self, event: &Infallible) -> String {
        match *event {}
    }

    fn beat(&mut self, hb: &mut Heartbeat, grants: Option<&RealtimeGrants>) {
        let link = self.link;
        let published = link.last_published.load(Ordering::Relaxed);
        hb.mode = if published {
            command_mode::TRACK
        } else {
            command_mode::HOLD
        };
        hb.cycles = link.plans.load(Ordering::Relaxed);
        hb.loop_passes = link.passes.load(Ordering::Relaxed);
        hb.overruns = link.skipped[OVER_BUDGET].load(Ordering::Relaxed);
        hb.flags = loop_flags(grants, !published, self.lockstep);
    }

    // Once a second, one line per reason that grew.
    fn each_second(&mut self, say: &mut dyn FnMut(&str)) {
        log_grown_counts(
            "trigger(s) without a plan",
            &SKIP_REASONS,
            &self.link.skipped,
            &mut self.logged_skips,
            say,
        );
        log_grown_counts(
            "embedding(s) refused, last accepted goal held",
            &IMPLAUSIBLE_REASONS,
            &self.link.implausible,
            &mut self.logged_implausible,
            say,
        );
    }
}

/// Runs the planner until `max_plans`, `stop`, or SIGINT/SIGTERM. `log` gets the
/// human-readable lines.
pub fn run(
    options: &PlannerOptions,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<PlannerReport, PlannerProcessError> {
    let step = load_step(&options.config)?;
    let mut process = ProcessBuilder::new("planner", &options.names)
        .run_dir(options.run_dir.as_deref())
        .heartbeat_mode(command_mode::HOLD)
        .create(PLANNER_METRICS, log)?;
    let memory_lock = lock_memory_if(options.config.timing.lock_memory);
    let (link, receivers) = PlannerLink::new();
    let link = &link;
    process.say(&format!(
        "task {}, model {}, {}",
        options.config.task.name(),
        options.config.model.display(),
        match options.config.period_ns() {
            Some(p) => format!("{:.1} Hz", 1e9 / p as f64),
            None => "one plan per new measurement".into(),
        }
    ));
    let mut hooks = PlannerHooks {
        link,
        lockstep: options.lockstep,
        logged_skips: [0; SKIP_REASONS.len()],
        logged_implausible: [0; IMPLAUSIBLE_REASONS.len()],
    };
    std::thread::scope(|s| {
        let thread = "planner-loop";
        let handle = spawn_named(s, thread, move || {
            loop_thread(options, step, memory_lock, link)
        })?;
        let missed =
            process.supervise(thread, handle, &link.shared, &receivers, stop, &mut hooks)??;
        let report = PlannerReport {
            task: options.config.task.name(),
            triggers: link.triggers.load(Ordering::Relaxed),
            plans: link.plans.load(Ordering::Relaxed),
            skipped: nonzero_counts(&SKIP_REASONS, &link.skipped),
            implausible: nonzero_counts(&IMPLAUSIBLE_REASONS, &link.implausible),
            cartesian: SOLVE_COUNTS
                .iter()
                .zip(&link.cartesian)
                .map(|(r, c)| (*r, c.load(Ordering::Relaxed)))
                .collect(),
            budget_ns: options.config.budget_ns(),
            missed_deadlines: missed,
            embedding_waits_timed_out: link.embedding_waits_timed_out.load(Ordering::Relaxed),
            totals: process.totals(&link.shared),
        };
        process.write_summary(&report)?;
        Ok(report)
    })
}

fn loop_thread(
    options: &PlannerOptions,
    step: MpcStep,
    memory_lock: Result<(), String>,
    link: &PlannerLink,
) -> Result<MissedDeadlines, PlannerProcessError> {
    let config = &options.config;
    link.shared
        .prepare_this_thread(config.timing.cpu, config.timing.priority, memory_lock);
    let node = options.names.node()?;
    let ports = PlannerPorts::open_with(
        &node,
        &options.names,
        config.goal_source,
        config.wakes_on_measurements(options.lockstep),
    )?;
    let mut planning = PlanningLoop::new(step, ports, config, options.lockstep);
    if options.foreign_clock {
        planning = planning.with_foreign_clock();
    }
    if options.lockstep && config.goal_source == GoalSource::Vision {
        planning = planning.with_camera_period(config.camera_period_ns()?);
    }
    while !link.shared.stopping() && options.max_plans.is_none_or(|m| planning.published() < m) {
        planning.step(link)?;
    }
    Ok(planning.missed_deadlines())
}
