//! The trajectory QP: clarabel's solution against a dense KKT solve, the condensed
//! active-set solver against clarabel, the implicit-differentiation gradients against
//! central finite differences (with active acceleration bounds), and bad input refused.

use nalgebra::{DMatrix, DVector};
use planner::condensed::{Bound, CondensedQp};
use planner::qp::{ClarabelQp, QpError, QpSpec};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

struct Instance {
    q0: Vec<f64>,
    v0: Vec<f64>,
    w: Vec<f64>,
    x_nom: Vec<f64>,
}

/// A random instance; the nominal trajectory asks for far-away positions so that some
/// acceleration bounds are active. Weights keep clear of the relu's kink.
fn instance(spec: &QpSpec, rng: &mut StdRng, reach: f64) -> Instance {
    let n = spec.vars();
    let nq = spec.joints;
    Instance {
        q0: (0..nq).map(|_| rng.random_range(-1.0..1.0)).collect(),
        v0: (0..nq).map(|_| rng.random_range(-0.5..0.5)).collect(),
        w: (0..n)
            .map(|_| {
                let w: f64 = rng.random_range(0.05..3.0);
                if rng.random_bool(0.2) { -w } else { w }
            })
            .collect(),
        x_nom: (0..n).map(|_| rng.random_range(-reach..reach)).collect(),
    }
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// The QP's KKT system with the given bounds held as equalities, solved densely.
fn dense_kkt(spec: &QpSpec, inst: &Instance, active: &[(usize, f64)]) -> Vec<f64> {
    let n = spec.vars();
    let e = spec.equalities();
    let mut diag = vec![0.0; n];
    let mut linear = vec![0.0; n];
    spec.cost(&inst.w, &inst.x_nom, &mut diag, &mut linear);
    let mut b = vec![0.0; e + spec.inequalities()];
    spec.constraint_rhs(&inst.q0, &inst.v0, &mut b);
    let rows = e + active.len();
    let mut k = DMatrix::zeros(n + rows, n + rows);
    let mut rhs = DVector::zeros(n + rows);
    for i in 0..n {
        k[(i, i)] = diag[i];
        rhs[i] = -linear[i];
    }
    for (r, c, v) in spec.constraint_triplets() {
        if r < e {
            k[(n + r, c)] += v;
            k[(c, n + r)] += v;
        }
    }
    for r in 0..e {
        rhs[n + r] = b[r];
    }
    for (extra, &(var, value)) in active.iter().enumerate() {
        k[(n + e + extra, var)] = 1.0;
        k[(var, n + e + extra)] = 1.0;
        rhs[n + e + extra] = value;
    }
    let solution = k.lu().solve(&rhs).expect("the KKT matrix is regular");
    solution.as_slice()[..n].to_vec()
}

#[test]
fn clarabel_agrees_with_a_dense_kkt_solve() {
    let spec = QpSpec::default();
    assert_eq!(spec.vars(), 119);
    let mut qp = ClarabelQp::new(spec.clone()).unwrap();
    let mut rng = StdRng::seed_from_u64(1);
    let mut active_seen = 0;
    for trial in 0..20 {
        let inst = instance(&spec, &mut rng, if trial % 2 == 0 { 0.3 } else { 5.0 });
        let sol = qp.solve(&inst.q0, &inst.v0, &inst.w, &inst.x_nom).unwrap();
        // Bounds whose multiplier is clearly positive are active.
        let na = spec.joints * spec.steps;
        let mut active = Vec::new();
        for k in 0..na {
            let (t, j) = (k / spec.joints, k % spec.joints);
            if sol.inequality_duals[k] > 1e-6 {
                active.push((spec.a(t, j), spec.a_max[j]));
            }
            if sol.inequality_duals[na + k] > 1e-6 {
                active.push((spec.a(t, j), -spec.a_max[j]));
            }
        }
        active_seen += active.len();
        let reference = dense_kkt(&spec, &inst, &active);
        let err = max_abs_diff(&sol.x, &reference);
        assert!(err < 1e-7, "trial {trial}: clarabel vs KKT differ by {err}");
        // Every bound holds and the dynamics hold.
        for t in 0..spec.steps {
            for j in 0..spec.joints {
                assert!(sol.x[spec.a(t, j)].abs() <= spec.a_max[j] + 1e-8);
                let v_next = sol.x[spec.v(t, j)] + sol.x[spec.a(t, j)] * spec.dt;
                assert!((sol.x[spec.v(t + 1, j)] - v_next).abs() < 1e-9);
                let q_next = sol.x[spec.q(t, j)] + sol.x[spec.v(t + 1, j)] * spec.dt;
                assert!((sol.x[spec.q(t + 1, j)] - q_next).abs() < 1e-9);
            }
        }
        assert!(max_abs_diff(&sol.x[..7], &inst.q0) < 1e-9);
    }
    assert!(
        active_seen > 20,
        "the instances exercised active bounds ({active_seen})"
    );
}

#[test]
fn the_condensed_solver_agrees_with_clarabel() {
    let spec = QpSpec::default();
    let mut qp = ClarabelQp::new(spec.clone()).unwrap();
    let condensed = CondensedQp::new(spec.clone()).unwrap();
    let mut rng = StdRng::seed_from_u64(2);
    let mut active_seen = 0;
    for trial in 0..50 {
        let inst = instance(&spec, &mut rng, if trial % 2 == 0 { 0.3 } else { 8.0 });
        let a = qp.solve(&inst.q0, &inst.v0, &inst.w, &inst.x_nom).unwrap();
        let b = condensed
            .solve(&inst.q0, &inst.v0, &inst.w, &inst.x_nom)
            .unwrap();
        active_seen += b.bounds.iter().filter(|b| **b != Bound::Free).count();
        let err = max_abs_diff(&a.x, &b.x);
        assert!(
            err < 1e-6,
            "trial {trial}: condensed vs clarabel differ by {err}"
        );
    }
    assert!(
        active_seen > 50,
        "{active_seen} active bounds over the trials"
    );
}

/// A smooth loss of the solution for the gradient checks.
fn loss(x: &[f64], target: &[f64]) -> (f64, Vec<f64>) {
    let mut l = 0.0;
    let mut g = vec![0.0; x.len()];
    for i in 0..x.len() {
        let d = x[i] - target[i];
        l += 0.5 * d * d + 0.1 * x[i] * x[i] * x[i];
        g[i] = d + 0.3 * x[i] * x[i];
    }
    (l, g)
}

#[test]
fn gradients_match_central_finite_differences_with_active_bounds() {
    let spec = QpSpec::default();
    let qp = CondensedQp::new(spec.clone()).unwrap();
    let mut rng = StdRng::seed_from_u64(3);
    let n = spec.vars();
    let mut with_active = 0;
    for trial in 0..12 {
        let inst = instance(&spec, &mut rng, if trial % 3 == 0 { 0.3 } else { 6.0 });
        let target: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let sol = qp.solve(&inst.q0, &inst.v0, &inst.w, &inst.x_nom).unwrap();
        if sol.bounds.iter().any(|b| *b != Bound::Free) {
            with_active += 1;
        }
        let (_, g) = loss(&sol.x, &target);
        let grad = qp.backward(&inst.w, &inst.x_nom, &sol, &g);
        let h = 1e-6;
        let at = |w: &[f64], x_nom: &[f64]| {
            let s = qp.solve(&inst.q0, &inst.v0, w, x_nom).unwrap();
            assert_eq!(s.bounds, sol.bounds, "the step changed the active set");
            loss(&s.x, &target).0
        };
        let scale = grad
            .w
            .iter()
            .chain(&grad.x_nom)
            .map(|g| g.abs())
            .fold(0.0, f64::max)
            .max(1e-3);
        for i in (0..n).step_by(3) {
            let mut wp = inst.w.clone();
            let mut wm = inst.w.clone();
            wp[i] += h;
            wm[i] -= h;
            let fd = (at(&wp, &inst.x_nom) - at(&wm, &inst.x_nom)) / (2.0 * h);
            let err = (fd - grad.w[i]).abs() / scale;
            assert!(
                err < 1e-4,
                "trial {trial} dL/dw[{i}]: fd {fd} vs {}",
                grad.w[i]
            );
            let mut xp = inst.x_nom.clone();
            let mut xm = inst.x_nom.clone();
            xp[i] += h;
            xm[i] -= h;
            let fd = (at(&inst.w, &xp) - at(&inst.w, &xm)) / (2.0 * h);
            let err = (fd - grad.x_nom[i]).abs() / scale;
            assert!(
                err < 1e-4,
                "trial {trial} dL/dx_nom[{i}]: fd {fd} vs {}",
                grad.x_nom[i]
            );
        }
    }
    assert!(with_active >= 6, "{with_active} trials with active bounds");
}

#[test]
fn bad_input_is_refused_with_a_typed_error() {
    let spec = QpSpec::default();
    let mut qp = ClarabelQp::new(spec.clone()).unwrap();
    let condensed = CondensedQp::new(spec.clone()).unwrap();
    let n = spec.vars();
    let zeros = vec![0.0; 7];
    let w = vec![1.0; n];
    let x = vec![0.0; n];
    let mut nan = zeros.clone();
    nan[3] = f64::NAN;
    assert_eq!(
        qp.solve(&nan, &zeros, &w, &x).unwrap_err(),
        QpError::NotFinite { what: "q0" }
    );
    assert_eq!(
        condensed.solve(&zeros, &zeros, &w[..10], &x).unwrap_err(),
        QpError::WrongLength {
            what: "w",
            expected: 119,
            found: 10
        }
    );
    let bad = QpSpec {
        a_max: vec![1.0; 6],
        ..QpSpec::default()
    };
    assert!(matches!(ClarabelQp::new(bad), Err(QpError::BadSpec(_))));
    let bad = QpSpec {
        dt: 0.0,
        ..QpSpec::default()
    };
    assert!(matches!(CondensedQp::new(bad), Err(QpError::BadSpec(_))));
    // The solver keeps working after refused input.
    assert!(qp.solve(&zeros, &zeros, &w, &x).is_ok());
}

fn iiwa() -> robot_model::Model {
    robot_model::Model::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../assets/iiwa14.urdf"
    ))
    .unwrap()
}

#[test]
fn the_reaching_loss_gradient_matches_finite_differences() {
    check_reaching_gradient(false);
}

#[test]
fn the_6d_pose_loss_gradient_matches_finite_differences() {
    check_reaching_gradient(true);
}

/// The 3D (or 6D pose) reaching loss against central differences on random trajectories.
fn check_reaching_gradient(pose: bool) {
    let model = iiwa();
    let spec = QpSpec::default();
    let mut rng = StdRng::seed_from_u64(if pose { 14 } else { 4 });
    let n = spec.vars();
    for trial in 0..5 {
        let goal = [
            rng.random_range(0.3..0.8),
            rng.random_range(-0.4..0.4),
            rng.random_range(0.2..0.7),
        ];
        let mut task = if pose {
            let twist = robot_model::Twist::from_fn(|k, _| {
                if k < 3 {
                    goal[k]
                } else {
                    rng.random_range(-2.0..2.0)
                }
            });
            let mut target = robot_model::se3_exp(&twist);
            target.translation = goal.into();
            planner::task::ReachingLoss::pose(&model, &target)
        } else {
            planner::task::ReachingLoss::new(&model, goal)
        };
        let x: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut grad = vec![0.0; n];
        let loss = task.loss_and_gradient(&model, &spec, &x, &mut grad);
        assert!(loss.is_finite() && loss > 0.0);
        let mut scratch = vec![0.0; n];
        let h = 1e-6;
        for i in 0..n {
            let mut xp = x.clone();
            let mut xm = x.clone();
            xp[i] += h;
            xm[i] -= h;
            let fd = (task.loss_and_gradient(&model, &spec, &xp, &mut scratch)
                - task.loss_and_gradient(&model, &spec, &xm, &mut scratch))
                / (2.0 * h);
            let err = (fd - grad[i]).abs() / grad[i].abs().max(1.0);
            assert!(err < 1e-5, "trial {trial} x[{i}]: fd {fd} vs {}", grad[i]);
        }
    }
}

#[test]
fn the_task_gradient_through_the_qp_matches_finite_differences() {
    // The whole upper-level gradient: loss(x*(w, x_nom)) with x* from the QP.
    let model = iiwa();
    let spec = QpSpec::default();
    let qp = CondensedQp::new(spec.clone()).unwrap();
    let mut rng = StdRng::seed_from_u64(5);
    let n = spec.vars();
    let inst = instance(&spec, &mut rng, 1.5);
    let mut task = planner::task::ReachingLoss::new(&model, [0.6, 0.2, 0.45]);
    let sol = qp.solve(&inst.q0, &inst.v0, &inst.w, &inst.x_nom).unwrap();
    let mut g = vec![0.0; n];
    task.loss_and_gradient(&model, &spec, &sol.x, &mut g);
    let grad = qp.backward(&inst.w, &inst.x_nom, &sol, &g);
    let mut scratch = vec![0.0; n];
    let mut at = |w: &[f64], x_nom: &[f64]| {
        let s = qp.solve(&inst.q0, &inst.v0, w, x_nom).unwrap();
        assert_eq!(s.bounds, sol.bounds, "the step changed the active set");
        task.loss_and_gradient(&model, &spec, &s.x, &mut scratch)
    };
    let h = 1e-6;
    for i in (0..n).step_by(2) {
        let mut xp = inst.x_nom.clone();
        let mut xm = inst.x_nom.clone();
        xp[i] += h;
        xm[i] -= h;
        let fd = (at(&inst.w, &xp) - at(&inst.w, &xm)) / (2.0 * h);
        let err = (fd - grad.x_nom[i]).abs() / grad.x_nom[i].abs().max(1e-2);
        assert!(err < 1e-4, "dL/dx_nom[{i}]: fd {fd} vs {}", grad.x_nom[i]);
        let mut wp = inst.w.clone();
        let mut wm = inst.w.clone();
        wp[i] += h;
        wm[i] -= h;
        let fd = (at(&wp, &inst.x_nom) - at(&wm, &inst.x_nom)) / (2.0 * h);
        let err = (fd - grad.w[i]).abs() / grad.w[i].abs().max(1e-2);
        assert!(err < 1e-4, "dL/dw[{i}]: fd {fd} vs {}", grad.w[i]);
    }
}

#[test]
fn the_obstacle_barrier_gradient_matches_finite_differences() {
    let model = iiwa();
    let spec = QpSpec::default();
    let mut rng = StdRng::seed_from_u64(6);
    let n = spec.vars();
    // A sphere and an ellipsoid near the arm's reach, so the barrier is not negligible.
    let mut barrier = planner::task::ObstacleBarrier::new(
        &model,
        vec![
            ([0.5, 0.0, 0.7], [0.15; 3]),
            ([0.3, 0.3, 0.5], [0.1, 0.2, 0.15]),
        ],
    )
    .unwrap();
    for trial in 0..4 {
        let x: Vec<f64> = (0..n).map(|_| rng.random_range(-0.8..0.8)).collect();
        let mut grad = vec![0.0; n];
        let value = barrier.add_loss_and_gradient(&model, &spec, &x, &mut grad);
        assert!(value.is_finite() && value > 0.0);
        let mut scratch = vec![0.0; n];
        let h = 1e-7;
        for i in 0..n {
            if grad[i] == 0.0 {
                continue; // velocities and accelerations do not enter the barrier
            }
            let mut xp = x.clone();
            let mut xm = x.clone();
            xp[i] += h;
            xm[i] -= h;
            let fd = (barrier.add_loss_and_gradient(&model, &spec, &xp, &mut scratch)
                - barrier.add_loss_and_gradient(&model, &spec, &xm, &mut scratch))
                / (2.0 * h);
            let err = (fd - grad[i]).abs() / grad[i].abs().max(1e-3 * value);
            assert!(err < 1e-4, "trial {trial} x[{i}]: fd {fd} vs {}", grad[i]);
        }
        // Only positions carry a gradient.
        for t in 0..spec.steps {
            for j in 0..7 {
                assert_eq!(grad[spec.v(t, j)], 0.0);
                assert_eq!(grad[spec.a(t, j)], 0.0);
            }
        }
    }
    // Moving the arm away from an obstacle lowers the barrier.
    let far = planner::task::ObstacleBarrier::new(&model, vec![([3.0, 3.0, 3.0], [0.15; 3])]);
    let mut far = far.unwrap();
    let x = vec![0.0; n];
    let mut g = vec![0.0; n];
    assert!(far.add_loss_and_gradient(&model, &spec, &x, &mut g) < 1e-50);
}
