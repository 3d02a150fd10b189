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
use trajectory_qp::qp::{
    BrakingReference, ClarabelQp, CoupledRows, KnotBounds, KnotLimits, QpError, QpSpec,
};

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

/// The full-space problem's rows for a state: equalities `E x = e` (the first
/// `spec.equalities()` rows) and inequalities `A x <= b` (the rest), dense.
struct Rows {
    matrix: DMatrix<f64>,
    b: Vec<f64>,
    equalities: usize,
}

impl Rows {
    fn of(spec: &QpSpec, inst: &Instance, coupled: Option<&CoupledRows>) -> Self {
        let (triplets, b) = spec.constraints(&inst.q0, &inst.v0, coupled);
        let mut matrix = DMatrix::zeros(b.len(), spec.vars());
        for (r, c, v) in triplets {
            matrix[(r, c)] += v;
        }
        Self {
            matrix,
            b,
            equalities: spec.equalities(),
        }
    }

    fn value(&self, r: usize, x: &[f64]) -> f64 {
        (0..x.len()).map(|c| self.matrix[(r, c)] * x[c]).sum()
    }

    /// The inequality rows (full-problem indices) `x` meets with equality to `tol`.
    fn tight(&self, x: &[f64], tol: f64) -> Vec<usize> {
        (self.equalities..self.b.len())
            .filter(|&r| (self.value(r, x) - self.b[r]).abs() < tol)
            .collect()
    }

    /// The rows of `active` that are independent of the equalities and of the rows kept
    /// before them (a knot-1 limit met with the acceleration bound it implies, at a
    /// degenerate vertex, is one constraint written twice).
    fn independent(&self, active: &[usize]) -> Vec<usize> {
        let n = self.matrix.ncols();
        let mut rows: Vec<usize> = (0..self.equalities).collect();
        let rank = |rows: &[usize]| {
            let m = DMatrix::from_fn(rows.len(), n, |r, c| self.matrix[(rows[r], c)]);
            m.svd(false, false)
                .singular_values
                .iter()
                .filter(|s| **s > 1e-9)
                .count()
        };
        let mut kept = Vec::new();
        for &r in active {
            rows.push(r);
            if rank(&rows) == rows.len() {
                kept.push(r);
            } else {
                rows.pop();
            }
        }
        kept
    }
}

/// The QP's KKT system with the given inequality rows held as equalities, solved densely.
fn dense_kkt(spec: &QpSpec, inst: &Instance, rows: &Rows, active: &[usize]) -> Vec<f64> {
    let n = spec.vars();
    let mut diag = vec![0.0; n];
    let mut linear = vec![0.0; n];
    spec.cost(&inst.w, &inst.x_nom, &mut diag, &mut linear);
    let held: Vec<usize> = (0..rows.equalities).chain(active.iter().copied()).collect();
    let size = n + held.len();
    let mut k = DMatrix::zeros(size, size);
    let mut rhs = DVector::zeros(size);
    for i in 0..n {
        k[(i, i)] = diag[i];
        rhs[i] = -linear[i];
    }
    for (h, &r) in held.iter().enumerate() {
        for c in 0..n {
            k[(n + h, c)] = rows.matrix[(r, c)];
            k[(c, n + h)] = rows.matrix[(r, c)];
        }
        rhs[n + h] = rows.b[r];
    }
    let solution = k.lu().solve(&rhs).expect("the KKT matrix is regular");
    solution.as_slice()[..n].to_vec()
}

/// Joint j's knot bounds at knots 1..=steps for the instance's state.
fn knot_bounds(spec: &QpSpec, inst: &Instance, j: usize) -> Vec<KnotBounds> {
    let mut reference = BrakingReference::new(spec);
    spec.braking_reference(&inst.q0, &inst.v0, &mut reference);
    let mut out = vec![KnotBounds::default(); spec.steps];
    spec.knot_bounds(j, &reference, &mut out);
    out
}

/// Every row (the exact dynamics, the bounds, the stop rows, the coupled rows) holds in
/// `x`.
fn assert_feasible(spec: &QpSpec, inst: &Instance, rows: &Rows, x: &[f64], what: &str) {
    for r in 0..rows.b.len() {
        let (value, b) = (rows.value(r, x), rows.b[r]);
        if r < rows.equalities {
            assert!(
                (value - b).abs() < 1e-9,
                "{what}: equality {r}: {value} vs {b}"
            );
        } else {
            assert!(value <= b + 1e-7, "{what}: row {r}: {value} > {b}");
        }
    }
    for j in 0..spec.joints {
        assert!((x[spec.q(0, j)] - inst.q0[j]).abs() < 1e-9, "{what}");
        assert!((x[spec.v(0, j)] - inst.v0[j]).abs() < 1e-9, "{what}");
    }
}

#[test]
fn clarabel_agrees_with_a_dense_kkt_solve() {
    assert_eq!(QpSpec::default().vars(), 119);
    for (name, spec) in specs() {
        let mut qp = ClarabelQp::new(spec.clone()).unwrap();
        let mut rng = StdRng::seed_from_u64(1);
        let mut active_seen = 0;
        for trial in 0..20 {
            let inst = instance(&spec, &mut rng, if trial % 2 == 0 { 0.3 } else { 5.0 });
            let sol = qp.solve(&inst.q0, &inst.v0, &inst.w, &inst.x_nom).unwrap();
            let rows = Rows::of(&spec, &inst, None);
            // Rows whose multiplier is clearly positive, or that the solution meets, are
            // active (a row met with a multiplier near 0 changes nothing when held).
            let e = rows.equalities;
            let active: Vec<usize> = (e..rows.b.len())
                .filter(|&r| {
                    sol.inequality_duals[r - e] > 1e-6
                        || (rows.value(r, &sol.x) - rows.b[r]).abs() < 1e-8
                })
                .collect();
            active_seen += active.len();
            let reference = dense_kkt(&spec, &inst, &rows, &rows.independent(&active));
            let err = max_abs_diff(&sol.x, &reference);
            assert!(
                err < 1e-7,
                "{name} trial {trial}: clarabel vs KKT differ by {err}"
            );
            assert_feasible(&spec, &inst, &rows, &sol.x, name);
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
            assert_feasible(&spec, &inst, &Rows::of(&spec, &inst, None), &b.x, name);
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
        assert_feasible(&spec, &inst, &Rows::of(&spec, &inst, None), x, "beyond");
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
        // The rows the solution meets with equality: the finite differences are valid
        // while this set stays the same. (Not the solver's working set: at a degenerate
        // vertex two equivalent working sets describe the same solution.)
        let rows = Rows::of(&spec, &inst, None);
        let binding = rows.tight(&sol.x, 1e-9);
        let (_, g) = loss(&sol.x, &target);
        let grad = qp.backward(&inst.w, &inst.x_nom, &sol, &g);
        let h = 1e-6;
        let at = |w: &[f64], x_nom: &[f64]| {
            let s = qp.solve(&inst.q0, &inst.v0, w, x_nom).unwrap();
            assert_eq!(
                rows.tight(&s.x, 1e-9),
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

/// The braking reference stops every joint together along the line it was moving on: the
/// velocities stay proportional to v0, and the tightest joint brakes at its bound.
#[test]
fn the_braking_reference_stops_along_one_path() {
    let spec = limited();
    let (nq, m) = (spec.joints, spec.steps);
    let mut rng = StdRng::seed_from_u64(7);
    let mut reference = BrakingReference::new(&spec);
    for _ in 0..100 {
        let inst = instance(&spec, &mut rng, 1.0);
        spec.braking_reference(&inst.q0, &inst.v0, &mut reference);
        let speed = (0..nq)
            .map(|j| inst.v0[j].abs() / spec.a_max[j])
            .fold(0.0, f64::max);
        for t in 0..=m {
            let ratio = reference.v[t * nq] / inst.v0[0];
            for j in 0..nq {
                let v = reference.v[t * nq + j];
                assert!((v - ratio * inst.v0[j]).abs() < 1e-12, "knot {t} joint {j}");
                // Along the line q0 + s v0.
                let dq = reference.q[t * nq + j] - inst.q0[j];
                let s = (reference.q[t * nq] - inst.q0[0]) / inst.v0[0];
                assert!((dq - s * inst.v0[j]).abs() < 1e-12, "knot {t} joint {j}");
            }
            if t < m {
                let limiting = (0..nq)
                    .map(|j| (reference.a[t * nq + j] / spec.a_max[j]).abs())
                    .fold(0.0, f64::max);
                let stops = reference.v[(t + 1) * nq..(t + 2) * nq]
                    .iter()
                    .all(|v| v.abs() < 1e-12);
                assert!(
                    (limiting - 1.0).abs() < 1e-12 || stops,
                    "interval {t}: the tightest joint uses {limiting} of its bound"
                );
            }
        }
        // Stopped at the time the slowest joint needs (rounded up to whole intervals).
        let intervals = (speed / spec.dt - 1e-9).ceil() as usize;
        if intervals < m {
            assert!(
                reference.v[(intervals + 1) * nq..]
                    .iter()
                    .all(|v| v.abs() < 1e-12)
            );
        }
    }
}

/// Random coupled rows that the per-joint solution breaks and the braking reference
/// meets (so they bind and the problem stays feasible): `count` rows through points
/// between the two.
fn binding_rows(
    spec: &QpSpec,
    inst: &Instance,
    rng: &mut StdRng,
    count: usize,
    capacity: usize,
) -> CoupledRows {
    let (nq, m) = (spec.joints, spec.steps);
    let per_joint = CondensedQp::new(spec.clone())
        .unwrap()
        .solve(&inst.q0, &inst.v0, &inst.w, &inst.x_nom)
        .unwrap()
        .a;
    let mut reference = BrakingReference::new(spec);
    spec.braking_reference(&inst.q0, &inst.v0, &mut reference);
    let mut rows = CoupledRows::new(spec, capacity);
    for _ in 0..count {
        let (c, lower) = rows.push().unwrap();
        for k in 0..nq * m {
            c[k] = reference.a[k] - per_joint[k] + rng.random_range(-0.3..0.3);
        }
        let at = |a: &[f64]| c.iter().zip(a).map(|(x, y)| x * y).sum::<f64>();
        let (brake, free) = (at(&reference.a), at(&per_joint));
        let fraction = rng.random_range(0.2..0.8);
        *lower = free + fraction * (brake - free);
    }
    rows
}

#[test]
fn the_coupled_solver_agrees_with_clarabel() {
    for (name, spec) in specs() {
        let mut qp = ClarabelQp::new(spec.clone()).unwrap();
        let condensed = CondensedQp::new(spec.clone()).unwrap();
        let mut ws = condensed.workspace_with_rows(8);
        let mut rng = StdRng::seed_from_u64(12);
        let (mut coupled_active, mut solved_coupled) = (0, 0);
        for trial in 0..150 {
            let inst = instance(&spec, &mut rng, if trial % 2 == 0 { 0.5 } else { 8.0 });
            let mut rows = binding_rows(&spec, &inst, &mut rng, 1 + trial % 4, 8);
            if trial % 3 == 0 {
                rows.trust_region = Some(0.05);
            }
            let a = qp
                .solve_with_rows(&inst.q0, &inst.v0, &inst.w, &inst.x_nom, Some(&rows))
                .unwrap();
            condensed
                .solve_coupled_in(
                    &mut ws,
                    &inst.q0,
                    &inst.v0,
                    &inst.w,
                    &inst.x_nom,
                    Some(&rows),
                )
                .unwrap();
            let b = &ws.solution;
            assert!(!b.fallback, "{name} trial {trial}: fell back to braking");
            if b.coupled {
                solved_coupled += 1;
            }
            coupled_active += b
                .active
                .iter()
                .filter(|c| matches!(c.constraint, Constraint::Coupled { .. }))
                .count();
            for active in &b.active {
                assert!(active.multiplier >= 0.0, "{name}: {active:?}");
            }
            // Clarabel gets the trust region as the narrowed knot bounds are not among its
            // rows: compare only without one, and check the trust region itself.
            if rows.trust_region.is_none() || !b.coupled {
                let err = max_abs_diff(&a.x, &b.x);
                assert!(
                    err < 1e-6,
                    "{name} trial {trial}: coupled vs clarabel differ by {err}"
                );
            } else {
                let mut reference = BrakingReference::new(&spec);
                spec.braking_reference(&inst.q0, &inst.v0, &mut reference);
                for t in 1..=spec.steps {
                    for j in 0..spec.joints {
                        let d = b.x[spec.q(t, j)] - reference.q[t * spec.joints + j];
                        assert!(d.abs() <= 0.05 + 1e-7, "{name}: trust region: {d}");
                    }
                }
            }
            assert_feasible(
                &spec,
                &inst,
                &Rows::of(&spec, &inst, Some(&rows)),
                &b.x,
                name,
            );
        }
        assert!(
            solved_coupled > 140,
            "{name}: {solved_coupled} coupled solves"
        );
        assert!(
            coupled_active > 100,
            "{name}: {coupled_active} active coupled rows"
        );
    }
}

/// Its KKT residuals: stationarity with the reported multipliers, and complementarity.
#[test]
fn the_coupled_solution_meets_its_kkt_conditions() {
    let spec = limited();
    let condensed = CondensedQp::new(spec.clone()).unwrap();
    let mut rng = StdRng::seed_from_u64(13);
    for trial in 0..50 {
        let inst = instance(&spec, &mut rng, 6.0);
        let rows = binding_rows(&spec, &inst, &mut rng, 3, 3);
        let mut ws = condensed.workspace_with_rows(3);
        condensed
            .solve_coupled_in(
                &mut ws,
                &inst.q0,
                &inst.v0,
                &inst.w,
                &inst.x_nom,
                Some(&rows),
            )
            .unwrap();
        // Stationarity with the reported (non-negative) multipliers, primal feasibility,
        // active rows held (complementarity), and the objective clarabel's.
        let residual = ws.coupled_stationarity().expect("a coupled solve");
        assert!(
            residual < 1e-8,
            "trial {trial}: stationarity residual {residual}"
        );
        let sol = ws.solution.clone();
        assert!(sol.active.iter().all(|a| a.multiplier >= 0.0));
        assert_feasible(
            &spec,
            &inst,
            &Rows::of(&spec, &inst, Some(&rows)),
            &sol.x,
            "kkt",
        );
        let mut clarabel = ClarabelQp::new(spec.clone()).unwrap();
        let reference = clarabel
            .solve_with_rows(&inst.q0, &inst.v0, &inst.w, &inst.x_nom, Some(&rows))
            .unwrap();
        let n = spec.vars();
        let (mut diag, mut linear) = (vec![0.0; n], vec![0.0; n]);
        spec.cost(&inst.w, &inst.x_nom, &mut diag, &mut linear);
        let objective = |x: &[f64]| {
            (0..n)
                .map(|i| 0.5 * diag[i] * x[i] * x[i] + linear[i] * x[i])
                .sum::<f64>()
        };
        let (ours, theirs) = (objective(&sol.x), objective(&reference.x));
        assert!(
            (ours - theirs).abs() <= 1e-7 * (1.0 + theirs.abs()),
            "trial {trial}: objective {ours} vs clarabel {theirs}"
        );
        for active in &sol.active {
            if let Constraint::Coupled { row } = active.constraint {
                let (c, lower) = rows.row(row);
                let value: f64 = c.iter().zip(&sol.a).map(|(x, y)| x * y).sum();
                assert!(
                    (value - lower).abs() < 1e-7,
                    "trial {trial}: row {row} not held"
                );
            }
        }
    }
}

#[test]
fn gradients_through_coupled_rows_match_finite_differences() {
    let spec = limited();
    let qp = CondensedQp::new(spec.clone()).unwrap();
    let mut rng = StdRng::seed_from_u64(14);
    let n = spec.vars();
    let mut checked = 0;
    for trial in 0..40 {
        let inst = instance(&spec, &mut rng, if trial % 2 == 0 { 0.3 } else { 4.0 });
        let rows = binding_rows(&spec, &inst, &mut rng, 2, 2);
        let target: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let sol = qp
            .solve_coupled(&inst.q0, &inst.v0, &inst.w, &inst.x_nom, &rows)
            .unwrap();
        if !sol
            .active
            .iter()
            .any(|a| matches!(a.constraint, Constraint::Coupled { .. }))
        {
            continue;
        }
        let full = Rows::of(&spec, &inst, Some(&rows));
        let binding = full.tight(&sol.x, 1e-9);
        let (_, g) = loss(&sol.x, &target);
        let grad = qp.backward_coupled(&inst.w, &inst.x_nom, &sol, Some(&rows), &g);
        let h = 1e-6;
        let at = |w: &[f64], x_nom: &[f64]| {
            let s = qp
                .solve_coupled(&inst.q0, &inst.v0, w, x_nom, &rows)
                .unwrap();
            (full.tight(&s.x, 1e-9) == binding).then(|| loss(&s.x, &target).0)
        };
        let scale = grad
            .w
            .iter()
            .chain(&grad.x_nom)
            .map(|g| g.abs())
            .fold(0.0, f64::max)
            .max(1e-3);
        let mut stable = true;
        for i in (0..n).step_by(5) {
            let mut wp = inst.w.clone();
            let mut wm = inst.w.clone();
            wp[i] += h;
            wm[i] -= h;
            let mut xp = inst.x_nom.clone();
            let mut xm = inst.x_nom.clone();
            xp[i] += h;
            xm[i] -= h;
            let (Some(a), Some(b), Some(c), Some(d)) = (
                at(&wp, &inst.x_nom),
                at(&wm, &inst.x_nom),
                at(&inst.w, &xp),
                at(&inst.w, &xm),
            ) else {
                // The step changed the active set (a row met with a zero multiplier).
                stable = false;
                break;
            };
            let fd = (a - b) / (2.0 * h);
            assert!(
                (fd - grad.w[i]).abs() / scale < 1e-4,
                "trial {trial} dL/dw[{i}]: fd {fd} vs {}",
                grad.w[i]
            );
            let fd = (c - d) / (2.0 * h);
            assert!(
                (fd - grad.x_nom[i]).abs() / scale < 1e-4,
                "trial {trial} dL/dx_nom[{i}]: fd {fd} vs {}",
                grad.x_nom[i]
            );
        }
        if stable {
            checked += 1;
        }
    }
    assert!(
        checked >= 15,
        "{checked} trials checked with active coupled rows"
    );
}

/// A coupled QP that does not settle within its iterations plans the braking reference,
/// and says so; rows the braking reference breaks are refused.
#[test]
fn the_coupled_solver_falls_back_to_braking_and_refuses_rows_braking_breaks() {
    let spec = limited();
    let qp = CondensedQp::new(spec.clone())
        .unwrap()
        .with_coupled_iterations(1);
    let mut rng = StdRng::seed_from_u64(15);
    let mut fallbacks = 0;
    for _ in 0..20 {
        let inst = instance(&spec, &mut rng, 6.0);
        let rows = binding_rows(&spec, &inst, &mut rng, 4, 4);
        let sol = qp
            .solve_coupled(&inst.q0, &inst.v0, &inst.w, &inst.x_nom, &rows)
            .unwrap();
        if sol.fallback {
            fallbacks += 1;
            let mut reference = BrakingReference::new(&spec);
            spec.braking_reference(&inst.q0, &inst.v0, &mut reference);
            assert_eq!(sol.a, reference.a);
            let grad = qp.backward_coupled(&inst.w, &inst.x_nom, &sol, Some(&rows), &sol.x);
            assert!(grad.w.iter().chain(&grad.x_nom).all(|g| *g == 0.0));
        }
    }
    assert!(fallbacks >= 15, "{fallbacks} fallbacks in 20");
    // A row braking breaks.
    let inst = instance(&spec, &mut rng, 1.0);
    let mut rows = CoupledRows::new(&spec, 1);
    let mut reference = BrakingReference::new(&spec);
    spec.braking_reference(&inst.q0, &inst.v0, &mut reference);
    let (c, lower) = rows.push().unwrap();
    c[0] = 1.0;
    *lower = reference.a[0] + 0.5;
    let err = CondensedQp::new(spec.clone())
        .unwrap()
        .solve_coupled(&inst.q0, &inst.v0, &inst.w, &inst.x_nom, &rows)
        .unwrap_err();
    assert!(matches!(err, QpError::NotSolved(_)), "{err}");
}

/// The terminal viability row: from states moving fast towards a limit, the last knot
/// keeps `q_n + tau v_n` inside the limits wherever braking does, so the arm can still
/// stop inside them at its acceleration bounds after the horizon.
#[test]
fn the_last_knot_can_stop_inside_the_limits() {
    let spec = limited();
    let limits = spec.knot_limits.clone().unwrap();
    let condensed = CondensedQp::new(spec.clone()).unwrap();
    let mut rng = StdRng::seed_from_u64(16);
    let (nq, m) = (spec.joints, spec.steps);
    let mut checked = 0;
    for _ in 0..500 {
        let mut inst = instance(&spec, &mut rng, 10.0);
        // Heading for the upper limit at up to the velocity limit.
        for j in 0..nq {
            inst.q0[j] = rng.random_range(0.0..0.55);
            inst.v0[j] = rng.random_range(0.0..0.4);
            for t in 0..=m {
                inst.x_nom[spec.q(t, j)] = 5.0;
            }
        }
        let sol = condensed
            .solve(&inst.q0, &inst.v0, &inst.w, &inst.x_nom)
            .unwrap();
        for j in 0..nq {
            let bounds = knot_bounds(&spec, &inst, j);
            let mut reference = BrakingReference::new(&spec);
            spec.braking_reference(&inst.q0, &inst.v0, &mut reference);
            let tau = spec.stop_horizon();
            let stop = spec.stop_bounds(j, m, tau, &reference).unwrap();
            if bounds.iter().any(|k| k.q_hi > limits.q_max[j]) || stop.hi > limits.q_max[j] {
                continue;
            }
            let (q, v) = (sol.x[spec.q(m, j)], sol.x[spec.v(m, j)]);
            let stop = q + v * v.abs() / (2.0 * spec.a_max[j]);
            assert!(stop <= limits.q_max[j] + 1e-7, "joint {j}: stops at {stop}");
            checked += 1;
        }
        // Braking all joints together along one path from the last knot (as the braking
        // reference does) stops inside the limits too.
        let last_q: Vec<f64> = (0..nq).map(|j| sol.x[spec.q(m, j)]).collect();
        let last_v: Vec<f64> = (0..nq).map(|j| sol.x[spec.v(m, j)]).collect();
        let long = QpSpec {
            steps: 200,
            ..spec.clone()
        };
        let mut after = BrakingReference::new(&long);
        long.braking_reference(&last_q, &last_v, &mut after);
        assert!(
            after.v[200 * nq..].iter().all(|v| v.abs() < 1e-9),
            "not stopped"
        );
        for j in 0..nq {
            let bounds = knot_bounds(&spec, &inst, j);
            let mut reference = BrakingReference::new(&spec);
            spec.braking_reference(&inst.q0, &inst.v0, &mut reference);
            let tau = spec.stop_horizon();
            if bounds.iter().any(|k| k.q_hi > limits.q_max[j])
                || spec.stop_bounds(j, m, tau, &reference).unwrap().hi > limits.q_max[j]
            {
                continue;
            }
            let furthest = (0..=200)
                .map(|t| after.q[t * nq + j])
                .fold(f64::NEG_INFINITY, f64::max);
            assert!(
                furthest <= limits.q_max[j] + 1e-7,
                "joint {j}: braking together goes to {furthest}"
            );
        }
    }
    assert!(checked > 2000, "{checked}");
}
