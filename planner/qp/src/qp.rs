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

/// Dimensions and limits of the trajectory QP (serialised into the networks' and data sets'
/// metadata, which say what QP they were made for).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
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

/// The braking reference of one solve ([`QpSpec::braking_reference`]): accelerations per
/// interval (`a[t * joints + j]`), positions and velocities at knots 0..=steps
/// (`q[t * joints + j]`, `v[...]`).
#[derive(Debug, Clone, PartialEq)]
pub struct BrakingReference {
    pub a: Vec<f64>,
    pub q: Vec<f64>,
    pub v: Vec<f64>,
}

impl BrakingReference {
    /// Buffers for `spec`'s reference.
    pub fn new(spec: &QpSpec) -> Self {
        let nq = spec.joints;
        Self {
            a: vec![0.0; nq * spec.steps],
            q: vec![0.0; nq * (spec.steps + 1)],
            v: vec![0.0; nq * (spec.steps + 1)],
        }
    }
}

/// A joint's terminal viability row ([`QpSpec::stop_bounds`]): `lo <= q_n + tau v_n <= hi`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StopBounds {
    pub tau: f64,
    pub lo: f64,
    pub hi: f64,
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

    /// The braking all joints do together along one path from (q0, v0): in every interval
    /// each joint's velocity shrinks by the same factor, as fast as the tightest
    /// acceleration bound allows (to rest within an interval where the bounds allow it),
    /// so the arm stops along the straight joint-space line it was moving on. It is the
    /// feasible start of every solve, the plan the QP falls back to, the reference the
    /// joint limits are relaxed against ([`QpSpec::knot_bounds`]) and the one the
    /// planner's Cartesian rows are linearised about and relaxed against: one motion that
    /// meets every row at once. (Each joint braking at its own bound, as before, bent the
    /// path, so no one Cartesian reference held for all joints.)
    pub fn braking_reference(&self, q0: &[f64], v0: &[f64], out: &mut BrakingReference) {
        let (nq, dt) = (self.joints, self.dt);
        out.q[..nq].copy_from_slice(&q0[..nq]);
        out.v[..nq].copy_from_slice(&v0[..nq]);
        for t in 0..self.steps {
            let mut rate = 1.0 / dt;
            for j in 0..nq {
                let speed = out.v[t * nq + j].abs();
                if speed > 0.0 {
                    rate = rate.min(self.a_max[j] / speed);
                }
            }
            for j in 0..nq {
                let (q, v) = (out.q[t * nq + j], out.v[t * nq + j]);
                let a = -rate * v;
                out.a[t * nq + j] = a;
                out.q[(t + 1) * nq + j] = q + v * dt + 0.5 * a * dt * dt;
                out.v[(t + 1) * nq + j] = v + a * dt;
            }
        }
    }

    /// Joint `j`'s limits at knots 1..=steps (`out[t - 1]`) for a solve whose braking
    /// reference ([`QpSpec::braking_reference`]) is `reference`: the [`KnotLimits`]
    /// widened, where needed, to a little beyond the reference ([`RELAXATION_SLACK_Q`],
    /// [`RELAXATION_SLACK_V`]), which therefore always satisfies them: the QP is feasible
    /// from any state. Nothing is widened when braking stays inside the limits. Without
    /// knot limits every bound is infinite.
    pub fn knot_bounds(&self, j: usize, reference: &BrakingReference, out: &mut [KnotBounds]) {
        let Some(l) = &self.knot_limits else {
            out.fill(KnotBounds {
                q_lo: f64::NEG_INFINITY,
                q_hi: f64::INFINITY,
                v_hi: f64::INFINITY,
            });
            return;
        };
        let nq = self.joints;
        for (t, bounds) in out.iter_mut().take(self.steps).enumerate() {
            let (q, v) = (reference.q[(t + 1) * nq + j], reference.v[(t + 1) * nq + j]);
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

    /// The terminal viability horizon `tau` (s) of the joint rows:
    /// `max_j v_max_j / (2 a_max_j) + dt / 2` (about 1.09 s for the iiwa's limits).
    /// Braking all joints together along one path ([`QpSpec::braking_reference`]) from a
    /// last knot (q_n, v_n), at the tightest joint's bound for
    /// `T_b = max_j |v_n,j| / a_max_j` and then to rest within one more interval, travels
    /// at most `v_n (T_b + dt) / 2` (the last interval's slower stop adds less than
    /// `v_n dt / 2`), and `T_b + dt <= 2 tau` whatever the knot's velocities within their
    /// bounds: it ends on the segment from q_n to `q_n + tau v_n`. So a last knot whose
    /// `q_n + tau v_n` is inside the limits (as q_n is) can brake to rest inside them after
    /// the horizon, and so can the next plan's reference. (A horizon from the state's own
    /// speeds would be shorter, but grows while a fast joint speeds up: a joint that another
    /// joint's braking slows was then let past its limit, plan after plan.) 0 without knot
    /// limits.
    pub fn stop_horizon(&self) -> f64 {
        let Some(l) = &self.knot_limits else {
            return 0.0;
        };
        (0..self.joints)
            .map(|j| l.v_max[j] / (2.0 * self.a_max[j]))
            .fold(0.0, f64::max)
            + 0.5 * self.dt
    }

    /// The braking horizon from the state's own speeds, for a solve from velocity `v0`
    /// with braking reference `reference`: with `V_j` the most joint j's last-knot speed can
    /// be (the smaller of `|v0_j| + a_max_j T` and its velocity bound there),
    /// `max_j V_j / (2 a_max_j) + dt / 2` (the argument of [`QpSpec::stop_horizon`] for
    /// this plan's knots alone). The planner's Cartesian stopping points use it: the
    /// state-independent horizon would put them a metre ahead of a fast link.
    pub fn braking_horizon(&self, v0: &[f64], reference: &BrakingReference) -> f64 {
        let Some(l) = &self.knot_limits else {
            return 0.0;
        };
        let (nq, n) = (self.joints, self.steps);
        let horizon = self.dt * n as f64;
        (0..nq)
            .map(|j| {
                let v_ref = reference.v[n * nq + j].abs();
                let bound = if v_ref > l.v_max[j] {
                    v_ref + RELAXATION_SLACK_V
                } else {
                    l.v_max[j]
                };
                let speed = bound.min(v0[j].abs() + self.a_max[j] * horizon);
                speed / (2.0 * self.a_max[j])
            })
            .fold(0.0, f64::max)
            + 0.5 * self.dt
    }

    /// Joint `j`'s viability row at knot `knot` (1..=steps), `lo <= q_k + tau v_k <= hi`,
    /// for the horizon `tau` ([`QpSpec::stop_horizon`]): the position limits, relaxed
    /// against the reference as the knots' are. Every knot has one, not only the last: a
    /// plan that runs at a limit and brakes only in its last interval meets the last
    /// knot's, and since only its first 20 ms are tracked before the next plan, the arm
    /// kept running at the limit until braking along one path could no longer stop it
    /// inside. Without knot limits, `None`.
    pub fn stop_bounds(
        &self,
        j: usize,
        knot: usize,
        tau: f64,
        reference: &BrakingReference,
    ) -> Option<StopBounds> {
        let l = self.knot_limits.as_ref()?;
        let nq = self.joints;
        let at_reference = reference.q[knot * nq + j] + tau * reference.v[knot * nq + j];
        Some(StopBounds {
            tau,
            lo: if at_reference < l.q_min[j] {
                at_reference - RELAXATION_SLACK_Q
            } else {
                l.q_min[j]
            },
            hi: if at_reference > l.q_max[j] {
                at_reference + RELAXATION_SLACK_Q
            } else {
                l.q_max[j]
            },
        })
    }

    /// Length of the decision vector.
    pub fn vars(&self) -> usize {
        3 * self.joints * self.steps + 2 * self.joints
    }

    /// Equality rows: the measured state, then the dynamics.
    pub fn equalities(&self) -> usize {
        2 * self.joints + 2 * self.joints * self.steps
    }

    /// Inequality rows without coupled rows: upper then lower acceleration bound, per
    /// step and joint; with knot limits then upper and lower position bound and upper and
    /// lower velocity bound, per knot 1..=steps and joint, then the upper and lower
    /// viability row per knot 1..=steps and joint ([`QpSpec::stop_bounds`]).
    pub fn inequalities(&self) -> usize {
        let per_block = self.joints * self.steps;
        if self.knot_limits.is_some() {
            8 * per_block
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

    /// All constraint rows in clarabel's form `A x + s = b` for the measured state
    /// (q0, v0): equalities, then `a <= a_max` and `-a <= a_max`, then with knot limits
    /// `q <= q_hi`, `-q <= -q_lo`, `v <= v_hi`, `-v <= v_hi` (knots 1..=steps), then
    /// `q_k + tau v_k <= hi` and `-(q_k + tau v_k) <= -lo` per knot and joint, then each coupled row
    /// `c'a >= lower` as `-c'a <= -lower`; with the right-hand side `b`.
    pub fn constraints(
        &self,
        q0: &[f64],
        v0: &[f64],
        coupled: Option<&CoupledRows>,
    ) -> (Vec<(usize, usize, f64)>, Vec<f64>) {
        let (nq, m) = (self.joints, self.steps);
        let mut triplets = Vec::new();
        self.equality_rows(&mut triplets);
        let rows = self.equalities() + self.inequalities() + coupled.map_or(0, |c| c.len());
        let mut b = vec![0.0; rows];
        b[..nq].copy_from_slice(q0);
        b[nq..2 * nq].copy_from_slice(v0);
        let mut row = self.equalities();
        for sign in [1.0, -1.0] {
            for t in 0..m {
                for j in 0..nq {
                    triplets.push((row, self.a(t, j), sign));
                    b[row] = self.a_max[j];
                    row += 1;
                }
            }
        }
        if self.knot_limits.is_some() {
            let mut reference = BrakingReference::new(self);
            self.braking_reference(q0, v0, &mut reference);
            let mut knots = vec![vec![KnotBounds::default(); m]; nq];
            for (j, k) in knots.iter_mut().enumerate() {
                self.knot_bounds(j, &reference, k);
            }
            type Side = fn(&KnotBounds) -> f64;
            let blocks: [(bool, f64, Side); 4] = [
                (true, 1.0, |k| k.q_hi),
                (true, -1.0, |k| -k.q_lo),
                (false, 1.0, |k| k.v_hi),
                (false, -1.0, |k| k.v_hi),
            ];
            for (position, sign, rhs) in blocks {
                for t in 1..=m {
                    for (j, joint_knots) in knots.iter().enumerate() {
                        let i = if position { self.q(t, j) } else { self.v(t, j) };
                        triplets.push((row, i, sign));
                        b[row] = rhs(&joint_knots[t - 1]);
                        row += 1;
                    }
                }
            }
            let tau = self.stop_horizon();
            for sign in [1.0, -1.0] {
                for t in 1..=m {
                    for j in 0..nq {
                        let stop = self
                            .stop_bounds(j, t, tau, &reference)
                            .expect("knot limits give stop bounds");
                        triplets.push((row, self.q(t, j), sign));
                        triplets.push((row, self.v(t, j), sign * stop.tau));
                        b[row] = if sign > 0.0 { stop.hi } else { -stop.lo };
                        row += 1;
                    }
                }
            }
        }
        if let Some(coupled) = coupled {
            for r in 0..coupled.len() {
                let (c, lower) = coupled.row(r);
                for t in 0..m {
                    for j in 0..nq {
                        let value = c[t * nq + j];
                        if value != 0.0 {
                            triplets.push((row, self.a(t, j), -value));
                        }
                    }
                }
                b[row] = -lower;
                row += 1;
            }
        }
        (triplets, b)
    }
}

/// Rows that couple the joints, on the accelerations (`a[t * joints + j]`, as
/// [`crate::condensed::CondensedSolution::a`]): `c_r' a >= lower_r`. The planner writes
/// them (its Cartesian clearances, linearised about the braking reference) and must relax
/// each so that the braking reference ([`QpSpec::braking_reference`]) meets it; the
/// solver checks that. Preallocated for `capacity` rows: filling them allocates nothing.
#[derive(Debug, Clone, PartialEq)]
pub struct CoupledRows {
    width: usize,
    count: usize,
    coefficients: Vec<f64>,
    lower: Vec<f64>,
    /// Where the coupled QP is solved (a row binds), each joint's knots and its stop
    /// row's `q_n + tau v_n` keep within this distance (rad) of the braking reference's (a
    /// trust region for the rows' linearisation; None: no limit).
    pub trust_region: Option<f64>,
}

impl CoupledRows {
    /// Room for `capacity` rows over `spec`'s accelerations.
    pub fn new(spec: &QpSpec, capacity: usize) -> Self {
        let width = spec.joints * spec.steps;
        Self {
            width,
            count: 0,
            coefficients: vec![0.0; capacity * width],
            lower: vec![0.0; capacity],
            trust_region: None,
        }
    }

    pub fn clear(&mut self) {
        self.count = 0;
    }

    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    pub fn capacity(&self) -> usize {
        self.lower.len()
    }

    /// The accelerations' count (the rows' width).
    pub fn width(&self) -> usize {
        self.width
    }

    /// A new row to fill (coefficients zeroed, lower bound 0), or `None` when full.
    pub fn push(&mut self) -> Option<(&mut [f64], &mut f64)> {
        if self.count == self.capacity() {
            return None;
        }
        let r = self.count;
        self.count += 1;
        let (w, lower) = (self.width, &mut self.lower[r]);
        *lower = 0.0;
        let c = &mut self.coefficients[r * w..(r + 1) * w];
        c.fill(0.0);
        Some((c, lower))
    }

    /// Row r: its coefficients and lower bound.
    pub fn row(&self, r: usize) -> (&[f64], f64) {
        let w = self.width;
        (&self.coefficients[r * w..(r + 1) * w], self.lower[r])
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

/// The QP solved by clarabel in the full space: the reference the condensed solver is
/// tested and benchmarked against. Its rows depend on the state (the terminal viability
/// rows' `tau`, the coupled rows), so each solve sets the solver up anew.
pub struct ClarabelQp {
    spec: QpSpec,
    settings: DefaultSettings<f64>,
}

impl ClarabelQp {
    pub fn new(spec: QpSpec) -> Result<Self, QpError> {
        Self::with_settings(spec, Self::settings())
    }

    /// Tight tolerances (the solution feeds gradients).
    pub fn settings() -> DefaultSettings<f64> {
        DefaultSettingsBuilder::default()
            .verbose(false)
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
        Ok(Self { spec, settings })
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
        self.solve_with_rows(q0, v0, w, x_nom, None)
    }

    /// As [`ClarabelQp::solve`], with coupled rows besides the QP's own.
    pub fn solve_with_rows(
        &mut self,
        q0: &[f64],
        v0: &[f64],
        w: &[f64],
        x_nom: &[f64],
        coupled: Option<&CoupledRows>,
    ) -> Result<QpSolution, QpError> {
        let s = &self.spec;
        check("q0", q0, s.joints)?;
        check("v0", v0, s.joints)?;
        check("w", w, s.vars())?;
        check("x_nom", x_nom, s.vars())?;
        let n = s.vars();
        let (mut diag, mut linear) = (vec![0.0; n], vec![0.0; n]);
        s.cost(w, x_nom, &mut diag, &mut linear);
        let p = csc_from_triplets(n, n, &(0..n).map(|i| (i, i, diag[i])).collect::<Vec<_>>());
        let (triplets, b) = s.constraints(q0, v0, coupled);
        let a = csc_from_triplets(b.len(), n, &triplets);
        let cones = [
            SupportedConeT::ZeroConeT(s.equalities()),
            SupportedConeT::NonnegativeConeT(b.len() - s.equalities()),
        ];
        let mut solver = DefaultSolver::new(&p, &linear, &a, &b, &cones, self.settings.clone())
            .map_err(QpError::Setup)?;
        solver.solve();
        let sol = &solver.solution;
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
