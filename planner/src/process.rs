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

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use realtime::clock::monotonic_ns;
use realtime::events::{EventFile, event_log_name};
use realtime::metrics::{MetricsLog, log_grown_counts, nonzero_counts};
use realtime::process::{HeartbeatPort, lock_memory_if, loop_flags};
use realtime::setup::{RealtimeGrants, prepare_loop_thread};
use realtime::{MissedDeadlines, Percentiles};
use serde::Serialize;
use shm_schema::messages::command_mode;
use shm_schema::transfer::survived_line;
use shm_schema::{ChannelError, StackNames, TransferError};

use crate::config::{GoalSource, PlannerConfig};
use crate::mpc::MpcStep;
use crate::planning_loop::{
    OVER_BUDGET, PlannerLink, PlannerPorts, PlannerReceivers, PlanningLoop,
};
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
    #[error("robot description {path}: {source}")]
    Robot {
        path: PathBuf,
        #[source]
        source: Box<robot_model::ModelError>,
    },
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
    Metrics(#[from] realtime::metrics::MetricsLogError),
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot start the planning thread: {0}")]
    Spawn(std::io::Error),
    #[error("the planning thread panicked")]
    Panicked,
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
    pub dropped_samples: u64,
    /// Lockstep vision: plans made without waiting out their frame's embedding.
    pub embedding_waits_timed_out: u64,
    /// Failed iceoryx2 transfers the process survived (the loop's and the heartbeat's).
    pub transfer_errors: u64,
    pub realtime_refusals: Vec<String>,
    pub metrics_ns: Vec<(&'static str, Percentiles)>,
}

const THREAD_STACK: usize = 8 << 20;

/// Loads the configured model and builds the planning step.
pub fn load_step(config: &PlannerConfig) -> Result<MpcStep, PlannerProcessError> {
    let robot = robot_model::Model::from_urdf_file(&config.urdf).map_err(|source| {
        PlannerProcessError::Robot {
            path: config.urdf.clone(),
            source: Box::new(source),
        }
    })?;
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

/// Runs the planner until `max_plans`, `stop`, or SIGINT/SIGTERM. `log` gets the
/// human-readable lines.
pub fn run(
    options: &PlannerOptions,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<PlannerReport, PlannerProcessError> {
    let step = load_step(&options.config)?;
    let file = |name: &str| options.run_dir.as_ref().map(|dir| dir.join(name));
    // Every event line goes to the process's log and to its event file.
    let mut events =
        EventFile::create(options.run_dir.as_deref(), "planner").map_err(|source| {
            PlannerProcessError::Write {
                path: file(&event_log_name("planner")).unwrap_or_default(),
                source,
            }
        })?;
    let outer_log = log;
    let log = &mut |line: &str| {
        outer_log(line);
        events.say(line);
    };
    let mut metrics = MetricsLog::create(
        file("planner.hlog").as_deref(),
        PLANNER_METRICS,
        &format!("planner pid {}", std::process::id()),
    )?;
    let memory_lock = lock_memory_if(options.config.timing.lock_memory);
    let node = options.names.node()?;
    let mut heartbeat = HeartbeatPort::open(
        &node,
        &options.names,
        "planner",
        command_mode::HOLD,
        1_000_000_000,
    )?;
    let (
        link,
        PlannerReceivers {
            grants: grants_rx,
            samples: sample_rx,
            transfer_failures,
        },
    ) = PlannerLink::new();
    let link = &link;
    log(&format!(
        "task {}, model {}, {}",
        options.config.task.name(),
        options.config.model.display(),
        match options.config.period_ns() {
            Some(p) => format!("{:.1} Hz", 1e9 / p as f64),
            None => "one plan per new measurement".into(),
        }
    ));

    std::thread::scope(|s| {
        let handle = std::thread::Builder::new()
            .name("planner-loop".into())
            .stack_size(THREAD_STACK)
            .spawn_scoped(s, move || loop_thread(options, step, memory_lock, link))
            .map_err(PlannerProcessError::Spawn)?;
        let mut grants: Option<RealtimeGrants> = None;
        let mut logged = [0u64; SKIP_REASONS.len() + IMPLAUSIBLE_REASONS.len()];
        let mut first_beat = true;
        let housekeeping = |grants: &mut Option<RealtimeGrants>,
                            metrics: &mut MetricsLog<{ PLANNER_METRICS.len() }>,
                            log: &mut dyn FnMut(&str)| {
            if let Ok(g) = grants_rx.try_recv() {
                for line in g.start_up_lines() {
                    log(&line);
                }
                *grants = Some(g);
            }
            while let Ok(sample) = sample_rx.try_recv() {
                metrics.record(&sample);
            }
            while let Ok((e, _)) = transfer_failures.try_recv() {
                log(&survived_line(&e));
            }
        };
        // Rate-limited: once a second, one line per reason that grew.
        let report_skips = |logged: &mut [u64; SKIP_REASONS.len() + IMPLAUSIBLE_REASONS.len()],
                            log: &mut dyn FnMut(&str)| {
            let (skips, implausible) = logged.split_at_mut(SKIP_REASONS.len());
            log_grown_counts(
                "trigger(s) without a plan",
                &SKIP_REASONS,
                &link.skipped,
                skips,
                log,
            );
            log_grown_counts(
                "embedding(s) refused, last accepted goal held",
                &IMPLAUSIBLE_REASONS,
                &link.implausible,
                implausible,
                log,
            );
        };
        while !handle.is_finished() {
            housekeeping(&mut grants, &mut metrics, log);
            let now = monotonic_ns();
            if heartbeat.due(now) {
                if !first_beat {
                    metrics.write_interval()?;
                    report_skips(&mut logged, log);
                }
                first_beat = false;
                let published = link.last_published.load(Ordering::Relaxed);
                let failed = heartbeat.send(now, |hb| {
                    hb.mode = if published {
                        command_mode::TRACK
                    } else {
                        command_mode::HOLD
                    };
                    hb.cycles = link.plans.load(Ordering::Relaxed);
                    hb.loop_passes = link.passes.load(Ordering::Relaxed);
                    hb.overruns = link.skipped[OVER_BUDGET].load(Ordering::Relaxed);
                    hb.flags = loop_flags(grants.as_ref(), !published, options.lockstep);
                });
                if let Some(line) = failed {
                    log(&line);
                }
            }
            if stop.load(Ordering::Relaxed) || node.wait(Duration::from_millis(10)).is_err() {
                link.stop.store(true, Ordering::Relaxed);
            }
        }
        link.stop.store(true, Ordering::Relaxed);
        let missed = handle.join().map_err(|_| PlannerProcessError::Panicked)??;
        housekeeping(&mut grants, &mut metrics, log);
        report_skips(&mut logged, log);
        metrics.write_interval()?;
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
            dropped_samples: link.dropped_samples.load(Ordering::Relaxed),
            embedding_waits_timed_out: link.embedding_waits_timed_out.load(Ordering::Relaxed),
            transfer_errors: link.transfers.total() + heartbeat.errors(),
            realtime_refusals: grants.map(|g| g.refusals()).unwrap_or_default(),
            metrics_ns: metrics.summary(),
        };
        if let Some(path) = file("planner-summary.json") {
            realtime::report::write_json(&path, &report)
                .map_err(|source| PlannerProcessError::Write { path, source })?;
        }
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
    link.started(prepare_loop_thread(
        config.timing.cpu,
        config.timing.priority,
        memory_lock,
    ));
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
    while !link.stop.load(Ordering::Relaxed)
        && options.max_plans.is_none_or(|m| planning.published() < m)
    {
        planning.step(link)?;
    }
    Ok(planning.missed_deadlines())
}
