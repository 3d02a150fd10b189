//! One control cycle, free of IPC and timing: take the newest robot state and plan, check
//! them, run the watchdogs, and compute the torque command.
//!
//! - Tracking: the plan is read at `tau = t_state - t_planned_from` (its own clock, so the
//!   planner's latency does not shift it) by [`interpolate`], as the exact motion of the
//!   QP's piecewise-constant acceleration, and tracked with
//!   `tau = RNEA(q, v, a_des + kp (q_des - q) + kd (v_des - v))` (RNEA with the joints'
//!   viscous damping, which the plant has), saturated to the effort limits: the inverse
//!   dynamics of the planned acceleration plus a PD on the acceleration, which RNEA turns
//!   into torque through the mass matrix (`RNEA(q, v, a_des) + M(q) (kp e + kd e_dot)`).
//!   Joint-space torque gains instead (`+ Kp e + Kd e_dot` outside the RNEA) cannot be
//!   stable in every posture at 1 kHz: near joint 2 = 0 the axes of joints 1 and 3 line up
//!   and their counter-rotation moves almost no inertia, so any damping torque large
//!   enough for joint 1 over-corrects that mode each step (measured: an oscillation growing
//!   to 5000 rad/s^2 within 0.2 s). Through the mass matrix every mode gets the same
//!   closed loop, `kd * period` far below the sampling's bound.
//! - Into tracking from the hold, the plan's clock may start at the state the controller
//!   first tracks it from instead: while the planner computed, the hold kept the arm where
//!   it was (at rest, mostly), not moving as the plan does. Read on its own clock the plan
//!   would be a planner's latency ahead of the arm from its first cycle, and the PD's
//!   catch-up would accelerate the arm beyond the plan (measured: 6% beyond a plan at its
//!   bound, for 1.5 ms of latency). Of the two readings, the one closer to the arm (the
//!   smaller PD correction) is kept for that plan; plans that arrive while tracking follow
//!   their own clock, as the arm did. The choice is made again at each new state until one
//!   says the plant applied a tracking command (`RobotState::last_command_seq`): a command
//!   can come too late for its step (a cycle that overran answers its state twice, the
//!   second time, with the plan, after the plant stepped on the first), and until then the
//!   hold's torque, not the plan's, moved the arm (measured: 2.60 rad/s^2 against a plan
//!   at its 2.5 bound, in 2 of 44 soak runs of the supervisor's test on a loaded machine).
//! - Hold (no plan, or the plan has run out): a controlled stop. From the position and
//!   velocity the hold began with, each joint slows at its `hold.deceleration` to rest
//!   ([`StopProfile`]), tracked with inverse dynamics and the hold gains; then a damped
//!   spring where it stopped. A moving arm is never yanked back to where the hold began.
//! - The plant's brakes (the state says they hold the arm, though the controller was
//!   commanding: its commands did not reach the plant in time): the brakes moved the arm,
//!   so the plan is dropped and the hold starts afresh from each braked state; a plan
//!   planned from a state before the brakes let go no longer starts where the arm is and is
//!   refused. When the brakes release the arm continues from the hold's controlled stop.
//! - Overspeed (a state with a joint faster than `hold.overspeed_fraction` of its URDF
//!   velocity limit: the plans keep 90%, so a push or a blow did it): the plan is dropped
//!   and the hold stops the arm along one path at `hold.overspeed_deceleration`
//!   ([`StopProfile::along_one_path`]), afresh from every such state and with no torque
//!   blend, so it brakes against a push while the push lasts. Plans from those states are
//!   refused: each starts at the pushed speed and may brake only at the plans' bound (a
//!   pushed wrist joint at 8.7 rad/s, 3.7x its limit, took a second back under it and ran
//!   into link 5; measured in `vocam eval --pushes`). Once every joint is below the
//!   release threshold the stop made from the last fast state runs on to rest (a few ms;
//!   the gentle hold from there took up to 2 s and, with the planner refusing plans near
//!   the table, carried a pushed wrist onto it), and the first plan from a state after
//!   the stop is tracked.
//! - Stale state (no new state for `state_stale_cycles`): nothing is integrated from the
//!   old state; the command is the hold at the last known position with zero velocity.
//! - Rejected input: a state or plan with NaN/inf or impossible sizes is counted and
//!   ignored; the last good behaviour goes on.
//! - A mode change blends the torque over `blend_cycles`, and while blending the command
//!   changes by at most `max_torque_step` per cycle; except from the hold into tracking.
//!   That plan starts at a state of the hold's own motion, so its torque differs only by
//!   its acceleration, a step no larger than the one at each of its knots; a blend would
//!   make the arm lag the plan, and the PD then catches up harder than the plan accelerates
//!   (measured: 4.1 rad/s^2 against a plan at its 2.5 bound, right after a brake release).
//!
//! A cycle allocates nothing.

use robot_model::{Data, Model, rnea_with_damping};
use shm_schema::messages::{
    JOINTS, PLAN_MAX_KNOTS, Plan, RobotState, TorqueCommand, command_mode, status,
};

use crate::config::ControllerConfig;

/// What the controller is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Tracking a plan.
    Track,
    /// Damped hold: no usable plan.
    Hold,
    /// The robot state stopped coming: zero-velocity hold at the last known position.
    StaleStateHold,
}

impl Mode {
    /// The [`command_mode`] value sent with the command and in the heartbeat.
    pub fn command_mode(self) -> u32 {
        match self {
            Mode::Track => command_mode::TRACK,
            Mode::Hold => command_mode::HOLD,
            Mode::StaleStateHold => command_mode::STALE_STATE_HOLD,
        }
    }
}

/// Why the mode changed, or what was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reason {
    NoPlanYet,
    PlanRanOut,
    FreshPlan,
    StateStale,
    StateBack,
    NotFinite,
    BadKnots,
    BadDt,
    /// Planned from a state later than the one tracked against: a plan for another run
    /// of the plant (it restarted from its start), which must not be tracked.
    PlanAheadOfState,
    /// The plant's brakes engaged while the controller was commanding.
    BrakesEngaged,
    /// Planned from a state before the plant's brakes last held the arm.
    PlannedBeforeBrakes,
    /// Planned from a state older than `watchdog.max_plan_age_ms` when it arrived.
    PlanTooOld,
    /// A joint faster than `hold.overspeed_fraction` of its velocity limit.
    Overspeed,
    /// Planned from a state of the overspeed stop (a joint too fast).
    PlannedWhileOverspeed,
}

impl std::fmt::Display for Reason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Reason::NoPlanYet => "no plan yet",
            Reason::PlanRanOut => "the plan ran past its horizon",
            Reason::FreshPlan => "a fresh plan",
            Reason::StateStale => "no new robot state",
            Reason::StateBack => "robot states again",
            Reason::NotFinite => "NaN or infinite values",
            Reason::BadKnots => "knot count outside 2..=16",
            Reason::BadDt => "dt not finite and in (0, 1] s",
            Reason::PlanAheadOfState => {
                "planned from a later state than the current one (the plant restarted)"
            }
            Reason::BrakesEngaged => "the plant's brakes engaged (no command reached it in time)",
            Reason::PlannedBeforeBrakes => {
                "planned from a state before the plant's brakes stopped the arm"
            }
            Reason::PlanTooOld => "planned from a state older than the plan age limit",
            Reason::Overspeed => {
                "a joint near its velocity limit (a push or a blow): stopping along one path"
            }
            Reason::PlannedWhileOverspeed => "planned from a state with a joint too fast",
        })
    }
}

/// What the controller's log should say (once, not every cycle).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControllerEvent {
    ModeChanged {
        cycle: u64,
        from: Mode,
        to: Mode,
        why: Reason,
    },
    /// First rejected plan of an episode (later ones are counted).
    PlanRejected {
        cycle: u64,
        plan_seq: u64,
        why: Reason,
    },
    /// First rejected state of an episode.
    StateRejected {
        cycle: u64,
        state_seq: u64,
        why: Reason,
    },
    /// The robot state's count went backwards: a new plant instance (restarted from its
    /// start). The controller starts afresh, as a new controller would.
    PlantRestarted {
        cycle: u64,
        from_seq: u64,
        to_seq: u64,
    },
}

/// Counters since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Counters {
    pub cycles: u64,
    pub commands: u64,
    pub rejected_plans: u64,
    /// Of those, refused as too old when they arrived (`watchdog.max_plan_age_ms`).
    pub old_plans: u64,
    pub rejected_states: u64,
    pub mode_changes: u64,
    /// Commands with a torque clamped to its effort limit.
    pub saturated_commands: u64,
    /// Overspeed stops begun (a state with a joint too fast after one without: a push or
    /// a blow).
    pub overspeed_stops: u64,
}

/// The desired state read from a plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Desired {
    pub q: [f64; JOINTS],
    pub v: [f64; JOINTS],
    pub a: [f64; JOINTS],
}

/// The hold's controlled stop: from `q0`, `v0` at simulated time `start_ns`, each joint
/// slows at its deceleration until at rest, then stays where it stopped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StopProfile {
    pub q0: [f64; JOINTS],
    pub v0: [f64; JOINTS],
    pub start_ns: u64,
    /// Each joint's deceleration (rad/s^2).
    pub deceleration: [f64; JOINTS],
}

/// Where a stop must end: each joint's position range (the URDF's, less the hold's
/// margin), and how hard a stop may brake to stay inside it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StopLimits {
    pub lower: [f64; JOINTS],
    pub upper: [f64; JOINTS],
    pub max_deceleration: [f64; JOINTS],
}

impl StopLimits {
    /// The deceleration joint `j` needs to stop from `state` inside its position range
    /// (0 at rest or moving away from the nearer limit's side), at most `at_most`.
    fn needed_deceleration(&self, state: &RobotState, j: usize, at_most: f64) -> f64 {
        let v0 = state.v[j];
        let room = if v0 > 0.0 {
            self.upper[j] - state.q[j]
        } else {
            state.q[j] - self.lower[j]
        };
        let needed = if room > 1e-6 {
            v0 * v0 / (2.0 * room)
        } else {
            f64::INFINITY
        };
        needed.min(at_most)
    }
}

impl StopProfile {
    /// The stop of the motion `state` shows: each joint at its `deceleration`, or harder
    /// (up to `limits.max_deceleration`) where that would carry it past its position
    /// limit. A gentle stop is what the hold is for, but not at the price of running a
    /// joint into its end stop (with the plans' joint speeds, a stop at 1 rad/s^2 takes
    /// up to 2 rad).
    pub fn from_state(
        state: &RobotState,
        deceleration: &[f64; JOINTS],
        limits: &StopLimits,
    ) -> Self {
        let deceleration = std::array::from_fn(|j| {
            deceleration[j].max(limits.needed_deceleration(state, j, limits.max_deceleration[j]))
        });
        Self {
            q0: state.q,
            v0: state.v,
            start_ns: state.sim_time_ns,
            deceleration,
        }
    }

    /// The overspeed stop of the motion `state` shows: all joints slow together and come
    /// to rest at the same instant, so the arm stops on the joint-space line it was moving
    /// along (the path the plans' braking reference takes, so within what their Cartesian
    /// rows were written for), as fast as the tightest joint's `max_deceleration` allows
    /// (also when only a position limit started it: a stop only as hard as the nearest
    /// limit needed recovered 4-9 points fewer of the pushes on seed 7, the arm coasting
    /// further). A joint whose stop would still end past its position limit brakes harder
    /// (up to its bound), which bends the path only where a limit forces it.
    pub fn along_one_path(
        state: &RobotState,
        max_deceleration: &[f64; JOINTS],
        limits: &StopLimits,
    ) -> Self {
        let t_stop = (0..JOINTS)
            .map(|j| state.v[j].abs() / max_deceleration[j])
            .fold(0.0, f64::max);
        let deceleration = std::array::from_fn(|j| {
            let v0 = state.v[j].abs();
            let along = if v0 > 0.0 {
                v0 / t_stop
            } else {
                max_deceleration[j]
            };
            along.max(limits.needed_deceleration(state, j, max_deceleration[j]))
        });
        Self {
            q0: state.q,
            v0: state.v,
            start_ns: state.sim_time_ns,
            deceleration,
        }
    }

    /// At rest at `q` (no motion to stop).
    pub fn at_rest(q: [f64; JOINTS], start_ns: u64) -> Self {
        Self {
            q0: q,
            v0: [0.0; JOINTS],
            start_ns,
            deceleration: [1.0; JOINTS],
        }
    }

    /// The desired motion at simulated time `now_ns`, joint j slowing at its
    /// deceleration `a`: `v = v0 - a t`, `q = q0 + v0 t - a t^2 / 2` until `v` reaches 0
    /// at `t_j = |v0| / a`, then `q` stays at `q0 + v0 t_j / 2` (t from the start).
    pub fn desired(&self, now_ns: u64) -> Desired {
        let t = now_ns.saturating_sub(self.start_ns) as f64 * 1e-9;
        let mut d = Desired {
            q: self.q0,
            v: [0.0; JOINTS],
            a: [0.0; JOINTS],
        };
        for (j, deceleration) in self.deceleration.iter().enumerate() {
            let v0 = self.v0[j];
            let a = -deceleration.copysign(v0);
            let t_stop = v0.abs() / deceleration;
            let s = t.min(t_stop);
            d.q[j] = self.q0[j] + v0 * s + 0.5 * a * s * s;
            if t < t_stop {
                d.v[j] = v0 + a * t;
                d.a[j] = a;
            }
        }
        d
    }
}

/// Below this speed (rad/s) a joint beyond the hold's margin does not start the overspeed
/// stop: its stop would take under 3e-5 rad, and an arm held at rest there would
/// otherwise refuse every plan.
pub const CREEP_SPEED: f64 = 0.05;

/// Duration a plan covers: from its first to its last knot.
pub fn horizon_s(plan: &Plan) -> f64 {
    plan.dt * (plan.knots.saturating_sub(1)) as f64
}

/// Reads a plan at `t` seconds after the state it was planned from, as the motion the QP's
/// dynamics describe (a piecewise-constant acceleration): within interval k, `a = a_k`,
/// `v = v_k + a_k s` and `q = q_k + v_k s + a_k s^2 / 2` (s = t - k dt), consistent (v is
/// q's derivative, a is v's) and exact at every knot. Before the first knot it reads the first; past the last it
/// holds the last knot with zero acceleration. `None` if `t` is past the horizon.
pub fn interpolate(plan: &Plan, t: f64) -> Option<Desired> {
    let knots = plan.knots as usize;
    let horizon = horizon_s(plan);
    if t > horizon + 1e-9 {
        return None;
    }
    let t = t.clamp(0.0, horizon);
    let k = ((t / plan.dt).floor() as usize).min(knots - 2);
    let s = t - k as f64 * plan.dt;
    Some(Desired {
        q: std::array::from_fn(|j| plan.q[k][j] + plan.v[k][j] * s + 0.5 * plan.a[k][j] * s * s),
        v: std::array::from_fn(|j| plan.v[k][j] + plan.a[k][j] * s),
        a: plan.a[k],
    })
}

/// The clock shift (ns) that reads a plan entered from the hold closest to the arm's
/// `state`: 0 (its own clock) or the time since its state (its first knot now), whichever
/// needs the smaller PD correction `kp e + kd e_dot` (largest over the joints). A plan
/// already past its horizon on its own clock has run out and stays so (0).
fn clock_shift_closer_to(
    plan: &Plan,
    state: &RobotState,
    (kp, kd): ([f64; JOINTS], [f64; JOINTS]),
) -> i64 {
    let elapsed_ns = state.sim_time_ns as i64 - plan.state_sim_time_ns as i64;
    if elapsed_ns <= 0 {
        return 0;
    }
    let correction = |d: Desired| {
        (0..JOINTS)
            .map(|j| (kp[j] * (d.q[j] - state.q[j]) + kd[j] * (d.v[j] - state.v[j])).abs())
            .fold(0.0, f64::max)
    };
    match (
        interpolate(plan, 0.0),
        interpolate(plan, elapsed_ns as f64 * 1e-9),
    ) {
        (Some(first), Some(own)) if correction(first) < correction(own) => elapsed_ns,
        _ => 0,
    }
}

/// Checks a plan's numbers; `Ok` means it may be tracked.
pub fn validate_plan(plan: &Plan) -> Result<(), Reason> {
    let knots = plan.knots as usize;
    if !(2..=PLAN_MAX_KNOTS).contains(&knots) {
        return Err(Reason::BadKnots);
    }
    if !(plan.dt.is_finite() && plan.dt > 0.0 && plan.dt <= 1.0) {
        return Err(Reason::BadDt);
    }
    let finite = |rows: &[[f64; JOINTS]]| rows.iter().flatten().all(|x| x.is_finite());
    if !finite(&plan.q[..knots]) || !finite(&plan.v[..knots]) || !finite(&plan.a[..knots - 1]) {
        return Err(Reason::NotFinite);
    }
    Ok(())
}

fn validate_state(state: &RobotState) -> Result<(), Reason> {
    if state.q.iter().chain(&state.v).all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(Reason::NotFinite)
    }
}

/// What a controller is made of and never changes: the robot model, the configuration and
/// what is derived from them (Pinocchio's `Model`; the per-cycle rest is [`Controller`]'s).
struct Settings {
    model: Model,
    config: ControllerConfig,
    /// `kp`, `kd` (1/s^2, 1/s) of tracking and of the hold.
    track_gains: ([f64; JOINTS], [f64; JOINTS]),
    hold_gains: ([f64; JOINTS], [f64; JOINTS]),
    stop_limits: StopLimits,
    /// |v_j| above this starts the overspeed stop (`hold.overspeed_fraction` of the
    /// URDF's velocity limits; infinite for a joint without one).
    overspeed_above: [f64; JOINTS],
    /// ...and ends when every joint is below this (`hold.overspeed_release_fraction`).
    release_below: [f64; JOINTS],
    effort: [f64; JOINTS],
    period_ns: u64,
    max_plan_age_ns: u64,
}

impl Settings {
    fn new(model: Model, config: ControllerConfig) -> Self {
        let effort = std::array::from_fn(|j| model.limits[j].effort);
        let margin = config.hold.limit_margin_rad;
        let stop_limits = StopLimits {
            lower: std::array::from_fn(|j| model.limits[j].lower + margin[j]),
            upper: std::array::from_fn(|j| model.limits[j].upper - margin[j]),
            max_deceleration: config.hold.max_deceleration,
        };
        let of_velocity_limits = |fraction: f64| {
            std::array::from_fn(|j| {
                let limit = model.limits[j].velocity;
                if limit.is_finite() && limit > 0.0 {
                    fraction * limit
                } else {
                    f64::INFINITY
                }
            })
        };
        Self {
            overspeed_above: of_velocity_limits(config.hold.overspeed_fraction),
            release_below: of_velocity_limits(config.hold.overspeed_release_fraction),
            period_ns: config.period_ns(),
            max_plan_age_ns: (config.watchdog.max_plan_age_ms * 1e6).round() as u64,
            track_gains: config.gains.kp_kd(),
            hold_gains: config.hold.gains().kp_kd(),
            stop_limits,
            effort,
            model,
            config,
        }
    }

    /// Whether `state` needs the overspeed stop: a joint faster than `overspeed_above`, or
    /// one moving towards a position limit (faster than [`CREEP_SPEED`]) that braking at
    /// `hold.max_deceleration` would carry past the hold's margin (the plans brake at most
    /// at half that: a plan heading there was relaxed to "no worse than braking" after a
    /// push, and would run the joint into its limit). A stop under way (`stopping`) goes
    /// on while a joint is above `release_below`, or could not stop inside its range at
    /// the hold's gentle `deceleration`.
    fn too_fast(&self, state: &RobotState, stopping: bool) -> bool {
        let (speeds, deceleration) = if stopping {
            (&self.release_below, &self.config.hold.deceleration)
        } else {
            (&self.overspeed_above, &self.stop_limits.max_deceleration)
        };
        (0..JOINTS).any(|j| {
            let speed = state.v[j].abs();
            speed > speeds[j]
                || (speed > CREEP_SPEED
                    && self
                        .stop_limits
                        .needed_deceleration(state, j, f64::INFINITY)
                        > deceleration[j])
        })
    }
}

/// What a new, valid state taken this cycle says (all false without one).
#[derive(Debug, Clone, Copy, Default)]
struct StateNews {
    /// The brakes hold the arm on it: they, not the commands, moved it.
    braked: bool,
    /// A joint too fast on it (a push, a blow): the overspeed stop, afresh.
    overspeed: bool,
}

/// Why the plan was let go this cycle, if it was.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PlanDropped {
    Kept,
    /// Made before the brakes moved the arm: it no longer starts where the arm is.
    ByBrakes,
    /// Tracked into a joint's overspeed: the stop takes over at once.
    ByOverspeed,
    /// From a later point of the simulated clock than the state: another run's.
    AheadOfState,
}

/// The 1 kHz torque controller: one [`Controller::cycle`] per robot state, in phases
/// (take the state, take the plan, choose the mode, enter it, compute the torque,
/// publish), on immutable [`Settings`] and the per-cycle data below.
pub struct Controller {
    settings: Settings,
    /// RNEA's workspace.
    data: Data,
    state: Option<RobotState>,
    cycles_since_state: u64,
    plan: Option<Plan>,
    /// How much later than its own clock the plan is read (ns): see the module's doc.
    plan_clock_shift_ns: i64,
    /// Into tracking from the hold: the first tracking command's seq, until a state says
    /// the plant applied it or a later one (the plan's clock is chosen again meanwhile).
    track_entry_command: Option<u64>,
    mode: Mode,
    hold: StopProfile,
    /// Simulated time of the latest state on which the plant's brakes held the arm: plans
    /// from before it are refused (at a plant's start the arm is at rest on them, and the
    /// first plans come from the states after).
    braked_at_ns: Option<u64>,
    /// Simulated time of the latest state with a joint too fast: plans from it or before
    /// are refused.
    overspeed_at_ns: Option<u64>,
    /// Whether the latest state had a joint too fast.
    overspeeding: bool,
    blend_from: [f64; JOINTS],
    blend_left: u64,
    tau_prev: Option<[f64; JOINTS]>,
    rejecting_plans: bool,
    rejecting_states: bool,
    counters: Counters,
    desired: Option<Desired>,
    command: TorqueCommand,
}

impl Controller {
    /// A controller for `model` (its URDF's effort limits bound every command).
    pub fn new(model: Model, config: ControllerConfig) -> Self {
        Self {
            data: Data::new(&model),
            settings: Settings::new(model, config),
            state: None,
            cycles_since_state: 0,
            plan: None,
            plan_clock_shift_ns: 0,
            track_entry_command: None,
            mode: Mode::Hold,
            hold: StopProfile::at_rest([0.0; JOINTS], 0),
            braked_at_ns: None,
            overspeed_at_ns: None,
            overspeeding: false,
            blend_from: [0.0; JOINTS],
            blend_left: 0,
            tau_prev: None,
            rejecting_plans: false,
            rejecting_states: false,
            counters: Counters::default(),
            desired: None,
            command: TorqueCommand {
                seq: 0,
                state_seq: 0,
                publish_time_ns: 0,
                tau: [0.0; JOINTS],
                mode: command_mode::HOLD,
                ..TorqueCommand::default()
            },
        }
    }

    /// The plan being tracked or held to, if any.
    pub fn plan(&self) -> Option<&Plan> {
        self.plan.as_ref()
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The desired state of the last tracking cycle (None when not tracking).
    pub fn desired(&self) -> Option<&Desired> {
        self.desired.as_ref()
    }

    /// Whether the torque is still blending after a mode change.
    pub fn blending(&self) -> bool {
        self.blend_left > 0
    }

    /// Runs one cycle with what arrived since the previous one and returns the command to
    /// send (None until a first valid state arrived). `publish_time_ns` stamps it.
    pub fn cycle(
        &mut self,
        new_state: Option<&RobotState>,
        new_plan: Option<&Plan>,
        publish_time_ns: u64,
        on_event: &mut impl FnMut(ControllerEvent),
    ) -> Option<&TorqueCommand> {
        let cycle = self.counters.cycles;
        self.counters.cycles += 1;
        let news = self.take_state(new_state, cycle, on_event);
        let fresh_plan = self.take_plan(new_plan, cycle, on_event);
        let state = self.state?;
        let (mode, why) = self.choose_mode(&state, news, fresh_plan, cycle, on_event);
        self.enter_mode(mode, why, &state, news, cycle, on_event);
        let (tau, saturated_joints) = self.torque(&state);
        Some(self.publish(tau, saturated_joints, &state, publish_time_ns))
    }

    /// Phase 1: takes a new state (checked; a plant restarted is a new start) and says what
    /// it brought.
    fn take_state(
        &mut self,
        new_state: Option<&RobotState>,
        cycle: u64,
        on_event: &mut impl FnMut(ControllerEvent),
    ) -> StateNews {
        let mut fresh = false;
        if let Some(state) = new_state
            && self.state.is_none_or(|s| s.seq != state.seq)
        {
            match validate_state(state) {
                Ok(()) => {
                    if let Some(previous) = self.state
                        && (state.seq < previous.seq || state.sim_time_ns < previous.sim_time_ns)
                    {
                        // Another arm in another posture: neither the old plan nor a blend
                        // from the torque that held the old posture may reach it (both
                        // would pull it towards the old arm's place). Start as a new
                        // controller: hold where the arm is, no blend, no plan.
                        on_event(ControllerEvent::PlantRestarted {
                            cycle,
                            from_seq: previous.seq,
                            to_seq: state.seq,
                        });
                        self.plan = None;
                        self.tau_prev = None;
                        self.blend_left = 0;
                        self.mode = Mode::Hold;
                        self.braked_at_ns = None;
                        self.overspeed_at_ns = None;
                        self.overspeeding = false;
                    }
                    self.state = Some(*state);
                    self.rejecting_states = false;
                    fresh = true;
                }
                Err(why) => {
                    self.counters.rejected_states += 1;
                    if !self.rejecting_states {
                        self.rejecting_states = true;
                        on_event(ControllerEvent::StateRejected {
                            cycle,
                            state_seq: state.seq,
                            why,
                        });
                    }
                }
            }
        }
        let braked = fresh
            && self
                .state
                .is_some_and(|s| s.status & status::BRAKES_ENGAGED != 0);
        if braked && let Some(s) = &self.state {
            self.braked_at_ns = Some(s.sim_time_ns);
        }
        let overspeed = fresh
            && self.settings.config.hold.overspeed_stop
            && self
                .state
                .is_some_and(|s| self.settings.too_fast(&s, self.overspeeding));
        if fresh {
            self.counters.overspeed_stops += u64::from(overspeed && !self.overspeeding);
            self.overspeeding = overspeed;
        }
        if overspeed && let Some(s) = &self.state {
            self.overspeed_at_ns = Some(s.sim_time_ns);
        }
        self.cycles_since_state = if fresh {
            0
        } else {
            self.cycles_since_state + 1
        };
        StateNews { braked, overspeed }
    }

    /// Phase 2: takes a new plan if it may be tracked (checked, not made before the
    /// brakes or during an overspeed, not too old); whether one was taken.
    fn take_plan(
        &mut self,
        new_plan: Option<&Plan>,
        cycle: u64,
        on_event: &mut impl FnMut(ControllerEvent),
    ) -> bool {
        let Some(plan) = new_plan.filter(|plan| self.plan.is_none_or(|p| p.seq != plan.seq)) else {
            return false;
        };
        let before_brakes = self
            .braked_at_ns
            .is_some_and(|b| plan.state_sim_time_ns < b);
        // Its age on the plant's clock: valid whichever host planned it.
        let too_old = self.state.as_ref().is_some_and(|s| {
            s.sim_time_ns.saturating_sub(plan.state_sim_time_ns) > self.settings.max_plan_age_ns
        });
        let while_overspeed = self
            .overspeed_at_ns
            .is_some_and(|o| plan.state_sim_time_ns <= o);
        let checked = validate_plan(plan).and(if before_brakes {
            Err(Reason::PlannedBeforeBrakes)
        } else if while_overspeed {
            Err(Reason::PlannedWhileOverspeed)
        } else if too_old {
            Err(Reason::PlanTooOld)
        } else {
            Ok(())
        });
        match checked {
            Ok(()) => {
                self.plan = Some(*plan);
                self.plan_clock_shift_ns = 0;
                self.rejecting_plans = false;
                true
            }
            Err(why) => {
                self.counters.rejected_plans += 1;
                self.counters.old_plans += u64::from(why == Reason::PlanTooOld);
                if !self.rejecting_plans {
                    self.rejecting_plans = true;
                    on_event(ControllerEvent::PlanRejected {
                        cycle,
                        plan_seq: plan.seq,
                        why,
                    });
                }
                false
            }
        }
    }

    /// Phase 3: lets go of a plan the state outdates, reads the one kept at the state's
    /// time, and chooses the mode that follows, with why.
    fn choose_mode(
        &mut self,
        state: &RobotState,
        news: StateNews,
        mut fresh_plan: bool,
        cycle: u64,
        on_event: &mut impl FnMut(ControllerEvent),
    ) -> (Mode, Reason) {
        let stale = self.cycles_since_state >= self.settings.config.watchdog.state_stale_cycles;
        let dropped = self.drop_outdated_plan(state, news, stale, cycle, on_event);
        fresh_plan &= dropped == PlanDropped::Kept;
        // A state that says the plant applied a tracking command of this entry from the
        // hold settles the plan's clock; until then the hold's torque moved the arm, and
        // the clock is chosen again (at each new state, and for each new plan). Only this
        // controller's commands of the entry count: a plant that outlived an earlier
        // controller reports that one's (larger) seqs until it applies one of these.
        if self.cycles_since_state == 0
            && self.track_entry_command.is_some_and(|first| {
                (first..=self.counters.commands).contains(&state.last_command_seq)
            })
        {
            self.track_entry_command = None;
        }
        let entering = match self.mode {
            Mode::Hold => fresh_plan,
            Mode::Track => {
                self.track_entry_command.is_some() && (fresh_plan || self.cycles_since_state == 0)
            }
            Mode::StaleStateHold => false,
        };
        if entering
            && !stale
            && let Some(plan) = &self.plan
        {
            self.plan_clock_shift_ns =
                clock_shift_closer_to(plan, state, self.settings.track_gains);
        }
        // The plan, read at the time of the state it is tracked against.
        self.desired = if stale {
            None
        } else {
            self.plan.as_ref().and_then(|plan| {
                // In integer ns, so the watchdog fires on an exact cycle.
                let elapsed_ns = state.sim_time_ns as i64
                    - plan.state_sim_time_ns as i64
                    - self.plan_clock_shift_ns;
                let horizon_ns = (horizon_s(plan) * 1e9).round() as i64;
                let grace_ns = (self.settings.config.watchdog.plan_grace_cycles
                    * self.settings.period_ns) as i64;
                // Within the grace period past the horizon, the last knot is held.
                (elapsed_ns <= horizon_ns + grace_ns)
                    .then(|| interpolate(plan, elapsed_ns.min(horizon_ns) as f64 * 1e-9))
                    .flatten()
            })
        };
        match (stale, self.desired.is_some()) {
            (true, _) => (Mode::StaleStateHold, Reason::StateStale),
            (false, true) => (
                Mode::Track,
                if fresh_plan {
                    Reason::FreshPlan
                } else {
                    Reason::StateBack
                },
            ),
            (false, false) => (
                Mode::Hold,
                match dropped {
                    PlanDropped::ByBrakes => Reason::BrakesEngaged,
                    PlanDropped::ByOverspeed => Reason::Overspeed,
                    _ if news.overspeed => Reason::Overspeed,
                    PlanDropped::AheadOfState => Reason::PlanAheadOfState,
                    PlanDropped::Kept if self.plan.is_some() => Reason::PlanRanOut,
                    PlanDropped::Kept if self.mode == Mode::StaleStateHold => Reason::StateBack,
                    PlanDropped::Kept => Reason::NoPlanYet,
                },
            ),
        }
    }

    /// Lets go of the plan if the state outdates it: made before the brakes moved the
    /// arm, tracked into an overspeed, or from another run of the plant.
    fn drop_outdated_plan(
        &mut self,
        state: &RobotState,
        news: StateNews,
        stale: bool,
        cycle: u64,
        on_event: &mut impl FnMut(ControllerEvent),
    ) -> PlanDropped {
        let Some(plan) = self.plan else {
            return PlanDropped::Kept;
        };
        if news.braked && plan.state_sim_time_ns < state.sim_time_ns {
            self.plan = None;
            return PlanDropped::ByBrakes;
        }
        if news.overspeed {
            self.plan = None;
            return PlanDropped::ByOverspeed;
        }
        // A plan from a later point of the simulated clock than a fresh state belongs to
        // another run of the plant: reading it "before its first knot" would pull the arm
        // to where the old plant's arm was. It is dropped. A plan ahead by less than the
        // stale-state bound (plus two cycles) is the normal race between the planner's and
        // the controller's reads, or states the controller missed; while the state is
        // stale nothing is tracked anyway.
        let ahead_tolerance_ns = ((self.settings.config.watchdog.state_stale_cycles + 2)
            * self.settings.period_ns) as i64;
        if !stale && (plan.state_sim_time_ns as i64 - state.sim_time_ns as i64) > ahead_tolerance_ns
        {
            self.counters.rejected_plans += 1;
            on_event(ControllerEvent::PlanRejected {
                cycle,
                plan_seq: plan.seq,
                why: Reason::PlanAheadOfState,
            });
            self.plan = None;
            return PlanDropped::AheadOfState;
        }
        PlanDropped::Kept
    }

    /// Phase 4: enters `mode`: a hold begins its controlled stop at this state, a change
    /// blends the torque from the last command (or not, see the module's doc) and is an
    /// event.
    fn enter_mode(
        &mut self,
        mode: Mode,
        why: Reason,
        state: &RobotState,
        news: StateNews,
        cycle: u64,
        on_event: &mut impl FnMut(ControllerEvent),
    ) {
        let (braked, overspeed) = (news.braked, news.overspeed);
        let hold = &self.settings.config.hold;
        if mode != self.mode
            || self.tau_prev.is_none()
            || ((braked || overspeed) && mode == Mode::Hold)
        {
            // The hold starts at this state: a controlled stop from its motion (from rest
            // at its position when the state is stale: its velocity is old news).
            self.hold = match mode {
                Mode::Track => self.hold,
                Mode::Hold if overspeed => StopProfile::along_one_path(
                    state,
                    &hold.overspeed_deceleration,
                    &self.settings.stop_limits,
                ),
                Mode::Hold => {
                    StopProfile::from_state(state, &hold.deceleration, &self.settings.stop_limits)
                }
                Mode::StaleStateHold => StopProfile::at_rest(state.q, state.sim_time_ns),
            };
        }
        if mode != self.mode || self.tau_prev.is_none() {
            if let Some(prev) = self.tau_prev {
                // No blend from a command the brakes overrode: the plant did not apply it,
                // and blending from it would push the arm as it was pushed before the brakes.
                // None into tracking from the hold either (see the module's doc).
                self.blend_from = prev;
                self.blend_left =
                    if braked || overspeed || (self.mode == Mode::Hold && mode == Mode::Track) {
                        0
                    } else {
                        self.settings.config.watchdog.blend_cycles
                    };
            }
            // A change at the first command too: a controller started beside a planner
            // may find a plan of its first state and track from its first cycle.
            self.track_entry_command = (self.mode == Mode::Hold && mode == Mode::Track)
                .then_some(self.counters.commands + 1);
            if mode != self.mode {
                self.counters.mode_changes += 1;
                on_event(ControllerEvent::ModeChanged {
                    cycle,
                    from: self.mode,
                    to: mode,
                    why,
                });
            }
            self.mode = mode;
        }
        if overspeed {
            // The stop brakes now, whatever blend an earlier change began.
            self.blend_left = 0;
        }
    }

    /// Phase 5: the mode's torque (inverse dynamics of the plan or of the hold's stop, plus
    /// the gains on the error), blended after a change and clamped to the effort limits;
    /// with the joints that were clamped (a bit each).
    fn torque(&mut self, state: &RobotState) -> ([f64; JOINTS], u32) {
        let mut tau = match (self.mode, self.desired) {
            (Mode::Track, Some(d)) => {
                let (kp, kd) = self.settings.track_gains;
                let a: [f64; JOINTS] = std::array::from_fn(|j| {
                    d.a[j] + kp[j] * (d.q[j] - state.q[j]) + kd[j] * (d.v[j] - state.v[j])
                });
                let id =
                    rnea_with_damping(&self.settings.model, &mut self.data, &state.q, &state.v, &a);
                std::array::from_fn(|j| id[j])
            }
            (Mode::StaleStateHold, _) => self.hold_torque(&state.q, &[0.0; JOINTS], None),
            _ => self.hold_torque(&state.q, &state.v, Some(state.sim_time_ns)),
        };
        if self.blend_left > 0 {
            let watchdog = &self.settings.config.watchdog;
            let n = watchdog.blend_cycles as f64;
            let alpha = 1.0 - (self.blend_left - 1) as f64 / n;
            let prev = self.tau_prev.unwrap_or(self.blend_from);
            let step = &watchdog.max_torque_step;
            for j in 0..JOINTS {
                let blended = (1.0 - alpha) * self.blend_from[j] + alpha * tau[j];
                tau[j] = blended.clamp(prev[j] - step[j], prev[j] + step[j]);
            }
            self.blend_left -= 1;
        }
        let mut saturated_joints = 0;
        for (j, (t, e)) in tau.iter_mut().zip(&self.settings.effort).enumerate() {
            if t.abs() > *e {
                saturated_joints |= 1 << j;
            }
            *t = t.clamp(-e, *e);
        }
        (tau, saturated_joints)
    }

    /// Phase 6: the command of this cycle's torque, stamped `publish_time_ns`.
    fn publish(
        &mut self,
        tau: [f64; JOINTS],
        saturated_joints: u32,
        state: &RobotState,
        publish_time_ns: u64,
    ) -> &TorqueCommand {
        self.counters.saturated_commands += u64::from(saturated_joints != 0);
        self.tau_prev = Some(tau);
        self.counters.commands += 1;
        // The plan this torque follows: only while tracking (the hold's torque follows none).
        let followed = self.plan.as_ref().filter(|_| self.mode == Mode::Track);
        self.command = TorqueCommand {
            seq: self.counters.commands,
            state_seq: state.seq,
            publish_time_ns,
            plan_seq: followed.map_or(0, |p| p.seq),
            plan_measurement_time_ns: followed.map_or(0, |p| p.measurement_time_ns),
            tau,
            mode: self.mode.command_mode(),
            saturated_joints,
            saturated_commands: self.counters.saturated_commands,
        };
        &self.command
    }

    /// The hold's torque at simulated time `now_ns` of its stop (`None`: where it began):
    /// inverse dynamics of the stop's motion plus the hold gains on the error (gravity
    /// compensation and a damped spring once at rest).
    fn hold_torque(
        &mut self,
        q: &[f64; JOINTS],
        v: &[f64; JOINTS],
        now_ns: Option<u64>,
    ) -> [f64; JOINTS] {
        let d = match now_ns {
            Some(now) => self.hold.desired(now),
            None => self.hold.desired(self.hold.start_ns),
        };
        let (kp, kd) = self.settings.hold_gains;
        let a: [f64; JOINTS] =
            std::array::from_fn(|j| d.a[j] + kp[j] * (d.q[j] - q[j]) + kd[j] * (d.v[j] - v[j]));
        let id = rnea_with_damping(&self.settings.model, &mut self.data, q, v, &a);
        std::array::from_fn(|j| id[j])
    }
}
