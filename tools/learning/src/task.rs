//! Task losses of the bi-level problem, as functions of the QP's trajectory with analytic
//! gradients (kinematics from `robot-model`).
//!
//! Reaching (the reference weights; every term a Euclidean norm, not squared), with
//! `ee(q)` the flange position, `J` its linear Jacobian and `g` the goal:
//! - each knot t < n: `2 |ee(q_t) - g| + 0.5 |J v_t| + 1e-2 |a_t| + 0.2 |v_t| + 3e-3 |q_t|
//!   + 2e-3 |q_t[3..7]| + 4e-3 |q_t[5]|`, plus `5e-2 |a_t - a_{t+1}|` for t < n - 1;
//! - the last knot n: `60 |ee(q_n) - g| + 2.5 |J v_n| + 1e-2 |q_n|`.
//!
//! 6D pose reaching (a desired orientation given) replaces `|ee(q_t) - g|` by the SE(3)
//! error `|log6(T_des^-1 T(q_t))|` (metres and radians together, the same weights), whose
//! gradient goes through `robot_model::se3_log_jacobian`. Obstacle avoidance adds
//! [`ObstacleBarrier`] to either; every task adds [`SurfaceBarrier`], which keeps the
//! watched frames above the table top and the floor by the planner's margin.

use nalgebra::{Matrix3, Matrix3xX, Vector3};
use robot_model::{
    Data, FrameId, Jacobian, Model, Pose, forward_kinematics, frame_jacobian,
    frame_linear_velocity_dq, rotation_angle, se3_log, se3_log_jacobian,
};

use planner::obstacle::{MissingFrames, ObstacleClearance, distance_outside};
use planner::surfaces::SupportSurfaces;
use trajectory_qp::qp::QpSpec;

/// Weights of the reaching loss (the reference values by default).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReachWeights {
    pub position: f64,
    pub ee_velocity: f64,
    pub acceleration: f64,
    pub velocity: f64,
    pub posture: f64,
    pub wrist_posture: f64,
    pub joint6_posture: f64,
    pub acceleration_change: f64,
    pub terminal_position: f64,
    pub terminal_ee_velocity: f64,
    pub terminal_posture: f64,
}

impl Default for ReachWeights {
    fn default() -> Self {
        Self {
            position: 2.0,
            ee_velocity: 0.5,
            acceleration: 1e-2,
            velocity: 0.2,
            posture: 3e-3,
            wrist_posture: 2e-3,
            joint6_posture: 4e-3,
            acceleration_change: 5e-2,
            terminal_position: 60.0,
            terminal_ee_velocity: 2.5,
            terminal_posture: 1e-2,
        }
    }
}

/// `weight * |u|` added to the loss, and its gradient `weight * u / |u|` handed to `add`
/// (none at u = 0, where the norm has no gradient).
fn norm_term(weight: f64, u: &[f64], add: &mut dyn FnMut(usize, f64)) -> f64 {
    let n = u.iter().map(|x| x * x).sum::<f64>().sqrt();
    if n > 1e-12 {
        for (k, x) in u.iter().enumerate() {
            add(k, weight * x / n);
        }
    }
    weight * n
}

/// The reaching loss with its workspace (kinematics buffers sized once): 3D (a goal
/// position) or 6D (a goal position and orientation).
pub struct ReachingLoss {
    pub weights: ReachWeights,
    pub goal: [f64; 3],
    /// The flange's desired orientation in the world (6D pose reaching), if any.
    pub orientation: Option<Matrix3<f64>>,
    frame: FrameId,
    data: Data,
    jacobian: Jacobian,
    velocity_dq: Matrix3xX<f64>,
}

impl ReachingLoss {
    /// The loss for reaching `goal` with the model's tip frame (the flange).
    pub fn new(model: &Model, goal: [f64; 3]) -> Self {
        Self {
            weights: ReachWeights::default(),
            goal,
            orientation: None,
            frame: model.tip_frame(),
            data: Data::new(model),
            jacobian: Jacobian::zeros(model.nv()),
            velocity_dq: Matrix3xX::zeros(model.nv()),
        }
    }

    /// The loss for reaching the pose `goal` (position and orientation) with the flange.
    pub fn pose(model: &Model, goal: &Pose) -> Self {
        let mut loss = Self::new(model, goal.translation.into());
        loss.orientation = Some(goal.rotation);
        loss
    }

    /// Distance of the flange from the goal at joint positions `q`.
    pub fn distance(&mut self, model: &Model, q: &[f64]) -> f64 {
        self.errors(model, q).0
    }

    /// Position error (m) and, for a 6D goal, rotation error (rad, else 0) at `q`.
    pub fn errors(&mut self, model: &Model, q: &[f64]) -> (f64, f64) {
        forward_kinematics(model, &mut self.data, q);
        let pose = &self.data.frame_in_world[self.frame.0];
        let position = (pose.translation - Vector3::from(self.goal)).norm();
        let rotation = self
            .orientation
            .map_or(0.0, |r| rotation_angle(&r, &pose.rotation));
        (position, rotation)
    }

    /// The loss of trajectory `x` (the QP's layout) and its gradient, written to `grad`.
    pub fn loss_and_gradient(
        &mut self,
        model: &Model,
        spec: &QpSpec,
        x: &[f64],
        grad: &mut [f64],
    ) -> f64 {
        let w = self.weights;
        let nq = spec.joints;
        let n = spec.steps;
        grad.fill(0.0);
        let mut loss = 0.0;
        for t in 0..=n {
            let last = t == n;
            let qi = spec.q(t, 0);
            let vi = spec.v(t, 0);
            let q = &x[qi..qi + nq];
            let v = &x[vi..vi + nq];
            forward_kinematics(model, &mut self.data, q);
            frame_jacobian(model, &self.data, self.frame, &mut self.jacobian);
            let p = self.data.frame_in_world[self.frame.0].translation;
            let e = p - Vector3::from(self.goal);
            let (w_pos, w_vel, w_post) = if last {
                (
                    w.terminal_position,
                    w.terminal_ee_velocity,
                    w.terminal_posture,
                )
            } else {
                (w.position, w.ee_velocity, w.posture)
            };
            let jac = &self.jacobian;
            if let Some(r_des) = self.orientation {
                // |log6(E)|, E = T_des^-1 T(q). A joint moves T on the right by the body
                // twist [R' J_lin; R' J_ang], so d log6(E)/dq = Jlog6(E) [R' J_lin; R' J_ang].
                let rot = self.data.frame_in_world[self.frame.0].rotation;
                let error = Pose::new(r_des.transpose() * rot, r_des.transpose() * e);
                let log = se3_log(&error);
                let body = rot.transpose();
                let jlog = se3_log_jacobian(&error);
                loss += norm_term(w_pos, log.as_slice(), &mut |r, gr| {
                    for j in 0..nq {
                        let lin = body * Vector3::new(jac[(0, j)], jac[(1, j)], jac[(2, j)]);
                        let ang = body * Vector3::new(jac[(3, j)], jac[(4, j)], jac[(5, j)]);
                        let d = (0..3)
                            .map(|c| jlog[(r, c)] * lin[c] + jlog[(r, c + 3)] * ang[c])
                            .sum::<f64>();
                        grad[qi + j] += d * gr;
                    }
                });
            } else {
                // |ee - g|: d/dq = J' e/|e|.
                loss += norm_term(w_pos, e.as_slice(), &mut |r, gr| {
                    for j in 0..nq {
                        grad[qi + j] += jac[(r, j)] * gr;
                    }
                });
            }
            // |J v|: d/dv = J' u, d/dq = (d(Jv)/dq)' u.
            let mut ee_vel = Vector3::zeros();
            for j in 0..nq {
                for r in 0..3 {
                    ee_vel[r] += jac[(r, j)] * v[j];
                }
            }
            frame_linear_velocity_dq(model, &self.data, self.frame, v, &mut self.velocity_dq);
            let dv = &self.velocity_dq;
            loss += norm_term(w_vel, ee_vel.as_slice(), &mut |r, gr| {
                for j in 0..nq {
                    grad[vi + j] += jac[(r, j)] * gr;
                    grad[qi + j] += dv[(r, j)] * gr;
                }
            });
            loss += norm_term(w_post, q, &mut |k, gr| grad[qi + k] += gr);
            if last {
                continue;
            }
            let ai = spec.a(t, 0);
            loss += norm_term(w.acceleration, &x[ai..ai + nq], &mut |k, gr| {
                grad[ai + k] += gr
            });
            loss += norm_term(w.velocity, v, &mut |k, gr| grad[vi + k] += gr);
            loss += norm_term(w.wrist_posture, &q[3..7], &mut |k, gr| {
                grad[qi + 3 + k] += gr
            });
            loss += norm_term(w.joint6_posture, &q[5..6], &mut |_, gr| grad[qi + 5] += gr);
            if t + 1 < n {
                let next = spec.a(t + 1, 0);
                let norm = (0..nq)
                    .map(|j| (x[ai + j] - x[next + j]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                loss += w.acceleration_change * norm;
                if norm > 1e-12 {
                    for j in 0..nq {
                        let gr = w.acceleration_change * (x[ai + j] - x[next + j]) / norm;
                        grad[ai + j] += gr;
                        grad[next + j] -= gr;
                    }
                }
            }
        }
        loss
    }
}

/// Obstacles for the avoidance task: ellipsoids given by centre and semi-axes (a sphere has
/// three equal ones), kept away from the flange and the links of joints 3..7
/// ([`planner::obstacle::WATCHED_FRAMES`], each link as the spheres covering its collision
/// shapes, [`planner::obstacle::covering_spheres`]) by the reference's exponential barrier
/// `weight * exp(-d / scale)` per obstacle, sphere and knot, where `d` is the sphere's
/// distance outside the ellipsoid ([`planner::obstacle::distance_outside`] less its radius).
pub struct ObstacleBarrier {
    pub weight: f64,
    pub scale: f64,
    geometry: ObstacleClearance,
    jacobian: Jacobian,
}

impl ObstacleBarrier {
    /// The barrier with the reference weight (1e3) and scale (0.01 m).
    pub fn new(model: &Model, obstacles: Vec<([f64; 3], [f64; 3])>) -> Result<Self, MissingFrames> {
        Ok(Self {
            weight: 1e3,
            scale: 0.01,
            geometry: ObstacleClearance::new(model, obstacles)?,
            jacobian: Jacobian::zeros(model.nv()),
        })
    }

    /// The obstacles (centre, semi-axes).
    pub fn obstacles(&self) -> &[([f64; 3], [f64; 3])] {
        &self.geometry.obstacles
    }

    /// Smallest distance outside any obstacle of any watched link at `q` (negative inside).
    pub fn clearance(&mut self, model: &Model, q: &[f64]) -> f64 {
        self.geometry.clearance(model, q)
    }

    /// Adds the barrier over every knot of `x` to `grad` and returns its value.
    pub fn add_loss_and_gradient(
        &mut self,
        model: &Model,
        spec: &QpSpec,
        x: &[f64],
        grad: &mut [f64],
    ) -> f64 {
        let nq = spec.joints;
        let mut loss = 0.0;
        for t in 0..=spec.steps {
            let qi = spec.q(t, 0);
            let parts = self.geometry.parts();
            forward_kinematics(model, parts.data, &x[qi..qi + nq]);
            // The spheres come frame by frame: one Jacobian per frame.
            let mut jacobian_of = None;
            for sphere in parts.spheres {
                let placed = parts.data.frame_in_world[sphere.frame.0];
                let offset = placed.rotation * sphere.centre;
                let p = placed.translation + offset;
                for (center, axes) in parts.obstacles {
                    let (d, dd_dp) = distance_outside(&p, center, axes);
                    let value = self.weight * (-(d - sphere.radius) / self.scale).exp();
                    loss += value;
                    let dp = dd_dp * (-value / self.scale);
                    if jacobian_of != Some(sphere.frame) {
                        frame_jacobian(model, parts.data, sphere.frame, &mut self.jacobian);
                        jacobian_of = Some(sphere.frame);
                    }
                    // The sphere's centre moves with the frame: v = v_frame + w x offset.
                    for j in 0..nq {
                        let column = self.jacobian.column(j);
                        let linear = Vector3::new(column[0], column[1], column[2]);
                        let angular = Vector3::new(column[3], column[4], column[5]);
                        grad[qi + j] += (linear + angular.cross(&offset)).dot(&dp);
                    }
                }
            }
        }
        loss
    }
}

/// The table top and the floor ([`SupportSurfaces`], from the scene file) in the task loss:
/// `weight * exp(-d / scale)` per watched frame ([`planner::obstacle::WATCHED_FRAMES`]) and
/// knot after the first, with `d = h - margin - s` where `h` is the frame's height above
/// the surface under it, `margin` the planner's (below which it refuses a plan) and
/// `s = relu(-z_dot)^2 / (2 stop_deceleration)` the distance the frame needs to stop its
/// descent. The stopping term is what keeps a short-horizon MPC off the table: the QP sees
/// 0.25 s ahead, and a flange coming down at 1.3 m/s needs most of a metre to stop at the
/// 1-2.5 rad/s^2 the joints have (a test showed the expert diving 10 cm into the table
/// with the height term alone). The weight is small beside the obstacle barrier's because
/// goals may lie at the margin itself: there the barrier costs 1, as much as 1.7 cm of
/// terminal error, and its push balances the terminal term about 5 mm above the margin.
pub struct SurfaceBarrier {
    pub weight: f64,
    pub scale: f64,
    /// The frames' vertical deceleration assumed for the stopping distance (m/s^2).
    pub stop_deceleration: f64,
    pub surfaces: SupportSurfaces,
    geometry: ObstacleClearance,
    jacobian: Jacobian,
    velocity_dq: Matrix3xX<f64>,
}

impl SurfaceBarrier {
    /// The barrier with weight 1, scale 0.01 m and a stopping deceleration of 1 m/s^2
    /// (about the least the joints' acceleration bounds give a frame a metre out).
    pub fn new(model: &Model, surfaces: SupportSurfaces) -> Result<Self, MissingFrames> {
        Ok(Self {
            weight: 1.0,
            scale: 0.01,
            stop_deceleration: 1.0,
            surfaces,
            geometry: ObstacleClearance::new(model, Vec::new())?,
            jacobian: Jacobian::zeros(model.nv()),
            velocity_dq: Matrix3xX::zeros(model.nv()),
        })
    }

    /// Lowest height of a watched frame above the surface under it at `q`.
    pub fn clearance(&mut self, model: &Model, q: &[f64]) -> f64 {
        self.geometry.place(model, q);
        self.geometry.surface_clearance(&self.surfaces)
    }

    /// Whether a knot of trajectory `x` breaks the surfaces' margin as the planner checks it
    /// ([`SupportSurfaces::knot_goes_below`]): the planner would refuse the plan.
    pub fn plan_goes_below(&mut self, model: &Model, spec: &QpSpec, x: &[f64]) -> bool {
        let nq = spec.joints;
        let start = self.clearance(model, &x[spec.q(0, 0)..spec.q(0, 0) + nq]);
        (1..=spec.steps).any(|t| {
            let qi = spec.q(t, 0);
            let above = self.clearance(model, &x[qi..qi + nq]);
            self.surfaces.knot_goes_below(start, above)
        })
    }

    /// Adds the barrier over knots 1..=steps of `x` to `grad` and returns its value (knot 0
    /// is the measured state, which no cost changes).
    pub fn add_loss_and_gradient(
        &mut self,
        model: &Model,
        spec: &QpSpec,
        x: &[f64],
        grad: &mut [f64],
    ) -> f64 {
        let nq = spec.joints;
        let margin = self.surfaces.margin_m();
        let mut loss = 0.0;
        for t in 1..=spec.steps {
            let (qi, vi) = (spec.q(t, 0), spec.v(t, 0));
            let v = &x[vi..vi + nq];
            let parts = self.geometry.parts();
            let (frames, data) = (parts.frames, parts.data);
            forward_kinematics(model, data, &x[qi..qi + nq]);
            for &frame in frames {
                let p = data.frame_in_world[frame.0].translation;
                let h = self.surfaces.clearance(&p);
                frame_jacobian(model, data, frame, &mut self.jacobian);
                let z_dot = (0..nq).map(|j| self.jacobian[(2, j)] * v[j]).sum::<f64>();
                let descent = (-z_dot).max(0.0);
                let stopping = descent * descent / (2.0 * self.stop_deceleration);
                let value = self.weight * (-(h - margin - stopping) / self.scale).exp();
                loss += value;
                if value < 1e-12 {
                    continue;
                }
                // d value / d h = -value / scale; d h / dp = e_z over the table and the
                // floor alike; d stopping / d z_dot = -descent / stop_deceleration.
                let dh = -value / self.scale;
                for j in 0..nq {
                    grad[qi + j] += self.jacobian[(2, j)] * dh;
                }
                if descent > 0.0 {
                    let dz_dot = value / self.scale * (-descent / self.stop_deceleration);
                    frame_linear_velocity_dq(model, data, frame, v, &mut self.velocity_dq);
                    for j in 0..nq {
                        grad[vi + j] += self.jacobian[(2, j)] * dz_dot;
                        grad[qi + j] += self.velocity_dq[(2, j)] * dz_dot;
                    }
                }
            }
        }
        loss
    }
}
