//! The event timeline of a supervised run: the supervisor's `events.log` (starts, deaths,
//! restarts, recoveries, injected faults) merged with every process instance's own event
//! log (`<process>-events.log`: the controller's mode changes and missed deadlines, the
//! plant's brakes, pushes and refused commands, the planner's refusals and budget
//! overruns), on one clock: seconds since the supervisor started. `run.json` gives the
//! supervisor's start on the monotonic clock the processes stamp their events with.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};

/// What `run.json` says about a run: when it started on both clocks, so that the
/// processes' event logs (monotonic clock) and interval logs (Unix time) can be put on the
/// supervisor's timeline.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunInfo {
    pub unix_start_s: f64,
    pub monotonic_start_s: f64,
    pub prefix: String,
    pub root: String,
    pub scenario: Option<PathBuf>,
    pub processes: Vec<String>,
    /// The supervisor's pid: its children are the run's processes (absent in older runs).
    #[serde(default)]
    pub supervisor_pid: Option<u32>,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TimelineEvent {
    /// Seconds since the supervisor started.
    pub t_s: f64,
    /// `supervisor`, or the process instance's folder (`planner`, `planner.restart2`, ...).
    pub source: String,
    pub text: String,
}

/// What a marker on the run's time plots stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MarkerKind {
    /// A process died (killed or crashed).
    Death,
    /// A fault the scenario scheduled (any signal).
    Fault,
    /// A scenario push starts.
    Push,
}

impl TimelineEvent {
    pub fn line(&self) -> String {
        format!("{:10.3} {}: {}", self.t_s, self.source, self.text)
    }

    /// Whether this event is marked on the time plots, and as what.
    pub fn marker(&self) -> Option<(MarkerKind, String)> {
        if self.source == "supervisor" {
            // A clean exit (the plant at the scenario's end) is no fault.
            if let Some((process, how)) = self.text.split_once(": died")
                && !how.starts_with(" (exit status 0)")
            {
                return Some((MarkerKind::Death, format!("{process} died")));
            }
            if let Some(rest) = self.text.strip_prefix("fault: ")
                && let Some((signal, rest)) = rest.split_once(" to ")
                && signal.starts_with("SIG")
                && signal != "SIGCONT"
            {
                let process = rest.split(' ').next().unwrap_or_default();
                return Some((MarkerKind::Fault, format!("{signal} {process}")));
            }
        } else if self.text.starts_with("push[") && self.text.contains(" starts") {
            let push = self.text.split(' ').next().unwrap_or_default();
            return Some((MarkerKind::Push, push.to_string()));
        }
        None
    }
}

/// The markers of a timeline: (time, kind, label). A death within a second of a fault
/// injected into the same process is that fault's effect, already marked by it.
pub fn markers(events: &[TimelineEvent]) -> Vec<(f64, MarkerKind, String)> {
    let all: Vec<(f64, MarkerKind, String)> = events
        .iter()
        .filter_map(|e| e.marker().map(|(kind, label)| (e.t_s, kind, label)))
        .collect();
    all.iter()
        .filter(|(t, kind, label)| {
            let process = label.trim_end_matches(" died");
            !(*kind == MarkerKind::Death
                && all.iter().any(|(tf, kf, lf)| {
                    *kf == MarkerKind::Fault
                        && lf.ends_with(&format!(" {process}"))
                        && *tf <= *t
                        && t - tf < 1.0
                }))
        })
        .cloned()
        .collect()
}

pub fn read_run_info(run_dir: &Path) -> anyhow::Result<Option<RunInfo>> {
    let path = run_dir.join("run.json");
    if !path.is_file() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let info = serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?;
    Ok(Some(info))
}

/// The run's events in time order. Without `run.json` (a run of an older supervisor),
/// only the supervisor's own events.
pub fn timeline(run_dir: &Path) -> anyhow::Result<Vec<TimelineEvent>> {
    let mut events = Vec::new();
    let path = run_dir.join("events.log");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    for line in text.lines() {
        let line = line.trim_start();
        if let Some((t, rest)) = line.split_once(' ')
            && let Ok(t) = t.parse::<f64>()
        {
            events.push(TimelineEvent {
                t_s: t,
                source: "supervisor".into(),
                text: rest.to_string(),
            });
        }
    }
    if let Some(info) = read_run_info(run_dir)? {
        let mut folders: Vec<_> = std::fs::read_dir(run_dir)
            .with_context(|| format!("reading {}", run_dir.display()))?
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_dir())
            .collect();
        folders.sort();
        for folder in folders {
            let instance = folder
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let process = instance.split(".restart").next().unwrap_or_default();
            let path = folder.join(realtime::events::event_log_name(process));
            let Ok(text) = std::fs::read_to_string(&path) else {
                continue;
            };
            for line in text.lines() {
                if let Some((t, rest)) = realtime::events::parse_event_line(line) {
                    events.push(TimelineEvent {
                        t_s: t - info.monotonic_start_s,
                        source: instance.clone(),
                        text: rest.to_string(),
                    });
                }
            }
        }
    }
    // Stable: events of one source keep their order.
    events.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    Ok(events)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(source: &str, text: &str) -> TimelineEvent {
        TimelineEvent {
            t_s: 1.0,
            source: source.into(),
            text: text.into(),
        }
    }

    #[test]
    fn a_death_caused_by_an_injected_fault_is_marked_once() {
        let at = |t_s: f64, text: &str| TimelineEvent {
            t_s,
            source: "supervisor".into(),
            text: text.into(),
        };
        let events = [
            at(5.0, "fault: SIGKILL to planner (pid 4), scheduled at 5.0 s"),
            at(5.01, "planner: died (signal 9 (KILL)) after 5.0 s"),
            at(9.0, "rt-controller: died (signal 11 (SEGV)) after 9.0 s"),
        ];
        assert_eq!(
            markers(&events),
            [
                (5.0, MarkerKind::Fault, "SIGKILL planner".to_string()),
                (9.0, MarkerKind::Death, "rt-controller died".to_string())
            ]
        );
    }

    #[test]
    fn markers_are_deaths_faults_and_push_starts() {
        let marker = |source, text| event(source, text).marker();
        assert_eq!(
            marker("supervisor", "planner: died (signal 9 (KILL)) after 3.0 s"),
            Some((MarkerKind::Death, "planner died".into()))
        );
        assert_eq!(
            marker(
                "supervisor",
                "fault: SIGSTOP to planner (pid 12), scheduled at 4.0 s"
            ),
            Some((MarkerKind::Fault, "SIGSTOP planner".into()))
        );
        assert_eq!(
            marker(
                "supervisor",
                "fault: SIGCONT to planner (pid 12), the end of its stop"
            ),
            None
        );
        assert_eq!(
            marker("plant-sim", "push[0] starts at step 100"),
            Some((MarkerKind::Push, "push[0]".into()))
        );
        assert_eq!(marker("plant-sim", "push[0] ends at step 300"), None);
        assert_eq!(marker("supervisor", "planner: restarted, pid 5"), None);
        assert_eq!(
            marker("supervisor", "plant-sim: died (exit status 0) after 30.1 s"),
            None
        );
    }
}
