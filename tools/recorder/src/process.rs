//! The recorder process, at normal priority (no SCHED_FIFO: below every loop of the
//! stack; pinned with `cpu`, else where the OS puts it), on two threads: the [`Taps`] drain the
//! stack's channels every `poll_ms` into a byte-bounded queue and send the heartbeat once
//! a second (loop passes: its polls); the [`Recorder`] on the main thread writes what is
//! queued, flushed every `flush_ms` so a killed recorder loses at most that much, its own
//! timing (write and flush durations) in `recorder.hlog`, and at the end the summary and
//! the renamed file. Apart, a writer delayed by the disk or the CPU does not make the taps
//! fall behind the stack's buffers. At the stop the writer goes on with what is queued
//! for at most `WRITE_AFTER_STOP`, then counts the rest as unwritten and finishes.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::RecvTimeoutError;
use std::time::Duration;

use realtime::Percentiles;
use realtime::clock::monotonic_ns;
use realtime::metrics::{MetricsLog, NO_VALUE};
use realtime::process::{HeartbeatPort, ProcessLog};
use serde::Serialize;
use shm_schema::StackNames;
use shm_schema::messages::command_mode;

use crate::queue::{QUEUE_BUDGET_BYTES, QueueReceiver, QueueSender, queue};
use crate::recorder::Recorder;
use crate::recording::{ChannelCount, Recording, partial_path};
use crate::taps::{RecorderCounts, Taps};

/// The writer's timing: one message written (with its views), one flush.
pub const RECORDER_METRICS: [&str; 2] = ["write", "flush"];

#[derive(Debug, Clone)]
pub struct RecorderOptions {
    pub names: StackNames,
    pub urdf: PathBuf,
    /// The recording's final name; a name already taken (a restarted recorder's
    /// predecessor) gets a number: `run-2.mcap`, ...
    pub out: PathBuf,
    pub poll_period: Duration,
    pub flush_period: Duration,
    pub view_rate_hz: f64,
    /// Stop after this many seconds (tests; default: until SIGINT/SIGTERM).
    pub max_seconds: Option<f64>,
    /// Folder for the event log, `recorder.hlog` and the summary.
    pub run_dir: Option<PathBuf>,
    /// The core both threads are pinned to (normal priority); none: where the kernel puts
    /// them.
    pub cpu: Option<usize>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RecorderReport {
    pub recording: PathBuf,
    pub counts: RecorderCounts,
    pub channels: Vec<ChannelCount>,
    pub flushes: u64,
    /// Messages still queued [`WRITE_AFTER_STOP`] after the stop: not written.
    pub unwritten: u64,
    /// The most bytes waiting for the writer at once, of its budget.
    pub largest_queue_bytes: u64,
    pub queue_budget_bytes: u64,
    pub metrics_ns: Vec<(&'static str, Percentiles)>,
}

/// `path`, or the first of `stem-2.ext`, `stem-3.ext`, ... that neither exists nor has a
/// recording in progress.
pub fn fresh_path(path: &Path) -> PathBuf {
    let taken = |p: &Path| p.exists() || partial_path(p).exists();
    if !taken(path) {
        return path.to_path_buf();
    }
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("run");
    let ext = path.extension().and_then(|s| s.to_str()).unwrap_or("mcap");
    (2..)
        .map(|n| path.with_file_name(format!("{stem}-{n}.{ext}")))
        .find(|p| !taken(p))
        .expect("some number is free")
}

/// Records until `max_seconds`, `stop`, or SIGINT/SIGTERM: the taps drain on a thread of
/// their own (and send the heartbeat), the writer runs on this one.
pub fn run(
    options: &RecorderOptions,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> anyhow::Result<RecorderReport> {
    use anyhow::Context;
    let mut events = ProcessLog::create(options.run_dir.as_deref(), "recorder", log)?;
    let log = &mut |line: &str| events.say(line);
    let file = |name: &str| options.run_dir.as_ref().map(|dir| dir.join(name));
    let mut metrics = MetricsLog::create(
        file("recorder.hlog").as_deref(),
        RECORDER_METRICS,
        &format!("recorder pid {}", std::process::id()),
    )?;
    let model = robot_model::Model::from_urdf_file(&options.urdf)
        .with_context(|| format!("loading the robot model {}", options.urdf.display()))?;
    if let Some(dir) = options.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let out = fresh_path(&options.out);
    let mut recorder = Recorder::new(model, Recording::create(&out)?, options.view_rate_hz)?;
    // Before the taps thread starts: it inherits the affinity.
    if let Some(cpu) = options.cpu {
        match realtime::setup::pin_to_cpu(cpu) {
            Ok(()) => log(&format!("pinned to core {cpu}, at normal priority")),
            Err(why) => log(&format!("pinning refused: {why}")),
        }
    }
    let (sender, receiver) = queue(QUEUE_BUDGET_BYTES);
    let writer_ended = AtomicBool::new(false);
    let (subscribed_tx, subscribed_rx) = std::sync::mpsc::channel::<anyhow::Result<()>>();
    let (written, counts) = std::thread::scope(|scope| {
        let taps = realtime::process::spawn_named(scope, "recorder-taps", || {
            // Moved in: a taps thread that ends before it said anything ends the wait.
            let subscribed = subscribed_tx;
            let stopped = || stop.load(Ordering::Relaxed) || writer_ended.load(Ordering::Relaxed);
            drain(options, sender, &subscribed, &stopped)
        })?;
        let written = match subscribed_rx.recv() {
            Ok(Ok(())) => {
                log(&format!(
                    "recording {} into {} (flushed every {} ms)",
                    options.names.prefix,
                    recorder.recording_path().display(),
                    options.flush_period.as_millis()
                ));
                write(
                    &mut recorder,
                    &receiver,
                    &mut metrics,
                    options.flush_period,
                    stop,
                )
            }
            Ok(Err(e)) => Err(e),
            Err(_) => Err(anyhow::anyhow!(
                "the recorder's taps thread ended before subscribing"
            )),
        };
        writer_ended.store(true, Ordering::Relaxed);
        // Unblocks the taps at once if the writer failed; they end at their next poll.
        drop(receiver);
        let counts = taps
            .join()
            .map_err(|_| anyhow::anyhow!("the recorder's taps thread panicked"))?;
        anyhow::Ok((written, counts))
    })?;
    let Written { flushes, unwritten } = written?;
    let (counts, largest_queue_bytes) = counts?;
    let (recording, channels) = recorder.finish()?;
    metrics.write_interval()?;
    for tap in counts.taps.iter().filter(|t| t.missed + t.dropped > 0) {
        log(&format!(
            "{}: {} message(s) missed, the first after {:?} (the most waiting at one poll: {} of a buffer of {}); {} dropped for a full writer queue",
            tap.channel,
            tap.missed,
            tap.first_gap.map(|g| g[0]),
            tap.largest_backlog,
            tap.buffer,
            tap.dropped
        ));
    }
    if unwritten > 0 {
        log(&format!(
            "{unwritten} queued message(s) not written: still waiting {} s after the stop",
            WRITE_AFTER_STOP.as_secs()
        ));
    }
    log(&format!("wrote {}", recording.display()));
    let report = RecorderReport {
        recording,
        counts,
        channels,
        flushes,
        unwritten,
        largest_queue_bytes,
        queue_budget_bytes: QUEUE_BUDGET_BYTES,
        metrics_ns: metrics.summary(),
    };
    if let Some(path) = file("recorder-summary.json") {
        realtime::report::write_json(&path, &report)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(report)
}

/// The taps' thread: subscribes (said on `subscribed`), then polls every `poll_period`
/// into `queue` and sends the heartbeat once a second, until `max_seconds` or `stopped`;
/// a last poll after. Its counts, and the queue's largest fill, at the end.
fn drain(
    options: &RecorderOptions,
    queue: QueueSender,
    subscribed: &std::sync::mpsc::Sender<anyhow::Result<()>>,
    stopped: &dyn Fn() -> bool,
) -> anyhow::Result<(RecorderCounts, u64)> {
    let opened = (|| {
        let node = options.names.node()?;
        let heartbeat = HeartbeatPort::open(
            &node,
            &options.names,
            "recorder",
            command_mode::TRACK,
            1_000_000_000,
        )?;
        let taps = Taps::open(&node, &options.names)?;
        anyhow::Ok((node, heartbeat, taps))
    })();
    let (node, mut heartbeat, mut taps) = match opened {
        Ok(opened) => {
            let _ = subscribed.send(Ok(()));
            opened
        }
        Err(e) => {
            let _ = subscribed.send(Err(e));
            anyhow::bail!("the recorder did not subscribe");
        }
    };
    let keep = &mut |m| queue.try_push(m);
    let start = monotonic_ns();
    let end = options
        .max_seconds
        .map(|s| start + (s.max(0.0) * 1e9) as u64);
    loop {
        let drained = taps.poll(keep);
        let now = monotonic_ns();
        if heartbeat.due(now) {
            // cycles: the stack's messages received; overruns: those missed or dropped.
            let counts = taps.counts();
            let (received, lost) = counts.totals();
            // A beat lost while a peer restarts is counted; the next goes out a second on.
            let _ = heartbeat.send(now, |hb| {
                hb.cycles = received;
                hb.loop_passes = counts.polls;
                hb.overruns = lost;
            });
        }
        if end.is_some_and(|e| now >= e) || stopped() {
            break;
        }
        // Messages still coming in: poll again at once (SIGINT/SIGTERM still heard).
        let wait = if drained {
            options.poll_period
        } else {
            Duration::ZERO
        };
        if node.wait(wait).is_err() {
            break;
        }
    }
    taps.poll(keep);
    Ok((taps.counts(), queue.largest_fill()))
}

/// How long the writer goes on after the stop with what is queued (the supervisor's
/// SIGKILL comes 3 s after its SIGTERM): a writer stalled on the disk then counts the rest
/// as unwritten and finishes its file.
const WRITE_AFTER_STOP: Duration = Duration::from_secs(1);

/// What the writer did: its flushes, and the messages left unwritten at the stop.
struct Written {
    flushes: u64,
    unwritten: u64,
}

/// The writer: every queued message into the recording, a flush every `flush_period`,
/// its own timing into `metrics` (an interval a second), until the taps have ended and
/// their queue is empty, or [`WRITE_AFTER_STOP`] after `stop`.
fn write(
    recorder: &mut Recorder,
    queue: &QueueReceiver,
    metrics: &mut MetricsLog<2>,
    flush_period: Duration,
    stop: &AtomicBool,
) -> anyhow::Result<Written> {
    let flush_ns = flush_period.as_nanos() as u64;
    let start = monotonic_ns();
    let (mut next_flush, mut next_interval, mut flushes) =
        (start + flush_ns, start + 1_000_000_000, 0u64);
    let mut stopped_at = None;
    loop {
        let wait = Duration::from_nanos(next_flush.saturating_sub(monotonic_ns()));
        let ended = match queue.recv_timeout(wait) {
            Ok(message) => {
                let t0 = monotonic_ns();
                recorder.write(&message)?;
                metrics.record(&[monotonic_ns() - t0, NO_VALUE]);
                false
            }
            Err(RecvTimeoutError::Timeout) => false,
            Err(RecvTimeoutError::Disconnected) => true,
        };
        let now = monotonic_ns();
        if now >= next_flush || ended {
            recorder.flush()?;
            flushes += 1;
            metrics.record(&[NO_VALUE, monotonic_ns() - now]);
            next_flush = now + flush_ns;
        }
        if now >= next_interval {
            metrics.write_interval()?;
            next_interval = now + 1_000_000_000;
        }
        if ended {
            return Ok(Written {
                flushes,
                unwritten: 0,
            });
        }
        if stop.load(Ordering::Relaxed) {
            let since = *stopped_at.get_or_insert(now);
            if now - since >= WRITE_AFTER_STOP.as_nanos() as u64 {
                // The taps end at their next poll; what they queued until then is counted.
                let mut unwritten = 0;
                loop {
                    match queue.recv_timeout(Duration::from_millis(10)) {
                        Ok(_) => unwritten += 1,
                        Err(RecvTimeoutError::Timeout) => {}
                        Err(RecvTimeoutError::Disconnected) => break,
                    }
                }
                recorder.flush()?;
                return Ok(Written {
                    flushes: flushes + 1,
                    unwritten,
                });
            }
        }
    }
}
