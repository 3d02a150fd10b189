//! The planner's command line and the settings it makes: the process runs with them, and
//! the supervisor reads the same from a stack description's planner arguments (to judge
//! a run by the task and pose offset the planner really plans for).

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;

use realtime::cli::{LoopArgs, StackArgs};

use crate::config::PlannerConfig;

#[derive(Parser)]
#[command(about = "The QPNet + QP planner of the vocam stack")]
pub struct Args {
    /// Planner settings (TOML).
    #[arg(long, default_value = "assets/planner.toml")]
    pub config: PathBuf,
    /// Task (overrides `task`; the model follows unless --model is given).
    #[arg(long)]
    pub task: Option<String>,
    /// The network (overrides `model`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Where the goal comes from: motion_capture or vision (overrides `goal_source`; the
    /// model follows unless --model is given).
    #[arg(long)]
    pub goal_source: Option<String>,
    /// Plans per second, 0 for one per new measurement (overrides loop.rate_hz); woken by
    /// measurements, at most one per measurement.
    #[arg(long)]
    pub rate_hz: Option<f64>,
    /// What starts a plan: measurement (each published goal measurement on the rate's
    /// grid) or clock (the loop's own clock at the rate) (overrides loop.trigger).
    #[arg(long)]
    pub trigger: Option<String>,
    #[command(flatten)]
    pub stack: StackArgs,
    /// The planning thread's core and priority (overriding loop.cpu, loop.priority).
    #[command(flatten)]
    pub placement: LoopArgs,
    /// Plan on the simulated clock of a lockstep plant.
    #[arg(long)]
    pub lockstep: bool,
    /// The measurements come over a link from another host, whose clock is not this
    /// one's: a goal's age is judged on the plant's simulated clock (against the newest
    /// state), and a state's delay on the way is left to the controller's plan-age limit.
    #[arg(long)]
    pub foreign_clock: bool,
    /// Stop after this many plans.
    #[arg(long)]
    pub max_plans: Option<u64>,
}

/// The settings file with the command line's overrides, checked again as a whole.
pub fn settings(args: &Args) -> anyhow::Result<PlannerConfig> {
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
        if let Some(trigger) = &args.trigger {
            timing.insert("trigger".into(), trigger.clone().into());
        }
        if let Some(cpu) = args.placement.cpu {
            timing.insert("cpu".into(), (cpu as i64).into());
        }
        if let Some(priority) = args.placement.priority {
            timing.insert("priority".into(), i64::from(priority).into());
        }
    }
    text = toml::to_string(&table)?;
    Ok(PlannerConfig::from_toml(&text, &args.config)?)
}
