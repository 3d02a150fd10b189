//! `vocam bench link`: the planner across the Zenoh link against the planner on the
//! real-time host's own domain, in the same invocation and the same scenario
//! (`scenarios/reach.toml`, six targets), supervised as `tools/stack up` runs them (the
//! recorder left out): each at the planner's configured rate and at 500 Hz, one link run
//! whose two link processes are killed (SIGKILL) in the middle, and the vision stack with
//! perception local and across the link (camera frames out, embeddings back; there the
//! measurement is the camera frame).
//!
//! Reported per run: the outcome (targets reached, final and smallest errors, time to
//! reach), the latencies the controller sees (measurement to the plan's first use,
//! the plan's publication to its first use, p50/p99/p99.9/max), the planner's compute and
//! state age, plans the controller refused as too old, the limits (the plant's counters),
//! the controller's wake-up lateness and the plant's round trips over 1 ms, and for the link
//! the tunnels' CPU time (per second and per message) and messages carried; for the killed
//! run, each kill's time to the controller's hold.

use std::path::{Path, PathBuf};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use realtime::{Percentiles, percentiles};
use report::intervals::read_total;
use report::summaries::{ControllerSummary, LinkSummary, PlannerSummary, read_summary};
use serde::Serialize;
use supervisor::supervise::{StackSpec, SuperviseOptions, supervise};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
enum Where {
    Local,
    Link,
    /// The vision stacks: perception local, or across the link (frames out, embeddings in).
    LocalVision,
    LinkVision,
}

impl Where {
    fn crosses(self) -> bool {
        matches!(self, Where::Link | Where::LinkVision)
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct LinkBenchRow {
    pub what: String,
    pub targets_reached: usize,
    pub targets: usize,
    pub mean_final_error_cm: f64,
    pub mean_time_to_reach_s: f64,
    pub plans: u64,
    pub old_plans: u64,
    pub measurement_to_controller_ns: Percentiles,
    pub plan_delivery_ns: Percentiles,
    pub planner_compute_ns: Percentiles,
    pub planner_state_age_ns: Percentiles,
    pub controller_wake_ns: Percentiles,
    pub round_trips_late: u64,
    pub round_trips: u64,
    pub joint_limit_steps: u64,
    pub velocity_limit_steps: u64,
    pub contact_steps: u64,
    /// Both tunnels' CPU time over the run's length (cores), and per message carried.
    pub tunnel_cores: Option<f64>,
    pub tunnel_cpu_us_per_message: Option<f64>,
    pub link_messages: Option<u64>,
    /// Each link kill: its process and the time to the controller's hold (s).
    pub kill_to_hold_s: Vec<(String, f64)>,
}

#[derive(Debug, Clone)]
pub struct LinkBenchConfig {
    pub bin_dir: PathBuf,
    pub out_dir: PathBuf,
    pub scenario: PathBuf,
    pub port: u16,
    /// The runs to make (names of [`RUNS`]); empty: all.
    pub runs: Vec<String>,
}

struct Run {
    path: Where,
    rate_hz: Option<f64>,
    kills: bool,
}

/// Every run, by its `--runs` name, in the order they run.
const RUNS: [(&str, Run); 7] = [
    (
        "local",
        Run {
            path: Where::Local,
            rate_hz: None,
            kills: false,
        },
    ),
    (
        "link",
        Run {
            path: Where::Link,
            rate_hz: None,
            kills: false,
        },
    ),
    (
        "local-500",
        Run {
            path: Where::Local,
            rate_hz: Some(500.0),
            kills: false,
        },
    ),
    (
        "link-500",
        Run {
            path: Where::Link,
            rate_hz: Some(500.0),
            kills: false,
        },
    ),
    (
        "link-killed",
        Run {
            path: Where::Link,
            rate_hz: None,
            kills: true,
        },
    ),
    (
        "vision-local",
        Run {
            path: Where::LocalVision,
            rate_hz: None,
            kills: false,
        },
    ),
    (
        "vision-link",
        Run {
            path: Where::LinkVision,
            rate_hz: None,
            kills: false,
        },
    ),
];

impl Run {
    fn name(&self) -> String {
        format!(
            "{}{}{}",
            match self.path {
                Where::Local => "local",
                Where::Link => "link",
                Where::LocalVision => "vision, local",
                Where::LinkVision => "vision, perception across the link",
            },
            self.rate_hz.map_or(String::new(), |r| format!(", {r} Hz")),
            if self.kills { ", links killed" } else { "" }
        )
    }
}

/// The stack of `run`: the description on private prefixes and port, no recorder, the
/// planner at `rate_hz` if given.
fn stack(cfg: &LinkBenchConfig, run: &Run, k: usize) -> anyhow::Result<StackSpec> {
    let file = match run.path {
        Where::Local => "assets/stack.toml",
        Where::Link => "assets/stack-link.toml",
        Where::LocalVision => "assets/stack-vision.toml",
        Where::LinkVision => "assets/stack-link-vision.toml",
    };
    let mut spec = StackSpec::from_file(Path::new(file))?;
    let pid = std::process::id();
    spec.prefix = format!("vb{pid}_{k}_");
    for d in &mut spec.domains {
        d.prefix = format!("vb{pid}_{k}{}_", d.name);
    }
    spec.processes.retain(|p| p.name != "recorder");
    let endpoint = format!("tcp/127.0.0.1:{}", cfg.port);
    for p in &mut spec.processes {
        for a in &mut p.args {
            if a == "tcp/127.0.0.1:7447" {
                *a = endpoint.clone();
            }
        }
        if p.name == "planner"
            && let Some(r) = run.rate_hz
        {
            // At its own clock: woken by measurements it would plan at most at their
            // 200 Hz, and the link's cost is measured at this rate.
            p.args.extend([
                "--rate-hz".into(),
                r.to_string(),
                "--trigger".into(),
                "clock".into(),
            ]);
        }
    }
    Ok(spec)
}

/// The scenario, with kills of both link ends for a killed run (faults count from the
/// stack's start; the restart backoff, 200 ms, outlasts a plan's 0.25 s horizon only with
/// the tunnel's start, so the hold is measured, not assumed).
fn scenario(cfg: &LinkBenchConfig, run: &Run, dir: &Path) -> anyhow::Result<PathBuf> {
    let mut text = std::fs::read_to_string(&cfg.scenario)
        .with_context(|| format!("reading {}", cfg.scenario.display()))?;
    if run.kills {
        text.push_str(
            "\n[[fault]]\nat_s = 7.0\nprocess = \"link-rt\"\nsignal = \"KILL\"\n\n[[fault]]\nat_s = 15.0\nprocess = \"link-remote\"\nsignal = \"KILL\"\n",
        );
    }
    let path = dir.join("scenario.toml");
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// From each link kill on the timeline to the controller's next hold.
fn kill_to_hold(run_dir: &Path) -> anyhow::Result<Vec<(String, f64)>> {
    let report = report::run::run_report(run_dir)?;
    let mut out = Vec::new();
    for (k, e) in report.timeline.iter().enumerate() {
        let Some(rest) = e.text.strip_prefix("fault: SIGKILL to ") else {
            continue;
        };
        let process = rest.split(' ').next().unwrap_or_default().to_string();
        let hold = report.timeline[k..]
            .iter()
            .find(|h| h.source.starts_with("rt-controller") && h.text.contains("track -> hold"));
        if let Some(h) = hold {
            out.push((process, h.t_s - e.t_s));
        }
    }
    Ok(out)
}

fn one(cfg: &LinkBenchConfig, run: &Run, k: usize) -> anyhow::Result<LinkBenchRow> {
    let run_dir = cfg.out_dir.join(format!("run{k}"));
    let _ = std::fs::remove_dir_all(&run_dir);
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let scenario_dir = cfg.out_dir.join(format!("scenario{k}"));
    std::fs::create_dir_all(&scenario_dir)
        .with_context(|| format!("creating {}", scenario_dir.display()))?;
    let options = SuperviseOptions {
        spec: stack(cfg, run, k)?,
        bin_dir: cfg.bin_dir.clone(),
        run_dir: run_dir.clone(),
        scenario: Some(scenario(cfg, run, &scenario_dir)?),
        duration: None,
        urdf: PathBuf::from("assets/iiwa14.urdf"),
    };
    let summary = supervise(&options, false)?;
    let o = summary
        .observation
        .with_context(|| format!("{}: the run observer saw nothing", run.name()))?;
    let controller: ControllerSummary =
        read_summary(&run_dir.join("rt-controller"), "rt-controller-summary.json")?;
    let planner: PlannerSummary = read_summary(&run_dir.join("planner"), "planner-summary.json")?;
    let hlog = |process: &str, tag: &str| -> anyhow::Result<Percentiles> {
        Ok(percentiles(&read_total(
            &run_dir.join(process).join(format!("{process}.hlog")),
            tag,
        )?))
    };
    let round_trip = read_total(
        &run_dir.join("plant-sim/plant-sim.hlog"),
        "command_round_trip",
    )?;
    let late = round_trip.count_between(1_000_001, u64::MAX);
    let (mut cores, mut per_message, mut messages) = (None, None, None);
    // A killed run's killed instances wrote no summary: its CPU figures would be partial.
    if run.path.crosses() && !run.kills {
        let (mut cpu, mut lived, mut carried) = (0.0, 0.0f64, 0);
        for end in ["link-rt", "link-remote"] {
            for dir in std::fs::read_dir(&run_dir)?.flatten() {
                let name = dir.file_name().to_string_lossy().to_string();
                if name == end || name.starts_with(&format!("{end}.restart")) {
                    let s: LinkSummary = read_summary(&dir.path(), "link-summary.json")?;
                    cpu += s.tunnel_cpu_s;
                    carried += s.messages;
                    lived = lived.max(s.lived_s);
                }
            }
        }
        // Each message is counted at both ends (sent on one, arrived on the other).
        cores = Some(cpu / lived.max(1e-9));
        per_message = Some(cpu * 1e6 / (carried as f64 / 2.0).max(1.0));
        messages = Some(carried / 2);
    }
    let reached: Vec<_> = o.targets.iter().filter(|t| t.reached).collect();
    let mean = |v: Vec<f64>| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    Ok(LinkBenchRow {
        what: run.name(),
        targets_reached: o.targets_reached(),
        targets: o.targets.len(),
        mean_final_error_cm: 100.0
            * mean(o.targets.iter().filter_map(|t| t.final_error_m).collect()),
        mean_time_to_reach_s: mean(reached.iter().filter_map(|t| t.time_to_reach_s).collect()),
        plans: planner.plans,
        old_plans: controller.old_plans,
        measurement_to_controller_ns: hlog("rt-controller", "measurement_to_controller")?,
        plan_delivery_ns: hlog("rt-controller", "plan_age")?,
        planner_compute_ns: hlog("planner", "compute")?,
        planner_state_age_ns: hlog("planner", "state_age")?,
        controller_wake_ns: hlog("rt-controller", "wake_latency")?,
        round_trips_late: late,
        round_trips: round_trip.len(),
        joint_limit_steps: o.joint_limit_steps,
        velocity_limit_steps: o.velocity_limit_steps,
        contact_steps: o.contact_steps_total(),
        tunnel_cores: cores,
        tunnel_cpu_us_per_message: per_message,
        link_messages: messages,
        kill_to_hold_s: if run.kills {
            kill_to_hold(&run_dir)?
        } else {
            Vec::new()
        },
    })
}

pub fn bench_link(cfg: &LinkBenchConfig) -> anyhow::Result<Vec<LinkBenchRow>> {
    let all = RUNS.map(|(name, _)| name).join(", ");
    for name in &cfg.runs {
        anyhow::ensure!(
            RUNS.iter().any(|(n, _)| n == name),
            "--runs {name}: no such run (the runs are {all})"
        );
    }
    std::fs::create_dir_all(&cfg.out_dir)
        .with_context(|| format!("creating {}", cfg.out_dir.display()))?;
    let runs: Vec<&Run> = RUNS
        .iter()
        .filter(|(name, _)| cfg.runs.is_empty() || cfg.runs.iter().any(|r| r == name))
        .map(|(_, run)| run)
        .collect();
    let bar = ProgressBar::new(runs.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:28} [{bar:30}] {pos}/{len} runs {elapsed} ETA {eta}")
            .expect("constant template")
            .progress_chars("=> "),
    );
    let mut rows = Vec::new();
    for (k, run) in runs.into_iter().enumerate() {
        bar.set_message(run.name());
        rows.push(one(cfg, run, k)?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(rows)
}

fn cells(p: &Percentiles) -> String {
    let ms = |ns: u64| format!("{:.2}", ns as f64 / 1e6);
    format!(
        "{} / {} / {} / {}",
        ms(p.p50),
        ms(p.p99),
        ms(p.p99_9),
        ms(p.max)
    )
}

pub fn to_markdown(rows: &[LinkBenchRow]) -> String {
    let mut out = String::from(
        "| run | targets reached | mean final error (cm) | mean time to reach (s) | plans | refused as old | joint-limit / velocity / contact steps |\n|---|---:|---:|---:|---:|---:|---|\n",
    );
    for r in rows {
        out.push_str(&format!(
            "| {} | {} of {} | {:.2} | {:.2} | {} | {} | {} / {} / {} |\n",
            r.what,
            r.targets_reached,
            r.targets,
            r.mean_final_error_cm,
            r.mean_time_to_reach_s,
            r.plans,
            r.old_plans,
            r.joint_limit_steps,
            r.velocity_limit_steps,
            r.contact_steps
        ));
    }
    out.push_str(
        "\n| run | measurement to plan's first use, p50/p99/p99.9/max (ms) | plan publication to first use | planner state age | planner compute | controller wake | round trips over 1 ms | tunnels' CPU (cores) | tunnel CPU per message (us) | messages carried |\n|---|---|---|---|---|---|---:|---:|---:|---:|\n",
    );
    for r in rows {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} of {} | {} | {} | {} |\n",
            r.what,
            cells(&r.measurement_to_controller_ns),
            cells(&r.plan_delivery_ns),
            cells(&r.planner_state_age_ns),
            cells(&r.planner_compute_ns),
            cells(&r.controller_wake_ns),
            r.round_trips_late,
            r.round_trips,
            r.tunnel_cores.map_or("-".into(), |c| format!("{c:.2}")),
            r.tunnel_cpu_us_per_message
                .map_or("-".into(), |c| format!("{c:.0}")),
            r.link_messages.map_or("-".into(), |m| m.to_string()),
        ));
    }
    for r in rows.iter().filter(|r| !r.kill_to_hold_s.is_empty()) {
        let list: Vec<String> = r
            .kill_to_hold_s
            .iter()
            .map(|(p, s)| format!("{p} killed -> hold after {:.0} ms", s * 1e3))
            .collect();
        out.push_str(&format!("\n{}: {}\n", r.what, list.join("; ")));
    }
    out
}

/// The planner across the Zenoh link against the local planner, same scenario, same run.
#[derive(Debug, clap::Args)]
pub struct LinkBenchArgs {
    #[arg(long, default_value = "scenarios/reach.toml")]
    scenario: PathBuf,
    /// The link's TCP port on 127.0.0.1.
    #[arg(long, default_value_t = 7457)]
    port: u16,
    #[arg(long, default_value = "runs/bench-link")]
    out: PathBuf,
    /// Only these runs (comma separated): local, link, local-500, link-500, link-killed,
    /// vision-local, vision-link (default: all).
    #[arg(long, value_delimiter = ',')]
    runs: Vec<String>,
}

impl LinkBenchArgs {
    pub fn run(self) -> anyhow::Result<()> {
        realtime::cli::warn_if_debug_build();
        let cfg = LinkBenchConfig {
            bin_dir: realtime::cli::bin_dir().context("locating the running binary")?,
            out_dir: self.out.clone(),
            scenario: self.scenario,
            port: self.port,
            runs: self.runs,
        };
        let rows = bench_link(&cfg)?;
        println!(
            "bench link: {} (one supervised run each), planner local and across the Zenoh link on loopback\n",
            cfg.scenario.display()
        );
        print!("{}", to_markdown(&rows));
        Ok(realtime::cli::write_json_to(
            Some(&self.out.join("link.json")),
            &rows,
        )?)
    }
}
