//! The controller's settings (`assets/controller.toml`): loop timing and real-time set-up,
//! tracking and hold gains, and the watchdogs, all checked with the field named.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use shm_schema::messages::JOINTS;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read controller settings {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("controller settings {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("controller settings {path}: {field} = {value}: {why}")]
    Invalid {
        path: PathBuf,
        field: &'static str,
        value: String,
        why: &'static str,
    },
}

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

#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    pub kp: [f64; JOINTS],
    pub kd: [f64; JOINTS],
}

/// The hold: a controlled stop from the motion the hold began with (each joint slows at
/// its `deceleration`, rad/s^2), then a damped spring where it stopped.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct HoldSettings {
    pub kp: [f64; JOINTS],
    pub kd: [f64; JOINTS],
    pub deceleration: [f64; JOINTS],
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Watchdog {
    pub plan_grace_cycles: u64,
    pub state_stale_cycles: u64,
    pub blend_cycles: u64,
    pub max_torque_step: [f64; JOINTS],
}

impl ControllerConfig {
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml(&text, path)
    }

    pub fn from_toml(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let config: Self = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let invalid = |field, value: String, why| ConfigError::Invalid {
            path: path.to_path_buf(),
            field,
            value,
            why,
        };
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
        non_negative("gains.kp", &config.gains.kp)?;
        non_negative("gains.kd", &config.gains.kd)?;
        non_negative("hold.kp", &config.hold.kp)?;
        non_negative("hold.kd", &config.hold.kd)?;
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
