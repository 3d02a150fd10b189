//! The exit summaries the processes write into their run folders
//! (`rt-controller-summary.json`, `planner-summary.json`, `plant-sim-summary.json`,
//! `link-summary.json`), read back
//! typed: a missing or mistyped field is an error naming the file, never a silent zero.

use std::path::Path;

use anyhow::Context;
use realtime::MissedDeadlines;
use serde::Deserialize;
use serde::de::DeserializeOwned;

/// What the benchmarks read from `rt-controller-summary.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct ControllerSummary {
    pub cycles: u64,
    pub rejected_plans: u64,
    /// Plans refused as older than the controller's plan-age limit when they arrived.
    pub old_plans: u64,
    pub missed_deadlines: MissedDeadlines,
    pub transfer_errors: u64,
    pub realtime_refusals: Vec<String>,
}

/// What the benchmarks read from `planner-summary.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct PlannerSummary {
    pub triggers: u64,
    pub plans: u64,
    /// Triggers without a plan, by reason.
    pub skipped: Vec<(String, u64)>,
    pub transfer_errors: u64,
    pub realtime_refusals: Vec<String>,
}

/// What the report reads from `plant-sim-summary.json`.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct PlantSummary {
    pub steps: u64,
    pub sim_time_s: f64,
    /// The physics loop's wall time: simulated time falls behind it by the skipped steps.
    pub wall_time_s: f64,
    pub missed_deadlines: MissedDeadlines,
}

/// What the benchmarks read from `link-summary.json` (a link process's orderly end).
#[derive(Debug, Clone, Deserialize)]
pub struct LinkSummary {
    pub lived_s: f64,
    /// Messages counted on the forwarded channels in its domain, both ways.
    pub messages: u64,
    /// The tunnel's CPU time (user + system).
    pub tunnel_cpu_s: f64,
}

/// Reads summary `file` from `dir`.
pub fn read_summary<T: DeserializeOwned>(dir: &Path, file: &str) -> anyhow::Result<T> {
    let path = dir.join(file);
    let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("{}", path.display()))
}
