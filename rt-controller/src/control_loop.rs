//! The body of the controller's loop thread, one function that the process's real-time
//! loop, its lockstep loop and the allocation test all call: [`ControlLoop::cycle`] (wait
//! for the cycle's trigger: a new state, the clock or the lockstep plant; take the newest
//! state and plan, run the control law, send the
//! command, hand over the timing sample and the events).
//!
//! Nothing here allocates, locks or formats, and the only wait is for the cycle's trigger
//! (a sleep to the deadline, or a wait on the listener of the plant's notification, whose
//! non-blocking take has an uncontended lock inside iceoryx2): events and samples leave through the
//! bounded queues of [`ControlLink`], which are only `try_send`-ed to.

use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use realtime::clock::{PollBackoff, monotonic_ns, wait_readable_until};
use realtime::metrics::NO_VALUE;
use realtime::process::{LoopReceivers, LoopShared};
use realtime::{LoopClock, MissedDeadlines};
use shm_schema::messages::{Plan, PlanRefusal, RobotState, TorqueCommand, command_mode, source};
use shm_schema::prelude::*;

use crate::controller::{Controller, ControllerEvent};

realtime::name_table! {
    /// The controller's timing metrics (ns), in the order of a sample.
    pub const CONTROLLER_METRICS = [
        /// How late after its deadline a cycle started (a state-triggered cycle: after the
        /// state's publication).
        WAKE => "wake_latency",
        /// Time between the starts of consecutive cycles.
        PERIOD => "cycle_period",
        /// Receive, control law, send.
        COMPUTE => "cycle_compute",
        /// Age of the robot state used, from its publication to the cycle's start.
        STATE_AGE => "state_age",
        /// Age of a new plan when the controller first takes it (publication to cycle start).
        PLAN_AGE => "plan_age",
        /// From the measurement a new plan's goal came from (the target's or the camera
        /// frame's publication, on this host's clock) to the cycle that first takes it:
        /// measurement-to-plan as the arm sees it, a link to another domain included.
        MEASUREMENT_TO_CONTROLLER => "measurement_to_controller",
        /// Motion capture: from the target measurement a plan came from to the first torque
        /// command that follows that plan, as it is sent (sensor to torque).
        SENSOR_TO_TORQUE => "sensor_to_torque",
        /// Vision: the same from the camera frame's publication (camera to torque).
        CAMERA_TO_TORQUE => "camera_to_torque",
    ];
}
/// One timing sample: a value per [`CONTROLLER_METRICS`] entry, [`NO_VALUE`] where none.
pub type Sample = [u64; CONTROLLER_METRICS.len()];

/// What the loop thread tells the main thread (with the time it happened, monotonic ns).
pub enum LoopEvent {
    Controller(ControllerEvent),
    /// The number of subscribers a torque command reached changed (iceoryx2's `send`
    /// counts them), from the command numbered `command_seq` on. A subscriber whose
    /// connection the publisher lost misses commands without any send failing: this is
    /// what tells it apart from one that fell behind.
    Deliveries {
        command_seq: u64,
        from: usize,
        to: usize,
    },
}

/// What the loop thread shares with the main thread: the skeleton's part (the stop flag,
/// the grants, sample and event queues, survived transfers) and counters for the
/// heartbeat.
pub struct ControlLink {
    pub shared: LoopShared<{ CONTROLLER_METRICS.len() }, LoopEvent>,
    pub cycles: AtomicU64,
    pub missed: AtomicU64,
    pub mode: AtomicU32,
    /// Lockstep planning states at which neither a plan nor a refusal came within
    /// [`LOCKSTEP_PLAN_TIMEOUT_NS`] (the planner is missing): the cycle went on without.
    pub lockstep_plan_timeouts: AtomicU64,
}

/// The main thread's ends of [`ControlLink`]'s queues.
pub type ControlReceivers = LoopReceivers<{ CONTROLLER_METRICS.len() }, LoopEvent>;

impl ControlLink {
    pub fn new() -> (Self, ControlReceivers) {
        let (shared, receivers) = LoopShared::new(8192, 256);
        (
            Self {
                shared,
                cycles: AtomicU64::new(0),
                missed: AtomicU64::new(0),
                mode: AtomicU32::new(command_mode::HOLD),
                lockstep_plan_timeouts: AtomicU64::new(0),
            },
            receivers,
        )
    }
}

/// The loop thread's channels.
pub struct ControllerPorts {
    states: Subscriber<ipc::Service, RobotState, ()>,
    plans: Subscriber<ipc::Service, Plan, ()>,
    refusals: Subscriber<ipc::Service, PlanRefusal, ()>,
    commands: Publisher<ipc::Service, TorqueCommand, ()>,
    /// The plant's notification that a state was published ([`Trigger::State`]).
    state_ready: Listener<ipc::Service>,
}

impl ControllerPorts {
    pub fn open(node: &Node<ipc::Service>, names: &StackNames) -> Result<Self, ChannelError> {
        Ok(Self {
            states: subscriber::<RobotState>(node, names, Channel::RobotState)?,
            plans: subscriber::<Plan>(node, names, Channel::Plan)?,
            refusals: subscriber::<PlanRefusal>(node, names, Channel::PlanRefusal)?,
            commands: publisher::<TorqueCommand>(node, names, Channel::TorqueCommand)?,
            state_ready: listener(node, names, Signal::StateReady)?,
        })
    }
}

/// What starts a cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Trigger {
    /// The next deadline of the controller's period.
    Clock,
    /// Each new robot state, woken by the plant's notification that it published one
    /// (real time): the cycle answers the state within the plant's step. Without a state
    /// for [`STATE_FALLBACK_PERIODS`] periods the cycle runs anyway, counted as a missed
    /// deadline, so the stale-state watchdog still counts cycles when states stop.
    State,
    /// A new robot state (with a lockstep plant). With `plan_period_ns`, the states on that
    /// grid of simulated time (multiples of it) are the planner's: at each, the cycle first
    /// waits for the plan made from that very state or the planner's refusal of it (up to
    /// [`LOCKSTEP_PLAN_TIMEOUT_NS`] of wall time, for a planner that is missing), so a
    /// lockstep stack is
    /// deterministic: every plan is made from, and tracked from, the same state whatever
    /// the processes' speeds.
    Lockstep { plan_period_ns: Option<u64> },
}

/// How long a lockstep cycle waits for the plan of a planning state (wall time).
pub const LOCKSTEP_PLAN_TIMEOUT_NS: u64 = 1_000_000_000;

/// [`Trigger::State`]: a cycle runs without a new state this many periods after the
/// previous cycle began.
pub const STATE_FALLBACK_PERIODS: f64 = 1.5;

/// The controller on its channels, with its trigger.
pub struct ControlLoop {
    controller: Controller,
    ports: ControllerPorts,
    trigger: Trigger,
    clock: LoopClock,
    last_state_seq: Option<u64>,
    /// [`Trigger::State`]: when the previous cycle began, the fallback's wait, and the
    /// cycles that ran on the fallback.
    last_started_ns: Option<u64>,
    fallback_ns: u64,
    state_misses: MissedDeadlines,
    /// The plan the latest command followed (0: none), so only a plan's first command is
    /// measured.
    last_followed_plan_seq: u64,
    /// The subscribers the latest command reached (None before the first).
    deliveries: Option<usize>,
    faults: TransferFaults,
}

impl ControlLoop {
    pub fn new(
        controller: Controller,
        ports: ControllerPorts,
        period_ns: u64,
        trigger: Trigger,
    ) -> Self {
        Self {
            controller,
            ports,
            trigger,
            clock: LoopClock::new(period_ns),
            last_state_seq: None,
            last_started_ns: None,
            fallback_ns: (period_ns as f64 * STATE_FALLBACK_PERIODS) as u64,
            state_misses: MissedDeadlines::default(),
            last_followed_plan_seq: 0,
            deliveries: None,
            faults: TransferFaults::new(TRANSFER_GIVE_UP_NS),
        }
    }

    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    /// Deadlines missed: the clock's ([`Trigger::Clock`]), or the cycles that ran without a
    /// new state ([`Trigger::State`]).
    pub fn missed_deadlines(&self) -> MissedDeadlines {
        match self.trigger {
            Trigger::State => self.state_misses,
            _ => self.clock.missed(),
        }
    }

    /// One cycle: waits for its trigger (the next deadline; in lockstep, a new robot
    /// state), takes the newest state and plan, runs [`Controller::cycle`], sends the
    /// command and hands the timing sample and any event to the main thread. Returns
    /// false, having done nothing, when the link says stop while waiting in lockstep.
    /// A failed transfer is counted and the cycle goes on with the data it had (a failed
    /// send is lost; the next cycle sends afresh); an error only when transfers have
    /// failed in every cycle for [`TRANSFER_GIVE_UP_NS`].
    pub fn cycle(&mut self, link: &ControlLink) -> Result<bool, TransferError> {
        let mut sample = [NO_VALUE; CONTROLLER_METRICS.len()];
        let mut new_state = None;
        let mut new_plan = None;
        let started = if let Trigger::Lockstep { plan_period_ns } = self.trigger {
            // One cycle per new state; poll without spinning (two cores).
            let mut backoff = PollBackoff::new();
            let state = loop {
                self.receive_newest_state(&mut new_state);
                if let Some(s) = new_state.filter(|s| Some(s.seq) != self.last_state_seq) {
                    break s;
                }
                if link.shared.stopping() {
                    return Ok(false);
                }
                backoff.pause();
            };
            if plan_period_ns.is_some_and(|p| state.sim_time_ns % p == 0) {
                let give_up = monotonic_ns() + LOCKSTEP_PLAN_TIMEOUT_NS;
                let mut backoff = PollBackoff::new();
                loop {
                    self.receive_newest_plan(&mut new_plan);
                    if new_plan.is_some_and(|p: Plan| p.state_seq == state.seq)
                        || self.refused(state.seq)
                        || link.shared.stopping()
                    {
                        break;
                    }
                    if monotonic_ns() >= give_up {
                        link.lockstep_plan_timeouts.fetch_add(1, Ordering::Relaxed);
                        break;
                    }
                    backoff.pause();
                }
            }
            monotonic_ns()
        } else if self.trigger == Trigger::State {
            let give_up = self.last_started_ns.unwrap_or_else(monotonic_ns) + self.fallback_ns;
            let state_came = loop {
                self.receive_newest_state(&mut new_state);
                if new_state.is_some_and(|s| Some(s.seq) != self.last_state_seq) {
                    break true;
                }
                if link.shared.stopping() {
                    return Ok(false);
                }
                let now = monotonic_ns();
                if now >= give_up {
                    break false;
                }
                // Any notification wakes it (the states are then read). The listener's own
                // timed wait rounds its timeout to the kernel's tick (8 ms measured here), so
                // the wait is a ppoll on its descriptor, then a non-blocking take of the
                // notifications. A signal to the process (SIGTERM) interrupts either, which
                // is not an error.
                // SAFETY: the descriptor is the listener's, which outlives this wait.
                let fd = unsafe { self.ports.state_ready.file_descriptor().native_handle() };
                if wait_readable_until(fd, give_up) {
                    match self.ports.state_ready.try_wait(|_| {}) {
                        Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                        Err(e) => {
                            self.faults
                                .absorb::<()>(Err(TransferError::wait(Signal::StateReady)(e)));
                        }
                    }
                }
            };
            let started = monotonic_ns();
            self.state_misses.record_count(u64::from(!state_came));
            link.missed
                .store(self.state_misses.total, Ordering::Relaxed);
            if let Some(s) = new_state.filter(|_| state_came) {
                // From the state's publication to the cycle's start: how late it woke.
                sample[WAKE] = started.saturating_sub(s.publish_time_ns);
            }
            sample[PERIOD] = self.last_started_ns.map_or(NO_VALUE, |last| started - last);
            self.last_started_ns = Some(started);
            started
        } else {
            let tick = self.clock.wait();
            link.missed
                .store(self.clock.missed().total, Ordering::Relaxed);
            sample[WAKE] = tick.latency_ns;
            sample[PERIOD] = tick.period_ns.unwrap_or(NO_VALUE);
            let started = monotonic_ns();
            self.receive_newest_state(&mut new_state);
            started
        };
        self.receive_newest_plan(&mut new_plan);
        if let Some(p) = &new_plan {
            sample[PLAN_AGE] = started.saturating_sub(p.publish_time_ns);
            sample[MEASUREMENT_TO_CONTROLLER] = started.saturating_sub(p.measurement_time_ns);
        }
        if let Some(s) = &new_state {
            self.last_state_seq = Some(s.seq);
            sample[STATE_AGE] = started.saturating_sub(s.publish_time_ns);
        }
        let command = self.controller.cycle(
            new_state.as_ref(),
            new_plan.as_ref(),
            monotonic_ns(),
            &mut |event| {
                link.shared
                    .tell(LoopEvent::Controller(event), monotonic_ns())
            },
        );
        if let Some(command) = command {
            let mut command = *command;
            command.publish_time_ns = monotonic_ns();
            // The first command that follows a plan: its measurement's way to the torque.
            if command.plan_seq != 0 && command.plan_seq != self.last_followed_plan_seq {
                self.last_followed_plan_seq = command.plan_seq;
                let metric = match self.controller.plan().map(|p| p.source) {
                    Some(source::VISION) => CAMERA_TO_TORQUE,
                    _ => SENSOR_TO_TORQUE,
                };
                sample[metric] = command
                    .publish_time_ns
                    .saturating_sub(command.plan_measurement_time_ns)
                    .max(1);
            }
            let sent = self
                .ports
                .commands
                .send_copy(command)
                .map_err(TransferError::send(Channel::TorqueCommand));
            if let Some(reached) = self.faults.absorb(sent)
                && self.deliveries != Some(reached)
            {
                let change = LoopEvent::Deliveries {
                    command_seq: command.seq,
                    from: self.deliveries.unwrap_or(0),
                    to: reached,
                };
                self.deliveries = Some(reached);
                link.shared.tell(change, command.publish_time_ns);
            }
        }
        sample[COMPUTE] = monotonic_ns() - started;
        link.shared.sample(sample);
        link.cycles
            .store(self.controller.counters().cycles, Ordering::Relaxed);
        link.mode
            .store(self.controller.mode().command_mode(), Ordering::Relaxed);
        self.faults
            .close_cycle(monotonic_ns(), &link.shared.transfers)?;
        Ok(true)
    }

    /// The test hook of [`realtime::setup::DIE_IN_TRANSFER_VAR`]: receives the next robot
    /// state and, holding the sample, ends the process with SIGKILL (or stops waiting when
    /// the link says stop).
    pub fn die_in_transfer(&self, link: &ControlLink) {
        while !link.shared.stopping() {
            if let Ok(Some(_held)) = self.ports.states.receive() {
                realtime::setup::die_by_sigkill();
            }
            realtime::clock::sleep_ns(100_000);
        }
    }

    fn receive_newest_plan(&mut self, newest: &mut Option<Plan>) {
        let received = receive_newest(&self.ports.plans, Channel::Plan, newest);
        self.faults.absorb(received);
    }

    /// Whether the planner refused to plan from state `state_seq` (newest refusal only).
    fn refused(&mut self, state_seq: u64) -> bool {
        let mut refusal = None;
        let received = receive_newest(&self.ports.refusals, Channel::PlanRefusal, &mut refusal);
        self.faults.absorb(received);
        refusal.is_some_and(|r: PlanRefusal| r.state_seq == state_seq)
    }

    fn receive_newest_state(&mut self, newest: &mut Option<RobotState>) {
        let received = receive_newest(&self.ports.states, Channel::RobotState, newest);
        self.faults.absorb(received);
    }
}
