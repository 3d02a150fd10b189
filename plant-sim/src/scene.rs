//! The simulated world: the robot URDF loaded as it is into MuJoCo, with the scene from a
//! TOML description (floor, table, mocap target cube, optional obstacle, RGB-D camera)
//! added around it through MuJoCo's model editing. The URDF stays the one source of truth
//! for the arm: no second, hand-copied arm description exists.

use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use realtime::settings::{SettingsError, SettingsFile};
use serde::Deserialize;
use shm_schema::messages::{IMAGE_MAX_HEIGHT, IMAGE_MAX_WIDTH};

/// Building the MuJoCo model from the URDF and this description: only with MuJoCo (the
/// `simulation` feature; the supervisor reads scenes without it).
#[cfg(feature = "simulation")]
mod build;
#[cfg(feature = "simulation")]
pub use build::{robot_model, robot_spec, scene_model, scene_model_with_distractors};

/// Name of the mocap body of the target cube, and of the obstacle body, in the MuJoCo model.
pub const TARGET_BODY: &str = "target";
/// The target cube's geom, and the geom group it alone belongs to (MuJoCo has groups 0-5;
/// ray casts restricted to this group see the cube through anything in front of it).
pub const TARGET_GEOM: &str = "target_cube";
pub const TARGET_GEOM_GROUP: usize = 3;
pub const OBSTACLE_BODY: &str = "obstacle";
pub const TABLE_GEOM: &str = "table";
pub const FLOOR_GEOM: &str = "floor";
pub const CAMERA: &str = "rgbd";

/// What the errors call the file.
const KIND: &str = "scene file";

/// Why the scene could not be built: each names the file or the part at fault.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error(transparent)]
    File(#[from] SettingsError),
    #[error("MuJoCo could not load robot description {path}: {message}")]
    LoadRobot { path: PathBuf, message: String },
    #[error("MuJoCo could not compile the scene around {path}: {message}")]
    Compile { path: PathBuf, message: String },
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneConfig {
    pub physics: Physics,
    pub floor: Floor,
    pub table: Table,
    pub target: Target,
    pub obstacle: Obstacle,
    pub camera: Camera,
    #[serde(default)]
    pub plant: PlantSettings,
    #[serde(default)]
    pub motion_capture: MotionCapture,
}

/// How the plant protects itself and paces lockstep runs.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantSettings {
    /// Brakes engage after this long (simulated time) without a fresh valid command.
    pub brake_timeout_s: f64,
    /// Natural frequency of the stiff position hold the brakes apply (critically damped).
    pub brake_frequency_hz: f64,
    /// In lockstep mode, wall time to wait for the command answering the latest state
    /// before stepping without it. Longer than the lockstep controller's wait for a plan
    /// (1 s), so a healthy but loaded stack never reaches it.
    pub lockstep_timeout_s: f64,
    /// A joint this close to a position limit (or beyond) counts as at the limit: a
    /// violation in the robot state's safety counters.
    pub joint_limit_margin_rad: f64,
}

impl Default for PlantSettings {
    fn default() -> Self {
        Self {
            brake_timeout_s: 0.010,
            brake_frequency_hz: 10.0,
            lockstep_timeout_s: 2.0,
            joint_limit_margin_rad: 0.01,
        }
    }
}

/// The emulated motion-capture system that tracks the target cube.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionCapture {
    pub rate_hz: f64,
    /// Delay between the moment a pose is true and its publication (simulated time).
    pub latency_s: f64,
    /// Standard deviation of Gaussian noise per axis on position (m) and, as a small
    /// rotation about a random axis, on orientation (rad).
    pub position_noise_m: f64,
    pub orientation_noise_rad: f64,
}

impl Default for MotionCapture {
    fn default() -> Self {
        Self {
            rate_hz: 200.0,
            latency_s: 0.0,
            position_noise_m: 0.0,
            orientation_noise_rad: 0.0,
        }
    }
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Integrator {
    Euler,
    Implicit,
    Implicitfast,
    Rk4,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Physics {
    pub timestep: f64,
    pub integrator: Integrator,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Floor {
    pub half_size: [f64; 2],
    pub rgba: [f32; 4],
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Table {
    pub center: [f64; 3],
    pub half_size: [f64; 3],
    pub rgba: [f32; 4],
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Target {
    pub position: [f64; 3],
    pub half_size: f64,
    pub rgba: [f32; 4],
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Obstacle {
    pub enabled: bool,
    pub position: [f64; 3],
    pub radius: f64,
    pub rgba: [f32; 4],
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    pub position: [f64; 3],
    pub look_at: [f64; 3],
    pub fovy_deg: f64,
    pub width: u32,
    pub height: u32,
    /// Frames per second (simulated time).
    #[serde(default = "defaults::camera_rate_hz")]
    pub rate_hz: f64,
    /// Depth range of the sensor: closer or farther returns are invalid (depth 0).
    #[serde(default = "defaults::camera_min_range_m")]
    pub min_range_m: f64,
    #[serde(default = "defaults::camera_max_range_m")]
    pub max_range_m: f64,
    /// Depth noise standard deviation: `depth_noise_m + depth_noise_quadratic * z^2`
    /// (structured-light and stereo sensors get worse with the square of the distance).
    #[serde(default = "defaults::camera_depth_noise_m")]
    pub depth_noise_m: f64,
    #[serde(default = "defaults::camera_depth_noise_quadratic")]
    pub depth_noise_quadratic: f64,
    /// Fraction of pixels that randomly return nothing.
    #[serde(default = "defaults::camera_invalid_fraction")]
    pub invalid_fraction: f64,
    /// Surfaces seen more obliquely than this (angle between ray and normal) return nothing.
    #[serde(default = "defaults::camera_grazing_angle_deg")]
    pub grazing_angle_deg: f64,
}

mod defaults {
    pub fn camera_rate_hz() -> f64 {
        30.0
    }
    pub fn camera_min_range_m() -> f64 {
        0.2
    }
    pub fn camera_max_range_m() -> f64 {
        4.0
    }
    pub fn camera_depth_noise_m() -> f64 {
        0.001
    }
    pub fn camera_depth_noise_quadratic() -> f64 {
        0.0019
    }
    pub fn camera_invalid_fraction() -> f64 {
        0.005
    }
    pub fn camera_grazing_angle_deg() -> f64 {
        80.0
    }
}

impl SceneConfig {
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, SceneError> {
        let path = path.as_ref();
        let text = SettingsFile::new(KIND, path).read()?;
        Self::from_toml(&text, path)
    }

    /// Parses and checks scene TOML; `path` names it in errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<Self, SceneError> {
        let config: SceneConfig = SettingsFile::new(KIND, path).parse(text)?;
        config.validate(path)?;
        Ok(config)
    }

    fn validate(&self, path: &Path) -> Result<(), SceneError> {
        let file = SettingsFile::new(KIND, path);
        let invalid =
            |field: &str, value: String, why| SceneError::from(file.invalid(field, value, why));
        let positive = |field, values: &[f64]| {
            if values.iter().all(|v| v.is_finite() && *v > 0.0) {
                Ok(())
            } else {
                Err(invalid(
                    field,
                    format!("{values:?}"),
                    "must be finite and > 0",
                ))
            }
        };
        let finite = |field, values: &[f64]| {
            if values.iter().all(|v| v.is_finite()) {
                Ok(())
            } else {
                Err(invalid(field, format!("{values:?}"), "must be finite"))
            }
        };
        let non_negative = |field, value: f64| {
            if value.is_finite() && value >= 0.0 {
                Ok(())
            } else {
                Err(invalid(field, value.to_string(), "must be finite and >= 0"))
            }
        };
        positive("physics.timestep", &[self.physics.timestep])?;
        positive("floor.half_size", &self.floor.half_size)?;
        finite("table.center", &self.table.center)?;
        positive("table.half_size", &self.table.half_size)?;
        finite("target.position", &self.target.position)?;
        positive("target.half_size", &[self.target.half_size])?;
        finite("obstacle.position", &self.obstacle.position)?;
        positive("obstacle.radius", &[self.obstacle.radius])?;
        finite("camera.position", &self.camera.position)?;
        finite("camera.look_at", &self.camera.look_at)?;
        let view = Vector3::from(self.camera.look_at) - Vector3::from(self.camera.position);
        if view.norm() < 1e-6 || view.normalize().cross(&Vector3::z()).norm() < 1e-6 {
            return Err(invalid(
                "camera.look_at",
                format!("{:?}", self.camera.look_at),
                "must differ from camera.position and not be straight above or below it",
            ));
        }
        if !(self.camera.fovy_deg > 0.0 && self.camera.fovy_deg < 180.0) {
            return Err(invalid(
                "camera.fovy_deg",
                self.camera.fovy_deg.to_string(),
                "must be in (0, 180)",
            ));
        }
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        if w == 0 || h == 0 || w > IMAGE_MAX_WIDTH || h > IMAGE_MAX_HEIGHT {
            return Err(invalid(
                "camera.width/height",
                format!("{w}x{h}"),
                "must be between 1x1 and the schema's maximum 128x128",
            ));
        }
        positive("camera.rate_hz", &[self.camera.rate_hz])?;
        positive("camera.min_range_m", &[self.camera.min_range_m])?;
        if !self.camera.max_range_m.is_finite()
            || self.camera.max_range_m <= self.camera.min_range_m
        {
            return Err(invalid(
                "camera.max_range_m",
                self.camera.max_range_m.to_string(),
                "must be finite and > camera.min_range_m",
            ));
        }
        non_negative("camera.depth_noise_m", self.camera.depth_noise_m)?;
        non_negative(
            "camera.depth_noise_quadratic",
            self.camera.depth_noise_quadratic,
        )?;
        if !(0.0..1.0).contains(&self.camera.invalid_fraction) {
            return Err(invalid(
                "camera.invalid_fraction",
                self.camera.invalid_fraction.to_string(),
                "must be in [0, 1)",
            ));
        }
        if !(self.camera.grazing_angle_deg > 0.0 && self.camera.grazing_angle_deg <= 90.0) {
            return Err(invalid(
                "camera.grazing_angle_deg",
                self.camera.grazing_angle_deg.to_string(),
                "must be in (0, 90]",
            ));
        }
        positive("plant.brake_timeout_s", &[self.plant.brake_timeout_s])?;
        positive("plant.brake_frequency_hz", &[self.plant.brake_frequency_hz])?;
        positive("plant.lockstep_timeout_s", &[self.plant.lockstep_timeout_s])?;
        non_negative(
            "plant.joint_limit_margin_rad",
            self.plant.joint_limit_margin_rad,
        )?;
        positive("motion_capture.rate_hz", &[self.motion_capture.rate_hz])?;
        non_negative("motion_capture.latency_s", self.motion_capture.latency_s)?;
        non_negative(
            "motion_capture.position_noise_m",
            self.motion_capture.position_noise_m,
        )?;
        non_negative(
            "motion_capture.orientation_noise_rad",
            self.motion_capture.orientation_noise_rad,
        )?;
        Ok(())
    }
}

/// Shapes of [`Distractor`]s.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DistractorShape {
    Box,
    Sphere,
    Cylinder,
}

/// An object that is not the target, for the encoder's training scenes: a mocap body
/// (`distractor_<i>`, placed by the snapshot like the target) with one geom that touches
/// nothing. `size` is MuJoCo's for the shape (half sizes; radius; radius and half length).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Distractor {
    pub shape: DistractorShape,
    pub size: [f64; 3],
    pub rgba: [f32; 4],
}

/// Name of distractor `i`'s body.
pub fn distractor_body(i: usize) -> String {
    format!("distractor_{i}")
}

/// MuJoCo camera axes (x right, y up; the camera looks along its -z) for a camera at
/// `position` looking at `look_at`, with world z up.
pub fn camera_xy_axes(position: [f64; 3], look_at: [f64; 3]) -> [f64; 6] {
    let forward = (Vector3::from(look_at) - Vector3::from(position)).normalize();
    let x = forward.cross(&Vector3::z()).normalize();
    let y = x.cross(&forward);
    [x.x, x.y, x.z, y.x, y.y, y.z]
}
