//! One episode of the closed loop, in one thread and in lockstep: the plant (`plant_sim`'s
//! `Plant::step`, MuJoCo at 1 kHz), the controller (`rt_controller`'s `Controller::cycle`,
//! every step) and a planner (every `plan_period_steps` steps, on the state of that step),
//! the same library code the three processes run, without the shared memory between them:
//! step k's state goes to the planner (on a planning step) and the controller, whose
//! command the plant applies in step k -> k + 1, as in a lockstep stack whose controller
//! waits for the plan made from the state on its grid.
//!
//! What an episode records is measured on the plant's states: the flange's distance from
//! the goal (robot-model's kinematics at the measured joint positions) at every step, the
//! rotation error of a pose goal, the smallest clearance of the watched frames from the
//! obstacle, and the plant's own safety counters (contacts by kind, joint-limit and
//! velocity-limit steps, largest acceleration).
//!
//! With a [`VisionInput`] the plant's camera renders a frame at its rate (the code plant-sim
//! publishes from, on the plant's own MuJoCo data), the perception encoder encodes it, and
//! the planner plans from the newest frame's embedding: the goal reaches it only through
//! the camera. Frames are encoded at once (in the live stack an embedding comes a few ms
//! after its frame). The classical baseline (`perception::colour_locator`) places the cube
//! in the same frames instead, and the motion-capture network plans to its estimate; the
//! `encoder-goal` planner plans with that network to the encoder's own estimate. Every
//! camera planner's estimates pass the planner's plausibility check
//! (`planner::plausibility`), which holds the last accepted one.

use learning::task::ReachingLoss;
use mujoco_rs::prelude::MjModel;
use perception::colour_locator::{CameraModel, ColourLocator, ColourTarget};
use perception::encoder::{Decoded, Encoder, EncoderData, encode};
use perception::target_memory::{Sighting, TargetMemory};
use planner::goal::Goal;
use planner::obstacle::ObstacleClearance;
use planner::plausibility::{
    GoalPlausibility, IMPLAUSIBLE_REASONS, NO_PLAUSIBLE_GOAL, PlausibilitySettings, Verdict,
};
use plant_sim::camera::{RgbdCamera, SceneSnapshot};
use plant_sim::plant::{Plant, PlantEvent};
use plant_sim::scenario::{Interpolation, ObstacleEntry, Push, Scenario, TargetEntry};
use plant_sim::scene::SceneConfig;
use robot_model::Model;
use rt_controller::config::ControllerConfig;
use rt_controller::controller::{Controller, Mode};
use serde::Serialize;
use shm_schema::messages::{CameraFrame, JOINTS, Plan, RobotState, SafetyCounters, contact};

use crate::judge::{EpisodeJudge, PushOutcome};
use crate::planners::EvalPlanner;

/// Thresholds and durations of every episode.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct EpisodeSettings {
    /// Simulated time per episode (s).
    pub seconds: f64,
    /// Plant steps between plans (1 kHz: 200 = 5 Hz).
    pub plan_period_steps: u64,
    /// "Reached": within this distance (m).
    pub reached_m: f64,
    /// "Reached precisely": within this distance (m).
    pub precise_m: f64,
    /// The hold error is the largest distance over the episode's last `hold_window_s`
    /// (every episode's, arrived or not: `judge`).
    pub hold_window_s: f64,
    /// A pushed arm has recovered when it is back within `reached_m` this long after the
    /// push ended (s).
    pub recover_s: f64,
    /// The error-against-time trace keeps one sample per this many steps.
    pub trace_every: u64,
    /// Keep the state of every planner step (for closed-loop data aggregation).
    pub record_states: bool,
}

impl Default for EpisodeSettings {
    fn default() -> Self {
        Self {
            seconds: 6.0,
            plan_period_steps: 200,
            reached_m: 0.05,
            precise_m: 0.02,
            hold_window_s: 2.0,
            recover_s: 2.0,
            trace_every: 10,
            record_states: false,
        }
    }
}

/// Violation steps counted on the plant's states over a part of an episode.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct ViolationSteps {
    pub contact_steps: [u64; contact::KINDS],
    pub joint_limit_steps: u64,
    pub velocity_limit_steps: u64,
    /// The largest joint acceleration between two states in this part (rad/s^2).
    pub max_acceleration: f64,
}

impl ViolationSteps {
    /// Adds what the plant's cumulative counters gained from `before` to `after`, and an
    /// acceleration seen in this part.
    fn add(&mut self, before: &SafetyCounters, after: &SafetyCounters, acceleration: f64) {
        for k in 0..contact::KINDS {
            self.contact_steps[k] += after.contact_steps[k] - before.contact_steps[k];
        }
        self.joint_limit_steps += after.joint_limit_steps - before.joint_limit_steps;
        self.velocity_limit_steps += after.velocity_limit_steps - before.velocity_limit_steps;
        self.max_acceleration = self.max_acceleration.max(acceleration);
    }

    /// Adds another part's steps (and keeps the larger acceleration).
    pub fn merge(&mut self, other: &ViolationSteps) {
        for k in 0..contact::KINDS {
            self.contact_steps[k] += other.contact_steps[k];
        }
        self.joint_limit_steps += other.joint_limit_steps;
        self.velocity_limit_steps += other.velocity_limit_steps;
        self.max_acceleration = self.max_acceleration.max(other.max_acceleration);
    }

    /// Contact steps of every kind together.
    pub fn contacts(&self) -> u64 {
        self.contact_steps.iter().sum()
    }
}

/// One episode: where the arm starts (at rest), what it must reach, and the push, if any.
#[derive(Debug, Clone, Serialize)]
pub struct Episode {
    pub index: usize,
    /// Seeds what is random inside the episode (the expert's initial weights).
    pub seed: u64,
    pub start_q: [f64; JOINTS],
    #[serde(skip)]
    pub goal: Goal,
    pub goal_position: [f64; 3],
    /// The obstacle task's via point (the expert's help, as in data generation).
    pub via: Option<[f64; 3]>,
    #[serde(skip)]
    pub push: Option<Push>,
    /// A goal that moves: the episode's goal is replaced by this one at `at_s`.
    pub goal_move: Option<GoalMove>,
}

/// The goal of a moving-goal episode after it moved.
#[derive(Debug, Clone, Serialize)]
pub struct GoalMove {
    /// When the goal jumps or the cube starts to glide (s), with the arm usually on its
    /// way to the first one.
    pub at_s: f64,
    /// 0: the goal jumps (the planner's goal only). Otherwise the cube itself glides to
    /// the second goal in this long (s), in a straight line at a constant speed: the
    /// camera sees it move, the motion-capture planners are given its position.
    pub duration_s: f64,
    #[serde(skip)]
    pub goal: Goal,
    pub goal_position: [f64; 3],
}

/// What one episode measured.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeOutcome {
    pub index: usize,
    /// The (last) goal's position (m, base frame), so that an outcome in `eval.json` says
    /// where its episode went.
    pub goal: [f64; 3],
    pub final_distance: f64,
    /// Rotation error at the end (rad; pose goals, else 0).
    pub final_rotation: f64,
    /// First time within `reached_m` / `precise_m` of the last goal, from when it was set
    /// (s).
    pub reached_at_s: Option<f64>,
    pub precise_at_s: Option<f64>,
    /// Largest distance over the episode's last `hold_window_s` (m).
    pub hold_error: f64,
    /// Whether some posture holds the (last) goal with every margin kept (`reachable`;
    /// set by `vocam eval`, true where it did not look).
    pub reachable: bool,
    /// Smallest clearance of the watched frames from the obstacle over every step (m;
    /// infinite without one).
    pub min_clearance: f64,
    /// The plant's counters at the end of the episode.
    #[serde(skip)]
    pub safety: SafetyCounters,
    /// The same, for the JSON: contact steps by kind, joint-limit and velocity-limit
    /// steps, the largest acceleration (rad/s^2).
    pub contact_steps: [u64; contact::KINDS],
    pub joint_limit_steps: u64,
    pub velocity_limit_steps: u64,
    pub max_acceleration: f64,
    /// The largest joint acceleration between two states (rad/s^2), when (s) and at which
    /// joint (1-based).
    pub peak_acceleration: (f64, f64, usize),
    /// When the plant first counted a violation (s), and which.
    pub first_violation: Option<(f64, &'static str)>,
    /// The joints (1-based) the plant first counted at a position limit, and their
    /// positions then (rad).
    pub first_joints_at_limit: Vec<(usize, f64)>,
    /// The violations counted while a push force acted (as the plant applied it), while the tracked
    /// plan had relaxed Cartesian rows (braking itself inside a margin), and at every other
    /// step: the three add up to the totals above.
    pub during_push: ViolationSteps,
    pub while_relaxed: ViolationSteps,
    pub otherwise: ViolationSteps,
    /// The plans' QPs by what their Cartesian rows did (`planner::safety::SOLVE_COUNTS`).
    pub solves: [u64; planner::safety::SOLVE_COUNTS.len()],
    pub plans: u64,
    /// Planner steps without a plan, by reason.
    pub refusals: Vec<(&'static str, u64)>,
    /// Camera planners: frames whose estimate the plausibility check refused (the plans
    /// went on to the last accepted goal), by `planner::plausibility::IMPLAUSIBLE_REASONS`.
    pub implausible_frames: [u64; IMPLAUSIBLE_REASONS.len()],
    /// Camera planners: frames whose estimate was judged (valid sightings).
    pub judged_frames: u64,
    /// Steps the controller spent in a hold (no plan to track).
    pub hold_steps: u64,
    /// The controller's overspeed stops (a joint too fast: `hold.overspeed_fraction`).
    pub overspeed_stops: u64,
    /// Compute time of each planner step (ns).
    #[serde(skip)]
    pub compute_ns: Vec<u64>,
    /// The distance every `trace_every` steps (m).
    #[serde(skip)]
    pub trace: Vec<f32>,
    pub push: Option<PushOutcome>,
    /// With `record_states`: the measured (q, v) of every planner step.
    #[serde(skip)]
    pub visited: Vec<([f64; JOINTS], [f64; JOINTS])>,
}

impl EpisodeOutcome {
    /// An outcome with nothing measured yet, for the episode `index` towards `goal`.
    pub fn new(index: usize, goal: [f64; 3]) -> Self {
        Self {
            index,
            goal,
            final_distance: f64::NAN,
            final_rotation: 0.0,
            reached_at_s: None,
            precise_at_s: None,
            hold_error: 0.0,
            reachable: true,
            min_clearance: f64::INFINITY,
            safety: SafetyCounters::default(),
            contact_steps: [0; contact::KINDS],
            joint_limit_steps: 0,
            velocity_limit_steps: 0,
            max_acceleration: 0.0,
            first_violation: None,
            first_joints_at_limit: Vec::new(),
            during_push: ViolationSteps::default(),
            while_relaxed: ViolationSteps::default(),
            otherwise: ViolationSteps::default(),
            solves: [0; planner::safety::SOLVE_COUNTS.len()],
            peak_acceleration: (0.0, 0.0, 0),
            plans: 0,
            refusals: Vec::new(),
            implausible_frames: [0; IMPLAUSIBLE_REASONS.len()],
            judged_frames: 0,
            hold_steps: 0,
            overspeed_stops: 0,
            compute_ns: Vec::new(),
            trace: Vec::new(),
            push: None,
            visited: Vec::new(),
        }
    }
}

/// The scenario of an episode: the arm at `start_q`, the cube at the goal (gliding to
/// the second goal if it moves), the obstacle and the push, if any.
pub fn scenario_of(episode: &Episode, scene: &SceneConfig) -> Scenario {
    let mut scenario = Scenario::hold(scene);
    scenario.initial_q = episode.start_q;
    let at = |t: f64, position: [f64; 3]| TargetEntry {
        t,
        position,
        orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
    };
    scenario.targets = vec![at(0.0, episode.goal.position)];
    if let Some(m) = episode.goal_move.as_ref().filter(|m| m.duration_s > 0.0) {
        scenario.interpolation = Interpolation::Linear;
        scenario.targets.push(at(m.at_s, episode.goal.position));
        scenario
            .targets
            .push(at(m.at_s + m.duration_s, m.goal_position));
    }
    scenario.obstacle = episode.goal.obstacle.map(|o| ObstacleEntry {
        position: o.centre,
        radius: o.radius,
    });
    scenario.pushes = episode.push.iter().cloned().collect();
    scenario
}

/// Why a camera planner's step made no plan (beside the planner's own refusals).
const TARGET_NOT_VISIBLE: &str = "target not visible (neither seen nor remembered)";
const NO_FRAME_YET: &str = "no camera frame yet";

/// What places the cube in a camera frame: the learned encoder (the vision planner plans
/// from its embedding) or the classical baseline (the motion-capture network plans to its
/// estimate as the goal). Either's estimates pass the planner's plausibility check.
#[derive(Clone, Copy)]
pub enum CubeEstimator<'e> {
    Encoder(&'e Encoder),
    Colour(ColourTarget),
}

/// A camera planner's sensor: what places the cube, the visibility below which a frame is
/// refused (as the perception process marks it not valid) and how long a hidden target is
/// remembered (perception's settings).
#[derive(Clone, Copy)]
pub struct VisionInput<'e> {
    pub estimator: CubeEstimator<'e>,
    pub min_visibility: f32,
    pub remember_hidden_ns: u64,
    /// The planner's goal plausibility check (`[vision]` of its settings).
    pub plausibility: PlausibilitySettings,
}

/// The estimator's working state.
enum Estimating<'e> {
    Encoder(&'e Encoder, EncoderData),
    Colour(ColourLocator),
}

/// The camera and estimator of one episode, and the newest frame's result, judged as the
/// perception process judges it ([`TargetMemory`]).
struct VisionSensor<'m, 'e> {
    estimating: Estimating<'e>,
    camera: RgbdCamera<'m>,
    frame: Box<CameraFrame>,
    memory: TargetMemory,
    period_ns: u64,
    next_frame_ns: u64,
    latest: Option<(Decoded, Sighting)>,
    frames: u64,
    plausibility: GoalPlausibility,
    /// The last accepted estimate and (encoder) its embedding: what the planner plans to.
    accepted: Option<[f64; 3]>,
    accepted_embedding: Vec<f32>,
    implausible_frames: [u64; IMPLAUSIBLE_REASONS.len()],
    judged_frames: u64,
}

impl<'m, 'e> VisionSensor<'m, 'e> {
    fn new(
        model: &'m MjModel,
        scene: &SceneConfig,
        input: VisionInput<'e>,
        seed: u64,
    ) -> anyhow::Result<Self> {
        let pixels = scene.camera.width as usize * scene.camera.height as usize;
        let embedding_len = match input.estimator {
            CubeEstimator::Encoder(e) => e.meta.embedding_len(),
            CubeEstimator::Colour(_) => 0,
        };
        Ok(Self {
            plausibility: GoalPlausibility::new(input.plausibility),
            accepted: None,
            accepted_embedding: vec![0.0; embedding_len],
            implausible_frames: [0; IMPLAUSIBLE_REASONS.len()],
            judged_frames: 0,
            estimating: match input.estimator {
                CubeEstimator::Encoder(e) => Estimating::Encoder(e, EncoderData::new(e)),
                CubeEstimator::Colour(target) => {
                    Estimating::Colour(ColourLocator::new(target, pixels))
                }
            },
            camera: RgbdCamera::new(model, &scene.camera, seed)?,
            frame: CameraFrame::boxed(),
            memory: TargetMemory::new(input.min_visibility, input.remember_hidden_ns),
            period_ns: (1e9 / scene.camera.rate_hz).round() as u64,
            next_frame_ns: 0,
            latest: None,
            frames: 0,
        })
    }

    /// Renders a frame and places the cube in it if the camera's next instant has come; a
    /// valid sighting's estimate is judged for plausibility (`planner` says what is below
    /// its surfaces' margin) and, if accepted, becomes the goal.
    fn observe(&mut self, plant: &Plant, planner: &EvalPlanner) {
        let now = plant.state().sim_time_ns;
        if now < self.next_frame_ns {
            return;
        }
        self.next_frame_ns += self.period_ns;
        self.frames += 1;
        let snapshot = SceneSnapshot::capture(plant.data(), now);
        self.camera.render(&snapshot, self.frames, &mut self.frame);
        let (w, h) = (self.frame.width as usize, self.frame.height as usize);
        let (rgb, depth) = (&self.frame.rgb[..3 * w * h], &self.frame.depth_m[..w * h]);
        let sighting;
        let decoded = match &mut self.estimating {
            Estimating::Encoder(encoder, buffers) => {
                let mut decoded = encode(encoder, buffers, rgb, depth);
                sighting = self.memory.judge(now, &mut decoded, &mut buffers.embedding);
                decoded
            }
            Estimating::Colour(locator) => {
                let camera = CameraModel::of_frame(&self.frame);
                let mut decoded = match locator.locate(&camera, w, h, rgb, depth) {
                    Some(found) => Decoded {
                        position: found.position,
                        visible: 1.0,
                    },
                    None => Decoded {
                        position: [f64::NAN; 3],
                        visible: 0.0,
                    },
                };
                sighting = self.memory.judge(now, &mut decoded, &mut []);
                decoded
            }
        };
        self.latest = Some((decoded, sighting));
        if sighting.valid() {
            self.judged_frames += 1;
            let below = planner.below_surface_margin(&decoded.position);
            match self.plausibility.judge(decoded.position, below) {
                Verdict::Accepted => {
                    self.accepted = Some(decoded.position);
                    if let Estimating::Encoder(_, buffers) = &self.estimating {
                        self.accepted_embedding.copy_from_slice(&buffers.embedding);
                    }
                }
                Verdict::Refused(reason) => self.implausible_frames[reason] += 1,
            }
        }
    }
}

/// Runs `episode` on `model` (the scene built with the episode's obstacle, if any); with
/// `vision`, the planner plans from the camera: the vision network from the encoder's
/// embeddings, or the motion-capture network to the classical baseline's estimate.
#[allow(clippy::too_many_arguments)]
pub fn run_episode(
    model: &MjModel,
    scene: &SceneConfig,
    robot: &Model,
    controller_config: &ControllerConfig,
    settings: &EpisodeSettings,
    planner: &mut EvalPlanner,
    episode: &Episode,
    vision: Option<VisionInput>,
) -> anyhow::Result<EpisodeOutcome> {
    let mut plant = Plant::new(
        model,
        &scene.plant,
        scenario_of(episode, scene),
        &robot.limits,
    )?;
    plant.set_lockstep(true);
    let mut sensor = match vision {
        Some(input) => Some(VisionSensor::new(model, scene, input, episode.seed)?),
        None => None,
    };
    let mut controller = Controller::new(robot.clone(), controller_config.clone());
    planner.set_goal(&episode.goal, episode.via, episode.seed)?;
    let mut goal = episode.goal;
    let reaching_loss = |goal: &Goal| match goal.orientation {
        Some(r) => ReachingLoss::pose(robot, &robot_model::Pose::new(r, goal.position.into())),
        None => ReachingLoss::new(robot, goal.position),
    };
    let mut reach = reaching_loss(&goal);
    let mut clearance = match goal.obstacle {
        Some(o) => Some(ObstacleClearance::new(
            robot,
            vec![(o.centre, [o.radius; 3])],
        )?),
        None => None,
    };
    let steps = (settings.seconds * 1000.0).round() as u64;
    let dt = 1e-3;
    let push_window = episode.push.as_ref().map(|p| {
        (
            (p.start_s / dt).round() as u64,
            ((p.start_s + p.duration_s) / dt).round() as u64,
        )
    });
    let mut plan = Plan::from_accelerations(0, &RobotState::default(), 0.05, &[], 0);
    // When the goal starts to move and when it is at the second goal (the same step for a
    // jump).
    let move_steps = episode.goal_move.as_ref().map(|m| {
        let at = (m.at_s / dt).round() as u64;
        (at, at + (m.duration_s / dt).round() as u64)
    });
    let mut judge = EpisodeJudge::new(settings, push_window);
    let mut out = EpisodeOutcome::new(
        episode.index,
        episode
            .goal_move
            .as_ref()
            .map_or(goal.position, |m| m.goal_position),
    );
    out.compute_ns
        .reserve((steps / settings.plan_period_steps + 1) as usize);
    out.trace
        .reserve((steps / settings.trace_every + 1) as usize);
    let mut v_previous = plant.state().v;
    let mut counters_previous = plant.state().safety;
    // Whether the plan the controller tracks had relaxed Cartesian rows.
    let mut tracking_relaxed = false;
    // Whether a push force acted on the step that produced the current state, as the
    // plant applied it (its events: the window rounded to steps misses a step at either
    // end, and a violation there would be counted on the wrong side).
    let mut pushed = false;
    for k in 0..=steps {
        if let Some(sensor) = &mut sensor {
            sensor.observe(&plant, planner);
        }
        let state = *plant.state();
        let mut acceleration = 0.0f64;
        for (j, (v, v_before)) in state.v.iter().zip(&v_previous).enumerate() {
            let a = (v - v_before).abs() / dt;
            acceleration = acceleration.max(a);
            if a > out.peak_acceleration.0 {
                out.peak_acceleration = (a, k as f64 * dt, j + 1);
            }
        }
        v_previous = state.v;
        let part = if pushed {
            &mut out.during_push
        } else if tracking_relaxed {
            &mut out.while_relaxed
        } else {
            &mut out.otherwise
        };
        part.add(
            &counters_previous,
            &state.safety,
            if k > 0 { acceleration } else { 0.0 },
        );
        counters_previous = state.safety;
        if let (Some(m), Some((at, end))) = (&episode.goal_move, move_steps)
            && (at..=end).contains(&k)
            && (k == at || k == end || k % settings.plan_period_steps == 0)
        {
            // A jump sets the second goal at once; a gliding cube is the goal where the
            // scene has it at each planning step (what motion capture would measure), and
            // the second goal once it has arrived, when its arrival is timed from.
            if k == end {
                goal = m.goal;
                judge.goal_changed(k);
            } else {
                goal.position = plant.scenario().target_at(k as f64 * dt).0;
            }
            reach = reaching_loss(&goal);
            planner.set_goal(&goal, None, episode.seed ^ 0x9e37_79b9)?;
        }
        let (distance, rotation) = reach.errors(robot, &state.q);
        judge.observe(k, distance);
        if let Some(c) = &mut clearance {
            out.min_clearance = out.min_clearance.min(c.clearance(robot, &state.q));
        }
        if k % settings.trace_every == 0 {
            out.trace.push(distance as f32);
        }
        let t = k as f64 * dt;
        if out.first_joints_at_limit.is_empty() && state.joints_at_limit != 0 {
            out.first_joints_at_limit = (0..JOINTS)
                .filter(|j| state.joints_at_limit & (1 << j) != 0)
                .map(|j| (j + 1, state.q[j]))
                .collect();
        }
        if out.first_violation.is_none() {
            let c = &state.safety;
            out.first_violation =
                if let Some(kind) = (0..contact::KINDS).find(|&i| c.contact_steps[i] > 0) {
                    Some((t, contact::NAMES[kind]))
                } else if c.joint_limit_steps > 0 {
                    Some((t, "joint limit"))
                } else if c.velocity_limit_steps > 0 {
                    Some((t, "velocity limit"))
                } else {
                    None
                };
        }
        if k == steps {
            out.final_rotation = rotation;
            let c = state.safety;
            out.safety = c;
            out.contact_steps = c.contact_steps;
            out.joint_limit_steps = c.joint_limit_steps;
            out.velocity_limit_steps = c.velocity_limit_steps;
            out.max_acceleration = c.max_acceleration.iter().copied().fold(0.0, f64::max);
            break;
        }
        let mut new_plan = None;
        if k % settings.plan_period_steps == 0 {
            if settings.record_states {
                out.visited.push((state.q, state.v));
            }
            let planned = match &sensor {
                None => planner.plan(&state, &goal, &mut plan),
                // The newest sighting must be valid (the target seen or remembered); the
                // goal is then the last accepted estimate.
                Some(s) => match (s.latest, s.accepted) {
                    (Some((_, sighting)), _) if !sighting.valid() => {
                        Err(planner::mpc::Refusal::PlanCheckFailed(TARGET_NOT_VISIBLE))
                    }
                    (Some(_), Some(goal)) => {
                        planner.plan_from_camera(&state, &s.accepted_embedding, goal, &mut plan)
                    }
                    (Some(_), None) => {
                        Err(planner::mpc::Refusal::PlanCheckFailed(NO_PLAUSIBLE_GOAL))
                    }
                    (None, _) => Err(planner::mpc::Refusal::PlanCheckFailed(NO_FRAME_YET)),
                },
            };
            for (count, n) in out.solves.iter_mut().zip(planner.last_solve().counts()) {
                *count += n;
            }
            match planned {
                Ok(ns) => {
                    tracking_relaxed = planner.last_solve().rows.relaxed > 0;
                    out.plans += 1;
                    plan.seq = out.plans;
                    out.compute_ns.push(ns);
                    new_plan = Some(&plan);
                }
                Err(refusal) => {
                    let why = refusal.describe();
                    match out.refusals.iter_mut().find(|(r, _)| *r == why) {
                        Some((_, n)) => *n += 1,
                        None => out.refusals.push((why, 1)),
                    }
                }
            }
        }
        let command = controller
            .cycle(Some(&state), new_plan, state.sim_time_ns, &mut |_| {})
            .copied();
        if controller.mode() != Mode::Track {
            out.hold_steps += 1;
        }
        plant.step(command.as_ref(), &mut |event| match event {
            PlantEvent::PushStarted { .. } => pushed = true,
            PlantEvent::PushEnded { .. } => pushed = false,
            _ => {}
        });
    }
    out.overspeed_stops = controller.counters().overspeed_stops;
    if let Some(s) = &sensor {
        out.implausible_frames = s.implausible_frames;
        out.judged_frames = s.judged_frames;
    }
    let judged = judge.finish();
    out.final_distance = judged.final_distance;
    out.reached_at_s = judged.reached_at_s;
    out.precise_at_s = judged.precise_at_s;
    out.hold_error = judged.hold_error;
    out.push = judged.push;
    Ok(out)
}
