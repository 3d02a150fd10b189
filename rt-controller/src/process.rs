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
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Receiver;
use std::time::Duration;

use realtime::clock::monotonic_ns;
use realtime::events::{EventFile, event_log_name};
use realtime::metrics::MetricsLog;
use realtime::process::{HeartbeatPort, lock_memory_if, loop_flags};
use realtime::setup::{RealtimeGrants, prepare_loop_thread};
use realtime::{MissedDeadlines, Percentiles};
use serde::Serialize;
use shm_schema::messages::command_mode;
use shm_schema::transfer::survived_line;
use shm_schema::{ChannelError, StackNames, TransferError};

use crate::config::{ControllerConfig, CycleTrigger};
pub use crate::control_loop::CONTROLLER_METRICS;
use crate::control_loop::{
    ControlLink, ControlLoop, ControlReceivers, ControllerPorts, LoopMessage, Trigger,
};
use crate::controller::{Controller, ControllerEvent, Counters, Mode, Reason};

#[derive(Debug, Clone)]
pub struct ControllerOptions {
    pub urdf: PathBuf,
    pub config: ControllerConfig,
    pub names: StackNames,
    /// Run one cycle per new robot state instead of on the clock (with a lockstep plant).
    pub lockstep: bool,
    /// In lockstep: the planner's period of simulated time; at each state on that grid the
    /// cycle waits for the plan made from it (see [`Trigger::Lockstep`]).
    pub lockstep_plan_period_ns: Option<u64>,
    /// Stop after this many cycles.
    pub max_cycles: Option<u64>,
    /// Folder for the interval log, the event log and the summary.
    pub run_dir: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum ControllerProcessError {
    #[error("{0}")]
    TestHook(String),
    #[error("robot description {path}: {source}")]
    Robot {
        path: PathBuf,
        #[source]
        source: Box<robot_model::ModelError>,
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
    /// Of those, refused as older than `watchdog.max_plan_age_ms` when they arrived.
    pub old_plans: u64,
    pub rejected_states: u64,
    pub mode_changes: u64,
    /// Commands with a torque clamped to its effort limit.
    pub saturated_commands: u64,
    /// Overspeed stops begun (a joint too fast: a push or a blow).
    pub overspeed_stops: u64,
    pub final_mode: &'static str,
    pub missed_deadlines: MissedDeadlines,
    pub dropped_samples: u64,
    pub dropped_events: u64,
    /// Lockstep planning states left without their plan (see [`ControlLink`]).
    pub lockstep_plan_timeouts: u64,
    /// Failed iceoryx2 transfers the process survived (the loop's and the heartbeat's).
    pub transfer_errors: u64,
    pub realtime_refusals: Vec<String>,
    pub metrics_ns: Vec<(&'static str, Percentiles)>,
}

const THREAD_STACK: usize = 8 << 20;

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
    let memory_lock = lock_memory_if(options.config.timing.lock_memory);

    let node = options.names.node()?;
    let mut heartbeat = HeartbeatPort::open(
        &node,
        &options.names,
        "rt-controller",
        command_mode::HOLD,
        1_000_000_000,
    )?;
    let (
        link,
        ControlReceivers {
            messages: message_rx,
            samples: sample_rx,
            transfer_failures,
        },
    ) = ControlLink::new();
    let link = &link;
    let controller = Controller::new(model, options.config.clone());

    std::thread::scope(|s| {
        let handle = std::thread::Builder::new()
            .name("rt-loop".into())
            .stack_size(THREAD_STACK)
            .spawn_scoped(s, move || {
                loop_thread(options, controller, memory_lock, link)
            })
            .map_err(ControllerProcessError::Spawn)?;

        let mut grants = None;
        let mut events_file = events_file;
        // Every event line goes to the process's log and to its event file, stamped when
        // it happened (loop events) or now.
        let mut say = |at_ns: Option<u64>, line: &str, events_file: &mut EventFile| {
            log(line);
            events_file.say_at(at_ns.unwrap_or_else(monotonic_ns), line);
        };
        let housekeeping = |grants: &mut Option<RealtimeGrants>,
                            metrics: &mut MetricsLog<{ CONTROLLER_METRICS.len() }>,
                            say: &mut dyn FnMut(Option<u64>, &str)| {
            drain(&message_rx, grants, say);
            while let Ok((e, at_ns)) = transfer_failures.try_recv() {
                say(Some(at_ns), &survived_line(&e));
            }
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
                let missed = link.missed.load(Ordering::Relaxed);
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
            if heartbeat.due(now) {
                let mode = mode_of(link.mode.load(Ordering::Relaxed));
                let failed = heartbeat.send(now, |hb| {
                    hb.mode = mode.command_mode();
                    hb.cycles = link.cycles.load(Ordering::Relaxed);
                    hb.loop_passes = hb.cycles;
                    hb.overruns = link.missed.load(Ordering::Relaxed);
                    hb.flags = loop_flags(grants.as_ref(), mode != Mode::Track, options.lockstep);
                });
                if let Some(line) = failed {
                    say(None, &line, &mut events_file);
                }
            }
            if stop.load(Ordering::Relaxed) || node.wait(Duration::from_millis(10)).is_err() {
                link.stop.store(true, Ordering::Relaxed);
            }
        }
        link.stop.store(true, Ordering::Relaxed);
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
            old_plans: counters.old_plans,
            rejected_states: counters.rejected_states,
            mode_changes: counters.mode_changes,
            saturated_commands: counters.saturated_commands,
            overspeed_stops: counters.overspeed_stops,
            final_mode: mode_name(final_mode),
            missed_deadlines: missed,
            dropped_samples: link.dropped_samples.load(Ordering::Relaxed),
            dropped_events: link.dropped_events.load(Ordering::Relaxed),
            lockstep_plan_timeouts: link.lockstep_plan_timeouts.load(Ordering::Relaxed),
            transfer_errors: link.transfers.total() + heartbeat.errors(),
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
            LoopMessage::Deliveries {
                command_seq,
                from,
                to,
                at_ns,
            } => say(
                Some(at_ns),
                &format!(
                    "torque commands reach {to} subscribers (were {from}) from command {command_seq}"
                ),
            ),
        }
    }
}

fn loop_thread(
    options: &ControllerOptions,
    controller: Controller,
    memory_lock: Result<(), String>,
    link: &ControlLink,
) -> Result<(Counters, MissedDeadlines, Mode), ControllerProcessError> {
    let config = &options.config;
    link.started(prepare_loop_thread(
        config.timing.cpu,
        config.timing.priority,
        memory_lock,
    ));
    let node = options.names.node()?;
    let ports = ControllerPorts::open(&node, &options.names)?;
    let trigger = if options.lockstep {
        Trigger::Lockstep {
            plan_period_ns: options.lockstep_plan_period_ns,
        }
    } else {
        match config.timing.trigger {
            CycleTrigger::State => Trigger::State,
            CycleTrigger::Clock => Trigger::Clock,
        }
    };
    let mut control = ControlLoop::new(controller, ports, config.period_ns(), trigger);
    let stall_at = realtime::setup::stall_loop_at("rt-controller")
        .map_err(ControllerProcessError::TestHook)?;
    let die_at = realtime::setup::die_in_transfer_at("rt-controller")
        .map_err(ControllerProcessError::TestHook)?;
    while !link.stop.load(Ordering::Relaxed)
        && options
            .max_cycles
            .is_none_or(|m| control.controller().counters().cycles < m)
    {
        if stall_at.is_some_and(|t| realtime::clock::monotonic_ns() >= t) {
            // The test hook: the loop stops advancing, the main thread beats on.
            realtime::clock::sleep_ns(10_000_000);
            continue;
        }
        if die_at.is_some_and(|t| realtime::clock::monotonic_ns() >= t) {
            control.die_in_transfer(link);
        }
        if !control.cycle(link)? {
            break; // stopping
        }
    }
    let controller = control.controller();
    Ok((
        controller.counters(),
        control.missed_deadlines(),
        controller.mode(),
    ))
}
