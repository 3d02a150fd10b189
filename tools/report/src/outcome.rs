//! What a supervised run achieved, as the run observer (crate `supervisor`) writes it and
//! the report reads it: the scenario outcome per target and the limit checks
//! (`outcome.json`), and the flange's distance to the target over time (`tracking.csv`).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TargetOutcome {
    pub index: usize,
    pub position: [f64; 3],
    /// When it was first seen, and for how long it was shown (s).
    pub shown_at_s: f64,
    pub shown_s: f64,
    pub reached: bool,
    /// From its appearance to the flange's first sample within the tolerance.
    pub time_to_reach_s: Option<f64>,
    /// Flange distance at the last state before the next target (or the run's end); none
    /// if no state came while it was shown.
    pub final_error_m: Option<f64>,
    pub min_error_m: Option<f64>,
    /// The flange's orientation error at the same states (rad), when the run judged
    /// orientations (the pose task).
    #[serde(default)]
    pub final_rotation_rad: Option<f64>,
    #[serde(default)]
    pub min_rotation_rad: Option<f64>,
}

/// Fields absent from an older run's `outcome.json` read as their defaults.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default)]
pub struct Observation {
    pub reach_tolerance_m: f64,
    /// With the pose task: a target is reached only with the flange's orientation within
    /// this too (rad), at the same state.
    pub reach_tolerance_rad: Option<f64>,
    pub targets: Vec<TargetOutcome>,
    pub states_seen: u64,
    /// Plant instances seen (a restart starts its sequence numbers again).
    pub plant_instances: u64,
    /// Commands the plant refused (beyond the effort limits, NaN), over all instances.
    pub rejected_commands: u64,
    pub commands_seen: u64,
    pub commands_beyond_effort: u64,
    pub plans_seen: u64,
    pub plans_beyond_bounds: u64,
    /// Brake releases, as the plant counted them (summed over plant instances).
    pub brake_releases: u64,
    /// Each joint's largest acceleration over one plant step in the `release_watch_s` after
    /// a release (rad/s²), as the plant measured it, over all instances.
    pub release_max_acceleration: Vec<f64>,
    /// How long after a release the plant watches (s; `shm_schema`'s `RELEASE_WATCH_NS`).
    pub release_watch_s: f64,
    /// Steps in those windows the plant took without a fresh command (the controller late
    /// while the arm left the brakes), over all instances.
    pub release_steps_without_command: u64,
    /// What the arm must never do, as the plant counted it at every step (summed over
    /// plant instances): steps with an arm geom in contact, by what it touched.
    pub contact_steps: BTreeMap<String, u64>,
    /// Steps with a joint within the plant's margin of a position limit.
    pub joint_limit_steps: u64,
    /// Steps with a joint faster than its URDF velocity limit.
    pub velocity_limit_steps: u64,
    /// Each joint's largest acceleration over one plant step (rad/s²), over all instances.
    pub plant_max_acceleration: Vec<f64>,
    /// Commands the controller clamped to the effort limits (summed over its instances).
    pub saturated_commands: u64,
}

impl Observation {
    pub fn targets_reached(&self) -> usize {
        self.targets.iter().filter(|t| t.reached).count()
    }

    /// The scenario outcome as a markdown table.
    pub fn outcome_markdown(&self) -> String {
        let columns = self.outcome_columns();
        let align: Vec<&str> = columns
            .iter()
            .map(|c| {
                if *c == "target (m)" || *c == "reached" {
                    "---"
                } else {
                    "---:"
                }
            })
            .collect();
        let mut out = format!(
            "{}\n\n| {} |\n|{}|\n",
            self.reached_line(),
            columns.join(" | "),
            align.join("|")
        );
        for t in &self.targets {
            out.push_str(&format!("| {} |\n", self.outcome_cells(t).join(" | ")));
        }
        out
    }

    /// The columns of the scenario-outcome table: [`OUTCOME_COLUMNS`], and the rotation
    /// errors when the run judged orientations.
    pub fn outcome_columns(&self) -> Vec<&'static str> {
        let mut columns = OUTCOME_COLUMNS.to_vec();
        if self.reach_tolerance_rad.is_some() {
            columns.extend(ROTATION_COLUMNS);
        }
        columns
    }

    /// `t`'s row of the scenario-outcome table, in the order of [`Self::outcome_columns`].
    pub fn outcome_cells(&self, t: &TargetOutcome) -> Vec<String> {
        let mut cells = t.cells().to_vec();
        if self.reach_tolerance_rad.is_some() {
            let rad = |r: Option<f64>| r.map_or("-".into(), |r| format!("{r:.3}"));
            cells.extend([rad(t.final_rotation_rad), rad(t.min_rotation_rad)]);
        }
        cells
    }

    /// "Targets reached (...): n of m."
    pub fn reached_line(&self) -> String {
        let orientation = self.reach_tolerance_rad.map_or(String::new(), |r| {
            format!(" and turned within {r} rad of the goal")
        });
        format!(
            "Targets reached (flange within {:.0} cm{orientation} while shown): {} of {}.",
            self.reach_tolerance_m * 100.0,
            self.targets_reached(),
            self.targets.len()
        )
    }

    /// Contact steps of every kind.
    pub fn contact_steps_total(&self) -> u64 {
        self.contact_steps.values().sum()
    }

    /// Violations counted by the plant at every step, and the controller's saturation.
    pub fn violations_markdown(&self) -> String {
        let contacts: Vec<String> = self
            .contact_steps
            .iter()
            .map(|(kind, n)| format!("{kind} {n}"))
            .collect();
        let (joint, a) = realtime::largest(&self.plant_max_acceleration);
        format!(
            "Violations (the plant's count at every 1 ms step): contact steps {}; {} steps at a joint limit; {} steps above a velocity limit; largest joint acceleration {a:.1} rad/s² (joint {}). Torque commands clamped to the effort limits by the controller: {}.\n",
            if contacts.is_empty() {
                "none seen".to_string()
            } else {
                contacts.join(", ")
            },
            self.joint_limit_steps,
            self.velocity_limit_steps,
            joint + 1,
            self.saturated_commands,
        )
    }

    pub fn limits_markdown(&self) -> String {
        let (release_joint, release_a) = realtime::largest(&self.release_max_acceleration);
        let (any_joint, any_a) = realtime::largest(&self.plant_max_acceleration);
        format!(
            "Limits: {} commands refused by the plant ({} plant instance(s)); {} of {} commands seen beyond the effort limits; {} of {} plans seen beyond the acceleration bounds. Brake releases: {}; largest joint acceleration over one plant step within {} s after one {:.2} rad/s² (joint {}; at any time {:.2}, joint {}), {} of those steps without a fresh command.\n",
            self.rejected_commands,
            self.plant_instances,
            self.commands_beyond_effort,
            self.commands_seen,
            self.plans_beyond_bounds,
            self.plans_seen,
            self.brake_releases,
            self.release_watch_s,
            release_a,
            release_joint + 1,
            any_a,
            any_joint + 1,
            self.release_steps_without_command,
        )
    }
}

/// The columns of the scenario-outcome table ([`TargetOutcome::cells`]).
pub const OUTCOME_COLUMNS: [&str; 8] = [
    "#",
    "target (m)",
    "shown at (s)",
    "shown for (s)",
    "reached",
    "time to reach (s)",
    "final error (cm)",
    "smallest error (cm)",
];

/// The columns added when a run judged orientations (the pose task).
pub const ROTATION_COLUMNS: [&str; 2] = ["final rotation (rad)", "smallest rotation (rad)"];

impl TargetOutcome {
    /// Its row of the scenario-outcome table, in the order of [`OUTCOME_COLUMNS`].
    pub fn cells(&self) -> [String; 8] {
        let cm = |m: Option<f64>| m.map_or("-".into(), |m| format!("{:.1}", m * 100.0));
        [
            self.index.to_string(),
            format!(
                "[{:.2}, {:.2}, {:.2}]",
                self.position[0], self.position[1], self.position[2]
            ),
            format!("{:.1}", self.shown_at_s),
            format!("{:.1}", self.shown_s),
            if self.reached { "yes" } else { "no" }.into(),
            self.time_to_reach_s
                .map_or("-".into(), |s| format!("{s:.2}")),
            cm(self.final_error_m),
            cm(self.min_error_m),
        ]
    }
}

/// One tracking sample: time, target, flange, distance, brakes.
#[derive(Debug, Clone, Copy)]
pub struct TrackingSample {
    pub t_s: f64,
    pub target: [f64; 3],
    pub flange: [f64; 3],
    pub distance_m: f64,
    pub brakes: bool,
}

/// Reads `tracking.csv` back (for the report's plot); an absent file gives no samples.
pub fn read_tracking(path: &Path) -> anyhow::Result<Vec<TrackingSample>> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(Vec::new());
    };
    let mut samples = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        let v: Vec<f64> = line
            .split(',')
            .map(|x| x.parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("{} line {}: not numbers", path.display(), n + 1))?;
        anyhow::ensure!(
            v.len() == 9,
            "{} line {}: {} fields, expected 9",
            path.display(),
            n + 1,
            v.len()
        );
        samples.push(TrackingSample {
            t_s: v[0],
            target: [v[1], v[2], v[3]],
            flange: [v[4], v[5], v[6]],
            distance_m: v[7],
            brakes: v[8] != 0.0,
        });
    }
    Ok(samples)
}
