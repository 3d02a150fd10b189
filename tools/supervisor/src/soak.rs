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
        anyhow::ensure!(
            Instant::now() < give_up && !supervisor.is_finished(),
            "the stack did not come up (see {})",
            events_path.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut rng = StdRng::seed_from_u64(seed);
    let start = Instant::now();
    let mut next_kill = mean_interval_s * rng.random_range(0.5..1.5);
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
        if report.kills.len() < kills && t >= next_kill {
            let victim = &processes[rng.random_range(0..processes.len())];
            if let Ok(pid) = current_pid(&run_dir, victim) {
                // SAFETY: kill(2) on a pid the supervisor's log names.
                unsafe { libc::kill(pid, libc::SIGKILL) };
                report.kills.push((t, victim.clone()));
                bar.set_message(format!("{} kills", report.kills.len()));
            }
            next_kill = t + mean_interval_s * rng.random_range(0.5..1.5);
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
