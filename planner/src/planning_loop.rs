//! The body of the planner's loop thread, one function that the process's loop (on its
//! rate's clock, per new measurement, or on a lockstep plant's simulated clock) and the
//! allocation test both call: [`PlanningLoop::step`], from the trigger to the published
//! plan (receive the newest state, target and obstacles; refuse what is stale, not finite
//! or outside the workspace; plan; check the budget; publish; count).
//!
//! Nothing here allocates, locks or formats: refusals are counted in atomics and the
//! timing samples leave through a bounded queue that is only `try_send`-ed to.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use nalgebra::Matrix3;
use realtime::clock::{PollBackoff, monotonic_ns, sleep_ns};
use realtime::setup::RealtimeGrants;
use realtime::{LoopClock, MissedDeadlines};
use shm_schema::messages::{ObstacleDescription, Plan, PlanRefusal, RobotState, TargetMeasurement};
use shm_schema::transfer::{
    SurvivedTransfers, TRANSFER_GIVE_UP_NS, TransferFaults, receive_newest,
};
use shm_schema::{Channel, ChannelError, StackNames, TransferError, open_channel};

use crate::config::PlannerConfig;
use crate::goal::TaskKind;
use crate::input::{NoGoal, goal_from};
use crate::mpc::{MpcStep, Refusal};

/// The planner's timing metrics (ns), in the order of a sample.
pub const PLANNER_METRICS: [&str; 5] = [
    // QPNet inference.
    "network",
    // The QP solve.
    "qp",
    // From the trigger to the plan ready (receive, checks, network, QP, plan checks).
    "compute",
    // From the goal measurement's publication to the plan's.
    "measurement_to_plan",
    // Age of the robot state planned from, at the trigger.
    "state_age",
];
/// One timing sample: a value per [`PLANNER_METRICS`] entry.
pub type Sample = [u64; PLANNER_METRICS.len()];

/// Why a trigger published no plan; one counter each.
pub const SKIP_REASONS: [&str; 14] = [
    "no robot state yet",
    "no goal measurement yet",
    "no obstacle description yet",
    "robot state too old",
    "goal measurement too old",
    "robot state not finite",
    "goal not finite",
    "goal too close to the base axis",
    "goal beyond the arm's reach",
    "goal too low",
    "QP not solved or plan failed its checks",
    "over the compute budget",
    "plan would enter the obstacle",
    "plan would go below the table or floor margin",
];
const NO_STATE: usize = 0;
const NO_GOAL: usize = 1;
const NO_OBSTACLE: usize = 2;
const STALE_STATE: usize = 3;
const STALE_GOAL: usize = 4;
const STATE_NOT_FINITE: usize = 5;
const GOAL_NOT_FINITE: usize = 6;
const SOLVE_OR_CHECK: usize = 10;
/// Index of "over the compute budget" in [`SKIP_REASONS`] (the heartbeat's overruns).
pub const OVER_BUDGET: usize = 11;
const ENTERS_OBSTACLE: usize = 12;
const BELOW_SURFACE: usize = 13;

fn reason_index(refusal: &Refusal) -> usize {
    match refusal {
        Refusal::StateNotFinite => STATE_NOT_FINITE,
        Refusal::GoalNotFinite => GOAL_NOT_FINITE,
        Refusal::GoalOutsideWorkspace(why) => match *why {
            crate::config::TOO_CLOSE => 7,
            crate::config::BEYOND_REACH => 8,
            _ => 9,
        },
        Refusal::SolveFailed | Refusal::PlanCheckFailed(_) => SOLVE_OR_CHECK,
        Refusal::PlanEntersObstacle => ENTERS_OBSTACLE,
        Refusal::PlanBelowSurface => BELOW_SURFACE,
    }
}

/// What the loop thread shares with the main thread: the stop flag, the counters (plans,
/// refusals by reason) and the bounded grants and sample queues.
pub struct PlannerLink {
    pub stop: AtomicBool,
    /// Passes of the loop (each [`PlanningLoop::step`]), for the heartbeat's liveness.
    pub passes: AtomicU64,
    pub triggers: AtomicU64,
    pub plans: AtomicU64,
    pub missed: AtomicU64,
    /// Whether the latest trigger published a plan.
    pub last_published: AtomicBool,
    pub dropped_samples: AtomicU64,
    /// Triggers without a plan, by [`SKIP_REASONS`] index.
    pub skipped: [AtomicU64; SKIP_REASONS.len()],
    /// Transfers that failed and were survived (the step went on with the data it had).
    pub transfers: SurvivedTransfers,
    grants: SyncSender<RealtimeGrants>,
    samples: SyncSender<Sample>,
}

/// The main thread's ends of [`PlannerLink`]'s queues.
pub struct PlannerReceivers {
    pub grants: Receiver<RealtimeGrants>,
    pub samples: Receiver<Sample>,
    /// Each run of failed transfers' first failure (see [`SurvivedTransfers`]).
    pub transfer_failures: Receiver<(TransferError, u64)>,
}

impl PlannerLink {
    pub fn new() -> (Self, PlannerReceivers) {
        let (grants, grants_rx) = sync_channel(1);
        let (samples, sample_rx) = sync_channel(8192);
        let (transfers, transfer_failures) = SurvivedTransfers::new();
        (
            Self {
                stop: AtomicBool::new(false),
                passes: AtomicU64::new(0),
                triggers: AtomicU64::new(0),
                plans: AtomicU64::new(0),
                missed: AtomicU64::new(0),
                last_published: AtomicBool::new(false),
                dropped_samples: AtomicU64::new(0),
                skipped: std::array::from_fn(|_| AtomicU64::new(0)),
                transfers,
                grants,
                samples,
            },
            PlannerReceivers {
                grants: grants_rx,
                samples: sample_rx,
                transfer_failures,
            },
        )
    }

    /// Hands the loop thread's real-time grants to the main thread (once, at start).
    pub fn started(&self, grants: RealtimeGrants) {
        let _ = self.grants.try_send(grants);
    }

    fn skip(&self, reason: usize) {
        self.skipped[reason].fetch_add(1, Ordering::Relaxed);
        self.last_published.store(false, Ordering::Relaxed);
    }
}

/// The loop thread's channels.
pub struct PlannerPorts {
    states: Subscriber<ipc::Service, RobotState, ()>,
    targets: Subscriber<ipc::Service, TargetMeasurement, ()>,
    obstacles: Subscriber<ipc::Service, ObstacleDescription, ()>,
    plans: Publisher<ipc::Service, Plan, ()>,
    refusals: Publisher<ipc::Service, PlanRefusal, ()>,
}

impl PlannerPorts {
    pub fn open(node: &Node<ipc::Service>, names: &StackNames) -> Result<Self, ChannelError> {
        Ok(Self {
            states: open_channel::<RobotState>(node, names, Channel::RobotState)?.subscriber()?,
            targets: open_channel::<TargetMeasurement>(node, names, Channel::Target)?
                .subscriber()?,
            obstacles: open_channel::<ObstacleDescription>(node, names, Channel::Obstacles)?
                .subscriber()?,
            plans: open_channel::<Plan>(node, names, Channel::Plan)?.publisher()?,
            refusals: open_channel::<PlanRefusal>(node, names, Channel::PlanRefusal)?
                .publisher()?,
        })
    }
}

/// The planning step on its channels, with its trigger and the newest inputs.
pub struct PlanningLoop {
    step: MpcStep,
    ports: PlannerPorts,
    task: TaskKind,
    pose_offset: Matrix3<f64>,
    budget_ns: u64,
    max_state_age_ns: u64,
    max_goal_age_ns: u64,
    period_ns: Option<u64>,
    lockstep: bool,
    clock: Option<LoopClock>,
    state: Option<RobotState>,
    target: Option<TargetMeasurement>,
    obstacles: Option<ObstacleDescription>,
    last_target_seq: Option<u64>,
    /// Lockstep with a rate: the simulated time of the next planning state.
    next_sim_ns: u64,
    plan: Plan,
    published: u64,
    refusals: u64,
    backoff: PollBackoff,
    faults: TransferFaults,
}

impl PlanningLoop {
    /// The loop for `config` (its task, pose offset, limits, rate); `lockstep` plans on the
    /// simulated clock of a lockstep plant instead of the wall clock.
    pub fn new(step: MpcStep, ports: PlannerPorts, config: &PlannerConfig, lockstep: bool) -> Self {
        let period_ns = config.period_ns();
        Self {
            step,
            ports,
            task: config.task,
            pose_offset: robot_model::Pose::from_xyz_rpy([0.0; 3], config.pose.offset_rpy).rotation,
            budget_ns: config.budget_ns(),
            max_state_age_ns: (config.limits.max_state_age_ms * 1e6) as u64,
            max_goal_age_ns: (config.limits.max_measurement_age_ms * 1e6) as u64,
            period_ns,
            lockstep,
            clock: period_ns.filter(|_| !lockstep).map(LoopClock::new),
            state: None,
            target: None,
            obstacles: None,
            last_target_seq: None,
            next_sim_ns: 0,
            plan: Plan::from_accelerations(0, &RobotState::default(), 0.05, &[], 0),
            published: 0,
            refusals: 0,
            backoff: PollBackoff::new(),
            faults: TransferFaults::new(TRANSFER_GIVE_UP_NS),
        }
    }

    /// Plans published so far.
    pub fn published(&self) -> u64 {
        self.published
    }

    pub fn missed_deadlines(&self) -> MissedDeadlines {
        self.clock
            .as_ref()
            .map_or_else(MissedDeadlines::default, LoopClock::missed)
    }

    /// One pass of the loop: waits for the trigger (the rate's deadline), or polls once
    /// for it (a new measurement, or in lockstep the simulated clock passing the next
    /// planning instant; 20 us of sleep if it is not due). On a trigger: plans from the
    /// newest inputs and publishes the plan if it passed its checks within the budget;
    /// every trigger without a plan is counted by its reason. A failed transfer is counted
    /// and the pass goes on with the data it had; an error only when transfers have failed
    /// in every pass for [`TRANSFER_GIVE_UP_NS`].
    pub fn step(&mut self, link: &PlannerLink) -> Result<(), TransferError> {
        link.passes.fetch_add(1, Ordering::Relaxed);
        let triggered = if let Some(clock) = &mut self.clock {
            clock.wait();
            link.missed.store(clock.missed().total, Ordering::Relaxed);
            self.receive();
            true
        } else {
            self.receive();
            let due = match (self.period_ns, self.lockstep) {
                // The grid of multiples of the period, from simulated time 0: the states a
                // lockstep controller waits at for their plans.
                (Some(p), true) => self.state.is_some_and(|s| {
                    if s.sim_time_ns >= self.next_sim_ns {
                        self.next_sim_ns = (s.sim_time_ns / p + 1) * p;
                        true
                    } else {
                        false
                    }
                }),
                _ => self
                    .target
                    .is_some_and(|t| Some(t.seq) != self.last_target_seq),
            };
            if due {
                self.backoff.reset();
            } else if self.lockstep {
                // Planning states are rare (one per period): no need to wake every 20 us.
                self.backoff.pause();
            } else {
                sleep_ns(20_000);
            }
            due
        };
        if triggered {
            self.plan_and_publish(link);
        }
        self.faults.close_cycle(monotonic_ns(), &link.transfers)
    }

    /// Plans on a trigger; a trigger without a plan is counted by its reason and, if there
    /// was a state to plan from, answered with a refusal naming that state.
    fn plan_and_publish(&mut self, link: &PlannerLink) {
        link.triggers.fetch_add(1, Ordering::Relaxed);
        let Some(reason) = self.try_plan(link) else {
            return;
        };
        link.skip(reason);
        if let Some(s) = self.state {
            self.refusals += 1;
            let refusal = PlanRefusal {
                seq: self.refusals,
                state_seq: s.seq,
                state_sim_time_ns: s.sim_time_ns,
                publish_time_ns: monotonic_ns(),
                reason: reason as u32,
                _reserved: 0,
            };
            let sent = self
                .ports
                .refusals
                .send_copy(refusal)
                .map_err(TransferError::send(Channel::PlanRefusal));
            self.faults.absorb(sent);
        }
    }

    /// Plans from the newest inputs and publishes the plan: `Some(reason)` (a
    /// [`SKIP_REASONS`] index) if it did not. A plan whose send failed counts as
    /// published (it was made; the controller keeps the previous one until the next).
    fn try_plan(&mut self, link: &PlannerLink) -> Option<usize> {
        let started = monotonic_ns();
        let Some(s) = self.state else {
            return Some(NO_STATE);
        };
        let Some(t) = self.target else {
            return Some(NO_GOAL);
        };
        self.last_target_seq = Some(t.seq);
        // Ages on the clock the stack runs on: the wall clock, or in lockstep the simulated
        // one (which stands still while the planner computes), so a lockstep run's
        // refusals do not depend on the processes' speeds.
        let state_age = started.saturating_sub(s.publish_time_ns);
        let (state_age_used, goal_age) = if self.lockstep {
            (0, s.sim_time_ns.saturating_sub(t.sim_time_ns))
        } else {
            (state_age, started.saturating_sub(t.publish_time_ns))
        };
        if state_age_used > self.max_state_age_ns {
            return Some(STALE_STATE);
        }
        if goal_age > self.max_goal_age_ns {
            return Some(STALE_GOAL);
        }
        let goal = match goal_from(self.task, &t, self.obstacles.as_ref(), &self.pose_offset) {
            Ok(g) => g,
            Err(NoGoal::NoObstacle) => {
                return Some(NO_OBSTACLE);
            }
            Err(NoGoal::OrientationNotFinite) => {
                return Some(GOAL_NOT_FINITE);
            }
        };
        let timing = match self.step.plan(&s, &goal, &mut self.plan, &mut monotonic_ns) {
            Ok(timing) => timing,
            Err(refusal) => {
                return Some(reason_index(&refusal));
            }
        };
        let ready = monotonic_ns();
        // In lockstep no simulated time passes while the planner computes: a plan is never
        // late there (its compute time is still measured).
        if !self.lockstep && ready - started > self.budget_ns {
            return Some(OVER_BUDGET);
        }
        self.published += 1;
        let plan = &mut self.plan;
        plan.seq = self.published;
        plan.measurement_time_ns = t.publish_time_ns;
        plan.network_ns = timing.network_ns;
        plan.qp_ns = timing.qp_ns;
        plan.publish_time_ns = monotonic_ns();
        let sent = self
            .ports
            .plans
            .send_copy(*plan)
            .map_err(TransferError::send(Channel::Plan));
        self.faults.absorb(sent);
        link.plans.store(self.published, Ordering::Relaxed);
        link.last_published.store(true, Ordering::Relaxed);
        let sample: Sample = [
            timing.network_ns,
            timing.qp_ns,
            ready - started,
            plan.publish_time_ns.saturating_sub(t.publish_time_ns),
            state_age.max(1),
        ];
        if link.samples.try_send(sample).is_err() {
            link.dropped_samples.fetch_add(1, Ordering::Relaxed);
        }
        None
    }

    /// Takes the newest of each input channel.
    fn receive(&mut self) {
        let ports = &self.ports;
        let states = receive_newest(&ports.states, Channel::RobotState, &mut self.state);
        let targets = receive_newest(&ports.targets, Channel::Target, &mut self.target);
        let obstacles = receive_newest(&ports.obstacles, Channel::Obstacles, &mut self.obstacles);
        self.faults.absorb(states);
        self.faults.absorb(targets);
        self.faults.absorb(obstacles);
    }
}
