//! planner binary: runs the QPNet + QP planning loop on the stack's channels until stopped
//! (SIGINT/SIGTERM) or a plan count, then prints its timing report.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use anyhow::Context;
use clap::Parser;
use planner::config::PlannerConfig;
use planner::process::{PlannerOptions, run};
use shm_schema::StackNames;

#[derive(Parser)]
#[command(about = "The QPNet + QP planner of the vocam stack")]
struct Args {
    /// Planner settings (TOML).
    #[arg(long, default_value = "assets/planner.toml")]
    config: PathBuf,
    /// Task (overrides `task`; the model follows unless --model is given).
    #[arg(long)]
    task: Option<String>,
    /// The network (overrides `model`).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Where the goal comes from: motion_capture or vision (overrides `goal_source`; the
    /// model follows unless --model is given).
    #[arg(long)]
    goal_source: Option<String>,
    /// Plans per second, 0 for one per new measurement (overrides loop.rate_hz).
    #[arg(long)]
    rate_hz: Option<f64>,
    /// iceoryx2 prefix of the stack's shared-memory files.
    #[arg(long, default_value = "vocam_")]
    prefix: String,
    /// Root of the stack's service names.
    #[arg(long, default_value = "vocam")]
    root: String,
    /// Plan on the simulated clock of a lockstep plant.
    #[arg(long)]
    lockstep: bool,
    /// The measurements come over a link from another host, whose clock is not this
    /// one's: a goal's age is judged on the plant's simulated clock (against the newest
    /// state), and a state's delay on the way is left to the controller's plan-age limit.
    #[arg(long)]
    foreign_clock: bool,
    /// Stop after this many plans.
    #[arg(long)]
    max_plans: Option<u64>,
    /// Pin the planning thread to this CPU (overrides loop.cpu).
    #[arg(long)]
    cpu: Option<usize>,
    /// SCHED_FIFO priority, 0 for none (overrides loop.priority).
    #[arg(long)]
    priority: Option<i32>,
    /// Folder for planner.hlog (timing, one interval a second) and the summary.
    #[arg(long)]
    run_dir: Option<PathBuf>,
}

fn main() -> std::process::ExitCode {
    match run_main() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("planner: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// The settings file with the command line's overrides, checked again as a whole.
fn settings(args: &Args) -> anyhow::Result<PlannerConfig> {
    let mut text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("reading planner settings {}", args.config.display()))?;
    let mut table: toml::Table = text
        .parse()
        .with_context(|| format!("planner settings {}", args.config.display()))?;
    if let Some(task) = &args.task {
        table.insert("task".into(), task.clone().into());
        if args.model.is_none() {
            table.remove("model");
        }
    }
    if let Some(source) = &args.goal_source {
        table.insert("goal_source".into(), source.clone().into());
        if args.model.is_none() {
            table.remove("model");
        }
    }
    if let Some(model) = &args.model {
        table.insert("model".into(), model.display().to_string().into());
    }
    if let Some(toml::Value::Table(timing)) = table.get_mut("loop") {
        if let Some(rate) = args.rate_hz {
            timing.insert("rate_hz".into(), rate.into());
        }
        if let Some(cpu) = args.cpu {
            timing.insert("cpu".into(), (cpu as i64).into());
        }
        if let Some(priority) = args.priority {
            timing.insert("priority".into(), i64::from(priority).into());
        }
    }
    text = toml::to_string(&table)?;
    Ok(PlannerConfig::from_toml(&text, &args.config)?)
}

fn run_main() -> anyhow::Result<()> {
    let args = Args::parse();
    let config = settings(&args)?;
    if let Some(dir) = &args.run_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let options = PlannerOptions {
        config,
        names: StackNames::new(args.prefix.clone(), args.root.clone()),
        lockstep: args.lockstep,
        foreign_clock: args.foreign_clock,
        max_plans: args.max_plans,
        run_dir: args.run_dir.clone(),
    };
    let stop = AtomicBool::new(false);
    let report = run(&options, &stop, &mut |line| eprintln!("planner: {line}"))?;
    println!(
        "planner: stopped after {} triggers, {} plans ({} task)",
        report.triggers, report.plans, report.task
    );
    for (reason, count) in &report.skipped {
        println!("  without a plan: {count} x {reason}");
    }
    for line in realtime::metrics::summary_lines(&report.metrics_ns, &report.missed_deadlines) {
        println!("{line}");
    }
    for line in &report.realtime_refusals {
        println!("  WARNING: {line}");
    }
    Ok(())
}
