//! One planning step of the online loop, allocation-free: the QPNet predicts the QP's cost
//! from the measured state and the goal, the QP with its hard Cartesian rows
//! ([`crate::safety::SafeQp`]: the table, the floor, the obstacle, the base, whatever the
//! cost) is solved on it, and the plan is built and checked before anything is published.
//!
//! Checks on the way in: finite state, a finite goal inside the workspace. Checks on the
//! way out: every number finite, every acceleration within its bound (to 1e-9 rad/s^2),
//! knot 0 equal to the measured state, and the knots equal to the QP's solution (the
//! plan's discretisation is the QP's, so they must agree to rounding). The checks after
//! the fact stay as they were before the QP knew the scene, and are counted: with an
//! obstacle, no knot may put a watched frame (the links of joints 3..7 and the flange)
//! inside it; goals below the margin above the support surfaces (the table top, the
//! floor, from the scene file) are refused, and so is a plan with a knot that brings a
//! watched frame below it. The QP's rows keep the frames' origins at that margin by the
//! check's own measure, so a plan it refuses is one whose rows had to be relaxed.

use shm_schema::messages::{JOINTS, PLAN_MAX_KNOTS, Plan, RobotState, source};

use robot_model::Model;

use trajectory_qp::qp::{QpError, QpSpec};

use crate::config::Workspace;
use crate::goal::{Goal, TaskKind};
use crate::obstacle::{MissingFrames, ObstacleClearance, knot_enters};
use crate::qpnet::QpNet;
use crate::safety::{SafeQp, SafeQpError, SafetySettings, SolveReport};
use crate::surfaces::SupportSurfaces;

/// Why a step published nothing. Each has a counter in the planner process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// The robot state has NaN or infinite values.
    StateNotFinite,
    /// The goal (or obstacle) has NaN or infinite values.
    GoalNotFinite,
    /// The goal lies outside the workspace.
    GoalOutsideWorkspace(&'static str),
    /// The QP failed (not converged).
    SolveFailed,
    /// The plan failed a check before publication.
    PlanCheckFailed(&'static str),
    /// A knot of the plan puts a watched frame inside the obstacle.
    PlanEntersObstacle,
    /// A knot of the plan brings a watched frame below the margin over the table or floor.
    PlanBelowSurface,
}

impl Refusal {
    pub fn describe(&self) -> &'static str {
        match self {
            Refusal::StateNotFinite => "robot state not finite",
            Refusal::GoalNotFinite => "goal not finite",
            Refusal::GoalOutsideWorkspace(why) => why,
            Refusal::SolveFailed => "QP not solved",
            Refusal::PlanCheckFailed(why) => why,
            Refusal::PlanEntersObstacle => "plan would enter the obstacle",
            Refusal::PlanBelowSurface => "plan would go below the table or floor margin",
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum MpcError {
    #[error(transparent)]
    Qp(#[from] QpError),
    #[error(transparent)]
    MissingFrames(#[from] MissingFrames),
    #[error(transparent)]
    Safety(#[from] SafeQpError),
}

/// Time the step's parts took (ns).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StepTiming {
    pub network_ns: u64,
    pub qp_ns: u64,
}

/// Tolerance of the acceleration bound check (rad/s^2): the active-set solution sits on
/// its bounds exactly, up to rounding.
pub const BOUND_TOLERANCE: f64 = 1e-9;

pub struct MpcStep {
    net: QpNet,
    qp: SafeQp,
    /// The goal's obstacle, as the Cartesian rows take it (one slot, overwritten per plan).
    obstacles: [crate::obstacle::Ellipsoid; 1],
    workspace: Workspace,
    input: Vec<f64>,
    output: Vec<f64>,
    accelerations: [[f64; JOINTS]; PLAN_MAX_KNOTS - 1],
    robot: Model,
    clearance: ObstacleClearance,
    surfaces: SupportSurfaces,
}

impl MpcStep {
    /// The step for `net` (which must be made for `spec`, checked at its load) on `robot`,
    /// with the default Cartesian margins ([`SafetySettings::default`]).
    pub fn new(
        net: QpNet,
        spec: QpSpec,
        workspace: Workspace,
        surfaces: SupportSurfaces,
        robot: Model,
    ) -> Result<Self, MpcError> {
        Self::with_safety(
            net,
            spec,
            workspace,
            surfaces,
            robot,
            SafetySettings::default(),
        )
    }

    /// As [`MpcStep::new`], with the Cartesian rows' settings `safety`.
    pub fn with_safety(
        net: QpNet,
        spec: QpSpec,
        workspace: Workspace,
        surfaces: SupportSurfaces,
        robot: Model,
        safety: SafetySettings,
    ) -> Result<Self, MpcError> {
        if spec.joints != JOINTS || spec.steps + 1 > PLAN_MAX_KNOTS {
            return Err(MpcError::Qp(QpError::BadSpec(format!(
                "the plan message holds {JOINTS} joints and {PLAN_MAX_KNOTS} knots; the QP has {} joints and {} knots",
                spec.joints,
                spec.steps + 1
            ))));
        }
        let qp = SafeQp::new(&robot, spec, surfaces, safety)?;
        // One obstacle slot, overwritten per plan (no allocation).
        let clearance = ObstacleClearance::new(&robot, vec![([0.0; 3], [1.0; 3])])?;
        Ok(Self {
            input: vec![0.0; net.meta.input_width],
            output: vec![0.0; net.meta.output_width],
            obstacles: [([0.0; 3], [1.0; 3])],
            qp,
            net,
            workspace,
            accelerations: [[0.0; JOINTS]; PLAN_MAX_KNOTS - 1],
            robot,
            clearance,
            surfaces,
        })
    }

    pub fn task(&self) -> TaskKind {
        self.net.task()
    }

    pub fn spec(&self) -> &QpSpec {
        self.qp.spec()
    }

    /// The Cartesian rows' settings its QP runs (so an expert beside it can run the same).
    pub fn safety(&self) -> SafetySettings {
        self.qp.cartesian.settings
    }

    /// What the last plan's QP did (its Cartesian rows, the coupled solve, fallbacks).
    pub fn last_solve(&self) -> SolveReport {
        self.qp.last
    }

    /// Plans from `state` towards `goal` into `plan` (its seq, times and source are the
    /// caller's to set): the network predicts the QP's cost. Allocation-free.
    pub fn plan(
        &mut self,
        state: &RobotState,
        goal: &Goal,
        plan: &mut Plan,
        clock: &mut dyn FnMut() -> u64,
    ) -> Result<StepTiming, Refusal> {
        self.check_state_inputs(state, goal)?;
        let started = clock();
        self.predict_checked(state, goal);
        let predicted = clock();
        self.solve_and_check(state, goal, plan)?;
        let solved = clock();
        Ok(StepTiming {
            network_ns: predicted - started,
            qp_ns: solved - predicted,
        })
    }

    /// The QP cost `[w, x_nom]` the network predicts for `state` and `goal`, after the
    /// same checks on the way in as [`MpcStep::plan`], without solving the QP (a start for
    /// a refinement of the cost, which then plans with [`MpcStep::plan_from_cost`]).
    /// Allocation-free.
    pub fn predict_cost(&mut self, state: &RobotState, goal: &Goal) -> Result<&[f64], Refusal> {
        self.check_state_inputs(state, goal)?;
        Ok(self.predict_checked(state, goal))
    }

    /// The checks on the way in of a network that reads the state and the goal.
    fn check_state_inputs(&mut self, state: &RobotState, goal: &Goal) -> Result<(), Refusal> {
        self.check_inputs(state, goal)?;
        if self.net.meta.embedding.is_some() {
            return Err(Refusal::PlanCheckFailed(
                "a vision network plans from an embedding",
            ));
        }
        Ok(())
    }

    /// The network's prediction into `self.output`, after [`Self::check_state_inputs`].
    fn predict_checked(&mut self, state: &RobotState, goal: &Goal) -> &[f64] {
        goal.write_input(&state.q, &state.v, &mut self.input);
        self.net.predict(&self.input, &mut self.output);
        &self.output[..2 * self.qp.spec().vars()]
    }

    /// As [`MpcStep::plan`] for a vision network: it reads the perception encoder's image
    /// `embedding` in place of the goal's features; `goal` is the encoder's estimate of the
    /// cube (for the checks on the way in and out, not for the network). Allocation-free.
    pub fn plan_from_embedding(
        &mut self,
        state: &RobotState,
        goal: &Goal,
        embedding: &[f32],
        plan: &mut Plan,
        clock: &mut dyn FnMut() -> u64,
    ) -> Result<StepTiming, Refusal> {
        self.check_inputs(state, goal)?;
        let nq = state.q.len();
        if self.net.meta.embedding.map(|e| e.width) != Some(embedding.len())
            || self.input.len() != 2 * nq + embedding.len()
        {
            return Err(Refusal::PlanCheckFailed(
                "embedding of the wrong size for the network",
            ));
        }
        if embedding.iter().any(|x| !x.is_finite()) {
            return Err(Refusal::GoalNotFinite);
        }
        let started = clock();
        self.input[..nq].copy_from_slice(&state.q);
        self.input[nq..2 * nq].copy_from_slice(&state.v);
        for (i, e) in self.input[2 * nq..].iter_mut().zip(embedding) {
            *i = *e as f64;
        }
        self.net.predict(&self.input, &mut self.output);
        let predicted = clock();
        self.solve_and_check(state, goal, plan)?;
        plan.source = source::VISION;
        let solved = clock();
        Ok(StepTiming {
            network_ns: predicted - started,
            qp_ns: solved - predicted,
        })
    }

    /// The image embedding the network reads, if it is a vision network.
    pub fn embedding_input(&self) -> Option<crate::qpnet::EmbeddingInput> {
        self.net.meta.embedding
    }

    /// As [`MpcStep::plan`], with the QP's cost `(w, x_nom)` given instead of predicted (the
    /// evaluation's baselines: the bi-level optimiser online, a fixed cost), so their plans
    /// pass the same QP and the same checks. Returns the QP's time (ns).
    pub fn plan_from_cost(
        &mut self,
        state: &RobotState,
        goal: &Goal,
        w: &[f64],
        x_nom: &[f64],
        plan: &mut Plan,
        clock: &mut dyn FnMut() -> u64,
    ) -> Result<u64, Refusal> {
        self.check_inputs(state, goal)?;
        let n = self.qp.spec().vars();
        if w.len() != n || x_nom.len() != n {
            return Err(Refusal::PlanCheckFailed("cost of the wrong size"));
        }
        let started = clock();
        self.output[..n].copy_from_slice(w);
        self.output[n..2 * n].copy_from_slice(x_nom);
        self.solve_and_check(state, goal, plan)?;
        Ok(clock() - started)
    }

    /// Whether `p` lies below the margin over the table top or the floor (where a goal is
    /// refused as too low).
    pub fn below_surface_margin(&self, p: &[f64; 3]) -> bool {
        !self.surfaces.is_clear(&(*p).into())
    }

    /// The checks on the way in: a finite state, a finite goal inside the workspace. (Also
    /// forgets the last solve's report: a step refused here solves nothing.)
    fn check_inputs(&mut self, state: &RobotState, goal: &Goal) -> Result<(), Refusal> {
        self.qp.last = SolveReport::default();
        if state.q.iter().chain(&state.v).any(|x| !x.is_finite()) {
            return Err(Refusal::StateNotFinite);
        }
        let obstacle_finite = goal
            .obstacle
            .is_none_or(|o| o.centre.iter().all(|x| x.is_finite()) && o.radius.is_finite());
        let orientation_finite = goal
            .orientation
            .is_none_or(|r| r.iter().all(|x| x.is_finite()));
        if !(goal.position.iter().all(|x| x.is_finite()) && obstacle_finite && orientation_finite) {
            return Err(Refusal::GoalNotFinite);
        }
        self.workspace
            .check(&goal.position)
            .map_err(Refusal::GoalOutsideWorkspace)?;
        if self.below_surface_margin(&goal.position) {
            return Err(Refusal::GoalOutsideWorkspace(crate::config::TOO_LOW));
        }
        Ok(())
    }

    /// Solves the QP on the cost in `self.output`, builds `plan` from its solution, and
    /// checks it (the checks on the way out, in the module doc).
    fn solve_and_check(
        &mut self,
        state: &RobotState,
        goal: &Goal,
        plan: &mut Plan,
    ) -> Result<(), Refusal> {
        let n = self.qp.spec().vars();
        let (w, x_nom) = self.output.split_at(n);
        let obstacles: &[crate::obstacle::Ellipsoid] = match goal.obstacle {
            Some(o) => {
                self.obstacles[0] = (o.centre, [o.radius; 3]);
                &self.obstacles
            }
            None => &[],
        };
        self.qp
            .solve(&self.robot, &state.q, &state.v, w, x_nom, obstacles)
            .map_err(|_| Refusal::SolveFailed)?;
        let spec = self.qp.spec();
        let x = &self.qp.ws.solution.x;
        let steps = spec.steps;
        for t in 0..steps {
            for j in 0..JOINTS {
                let a = x[spec.a(t, j)];
                if !a.is_finite() {
                    return Err(Refusal::PlanCheckFailed("plan not finite"));
                }
                if a.abs() > spec.a_max[j] + BOUND_TOLERANCE {
                    return Err(Refusal::PlanCheckFailed("acceleration bound exceeded"));
                }
                self.accelerations[t][j] = a;
            }
        }
        *plan = Plan::from_accelerations(
            plan.seq,
            state,
            spec.dt,
            &self.accelerations[..steps],
            source::MOTION_CAPTURE,
        );
        for j in 0..JOINTS {
            if plan.q[0][j] != state.q[j] || plan.v[0][j] != state.v[j] {
                return Err(Refusal::PlanCheckFailed("plan does not start at the state"));
            }
            for t in 0..=steps {
                let dq = (plan.q[t][j] - x[spec.q(t, j)]).abs();
                let dv = (plan.v[t][j] - x[spec.v(t, j)]).abs();
                if !(dq <= 1e-9 && dv <= 1e-9) {
                    return Err(Refusal::PlanCheckFailed(
                        "plan knots differ from the QP's solution",
                    ));
                }
            }
        }
        // No knot may take a watched frame below the margin over the table or floor
        // (`SupportSurfaces::knot_goes_below`). One kinematics pass per knot serves this
        // check and the obstacle's.
        if let Some(o) = goal.obstacle {
            self.clearance.obstacles[0] = (o.centre, [o.radius; 3]);
        }
        let (mut below_surface, mut enters_obstacle) = (false, false);
        let (mut start, mut start_outside) = (f64::INFINITY, f64::INFINITY);
        for t in 0..=steps {
            self.clearance.place(&self.robot, &plan.q[t]);
            let above = self.clearance.surface_clearance(&self.surfaces);
            let outside = match goal.obstacle {
                Some(_) => self.clearance.obstacle_clearance(),
                None => f64::INFINITY,
            };
            if t == 0 {
                (start, start_outside) = (above, outside);
            } else {
                below_surface |= self.surfaces.knot_goes_below(start, above);
                enters_obstacle |= knot_enters(start_outside, outside);
            }
        }
        if below_surface {
            return Err(Refusal::PlanBelowSurface);
        }
        if enters_obstacle {
            return Err(Refusal::PlanEntersObstacle);
        }
        Ok(())
    }
}
