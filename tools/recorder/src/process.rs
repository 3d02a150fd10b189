//! The recorder process: a [`Recorder`] polled on the main thread at normal priority (no
//! pinning, no SCHED_FIFO: it runs where the OS puts it, below every loop of the stack),
//! the file flushed every `flush_ms` so a killed recorder loses at most that much, its
//! heartbeat once a second (loop passes: its polls), its own timing (poll and flush
//! durations) in `recorder.hlog`, and at the end the summary and the renamed file.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use realtime::Percentiles;
use realtime::clock::monotonic_ns;
use realtime::events::{EventFile, event_log_name};
use realtime::metrics::{MetricsLog, NO_VALUE};
use serde::Serialize;
use shm_schema::messages::{Heartbeat, command_mode};
use shm_schema::{Channel, StackNames, open_channel};

use crate::recorder::{Recorder, RecorderCounts};
use crate::recording::{ChannelCount, Recording, partial_path};

pub const RECORDER_METRICS: [&str; 2] = ["poll", "flush"];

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
}

#[derive(Debug, Clone, Serialize)]
pub struct RecorderReport {
    pub recording: PathBuf,
    pub counts: RecorderCounts,
    pub channels: Vec<ChannelCount>,
    pub flushes: u64,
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

/// Records until `max_seconds`, `stop`, or SIGINT/SIGTERM.
pub fn run(
    options: &RecorderOptions,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> anyhow::Result<RecorderReport> {
    use anyhow::Context;
    let mut events = EventFile::create(options.run_dir.as_deref(), "recorder")
        .with_context(|| format!("creating {}", event_log_name("recorder")))?;
    let outer_log = log;
    let log = &mut |line: &str| {
        outer_log(line);
        events.say(line);
    };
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
    let recording = Recording::create(&out)?;
    let node = options.names.node()?;
    let heartbeat =
        open_channel::<Heartbeat>(&node, &options.names, Channel::Heartbeat)?.publisher()?;
    let mut recorder = Recorder::new(
        &node,
        &options.names,
        model,
        recording,
        options.view_rate_hz,
    )?;
    log(&format!(
        "recording {} into {} (flushed every {} ms)",
        options.names.prefix,
        recorder.recording_path().display(),
        options.flush_period.as_millis()
    ));
    let mut hb = Heartbeat::of_this_process("recorder", command_mode::TRACK);
    let start = monotonic_ns();
    let end = options
        .max_seconds
        .map(|s| start + (s.max(0.0) * 1e9) as u64);
    let flush_ns = options.flush_period.as_nanos() as u64;
    let (mut next_flush, mut next_second, mut flushes) = (start + flush_ns, start, 0u64);
    loop {
        let t0 = monotonic_ns();
        recorder.poll()?;
        let t1 = monotonic_ns();
        let mut flush = NO_VALUE;
        if t1 >= next_flush {
            recorder.flush()?;
            flushes += 1;
            flush = monotonic_ns() - t1;
            next_flush = t1 + flush_ns;
        }
        metrics.record(&[t1 - t0, flush]);
        if t1 >= next_second {
            if hb.seq > 0 {
                metrics.write_interval()?;
            }
            hb.seq += 1;
            hb.publish_time_ns = t1;
            // cycles: the stack's messages recorded; overruns: those missed.
            let counts = recorder.counts();
            hb.cycles = counts.taps.iter().map(|t| t.received).sum();
            hb.loop_passes = counts.polls;
            hb.overruns = counts.taps.iter().map(|t| t.missed).sum();
            // A heartbeat lost while a peer restarts is sent again next second.
            let _ = heartbeat.send_copy(hb);
            next_second = t1 + 1_000_000_000;
        }
        if end.is_some_and(|e| t1 >= e)
            || stop.load(Ordering::Relaxed)
            || node.wait(options.poll_period).is_err()
        {
            break;
        }
    }
    recorder.poll()?;
    let counts = recorder.counts();
    let (recording, channels) = recorder.finish()?;
    metrics.write_interval()?;
    for tap in counts.taps.iter().filter(|t| t.missed > 0) {
        log(&format!(
            "{}: {} message(s) missed, the first after {:?} (the most waiting at one poll: {} of a buffer of {})",
            tap.channel,
            tap.missed,
            tap.first_gap.map(|g| g[0]),
            tap.largest_backlog,
            tap.buffer
        ));
    }
    log(&format!("wrote {}", recording.display()));
    let report = RecorderReport {
        recording,
        counts,
        channels,
        flushes,
        metrics_ns: metrics.summary(),
    };
    if let Some(path) = file("recorder-summary.json") {
        realtime::report::write_json(&path, &report)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(report)
}
