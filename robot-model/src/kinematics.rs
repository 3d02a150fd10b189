//! Forward kinematics, frame Jacobians and frame velocities.

use nalgebra::{Matrix3, Matrix3xX, Vector3};

use crate::Jacobian;
use crate::model::{Data, FrameId, Model};
use crate::pose::{Pose, Twist};

/// Rotation by `angle` about the unit `axis` (Rodrigues' formula).
#[inline]
pub(crate) fn axis_rotation(axis: &Vector3<f64>, angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    let t = 1.0 - c;
    let (x, y, z) = (axis.x, axis.y, axis.z);
    Matrix3::new(
        t * x * x + c,
        t * x * y - s * z,
        t * x * z + s * y,
        t * x * y + s * z,
        t * y * y + c,
        t * y * z - s * x,
        t * x * z - s * y,
        t * y * z + s * x,
        t * z * z + c,
    )
}

/// Placement of every body in its parent for joint positions `q` (`data.body_in_parent`).
#[inline]
pub(crate) fn update_joint_placements(model: &Model, data: &mut Data, q: &[f64]) {
    model.check_len("q", q.len());
    for (i, body) in model.bodies.iter().enumerate() {
        data.body_in_parent[i] = Pose {
            rotation: body.placement.rotation * axis_rotation(&body.axis, q[i]),
            translation: body.placement.translation,
        };
    }
}

/// World placement of every body and frame for joint positions `q`
/// (`data.body_in_world`, `data.frame_in_world`, and `data.body_in_parent`).
pub fn forward_kinematics(model: &Model, data: &mut Data, q: &[f64]) {
    update_joint_placements(model, data, q);
    for (i, body) in model.bodies.iter().enumerate() {
        data.body_in_world[i] = match body.parent {
            Some(p) => data.body_in_world[p].compose(&data.body_in_parent[i]),
            None => data.body_in_parent[i],
        };
    }
    for (f, frame) in model.frames.iter().enumerate() {
        data.frame_in_world[f] = match frame.parent {
            Some(b) => data.body_in_world[b].compose(&frame.placement),
            None => frame.placement,
        };
    }
}

/// World-aligned Jacobian of `frame` (rows `[linear; angular]`, see the crate docs) at the
/// configuration of the last [`forward_kinematics`] call, written into `jacobian` (6 x nv).
pub fn frame_jacobian(model: &Model, data: &Data, frame: FrameId, jacobian: &mut Jacobian) {
    model.check_len("jacobian columns", jacobian.ncols());
    jacobian.fill(0.0);
    let Some(body) = model.frame(frame).parent else {
        return;
    };
    let p = data.frame_in_world[frame.0].translation;
    for j in model.support(body) {
        let world = &data.body_in_world[j];
        let z = world.rotation * model.bodies[j].axis;
        let lin = z.cross(&(p - world.translation));
        let mut col = jacobian.column_mut(j);
        col.fixed_rows_mut::<3>(0).copy_from(&lin);
        col.fixed_rows_mut::<3>(3).copy_from(&z);
    }
}

/// World-aligned velocity `[linear; angular]` of `frame` for joint velocities `v`, at the
/// configuration of the last [`forward_kinematics`] call (equals `J(q) v`).
pub fn frame_velocity(model: &Model, data: &Data, frame: FrameId, v: &[f64]) -> Twist {
    model.check_len("v", v.len());
    let mut lin = Vector3::zeros();
    let mut ang = Vector3::zeros();
    if let Some(body) = model.frame(frame).parent {
        let p = data.frame_in_world[frame.0].translation;
        for j in model.support(body) {
            let world = &data.body_in_world[j];
            let z = world.rotation * model.bodies[j].axis * v[j];
            lin += z.cross(&(p - world.translation));
            ang += z;
        }
    }
    Twist::new(lin.x, lin.y, lin.z, ang.x, ang.y, ang.z)
}

/// Derivative with respect to q of the world-aligned linear velocity of `frame`,
/// `d (J_lin(q) v) / dq` (3 x nv), at the configuration of the last [`forward_kinematics`]
/// call: what a gradient of a velocity cost needs (Pinocchio's frame velocity derivatives,
/// linear part). With `J_i = z_i x (p - p_i)` for the joints `i` supporting the frame,
/// `dJ_i/dq_k = (z_k x z_i) x (p - p_i) + z_i x (z_k x (p - p_i))` when joint k comes before
/// joint i on the chain, and `z_i x J_k` otherwise (`J_k` = column k of the linear
/// Jacobian). Allocation-free.
pub fn frame_linear_velocity_dq(
    model: &Model,
    data: &Data,
    frame: FrameId,
    v: &[f64],
    out: &mut Matrix3xX<f64>,
) {
    model.check_len("v", v.len());
    model.check_len("derivative columns", out.ncols());
    out.fill(0.0);
    let Some(body) = model.frame(frame).parent else {
        return;
    };
    let p = data.frame_in_world[frame.0].translation;
    let axis = |j: usize| data.body_in_world[j].rotation * model.bodies[j].axis;
    for (pos_k, k) in model.support(body).enumerate() {
        let z_k = axis(k);
        let j_k = z_k.cross(&(p - data.body_in_world[k].translation));
        let mut column = Vector3::zeros();
        for (pos_i, i) in model.support(body).enumerate() {
            let z_i = axis(i);
            let r_i = p - data.body_in_world[i].translation;
            // `support` runs from the frame's body towards the root: k is an ancestor of
            // i (it comes before i on the chain) when it is further along.
            let d = if pos_k > pos_i {
                z_k.cross(&z_i).cross(&r_i) + z_i.cross(&z_k.cross(&r_i))
            } else {
                z_i.cross(&j_k)
            };
            column += d * v[i];
        }
        out.set_column(k, &column);
    }
}
