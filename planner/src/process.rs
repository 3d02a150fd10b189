//! The planner process: [`MpcStep`] on the stack's channels, on its own real-time thread.
//!
//! Threads:
//! - loop: pinned, SCHED_FIFO below the controller, memory locked (as far as the OS grants
//!   it). Each trigger (the rate's clock, a new measurement, or in lockstep the simulated
//!   clock) it takes the newest robot state, target measurement and obstacle description
//!   (non-blocking), refuses what is stale, not finite or outside the workspace, plans,
//!   and publishes the plan only if it passed its checks within the budget. It counts
//!   every refusal in atomics and hands one timing sample per plan to the main thread
//!   through a bounded queue it only `try_send`s to; it allocates, locks and formats
//!   nothing.
//! - main: records the samples into HdrHistograms and appends them once a second to
//!   `planner.hlog` in the run folder; logs refusals at most once a second per reason,
//!   with their counts; publishes the heartbeat; turns SIGINT/SIGTERM into an orderly
//!   stop; at the end writes `planner-summary.json`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, sync_channel};
use std::time::Duration;

use nalgebra::{Matrix3, Quaternion, UnitQuaternion};
use realtime::clock::{monotonic_ns, sleep_ns};
use realtime::events::{EventFile, event_log_name};
use realtime::metrics::MetricsLog;
use realtime::setup::{RealtimeGrants, lock_memory, prepare_loop_thread};
use realtime::{CycleTimer, MissedDeadlines, Percentiles};
use serde::Serialize;
use shm_schema::messages::{
    Heartbeat, ObstacleDescription, Plan, RobotState, TargetMeasurement, command_mode,
    heartbeat_flags,
};
use shm_schema::{Channel, ChannelError, StackNames, open_channel};

use crate::config::PlannerConfig;
use crate::goal::{Goal, Sphere, TaskKind};
use crate::mpc::{MpcStep, Refusal};
use crate::qp::QpSpec;
use crate::qpnet::{QpNet, QpNetError};

/// The planner's timing metrics (ns), in the order of a sample.
pub const PLANNER_METRICS: [&str; 5] = [
    // QPNet inference.
    "network",
    // The QP solve.
    "qp",
    // From the trigger to the plan ready (receive, checks, network, QP, plan checks).
    "compute",
    // From the goal measurement's publication to the plan's.
    "measurement_to_plan",
    // Age of the robot state planned from, at the trigger.
    "state_age",
];
type Sample = [u64; PLANNER_METRICS.len()];

/// Why a trigger published no plan; one counter each.
pub const SKIP_REASONS: [&str; 13] = [
    "no robot state yet",
    "no goal measurement yet",
    "no obstacle description yet",
    "robot state too old",
    "goal measurement too old",
    "robot state not finite",
    "goal not finite",
    "goal too close to the base axis",
    "goal beyond the arm's reach",
    "goal too low",
    "QP not solved or plan failed its checks",
    "over the compute budget",
    "plan would enter the obstacle",
];
const NO_STATE: usize = 0;
const NO_GOAL: usize = 1;
const NO_OBSTACLE: usize = 2;
const STALE_STATE: usize = 3;
const STALE_GOAL: usize = 4;
const STATE_NOT_FINITE: usize = 5;
const GOAL_NOT_FINITE: usize = 6;
const SOLVE_OR_CHECK: usize = 10;
const OVER_BUDGET: usize = 11;
const ENTERS_OBSTACLE: usize = 12;

fn reason_index(refusal: &Refusal) -> usize {
    match refusal {
        Refusal::StateNotFinite => STATE_NOT_FINITE,
        Refusal::GoalNotFinite => GOAL_NOT_FINITE,
        Refusal::GoalOutsideWorkspace(why) => match *why {
            crate::config::TOO_CLOSE => 7,
            crate::config::BEYOND_REACH => 8,
            _ => 9,
        },
        Refusal::SolveFailed | Refusal::PlanCheckFailed(_) => SOLVE_OR_CHECK,
        Refusal::PlanEntersObstacle => ENTERS_OBSTACLE,
    }
}

#[derive(Debug, Clone)]
pub struct PlannerOptions {
    pub config: PlannerConfig,
    pub names: StackNames,
    /// Plan on the simulated clock of a lockstep plant (every 1/rate of simulated time,
    /// or every new measurement) instead of the wall clock.
    pub lockstep: bool,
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
    #[error(transparent)]
    Channel(#[from] ChannelError),
    #[error("{what} on '{channel}' failed: {detail}")]
    Transfer {
        what: &'static str,
        channel: &'static str,
        detail: String,
    },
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
    pub budget_ns: u64,
    pub missed_deadlines: MissedDeadlines,
    pub dropped_samples: u64,
    pub realtime_refusals: Vec<String>,
    pub metrics_ns: Vec<(&'static str, Percentiles)>,
}

struct Shared {
    stop: AtomicBool,
    triggers: AtomicU64,
    plans: AtomicU64,
    missed: AtomicU64,
    last_published: AtomicBool,
    dropped_samples: AtomicU64,
    skipped: [AtomicU64; SKIP_REASONS.len()],
}

const THREAD_STACK: usize = 8 << 20;

/// A placeholder to build the plan buffer from before the first state.
const EMPTY_STATE: RobotState = RobotState {
    seq: 0,
    sim_time_ns: 0,
    publish_time_ns: 0,
    q: [0.0; 7],
    v: [0.0; 7],
    tau_measured: [0.0; 7],
    tau_applied: [0.0; 7],
    last_command_seq: 0,
    rejected_commands: 0,
    status: 0,
    _reserved: 0,
};

fn transfer(
    what: &'static str,
    channel: &'static str,
    e: impl std::fmt::Debug,
) -> PlannerProcessError {
    PlannerProcessError::Transfer {
        what,
        channel,
        detail: format!("{e:?}"),
    }
}

/// Loads the configured model and builds the planning step.
pub fn load_step(config: &PlannerConfig) -> Result<MpcStep, PlannerProcessError> {
    let spec = QpSpec::default();
    let net = QpNet::load_any_task(&config.model, &spec)?;
    if net.task() != config.task {
        return Err(PlannerProcessError::WrongTask {
            path: config.model.clone(),
            found: net.task().name(),
            expected: config.task.name(),
        });
    }
    let robot = robot_model::Model::from_urdf_file(&config.urdf).map_err(|source| {
        PlannerProcessError::Robot {
            path: config.urdf.clone(),
            source: Box::new(source),
        }
    })?;
    Ok(MpcStep::new(net, spec, config.workspace, robot)?)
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
    let memory_lock = if options.config.timing.lock_memory {
        lock_memory()
    } else {
        Err("not asked for (loop.lock_memory = false)".into())
    };
    let node = options.names.node()?;
    let heartbeat =
        open_channel::<Heartbeat>(&node, &options.names, Channel::Heartbeat)?.publisher()?;
    let shared = Shared {
        stop: AtomicBool::new(false),
        triggers: AtomicU64::new(0),
        plans: AtomicU64::new(0),
        missed: AtomicU64::new(0),
        last_published: AtomicBool::new(false),
        dropped_samples: AtomicU64::new(0),
        skipped: std::array::from_fn(|_| AtomicU64::new(0)),
    };
    let (grants_tx, grants_rx) = sync_channel::<RealtimeGrants>(1);
    let (sample_tx, sample_rx) = sync_channel::<Sample>(8192);
    let shared = &shared;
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
            .spawn_scoped(s, move || {
                loop_thread(options, step, memory_lock, shared, grants_tx, sample_tx)
            })
            .map_err(PlannerProcessError::Spawn)?;
        let mut grants: Option<RealtimeGrants> = None;
        let mut hb = Heartbeat {
            seq: 0,
            publish_time_ns: 0,
            pid: std::process::id(),
            mode: command_mode::HOLD,
            cycles: 0,
            overruns: 0,
            flags: 0,
            _reserved: 0,
            process: Heartbeat::encode_process_name("planner"),
        };
        let mut logged = [0u64; SKIP_REASONS.len()];
        let mut next_second = 0;
        let housekeeping = |grants: &mut Option<RealtimeGrants>,
                            metrics: &mut MetricsLog<5>,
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
        };
        // Rate-limited: once a second, one line per reason that grew.
        let report_skips = |logged: &mut [u64; SKIP_REASONS.len()], log: &mut dyn FnMut(&str)| {
            for (k, reason) in SKIP_REASONS.iter().enumerate() {
                let now = shared.skipped[k].load(Ordering::Relaxed);
                if now > logged[k] {
                    log(&format!(
                        "{} trigger(s) without a plan: {reason} ({now} in all)",
                        now - logged[k]
                    ));
                    logged[k] = now;
                }
            }
        };
        while !handle.is_finished() {
            housekeeping(&mut grants, &mut metrics, log);
            let now = monotonic_ns();
            if now >= next_second {
                if next_second > 0 {
                    metrics.write_interval()?;
                    report_skips(&mut logged, log);
                }
                let published = shared.last_published.load(Ordering::Relaxed);
                hb.seq += 1;
                hb.publish_time_ns = now;
                hb.mode = if published {
                    command_mode::TRACK
                } else {
                    command_mode::HOLD
                };
                hb.cycles = shared.plans.load(Ordering::Relaxed);
                hb.overruns = shared.skipped[OVER_BUDGET].load(Ordering::Relaxed);
                hb.flags = grants.as_ref().map_or(0, |g| {
                    heartbeat_flags::realtime_refusals(
                        g.fifo.is_some(),
                        g.pinning.is_some(),
                        g.memory_lock.is_some(),
                    )
                }) | if published {
                    0
                } else {
                    heartbeat_flags::DEGRADED
                };
                heartbeat
                    .send_copy(hb)
                    .map_err(|e| transfer("send", "heartbeat", e))?;
                next_second = now + 1_000_000_000;
            }
            if stop.load(Ordering::Relaxed) || node.wait(Duration::from_millis(10)).is_err() {
                shared.stop.store(true, Ordering::Relaxed);
            }
        }
        shared.stop.store(true, Ordering::Relaxed);
        let missed = handle.join().map_err(|_| PlannerProcessError::Panicked)??;
        housekeeping(&mut grants, &mut metrics, log);
        report_skips(&mut logged, log);
        metrics.write_interval()?;
        let report = PlannerReport {
            task: options.config.task.name(),
            triggers: shared.triggers.load(Ordering::Relaxed),
            plans: shared.plans.load(Ordering::Relaxed),
            skipped: SKIP_REASONS
                .iter()
                .zip(&shared.skipped)
                .map(|(r, c)| (*r, c.load(Ordering::Relaxed)))
                .filter(|(_, c)| *c > 0)
                .collect(),
            budget_ns: options.config.budget_ns(),
            missed_deadlines: missed,
            dropped_samples: shared.dropped_samples.load(Ordering::Relaxed),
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

/// The goal of `task` from the newest measurements, or the reason there is none.
/// Allocation-free.
fn goal_from(
    task: TaskKind,
    target: &TargetMeasurement,
    obstacles: Option<&ObstacleDescription>,
    pose_offset: &Matrix3<f64>,
) -> Result<Goal, usize> {
    match task {
        TaskKind::Reach => Ok(Goal::reach(target.position)),
        TaskKind::Pose => {
            let [w, x, y, z] = target.orientation_wxyz;
            let q = Quaternion::new(w, x, y, z);
            if !(q.norm() > 1e-6 && q.norm().is_finite()) {
                return Err(GOAL_NOT_FINITE);
            }
            let rotation = UnitQuaternion::from_quaternion(q).to_rotation_matrix();
            Ok(Goal::pose(target.position, rotation.matrix() * pose_offset))
        }
        TaskKind::Obstacle => {
            let o = obstacles.filter(|o| o.count > 0).ok_or(NO_OBSTACLE)?;
            // The network knows one sphere: the first obstacle, its largest semi-axis.
            let radius = o.semi_axes[0].iter().copied().fold(0.0, f64::max);
            Ok(Goal::avoiding(
                target.position,
                Sphere {
                    centre: o.centers[0],
                    radius,
                },
            ))
        }
    }
}

fn loop_thread(
    options: &PlannerOptions,
    mut step: MpcStep,
    memory_lock: Result<(), String>,
    shared: &Shared,
    grants_out: SyncSender<RealtimeGrants>,
    samples: SyncSender<Sample>,
) -> Result<MissedDeadlines, PlannerProcessError> {
    let config = &options.config;
    let grants = prepare_loop_thread(config.timing.cpu, config.timing.priority, memory_lock);
    let _ = grants_out.try_send(grants);
    let names = &options.names;
    let node = names.node()?;
    let states = open_channel::<RobotState>(&node, names, Channel::RobotState)?.subscriber()?;
    let targets = open_channel::<TargetMeasurement>(&node, names, Channel::Target)?.subscriber()?;
    let obstacle_sub =
        open_channel::<ObstacleDescription>(&node, names, Channel::Obstacles)?.subscriber()?;
    let plans = open_channel::<Plan>(&node, names, Channel::Plan)?.publisher()?;
    let pose_offset = robot_model::Pose::from_xyz_rpy([0.0; 3], config.pose.offset_rpy).rotation;
    let budget_ns = config.budget_ns();
    let max_state_age = (config.limits.max_state_age_ms * 1e6) as u64;
    let max_goal_age = (config.limits.max_measurement_age_ms * 1e6) as u64;
    let period = config.period_ns();
    let mut timer = period.filter(|_| !options.lockstep).map(CycleTimer::new);
    let mut missed = MissedDeadlines::default();
    let (mut state, mut target, mut obstacles) = (None, None, None);
    let mut last_target_seq = None;
    let mut next_sim_ns = None;
    let mut plan = Plan::from_accelerations(0, &EMPTY_STATE, 0.05, &[], 0);
    let mut published = 0u64;
    let skip = |k: usize| {
        shared.skipped[k].fetch_add(1, Ordering::Relaxed);
        shared.last_published.store(false, Ordering::Relaxed);
    };
    let receive = |state: &mut Option<RobotState>,
                   target: &mut Option<TargetMeasurement>,
                   obstacles: &mut Option<ObstacleDescription>|
     -> Result<(), PlannerProcessError> {
        while let Some(s) = states
            .receive()
            .map_err(|e| transfer("receive", "robot_state", e))?
        {
            *state = Some(*s.payload());
        }
        while let Some(t) = targets
            .receive()
            .map_err(|e| transfer("receive", "target", e))?
        {
            *target = Some(*t.payload());
        }
        while let Some(o) = obstacle_sub
            .receive()
            .map_err(|e| transfer("receive", "obstacles", e))?
        {
            *obstacles = Some(*o.payload());
        }
        Ok(())
    };
    loop {
        if shared.stop.load(Ordering::Relaxed) || options.max_plans.is_some_and(|m| published >= m)
        {
            break;
        }
        // Wait for the trigger.
        let triggered = if let Some(timer) = &mut timer {
            let wake = timer.wait();
            missed.record(&wake);
            shared.missed.store(missed.total, Ordering::Relaxed);
            receive(&mut state, &mut target, &mut obstacles)?;
            true
        } else {
            // A new measurement, or (lockstep with a rate) the simulated clock passing the
            // next planning instant; polled without spinning (two cores).
            receive(&mut state, &mut target, &mut obstacles)?;
            let due = match (period, options.lockstep) {
                (Some(p), true) => state.is_some_and(|s: RobotState| {
                    let next = *next_sim_ns.get_or_insert(s.sim_time_ns);
                    if s.sim_time_ns >= next {
                        next_sim_ns = Some(next + p);
                        true
                    } else {
                        false
                    }
                }),
                _ => target.is_some_and(|t: TargetMeasurement| Some(t.seq) != last_target_seq),
            };
            if !due {
                sleep_ns(20_000);
            }
            due
        };
        if !triggered {
            continue;
        }
        let started = monotonic_ns();
        shared.triggers.fetch_add(1, Ordering::Relaxed);
        let Some(s) = state else {
            skip(NO_STATE);
            continue;
        };
        let Some(t) = target else {
            skip(NO_GOAL);
            continue;
        };
        last_target_seq = Some(t.seq);
        let state_age = started.saturating_sub(s.publish_time_ns);
        if state_age > max_state_age {
            skip(STALE_STATE);
            continue;
        }
        if started.saturating_sub(t.publish_time_ns) > max_goal_age {
            skip(STALE_GOAL);
            continue;
        }
        let goal = match goal_from(config.task, &t, obstacles.as_ref(), &pose_offset) {
            Ok(g) => g,
            Err(k) => {
                skip(k);
                continue;
            }
        };
        let timing = match step.plan(&s, &goal, &mut plan, &mut monotonic_ns) {
            Ok(timing) => timing,
            Err(refusal) => {
                skip(reason_index(&refusal));
                continue;
            }
        };
        let ready = monotonic_ns();
        if ready - started > budget_ns {
            skip(OVER_BUDGET);
            continue;
        }
        published += 1;
        plan.seq = published;
        plan.measurement_time_ns = t.publish_time_ns;
        plan.network_ns = timing.network_ns;
        plan.qp_ns = timing.qp_ns;
        plan.publish_time_ns = monotonic_ns();
        plans
            .send_copy(plan)
            .map_err(|e| transfer("send", "plan", e))?;
        shared.plans.store(published, Ordering::Relaxed);
        shared.last_published.store(true, Ordering::Relaxed);
        let sample: Sample = [
            timing.network_ns,
            timing.qp_ns,
            ready - started,
            plan.publish_time_ns.saturating_sub(t.publish_time_ns),
            state_age.max(1),
        ];
        if samples.try_send(sample).is_err() {
            shared.dropped_samples.fetch_add(1, Ordering::Relaxed);
        }
    }
    Ok(missed)
}
