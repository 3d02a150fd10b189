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

use realtime::metrics::log_grown_count;
use realtime::process::prelude::*;
use serde::Serialize;
use shm_schema::prelude::*;

use crate::config::{ControllerConfig, CycleTrigger};
pub use crate::control_loop::CONTROLLER_METRICS;
use crate::control_loop::{ControlLink, ControlLoop, ControllerPorts, LoopEvent, Trigger};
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
    /// The URDF (its errors name the file).
    #[error(transparent)]
    Robot(#[from] Box<robot_model::ModelError>),
    #[error(transparent)]
    Channel(#[from] ChannelError),
    #[error(transparent)]
    Transfer(#[from] TransferError),
    #[error(transparent)]
    Process(#[from] ProcessError),
}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct ControllerReport {
    /// The controller's counters at the end.
    #[serde(flatten)]
    pub counters: Counters,
    pub final_mode: &'static str,
    pub missed_deadlines: MissedDeadlines,
    pub dropped_events: u64,
    /// Lockstep planning states left without their plan (see [`ControlLink`]).
    pub lockstep_plan_timeouts: u64,
    /// Samples lost, transfers survived, real-time refusals, metrics.
    #[serde(flatten)]
    pub totals: ProcessTotals,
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

/// The controller's part of the skeleton's supervision: its events' lines, its heartbeat,
/// its missed deadlines once a second.
struct ControllerHooks<'a> {
    link: &'a ControlLink,
    lockstep: bool,
    missed_logged: u64,
}

impl LoopHooks<LoopEvent> for ControllerHooks<'_> {
    fn describe(&mut self, event: &LoopEvent) -> String {
        match event {
            LoopEvent::Controller(event) => describe(event),
            LoopEvent::Deliveries {
                command_seq,
                from,
                to,
            } => format!(
                "torque commands reach {to} subscribers (were {from}) from command {command_seq}"
            ),
        }
    }

    fn beat(&mut self, hb: &mut Heartbeat, grants: Option<&RealtimeGrants>) {
        let mode = mode_of(self.link.mode.load(Ordering::Relaxed));
        hb.mode = mode.command_mode();
        hb.cycles = self.link.cycles.load(Ordering::Relaxed);
        hb.loop_passes = hb.cycles;
        hb.overruns = self.link.missed.load(Ordering::Relaxed);
        hb.flags = loop_flags(grants, mode != Mode::Track, self.lockstep);
    }

    // Missed deadlines, once a second when there were any, for the run's timeline.
    fn each_second(&mut self, say: &mut dyn FnMut(&str)) {
        log_grown_count(
            "missed deadline(s) in the last second",
            &self.link.missed,
            &mut self.missed_logged,
            say,
        );
    }
}

/// Runs the controller until `max_cycles`, `stop`, or SIGINT/SIGTERM. `log` gets the
/// human-readable lines (start-up warnings, events).
pub fn run(
    options: &ControllerOptions,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<ControllerReport, ControllerProcessError> {
    let model = robot_model::Model::from_urdf_file(&options.urdf).map_err(Box::new)?;
    let mut process = ProcessBuilder::new("rt-controller", &options.names)
        .run_dir(options.run_dir.as_deref())
        .heartbeat_mode(command_mode::HOLD)
        .create(CONTROLLER_METRICS, log)?;
    let memory_lock = lock_memory_if(options.config.timing.lock_memory);
    let (link, receivers) = ControlLink::new();
    let link = &link;
    let controller = Controller::new(model, options.config.clone());
    let mut hooks = ControllerHooks {
        link,
        lockstep: options.lockstep,
        missed_logged: 0,
    };
    std::thread::scope(|s| {
        let thread = "rt-loop";
        let handle = spawn_named(s, thread, move || {
            loop_thread(options, controller, memory_lock, link)
        })?;
        let (counters, missed, final_mode) =
            process.supervise(thread, handle, &link.shared, &receivers, stop, &mut hooks)??;
        let report = ControllerReport {
            counters,
            final_mode: mode_name(final_mode),
            missed_deadlines: missed,
            dropped_events: link.shared.dropped_events.load(Ordering::Relaxed),
            lockstep_plan_timeouts: link.lockstep_plan_timeouts.load(Ordering::Relaxed),
            totals: process.totals(&link.shared),
        };
        process.write_summary(&report)?;
        Ok(report)
    })
}

fn loop_thread(
    options: &ControllerOptions,
    controller: Controller,
    memory_lock: Result<(), String>,
    link: &ControlLink,
) -> Result<(Counters, MissedDeadlines, Mode), ControllerProcessError> {
    let config = &options.config;
    link.shared
        .prepare_this_thread(config.timing.cpu, config.timing.priority, memory_lock);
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
    while !link.shared.stopping()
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
