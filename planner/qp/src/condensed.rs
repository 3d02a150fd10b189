//! The same QP condensed onto the accelerations: the dynamics give `x = S a + T z0` with
//! `z0 = [q0; v0]`, so the QP becomes a box-constrained QP in `a` (nq * steps values),
//! `min 1/2 a'Ha + f'a, |a| <= a_max`, which splits into one small QP per joint (H is
//! block diagonal), each solved exactly by a primal active-set method. It
//! agrees with [`crate::qp::ClarabelQp`] (tested to 1e-6) and is exact to rounding, which
//! is what the gradient checks and the data generation need.
//!
//! [`CondensedQp::backward`] differentiates the solution through its KKT conditions
//! (implicit differentiation, OptNet-style, with the active bounds held): from `dL/dx*` to
//! `dL/dw` and `dL/dx_nom`.

use nalgebra::{DMatrix, DVector};

use crate::qp::{QpError, QpSpec};

/// Which bound an acceleration sits on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bound {
    Free,
    Upper,
    Lower,
}

/// A solution of the condensed QP.
#[derive(Debug, Clone, PartialEq)]
pub struct CondensedSolution {
    /// The full decision vector (same layout as the full-space QP).
    pub x: Vec<f64>,
    pub a: Vec<f64>,
    pub bounds: Vec<Bound>,
    /// Multipliers of the active bounds (>= 0), zero for free accelerations.
    pub bound_duals: Vec<f64>,
    pub iterations: usize,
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
    // One joint's box QP: H (m x m), f, a, bounds, the free set, the Cholesky factor of
    // H_ff (row-major, lower) and the right-hand side that becomes the free minimiser.
    h: Vec<f64>,
    f: Vec<f64>,
    a: Vec<f64>,
    bounds: Vec<Bound>,
    free: Vec<usize>,
    factor: Vec<f64>,
    rhs: Vec<f64>,
}

impl CondensedQp {
    pub fn new(spec: QpSpec) -> Result<Self, QpError> {
        spec.validate()?;
        let (n, nq) = (spec.vars(), spec.joints);
        let na = nq * spec.steps;
        let mut s = DMatrix::zeros(n, na);
        let mut t = DMatrix::zeros(n, 2 * nq);
        // Roll the dynamics out once per input direction (everything is linear).
        let roll = |z0: &[f64], a: &[f64], out: &mut [f64]| {
            let mut q: Vec<f64> = z0[..nq].to_vec();
            let mut v: Vec<f64> = z0[nq..].to_vec();
            for step in 0..=spec.steps {
                for j in 0..nq {
                    out[spec.q(step, j)] = q[j];
                    out[spec.v(step, j)] = v[j];
                    if step < spec.steps {
                        out[spec.a(step, j)] = a[step * nq + j];
                    }
                }
                if step < spec.steps {
                    for j in 0..nq {
                        v[j] += a[step * nq + j] * spec.dt;
                        q[j] += v[j] * spec.dt;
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
                bounds: vec![Bound::Free; na],
                bound_duals: vec![0.0; na],
                iterations: 0,
            },
            diag: vec![0.0; n],
            linear: vec![0.0; n],
            x0: vec![0.0; n],
            h: vec![0.0; m * m],
            f: vec![0.0; m],
            a: vec![0.0; m],
            bounds: vec![Bound::Free; m],
            free: Vec::with_capacity(m),
            factor: vec![0.0; m * m],
            rhs: vec![0.0; m],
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

    /// [`CondensedQp::solve`] into `ws.solution`, without allocating (the planner's hot
    /// path). The joints do not interact (the dynamics are per joint and the cost is
    /// diagonal), so the box QP splits into one small QP per joint over its `steps`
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
        for j in 0..nq {
            let rows = &self.joint_rows[j];
            // x0 = T z0 on this joint's rows; H = S' D S and f = S' (D x0 + q) on its
            // accelerations (column k * nq + j of S).
            for &i in rows {
                ws.x0[i] = self.t[(i, j)] * q0[j] + self.t[(i, nq + j)] * v0[j];
            }
            for k in 0..m {
                let ck = k * nq + j;
                let mut fk = 0.0;
                for &i in rows {
                    fk += self.s[(i, ck)] * (ws.diag[i] * ws.x0[i] + ws.linear[i]);
                }
                ws.f[k] = fk;
                for l in 0..=k {
                    let cl = l * nq + j;
                    let mut hkl = 0.0;
                    for &i in rows {
                        hkl += self.s[(i, ck)] * ws.diag[i] * self.s[(i, cl)];
                    }
                    ws.h[k * m + l] = hkl;
                    ws.h[l * m + k] = hkl;
                }
            }
            let iterations = box_qp(ws, m, spec.a_max[j])?;
            ws.solution.iterations += iterations;
            // Gradient of the joint's QP at its solution, for the bound multipliers.
            for k in 0..m {
                let grad = ws.f[k] + (0..m).map(|l| ws.h[k * m + l] * ws.a[l]).sum::<f64>();
                let c = k * nq + j;
                ws.solution.a[c] = ws.a[k];
                ws.solution.bounds[c] = ws.bounds[k];
                ws.solution.bound_duals[c] = match ws.bounds[k] {
                    Bound::Upper => -grad,
                    Bound::Lower => grad,
                    Bound::Free => 0.0,
                };
            }
            for &i in rows {
                let mut xi = ws.x0[i];
                for k in 0..m {
                    xi += self.s[(i, k * nq + j)] * ws.a[k];
                }
                ws.solution.x[i] = xi;
            }
        }
        Ok(())
    }

    /// `dL/dw` and `dL/dx_nom` from `dL/dx` at a solution, by implicit differentiation with
    /// its active bounds held (valid where the solution is differentiable: strictly
    /// complementary, no w exactly at the relu's kink).
    pub fn backward(
        &self,
        w: &[f64],
        x_nom: &[f64],
        solution: &CondensedSolution,
        dl_dx: &[f64],
    ) -> CostGradient {
        let spec = &self.spec;
        let n = spec.vars();
        let mut diag = vec![0.0; n];
        let mut linear = vec![0.0; n];
        spec.cost(w, x_nom, &mut diag, &mut linear);
        let free: Vec<usize> = (0..solution.bounds.len())
            .filter(|&k| solution.bounds[k] == Bound::Free)
            .collect();
        // Reduced Hessian on the free accelerations.
        let sf = DMatrix::from_fn(n, free.len(), |i, c| self.s[(i, free[c])]);
        let dsf = DMatrix::from_fn(n, free.len(), |i, c| diag[i] * sf[(i, c)]);
        let hff = sf.transpose() * dsf;
        let g = DVector::from_column_slice(dl_dx);
        let rhs = -(sf.transpose() * g);
        let df = hff
            .cholesky()
            .map(|c| c.solve(&rhs))
            .unwrap_or_else(|| DVector::zeros(free.len()));
        // Adjoint of the primal: dL/dq = d_x, dL/dQ_ii = d_x_i x_i.
        let dx = sf * df;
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

/// `min 1/2 a'Ha + f'a` s.t. `|a_k| <= u` over `ws.h` (m x m) and `ws.f`, by a primal
/// active-set method from a = 0 (feasible); the result is left in `ws.a` and `ws.bounds`.
/// Returns the iterations it took.
fn box_qp(ws: &mut CondensedWorkspace, m: usize, u: f64) -> Result<usize, QpError> {
    let tol = 1e-12;
    ws.a[..m].fill(0.0);
    ws.bounds[..m].fill(Bound::Free);
    for iteration in 1..=20 * m + 20 {
        ws.free.clear();
        ws.free
            .extend((0..m).filter(|&k| ws.bounds[k] == Bound::Free));
        let nf = ws.free.len();
        // Minimiser on the free set with the others at their bounds: Cholesky of H_ff.
        for r in 0..nf {
            let i = ws.free[r];
            let mut rhs = -ws.f[i];
            for k in 0..m {
                if ws.bounds[k] != Bound::Free {
                    rhs -= ws.h[i * m + k] * ws.a[k];
                }
            }
            ws.rhs[r] = rhs;
            for c in 0..=r {
                let mut sum = ws.h[i * m + ws.free[c]];
                for k in 0..c {
                    sum -= ws.factor[r * m + k] * ws.factor[c * m + k];
                }
                if c == r {
                    if sum <= 0.0 || !sum.is_finite() {
                        return Err(QpError::NotConverged(
                            "the reduced Hessian is not positive definite".into(),
                        ));
                    }
                    ws.factor[r * m + r] = sum.sqrt();
                } else {
                    ws.factor[r * m + c] = sum / ws.factor[c * m + c];
                }
            }
        }
        // Forward then back substitution, in place in rhs.
        for r in 0..nf {
            let mut sum = ws.rhs[r];
            for k in 0..r {
                sum -= ws.factor[r * m + k] * ws.rhs[k];
            }
            ws.rhs[r] = sum / ws.factor[r * m + r];
        }
        for r in (0..nf).rev() {
            let mut sum = ws.rhs[r];
            for k in r + 1..nf {
                sum -= ws.factor[k * m + r] * ws.rhs[k];
            }
            ws.rhs[r] = sum / ws.factor[r * m + r];
        }
        // Step from a towards the target; stop at the first bound on the way.
        let mut step = 1.0;
        let mut blocking = None;
        for r in 0..nf {
            let i = ws.free[r];
            let d = ws.rhs[r] - ws.a[i];
            if d > tol && ws.a[i] + d > u {
                let s = (u - ws.a[i]) / d;
                if s < step {
                    step = s;
                    blocking = Some((i, Bound::Upper));
                }
            } else if d < -tol && ws.a[i] + d < -u {
                let s = (-u - ws.a[i]) / d;
                if s < step {
                    step = s;
                    blocking = Some((i, Bound::Lower));
                }
            }
        }
        for r in 0..nf {
            let i = ws.free[r];
            ws.a[i] += step * (ws.rhs[r] - ws.a[i]);
        }
        if let Some((i, bound)) = blocking {
            ws.bounds[i] = bound;
            ws.a[i] = if bound == Bound::Upper { u } else { -u };
            continue;
        }
        // At the minimiser of this face: release the bound with the most negative
        // multiplier, if any.
        let mut worst = None;
        let mut worst_value = -1e-10;
        for k in 0..m {
            let grad = ws.f[k] + (0..m).map(|l| ws.h[k * m + l] * ws.a[l]).sum::<f64>();
            let multiplier = match ws.bounds[k] {
                Bound::Upper => -grad,
                Bound::Lower => grad,
                Bound::Free => continue,
            };
            if multiplier < worst_value {
                worst_value = multiplier;
                worst = Some(k);
            }
        }
        match worst {
            Some(k) => ws.bounds[k] = Bound::Free,
            None => return Ok(iteration),
        }
    }
    Err(QpError::NotConverged(
        "the active-set method did not settle".into(),
    ))
}
