//! The body of the planner's loop thread, one function that the process's loop (on its
//! rate's clock, per new measurement, or on a lockstep plant's simulated clock) and the
//! allocation test both call: [`PlanningLoop::step`], from the trigger to the published
//! plan (receive the newest state, target and obstacles; refuse what is stale, not finite
//! or outside the workspace; plan; check the budget; publish; count).
//!
//! With `goal_source = "vision"` the goal is the newest image embedding from perception
//! instead of the motion-capture target: the network reads the embedding, the checks use
//! the encoder's cube estimate, an embedding that is stale (by its camera frame's time),
//! not valid (target not visible), of the wrong size or from another encoder than the
//! network's is refused and counted, and the plan's measurement time is the camera frame's
//! publication, so measurement-to-plan is camera-to-plan. Each new embedding's estimate is
//! judged once by the goal plausibility check ([`crate::plausibility`]): an implausible
//! one is counted by its reason and the plan goes on from the last accepted embedding.
//!
//! Nothing here allocates, locks or formats: refusals are counted in atomics and the
//! timing samples leave through a bounded queue that is only `try_send`-ed to.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use nalgebra::Matrix3;
use realtime::clock::{PollBackoff, monotonic_ns, wait_readable_until};
use realtime::metrics::NO_VALUE;
use realtime::process::{LoopReceivers, LoopShared};
use realtime::{LoopClock, MissedDeadlines};
use shm_schema::messages::{
    ImageEmbedding, ObstacleDescription, Plan, PlanRefusal, RobotState, TargetMeasurement,
    embedding_flags,
};
use shm_schema::prelude::*;

use crate::config::{GoalSource, PlannerConfig};
use crate::goal::{Goal, TaskKind};
use crate::input::{NoGoal, goal_from};
use crate::mpc::{MpcStep, Refusal};
use crate::plausibility::{GoalPlausibility, IMPLAUSIBLE_REASONS, Verdict};
use crate::safety::SOLVE_COUNTS;

/// The planner's timing metrics (ns), in the order of a sample.
pub const PLANNER_METRICS: [&str; 6] = [
    // QPNet inference.
    "network",
    // The QP solve.
    "qp",
    // From the trigger to the plan ready (receive, checks, network, QP, plan checks).
    "compute",
    // Motion capture: from the target measurement's publication to the plan's (the 2 ms
    // budget).
    "measurement_to_plan",
    // Age of the robot state planned from, at the trigger.
    "state_age",
    // Vision: from the camera frame's publication to the plan's, through perception (the
    // 10 ms budget).
    "camera_to_plan",
];
/// Lockstep vision: longest wall-clock wait of a due plan for its frame's embedding (half
/// the controller's patience for the plan, so a missing perception never times the
/// controller out).
pub const LOCKSTEP_EMBEDDING_PATIENCE_NS: u64 = 500_000_000;

/// The measurement trigger's longest sleep without a notification: passes go on (the
/// heartbeat counts them, the stop flag is read) when measurements stop.
pub const GOAL_WAIT_NS: u64 = 10_000_000;
/// With a foreign clock the measurements come through the link's tunnel, which does not
/// notify: the measurement trigger looks this often.
pub const FOREIGN_GOAL_POLL_NS: u64 = 1_000_000;

/// A grid of multiples of a period on a simulated clock, from time 0: [`SimTimeGrid::due`]
/// says yes to the first time at or after each multiple. A time earlier than the last one
/// seen (a restarted plant) starts the grid afresh.
#[derive(Debug, Clone, Copy, Default)]
pub struct SimTimeGrid {
    next_ns: u64,
    last_ns: u64,
}

impl SimTimeGrid {
    /// Whether `sim_ns` is the first time at or after the grid's next point (which then
    /// moves past it).
    pub fn due(&mut self, sim_ns: u64, period_ns: u64) -> bool {
        if sim_ns < self.last_ns {
            self.next_ns = 0;
        }
        self.last_ns = sim_ns;
        if sim_ns < self.next_ns {
            return false;
        }
        self.next_ns = (sim_ns / period_ns.max(1) + 1) * period_ns.max(1);
        true
    }
}

/// One timing sample: a value per [`PLANNER_METRICS`] entry.
pub type Sample = [u64; PLANNER_METRICS.len()];

realtime::name_table! {
    /// Why a trigger published no plan; one counter each.
    pub const SKIP_REASONS = [
        NO_STATE => "no robot state yet",
        NO_GOAL => "no goal measurement yet",
        NO_OBSTACLE => "no obstacle description yet",
        STALE_STATE => "robot state too old",
        STALE_GOAL => "goal measurement too old",
        STATE_NOT_FINITE => "robot state not finite",
        GOAL_NOT_FINITE => "goal not finite",
        GOAL_TOO_CLOSE => "goal too close to the base axis",
        GOAL_BEYOND_REACH => "goal beyond the arm's reach",
        GOAL_TOO_LOW => "goal too low",
        SOLVE_OR_CHECK => "QP not solved or plan failed its checks",
        /// The heartbeat's overruns.
        pub OVER_BUDGET => "over the compute budget",
        ENTERS_OBSTACLE => "plan would enter the obstacle",
        BELOW_SURFACE => "plan would go below the table or floor margin",
        EMBEDDING_NOT_VALID => "embedding not valid (target not visible)",
        OTHER_ENCODER => "embedding from another encoder than the network's",
        EMBEDDING_SIZE => "embedding of the wrong size",
        NO_PLAUSIBLE_GOAL => crate::plausibility::NO_PLAUSIBLE_GOAL,
    ];
}

fn reason_index(refusal: &Refusal) -> usize {
    match refusal {
        Refusal::StateNotFinite => STATE_NOT_FINITE,
        Refusal::GoalNotFinite => GOAL_NOT_FINITE,
        Refusal::GoalOutsideWorkspace(why) => match *why {
            crate::config::TOO_CLOSE => GOAL_TOO_CLOSE,
            crate::config::BEYOND_REACH => GOAL_BEYOND_REACH,
            _ => GOAL_TOO_LOW,
        },
        Refusal::SolveFailed | Refusal::PlanCheckFailed(_) => SOLVE_OR_CHECK,
        Refusal::PlanEntersObstacle => ENTERS_OBSTACLE,
        Refusal::PlanBelowSurface => BELOW_SURFACE,
    }
}

/// Adds one solve's report to the counters.
fn count_solve(counts: &[AtomicU64; SOLVE_COUNTS.len()], r: &crate::safety::SolveReport) {
    for (c, v) in counts.iter().zip(r.counts()) {
        if v > 0 {
            c.fetch_add(v, Ordering::Relaxed);
        }
    }
}

/// What the loop thread shares with the main thread: the skeleton's part (the stop flag,
/// the grants and sample queues, survived transfers) and the planner's counters (plans,
/// refusals by reason).
pub struct PlannerLink {
    pub shared: LoopShared<{ PLANNER_METRICS.len() }>,
    /// Passes of the loop (each [`PlanningLoop::step`]), for the heartbeat's liveness.
    pub passes: AtomicU64,
    pub triggers: AtomicU64,
    pub plans: AtomicU64,
    pub missed: AtomicU64,
    /// Whether the latest trigger published a plan.
    pub last_published: AtomicBool,
    /// Lockstep vision: plans made without their frame's embedding (it did not come within
    /// [`LOCKSTEP_EMBEDDING_PATIENCE_NS`]).
    pub embedding_waits_timed_out: AtomicU64,
    /// Triggers without a plan, by [`SKIP_REASONS`] index.
    pub skipped: [AtomicU64; SKIP_REASONS.len()],
    /// Vision: embeddings whose estimate the plausibility check refused, by
    /// [`IMPLAUSIBLE_REASONS`] index (the plans went on to the last accepted goal).
    pub implausible: [AtomicU64; IMPLAUSIBLE_REASONS.len()],
    /// Solves by what their Cartesian rows did, by [`SOLVE_COUNTS`] index.
    pub cartesian: [AtomicU64; SOLVE_COUNTS.len()],
}

/// The main thread's ends of [`PlannerLink`]'s queues.
pub type PlannerReceivers = LoopReceivers<{ PLANNER_METRICS.len() }>;

impl PlannerLink {
    pub fn new() -> (Self, PlannerReceivers) {
        let (shared, receivers) = LoopShared::new(8192, 1);
        (
            Self {
                shared,
                passes: AtomicU64::new(0),
                triggers: AtomicU64::new(0),
                plans: AtomicU64::new(0),
                missed: AtomicU64::new(0),
                last_published: AtomicBool::new(false),
                embedding_waits_timed_out: AtomicU64::new(0),
                skipped: std::array::from_fn(|_| AtomicU64::new(0)),
                implausible: std::array::from_fn(|_| AtomicU64::new(0)),
                cartesian: std::array::from_fn(|_| AtomicU64::new(0)),
            },
            receivers,
        )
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
    /// Vision mode only.
    embeddings: Option<Subscriber<ipc::Service, ImageEmbedding, ()>>,
    plans: Publisher<ipc::Service, Plan, ()>,
    refusals: Publisher<ipc::Service, PlanRefusal, ()>,
    /// The event service of the goal's channel (`target_ready`, or `image_embedding_ready`
    /// for vision) that the measurement trigger sleeps on; dropped by the other triggers,
    /// which do not read it.
    goal_ready: Option<Listener<ipc::Service>>,
    goal_signal: Signal,
}

impl PlannerPorts {
    /// The ports of a motion-capture planner.
    pub fn open(node: &Node<ipc::Service>, names: &StackNames) -> Result<Self, ChannelError> {
        Self::open_for(node, names, GoalSource::MotionCapture)
    }

    /// The ports for `source`: vision adds the image embeddings; with the listener the
    /// measurement trigger sleeps on.
    pub fn open_for(
        node: &Node<ipc::Service>,
        names: &StackNames,
        source: GoalSource,
    ) -> Result<Self, ChannelError> {
        Self::open_with(node, names, source, true)
    }

    /// The ports for `source`, with the goal channel's listener if `listen` (only the
    /// measurement trigger reads it: a listener coming or going makes the notifying
    /// process re-read its listeners, an allocation in its loop).
    pub fn open_with(
        node: &Node<ipc::Service>,
        names: &StackNames,
        source: GoalSource,
        listen: bool,
    ) -> Result<Self, ChannelError> {
        let goal_channel = match source {
            GoalSource::Vision => Channel::ImageEmbedding,
            GoalSource::MotionCapture => Channel::Target,
        };
        let goal_signal = goal_channel
            .ready_signal()
            .expect("goal channels have an event service");
        Ok(Self {
            goal_ready: if listen {
                Some(listener(node, names, goal_signal)?)
            } else {
                None
            },
            goal_signal,
            embeddings: match source {
                GoalSource::Vision => Some(subscriber::<ImageEmbedding>(
                    node,
                    names,
                    Channel::ImageEmbedding,
                )?),
                GoalSource::MotionCapture => None,
            },
            states: subscriber::<RobotState>(node, names, Channel::RobotState)?,
            targets: subscriber::<TargetMeasurement>(node, names, Channel::Target)?,
            obstacles: subscriber::<ObstacleDescription>(node, names, Channel::Obstacles)?,
            plans: publisher::<Plan>(node, names, Channel::Plan)?,
            refusals: publisher::<PlanRefusal>(node, names, Channel::PlanRefusal)?,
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
    /// The measurements' publication times are another host's monotonic clock.
    foreign_clock: bool,
    /// When (this host's clock) the newest state arrived: with a foreign clock, its age
    /// here is judged from that.
    state_arrived_ns: u64,
    clock: Option<LoopClock>,
    state: Option<RobotState>,
    target: Option<TargetMeasurement>,
    obstacles: Option<ObstacleDescription>,
    embedding: Option<ImageEmbedding>,
    /// Vision: the plausibility check, the seq of the newest embedding it judged, and the
    /// last accepted embedding (what the network plans from).
    plausibility: GoalPlausibility,
    judged_seq: Option<u64>,
    accepted: Option<ImageEmbedding>,
    last_target_seq: Option<u64>,
    /// Lockstep with a rate: the grid of planning states' simulated times.
    state_grid: SimTimeGrid,
    /// The measurement trigger with a rate: the grid of planned measurements' simulated
    /// times.
    goal_grid: SimTimeGrid,
    /// How long the measurement trigger sleeps at most for a notification (then a pass
    /// looks anyway).
    goal_wait_ns: u64,
    /// Lockstep vision: the plant's camera period, and since when (wall clock) a due plan
    /// waits for the embedding of the newest frame (see [`PlanningLoop::with_camera_period`]).
    camera_period_ns: Option<u64>,
    awaiting_embedding_since: Option<u64>,
    /// The newest embedding's seq when a wait last timed out: until a newer one comes,
    /// perception counts as missing and plans do not wait.
    timed_out_at_seq: Option<Option<u64>>,
    plan: Plan,
    published: u64,
    refusals: u64,
    backoff: PollBackoff,
    faults: TransferFaults,
}

impl PlanningLoop {
    /// The loop for `config` (its task, pose offset, limits, rate); `lockstep` plans on the
    /// simulated clock of a lockstep plant instead of the wall clock.
    pub fn new(
        step: MpcStep,
        mut ports: PlannerPorts,
        config: &PlannerConfig,
        lockstep: bool,
    ) -> Self {
        let period_ns = config.period_ns();
        let on_clock = config.plans_on_clock();
        if !config.wakes_on_measurements(lockstep) {
            ports.goal_ready = None;
        }
        Self {
            step,
            ports,
            task: config.task,
            pose_offset: config.pose_offset(),
            budget_ns: config.budget_ns(),
            max_state_age_ns: (config.limits.max_state_age_ms * 1e6) as u64,
            max_goal_age_ns: (config.limits.max_measurement_age_ms * 1e6) as u64,
            period_ns,
            lockstep,
            foreign_clock: false,
            state_arrived_ns: 0,
            clock: period_ns
                .filter(|_| on_clock && !lockstep)
                .map(LoopClock::new),
            state: None,
            target: None,
            obstacles: None,
            embedding: None,
            plausibility: GoalPlausibility::new(config.vision),
            judged_seq: None,
            accepted: None,
            last_target_seq: None,
            state_grid: SimTimeGrid::default(),
            goal_grid: SimTimeGrid::default(),
            goal_wait_ns: GOAL_WAIT_NS,
            camera_period_ns: None,
            awaiting_embedding_since: None,
            timed_out_at_seq: None,
            plan: Plan::from_accelerations(0, &RobotState::default(), 0.05, &[], 0),
            published: 0,
            refusals: 0,
            backoff: PollBackoff::new(),
            faults: TransferFaults::new(TRANSFER_GIVE_UP_NS),
        }
    }

    /// The measurements come from another host (over the Zenoh link), whose monotonic clock
    /// is not comparable with this one's: a goal's age is judged on the plant's simulated
    /// clock against the newest state (as in lockstep), and the state's age from its
    /// arrival here (a dead plant or link stops the plans; the way over is not counted).
    /// The controller refuses plans whose state is too old when they reach it
    /// (`watchdog.max_plan_age_ms`, on the plant's clock), which covers both ways.
    pub fn with_foreign_clock(mut self) -> Self {
        self.foreign_clock = true;
        // The link's tunnel publishes the measurements here without notifying: the
        // measurement trigger then looks every millisecond.
        self.goal_wait_ns = FOREIGN_GOAL_POLL_NS;
        self
    }

    /// Lockstep vision: the plant renders a frame every `period_ns` of simulated time
    /// (frame `k` at the first step at or after `k * period_ns`, before that step's state),
    /// so a planning state at time `t` has frame `t / period_ns` behind it. A due plan waits
    /// for that frame's embedding (perception encodes beside the lockstep, at its own pace),
    /// so what the network sees does not depend on the processes' speeds; after
    /// [`LOCKSTEP_EMBEDDING_PATIENCE_NS`] of wall time (perception missing) it plans from
    /// what it has (stale embeddings are then refused) and counts the wait in
    /// [`PlannerLink::embedding_waits_timed_out`], and later plans do not wait until a new
    /// embedding comes.
    pub fn with_camera_period(mut self, period_ns: u64) -> Self {
        self.camera_period_ns = Some(period_ns.max(1));
        self
    }

    /// Whether to plan now: `due` as it is, except in lockstep vision, where a due plan
    /// waits for its frame's embedding (or the patience).
    fn plan_now(&mut self, due: bool, link: &PlannerLink) -> bool {
        let (Some(period), true, Some(_)) = (self.camera_period_ns, self.lockstep, self.period_ns)
        else {
            return due;
        };
        let newest_seq = self.embedding.map(|e| e.seq);
        if self.timed_out_at_seq.is_some_and(|seq| seq != newest_seq) {
            self.timed_out_at_seq = None; // perception is back
        }
        if due {
            if self.timed_out_at_seq.is_some() {
                return true; // perception missing: plan (or refuse) without waiting
            }
            self.awaiting_embedding_since = Some(monotonic_ns());
        }
        let Some(since) = self.awaiting_embedding_since else {
            return false;
        };
        let frame = self.state.map_or(0, |s| s.sim_time_ns / period);
        if self.embedding.is_some_and(|e| e.frame_seq >= frame) {
            self.awaiting_embedding_since = None;
            return true;
        }
        if monotonic_ns().saturating_sub(since) > LOCKSTEP_EMBEDDING_PATIENCE_NS {
            link.embedding_waits_timed_out
                .fetch_add(1, Ordering::Relaxed);
            self.awaiting_embedding_since = None;
            self.timed_out_at_seq = Some(newest_seq);
            return true;
        }
        false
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

    /// One pass of the loop: waits for the trigger, or looks once for it.
    /// - The clock trigger waits for its rate's deadline.
    /// - The measurement trigger takes the goal channel's notifications, then the newest
    ///   inputs: a new measurement on the rate's grid of simulated time is due; if none is,
    ///   it sleeps until the next notification (at most [`GOAL_WAIT_NS`]).
    /// - In lockstep it looks for the simulated clock passing the next planning instant
    ///   (or a new measurement without a rate), pausing between looks.
    ///
    /// On a trigger: plans from the newest inputs and publishes the plan if it passed its
    /// checks within the budget; every trigger without a plan is counted by its reason. A
    /// failed transfer is counted and the pass goes on with the data it had; an error only
    /// when transfers have failed in every pass for [`TRANSFER_GIVE_UP_NS`].
    pub fn step(&mut self, link: &PlannerLink) -> Result<(), TransferError> {
        link.passes.fetch_add(1, Ordering::Relaxed);
        let triggered = if let Some(clock) = &mut self.clock {
            clock.wait();
            link.missed.store(clock.missed().total, Ordering::Relaxed);
            self.receive();
            true
        } else if self.ports.goal_ready.is_some() {
            // Notifications first, then the channels: one that comes after the take wakes
            // the sleep below.
            let taken = self.take_goal_notifications();
            self.receive();
            let due = self.measurement_due();
            // Only a pass that took no notification sleeps: iceoryx2's listener can be left
            // marked as notified with its socket empty when a notification comes while it
            // is taken, and then no later one writes to the socket until the next take.
            if !due
                && taken == 0
                && let Some(listener) = &self.ports.goal_ready
            {
                // SAFETY: the descriptor is the listener's, which outlives this wait.
                let fd = unsafe { listener.file_descriptor().native_handle() };
                wait_readable_until(fd, monotonic_ns() + self.goal_wait_ns);
            }
            due
        } else {
            self.receive();
            let due = match (self.period_ns, self.lockstep) {
                // The grid of multiples of the period, from simulated time 0: the states a
                // lockstep controller waits at for their plans.
                (Some(p), true) => {
                    let grid = &mut self.state_grid;
                    self.state.is_some_and(|s| grid.due(s.sim_time_ns, p))
                }
                _ => self
                    .newest_goal()
                    .is_some_and(|(seq, _)| Some(seq) != self.last_target_seq),
            };
            let due = self.plan_now(due, link);
            if due {
                self.backoff.reset();
            } else {
                // Planning states are rare (one per period): no need to wake every 20 us.
                self.backoff.pause();
            }
            due
        };
        if triggered {
            self.plan_and_publish(link);
        }
        self.faults
            .close_cycle(monotonic_ns(), &link.shared.transfers)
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
        // The measurement is used up whatever follows (else a trigger without a state
        // would fire again at once on the same measurement).
        let goal = self.newest_goal();
        if let Some((seq, _)) = goal {
            self.last_target_seq = Some(seq);
        }
        let Some(s) = self.state else {
            return Some(NO_STATE);
        };
        if goal.is_none() {
            return Some(NO_GOAL);
        }
        // The state's age counts on the wall clock only: in lockstep the controller waits
        // for the plan of this very state. Another host's publication time means nothing
        // here: then the age since it arrived.
        let state_age = if self.foreign_clock {
            started.saturating_sub(self.state_arrived_ns)
        } else {
            started.saturating_sub(s.publish_time_ns)
        };
        if !self.lockstep && state_age > self.max_state_age_ns {
            return Some(STALE_STATE);
        }
        let measured = if self.ports.embeddings.is_some() {
            self.vision_goal(&s, started, link)
        } else {
            self.motion_capture_goal(&s, started)
        };
        let (goal, measurement_time_ns) = match measured {
            Ok(m) => m,
            Err(reason) => return Some(reason),
        };
        let planned = match &self.accepted {
            Some(e) if self.ports.embeddings.is_some() => self.step.plan_from_embedding(
                &s,
                &goal,
                &e.values[..e.len as usize],
                &mut self.plan,
                &mut monotonic_ns,
            ),
            _ => self.step.plan(&s, &goal, &mut self.plan, &mut monotonic_ns),
        };
        count_solve(&link.cartesian, &self.step.last_solve());
        let timing = match planned {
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
        plan.measurement_time_ns = measurement_time_ns;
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
        let (vision, measurement_to_plan) = (
            self.ports.embeddings.is_some(),
            plan.publish_time_ns.saturating_sub(measurement_time_ns),
        );
        let sample: Sample = [
            timing.network_ns,
            timing.qp_ns,
            ready - started,
            if vision {
                NO_VALUE
            } else {
                measurement_to_plan
            },
            state_age.max(1),
            if vision {
                measurement_to_plan
            } else {
                NO_VALUE
            },
        ];
        link.shared.sample(sample);
        None
    }

    /// The sequence number and simulated time of the newest goal measurement (the target,
    /// or in vision mode the embedding and its camera frame's time).
    fn newest_goal(&self) -> Option<(u64, u64)> {
        match &self.ports.embeddings {
            Some(_) => self.embedding.map(|e| (e.seq, e.frame_sim_time_ns)),
            None => self.target.map(|t| (t.seq, t.sim_time_ns)),
        }
    }

    /// The measurement trigger: whether the newest goal measurement is new and, with a
    /// rate, the first at or after the next multiple of the period on its simulated clock.
    fn measurement_due(&mut self) -> bool {
        let Some((seq, sim_ns)) = self.newest_goal() else {
            return false;
        };
        if Some(seq) == self.last_target_seq {
            return false;
        }
        // Off the grid it stays off: a later pass asks again and gets the same answer.
        self.period_ns.is_none_or(|p| self.goal_grid.due(sim_ns, p))
    }

    /// Takes the goal channel's pending notifications without waiting (what they say is
    /// read from the channels); returns how many there were.
    fn take_goal_notifications(&mut self) -> u64 {
        let Some(listener) = &self.ports.goal_ready else {
            return 0;
        };
        match listener.try_wait(|_| {}) {
            Ok(n) => n,
            Err(ListenerWaitError::InterruptSignal) => 0,
            Err(e) => {
                let failed = Err(TransferError::wait(self.ports.goal_signal)(e));
                self.faults.absorb::<()>(failed);
                0
            }
        }
    }

    /// The age of a measurement at `started`: on the wall clock from its publication, or in
    /// lockstep on the simulated clock (which stands still while the planner computes), so
    /// a lockstep run's refusals do not depend on the processes' speeds; with a foreign
    /// clock also on the simulated clock (the publication time is another host's).
    fn age(&self, s: &RobotState, started: u64, publish_ns: u64, sim_ns: u64) -> u64 {
        if self.lockstep || self.foreign_clock {
            s.sim_time_ns.saturating_sub(sim_ns)
        } else {
            started.saturating_sub(publish_ns)
        }
    }

    /// The goal from the motion-capture target (and the obstacles), with the target's
    /// publication time, or the [`SKIP_REASONS`] index of why there is none.
    fn motion_capture_goal(&mut self, s: &RobotState, started: u64) -> Result<(Goal, u64), usize> {
        let t = self.target.ok_or(NO_GOAL)?;
        if self.age(s, started, t.publish_time_ns, t.sim_time_ns) > self.max_goal_age_ns {
            return Err(STALE_GOAL);
        }
        let goal =
            goal_from(self.task, &t, self.obstacles.as_ref(), &self.pose_offset).map_err(|e| {
                match e {
                    NoGoal::NoObstacle => NO_OBSTACLE,
                    NoGoal::OrientationNotFinite => GOAL_NOT_FINITE,
                }
            })?;
        Ok((goal, t.publish_time_ns))
    }

    /// The goal from the image embeddings (the encoder's cube estimate, for the checks;
    /// the network reads the embedding): the newest is checked (age, encoder, size,
    /// validity) and its estimate judged for plausibility once; the goal is the last
    /// accepted embedding's, with the newest camera frame's publication time. Or the
    /// [`SKIP_REASONS`] index of why there is none.
    fn vision_goal(
        &mut self,
        s: &RobotState,
        started: u64,
        link: &PlannerLink,
    ) -> Result<(Goal, u64), usize> {
        let e = self.embedding.as_ref().ok_or(NO_GOAL)?;
        let age = self.age(s, started, e.frame_publish_time_ns, e.frame_sim_time_ns);
        if age > self.max_goal_age_ns {
            return Err(STALE_GOAL);
        }
        let expected = self.step.embedding_input().ok_or(EMBEDDING_SIZE)?;
        if e.encoder_hash != expected.encoder_hash {
            return Err(OTHER_ENCODER);
        }
        if e.len as usize != expected.width || e.len as usize > e.values.len() {
            return Err(EMBEDDING_SIZE);
        }
        if e.flags & embedding_flags::VALID == 0 {
            return Err(EMBEDDING_NOT_VALID);
        }
        if !e.cube_position.iter().all(|x| x.is_finite()) {
            return Err(GOAL_NOT_FINITE);
        }
        let frame_publish_time_ns = e.frame_publish_time_ns;
        if self.judged_seq != Some(e.seq) {
            self.judged_seq = Some(e.seq);
            let below = self.step.below_surface_margin(&e.cube_position);
            match self.plausibility.judge(e.cube_position, below) {
                Verdict::Accepted => self.accepted = self.embedding,
                Verdict::Refused(reason) => {
                    link.implausible[reason].fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        let accepted = self.accepted.as_ref().ok_or(NO_PLAUSIBLE_GOAL)?;
        Ok((Goal::reach(accepted.cube_position), frame_publish_time_ns))
    }

    /// Takes the newest of each input channel.
    fn receive(&mut self) {
        let ports = &self.ports;
        let before = self.state.map(|s| (s.seq, s.sim_time_ns));
        let states = receive_newest(&ports.states, Channel::RobotState, &mut self.state);
        if self.state.map(|s| (s.seq, s.sim_time_ns)) != before {
            self.state_arrived_ns = monotonic_ns();
        }
        let targets = receive_newest(&ports.targets, Channel::Target, &mut self.target);
        let obstacles = receive_newest(&ports.obstacles, Channel::Obstacles, &mut self.obstacles);
        self.faults.absorb(states);
        self.faults.absorb(targets);
        self.faults.absorb(obstacles);
        if let Some(embeddings) = &ports.embeddings {
            let received = receive_newest(embeddings, Channel::ImageEmbedding, &mut self.embedding);
            self.faults.absorb(received);
        }
    }
}
