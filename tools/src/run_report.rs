//! `vocam report [RUN_DIR]` (`tools/stack report`, and printed at the end of every `up`):
//! what a supervised run measured, against the budgets.
//!
//! It reads every process's interval logs in the run directory (all instances: a process's
//! first folder and its `.restartN` folders, merged), and the supervisor's `events.log`,
//! and writes `report.md`, `report.json`, `latency.svg` (the latency distributions on a
//! log scale) and `report.html` (all of it on one page) into the run directory.
//!
//! Budgets: the controller's 1 ms cycle (wake-up lateness plus compute must fit in it) and
//! the planner's 2 ms (QPNet + QP, and measurement to plan). The vision path's 10 ms comes
//! with perception.

use std::path::{Path, PathBuf};

use anyhow::Context;
use hdrhistogram::Histogram;
use realtime::{Percentiles, percentiles};
use serde::Serialize;

use crate::bench_jitter::{histogram, read_total};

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

#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub run_dir: PathBuf,
    pub rows: Vec<MetricRow>,
    /// From events.log: deaths and restarts per process.
    pub deaths: Vec<(String, usize)>,
    pub restarts: Vec<(String, usize)>,
    pub events: Vec<String>,
}

/// The metrics reported: process, log file, tag, description, budget (ns).
const METRICS: [(&str, &str, &str, &str, Option<u64>); 11] = [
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
        "state age at use",
        None,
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
        "state to command round trip",
        Some(1_000_000),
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
        "state age at planning",
        None,
    ),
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

fn verdict(h: &Histogram<u64>, budget: Option<u64>) -> (u64, String) {
    let Some(b) = budget else {
        return (0, String::new());
    };
    if h.is_empty() {
        return (0, "no samples".into());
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

pub fn run_report(run_dir: &Path) -> anyhow::Result<RunReport> {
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
        if !found {
            continue;
        }
        let (over_budget, verdict) = verdict(&total, budget);
        if budget.is_some() && !total.is_empty() {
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
    let events_text = std::fs::read_to_string(run_dir.join("events.log")).unwrap_or_default();
    let events: Vec<String> = events_text.lines().map(String::from).collect();
    let count = |needle: &str| -> Vec<(String, usize)> {
        ["plant-sim", "rt-controller", "planner", "perception"]
            .iter()
            .map(|p| {
                let n = events
                    .iter()
                    .filter(|l| l.contains(&format!("{p}: {needle}")))
                    .count();
                (p.to_string(), n)
            })
            .filter(|(_, n)| *n > 0)
            .collect()
    };
    let report = RunReport {
        run_dir: run_dir.to_path_buf(),
        rows,
        deaths: count("died"),
        restarts: count("restarted"),
        events,
    };
    let write = |name: &str, bytes: &[u8]| {
        let path = run_dir.join(name);
        crate::write_atomically(&path, bytes).with_context(|| format!("writing {}", path.display()))
    };
    write("report.md", report.to_markdown().as_bytes())?;
    write(
        "report.json",
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    if !plotted.is_empty() {
        crate::bench_jitter::plot(
            "Latencies held to a budget (all instances)",
            &plotted,
            &run_dir.join("latency.svg"),
        )?;
    }
    write(
        "report.html",
        report.to_html(!plotted.is_empty()).as_bytes(),
    )?;
    Ok(report)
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
            self.budget_ns.map_or("-".into(), us),
            self.verdict.clone(),
        ]
    }
}

impl RunReport {
    pub fn to_markdown(&self) -> String {
        let mut out = format!(
            "Run {}\n\n| process | metric | count | p50 (us) | p90 | p99 | p99.9 | max | budget (us) | verdict |\n|---|---|---:|---:|---:|---:|---:|---:|---:|---|\n",
            self.run_dir.display()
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
            "\nDeaths: {}. Restarts: {}.\n",
            list(&self.deaths),
            list(&self.restarts)
        ));
        out.push_str(
            "Measurement to plan includes the measurement's age when the planner's clock triggers (up to one motion-capture period, 5 ms at 200 Hz); with rate_hz = 0 the planner plans on each new measurement instead.\nThe round trip is held to the plant's 1 ms step: a command that takes longer is applied one step late (zero-order hold).\n",
        );
        out
    }

    fn to_html(&self, with_plot: bool) -> String {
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
        let plot = if with_plot {
            std::fs::read_to_string(self.run_dir.join("latency.svg")).unwrap_or_default()
        } else {
            String::new()
        };
        format!(
            "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>vocam run {dir}</title>\n<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:2px 8px;text-align:right}}td:nth-child(-n+2){{text-align:left}}pre{{background:#f4f4f4;padding:1em}}</style></head><body>\n<h1>vocam run {dir}</h1>\n<h2>Latencies (µs)</h2>\n<table><tr><th>process</th><th>metric</th><th>count</th><th>p50</th><th>p90</th><th>p99</th><th>p99.9</th><th>max</th><th>budget</th><th>verdict</th></tr>\n{rows}</table>\n{plot}\n<h2>Events</h2>\n<pre>{events}</pre>\n</body></html>\n",
            dir = escape(&self.run_dir.display().to_string()),
            events = escape(&self.events.join("\n")),
        )
    }
}
