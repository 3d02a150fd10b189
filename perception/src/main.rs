//! perception binary: encodes the stack's camera frames into image embeddings until
//! stopped (SIGINT/SIGTERM) or an embedding count, then prints its report.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use clap::Parser;
use perception::config::PerceptionConfig;
use perception::process::{PerceptionOptions, run};
use realtime::cli::{LoopArgs, StackArgs};

#[derive(Parser)]
#[command(about = "The perception process of the vocam stack: RGB-D frames to image embeddings")]
struct Args {
    /// Perception settings (TOML).
    #[arg(long, default_value = "assets/perception.toml")]
    config: PathBuf,
    /// The encoder (overrides `encoder`).
    #[arg(long)]
    encoder: Option<PathBuf>,
    #[command(flatten)]
    stack: StackArgs,
    #[command(flatten)]
    placement: LoopArgs,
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
}

fn main() -> std::process::ExitCode {
    realtime::cli::main_of("perception", run_main)
}

fn run_main() -> anyhow::Result<()> {
    let args = Args::parse();
    let mut config = PerceptionConfig::load(&args.config)?;
    if let Some(encoder) = &args.encoder {
        config.encoder = encoder.clone();
    }
    args.placement
        .override_settings(&mut config.timing.cpu, &mut config.timing.priority);
    args.stack.create_run_dir()?;
    let options = PerceptionOptions {
        config,
        names: args.stack.names(),
        lockstep: args.lockstep,
        foreign_clock: args.foreign_clock,
        max_embeddings: args.max_embeddings,
        run_dir: args.stack.run_dir.clone(),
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
    for line in report.totals.lines(None) {
        println!("{line}");
    }
    Ok(())
}
