//! planner binary: runs the QPNet + QP planning loop on the stack's channels until stopped
//! (SIGINT/SIGTERM) or a plan count, then prints its timing report.

use std::sync::atomic::AtomicBool;

use clap::Parser;
use planner::cli::{Args, settings};
use planner::process::{PlannerOptions, run};

fn main() -> std::process::ExitCode {
    realtime::cli::main_of("planner", run_main)
}

fn run_main() -> anyhow::Result<()> {
    let args = Args::parse();
    let config = settings(&args)?;
    args.stack.create_run_dir()?;
    let options = PlannerOptions {
        config,
        names: args.stack.names(),
        lockstep: args.lockstep,
        foreign_clock: args.foreign_clock,
        max_plans: args.max_plans,
        run_dir: args.stack.run_dir.clone(),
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
    for line in report.totals.lines(Some(&report.missed_deadlines)) {
        println!("{line}");
    }
    Ok(())
}
