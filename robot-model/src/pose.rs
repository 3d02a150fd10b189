//! Rigid transforms (SE(3)) as a rotation matrix plus a translation, and the SE(3)
//! exponential and logarithm used for 6D pose errors.
//!
//! A rotation matrix rather than a quaternion: composing and applying poses is what the
//! kinematic recursions do most, and matrices do both with fewer operations.

use nalgebra::{Matrix3, Matrix6, Rotation3, UnitQuaternion, Vector3, Vector6};

/// A twist or spatial error vector, ordered `[linear; angular]`.
pub type Twist = Vector6<f64>;

/// A rigid transform `x -> rotation * x + translation`, e.g. the placement of a frame in
/// its parent (columns of `rotation` are the frame's axes in parent coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Default for Pose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        rotation: Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
        translation: Vector3::new(0.0, 0.0, 0.0),
    };

    pub fn new(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// URDF `<origin xyz rpy>`: roll about x, then pitch about y, then yaw about z, all
    /// about fixed axes, i.e. `R = Rz(yaw) Ry(pitch) Rx(roll)`.
    pub fn from_xyz_rpy(xyz: [f64; 3], rpy: [f64; 3]) -> Self {
        let rotation = *Rotation3::from_euler_angles(rpy[0], rpy[1], rpy[2]).matrix();
        Self::new(rotation, Vector3::from(xyz))
    }

    /// `self * other`: `other` expressed in the frame that `self` is expressed in.
    #[inline]
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose {
            rotation: self.rotation * other.rotation,
            translation: self.rotation * other.translation + self.translation,
        }
    }

    #[inline]
    pub fn inverse(&self) -> Pose {
        let rt = self.rotation.transpose();
        Pose {
            rotation: rt,
            translation: -(rt * self.translation),
        }
    }

    #[inline]
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation
    }

    /// Unit quaternion of the rotation, `[w, x, y, z]`.
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        let q = UnitQuaternion::from_matrix(&self.rotation);
        [q.w, q.i, q.j, q.k]
    }

    /// Roll, pitch, yaw (fixed axes x, y, z; the URDF convention).
    pub fn rpy(&self) -> [f64; 3] {
        let (r, p, y) = Rotation3::from_matrix_unchecked(self.rotation).euler_angles();
        [r, p, y]
    }
}

fn skew(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// Rotation vector (axis times angle, angle in [0, pi]) of a rotation matrix; robust near
/// 0 and near pi because it goes through a quaternion.
fn so3_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let q = UnitQuaternion::from_matrix(r);
    // Pick the quaternion with w >= 0 so the angle is at most pi.
    let (w, v) = if q.w < 0.0 {
        (-q.w, -q.vector())
    } else {
        (q.w, q.vector().into_owned())
    };
    let s = v.norm();
    if s < 1e-12 {
        // angle ~ 2 s, axis v / s: first-order term.
        return 2.0 * v;
    }
    let angle = 2.0 * s.atan2(w);
    v * (angle / s)
}

/// The angle (rad, in [0, pi]) of the rotation that turns `desired` into `actual`: how far
/// an orientation is from the one asked for, whichever the axis.
pub fn rotation_angle(desired: &Matrix3<f64>, actual: &Matrix3<f64>) -> f64 {
    so3_log(&(desired.transpose() * actual)).norm()
}

/// The SE(3) logarithm: the twist `[v; w]` that, applied for unit time, moves the identity
/// to `pose` (`se3_exp(se3_log(T)) == T`).
pub fn se3_log(pose: &Pose) -> Twist {
    let w = so3_log(&pose.rotation);
    let theta2 = w.norm_squared();
    let wx = skew(&w);
    // V^-1 = I - 1/2 [w] + c [w]^2, with c = (1 - theta sin(theta) / (2 (1 - cos theta))) / theta^2.
    let c = if theta2 < 1e-8 {
        1.0 / 12.0 + theta2 / 720.0
    } else {
        let theta = theta2.sqrt();
        (1.0 - theta * theta.sin() / (2.0 * (1.0 - theta.cos()))) / theta2
    };
    let v_inv = Matrix3::identity() - 0.5 * wx + c * wx * wx;
    let v = v_inv * pose.translation;
    Twist::new(v.x, v.y, v.z, w.x, w.y, w.z)
}

/// The SE(3) exponential of a twist `[v; w]`.
pub fn se3_exp(twist: &Twist) -> Pose {
    let v = Vector3::new(twist[0], twist[1], twist[2]);
    let w = Vector3::new(twist[3], twist[4], twist[5]);
    let theta2 = w.norm_squared();
    let wx = skew(&w);
    let (a, b, c) = if theta2 < 1e-8 {
        (
            1.0 - theta2 / 6.0,
            0.5 - theta2 / 24.0,
            1.0 / 6.0 - theta2 / 120.0,
        )
    } else {
        let theta = theta2.sqrt();
        (
            theta.sin() / theta,
            (1.0 - theta.cos()) / theta2,
            (theta - theta.sin()) / (theta2 * theta),
        )
    };
    let wx2 = wx * wx;
    let rotation = Matrix3::identity() + a * wx + b * wx2;
    let vmat = Matrix3::identity() + b * wx + c * wx2;
    Pose::new(rotation, vmat * v)
}

/// 6D pose error of `current` with respect to `desired`, as the twist
/// `log(current^-1 * desired)` in the current frame's own axes: zero when the poses are
/// equal, and the direction in which to move `current` to reach `desired`.
pub fn pose_error(current: &Pose, desired: &Pose) -> Twist {
    se3_log(&current.inverse().compose(desired))
}

/// Derivative of [`se3_log`] at `pose` for a perturbation on the right, `pose * exp(d)`
/// with `d = [linear; angular]` (Pinocchio's `Jlog6`): `log(pose * exp(d)) ~ log(pose) + J d`.
///
/// With `log(pose) = (v, w)`, `w = log(R)`, `v = V^-1(w) p`:
/// - `dw = Jr^-1(w) d_ang`, the inverse right Jacobian of SO(3);
/// - `dp = R d_lin`, so `dv = V^-1(w) R d_lin + D dw` with `D = d(V^-1(w) p)/dw`,
///   and `V^-1(w) R = Jr^-1(w)`.
pub fn se3_log_jacobian(pose: &Pose) -> Matrix6<f64> {
    let w = so3_log(&pose.rotation);
    let p = pose.translation;
    let theta2 = w.norm_squared();
    let wx = skew(&w);
    // c as in se3_log; h = c'(theta) / theta; k = the Jr^-1 coefficient.
    let (c, h, k) = if theta2 < 1e-6 {
        (
            1.0 / 12.0 + theta2 / 720.0,
            1.0 / 360.0 + theta2 / 7560.0,
            1.0 / 12.0 + theta2 / 720.0,
        )
    } else {
        let theta = theta2.sqrt();
        let half_cot = 1.0 / (0.5 * theta).tan();
        let half_csc2 = 1.0 / (0.5 * theta).sin().powi(2);
        let c = 1.0 / theta2 - half_cot / (2.0 * theta);
        let dc = -2.0 / (theta2 * theta) + half_csc2 / (4.0 * theta) + half_cot / (2.0 * theta2);
        // Jr^-1 = I + [w]/2 + k [w]^2 with the same k as c (both 1/t^2 - cot(t/2)/(2t)).
        (c, dc / theta, c)
    };
    let jr_inv = Matrix3::identity() + 0.5 * wx + k * wx * wx;
    let wp = w.dot(&p);
    // d/dw of V^-1(w) p = p - w x p / 2 + c (w (w.p) - |w|^2 p).
    let d = 0.5 * skew(&p)
        + c * (Matrix3::identity() * wp + w * p.transpose() - 2.0 * p * w.transpose())
        + (w * wp - theta2 * p) * (h * w.transpose());
    let mut j = Matrix6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&jr_inv);
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(d * jr_inv));
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&jr_inv);
    j
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Pose, b: &Pose, tol: f64) -> bool {
        (a.rotation - b.rotation).abs().max() < tol
            && (a.translation - b.translation).abs().max() < tol
    }

    #[test]
    fn exp_log_round_trip_including_small_and_near_pi_angles() {
        let twists = [
            Twist::new(0.1, -0.2, 0.3, 0.0, 0.0, 0.0),
            Twist::new(0.1, -0.2, 0.3, 1e-6, -2e-6, 1e-7),
            Twist::new(0.4, 0.5, -0.6, 0.3, 0.7, -1.1),
            Twist::new(-0.4, 0.2, 0.1, 0.0, 0.0, std::f64::consts::PI - 1e-5),
            Twist::new(1.0, 0.0, 0.0, 1.5, -1.5, 1.0),
        ];
        for t in &twists {
            let pose = se3_exp(t);
            let back = se3_log(&pose);
            assert!((back - t).abs().max() < 1e-9, "{t:?} -> {back:?}");
            assert!(close(&se3_exp(&back), &pose, 1e-12));
        }
    }

    #[test]
    fn rotation_angle_is_the_turn_between_two_orientations_whatever_its_axis() {
        let a = Pose::from_xyz_rpy([0.0; 3], [0.3, -0.2, 1.0]).rotation;
        assert!(rotation_angle(&a, &a) < 1e-12);
        for (axis, angle) in [
            (Vector3::x(), 0.05),
            (Vector3::new(1.0, -2.0, 0.5).normalize(), 1.3),
            (Vector3::z(), std::f64::consts::PI - 1e-6),
        ] {
            let turn = se3_exp(&Twist::new(
                0.0,
                0.0,
                0.0,
                axis.x * angle,
                axis.y * angle,
                axis.z * angle,
            ))
            .rotation;
            let b = a * turn;
            assert!((rotation_angle(&a, &b) - angle).abs() < 1e-9, "{angle}");
            assert!((rotation_angle(&b, &a) - angle).abs() < 1e-9, "{angle}");
        }
    }

    #[test]
    fn pose_error_is_zero_at_goal_and_matches_translation_without_rotation() {
        let a = Pose::from_xyz_rpy([0.1, 0.2, 0.3], [0.3, -0.2, 1.0]);
        assert!(pose_error(&a, &a).abs().max() < 1e-14);
        let b = Pose::new(a.rotation, a.translation + Vector3::new(0.0, 0.0, 0.1));
        let e = pose_error(&a, &b);
        let expected_local = a.rotation.transpose() * Vector3::new(0.0, 0.0, 0.1);
        assert!((e.fixed_rows::<3>(0) - expected_local).abs().max() < 1e-14);
        assert!(e.fixed_rows::<3>(3).abs().max() < 1e-14);
    }

    #[test]
    fn rpy_follows_urdf_fixed_axis_convention() {
        // yaw of pi/2 maps x to y.
        let p = Pose::from_xyz_rpy([0.0; 3], [0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        let x = p.rotation * Vector3::x();
        assert!((x - Vector3::y()).norm() < 1e-15);
        // roll then pitch: R = Ry(p) Rx(r).
        let r = Pose::from_xyz_rpy([0.0; 3], [0.3, 0.4, 0.0]).rotation;
        let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), 0.3);
        let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), 0.4);
        assert!((r - (ry * rx).matrix()).abs().max() < 1e-15);
        let back = Pose::new(r, Vector3::zeros()).rpy();
        assert!((back[0] - 0.3).abs() < 1e-14 && (back[1] - 0.4).abs() < 1e-14);
    }

    #[test]
    fn log_jacobian_matches_finite_differences() {
        let poses = [
            se3_exp(&Twist::new(0.3, -0.2, 0.5, 0.4, -0.9, 0.2)),
            se3_exp(&Twist::new(0.3, -0.2, 0.5, 1e-5, 2e-5, -1e-5)),
            se3_exp(&Twist::new(-0.1, 0.6, 0.2, 0.0, 0.0, 0.0)),
            se3_exp(&Twist::new(0.2, 0.1, -0.4, 1.2, 1.0, -1.4)),
        ];
        let h = 1e-6;
        for pose in &poses {
            let j = se3_log_jacobian(pose);
            for k in 0..6 {
                let mut d = Twist::zeros();
                d[k] = h;
                let plus = se3_log(&pose.compose(&se3_exp(&d)));
                let minus = se3_log(&pose.compose(&se3_exp(&-d)));
                let fd = (plus - minus) / (2.0 * h);
                let err = (fd - j.column(k)).abs().max();
                assert!(err < 1e-6, "column {k}: fd {fd:?} vs {:?}", j.column(k));
            }
        }
    }
}
