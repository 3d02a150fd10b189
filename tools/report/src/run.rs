//! `vocam report [RUN_DIR]` (`tools/stack report`, and printed at the end of every `up`):
//! what a supervised run measured, against the budgets.
//!
//! It reads every process's interval logs in the run directory (all instances: a process's
//! first folder and its `.restartN` folders, merged), the merged event timeline
//! ([`crate::timeline`]) and the run observer's scenario outcome and limit checks
//! (`outcome.json`, `tracking.csv`), and writes into the run directory:
//! - `report.md` and `report.json`: the latency table with verdicts, the scenario outcome
//!   per target, the limit checks, deaths and restarts;
//! - `timeline.log`: every event of every process on the supervisor's clock;
//! - `latency.svg`: the latency distributions held to a budget, on a log scale;
//! - `lateness.svg`: the controller's wake-up lateness over time (per-second p99 and max),
//!   with deaths, injected faults and pushes marked;
//! - `distance.svg`: the flange's distance to the target over time, marked the same way;
//! - `report.html`: all of it on one self-contained page.
//!
//! Budgets: the controller's 1 ms cycle (wake-up lateness plus compute must fit in it), the
//! planner's 2 ms (QPNet + QP, and motion-capture measurement to plan) and, in a vision
//! stack, the camera-to-plan 10 ms (frame publication to plan publication, through
//! perception's encoder), with perception's encode time and frame-to-embedding latency
//! beside it.

use std::path::{Path, PathBuf};

use anyhow::Context;
use hdrhistogram::Histogram;
use realtime::{Percentiles, percentiles};
use serde::Serialize;

use crate::intervals::{read_intervals, read_total};
use crate::outcome::{Observation, TrackingSample, read_tracking};
use crate::timeline::{MarkerKind, TimelineEvent, timeline};
use realtime::histogram;

/// One metric of one process.
#[derive(Debug, Clone, Serialize)]
pub struct MetricRow {
    pub process: String,
    pub metric: &'static str,
    pub what: &'static str,
    pub ns: Percentiles,
    pub p90_ns: u64,
    /// The budget it is held to, if any (ns), the samples over it and the verdict.
    pub budget_ns: Option<u64>,
    pub over_budget: u64,
    pub verdict: String,
}

/// One budget of the run, met or not, in a line: the report's summary at the top.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct BudgetLine {
    pub name: String,
    /// None: not judged in this run (no samples, or a process that did not run).
    pub met: Option<bool>,
    pub detail: String,
}

impl BudgetLine {
    /// "met", "NOT MET" or "not judged".
    pub fn mark(&self) -> &'static str {
        match self.met {
            Some(true) => "met",
            Some(false) => "NOT MET",
            None => "not judged",
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub run_dir: PathBuf,
    /// Each budget met or not (see [`budget_lines`]).
    pub budgets: Vec<BudgetLine>,
    pub rows: Vec<MetricRow>,
    /// Each plant instance's exit summary (`plant-sim-summary.json`), in instance order.
    pub plant: Vec<crate::summaries::PlantSummary>,
    /// From events.log: deaths and restarts per process.
    pub deaths: Vec<(String, usize)>,
    pub restarts: Vec<(String, usize)>,
    /// Every process's events on the supervisor's clock.
    pub timeline: Vec<TimelineEvent>,
    /// The run observer's outcome and limit checks (`outcome.json`), if the run has one.
    pub observation: Option<Observation>,
}

/// The metrics reported: process, log file, tag, description, budget (ns).
const METRICS: [(&str, &str, &str, &str, Option<u64>); 20] = [
    (
        "rt-controller",
        "rt-controller.hlog",
        "wake_latency",
        "wake-up lateness",
        Some(1_000_000),
    ),
    (
        "rt-controller",
        "rt-controller.hlog",
        "cycle_compute",
        "cycle compute",
        Some(1_000_000),
    ),
    (
        "rt-controller",
        "rt-controller.hlog",
        "state_age",
        "robot_state age at use (IPC + wait for the cycle)",
        None,
    ),
    (
        "rt-controller",
        "rt-controller.hlog",
        "plan_age",
        "plan age at first use (IPC + wait for the cycle)",
        None,
    ),
    (
        "rt-controller",
        "rt-controller.hlog",
        "measurement_to_controller",
        "measurement to the plan's first use (a link to another domain included)",
        None,
    ),
    (
        "rt-controller",
        "rt-controller.hlog",
        "sensor_to_torque",
        "motion-capture measurement to the first torque command following its plan",
        Some(SENSOR_TO_TORQUE_P99_NS),
    ),
    (
        "rt-controller",
        "rt-controller.hlog",
        "camera_to_torque",
        "camera frame to the first torque command following its plan (vision path)",
        Some(CAMERA_TO_TORQUE_P99_NS),
    ),
    (
        "plant-sim",
        "plant-sim.hlog",
        "wake_latency",
        "step wake-up lateness",
        Some(1_000_000),
    ),
    (
        "plant-sim",
        "plant-sim.hlog",
        "command_round_trip",
        "state to command round trip (as the plant's next step receives it)",
        None,
    ),
    (
        "plant-sim",
        "plant-sim.hlog",
        COMMAND_LAG,
        "command lag: steps the applied command is behind the newest state",
        Some(COMMAND_ON_TIME_NS),
    ),
    (
        "plant-sim",
        "plant-sim.hlog",
        "step_compute",
        "step compute",
        None,
    ),
    (
        "planner",
        "planner.hlog",
        "network",
        "QPNet inference",
        None,
    ),
    ("planner", "planner.hlog", "qp", "QP solve", None),
    (
        "planner",
        "planner.hlog",
        "compute",
        "total compute (QPNet + QP + checks)",
        Some(2_000_000),
    ),
    (
        "planner",
        "planner.hlog",
        "measurement_to_plan",
        "measurement to plan",
        Some(2_000_000),
    ),
    (
        "planner",
        "planner.hlog",
        "state_age",
        "robot_state age at planning (IPC + wait for the trigger)",
        None,
    ),
    (
        "perception",
        "perception.hlog",
        "encode",
        "encoder (one frame)",
        None,
    ),
    (
        "perception",
        "perception.hlog",
        "frame_to_embedding",
        "camera frame to embedding",
        None,
    ),
    (
        "perception",
        "perception.hlog",
        "frame_age",
        "frame age when taken",
        None,
    ),
    (
        "planner",
        "planner.hlog",
        "camera_to_plan",
        "camera frame to plan (vision path)",
        Some(VISION_BUDGET_NS),
    ),
];

/// The vision path's budget: camera frame to plan.
pub const VISION_BUDGET_NS: u64 = 10_000_000;
/// Sensor to torque, the end-to-end targets (issue 31), judged on percentiles rather than
/// the 0.1% rule of the budgets: the median within this,
pub const SENSOR_TO_TORQUE_P50_NS: u64 = 1_500_000;
/// and the p99 within this (motion capture)
pub const SENSOR_TO_TORQUE_P99_NS: u64 = 3_000_000;
/// or this (from the camera frame, through perception).
pub const CAMERA_TO_TORQUE_P99_NS: u64 = 6_000_000;

/// The plant's command lag: per step, how many steps older than the newest state the state
/// is that the applied command answers, times the step; 1 ns (the histograms' floor) for
/// a command that answered the newest state, within one step.
const COMMAND_LAG: &str = "command_lag";
/// The command lag row's budget: its values over this are late steps.
const COMMAND_ON_TIME_NS: u64 = PLANT_STEP_NS / 2;
/// The plant's default step (ns): the command lag's unit where no plant summary says
/// otherwise.
const PLANT_STEP_NS: u64 = 1_000_000;
/// The rules behind "met", in parts per thousand (counted in integers, so a figure exactly
/// at its rule meets it): commands answered later than within one step in at most this
/// share of steps (issue 31: 99.9% answered in time);
pub const COMMANDS_LATE_PER_MILLE: u64 = 1;
/// a latency budget's samples over it (its p99.9 within the budget);
pub const BUDGET_OVER_PER_MILLE: u64 = 1;
/// the plant's deadlines missed.
pub const PLANT_MISSED_PER_MILLE: u64 = 1;

/// Whether `part` of `whole` is at most `per_mille` thousandths of it.
fn within_per_mille(part: u64, whole: u64, per_mille: u64) -> bool {
    part.saturating_mul(1000) <= whole.saturating_mul(per_mille)
}

/// Metrics of one goal source only: a run of the other leaves them empty, and they are
/// not reported.
/// The end-to-end rows, judged on their p50 and p99.
const END_TO_END: [&str; 2] = ["sensor_to_torque", "camera_to_torque"];

const ONE_MODE_ONLY: [&str; 4] = [
    "measurement_to_plan",
    "camera_to_plan",
    "sensor_to_torque",
    "camera_to_torque",
];

/// The folders of every instance of `process` in `run_dir`.
fn instance_dirs(run_dir: &Path, process: &str) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(run_dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name().is_some_and(|n| {
                let n = n.to_string_lossy();
                n == process || n.starts_with(&format!("{process}.restart"))
            })
        })
        .collect();
    dirs.sort();
    dirs
}

/// The newest `runs/<stamp>` folder with an events log.
pub fn latest_run(runs: &Path) -> anyhow::Result<PathBuf> {
    let mut candidates: Vec<PathBuf> = std::fs::read_dir(runs)
        .with_context(|| format!("reading {}", runs.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("events.log").is_file())
        .collect();
    candidates.sort();
    candidates
        .pop()
        .with_context(|| format!("no run directory with an events.log in {}", runs.display()))
}

fn verdict(tag: &str, h: &Histogram<u64>, budget: Option<u64>, step_ns: u64) -> (u64, String) {
    let Some(b) = budget else {
        return (0, String::new());
    };
    if h.is_empty() {
        return (0, "no samples".into());
    }
    if tag == COMMAND_LAG {
        return command_lag_verdict(h, step_ns);
    }
    if END_TO_END.contains(&tag) {
        // Judged on its percentiles (the budget line), not the 0.1% rule.
        let over = h.count_between(b + 1, h.max().max(b + 1));
        let ms = |ns: u64| ns as f64 * 1e-6;
        return (
            over,
            format!(
                "p50 {:.3} ms against {}, p99 {:.3} ms against {}",
                ms(h.value_at_quantile(0.5)),
                ms(SENSOR_TO_TORQUE_P50_NS),
                ms(h.value_at_quantile(0.99)),
                ms(b)
            ),
        );
    }
    let over = h.count_between(b + 1, h.max().max(b + 1));
    let total = h.len();
    let text = if over == 0 {
        "within budget".to_string()
    } else {
        format!(
            "{over} of {total} over ({:.4}%)",
            100.0 * over as f64 / total as f64
        )
    };
    (over, text)
}

/// What the plant's command lag histogram says (its values are 1 ns for a command that
/// answered the newest state, else whole steps): shared by the report's verdict and
/// `vocam bench sync`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CommandLag {
    pub steps: u64,
    /// Steps whose command answered the newest state (applied within one step).
    pub on_time: u64,
    /// Steps whose command was one step behind.
    pub late_by_one: u64,
    /// The most steps a command in force lagged the newest state by.
    pub largest_steps: u64,
}

impl CommandLag {
    /// Of a `command_lag` histogram of a plant stepping every `step_ns`.
    pub fn of(h: &Histogram<u64>, step_ns: u64) -> Self {
        let half = step_ns / 2;
        let steps = h.len();
        let on_time = if steps == 0 {
            0
        } else {
            h.count_between(0, half)
        };
        Self {
            steps,
            on_time,
            late_by_one: if steps == 0 {
                0
            } else {
                h.count_between(half + 1, step_ns + half)
            },
            // The top bucket's middle, not its upper edge: above a few hundred steps a
            // bucket is wider than half a step.
            largest_steps: if steps == 0 {
                0
            } else {
                (h.median_equivalent(h.max()) + half) / step_ns
            },
        }
    }

    /// The share of steps answered within one step.
    pub fn on_time_share(&self) -> f64 {
        self.on_time as f64 / self.steps.max(1) as f64
    }
}

/// The command lag's verdict: the steps whose applied command answered the newest state
/// (within one step), and the late ones by how many steps. Returns the late steps.
pub fn command_lag_verdict(h: &Histogram<u64>, step_ns: u64) -> (u64, String) {
    let lag = CommandLag::of(h, step_ns);
    let late = lag.steps - lag.on_time;
    let mut text = format!(
        "answered within one step in {:.3}% of steps ({} of {})",
        100.0 * lag.on_time_share(),
        lag.on_time,
        lag.steps
    );
    if late > 0 {
        text.push_str(&format!(
            "; late in {late}: by 1 step {}, by more {} (at most {} steps)",
            lag.late_by_one,
            late - lag.late_by_one,
            lag.largest_steps
        ));
    }
    (late, text)
}

/// The summary at the top of the report: each budget met or not, by the rules stated with
/// each constant above. Judged from the rows and the plants' exit summaries.
pub fn budget_lines(
    rows: &[MetricRow],
    plant: &[crate::summaries::PlantSummary],
) -> Vec<BudgetLine> {
    let row = |process: &str, metric: &str| {
        rows.iter()
            .find(|r| r.process == process && r.metric == metric && r.ns.count > 0)
    };
    let pct = |x: f64| format!("{:.3}%", 100.0 * x);
    let latency = |name: &str, process: &str, metric: &str| -> BudgetLine {
        match row(process, metric) {
            Some(r) => {
                let share = r.over_budget as f64 / r.ns.count as f64;
                let budget_ms = r.budget_ns.unwrap_or(0) as f64 * 1e-6;
                BudgetLine {
                    name: name.into(),
                    met: Some(within_per_mille(
                        r.over_budget,
                        r.ns.count,
                        BUDGET_OVER_PER_MILLE,
                    )),
                    detail: format!(
                        "p99.9 {:.3} ms against {budget_ms} ms; {} of {} over ({})",
                        r.ns.p99_9 as f64 * 1e-6,
                        r.over_budget,
                        r.ns.count,
                        pct(share)
                    ),
                }
            }
            None => BudgetLine {
                name: name.into(),
                met: None,
                detail: "no samples in this run".into(),
            },
        }
    };
    let mut lines = vec![
        latency(
            "controller wake-up within its 1 ms cycle",
            "rt-controller",
            "wake_latency",
        ),
        latency(
            "controller compute within its 1 ms cycle",
            "rt-controller",
            "cycle_compute",
        ),
    ];
    let (steps, missed, streak) = plant.iter().fold((0, 0, 0), |(s, m, l), p| {
        (
            s + p.steps,
            m + p.missed_deadlines.total,
            l.max(p.missed_deadlines.longest_streak),
        )
    });
    let (sim, wall) = plant.iter().fold((0.0, 0.0), |(s, w), p| {
        (s + p.sim_time_s, w + p.wall_time_s)
    });
    lines.push(if plant.is_empty() {
        BudgetLine {
            name: "plant steps on their 1 ms deadlines".into(),
            met: None,
            detail: "no plant exit summary in this run".into(),
        }
    } else {
        let share = missed as f64 / (steps + missed).max(1) as f64;
        BudgetLine {
            name: "plant steps on their 1 ms deadlines".into(),
            met: Some(within_per_mille(missed, steps + missed, PLANT_MISSED_PER_MILLE)),
            detail: format!(
                "{missed} of {} deadlines missed ({}, longest streak {streak}; a missed step is skipped, not caught up); {sim:.3} s simulated in {wall:.3} s of wall time ({:.3}x real time)",
                steps + missed,
                pct(share),
                if wall > 0.0 { sim / wall } else { 0.0 }
            ),
        }
    });
    lines.push(match row("plant-sim", COMMAND_LAG) {
        Some(r) => BudgetLine {
            name: format!(
                "commands answered within one plant step in at least {}% of steps",
                100.0 - COMMANDS_LATE_PER_MILLE as f64 / 10.0
            ),
            met: Some(within_per_mille(
                r.over_budget,
                r.ns.count,
                COMMANDS_LATE_PER_MILLE,
            )),
            detail: r.verdict.clone(),
        },
        None => BudgetLine {
            name: "commands answered within one plant step".into(),
            met: None,
            detail: "no samples in this run".into(),
        },
    });
    lines.push(latency(
        "planner compute (QPNet + QP + checks) within 2 ms",
        "planner",
        "compute",
    ));
    lines.push(latency(
        "motion-capture measurement to plan within 2 ms",
        "planner",
        "measurement_to_plan",
    ));
    lines.push(latency(
        "camera frame to plan within 10 ms (vision)",
        "planner",
        "camera_to_plan",
    ));
    let end_to_end = |name: &str, metric: &str| -> BudgetLine {
        match row("rt-controller", metric) {
            Some(r) => {
                let p99_target = r.budget_ns.unwrap_or(0);
                BudgetLine {
                    name: name.into(),
                    met: Some(r.ns.p50 <= SENSOR_TO_TORQUE_P50_NS && r.ns.p99 <= p99_target),
                    detail: format!(
                        "p50 {:.3} ms against {} ms, p99 {:.3} ms against {} ms ({} plans)",
                        r.ns.p50 as f64 * 1e-6,
                        SENSOR_TO_TORQUE_P50_NS as f64 * 1e-6,
                        r.ns.p99 as f64 * 1e-6,
                        p99_target as f64 * 1e-6,
                        r.ns.count
                    ),
                }
            }
            None => BudgetLine {
                name: name.into(),
                met: None,
                detail: "no samples in this run".into(),
            },
        }
    };
    lines.push(end_to_end(
        "motion-capture measurement to torque: p50 within 1.5 ms, p99 within 3 ms",
        "sensor_to_torque",
    ));
    lines.push(end_to_end(
        "camera frame to torque: p50 within 1.5 ms, p99 within 6 ms (vision)",
        "camera_to_torque",
    ));
    // A stack runs one goal source: the other's lines say nothing.
    lines.retain(|l| {
        l.met.is_some()
            || !(l.name.starts_with("motion-capture") || l.name.starts_with("camera frame"))
    });
    lines
}

/// Each plant instance's `plant-sim-summary.json` (an instance that died has none).
fn read_plant_summaries(run_dir: &Path) -> anyhow::Result<Vec<crate::summaries::PlantSummary>> {
    let mut out = Vec::new();
    for dir in instance_dirs(run_dir, "plant-sim") {
        if dir.join("plant-sim-summary.json").is_file() {
            out.push(crate::summaries::read_summary(
                &dir,
                "plant-sim-summary.json",
            )?);
        }
    }
    Ok(out)
}

pub fn run_report(run_dir: &Path) -> anyhow::Result<RunReport> {
    let plant = read_plant_summaries(run_dir)?;
    // The command lag's unit: the plant's step as its summary says (simulated time over
    // steps), else the default 1 ms.
    let step_ns = plant
        .iter()
        .find(|p| p.steps > 0)
        .map_or(PLANT_STEP_NS, |p| {
            (p.sim_time_s / p.steps as f64 * 1e9).round() as u64
        })
        .max(1);
    let mut rows = Vec::new();
    let mut plotted = Vec::new();
    for (process, file, tag, what, budget) in METRICS {
        let mut total = histogram();
        let mut found = false;
        for dir in instance_dirs(run_dir, process) {
            let path = dir.join(file);
            if path.is_file() {
                total.add(&read_total(&path, tag)?)?;
                found = true;
            }
        }
        if !found || (total.is_empty() && ONE_MODE_ONLY.contains(&tag)) {
            continue;
        }
        let (over_budget, verdict) = verdict(tag, &total, budget, step_ns);
        if budget.is_some() && !total.is_empty() && tag != COMMAND_LAG {
            plotted.push((format!("{process}: {what}"), total.clone()));
        }
        rows.push(MetricRow {
            process: process.into(),
            metric: tag,
            what,
            ns: percentiles(&total),
            p90_ns: if total.is_empty() {
                0
            } else {
                total.value_at_quantile(0.9)
            },
            budget_ns: budget,
            over_budget,
            verdict,
        });
    }
    let timeline = timeline(run_dir)?;
    let count = |needle: &str| -> Vec<(String, usize)> {
        let mut counts: Vec<(String, usize)> = Vec::new();
        for e in timeline.iter().filter(|e| e.source == "supervisor") {
            if let Some((process, _)) = e.text.split_once(needle)
                && !process.contains(' ')
            {
                match counts.iter_mut().find(|(p, _)| p == process) {
                    Some((_, n)) => *n += 1,
                    None => counts.push((process.to_string(), 1)),
                }
            }
        }
        counts.sort();
        counts
    };
    let observation = read_observation(run_dir)?;
    let report = RunReport {
        run_dir: run_dir.to_path_buf(),
        budgets: budget_lines(&rows, &plant),
        plant,
        rows,
        deaths: count(": died"),
        restarts: count(": restarted"),
        timeline,
        observation,
    };
    let write = |name: &str, bytes: &[u8]| {
        let path = run_dir.join(name);
        realtime::report::write_atomically(&path, bytes)
            .with_context(|| format!("writing {}", path.display()))
    };
    let timeline_text: String = report.timeline.iter().map(|e| e.line() + "\n").collect();
    write("timeline.log", timeline_text.as_bytes())?;
    write("report.md", report.to_markdown().as_bytes())?;
    write(
        "report.json",
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    let mut plots = Vec::new();
    if !plotted.is_empty() {
        crate::svg::plot_latency_distributions(
            "Latencies held to a budget (all instances)",
            &plotted,
            &run_dir.join("latency.svg"),
        )?;
        plots.push("latency.svg");
    }
    let info = crate::timeline::read_run_info(run_dir)?;
    let markers = crate::timeline::markers(&report.timeline);
    if let Some(info) = &info {
        let mut lateness = Vec::new();
        for dir in instance_dirs(run_dir, "rt-controller") {
            let path = dir.join("rt-controller.hlog");
            if path.is_file() {
                for (start, h) in read_intervals(&path, "wake_latency")? {
                    if !h.is_empty() {
                        lateness.push((
                            start - info.unix_start_s,
                            h.value_at_quantile(0.99) as f64 / 1000.0,
                            h.max() as f64 / 1000.0,
                        ));
                    }
                }
            }
        }
        lateness.sort_by(|a, b| a.0.total_cmp(&b.0));
        if !lateness.is_empty() {
            plot_lateness(&lateness, &markers, &run_dir.join("lateness.svg"))?;
            plots.push("lateness.svg");
        }
    }
    let tracking = read_tracking(&run_dir.join("tracking.csv"))?;
    if let (false, Some(o)) = (tracking.is_empty(), &report.observation) {
        plot_distance(
            &tracking,
            o.reach_tolerance_m,
            &markers,
            &run_dir.join("distance.svg"),
        )?;
        plots.push("distance.svg");
    }
    write("report.html", report.to_html(&plots).as_bytes())?;
    Ok(report)
}

/// The run observer's `outcome.json`, if the run has one.
fn read_observation(run_dir: &Path) -> anyhow::Result<Option<Observation>> {
    let path = run_dir.join("outcome.json");
    if !path.is_file() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    Ok(Some(
        serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?,
    ))
}

type Markers<'a> = &'a [(f64, MarkerKind, String)];

/// Draws the markers as vertical lines over `y_range` (labelled when there are few), with
/// one legend entry per kind present.
fn draw_markers<DB: plotters::prelude::DrawingBackend, Y>(
    chart: &mut plotters::prelude::ChartContext<
        '_,
        DB,
        plotters::prelude::Cartesian2d<plotters::coord::types::RangedCoordf64, Y>,
    >,
    markers: Markers,
    y_low: f64,
    y_high: f64,
    label_y: f64,
) -> anyhow::Result<()>
where
    Y: plotters::coord::ranged1d::Ranged<ValueType = f64>,
{
    use plotters::prelude::*;
    for (kind, color, name) in [
        (MarkerKind::Death, RED, "death"),
        (MarkerKind::Fault, RGBColor(230, 120, 0), "injected fault"),
        (MarkerKind::Push, GREEN, "push"),
    ] {
        let of_kind: Vec<&(f64, MarkerKind, String)> =
            markers.iter().filter(|m| m.1 == kind).collect();
        if of_kind.is_empty() {
            continue;
        }
        let label = markers.len() <= 12;
        chart
            .draw_series(of_kind.iter().map(|(t, _, _)| {
                PathElement::new(vec![(*t, y_low), (*t, y_high)], color.stroke_width(1))
            }))
            .map_err(crate::svg::plot_error)?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
        if label {
            chart
                .draw_series(of_kind.iter().map(|(t, _, text)| {
                    Text::new(text.clone(), (*t, label_y), ("sans-serif", 12).into_font())
                }))
                .map_err(crate::svg::plot_error)?;
        }
    }
    Ok(())
}

/// The controller's per-second p99 and max wake-up lateness over the run (µs, log scale),
/// the 1 ms budget, and the markers.
fn plot_lateness(points: &[(f64, f64, f64)], markers: Markers, path: &Path) -> anyhow::Result<()> {
    use plotters::prelude::*;
    crate::svg::write_svg(path, (900, 420), |root| {
        let t_end = points.last().map_or(1.0, |p| p.0 + 1.0);
        let y_high = points.iter().map(|p| p.2).fold(2000.0, f64::max) * 1.5;
        let mut chart = ChartBuilder::on(root)
            .caption(
                "rt-controller wake-up lateness per second (all instances)",
                ("sans-serif", 20),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0f64..t_end, (1.0f64..y_high).log_scale())
            .map_err(crate::svg::plot_error)?;
        chart
            .configure_mesh()
            .x_desc("run time (s)")
            .y_desc("lateness (us)")
            .draw()
            .map_err(crate::svg::plot_error)?;
        for (series, color, name) in [(1, BLUE, "p99"), (2, BLACK, "max")] {
            chart
                .draw_series(points.iter().map(|p| {
                    let y = if series == 1 { p.1 } else { p.2 };
                    Circle::new((p.0, y.max(1.0)), 2, color.filled())
                }))
                .map_err(crate::svg::plot_error)?
                .label(name)
                .legend(move |(x, y)| Circle::new((x + 10, y), 3, color.filled()));
        }
        chart
            .draw_series(LineSeries::new(
                [(0.0, 1000.0), (t_end, 1000.0)],
                MAGENTA.stroke_width(1),
            ))
            .map_err(crate::svg::plot_error)?
            .label("1 ms cycle")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], MAGENTA));
        draw_markers(&mut chart, markers, 1.0, y_high / 1.6, y_high / 1.6)?;
        crate::svg::draw_legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        Ok(())
    })
}

/// The flange's distance to the target over the run, the reach tolerance, and the markers.
fn plot_distance(
    samples: &[TrackingSample],
    tolerance_m: f64,
    markers: Markers,
    path: &Path,
) -> anyhow::Result<()> {
    use plotters::prelude::*;
    crate::svg::write_svg(path, (900, 420), |root| {
        let t_end = samples.last().map_or(1.0, |s| s.t_s + 1.0);
        // Headroom above the curve for the legend and the marker labels.
        let y_high = samples.iter().map(|s| s.distance_m).fold(0.2, f64::max) * 1.6;
        let mut chart = ChartBuilder::on(root)
            .caption("Flange distance to the target", ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0f64..t_end, 0.0f64..y_high)
            .map_err(crate::svg::plot_error)?;
        chart
            .configure_mesh()
            .x_desc("run time (s)")
            .y_desc("distance (m)")
            .draw()
            .map_err(crate::svg::plot_error)?;
        // Broken where the samples pause (a plant restart), so no line bridges a gap.
        let mut runs: Vec<Vec<(f64, f64)>> = Vec::new();
        let mut last_t = f64::NEG_INFINITY;
        for s in samples {
            if s.t_s - last_t > 0.5 {
                runs.push(Vec::new());
            }
            if let Some(run) = runs.last_mut() {
                run.push((s.t_s, s.distance_m));
            }
            last_t = s.t_s;
        }
        for (k, run) in runs.into_iter().enumerate() {
            let series = chart
                .draw_series(LineSeries::new(run, BLUE.stroke_width(2)))
                .map_err(crate::svg::plot_error)?;
            if k == 0 {
                series
                    .label("flange to target")
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
            }
        }
        let braked: Vec<(f64, f64)> = samples
            .iter()
            .filter(|s| s.brakes)
            .map(|s| (s.t_s, 0.0))
            .collect();
        if !braked.is_empty() {
            chart
                .draw_series(
                    braked
                        .iter()
                        .map(|p| Circle::new(*p, 2, RGBColor(120, 120, 120).filled())),
                )
                .map_err(crate::svg::plot_error)?
                .label("plant on its brakes")
                .legend(|(x, y)| Circle::new((x + 10, y), 3, RGBColor(120, 120, 120).filled()));
        }
        chart
            .draw_series(LineSeries::new(
                [(0.0, tolerance_m), (t_end, tolerance_m)],
                MAGENTA.stroke_width(1),
            ))
            .map_err(crate::svg::plot_error)?
            .label("reach tolerance")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], MAGENTA));
        // Labels below the legend's corner.
        draw_markers(&mut chart, markers, 0.0, y_high * 0.95, y_high * 0.62)?;
        crate::svg::draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        Ok(())
    })
}

impl MetricRow {
    /// The table cells: process, metric, count, p50, p90, p99, p99.9, max, budget (µs),
    /// verdict.
    fn cells(&self) -> [String; 10] {
        let us = |ns: u64| format!("{:.1}", ns as f64 / 1000.0);
        [
            self.process.clone(),
            self.what.to_string(),
            self.ns.count.to_string(),
            us(self.ns.p50),
            us(self.p90_ns),
            us(self.ns.p99),
            us(self.ns.p99_9),
            us(self.ns.max),
            if self.metric == COMMAND_LAG {
                "1 step".into()
            } else {
                self.budget_ns.map_or("-".into(), us)
            },
            self.verdict.clone(),
        ]
    }
}

impl RunReport {
    pub fn to_markdown(&self) -> String {
        let mut out = format!(
            "Run {}\n\n## Budgets\n\n{}\n| process | metric | count | p50 (us) | p90 | p99 | p99.9 | max | budget (us) | verdict |\n|---|---|---:|---:|---:|---:|---:|---:|---:|---|\n",
            self.run_dir.display(),
            self.budgets_markdown()
        );
        for r in &self.rows {
            out.push_str(&format!("| {} |\n", r.cells().join(" | ")));
        }
        let list = |v: &[(String, usize)]| {
            if v.is_empty() {
                "none".to_string()
            } else {
                v.iter()
                    .map(|(p, n)| format!("{p} {n}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            }
        };
        out.push_str(&format!(
            "\n{}\n\nDeaths: {}. Restarts: {}. Timeline: {} events in timeline.log.\n",
            self.vision_verdict(),
            list(&self.deaths),
            list(&self.restarts),
            self.timeline.len()
        ));
        match &self.observation {
            Some(o) => {
                out.push_str("\n## Scenario outcome\n\n");
                out.push_str(&o.outcome_markdown());
                out.push('\n');
                out.push_str(&o.violations_markdown());
                out.push('\n');
                out.push_str(&o.limits_markdown());
            }
            None => out.push_str("\nNo scenario outcome (the run has no outcome.json).\n"),
        }
        out.push('\n');
        out.push_str(
            "Measurement to plan: the planner wakes on each measurement's notification (trigger = \"measurement\", the default) and plans on those on its rate's grid; with trigger = \"clock\" it includes the measurement's wait for the planner's next tick (up to a period).\nThe round trip is measured when the plant's next step receives the command, so it shows that step's wake-up as well; whether the command was in time is the command lag's verdict: a command that answered the newest state was applied within one step (zero-order hold), a later one a step or more late.\n",
        );
        out
    }

    /// The budgets as a list, each met or not, and the rule behind "met".
    pub fn budgets_markdown(&self) -> String {
        let mut out = String::new();
        for b in &self.budgets {
            out.push_str(&format!("- **{}**: {}: {}\n", b.mark(), b.name, b.detail));
        }
        out.push_str(&format!(
            "\nA latency budget is met when at most {}% of its samples are over it (its p99.9 within it); the plant's steps when at most {}% of their deadlines are missed; sensor to torque (from a measurement's publication to the first torque command computed from a plan made from it) by its p50 and p99.\n",
            BUDGET_OVER_PER_MILLE as f64 / 10.0,
            PLANT_MISSED_PER_MILLE as f64 / 10.0
        ));
        out
    }

    fn to_html(&self, plots: &[&str]) -> String {
        let escape = |s: &str| {
            s.replace('&', "&amp;")
                .replace('<', "&lt;")
                .replace('>', "&gt;")
        };
        let mut rows = String::new();
        for r in &self.rows {
            let cells: Vec<String> = r
                .cells()
                .iter()
                .map(|c| format!("<td>{}</td>", escape(c)))
                .collect();
            rows.push_str(&format!("<tr>{}</tr>\n", cells.concat()));
        }
        let figures: String = plots
            .iter()
            .map(|name| std::fs::read_to_string(self.run_dir.join(name)).unwrap_or_default())
            .collect::<Vec<_>>()
            .join("\n");
        let outcome = match &self.observation {
            Some(o) => {
                let row = |cells: &[String], tag: &str| {
                    let cells: Vec<String> = cells
                        .iter()
                        .map(|c| format!("<{tag}>{}</{tag}>", escape(c)))
                        .collect();
                    format!("<tr>{}</tr>\n", cells.concat())
                };
                let header: Vec<String> =
                    o.outcome_columns().iter().map(|c| c.to_string()).collect();
                let mut table = format!("<table>{}", row(&header, "th"));
                for t in &o.targets {
                    table.push_str(&row(&o.outcome_cells(t), "td"));
                }
                format!(
                    "<p>{}</p>\n{table}</table>\n<p>{}</p>\n<p>{}</p>",
                    escape(&o.reached_line()),
                    escape(&o.violations_markdown()),
                    escape(&o.limits_markdown())
                )
            }
            None => "<p>No scenario outcome (the run has no outcome.json).</p>".into(),
        };
        let timeline: Vec<String> = self.timeline.iter().map(|e| e.line()).collect();
        format!(
            "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>vocam run {dir}</title>\n<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:2px 8px;text-align:right}}td:nth-child(-n+2){{text-align:left}}pre{{background:#f4f4f4;padding:1em}}</style></head><body>\n<h1>vocam run {dir}</h1>\n<h2>Budgets</h2>\n<ul>{budgets}</ul>\n<h2>Latencies (µs)</h2>\n<table><tr><th>process</th><th>metric</th><th>count</th><th>p50</th><th>p90</th><th>p99</th><th>p99.9</th><th>max</th><th>budget</th><th>verdict</th></tr>\n{rows}</table>\n<p>{vision}</p>\n<h2>Scenario outcome</h2>\n{outcome}\n<h2>Plots</h2>\n{figures}\n<h2>Timeline</h2>\n<pre>{timeline}</pre>\n</body></html>\n",
            dir = escape(&self.run_dir.display().to_string()),
            budgets = self
                .budgets
                .iter()
                .map(|b| format!(
                    "<li><b>{}</b>: {}: {}</li>",
                    b.mark(),
                    escape(&b.name),
                    escape(&b.detail)
                ))
                .collect::<String>(),
            timeline = escape(&timeline.join("\n")),
            vision = escape(&self.vision_verdict()),
        )
    }

    /// The vision path's line: camera-to-plan against its 10 ms with perception's encode
    /// time, or why there is none.
    pub fn vision_verdict(&self) -> String {
        let row = |process: &str, metric: &str| {
            self.rows
                .iter()
                .find(|r| r.process == process && r.metric == metric)
        };
        let ms = |ns: u64| ns as f64 * 1e-6;
        match (
            row("planner", "camera_to_plan"),
            row("perception", "encode"),
        ) {
            (Some(c), encode) if c.ns.count > 0 => format!(
                "Vision path (10 ms budget, camera frame to plan): p99 {:.2} ms, p99.9 {:.2} ms, max {:.2} ms: {}{}",
                ms(c.ns.p99),
                ms(c.ns.p99_9),
                ms(c.ns.max),
                c.verdict,
                encode
                    .filter(|e| e.ns.count > 0)
                    .map(|e| format!(
                        "; perception's encoder p99 {:.2} ms, max {:.2} ms",
                        ms(e.ns.p99),
                        ms(e.ns.max)
                    ))
                    .unwrap_or_default()
            ),
            (_, Some(_)) => "Vision path: perception ran, but no plan was made from its embeddings (no camera-to-plan samples), so no verdict against the 10 ms budget.".into(),
            _ => "Vision path: not in this run (a motion-capture stack: no perception process), so no verdict against the 10 ms budget.".into(),
        }
    }
}
