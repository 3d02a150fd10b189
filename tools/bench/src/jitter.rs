//! `vocam bench jitter`: wake-up lateness of the controller's 1 kHz loop, running with the
//! plant (and hand-given plans) in real time, beside this machine's floor measured in the
//! same run: cyclictest (Debian's rt-tests, when installed) with the same core, priority
//! and interval, and the project's own minimal loop that only sleeps to absolute 1 kHz
//! deadlines with the same set-up. Each is measured idle and with load: a busy process
//! pinned to every other core. For the whole run `/dev/cpu_dma_latency` is held at 0, as
//! cyclictest does by itself, so every loop measured sees the same idle states.
//!
//! This machine's stalls come in bursts, so the loops take turns in `rounds` rounds
//! (floor, cyclictest, stack, floor, ...) and each one's figures are the sum of its rounds:
//! a burst then falls on all alike, not on whichever ran at the time. The timed threads do
//! nothing but wait and record; the progress bar is ticked from the main thread.
//!
//! Output: a table (p50/p99/p99.9/max, missed deadlines and longest streak), the ratios of
//! the controller's p99.9 to cyclictest's (the target: 1.5 at most) and to the floor's,
//! JSON, and an SVG plot of the latency distributions (HdrHistogram-style percentile axis).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use indicatif::{ProgressBar, ProgressStyle};
use realtime::clock::monotonic_ns;
use realtime::setup::{hold_cpu_wake_latency_zero, lock_memory, prepare_loop_thread};
use realtime::{CycleTimer, MissedDeadlines, Percentiles, percentiles};
use report::intervals::{histogram, read_total};
use report::summaries::{ControllerSummary, read_summary};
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
    /// Lets the children run for `seconds` (ticking `bar`), then [`Self::stop`]s them and
    /// removes the shared-memory files of their stack `names`.
    pub(crate) fn run_then_stop(
        &mut self,
        bar: &ProgressBar,
        seconds: f64,
        tag: &str,
        names: &shm_schema::StackNames,
    ) -> anyhow::Result<()> {
        tick(bar, seconds);
        self.stop(tag)?;
        names.remove_shared_memory_files();
        Ok(())
    }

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

/// One benchmark run's stack: its folder `<out>/<tag>`, an iceoryx2 prefix of its own, and
/// the processes started on it (killed if the run is abandoned).
pub(crate) struct BenchStack<'a> {
    bin_dir: &'a Path,
    run_dir: PathBuf,
    run_dir_arg: String,
    prefix: String,
    tag: String,
    children: Children,
}

impl<'a> BenchStack<'a> {
    /// Run `tag` of the benchmark whose prefixes start with `bench`; makes its folder.
    pub(crate) fn new(
        bin_dir: &'a Path,
        out_dir: &Path,
        bench: &str,
        tag: &str,
    ) -> anyhow::Result<Self> {
        let run_dir = out_dir.join(tag);
        std::fs::create_dir_all(&run_dir)
            .with_context(|| format!("creating {}", run_dir.display()))?;
        Ok(Self {
            bin_dir,
            run_dir_arg: run_dir.to_string_lossy().into_owned(),
            run_dir,
            prefix: format!("{bench}{}_{tag}_", std::process::id()),
            tag: tag.to_string(),
            children: Children(Vec::new()),
        })
    }

    pub(crate) fn run_dir(&self) -> &Path {
        &self.run_dir
    }

    /// Starts process `bin` on the stack: `--prefix`, then `args`, then `--run-dir`.
    pub(crate) fn start(&mut self, bin: &str, args: &[&str]) -> anyhow::Result<()> {
        let mut all = vec!["--prefix", self.prefix.as_str()];
        all.extend_from_slice(args);
        all.extend(["--run-dir", self.run_dir_arg.as_str()]);
        let child = spawn_logged(self.bin_dir, &self.run_dir, bin, &all)?;
        self.children.0.push(child);
        Ok(())
    }

    /// Starts `vocam <command>` on the stack (hand-plan: no files of its own).
    pub(crate) fn start_vocam(&mut self, command: &str) -> anyhow::Result<()> {
        let child = spawn_logged(
            self.bin_dir,
            &self.run_dir,
            "vocam",
            &[command, "--prefix", &self.prefix],
        )?;
        self.children.0.push(child);
        Ok(())
    }

    /// Lets the stack run for `seconds`, stops it ([`Children::run_then_stop`]); returns
    /// its folder.
    pub(crate) fn run_then_stop(
        mut self,
        bar: &ProgressBar,
        seconds: f64,
    ) -> anyhow::Result<PathBuf> {
        let names = shm_schema::StackNames::new(self.prefix.clone(), "vocam");
        self.children
            .run_then_stop(bar, seconds, &self.tag, &names)?;
        Ok(self.run_dir)
    }
}

/// Starts `bin` from `bin_dir` with `args`, its stderr (where the processes log) going to
/// `<bin>.log` in `run_dir` (`<subcommand>.log` for `vocam`), so a failed run can be read
/// afterwards.
pub(crate) fn spawn_logged(
    bin_dir: &Path,
    run_dir: &Path,
    bin: &str,
    args: &[&str],
) -> anyhow::Result<Child> {
    let name = if bin == "vocam" {
        args.first().copied().unwrap_or(bin)
    } else {
        bin
    };
    let log_path = run_dir.join(format!("{name}.log"));
    let log = std::fs::File::create(&log_path)
        .with_context(|| format!("creating {}", log_path.display()))?;
    Command::new(bin_dir.join(bin))
        .args(args)
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .with_context(|| format!("starting {}", bin_dir.join(bin).display()))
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
            }
            (h, missed, cycles, grants.refusals())
        })
        .context("starting the floor thread")?;
    tick(bar, seconds);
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
    let mut stack = BenchStack::new(&cfg.bin_dir, &cfg.out_dir, "vjitter", tag)?;
    let cpu = cfg.cpu.to_string();
    let priority = cfg.priority.to_string();
    stack.start("plant-sim", &["--scenario", "scenarios/reach.toml"])?;
    stack.start(
        "rt-controller",
        &[
            // The loop's lateness after its own deadlines, what the floor measures too
            // (`vocam bench sync` compares it with the state-triggered cycle).
            "--trigger",
            "clock",
            "--cpu",
            &cpu,
            "--priority",
            &priority,
        ],
    )?;
    stack.start_vocam("hand-plan")?;
    let run_dir = stack.run_then_stop(bar, seconds)?;
    let summary: ControllerSummary = read_summary(&run_dir, "rt-controller-summary.json")?;
    let h = read_total(&run_dir.join("rt-controller.hlog"), "wake_latency")?;
    Ok((
        JitterRow {
            what: "rt-controller with plant-sim and hand-plan",
            load: false,
            cycles: summary.cycles,
            wake_latency_ns: percentiles(&h),
            missed_deadlines: summary.missed_deadlines,
            realtime_refusals: summary.realtime_refusals,
        },
        h,
    ))
}

/// The target: the controller's p99.9 lateness at most this many times cyclictest's.
pub const CYCLICTEST_TARGET_RATIO: f64 = 1.5;

/// The histogram's range in cyclictest (us): later wake-ups are only counted as overflows.
const CYCLICTEST_RANGE_US: u64 = 20_000;
const CYCLICTEST_ROW: &str = "cyclictest (rt-tests)";

/// Whether `cyclictest` can be run (Debian's rt-tests is installed).
fn cyclictest_installed() -> bool {
    Command::new("cyclictest")
        .arg("--help")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok()
}

/// cyclictest on the same core, at the same priority and interval, for `seconds` (whole
/// seconds, at least one), memory locked: its latency histogram read back.
fn cyclictest(
    cfg: &JitterConfig,
    seconds: f64,
    tag: &str,
    bar: &ProgressBar,
) -> anyhow::Result<(JitterRow, Histogram<u64>)> {
    let hist_path = cfg.out_dir.join(format!("{tag}.hist"));
    let log_path = cfg.out_dir.join(format!("{tag}.log"));
    let log = std::fs::File::create(&log_path)
        .with_context(|| format!("creating {}", log_path.display()))?;
    let seconds = seconds.round().max(1.0) as u64;
    let mut child = Children(vec![
        Command::new("cyclictest")
            .args([
                "-m",
                "-q",
                "-a",
                &cfg.cpu.to_string(),
                "-p",
                &cfg.priority.to_string(),
                "-i",
                "1000",
                "-D",
                &seconds.to_string(),
                "-h",
                &CYCLICTEST_RANGE_US.to_string(),
                &format!("--histfile={}", hist_path.display()),
            ])
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .context("starting cyclictest")?,
    ]);
    tick(bar, seconds as f64);
    let status = child.0[0].wait()?;
    child.0.clear();
    if !status.success() {
        bail!(
            "cyclictest failed ({status}); its output: {}",
            log_path.display()
        );
    }
    let text = std::fs::read_to_string(&hist_path)
        .with_context(|| format!("reading {}", hist_path.display()))?;
    let h =
        parse_cyclictest_histogram(&text).with_context(|| format!("{}", hist_path.display()))?;
    // A wake-up a whole interval late or more is a missed deadline to the other loops; the
    // histogram does not say how they ran together, so no streak.
    let missed = h.count_between(1_000_000, u64::MAX);
    Ok((
        JitterRow {
            what: CYCLICTEST_ROW,
            load: false,
            cycles: h.len(),
            wake_latency_ns: percentiles(&h),
            missed_deadlines: MissedDeadlines::from_counts(missed, 0),
            realtime_refusals: Vec::new(),
        },
        h,
    ))
}

/// cyclictest's `--histfile` (one `<us> <count>` line per microsecond, then `#` lines) as
/// a histogram in ns. Overflows (beyond the histogram's range) are recorded at the maximum
/// it reports, so the tail is never lighter than measured.
fn parse_cyclictest_histogram(text: &str) -> anyhow::Result<Histogram<u64>> {
    let mut h = histogram();
    let mut max_us = None;
    let mut overflows = 0;
    let field = |line: &str, key: &str| -> Option<anyhow::Result<u64>> {
        let rest = line.strip_prefix(key)?;
        Some(
            rest.split_whitespace()
                .next()
                .unwrap_or("")
                .parse::<u64>()
                .with_context(|| format!("'{line}': no number after '{key}'")),
        )
    };
    for (n, line) in text.lines().enumerate() {
        if let Some(v) = field(line, "# Max Latencies:") {
            max_us = Some(v?);
        } else if let Some(v) = field(line, "# Histogram Overflows:") {
            overflows = v?;
        } else if !line.starts_with('#') && !line.trim().is_empty() {
            let mut parts = line.split_whitespace();
            let (Some(us), Some(count), None) = (parts.next(), parts.next(), parts.next()) else {
                bail!("line {}: '{line}' is not '<us> <count>'", n + 1);
            };
            let us: u64 = us
                .parse()
                .with_context(|| format!("line {}: latency '{us}'", n + 1))?;
            let count: u64 = count
                .parse()
                .with_context(|| format!("line {}: count '{count}'", n + 1))?;
            if count > 0 {
                h.saturating_record_n((us * 1000).max(1), count);
            }
        }
    }
    if overflows > 0 {
        let max_us = max_us.context("overflows but no '# Max Latencies:' line")?;
        h.saturating_record_n((max_us * 1000).max(1), overflows);
    }
    anyhow::ensure!(!h.is_empty(), "no latency recorded");
    Ok(h)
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
    /// Why `/dev/cpu_dma_latency` could not be held at 0, if it could not.
    pub wake_latency_refusal: Option<String>,
}

pub fn bench_jitter(cfg: &JitterConfig) -> anyhow::Result<JitterResult> {
    std::fs::create_dir_all(&cfg.out_dir)
        .with_context(|| format!("creating {}", cfg.out_dir.display()))?;
    let hold = hold_cpu_wake_latency_zero();
    let phase_ms = (cfg.seconds * 1000.0) as u64;
    anyhow::ensure!(cfg.rounds >= 1, "at least one round");
    let with_cyclictest = cyclictest_installed();
    let loops = if with_cyclictest { 3 } else { 2 };
    let bar = ProgressBar::new(2 * loops * phase_ms);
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
        let mut cyclictest_sum: Option<(JitterRow, Histogram<u64>)> = None;
        let mut stack_sum: Option<(JitterRow, Histogram<u64>)> = None;
        let condition = if load { "load" } else { "idle" };
        for round in 0..cfg.rounds.max(1) {
            bar.set_message(format!("floor, {suffix}, round {}", round + 1));
            merge(&mut floor_sum, floor(cfg, round_s, &bar)?)?;
            if with_cyclictest {
                bar.set_message(format!("cyclictest, {suffix}, round {}", round + 1));
                let tag = format!("cyclictest-{condition}-{}", round + 1);
                merge(&mut cyclictest_sum, cyclictest(cfg, round_s, &tag, &bar)?)?;
            }
            bar.set_message(format!("controller, {suffix}, round {}", round + 1));
            let tag = format!("stack-{condition}-{}", round + 1);
            merge(&mut stack_sum, stack(cfg, round_s, &tag, &bar)?)?;
        }
        for (name, sum) in [
            ("floor", floor_sum),
            ("cyclictest", cyclictest_sum),
            ("rt-controller", stack_sum),
        ] {
            let Some((mut row, h)) = sum else {
                continue; // cyclictest not installed
            };
            row.load = load;
            row.wake_latency_ns = percentiles(&h);
            histograms.push((format!("{name}, {suffix}"), h));
            rows.push(row);
        }
    }
    bar.finish_and_clear();
    Ok(JitterResult {
        rows,
        histograms,
        wake_latency_refusal: hold.err(),
    })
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
            if r.what == CYCLICTEST_ROW {
                "n/a".to_string()
            } else {
                r.missed_deadlines.longest_streak.to_string()
            }
        );
    }
    for load in [false, true] {
        let pick = |prefix: &str| {
            rows.iter()
                .find(|r| r.load == load && r.what.starts_with(prefix))
        };
        let ratio = |c: &JitterRow, f: &JitterRow| {
            c.wake_latency_ns.p99_9 as f64 / f.wake_latency_ns.p99_9.max(1) as f64
        };
        let condition = if load { "with load" } else { "idle" };
        if let (Some(t), Some(c)) = (pick("cyclictest"), pick("rt-controller")) {
            let r = ratio(c, t);
            out += &format!(
                "\n{condition}: controller p99.9 / cyclictest p99.9 = {r:.2} (target <= {CYCLICTEST_TARGET_RATIO}: {})",
                if r <= CYCLICTEST_TARGET_RATIO {
                    "reached"
                } else {
                    "NOT reached"
                }
            );
        }
        if let (Some(f), Some(c)) = (pick("floor"), pick("rt-controller")) {
            out += &format!(
                "\n{condition}: controller p99.9 / floor p99.9 = {:.2}",
                ratio(c, f)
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
        realtime::cli::warn_if_debug_build();
        anyhow::ensure!(rounds >= 1, "--rounds must be >= 1");
        let cfg = JitterConfig {
            seconds,
            rounds,
            cpu,
            priority,
            bin_dir: realtime::cli::bin_dir().context("locating the running binary")?,
            out_dir: out.clone(),
        };
        let result = bench_jitter(&cfg)?;
        println!(
            "bench jitter: {seconds} s per loop and load condition in {rounds} alternating rounds, loops on CPU {cpu} at SCHED_FIFO {priority}\n"
        );
        match &result.wake_latency_refusal {
            None => println!("/dev/cpu_dma_latency held at 0 us for the whole run"),
            Some(why) => println!("WARNING: CPU wake-up latency not held at 0: {why}"),
        }
        if !result.rows.iter().any(|r| r.what == CYCLICTEST_ROW) {
            println!(
                "cyclictest not installed (Debian's rt-tests; tools/setup installs it): no cyclictest row"
            );
        }
        print!("{}", to_markdown(&result.rows));
        for row in &result.rows {
            for line in &row.realtime_refusals {
                println!("WARNING ({}): {line}", row.what);
            }
        }
        realtime::cli::write_json_to(Some(&out.join("jitter.json")), &result.rows)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cyclictests_histogram_is_read_with_its_overflows_at_the_maximum() {
        let text = "000000 000000\n000012 000090\n000013 000009\n001500 000001\n\
                    # Total: 000000101\n# Min Latencies: 00012\n# Avg Latencies: 00020\n\
                    # Max Latencies: 02643\n# Histogram Overflows: 00001\n\
                    # Histogram Overflow at cycle number:\n# Thread 0: 00042\n";
        let h = parse_cyclictest_histogram(text).unwrap();
        assert_eq!(h.len(), 101);
        assert_eq!(h.count_between(12_000, 12_999), 90);
        assert_eq!(
            h.count_between(1_000_000, u64::MAX),
            2,
            "1.5 ms and the overflow"
        );
        assert!(h.max() >= 2_643_000 && h.max() < 2_660_000, "{}", h.max());
        let err = parse_cyclictest_histogram("000012 x\n").unwrap_err();
        assert!(format!("{err:#}").contains("line 1: count 'x'"), "{err:#}");
        let err = parse_cyclictest_histogram("# Histogram Overflows: 00003\n000001 000001\n")
            .unwrap_err();
        assert!(format!("{err:#}").contains("Max Latencies"), "{err:#}");
    }
}
