//! The same QP condensed onto the accelerations: the dynamics give `x = S a + T z0` with
//! `z0 = [q0; v0]`, so the QP becomes a QP in `a` alone (nq * steps values),
//! `min 1/2 a'Ha + f'a` subject to the acceleration bounds and, with knot limits, bounds on
//! each knot's `q_t` and `v_t` and each knot's viability row `q_t + tau v_t`, which are
//! linear in the same joint's accelerations. H is block diagonal, so without coupled rows
//! the QP splits into one small QP per joint (`steps` variables, `steps` acceleration rows,
//! `2 (steps - 1)` knot rows: knot 1 depends on `a_0` alone, so its limits fold into
//! `a_0`'s bounds; and `steps` stop rows), each solved exactly by the primal active-set method
//! of [`crate::active_set`] from a feasible start (rest if it is feasible, else the braking
//! reference, which always is).
//!
//! Coupled rows ([`CoupledRows`]: the planner's Cartesian clearances) join the joints. The
//! per-joint solution is computed first; where it meets every coupled row it is the
//! coupled optimum too (rows a minimiser meets do not move it). Otherwise the coupled QP
//! over all accelerations (35 for the iiwa) is solved by the same method, from the point
//! nearest the per-joint solution on the segment from the braking reference that meets
//! every row, with a bounded number of iterations; if it does not settle, the plan is the
//! braking reference itself (`CondensedSolution::fallback`, counted by the planner).
//! It agrees with [`crate::qp::ClarabelQp`] (tested to 1e-6) and is exact to rounding,
//! which is what the gradient checks and the data generation need.
//!
//! [`CondensedQp::backward`] differentiates the solution through its KKT conditions
//! (implicit differentiation, OptNet-style, with the active constraints held): from
//! `dL/dx*` to `dL/dw` and `dL/dx_nom`; per joint, or over all accelerations where a
//! coupled row is active.

use nalgebra::{DMatrix, DVector};

use crate::active_set::ActiveSetQp;
use crate::qp::{BrakingReference, CoupledRows, KnotBounds, QpError, QpSpec};

/// Which side of a constraint is held (or neither).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bound {
    Free,
    Upper,
    Lower,
}

/// A constraint of one joint's QP, or a coupled row.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Constraint {
    /// `|a_step| <= a_max`.
    Acceleration { step: usize },
    /// The position limit at knot `knot` (1..=steps).
    Position { knot: usize },
    /// The velocity limit at knot `knot` (1..=steps).
    Velocity { knot: usize },
    /// The viability row `q_k + tau v_k` at knot `knot` ([`QpSpec::stop_bounds`]).
    Stop { knot: usize },
    /// Coupled row `row` of the [`CoupledRows`] (its `joint` means nothing).
    Coupled { row: usize },
}

/// A constraint held at a solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActiveConstraint {
    pub joint: usize,
    pub constraint: Constraint,
    /// `Upper` or `Lower` (a coupled row: `Lower`).
    pub side: Bound,
    /// Its multiplier (>= 0), for the constraint row as the solver scales it (unit norm in
    /// the accelerations).
    pub multiplier: f64,
}

/// A solution of the condensed QP.
#[derive(Debug, Clone, PartialEq)]
pub struct CondensedSolution {
    /// The full decision vector (same layout as the full-space QP).
    pub x: Vec<f64>,
    /// The accelerations, `a[t * joints + j]`.
    pub a: Vec<f64>,
    /// The constraints held, joint by joint (then the coupled rows).
    pub active: Vec<ActiveConstraint>,
    /// Each joint's terminal viability `tau` (s; 0 without knot limits).
    pub stop_tau: Vec<f64>,
    pub iterations: usize,
    /// The coupled QP was solved (a coupled row was broken by the per-joint solution).
    pub coupled: bool,
    /// The coupled QP did not settle within its iterations: the solution is the braking
    /// reference.
    pub fallback: bool,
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

/// Iterations the coupled QP may take before the braking fallback (each adds or releases
/// one row; a solve from the per-joint solution needs a few dozen at most).
pub const COUPLED_ITERATIONS: usize = 200;

/// How far below its bound a coupled row may be met by the per-joint solution and still
/// count as met (in the row's units: metres of clearance for the planner's rows).
pub const COUPLED_TOLERANCE: f64 = 1e-9;

pub struct CondensedQp {
    spec: QpSpec,
    /// x = S a + T z0.
    s: DMatrix<f64>,
    t: DMatrix<f64>,
    /// The entries of x that belong to each joint (its q, v and a at every knot).
    joint_rows: Vec<Vec<usize>>,
    coupled_iterations: usize,
}

/// What a row of the coupled QP came from.
#[derive(Debug, Clone, Copy, PartialEq)]
enum RowSource {
    Joint {
        joint: usize,
        lo: Constraint,
        hi: Constraint,
    },
    Coupled {
        row: usize,
    },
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
    reference: BrakingReference,
    joint: JointQp,
    /// Each joint's H (m x m) and f, kept for the coupled QP.
    h_joint: Vec<f64>,
    f_joint: Vec<f64>,
    coupled: ActiveSetQp,
    sources: Vec<RowSource>,
    /// The per-joint solution, the coupled solve's start.
    per_joint: Vec<f64>,
}

/// One joint's QP over its m accelerations (rows 0..m the accelerations, then q_t and v_t
/// of knots 2..=m, then the stop row), with what each row's bounds came from (row 0 merges
/// a_0's bound and knot 1's limits).
#[derive(Debug, Clone)]
struct JointQp {
    qp: ActiveSetQp,
    lo_source: Vec<Constraint>,
    hi_source: Vec<Constraint>,
}

impl JointQp {
    fn new(m: usize) -> Self {
        let rows = 4 * m - 2;
        Self {
            qp: ActiveSetQp::new(m, rows),
            lo_source: vec![Constraint::Acceleration { step: 0 }; rows],
            hi_source: vec![Constraint::Acceleration { step: 0 }; rows],
        }
    }
}

fn check_input(what: &'static str, values: &[f64], len: usize) -> Result<(), QpError> {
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
    Ok(())
}

impl CondensedWorkspace {
    /// After a solve that ran the coupled QP (`solution.coupled`, no fallback): the largest
    /// entry of its KKT stationarity residual `H a + f - sum lambda_i c_i` over all
    /// accelerations (the multipliers are those in `solution.active`).
    pub fn coupled_stationarity(&self) -> Option<f64> {
        (self.solution.coupled && !self.solution.fallback)
            .then(|| self.coupled.stationarity_residual())
    }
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
            coupled_iterations: COUPLED_ITERATIONS,
        })
    }

    /// The same solver with at most `iterations` for the coupled QP (default
    /// [`COUPLED_ITERATIONS`]) before it falls back to braking.
    pub fn with_coupled_iterations(mut self, iterations: usize) -> Self {
        self.coupled_iterations = iterations;
        self
    }

    pub fn spec(&self) -> &QpSpec {
        &self.spec
    }

    /// Buffers for [`CondensedQp::solve_in`], sized for this QP once, without room for
    /// coupled rows.
    pub fn workspace(&self) -> CondensedWorkspace {
        self.workspace_with_rows(0)
    }

    /// Buffers for [`CondensedQp::solve_coupled_in`] with up to `capacity` coupled rows.
    pub fn workspace_with_rows(&self, capacity: usize) -> CondensedWorkspace {
        let spec = &self.spec;
        let (n, m, nq) = (spec.vars(), spec.steps, spec.joints);
        let na = nq * m;
        let rows = nq * (4 * m - 2) + capacity;
        CondensedWorkspace {
            solution: CondensedSolution {
                x: vec![0.0; n],
                a: vec![0.0; na],
                active: Vec::with_capacity(na),
                stop_tau: vec![0.0; nq],
                iterations: 0,
                coupled: false,
                fallback: false,
            },
            diag: vec![0.0; n],
            linear: vec![0.0; n],
            x0: vec![0.0; n],
            knots: vec![KnotBounds::default(); m],
            reference: BrakingReference::new(spec),
            joint: JointQp::new(m),
            h_joint: vec![0.0; nq * m * m],
            f_joint: vec![0.0; na],
            coupled: ActiveSetQp::new(na, rows),
            sources: vec![RowSource::Coupled { row: 0 }; rows],
            per_joint: vec![0.0; na],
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

    /// As [`CondensedQp::solve`], with coupled rows.
    pub fn solve_coupled(
        &self,
        q0: &[f64],
        v0: &[f64],
        w: &[f64],
        x_nom: &[f64],
        coupled: &CoupledRows,
    ) -> Result<CondensedSolution, QpError> {
        let mut ws = self.workspace_with_rows(coupled.len());
        self.solve_coupled_in(&mut ws, q0, v0, w, x_nom, Some(coupled))?;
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
        self.solve_coupled_in(ws, q0, v0, w, x_nom, None)
    }

    /// [`CondensedQp::solve_in`] with the coupled rows `coupled` (none, or empty: the
    /// per-joint split alone), without allocating. The rows must be met by the braking
    /// reference (else `NotSolved`); where the coupled QP is solved, with a trust region,
    /// every joint's knots keep within it of the reference.
    pub fn solve_coupled_in(
        &self,
        ws: &mut CondensedWorkspace,
        q0: &[f64],
        v0: &[f64],
        w: &[f64],
        x_nom: &[f64],
        coupled: Option<&CoupledRows>,
    ) -> Result<(), QpError> {
        let spec = &self.spec;
        let (n, nq, m) = (spec.vars(), spec.joints, spec.steps);
        check_input("q0", q0, nq)?;
        check_input("v0", v0, nq)?;
        check_input("w", w, n)?;
        check_input("x_nom", x_nom, n)?;
        let coupled = coupled.filter(|c| !c.is_empty());
        if let Some(c) = coupled {
            if c.width() != nq * m {
                return Err(QpError::WrongLength {
                    what: "coupled rows",
                    expected: nq * m,
                    found: c.width(),
                });
            }
            if c.len() + nq * (4 * m - 2) > ws.coupled.capacity() {
                return Err(QpError::BadSpec(format!(
                    "{} coupled rows: the workspace has room for {}",
                    c.len(),
                    ws.coupled.capacity() - nq * (4 * m - 2)
                )));
            }
        }
        spec.cost(w, x_nom, &mut ws.diag, &mut ws.linear);
        spec.braking_reference(q0, v0, &mut ws.reference);
        ws.solution.stop_tau.fill(spec.stop_horizon());
        ws.solution.iterations = 0;
        ws.solution.active.clear();
        ws.solution.coupled = false;
        ws.solution.fallback = false;
        for j in 0..nq {
            let rows = &self.joint_rows[j];
            // x0 = T z0 on this joint's rows; H = S' D S and f = S' (D x0 + q) on its
            // accelerations.
            for &i in rows {
                ws.x0[i] = self.t[(i, j)] * q0[j] + self.t[(i, nq + j)] * v0[j];
            }
            let jq = &mut ws.joint.qp;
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
            ws.h_joint[j * m * m..(j + 1) * m * m].copy_from_slice(&jq.h);
            ws.f_joint[j * m..(j + 1) * m].copy_from_slice(&jq.f);
            // (The per-joint QPs have no trust region: it serves the coupled QP's rows.)
            let row_count = self.write_rows(ws, j, None);
            let jq = &mut ws.joint.qp;
            // A feasible start: rest if it is, else the braking reference (always feasible:
            // the knot bounds were widened to contain it).
            let rest_feasible = (0..row_count).all(|r| jq.lo[r] <= 0.0 && 0.0 <= jq.hi[r]);
            if rest_feasible {
                jq.x.fill(0.0);
            } else {
                for k in 0..m {
                    jq.x[k] = ws.reference.a[k * nq + j];
                }
                // (max/min, not clamp: no panic whatever the bounds.)
                jq.x[0] = jq.x[0].max(jq.lo[0]).min(jq.hi[0]);
            }
            ws.solution.iterations += jq.solve(row_count, 10 * (row_count + m) + 20)?;
            for k in 0..m {
                ws.solution.a[k * nq + j] = jq.x[k];
            }
            for (i, &r) in jq.work.iter().enumerate() {
                let side = jq.side[r];
                // (Rows are released below a small negative tolerance: report 0 there.)
                let (constraint, multiplier) = match side {
                    Bound::Upper => (ws.joint.hi_source[r], (-jq.lambda[i]).max(0.0)),
                    _ => (ws.joint.lo_source[r], jq.lambda[i].max(0.0)),
                };
                ws.solution.active.push(ActiveConstraint {
                    joint: j,
                    constraint,
                    side,
                    multiplier,
                });
            }
        }
        if let Some(c) = coupled {
            let met = (0..c.len()).all(|r| {
                let (row, lower) = c.row(r);
                dot(row, &ws.solution.a) >= lower - COUPLED_TOLERANCE
            });
            if !met {
                self.solve_coupled_qp(ws, c)?;
            }
        }
        self.write_trajectory(ws);
        Ok(())
    }

    /// After a [`CondensedQp::solve_coupled_in`] with `coupled` whose solution met every
    /// coupled row without the coupled QP (`solution.coupled` false): solves the coupled QP
    /// anyway, within its trust region, from the same state and cost (the caller found the
    /// solution, far from the reference where the rows are linearised, unsafe). Without
    /// allocating.
    pub fn solve_coupled_anyway(
        &self,
        ws: &mut CondensedWorkspace,
        coupled: &CoupledRows,
    ) -> Result<(), QpError> {
        if ws.solution.coupled || ws.solution.fallback {
            return Err(QpError::NotSolved("the coupled QP was solved already"));
        }
        self.solve_coupled_qp(ws, coupled)?;
        self.write_trajectory(ws);
        Ok(())
    }

    /// `ws.solution.x` from `ws.solution.a` and the state's rollout `ws.x0`.
    fn write_trajectory(&self, ws: &mut CondensedWorkspace) {
        let (nq, m) = (self.spec.joints, self.spec.steps);
        for j in 0..nq {
            for &i in &self.joint_rows[j] {
                let mut xi = ws.x0[i];
                for k in 0..m {
                    xi += self.s_of(i, j, k) * ws.solution.a[k * nq + j];
                }
                ws.solution.x[i] = xi;
            }
        }
    }

    /// Replaces the last solution in `ws` (from its state) by the braking reference: no
    /// active constraints, `fallback` set (the caller found the solution unsafe).
    pub fn take_braking(&self, ws: &mut CondensedWorkspace) {
        ws.solution.a.copy_from_slice(&ws.reference.a);
        ws.solution.active.clear();
        ws.solution.fallback = true;
        self.write_trajectory(ws);
    }

    /// The coupled QP over all accelerations (the per-joint solution, in
    /// `ws.solution.a`, broke a coupled row): its rows are every joint's rows and the
    /// coupled ones; the start is the braking reference moved towards the per-joint
    /// solution as far as every row allows. Into `ws.solution.a` and `.active`.
    fn solve_coupled_qp(
        &self,
        ws: &mut CondensedWorkspace,
        coupled: &CoupledRows,
    ) -> Result<(), QpError> {
        let spec = &self.spec;
        let (nq, m) = (spec.joints, spec.steps);
        let na = nq * m;
        let trust_region = coupled.trust_region;
        ws.solution.coupled = true;
        ws.per_joint.copy_from_slice(&ws.solution.a);
        // H and f: block diagonal in the joints, a[t * nq + j].
        {
            let qp = &mut ws.coupled;
            qp.h.fill(0.0);
            for j in 0..nq {
                for k in 0..m {
                    qp.f[k * nq + j] = ws.f_joint[j * m + k];
                    for l in 0..m {
                        qp.h[(k * nq + j) * na + l * nq + j] = ws.h_joint[j * m * m + k * m + l];
                    }
                }
            }
        }
        let mut count = 0;
        for j in 0..nq {
            let rows = self.write_rows(ws, j, trust_region);
            let (jq, qp) = (&ws.joint, &mut ws.coupled);
            for r in 0..rows {
                let dense = &mut qp.rows[count * na..(count + 1) * na];
                dense.fill(0.0);
                for k in 0..m {
                    dense[k * nq + j] = jq.qp.rows[r * m + k];
                }
                qp.lo[count] = jq.qp.lo[r];
                qp.hi[count] = jq.qp.hi[r];
                ws.sources[count] = RowSource::Joint {
                    joint: j,
                    lo: jq.lo_source[r],
                    hi: jq.hi_source[r],
                };
                count += 1;
            }
        }
        for r in 0..coupled.len() {
            let (row, lower) = coupled.row(r);
            let norm = dot(row, row).sqrt();
            if norm.is_nan() || norm <= 0.0 {
                if lower > COUPLED_TOLERANCE {
                    return Err(QpError::NotSolved("a coupled row of zeros cannot be met"));
                }
                continue;
            }
            let qp = &mut ws.coupled;
            for (d, c) in qp.rows[count * na..(count + 1) * na].iter_mut().zip(row) {
                *d = c / norm;
            }
            qp.lo[count] = lower / norm;
            qp.hi[count] = f64::INFINITY;
            ws.sources[count] = RowSource::Coupled { row: r };
            count += 1;
        }
        let qp = &mut ws.coupled;
        qp.x.copy_from_slice(&ws.reference.a);
        if qp.violation(count, &qp.x) > 1e-7 {
            return Err(QpError::NotSolved(
                "the braking reference breaks a row of the coupled QP",
            ));
        }
        // As far towards the per-joint solution as every row allows.
        let mut alpha = 1.0f64;
        for r in 0..count {
            let (start, end) = (qp.dot_row(r, &qp.x), qp.dot_row(r, &ws.per_joint));
            let change = end - start;
            if change > 0.0 && end > qp.hi[r] {
                alpha = alpha.min(((qp.hi[r] - start) / change).max(0.0));
            } else if change < 0.0 && end < qp.lo[r] {
                alpha = alpha.min(((qp.lo[r] - start) / change).max(0.0));
            }
        }
        for (x, p) in qp.x.iter_mut().zip(&ws.per_joint) {
            *x += alpha * (p - *x);
        }
        let solved = qp.solve(count, self.coupled_iterations);
        ws.solution.active.clear();
        match solved {
            Ok(iterations) => {
                ws.solution.iterations += iterations;
                ws.solution.a.copy_from_slice(&qp.x);
                for (i, &r) in qp.work.iter().enumerate() {
                    let side = qp.side[r];
                    let multiplier = match side {
                        Bound::Upper => (-qp.lambda[i]).max(0.0),
                        _ => qp.lambda[i].max(0.0),
                    };
                    let (joint, constraint) = match ws.sources[r] {
                        RowSource::Joint { joint, lo, hi } => {
                            (joint, if side == Bound::Upper { hi } else { lo })
                        }
                        RowSource::Coupled { row } => (0, Constraint::Coupled { row }),
                    };
                    ws.solution.active.push(ActiveConstraint {
                        joint,
                        constraint,
                        side,
                        multiplier,
                    });
                }
            }
            Err(_) => {
                ws.solution.iterations += self.coupled_iterations;
                ws.solution.fallback = true;
                ws.solution.a.copy_from_slice(&ws.reference.a);
            }
        }
        Ok(())
    }

    /// Writes joint j's constraint rows into `ws.joint` (x0 already set for the joint, the
    /// reference computed) and returns how many there are: the acceleration bounds (a_0's
    /// narrowed by knot 1's limits), then, with knot limits, q_t and v_t of knots
    /// 2..=steps and the stop row. A trust region narrows the knots' positions and the
    /// stop row to within it of the reference's.
    fn write_rows(
        &self,
        ws: &mut CondensedWorkspace,
        j: usize,
        trust_region: Option<f64>,
    ) -> usize {
        let spec = &self.spec;
        let (m, nq) = (spec.steps, spec.joints);
        let u = spec.a_max[j];
        let jq = &mut ws.joint;
        jq.qp.rows.fill(0.0);
        for k in 0..m {
            jq.qp.rows[k * m + k] = 1.0;
            jq.qp.lo[k] = -u;
            jq.qp.hi[k] = u;
            jq.lo_source[k] = Constraint::Acceleration { step: k };
            jq.hi_source[k] = Constraint::Acceleration { step: k };
        }
        if spec.knot_limits.is_none() && trust_region.is_none() {
            return m;
        }
        spec.knot_bounds(j, &ws.reference, &mut ws.knots);
        if let Some(delta) = trust_region {
            for (t, k) in ws.knots.iter_mut().enumerate() {
                let q_ref = ws.reference.q[(t + 1) * nq + j];
                k.q_lo = k.q_lo.max(q_ref - delta);
                k.q_hi = k.q_hi.min(q_ref + delta);
            }
        }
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
            if lo_a > jq.qp.lo[0] {
                jq.qp.lo[0] = lo_a;
                jq.lo_source[0] = source;
            }
            if hi_a < jq.qp.hi[0] {
                jq.qp.hi[0] = hi_a;
                jq.hi_source[0] = source;
            }
        }
        if jq.qp.lo[0] > jq.qp.hi[0] {
            // Only by rounding: the braking acceleration lies within every bound.
            let mid = 0.5 * (jq.qp.lo[0] + jq.qp.hi[0]);
            jq.qp.lo[0] = mid;
            jq.qp.hi[0] = mid;
        }
        let mut r = m;
        let mut add_row = |jq: &mut JointQp,
                           coefficient: &dyn Fn(usize) -> f64,
                           offset: f64,
                           lo: f64,
                           hi: f64,
                           source: Constraint| {
            let norm = (0..m).map(|l| coefficient(l).powi(2)).sum::<f64>().sqrt();
            for l in 0..m {
                jq.qp.rows[r * m + l] = coefficient(l) / norm;
            }
            jq.qp.lo[r] = (lo - offset) / norm;
            jq.qp.hi[r] = (hi - offset) / norm;
            jq.lo_source[r] = source;
            jq.hi_source[r] = source;
            r += 1;
        };
        for knot in 2..=m {
            let k = ws.knots[knot - 1];
            let (qi, vi) = (spec.q(knot, j), spec.v(knot, j));
            add_row(
                jq,
                &|l| self.s_of(qi, j, l),
                ws.x0[qi],
                k.q_lo,
                k.q_hi,
                Constraint::Position { knot },
            );
            add_row(
                jq,
                &|l| self.s_of(vi, j, l),
                ws.x0[vi],
                -k.v_hi,
                k.v_hi,
                Constraint::Velocity { knot },
            );
        }
        let tau = ws.solution.stop_tau[j];
        for knot in 1..=m {
            let Some(mut stop) = spec.stop_bounds(j, knot, tau, &ws.reference) else {
                break;
            };
            if let (Some(delta), true) = (trust_region, knot == m) {
                let at_reference = ws.reference.q[m * nq + j] + tau * ws.reference.v[m * nq + j];
                stop.lo = stop.lo.max(at_reference - delta);
                stop.hi = stop.hi.min(at_reference + delta);
            }
            let (qi, vi) = (spec.q(knot, j), spec.v(knot, j));
            add_row(
                jq,
                &|l| self.s_of(qi, j, l) + stop.tau * self.s_of(vi, j, l),
                ws.x0[qi] + stop.tau * ws.x0[vi],
                stop.lo,
                stop.hi,
                Constraint::Stop { knot },
            );
        }
        r
    }

    /// Joint j's coefficients of `constraint` in its accelerations (`tau`: the joint's
    /// stop row's).
    fn constraint_row(&self, j: usize, constraint: Constraint, tau: f64) -> Vec<f64> {
        let spec = &self.spec;
        let m = spec.steps;
        match constraint {
            Constraint::Acceleration { step } => (0..m).map(|k| f64::from(k == step)).collect(),
            Constraint::Position { knot } => {
                (0..m).map(|k| self.s_of(spec.q(knot, j), j, k)).collect()
            }
            Constraint::Velocity { knot } => {
                (0..m).map(|k| self.s_of(spec.v(knot, j), j, k)).collect()
            }
            Constraint::Stop { knot } => (0..m)
                .map(|k| self.s_of(spec.q(knot, j), j, k) + tau * self.s_of(spec.v(knot, j), j, k))
                .collect(),
            Constraint::Coupled { .. } => vec![0.0; m],
        }
    }

    /// `dL/dw` and `dL/dx_nom` from `dL/dx` at a solution without active coupled rows, by
    /// implicit differentiation with its active constraints held (valid where the solution
    /// is differentiable: strictly complementary, no w exactly at the relu's kink).
    pub fn backward(
        &self,
        w: &[f64],
        x_nom: &[f64],
        solution: &CondensedSolution,
        dl_dx: &[f64],
    ) -> CostGradient {
        self.backward_coupled(w, x_nom, solution, None, dl_dx)
    }

    /// As [`CondensedQp::backward`], for a solution of [`CondensedQp::solve_coupled_in`]
    /// with the rows `coupled` it was solved with: where a coupled row is active the KKT
    /// system is solved over all accelerations at once. A fallback solution (the braking
    /// reference) does not depend on the cost: zero gradients.
    pub fn backward_coupled(
        &self,
        w: &[f64],
        x_nom: &[f64],
        solution: &CondensedSolution,
        coupled: Option<&CoupledRows>,
        dl_dx: &[f64],
    ) -> CostGradient {
        let spec = &self.spec;
        let (n, m, nq) = (spec.vars(), spec.steps, spec.joints);
        let mut diag = vec![0.0; n];
        let mut linear = vec![0.0; n];
        spec.cost(w, x_nom, &mut diag, &mut linear);
        let mut dx = vec![0.0; n];
        if solution.fallback {
            return CostGradient {
                w: vec![0.0; n],
                x_nom: vec![0.0; n],
            };
        }
        let any_coupled = solution
            .active
            .iter()
            .any(|a| matches!(a.constraint, Constraint::Coupled { .. }));
        // The KKT system [H C'; C 0] [d; nu] = [-S' dL/dx; 0] over the accelerations of
        // `joints` (index t * nq + j), C the active constraints' rows; then dL/dx's
        // adjoint in x is S d.
        let solve_block = |joints: &[usize], dx: &mut [f64]| {
            let index = |j: usize, k: usize| {
                k * joints.len() + joints.iter().position(|&x| x == j).expect("a block joint")
            };
            let size_a = joints.len() * m;
            let mut rows: Vec<Vec<f64>> = Vec::new();
            for a in &solution.active {
                match a.constraint {
                    Constraint::Coupled { row } => {
                        let Some(c) = coupled else { continue };
                        let (coefficients, _) = c.row(row);
                        let mut dense = vec![0.0; size_a];
                        for &j in joints {
                            for k in 0..m {
                                dense[index(j, k)] = coefficients[k * nq + j];
                            }
                        }
                        rows.push(dense);
                    }
                    constraint if joints.contains(&a.joint) => {
                        let row =
                            self.constraint_row(a.joint, constraint, solution.stop_tau[a.joint]);
                        let mut dense = vec![0.0; size_a];
                        for (k, value) in row.iter().enumerate() {
                            dense[index(a.joint, k)] = *value;
                        }
                        rows.push(dense);
                    }
                    _ => {}
                }
            }
            let size = size_a + rows.len();
            let mut kkt = DMatrix::zeros(size, size);
            let mut rhs = DVector::zeros(size);
            for &j in joints {
                let x_rows = &self.joint_rows[j];
                for k in 0..m {
                    rhs[index(j, k)] = -x_rows
                        .iter()
                        .map(|&i| self.s_of(i, j, k) * dl_dx[i])
                        .sum::<f64>();
                    for l in 0..m {
                        kkt[(index(j, k), index(j, l))] = x_rows
                            .iter()
                            .map(|&i| self.s_of(i, j, k) * diag[i] * self.s_of(i, j, l))
                            .sum::<f64>();
                    }
                }
            }
            for (c, row) in rows.iter().enumerate() {
                for k in 0..size_a {
                    kkt[(size_a + c, k)] = row[k];
                    kkt[(k, size_a + c)] = row[k];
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
            for &j in joints {
                for &i in &self.joint_rows[j] {
                    dx[i] = (0..m)
                        .map(|k| self.s_of(i, j, k) * d[index(j, k)])
                        .sum::<f64>();
                }
            }
        };
        if any_coupled && coupled.is_some() {
            let all: Vec<usize> = (0..nq).collect();
            solve_block(&all, &mut dx);
        } else {
            for j in 0..nq {
                solve_block(&[j], &mut dx);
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

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}
