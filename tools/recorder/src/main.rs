//! recorder binary: records every channel of a stack into `run.mcap` until stopped
//! (SIGINT/SIGTERM) or `--max-seconds`, then prints what it wrote.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use clap::Parser;
use realtime::cli::StackArgs;
use recorder::process::{RecorderOptions, run};

#[derive(Parser)]
#[command(about = "The recorder of the vocam stack: every channel into an MCAP file")]
struct Args {
    #[command(flatten)]
    stack: StackArgs,
    /// Pin the recorder (both its threads) to this core, at normal priority: off the
    /// cores of SCHED_FIFO loops, which leave a thread at normal priority 5% of the time
    /// when they run flat out (lockstep).
    #[arg(long)]
    cpu: Option<usize>,
    /// It runs at normal priority (a priority given is ignored).
    #[arg(long = "priority", hide = true)]
    _priority: Option<i32>,
    /// The recording (default: run.mcap in --run-dir, else in the current folder).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The robot description (link frames of the recording's transforms).
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: PathBuf,
    /// Time between two polls of the channels (ms).
    #[arg(long, default_value_t = 5)]
    poll_ms: u64,
    /// Time between two flushes: a killed recorder loses at most this much (ms).
    #[arg(long, default_value_t = 1000)]
    flush_ms: u64,
    /// Largest rate of the views (link frames, plan path, target, obstacles), Hz.
    #[arg(long, default_value_t = 50.0)]
    view_rate_hz: f64,
    /// Stop after this many seconds.
    #[arg(long)]
    max_seconds: Option<f64>,
}

fn main() -> std::process::ExitCode {
    realtime::cli::main_of("recorder", run_main)
}

fn run_main() -> anyhow::Result<()> {
    let args = Args::parse();
    let rate_ok = args.view_rate_hz.is_finite() && args.view_rate_hz > 0.0;
    anyhow::ensure!(
        rate_ok && args.poll_ms > 0 && args.flush_ms > 0,
        "--view-rate-hz ({}), --poll-ms ({}) and --flush-ms ({}) must be positive",
        args.view_rate_hz,
        args.poll_ms,
        args.flush_ms
    );
    args.stack.create_run_dir()?;
    let run_dir = args.stack.run_dir.clone();
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| run_dir.clone().unwrap_or_default().join("run.mcap"));
    let options = RecorderOptions {
        names: args.stack.names(),
        urdf: args.urdf,
        out,
        poll_period: Duration::from_millis(args.poll_ms),
        flush_period: Duration::from_millis(args.flush_ms),
        view_rate_hz: args.view_rate_hz,
        max_seconds: args.max_seconds,
        run_dir,
        cpu: args.cpu,
    };
    let stop = AtomicBool::new(false);
    let report = run(&options, &stop, &mut |line| eprintln!("recorder: {line}"))?;
    println!(
        "recorder: {} in {} polls, {} flushes",
        report.recording.display(),
        report.counts.polls,
        report.flushes
    );
    for c in report.channels.iter().filter(|c| c.messages > 0) {
        println!("  {:24} {:8} messages  {}", c.topic, c.messages, c.schema);
    }
    Ok(())
}
