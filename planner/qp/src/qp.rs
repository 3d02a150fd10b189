//! The lower-level QP of the paper: a joint-space trajectory over `steps` knot intervals
//! of a double integrator, whose cost (a weight vector and a nominal trajectory) is what
//! QPNet predicts.
//!
//! Decision vector (n = `steps`, nq joints), as in the reference implementation:
//! `x = [q0, v0, a0, q1, v1, a1, ..., q_{n-1}, v_{n-1}, a_{n-1}, q_n, v_n]`
//! (3 nq n + 2 nq values; 119 for the iiwa with n = 5).
//! - Equalities: `q0, v0` = the measured state; `v_{t+1} = v_t + a_t dt`,
//!   `q_{t+1} = q_t + v_t dt + a_t dt^2 / 2`: the exact motion under the piecewise-constant
//!   acceleration, so `q = q_t + v_t s + a_t s^2 / 2`, `v = v_t + a_t s` inside interval t
//!   meets every knot, and the acceleration bound holds at every instant, not only at knots.
//! - Inequalities: `|a_t| <= a_max` per joint and, with [`KnotLimits`], the joint position
//!   and velocity limits at every knot after the first. Each joint's `q_t`, `v_t` are linear
//!   in that joint's accelerations only, so the QP still splits per joint.
//! - Always feasible: the limits are relaxed, knot by knot, by what the fastest braking the
//!   acceleration bounds allow ([`QpSpec::braking`]) would violate them. From a state inside
//!   the limits that can stop inside them nothing is relaxed; from one beyond a limit or too
//!   fast to stop in time the plan may do no worse than braking ([`QpSpec::knot_bounds`]).
//! - Cost: `1/2 x'Qx + q'x` with `Q = 0.5 diag(relu(w)) + eps I` and `q = -Q x_nom`.
//!
//! [`ClarabelQp`] solves it with clarabel in the full space, keeping one solver set up and
//! updating only the cost and the measured state between solves.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

/// The paper's acceleration limits for the iiwa (rad/s^2).
pub const REFERENCE_A_MAX: [f64; 7] = [2.5, 2.5, 2.5, 1.5, 1.5, 1.5, 1.0];
/// Regularisation of the cost's diagonal.
pub const COST_EPS: f64 = 1.0;
/// How far beyond the fastest braking a relaxed knot limit lies ([`QpSpec::knot_bounds`]):
/// position (rad) and velocity (rad/s).
pub const RELAXATION_SLACK_Q: f64 = 1e-4;
pub const RELAXATION_SLACK_V: f64 = 1e-3;

/// Dimensions and limits of the trajectory QP.
#[derive(Debug, Clone, PartialEq)]
pub struct QpSpec {
    pub joints: usize,
    /// Knot intervals (each with an acceleration); the plan has `steps + 1` knots.
    pub steps: usize,
    pub dt: f64,
    pub a_max: Vec<f64>,
    /// Joint position and velocity limits at the knots, if any.
    pub knot_limits: Option<KnotLimits>,
}

/// The joint limits every knot after the first keeps (the planner's: the URDF's, less its
/// margins), per joint. Model and data-set files record them as they are (serde).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct KnotLimits {
    pub q_min: Vec<f64>,
    pub q_max: Vec<f64>,
    /// |v| <= v_max.
    pub v_max: Vec<f64>,
}

/// One knot's limits for one joint after the braking relaxation ([`QpSpec::knot_bounds`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KnotBounds {
    pub q_lo: f64,
    pub q_hi: f64,
    /// |v| <= v_hi.
    pub v_hi: f64,
}

impl Default for QpSpec {
    /// The reference problem: 7 joints, 5 steps of 0.05 s, the reference acceleration
    /// limits, no position or velocity limits (the planner adds the robot's).
    fn default() -> Self {
        Self {
            joints: 7,
            steps: 5,
            dt: 0.05,
            a_max: REFERENCE_A_MAX.to_vec(),
            knot_limits: None,
        }
    }
}

/// Why a QP could not be set up or solved.
#[derive(Debug, thiserror::Error)]
pub enum QpError {
    #[error("invalid QP specification: {0}")]
    BadSpec(String),
    #[error("{what} has {found} values, the QP needs {expected}")]
    WrongLength {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("{what} holds NaN or infinite values")]
    NotFinite { what: &'static str },
    #[error("the QP is infeasible (is the measured state within the limits?)")]
    Infeasible,
    #[error("the QP solver stopped without converging: {0}")]
    NotConverged(String),
    /// The per-joint solver's failures (a constant message: its hot path allocates nothing,
    /// not even on failure).
    #[error("the QP solver failed: {0}")]
    NotSolved(&'static str),
    #[error("the QP solver refused the problem: {0}")]
    Setup(#[source] clarabel::solver::SolverError),
    #[error("the QP solver refused the new data: {0}")]
    Update(#[source] clarabel::solver::DataUpdateError),
}

impl QpSpec {
    pub fn validate(&self) -> Result<(), QpError> {
        if self.joints == 0 || self.steps == 0 {
            return Err(QpError::BadSpec("joints and steps must be > 0".into()));
        }
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return Err(QpError::BadSpec(format!("dt = {} must be > 0", self.dt)));
        }
        if self.a_max.len() != self.joints {
            return Err(QpError::BadSpec(format!(
                "{} acceleration limits for {} joints",
                self.a_max.len(),
                self.joints
            )));
        }
        if self.a_max.iter().any(|a| !(a.is_finite() && *a > 0.0)) {
            return Err(QpError::BadSpec(format!(
                "acceleration limits {:?} must be finite and > 0",
                self.a_max
            )));
        }
        if let Some(l) = &self.knot_limits {
            for (name, values) in [
                ("q_min", &l.q_min),
                ("q_max", &l.q_max),
                ("v_max", &l.v_max),
            ] {
                if values.len() != self.joints || values.iter().any(|x| !x.is_finite()) {
                    return Err(QpError::BadSpec(format!(
                        "knot limits {name} = {values:?}: need {} finite values",
                        self.joints
                    )));
                }
            }
            for j in 0..self.joints {
                if l.q_min[j] >= l.q_max[j] || l.v_max[j] <= 0.0 {
                    return Err(QpError::BadSpec(format!(
                        "joint {j}: position limits [{}, {}] and velocity limit {} must be \
                         an interval and > 0",
                        l.q_min[j], l.q_max[j], l.v_max[j]
                    )));
                }
            }
        }
        Ok(())
    }

    /// The fastest braking of joint `j` from velocity `v0` the acceleration bound allows:
    /// each interval takes the acceleration that stops the joint, clamped to the bound, so
    /// the velocity falls to zero as fast as it can and stays there (`steps` values).
    pub fn braking(&self, j: usize, v0: f64, accelerations: &mut [f64]) {
        let mut v = v0;
        for a in accelerations.iter_mut().take(self.steps) {
            *a = self.braking_acceleration(j, v);
            v += *a * self.dt;
        }
    }

    fn braking_acceleration(&self, j: usize, v: f64) -> f64 {
        (-v / self.dt).clamp(-self.a_max[j], self.a_max[j])
    }

    /// Joint `j`'s limits at knots 1..=steps (`out[t - 1]`) from the measured (q0, v0):
    /// the [`KnotLimits`] widened, where needed, to a little beyond the fastest braking
    /// ([`QpSpec::braking`]; [`RELAXATION_SLACK_Q`], [`RELAXATION_SLACK_V`]), which
    /// therefore always satisfies them: the QP is feasible from any state. Nothing is
    /// widened when braking stays inside the limits. Without
    /// knot limits every bound is infinite.
    pub fn knot_bounds(&self, j: usize, q0: f64, v0: f64, out: &mut [KnotBounds]) {
        let Some(l) = &self.knot_limits else {
            out.fill(KnotBounds {
                q_lo: f64::NEG_INFINITY,
                q_hi: f64::INFINITY,
                v_hi: f64::INFINITY,
            });
            return;
        };
        let dt = self.dt;
        let (mut q, mut v) = (q0, v0);
        for bounds in out.iter_mut().take(self.steps) {
            let a = self.braking_acceleration(j, v);
            q += v * dt + 0.5 * a * dt * dt;
            v += a * dt;
            // Where braking itself breaks a limit, the bound lies a little beyond braking, so
            // that braking is strictly inside and the QP keeps an interior (a bound met
            // exactly would leave the accelerations before it a single value).
            let (q_min, q_max, v_max) = (l.q_min[j], l.q_max[j], l.v_max[j]);
            *bounds = KnotBounds {
                q_lo: if q < q_min {
                    q - RELAXATION_SLACK_Q
                } else {
                    q_min
                },
                q_hi: if q > q_max {
                    q + RELAXATION_SLACK_Q
                } else {
                    q_max
                },
                v_hi: if v.abs() > v_max {
                    v.abs() + RELAXATION_SLACK_V
                } else {
                    v_max
                },
            };
        }
    }

    /// Length of the decision vector.
    pub fn vars(&self) -> usize {
        3 * self.joints * self.steps + 2 * self.joints
    }

    /// Equality rows: the measured state, then the dynamics.
    pub fn equalities(&self) -> usize {
        2 * self.joints + 2 * self.joints * self.steps
    }

    /// Inequality rows: upper then lower acceleration bound, per step and joint; with knot
    /// limits then upper and lower position bound and upper and lower velocity bound, per
    /// knot 1..=steps and joint.
    pub fn inequalities(&self) -> usize {
        let per_block = self.joints * self.steps;
        if self.knot_limits.is_some() {
            6 * per_block
        } else {
            2 * per_block
        }
    }

    /// Index of q_t[j] (t in 0..=steps).
    pub fn q(&self, t: usize, j: usize) -> usize {
        3 * self.joints * t + j
    }

    /// Index of v_t[j] (t in 0..=steps).
    pub fn v(&self, t: usize, j: usize) -> usize {
        3 * self.joints * t + self.joints + j
    }

    /// Index of a_t[j] (t in 0..steps).
    pub fn a(&self, t: usize, j: usize) -> usize {
        3 * self.joints * t + 2 * self.joints + j
    }

    /// The diagonal of Q and the vector q for the network's output (w, x_nom).
    pub fn cost(&self, w: &[f64], x_nom: &[f64], diag: &mut [f64], linear: &mut [f64]) {
        for i in 0..self.vars() {
            diag[i] = 0.5 * w[i].max(0.0) + COST_EPS;
            linear[i] = -diag[i] * x_nom[i];
        }
    }

    /// Equality rows as (row, column, value) triplets and their right-hand side for the
    /// measured state (q0, v0).
    fn equality_rows(&self, triplets: &mut Vec<(usize, usize, f64)>) {
        let (nq, dt) = (self.joints, self.dt);
        let mut row = 0;
        for j in 0..nq {
            triplets.push((row, self.q(0, j), 1.0));
            row += 1;
        }
        for j in 0..nq {
            triplets.push((row, self.v(0, j), 1.0));
            row += 1;
        }
        for t in 0..self.steps {
            for j in 0..nq {
                // v_{t+1} - v_t - dt a_t = 0
                triplets.push((row, self.v(t + 1, j), 1.0));
                triplets.push((row, self.v(t, j), -1.0));
                triplets.push((row, self.a(t, j), -dt));
                row += 1;
            }
            for j in 0..nq {
                // q_{t+1} - q_t - dt v_t - dt^2 / 2 a_t = 0
                triplets.push((row, self.q(t + 1, j), 1.0));
                triplets.push((row, self.q(t, j), -1.0));
                triplets.push((row, self.v(t, j), -dt));
                triplets.push((row, self.a(t, j), -0.5 * dt * dt));
                row += 1;
            }
        }
    }

    /// All constraint rows in clarabel's form `A x + s = b`: equalities, then `a <= a_max`
    /// and `-a <= a_max`, then with knot limits `q <= q_hi`, `-q <= -q_lo`, `v <= v_hi`,
    /// `-v <= v_hi` (knots 1..=steps).
    pub fn constraint_triplets(&self) -> Vec<(usize, usize, f64)> {
        let mut triplets = Vec::new();
        self.equality_rows(&mut triplets);
        let mut row = self.equalities();
        for sign in [1.0, -1.0] {
            for t in 0..self.steps {
                for j in 0..self.joints {
                    triplets.push((row, self.a(t, j), sign));
                    row += 1;
                }
            }
        }
        if self.knot_limits.is_some() {
            let position = |t, j| self.q(t, j);
            let velocity = |t, j| self.v(t, j);
            for (index, sign) in [
                (&position as &dyn Fn(usize, usize) -> usize, 1.0),
                (&position, -1.0),
                (&velocity, 1.0),
                (&velocity, -1.0),
            ] {
                for t in 1..=self.steps {
                    for j in 0..self.joints {
                        triplets.push((row, index(t, j), sign));
                        row += 1;
                    }
                }
            }
        }
        triplets
    }

    /// The right-hand side `b` for the measured state.
    pub fn constraint_rhs(&self, q0: &[f64], v0: &[f64], b: &mut [f64]) {
        let (nq, m) = (self.joints, self.steps);
        b.fill(0.0);
        b[..nq].copy_from_slice(q0);
        b[nq..2 * nq].copy_from_slice(v0);
        let e = self.equalities();
        for k in 0..2 * nq * m {
            b[e + k] = self.a_max[k % nq];
        }
        if self.knot_limits.is_some() {
            let block = nq * m;
            let base = e + 2 * block;
            let mut knots = vec![KnotBounds::default(); m];
            for j in 0..nq {
                self.knot_bounds(j, q0[j], v0[j], &mut knots);
                for (t, k) in knots.iter().enumerate() {
                    let i = t * nq + j;
                    b[base + i] = k.q_hi;
                    b[base + block + i] = -k.q_lo;
                    b[base + 2 * block + i] = k.v_hi;
                    b[base + 3 * block + i] = k.v_hi;
                }
            }
        }
    }
}

/// A column-compressed matrix from triplets (duplicates summed).
pub fn csc_from_triplets(
    rows: usize,
    cols: usize,
    triplets: &[(usize, usize, f64)],
) -> CscMatrix<f64> {
    let mut sorted = triplets.to_vec();
    sorted.sort_by_key(|&(r, c, _)| (c, r));
    let mut colptr = vec![0usize; cols + 1];
    let mut rowval = Vec::with_capacity(sorted.len());
    let mut nzval: Vec<f64> = Vec::with_capacity(sorted.len());
    let mut last: Option<(usize, usize)> = None;
    for &(r, c, v) in &sorted {
        if last == Some((r, c)) {
            *nzval.last_mut().expect("a previous entry") += v;
            continue;
        }
        rowval.push(r);
        nzval.push(v);
        colptr[c + 1] += 1;
        last = Some((r, c));
    }
    for c in 0..cols {
        colptr[c + 1] += colptr[c];
    }
    CscMatrix::new(rows, cols, colptr, rowval, nzval)
}

/// A solution of the QP with its multipliers.
#[derive(Debug, Clone, PartialEq)]
pub struct QpSolution {
    pub x: Vec<f64>,
    /// Multipliers of the equality rows (clarabel's sign convention: `Qx + q + A'z = 0`).
    pub equality_duals: Vec<f64>,
    /// Multipliers of the inequality rows (>= 0; > 0 where a bound is active).
    pub inequality_duals: Vec<f64>,
    pub iterations: u32,
}

fn check(what: &'static str, values: &[f64], expected: usize) -> Result<(), QpError> {
    if values.len() != expected {
        return Err(QpError::WrongLength {
            what,
            expected,
            found: values.len(),
        });
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(QpError::NotFinite { what });
    }
    Ok(())
}

/// The QP solved by clarabel in the full space, set up once.
pub struct ClarabelQp {
    spec: QpSpec,
    solver: DefaultSolver<f64>,
    diag: Vec<f64>,
    linear: Vec<f64>,
    b: Vec<f64>,
}

impl ClarabelQp {
    pub fn new(spec: QpSpec) -> Result<Self, QpError> {
        Self::with_settings(spec, Self::settings())
    }

    /// Tight tolerances (the solution feeds gradients) and no presolve (so the data can be
    /// updated in place between solves).
    pub fn settings() -> DefaultSettings<f64> {
        DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .tol_gap_abs(1e-12)
            .tol_gap_rel(1e-12)
            .tol_feas(1e-12)
            .tol_ktratio(1e-10)
            .max_iter(200)
            .build()
            .expect("constant settings are valid")
    }

    pub fn with_settings(spec: QpSpec, settings: DefaultSettings<f64>) -> Result<Self, QpError> {
        spec.validate()?;
        let n = spec.vars();
        let m = spec.equalities() + spec.inequalities();
        let diag = vec![COST_EPS; n];
        let p = csc_from_triplets(n, n, &(0..n).map(|i| (i, i, diag[i])).collect::<Vec<_>>());
        let a = csc_from_triplets(m, n, &spec.constraint_triplets());
        let linear = vec![0.0; n];
        let mut b = vec![0.0; m];
        spec.constraint_rhs(&vec![0.0; spec.joints], &vec![0.0; spec.joints], &mut b);
        let cones = [
            SupportedConeT::ZeroConeT(spec.equalities()),
            SupportedConeT::NonnegativeConeT(spec.inequalities()),
        ];
        let solver =
            DefaultSolver::new(&p, &linear, &a, &b, &cones, settings).map_err(QpError::Setup)?;
        Ok(Self {
            spec,
            solver,
            diag,
            linear,
            b,
        })
    }

    pub fn spec(&self) -> &QpSpec {
        &self.spec
    }

    /// Solves for the measured state (q0, v0) and the cost (w, x_nom).
    pub fn solve(
        &mut self,
        q0: &[f64],
        v0: &[f64],
        w: &[f64],
        x_nom: &[f64],
    ) -> Result<QpSolution, QpError> {
        let s = &self.spec;
        check("q0", q0, s.joints)?;
        check("v0", v0, s.joints)?;
        check("w", w, s.vars())?;
        check("x_nom", x_nom, s.vars())?;
        s.cost(w, x_nom, &mut self.diag, &mut self.linear);
        s.constraint_rhs(q0, v0, &mut self.b);
        let update = QpError::Update;
        self.solver.update_P(&self.diag).map_err(update)?;
        self.solver.update_q(&self.linear).map_err(update)?;
        self.solver.update_b(&self.b).map_err(update)?;
        self.solver.solve();
        let sol = &self.solver.solution;
        match sol.status {
            SolverStatus::Solved => {}
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                return Err(QpError::Infeasible);
            }
            other => return Err(QpError::NotConverged(format!("{other:?}"))),
        }
        let e = s.equalities();
        Ok(QpSolution {
            x: sol.x.clone(),
            equality_duals: sol.z[..e].to_vec(),
            inequality_duals: sol.z[e..].to_vec(),
            iterations: sol.iterations,
        })
    }
}

/// Whether knot limits `inner` lie inside `outer` on every joint (no limits: only inside
/// no limits).
pub fn knot_limits_within(inner: Option<&KnotLimits>, outer: Option<&KnotLimits>) -> bool {
    match (inner, outer) {
        (_, None) => true,
        (None, Some(_)) => false,
        (Some(i), Some(o)) => {
            i.q_min.len() == o.q_min.len()
                && i.q_min.iter().zip(&o.q_min).all(|(a, b)| a >= b)
                && i.q_max.iter().zip(&o.q_max).all(|(a, b)| a <= b)
                && i.v_max.iter().zip(&o.v_max).all(|(a, b)| a <= b)
        }
    }
}
