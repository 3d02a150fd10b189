//! The arm's clearance from obstacles: how far the watched link frames (the links of
//! joints 3..7 and the flange) lie outside ellipsoids. The planner checks every plan with
//! it; the learning pipeline's obstacle barrier is built on the same geometry.

use nalgebra::Vector3;
use robot_model::{Data, FrameId, Model, forward_kinematics};

/// Links whose origins are kept clear of obstacles: those of joints 3..7, and the flange.
pub const WATCHED_FRAMES: [&str; 6] = [
    "iiwa_link_3",
    "iiwa_link_4",
    "iiwa_link_5",
    "iiwa_link_6",
    "iiwa_link_7",
    "iiwa_link_ee",
];

/// The robot model lacks a frame of [`WATCHED_FRAMES`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the robot model lacks one of the obstacle check's frames {WATCHED_FRAMES:?}")]
pub struct MissingFrames;

/// How far `p` lies outside the ellipsoid (`centre`, semi-axes `axes`):
/// `(|(p - o) / s| - 1) * min(s)` (exact for a sphere: `|p - o| - r`), and its gradient
/// with respect to `p`.
pub fn distance_outside(
    p: &Vector3<f64>,
    centre: &[f64; 3],
    axes: &[f64; 3],
) -> (f64, Vector3<f64>) {
    let s = Vector3::from(*axes);
    let u = (p - Vector3::from(*centre)).component_div(&s);
    let norm = u.norm().max(1e-12);
    let m = s.min();
    ((norm - 1.0) * m, (u / norm).component_div(&s) * m)
}

/// An ellipsoid: centre and semi-axes (m).
pub type Ellipsoid = ([f64; 3], [f64; 3]);

/// Obstacles (ellipsoids by centre and semi-axes; a sphere has three equal ones) and the
/// kinematics workspace to measure the watched frames against them. Allocation-free once
/// built (the obstacle list may be overwritten in place).
pub struct ObstacleClearance {
    pub obstacles: Vec<Ellipsoid>,
    frames: Vec<FrameId>,
    data: Data,
}

impl ObstacleClearance {
    pub fn new(model: &Model, obstacles: Vec<Ellipsoid>) -> Result<Self, MissingFrames> {
        let frames = WATCHED_FRAMES
            .iter()
            .map(|name| model.frame_id(name))
            .collect::<Option<Vec<_>>>()
            .ok_or(MissingFrames)?;
        Ok(Self {
            obstacles,
            frames,
            data: Data::new(model),
        })
    }

    /// Smallest distance outside any obstacle of any watched frame at `q` (negative inside).
    pub fn clearance(&mut self, model: &Model, q: &[f64]) -> f64 {
        self.place(model, q);
        self.obstacle_clearance()
    }

    /// Puts the watched frames at posture `q` for the clearances below (one kinematics
    /// pass serves both).
    pub fn place(&mut self, model: &Model, q: &[f64]) {
        forward_kinematics(model, &mut self.data, q);
    }

    /// Smallest distance outside any obstacle of any watched frame, as placed.
    pub fn obstacle_clearance(&self) -> f64 {
        let mut min = f64::INFINITY;
        for &frame in &self.frames {
            let p = self.data.frame_in_world[frame.0].translation;
            for (centre, axes) in &self.obstacles {
                min = min.min(distance_outside(&p, centre, axes).0);
            }
        }
        min
    }

    /// The lowest height of a watched frame, as placed, above the support surface under it.
    pub fn surface_clearance(&self, surfaces: &crate::surfaces::SupportSurfaces) -> f64 {
        self.frames
            .iter()
            .map(|f| surfaces.clearance(&self.data.frame_in_world[f.0].translation))
            .fold(f64::INFINITY, f64::min)
    }

    /// The obstacles, the watched frames, and the kinematics workspace (for a caller that
    /// also needs the frames' Jacobians at the same posture).
    pub fn parts(&mut self) -> (&[Ellipsoid], &[FrameId], &mut Data) {
        (&self.obstacles, &self.frames, &mut self.data)
    }
}
