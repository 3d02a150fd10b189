//! Scripted scenarios (TOML): where the target cube is over time, an optional obstacle,
//! push disturbances on the arm's links, the arm's start posture, a seeded random mode
//! that generates target positions, and faults for the supervisor to inject (signals to
//! the stack's processes at given times; the plant itself only checks them). Everything is resolved at load time into plain arrays,
//! so querying a scenario in the 1 kHz loop allocates nothing.

use std::path::Path;

use realtime::settings::{SettingsError, SettingsFile};
use serde::Deserialize;
use shm_schema::messages::JOINTS;

use crate::scene::SceneConfig;

/// A comfortable start posture, clear of the table and of the joint limits.
pub const DEFAULT_INITIAL_Q: [f64; JOINTS] = [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0];

/// Why a scenario file was refused.
pub type ScenarioError = SettingsError;

/// What the errors call the file.
const KIND: &str = "scenario file";

/// How the cube moves between two scripted target entries.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Interpolation {
    /// Jumps to each entry at its time (a new reaching goal).
    #[default]
    Step,
    /// Moves linearly (position) and by normalised linear blend (orientation).
    Linear,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioFile {
    /// Simulated seconds after which the plant stops; absent: runs until stopped.
    duration_s: Option<f64>,
    /// The planner task the scenario is written for (`reach`, `obstacle`, `pose`): the
    /// supervisor starts the planner with it. The plant does not use it.
    task: Option<String>,
    #[serde(default)]
    seed: u64,
    #[serde(default)]
    interpolation: Interpolation,
    initial_q: Option<[f64; JOINTS]>,
    #[serde(default)]
    target: Vec<TargetEntry>,
    obstacle: Option<ObstacleEntry>,
    #[serde(default)]
    push: Vec<Push>,
    random: Option<RandomTargets>,
    #[serde(default)]
    fault: Vec<FaultEntry>,
}

/// A signal for the supervisor to send to one of the stack's processes, `at_s` seconds
/// after the whole stack is up (wall clock; in real-time mode the plant's simulated clock
/// runs at the same pace from its start). A `STOP` is followed by a `CONT` after `for_s`,
/// if given and the process still lives (a stop longer than the heartbeat timeout gets it
/// killed and restarted instead).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FaultEntry {
    pub at_s: f64,
    pub process: String,
    pub signal: FaultSignal,
    pub for_s: Option<f64>,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "UPPERCASE")]
pub enum FaultSignal {
    Kill,
    Term,
    Int,
    Stop,
}

impl FaultSignal {
    pub fn number(self) -> i32 {
        match self {
            Self::Kill => libc::SIGKILL,
            Self::Term => libc::SIGTERM,
            Self::Int => libc::SIGINT,
            Self::Stop => libc::SIGSTOP,
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        [Self::Kill, Self::Term, Self::Int, Self::Stop]
            .into_iter()
            .find(|s| s.name() == name)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Kill => "KILL",
            Self::Term => "TERM",
            Self::Int => "INT",
            Self::Stop => "STOP",
        }
    }
}

/// The cube's pose from time `t` on.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TargetEntry {
    pub t: f64,
    pub position: [f64; 3],
    #[serde(default = "identity_wxyz")]
    pub orientation_wxyz: [f64; 4],
}

fn identity_wxyz() -> [f64; 4] {
    [1.0, 0.0, 0.0, 0.0]
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ObstacleEntry {
    pub position: [f64; 3],
    pub radius: f64,
}

/// A force (N) and torque (N m), in world axes at the body's centre of mass, applied to
/// `body` from `start_s` for `duration_s`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Push {
    pub start_s: f64,
    pub duration_s: f64,
    pub body: String,
    pub force: [f64; 3],
    #[serde(default)]
    pub torque: [f64; 3],
}

/// Random target positions, uniform in a box, one every `interval_s`, after the scripted ones.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RandomTargets {
    pub count: usize,
    pub interval_s: f64,
    pub region_min: [f64; 3],
    pub region_max: [f64; 3],
}

/// The part of a scenario the supervisor carries out ([`Scenario::directions_from_file`]).
#[derive(Debug, Clone, PartialEq)]
pub struct SupervisorDirections {
    /// In time order.
    pub faults: Vec<FaultEntry>,
    /// The planner task the scenario is written for, as the file names it.
    pub task: Option<String>,
}

/// A loaded, checked scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub duration_s: Option<f64>,
    pub seed: u64,
    pub interpolation: Interpolation,
    pub initial_q: [f64; JOINTS],
    /// Sorted by time; the first entry holds from t = 0.
    pub targets: Vec<TargetEntry>,
    pub obstacle: Option<ObstacleEntry>,
    pub pushes: Vec<Push>,
    /// Sorted by time.
    pub faults: Vec<FaultEntry>,
    /// The planner task it is written for, as the file names it (see [`ScenarioFile`]).
    pub task: Option<String>,
}

impl Scenario {
    /// The scene's own target, held still, no pushes, running until stopped.
    pub fn hold(scene: &SceneConfig) -> Self {
        Self {
            duration_s: None,
            seed: 0,
            interpolation: Interpolation::Step,
            initial_q: DEFAULT_INITIAL_Q,
            targets: vec![TargetEntry {
                t: 0.0,
                position: scene.target.position,
                orientation_wxyz: identity_wxyz(),
            }],
            obstacle: None,
            pushes: Vec::new(),
            faults: Vec::new(),
            task: None,
        }
    }

    pub fn from_file(path: impl AsRef<Path>, scene: &SceneConfig) -> Result<Self, ScenarioError> {
        let path = path.as_ref();
        Self::from_toml(&SettingsFile::new(KIND, path).read()?, path, scene)
    }

    /// Parses and checks a scenario; `path` names it in errors. Without scripted targets the
    /// scene's target position holds from t = 0.
    pub fn from_toml(text: &str, path: &Path, scene: &SceneConfig) -> Result<Self, ScenarioError> {
        let settings = SettingsFile::new(KIND, path);
        let file: ScenarioFile = settings.parse(text)?;
        let invalid = |field: String, value: String, why| settings.invalid(field, value, why);
        let finite = |field: String, values: &[f64]| {
            if values.iter().all(|v| v.is_finite()) {
                Ok(())
            } else {
                Err(invalid(field, format!("{values:?}"), "must be finite"))
            }
        };
        if let Some(d) = file.duration_s
            && !(d.is_finite() && d > 0.0)
        {
            return Err(invalid(
                "duration_s".into(),
                d.to_string(),
                "must be finite and > 0",
            ));
        }
        let mut targets = file.target.clone();
        let mut last_t = 0.0;
        for (i, entry) in targets.iter_mut().enumerate() {
            if !(entry.t.is_finite() && entry.t >= last_t) {
                return Err(invalid(
                    format!("target[{i}].t"),
                    entry.t.to_string(),
                    "must be finite, >= 0 and not before the previous entry",
                ));
            }
            last_t = entry.t;
            finite(format!("target[{i}].position"), &entry.position)?;
            finite(
                format!("target[{i}].orientation_wxyz"),
                &entry.orientation_wxyz,
            )?;
            let norm = entry
                .orientation_wxyz
                .iter()
                .map(|x| x * x)
                .sum::<f64>()
                .sqrt();
            if norm < 1e-6 {
                return Err(invalid(
                    format!("target[{i}].orientation_wxyz"),
                    format!("{:?}", entry.orientation_wxyz),
                    "must be a non-zero quaternion (w, x, y, z)",
                ));
            }
            entry.orientation_wxyz = entry.orientation_wxyz.map(|x| x / norm);
        }
        if targets.first().is_none_or(|first| first.t > 0.0) {
            targets.insert(
                0,
                TargetEntry {
                    t: 0.0,
                    position: scene.target.position,
                    orientation_wxyz: identity_wxyz(),
                },
            );
        }
        if let Some(random) = file.random {
            if !(random.interval_s.is_finite() && random.interval_s > 0.0) {
                return Err(invalid(
                    "random.interval_s".into(),
                    random.interval_s.to_string(),
                    "must be finite and > 0",
                ));
            }
            finite("random.region_min".into(), &random.region_min)?;
            finite("random.region_max".into(), &random.region_max)?;
            if (0..3).any(|k| random.region_min[k] > random.region_max[k]) {
                return Err(invalid(
                    "random.region_max".into(),
                    format!("{:?}", random.region_max),
                    "must be >= random.region_min on every axis",
                ));
            }
            let mut rng = SplitMix64::new(file.seed ^ 0x5ce7_a210);
            let start = targets.last().map_or(0.0, |e| e.t);
            for k in 0..random.count {
                let position = std::array::from_fn(|a| {
                    let lo = random.region_min[a];
                    lo + (random.region_max[a] - lo) * rng.next_f64()
                });
                targets.push(TargetEntry {
                    t: start + (k + 1) as f64 * random.interval_s,
                    position,
                    orientation_wxyz: identity_wxyz(),
                });
            }
        }
        if let Some(obstacle) = &file.obstacle {
            finite("obstacle.position".into(), &obstacle.position)?;
            if !(obstacle.radius.is_finite() && obstacle.radius > 0.0) {
                return Err(invalid(
                    "obstacle.radius".into(),
                    obstacle.radius.to_string(),
                    "must be finite and > 0",
                ));
            }
        }
        for (i, push) in file.push.iter().enumerate() {
            if !(push.start_s.is_finite() && push.start_s >= 0.0) {
                return Err(invalid(
                    format!("push[{i}].start_s"),
                    push.start_s.to_string(),
                    "must be finite and >= 0",
                ));
            }
            if !(push.duration_s.is_finite() && push.duration_s > 0.0) {
                return Err(invalid(
                    format!("push[{i}].duration_s"),
                    push.duration_s.to_string(),
                    "must be finite and > 0",
                ));
            }
            finite(format!("push[{i}].force"), &push.force)?;
            finite(format!("push[{i}].torque"), &push.torque)?;
        }
        let faults = check_faults(file.fault, path)?;
        let initial_q = file.initial_q.unwrap_or(DEFAULT_INITIAL_Q);
        finite("initial_q".into(), &initial_q)?;
        Ok(Self {
            duration_s: file.duration_s,
            seed: file.seed,
            interpolation: file.interpolation,
            initial_q,
            targets,
            obstacle: file.obstacle,
            pushes: file.push,
            faults,
            task: file.task,
        })
    }

    /// What the supervisor reads of a scenario file: its faults, checked, in time order
    /// (the supervisor injects them), and the planner task it names. The plant checks the
    /// rest of the file when it starts.
    pub fn directions_from_file(path: &Path) -> Result<SupervisorDirections, ScenarioError> {
        let settings = SettingsFile::new(KIND, path);
        let file: ScenarioFile = settings.parse(&settings.read()?)?;
        Ok(SupervisorDirections {
            faults: check_faults(file.fault, path)?,
            task: file.task,
        })
    }

    /// The scene with this scenario's obstacle (if any) put in.
    pub fn apply_to_scene(&self, scene: &SceneConfig) -> SceneConfig {
        let mut scene = scene.clone();
        if let Some(obstacle) = self.obstacle {
            scene.obstacle.enabled = true;
            scene.obstacle.position = obstacle.position;
            scene.obstacle.radius = obstacle.radius;
        }
        scene
    }

    /// Pose of the cube at simulated time `t` (position, unit quaternion w, x, y, z).
    /// Allocation-free (binary search over the sorted entries).
    pub fn target_at(&self, t: f64) -> ([f64; 3], [f64; 4]) {
        let next = self.targets.partition_point(|e| e.t <= t);
        let current = &self.targets[next.saturating_sub(1)];
        match (self.interpolation, self.targets.get(next)) {
            (Interpolation::Linear, Some(following)) if following.t > current.t => {
                let s = (t - current.t) / (following.t - current.t);
                let position = std::array::from_fn(|k| {
                    current.position[k] * (1.0 - s) + following.position[k] * s
                });
                let mut b = following.orientation_wxyz;
                let dot: f64 = (0..4).map(|k| current.orientation_wxyz[k] * b[k]).sum();
                if dot < 0.0 {
                    b = b.map(|x| -x); // blend along the short way
                }
                let q: [f64; 4] =
                    std::array::from_fn(|k| current.orientation_wxyz[k] * (1.0 - s) + b[k] * s);
                let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
                (position, q.map(|x| x / norm))
            }
            _ => (current.position, current.orientation_wxyz),
        }
    }
}

fn check_faults(
    mut faults: Vec<FaultEntry>,
    path: &Path,
) -> Result<Vec<FaultEntry>, ScenarioError> {
    let settings = SettingsFile::new(KIND, path);
    let invalid = |field: String, value: String, why| settings.invalid(field, value, why);
    for (i, fault) in faults.iter().enumerate() {
        if !(fault.at_s.is_finite() && fault.at_s >= 0.0) {
            return Err(invalid(
                format!("fault[{i}].at_s"),
                fault.at_s.to_string(),
                "must be finite and >= 0",
            ));
        }
        if let Some(for_s) = fault.for_s {
            if fault.signal != FaultSignal::Stop {
                return Err(invalid(
                    format!("fault[{i}].for_s"),
                    for_s.to_string(),
                    "only a STOP lasts a while (then CONT)",
                ));
            }
            if !(for_s.is_finite() && for_s > 0.0) {
                return Err(invalid(
                    format!("fault[{i}].for_s"),
                    for_s.to_string(),
                    "must be finite and > 0",
                ));
            }
        }
    }
    faults.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    Ok(faults)
}

/// A tiny seeded generator (SplitMix64): the plant's noise must be reproducible from a seed
/// and cheap enough to draw thousands of samples per frame without allocating.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box-Muller).
    pub fn next_gaussian(&mut self) -> f64 {
        let u1 = 1.0 - self.next_f64(); // in (0, 1]: log is finite
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}
