//! The hard Cartesian constraints of every plan: each watched link (joints 3..7 and the
//! flange, as spheres covering its collision shapes, [`crate::obstacle::covering_spheres`])
//! stays clear of the table (a box), the floor, every obstacle ellipsoid and the links it
//! can touch, by named margins ([`SafetySettings`]), written as rows of the trajectory QP
//! ([`trajectory_qp::CoupledRows`]) whatever the network predicts.
//!
//! - Linearised about the braking reference ([`QpSpec::braking_reference`]), which the
//!   planner, the data generation and the expert rebuild from the state alone, so every
//!   label comes from the QP the planner runs. The rows are exact at the reference; a
//!   trust region on the joints (the knots within `trust_region_rad` of the reference's)
//!   bounds how far the plan may move from it, and `linearisation_allowance_m` widens
//!   every margin for what the linear model misses there.
//! - Sampled at every knot after the first, at every interval's midpoint (the links move
//!   2-10 cm between knots 0.05 s apart) and at every knot's stopping point
//!   (`q_k + tau v_k`, `tau` from the state's speeds, [`QpSpec::braking_horizon`]):
//!   braking along one path from any knot, and so from the state the next plan starts
//!   from, ends clear; after the horizon too.
//! - One row per link, surface and sample: the link's element nearest the surface (its
//!   spheres, and for the table and floor also its frame's origin at the planner's surface
//!   margin, the check after the fact), so nearly parallel rows do not pile up.
//! - Always feasible: where the reference itself is inside a margin, the row asks only
//!   that the plan does no worse than braking there (counted as relaxed).
//! - Rows the linear model proves slack (even the farthest the accelerations can take the
//!   joints from the reference stays clear) are left out, so that far from everything the
//!   QP keeps its per-joint split.
//!
//! After the solve, [`CartesianRows::verify`] measures the plan's true clearances at the
//! same samples; a plan that comes closer than a margin (less the allowance) where braking
//! does not is replaced by the braking reference, whose clearances are exactly the rows'.

use nalgebra::Vector3;
use robot_model::{Data, FrameId, Jacobian, Model, forward_kinematics, frame_jacobian};
use serde::Deserialize;
use trajectory_qp::{BrakingReference, CoupledRows, QpSpec};

use crate::obstacle::{
    Ellipsoid, MissingFrames, WATCHED_FRAMES, covering_spheres, distance_outside,
};
use crate::surfaces::SupportSurfaces;

/// The margins and the linearisation's settings (`[safety]` in the planner's settings).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SafetySettings {
    /// Write the rows at all (off: the QP has joint rows only, as before).
    pub enabled: bool,
    /// The links' covering spheres keep this far (m) from the table box and the floor.
    pub surface_margin_m: f64,
    /// ... from every obstacle ellipsoid.
    pub obstacle_margin_m: f64,
    /// ... from the covering spheres of the links they can touch.
    pub self_margin_m: f64,
    /// Every margin is widened by this (m) for what the linearisation misses.
    pub linearisation_allowance_m: f64,
    /// Where a row is written, every knot keeps within this (rad) of the reference's.
    pub trust_region_rad: f64,
}

impl Default for SafetySettings {
    fn default() -> Self {
        Self {
            enabled: true,
            surface_margin_m: 0.02,
            obstacle_margin_m: 0.02,
            self_margin_m: 0.015,
            linearisation_allowance_m: 0.01,
            trust_region_rad: 0.05,
        }
    }
}

impl SafetySettings {
    /// The field that is out of range (as the planner's settings name it), its value and
    /// why.
    pub fn check(&self) -> Result<(), (&'static str, f64, &'static str)> {
        for (field, value) in [
            ("safety.surface_margin_m", self.surface_margin_m),
            ("safety.obstacle_margin_m", self.obstacle_margin_m),
            ("safety.self_margin_m", self.self_margin_m),
            (
                "safety.linearisation_allowance_m",
                self.linearisation_allowance_m,
            ),
        ] {
            if !(value.is_finite() && (0.0..=0.5).contains(&value)) {
                return Err((field, value, "must be in [0, 0.5] m"));
            }
        }
        if !(self.trust_region_rad.is_finite() && self.trust_region_rad > 0.0) {
            return Err((
                "safety.trust_region_rad",
                self.trust_region_rad,
                "must be > 0",
            ));
        }
        Ok(())
    }
}

/// The robot's base link, whose collision cylinder the wrist can fold onto.
pub const BASE_FRAME: &str = "iiwa_link_0";

/// The watched links (indices into [`WATCHED_FRAMES`]) kept off the base's cylinder: the
/// links that can touch another link inside the planner's joint ranges are links 5, 6 and
/// 7 against the base, found with MuJoCo on the plant's geometry (`tests/tests/
/// joint_ranges.rs` samples postures and fails on a pair that touches and is not kept
/// apart here); the flange with them.
pub const BASE_LINKS: [usize; 4] = [2, 3, 4, 5];

/// What a row keeps clear of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    Table,
    Floor,
    Obstacle(usize),
    /// The base link's collision cylinder ([`BASE_FRAME`]).
    Base,
}

/// What building one plan's rows found.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RowCounts {
    /// Rows written.
    pub rows: usize,
    /// Rows where braking itself is inside the margin (relaxed to "no worse than braking").
    pub relaxed: usize,
    /// Rows left out because the buffer was full (the least critical go first).
    pub dropped: usize,
}

/// Where the plan is sampled: `q_s = base + sum_k coef[k][j] a_kj` per joint.
#[derive(Debug, Clone)]
struct Sample {
    base: Vec<f64>,
    /// `coef[k * nq + j]`.
    coef: Vec<f64>,
}

/// A candidate row before selection: its lower bound on the clearance over what the plan
/// can reach (most critical first), its coefficients and bound.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    slack_bound: f64,
    slot: usize,
}

/// The links' geometry, the kinematics workspace and the row buffers; allocation-free once
/// built.
pub struct CartesianRows {
    pub settings: SafetySettings,
    surfaces: SupportSurfaces,
    frames: Vec<FrameId>,
    /// Each link's spheres: `spheres[link_spheres[l]..link_spheres[l + 1]]`.
    spheres: Vec<(FrameId, Vector3<f64>, f64)>,
    link_spheres: Vec<usize>,
    /// The base's collision cylinder in the world (fixed): placement, radius, half length.
    base: Option<(robot_model::Pose, f64, f64)>,
    data: Data,
    jacobians: Vec<Jacobian>,
    samples: Vec<Sample>,
    q: Vec<f64>,
    /// Candidate rows: coefficients (na each) and lower bounds, then the selection.
    candidate_rows: Vec<f64>,
    candidate_lower: Vec<f64>,
    candidate_relaxed: Vec<bool>,
    candidates: Vec<Candidate>,
    /// The rows handed to the QP.
    pub rows: CoupledRows,
}

/// A link's clearance from something (less the margin) and its gradient in q.
struct Clearance {
    value: f64,
    gradient: [f64; 7],
}

/// Signed distance of `p` to the axis-aligned box `[lo, hi]` and its gradient.
fn box_distance(p: &Vector3<f64>, lo: &[f64; 3], hi: &[f64; 3]) -> (f64, Vector3<f64>) {
    let mut outside = Vector3::zeros();
    let mut inside = f64::NEG_INFINITY;
    let mut inside_axis = (0, 1.0);
    for k in 0..3 {
        let (centre, half) = (0.5 * (lo[k] + hi[k]), 0.5 * (hi[k] - lo[k]));
        let d = p[k] - centre;
        let beyond = d.abs() - half;
        if beyond > 0.0 {
            outside[k] = beyond * d.signum();
        }
        if beyond > inside {
            inside = beyond;
            inside_axis = (k, if d >= 0.0 { 1.0 } else { -1.0 });
        }
    }
    let norm = outside.norm();
    if norm > 0.0 {
        (norm, outside / norm)
    } else {
        let mut g = Vector3::zeros();
        g[inside_axis.0] = inside_axis.1;
        (inside, g)
    }
}

/// Signed distance of `p` (in the cylinder's frame, axis z, centred) to a cylinder of
/// `radius` and `half_length`, and its gradient.
fn cylinder_distance(p: &Vector3<f64>, radius: f64, half_length: f64) -> (f64, Vector3<f64>) {
    let radial = (p.x * p.x + p.y * p.y).sqrt();
    let outward = if radial > 1e-12 {
        Vector3::new(p.x / radial, p.y / radial, 0.0)
    } else {
        Vector3::x()
    };
    let axial = Vector3::new(0.0, 0.0, if p.z >= 0.0 { 1.0 } else { -1.0 });
    let (dr, dz) = (radial - radius, p.z.abs() - half_length);
    if dr > 0.0 && dz > 0.0 {
        let norm = (dr * dr + dz * dz).sqrt();
        (norm, (outward * dr + axial * dz) / norm)
    } else if dr > dz {
        (dr, outward)
    } else {
        (dz, axial)
    }
}

impl CartesianRows {
    /// Room for this many rows in the QP (the most critical are kept when more are near).
    pub const CAPACITY: usize = 96;

    pub fn new(
        model: &Model,
        spec: &QpSpec,
        surfaces: SupportSurfaces,
        settings: SafetySettings,
    ) -> Result<Self, MissingFrames> {
        let frames = WATCHED_FRAMES
            .iter()
            .map(|name| model.frame_id(name))
            .collect::<Option<Vec<_>>>()
            .ok_or(MissingFrames)?;
        let mut spheres = Vec::new();
        let mut link_spheres = vec![0];
        for &frame in &frames {
            for s in covering_spheres(model, &[frame]) {
                spheres.push((s.frame, s.centre, s.radius));
            }
            link_spheres.push(spheres.len());
        }
        // The base is fixed to the world: its shape's placement is its frame's at any q.
        let base = model.frame_id(BASE_FRAME).and_then(|frame| {
            let mut data = Data::new(model);
            forward_kinematics(model, &mut data, &vec![0.0; model.nv()]);
            model
                .collisions
                .iter()
                .filter(|c| c.frame == frame)
                .find_map(|c| match c.shape {
                    robot_model::Shape::Cylinder { radius, length } => Some((
                        data.frame_in_world[frame.0].compose(&c.placement),
                        radius,
                        0.5 * length,
                    )),
                    _ => None,
                })
        });
        let (nq, m) = (spec.joints, spec.steps);
        let na = nq * m;
        let sample_count = 3 * m;
        let links = frames.len();
        // Per sample: every link against the table, the floor and up to 4 obstacles, and
        // the base.
        let per_sample = links * (2 + Self::MAX_OBSTACLES) + BASE_LINKS.len();
        let max_candidates = sample_count * per_sample;
        Ok(Self {
            settings,
            surfaces,
            jacobians: vec![Jacobian::zeros(model.nv()); links],
            frames,
            spheres,
            link_spheres,
            base,
            data: Data::new(model),
            samples: vec![
                Sample {
                    base: vec![0.0; nq],
                    coef: vec![0.0; na],
                };
                sample_count
            ],
            q: vec![0.0; nq],
            candidate_rows: vec![0.0; max_candidates * na],
            candidate_lower: vec![0.0; max_candidates],
            candidate_relaxed: vec![false; max_candidates],
            candidates: Vec::with_capacity(max_candidates),
            rows: CoupledRows::new(spec, Self::CAPACITY),
        })
    }

    /// The scene's surfaces the rows keep the links above.
    pub fn surfaces(&self) -> SupportSurfaces {
        self.surfaces
    }

    /// Replaces the scene's surfaces the rows keep the links above.
    pub fn set_surfaces(&mut self, surfaces: SupportSurfaces) {
        self.surfaces = surfaces;
    }

    /// Obstacles one plan can be kept clear of.
    pub const MAX_OBSTACLES: usize = 4;

    /// The samples for (q0, v0): knots 1..=steps, the intervals' midpoints, and the
    /// stopping point `q_k + tau v_k` of every knot k = 1..=steps (`tau` each joint's, all
    /// the same: [`QpSpec::stop_horizon`]), so that braking from any knot, and so from the
    /// state the next plan starts from, ends clear.
    fn place_samples(&mut self, spec: &QpSpec, q0: &[f64], v0: &[f64], stop_tau: &[f64]) {
        let (nq, m, dt) = (spec.joints, spec.steps, spec.dt);
        // a_k's share of q at time t (piecewise-constant acceleration).
        let share = |k: usize, t: f64| {
            let start = k as f64 * dt;
            if t <= start {
                0.0
            } else if t <= start + dt {
                0.5 * (t - start).powi(2)
            } else {
                0.5 * dt * dt + dt * (t - start - dt)
            }
        };
        // ... and of v.
        let v_share = |k: usize, t: f64| (t - k as f64 * dt).clamp(0.0, dt);
        for (s, sample) in self.samples.iter_mut().enumerate() {
            let (t, stop) = if s < m {
                ((s + 1) as f64 * dt, false)
            } else if s < 2 * m {
                ((s - m) as f64 * dt + 0.5 * dt, false)
            } else {
                ((s - 2 * m + 1) as f64 * dt, true)
            };
            for j in 0..nq {
                let tau = if stop { stop_tau[j] } else { 0.0 };
                sample.base[j] = q0[j] + v0[j] * (t + tau);
                for k in 0..m {
                    sample.coef[k * nq + j] = share(k, t) + tau * v_share(k, t);
                }
            }
        }
    }

    /// The clearance (less its margin) of link `l` from `surface` at the placed posture, and
    /// its gradient in q.
    fn clearance(&self, l: usize, surface: Surface, obstacles: &[Ellipsoid]) -> Clearance {
        let settings = &self.settings;
        let mut best = Clearance {
            value: f64::INFINITY,
            gradient: [0.0; 7],
        };
        let point_gradient = |l: usize, frame: FrameId, p: &Vector3<f64>, n: &Vector3<f64>| {
            let origin = self.data.frame_in_world[frame.0].translation;
            let jac = &self.jacobians[l];
            let mut g = [0.0; 7];
            for (j, gj) in g.iter_mut().enumerate().take(jac.ncols()) {
                let lin = Vector3::new(jac[(0, j)], jac[(1, j)], jac[(2, j)]);
                let ang = Vector3::new(jac[(3, j)], jac[(4, j)], jac[(5, j)]);
                *gj = n.dot(&(lin + ang.cross(&(p - origin))));
            }
            g
        };
        let (table_lo, table_hi) = self.surfaces.table_box();
        let mut consider = |value: f64, gradient: &dyn Fn() -> [f64; 7]| {
            if value < best.value {
                best.value = value;
                best.gradient = gradient();
            }
        };
        let frame = self.frames[l];
        let spheres = &self.spheres[self.link_spheres[l]..self.link_spheres[l + 1]];
        match surface {
            Surface::Table | Surface::Floor => {
                // The frame's origin at the planner's surface margin (the check after the
                // fact), the spheres at the shapes' margin.
                let origin = self.data.frame_in_world[frame.0].translation;
                let elements = spheres
                    .iter()
                    .map(|(f, c, r)| {
                        (
                            self.data.frame_in_world[f.0].transform_point(c),
                            r + settings.surface_margin_m,
                        )
                    })
                    .chain(std::iter::once((origin, self.surfaces.margin_m())));
                // The origin's table distance is to the table widened by the margin (the
                // check after the fact takes a frame over the widened footprint to be over
                // the table), so a plan that keeps these rows passes that check.
                let m = self.surfaces.margin_m();
                let (wide_lo, wide_hi) = (
                    [table_lo[0] - m, table_lo[1] - m, table_lo[2]],
                    [table_hi[0] + m, table_hi[1] + m, table_hi[2]],
                );
                for (i, (p, margin)) in elements.enumerate() {
                    let origin = i == spheres.len();
                    let (d, n) = match surface {
                        Surface::Table if origin => box_distance(&p, &wide_lo, &wide_hi),
                        Surface::Table => box_distance(&p, &table_lo, &table_hi),
                        _ => (p.z, Vector3::z()),
                    };
                    consider(d - margin, &|| point_gradient(l, frame, &p, &n));
                }
            }
            Surface::Obstacle(o) => {
                let (centre, axes) = &obstacles[o];
                for (f, c, r) in spheres {
                    let p = self.data.frame_in_world[f.0].transform_point(c);
                    let (d, n) = distance_outside(&p, centre, axes);
                    consider(d - r - settings.obstacle_margin_m, &|| {
                        point_gradient(l, frame, &p, &n)
                    });
                }
            }
            Surface::Base => {
                let Some((placement, radius, half_length)) = &self.base else {
                    return best;
                };
                let to_world = placement.rotation;
                for (f, c, r) in spheres {
                    let p = self.data.frame_in_world[f.0].transform_point(c);
                    let (d, n_local) = cylinder_distance(
                        &(to_world.transpose() * (p - placement.translation)),
                        *radius,
                        *half_length,
                    );
                    let n = to_world * n_local;
                    consider(d - r - settings.self_margin_m, &|| {
                        point_gradient(l, frame, &p, &n)
                    });
                }
            }
        }
        best
    }

    /// The clearances (less their margins) of every (link, surface) pair at the posture
    /// `q`, each with its gradient in q, handed to `visit`: what the rows keep
    /// non-negative, for one posture (e.g. whether a goal can be held at all). Allocation-free.
    pub fn posture_clearances(
        &mut self,
        model: &Model,
        q: &[f64],
        obstacles: &[Ellipsoid],
        visit: &mut dyn FnMut(f64, &[f64; 7]),
    ) {
        let obstacles = &obstacles[..obstacles.len().min(Self::MAX_OBSTACLES)];
        forward_kinematics(model, &mut self.data, q);
        for l in 0..self.frames.len() {
            frame_jacobian(model, &self.data, self.frames[l], &mut self.jacobians[l]);
        }
        for (l, surface) in self.pairs(obstacles.len()) {
            let c = self.clearance(l, surface, obstacles);
            visit(c.value, &c.gradient);
        }
    }

    /// Every (link, surface) pair a plan keeps clear of, with `obstacles` obstacles.
    fn pairs(&self, obstacles: usize) -> impl Iterator<Item = (usize, Surface)> + use<> {
        let links = WATCHED_FRAMES.len();
        let surfaces = (0..links).flat_map(move |l| {
            [Surface::Table, Surface::Floor]
                .into_iter()
                .chain((0..obstacles).map(Surface::Obstacle))
                .map(move |s| (l, s))
        });
        surfaces.chain(BASE_LINKS.iter().map(|&l| (l, Surface::Base)))
    }

    /// Writes the rows for a plan whose braking reference is `reference` (from the state
    /// at its knot 0) with stopping points `stop_tau` into `self.rows`, and returns what it
    /// found. Allocation-free.
    pub fn build(
        &mut self,
        model: &Model,
        spec: &QpSpec,
        reference: &BrakingReference,
        stop_tau: &[f64],
        obstacles: &[Ellipsoid],
    ) -> RowCounts {
        self.rows.clear();
        self.candidates.clear();
        self.rows.trust_region = Some(self.settings.trust_region_rad);
        if !self.settings.enabled {
            return RowCounts::default();
        }
        let obstacles = &obstacles[..obstacles.len().min(Self::MAX_OBSTACLES)];
        let (nq, m) = (spec.joints, spec.steps);
        let na = nq * m;
        let allowance = self.settings.linearisation_allowance_m;
        let trust_region = self.settings.trust_region_rad;
        self.place_samples(spec, &reference.q[..nq], &reference.v[..nq], stop_tau);
        for s in 0..self.samples.len() {
            // The reference's posture at this sample.
            self.place(model, spec, s, &reference.a);
            for l in 0..self.frames.len() {
                frame_jacobian(model, &self.data, self.frames[l], &mut self.jacobians[l]);
            }
            for (l, surface) in self.pairs(obstacles.len()) {
                let c = self.clearance(l, surface, obstacles);
                if !c.value.is_finite() {
                    continue;
                }
                // The farthest the plan can take each joint from the reference here: the
                // trust region (at a midpoint, plus what the interval's acceleration adds
                // between two knots), and |a - a_ref| <= 2 a_max per interval.
                let sample = &self.samples[s];
                // (A knot's stopping point but the last's: the trust region bounds the knot,
                // the acceleration bounds its velocity.)
                let midpoint = (m..2 * m).contains(&s);
                let early_stop = (2 * m..3 * m - 1).contains(&s);
                let reach: f64 = (0..nq)
                    .map(|j| {
                        let by_bounds: f64 = (0..m)
                            .map(|k| sample.coef[k * nq + j].abs() * 2.0 * spec.a_max[j])
                            .sum();
                        let extra = if midpoint {
                            0.5 * spec.a_max[j] * spec.dt * spec.dt
                        } else if early_stop {
                            let t = (s - 2 * m + 1) as f64 * spec.dt;
                            stop_tau[j] * 2.0 * spec.a_max[j] * t
                        } else {
                            0.0
                        };
                        c.gradient[j].abs() * by_bounds.min(trust_region + extra)
                    })
                    .sum();
                if c.value - reach > allowance {
                    continue;
                }
                let slot = self.candidates.len();
                if slot == self.candidate_lower.len() {
                    break;
                }
                // e(a) = e + sum g_j coef[k][j] (a - a_ref)_kj >= target.
                // Where braking keeps the margin the row asks for it (braking meets it, if
                // only just: a feasible start on the row); where braking itself is inside
                // it, no worse than braking. Counted as relaxed from 1 mm inside.
                // (No room below braking's value: a little per plan would let a resting arm
                // creep inwards plan after plan.)
                let (target, relaxed) = if c.value >= allowance {
                    (allowance, false)
                } else {
                    (c.value, c.value < allowance - 1e-3)
                };
                let row = &mut self.candidate_rows[slot * na..(slot + 1) * na];
                let mut at_reference = 0.0;
                for k in 0..m {
                    for j in 0..nq {
                        let i = k * nq + j;
                        row[i] = c.gradient[j] * sample.coef[i];
                        at_reference += row[i] * reference.a[i];
                    }
                }
                self.candidate_lower[slot] = target - c.value + at_reference;
                self.candidate_relaxed[slot] = relaxed;
                self.candidates.push(Candidate {
                    slack_bound: c.value - reach,
                    slot,
                });
            }
        }
        let keep = self.candidates.len().min(self.rows.capacity());
        if keep < self.candidates.len() {
            self.candidates
                .select_nth_unstable_by(keep, |a, b| a.slack_bound.total_cmp(&b.slack_bound));
        }
        let mut counts = RowCounts {
            dropped: self.candidates.len() - keep,
            ..RowCounts::default()
        };
        for candidate in &self.candidates[..keep] {
            let slot = candidate.slot;
            let Some((row, lower)) = self.rows.push() else {
                break;
            };
            row.copy_from_slice(&self.candidate_rows[slot * na..(slot + 1) * na]);
            *lower = self.candidate_lower[slot];
            counts.rows += 1;
            counts.relaxed += usize::from(self.candidate_relaxed[slot]);
        }
        counts
    }

    /// The plan's true clearances at the samples, against the margins: `false` where a
    /// (link, surface) pair comes closer than its margin at a sample and closer than the
    /// braking reference does there (the linear model missed it). `accelerations` are the
    /// plan's, `a[t * nq + j]`; `build` placed the samples. Allocation-free.
    pub fn verify(
        &mut self,
        model: &Model,
        spec: &QpSpec,
        accelerations: &[f64],
        reference: &BrakingReference,
        obstacles: &[Ellipsoid],
    ) -> bool {
        if !self.settings.enabled {
            return true;
        }
        let obstacles = &obstacles[..obstacles.len().min(Self::MAX_OBSTACLES)];
        let mut braking = [0.0f64; 64];
        for s in 0..self.samples.len() {
            self.place(model, spec, s, accelerations);
            let plan_clear = self
                .pairs(obstacles.len())
                .all(|(l, surface)| self.clearance(l, surface, obstacles).value >= 0.0);
            if plan_clear {
                continue;
            }
            for (i, (l, surface)) in self.pairs(obstacles.len()).enumerate() {
                let value = self.clearance(l, surface, obstacles).value;
                braking[i.min(63)] = value;
            }
            let plan_values = braking;
            self.place(model, spec, s, &reference.a);
            for (i, (l, surface)) in self.pairs(obstacles.len()).enumerate() {
                let brake = self.clearance(l, surface, obstacles).value;
                if plan_values[i.min(63)] < brake.min(0.0) - 1e-6 {
                    return false;
                }
            }
        }
        true
    }

    /// Puts the kinematics at sample `s` of the plan with accelerations `a` (its
    /// Jacobians are left as they were: only clearances are read after this).
    fn place(&mut self, model: &Model, spec: &QpSpec, s: usize, a: &[f64]) {
        let (nq, m) = (spec.joints, spec.steps);
        let sample = &self.samples[s];
        for j in 0..nq {
            self.q[j] = sample.base[j]
                + (0..m)
                    .map(|k| sample.coef[k * nq + j] * a[k * nq + j])
                    .sum::<f64>();
        }
        forward_kinematics(model, &mut self.data, &self.q);
    }
}

/// What one solve of the [`SafeQp`] did, for the counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SolveReport {
    pub rows: RowCounts,
    /// The per-joint solution broke a Cartesian row: the coupled QP was solved.
    pub coupled: bool,
    /// The coupled QP did not settle: the plan is the braking reference.
    pub fallback: bool,
    /// The plan's true clearances broke a margin the linear rows kept: the plan is the
    /// braking reference.
    pub verify_failed: bool,
}

/// Where each counter sits in [`SolveReport::counts`] (and [`SOLVE_COUNTS`]).
pub mod solve_count {
    realtime::name_table! {
        /// What [`super::SolveReport::counts`] counts, in its order.
        pub const NAMES = [
            pub WITH_ROWS => "plans with Cartesian rows",
            pub RELAXED => "plans with relaxed Cartesian rows (braking inside a margin)",
            pub COUPLED => "coupled QP solves",
            pub QP_FALLBACK => "braking fallbacks (the coupled QP did not settle)",
            pub CLEARANCE_FALLBACK => "braking fallbacks (a true clearance broke a margin)",
            pub DROPPED => "Cartesian rows left out (buffer full)",
        ];
    }
}

/// What [`SolveReport::counts`] counts, in its order ([`solve_count`]).
pub use solve_count::NAMES as SOLVE_COUNTS;

impl SolveReport {
    /// This solve's share of each [`SOLVE_COUNTS`] counter.
    pub fn counts(&self) -> [u64; SOLVE_COUNTS.len()] {
        let mut c = [0; SOLVE_COUNTS.len()];
        c[solve_count::WITH_ROWS] = u64::from(self.rows.rows > 0);
        c[solve_count::RELAXED] = u64::from(self.rows.relaxed > 0);
        c[solve_count::COUPLED] = u64::from(self.coupled);
        c[solve_count::QP_FALLBACK] = u64::from(self.fallback);
        c[solve_count::CLEARANCE_FALLBACK] = u64::from(self.verify_failed);
        c[solve_count::DROPPED] = self.rows.dropped as u64;
        c
    }
}

/// The trajectory QP with the Cartesian rows: what the planner, the evaluation's baselines
/// and the data generation all solve, so every label comes from the QP the planner runs.
/// Allocation-free once built.
pub struct SafeQp {
    qp: trajectory_qp::CondensedQp,
    pub ws: trajectory_qp::CondensedWorkspace,
    pub cartesian: CartesianRows,
    reference: BrakingReference,
    stop_tau: Vec<f64>,
    pub last: SolveReport,
}

impl SafeQp {
    pub fn new(
        model: &Model,
        spec: QpSpec,
        surfaces: SupportSurfaces,
        settings: SafetySettings,
    ) -> Result<Self, SafeQpError> {
        if let Err((field, value, why)) = settings.check() {
            return Err(SafeQpError::Settings { field, value, why });
        }
        let cartesian = CartesianRows::new(model, &spec, surfaces, settings)?;
        let qp = trajectory_qp::CondensedQp::new(spec)?;
        let spec = qp.spec();
        Ok(Self {
            ws: qp.workspace_with_rows(CartesianRows::CAPACITY),
            reference: BrakingReference::new(spec),
            stop_tau: vec![0.0; spec.joints],
            cartesian,
            qp,
            last: SolveReport::default(),
        })
    }

    pub fn spec(&self) -> &QpSpec {
        self.qp.spec()
    }

    /// Solves from (q0, v0) for the cost (w, x_nom) with the rows for `obstacles`; the
    /// solution is in `self.ws.solution`, what happened in `self.last`. Allocation-free.
    pub fn solve(
        &mut self,
        model: &Model,
        q0: &[f64],
        v0: &[f64],
        w: &[f64],
        x_nom: &[f64],
        obstacles: &[Ellipsoid],
    ) -> Result<&trajectory_qp::condensed::CondensedSolution, trajectory_qp::QpError> {
        let spec = self.qp.spec();
        if q0.len() != spec.joints || v0.len() != spec.joints {
            return Err(trajectory_qp::QpError::WrongLength {
                what: "state",
                expected: spec.joints,
                found: q0.len().min(v0.len()),
            });
        }
        if q0.iter().chain(v0).any(|x| !x.is_finite()) {
            return Err(trajectory_qp::QpError::NotFinite { what: "state" });
        }
        spec.braking_reference(q0, v0, &mut self.reference);
        self.stop_tau
            .fill(spec.braking_horizon(v0, &self.reference));
        let rows = self
            .cartesian
            .build(model, spec, &self.reference, &self.stop_tau, obstacles);
        self.qp
            .solve_coupled_in(&mut self.ws, q0, v0, w, x_nom, Some(&self.cartesian.rows))?;
        let verify = |this: &mut Self| {
            this.ws.solution.fallback
                || this.cartesian.verify(
                    model,
                    this.qp.spec(),
                    &this.ws.solution.a,
                    &this.reference,
                    obstacles,
                )
        };
        let mut verified = verify(self);
        if !verified && !self.ws.solution.coupled && !self.cartesian.rows.is_empty() {
            // Far from the reference the linear rows can miss: once more within the trust
            // region (the coupled QP).
            self.qp
                .solve_coupled_anyway(&mut self.ws, &self.cartesian.rows)?;
            verified = verify(self);
        }
        let (coupled, fallback) = (self.ws.solution.coupled, self.ws.solution.fallback);
        if !verified {
            self.qp.take_braking(&mut self.ws);
        }
        self.last = SolveReport {
            rows,
            coupled,
            fallback,
            verify_failed: !verified,
        };
        Ok(&self.ws.solution)
    }

    /// `dL/dw`, `dL/dx_nom` at the last solve (its rows held).
    pub fn backward(
        &self,
        w: &[f64],
        x_nom: &[f64],
        dl_dx: &[f64],
    ) -> trajectory_qp::condensed::CostGradient {
        self.qp.backward_coupled(
            w,
            x_nom,
            &self.ws.solution,
            Some(&self.cartesian.rows),
            dl_dx,
        )
    }
}

/// Why a [`SafeQp`] could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum SafeQpError {
    #[error(transparent)]
    Qp(#[from] trajectory_qp::QpError),
    #[error(transparent)]
    MissingFrames(#[from] MissingFrames),
    #[error("{field} = {value}: {why}")]
    Settings {
        field: &'static str,
        value: f64,
        why: &'static str,
    },
}
