//! The physics core of the plant, free of any IPC or timing: one [`Plant::step`] applies the
//! latest torque command (zero-order hold) or the brakes, drives the scenario (cube pose,
//! pushes), advances MuJoCo by one timestep and fills the robot state. The process
//! ([`crate::process`]) calls it on real-time deadlines or in lockstep; tests call it
//! directly. A step allocates nothing.
//!
//! Safety behaviour, as on a torque-controlled arm behind its real-time interface:
//! - commands that are NaN, infinite or beyond a joint's effort limit are rejected whole and
//!   never reach the physics; the previous valid command stays applied;
//! - without a fresh valid command for `brake_timeout_s` the brakes engage: a stiff,
//!   critically damped computed-torque hold of the position where they engaged. They are
//!   engaged from the start (no command yet) and release at the first fresh valid command.
//!
//! What the arm must never do is counted here, at every step, into the state's
//! [`SafetyCounters`]: contacts of an arm geom with the table, the floor, the obstacle or
//! another link, joints at (within a margin of) their position limits, joints faster than
//! their velocity limits, and each joint's largest acceleration over one step.

use mujoco_rs::mujoco_c;
use mujoco_rs::prelude::*;
use robot_model::JointLimits;
use shm_schema::messages::{
    JOINTS, RELEASE_WATCH_NS, RobotState, SafetyCounters, TorqueCommand, contact, status,
};

use crate::scenario::Scenario;
use crate::scene::{FLOOR_GEOM, OBSTACLE_BODY, PlantSettings, TABLE_GEOM, TARGET_BODY};

/// Why a command was rejected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RejectReason {
    NotFinite { joint: usize },
    BeyondEffort { joint: usize, tau: f64, limit: f64 },
}

impl std::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RejectReason::NotFinite { joint } => {
                write!(f, "torque of joint {} is not finite", joint + 1)
            }
            RejectReason::BeyondEffort { joint, tau, limit } => write!(
                f,
                "torque of joint {} is {tau:.3} N m, beyond its effort limit {limit:.3} N m",
                joint + 1
            ),
        }
    }
}

/// Something the plant's log should say (once, not every cycle).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlantEvent {
    BrakesEngaged {
        step: u64,
        steps_without_command: u64,
    },
    BrakesReleased {
        step: u64,
        command_seq: u64,
    },
    /// First rejected command after valid ones (or at start): a rejection episode begins.
    RejectionStarted {
        step: u64,
        command_seq: u64,
        reason: RejectReason,
    },
    /// A valid command again, after `rejected` rejected ones.
    RejectionEnded {
        step: u64,
        rejected: u64,
    },
    /// Scenario push `index` starts (or ends) acting on its body.
    PushStarted {
        step: u64,
        index: usize,
    },
    PushEnded {
        step: u64,
        index: usize,
    },
    /// A contact of `kind` ([`contact`]) begins: the arm touches something it must not.
    /// `body1`, `body2`: the MuJoCo bodies of the first such contact.
    ContactStarted {
        step: u64,
        kind: usize,
        body1: usize,
        body2: usize,
    },
    /// The contact of `kind` is over, after `steps` steps.
    ContactEnded {
        step: u64,
        kind: usize,
        steps: u64,
    },
}

/// Checks a command against the joints' effort limits; `Ok` means it may reach the physics.
pub fn validate_command(tau: &[f64; JOINTS], effort: &[f64; JOINTS]) -> Result<(), RejectReason> {
    if let Some(joint) = tau.iter().position(|t| !t.is_finite()) {
        return Err(RejectReason::NotFinite { joint });
    }
    if let Some(joint) = (0..JOINTS).find(|&j| tau[j].abs() > effort[j]) {
        return Err(RejectReason::BeyondEffort {
            joint,
            tau: tau[joint],
            limit: effort[joint],
        });
    }
    Ok(())
}

/// Why a plant could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    #[error("the MuJoCo model has {found} degrees of freedom, the plant drives exactly {JOINTS}")]
    WrongDof { found: usize },
    #[error("the MuJoCo model has no mocap body '{0}'")]
    MissingBody(&'static str),
    #[error("scenario push[{index}]: body '{body}' is not in the model")]
    UnknownPushBody { index: usize, body: String },
    #[error("the robot has limits for {found} joints, the plant drives exactly {JOINTS}")]
    WrongLimits { found: usize },
    #[error("{what} limit of joint {joint} is {value}: must be finite and > 0")]
    BadLimit {
        joint: usize,
        what: &'static str,
        value: f64,
    },
    #[error(
        "position limits of joint {joint} are [{lower}, {upper}]: must be finite, lower < upper"
    )]
    BadRange {
        joint: usize,
        lower: f64,
        upper: f64,
    },
}

/// What a geom of the scene is, for contact accounting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum GeomKind {
    Arm,
    /// Touched by an arm geom: a [`contact`] kind.
    Surface(usize),
    /// Never a violation (e.g. a non-colliding marker).
    Other,
}

#[derive(Debug, Clone, Copy)]
struct ResolvedPush {
    body: usize,
    start_s: f64,
    end_s: f64,
    wrench: [f64; 6],
    /// Applied in the previous step (for the start and end events).
    active: bool,
}

pub struct Plant<'m> {
    model: &'m MjModel,
    data: MjData<&'m MjModel>,
    scenario: Scenario,
    pushes: Vec<ResolvedPush>,
    target_mocap: usize,
    obstacle_mocap: Option<usize>,
    effort: [f64; JOINTS],
    velocity_limit: [f64; JOINTS],
    /// Position limits brought in by the margin: beyond them a joint is at its limit.
    lower_watch: [f64; JOINTS],
    upper_watch: [f64; JOINTS],
    geom_kind: Vec<GeomKind>,
    /// Each geom's body (for the contact events).
    geom_body: Vec<usize>,
    v_previous: [f64; JOINTS],
    /// The contact bits of the previous step, and when each kind's contact began.
    contacts_previous: u32,
    contact_began: [u64; contact::KINDS],
    damping: [f64; JOINTS],
    brake_steps: u64,
    brake_kp: f64,
    brake_kd: f64,
    timestep_ns: u64,
    // command gate
    tau_command: [f64; JOINTS],
    last_command_seq: Option<u64>,
    steps_since_fresh: u64,
    brake_hold: Option<[f64; JOINTS]>,
    /// Steps left of the watch after the last brake release (`RELEASE_WATCH_NS`).
    release_watch_steps: u64,
    rejected_total: u64,
    rejected_in_episode: u64,
    latest_rejected: bool,
    lockstep: bool,
    steps: u64,
    state: RobotState,
    scratch_a: [f64; JOINTS],
    scratch_tau: [f64; JOINTS],
}

impl<'m> Plant<'m> {
    /// A plant on `model` (a scene built by [`crate::scene::scene_model`]) with the arm at
    /// the scenario's initial posture, at rest, brakes engaged. `limits` are the URDF's.
    pub fn new(
        model: &'m MjModel,
        settings: &PlantSettings,
        scenario: Scenario,
        limits: &[JointLimits],
    ) -> Result<Self, PlantError> {
        if model.nv() as usize != JOINTS || model.nq() as usize != JOINTS {
            return Err(PlantError::WrongDof {
                found: model.nv() as usize,
            });
        }
        if limits.len() != JOINTS {
            return Err(PlantError::WrongLimits {
                found: limits.len(),
            });
        }
        for (j, l) in limits.iter().enumerate() {
            for (what, value) in [("effort", l.effort), ("velocity", l.velocity)] {
                if !(value.is_finite() && value > 0.0) {
                    return Err(PlantError::BadLimit {
                        joint: j + 1,
                        what,
                        value,
                    });
                }
            }
            if !(l.lower.is_finite() && l.upper.is_finite() && l.lower < l.upper) {
                return Err(PlantError::BadRange {
                    joint: j + 1,
                    lower: l.lower,
                    upper: l.upper,
                });
            }
        }
        let effort = std::array::from_fn(|j| limits[j].effort);
        let margin = settings.joint_limit_margin_rad;
        let mocap_of = |name: &'static str| -> Option<usize> {
            let body = model.name_to_id(MjtObjBase::mjOBJ_BODY, name)?;
            let id = model.body_mocapid()[body];
            (id >= 0).then_some(id as usize)
        };
        let target_mocap = mocap_of(TARGET_BODY).ok_or(PlantError::MissingBody(TARGET_BODY))?;
        let obstacle_mocap = mocap_of(OBSTACLE_BODY);
        let geom_kind = classify_geoms(model);
        let geom_body = model.geom_bodyid().iter().map(|b| *b as usize).collect();
        let mut pushes = Vec::with_capacity(scenario.pushes.len());
        for (index, push) in scenario.pushes.iter().enumerate() {
            let body = model
                .name_to_id(MjtObjBase::mjOBJ_BODY, &push.body)
                .ok_or_else(|| PlantError::UnknownPushBody {
                    index,
                    body: push.body.clone(),
                })?;
            let f = push.force;
            let t = push.torque;
            pushes.push(ResolvedPush {
                body,
                start_s: push.start_s,
                end_s: push.start_s + push.duration_s,
                wrench: [f[0], f[1], f[2], t[0], t[1], t[2]],
                active: false,
            });
        }
        let timestep = model.opt().timestep;
        let omega = std::f64::consts::TAU * settings.brake_frequency_hz;
        let mut damping = [0.0; JOINTS];
        damping.copy_from_slice(&model.dof_damping()[..JOINTS]);
        let mut plant = Self {
            model,
            data: model.make_data(),
            pushes,
            target_mocap,
            obstacle_mocap,
            effort,
            velocity_limit: std::array::from_fn(|j| limits[j].velocity),
            lower_watch: std::array::from_fn(|j| limits[j].lower + margin),
            upper_watch: std::array::from_fn(|j| limits[j].upper - margin),
            geom_kind,
            geom_body,
            v_previous: [0.0; JOINTS],
            contacts_previous: 0,
            contact_began: [0; contact::KINDS],
            damping,
            brake_steps: ((settings.brake_timeout_s / timestep).round() as u64).max(1),
            brake_kp: omega * omega,
            brake_kd: 2.0 * omega,
            timestep_ns: (timestep * 1e9).round() as u64,
            tau_command: [0.0; JOINTS],
            last_command_seq: None,
            steps_since_fresh: 0,
            brake_hold: Some(scenario.initial_q),
            release_watch_steps: 0,
            rejected_total: 0,
            rejected_in_episode: 0,
            latest_rejected: false,
            lockstep: false,
            steps: 0,
            state: RobotState::default(),
            scratch_a: [0.0; JOINTS],
            scratch_tau: [0.0; JOINTS],
            scenario,
        };
        plant
            .data
            .qpos_mut()
            .copy_from_slice(&plant.scenario.initial_q);
        plant.data.qvel_mut().fill(0.0);
        plant.apply_scenario(0.0, 0, &mut |_| {});
        // The first step reports the pushes active from the start.
        for push in &mut plant.pushes {
            push.active = false;
        }
        plant.data.forward();
        plant.fill_state();
        plant.count_violations(0, &mut |_| {});
        // A contact from the start is reported by the first step.
        plant.contacts_previous = 0;
        Ok(plant)
    }

    /// Steps the brakes engage after without a fresh valid command.
    pub fn brake_steps(&self) -> u64 {
        self.brake_steps
    }

    pub fn set_lockstep(&mut self, lockstep: bool) {
        self.lockstep = lockstep;
        self.fill_state();
    }

    pub fn model(&self) -> &'m MjModel {
        self.model
    }

    pub fn data(&self) -> &MjData<&'m MjModel> {
        &self.data
    }

    /// The state after the latest step (`publish_time_ns` is left to the publisher).
    pub fn state(&self) -> &RobotState {
        &self.state
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    pub fn sim_time(&self) -> f64 {
        self.data.ffi().time
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Advances one timestep. `new_command` is a command received since the previous step
    /// (None: nothing new). Events worth logging go to `on_event`. Allocation-free.
    pub fn step(
        &mut self,
        new_command: Option<&TorqueCommand>,
        on_event: &mut impl FnMut(PlantEvent),
    ) {
        let step = self.steps;
        let mut fresh = false;
        match new_command {
            Some(command) if Some(command.seq) != self.last_command_seq => {
                match validate_command(&command.tau, &self.effort) {
                    Ok(()) => {
                        if self.rejected_in_episode > 0 {
                            on_event(PlantEvent::RejectionEnded {
                                step,
                                rejected: self.rejected_in_episode,
                            });
                            self.rejected_in_episode = 0;
                        }
                        self.tau_command = command.tau;
                        self.last_command_seq = Some(command.seq);
                        self.latest_rejected = false;
                        fresh = true;
                    }
                    Err(reason) => {
                        if self.rejected_in_episode == 0 {
                            on_event(PlantEvent::RejectionStarted {
                                step,
                                command_seq: command.seq,
                                reason,
                            });
                        }
                        self.rejected_in_episode += 1;
                        self.rejected_total += 1;
                        self.latest_rejected = true;
                    }
                }
            }
            _ => {}
        }
        if fresh {
            self.steps_since_fresh = 0;
            if self.brake_hold.take().is_some() {
                self.state.safety.brake_releases += 1;
                self.release_watch_steps = RELEASE_WATCH_NS.div_ceil(self.timestep_ns);
                on_event(PlantEvent::BrakesReleased {
                    step,
                    command_seq: self.last_command_seq.unwrap_or(0),
                });
            }
        } else {
            self.steps_since_fresh += 1;
            if self.brake_hold.is_none() && self.steps_since_fresh >= self.brake_steps {
                let mut hold = [0.0; JOINTS];
                hold.copy_from_slice(self.data.qpos());
                self.brake_hold = Some(hold);
                // The brakes' own stop is not a jump at a release.
                self.release_watch_steps = 0;
                on_event(PlantEvent::BrakesEngaged {
                    step,
                    steps_without_command: self.steps_since_fresh,
                });
            }
        }

        if !fresh && self.release_watch_steps > 0 {
            self.state.safety.release_steps_without_command += 1;
        }

        let t = self.sim_time();
        self.apply_scenario(t, step, on_event);
        // step1 evaluates the current state (mass matrix, bias forces) for the brakes; the
        // applied torque is then set before step2 integrates.
        self.data.step1();
        let tau = match self.brake_hold {
            Some(hold) => self.brake_torque(&hold),
            None => self.tau_command,
        };
        self.data.qfrc_applied_mut().copy_from_slice(&tau);
        self.v_previous.copy_from_slice(self.data.qvel());
        self.data.step2();
        self.steps += 1;
        self.fill_state();
        self.count_violations(step, on_event);
    }

    /// Sets the state's contact and limit bits and adds this step to its safety counters.
    /// MuJoCo's contacts are those of the position the step started from (collision runs
    /// in `mj_step1`): one step behind the state, immaterial at 1 ms for counting.
    /// A contact's beginning and end are events.
    fn count_violations(&mut self, step: u64, on_event: &mut impl FnMut(PlantEvent)) {
        let mut contacts = 0u32;
        let mut first_bodies = [(0usize, 0usize); contact::KINDS];
        for c in self.data.contact() {
            if c.exclude != 0 || c.dist > 0.0 {
                continue;
            }
            let kind = |g: i32| self.geom_kind[g as usize];
            let touched = match (kind(c.geom1), kind(c.geom2)) {
                (GeomKind::Arm, GeomKind::Arm) => Some(contact::SELF),
                (GeomKind::Arm, GeomKind::Surface(k)) | (GeomKind::Surface(k), GeomKind::Arm) => {
                    Some(k)
                }
                _ => None,
            };
            if let Some(k) = touched {
                if contacts & (1 << k) == 0 {
                    let body = |g: i32| self.geom_body[g as usize];
                    first_bodies[k] = (body(c.geom1), body(c.geom2));
                }
                contacts |= 1 << k;
            }
        }
        for (k, (body1, body2)) in first_bodies.into_iter().enumerate() {
            let (now, before) = (
                contacts & (1 << k) != 0,
                self.contacts_previous & (1 << k) != 0,
            );
            if now && !before {
                self.contact_began[k] = step;
                on_event(PlantEvent::ContactStarted {
                    step,
                    kind: k,
                    body1,
                    body2,
                });
            } else if before && !now {
                on_event(PlantEvent::ContactEnded {
                    step,
                    kind: k,
                    steps: step - self.contact_began[k],
                });
            }
        }
        self.contacts_previous = contacts;
        let s = &mut self.state;
        let mut at_limit = 0u32;
        let mut too_fast = false;
        let dt = self.timestep_ns as f64 * 1e-9;
        let watching_release = self.release_watch_steps > 0;
        self.release_watch_steps = self.release_watch_steps.saturating_sub(1);
        for j in 0..JOINTS {
            if s.q[j] <= self.lower_watch[j] || s.q[j] >= self.upper_watch[j] {
                at_limit |= 1 << j;
            }
            too_fast |= s.v[j].abs() > self.velocity_limit[j];
            if self.steps > 0 {
                let a = ((s.v[j] - self.v_previous[j]) / dt).abs();
                let max = &mut s.safety.max_acceleration[j];
                *max = max.max(a);
                if watching_release {
                    let max = &mut s.safety.release_max_acceleration[j];
                    *max = max.max(a);
                }
            }
        }
        s.contacts = contacts;
        s.joints_at_limit = at_limit;
        let counters: &mut SafetyCounters = &mut s.safety;
        for (k, steps) in counters.contact_steps.iter_mut().enumerate() {
            *steps += u64::from(contacts & (1 << k) != 0);
        }
        counters.joint_limit_steps += u64::from(at_limit != 0);
        counters.velocity_limit_steps += u64::from(too_fast);
    }

    /// Computed-torque position hold: tau = M (kp (q_hold - q) - kd v) + bias, clamped to the
    /// effort limits.
    fn brake_torque(&mut self, hold: &[f64; JOINTS]) -> [f64; JOINTS] {
        let q = self.data.qpos();
        let v = self.data.qvel();
        for j in 0..JOINTS {
            self.scratch_a[j] = self.brake_kp * (hold[j] - q[j]) - self.brake_kd * v[j];
        }
        let model = self.model();
        // SAFETY: both pointers hold nv = JOINTS values; qM is current after step1.
        unsafe {
            mujoco_c::mj_mulM(
                model.ffi(),
                self.data.ffi(),
                self.scratch_tau.as_mut_ptr(),
                self.scratch_a.as_ptr(),
            );
        }
        let bias = self.data.qfrc_bias();
        let mut tau = [0.0; JOINTS];
        for j in 0..JOINTS {
            tau[j] = (self.scratch_tau[j] + bias[j]).clamp(-self.effort[j], self.effort[j]);
        }
        tau
    }

    /// Puts the cube where the scenario says and applies the pushes active at `t`.
    fn apply_scenario(&mut self, t: f64, step: u64, on_event: &mut impl FnMut(PlantEvent)) {
        let (position, orientation) = self.scenario.target_at(t);
        self.data.mocap_pos_mut()[self.target_mocap] = position;
        self.data.mocap_quat_mut()[self.target_mocap] = orientation;
        if let (Some(id), Some(obstacle)) = (self.obstacle_mocap, self.scenario.obstacle) {
            self.data.mocap_pos_mut()[id] = obstacle.position;
        }
        let xfrc = self.data.xfrc_applied_mut();
        for push in &self.pushes {
            xfrc[push.body] = [0.0; 6];
        }
        for (index, push) in self.pushes.iter_mut().enumerate() {
            let active = t >= push.start_s && t < push.end_s;
            if active {
                for (f, w) in xfrc[push.body].iter_mut().zip(push.wrench) {
                    *f += w;
                }
            }
            if active != push.active {
                push.active = active;
                on_event(if active {
                    PlantEvent::PushStarted { step, index }
                } else {
                    PlantEvent::PushEnded { step, index }
                });
            }
        }
    }

    fn fill_state(&mut self) {
        let applied = self.data.qfrc_applied();
        let s = &mut self.state;
        s.seq = self.steps;
        s.sim_time_ns = self.steps * self.timestep_ns;
        s.q.copy_from_slice(self.data.qpos());
        s.v.copy_from_slice(self.data.qvel());
        s.tau_applied.copy_from_slice(applied);
        for (j, measured) in s.tau_measured.iter_mut().enumerate() {
            *measured = applied[j] - self.damping[j] * s.v[j];
        }
        s.last_command_seq = self.last_command_seq.unwrap_or(0);
        s.rejected_commands = self.rejected_total;
        let mut bits = 0;
        if self.brake_hold.is_some() {
            bits |= status::BRAKES_ENGAGED;
        }
        if self.latest_rejected {
            bits |= status::COMMAND_REJECTED;
        }
        if self.lockstep {
            bits |= status::LOCKSTEP;
        }
        s.status = bits;
    }

    /// The scenario's target pose now (position, orientation w, x, y, z).
    pub fn target_pose(&self) -> ([f64; 3], [f64; 4]) {
        (
            self.data.mocap_pos()[self.target_mocap],
            self.data.mocap_quat()[self.target_mocap],
        )
    }
}

/// Each geom's kind: the table and the floor by name, the obstacle by its body, markers
/// that collide with nothing as other, and every geom of a moving (non-world, non-mocap)
/// body as the arm's.
fn classify_geoms(model: &MjModel) -> Vec<GeomKind> {
    let obstacle = model.name_to_id(MjtObjBase::mjOBJ_BODY, OBSTACLE_BODY);
    (0..model.ngeom() as usize)
        .map(|g| {
            let body = model.geom_bodyid()[g] as usize;
            let collides = model.geom_contype()[g] != 0 || model.geom_conaffinity()[g] != 0;
            if !collides {
                return GeomKind::Other;
            }
            if body == 0 {
                return match model.id_to_name(MjtObjBase::mjOBJ_GEOM, g) {
                    Some(TABLE_GEOM) => GeomKind::Surface(contact::TABLE),
                    Some(FLOOR_GEOM) => GeomKind::Surface(contact::FLOOR),
                    _ => GeomKind::Other,
                };
            }
            if Some(body) == obstacle {
                return GeomKind::Surface(contact::OBSTACLE);
            }
            if model.body_mocapid()[body] >= 0 {
                GeomKind::Other
            } else {
                GeomKind::Arm
            }
        })
        .collect()
}
