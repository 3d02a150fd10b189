//! Damped least-squares inverse kinematics of the flange, inside the QP's knot joint
//! limits: the fixed cost's goal posture (`planners`), and the search for a posture that
//! holds a goal with the links clear of everything (`reachable`).

use planner::goal::Goal;
use robot_model::{Data, Jacobian, Model, Pose, forward_kinematics, frame_jacobian, pose_error};
use trajectory_qp::qp::QpSpec;

/// The solver's workspace and its current posture.
pub(crate) struct InverseKinematics {
    data: Data,
    jacobian: Jacobian,
    /// The current posture (empty: none yet).
    pub(crate) q: Vec<f64>,
    pub(crate) q_min: Vec<f64>,
    pub(crate) q_max: Vec<f64>,
}

/// How far the flange is from `goal`: position (m) and, for a pose goal, rotation (rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct GoalError {
    pub position: f64,
    pub rotation: f64,
}

impl InverseKinematics {
    const ITERATIONS: usize = 40;
    const DAMPING: f64 = 1e-2;
    /// The largest joint step of one iteration (rad).
    const MAX_STEP: f64 = 0.3;

    pub(crate) fn new(model: &Model, spec: &QpSpec) -> Self {
        let (q_min, q_max) = match &spec.knot_limits {
            Some(l) => (l.q_min.clone(), l.q_max.clone()),
            None => (
                model.limits.iter().map(|l| l.lower).collect(),
                model.limits.iter().map(|l| l.upper).collect(),
            ),
        };
        Self {
            data: Data::new(model),
            jacobian: Jacobian::zeros(model.nv()),
            q: Vec::new(),
            q_min,
            q_max,
        }
    }

    /// The posture that puts the flange at `goal` (and its orientation, for a pose goal),
    /// starting from the previous solution, or from `start` on the first call.
    pub(crate) fn solve(&mut self, model: &Model, goal: &Goal, start: &[f64]) -> &[f64] {
        if self.q.is_empty() {
            self.q = start.to_vec();
        }
        for _ in 0..Self::ITERATIONS {
            if self.step(model, goal).is_none() {
                break;
            }
        }
        &self.q
    }

    /// How far the flange at `q` is from `goal`.
    pub(crate) fn error(&mut self, model: &Model, goal: &Goal) -> GoalError {
        self.linearise(model, goal).2
    }

    /// One damped least-squares step of `q` towards `goal`, clamped to the limits; returns
    /// the error before the step, or None when it is already below 1e-5 (or the system is
    /// singular) and `q` was left as it was.
    pub(crate) fn step(&mut self, model: &Model, goal: &Goal) -> Option<GoalError> {
        let (error, rows, before) = self.linearise(model, goal);
        let j = self.jacobian.rows(0, rows);
        let e = nalgebra::DVector::from_vec(error);
        if e.norm() < 1e-5 {
            return None;
        }
        let jjt =
            j * j.transpose() + nalgebra::DMatrix::identity(rows, rows) * Self::DAMPING.powi(2);
        let y = jjt.lu().solve(&e)?;
        let dq = j.transpose() * y;
        let scale = (Self::MAX_STEP / dq.amax().max(1e-12)).min(1.0);
        for (k, q) in self.q.iter_mut().enumerate() {
            *q = (*q + scale * dq[k]).clamp(self.q_min[k], self.q_max[k]);
        }
        Some(before)
    }

    /// The flange's kinematics at `q`: the error vector and its Jacobian rows (position
    /// only, or position and orientation; the pose error's angular part is in the flange's
    /// axes: turned into the world's), and the error's size.
    fn linearise(&mut self, model: &Model, goal: &Goal) -> (Vec<f64>, usize, GoalError) {
        let frame = model.tip_frame();
        forward_kinematics(model, &mut self.data, &self.q);
        frame_jacobian(model, &self.data, frame, &mut self.jacobian);
        let current = self.data.frame_in_world[frame.0];
        let linear = nalgebra::Vector3::from(goal.position) - current.translation;
        match goal.orientation {
            None => (
                linear.iter().copied().collect(),
                3,
                GoalError {
                    position: linear.norm(),
                    rotation: 0.0,
                },
            ),
            Some(r) => {
                let desired = Pose::new(r, goal.position.into());
                let twist = pose_error(&current, &desired);
                let angular = current.rotation * twist.fixed_rows::<3>(3);
                (
                    linear.iter().chain(angular.iter()).copied().collect(),
                    6,
                    GoalError {
                        position: linear.norm(),
                        rotation: angular.norm(),
                    },
                )
            }
        }
    }
}
