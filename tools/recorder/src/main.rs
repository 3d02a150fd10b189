//! recorder binary: records every channel of a stack into `run.mcap` until stopped
//! (SIGINT/SIGTERM) or `--max-seconds`, then prints what it wrote.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use clap::Parser;
use recorder::process::{RecorderOptions, run};
use shm_schema::StackNames;

#[derive(Parser)]
#[command(about = "The recorder of the vocam stack: every channel into an MCAP file")]
struct Args {
    /// iceoryx2 prefix of the stack's shared-memory files.
    #[arg(long, default_value = "vocam_")]
    prefix: String,
    /// Root of the stack's service names.
    #[arg(long, default_value = "vocam")]
    root: String,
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
    /// Folder for the event log, recorder.hlog, the summary and (by default) run.mcap.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Accepted from the supervisor and ignored: the recorder runs at normal priority
    /// wherever the OS puts it.
    #[arg(long, hide = true)]
    cpu: Option<usize>,
    #[arg(long, hide = true)]
    priority: Option<i32>,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    let rate_ok = args.view_rate_hz.is_finite() && args.view_rate_hz > 0.0;
    if !rate_ok || args.poll_ms == 0 || args.flush_ms == 0 {
        eprintln!(
            "recorder: error: --view-rate-hz ({}), --poll-ms ({}) and --flush-ms ({}) must be positive",
            args.view_rate_hz, args.poll_ms, args.flush_ms
        );
        return std::process::ExitCode::FAILURE;
    }
    if let Some(dir) = &args.run_dir
        && let Err(e) = std::fs::create_dir_all(dir)
    {
        eprintln!("recorder: error: creating {}: {e}", dir.display());
        return std::process::ExitCode::FAILURE;
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.run_dir.clone().unwrap_or_default().join("run.mcap"));
    let options = RecorderOptions {
        names: StackNames::new(args.prefix, args.root),
        urdf: args.urdf,
        out,
        poll_period: Duration::from_millis(args.poll_ms),
        flush_period: Duration::from_millis(args.flush_ms),
        view_rate_hz: args.view_rate_hz,
        max_seconds: args.max_seconds,
        run_dir: args.run_dir,
    };
    let stop = AtomicBool::new(false);
    match run(&options, &stop, &mut |line| eprintln!("recorder: {line}")) {
        Ok(report) => {
            println!(
                "recorder: {} in {} polls, {} flushes",
                report.recording.display(),
                report.counts.polls,
                report.flushes
            );
            for c in report.channels.iter().filter(|c| c.messages > 0) {
                println!("  {:24} {:8} messages  {}", c.topic, c.messages, c.schema);
            }
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("recorder: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
