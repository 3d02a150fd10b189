//! The planner's goal input: a task's goal from the newest measurements (the motion-capture
//! target and the obstacle description). Allocation-free.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion};
use shm_schema::messages::{ObstacleDescription, TargetMeasurement};

use crate::goal::{Goal, Sphere, TaskKind};

/// Why the measurements give no goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoGoal {
    /// The obstacle task, and no obstacle described (yet).
    NoObstacle,
    /// The pose task, and the target's orientation is no rotation (NaN, zero).
    OrientationNotFinite,
}

/// The goal of `task` from the newest measurements, or the reason there is none.
/// Allocation-free.
pub fn goal_from(
    task: TaskKind,
    target: &TargetMeasurement,
    obstacles: Option<&ObstacleDescription>,
    pose_offset: &Matrix3<f64>,
) -> Result<Goal, NoGoal> {
    match task {
        TaskKind::Reach => Ok(Goal::reach(target.position)),
        TaskKind::Pose => {
            let [w, x, y, z] = target.orientation_wxyz;
            let q = Quaternion::new(w, x, y, z);
            if !(q.norm() > 1e-6 && q.norm().is_finite()) {
                return Err(NoGoal::OrientationNotFinite);
            }
            let rotation = UnitQuaternion::from_quaternion(q).to_rotation_matrix();
            Ok(Goal::pose(target.position, rotation.matrix() * pose_offset))
        }
        TaskKind::Obstacle => {
            let o = obstacles
                .filter(|o| o.count > 0)
                .ok_or(NoGoal::NoObstacle)?;
            // The network knows one sphere: the first obstacle, its largest semi-axis.
            let radius = o.semi_axes[0].iter().copied().fold(0.0, f64::max);
            Ok(Goal::avoiding(
                target.position,
                Sphere {
                    centre: o.centers[0],
                    radius,
                },
            ))
        }
    }
}
