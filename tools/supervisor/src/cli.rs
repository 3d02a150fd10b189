//! The supervisor's commands: `supervise` (what `tools/stack up` runs), `soak`, `status`,
//! `kill` and `report`, as [`StackCommand`]: the `vocam-stack` binary's, and the same in
//! the `vocam` command. And the run folder's default name.

use std::path::{Path, PathBuf};

use anyhow::Context;
use realtime::cli::bin_dir;
use report::cli::print_run_report;
use report::run::latest_run;

use crate::supervise::{StackSpec, SuperviseOptions, status, supervise, verified_pid};

/// The commands that run a stack and look at it: all a stack needs, without the tools
/// that train and evaluate networks (and link candle).
#[derive(Debug, clap::Subcommand)]
pub enum StackCommand {
    Supervise(SuperviseArgs),
    Soak(SoakArgs),
    Status(StatusArgs),
    Kill(KillArgs),
    Report(report::cli::ReportArgs),
}

impl StackCommand {
    pub fn run(self) -> anyhow::Result<()> {
        match self {
            StackCommand::Supervise(a) => a.run(),
            StackCommand::Soak(a) => a.run(),
            StackCommand::Status(a) => a.run(),
            StackCommand::Kill(a) => a.run(),
            StackCommand::Report(a) => a.run(),
        }
    }
}

/// Start the stack of a stack description and keep it running (restarts by policy,
/// event log, orderly stop); `tools/stack up` runs this.
#[derive(Debug, clap::Args)]
pub struct SuperviseArgs {
    #[arg(long, default_value = "assets/stack.toml")]
    config: PathBuf,
    /// Replaces plant-sim's scenario (and is where the scheduled faults are read from).
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Stop after this many seconds (default: when the plant's scenario ends, or Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    /// Run directory (default: runs/<UTC date and time>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// The robot description for the run observer (flange position).
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: PathBuf,
    /// Leave the stack description's `recorder` process out (no run.mcap).
    #[arg(long)]
    no_record: bool,
    /// Start the processes marked `only_with = "view"`: the live view (its address is in
    /// the stack description and in <run>/view/view.json).
    #[arg(long)]
    view: bool,
    /// Start only the processes of this domain of the stack description (`main`, the
    /// stack's own, or a `[[domain]]`'s name): one host's share of a stack that spans two.
    #[arg(long)]
    domain: Option<String>,
    /// Print the binaries the chosen processes run, one per line, and start nothing
    /// (what `tools/stack up` builds).
    #[arg(long)]
    list_binaries: bool,
}

/// The name of the recorder process in a stack description.
pub const RECORDER: &str = "recorder";

impl SuperviseArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let mut spec = StackSpec::from_file(&self.config)?;
        if self.no_record {
            spec.processes.retain(|p| p.name != RECORDER);
        }
        spec.select(if self.view { &["view"] } else { &[] });
        if let Some(domain) = &self.domain {
            spec.select_domain(domain)?;
        }
        if self.list_binaries {
            let mut binaries = spec.binaries();
            binaries.sort_unstable();
            binaries.dedup();
            println!("{}", binaries.join("\n"));
            return Ok(());
        }
        let bin_dir = bin_dir()?;
        if let Some(d) = self.duration {
            anyhow::ensure!(d.is_finite() && d > 0.0, "--duration must be > 0 s");
        }
        let run_dir = self.run_dir.unwrap_or_else(|| stamped_run_dir(""));
        let options = SuperviseOptions {
            spec,
            bin_dir,
            run_dir: run_dir.clone(),
            scenario: self.scenario,
            duration: self.duration.map(std::time::Duration::from_secs_f64),
            urdf: self.urdf,
        };
        eprintln!("supervisor: run directory {}", run_dir.display());
        let summary = supervise(&options, true)?;
        println!(
            "supervisor: run ended ({}); restarts {:?}, deaths {:?}; events in {}\n",
            summary.ended_by,
            summary.restarts,
            summary.deaths,
            run_dir.join("events.log").display()
        );
        print_run_report(&run_dir)
    }
}

/// Kill random processes of the supervised stack at random times and report the
/// recoveries, limit violations and targets reached.
#[derive(Debug, clap::Args)]
pub struct SoakArgs {
    #[arg(long, default_value_t = 10)]
    kills: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Mean time between kills (s).
    #[arg(long, default_value_t = 10.0)]
    mean_interval_s: f64,
    #[arg(long, default_value = "assets/stack.toml")]
    config: PathBuf,
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: PathBuf,
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Print the kill schedule (time after the stack is up, process) and run nothing.
    #[arg(long)]
    print_schedule: bool,
}

impl SoakArgs {
    pub fn run(self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.mean_interval_s.is_finite() && self.mean_interval_s >= 1.0,
            "--mean-interval-s must be >= 1"
        );
        let bin_dir = bin_dir()?;
        let mut spec = StackSpec::from_file(&self.config)?;
        spec.select(&[]);
        if self.print_schedule {
            let names: Vec<&str> = spec.processes.iter().map(|p| p.name.as_str()).collect();
            println!("| kill | at (s after all processes up) | process |\n|---:|---:|---|");
            let planned = crate::soak::KillSchedule::planned(
                self.seed,
                self.mean_interval_s,
                self.kills,
                names.len(),
            );
            for (k, (t, victim)) in planned.into_iter().enumerate() {
                println!("| {} | {t:.2} | {} |", k + 1, names[victim]);
            }
            return Ok(());
        }
        let run_dir = self.run_dir.unwrap_or_else(|| stamped_run_dir("soak-"));
        let options = SuperviseOptions {
            spec,
            bin_dir,
            run_dir: run_dir.clone(),
            scenario: None,
            duration: None,
            urdf: self.urdf,
        };
        let report = crate::soak::soak(options, self.kills, self.mean_interval_s, self.seed)?;
        println!("soak: {}\n", run_dir.display());
        print!("{}", report.to_markdown());
        println!();
        print_run_report(&run_dir)
    }
}

/// The stack's processes as their heartbeats tell (pid, mode, cycles, overruns,
/// real-time refusals), from two seconds of listening.
#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    #[arg(long, default_value = "assets/stack.toml")]
    config: PathBuf,
    /// The run folder for restarts and latencies (default: the newest in runs/).
    #[arg(long)]
    run_dir: Option<PathBuf>,
}

impl StatusArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let spec = StackSpec::from_file(&self.config)?;
        let run_dir = self.run_dir.or_else(|| latest_run(Path::new("runs")).ok());
        print!("{}", status(&spec, run_dir.as_deref())?);
        Ok(())
    }
}

/// Send a signal to a process of the newest (or the given) supervised run, for fault
/// injection by hand.
#[derive(Debug, clap::Args)]
pub struct KillArgs {
    /// plant-sim, rt-controller or planner.
    process: String,
    /// KILL, TERM, INT or STOP.
    #[arg(long, default_value = "KILL")]
    signal: String,
    /// Wait this many seconds first.
    #[arg(long, default_value_t = 0.0)]
    after: f64,
    #[arg(long)]
    run_dir: Option<PathBuf>,
}

impl KillArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let KillArgs {
            process,
            signal,
            after,
            run_dir,
        } = self;
        let sig = plant_sim::scenario::FaultSignal::from_name(&signal)
            .with_context(|| format!("--signal {signal}: must be KILL, TERM, INT or STOP"))?
            .number();
        anyhow::ensure!(after.is_finite() && after >= 0.0, "--after must be >= 0 s");
        let run_dir = match run_dir {
            Some(d) => d,
            None => latest_run(Path::new("runs"))?,
        };
        std::thread::sleep(std::time::Duration::from_secs_f64(after));
        let pid = verified_pid(&run_dir, &process)?;
        // SAFETY: kill(2) with a pid the supervisor's log names, checked to be its child
        // right now, and a valid signal.
        if unsafe { libc::kill(pid, sig) } != 0 {
            anyhow::bail!("{process} (pid {pid}): {}", std::io::Error::last_os_error());
        }
        println!(
            "sent SIG{signal} to {process} (pid {pid}) of {}",
            run_dir.display()
        );
        Ok(())
    }
}

fn unix_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// `YYYYmmdd-HHMMSS` in UTC for a Unix time (civil-from-days, so no date crate is needed).
fn utc_stamp(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}{month:02}{day:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// `runs/<prefix><the UTC time now>`: a run's folder when none is given.
fn stamped_run_dir(prefix: &str) -> PathBuf {
    PathBuf::from(format!("runs/{prefix}{}", utc_stamp(unix_now())))
}
