//! The bi-level problem of one sample: find the QP cost (w, x_nom) whose solution minimises
//! the task loss, by Adam through the differentiable QP, with the reference's stopping rules
//! (loss below 0.03, or a change below 5e-4 between iterations, or 100 iterations); and a
//! task run "in MPC fashion": 20 such solves, each from the last knot of the previous
//! solution, accepted when the flange ends within 5 cm of the goal (and, for a pose, within
//! the rotation tolerance; with an obstacle, without any watched frame ever inside it) and
//! no knot took a watched frame below the table's or the floor's margin (the planner would
//! refuse such a plan).
//! Each solve gives one training sample (state, goal) -> (w*, x_nom*).
//!
//! With a via point (the reference's help for obstacle data: a point above the obstacle)
//! the solves aim at it until the flange comes within [`BilevelConfig::via_reached`] of
//! it, and at the goal after that; the samples still record the real goal, so the network
//! learns to go over the obstacle without being told the via point.

use rand::{Rng, SeedableRng};
use robot_model::Model;

use planner::goal::Goal;
use planner::obstacle::{Ellipsoid, MissingFrames};
use planner::safety::{SafeQp, SafeQpError, SafetySettings};
use planner::surfaces::SupportSurfaces;
use trajectory_qp::qp::{QpError, QpSpec};

use crate::task::{ObstacleBarrier, ReachingLoss, SurfaceBarrier};

#[derive(Debug, Clone, PartialEq)]
pub struct BilevelConfig {
    pub learning_rate: f64,
    pub max_iterations: usize,
    pub loss_stop: f64,
    pub change_stop: f64,
    /// Solves per task (MPC steps).
    pub mpc_steps: usize,
    /// A task is kept when the flange ends this close to the goal (m).
    pub accept_distance: f64,
    /// Initial x_nom entries.
    pub x_nom_init: f64,
    /// Initial w entries: this value, or uniform in [0, 1) when `None` (the reference).
    pub w_init: Option<f64>,
    /// A pose task is kept when the flange's rotation error ends below this (rad).
    pub accept_rotation: f64,
    /// The via point counts as passed this close to it (m).
    pub via_reached: f64,
    /// The Cartesian rows of the QP the solves run (the planner's `[safety]`, so every
    /// label comes from the QP the planner runs).
    pub safety: SafetySettings,
}

impl Default for BilevelConfig {
    /// The reference settings.
    fn default() -> Self {
        Self {
            learning_rate: 0.1,
            max_iterations: 100,
            loss_stop: 0.03,
            change_stop: 5e-4,
            mpc_steps: 20,
            accept_distance: 0.05,
            x_nom_init: 0.05,
            w_init: None,
            accept_rotation: 0.2,
            via_reached: 0.1,
            safety: SafetySettings::default(),
        }
    }
}

/// The loss the upper level minimises: reaching, with an obstacle barrier if given, and
/// the support surfaces' barrier.
pub struct TaskLoss {
    pub reach: ReachingLoss,
    pub barrier: Option<ObstacleBarrier>,
    pub surfaces: SurfaceBarrier,
    /// Aim here first (see the module doc).
    pub via_point: Option<[f64; 3]>,
}

impl TaskLoss {
    /// The upper-level loss for `goal` (with the barrier of its obstacle, if any) over the
    /// scene's support `surfaces`.
    pub fn for_goal(
        goal: &Goal,
        model: &Model,
        surfaces: SupportSurfaces,
    ) -> Result<Self, MissingFrames> {
        let reach = match goal.orientation {
            Some(r) => ReachingLoss::pose(
                model,
                &robot_model::Pose::new(r, nalgebra::Vector3::from(goal.position)),
            ),
            None => ReachingLoss::new(model, goal.position),
        };
        let barrier = match goal.obstacle {
            Some(o) => Some(ObstacleBarrier::new(
                model,
                vec![(o.centre, [o.radius; 3])],
            )?),
            None => None,
        };
        Ok(Self {
            reach,
            barrier,
            surfaces: SurfaceBarrier::new(model, surfaces)?,
            via_point: None,
        })
    }

    /// Points the reaching loss at the via point `via` while the flange at posture `q` is
    /// not yet within `reached` of it, and at `goal` once it has been (then `via` is
    /// cleared for good): the obstacle task's help, the same in data generation, the
    /// expert's online solves and the DAgger labels. Point it back at `goal` after the solve.
    pub fn aim(
        &mut self,
        model: &Model,
        via: &mut Option<[f64; 3]>,
        goal: [f64; 3],
        q: &[f64],
        reached: f64,
    ) {
        if let Some(point) = *via {
            self.reach.goal = point;
            if self.reach.distance(model, q) < reached {
                *via = None;
            }
        }
        self.reach.goal = via.unwrap_or(goal);
    }

    pub fn loss_and_gradient(
        &mut self,
        model: &Model,
        spec: &QpSpec,
        x: &[f64],
        grad: &mut [f64],
    ) -> f64 {
        let mut loss = self.reach.loss_and_gradient(model, spec, x, grad);
        if let Some(barrier) = &mut self.barrier {
            loss += barrier.add_loss_and_gradient(model, spec, x, grad);
        }
        loss + self.surfaces.add_loss_and_gradient(model, spec, x, grad)
    }

    /// The obstacles the plans keep clear of (the QP's Cartesian rows).
    pub fn obstacles(&self) -> &[Ellipsoid] {
        self.barrier.as_ref().map_or(&[], |b| b.obstacles())
    }
}

/// One bi-level solve's result.
#[derive(Debug, Clone, PartialEq)]
pub struct StepResult {
    pub w: Vec<f64>,
    pub x_nom: Vec<f64>,
    /// The QP's solution for (w, x_nom).
    pub x: Vec<f64>,
    pub loss: f64,
    pub iterations: usize,
    /// Time the solve took (for the offline evaluation's comparison).
    pub solve_ns: u64,
}

/// One task's samples and outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskResult {
    /// Per MPC step: the state it started from (q, v) and its solve.
    pub steps: Vec<(Vec<f64>, Vec<f64>, StepResult)>,
    pub final_distance: f64,
    /// Rotation error at the end (rad; 0 without a goal orientation).
    pub final_rotation: f64,
    /// Smallest obstacle clearance over every knot of every solve (m; infinite without
    /// an obstacle).
    pub min_clearance: f64,
    /// A knot took a watched frame below the surface margin (as the planner checks it).
    pub below_surface: bool,
    pub accepted: bool,
}

/// The bi-level solver: Adam on the cost through the planner's own QP, with its Cartesian
/// rows ([`SafeQp`] with [`BilevelConfig::safety`]: what the planner and the evaluation run).
pub struct BilevelSolver {
    pub config: BilevelConfig,
    qp: SafeQp,
    grad_x: Vec<f64>,
}

impl BilevelSolver {
    /// The solver of `spec` for `model` in the scene of `surfaces` (each task's own
    /// surfaces replace them at its solves).
    pub fn new(
        model: &Model,
        spec: QpSpec,
        surfaces: SupportSurfaces,
        config: BilevelConfig,
    ) -> Result<Self, SafeQpError> {
        let n = spec.vars();
        Ok(Self {
            qp: SafeQp::new(model, spec, surfaces, config.safety)?,
            config,
            grad_x: vec![0.0; n],
        })
    }

    pub fn spec(&self) -> &QpSpec {
        self.qp.spec()
    }

    /// Adam on (w, x_nom) for the state (q0, v0).
    pub fn solve_step(
        &mut self,
        model: &Model,
        task: &mut TaskLoss,
        q0: &[f64],
        v0: &[f64],
        rng: &mut impl Rng,
    ) -> Result<StepResult, QpError> {
        let n = self.qp.spec().vars();
        let cfg = &self.config;
        let params: Vec<f64> = (0..n)
            .map(|_| cfg.w_init.unwrap_or_else(|| rng.random_range(0.0..1.0)))
            .chain(std::iter::repeat_n(cfg.x_nom_init, n))
            .collect();
        self.solve_step_from(model, task, q0, v0, params)
    }

    /// As [`BilevelSolver::solve_step`], with Adam starting from the cost `params`
    /// (`[w, x_nom]`), e.g. a network's prediction: the result is then the optimum nearest
    /// to it that the stopping rules reach.
    pub fn solve_step_from(
        &mut self,
        model: &Model,
        task: &mut TaskLoss,
        q0: &[f64],
        v0: &[f64],
        mut params: Vec<f64>,
    ) -> Result<StepResult, QpError> {
        let started = std::time::Instant::now();
        let n = self.qp.spec().vars();
        assert_eq!(params.len(), 2 * n, "a cost [w, x_nom]");
        let cfg = self.config.clone();
        let (mut m, mut v) = (vec![0.0; 2 * n], vec![0.0; 2 * n]);
        let (beta1, beta2, eps) = (0.9f64, 0.999f64, 1e-8);
        let mut previous = f64::INFINITY;
        let mut best: Option<StepResult> = None;
        self.qp.cartesian.set_surfaces(task.surfaces.surfaces);
        for iteration in 1..=cfg.max_iterations {
            let (w, x_nom) = params.split_at(n);
            let x = self
                .qp
                .solve(model, q0, v0, w, x_nom, task.obstacles())?
                .x
                .clone();
            let loss = task.loss_and_gradient(model, self.qp.spec(), &x, &mut self.grad_x);
            if best.as_ref().is_none_or(|b| loss < b.loss) {
                best = Some(StepResult {
                    w: w.to_vec(),
                    x_nom: x_nom.to_vec(),
                    x: x.clone(),
                    loss,
                    iterations: iteration,
                    solve_ns: 0,
                });
            }
            if loss < cfg.loss_stop || (previous - loss).abs() < cfg.change_stop {
                break;
            }
            previous = loss;
            let grad = self.qp.backward(w, x_nom, &self.grad_x);
            let t = iteration as i32;
            for (k, g) in grad.w.iter().chain(&grad.x_nom).enumerate() {
                m[k] = beta1 * m[k] + (1.0 - beta1) * g;
                v[k] = beta2 * v[k] + (1.0 - beta2) * g * g;
                let m_hat = m[k] / (1.0 - beta1.powi(t));
                let v_hat = v[k] / (1.0 - beta2.powi(t));
                params[k] -= cfg.learning_rate * m_hat / (v_hat.sqrt() + eps);
            }
        }
        let mut best = best.expect("at least one iteration ran");
        best.solve_ns = started.elapsed().as_nanos() as u64;
        Ok(best)
    }

    /// The via point among `candidates` (or none) with which a task from (q0, v0) ends
    /// best, each rolled out as [`Self::run_task`] does (on the QP's own dynamics, every
    /// roll-out with a generator seeded by `seed`): the roll-outs that never enter the
    /// obstacle and never take a frame below the surface margin first, then the smallest
    /// final distance. The expert's way out of the local minima of a single via point
    /// (from above an obstacle to below it, going over it leads nowhere).
    pub fn best_via(
        &mut self,
        model: &Model,
        task: &mut TaskLoss,
        q0: &[f64],
        v0: &[f64],
        candidates: &[[f64; 3]],
        seed: u64,
    ) -> Result<Option<[f64; 3]>, QpError> {
        let kept = task.via_point;
        let mut best: Option<(bool, f64, Option<[f64; 3]>)> = None;
        for via in candidates.iter().copied().map(Some).chain([None]) {
            task.via_point = via;
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
            let result = self.run_task(model, task, q0, v0, &mut rng);
            if result.is_err() {
                task.via_point = kept;
            }
            let result = result?;
            let unsafe_run = result.min_clearance <= 0.0 || result.below_surface;
            let better = best.as_ref().is_none_or(|(b_unsafe, b_distance, _)| {
                (unsafe_run, result.final_distance) < (*b_unsafe, *b_distance)
            });
            if better {
                best = Some((unsafe_run, result.final_distance, via));
            }
        }
        task.via_point = kept;
        Ok(best.and_then(|(_, _, via)| via))
    }

    /// A task in MPC fashion from (q0, v0): each solve starts from the last knot of the
    /// previous one.
    pub fn run_task(
        &mut self,
        model: &Model,
        task: &mut TaskLoss,
        q0: &[f64],
        v0: &[f64],
        rng: &mut impl Rng,
    ) -> Result<TaskResult, QpError> {
        let spec = self.qp.spec().clone();
        let nq = spec.joints;
        let goal = task.reach.goal;
        let mut via = task.via_point;
        let (mut q, mut v) = (q0.to_vec(), v0.to_vec());
        let mut steps = Vec::with_capacity(self.config.mpc_steps);
        let mut min_clearance = f64::INFINITY;
        let mut below_surface = false;
        for _ in 0..self.config.mpc_steps {
            task.aim(model, &mut via, goal, &q, self.config.via_reached);
            let result = self.solve_step(model, task, &q, &v, rng);
            task.reach.goal = goal;
            let result = result?;
            if let Some(barrier) = &mut task.barrier {
                for t in 0..=spec.steps {
                    let qi = spec.q(t, 0);
                    min_clearance =
                        min_clearance.min(barrier.clearance(model, &result.x[qi..qi + nq]));
                }
            }
            below_surface |= task.surfaces.plan_goes_below(model, &spec, &result.x);
            let qi = spec.q(spec.steps, 0);
            let vi = spec.v(spec.steps, 0);
            let (next_q, next_v) = (
                result.x[qi..qi + nq].to_vec(),
                result.x[vi..vi + nq].to_vec(),
            );
            steps.push((q, v, result));
            q = next_q;
            v = next_v;
        }
        let (final_distance, final_rotation) = task.reach.errors(model, &q);
        Ok(TaskResult {
            steps,
            final_distance,
            final_rotation,
            min_clearance,
            below_surface,
            accepted: final_distance <= self.config.accept_distance
                && final_rotation <= self.config.accept_rotation
                && min_clearance > 0.0
                && !below_surface,
        })
    }
}
