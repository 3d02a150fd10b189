//! The same QP condensed onto the accelerations: the dynamics give `x = S a + T z0` with
//! `z0 = [q0; v0]`, so the QP becomes a box-constrained QP in `a` (nq * steps values),
//! `min 1/2 a'Ha + f'a, |a| <= a_max`, solved exactly by a primal active-set method. It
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
    a_max: Vec<f64>,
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
        let a_max = (0..na).map(|k| spec.a_max[k % nq]).collect();
        Ok(Self { spec, s, t, a_max })
    }

    pub fn spec(&self) -> &QpSpec {
        &self.spec
    }

    /// Solves the QP for the measured state and the cost (w, x_nom).
    pub fn solve(
        &self,
        q0: &[f64],
        v0: &[f64],
        w: &[f64],
        x_nom: &[f64],
    ) -> Result<CondensedSolution, QpError> {
        let spec = &self.spec;
        let n = spec.vars();
        for (what, values, len) in [
            ("q0", q0, spec.joints),
            ("v0", v0, spec.joints),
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
        let mut diag = vec![0.0; n];
        let mut linear = vec![0.0; n];
        spec.cost(w, x_nom, &mut diag, &mut linear);
        let d = DVector::from_vec(diag);
        let z0 = DVector::from_iterator(2 * spec.joints, q0.iter().chain(v0).copied());
        let x0 = &self.t * &z0;
        // H = S' D S, f = S' (D x0 + q)
        let ds = DMatrix::from_fn(n, self.s.ncols(), |i, k| d[i] * self.s[(i, k)]);
        let h = self.s.transpose() * ds;
        let f = self.s.transpose() * (d.component_mul(&x0) + DVector::from_vec(linear));
        let (a, bounds, duals, iterations) = box_qp(&h, &f, &self.a_max)?;
        let x = &self.s * &a + x0;
        Ok(CondensedSolution {
            x: x.as_slice().to_vec(),
            a: a.as_slice().to_vec(),
            bounds,
            bound_duals: duals,
            iterations,
        })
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

/// What [`box_qp`] returns: the solution, the active bounds, their multipliers and the
/// iterations it took.
type BoxSolution = (DVector<f64>, Vec<Bound>, Vec<f64>, usize);

/// `min 1/2 a'Ha + f'a` s.t. `|a_k| <= u_k`, by a primal active-set method from a = 0
/// (feasible).
fn box_qp(h: &DMatrix<f64>, f: &DVector<f64>, u: &[f64]) -> Result<BoxSolution, QpError> {
    let n = f.len();
    let mut a = DVector::zeros(n);
    let mut bounds = vec![Bound::Free; n];
    let tol = 1e-12;
    for iteration in 1..=20 * n + 20 {
        let free: Vec<usize> = (0..n).filter(|&k| bounds[k] == Bound::Free).collect();
        // Minimiser on the free set with the others at their bounds.
        let hff = DMatrix::from_fn(free.len(), free.len(), |r, c| h[(free[r], free[c])]);
        let mut rhs = DVector::from_fn(free.len(), |r, _| -f[free[r]]);
        for (r, &i) in free.iter().enumerate() {
            for k in 0..n {
                if bounds[k] != Bound::Free {
                    rhs[r] -= h[(i, k)] * a[k];
                }
            }
        }
        let target = hff
            .cholesky()
            .ok_or_else(|| {
                QpError::NotConverged("the reduced Hessian is not positive definite".into())
            })?
            .solve(&rhs);
        // Step from a towards the target; stop at the first bound on the way.
        let mut step = 1.0;
        let mut blocking = None;
        for (r, &i) in free.iter().enumerate() {
            let d = target[r] - a[i];
            if d > tol && a[i] + d > u[i] {
                let s = (u[i] - a[i]) / d;
                if s < step {
                    step = s;
                    blocking = Some((i, Bound::Upper));
                }
            } else if d < -tol && a[i] + d < -u[i] {
                let s = (-u[i] - a[i]) / d;
                if s < step {
                    step = s;
                    blocking = Some((i, Bound::Lower));
                }
            }
        }
        for (r, &i) in free.iter().enumerate() {
            a[i] += step * (target[r] - a[i]);
        }
        if let Some((i, bound)) = blocking {
            bounds[i] = bound;
            a[i] = if bound == Bound::Upper { u[i] } else { -u[i] };
            continue;
        }
        // At the minimiser of this face: release the bound with the most negative
        // multiplier, if any.
        let grad = h * &a + f;
        let mut worst = None;
        let mut worst_value = -1e-10;
        for k in 0..n {
            let multiplier = match bounds[k] {
                Bound::Upper => -grad[k],
                Bound::Lower => grad[k],
                Bound::Free => continue,
            };
            if multiplier < worst_value {
                worst_value = multiplier;
                worst = Some(k);
            }
        }
        match worst {
            Some(k) => bounds[k] = Bound::Free,
            None => {
                let duals = (0..n)
                    .map(|k| match bounds[k] {
                        Bound::Upper => -grad[k],
                        Bound::Lower => grad[k],
                        Bound::Free => 0.0,
                    })
                    .collect();
                return Ok((a, bounds, duals, iteration));
            }
        }
    }
    Err(QpError::NotConverged(
        "the active-set method did not settle".into(),
    ))
}
