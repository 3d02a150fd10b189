//! perception binary: encodes the stack's camera frames into image embeddings until
//! stopped (SIGINT/SIGTERM) or an embedding count, then prints its report.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use anyhow::Context;
use clap::Parser;
use perception::config::PerceptionConfig;
use perception::process::{PerceptionOptions, run};
use shm_schema::StackNames;

#[derive(Parser)]
#[command(about = "The perception process of the vocam stack: RGB-D frames to image embeddings")]
struct Args {
    /// Perception settings (TOML).
    #[arg(long, default_value = "assets/perception.toml")]
    config: PathBuf,
    /// The encoder (overrides `encoder`).
    #[arg(long)]
    encoder: Option<PathBuf>,
    /// iceoryx2 prefix of the stack's shared-memory files.
    #[arg(long, default_value = "vocam_")]
    prefix: String,
    /// Root of the stack's service names.
    #[arg(long, default_value = "vocam")]
    root: String,
    /// The plant runs in lockstep (frame ages on the wall clock are not checked).
    #[arg(long)]
    lockstep: bool,
    /// The frames come over a link from another host, whose clock is not this one's: their
    /// age is not checked here (the planner, on the camera's host, checks the embedding's
    /// frame time on that host's clock).
    #[arg(long)]
    foreign_clock: bool,
    /// Stop after this many embeddings.
    #[arg(long)]
    max_embeddings: Option<u64>,
    /// Pin the encoding thread to this CPU (overrides loop.cpu).
    #[arg(long)]
    cpu: Option<usize>,
    /// SCHED_FIFO priority, 0 for none (overrides loop.priority).
    #[arg(long)]
    priority: Option<i32>,
    /// Folder for perception.hlog (timing, one interval a second), events and the summary.
    #[arg(long)]
    run_dir: Option<PathBuf>,
}

fn main() -> std::process::ExitCode {
    match run_main() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("perception: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run_main() -> anyhow::Result<()> {
    let args = Args::parse();
    let mut config = PerceptionConfig::load(&args.config)?;
    if let Some(encoder) = &args.encoder {
        config.encoder = encoder.clone();
    }
    if args.cpu.is_some() {
        config.timing.cpu = args.cpu;
    }
    if let Some(priority) = args.priority {
        if !(0..=99).contains(&priority) {
            anyhow::bail!("--priority {priority}: must lie in 0..=99 (0: no SCHED_FIFO)");
        }
        config.timing.priority = priority;
    }
    if let Some(dir) = &args.run_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let options = PerceptionOptions {
        config,
        names: StackNames::new(args.prefix.clone(), args.root.clone()),
        lockstep: args.lockstep,
        foreign_clock: args.foreign_clock,
        max_embeddings: args.max_embeddings,
        run_dir: args.run_dir.clone(),
    };
    let stop = AtomicBool::new(false);
    let report = run(&options, &stop, &mut |line| eprintln!("perception: {line}"))?;
    println!(
        "perception: stopped after {} frames, {} embeddings ({} target not visible, {} with the target remembered, {} frames missed)",
        report.frames,
        report.embeddings,
        report.not_visible,
        report.remembered,
        report.missed_frames
    );
    for (reason, count) in &report.skipped {
        println!("  skipped: {count} x {reason}");
    }
    for (name, p) in report.metrics_ns.iter().filter(|(_, p)| p.count > 0) {
        println!("  {name:18} {p}");
    }
    for line in &report.realtime_refusals {
        println!("  WARNING: {line}");
    }
    Ok(())
}
