//! Checks of the iiwa 14 model against values independent of MuJoCo: the published gravity
//! torques, the flange height at q = 0, finite differences of FK, and the identities that
//! tie RNEA, CRBA and the Jacobian together.

use nalgebra::{DVector, Vector3};
use rand::rngs::StdRng;
use rand::{Rng as _, SeedableRng};
use robot_model::{
    Data, Jacobian, Model, Pose, crba, forward_kinematics, frame_jacobian,
    frame_linear_velocity_dq, frame_velocity, gravity_torques, pose_error, rnea, rnea_with_damping,
};

fn iiwa() -> Model {
    Model::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../assets/iiwa14.urdf"
    ))
    .unwrap()
}

/// Seeded random states: q uniform within the joint limits, other vectors in +-bound.
struct Rng(StdRng);
impl Rng {
    fn new(seed: u64) -> Self {
        Self(StdRng::seed_from_u64(seed))
    }
    fn vec(&mut self, n: usize, bound: f64) -> Vec<f64> {
        (0..n)
            .map(|_| self.0.random_range(-bound..=bound))
            .collect()
    }
    fn q(&mut self, model: &Model) -> Vec<f64> {
        model.random_configuration(&mut self.0)
    }
}

#[test]
fn structure_matches_the_description() {
    let m = iiwa();
    assert_eq!(m.nv(), 7);
    let names: Vec<_> = m.joint_names().collect();
    assert_eq!(names[0], "iiwa_joint_1");
    assert_eq!(names[6], "iiwa_joint_7");
    assert_eq!(m.frames.len(), 9);
    assert_eq!(m.frame(m.tip_frame()).name, "iiwa_link_ee");
    assert_eq!(m.limits[3].effort, 176.0);
    assert_eq!(m.damping, vec![0.5; 7]);
    // Link 7 (1.2 kg) carries the massless flange frame: its mass is unchanged.
    assert_eq!(m.bodies[6].mass, 1.2);
    // Every link from the base to link 7 has its collision cylinder.
    let with_shapes: Vec<_> = m
        .collisions
        .iter()
        .map(|c| m.frame(c.frame).name.as_str())
        .collect();
    for link in ["iiwa_link_0", "iiwa_link_3", "iiwa_link_7"] {
        assert!(with_shapes.contains(&link), "{link}: {with_shapes:?}");
    }
}

#[test]
fn gravity_torques_match_the_reference_check_value() {
    let m = iiwa();
    let mut d = Data::new(&m);
    let q = [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0];
    let g = gravity_torques(&m, &mut d, &q);
    let expected = [0.0, -50.548, -0.408, 23.543, -0.708, -0.718, 0.0];
    for (got, want) in g.iter().zip(expected) {
        assert!((got - want).abs() < 1e-3, "{g:?} vs {expected:?}");
    }
}

#[test]
fn flange_is_1_306_m_above_the_base_at_zero() {
    let m = iiwa();
    let mut d = Data::new(&m);
    forward_kinematics(&m, &mut d, &[0.0; 7]);
    let p = d.frame_pose(m.tip_frame()).translation;
    assert!((p - Vector3::new(0.0, 0.0, 1.306)).norm() < 1e-12, "{p}");
}

#[test]
fn jacobian_matches_finite_differences_of_forward_kinematics() {
    let m = iiwa();
    let mut d = Data::new(&m);
    let mut rng = Rng::new(1);
    let mut jac = Jacobian::zeros(m.nv());
    let h = 1e-6;
    for _ in 0..100 {
        let q = rng.q(&m);
        for f in 0..m.frames.len() {
            let frame = robot_model::FrameId(f);
            forward_kinematics(&m, &mut d, &q);
            frame_jacobian(&m, &d, frame, &mut jac);
            for j in 0..m.nv() {
                let mut qp = q.clone();
                let mut qm = q.clone();
                qp[j] += h;
                qm[j] -= h;
                forward_kinematics(&m, &mut d, &qp);
                let tp: Pose = *d.frame_pose(frame);
                forward_kinematics(&m, &mut d, &qm);
                let tm: Pose = *d.frame_pose(frame);
                let dp = (tp.translation - tm.translation) / (2.0 * h);
                // Angular velocity in world axes: log(Rm^T Rp) is in the frame's axes.
                let local = pose_error(&tm, &tp);
                let w = tm.rotation * Vector3::new(local[3], local[4], local[5]) / (2.0 * h);
                let col = jac.column(j);
                assert!(
                    (col.fixed_rows::<3>(0) - dp).norm() < 1e-8,
                    "frame {f} joint {j}"
                );
                assert!(
                    (col.fixed_rows::<3>(3) - w).norm() < 1e-8,
                    "frame {f} joint {j}"
                );
            }
        }
    }
}

#[test]
fn the_velocity_derivative_matches_central_finite_differences() {
    let m = iiwa();
    let mut d = Data::new(&m);
    let mut rng = Rng::new(9);
    let mut got = nalgebra::Matrix3xX::zeros(m.nv());
    for frame in [m.tip_frame(), m.frame_id("iiwa_link_4").unwrap()] {
        for _ in 0..20 {
            let q = rng.q(&m);
            let v = rng.vec(7, 2.0);
            forward_kinematics(&m, &mut d, &q);
            frame_linear_velocity_dq(&m, &d, frame, &v, &mut got);
            let h = 1e-6;
            for k in 0..7 {
                let mut lin = |dq: f64| {
                    let mut qk = q.clone();
                    qk[k] += dq;
                    forward_kinematics(&m, &mut d, &qk);
                    frame_velocity(&m, &d, frame, &v)
                        .fixed_rows::<3>(0)
                        .into_owned()
                };
                let fd = (lin(h) - lin(-h)) / (2.0 * h);
                let err = (fd - got.column(k)).norm();
                assert!(err < 1e-7, "column {k}: fd {fd:?} vs {:?}", got.column(k));
            }
        }
    }
}

#[test]
fn frame_velocity_equals_jacobian_times_v() {
    let m = iiwa();
    let mut d = Data::new(&m);
    let mut rng = Rng::new(2);
    let mut jac = Jacobian::zeros(m.nv());
    for _ in 0..100 {
        let q = rng.q(&m);
        let v = rng.vec(7, 2.0);
        forward_kinematics(&m, &mut d, &q);
        frame_jacobian(&m, &d, m.tip_frame(), &mut jac);
        let expected = &jac * DVector::from_column_slice(&v);
        let got = frame_velocity(&m, &d, m.tip_frame(), &v);
        assert!((got - expected.fixed_rows::<6>(0)).norm() < 1e-12);
    }
}

#[test]
fn rnea_is_mass_matrix_times_acceleration_plus_bias_and_damping_adds_dv() {
    let m = iiwa();
    let mut d = Data::new(&m);
    let mut rng = Rng::new(3);
    for _ in 0..200 {
        let q = rng.q(&m);
        let v = rng.vec(7, 2.0);
        let a = rng.vec(7, 5.0);
        let bias = DVector::from_column_slice(rnea(&m, &mut d, &q, &v, &[0.0; 7]));
        let full = DVector::from_column_slice(rnea(&m, &mut d, &q, &v, &a));
        let mass = crba(&m, &mut d, &q).clone();
        let predicted = &mass * DVector::from_column_slice(&a) + &bias;
        assert!((full.clone() - predicted).norm() < 1e-10 * (1.0 + full.norm()));
        assert!((mass.clone() - mass.transpose()).norm() < 1e-14);
        assert!(
            mass.clone().cholesky().is_some(),
            "M must be positive definite"
        );
        let damped = DVector::from_column_slice(rnea_with_damping(&m, &mut d, &q, &v, &a));
        let dv = DVector::from_iterator(7, v.iter().map(|v| 0.5 * v));
        assert!((damped - full - dv).norm() < 1e-12);
    }
}

#[test]
fn kinetic_energy_from_mass_matrix_matches_sum_over_bodies() {
    // 1/2 v^T M v equals the sum of body kinetic energies computed from frame velocities:
    // an independent check of CRBA's composite inertias.
    let m = iiwa();
    let mut d = Data::new(&m);
    let mut rng = Rng::new(4);
    let mut jac = Jacobian::zeros(m.nv());
    for _ in 0..100 {
        let q = rng.q(&m);
        let v = DVector::from_vec(rng.vec(7, 2.0));
        let mass = crba(&m, &mut d, &q).clone();
        let from_m = 0.5 * v.dot(&(&mass * &v));
        forward_kinematics(&m, &mut d, &q);
        let mut sum = 0.0;
        for (i, body) in m.bodies.iter().enumerate() {
            let frame = m.frame_id(&body.link).unwrap();
            frame_jacobian(&m, &d, frame, &mut jac);
            let twist = &jac * &v;
            let r = d.body_in_world[i].rotation;
            let w = Vector3::new(twist[3], twist[4], twist[5]);
            let vo = Vector3::new(twist[0], twist[1], twist[2]);
            let vc = vo + w.cross(&(r * body.com));
            let inertia_world = r * body.inertia_com * r.transpose();
            sum += 0.5 * body.mass * vc.norm_squared() + 0.5 * w.dot(&(inertia_world * w));
        }
        assert!(
            (from_m - sum).abs() < 1e-12 * (1.0 + sum),
            "{from_m} vs {sum}"
        );
    }
}
