//! The same QP condensed onto the accelerations: the dynamics give `x = S a + T z0` with
//! `z0 = [q0; v0]`, so the QP becomes a QP in `a` alone (nq * steps values),
//! `min 1/2 a'Ha + f'a` subject to the acceleration bounds and, with knot limits, bounds on
//! each knot's `q_t` and `v_t`, which are linear in the same joint's accelerations. H is
//! block diagonal, so the QP splits into one small QP per joint (`steps` variables, `steps`
//! acceleration rows and `2 (steps - 1)` knot rows: knot 1 depends on `a_0` alone, so its
//! limits fold into `a_0`'s bounds), each solved exactly by a primal active-set method from
//! a feasible start (rest if it is feasible, else the fastest braking, which always is),
//! with Bland's rule at degenerate vertices so that it cannot cycle.
//! It agrees with [`crate::qp::ClarabelQp`] (tested to 1e-6) and is exact to rounding,
//! which is what the gradient checks and the data generation need.
//!
//! [`CondensedQp::backward`] differentiates the solution through its KKT conditions
//! (implicit differentiation, OptNet-style, with the active constraints held): from
//! `dL/dx*` to `dL/dw` and `dL/dx_nom`.

use nalgebra::{DMatrix, DVector};

use crate::qp::{KnotBounds, QpError, QpSpec};

/// Which side of a constraint is held (or neither).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bound {
    Free,
    Upper,
    Lower,
}

/// A constraint of one joint's QP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Constraint {
    /// `|a_step| <= a_max`.
    Acceleration { step: usize },
    /// The position limit at knot `knot` (1..=steps).
    Position { knot: usize },
    /// The velocity limit at knot `knot` (1..=steps).
    Velocity { knot: usize },
}

/// A constraint held at a solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActiveConstraint {
    pub joint: usize,
    pub constraint: Constraint,
    /// `Upper` or `Lower`.
    pub side: Bound,
    /// Its multiplier (>= 0), for the constraint row as the solver scales it (unit norm in
    /// the joint's accelerations).
    pub multiplier: f64,
}

/// A solution of the condensed QP.
#[derive(Debug, Clone, PartialEq)]
pub struct CondensedSolution {
    /// The full decision vector (same layout as the full-space QP).
    pub x: Vec<f64>,
    pub a: Vec<f64>,
    /// The constraints held, joint by joint.
    pub active: Vec<ActiveConstraint>,
    pub iterations: usize,
}

impl CondensedSolution {
    /// The active set without multipliers, for comparing solutions.
    pub fn active_set(&self) -> Vec<(usize, Constraint, Bound)> {
        self.active
            .iter()
            .map(|a| (a.joint, a.constraint, a.side))
            .collect()
    }
}

/// Gradients of a loss with respect to the QP's cost parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct CostGradient {
    pub w: Vec<f64>,
    pub x_nom: Vec<f64>,
}

pub struct CondensedQp {
    spec: QpSpec,
    /// x = S a + T z0.
    s: DMatrix<f64>,
    t: DMatrix<f64>,
    /// The entries of x that belong to each joint (its q, v and a at every knot).
    joint_rows: Vec<Vec<usize>>,
}

/// Preallocated buffers of one solver user ([`CondensedQp::workspace`]); the solution of
/// the last [`CondensedQp::solve_in`] is in `solution`.
#[derive(Debug, Clone)]
pub struct CondensedWorkspace {
    pub solution: CondensedSolution,
    diag: Vec<f64>,
    linear: Vec<f64>,
    x0: Vec<f64>,
    knots: Vec<KnotBounds>,
    joint: JointQp,
}

/// One joint's QP over its m accelerations: `min 1/2 a'Ha + f'a`, `lo_r <= c_r'a <= hi_r`
/// for rows r (unit-norm `c_r`: rows 0..m the accelerations, then q_t and v_t of knots
/// 2..=m), with the buffers of its active-set solution.
#[derive(Debug, Clone)]
struct JointQp {
    m: usize,
    h: Vec<f64>,
    f: Vec<f64>,
    rows: Vec<f64>,
    lo: Vec<f64>,
    hi: Vec<f64>,
    /// What each row's bounds came from (row 0 merges a_0's bound and knot 1's limits).
    lo_source: Vec<Constraint>,
    hi_source: Vec<Constraint>,
    a: Vec<f64>,
    side: Vec<Bound>,
    /// The working set (row indices, at most m, linearly independent).
    work: Vec<usize>,
    /// Cholesky factor of H (row-major, lower), L^-1 c for the working rows (column i at
    /// `y[i * m..(i + 1) * m]`), the factor of their Gram matrix, multipliers, targets.
    chol: Vec<f64>,
    y: Vec<f64>,
    gram: Vec<f64>,
    g: Vec<f64>,
    lambda: Vec<f64>,
    target: Vec<f64>,
    step: Vec<f64>,
    probe: Vec<f64>,
    coef: Vec<f64>,
}

impl CondensedQp {
    pub fn new(spec: QpSpec) -> Result<Self, QpError> {
        spec.validate()?;
        let (n, nq) = (spec.vars(), spec.joints);
        let na = nq * spec.steps;
        let mut s = DMatrix::zeros(n, na);
        let mut t = DMatrix::zeros(n, 2 * nq);
        // Roll the dynamics out once per input direction (everything is linear).
        let (dt, steps) = (spec.dt, spec.steps);
        let roll = |z0: &[f64], a: &[f64], out: &mut [f64]| {
            let mut q: Vec<f64> = z0[..nq].to_vec();
            let mut v: Vec<f64> = z0[nq..].to_vec();
            for step in 0..=steps {
                for j in 0..nq {
                    out[spec.q(step, j)] = q[j];
                    out[spec.v(step, j)] = v[j];
                    if step < steps {
                        out[spec.a(step, j)] = a[step * nq + j];
                    }
                }
                if step < steps {
                    for j in 0..nq {
                        let a = a[step * nq + j];
                        q[j] += v[j] * dt + 0.5 * a * dt * dt;
                        v[j] += a * dt;
                    }
                }
            }
        };
        let mut column = vec![0.0; n];
        let zero_z = vec![0.0; 2 * nq];
        for k in 0..na {
            let mut a = vec![0.0; na];
            a[k] = 1.0;
            roll(&zero_z, &a, &mut column);
            s.set_column(k, &DVector::from_column_slice(&column));
        }
        let zero_a = vec![0.0; na];
        for k in 0..2 * nq {
            let mut z = vec![0.0; 2 * nq];
            z[k] = 1.0;
            roll(&z, &zero_a, &mut column);
            t.set_column(k, &DVector::from_column_slice(&column));
        }
        let joint_rows = (0..nq)
            .map(|j| {
                let mut rows: Vec<usize> = (0..=spec.steps)
                    .flat_map(|t| [spec.q(t, j), spec.v(t, j)])
                    .chain((0..spec.steps).map(|t| spec.a(t, j)))
                    .collect();
                rows.sort_unstable();
                rows
            })
            .collect();
        Ok(Self {
            spec,
            s,
            t,
            joint_rows,
        })
    }

    pub fn spec(&self) -> &QpSpec {
        &self.spec
    }

    /// Buffers for [`CondensedQp::solve_in`], sized for this QP once.
    pub fn workspace(&self) -> CondensedWorkspace {
        let spec = &self.spec;
        let (n, m) = (spec.vars(), spec.steps);
        let na = spec.joints * m;
        CondensedWorkspace {
            solution: CondensedSolution {
                x: vec![0.0; n],
                a: vec![0.0; na],
                active: Vec::with_capacity(na),
                iterations: 0,
            },
            diag: vec![0.0; n],
            linear: vec![0.0; n],
            x0: vec![0.0; n],
            knots: vec![KnotBounds::default(); m],
            joint: JointQp::new(m),
        }
    }

    /// Solves the QP for the measured state and the cost (w, x_nom).
    pub fn solve(
        &self,
        q0: &[f64],
        v0: &[f64],
        w: &[f64],
        x_nom: &[f64],
    ) -> Result<CondensedSolution, QpError> {
        let mut ws = self.workspace();
        self.solve_in(&mut ws, q0, v0, w, x_nom)?;
        Ok(ws.solution)
    }

    /// Row `i` of x's dependence on joint j's acceleration k.
    fn s_of(&self, i: usize, j: usize, k: usize) -> f64 {
        self.s[(i, k * self.spec.joints + j)]
    }

    /// [`CondensedQp::solve`] into `ws.solution`, without allocating (the planner's hot
    /// path). The joints do not interact (the dynamics are per joint and the cost is
    /// diagonal), so the QP splits into one small QP per joint over its `steps`
    /// accelerations.
    pub fn solve_in(
        &self,
        ws: &mut CondensedWorkspace,
        q0: &[f64],
        v0: &[f64],
        w: &[f64],
        x_nom: &[f64],
    ) -> Result<(), QpError> {
        let spec = &self.spec;
        let (n, nq, m) = (spec.vars(), spec.joints, spec.steps);
        for (what, values, len) in [
            ("q0", q0, nq),
            ("v0", v0, nq),
            ("w", w, n),
            ("x_nom", x_nom, n),
        ] {
            if values.len() != len {
                return Err(QpError::WrongLength {
                    what,
                    expected: len,
                    found: values.len(),
                });
            }
            if values.iter().any(|v| !v.is_finite()) {
                return Err(QpError::NotFinite { what });
            }
        }
        spec.cost(w, x_nom, &mut ws.diag, &mut ws.linear);
        ws.solution.iterations = 0;
        ws.solution.active.clear();
        for j in 0..nq {
            let rows = &self.joint_rows[j];
            // x0 = T z0 on this joint's rows; H = S' D S and f = S' (D x0 + q) on its
            // accelerations.
            for &i in rows {
                ws.x0[i] = self.t[(i, j)] * q0[j] + self.t[(i, nq + j)] * v0[j];
            }
            let jq = &mut ws.joint;
            for k in 0..m {
                let mut fk = 0.0;
                for &i in rows {
                    fk += self.s_of(i, j, k) * (ws.diag[i] * ws.x0[i] + ws.linear[i]);
                }
                jq.f[k] = fk;
                for l in 0..=k {
                    let mut hkl = 0.0;
                    for &i in rows {
                        hkl += self.s_of(i, j, k) * ws.diag[i] * self.s_of(i, j, l);
                    }
                    jq.h[k * m + l] = hkl;
                    jq.h[l * m + k] = hkl;
                }
            }
            let row_count = self.write_rows(ws, j, q0[j], v0[j]);
            let jq = &mut ws.joint;
            // A feasible start: rest if it is, else the fastest braking (always feasible:
            // the knot bounds were widened to contain it).
            let rest_feasible = (0..row_count).all(|r| jq.lo[r] <= 0.0 && 0.0 <= jq.hi[r]);
            if rest_feasible {
                jq.a.fill(0.0);
            } else {
                spec.braking(j, v0[j], &mut jq.a);
                // (max/min, not clamp: no panic whatever the bounds.)
                jq.a[0] = jq.a[0].max(jq.lo[0]).min(jq.hi[0]);
            }
            ws.solution.iterations += jq.solve(row_count)?;
            for k in 0..m {
                ws.solution.a[k * nq + j] = jq.a[k];
            }
            for (i, &r) in jq.work.iter().enumerate() {
                let side = jq.side[r];
                // (Rows are released below a small negative tolerance: report 0 there.)
                let (constraint, multiplier) = match side {
                    Bound::Upper => (jq.hi_source[r], (-jq.lambda[i]).max(0.0)),
                    _ => (jq.lo_source[r], jq.lambda[i].max(0.0)),
                };
                ws.solution.active.push(ActiveConstraint {
                    joint: j,
                    constraint,
                    side,
                    multiplier,
                });
            }
            for &i in rows {
                let mut xi = ws.x0[i];
                for k in 0..m {
                    xi += self.s_of(i, j, k) * ws.joint.a[k];
                }
                ws.solution.x[i] = xi;
            }
        }
        Ok(())
    }

    /// Writes joint j's constraint rows into `ws.joint` (x0 already set for the joint) and
    /// returns how many there are: the acceleration bounds (a_0's narrowed by knot 1's
    /// limits), then, with knot limits, q_t and v_t of knots 2..=steps.
    fn write_rows(&self, ws: &mut CondensedWorkspace, j: usize, q0: f64, v0: f64) -> usize {
        let spec = &self.spec;
        let m = spec.steps;
        let u = spec.a_max[j];
        let jq = &mut ws.joint;
        jq.rows.fill(0.0);
        for k in 0..m {
            jq.rows[k * m + k] = 1.0;
            jq.lo[k] = -u;
            jq.hi[k] = u;
            jq.lo_source[k] = Constraint::Acceleration { step: k };
            jq.hi_source[k] = Constraint::Acceleration { step: k };
        }
        if spec.knot_limits.is_none() {
            return m;
        }
        spec.knot_bounds(j, q0, v0, &mut ws.knots);
        let jq = &mut ws.joint;
        // Knot 1 depends on a_0 alone: its limits narrow a_0's bounds.
        let k1 = ws.knots[0];
        for (i, lo, hi, source) in [
            (
                spec.q(1, j),
                k1.q_lo,
                k1.q_hi,
                Constraint::Position { knot: 1 },
            ),
            (
                spec.v(1, j),
                -k1.v_hi,
                k1.v_hi,
                Constraint::Velocity { knot: 1 },
            ),
        ] {
            let c = self.s_of(i, j, 0);
            let (lo_a, hi_a) = ((lo - ws.x0[i]) / c, (hi - ws.x0[i]) / c);
            if lo_a > jq.lo[0] {
                jq.lo[0] = lo_a;
                jq.lo_source[0] = source;
            }
            if hi_a < jq.hi[0] {
                jq.hi[0] = hi_a;
                jq.hi_source[0] = source;
            }
        }
        if jq.lo[0] > jq.hi[0] {
            // Only by rounding: the braking acceleration lies within every bound.
            let mid = 0.5 * (jq.lo[0] + jq.hi[0]);
            jq.lo[0] = mid;
            jq.hi[0] = mid;
        }
        let mut r = m;
        for knot in 2..=m {
            let k = ws.knots[knot - 1];
            for (i, lo, hi, source) in [
                (
                    spec.q(knot, j),
                    k.q_lo,
                    k.q_hi,
                    Constraint::Position { knot },
                ),
                (
                    spec.v(knot, j),
                    -k.v_hi,
                    k.v_hi,
                    Constraint::Velocity { knot },
                ),
            ] {
                let norm = (0..m)
                    .map(|l| self.s_of(i, j, l).powi(2))
                    .sum::<f64>()
                    .sqrt();
                for l in 0..m {
                    jq.rows[r * m + l] = self.s_of(i, j, l) / norm;
                }
                jq.lo[r] = (lo - ws.x0[i]) / norm;
                jq.hi[r] = (hi - ws.x0[i]) / norm;
                jq.lo_source[r] = source;
                jq.hi_source[r] = source;
                r += 1;
            }
        }
        r
    }

    /// Joint j's coefficients of `constraint` in its accelerations.
    fn constraint_row(&self, j: usize, constraint: Constraint) -> Vec<f64> {
        let m = self.spec.steps;
        match constraint {
            Constraint::Acceleration { step } => (0..m).map(|k| f64::from(k == step)).collect(),
            Constraint::Position { knot } => (0..m)
                .map(|k| self.s_of(self.spec.q(knot, j), j, k))
                .collect(),
            Constraint::Velocity { knot } => (0..m)
                .map(|k| self.s_of(self.spec.v(knot, j), j, k))
                .collect(),
        }
    }

    /// `dL/dw` and `dL/dx_nom` from `dL/dx` at a solution, by implicit differentiation with
    /// its active constraints held (valid where the solution is differentiable: strictly
    /// complementary, no w exactly at the relu's kink).
    pub fn backward(
        &self,
        w: &[f64],
        x_nom: &[f64],
        solution: &CondensedSolution,
        dl_dx: &[f64],
    ) -> CostGradient {
        let spec = &self.spec;
        let (n, m) = (spec.vars(), spec.steps);
        let mut diag = vec![0.0; n];
        let mut linear = vec![0.0; n];
        spec.cost(w, x_nom, &mut diag, &mut linear);
        // Per joint: d solves [H C'; C 0] [d; nu] = [-S' dL/dx; 0] with C the active
        // constraints' rows; then dL/dx's adjoint in x is S d.
        let mut dx = vec![0.0; n];
        for (j, rows) in self.joint_rows.iter().enumerate() {
            let active: Vec<Vec<f64>> = solution
                .active
                .iter()
                .filter(|a| a.joint == j)
                .map(|a| self.constraint_row(j, a.constraint))
                .collect();
            let size = m + active.len();
            let mut kkt = DMatrix::zeros(size, size);
            let mut rhs = DVector::zeros(size);
            for k in 0..m {
                rhs[k] = -rows
                    .iter()
                    .map(|&i| self.s_of(i, j, k) * dl_dx[i])
                    .sum::<f64>();
                for l in 0..m {
                    kkt[(k, l)] = rows
                        .iter()
                        .map(|&i| self.s_of(i, j, k) * diag[i] * self.s_of(i, j, l))
                        .sum::<f64>();
                }
            }
            for (c, row) in active.iter().enumerate() {
                for k in 0..m {
                    kkt[(m + c, k)] = row[k];
                    kkt[(k, m + c)] = row[k];
                }
            }
            // (A singular KKT matrix, from dependent active rows, still has the one d: the
            // SVD's least-squares solution finds it.)
            let d = kkt
                .clone()
                .lu()
                .solve(&rhs)
                .or_else(|| kkt.svd(true, true).solve(&rhs, 1e-12).ok())
                .unwrap_or_else(|| DVector::zeros(size));
            for &i in rows {
                dx[i] = (0..m).map(|k| self.s_of(i, j, k) * d[k]).sum::<f64>();
            }
        }
        // Adjoint of the primal: dL/dq = d_x, dL/dQ_ii = d_x_i x_i.
        let mut gw = vec![0.0; n];
        let mut gx = vec![0.0; n];
        for i in 0..n {
            let dl_dq = dx[i];
            let dl_dd = dx[i] * solution.x[i] + dl_dq * (-x_nom[i]);
            gw[i] = if w[i] > 0.0 { 0.5 * dl_dd } else { 0.0 };
            gx[i] = -diag[i] * dl_dq;
        }
        CostGradient { w: gw, x_nom: gx }
    }
}

/// Cholesky factor of the n x n matrix `get(r, c)` (symmetric) into `l` (row-major, lower,
/// row stride `stride`); `false` if it is not positive definite.
fn cholesky(n: usize, get: impl Fn(usize, usize) -> f64, l: &mut [f64], stride: usize) -> bool {
    for r in 0..n {
        for c in 0..=r {
            let mut sum = get(r, c);
            for k in 0..c {
                sum -= l[r * stride + k] * l[c * stride + k];
            }
            if c == r {
                if sum <= 0.0 || !sum.is_finite() {
                    return false;
                }
                l[r * stride + r] = sum.sqrt();
            } else {
                l[r * stride + c] = sum / l[c * stride + c];
            }
        }
    }
    true
}

/// `x <- L^-1 x` for the lower factor `l` (row stride `stride`).
fn forward_substitute(n: usize, l: &[f64], stride: usize, x: &mut [f64]) {
    for r in 0..n {
        let mut sum = x[r];
        for k in 0..r {
            sum -= l[r * stride + k] * x[k];
        }
        x[r] = sum / l[r * stride + r];
    }
}

/// `x <- L^-T x` for the lower factor `l` (row stride `stride`).
fn back_substitute(n: usize, l: &[f64], stride: usize, x: &mut [f64]) {
    for r in (0..n).rev() {
        let mut sum = x[r];
        for k in r + 1..n {
            sum -= l[k * stride + r] * x[k];
        }
        x[r] = sum / l[r * stride + r];
    }
}

impl JointQp {
    fn new(m: usize) -> Self {
        let rows = 3 * m - 2;
        Self {
            m,
            h: vec![0.0; m * m],
            f: vec![0.0; m],
            rows: vec![0.0; rows * m],
            lo: vec![0.0; rows],
            hi: vec![0.0; rows],
            lo_source: vec![Constraint::Acceleration { step: 0 }; rows],
            hi_source: vec![Constraint::Acceleration { step: 0 }; rows],
            a: vec![0.0; m],
            side: vec![Bound::Free; rows],
            work: Vec::with_capacity(m),
            chol: vec![0.0; m * m],
            y: vec![0.0; m * m],
            gram: vec![0.0; m * m],
            g: vec![0.0; m],
            lambda: vec![0.0; m],
            target: vec![0.0; m],
            step: vec![0.0; m],
            probe: vec![0.0; m],
            coef: vec![0.0; m],
        }
    }

    fn dot_row(&self, r: usize, x: &[f64]) -> f64 {
        let m = self.m;
        (0..m).map(|k| self.rows[r * m + k] * x[k]).sum()
    }

    /// The minimiser with the working rows held at their sides into `target`, and their
    /// multipliers (`H a + f = sum lambda_i c_i`) into `lambda`, by the range-space method
    /// on the Cholesky factor of H.
    fn solve_on_working_set(&mut self) -> Result<(), QpError> {
        let m = self.m;
        let w = self.work.len();
        self.g.copy_from_slice(&self.f);
        forward_substitute(m, &self.chol, m, &mut self.g);
        for i in 0..w {
            let r = self.work[i];
            let (y, rows) = (
                &mut self.y[i * m..(i + 1) * m],
                &self.rows[r * m..(r + 1) * m],
            );
            y.copy_from_slice(rows);
            forward_substitute(m, &self.chol, m, y);
        }
        for i in 0..w {
            let r = self.work[i];
            let b = if self.side[r] == Bound::Upper {
                self.hi[r]
            } else {
                self.lo[r]
            };
            let yi = &self.y[i * m..(i + 1) * m];
            self.lambda[i] = b + (0..m).map(|k| yi[k] * self.g[k]).sum::<f64>();
        }
        let y = &self.y;
        let gram = |r: usize, c: usize| (0..m).map(|k| y[r * m + k] * y[c * m + k]).sum::<f64>();
        if !cholesky(w, gram, &mut self.gram, m) {
            return Err(QpError::NotSolved(
                "the active constraints became linearly dependent",
            ));
        }
        forward_substitute(w, &self.gram, m, &mut self.lambda);
        back_substitute(w, &self.gram, m, &mut self.lambda);
        for k in 0..m {
            self.target[k] = (0..w)
                .map(|i| self.y[i * m + k] * self.lambda[i])
                .sum::<f64>()
                - self.g[k];
        }
        back_substitute(m, &self.chol, m, &mut self.target);
        Ok(())
    }

    /// Whether row r is linearly independent of the working rows (in H^-1's metric, on the
    /// factors [`JointQp::solve_on_working_set`] left: y_r = L^-1 c_r keeps more than 1e-8
    /// of its length, squared 1e-12, outside the span of the working rows' y: what is
    /// truly dependent here leaves ~1e-16, what is not ~1e-2 or more).
    fn independent_of_working_set(&mut self, r: usize) -> bool {
        let (m, w) = (self.m, self.work.len());
        self.probe.copy_from_slice(&self.rows[r * m..(r + 1) * m]);
        forward_substitute(m, &self.chol, m, &mut self.probe);
        let length = self.probe.iter().map(|x| x * x).sum::<f64>();
        for i in 0..w {
            self.coef[i] = (0..m).map(|k| self.y[i * m + k] * self.probe[k]).sum();
        }
        forward_substitute(w, &self.gram, m, &mut self.coef);
        back_substitute(w, &self.gram, m, &mut self.coef);
        let outside = (0..m)
            .map(|k| {
                let inside = (0..w)
                    .map(|i| self.y[i * m + k] * self.coef[i])
                    .sum::<f64>();
                (self.probe[k] - inside).powi(2)
            })
            .sum::<f64>();
        outside > 1e-12 * length
    }

    /// The primal active-set method over the first `rows` rows, from the feasible point in
    /// `a` with an empty working set; the result stays in `a`, `side` and `work`. Returns
    /// the iterations it took.
    fn solve(&mut self, rows: usize) -> Result<usize, QpError> {
        let m = self.m;
        let h = &self.h;
        if !cholesky(m, |r, c| h[r * m + c], &mut self.chol, m) {
            return Err(QpError::NotSolved(
                "the QP's Hessian is not positive definite",
            ));
        }
        self.side[..rows].fill(Bound::Free);
        self.work.clear();
        let multiplier_tol = -1e-10 * (1.0 + self.f.iter().fold(0.0f64, |s, f| s.max(f.abs())));
        let mut stalled = false;
        for iteration in 1..=10 * (rows + m) + 20 {
            self.solve_on_working_set()?;
            let mut length = 0.0;
            for k in 0..m {
                self.step[k] = self.target[k] - self.a[k];
                length += self.step[k] * self.step[k];
            }
            let length = length.sqrt();
            if self.work.len() == m {
                // A vertex: the working rows fix a; what is left of the step is rounding.
                self.a.copy_from_slice(&self.target);
            } else if length > 1e-10 * (1.0 + self.a.iter().fold(0.0f64, |s, a| s.max(a.abs()))) {
                // (A shorter step is rounding: its direction means nothing, and a row it
                // seemed to block on could be dependent on the working rows.)
                // Step towards the target; stop at the first row on the way.
                let direction_tol = 1e-12 * (1.0 + length);
                let mut alpha = 1.0;
                let mut blocking = None;
                for r in 0..rows {
                    if self.side[r] != Bound::Free {
                        continue;
                    }
                    let cp = self.dot_row(r, &self.step);
                    let ca = self.dot_row(r, &self.a);
                    let (room, side) = if cp > direction_tol {
                        ((self.hi[r] - ca).max(0.0) / cp, Bound::Upper)
                    } else if cp < -direction_tol {
                        ((self.lo[r] - ca).min(0.0) / cp, Bound::Lower)
                    } else {
                        continue;
                    };
                    // A row the working rows already fix cannot block: what it seems to
                    // see of the step is rounding (and adding it would make them dependent).
                    // (Ties go to the lowest row, part of Bland's rule against cycling.)
                    if room < alpha - 1e-15 && self.independent_of_working_set(r) {
                        alpha = room;
                        blocking = Some((r, side));
                    }
                }
                stalled = alpha == 0.0;
                for k in 0..m {
                    self.a[k] += alpha * self.step[k];
                }
                if let Some((r, side)) = blocking {
                    self.side[r] = side;
                    self.work.push(r);
                    continue;
                }
            }
            // At the minimiser on the working set: release the row with the most negative
            // multiplier, if any; after a step of length 0 (a degenerate vertex) the lowest
            // row with a negative one instead (Bland's rule), so the method cannot cycle.
            let mut worst = None;
            let mut worst_value = multiplier_tol;
            for (i, &r) in self.work.iter().enumerate() {
                let mu = if self.side[r] == Bound::Upper {
                    -self.lambda[i]
                } else {
                    self.lambda[i]
                };
                let better = if stalled {
                    mu < multiplier_tol && worst.is_none_or(|w: usize| r < self.work[w])
                } else {
                    mu < worst_value
                };
                if better {
                    worst_value = mu;
                    worst = Some(i);
                }
            }
            match worst {
                Some(i) => {
                    let r = self.work.swap_remove(i);
                    self.side[r] = Bound::Free;
                }
                None => return Ok(iteration),
            }
        }
        Err(QpError::NotSolved("the active-set method did not settle"))
    }
}
