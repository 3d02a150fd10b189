//! The perception process: [`PerceptionLoop`] on the stack's channels, on its own
//! real-time thread.
//!
//! Threads:
//! - loop: pinned, SCHED_FIFO below the controller and the planner, memory locked (as far
//!   as the OS grants it). It takes the newest camera frame in place, skips what is
//!   malformed or too old (counted by reason), encodes the rest and publishes their
//!   embeddings; its body is [`PerceptionLoop::step`]. It allocates, locks and formats
//!   nothing; one timing sample per embedding goes to the main thread through a bounded
//!   queue it only `try_send`s to.
//! - main: records the samples into HdrHistograms and appends them once a second to
//!   `perception.hlog` in the run folder; logs skipped frames at most once a second per
//!   reason; publishes the heartbeat (loop passes, embeddings); turns SIGINT/SIGTERM into
//!   an orderly stop; at the end writes `perception-summary.json`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use realtime::Percentiles;
use realtime::clock::monotonic_ns;
use realtime::events::{EventFile, event_log_name};
use realtime::metrics::{MetricsLog, log_grown_counts, nonzero_counts};
use realtime::process::{HeartbeatPort, lock_memory_if, loop_flags};
use realtime::setup::{RealtimeGrants, prepare_loop_thread};
use serde::Serialize;
use shm_schema::messages::command_mode;
use shm_schema::transfer::survived_line;
use shm_schema::{ChannelError, StackNames, TransferError};

use crate::config::PerceptionConfig;
use crate::encoder::{Encoder, EncoderError};
pub use crate::perception_loop::{PERCEPTION_METRICS, SKIP_REASONS};
use crate::perception_loop::{
    PerceptionLink, PerceptionLoop, PerceptionPorts, PerceptionReceivers,
};

#[derive(Debug, Clone)]
pub struct PerceptionOptions {
    pub config: PerceptionConfig,
    pub names: StackNames,
    /// The plant runs in lockstep: frame ages on the wall clock are not checked.
    pub lockstep: bool,
    /// The frames' publication times are another host's clock: not checked here.
    pub foreign_clock: bool,
    /// Stop after this many embeddings.
    pub max_embeddings: Option<u64>,
    /// Folder for the interval log, the event log and the summary.
    pub run_dir: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum PerceptionProcessError {
    #[error(transparent)]
    Encoder(#[from] EncoderError),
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
    #[error("cannot start the perception thread: {0}")]
    Spawn(std::io::Error),
    #[error("the perception thread panicked")]
    Panicked,
}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct PerceptionReport {
    pub encoder: PathBuf,
    /// The encoder's identity as the embeddings carry it (hex).
    pub encoder_hash: String,
    pub kernel: &'static str,
    pub frames: u64,
    pub missed_frames: u64,
    pub embeddings: u64,
    pub not_visible: u64,
    /// Embeddings carrying the remembered target (the encoder did not see it).
    pub remembered: u64,
    /// Frames without an embedding, by reason (only reasons that occurred).
    pub skipped: Vec<(&'static str, u64)>,
    pub dropped_samples: u64,
    pub transfer_errors: u64,
    pub realtime_refusals: Vec<String>,
    pub metrics_ns: Vec<(&'static str, Percentiles)>,
}

const THREAD_STACK: usize = 8 << 20;

/// Runs perception until `max_embeddings`, `stop`, or SIGINT/SIGTERM. `log` gets the
/// human-readable lines.
pub fn run(
    options: &PerceptionOptions,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<PerceptionReport, PerceptionProcessError> {
    let encoder = Encoder::load(&options.config.encoder)?;
    let file = |name: &str| options.run_dir.as_ref().map(|dir| dir.join(name));
    let mut events =
        EventFile::create(options.run_dir.as_deref(), "perception").map_err(|source| {
            PerceptionProcessError::Write {
                path: file(&event_log_name("perception")).unwrap_or_default(),
                source,
            }
        })?;
    let outer_log = log;
    let log = &mut |line: &str| {
        outer_log(line);
        events.say(line);
    };
    let mut metrics = MetricsLog::create(
        file("perception.hlog").as_deref(),
        PERCEPTION_METRICS,
        &format!("perception pid {}", std::process::id()),
    )?;
    let memory_lock = lock_memory_if(options.config.timing.lock_memory);
    let node = options.names.node()?;
    let mut heartbeat = HeartbeatPort::open(
        &node,
        &options.names,
        "perception",
        command_mode::HOLD,
        1_000_000_000,
    )?;
    let (
        link,
        PerceptionReceivers {
            grants: grants_rx,
            samples: sample_rx,
            transfer_failures,
        },
    ) = PerceptionLink::new();
    let link = &link;
    let encoder_hash = format!("{:016x}", encoder.file_hash);
    let kernel = encoder.kernel().name();
    log(&format!(
        "encoder {} ({}x{} RGB-D -> {} floats, hash {encoder_hash}, {kernel} kernels)",
        options.config.encoder.display(),
        encoder.meta.width,
        encoder.meta.height,
        encoder.meta.embedding_len(),
    ));

    std::thread::scope(|s| {
        let handle = std::thread::Builder::new()
            .name("perception-loop".into())
            .stack_size(THREAD_STACK)
            .spawn_scoped(s, move || loop_thread(options, encoder, memory_lock, link))
            .map_err(PerceptionProcessError::Spawn)?;
        let mut grants: Option<RealtimeGrants> = None;
        let mut logged = [0u64; SKIP_REASONS.len()];
        let mut logged_missed = 0;
        let mut first_beat = true;
        let housekeeping = |grants: &mut Option<RealtimeGrants>,
                            metrics: &mut MetricsLog<3>,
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
        let report_skips = |logged: &mut [u64; SKIP_REASONS.len()],
                            logged_missed: &mut u64,
                            log: &mut dyn FnMut(&str)| {
            log_grown_counts(
                "frame(s) skipped",
                &SKIP_REASONS,
                &link.skipped,
                logged,
                log,
            );
            let missed = link.missed_frames.load(Ordering::Relaxed);
            if missed > *logged_missed {
                log(&format!(
                    "{} frame(s) never reached perception ({missed} in all)",
                    missed - *logged_missed
                ));
                *logged_missed = missed;
            }
        };
        while !handle.is_finished() {
            housekeeping(&mut grants, &mut metrics, log);
            let now = monotonic_ns();
            if heartbeat.due(now) {
                if !first_beat {
                    metrics.write_interval()?;
                    report_skips(&mut logged, &mut logged_missed, log);
                }
                first_beat = false;
                let publishing = link.publishing.load(Ordering::Relaxed);
                let failed = heartbeat.send(now, |hb| {
                    hb.mode = if publishing {
                        command_mode::TRACK
                    } else {
                        command_mode::HOLD
                    };
                    hb.cycles = link.embeddings.load(Ordering::Relaxed);
                    hb.loop_passes = link.passes.load(Ordering::Relaxed);
                    hb.overruns = link.skipped_total();
                    hb.flags = loop_flags(grants.as_ref(), !publishing, options.lockstep);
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
        handle
            .join()
            .map_err(|_| PerceptionProcessError::Panicked)??;
        housekeeping(&mut grants, &mut metrics, log);
        report_skips(&mut logged, &mut logged_missed, log);
        metrics.write_interval()?;
        let report = PerceptionReport {
            encoder: options.config.encoder.clone(),
            encoder_hash,
            kernel,
            frames: link.frames.load(Ordering::Relaxed),
            missed_frames: link.missed_frames.load(Ordering::Relaxed),
            embeddings: link.embeddings.load(Ordering::Relaxed),
            not_visible: link.not_visible.load(Ordering::Relaxed),
            remembered: link.remembered.load(Ordering::Relaxed),
            skipped: nonzero_counts(&SKIP_REASONS, &link.skipped),
            dropped_samples: link.dropped_samples.load(Ordering::Relaxed),
            transfer_errors: link.transfers.total() + heartbeat.errors(),
            realtime_refusals: grants.map(|g| g.refusals()).unwrap_or_default(),
            metrics_ns: metrics.summary(),
        };
        if let Some(path) = file("perception-summary.json") {
            realtime::report::write_json(&path, &report)
                .map_err(|source| PerceptionProcessError::Write { path, source })?;
        }
        Ok(report)
    })
}

fn loop_thread(
    options: &PerceptionOptions,
    encoder: Encoder,
    memory_lock: Result<(), String>,
    link: &PerceptionLink,
) -> Result<(), PerceptionProcessError> {
    let timing = &options.config.timing;
    link.started(prepare_loop_thread(
        timing.cpu,
        timing.priority,
        memory_lock,
    ));
    let node = options.names.node()?;
    let ports = PerceptionPorts::open(&node, &options.names)?;
    let mut perception = PerceptionLoop::new(encoder, ports, &options.config, options.lockstep);
    if options.foreign_clock {
        perception = perception.with_foreign_clock();
    }
    while !link.stop.load(Ordering::Relaxed)
        && options
            .max_embeddings
            .is_none_or(|m| perception.published() < m)
    {
        perception.step(link)?;
    }
    Ok(())
}
