//! The trajectory QP: clarabel's solution against a dense KKT solve, the condensed
//! active-set solver against clarabel, the implicit-differentiation gradients against
//! central finite differences (with active acceleration bounds and joint limits), plans
//! from states beyond the limits, and bad input refused. Each test runs on the reference
//! problem without joint limits and on one with narrow ones ([`limited`]), from states
//! partly beyond them, so that the limits bind often.

use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use trajectory_qp::condensed::{CondensedQp, Constraint};
use trajectory_qp::qp::{ClarabelQp, KnotBounds, KnotLimits, QpError, QpSpec};

/// The reference problem with narrow joint limits (|q| <= 0.6 rad, |v| <= 0.4 rad/s), which
/// [`instance`]'s states (|q0| < 0.8, |v0| < 0.8) partly start beyond.
fn limited() -> QpSpec {
    QpSpec {
        knot_limits: Some(KnotLimits {
            q_min: vec![-0.6; 7],
            q_max: vec![0.6; 7],
            v_max: vec![0.4; 7],
        }),
        ..QpSpec::default()
    }
}

fn specs() -> [(&'static str, QpSpec); 2] {
    [("reference", QpSpec::default()), ("limited", limited())]
}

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
        q0: (0..nq).map(|_| rng.random_range(-0.8..0.8)).collect(),
        v0: (0..nq).map(|_| rng.random_range(-0.8..0.8)).collect(),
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

/// The rows of `active` that are independent of the QP's equalities and of the rows kept
/// before them (a knot-1 limit met with the acceleration bound it implies, at a degenerate
/// vertex, is one constraint written twice).
fn independent_rows(spec: &QpSpec, active: &[(usize, f64)]) -> Vec<(usize, f64)> {
    let n = spec.vars();
    let e = spec.equalities();
    let mut rows: Vec<Vec<f64>> = vec![vec![0.0; n]; e];
    for (r, c, v) in spec.constraint_triplets() {
        if r < e {
            rows[r][c] += v;
        }
    }
    let rank = |rows: &[Vec<f64>]| {
        let m = DMatrix::from_fn(rows.len(), n, |r, c| rows[r][c]);
        m.svd(false, false)
            .singular_values
            .iter()
            .filter(|s| **s > 1e-9)
            .count()
    };
    let mut kept = Vec::new();
    for &(var, value) in active {
        let mut row = vec![0.0; n];
        row[var] = 1.0;
        rows.push(row);
        if rank(&rows) == rows.len() {
            kept.push((var, value));
        } else {
            rows.pop();
        }
    }
    kept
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

/// The variable each inequality row of the full-space QP bounds, and the value it holds
/// the variable at when active (every row bounds one variable).
fn inequality_row(spec: &QpSpec, b: &[f64], row: usize) -> (usize, f64) {
    let (nq, m) = (spec.joints, spec.steps);
    let block = nq * m;
    let value = b[spec.equalities() + row];
    let (kind, i) = (row / block, row % block);
    let (t, j) = (i / nq, i % nq);
    match kind {
        0 => (spec.a(t, j), value),
        1 => (spec.a(t, j), -value),
        2 => (spec.q(t + 1, j), value),
        3 => (spec.q(t + 1, j), -value),
        4 => (spec.v(t + 1, j), value),
        _ => (spec.v(t + 1, j), -value),
    }
}

/// Joint j's knot bounds at knots 1..=steps for the instance's state.
fn knot_bounds(spec: &QpSpec, inst: &Instance, j: usize) -> Vec<KnotBounds> {
    let mut out = vec![KnotBounds::default(); spec.steps];
    spec.knot_bounds(j, inst.q0[j], inst.v0[j], &mut out);
    out
}

/// Every bound and the exact dynamics hold in `x`.
fn assert_feasible(spec: &QpSpec, inst: &Instance, x: &[f64], what: &str) {
    let dt = spec.dt;
    for j in 0..spec.joints {
        let bounds = knot_bounds(spec, inst, j);
        assert!((x[spec.q(0, j)] - inst.q0[j]).abs() < 1e-9, "{what}");
        assert!((x[spec.v(0, j)] - inst.v0[j]).abs() < 1e-9, "{what}");
        for t in 0..spec.steps {
            let a = x[spec.a(t, j)];
            assert!(a.abs() <= spec.a_max[j] + 1e-7, "{what}: a[{t}][{j}] = {a}");
            let v_next = x[spec.v(t, j)] + a * dt;
            assert!((x[spec.v(t + 1, j)] - v_next).abs() < 1e-9, "{what}");
            let q_next = x[spec.q(t, j)] + x[spec.v(t, j)] * dt + 0.5 * a * dt * dt;
            assert!((x[spec.q(t + 1, j)] - q_next).abs() < 1e-9, "{what}");
            let k = bounds[t];
            let (q, v) = (x[spec.q(t + 1, j)], x[spec.v(t + 1, j)]);
            assert!(
                q >= k.q_lo - 1e-7 && q <= k.q_hi + 1e-7,
                "{what}: q {q} {k:?}"
            );
            assert!(v.abs() <= k.v_hi + 1e-7, "{what}: v {v} {k:?}");
        }
    }
}

#[test]
fn clarabel_agrees_with_a_dense_kkt_solve() {
    assert_eq!(QpSpec::default().vars(), 119);
    for (name, spec) in specs() {
        let mut qp = ClarabelQp::new(spec.clone()).unwrap();
        let mut rng = StdRng::seed_from_u64(1);
        let mut active_seen = 0;
        let mut b = vec![0.0; spec.equalities() + spec.inequalities()];
        for trial in 0..20 {
            let inst = instance(&spec, &mut rng, if trial % 2 == 0 { 0.3 } else { 5.0 });
            let sol = qp.solve(&inst.q0, &inst.v0, &inst.w, &inst.x_nom).unwrap();
            spec.constraint_rhs(&inst.q0, &inst.v0, &mut b);
            // Rows whose multiplier is clearly positive, or that the solution meets, are
            // active (a row met with a multiplier near 0 changes nothing when held).
            let active: Vec<(usize, f64)> = (0..spec.inequalities())
                .map(|r| (r, inequality_row(&spec, &b, r)))
                .filter(|&(r, (var, value))| {
                    sol.inequality_duals[r] > 1e-6 || (sol.x[var] - value).abs() < 1e-8
                })
                .map(|(_, row)| row)
                .collect();
            active_seen += active.len();
            let reference = dense_kkt(&spec, &inst, &independent_rows(&spec, &active));
            let err = max_abs_diff(&sol.x, &reference);
            assert!(
                err < 1e-7,
                "{name} trial {trial}: clarabel vs KKT differ by {err}"
            );
            assert_feasible(&spec, &inst, &sol.x, name);
        }
        assert!(
            active_seen > 20,
            "{name}: the instances exercised active bounds ({active_seen})"
        );
    }
}

#[test]
fn the_condensed_solver_agrees_with_clarabel() {
    for (name, spec) in specs() {
        let mut qp = ClarabelQp::new(spec.clone()).unwrap();
        let condensed = CondensedQp::new(spec.clone()).unwrap();
        let mut rng = StdRng::seed_from_u64(2);
        let (mut accelerations, mut limits) = (0, 0);
        for trial in 0..200 {
            let inst = instance(&spec, &mut rng, if trial % 2 == 0 { 0.3 } else { 8.0 });
            let a = qp.solve(&inst.q0, &inst.v0, &inst.w, &inst.x_nom).unwrap();
            let b = condensed
                .solve(&inst.q0, &inst.v0, &inst.w, &inst.x_nom)
                .unwrap();
            for active in &b.active {
                match active.constraint {
                    Constraint::Acceleration { .. } => accelerations += 1,
                    _ => limits += 1,
                }
                assert!(active.multiplier >= 0.0, "{name}: {active:?}");
            }
            let err = max_abs_diff(&a.x, &b.x);
            assert!(
                err < 1e-6,
                "{name} trial {trial}: condensed vs clarabel differ by {err}"
            );
            assert_feasible(&spec, &inst, &b.x, name);
        }
        assert!(
            accelerations > 100,
            "{name}: {accelerations} active acceleration bounds"
        );
        if spec.knot_limits.is_some() {
            assert!(limits > 100, "{name}: {limits} active joint limits");
        }
    }
}

#[test]
fn a_plan_is_found_from_any_state_and_keeps_the_limits_where_braking_can() {
    let spec = limited();
    let limits = spec.knot_limits.clone().unwrap();
    let condensed = CondensedQp::new(spec.clone()).unwrap();
    let mut ws = condensed.workspace();
    let mut rng = StdRng::seed_from_u64(4);
    let (mut beyond, mut kept) = (0, 0);
    for trial in 0..2000 {
        let mut inst = instance(&spec, &mut rng, if trial % 2 == 0 { 0.5 } else { 10.0 });
        // States far beyond the limits too: 3x the position range, 5x the speed.
        if trial % 4 == 3 {
            for j in 0..spec.joints {
                inst.q0[j] = rng.random_range(-1.8..1.8);
                inst.v0[j] = rng.random_range(-2.0..2.0);
            }
        }
        condensed
            .solve_in(&mut ws, &inst.q0, &inst.v0, &inst.w, &inst.x_nom)
            .unwrap_or_else(|e| panic!("trial {trial}: no plan: {e}"));
        let x = &ws.solution.x;
        assert_feasible(&spec, &inst, x, "beyond");
        for j in 0..spec.joints {
            // Braking from this state stays inside the limits: so must the plan.
            let bounds = knot_bounds(&spec, &inst, j);
            let braking_inside = bounds.iter().all(|k| {
                k.q_lo == limits.q_min[j] && k.q_hi == limits.q_max[j] && k.v_hi == limits.v_max[j]
            });
            let inside = (1..=spec.steps).all(|t| {
                let (q, v) = (x[spec.q(t, j)], x[spec.v(t, j)]);
                q >= limits.q_min[j] - 1e-7
                    && q <= limits.q_max[j] + 1e-7
                    && v.abs() <= limits.v_max[j] + 1e-7
            });
            if braking_inside {
                assert!(
                    inside,
                    "trial {trial} joint {j}: left the limits though braking would not"
                );
                kept += 1;
            } else {
                beyond += 1;
            }
        }
    }
    assert!(
        beyond > 2000 && kept > 2000,
        "{beyond} joints beyond, {kept} kept"
    );
}

/// The constraints `x` meets with equality (to 1e-9), by joint, kind, knot and side: the
/// finite differences are valid while this set stays the same. (Not the solver's working
/// set: at a degenerate vertex two equivalent working sets describe the same solution.)
fn tight(spec: &QpSpec, inst: &Instance, x: &[f64]) -> Vec<(usize, char, usize, bool)> {
    let mut out = Vec::new();
    for j in 0..spec.joints {
        let bounds = knot_bounds(spec, inst, j);
        for t in 0..spec.steps {
            let (a, u) = (x[spec.a(t, j)], spec.a_max[j]);
            let k = bounds[t];
            let (q, v) = (x[spec.q(t + 1, j)], x[spec.v(t + 1, j)]);
            for (kind, value, lo, hi) in [
                ('a', a, -u, u),
                ('q', q, k.q_lo, k.q_hi),
                ('v', v, -k.v_hi, k.v_hi),
            ] {
                if (value - hi).abs() < 1e-9 {
                    out.push((j, kind, t, true));
                }
                if (value - lo).abs() < 1e-9 {
                    out.push((j, kind, t, false));
                }
            }
        }
    }
    out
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
fn gradients_match_central_finite_differences_with_active_constraints() {
    for (name, spec) in specs() {
        gradients_match_finite_differences(name, spec);
    }
}

fn gradients_match_finite_differences(name: &str, spec: QpSpec) {
    let qp = CondensedQp::new(spec.clone()).unwrap();
    let mut rng = StdRng::seed_from_u64(3);
    let n = spec.vars();
    let (mut with_active, mut with_limits) = (0, 0);
    for trial in 0..12 {
        let inst = instance(&spec, &mut rng, if trial % 3 == 0 { 0.3 } else { 6.0 });
        let target: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let sol = qp.solve(&inst.q0, &inst.v0, &inst.w, &inst.x_nom).unwrap();
        if !sol.active.is_empty() {
            with_active += 1;
        }
        if sol
            .active
            .iter()
            .any(|a| !matches!(a.constraint, Constraint::Acceleration { .. }))
        {
            with_limits += 1;
        }
        let binding = tight(&spec, &inst, &sol.x);
        let (_, g) = loss(&sol.x, &target);
        let grad = qp.backward(&inst.w, &inst.x_nom, &sol, &g);
        let h = 1e-6;
        let at = |w: &[f64], x_nom: &[f64]| {
            let s = qp.solve(&inst.q0, &inst.v0, w, x_nom).unwrap();
            assert_eq!(
                tight(&spec, &inst, &s.x),
                binding,
                "the step changed the active set"
            );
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
                "{name} trial {trial} dL/dw[{i}]: fd {fd} vs {}",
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
                "{name} trial {trial} dL/dx_nom[{i}]: fd {fd} vs {}",
                grad.x_nom[i]
            );
        }
    }
    assert!(
        with_active >= 6,
        "{name}: {with_active} trials with active bounds"
    );
    if spec.knot_limits.is_some() {
        assert!(
            with_limits >= 6,
            "{name}: {with_limits} trials with active limits"
        );
    }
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
    let mut bad = limited();
    bad.knot_limits.as_mut().unwrap().q_max[2] = -1.0;
    let err = CondensedQp::new(bad).err().unwrap();
    assert!(err.to_string().contains("joint 2"), "{err}");
    let mut bad = limited();
    bad.knot_limits.as_mut().unwrap().v_max.pop();
    assert!(matches!(ClarabelQp::new(bad), Err(QpError::BadSpec(_))));
    // The solver keeps working after refused input.
    assert!(qp.solve(&zeros, &zeros, &w, &x).is_ok());
}
