//! A primal active-set method for small strictly convex QPs, `min 1/2 x'Hx + f'x` subject
//! to `lo_r <= c_r'x <= hi_r` (unit-norm rows `c_r`), into preallocated buffers: the one
//! solver behind both the per-joint QPs (5 accelerations) and the coupled QP over all the
//! joints' accelerations (35), so one piece of code does the solving.
//!
//! It starts from a feasible point with an empty working set, steps towards the minimiser
//! on the working set, adds the first row that blocks the step, and releases the row with
//! the most negative multiplier at a minimiser (Bland's rule after a step of length 0, so it
//! cannot cycle at a degenerate vertex). The working rows' `y_i = L^-1 c_i` (H = L L') are
//! kept, and the factor of their Gram matrix `Y'Y` grows by one row per added row, so an
//! iteration that adds a row costs O(n w) rather than a refactorisation; only a release
//! refactors the Gram matrix.

use crate::condensed::Bound;
use crate::qp::QpError;

/// A QP of `n` variables with room for `capacity` rows, and the buffers of its solution.
#[derive(Debug, Clone)]
pub(crate) struct ActiveSetQp {
    pub n: usize,
    /// Row-major, symmetric.
    pub h: Vec<f64>,
    pub f: Vec<f64>,
    /// Row r at `rows[r * n..(r + 1) * n]`, unit norm.
    pub rows: Vec<f64>,
    pub lo: Vec<f64>,
    pub hi: Vec<f64>,
    /// The start (feasible) and, after [`ActiveSetQp::solve`], the solution.
    pub x: Vec<f64>,
    pub side: Vec<Bound>,
    /// The working set (row indices, at most n, linearly independent).
    pub work: Vec<usize>,
    /// The working rows' multipliers (`H x + f = sum lambda_i c_i`), by working index.
    pub lambda: Vec<f64>,
    chol: Vec<f64>,
    /// `L^-1 c` of working row i at `y[i * n..(i + 1) * n]`.
    y: Vec<f64>,
    /// Lower Cholesky factor of the working rows' Gram matrix `Y'Y` (row stride n).
    gram: Vec<f64>,
    g: Vec<f64>,
    target: Vec<f64>,
    step: Vec<f64>,
    probe: Vec<f64>,
    probe_row: Vec<f64>,
}

/// Cholesky factor of the n x n matrix `get(r, c)` (symmetric) into `l` (row-major, lower,
/// row stride `stride`); `false` if it is not positive definite.
pub(crate) fn cholesky(
    n: usize,
    get: impl Fn(usize, usize) -> f64,
    l: &mut [f64],
    stride: usize,
) -> bool {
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

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// What is left of a row's `y` outside the working rows' span, squared, relative to its
/// length squared, below which the row counts as dependent on them: what is truly
/// dependent here leaves ~1e-16, what is not ~1e-2 or more.
const DEPENDENT: f64 = 1e-12;

impl ActiveSetQp {
    pub fn new(n: usize, capacity: usize) -> Self {
        Self {
            n,
            h: vec![0.0; n * n],
            f: vec![0.0; n],
            rows: vec![0.0; capacity * n],
            lo: vec![0.0; capacity],
            hi: vec![0.0; capacity],
            x: vec![0.0; n],
            side: vec![Bound::Free; capacity],
            work: Vec::with_capacity(n),
            lambda: vec![0.0; n],
            chol: vec![0.0; n * n],
            y: vec![0.0; n * n],
            gram: vec![0.0; n * n],
            g: vec![0.0; n],
            target: vec![0.0; n],
            step: vec![0.0; n],
            probe: vec![0.0; n],
            probe_row: vec![0.0; n],
        }
    }

    pub fn capacity(&self) -> usize {
        self.lo.len()
    }

    pub fn row(&self, r: usize) -> &[f64] {
        &self.rows[r * self.n..(r + 1) * self.n]
    }

    pub fn dot_row(&self, r: usize, x: &[f64]) -> f64 {
        dot(self.row(r), x)
    }

    /// How far `x` breaks the first `rows` rows (0 when it is feasible).
    pub fn violation(&self, rows: usize, x: &[f64]) -> f64 {
        (0..rows)
            .map(|r| {
                let c = self.dot_row(r, x);
                (self.lo[r] - c).max(c - self.hi[r]).max(0.0)
            })
            .fold(0.0, f64::max)
    }

    /// How far the solution in `x` is from stationarity with the working rows'
    /// multipliers: the largest entry of `H x + f - sum_i lambda_i c_i`.
    pub fn stationarity_residual(&self) -> f64 {
        let n = self.n;
        (0..n)
            .map(|k| {
                let hx: f64 = (0..n).map(|l| self.h[k * n + l] * self.x[l]).sum();
                let rows: f64 = self
                    .work
                    .iter()
                    .enumerate()
                    .map(|(i, &r)| self.lambda[i] * self.rows[r * n + k])
                    .sum();
                (hx + self.f[k] - rows).abs()
            })
            .fold(0.0, f64::max)
    }

    /// The minimiser with the working rows held at their sides into `target`, and their
    /// multipliers into `lambda`, by the range-space method on the kept factors.
    fn solve_on_working_set(&mut self) {
        let n = self.n;
        let w = self.work.len();
        self.g.copy_from_slice(&self.f);
        forward_substitute(n, &self.chol, n, &mut self.g);
        for i in 0..w {
            let r = self.work[i];
            let b = if self.side[r] == Bound::Upper {
                self.hi[r]
            } else {
                self.lo[r]
            };
            self.lambda[i] = b + dot(&self.y[i * n..(i + 1) * n], &self.g);
        }
        forward_substitute(w, &self.gram, n, &mut self.lambda);
        back_substitute(w, &self.gram, n, &mut self.lambda);
        for k in 0..n {
            self.target[k] = (0..w)
                .map(|i| self.y[i * n + k] * self.lambda[i])
                .sum::<f64>()
                - self.g[k];
        }
        back_substitute(n, &self.chol, n, &mut self.target);
    }

    /// `y = L^-1 c_r` into `probe`, the new Gram factor row into `probe_row`, and what is
    /// left of `y` outside the working rows' span relative to its length (both squared).
    fn probe(&mut self, r: usize) -> f64 {
        let n = self.n;
        let w = self.work.len();
        self.probe.copy_from_slice(&self.rows[r * n..(r + 1) * n]);
        forward_substitute(n, &self.chol, n, &mut self.probe);
        let length = dot(&self.probe, &self.probe);
        for i in 0..w {
            let mut sum = dot(&self.y[i * n..(i + 1) * n], &self.probe);
            for k in 0..i {
                sum -= self.probe_row[k] * self.gram[i * n + k];
            }
            self.probe_row[i] = sum / self.gram[i * n + i];
        }
        let inside = dot(&self.probe_row[..w], &self.probe_row[..w]);
        (length - inside) / length.max(f64::MIN_POSITIVE)
    }

    /// Whether row r is linearly independent of the working rows.
    fn independent_of_working_set(&mut self, r: usize) -> bool {
        self.probe(r) > DEPENDENT
    }

    /// Adds row r at `side` to the working set (the caller checked its independence).
    fn add(&mut self, r: usize, side: Bound) {
        let n = self.n;
        let w = self.work.len();
        let outside = self.probe(r);
        let length = dot(&self.probe, &self.probe);
        self.y[w * n..(w + 1) * n].copy_from_slice(&self.probe);
        self.gram[w * n..w * n + w].copy_from_slice(&self.probe_row[..w]);
        self.gram[w * n + w] = (outside.max(DEPENDENT) * length).sqrt();
        self.side[r] = side;
        self.work.push(r);
    }

    /// Releases working index i (its row becomes free) and refactors the Gram matrix.
    fn release(&mut self, i: usize) -> Result<(), QpError> {
        let n = self.n;
        let r = self.work.swap_remove(i);
        self.side[r] = Bound::Free;
        let w = self.work.len();
        if i < w {
            self.y.copy_within(w * n..(w + 1) * n, i * n);
        }
        let y = &self.y;
        let gram = |a: usize, b: usize| dot(&y[a * n..(a + 1) * n], &y[b * n..(b + 1) * n]);
        if !cholesky(w, gram, &mut self.gram, n) {
            return Err(QpError::NotSolved(
                "the active constraints became linearly dependent",
            ));
        }
        Ok(())
    }

    /// The primal active-set method over the first `rows` rows, from the feasible point in
    /// `x` with an empty working set, for at most `max_iterations` iterations; the result
    /// stays in `x`, `side`, `work` and `lambda`. Returns the iterations it took.
    pub fn solve(&mut self, rows: usize, max_iterations: usize) -> Result<usize, QpError> {
        let n = self.n;
        let h = &self.h;
        if !cholesky(n, |r, c| h[r * n + c], &mut self.chol, n) {
            return Err(QpError::NotSolved(
                "the QP's Hessian is not positive definite",
            ));
        }
        self.side[..rows].fill(Bound::Free);
        self.work.clear();
        let multiplier_tol = -1e-10 * (1.0 + self.f.iter().fold(0.0f64, |s, f| s.max(f.abs())));
        let mut stalled = false;
        for iteration in 1..=max_iterations {
            self.solve_on_working_set();
            let mut length = 0.0;
            for k in 0..n {
                self.step[k] = self.target[k] - self.x[k];
                length += self.step[k] * self.step[k];
            }
            let length = length.sqrt();
            if self.work.len() == n {
                // A vertex: the working rows fix x; what is left of the step is rounding.
                self.x.copy_from_slice(&self.target);
            } else if length > 1e-10 * (1.0 + self.x.iter().fold(0.0f64, |s, a| s.max(a.abs()))) {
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
                    let (room, side) = if cp > direction_tol {
                        let ca = self.dot_row(r, &self.x);
                        ((self.hi[r] - ca).max(0.0) / cp, Bound::Upper)
                    } else if cp < -direction_tol {
                        let ca = self.dot_row(r, &self.x);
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
                for k in 0..n {
                    self.x[k] += alpha * self.step[k];
                }
                if let Some((r, side)) = blocking {
                    self.add(r, side);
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
                Some(i) => self.release(i)?,
                None => return Ok(iteration),
            }
        }
        Err(QpError::NotSolved("the active-set method did not settle"))
    }
}
