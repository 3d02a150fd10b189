//! The arm's clearance from obstacles: how far the watched links (of joints 3..7, and the
//! flange) lie outside ellipsoids, each link as spheres that cover its URDF collision
//! shapes ([`covering_spheres`]; a link frame without shapes counts as its origin). The
//! planner checks every plan with it; the learning pipeline's obstacle barrier is built on
//! the same geometry. (The link frames' origins alone, as before, let the links' bodies,
//! 5-6.5 cm thick and 0.4 m long, run through the obstacle between two frames.)
//! Support surfaces are checked at the frames' origins ([`ObstacleClearance::surface_clearance`]).

use nalgebra::Vector3;
use robot_model::{Data, FrameId, Model, Shape, forward_kinematics};

/// Links kept clear of obstacles: those of joints 3..7, and the flange.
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

/// Whether a knot of a plan enters an obstacle: its clearance `knot_clearance` is not
/// positive, and (for an arm already inside, e.g. pushed there, whose every plan starts
/// there) lower than the plan's start's `start_clearance`, so a plan out is still allowed.
pub fn knot_enters(start_clearance: f64, knot_clearance: f64) -> bool {
    knot_clearance <= 0.0 && knot_clearance < start_clearance - 1e-9
}

/// An ellipsoid: centre and semi-axes (m).
pub type Ellipsoid = ([f64; 3], [f64; 3]);

/// A sphere fixed to a link frame: its centre in that frame and its radius (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkSphere {
    pub frame: FrameId,
    pub centre: Vector3<f64>,
    pub radius: f64,
}

/// Spheres covering the collision shapes of the links of `frames` (a frame without shapes:
/// its origin, radius 0). A cylinder or capsule of radius `r` and length `l` gets
/// `n + 1` spheres along its axis, `s = l / n <= r` apart, of radius `sqrt(r^2 + (s/2)^2)`,
/// which contain every point of it; a box, one sphere through its corners.
pub fn covering_spheres(model: &Model, frames: &[FrameId]) -> Vec<LinkSphere> {
    let mut spheres = Vec::new();
    for &frame in frames {
        let before = spheres.len();
        for c in model.collisions.iter().filter(|c| c.frame == frame) {
            let at = |z: f64, radius: f64| LinkSphere {
                frame,
                centre: c.placement.transform_point(&Vector3::new(0.0, 0.0, z)),
                radius,
            };
            match c.shape {
                Shape::Sphere { radius } => spheres.push(at(0.0, radius)),
                Shape::Cylinder { radius, length } | Shape::Capsule { radius, length } => {
                    let n = (length / radius.max(1e-3)).ceil().max(1.0) as usize;
                    let s = length / n as f64;
                    let r = (radius * radius + 0.25 * s * s).sqrt();
                    spheres.extend((0..=n).map(|i| at(-0.5 * length + i as f64 * s, r)));
                }
                Shape::Box { size } => spheres.push(at(0.0, 0.5 * Vector3::from(size).norm())),
            }
        }
        if spheres.len() == before {
            spheres.push(LinkSphere {
                frame,
                centre: Vector3::zeros(),
                radius: 0.0,
            });
        }
    }
    spheres
}

/// Obstacles (ellipsoids by centre and semi-axes; a sphere has three equal ones) and the
/// kinematics workspace to measure the watched frames against them. Allocation-free once
/// built (the obstacle list may be overwritten in place).
pub struct ObstacleClearance {
    pub obstacles: Vec<Ellipsoid>,
    frames: Vec<FrameId>,
    spheres: Vec<LinkSphere>,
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
            spheres: covering_spheres(model, &frames),
            frames,
            data: Data::new(model),
        })
    }

    /// Smallest distance outside any obstacle of any watched link at `q` (negative inside).
    pub fn clearance(&mut self, model: &Model, q: &[f64]) -> f64 {
        self.place(model, q);
        self.obstacle_clearance()
    }

    /// Puts the watched frames at posture `q` for the clearances below (one kinematics
    /// pass serves both).
    pub fn place(&mut self, model: &Model, q: &[f64]) {
        forward_kinematics(model, &mut self.data, q);
    }

    /// Smallest distance outside any obstacle of any watched link, as placed.
    pub fn obstacle_clearance(&self) -> f64 {
        let mut min = f64::INFINITY;
        for sphere in &self.spheres {
            let p = self.data.frame_in_world[sphere.frame.0].transform_point(&sphere.centre);
            for (centre, axes) in &self.obstacles {
                min = min.min(distance_outside(&p, centre, axes).0 - sphere.radius);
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

    /// The obstacles, the watched frames, the spheres covering their links, and the
    /// kinematics workspace (for a caller that also needs the frames' Jacobians at the same
    /// posture).
    pub fn parts(&mut self) -> ClearanceParts<'_> {
        ClearanceParts {
            obstacles: &self.obstacles,
            frames: &self.frames,
            spheres: &self.spheres,
            data: &mut self.data,
        }
    }
}

/// What [`ObstacleClearance::parts`] lends.
pub struct ClearanceParts<'a> {
    pub obstacles: &'a [Ellipsoid],
    pub frames: &'a [FrameId],
    pub spheres: &'a [LinkSphere],
    pub data: &'a mut Data,
}
