//! The perception process's settings (`assets/perception.toml`): the encoder file, the
//! loop's real-time set-up, which frames are too old, when to stop publishing without
//! frames, and the visibility threshold; every value checked with the field named.

use std::path::{Path, PathBuf};

use realtime::settings::{SettingsError, SettingsFile};
use serde::Deserialize;

/// Why perception's settings were refused.
pub type ConfigError = SettingsError;

/// What the errors call the file.
const KIND: &str = "perception settings";

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    encoder: Option<PathBuf>,
    #[serde(rename = "loop")]
    timing: LoopSettings,
    frames: FrameLimits,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LoopSettings {
    /// Core the encoding thread is pinned to (none: not pinned).
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority, 0 for none; below the controller's.
    pub priority: i32,
    pub lock_memory: bool,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FrameLimits {
    /// Frames older than this when they are taken (publish time to now) are skipped.
    pub max_frame_age_ms: f64,
    /// With no valid frame for this long, no embedding is published (the planner's
    /// staleness check and then the controller's watchdog take over).
    pub silence_after_ms: f64,
    /// Frames with fewer valid depth pixels than this fraction are skipped.
    pub min_valid_depth_fraction: f64,
    /// Below this visibility (the encoder's, 0-1) the embedding is published without its
    /// `VALID` flag (target not visible), unless the target was seen within
    /// `remember_hidden_ms`: then the last sighting's embedding goes out, flagged
    /// remembered (0: never remember).
    pub min_visibility: f64,
    pub remember_hidden_ms: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct PerceptionConfig {
    pub encoder: PathBuf,
    pub timing: LoopSettings,
    pub frames: FrameLimits,
}

/// The encoder file when the settings name none (relative to the working directory).
pub const DEFAULT_ENCODER: &str = "models/encoder.safetensors";

impl PerceptionConfig {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        Self::from_toml(&SettingsFile::new(KIND, path).read()?, path)
    }

    /// Parses and checks settings; `path` names them in errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let file = SettingsFile::new(KIND, path);
        let raw: RawConfig = file.parse(text)?;
        let invalid = |field: &str, value: f64, why| file.invalid(field, value.to_string(), why);
        let f = raw.frames;
        for (field, value) in [
            ("frames.max_frame_age_ms", f.max_frame_age_ms),
            ("frames.silence_after_ms", f.silence_after_ms),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(invalid(field, value, "must be a positive number"));
            }
        }
        if !(f.remember_hidden_ms.is_finite() && f.remember_hidden_ms >= 0.0) {
            return Err(invalid(
                "frames.remember_hidden_ms",
                f.remember_hidden_ms,
                "must be a number >= 0 (0: never remember)",
            ));
        }
        for (field, value) in [
            (
                "frames.min_valid_depth_fraction",
                f.min_valid_depth_fraction,
            ),
            ("frames.min_visibility", f.min_visibility),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(invalid(field, value, "must lie in [0, 1]"));
            }
        }
        if !(0..=99).contains(&raw.timing.priority) {
            return Err(invalid(
                "loop.priority",
                raw.timing.priority as f64,
                "must lie in 0..=99 (0: no SCHED_FIFO)",
            ));
        }
        Ok(Self {
            encoder: raw.encoder.unwrap_or_else(|| DEFAULT_ENCODER.into()),
            timing: raw.timing,
            frames: f,
        })
    }

    pub fn max_frame_age_ns(&self) -> u64 {
        (self.frames.max_frame_age_ms * 1e6) as u64
    }

    pub fn silence_after_ns(&self) -> u64 {
        (self.frames.silence_after_ms * 1e6) as u64
    }

    pub fn remember_hidden_ns(&self) -> u64 {
        (self.frames.remember_hidden_ms * 1e6) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[loop]
cpu = 0
priority = 50
lock_memory = true
[frames]
max_frame_age_ms = 50.0
silence_after_ms = 200.0
min_valid_depth_fraction = 0.5
min_visibility = 0.5
remember_hidden_ms = 3000.0
"#;

    #[test]
    fn the_shipped_settings_load() {
        let path = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../assets/perception.toml"
        ));
        let config = PerceptionConfig::load(path).unwrap();
        assert!(
            config.timing.priority < 80,
            "below the controller's priority"
        );
        assert_eq!(config.encoder, PathBuf::from(DEFAULT_ENCODER));
    }

    #[test]
    fn bad_values_are_refused_with_their_field_named() {
        let path = Path::new("p.toml");
        assert!(PerceptionConfig::from_toml(GOOD, path).is_ok());
        for (from, to, field) in [
            (
                "max_frame_age_ms = 50.0",
                "max_frame_age_ms = -1.0",
                "frames.max_frame_age_ms",
            ),
            (
                "silence_after_ms = 200.0",
                "silence_after_ms = nan",
                "frames.silence_after_ms",
            ),
            (
                "min_visibility = 0.5",
                "min_visibility = 1.5",
                "frames.min_visibility",
            ),
            (
                "remember_hidden_ms = 3000.0",
                "remember_hidden_ms = -5.0",
                "frames.remember_hidden_ms",
            ),
            ("priority = 50", "priority = 120", "loop.priority"),
        ] {
            let text = GOOD.replace(from, to);
            let e = PerceptionConfig::from_toml(&text, path)
                .unwrap_err()
                .to_string();
            assert!(e.contains(field) && e.contains("p.toml"), "{e}");
        }
        let e = PerceptionConfig::from_toml(&GOOD.replace("[frames]", "[frame]"), path)
            .unwrap_err()
            .to_string();
        assert!(e.contains("p.toml") && e.contains("frame"), "{e}");
    }
}
