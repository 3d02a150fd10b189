//! The main thread of a process with a real-time loop, built once for all of them
//! ([`ProcessBuilder`] -> [`LoopProcess`]): its event log teed to the process's own log,
//! its metrics log `<name>.hlog`, its node and heartbeat, the loop thread started with a
//! stack large enough for iceoryx2's node creation, supervised (grants, samples, events
//! and survived transfers drained; an interval a second; the heartbeat; SIGINT/SIGTERM
//! turned into the loop's stop) and joined, and the summary `<name>-summary.json`.
//! What differs between processes comes in through [`LoopHooks`].

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::{Scope, ScopedJoinHandle};
use std::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::prelude::ipc;
use serde::Serialize;
use shm_schema::messages::Heartbeat;
use shm_schema::transfer::survived_line;
use shm_schema::{ChannelError, StackNames};

use super::heartbeat::HeartbeatPort;
use super::loop_shared::{LoopReceivers, LoopShared};
use crate::clock::monotonic_ns;
use crate::events::EventFile;
use crate::metrics::{MetricsLog, MetricsLogError};
use crate::setup::RealtimeGrants;
use crate::{MissedDeadlines, Percentiles};

/// Stack of a thread that creates an iceoryx2 node (creation alone needs > 230 KiB).
pub const LOOP_THREAD_STACK: usize = 8 << 20;

const HEARTBEAT_PERIOD_NS: u64 = 1_000_000_000;
/// How long the main thread waits between its passes (and for SIGINT/SIGTERM).
const MAIN_PASS: Duration = Duration::from_millis(10);

#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    #[error("event log: {0}")]
    Events(#[source] std::io::Error),
    #[error(transparent)]
    Metrics(#[from] MetricsLogError),
    #[error(transparent)]
    Channel(#[from] ChannelError),
    #[error("cannot start the {thread} thread: {source}")]
    Spawn {
        thread: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("the {thread} thread panicked")]
    Panicked { thread: &'static str },
    #[error("cannot write {path}: {source}")]
    Summary {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// What every loop process's summary says of the process itself (the controller's, the
/// planner's and perception's flatten it in; the plant's writes its fields out by hand).
#[derive(Debug, Clone, Serialize)]
pub struct ProcessTotals {
    /// Timing samples lost because the metrics queue was full.
    pub dropped_samples: u64,
    /// Failed iceoryx2 transfers the process survived (the loop's and the heartbeat's).
    pub transfer_errors: u64,
    /// What the loop thread's real-time set-up was refused.
    pub realtime_refusals: Vec<String>,
    /// Percentiles over the run of each metric (ns).
    pub metrics_ns: Vec<(&'static str, Percentiles)>,
}

impl ProcessTotals {
    /// The lines a binary prints under its own: each metric that has samples, the missed
    /// deadlines (of a loop that has deadlines), what was lost or survived, and each
    /// real-time refusal as a warning.
    pub fn lines(&self, missed: Option<&MissedDeadlines>) -> Vec<String> {
        let metrics = self.metrics_ns.iter().filter(|(_, p)| p.count > 0);
        let width = metrics.clone().map(|(n, _)| n.len()).max().unwrap_or(0);
        let mut lines: Vec<String> = metrics
            .map(|(name, p)| format!("  {name:width$} {p}"))
            .collect();
        if let Some(missed) = missed {
            lines.push(format!(
                "  missed deadlines {} (longest streak {})",
                missed.total, missed.longest_streak
            ));
        }
        if self.transfer_errors > 0 {
            lines.push(format!(
                "  {} failed transfers survived (the loop went on with the data it had)",
                self.transfer_errors
            ));
        }
        if self.dropped_samples > 0 {
            lines.push(format!(
                "  {} timing samples dropped (metrics queue full)",
                self.dropped_samples
            ));
        }
        lines.extend(
            self.realtime_refusals
                .iter()
                .map(|r| format!("  WARNING: {r}")),
        );
        lines
    }
}

/// Starts `f` on a thread named `thread` in `scope`, with [`LOOP_THREAD_STACK`].
pub fn spawn_named<'scope, T: Send + 'scope>(
    scope: &'scope Scope<'scope, '_>,
    thread: &'static str,
    f: impl FnOnce() -> T + Send + 'scope,
) -> Result<ScopedJoinHandle<'scope, T>, ProcessError> {
    std::thread::Builder::new()
        .name(thread.into())
        .stack_size(LOOP_THREAD_STACK)
        .spawn_scoped(scope, f)
        .map_err(|source| ProcessError::Spawn { thread, source })
}

/// A process's event lines: each to its own log (stderr) and to its event file in the run
/// folder, stamped when it happened.
pub struct ProcessLog<'log> {
    log: &'log mut dyn FnMut(&str),
    events: EventFile,
}

impl<'log> ProcessLog<'log> {
    /// `<run_dir>/<name>-events.log` (none without a run folder) beside `log`.
    pub fn create(
        run_dir: Option<&Path>,
        name: &str,
        log: &'log mut dyn FnMut(&str),
    ) -> Result<Self, ProcessError> {
        let events = EventFile::create(run_dir, name).map_err(ProcessError::Events)?;
        Ok(Self { log, events })
    }

    /// One line, stamped now.
    pub fn say(&mut self, line: &str) {
        self.say_at(monotonic_ns(), line);
    }

    /// One line, stamped monotonic `at_ns` (when it happened on the loop).
    pub fn say_at(&mut self, at_ns: u64, line: &str) {
        (self.log)(line);
        self.events.say_at(at_ns, line);
    }
}

/// What a process adds to the skeleton's supervision of its loop.
pub trait LoopHooks<E> {
    /// The log line of one of the loop's events.
    fn describe(&mut self, event: &E) -> String;

    /// Fills in the process's part of its heartbeat (mode, counts, flags); `grants` are
    /// the loop thread's, once it said them.
    fn beat(&mut self, heartbeat: &mut Heartbeat, grants: Option<&RealtimeGrants>);

    /// Once a second (and once at the end): rate-limited lines of what grew.
    fn each_second(&mut self, _say: &mut dyn FnMut(&str)) {}

    /// Every pass of the main thread (about every 10 ms): what else it watches.
    fn each_pass(&mut self, _say: &mut dyn FnMut(&str)) {}

    /// The loop thread has been joined; the last drain comes next: where the process
    /// joins its other threads, so that what they queued is drained too.
    fn loop_ended(&mut self) {}
}

/// How to set up a process's main thread.
pub struct ProcessBuilder<'a> {
    name: &'static str,
    names: &'a StackNames,
    run_dir: Option<&'a Path>,
    heartbeat_mode: u32,
}

impl<'a> ProcessBuilder<'a> {
    /// Process `name` (its heartbeat's and its files' name) on `names`' stack.
    pub fn new(name: &'static str, names: &'a StackNames) -> Self {
        Self {
            name,
            names,
            run_dir: None,
            heartbeat_mode: 0,
        }
    }

    /// The run folder for its event log, metrics log and summary (none: only its own log).
    pub fn run_dir(mut self, run_dir: Option<&'a Path>) -> Self {
        self.run_dir = run_dir;
        self
    }

    /// The heartbeat's mode until the process's hooks say otherwise.
    pub fn heartbeat_mode(mut self, mode: u32) -> Self {
        self.heartbeat_mode = mode;
        self
    }

    /// Creates the event log (teed to `log`), the metrics log of `metrics`, the node and
    /// the heartbeat.
    pub fn create<'log, const N: usize>(
        self,
        metrics: [&'static str; N],
        log: &'log mut dyn FnMut(&str),
    ) -> Result<LoopProcess<'log, N>, ProcessError> {
        let log = ProcessLog::create(self.run_dir, self.name, log)?;
        let file = |suffix: &str| {
            self.run_dir
                .map(|d| d.join(format!("{}{suffix}", self.name)))
        };
        let metrics = MetricsLog::create(
            file(".hlog").as_deref(),
            metrics,
            &format!("{} pid {}", self.name, std::process::id()),
        )?;
        let node = self.names.node()?;
        let heartbeat = HeartbeatPort::open(
            &node,
            self.names,
            self.name,
            self.heartbeat_mode,
            HEARTBEAT_PERIOD_NS,
        )?;
        Ok(LoopProcess {
            name: self.name,
            summary: file("-summary.json"),
            log,
            metrics,
            node,
            heartbeat,
            grants: None,
        })
    }
}

/// A process's main thread, around its real-time loop.
pub struct LoopProcess<'log, const N: usize> {
    name: &'static str,
    summary: Option<PathBuf>,
    log: ProcessLog<'log>,
    metrics: MetricsLog<N>,
    node: Node<ipc::Service>,
    heartbeat: HeartbeatPort,
    grants: Option<RealtimeGrants>,
}

impl<const N: usize> LoopProcess<'_, N> {
    pub fn say(&mut self, line: &str) {
        self.log.say(line);
    }

    pub fn say_at(&mut self, at_ns: u64, line: &str) {
        self.log.say_at(at_ns, line);
    }

    /// The main thread's node (for the process's own ports beside the heartbeat).
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// Supervises the loop thread `thread` (`handle`) until it ends: drains what it
    /// shares, writes an interval a second, beats, runs `hooks`, and sets the loop's stop
    /// on `stop` or SIGINT/SIGTERM (or on an error of its own); then joins it, tells
    /// `hooks` ([`LoopHooks::loop_ended`]) and drains what was left. The loop's result.
    pub fn supervise<T, E>(
        &mut self,
        thread: &'static str,
        handle: ScopedJoinHandle<'_, T>,
        shared: &LoopShared<N, E>,
        receivers: &LoopReceivers<N, E>,
        stop: &AtomicBool,
        hooks: &mut dyn LoopHooks<E>,
    ) -> Result<T, ProcessError> {
        let watched = self.watch(&handle, shared, receivers, stop, hooks);
        // Whatever ended the watch (an error too), the loop stops before it is joined.
        shared.stop.store(true, Ordering::Relaxed);
        let result = handle
            .join()
            .map_err(|_| ProcessError::Panicked { thread })?;
        hooks.loop_ended();
        watched?;
        self.drain(receivers, hooks);
        hooks.each_second(&mut |line| self.log.say(line));
        self.metrics.write_interval()?;
        Ok(result)
    }

    fn watch<T, E>(
        &mut self,
        handle: &ScopedJoinHandle<'_, T>,
        shared: &LoopShared<N, E>,
        receivers: &LoopReceivers<N, E>,
        stop: &AtomicBool,
        hooks: &mut dyn LoopHooks<E>,
    ) -> Result<(), ProcessError> {
        while !handle.is_finished() {
            self.drain(receivers, hooks);
            if self.metrics.interval_due(Duration::from_secs(1)) {
                self.metrics.write_interval()?;
                hooks.each_second(&mut |line| self.log.say(line));
            }
            hooks.each_pass(&mut |line| self.log.say(line));
            let now = monotonic_ns();
            if self.heartbeat.due(now) {
                let grants = self.grants.as_ref();
                if let Some(line) = self.heartbeat.send(now, |hb| hooks.beat(hb, grants)) {
                    self.log.say(&line);
                }
            }
            if stop.load(Ordering::Relaxed) || self.node.wait(MAIN_PASS).is_err() {
                shared.stop.store(true, Ordering::Relaxed);
            }
        }
        Ok(())
    }

    /// Everything the loop has queued: its grants (their start-up lines), its survived
    /// transfers and events (stamped when they happened), its samples.
    fn drain<E>(&mut self, receivers: &LoopReceivers<N, E>, hooks: &mut dyn LoopHooks<E>) {
        if let Ok(grants) = receivers.grants.try_recv() {
            for line in grants.start_up_lines() {
                self.log.say(&line);
            }
            self.grants = Some(grants);
        }
        while let Ok((e, at_ns)) = receivers.transfer_failures.try_recv() {
            self.log.say_at(at_ns, &survived_line(&e));
        }
        while let Ok((event, at_ns)) = receivers.events.try_recv() {
            let line = hooks.describe(&event);
            self.log.say_at(at_ns, &line);
        }
        while let Ok(sample) = receivers.samples.try_recv() {
            self.metrics.record(&sample);
        }
    }

    /// The loop thread's real-time grants, once it said them.
    pub fn grants(&self) -> Option<&RealtimeGrants> {
        self.grants.as_ref()
    }

    /// What every summary says of the process, whatever its loop did: its samples lost,
    /// its survived transfers (the loop's, `shared`, and the heartbeat's), its real-time
    /// refusals and its metrics' percentiles.
    pub fn totals<E>(&self, shared: &LoopShared<N, E>) -> ProcessTotals {
        ProcessTotals {
            dropped_samples: shared.dropped_samples.load(Ordering::Relaxed),
            transfer_errors: shared.transfers.total() + self.heartbeat.errors(),
            realtime_refusals: self
                .grants
                .as_ref()
                .map(|g| g.refusals())
                .unwrap_or_default(),
            metrics_ns: self.metrics.summary(),
        }
    }

    /// Writes `report` as `<run_dir>/<name>-summary.json` (atomically; nothing without a
    /// run folder).
    pub fn write_summary(&self, report: &impl Serialize) -> Result<(), ProcessError> {
        match &self.summary {
            Some(path) => {
                crate::report::write_json(path, report).map_err(|source| ProcessError::Summary {
                    path: path.clone(),
                    source,
                })
            }
            None => Ok(()),
        }
    }

    pub fn name(&self) -> &'static str {
        self.name
    }
}
