//! `vocam bench jitter`: wake-up lateness of the controller's 1 kHz loop, running with the
//! plant (and hand-given plans) in real time, beside this machine's floor measured in the
//! same run: a minimal loop that only sleeps to absolute 1 kHz deadlines with the same
//! pinning and SCHED_FIFO priority (what cyclictest measures). Each is measured idle and
//! with load: a busy process pinned to every other core.
//!
//! This machine's stalls come in bursts, so the two loops take turns in `rounds` rounds
//! (floor, stack, floor, stack, ...) and each one's figures are the sum of its rounds:
//! a burst then falls on both alike, not on whichever ran at the time.
//!
//! Output: a table (p50/p99/p99.9/max, missed deadlines and longest streak), the ratio of
//! the controller's p99.9 to the floor's, JSON, and an SVG plot of the latency
//! distributions (HdrHistogram-style percentile axis).

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use indicatif::{ProgressBar, ProgressStyle};
use realtime::clock::monotonic_ns;
use realtime::setup::{lock_memory, prepare_loop_thread};
use realtime::{CycleTimer, MissedDeadlines, Percentiles, percentiles};
use report::intervals::{histogram, read_total};
use serde::Serialize;

#[derive(Debug, Clone)]
pub struct JitterConfig {
    /// Seconds per loop and load condition, split over `rounds`.
    pub seconds: f64,
    pub rounds: u32,
    pub cpu: usize,
    pub priority: i32,
    /// Folder with the release binaries (plant-sim, rt-controller, vocam).
    pub bin_dir: PathBuf,
    pub out_dir: PathBuf,
}

#[derive(Debug, Clone, Serialize)]
pub struct JitterRow {
    pub what: &'static str,
    pub load: bool,
    pub cycles: u64,
    pub wake_latency_ns: Percentiles,
    pub missed_deadlines: MissedDeadlines,
    pub realtime_refusals: Vec<String>,
}

/// Kills its children on drop (a benchmark interrupted halfway leaves nothing running).
pub(crate) struct Children(pub(crate) Vec<Child>);

impl Drop for Children {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Children {
    /// SIGTERM to all in reverse start order (planner, controller, plant), so each writes
    /// its logs; an unclean exit fails the `tag` run.
    pub(crate) fn stop(&mut self, tag: &str) -> anyhow::Result<()> {
        for child in self.0.iter().rev() {
            terminate(child);
        }
        for mut child in self.0.drain(..) {
            let status = child.wait()?;
            if !status.success() {
                bail!("a stack process failed in the {tag} run: {status}");
            }
        }
        Ok(())
    }
}

fn terminate(child: &Child) {
    // SAFETY: kill(2) with our own child's pid and a valid signal.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
}

/// Busy processes pinned to every core but `cpu`, for `seconds`.
fn start_load(cfg: &JitterConfig) -> anyhow::Result<Children> {
    let cores = core_affinity::get_core_ids().unwrap_or_default();
    let mut children = Vec::new();
    for core in cores.iter().filter(|c| c.id != cfg.cpu) {
        children.push(
            Command::new(cfg.bin_dir.join("vocam"))
                .args([
                    "bench",
                    "burn",
                    "--cpu",
                    &core.id.to_string(),
                    "--seconds",
                    &(2.0 * cfg.seconds + 60.0).to_string(),
                ])
                .spawn()
                .context("starting the load")?,
        );
    }
    if children.is_empty() {
        bail!("no core other than {} to load", cfg.cpu);
    }
    Ok(Children(children))
}

/// Spins on `cpu` for `seconds` (the load of the jitter benchmark).
pub fn burn(cpu: usize, seconds: f64) -> anyhow::Result<()> {
    let _ = realtime::setup::pin_to_cpu(cpu);
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let mut x = 0u64;
    while Instant::now() < end {
        for _ in 0..10_000 {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
    }
    Ok(())
}

pub(crate) fn tick(bar: &ProgressBar, seconds: f64) {
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    while Instant::now() < end {
        std::thread::sleep(Duration::from_millis(100));
        bar.inc(100);
    }
}

/// The floor: a thread that only sleeps to 1 kHz deadlines, set up like the controller.
fn floor(
    cfg: &JitterConfig,
    seconds: f64,
    bar: &ProgressBar,
) -> anyhow::Result<(JitterRow, Histogram<u64>)> {
    let (cpu, priority) = (cfg.cpu, cfg.priority);
    let lock = lock_memory();
    let ticker = bar.clone();
    let handle = std::thread::Builder::new()
        .name("floor".into())
        .spawn(move || {
            let grants = prepare_loop_thread(Some(cpu), priority, lock);
            let mut h = histogram();
            let mut missed = MissedDeadlines::default();
            let mut timer = CycleTimer::new(1_000_000);
            let end = monotonic_ns() + (seconds * 1e9) as u64;
            let mut cycles = 0u64;
            while monotonic_ns() < end {
                let wake = timer.wait();
                h.saturating_record(wake.latency_ns().max(1));
                missed.record(&wake);
                cycles += 1;
                if cycles.is_multiple_of(100) {
                    ticker.inc(100);
                }
            }
            (h, missed, cycles, grants.refusals())
        })
        .context("starting the floor thread")?;
    let (h, missed, cycles, refusals) = handle
        .join()
        .map_err(|_| anyhow::anyhow!("the floor thread panicked"))?;
    Ok((
        JitterRow {
            what: "floor (sleep-only SCHED_FIFO loop)",
            load: false,
            cycles,
            wake_latency_ns: percentiles(&h),
            missed_deadlines: missed,
            realtime_refusals: refusals,
        },
        h,
    ))
}

/// plant-sim + rt-controller + vocam hand-plan for `seconds`; the controller's figures.
fn stack(
    cfg: &JitterConfig,
    seconds: f64,
    tag: &str,
    bar: &ProgressBar,
) -> anyhow::Result<(JitterRow, Histogram<u64>)> {
    let run_dir = cfg.out_dir.join(tag);
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let prefix = format!("vjitter{}_{tag}_", std::process::id());
    let names = shm_schema::StackNames::new(prefix.clone(), "vocam");
    let spawn = |bin: &str, args: &[&str]| -> anyhow::Result<Child> {
        Command::new(cfg.bin_dir.join(bin))
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", cfg.bin_dir.join(bin).display()))
    };
    let run_dir_s = run_dir.to_string_lossy().into_owned();
    let cpu = cfg.cpu.to_string();
    let priority = cfg.priority.to_string();
    let mut children = Children(Vec::new());
    children.0.push(spawn(
        "plant-sim",
        &[
            "--prefix",
            &prefix,
            "--scenario",
            "scenarios/reach.toml",
            "--run-dir",
            &run_dir_s,
        ],
    )?);
    children.0.push(spawn(
        "rt-controller",
        &[
            "--prefix",
            &prefix,
            // The loop's lateness after its own deadlines, what the floor measures too
            // (`vocam bench sync` compares it with the state-triggered cycle).
            "--trigger",
            "clock",
            "--cpu",
            &cpu,
            "--priority",
            &priority,
            "--run-dir",
            &run_dir_s,
        ],
    )?);
    children
        .0
        .push(spawn("vocam", &["hand-plan", "--prefix", &prefix])?);
    tick(bar, seconds);
    children.stop(tag)?;
    names.remove_shared_memory_files();
    let summary: serde_json::Value = serde_json::from_slice(
        &std::fs::read(run_dir.join("rt-controller-summary.json"))
            .context("reading the controller's summary")?,
    )?;
    let h = read_total(&run_dir.join("rt-controller.hlog"), "wake_latency")?;
    let missed = MissedDeadlines::from_counts(
        summary["missed_deadlines"]["total"].as_u64().unwrap_or(0),
        summary["missed_deadlines"]["longest_streak"]
            .as_u64()
            .unwrap_or(0),
    );
    let refusals = summary["realtime_refusals"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default();
    Ok((
        JitterRow {
            what: "rt-controller with plant-sim and hand-plan",
            load: false,
            cycles: summary["cycles"].as_u64().unwrap_or(0),
            wake_latency_ns: percentiles(&h),
            missed_deadlines: missed,
            realtime_refusals: refusals,
        },
        h,
    ))
}

/// Adds one round's figures to the sum of the rounds so far.
fn merge(
    sum: &mut Option<(JitterRow, Histogram<u64>)>,
    round: (JitterRow, Histogram<u64>),
) -> anyhow::Result<()> {
    match sum {
        None => *sum = Some(round),
        Some((row, h)) => {
            h.add(&round.1)?;
            row.cycles += round.0.cycles;
            row.missed_deadlines = MissedDeadlines::from_counts(
                row.missed_deadlines.total + round.0.missed_deadlines.total,
                row.missed_deadlines
                    .longest_streak
                    .max(round.0.missed_deadlines.longest_streak),
            );
            for line in round.0.realtime_refusals {
                if !row.realtime_refusals.contains(&line) {
                    row.realtime_refusals.push(line);
                }
            }
        }
    }
    Ok(())
}

pub struct JitterResult {
    pub rows: Vec<JitterRow>,
    pub histograms: Vec<(String, Histogram<u64>)>,
}

pub fn bench_jitter(cfg: &JitterConfig) -> anyhow::Result<JitterResult> {
    std::fs::create_dir_all(&cfg.out_dir)
        .with_context(|| format!("creating {}", cfg.out_dir.display()))?;
    let phase_ms = (cfg.seconds * 1000.0) as u64;
    anyhow::ensure!(cfg.rounds >= 1, "at least one round");
    let bar = ProgressBar::new(4 * phase_ms);
    bar.set_style(
        ProgressStyle::with_template("{msg:24} [{bar:30}] {elapsed}/{duration} ETA {eta}")
            .expect("constant template")
            .progress_chars("=> "),
    );
    let mut rows = Vec::new();
    let mut histograms = Vec::new();
    let round_s = cfg.seconds / cfg.rounds.max(1) as f64;
    for load in [false, true] {
        let _load = if load { Some(start_load(cfg)?) } else { None };
        let suffix = if load { "with load" } else { "idle" };
        let mut floor_sum: Option<(JitterRow, Histogram<u64>)> = None;
        let mut stack_sum: Option<(JitterRow, Histogram<u64>)> = None;
        for round in 0..cfg.rounds.max(1) {
            bar.set_message(format!("floor, {suffix}, round {}", round + 1));
            merge(&mut floor_sum, floor(cfg, round_s, &bar)?)?;
            bar.set_message(format!("controller, {suffix}, round {}", round + 1));
            let tag = format!("stack-{}-{}", if load { "load" } else { "idle" }, round + 1);
            merge(&mut stack_sum, stack(cfg, round_s, &tag, &bar)?)?;
        }
        for (name, sum) in [("floor", floor_sum), ("rt-controller", stack_sum)] {
            let (mut row, h) = sum.expect("at least one round");
            row.load = load;
            row.wake_latency_ns = percentiles(&h);
            histograms.push((format!("{name}, {suffix}"), h));
            rows.push(row);
        }
    }
    bar.finish_and_clear();
    Ok(JitterResult { rows, histograms })
}

pub fn to_markdown(rows: &[JitterRow]) -> String {
    let us = |ns: u64| format!("{:.1}", ns as f64 / 1000.0);
    let mut out = String::from(
        "| loop | load | cycles | p50 us | p99 us | p99.9 us | max us | missed | longest streak |\n|---|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let p = &r.wake_latency_ns;
        out += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.what,
            if r.load { "other core busy" } else { "idle" },
            r.cycles,
            us(p.p50),
            us(p.p99),
            us(p.p99_9),
            us(p.max),
            r.missed_deadlines.total,
            r.missed_deadlines.longest_streak
        );
    }
    for load in [false, true] {
        let pick = |prefix: &str| {
            rows.iter()
                .find(|r| r.load == load && r.what.starts_with(prefix))
        };
        if let (Some(f), Some(c)) = (pick("floor"), pick("rt-controller")) {
            out += &format!(
                "\n{}: controller p99.9 / floor p99.9 = {:.2}",
                if load { "with load" } else { "idle" },
                c.wake_latency_ns.p99_9 as f64 / f.wake_latency_ns.p99_9.max(1) as f64
            );
        }
    }
    out.push('\n');
    out
}

/// Wake-up lateness of rt-controller running with the plant, beside a sleep-only
/// SCHED_FIFO 1 kHz loop (the machine's floor), idle and with the other cores busy.
#[derive(Debug, clap::Args)]
pub struct JitterBenchArgs {
    /// Seconds per loop and load condition (four in all).
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Rounds the loops take turns in (noise bursts then hit both alike).
    #[arg(long, default_value_t = 6)]
    rounds: u32,
    /// Core of the loops (the load goes to every other core).
    #[arg(long, default_value_t = 1)]
    cpu: usize,
    #[arg(long, default_value_t = 80)]
    priority: i32,
    /// Folder for the run logs, jitter.json and jitter.svg.
    #[arg(long, default_value = "runs/bench-jitter")]
    out: PathBuf,
}

impl JitterBenchArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let JitterBenchArgs {
            seconds,
            rounds,
            cpu,
            priority,
            out,
        } = self;
        anyhow::ensure!(
            seconds.is_finite() && seconds >= 1.0,
            "--seconds must be >= 1"
        );
        anyhow::ensure!((1..=99).contains(&priority), "--priority must be 1..=99");
        report::cli::warn_if_debug_build();
        anyhow::ensure!(rounds >= 1, "--rounds must be >= 1");
        let cfg = JitterConfig {
            seconds,
            rounds,
            cpu,
            priority,
            bin_dir: report::cli::bin_dir()?,
            out_dir: out.clone(),
        };
        let result = bench_jitter(&cfg)?;
        println!(
            "bench jitter: {seconds} s per loop and load condition in {rounds} alternating rounds, loops on CPU {cpu} at SCHED_FIFO {priority}\n"
        );
        print!("{}", to_markdown(&result.rows));
        for row in &result.rows {
            for line in &row.realtime_refusals {
                println!("WARNING ({}): {line}", row.what);
            }
        }
        report::cli::write_json_to(Some(&out.join("jitter.json")), &result.rows)?;
        report::svg::plot_latency_distributions(
            "1 kHz loop wake-up latency after the deadline",
            &result.histograms,
            &out.join("jitter.svg"),
        )?;
        println!("plot: {}", out.join("jitter.svg").display());
        Ok(())
    }
}

/// Busy loop pinned to a core (the load of `bench jitter`).
#[derive(Debug, clap::Args)]
pub struct BurnArgs {
    #[arg(long)]
    cpu: usize,
    #[arg(long)]
    seconds: f64,
}

impl BurnArgs {
    pub fn run(self) -> anyhow::Result<()> {
        burn(self.cpu, self.seconds)
    }
}
