//! The trajectory QP: clarabel's solution against a dense KKT solve, the condensed
//! active-set solver against clarabel, the implicit-differentiation gradients against
//! central finite differences (with active acceleration bounds), and bad input refused.

use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use trajectory_qp::condensed::{Bound, CondensedQp};
use trajectory_qp::qp::{ClarabelQp, QpError, QpSpec};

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
    assert!(matches!(
        qp.solve(&nan, &zeros, &w, &x).unwrap_err(),
        QpError::NotFinite { what: "q0" }
    ));
    assert!(matches!(
        condensed.solve(&zeros, &zeros, &w[..10], &x).unwrap_err(),
        QpError::WrongLength {
            what: "w",
            expected: 119,
            found: 10
        }
    ));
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
