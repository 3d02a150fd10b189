//! The controller's settings (`assets/controller.toml`): loop timing and real-time set-up,
//! tracking and hold gains, and the watchdogs, all checked with the field named.

use std::path::Path;

use realtime::settings::{SettingsError, SettingsFile};
use serde::Deserialize;
use shm_schema::messages::JOINTS;

/// Why the controller's settings were refused.
pub type ConfigError = SettingsError;

/// What the errors call the file.
const KIND: &str = "controller settings";

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    #[serde(rename = "loop")]
    pub timing: LoopSettings,
    pub gains: Gains,
    pub hold: HoldSettings,
    pub watchdog: Watchdog,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LoopSettings {
    pub period_s: f64,
    /// What starts a cycle in real time.
    pub trigger: CycleTrigger,
    pub cpu: Option<usize>,
    pub priority: i32,
    pub lock_memory: bool,
}

/// What starts a real-time cycle (`loop.trigger`).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum CycleTrigger {
    /// Each robot state the plant publishes (its notification): the command answers it
    /// within the plant's step.
    State,
    /// The controller's own clock, every `period_s`, unsynchronised with the plant's.
    Clock,
}

/// A PD loop on each joint's acceleration, `kp (q_des - q) + kd (v_des - v)` with
/// `kp = (2 pi f)^2` and `kd = 2 zeta (2 pi f)`: through the mass matrix (the PD's
/// acceleration goes into the inverse dynamics), every joint in every posture gets this
/// closed loop.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    /// Natural frequency f of each joint's loop (Hz).
    pub frequency_hz: [f64; JOINTS],
    /// Damping ratio zeta of each joint's loop (1: critically damped).
    pub damping_ratio: [f64; JOINTS],
}

impl Gains {
    /// `kp` (1/s^2) and `kd` (1/s) of each joint.
    pub fn kp_kd(&self) -> ([f64; JOINTS], [f64; JOINTS]) {
        let omega = self.frequency_hz.map(|f| std::f64::consts::TAU * f);
        (
            omega.map(|w| w * w),
            std::array::from_fn(|j| 2.0 * self.damping_ratio[j] * omega[j]),
        )
    }
}

/// The hold: a controlled stop from the motion the hold began with (each joint slows at
/// its `deceleration`, rad/s^2), then a damped spring where it stopped.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct HoldSettings {
    pub frequency_hz: [f64; JOINTS],
    pub damping_ratio: [f64; JOINTS],
    pub deceleration: [f64; JOINTS],
    /// A stop ends this far inside each joint's URDF position limits (rad)...
    pub limit_margin_rad: [f64; JOINTS],
    /// ...braking up to this hard where `deceleration` would not (rad/s^2).
    pub max_deceleration: [f64; JOINTS],
    /// Whether the overspeed stop acts at all (off: only to see what it prevents).
    pub overspeed_stop: bool,
    /// A joint faster than this fraction of its URDF velocity limit (a push, a blow)
    /// starts the overspeed stop...
    pub overspeed_fraction: f64,
    /// ...which goes on until every joint is below this fraction (and can stop inside its
    /// position range at its `deceleration`): without the gap a push that goes on would
    /// start a stop every few cycles.
    pub overspeed_release_fraction: f64,
    /// ...which brakes all joints together along one path, the fastest at up to this
    /// (rad/s^2), afresh from every state while a joint is too fast.
    pub overspeed_deceleration: [f64; JOINTS],
}

impl HoldSettings {
    /// The hold's loop, as [`Gains`].
    pub fn gains(&self) -> Gains {
        Gains {
            frequency_hz: self.frequency_hz,
            damping_ratio: self.damping_ratio,
        }
    }
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Watchdog {
    pub plan_grace_cycles: u64,
    /// A new plan made from a state older than this (on the plant's clock, when the plan
    /// arrives) is refused: a slow planner or link must end in the hold, not in tracking
    /// a plan for where the arm was.
    pub max_plan_age_ms: f64,
    pub state_stale_cycles: u64,
    pub blend_cycles: u64,
    pub max_torque_step: [f64; JOINTS],
}

impl ControllerConfig {
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        Self::from_toml(&SettingsFile::new(KIND, path).read()?, path)
    }

    pub fn from_toml(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let file = SettingsFile::new(KIND, path);
        let config: Self = file.parse(text)?;
        let invalid = |field: &str, value: String, why| file.invalid(field, value, why);
        let t = &config.timing;
        if !(t.period_s.is_finite() && t.period_s >= 1e-4 && t.period_s <= 0.1) {
            return Err(invalid(
                "loop.period_s",
                t.period_s.to_string(),
                "must be between 0.0001 and 0.1",
            ));
        }
        if !(0..=99).contains(&t.priority) {
            return Err(invalid(
                "loop.priority",
                t.priority.to_string(),
                "must be 0 (do not ask) or a SCHED_FIFO priority 1..99",
            ));
        }
        let non_negative = |field, values: &[f64]| {
            if values.iter().all(|v| v.is_finite() && *v >= 0.0) {
                Ok(())
            } else {
                Err(invalid(
                    field,
                    format!("{values:?}"),
                    "must be finite and >= 0",
                ))
            }
        };
        non_negative("gains.frequency_hz", &config.gains.frequency_hz)?;
        non_negative("gains.damping_ratio", &config.gains.damping_ratio)?;
        non_negative("hold.frequency_hz", &config.hold.frequency_hz)?;
        non_negative("hold.damping_ratio", &config.hold.damping_ratio)?;
        // The loop is explicit (the PD sees the state of the previous step): its damping
        // must stay well inside the sampling's stability bound kd * period < 2.
        let period = config.timing.period_s;
        for (field, gains) in [
            ("gains.frequency_hz", config.gains),
            ("hold.frequency_hz", config.hold.gains()),
        ] {
            let (kp, kd) = gains.kp_kd();
            if (0..JOINTS).any(|j| kd[j] * period > 0.5 || kp[j] * period * period > 0.1) {
                return Err(invalid(
                    field,
                    format!("{:?}", gains.frequency_hz),
                    "too fast for the loop period: needs kd * period <= 0.5 and kp * period^2 <= 0.1",
                ));
            }
        }
        if config
            .hold
            .deceleration
            .iter()
            .any(|v| !(v.is_finite() && *v > 0.0))
        {
            return Err(invalid(
                "hold.deceleration",
                format!("{:?}", config.hold.deceleration),
                "must be finite and > 0",
            ));
        }
        if !config
            .hold
            .limit_margin_rad
            .iter()
            .all(|m| m.is_finite() && (0.0..0.5).contains(m))
        {
            return Err(invalid(
                "hold.limit_margin_rad",
                format!("{:?}", config.hold.limit_margin_rad),
                "must be in [0, 0.5) rad",
            ));
        }
        if (0..JOINTS).any(|j| {
            let m = config.hold.max_deceleration[j];
            !(m.is_finite() && m >= config.hold.deceleration[j])
        }) {
            return Err(invalid(
                "hold.max_deceleration",
                format!("{:?}", config.hold.max_deceleration),
                "must be finite and at least hold.deceleration",
            ));
        }
        let h = &config.hold;
        if !(h.overspeed_fraction.is_finite()
            && h.overspeed_fraction > 0.0
            && h.overspeed_fraction <= 1.0)
        {
            return Err(invalid(
                "hold.overspeed_fraction",
                h.overspeed_fraction.to_string(),
                "must be in (0, 1]: the stop must start before a joint passes its velocity limit",
            ));
        }
        if !(h.overspeed_release_fraction.is_finite()
            && h.overspeed_release_fraction > 0.0
            && h.overspeed_release_fraction < h.overspeed_fraction)
        {
            return Err(invalid(
                "hold.overspeed_release_fraction",
                h.overspeed_release_fraction.to_string(),
                "must be > 0 and below hold.overspeed_fraction",
            ));
        }
        if (0..JOINTS).any(|j| {
            let m = h.overspeed_deceleration[j];
            !(m.is_finite() && m >= h.max_deceleration[j])
        }) {
            return Err(invalid(
                "hold.overspeed_deceleration",
                format!("{:?}", h.overspeed_deceleration),
                "must be finite and at least hold.max_deceleration",
            ));
        }
        let w = &config.watchdog;
        if w.max_torque_step
            .iter()
            .any(|v| !(v.is_finite() && *v > 0.0))
        {
            return Err(invalid(
                "watchdog.max_torque_step",
                format!("{:?}", w.max_torque_step),
                "must be finite and > 0",
            ));
        }
        if !(w.max_plan_age_ms.is_finite() && w.max_plan_age_ms > 0.0) {
            return Err(invalid(
                "watchdog.max_plan_age_ms",
                w.max_plan_age_ms.to_string(),
                "must be finite and > 0",
            ));
        }
        if w.state_stale_cycles == 0 {
            return Err(invalid(
                "watchdog.state_stale_cycles",
                "0".into(),
                "must be >= 1",
            ));
        }
        Ok(config)
    }

    pub fn period_ns(&self) -> u64 {
        (self.timing.period_s * 1e9).round() as u64
    }
}
