//! `vocam bench sync`: how well the controller's cycle is locked to the plant's step. The
//! plant and the controller run in real time on the stack's layout (the plant's physics
//! thread on the controller's core, below it) with hand-given plans, once per cycle
//! trigger: each robot state (`--trigger state`, the plant's notification) and the
//! controller's own clock (`--trigger clock`), taking turns in rounds so the machine's
//! noise bursts fall on both alike.
//!
//! Figures per trigger: the share of the plant's steps whose newest command answered the
//! state published just before them (the plant's `command_lag` is 0), the state-to-command
//! round trip (from publishing a state to the start of the step that receives the command
//! answering it: about a step when on time, so it says little on its own), the age of the
//! state the controller used, and the controller's compute time. Output: a table, JSON
//! and an SVG of the round-trip distributions.

use std::path::PathBuf;

use anyhow::Context;
use hdrhistogram::Histogram;
use indicatif::{ProgressBar, ProgressStyle};
use realtime::{Percentiles, percentiles};
use report::intervals::read_total;
use serde::Serialize;

use crate::jitter::BenchStack;

/// The stack's layout (`assets/stack.toml`): the plant below the controller on one core
/// (`--plant-cpu` moves the plant).
const CPU: &str = "1";
const PLANT_PRIORITY: &str = "70";
const CONTROLLER_PRIORITY: &str = "80";

#[derive(Debug, Clone, Serialize)]
pub struct SyncRow {
    pub trigger: &'static str,
    pub steps: u64,
    /// Share of the plant's steps whose command answered the state published just before.
    pub answered_within_one_step: f64,
    /// The most steps a command in force lagged the latest state by.
    pub largest_lag_steps: u64,
    pub round_trip_ns: Percentiles,
    pub state_age_ns: Percentiles,
    pub controller_compute_ns: Percentiles,
}

/// A distribution with its label, for the plot.
type NamedHistogram = (String, Histogram<u64>);

struct Sums {
    lag: Histogram<u64>,
    round_trip: Histogram<u64>,
    state_age: Histogram<u64>,
    compute: Histogram<u64>,
}

/// One round of plant + controller (`trigger`) + hand-plan for `seconds`.
fn round(
    bin_dir: &std::path::Path,
    out_dir: &std::path::Path,
    plant_cpu: usize,
    trigger: &str,
    seconds: f64,
    tag: &str,
    bar: &ProgressBar,
) -> anyhow::Result<Sums> {
    let mut stack = BenchStack::new(bin_dir, out_dir, "vsync", tag)?;
    let plant_cpu = plant_cpu.to_string();
    stack.start(
        "plant-sim",
        &[
            "--no-camera",
            "--cpu",
            &plant_cpu,
            "--priority",
            PLANT_PRIORITY,
        ],
    )?;
    stack.start(
        "rt-controller",
        &[
            "--trigger",
            trigger,
            "--cpu",
            CPU,
            "--priority",
            CONTROLLER_PRIORITY,
        ],
    )?;
    stack.start_vocam("hand-plan")?;
    let run_dir = stack.run_then_stop(bar, seconds)?;
    Ok(Sums {
        lag: read_total(&run_dir.join("plant-sim.hlog"), "command_lag")?,
        round_trip: read_total(&run_dir.join("plant-sim.hlog"), "command_round_trip")?,
        state_age: read_total(&run_dir.join("rt-controller.hlog"), "state_age")?,
        compute: read_total(&run_dir.join("rt-controller.hlog"), "cycle_compute")?,
    })
}

pub fn bench_sync(
    bin_dir: &std::path::Path,
    out_dir: &std::path::Path,
    plant_cpu: usize,
    seconds: f64,
    rounds: u32,
    step_ns: u64,
) -> anyhow::Result<(Vec<SyncRow>, Vec<NamedHistogram>)> {
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let triggers = ["state", "clock"];
    let bar = ProgressBar::new((seconds * 1000.0) as u64 * triggers.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:24} [{bar:30}] {elapsed}/{duration} ETA {eta}")
            .expect("constant template")
            .progress_chars("=> "),
    );
    let round_s = seconds / rounds.max(1) as f64;
    let mut sums: Vec<Option<Sums>> = triggers.iter().map(|_| None).collect();
    for r in 0..rounds.max(1) {
        for (k, trigger) in triggers.iter().enumerate() {
            bar.set_message(format!("trigger {trigger}, round {}", r + 1));
            let s = round(
                bin_dir,
                out_dir,
                plant_cpu,
                trigger,
                round_s,
                &format!("{trigger}-{}", r + 1),
                &bar,
            )?;
            match &mut sums[k] {
                None => sums[k] = Some(s),
                Some(total) => {
                    total.lag.add(&s.lag)?;
                    total.round_trip.add(&s.round_trip)?;
                    total.state_age.add(&s.state_age)?;
                    total.compute.add(&s.compute)?;
                }
            }
        }
    }
    bar.finish_and_clear();
    let mut rows = Vec::new();
    let mut plots = Vec::new();
    for (trigger, s) in triggers.iter().zip(sums) {
        let s = s.expect("at least one round");
        let lag = report::run::CommandLag::of(&s.lag, step_ns);
        rows.push(SyncRow {
            trigger,
            steps: lag.steps,
            answered_within_one_step: lag.on_time_share(),
            largest_lag_steps: lag.largest_steps,
            round_trip_ns: percentiles(&s.round_trip),
            state_age_ns: percentiles(&s.state_age),
            controller_compute_ns: percentiles(&s.compute),
        });
        plots.push((format!("trigger {trigger}"), s.round_trip));
    }
    Ok((rows, plots))
}

pub fn to_markdown(rows: &[SyncRow]) -> String {
    let us = |ns: u64| format!("{:.1}", ns as f64 / 1000.0);
    let mut out = String::from(
        "| trigger | steps | answered within one step | largest lag (steps) | round trip p50 / p99 / p99.9 / max us | state age p50 / p99 us | controller compute p50 / p99 us |\n|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let (rt, age, c) = (&r.round_trip_ns, &r.state_age_ns, &r.controller_compute_ns);
        out += &format!(
            "| {} | {} | {:.3}% | {} | {} / {} / {} / {} | {} / {} | {} / {} |\n",
            r.trigger,
            r.steps,
            100.0 * r.answered_within_one_step,
            r.largest_lag_steps,
            us(rt.p50),
            us(rt.p99),
            us(rt.p99_9),
            us(rt.max),
            us(age.p50),
            us(age.p99),
            us(c.p50),
            us(c.p99)
        );
    }
    out
}

/// The controller's cycle against the plant's step, per trigger (each state, or its own
/// clock), on the stack's layout with hand-given plans.
#[derive(Debug, clap::Args)]
pub struct SyncBenchArgs {
    /// Seconds per trigger, split over the rounds.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Rounds the triggers take turns in.
    #[arg(long, default_value_t = 6)]
    rounds: u32,
    /// Core of the plant's physics thread (the controller's is CPU 1).
    #[arg(long, default_value_t = 1)]
    plant_cpu: usize,
    /// Folder for the run logs, sync.json and sync.svg.
    #[arg(long, default_value = "runs/bench-sync")]
    out: PathBuf,
}

impl SyncBenchArgs {
    pub fn run(self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.seconds.is_finite() && self.seconds >= 2.0,
            "--seconds must be >= 2"
        );
        anyhow::ensure!(self.rounds >= 1, "--rounds must be >= 1");
        realtime::cli::warn_if_debug_build();
        let (rows, plots) = bench_sync(
            &realtime::cli::bin_dir().context("locating the running binary")?,
            &self.out,
            self.plant_cpu,
            self.seconds,
            self.rounds,
            1_000_000,
        )?;
        println!(
            "bench sync: {} s per trigger in {} alternating rounds; plant-sim on CPU {} (FIFO {PLANT_PRIORITY}), rt-controller on CPU {CPU} (FIFO {CONTROLLER_PRIORITY}), hand-given plans\n",
            self.seconds, self.rounds, self.plant_cpu
        );
        print!("{}", to_markdown(&rows));
        realtime::cli::write_json_to(Some(&self.out.join("sync.json")), &rows)?;
        report::svg::plot_latency_distributions(
            "state-to-command round trip at the plant",
            &plots,
            &self.out.join("sync.svg"),
        )?;
        println!("plot: {}", self.out.join("sync.svg").display());
        Ok(())
    }
}
