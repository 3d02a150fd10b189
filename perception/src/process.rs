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

use std::convert::Infallible;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use realtime::metrics::{log_grown_count, log_grown_counts, nonzero_counts};
use realtime::process::prelude::*;
use serde::Serialize;
use shm_schema::prelude::*;

use crate::config::PerceptionConfig;
use crate::encoder::{Encoder, EncoderError};
pub use crate::perception_loop::{PERCEPTION_METRICS, SKIP_REASONS};
use crate::perception_loop::{PerceptionLink, PerceptionLoop, PerceptionPorts};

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
    Process(#[from] ProcessError),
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
    /// Samples lost, transfers survived, real-time refusals, metrics.
    #[serde(flatten)]
    pub totals: ProcessTotals,
}

/// Perception's part of the skeleton's supervision: its heartbeat, its rate-limited skip
/// lines.
struct PerceptionHooks<'a> {
    link: &'a PerceptionLink,
    lockstep: bool,
    logged: [u64; SKIP_REASONS.len()],
    logged_missed: u64,
}

impl LoopHooks<Infallible> for PerceptionHooks<'_> {
    fn describe(&mut self, event: &Infallible) -> String {
        match *event {}
    }

    fn beat(&mut self, hb: &mut Heartbeat, grants: Option<&RealtimeGrants>) {
        let link = self.link;
        let publishing = link.publishing.load(Ordering::Relaxed);
        hb.mode = if publishing {
            command_mode::TRACK
        } else {
            command_mode::HOLD
        };
        hb.cycles = link.embeddings.load(Ordering::Relaxed);
        hb.loop_passes = link.passes.load(Ordering::Relaxed);
        hb.overruns = link.skipped_total();
        hb.flags = loop_flags(grants, !publishing, self.lockstep);
    }

    // Once a second, one line per reason that grew.
    fn each_second(&mut self, say: &mut dyn FnMut(&str)) {
        let link = self.link;
        log_grown_counts(
            "frame(s) skipped",
            &SKIP_REASONS,
            &link.skipped,
            &mut self.logged,
            say,
        );
        log_grown_count(
            "frame(s) never reached perception",
            &link.missed_frames,
            &mut self.logged_missed,
            say,
        );
    }
}

/// Runs perception until `max_embeddings`, `stop`, or SIGINT/SIGTERM. `log` gets the
/// human-readable lines.
pub fn run(
    options: &PerceptionOptions,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<PerceptionReport, PerceptionProcessError> {
    let encoder = Encoder::load(&options.config.encoder)?;
    let mut process = ProcessBuilder::new("perception", &options.names)
        .run_dir(options.run_dir.as_deref())
        .heartbeat_mode(command_mode::HOLD)
        .create(PERCEPTION_METRICS, log)?;
    let memory_lock = lock_memory_if(options.config.timing.lock_memory);
    let (link, receivers) = PerceptionLink::new();
    let link = &link;
    let encoder_hash = format!("{:016x}", encoder.file_hash);
    let kernel = encoder.kernel().name();
    process.say(&format!(
        "encoder {} ({}x{} RGB-D -> {} floats, hash {encoder_hash}, {kernel} kernels)",
        options.config.encoder.display(),
        encoder.meta.width,
        encoder.meta.height,
        encoder.meta.embedding_len(),
    ));
    let mut hooks = PerceptionHooks {
        link,
        lockstep: options.lockstep,
        logged: [0; SKIP_REASONS.len()],
        logged_missed: 0,
    };
    std::thread::scope(|s| {
        let thread = "perception-loop";
        let handle = spawn_named(s, thread, move || {
            loop_thread(options, encoder, memory_lock, link)
        })?;
        process.supervise(thread, handle, &link.shared, &receivers, stop, &mut hooks)??;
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
            totals: process.totals(&link.shared),
        };
        process.write_summary(&report)?;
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
    link.shared
        .prepare_this_thread(timing.cpu, timing.priority, memory_lock);
    let node = options.names.node()?;
    let ports = PerceptionPorts::open(&node, &options.names)?;
    let mut perception = PerceptionLoop::new(encoder, ports, &options.config, options.lockstep);
    if options.foreign_clock {
        perception = perception.with_foreign_clock();
    }
    while !link.shared.stopping()
        && options
            .max_embeddings
            .is_none_or(|m| perception.published() < m)
    {
        perception.step(link)?;
    }
    Ok(())
}
