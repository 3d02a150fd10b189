//! The planner's settings (`assets/planner.toml`): task and model, goal source, loop rate
//! and real-time set-up, the time and age limits, the workspace goals must lie in, the
//! margins the QP keeps inside the joint limits, and the pose task's orientation offset;
//! every value checked with the field named.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use realtime::settings::{SettingsError, SettingsFile};
use robot_model::Model;
use serde::Deserialize;
use trajectory_qp::qp::{KnotLimits, QpSpec};

use crate::goal::TaskKind;
use crate::plausibility::PlausibilitySettings;
use crate::safety::SafetySettings;
use crate::surfaces::{SupportSurfaces, SurfacesError};

/// What the errors call the settings file.
const KIND: &str = "planner settings";

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error(transparent)]
    Settings(#[from] SettingsError),
    #[error(
        "planner settings: joint_limits.position_overrides.{joint} = [{lower}, {upper}]: {why} (robot description {urdf})"
    )]
    PositionOverride {
        joint: String,
        lower: f64,
        upper: f64,
        why: &'static str,
        urdf: PathBuf,
    },
}

/// The vision reaching network's default file.
pub const VISION_MODEL: &str = "models/qpnet-vision.safetensors";

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum GoalSource {
    MotionCapture,
    Vision,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    task: String,
    model: Option<PathBuf>,
    urdf: Option<PathBuf>,
    scene: Option<PathBuf>,
    goal_source: GoalSource,
    #[serde(default)]
    network_weights: NetworkWeights,
    #[serde(rename = "loop")]
    timing: LoopSettings,
    limits: Limits,
    workspace: Workspace,
    joint_limits: JointLimitMargins,
    pose: PoseSettings,
    #[serde(default)]
    safety: SafetySettings,
    #[serde(default)]
    vision: PlausibilitySettings,
}

#[derive(Debug, Clone, PartialEq)]
pub struct PlannerConfig {
    pub task: TaskKind,
    pub model: PathBuf,
    /// The robot description (for the obstacle check's kinematics).
    pub urdf: PathBuf,
    /// The plant's scene file, for the support surfaces (the table top, the floor).
    pub scene: PathBuf,
    pub goal_source: GoalSource,
    /// How the network's weights are held in memory at inference.
    pub network_weights: NetworkWeights,
    pub timing: LoopSettings,
    pub limits: Limits,
    pub workspace: Workspace,
    pub joint_limits: JointLimitMargins,
    pub pose: PoseSettings,
    /// The Cartesian rows' margins (`[safety]`; defaults when absent).
    pub safety: SafetySettings,
    /// The camera planners' goal plausibility check (`[vision]`; defaults when absent).
    pub vision: PlausibilitySettings,
}

/// How far inside the joint limits every knot of a plan stays (the trajectory QP's knot
/// limits), and position ranges tighter than the URDF's for joints whose whole range is
/// not free. The data generation uses the planner's, and a model records the limits it was
/// trained for: a model is used only with limits inside its own.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct JointLimitMargins {
    /// Knots keep this far (rad) inside each position limit.
    pub position_margin_rad: f64,
    /// Knots keep |v| <= (1 - this) times each velocity limit.
    pub velocity_margin_fraction: f64,
    /// Position ranges `[lower, upper]` (rad) that replace the URDF's for these joints (by
    /// URDF joint name), inside them; the margin applies inside these as inside the URDF's.
    #[serde(default)]
    pub position_overrides: BTreeMap<String, [f64; 2]>,
}

impl JointLimitMargins {
    /// The reference QP ([`QpSpec::default`]) with `robot`'s joint limits, narrowed by the
    /// overrides, less the margins. An override naming no joint of `robot`, or not inside
    /// its URDF range, is refused (`urdf` names the file in the error).
    pub fn qp_spec(&self, robot: &Model, urdf: &Path) -> Result<QpSpec, ConfigError> {
        let names: Vec<&str> = robot.joint_names().collect();
        for (joint, &[lower, upper]) in &self.position_overrides {
            let refuse = |why| ConfigError::PositionOverride {
                joint: joint.clone(),
                lower,
                upper,
                why,
                urdf: urdf.to_path_buf(),
            };
            let Some(j) = names.iter().position(|n| *n == joint.as_str()) else {
                return Err(refuse("no such joint"));
            };
            if !(lower.is_finite() && upper.is_finite() && lower < upper) {
                return Err(refuse("must be finite with lower < upper"));
            }
            let l = &robot.limits[j];
            if lower < l.lower || upper > l.upper {
                return Err(refuse("must lie inside the URDF's limits"));
            }
            if upper - lower <= 2.0 * self.position_margin_rad {
                return Err(refuse("leaves no range inside the position margin"));
            }
        }
        let range = |j: usize| {
            let l = &robot.limits[j];
            self.position_overrides
                .get(names[j])
                .map_or((l.lower, l.upper), |r| (r[0], r[1]))
        };
        let n = robot.limits.len();
        Ok(QpSpec {
            knot_limits: Some(KnotLimits {
                q_min: (0..n)
                    .map(|j| range(j).0 + self.position_margin_rad)
                    .collect(),
                q_max: (0..n)
                    .map(|j| range(j).1 - self.position_margin_rad)
                    .collect(),
                v_max: robot
                    .limits
                    .iter()
                    .map(|l| l.velocity * (1.0 - self.velocity_margin_fraction))
                    .collect(),
            }),
            ..QpSpec::default()
        })
    }
}

/// How the network's weights are held at inference (`network_weights`): the trained f32
/// values, or rounded to bfloat16 (half the bytes to read per inference, the outputs
/// moved by the rounding).
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum NetworkWeights {
    #[default]
    F32,
    Bf16,
}

/// What wakes the planner's loop (`[loop] trigger`).
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PlanTrigger {
    /// The goal's measurements: the loop sleeps until the event service of its goal
    /// channel (`target_ready`, or `image_embedding_ready` for vision) says one was
    /// published, and plans on the first measurement at or after each multiple of the
    /// period on the measurements' simulated clock (every one with `rate_hz = 0`), so a
    /// plan starts as its measurement arrives.
    #[default]
    Measurement,
    /// The loop's own wall clock at `rate_hz`: each plan from the newest measurement, which
    /// waits for the next tick (up to a period).
    Clock,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LoopSettings {
    /// Plans per second (the measurement trigger: at most one per measurement); 0: one per
    /// new measurement.
    pub rate_hz: f64,
    #[serde(default)]
    pub trigger: PlanTrigger,
    pub cpu: Option<usize>,
    pub priority: i32,
    pub lock_memory: bool,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    pub budget_ms: f64,
    pub max_measurement_age_ms: f64,
    pub max_state_age_ms: f64,
}

/// The region goals must lie in.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Workspace {
    pub min_radius_m: f64,
    pub max_reach_m: f64,
    pub shoulder_height_m: f64,
    pub min_z_m: f64,
    /// Goals, and the watched link frames at every knot of a plan, keep this far above the
    /// table top or the floor under them.
    pub surface_margin_m: f64,
}

/// Why a goal is outside the workspace.
pub const TOO_CLOSE: &str = "too close to the base axis";
pub const BEYOND_REACH: &str = "beyond the arm's reach";
pub const TOO_LOW: &str = "too low";

impl Workspace {
    /// Why `p` is outside, if it is.
    pub fn check(&self, p: &[f64; 3]) -> Result<(), &'static str> {
        let radius = (p[0] * p[0] + p[1] * p[1]).sqrt();
        let from_shoulder = (radius * radius + (p[2] - self.shoulder_height_m).powi(2)).sqrt();
        if radius < self.min_radius_m {
            Err(TOO_CLOSE)
        } else if from_shoulder > self.max_reach_m {
            Err(BEYOND_REACH)
        } else if p[2] < self.min_z_m {
            Err(TOO_LOW)
        } else {
            Ok(())
        }
    }
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PoseSettings {
    pub offset_rpy: [f64; 3],
}

impl PlannerConfig {
    /// Whether the loop plans on its own clock (`trigger = "clock"` with a rate).
    pub fn plans_on_clock(&self) -> bool {
        self.timing.trigger == PlanTrigger::Clock && self.period_ns().is_some()
    }

    /// Whether the loop sleeps on its goal measurements' event (the measurement trigger,
    /// not in lockstep).
    pub fn wakes_on_measurements(&self, lockstep: bool) -> bool {
        !(lockstep || self.plans_on_clock())
    }

    /// Holds `net`'s weights as `network_weights` says.
    pub fn hold_weights(&self, net: &mut crate::qpnet::QpNet) {
        if self.network_weights == NetworkWeights::Bf16 {
            net.use_bf16_weights();
        }
    }

    /// The turn from the cube's orientation to the flange's desired one (pose task).
    pub fn pose_offset(&self) -> nalgebra::Matrix3<f64> {
        robot_model::Pose::from_xyz_rpy([0.0; 3], self.pose.offset_rpy).rotation
    }

    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        Self::from_toml(&SettingsFile::new(KIND, path).read()?, path)
    }

    pub fn from_toml(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let file = SettingsFile::new(KIND, path);
        let raw: RawConfig = file.parse(text)?;
        let invalid =
            |field: &str, value: String, why| ConfigError::from(file.invalid(field, value, why));
        let task = TaskKind::parse(&raw.task)
            .ok_or_else(|| invalid("task", raw.task.clone(), "must be reach, obstacle or pose"))?;
        if raw.goal_source == GoalSource::Vision && task != TaskKind::Reach {
            return Err(invalid(
                "goal_source",
                "vision".into(),
                "the vision network is a reaching network: vision needs task = \"reach\"",
            ));
        }
        let t = &raw.timing;
        if !(t.rate_hz.is_finite() && (t.rate_hz == 0.0 || (1.0..=1000.0).contains(&t.rate_hz))) {
            return Err(invalid(
                "loop.rate_hz",
                t.rate_hz.to_string(),
                "must be 0 (every measurement) or 1..1000",
            ));
        }
        if t.trigger == PlanTrigger::Clock && t.rate_hz == 0.0 {
            return Err(invalid(
                "loop.trigger",
                "clock".into(),
                "a clock needs a rate: rate_hz > 0, or trigger = \"measurement\"",
            ));
        }
        if !(0..=99).contains(&t.priority) {
            return Err(invalid(
                "loop.priority",
                t.priority.to_string(),
                "must be 0 (do not ask) or a SCHED_FIFO priority 1..99",
            ));
        }
        let l = &raw.limits;
        for (field, value) in [
            ("limits.budget_ms", l.budget_ms),
            ("limits.max_measurement_age_ms", l.max_measurement_age_ms),
            ("limits.max_state_age_ms", l.max_state_age_ms),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(invalid(field, value.to_string(), "must be finite and > 0"));
            }
        }
        let w = &raw.workspace;
        for (field, value) in [
            ("workspace.min_radius_m", w.min_radius_m),
            ("workspace.max_reach_m", w.max_reach_m),
            ("workspace.shoulder_height_m", w.shoulder_height_m),
            ("workspace.min_z_m", w.min_z_m),
            ("workspace.surface_margin_m", w.surface_margin_m),
        ] {
            if !value.is_finite() {
                return Err(invalid(field, value.to_string(), "must be finite"));
            }
        }
        if w.surface_margin_m < 0.0 {
            return Err(invalid(
                "workspace.surface_margin_m",
                w.surface_margin_m.to_string(),
                "must be >= 0",
            ));
        }
        if w.max_reach_m <= w.min_radius_m.max(0.0) {
            return Err(invalid(
                "workspace.max_reach_m",
                w.max_reach_m.to_string(),
                "must exceed workspace.min_radius_m",
            ));
        }
        let j = &raw.joint_limits;
        if !(j.position_margin_rad.is_finite() && (0.0..0.5).contains(&j.position_margin_rad)) {
            return Err(invalid(
                "joint_limits.position_margin_rad",
                j.position_margin_rad.to_string(),
                "must be in [0, 0.5) rad",
            ));
        }
        if !(j.velocity_margin_fraction.is_finite()
            && (0.0..1.0).contains(&j.velocity_margin_fraction))
        {
            return Err(invalid(
                "joint_limits.velocity_margin_fraction",
                j.velocity_margin_fraction.to_string(),
                "must be in [0, 1)",
            ));
        }
        if raw.pose.offset_rpy.iter().any(|v| !v.is_finite()) {
            return Err(invalid(
                "pose.offset_rpy",
                format!("{:?}", raw.pose.offset_rpy),
                "must be finite",
            ));
        }
        if let Err((field, value, why)) = raw.safety.check().and(raw.vision.check()) {
            return Err(invalid(field, value.to_string(), why));
        }
        let model = raw.model.unwrap_or_else(|| match raw.goal_source {
            GoalSource::MotionCapture => task.default_model(),
            GoalSource::Vision => PathBuf::from(VISION_MODEL),
        });
        Ok(Self {
            task,
            model,
            urdf: raw
                .urdf
                .unwrap_or_else(|| PathBuf::from("assets/iiwa14.urdf")),
            scene: raw
                .scene
                .unwrap_or_else(|| PathBuf::from("assets/scene.toml")),
            goal_source: raw.goal_source,
            network_weights: raw.network_weights,
            timing: raw.timing,
            limits: raw.limits,
            workspace: raw.workspace,
            joint_limits: raw.joint_limits,
            pose: raw.pose,
            safety: raw.safety,
            vision: raw.vision,
        })
    }

    /// The table top and the floor of [`PlannerConfig::scene`] with the workspace's
    /// surface margin.
    pub fn support_surfaces(&self) -> Result<SupportSurfaces, SurfacesError> {
        SupportSurfaces::from_scene_file(&self.scene, self.workspace.surface_margin_m)
    }

    /// The trajectory QP for `robot`, read from [`PlannerConfig::urdf`] (its joint limits
    /// narrowed and less the margins of [`PlannerConfig::joint_limits`]).
    pub fn qp_spec(&self, robot: &Model) -> Result<QpSpec, ConfigError> {
        self.joint_limits.qp_spec(robot, &self.urdf)
    }

    /// The plant camera's frame period (ns), from [`PlannerConfig::scene`]'s
    /// `[camera] rate_hz` (lockstep vision waits for each planning state's frame).
    pub fn camera_period_ns(&self) -> Result<u64, ConfigError> {
        #[derive(Deserialize)]
        struct SceneCamera {
            camera: CameraRate,
        }
        #[derive(Deserialize)]
        struct CameraRate {
            rate_hz: Option<f64>,
        }
        let file = SettingsFile::new("scene file", &self.scene);
        let scene: SceneCamera = file.parse(&file.read()?)?;
        match scene.camera.rate_hz {
            Some(r) if r.is_finite() && r > 0.0 => Ok((1e9 / r).round() as u64),
            r => Err(file
                .invalid(
                    "camera.rate_hz",
                    format!("{r:?}"),
                    "lockstep vision needs the camera's rate, finite and > 0, in the scene file",
                )
                .into()),
        }
    }

    pub fn budget_ns(&self) -> u64 {
        (self.limits.budget_ms * 1e6).round() as u64
    }

    /// Time between plans (ns); None: one per new measurement.
    pub fn period_ns(&self) -> Option<u64> {
        (self.timing.rate_hz > 0.0).then(|| (1e9 / self.timing.rate_hz).round() as u64)
    }
}
