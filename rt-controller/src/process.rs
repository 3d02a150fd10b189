//! The rt-controller process: the [`Controller`] on 1 kHz absolute deadlines (or in
//! lockstep with the plant), on its own real-time thread, connected to the stack.
//!
//! Threads:
//! - loop: pinned, SCHED_FIFO, memory locked, stack pre-faulted (each as far as the OS
//!   grants it). Per cycle: sleep to the deadline, take the freshest state and plan
//!   (non-blocking), run the controller, send the command, hand a timing sample and any
//!   event to the main thread through bounded queues it only `try_send`s to. It allocates,
//!   locks, blocks and formats nothing.
//! - main: records the samples into HdrHistograms and appends them once a second to
//!   `rt-controller.hlog` in the run folder, logs events (stderr and
//!   `rt-controller-events.log`), publishes the heartbeat (mode, real-time refusals), and
//!   turns SIGINT/SIGTERM into an orderly stop; at the end writes
//!   `rt-controller-summary.json`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::time::Duration;

use realtime::clock::{monotonic_ns, sleep_ns};
use realtime::events::{EventFile, event_log_name};
use realtime::metrics::{MetricsLog, NO_VALUE};
use realtime::setup::{RealtimeGrants, lock_memory, prepare_loop_thread};
use realtime::{CycleTimer, MissedDeadlines, Percentiles};
use serde::Serialize;
use shm_schema::messages::{
    Heartbeat, Plan, RobotState, TorqueCommand, command_mode, heartbeat_flags,
};
use shm_schema::{Channel, ChannelError, StackNames, open_channel};

use crate::config::ControllerConfig;
use crate::controller::{Controller, ControllerEvent, Counters, Mode, Reason};

/// The controller's timing metrics (ns), in the order of a sample.
pub const CONTROLLER_METRICS: [&str; 5] = [
    // How late after its deadline a cycle started.
    "wake_latency",
    // Time between the starts of consecutive cycles.
    "cycle_period",
    // Receive, control law, send.
    "cycle_compute",
    // Age of the robot state used, from its publication to the cycle's start.
    "state_age",
    // Age of a new plan when the controller first takes it (publication to cycle start).
    "plan_age",
];
type Sample = [u64; CONTROLLER_METRICS.len()];

#[derive(Debug, Clone)]
pub struct ControllerOptions {
    pub urdf: PathBuf,
    pub config: ControllerConfig,
    pub names: StackNames,
    /// Run one cycle per new robot state instead of on the clock (with a lockstep plant).
    pub lockstep: bool,
    /// Stop after this many cycles.
    pub max_cycles: Option<u64>,
    /// Folder for the interval log, the event log and the summary.
    pub run_dir: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum ControllerProcessError {
    #[error("robot description {path}: {source}")]
    Robot {
        path: PathBuf,
        #[source]
        source: Box<robot_model::ModelError>,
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
    #[error("cannot start the loop thread: {0}")]
    Spawn(std::io::Error),
    #[error("the loop thread panicked")]
    Panicked,
}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct ControllerReport {
    pub cycles: u64,
    pub commands: u64,
    pub rejected_plans: u64,
    pub rejected_states: u64,
    pub mode_changes: u64,
    pub final_mode: &'static str,
    pub missed_deadlines: MissedDeadlines,
    pub dropped_samples: u64,
    pub dropped_events: u64,
    pub realtime_refusals: Vec<String>,
    pub metrics_ns: Vec<(&'static str, Percentiles)>,
}

struct Shared {
    stop: AtomicBool,
    cycles: AtomicU64,
    missed: AtomicU64,
    mode: AtomicU32,
    dropped_samples: AtomicU64,
    dropped_events: AtomicU64,
}

enum LoopMessage {
    Started(RealtimeGrants),
    /// An event and when it happened (monotonic ns).
    Event(ControllerEvent, u64),
}

const THREAD_STACK: usize = 8 << 20;

fn transfer(
    what: &'static str,
    channel: &'static str,
    e: impl std::fmt::Debug,
) -> ControllerProcessError {
    ControllerProcessError::Transfer {
        what,
        channel,
        detail: format!("{e:?}"),
    }
}

fn mode_name(mode: Mode) -> &'static str {
    match mode {
        Mode::Track => "track",
        Mode::Hold => "hold",
        Mode::StaleStateHold => "stale-state hold",
    }
}

fn mode_of(value: u32) -> Mode {
    match value {
        command_mode::TRACK => Mode::Track,
        command_mode::STALE_STATE_HOLD => Mode::StaleStateHold,
        _ => Mode::Hold,
    }
}

/// The log line of an event.
pub fn describe(event: &ControllerEvent) -> String {
    match event {
        ControllerEvent::ModeChanged {
            cycle,
            from,
            to,
            why,
        } => format!(
            "cycle {cycle}: {} -> {} ({why})",
            mode_name(*from),
            mode_name(*to)
        ),
        ControllerEvent::PlantRestarted {
            cycle,
            from_seq,
            to_seq,
        } => format!(
            "cycle {cycle}: the plant restarted (robot state {to_seq} after {from_seq}): starting afresh in the hold, without the old plan and without blending from the old posture's torque"
        ),
        ControllerEvent::PlanRejected {
            cycle,
            plan_seq,
            why: Reason::PlanAheadOfState,
        } => format!(
            "cycle {cycle}: dropped plan {plan_seq}: {}; holding until a plan from the current states",
            Reason::PlanAheadOfState
        ),
        ControllerEvent::PlanRejected {
            cycle,
            plan_seq,
            why,
        } => format!(
            "cycle {cycle}: rejecting plans from plan {plan_seq} on ({why}); the last good plan or the hold goes on"
        ),
        ControllerEvent::StateRejected {
            cycle,
            state_seq,
            why,
        } => format!(
            "cycle {cycle}: rejecting robot states from state {state_seq} on ({why}); the last good state is used"
        ),
    }
}

/// Runs the controller until `max_cycles`, `stop`, or SIGINT/SIGTERM. `log` gets the
/// human-readable lines (start-up warnings, events).
pub fn run(
    options: &ControllerOptions,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<ControllerReport, ControllerProcessError> {
    let model = robot_model::Model::from_urdf_file(&options.urdf).map_err(|source| {
        ControllerProcessError::Robot {
            path: options.urdf.clone(),
            source: Box::new(source),
        }
    })?;
    let file = |name: &str| options.run_dir.as_ref().map(|dir| dir.join(name));
    let mut metrics = MetricsLog::create(
        file("rt-controller.hlog").as_deref(),
        CONTROLLER_METRICS,
        &format!("rt-controller pid {}", std::process::id()),
    )?;
    let events_file =
        EventFile::create(options.run_dir.as_deref(), "rt-controller").map_err(|source| {
            ControllerProcessError::Write {
                path: options
                    .run_dir
                    .clone()
                    .unwrap_or_default()
                    .join(event_log_name("rt-controller")),
                source,
            }
        })?;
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
        cycles: AtomicU64::new(0),
        missed: AtomicU64::new(0),
        mode: AtomicU32::new(command_mode::HOLD),
        dropped_samples: AtomicU64::new(0),
        dropped_events: AtomicU64::new(0),
    };
    let (message_tx, message_rx) = sync_channel::<LoopMessage>(256);
    let (sample_tx, sample_rx) = sync_channel::<Sample>(8192);
    let shared = &shared;
    let controller = Controller::new(model, options.config.clone());

    std::thread::scope(|s| {
        let handle = std::thread::Builder::new()
            .name("rt-loop".into())
            .stack_size(THREAD_STACK)
            .spawn_scoped(s, move || {
                loop_thread(
                    options,
                    controller,
                    memory_lock,
                    shared,
                    message_tx,
                    sample_tx,
                )
            })
            .map_err(ControllerProcessError::Spawn)?;

        let mut grants = None;
        let mut hb = Heartbeat {
            seq: 0,
            publish_time_ns: 0,
            pid: std::process::id(),
            mode: command_mode::HOLD,
            cycles: 0,
            overruns: 0,
            flags: 0,
            _reserved: 0,
            process: Heartbeat::encode_process_name("rt-controller"),
        };
        let mut next_heartbeat = 0;
        let mut events_file = events_file;
        // Every event line goes to the process's log and to its event file, stamped when
        // it happened (loop events) or now.
        let mut say = |at_ns: Option<u64>, line: &str, events_file: &mut EventFile| {
            log(line);
            events_file.say_at(at_ns.unwrap_or_else(monotonic_ns), line);
        };
        let housekeeping = |grants: &mut Option<RealtimeGrants>,
                            metrics: &mut MetricsLog<5>,
                            say: &mut dyn FnMut(Option<u64>, &str)| {
            drain(&message_rx, grants, say);
            while let Ok(sample) = sample_rx.try_recv() {
                metrics.record(&sample);
            }
        };
        // Missed deadlines, once a second when there were any, for the run's timeline.
        let mut missed_logged = 0;
        while !handle.is_finished() {
            housekeeping(&mut grants, &mut metrics, &mut |at, line| {
                say(at, line, &mut events_file)
            });
            if metrics.interval_due(Duration::from_secs(1)) {
                metrics.write_interval()?;
                let missed = shared.missed.load(Ordering::Relaxed);
                if missed > missed_logged {
                    let line = format!(
                        "{} missed deadline(s) in the last second ({missed} in all)",
                        missed - missed_logged
                    );
                    say(None, &line, &mut events_file);
                    missed_logged = missed;
                }
            }
            let now = monotonic_ns();
            if now >= next_heartbeat {
                let mode = mode_of(shared.mode.load(Ordering::Relaxed));
                hb.seq += 1;
                hb.publish_time_ns = now;
                hb.mode = mode.command_mode();
                hb.cycles = shared.cycles.load(Ordering::Relaxed);
                hb.overruns = shared.missed.load(Ordering::Relaxed);
                hb.flags = grants.as_ref().map_or(0, |g| {
                    heartbeat_flags::realtime_refusals(
                        g.fifo.is_some(),
                        g.pinning.is_some(),
                        g.memory_lock.is_some(),
                    )
                }) | if mode == Mode::Track {
                    0
                } else {
                    heartbeat_flags::DEGRADED
                };
                heartbeat
                    .send_copy(hb)
                    .map_err(|e| transfer("send", "heartbeat", e))?;
                next_heartbeat = now + 1_000_000_000;
            }
            if stop.load(Ordering::Relaxed) || node.wait(Duration::from_millis(10)).is_err() {
                shared.stop.store(true, Ordering::Relaxed);
            }
        }
        shared.stop.store(true, Ordering::Relaxed);
        let (counters, missed, final_mode) = handle
            .join()
            .map_err(|_| ControllerProcessError::Panicked)??;
        housekeeping(&mut grants, &mut metrics, &mut |at, line| {
            say(at, line, &mut events_file)
        });
        metrics.write_interval()?;
        let report = ControllerReport {
            cycles: counters.cycles,
            commands: counters.commands,
            rejected_plans: counters.rejected_plans,
            rejected_states: counters.rejected_states,
            mode_changes: counters.mode_changes,
            final_mode: mode_name(final_mode),
            missed_deadlines: missed,
            dropped_samples: shared.dropped_samples.load(Ordering::Relaxed),
            dropped_events: shared.dropped_events.load(Ordering::Relaxed),
            realtime_refusals: grants.map(|g| g.refusals()).unwrap_or_default(),
            metrics_ns: metrics.summary(),
        };
        if let Some(path) = file("rt-controller-summary.json") {
            realtime::report::write_json(&path, &report)
                .map_err(|source| ControllerProcessError::Write { path, source })?;
        }
        Ok(report)
    })
}

/// Hands the loop's messages to `say` (with the time an event happened, if it has one).
fn drain(
    messages: &Receiver<LoopMessage>,
    grants: &mut Option<RealtimeGrants>,
    say: &mut dyn FnMut(Option<u64>, &str),
) {
    while let Ok(message) = messages.try_recv() {
        match message {
            LoopMessage::Started(g) => {
                for line in g.start_up_lines() {
                    say(None, &line);
                }
                *grants = Some(g);
            }
            LoopMessage::Event(event, at_ns) => say(Some(at_ns), &describe(&event)),
        }
    }
}

fn loop_thread(
    options: &ControllerOptions,
    mut controller: Controller,
    memory_lock: Result<(), String>,
    shared: &Shared,
    messages: SyncSender<LoopMessage>,
    samples: SyncSender<Sample>,
) -> Result<(Counters, MissedDeadlines, Mode), ControllerProcessError> {
    let config = &options.config;
    let grants = prepare_loop_thread(config.timing.cpu, config.timing.priority, memory_lock);
    let _ = messages.try_send(LoopMessage::Started(grants));
    let names = &options.names;
    let node = names.node()?;
    let states = open_channel::<RobotState>(&node, names, Channel::RobotState)?.subscriber()?;
    let plans = open_channel::<Plan>(&node, names, Channel::Plan)?.subscriber()?;
    let commands =
        open_channel::<TorqueCommand>(&node, names, Channel::TorqueCommand)?.publisher()?;

    let mut timer = CycleTimer::new(config.period_ns());
    let mut missed = MissedDeadlines::default();
    let mut last_wake_ns = None;
    let mut last_state_seq = None;
    loop {
        if shared.stop.load(Ordering::Relaxed)
            || options
                .max_cycles
                .is_some_and(|m| controller.counters().cycles >= m)
        {
            break;
        }
        let mut sample = [NO_VALUE; CONTROLLER_METRICS.len()];
        let mut new_state = None;
        let started = if options.lockstep {
            // One cycle per new state; poll without spinning (two cores).
            loop {
                while let Some(s) = states
                    .receive()
                    .map_err(|e| transfer("receive", "robot_state", e))?
                {
                    new_state = Some(*s.payload());
                }
                if new_state.is_some_and(|s| Some(s.seq) != last_state_seq)
                    || shared.stop.load(Ordering::Relaxed)
                {
                    break;
                }
                sleep_ns(20_000);
            }
            if new_state.is_none() {
                break; // stopping
            }
            monotonic_ns()
        } else {
            let wake = timer.wait();
            missed.record(&wake);
            shared.missed.store(missed.total, Ordering::Relaxed);
            sample[0] = wake.latency_ns();
            if let Some(last) = last_wake_ns {
                sample[1] = wake.woke_ns - last;
            }
            last_wake_ns = Some(wake.woke_ns);
            let started = monotonic_ns();
            while let Some(s) = states
                .receive()
                .map_err(|e| transfer("receive", "robot_state", e))?
            {
                new_state = Some(*s.payload());
            }
            started
        };
        let mut new_plan = None;
        while let Some(p) = plans
            .receive()
            .map_err(|e| transfer("receive", "plan", e))?
        {
            new_plan = Some(*p.payload());
        }
        if let Some(p) = &new_plan {
            sample[4] = started.saturating_sub(p.publish_time_ns);
        }
        if let Some(s) = &new_state {
            last_state_seq = Some(s.seq);
            sample[3] = started.saturating_sub(s.publish_time_ns);
        }
        let command = controller.cycle(
            new_state.as_ref(),
            new_plan.as_ref(),
            monotonic_ns(),
            &mut |event| {
                if messages
                    .try_send(LoopMessage::Event(event, monotonic_ns()))
                    .is_err()
                {
                    shared.dropped_events.fetch_add(1, Ordering::Relaxed);
                }
            },
        );
        if let Some(command) = command {
            let mut command = *command;
            command.publish_time_ns = monotonic_ns();
            commands
                .send_copy(command)
                .map_err(|e| transfer("send", "torque_command", e))?;
        }
        sample[2] = monotonic_ns() - started;
        if samples.try_send(sample).is_err() {
            shared.dropped_samples.fetch_add(1, Ordering::Relaxed);
        }
        shared
            .cycles
            .store(controller.counters().cycles, Ordering::Relaxed);
        shared
            .mode
            .store(controller.mode().command_mode(), Ordering::Relaxed);
    }
    Ok((controller.counters(), missed, controller.mode()))
}
