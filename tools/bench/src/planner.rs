//! `vocam bench planner`: the planner in the live stack (plant-sim, rt-controller and the
//! planner in real time, the planner at `rate_hz`, woken by each measurement), one run per
//! task model, beside a reference run in the same invocation with the stand-in planner
//! (`vocam hand-plan`), whose controller jitter is the baseline; then the first task
//! planning on every new measurement, and on its own clock at the rate (`trigger =
//! "clock"`: each measurement then waits for the next tick, up to a period).
//!
//! Reported per run: the planner's network, QP and total compute time and its
//! measurement-to-plan latency (p50/p99/p99.9/max, from its `planner.hlog`), sensor to
//! torque (the controller's: from the measurement to the first torque command following
//! its plan), plans made and triggers without a plan by reason, and the controller's
//! wake-up latency and missed deadlines while it ran.

use std::path::{Path, PathBuf};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use realtime::{Percentiles, percentiles};
use serde::Serialize;

use report::intervals::read_total;
use report::summaries::{ControllerSummary, PlannerSummary, read_summary};

use crate::jitter::BenchStack;

#[derive(Debug, Clone)]
pub struct PlannerBenchConfig {
    pub seconds: f64,
    pub rate_hz: f64,
    pub tasks: Vec<planner::goal::TaskKind>,
    /// Folder with the release binaries (plant-sim, rt-controller, planner, vocam).
    pub bin_dir: PathBuf,
    pub out_dir: PathBuf,
    /// The network the planner runs (`--model`; one task only); the task's default model if
    /// none.
    pub model: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct PlannerBenchRow {
    /// "hand-plan (reference)" or the task.
    pub what: String,
    pub plans: u64,
    pub triggers: u64,
    pub skipped: Vec<(String, u64)>,
    pub network_ns: Option<Percentiles>,
    pub qp_ns: Option<Percentiles>,
    pub compute_ns: Option<Percentiles>,
    pub measurement_to_plan_ns: Option<Percentiles>,
    pub sensor_to_torque_ns: Option<Percentiles>,
    pub controller_wake_latency_ns: Percentiles,
    pub controller_missed_deadlines: u64,
    pub realtime_refusals: Vec<String>,
}

/// What is run: the stand-in planner, or the planner for a task at the configured rate or
/// on every new measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Run {
    HandPlan,
    Planner(planner::goal::TaskKind),
    OnMeasurement(planner::goal::TaskKind),
    OnClock(planner::goal::TaskKind),
}

/// The scenario each run uses, copied into `dir` with its duration stretched past the run
/// (the targets then stay at their last position), so the plant runs for the whole time.
fn scenario(run: Run, seconds: f64, dir: &std::path::Path) -> anyhow::Result<PathBuf> {
    use planner::goal::TaskKind;
    let source = match run {
        Run::Planner(TaskKind::Obstacle) => "scenarios/obstacle.toml",
        Run::Planner(TaskKind::Pose) => "scenarios/moving.toml",
        _ => "scenarios/reach.toml",
    };
    let text = std::fs::read_to_string(source).with_context(|| format!("reading {source}"))?;
    let mut table: toml::Table = text.parse().with_context(|| format!("parsing {source}"))?;
    table.insert("duration_s".into(), (seconds + 30.0).into());
    let path = dir.join("scenario.toml");
    realtime::report::write_atomically(&path, toml::to_string(&table)?.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// One live run: plant-sim, rt-controller and the planner (or hand-plan).
fn run(cfg: &PlannerBenchConfig, what: Run, bar: &ProgressBar) -> anyhow::Result<PlannerBenchRow> {
    let tag = match what {
        Run::HandPlan => "hand-plan".to_string(),
        Run::Planner(t) => t.name().to_string(),
        Run::OnMeasurement(t) => format!("{}-on-measurement", t.name()),
        Run::OnClock(t) => format!("{}-on-clock", t.name()),
    };
    let mut stack = BenchStack::new(&cfg.bin_dir, &cfg.out_dir, "vbplan", &tag)?;
    let scenario_path = scenario(what, cfg.seconds, stack.run_dir())?;
    let scenario_arg = scenario_path.to_string_lossy().into_owned();
    let (task, rate, trigger) = match what {
        Run::HandPlan => (None, String::new(), ""),
        Run::Planner(t) => (Some(t), cfg.rate_hz.to_string(), "measurement"),
        Run::OnMeasurement(t) => (Some(t), "0".to_string(), "measurement"),
        Run::OnClock(t) => (Some(t), cfg.rate_hz.to_string(), "clock"),
    };
    // As the stack runs it (assets/stack.toml): the plant on the controller's core, below
    // it. Unpinned at normal priority it shared CPU 0 with the planner, which then
    // preempted it at the plant's own measurements and made the controller's states late.
    stack.start(
        "plant-sim",
        &[
            "--scenario",
            &scenario_arg,
            "--cpu",
            "1",
            "--priority",
            "70",
        ],
    )?;
    stack.start("rt-controller", &[])?;
    let model = cfg.model.as_ref().map(|p| p.display().to_string());
    match task {
        Some(t) => {
            let mut args = vec!["--task", t.name(), "--rate-hz", &rate, "--trigger", trigger];
            if let Some(model) = &model {
                args.extend(["--model", model.as_str()]);
            }
            stack.start("planner", &args)?
        }
        None => stack.start_vocam("hand-plan")?,
    }
    let run_dir = stack.run_then_stop(bar, cfg.seconds)?;
    let controller: ControllerSummary = read_summary(&run_dir, "rt-controller-summary.json")?;
    let mut row = PlannerBenchRow {
        what: match what {
            Run::HandPlan => "hand-plan (reference)".into(),
            Run::Planner(t) => format!("{} at {} Hz", t.name(), cfg.rate_hz),
            Run::OnMeasurement(t) => format!("{}, one plan per measurement", t.name()),
            Run::OnClock(t) => format!("{} at {} Hz on its clock", t.name(), cfg.rate_hz),
        },
        plans: 0,
        triggers: 0,
        skipped: Vec::new(),
        network_ns: None,
        qp_ns: None,
        compute_ns: None,
        measurement_to_plan_ns: None,
        sensor_to_torque_ns: None,
        controller_wake_latency_ns: percentiles(&read_total(
            &run_dir.join("rt-controller.hlog"),
            "wake_latency",
        )?),
        controller_missed_deadlines: controller.missed_deadlines.total,
        realtime_refusals: controller.realtime_refusals,
    };
    if task.is_some() {
        let summary: PlannerSummary = read_summary(&run_dir, "planner-summary.json")?;
        row.plans = summary.plans;
        row.triggers = summary.triggers;
        row.skipped = summary.skipped;
        let hlog = run_dir.join("planner.hlog");
        let metric = |tag: &str| read_total(&hlog, tag).map(|h| Some(percentiles(&h)));
        row.network_ns = metric("network")?;
        row.qp_ns = metric("qp")?;
        row.compute_ns = metric("compute")?;
        row.measurement_to_plan_ns = metric("measurement_to_plan")?;
        row.sensor_to_torque_ns = Some(percentiles(&read_total(
            &run_dir.join("rt-controller.hlog"),
            "sensor_to_torque",
        )?));
        for line in summary.realtime_refusals {
            row.realtime_refusals.push(format!("planner: {line}"));
        }
    }
    Ok(row)
}

pub fn bench_planner(cfg: &PlannerBenchConfig) -> anyhow::Result<Vec<PlannerBenchRow>> {
    std::fs::create_dir_all(&cfg.out_dir)
        .with_context(|| format!("creating {}", cfg.out_dir.display()))?;
    // The reference, each task at the rate, and the first task on every measurement and on
    // its own clock at the rate (the measurement's wait for the tick).
    let mut runs = vec![Run::HandPlan];
    runs.extend(cfg.tasks.iter().map(|t| Run::Planner(*t)));
    runs.extend(cfg.tasks.first().map(|t| Run::OnMeasurement(*t)));
    runs.extend(cfg.tasks.first().map(|t| Run::OnClock(*t)));
    let bar = ProgressBar::new(runs.len() as u64 * (cfg.seconds * 1000.0) as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:24} [{bar:30}] {elapsed}/{duration} ETA {eta}")
            .expect("constant template")
            .progress_chars("=> "),
    );
    let mut rows = Vec::new();
    for what in runs {
        bar.set_message(format!("{what:?}"));
        rows.push(run(cfg, what, &bar)?);
    }
    bar.finish_and_clear();
    Ok(rows)
}

pub fn to_markdown(rows: &[PlannerBenchRow]) -> String {
    let us = |ns: u64| format!("{:.1}", ns as f64 / 1000.0);
    let cells = |p: &Option<Percentiles>| match p {
        Some(p) => format!(
            "{} / {} / {} / {}",
            us(p.p50),
            us(p.p99),
            us(p.p99_9),
            us(p.max)
        ),
        None => "-".into(),
    };
    let mut out = String::from(
        "| run | plans | network p50/p99/p99.9/max (us) | QP | total compute | measurement to plan | sensor to torque | controller wake p50/p99/p99.9/max (us) | missed deadlines |\n|---|---:|---|---|---|---|---|---|---:|\n",
    );
    for r in rows {
        let c = &r.controller_wake_latency_ns;
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} / {} / {} / {} | {} |\n",
            r.what,
            r.plans,
            cells(&r.network_ns),
            cells(&r.qp_ns),
            cells(&r.compute_ns),
            cells(&r.measurement_to_plan_ns),
            cells(&r.sensor_to_torque_ns),
            us(c.p50),
            us(c.p99),
            us(c.p99_9),
            us(c.max),
            r.controller_missed_deadlines
        ));
    }
    for r in rows.iter().filter(|r| !r.skipped.is_empty()) {
        let list: Vec<String> = r
            .skipped
            .iter()
            .map(|(why, n)| format!("{n} x {why}"))
            .collect();
        out.push_str(&format!(
            "\n{}: triggers without a plan: {}",
            r.what,
            list.join(", ")
        ));
    }
    out.push('\n');
    out
}

/// The planner at --rate-hz in the live stack, one run per task model, beside a
/// hand-plan reference run.
#[derive(Debug, clap::Args)]
pub struct PlannerBenchArgs {
    /// Seconds per run.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// The planner's rate (the stack's default: 50); woken by 200 Hz motion capture it
    /// plans at most once per measurement (the clock run plans at the rate itself).
    #[arg(long, default_value_t = 50.0)]
    rate_hz: f64,
    /// Task models to run, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "reach,obstacle,pose")]
    tasks: Vec<planner::goal::TaskKind>,
    #[arg(long, default_value = "runs/bench-planner")]
    out: PathBuf,
    /// Instead of the live stack: the planner's step with the hard Cartesian rows against
    /// the same step without them, on the states of closed-loop episodes (one thread,
    /// alternating), `--episodes` per task from `--seed`.
    #[arg(long)]
    offline: bool,
    #[arg(long, default_value_t = 40)]
    episodes: usize,
    #[arg(long, default_value_t = 21)]
    seed: u64,
    /// The network the planner runs instead of the task's default model (with one task in
    /// `--tasks`).
    #[arg(long)]
    model: Option<PathBuf>,
}

impl PlannerBenchArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let (seconds, rate_hz) = (self.seconds, self.rate_hz);
        anyhow::ensure!(
            seconds.is_finite() && seconds >= 1.0,
            "--seconds must be >= 1"
        );
        anyhow::ensure!(
            !(self.offline && self.model.is_some()),
            "--model is for the live runs (--offline runs the tasks' default models)"
        );
        anyhow::ensure!(
            self.model.is_none() || self.tasks.len() == 1,
            "--model is one task's network: give one task in --tasks, not {:?}",
            self.tasks
        );
        realtime::cli::warn_if_debug_build();
        if self.offline {
            let rows = crate::planner_rows::bench_rows(Path::new("."), self.episodes, self.seed)?;
            println!(
                "bench planner --offline: {} episodes per task, seed {}, one thread, the step with and without the Cartesian rows alternating on the same states\n",
                self.episodes, self.seed
            );
            print!("{}", crate::planner_rows::to_markdown(&rows));
            std::fs::create_dir_all(&self.out)
                .with_context(|| format!("creating {}", self.out.display()))?;
            return Ok(realtime::cli::write_json_to(
                Some(&self.out.join("planner-rows.json")),
                &rows,
            )?);
        }
        let cfg = PlannerBenchConfig {
            seconds,
            rate_hz,
            tasks: self.tasks,
            bin_dir: realtime::cli::bin_dir().context("locating the running binary")?,
            out_dir: self.out.clone(),
            model: self.model,
        };
        let rows = bench_planner(&cfg)?;
        println!(
            "bench planner: {seconds} s per run, planner at {rate_hz} Hz, live stack in real time\n"
        );
        print!("{}", to_markdown(&rows));
        for row in &rows {
            for line in &row.realtime_refusals {
                println!("WARNING ({}): {line}", row.what);
            }
        }
        Ok(realtime::cli::write_json_to(
            Some(&self.out.join("planner.json")),
            &rows,
        )?)
    }
}
