//! `vocam supervise`: starts the stack of `assets/stack.toml` and keeps it running.
//!
//! - Set-up: the stack description is checked whole before anything starts (unknown keys,
//!   binaries that do not exist, bad cores or priorities, restart policies), errors naming
//!   the file, the line and the field. Resources of dead iceoryx2 nodes of this stack
//!   (left by a crashed run) are removed through iceoryx2's dead-node cleanup.
//! - Start: the processes in order, each with `--prefix`, `--root` and its own folder of the
//!   run directory, waiting for each one's first heartbeat (a process that exits first
//!   fails the start at once, with the end of its log).
//! - Supervision: a process that exits, whose heartbeat is older than the timeout, or
//!   whose loop has stalled (heartbeats come, but the loop passes they carry have not
//!   moved for the timeout; lockstep loops excepted) is killed and restarted by its policy (never / on-failure / always, at most
//!   `max_restarts` in `window_s`, exponential backoff). Every start, death, restart and
//!   recovery (first heartbeat after a restart) goes to `events.log` with its time.
//! - Stop (SIGINT/SIGTERM, `--duration`, or the clean end of an `ends_run` process): the
//!   processes in reverse order with SIGTERM, SIGKILL after `stop_timeout_ms`; then the
//!   stack's leftover shared-memory files are removed.
//! - If the supervisor itself dies, every child gets SIGTERM from the kernel
//!   (PR_SET_PDEATHSIG) and stops in its orderly way; a new supervisor on the same stack
//!   then cleans what is left and starts afresh.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read as _, Seek as _, SeekFrom, Write as _};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Parser as _;
use planner::config::PlannerConfig;
use planner::goal::TaskKind;
use plant_sim::scenario::FaultEntry;
use realtime::clock::monotonic_ns;
use report::outcome::Observation;
use report::timeline::RunInfo;
use serde::Deserialize;

use crate::observer::{Observer, OrientationJudgement};
use shm_schema::messages::{Heartbeat, heartbeat_flags};
use shm_schema::{Channel, StackNames, subscriber};

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    Never,
    OnFailure,
    Always,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ProcessSpec {
    pub name: String,
    /// The binary (next to `vocam`); default: the name.
    pub binary: Option<String>,
    #[serde(default)]
    pub args: Vec<String>,
    pub cpu: Option<usize>,
    pub priority: Option<i32>,
    pub restart: RestartPolicy,
    pub max_restarts: u32,
    pub window_s: f64,
    pub backoff_ms: u64,
    /// A clean exit of this process ends the run.
    #[serde(default)]
    pub ends_run: bool,
    /// Started only when `vocam supervise` is given this flag ([`OPTIONAL_FLAGS`]; e.g.
    /// the live view with `--view`).
    #[serde(default)]
    pub only_with: Option<String>,
    /// The iceoryx2 domain it runs in (a `[[domain]]` of the description); default: the
    /// stack's own `prefix`.
    #[serde(default)]
    pub domain: Option<String>,
}

impl ProcessSpec {
    /// The binary it runs: its `binary`, or its name.
    pub fn binary(&self) -> &str {
        self.binary.as_deref().unwrap_or(&self.name)
    }
}

/// A second iceoryx2 domain of the stack (another host's, or another prefix on this
/// machine), joined to the stack's own by link processes.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DomainSpec {
    pub name: String,
    pub prefix: String,
}

/// The name of the stack's own domain (its top-level `prefix`) in `--domain`.
pub const MAIN_DOMAIN: &str = "main";

/// The flags of `vocam supervise` a process can be started with only (`only_with`).
pub const OPTIONAL_FLAGS: [&str; 1] = ["view"];

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StackSpec {
    pub prefix: String,
    pub root: String,
    pub start_timeout_ms: u64,
    pub heartbeat_timeout_ms: u64,
    pub stop_timeout_ms: u64,
    /// The run observer's reach tolerance: a target counts as reached when the flange comes
    /// this close (m).
    #[serde(default = "default_reach_tolerance_m")]
    pub reach_tolerance_m: f64,
    /// With the pose task, a target also needs the flange turned within this of the goal
    /// orientation (rad).
    #[serde(default = "default_reach_tolerance_rad")]
    pub reach_tolerance_rad: f64,
    /// Further domains (`[[domain]]`), each a prefix of its own.
    #[serde(default, rename = "domain")]
    pub domains: Vec<DomainSpec>,
    #[serde(rename = "process")]
    pub processes: Vec<ProcessSpec>,
    /// The file it was read from (for errors found after reading).
    #[serde(skip)]
    pub file: PathBuf,
}

fn default_reach_tolerance_m() -> f64 {
    0.05
}

fn default_reach_tolerance_rad() -> f64 {
    0.05
}

impl StackSpec {
    /// Reads and checks a stack description (its binaries are checked apart, once the
    /// processes to run are chosen: [`Self::check_binaries`]).
    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_toml(&text, path)
    }

    pub fn from_toml(text: &str, path: &Path) -> anyhow::Result<Self> {
        // toml's message names the line, the column and the field.
        let mut spec: Self =
            toml::from_str(text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let bad =
            |field: String, why: String| anyhow::anyhow!("{}: {field}: {why}", path.display());
        if spec.processes.is_empty() {
            return Err(bad("process".into(), "no process to run".into()));
        }
        // Each domain's files are removed by prefix at the end: no prefix may begin another.
        let mut prefixes = vec![(MAIN_DOMAIN.to_string(), spec.prefix.clone())];
        for (k, d) in spec.domains.iter().enumerate() {
            let field = |f: &str| format!("domain[{k}] ('{}').{f}", d.name);
            if prefixes.iter().any(|(name, _)| *name == d.name) {
                return Err(bad(
                    field("name"),
                    format!("named twice (or '{MAIN_DOMAIN}', the stack's own)"),
                ));
            }
            if let Some((other, p)) = prefixes
                .iter()
                .find(|(_, p)| p.starts_with(&d.prefix) || d.prefix.starts_with(p.as_str()))
            {
                return Err(bad(
                    field("prefix"),
                    format!(
                        "'{}' and domain '{other}''s '{p}': one begins the other, so their shared-memory files could not be told apart",
                        d.prefix
                    ),
                ));
            }
            prefixes.push((d.name.clone(), d.prefix.clone()));
        }
        let cores = core_affinity::get_core_ids().map_or(0, |c| c.len());
        let mut names = Vec::new();
        for (k, p) in spec.processes.iter().enumerate() {
            let field = |f: &str| format!("process[{k}] ('{}').{f}", p.name);
            if names.contains(&p.name) {
                return Err(bad(field("name"), "named twice".into()));
            }
            names.push(p.name.clone());
            if let Some(cpu) = p.cpu
                && cpu >= cores
            {
                return Err(bad(
                    field("cpu"),
                    format!(
                        "{cpu}: this machine has cores 0..{}",
                        cores.saturating_sub(1)
                    ),
                ));
            }
            if let Some(priority) = p.priority
                && !(0..=99).contains(&priority)
            {
                return Err(bad(
                    field("priority"),
                    format!("{priority}: must be 0..=99"),
                ));
            }
            if let Some(flag) = &p.only_with
                && !OPTIONAL_FLAGS.contains(&flag.as_str())
            {
                return Err(bad(
                    field("only_with"),
                    format!("'{flag}': not a flag of vocam supervise ({OPTIONAL_FLAGS:?})"),
                ));
            }
            if let Some(domain) = &p.domain
                && !prefixes.iter().any(|(name, _)| name == domain)
            {
                return Err(bad(
                    field("domain"),
                    format!(
                        "'{domain}': no such domain (the stack has {})",
                        prefixes
                            .iter()
                            .map(|(n, _)| n.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                ));
            }
            if !(p.window_s.is_finite() && p.window_s > 0.0) {
                return Err(bad(
                    field("window_s"),
                    format!("{}: must be > 0", p.window_s),
                ));
            }
        }
        if !(spec.reach_tolerance_m.is_finite() && spec.reach_tolerance_m > 0.0) {
            return Err(bad(
                "reach_tolerance_m".into(),
                format!("{}: must be > 0", spec.reach_tolerance_m),
            ));
        }
        if !(spec.reach_tolerance_rad.is_finite() && spec.reach_tolerance_rad > 0.0) {
            return Err(bad(
                "reach_tolerance_rad".into(),
                format!("{}: must be > 0", spec.reach_tolerance_rad),
            ));
        }
        for (field, value) in [
            ("start_timeout_ms", spec.start_timeout_ms),
            ("heartbeat_timeout_ms", spec.heartbeat_timeout_ms),
            ("stop_timeout_ms", spec.stop_timeout_ms),
        ] {
            if value == 0 {
                return Err(bad(field.into(), "must be > 0".into()));
            }
        }
        spec.file = path.to_path_buf();
        Ok(spec)
    }

    /// The binary each process runs (its `binary`, or its name), in start order.
    pub fn binaries(&self) -> Vec<&str> {
        self.processes.iter().map(ProcessSpec::binary).collect()
    }

    /// That every process's binary is in `bin_dir` (built): an error names the first that
    /// is not, with its process.
    pub fn check_binaries(&self, bin_dir: &Path) -> anyhow::Result<()> {
        for p in &self.processes {
            let binary = bin_dir.join(p.binary());
            anyhow::ensure!(
                binary.is_file(),
                "{}: process '{}'.binary: no such program {} (built?)",
                self.file.display(),
                p.name,
                binary.display()
            );
        }
        Ok(())
    }

    /// Keeps the processes to start with `flags` given: those without `only_with`, and
    /// those whose `only_with` is among `flags`.
    pub fn select(&mut self, flags: &[&str]) {
        self.processes
            .retain(|p| p.only_with.as_deref().is_none_or(|f| flags.contains(&f)));
    }

    /// Keeps only the processes of `domain` (one host's share of a stack that spans two).
    pub fn select_domain(&mut self, domain: &str) -> anyhow::Result<()> {
        anyhow::ensure!(
            domain == MAIN_DOMAIN || self.domains.iter().any(|d| d.name == domain),
            "--domain {domain}: no such domain in the stack description (it has {MAIN_DOMAIN}{})",
            self.domains
                .iter()
                .map(|d| format!(", {}", d.name))
                .collect::<String>()
        );
        self.processes
            .retain(|p| p.domain.as_deref().unwrap_or(MAIN_DOMAIN) == domain);
        anyhow::ensure!(
            !self.processes.is_empty(),
            "--domain {domain}: no process of the stack runs there"
        );
        Ok(())
    }

    /// The names of every domain that runs one of the processes (the stack's own first):
    /// the domains whose dead nodes and files this supervisor cleans. With `--domain`,
    /// the others are another supervisor's (maybe on this machine).
    pub fn domain_names(&self) -> Vec<StackNames> {
        let mut all = Vec::new();
        if self
            .processes
            .iter()
            .any(|p| p.domain.as_deref().is_none_or(|d| d == MAIN_DOMAIN))
        {
            all.push(StackNames::new(self.prefix.clone(), self.root.clone()));
        }
        for d in &self.domains {
            if self
                .processes
                .iter()
                .any(|p| p.domain.as_deref() == Some(d.name.as_str()))
            {
                all.push(StackNames::new(d.prefix.clone(), self.root.clone()));
            }
        }
        all
    }

    /// The names of the domain `p` runs in.
    pub fn names_of(&self, p: &ProcessSpec) -> StackNames {
        let prefix = p
            .domain
            .as_deref()
            .and_then(|name| self.domains.iter().find(|d| d.name == name))
            .map_or(&self.prefix, |d| &d.prefix);
        StackNames::new(prefix.clone(), self.root.clone())
    }
}

#[derive(Debug, Clone)]
pub struct SuperviseOptions {
    pub spec: StackSpec,
    pub bin_dir: PathBuf,
    pub run_dir: PathBuf,
    /// Replaces plant-sim's `--scenario`.
    pub scenario: Option<PathBuf>,
    /// Stop after this long.
    pub duration: Option<Duration>,
    /// The robot description for the run observer.
    pub urdf: PathBuf,
}

impl SuperviseOptions {
    /// The process that runs the scenario: the one whose arguments name a `--scenario`,
    /// else the one running the `plant-sim` binary.
    fn scenario_process(&self) -> Option<&ProcessSpec> {
        let processes = &self.spec.processes;
        processes
            .iter()
            .find(|p| p.args.iter().any(|a| a == "--scenario"))
            .or_else(|| processes.iter().find(|p| p.binary() == "plant-sim"))
    }

    /// `p`'s arguments from the stack description, with `scenario` (if given) as its
    /// `--scenario`: replacing the one there, or added when the plant's arguments have none
    /// (the scenario given is then run, never silently ignored); and for the planner, the
    /// scenario's `task` (if it names one) as its `--task`, replacing the description's.
    pub fn process_args(&self, p: &ProcessSpec, task: Option<TaskKind>) -> Vec<String> {
        let mut args = p.args.clone();
        let takes_scenario = self.scenario_process().is_some_and(|s| s.name == p.name);
        if let Some(scenario) = self.scenario.as_ref().filter(|_| takes_scenario) {
            set_flag(&mut args, "--scenario", &scenario.display().to_string());
        }
        if let Some(task) = task.filter(|_| is_planner(p)) {
            set_flag(&mut args, "--task", task.name());
        }
        args
    }

    /// The settings the stack's planner runs with (its arguments as `process_args` gives
    /// them, read by the planner's own command line), if the stack has a planner.
    pub fn planner_settings(
        &self,
        task: Option<TaskKind>,
    ) -> anyhow::Result<Option<PlannerConfig>> {
        let Some(p) = self.spec.processes.iter().find(|p| is_planner(p)) else {
            return Ok(None);
        };
        let args = self.process_args(p, task);
        let parsed =
            planner::cli::Args::try_parse_from(std::iter::once("planner".to_string()).chain(args))
                .map_err(|e| anyhow::anyhow!("{}: its arguments: {e}", p.name))?;
        planner::cli::settings(&parsed)
            .with_context(|| format!("{}: its settings", p.name))
            .map(Some)
    }

    /// Refuses a `scenario` that no process of the stack would run.
    pub fn check_scenario(&self) -> anyhow::Result<()> {
        if let Some(scenario) = &self.scenario
            && self.scenario_process().is_none()
        {
            bail!(
                "--scenario {}: the stack has no plant-sim process and no process with a --scenario argument to run it",
                scenario.display()
            );
        }
        Ok(())
    }

    /// The scenario the plant runs: `scenario`, or the `--scenario` of a process's
    /// arguments in the stack description.
    pub fn scenario_path(&self) -> Option<PathBuf> {
        self.scenario.clone().or_else(|| {
            self.spec.processes.iter().find_map(|p| {
                let k = p.args.iter().position(|a| a == "--scenario")?;
                p.args.get(k + 1).map(PathBuf::from)
            })
        })
    }

    /// What the supervisor carries out of the scenario: its scheduled faults, checked
    /// against the stack's process names, and the planner task it names, checked.
    pub fn scenario_directions(&self) -> anyhow::Result<ScenarioDirections> {
        let Some(path) = self.scenario_path() else {
            return Ok(ScenarioDirections::default());
        };
        let directions = plant_sim::scenario::Scenario::directions_from_file(&path)?;
        for (i, f) in directions.faults.iter().enumerate() {
            if !self.spec.processes.iter().any(|p| p.name == f.process) {
                bail!(
                    "scenario file {}: fault[{i}].process = '{}': the stack has no such process (it has {})",
                    path.display(),
                    f.process,
                    self.spec
                        .processes
                        .iter()
                        .map(|p| p.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
        }
        let task = match &directions.task {
            None => None,
            Some(name) => Some(TaskKind::parse(name).ok_or_else(|| {
                anyhow::anyhow!(
                    "scenario file {}: task = '{name}': must be reach, obstacle or pose",
                    path.display()
                )
            })?),
        };
        Ok(ScenarioDirections {
            faults: directions.faults,
            task,
        })
    }
}

/// The scenario's part for the supervisor ([`SuperviseOptions::scenario_directions`]).
#[derive(Debug, Clone, Default)]
pub struct ScenarioDirections {
    /// In time order.
    pub faults: Vec<FaultEntry>,
    /// The planner task the scenario is written for: the planner runs it.
    pub task: Option<TaskKind>,
}

/// Whether `p` runs the planner binary.
fn is_planner(p: &ProcessSpec) -> bool {
    p.binary() == "planner"
}

/// `flag value` in `args`: the value after the flag replaced, or the pair added.
fn set_flag(args: &mut Vec<String>, flag: &str, value: &str) {
    match args.iter().position(|a| a == flag) {
        Some(k) if k + 1 < args.len() => args[k + 1] = value.to_string(),
        Some(_) => args.push(value.to_string()),
        None => args.extend([flag.to_string(), value.to_string()]),
    }
}

/// One supervised process.
struct Supervised {
    spec: ProcessSpec,
    child: Option<Child>,
    started: Instant,
    /// Its current instance has sent a heartbeat.
    up: bool,
    last_heartbeat: Instant,
    /// The loop passes its heartbeats last reported, when they last changed, and whether
    /// its loop waits on peers (lockstep: not advancing is no sign of a hang there).
    loop_passes: u64,
    loop_advanced: Instant,
    lockstep: bool,
    /// Restart times within the window.
    restarts: Vec<Instant>,
    restarts_total: u32,
    /// When it died, for the recovery time.
    died_at: Option<Instant>,
    restart_due: Option<Instant>,
    /// Gave up restarting.
    failed: bool,
}

/// What a supervised run did.
#[derive(Debug, Clone, Default)]
pub struct RunSummary {
    pub restarts: BTreeMap<String, u32>,
    pub deaths: BTreeMap<String, u32>,
    pub ended_by: String,
    /// The observer's view (none if the stack never came up whole).
    pub observation: Option<Observation>,
}

struct EventLog {
    file: File,
    start: Instant,
    echo: bool,
}

impl EventLog {
    fn say(&mut self, line: &str) {
        let t = self.start.elapsed().as_secs_f64();
        let _ = writeln!(self.file, "{t:10.3} {line}");
        let _ = self.file.flush();
        if self.echo {
            eprintln!("supervisor: {t:8.3} s {line}");
        }
    }
}

fn describe_exit(status: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt as _;
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exit status {code}"),
        (None, Some(sig)) => format!("signal {sig} ({})", signal_name(sig)),
        _ => "unknown end".into(),
    }
}

fn signal_name(sig: i32) -> &'static str {
    match sig {
        libc::SIGKILL => "KILL",
        libc::SIGTERM => "TERM",
        libc::SIGINT => "INT",
        libc::SIGSEGV => "SEGV",
        libc::SIGABRT => "ABRT",
        libc::SIGSTOP => "STOP",
        _ => "other",
    }
}

/// The last `n` lines of a log file (for a process that failed at start).
fn tail(path: &Path, n: usize) -> String {
    let mut text = String::new();
    if let Ok(mut f) = File::open(path) {
        let len = f.metadata().map_or(0, |m| m.len());
        let _ = f.seek(SeekFrom::Start(len.saturating_sub(4096)));
        let _ = f.read_to_string(&mut text);
    }
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// The metric `status` shows a process's last latency by: (interval log, tag, what).
fn status_metric(process: &str) -> Option<(&'static str, &'static str, &'static str)> {
    match process {
        "rt-controller" => Some(("rt-controller.hlog", "wake_latency", "wake-up lateness")),
        "plant-sim" => Some(("plant-sim.hlog", "wake_latency", "step lateness")),
        "planner" => Some(("planner.hlog", "compute", "compute")),
        "perception" => Some(("perception.hlog", "encode", "encode")),
        _ => None,
    }
}

/// What a run's folder says of `process`'s current instance `pid`: its restarts so far and
/// its last saved second's p99 of its key latency.
fn run_status(run_dir: &Path, process: &str, pid: u32) -> (String, String) {
    let Ok(events) = std::fs::read_to_string(run_dir.join("events.log")) else {
        return ("-".into(), "-".into());
    };
    let restarts = events
        .lines()
        .filter(|l| l.contains(&format!(" {process}: restarted, pid ")))
        .count();
    if current_pid(run_dir, process).ok() != Some(pid as i32) {
        // Not this run's instance (an older run folder, or a stack started by hand).
        return ("-".into(), "-".into());
    }
    let folder = match restarts {
        0 => run_dir.join(process),
        n => run_dir.join(format!("{process}.restart{n}")),
    };
    let latency = status_metric(process)
        .and_then(|(file, tag, what)| {
            let intervals = report::intervals::read_intervals(&folder.join(file), tag).ok()?;
            let (_, last) = intervals.iter().rev().find(|(_, h)| !h.is_empty())?;
            Some(format!(
                "{what} p99 {:.0} us",
                last.value_at_quantile(0.99) as f64 / 1000.0
            ))
        })
        .unwrap_or_else(|| "-".into());
    (restarts.to_string(), latency)
}

/// A table of the stack's processes from their heartbeats over two seconds; with the
/// stack's run folder, also each one's restarts and its last second's latency.
pub fn status(spec: &StackSpec, run_dir: Option<&Path>) -> anyhow::Result<String> {
    use shm_schema::messages::{command_mode, heartbeat_flags};
    let mut domains = Vec::new();
    for names in spec.domain_names() {
        let node = names.node()?;
        let beats = subscriber::<Heartbeat>(&node, &names, Channel::Heartbeat)?;
        domains.push((node, beats));
    }
    let mut latest: BTreeMap<(String, u32), (Heartbeat, Instant)> = BTreeMap::new();
    let mut first: BTreeMap<(String, u32), (u64, Instant)> = BTreeMap::new();
    let end = Instant::now() + Duration::from_secs(2);
    while Instant::now() < end {
        for b in domains
            .iter()
            .flat_map(|(_, beats)| std::iter::from_fn(|| beats.receive().ok().flatten()))
        {
            let hb = *b.payload();
            let name = String::from_utf8_lossy(&hb.process)
                .trim_end_matches('\0')
                .to_string();
            let key = (name, hb.pid);
            first
                .entry(key.clone())
                .or_insert((hb.cycles, Instant::now()));
            latest.insert(key, (hb, Instant::now()));
        }
        if domains[0].0.wait(Duration::from_millis(20)).is_err() {
            break;
        }
    }
    let alive = |pid: u32| unsafe { libc::kill(pid as libc::pid_t, 0) == 0 };
    let mut out = String::from(
        "| process | pid | state | restarts | mode | cycles | rate (/s) | overruns | last second | real-time set-up |\n|---|---:|---|---:|---|---:|---:|---:|---|---|\n",
    );
    for ((name, pid), (hb, at)) in &latest {
        let (c0, t0) = first[&(name.clone(), *pid)];
        let dt = at.duration_since(t0).as_secs_f64();
        let rate = if dt > 0.5 {
            format!("{:.0}", (hb.cycles - c0) as f64 / dt)
        } else {
            "-".into()
        };
        let mode = match hb.mode {
            command_mode::TRACK => "track",
            command_mode::STALE_STATE_HOLD => "stale-state hold",
            _ => "hold",
        };
        let refused = hb.flags
            & (heartbeat_flags::RT_SCHEDULING_REFUSED
                | heartbeat_flags::PINNING_REFUSED
                | heartbeat_flags::MEMORY_LOCK_REFUSED);
        let (restarts, latency) =
            run_dir.map_or(("-".into(), "-".into()), |dir| run_status(dir, name, *pid));
        out.push_str(&format!(
            "| {name} | {pid} | {} | {restarts} | {mode}{} | {} | {rate} | {} | {latency} | {} |\n",
            if alive(*pid) { "running" } else { "gone" },
            if hb.flags & heartbeat_flags::DEGRADED != 0 {
                " (degraded)"
            } else {
                ""
            },
            hb.cycles,
            hb.overruns,
            if refused == 0 {
                "complete"
            } else {
                "REFUSED in part"
            }
        ));
    }
    if latest.is_empty() {
        out.push_str("(no heartbeat in 2 s: is the stack running?)\n");
    }
    Ok(out)
}

/// The pid of the running instance of `process` in a supervised run, from its events log.
pub fn current_pid(run_dir: &Path, process: &str) -> anyhow::Result<i32> {
    let path = run_dir.join("events.log");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut pid = None;
    for line in text.lines() {
        if line.contains(&format!(" {process}: started, pid "))
            || line.contains(&format!(" {process}: restarted, pid "))
        {
            pid = line.rsplit(' ').next().and_then(|p| p.parse().ok());
        } else if line.contains(&format!(" {process}: died")) || line.contains("stopped;") {
            pid = None;
        }
    }
    pid.with_context(|| format!("no running {process} in {}", path.display()))
}

/// Why a pid may not be signalled as a run's process.
#[derive(Debug, thiserror::Error)]
pub enum PidCheckError {
    #[error(
        "{run_dir}: run.json names no supervisor (a run of an older supervisor): refusing to signal pid {pid} on the events log's word alone"
    )]
    NoSupervisor { run_dir: String, pid: i32 },
    #[error("{process} (pid {pid}) of {run_dir} is not running")]
    NotRunning {
        process: String,
        pid: i32,
        run_dir: String,
    },
    #[error(
        "pid {pid} is not {process} of {run_dir}: its parent is pid {parent}, not the run's supervisor (pid {supervisor}); {process} has exited and its pid now belongs to another process, or the supervisor is gone"
    )]
    NotOurs {
        process: String,
        pid: i32,
        parent: i32,
        supervisor: u32,
        run_dir: String,
    },
}

/// The pid of `process` in the run, checked to be the supervisor's child right now, so that
/// a signal never reaches a process that merely inherited a recycled pid.
pub fn verified_pid(run_dir: &Path, process: &str) -> anyhow::Result<i32> {
    let pid = current_pid(run_dir, process)?;
    let info = report::timeline::read_run_info(run_dir)?;
    let Some(supervisor) = info.and_then(|i| i.supervisor_pid) else {
        return Err(PidCheckError::NoSupervisor {
            run_dir: run_dir.display().to_string(),
            pid,
        }
        .into());
    };
    match parent_pid(pid) {
        Some(parent) if parent == supervisor as i32 => Ok(pid),
        Some(parent) => Err(PidCheckError::NotOurs {
            process: process.to_string(),
            pid,
            parent,
            supervisor,
            run_dir: run_dir.display().to_string(),
        }
        .into()),
        None => Err(PidCheckError::NotRunning {
            process: process.to_string(),
            pid,
            run_dir: run_dir.display().to_string(),
        }
        .into()),
    }
}

/// The parent of a live process, from `/proc/<pid>/stat` (the field after the state; the
/// name before it is parenthesised and may hold spaces). None if it does not exist or is
/// a zombie.
fn parent_pid(pid: i32) -> Option<i32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let mut fields = stat.get(stat.rfind(')')? + 1..)?.split_whitespace();
    let state = fields.next()?;
    if state == "Z" || state == "X" {
        return None;
    }
    fields.next()?.parse().ok()
}

/// What a start removed of earlier runs of a stack ([`clean_dead_nodes`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EarlierRunsCleaned {
    /// Dead iceoryx2 nodes (processes killed in an earlier run) whose resources went.
    pub dead_nodes: u64,
    /// Shared-memory objects whose creation a kill interrupted
    /// ([`StackNames::remove_half_created_shared_memory`]).
    pub half_created: usize,
}

/// How long the clean-up of earlier runs may take before the start fails: it takes
/// milliseconds, and a start that waits on it without end says nothing.
pub const CLEAN_UP_TIMEOUT: Duration = Duration::from_secs(20);

/// Removes what dead iceoryx2 nodes of this stack (processes killed in an earlier run)
/// left behind, before any node of this run exists. First the shared-memory objects a kill
/// left half-created (empty: iceoryx2 would wait on one without end): those unchanged for
/// [`HALF_CREATED_AFTER`]; then, when no node of the stack is alive, every empty one, and
/// when one is, the younger ones once they are that old (the start waits for them, at most
/// that long); then each dead node's resources. Fails, naming the stack, if that does
/// not end within [`CLEAN_UP_TIMEOUT`] or iceoryx2 panics in it, instead of hanging.
pub fn clean_dead_nodes(names: &StackNames) -> anyhow::Result<EarlierRunsCleaned> {
    let names_of_thread = names.clone();
    let (done, result) = std::sync::mpsc::channel();
    // How far the clean-up got, for the error if it does not end: the listing's count of
    // live nodes once it is done.
    let alive = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(LISTING_UNFINISHED));
    let alive_of_thread = alive.clone();
    std::thread::Builder::new()
        .name("clean-up".into())
        .spawn(move || {
            let _ = done.send(clean_dead_nodes_now(&names_of_thread, &alive_of_thread));
        })
        .context("starting the clean-up of earlier runs")?;
    let stack = format!("stack '{}{}'", names.prefix, names.root);
    let remedy = format!(
        "once no process of the stack runs, remove /dev/shm/{}* and start again",
        names.prefix
    );
    match result.recv_timeout(CLEAN_UP_TIMEOUT) {
        Ok(cleaned) => cleaned,
        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => bail!(
            "{stack}: removing what dead iceoryx2 nodes of earlier runs left did not end within {} s ({}); {remedy}; /dev/shm holds (name, size, mode):\n{}",
            CLEAN_UP_TIMEOUT.as_secs(),
            match alive.load(std::sync::atomic::Ordering::Relaxed) {
                LISTING_UNFINISHED => String::from("listing the stack's nodes did not end"),
                0 => String::from("no node was alive, half-created objects were removed first"),
                n => format!(
                    "{n} node(s) of the stack were alive, so half-created objects were removed once unchanged for {} s",
                    HALF_CREATED_AFTER.as_secs()
                ),
            },
            names.describe_shared_memory()
        ),
        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => bail!(
            "{stack}: iceoryx2 panicked removing what dead nodes of earlier runs left (its message is above); {remedy}"
        ),
    }
}

/// An empty shared-memory object of the stack unchanged for this long is one a kill left
/// half-created, even while a node of the stack is alive ([`clean_dead_nodes`]).
pub const HALF_CREATED_AFTER: Duration = Duration::from_secs(10);

/// [`clean_dead_nodes`]'s count of live nodes before the listing has ended.
const LISTING_UNFINISHED: usize = usize::MAX;

fn clean_dead_nodes_now(
    names: &StackNames,
    alive_nodes: &std::sync::atomic::AtomicUsize,
) -> anyhow::Result<EarlierRunsCleaned> {
    use iceoryx2::node::{Node, NodeState};
    use iceoryx2::prelude::CallbackProgression;
    let config = names.config()?;
    // No creation takes this long between its two calls: an empty object unchanged for
    // this long was left by a kill, whatever runs now.
    let earlier_half_created = names.remove_half_created_shared_memory(HALF_CREATED_AFTER);
    let mut dead = Vec::new();
    let mut alive = 0;
    Node::<iceoryx2::service::ipc::Service>::list(&config, |state| {
        match state {
            NodeState::Dead(view) => dead.push(view),
            NodeState::Alive(_) => alive += 1,
            _ => {}
        }
        CallbackProgression::Continue
    })
    .context("listing the stack's iceoryx2 nodes")?;
    alive_nodes.store(alive, std::sync::atomic::Ordering::Relaxed);
    // With no live node, every empty one goes. With one (a process of another start, or
    // one that iceoryx2 says is alive for a reason not found: soak runs saw the clean-up
    // wait on an empty object once in 44, with the test's object still there), an empty
    // object younger than `HALF_CREATED_AFTER` may be one a live process is creating: wait
    // until the youngest is that old (at most that long), then remove those still empty,
    // so a start soon after a crash does not rest on the listing.
    let half_created = earlier_half_created
        + if alive == 0 {
            names.remove_half_created_shared_memory(Duration::ZERO)
        } else if let Some(age) = names.youngest_empty_object_age() {
            std::thread::sleep(HALF_CREATED_AFTER.saturating_sub(age));
            names.remove_half_created_shared_memory(HALF_CREATED_AFTER)
        } else {
            0
        };
    let mut dead_nodes = 0;
    for view in dead {
        if view.try_remove_stale_resources().is_ok() {
            dead_nodes += 1;
        }
    }
    Ok(EarlierRunsCleaned {
        dead_nodes,
        half_created,
    })
}

/// Starts instance `instance` (0 first, then one per restart) of `p`; each instance has its
/// own folder (`<name>`, then `<name>.restart<N>`), so a restart keeps what the dead one
/// wrote, and all write to `<name>.log`.
fn start(
    options: &SuperviseOptions,
    directions: &ScenarioDirections,
    p: &ProcessSpec,
    instance: u32,
) -> anyhow::Result<Child> {
    let names = options.spec.names_of(p);
    let dir = match instance {
        0 => options.run_dir.join(&p.name),
        n => options.run_dir.join(format!("{}.restart{n}", p.name)),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let log_path = options.run_dir.join(format!("{}.log", p.name));
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let mut args = options.process_args(p, directions.task);
    if let Some(cpu) = p.cpu {
        args.extend(["--cpu".into(), cpu.to_string()]);
    }
    if let Some(priority) = p.priority {
        args.extend(["--priority".into(), priority.to_string()]);
    }
    args.extend([
        "--prefix".into(),
        names.prefix.clone(),
        "--root".into(),
        names.root.clone(),
        "--run-dir".into(),
        dir.display().to_string(),
    ]);
    let binary = options.bin_dir.join(p.binary());
    let mut command = Command::new(&binary);
    command
        .args(&args)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    // If the supervisor dies, its children get SIGTERM and stop in order (the plant's
    // brakes take over), rather than running on unsupervised.
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        use std::os::unix::process::CommandExt as _;
        command.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    command
        .spawn()
        .with_context(|| format!("starting {}", binary.display()))
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on our own child's pid with a valid signal.
    unsafe { libc::kill(child.id() as libc::pid_t, sig) };
}

/// Runs the stack until a signal, the duration, or the end of an `ends_run` process.
pub fn supervise(options: &SuperviseOptions, echo: bool) -> anyhow::Result<RunSummary> {
    let spec = &options.spec;
    let names = StackNames::new(spec.prefix.clone(), spec.root.clone());
    // Before the run folder: a stack that cannot start leaves none behind.
    spec.check_binaries(&options.bin_dir)?;
    std::fs::create_dir_all(&options.run_dir)
        .with_context(|| format!("creating {}", options.run_dir.display()))?;
    options.check_scenario()?;
    let directions = options.scenario_directions()?;
    let faults = &directions.faults;
    let planner_settings = options.planner_settings(directions.task)?;
    let events_path = options.run_dir.join("events.log");
    let mut events = EventLog {
        file: File::create(&events_path)
            .with_context(|| format!("creating {}", events_path.display()))?,
        start: Instant::now(),
        echo,
    };
    let origin_ns = monotonic_ns();
    let unix_start_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());
    let info = RunInfo {
        unix_start_s,
        monotonic_start_s: origin_ns as f64 * 1e-9,
        prefix: spec.prefix.clone(),
        root: spec.root.clone(),
        scenario: options.scenario_path(),
        processes: spec.processes.iter().map(|p| p.name.clone()).collect(),
        supervisor_pid: Some(std::process::id()),
    };
    let info_path = options.run_dir.join("run.json");
    realtime::report::write_json(&info_path, &info)
        .with_context(|| format!("writing {}", info_path.display()))?;
    let domains = spec.domain_names();
    for d in &domains {
        let cleaned = clean_dead_nodes(d).inspect_err(|e| events.say(&format!("{e:#}")))?;
        events.say(&format!(
            "stack '{}{}': removed the resources of {} dead node(s) of earlier runs",
            d.prefix, d.root, cleaned.dead_nodes
        ));
        if cleaned.half_created > 0 {
            events.say(&format!(
                "stack '{}{}': removed {} shared-memory object(s) a kill left half-created",
                d.prefix, d.root, cleaned.half_created
            ));
        }
    }
    // The stack's own domain: the observer's, and where the stop signals are waited for.
    let node = names.node()?;
    // Every domain's processes beat in their own domain: one subscriber (and node) each.
    let mut domain_nodes = Vec::new();
    let mut beats = Vec::new();
    for d in &domains {
        let n = d.node()?;
        beats.push(subscriber::<Heartbeat>(&n, d, Channel::Heartbeat)?);
        domain_nodes.push(n);
    }
    let heartbeat_timeout = Duration::from_millis(spec.heartbeat_timeout_ms);
    let start_timeout = Duration::from_millis(spec.start_timeout_ms);
    let mut procs: Vec<Supervised> = Vec::new();
    let mut summary = RunSummary::default();
    let deadline = options.duration.map(|d| Instant::now() + d);
    let mut stop_reason = None;

    if let (Some(task), Some(path)) = (directions.task, options.scenario_path()) {
        events.say(&format!(
            "planner: task {} (scenario {} names it)",
            task.name(),
            path.display()
        ));
    }
    // The pose task is judged by orientation too, with the offset the planner plans for.
    let orientation = planner_settings
        .filter(|c| c.task == TaskKind::Pose)
        .map(|c| OrientationJudgement {
            pose_offset: c.pose_offset(),
            tolerance_rad: spec.reach_tolerance_rad,
        });
    // Created before any start, so that a bad robot description fails the run at once.
    let mut observer = Some(Observer::new(
        &node,
        &names,
        &options.urdf,
        &options.run_dir,
        origin_ns,
        spec.reach_tolerance_m,
        orientation,
    )?);

    // Start in order, each after the previous one's first heartbeat.
    for p in &spec.processes {
        let child = start(options, &directions, p, 0)?;
        events.say(&format!("{}: started, pid {}", p.name, child.id()));
        let now = Instant::now();
        procs.push(Supervised {
            spec: p.clone(),
            child: Some(child),
            started: now,
            up: false,
            last_heartbeat: now,
            loop_passes: 0,
            loop_advanced: now,
            lockstep: false,
            restarts: Vec::new(),
            restarts_total: 0,
            died_at: None,
            restart_due: None,
            failed: false,
        });
        let k = procs.len() - 1;
        loop {
            receive_heartbeats(&beats, &mut procs, &mut events)?;
            if procs[k].up {
                break;
            }
            if let Some(status) = procs[k]
                .child
                .as_mut()
                .and_then(|c| c.try_wait().ok().flatten())
            {
                let log = options.run_dir.join(format!("{}.log", p.name));
                stop_all(&mut procs, spec, &mut events);
                remove_shared_memory_files(&domains);
                bail!(
                    "{} ended ({}) before its first heartbeat; the end of {}:\n{}",
                    p.name,
                    describe_exit(&status),
                    log.display(),
                    tail(&log, 12)
                );
            }
            if procs[k].started.elapsed() > start_timeout
                || node.wait(Duration::from_millis(5)).is_err()
            {
                stop_all(&mut procs, spec, &mut events);
                remove_shared_memory_files(&domains);
                bail!(
                    "{}: no heartbeat within {} ms of its start (or the start was interrupted)",
                    p.name,
                    spec.start_timeout_ms
                );
            }
        }
    }
    events.say("all processes up");
    // Scheduled faults count from now; a STOP with a length is followed by a CONT.
    let up_at = Instant::now();
    let mut next_fault = 0;
    let mut continues: Vec<(Instant, String, u32)> = Vec::new();

    while stop_reason.is_none() {
        receive_heartbeats(&beats, &mut procs, &mut events)?;
        // The observer only reports; its failure must not take the stack down.
        if let Some(o) = &mut observer
            && let Err(e) = o.poll()
        {
            events.say(&format!("observer stopped: {e:#}"));
            observer = None;
        }
        let now = Instant::now();
        while let Some(f) = faults.get(next_fault)
            && now.duration_since(up_at).as_secs_f64() >= f.at_s
        {
            next_fault += 1;
            inject(f, &mut procs, &mut events, &mut continues, now);
        }
        continues.retain(|(at, name, pid)| {
            if now < *at {
                return true;
            }
            let current = procs
                .iter()
                .any(|s| &s.spec.name == name && s.child.as_ref().is_some_and(|c| c.id() == *pid));
            if current {
                // SAFETY: kill(2) on our own, still running child.
                unsafe { libc::kill(*pid as libc::pid_t, libc::SIGCONT) };
                events.say(&format!(
                    "fault: SIGCONT to {name} (pid {pid}), the end of its stop"
                ));
            } else {
                events.say(&format!(
                    "fault: no SIGCONT for {name}: pid {pid} is gone (killed and restarted)"
                ));
            }
            false
        });
        for s in procs.iter_mut() {
            // Death, or a heartbeat too old (then killed; its death is seen next round).
            if let Some(child) = s.child.as_mut() {
                if let Ok(Some(status)) = child.try_wait() {
                    let lived = s.started.elapsed().as_secs_f64();
                    s.child = None;
                    s.up = false;
                    // A process that ends the run (the plant at its scenario's end) and
                    // exits cleanly has done its job: not a death.
                    if s.spec.ends_run && status.success() {
                        events.say(&format!(
                            "{}: ended ({}) after {lived:.1} s",
                            s.spec.name,
                            describe_exit(&status)
                        ));
                        stop_reason = Some(format!("{} ended cleanly", s.spec.name));
                        continue;
                    }
                    events.say(&format!(
                        "{}: died ({}) after {lived:.1} s",
                        s.spec.name,
                        describe_exit(&status)
                    ));
                    *summary.deaths.entry(s.spec.name.clone()).or_default() += 1;
                    s.died_at = Some(now);
                    let wanted = match s.spec.restart {
                        RestartPolicy::Never => false,
                        RestartPolicy::OnFailure => !status.success(),
                        RestartPolicy::Always => true,
                    };
                    let window = Duration::from_secs_f64(s.spec.window_s);
                    s.restarts.retain(|t| now.duration_since(*t) < window);
                    if !wanted {
                        events.say(&format!("{}: not restarted (policy)", s.spec.name));
                        s.failed = true;
                    } else if s.restarts.len() as u32 >= s.spec.max_restarts {
                        events.say(&format!(
                            "{}: not restarted: {} restarts within {} s already",
                            s.spec.name,
                            s.restarts.len(),
                            s.spec.window_s
                        ));
                        s.failed = true;
                    } else {
                        let backoff = s.spec.backoff_ms << s.restarts.len().min(16);
                        s.restart_due = Some(now + Duration::from_millis(backoff));
                        events.say(&format!(
                            "{}: restart {} of {} in this window in {backoff} ms",
                            s.spec.name,
                            s.restarts.len() + 1,
                            s.spec.max_restarts
                        ));
                    }
                } else if s.up && now.duration_since(s.last_heartbeat) > heartbeat_timeout {
                    events.say(&format!(
                        "{}: no heartbeat for {} ms: killing it",
                        s.spec.name,
                        now.duration_since(s.last_heartbeat).as_millis()
                    ));
                    signal(child, libc::SIGKILL);
                } else if s.up
                    && !s.lockstep
                    && now.duration_since(s.loop_advanced) > heartbeat_timeout
                {
                    events.say(&format!(
                        "{}: loop stalled: its heartbeats go on but its loop has not advanced for {} ms (at pass {}): killing it",
                        s.spec.name,
                        now.duration_since(s.loop_advanced).as_millis(),
                        s.loop_passes
                    ));
                    // Once: the kill ends it; the restart starts the watch afresh.
                    s.loop_advanced = now;
                    signal(child, libc::SIGKILL);
                }
            } else if let Some(due) = s.restart_due
                && now >= due
            {
                let child = start(options, &directions, &s.spec, s.restarts_total + 1)?;
                events.say(&format!("{}: restarted, pid {}", s.spec.name, child.id()));
                s.child = Some(child);
                s.started = now;
                s.last_heartbeat = now;
                s.loop_advanced = now;
                s.restart_due = None;
                s.restarts.push(now);
                s.restarts_total += 1;
                *summary.restarts.entry(s.spec.name.clone()).or_default() += 1;
            }
        }
        if procs.iter().any(|s| s.failed && s.spec.ends_run) {
            stop_reason = Some("an essential process could not be kept running".into());
        }
        if deadline.is_some_and(|d| now >= d) {
            stop_reason = Some("the duration ran out".into());
        }
        if node.wait(Duration::from_millis(10)).is_err() {
            stop_reason = Some("SIGINT/SIGTERM".into());
        }
    }
    let reason = stop_reason.unwrap_or_default();
    if let Some(o) = observer.take() {
        match o.finish(monotonic_ns()) {
            Ok((observation, _)) => summary.observation = Some(observation),
            Err(e) => events.say(&format!("observer: {e:#}")),
        }
    }
    events.say(&format!("stopping: {reason}"));
    stop_all(&mut procs, spec, &mut events);
    drop(beats);
    drop(domain_nodes);
    drop(node);
    let removed = remove_shared_memory_files(&domains);
    events.say(&format!(
        "stopped; {removed} shared-memory file(s) of the stack removed"
    ));
    summary.ended_by = reason;
    Ok(summary)
}

/// Sends a scheduled fault's signal to the current instance of its process.
fn inject(
    f: &FaultEntry,
    procs: &mut [Supervised],
    events: &mut EventLog,
    continues: &mut Vec<(Instant, String, u32)>,
    now: Instant,
) {
    let Some(child) = procs
        .iter()
        .find(|s| s.spec.name == f.process)
        .and_then(|s| s.child.as_ref())
    else {
        events.say(&format!(
            "fault: SIG{} to {} scheduled at {:.1} s not sent: it is not running",
            f.signal.name(),
            f.process,
            f.at_s
        ));
        return;
    };
    signal(child, f.signal.number());
    events.say(&format!(
        "fault: SIG{} to {} (pid {}), scheduled at {:.1} s",
        f.signal.name(),
        f.process,
        child.id(),
        f.at_s
    ));
    if let Some(for_s) = f.for_s {
        continues.push((
            now + Duration::from_secs_f64(for_s),
            f.process.clone(),
            child.id(),
        ));
    }
}

/// Removes the shared-memory files of every domain of the stack; how many went.
fn remove_shared_memory_files(domains: &[StackNames]) -> usize {
    domains.iter().map(|d| d.remove_shared_memory_files()).sum()
}

type HeartbeatSubscriber =
    iceoryx2::port::subscriber::Subscriber<iceoryx2::service::ipc::Service, Heartbeat, ()>;

fn receive_heartbeats(
    beats: &[HeartbeatSubscriber],
    procs: &mut [Supervised],
    events: &mut EventLog,
) -> anyhow::Result<()> {
    for beats in beats {
        receive_domain_heartbeats(beats, procs, events)?;
    }
    Ok(())
}

fn receive_domain_heartbeats(
    beats: &HeartbeatSubscriber,
    procs: &mut [Supervised],
    events: &mut EventLog,
) -> anyhow::Result<()> {
    while let Some(b) = beats.receive().context("receiving heartbeats")? {
        let hb = b.payload();
        let name = String::from_utf8_lossy(&hb.process);
        let name = name.trim_end_matches('\0');
        for s in procs.iter_mut() {
            let current = s.child.as_ref().is_some_and(|c| c.id() == hb.pid);
            if s.spec.name == name && current {
                s.last_heartbeat = Instant::now();
                s.lockstep = hb.flags & heartbeat_flags::LOCKSTEP != 0;
                if hb.loop_passes != s.loop_passes || !s.up {
                    s.loop_passes = hb.loop_passes;
                    s.loop_advanced = s.last_heartbeat;
                }
                if !s.up {
                    s.up = true;
                    match s.died_at.take() {
                        Some(died) => events.say(&format!(
                            "{}: recovered: first heartbeat of pid {} {:.3} s after the death",
                            s.spec.name,
                            hb.pid,
                            died.elapsed().as_secs_f64()
                        )),
                        None => events.say(&format!(
                            "{}: up (first heartbeat {:.3} s after its start)",
                            s.spec.name,
                            s.started.elapsed().as_secs_f64()
                        )),
                    }
                }
            }
        }
    }
    Ok(())
}

/// SIGTERM in reverse start order, each given `stop_timeout_ms`, then SIGKILL.
fn stop_all(procs: &mut [Supervised], spec: &StackSpec, events: &mut EventLog) {
    let timeout = Duration::from_millis(spec.stop_timeout_ms);
    for s in procs.iter_mut().rev() {
        let Some(mut child) = s.child.take() else {
            continue;
        };
        signal(&child, libc::SIGTERM);
        let asked = Instant::now();
        let status = loop {
            if let Ok(Some(status)) = child.try_wait() {
                break Some(status);
            }
            if asked.elapsed() > timeout {
                break None;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        match status {
            Some(status) => events.say(&format!(
                "{}: stopped ({}) in {} ms",
                s.spec.name,
                describe_exit(&status),
                asked.elapsed().as_millis()
            )),
            None => {
                let _ = child.kill();
                let _ = child.wait();
                events.say(&format!(
                    "{}: did not stop within {} ms of SIGTERM: killed",
                    s.spec.name, spec.stop_timeout_ms
                ));
            }
        }
    }
}
