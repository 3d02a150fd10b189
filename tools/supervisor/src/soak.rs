//! `vocam soak` (`tools/stack soak`): the supervised stack on a long random-reaching
//! scenario while processes are killed (SIGKILL) at random times, and what came of it:
//! faults injected, recoveries (from the supervisor's events) and the worst recovery time
//! per process, and the run observer's limit checks (commands the plant refused or seen
//! beyond the effort limits, plans beyond the acceleration bounds; all must be 0) and share
//! of targets reached.
//!
//! The kills follow a seeded schedule: one every `mean_interval_s` on average (uniform in
//! 0.5-1.5 times it), each on a process drawn at random. The supervisor's observer
//! watches the robot state, the commands, the plans and the target throughout. The restart limits of
//! the stack description are raised to the number of kills: these deaths are deliberate,
//! not a crash loop.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::supervise::{SuperviseOptions, current_pid, supervise};

#[derive(Debug, Clone, Serialize, Default)]
pub struct SoakReport {
    pub seconds: f64,
    pub kills: Vec<(f64, String)>,
    pub deaths: BTreeMap<String, usize>,
    pub recoveries: BTreeMap<String, usize>,
    /// Worst time from a death to the first heartbeat of the new instance (s).
    pub worst_recovery_s: BTreeMap<String, f64>,
    /// The run observer's limit checks and targets.
    pub observation: report::outcome::Observation,
    /// Runs of failed iceoryx2 transfers the processes survived, by process, from every
    /// instance's logs (each logs the first failure of a run of failing cycles).
    pub survived_transfer_failures: BTreeMap<String, usize>,
}

/// Lines of [`shm_schema::transfer::SURVIVED_MARKER`] in the event logs
/// (`<process>-events.log`) of `run_dir`'s instance folders, by process (the process's own
/// log repeats each line, so only the event logs are read).
fn survived_transfer_failures(run_dir: &Path, processes: &[String]) -> BTreeMap<String, usize> {
    let mut counts: BTreeMap<String, usize> = processes.iter().map(|p| (p.clone(), 0)).collect();
    let mut files = Vec::new();
    for entry in std::fs::read_dir(run_dir).into_iter().flatten().flatten() {
        let path = entry.path();
        if path.is_dir() {
            files.extend(
                std::fs::read_dir(&path)
                    .into_iter()
                    .flatten()
                    .flatten()
                    .map(|e| e.path()),
            );
        } else {
            files.push(path);
        }
    }
    for file in files
        .iter()
        .filter(|f| f.extension().is_some_and(|e| e == "log"))
    {
        let owner = |p: &Path| {
            let name = p.file_name()?.to_string_lossy().into_owned();
            processes
                .iter()
                .find(|proc| name.starts_with(proc.as_str()))
                .cloned()
        };
        let Some(process) = owner(file).or_else(|| file.parent().and_then(owner)) else {
            continue;
        };
        let text = std::fs::read_to_string(file).unwrap_or_default();
        *counts.entry(process).or_default() += text
            .lines()
            .filter(|l| l.contains(shm_schema::transfer::SURVIVED_MARKER))
            .count();
    }
    counts
}

/// The seeded kill schedule: one kill every `mean_interval_s` on average (uniform in
/// 0.5-1.5 times it), each on a process drawn at random.
pub struct KillSchedule {
    rng: StdRng,
    mean_interval_s: f64,
    next_s: f64,
}

impl KillSchedule {
    pub fn new(seed: u64, mean_interval_s: f64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let next_s = mean_interval_s * rng.random_range(0.5..1.5);
        Self {
            rng,
            mean_interval_s,
            next_s,
        }
    }

    /// When the next kill is due (s after the stack came up).
    pub fn next_s(&self) -> f64 {
        self.next_s
    }

    /// The kill due at `t_s`: draws its victim (an index below `processes`) and the time
    /// of the next.
    pub fn fire(&mut self, t_s: f64, processes: usize) -> usize {
        let victim = self.rng.random_range(0..processes);
        self.next_s = t_s + self.mean_interval_s * self.rng.random_range(0.5..1.5);
        victim
    }

    /// The first `kills` kills as planned (time, victim index), for a run to be replayed.
    /// A soak fires each when its 20 ms poll finds it due, so its times are up to 20 ms
    /// later and the later kills drift by as much each.
    pub fn planned(
        seed: u64,
        mean_interval_s: f64,
        kills: usize,
        processes: usize,
    ) -> Vec<(f64, usize)> {
        let mut schedule = Self::new(seed, mean_interval_s);
        (0..kills)
            .map(|_| {
                let t = schedule.next_s;
                (t, schedule.fire(t, processes))
            })
            .collect()
    }
}

/// A scenario of random targets lasting `seconds` (plus a margin), written into `dir`.
fn soak_scenario(dir: &Path, seconds: f64, seed: u64) -> anyhow::Result<std::path::PathBuf> {
    let interval = 4.0;
    let count = (seconds / interval).ceil() as usize + 10;
    let text = format!(
        "# Written by vocam soak: random reaching for the whole soak.\nduration_s = {}\nseed = {seed}\n\n[random]\ncount = {count}\ninterval_s = {interval}\nregion_min = [0.45, -0.3, 0.25]\nregion_max = [0.7, 0.3, 0.55]\n",
        count as f64 * interval
    );
    let path = dir.join("soak-scenario.toml");
    realtime::report::write_atomically(&path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

pub fn soak(
    mut options: SuperviseOptions,
    kills: usize,
    mean_interval_s: f64,
    seed: u64,
) -> anyhow::Result<SoakReport> {
    let seconds = mean_interval_s * (kills as f64 + 1.0);
    // The kills are deliberate, not a crash loop: the restart limits must not end the run.
    for p in &mut options.spec.processes {
        p.max_restarts = p.max_restarts.max(kills as u32 + 1);
    }
    std::fs::create_dir_all(&options.run_dir)?;
    options.scenario = Some(soak_scenario(&options.run_dir, seconds, seed)?);
    options.duration = Some(Duration::from_secs_f64(seconds));
    let processes: Vec<String> = options
        .spec
        .processes
        .iter()
        .map(|p| p.name.clone())
        .collect();
    let run_dir = options.run_dir.clone();
    let supervisor = std::thread::spawn(move || supervise(&options, true));

    // Wait for the stack, then kill on schedule.
    let events_path = run_dir.join("events.log");
    let give_up = Instant::now() + Duration::from_secs(60);
    while !std::fs::read_to_string(&events_path)
        .unwrap_or_default()
        .contains("all processes up")
    {
        if supervisor.is_finished() {
            // The supervisor's own error says why (a binary missing, a process that failed
            // at its start).
            let ended = supervisor
                .join()
                .map_err(|_| anyhow::anyhow!("the supervisor thread panicked"))?;
            return Err(match ended {
                Err(e) => e.context("the stack did not come up"),
                Ok(_) => anyhow::anyhow!(
                    "the stack ended before it was up (see {})",
                    events_path.display()
                ),
            });
        }
        anyhow::ensure!(
            Instant::now() < give_up,
            "the stack did not come up within 60 s (see {})",
            events_path.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut schedule = KillSchedule::new(seed, mean_interval_s);
    let start = Instant::now();
    let mut report = SoakReport {
        seconds,
        ..Default::default()
    };
    let bar = indicatif::ProgressBar::new(seconds as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("soak [{bar:30}] {pos}/{len} s {msg} ETA {eta}")
            .expect("constant template")
            .progress_chars("=> "),
    );
    while !supervisor.is_finished() {
        let t = start.elapsed().as_secs_f64();
        bar.set_position(t as u64);
        if report.kills.len() < kills && t >= schedule.next_s() {
            let victim = &processes[schedule.fire(t, processes.len())];
            if let Ok(pid) = current_pid(&run_dir, victim) {
                // SAFETY: kill(2) on a pid the supervisor's log names.
                unsafe { libc::kill(pid, libc::SIGKILL) };
                report.kills.push((t, victim.clone()));
                bar.set_message(format!("{} kills", report.kills.len()));
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    bar.finish_and_clear();
    report.seconds = start.elapsed().as_secs_f64();
    let summary = supervisor
        .join()
        .map_err(|_| anyhow::anyhow!("the supervisor thread panicked"))??;
    report.observation = summary.observation.unwrap_or_default();
    let events = std::fs::read_to_string(&events_path)?;
    for line in events.lines() {
        for p in &processes {
            if line.contains(&format!(" {p}: died")) {
                *report.deaths.entry(p.clone()).or_default() += 1;
            }
            if let Some(rest) = line.split(&format!(" {p}: recovered: ")).nth(1) {
                *report.recoveries.entry(p.clone()).or_default() += 1;
                let secs: f64 = rest
                    .split(" s after")
                    .next()
                    .and_then(|x| x.rsplit(' ').next())
                    .and_then(|x| x.parse().ok())
                    .unwrap_or(f64::NAN);
                let worst = report.worst_recovery_s.entry(p.clone()).or_insert(0.0);
                *worst = worst.max(secs);
            }
        }
    }
    report.survived_transfer_failures = survived_transfer_failures(&run_dir, &processes);
    let path = run_dir.join("soak.json");
    realtime::report::write_json(&path, &report)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(report)
}

impl SoakReport {
    pub fn to_markdown(&self) -> String {
        let mut out = format!(
            "{:.0} s, {} kills (SIGKILL)\n\n| process | killed | deaths seen | recoveries | worst recovery (s) |\n|---|---:|---:|---:|---:|\n",
            self.seconds,
            self.kills.len()
        );
        let mut names: Vec<&String> = self.deaths.keys().collect();
        for (_, p) in &self.kills {
            if !names.contains(&p) {
                names.push(p);
            }
        }
        names.sort();
        names.dedup();
        for p in names {
            out.push_str(&format!(
                "| {p} | {} | {} | {} | {} |\n",
                self.kills.iter().filter(|(_, k)| k == p).count(),
                self.deaths.get(p).unwrap_or(&0),
                self.recoveries.get(p).unwrap_or(&0),
                self.worst_recovery_s
                    .get(p)
                    .map_or("-".into(), |s| format!("{s:.3}"))
            ));
        }
        let survived: Vec<String> = self
            .survived_transfer_failures
            .iter()
            .map(|(p, n)| format!("{p} {n}"))
            .collect();
        out.push_str(&format!(
            "\nRuns of failed transfers survived (from the logs): {}\n",
            survived.join(", ")
        ));
        let o = &self.observation;
        out.push_str(&format!(
            "\n{}{}{}\n",
            o.violations_markdown(),
            o.limits_markdown(),
            o.reached_line()
        ));
        out
    }
}
