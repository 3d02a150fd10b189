//! What a task asks for, and how it is written into the network's input.
//!
//! Three tasks, each with its own QPNet (the input widths differ):
//! - `reach`: a goal position `g` (3 numbers);
//! - `obstacle`: `g` and one spherical obstacle, centre and radius (3 + 4);
//! - `pose`: `g` and a goal orientation, as the first two columns of its rotation matrix
//!   (3 + 6; unlike a quaternion or a rotation vector this has no jumps, which a network
//!   fits better).
//!
//! The QPNet input is `[q (nq), v (nq), goal features]` in that order, for training data,
//! offline evaluation and the planner process alike.

use nalgebra::{Matrix3, Vector3};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TaskKind {
    Reach,
    Obstacle,
    Pose,
}

impl TaskKind {
    pub const ALL: [TaskKind; 3] = [TaskKind::Reach, TaskKind::Obstacle, TaskKind::Pose];

    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Reach => "reach",
            TaskKind::Obstacle => "obstacle",
            TaskKind::Pose => "pose",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The committed network for the task, relative to the repository (the working
    /// directory of every command and process).
    pub fn default_model(self) -> std::path::PathBuf {
        format!("models/qpnet-{}.safetensors", self.name()).into()
    }

    /// Numbers the goal adds to the network input.
    pub fn goal_width(self) -> usize {
        match self {
            TaskKind::Reach => 3,
            TaskKind::Obstacle => 7,
            TaskKind::Pose => 9,
        }
    }

    /// The network's input width for `joints` joints.
    pub fn input_width(self, joints: usize) -> usize {
        2 * joints + self.goal_width()
    }
}

/// A spherical obstacle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub centre: [f64; 3],
    pub radius: f64,
}

/// One task's goal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Goal {
    pub kind: TaskKind,
    /// Flange position in the base frame (m).
    pub position: [f64; 3],
    /// Flange orientation (pose task).
    pub orientation: Option<Matrix3<f64>>,
    /// The obstacle to avoid (obstacle task).
    pub obstacle: Option<Sphere>,
}

impl Goal {
    pub fn reach(position: [f64; 3]) -> Self {
        Self {
            kind: TaskKind::Reach,
            position,
            orientation: None,
            obstacle: None,
        }
    }

    pub fn pose(position: [f64; 3], orientation: Matrix3<f64>) -> Self {
        Self {
            kind: TaskKind::Pose,
            orientation: Some(orientation),
            ..Self::reach(position)
        }
    }

    pub fn avoiding(position: [f64; 3], obstacle: Sphere) -> Self {
        Self {
            kind: TaskKind::Obstacle,
            obstacle: Some(obstacle),
            ..Self::reach(position)
        }
    }

    /// Writes the goal's features (`kind.goal_width()` numbers) to `out`.
    pub fn write_features(&self, out: &mut [f64]) {
        out[..3].copy_from_slice(&self.position);
        match self.kind {
            TaskKind::Reach => {}
            TaskKind::Obstacle => {
                let o = self.obstacle.expect("an obstacle goal has an obstacle");
                out[3..6].copy_from_slice(&o.centre);
                out[6] = o.radius;
            }
            TaskKind::Pose => {
                let r = self.orientation.expect("a pose goal has an orientation");
                for c in 0..2 {
                    for k in 0..3 {
                        out[3 + 3 * c + k] = r[(k, c)];
                    }
                }
            }
        }
    }

    /// Writes the QPNet input `[q, v, features]` to `out`.
    pub fn write_input(&self, q: &[f64], v: &[f64], out: &mut [f64]) {
        let nq = q.len();
        out[..nq].copy_from_slice(q);
        out[nq..2 * nq].copy_from_slice(v);
        self.write_features(&mut out[2 * nq..]);
    }

    /// The goal whose features are `features` (the inverse of [`Goal::write_features`]);
    /// the orientation is re-orthonormalised from its two columns.
    pub fn from_features(kind: TaskKind, features: &[f64]) -> Self {
        let position = [features[0], features[1], features[2]];
        match kind {
            TaskKind::Reach => Self::reach(position),
            TaskKind::Obstacle => Self::avoiding(
                position,
                Sphere {
                    centre: [features[3], features[4], features[5]],
                    radius: features[6],
                },
            ),
            TaskKind::Pose => {
                let x = Vector3::new(features[3], features[4], features[5]).normalize();
                let y = Vector3::new(features[6], features[7], features[8]);
                let y = (y - x * x.dot(&y)).normalize();
                Self::pose(position, Matrix3::from_columns(&[x, y, x.cross(&y)]))
            }
        }
    }
}

impl std::str::FromStr for TaskKind {
    type Err = String;

    fn from_str(name: &str) -> Result<Self, String> {
        Self::parse(name).ok_or_else(|| format!("'{name}' is none of reach, obstacle, pose"))
    }
}
