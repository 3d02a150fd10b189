//! planner binary: runs the QPNet + QP planning loop on the stack's channels until stopped
//! (SIGINT/SIGTERM) or a plan count, then prints its timing report.

use std::sync::atomic::AtomicBool;

use anyhow::Context;
use clap::Parser;
use planner::cli::{Args, settings};
use planner::process::{PlannerOptions, run};
use shm_schema::StackNames;

fn main() -> std::process::ExitCode {
    match run_main() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("planner: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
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
    for (reason, count) in &report.implausible {
        println!("  embeddings refused, last accepted goal held: {count} x {reason}");
    }
    for line in realtime::metrics::summary_lines(&report.metrics_ns, &report.missed_deadlines) {
        println!("{line}");
    }
    for line in &report.realtime_refusals {
        println!("  WARNING: {line}");
    }
    Ok(())
}
