//! rt-controller binary: runs the 1 kHz loop on the stack's channels until stopped
//! (SIGINT/SIGTERM) or a cycle count, then prints its timing report.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use clap::Parser;
use realtime::cli::{LoopArgs, StackArgs};
use rt_controller::config::{ControllerConfig, CycleTrigger};
use rt_controller::process::{ControllerOptions, run};

#[derive(Parser)]
#[command(about = "The 1 kHz inverse-dynamics torque loop of the vocam stack")]
struct Args {
    /// Robot description (URDF).
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: PathBuf,
    /// Controller settings (TOML).
    #[arg(long, default_value = "assets/controller.toml")]
    config: PathBuf,
    #[command(flatten)]
    stack: StackArgs,
    #[command(flatten)]
    placement: LoopArgs,
    /// One cycle per new robot state (with `plant-sim --lockstep`) instead of on the clock.
    #[arg(long)]
    lockstep: bool,
    /// With --lockstep: the planner's lockstep period (s of simulated time); at each state
    /// on that grid the cycle waits for the plan made from that state, so the lockstep
    /// stack is deterministic.
    #[arg(long, requires = "lockstep")]
    lockstep_plan_period_s: Option<f64>,
    /// Stop after this many cycles.
    #[arg(long)]
    max_cycles: Option<u64>,
    /// What starts a real-time cycle: each robot state, or the clock (overrides
    /// loop.trigger).
    #[arg(long, value_parser = ["state", "clock"])]
    trigger: Option<String>,
}

fn main() -> std::process::ExitCode {
    realtime::cli::main_of("rt-controller", run_main)
}

fn run_main() -> anyhow::Result<()> {
    let args = Args::parse();
    let mut config = ControllerConfig::from_file(&args.config)?;
    args.placement
        .override_settings(&mut config.timing.cpu, &mut config.timing.priority);
    match args.trigger.as_deref() {
        Some("state") => config.timing.trigger = CycleTrigger::State,
        Some("clock") => config.timing.trigger = CycleTrigger::Clock,
        _ => {}
    }
    args.stack.create_run_dir()?;
    let lockstep_plan_period_ns = match args.lockstep_plan_period_s {
        Some(p) if p.is_finite() && p >= 1e-3 => Some((p * 1e9).round() as u64),
        Some(p) => anyhow::bail!("--lockstep-plan-period-s {p}: must be at least 0.001 s"),
        None => None,
    };
    let options = ControllerOptions {
        urdf: args.urdf.clone(),
        config,
        names: args.stack.names(),
        lockstep: args.lockstep,
        lockstep_plan_period_ns,
        max_cycles: args.max_cycles,
        run_dir: args.stack.run_dir.clone(),
    };
    eprintln!(
        "rt-controller: {} mode, prefix '{}', root '{}'",
        if args.lockstep {
            "lockstep"
        } else if options.config.timing.trigger == CycleTrigger::State {
            "real-time, a cycle per robot state"
        } else {
            "real-time, on its own clock"
        },
        args.stack.prefix,
        args.stack.root
    );
    let stop = AtomicBool::new(false);
    let report = run(&options, &stop, &mut |line| {
        eprintln!("rt-controller: {line}")
    })?;
    let c = &report.counters;
    println!(
        "rt-controller: stopped after {} cycles, {} commands ({} clamped to the effort limits), mode {}; {} plans and {} states rejected, {} mode changes, {} overspeed stops",
        c.cycles,
        c.commands,
        c.saturated_commands,
        report.final_mode,
        c.rejected_plans,
        c.rejected_states,
        c.mode_changes,
        c.overspeed_stops
    );
    if report.lockstep_plan_timeouts > 0 {
        println!(
            "  {} lockstep planning states left without their plan (waited {} s each)",
            report.lockstep_plan_timeouts,
            rt_controller::control_loop::LOCKSTEP_PLAN_TIMEOUT_NS as f64 * 1e-9
        );
    }
    for line in report.totals.lines(Some(&report.missed_deadlines)) {
        println!("{line}");
    }
    Ok(())
}
