//! The planners `vocam eval` compares, all behind one `plan` call and all through the
//! planner's own QP and plan checks (`planner::mpc::MpcStep`), so they differ only in where
//! the QP's cost comes from:
//! - `network`: the task's QPNet predicts it (what the planner process runs);
//! - `expert`: the bi-level optimiser finds it online from the measured state at every
//!   planner step (the teacher the network imitates). On the obstacle task it aims at a via
//!   point first, as in data generation, but chooses it: among the reference's (over the
//!   sphere) and eight square to the way, the one whose roll-out on the QP's dynamics ends
//!   best ([`expert_via`]); or, with [`ViaRule::Detour`], one from the present positions
//!   alone at every plan ([`detour_via`], what the obstacle network's labels use);
//! - `refined`: the network's cost refined online by a few iterations of the expert's
//!   bi-level optimiser on the task loss, warm-started from the prediction (anytime: the
//!   best cost of the iterations is planned with, the network's own among them; bounded by
//!   iterations, so the evaluation is repeatable). No via point: at run time the network
//!   has none;
//! - `fixed`: one hand-tuned cost (weights per kind of variable) pulling every knot to the
//!   joint posture that inverse kinematics finds for the goal, at rest: what a QP-based MPC
//!   does without a learned, state-dependent cost;
//! - `vision`: the vision QPNet reads the image embedding of the newest camera frame (the
//!   plant's camera, the perception encoder) instead of the goal: the goal never reaches it;
//! - `colour`: the classical baseline to `vision`: the cube found by colour in the same
//!   frames and placed by its depth (`perception::colour_locator`), and the motion-capture
//!   QPNet planning to that estimate as its goal.

use planner::goal::Goal;
use planner::mpc::{MpcStep, Refusal};
use rand::SeedableRng;
use rand::rngs::StdRng;
use robot_model::Model;

use crate::ik::InverseKinematics;
use shm_schema::messages::{JOINTS, Plan, RobotState};
use trajectory_qp::qp::QpSpec;

use learning::bilevel::{BilevelConfig, BilevelSolver, TaskLoss};
use planner::surfaces::SupportSurfaces;

/// Which planner an evaluation runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PlannerKind {
    /// The QPNet + QP (the planner process's step).
    Network,
    /// The bi-level optimiser online at every planner step.
    Expert,
    /// The QPNet's cost refined by a few bi-level iterations (see the module doc).
    Refined,
    /// A fixed hand-tuned QP cost towards the inverse-kinematics posture.
    Fixed,
    /// The vision QPNet + QP on the camera's image embeddings (reaching only).
    Vision,
    /// The QPNet + QP to the cube the classical baseline places in the camera's frames
    /// (reaching only).
    Colour,
    /// The QPNet + QP to the cube the encoder's head places in the camera's frames: the
    /// encoder as a cube locator, the motion-capture network planning (reaching only).
    EncoderGoal,
}

impl PlannerKind {
    pub fn name(self) -> &'static str {
        match self {
            PlannerKind::Network => "network",
            PlannerKind::Expert => "expert",
            PlannerKind::Refined => "refined",
            PlannerKind::Fixed => "fixed",
            PlannerKind::Vision => "vision",
            PlannerKind::Colour => "colour",
            PlannerKind::EncoderGoal => "encoder-goal",
        }
    }

    /// The label in tables and plots.
    pub fn label(self) -> &'static str {
        match self {
            PlannerKind::Network => "QPNet + QP",
            PlannerKind::Expert => "bi-level expert (online)",
            PlannerKind::Refined => "QPNet + bi-level refinement",
            PlannerKind::Fixed => "fixed QP cost",
            PlannerKind::Vision => "vision QPNet + QP (camera)",
            PlannerKind::Colour => "colour + depth baseline, QPNet + QP (camera)",
            PlannerKind::EncoderGoal => "encoder's cube estimate, QPNet + QP (camera)",
        }
    }

    /// Whether it sees the cube through the camera (reaching a still cube only).
    pub fn uses_camera(self) -> bool {
        matches!(
            self,
            PlannerKind::Vision | PlannerKind::Colour | PlannerKind::EncoderGoal
        )
    }
}

/// The fixed cost's weights: `w` of every position, velocity and acceleration entry (the
/// QP's weight is `0.5 relu(w) + 1`), and of the last knot's position (the terminal one).
/// Tuned by hand on the reaching task (`vocam eval --planner fixed`, 50 targets, seed 1;
/// see RESULTS.md): stiffer pulls overshoot into the acceleration bounds and oscillate
/// around the goal, softer ones stop short within the 6 s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixedWeights {
    pub position: f64,
    pub terminal_position: f64,
    pub velocity: f64,
    pub acceleration: f64,
}

impl Default for FixedWeights {
    fn default() -> Self {
        Self {
            position: 40.0,
            terminal_position: 200.0,
            velocity: 8.0,
            acceleration: 0.0,
        }
    }
}

/// The refined planner's bound: Adam iterations on the task loss from the network's cost
/// (the first evaluates the prediction itself), and their step size.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Refinement {
    pub iterations: usize,
    pub learning_rate: f64,
}

impl Refinement {
    /// As `vocam eval` takes it.
    pub fn arguments(&self) -> String {
        format!(
            " --refine-iterations {} --refine-learning-rate {}",
            self.iterations, self.learning_rate
        )
    }
}

impl Default for Refinement {
    /// Chosen on the selection seed (MODELS.md, "The refined planner").
    fn default() -> Self {
        Self {
            iterations: 5,
            learning_rate: 0.1,
        }
    }
}

/// How the obstacle expert (and its DAgger labels) chooses the via point it aims at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ViaRule {
    /// At its first plan, the candidate whose roll-out ends best ([`expert_via`]); aimed
    /// at until the flange passes it.
    #[default]
    Rollouts,
    /// At every plan, from the present positions alone
    /// ([`learning::datagen::detour_point`]).
    Detour,
}

impl ViaRule {
    /// As `vocam eval` takes it (nothing for the default).
    pub fn arguments(self) -> &'static str {
        match self {
            ViaRule::Rollouts => "",
            ViaRule::Detour => " --via-rule detour",
        }
    }
}

/// How the baselines are set: the fixed cost's weights, the refinement's bound, the
/// obstacle expert's via rule.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlannerTuning {
    pub fixed: FixedWeights,
    pub refinement: Refinement,
    pub via_rule: ViaRule,
}

/// One planner for an evaluation's episodes (one per worker thread).
pub struct EvalPlanner {
    kind: PlannerKind,
    step: MpcStep,
    robot: Model,
    spec: QpSpec,
    surfaces: SupportSurfaces,
    expert: Option<BilevelSolver>,
    task: Option<TaskLoss>,
    via: Option<[f64; 3]>,
    /// The expert chooses its via point at its first plan after `set_goal` (it needs the
    /// state): the seed of its roll-outs, until then.
    via_to_choose: Option<u64>,
    rng: StdRng,
    fixed: FixedWeights,
    via_rule: ViaRule,
    /// The fixed cost's posture, if given, instead of the inverse kinematics' one.
    posture: Option<[f64; JOINTS]>,
    ik: InverseKinematics,
    w: Vec<f64>,
    x_nom: Vec<f64>,
}

impl EvalPlanner {
    /// `step` is the planner's step (its network, QP and checks; the network is used by
    /// `network` and `refined` only).
    pub fn new(
        kind: PlannerKind,
        step: MpcStep,
        robot: Model,
        surfaces: SupportSurfaces,
        tuning: PlannerTuning,
    ) -> anyhow::Result<Self> {
        let spec = step.spec().clone();
        let safety = step.safety();
        let expert_config = BilevelConfig {
            safety,
            ..Default::default()
        };
        let expert = match kind {
            PlannerKind::Expert => Some(expert_config),
            PlannerKind::Refined => Some(BilevelConfig {
                max_iterations: tuning.refinement.iterations,
                learning_rate: tuning.refinement.learning_rate,
                ..expert_config
            }),
            _ => None,
        }
        .map(|config| BilevelSolver::new(&robot, spec.clone(), surfaces, config))
        .transpose()?;
        let n = spec.vars();
        Ok(Self {
            kind,
            ik: InverseKinematics::new(&robot, &spec),
            step,
            robot,
            spec,
            surfaces,
            expert,
            task: None,
            via: None,
            via_to_choose: None,
            rng: StdRng::seed_from_u64(0),
            fixed: tuning.fixed,
            via_rule: tuning.via_rule,
            posture: None,
            w: vec![0.0; n],
            x_nom: vec![0.0; n],
        })
    }

    pub fn kind(&self) -> PlannerKind {
        self.kind
    }

    /// Makes the fixed cost pull every knot to `posture` (None: to the inverse kinematics'
    /// posture for the goal, the default): a deliberately wrong cost, e.g. through the
    /// table, for the tests of what the QP's hard rows keep.
    pub fn set_posture(&mut self, posture: Option<[f64; JOINTS]>) {
        self.posture = posture;
    }

    /// What the last plan's QP did with its Cartesian rows.
    pub fn last_solve(&self) -> planner::safety::SolveReport {
        self.step.last_solve()
    }

    /// Aims at `goal` from now on (at an episode's start, or when its goal moves; `via`:
    /// the obstacle task's via point, used by the expert); `seed` seeds the expert's
    /// random initial weights, and the fixed cost's inverse kinematics starts afresh.
    pub fn set_goal(
        &mut self,
        goal: &Goal,
        via: Option<[f64; 3]>,
        seed: u64,
    ) -> anyhow::Result<()> {
        self.rng = StdRng::seed_from_u64(seed);
        self.via = via;
        self.via_to_choose = via
            .filter(|_| self.kind == PlannerKind::Expert && self.via_rule == ViaRule::Rollouts)
            .map(|_| seed);
        self.ik.q.clear();
        if self.expert.is_some() {
            self.task = Some(TaskLoss::for_goal(goal, &self.robot, self.surfaces)?);
        }
        Ok(())
    }

    /// Whether `p` lies below the planner's margin over the table or floor.
    pub fn below_surface_margin(&self, p: &[f64; 3]) -> bool {
        self.step.below_surface_margin(p)
    }

    /// A camera planner's step from `state`, given a camera frame's cube `estimate` (and
    /// the encoder's `embedding` of it; empty for the colour baseline): the vision network
    /// plans from the embedding (the estimate for the planner's checks), the others plan
    /// to the estimate as the goal. Returns the compute time (ns).
    pub fn plan_from_camera(
        &mut self,
        state: &RobotState,
        embedding: &[f32],
        estimate: [f64; 3],
        plan: &mut Plan,
    ) -> Result<u64, Refusal> {
        if self.kind != PlannerKind::Vision {
            return self.plan(state, &Goal::reach(estimate), plan);
        }
        let started = realtime::clock::monotonic_ns();
        self.step.plan_from_embedding(
            state,
            &Goal::reach(estimate),
            embedding,
            plan,
            &mut realtime::clock::monotonic_ns,
        )?;
        Ok(realtime::clock::monotonic_ns() - started)
    }

    /// Plans from `state` towards `goal` into `plan`; returns the compute time (ns).
    pub fn plan(
        &mut self,
        state: &RobotState,
        goal: &Goal,
        plan: &mut Plan,
    ) -> Result<u64, Refusal> {
        let started = realtime::clock::monotonic_ns();
        let mut clock = realtime::clock::monotonic_ns;
        match self.kind {
            // A camera locator's goal is its estimate of the cube: the network plans to it.
            PlannerKind::Network | PlannerKind::Colour | PlannerKind::EncoderGoal => {
                self.step.plan(state, goal, plan, &mut clock)?;
            }
            PlannerKind::Vision => {
                return Err(Refusal::PlanCheckFailed(
                    "the vision planner plans from embeddings",
                ));
            }
            PlannerKind::Expert | PlannerKind::Refined => {
                let (w, x_nom) = self.online_cost(state, goal)?;
                self.step
                    .plan_from_cost(state, goal, &w, &x_nom, plan, &mut clock)?;
            }
            PlannerKind::Fixed => {
                let q_goal: [f64; JOINTS] = match self.posture {
                    Some(q) => q,
                    None => {
                        let q = self.ik.solve(&self.robot, goal, &state.q);
                        std::array::from_fn(|j| q[j])
                    }
                };
                let spec = &self.spec;
                let f = self.fixed;
                for t in 0..=spec.steps {
                    for (j, q_goal) in q_goal.iter().enumerate() {
                        let (qi, vi) = (spec.q(t, j), spec.v(t, j));
                        self.x_nom[qi] = *q_goal;
                        self.w[qi] = if t == spec.steps {
                            f.terminal_position
                        } else {
                            f.position
                        };
                        self.x_nom[vi] = 0.0;
                        self.w[vi] = f.velocity;
                        if t < spec.steps {
                            let ai = spec.a(t, j);
                            self.x_nom[ai] = 0.0;
                            self.w[ai] = f.acceleration;
                        }
                    }
                }
                self.step
                    .plan_from_cost(state, goal, &self.w, &self.x_nom, plan, &mut clock)?;
            }
        }
        Ok(realtime::clock::monotonic_ns() - started)
    }
}

impl EvalPlanner {
    /// The QP cost `(w, x_nom)` the bi-level optimiser finds online from `state`: the
    /// expert's from random weights (aiming at its via point first on the obstacle task),
    /// or the refinement's from the network's prediction.
    fn online_cost(
        &mut self,
        state: &RobotState,
        goal: &Goal,
    ) -> Result<(Vec<f64>, Vec<f64>), Refusal> {
        let (solver, task) = (
            self.expert
                .as_mut()
                .expect("an online planner has its solver"),
            self.task.as_mut().expect("set_goal made the task"),
        );
        if self.kind == PlannerKind::Refined {
            let start = self.step.predict_cost(state, goal)?.to_vec();
            let n = start.len() / 2;
            let refined =
                solver.solve_step_from(&self.robot, task, &state.q, &state.v, start.clone());
            return Ok(match refined {
                Ok(result) => (result.w, result.x_nom),
                // Anytime: an iteration whose QP fails leaves the network's own cost (its
                // plan then passes or fails the checks as the network's does).
                Err(_) => (start[..n].to_vec(), start[n..].to_vec()),
            });
        }
        if let Some(seed) = self.via_to_choose.take() {
            self.via = expert_via(solver, &self.robot, task, goal, &self.surfaces, state, seed)
                .map_err(|_| Refusal::SolveFailed)?;
        }
        if self.via_rule == ViaRule::Detour {
            self.via = detour_via(&self.robot, goal, &self.surfaces, &state.q);
        }
        // As in data generation: aim at the via point until the flange passes it.
        let goal_position = task.reach.goal;
        task.aim(
            &self.robot,
            &mut self.via,
            goal_position,
            &state.q,
            solver.config.via_reached,
        );
        let result = solver.solve_step(&self.robot, task, &state.q, &state.v, &mut self.rng);
        task.reach.goal = goal_position;
        result
            .map(|r| (r.w, r.x_nom))
            .map_err(|_| Refusal::SolveFailed)
    }
}

/// The expert's via point for an obstacle `goal` from `state`: the one of
/// [`learning::datagen::via_candidates`] (or none) whose roll-out ends best
/// ([`BilevelSolver::best_via`], seeded by `seed`); none without an obstacle. The online
/// expert and its DAgger labels choose alike.
pub fn expert_via(
    solver: &mut BilevelSolver,
    robot: &Model,
    task: &mut TaskLoss,
    goal: &Goal,
    surfaces: &SupportSurfaces,
    state: &RobotState,
    seed: u64,
) -> Result<Option<[f64; 3]>, trajectory_qp::qp::QpError> {
    let Some(sphere) = goal.obstacle else {
        return Ok(None);
    };
    let candidates = learning::datagen::via_candidates(
        &flange_position(robot, &state.q),
        &nalgebra::Vector3::from(goal.position),
        &sphere,
        surfaces,
    );
    solver.best_via(robot, task, &state.q, &state.v, &candidates, seed)
}

/// The via point of [`ViaRule::Detour`] for an obstacle `goal` with the arm at `q` (none
/// without an obstacle or while the way is clear).
pub fn detour_via(
    robot: &Model,
    goal: &Goal,
    surfaces: &SupportSurfaces,
    q: &[f64],
) -> Option<[f64; 3]> {
    learning::datagen::detour_point(
        &flange_position(robot, q),
        &nalgebra::Vector3::from(goal.position),
        goal.obstacle.as_ref()?,
        surfaces,
    )
}

fn flange_position(robot: &Model, q: &[f64]) -> nalgebra::Vector3<f64> {
    let mut data = robot_model::Data::new(robot);
    robot_model::forward_kinematics(robot, &mut data, q);
    data.frame_in_world[robot.tip_frame().0].translation
}
