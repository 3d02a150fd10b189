//! The bodies of the plant's loop threads, one function each, called by the process's
//! threads and by the allocation test alike: [`PhysicsLoop::step`] (wait for the step's
//! trigger, take the newest command, step the physics, publish the sensors and the state,
//! and notify the controller that a state is ready)
//! and [`render_pending`] (the render thread's frame from the newest snapshot).
//!
//! Nothing here allocates, locks or formats: events and timing samples leave through the
//! bounded queues of [`LoopLink`], which are only `try_send`-ed to (a full queue drops and
//! counts).

use std::sync::atomic::{AtomicU64, Ordering};

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections as _;
use iceoryx2::prelude::*;
use realtime::clock::{PollBackoff, monotonic_ns};
use realtime::metrics::NO_VALUE;
use realtime::process::{LoopReceivers, LoopShared};
use realtime::{LoopClock, MissedDeadlines};
use shm_schema::messages::{
    CameraFrame, RobotState, SafetyCounters, TargetMeasurement, TorqueCommand,
};
use shm_schema::prelude::*;

use crate::camera::{RgbdCamera, SceneSnapshot};
use crate::mailbox::SnapshotMailbox;
use crate::mocap::MotionCaptureEmulator;
use crate::plant::{Plant, PlantEvent};

realtime::name_table! {
    /// The plant's timing metrics (ns), in the order of a sample.
    pub const PLANT_METRICS = [
        /// How late after its deadline a step started (real-time mode).
        WAKE => "wake_latency",
        /// Time between the starts of consecutive steps (real-time mode).
        PERIOD => "step_period",
        /// Receive command, step, sensors, publish state.
        COMPUTE => "step_compute",
        /// From publishing a state to receiving the command that answers it.
        ROUND_TRIP => "command_round_trip",
        /// From publishing a state to the answering command's own publish stamp.
        RESPONSE => "command_response",
        /// One RGB-D frame, on whichever thread renders it.
        RENDER => "frame_render",
        /// Each step: how many steps older than the latest state the state is that the
        /// newest command answers, times the timestep (1 ns, the histograms' floor, for 0:
        /// the command answered the state just published, within one step).
        LAG => "command_lag",
    ];
}

/// One timing sample: a value per [`PLANT_METRICS`] entry, [`NO_VALUE`] where none.
pub type Sample = [u64; PLANT_METRICS.len()];

/// What the physics thread tells the main thread to log.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LogEvent {
    Plant(PlantEvent),
    /// First command of the run that was meant for another plant run (ignored).
    ForeignCommand {
        command_seq: u64,
        state_seq: u64,
    },
    /// Lockstep: no command answered `state_seq` within `lockstep_timeout_s`; the plant
    /// steps on without waiting (about real-time pace) until one answers in time again.
    LockstepTimeout {
        state_seq: u64,
    },
    /// Lockstep: a command answered the latest state again after a timeout.
    LockstepResumed {
        state_seq: u64,
    },
}

/// Why the plant stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    MaxSteps,
    ScenarioEnd,
    Requested,
}

/// What the loop threads share with the main thread: the skeleton's part (the stop flag,
/// the grants, event and sample queues, survived transfers of both threads), counters and
/// the snapshot mailbox.
pub struct LoopLink {
    pub shared: LoopShared<{ PLANT_METRICS.len() }, LogEvent>,
    /// When this run started (monotonic): older commands belong to another run.
    pub run_start_ns: u64,
    pub steps: AtomicU64,
    pub missed: AtomicU64,
    pub mailbox: SnapshotMailbox,
}

/// The main thread's ends of [`LoopLink`]'s queues.
pub type PlantReceivers = LoopReceivers<{ PLANT_METRICS.len() }, LogEvent>;

impl LoopLink {
    pub fn new(run_start_ns: u64) -> (Self, PlantReceivers) {
        let (shared, receivers) = LoopShared::new(8192, 256);
        (
            Self {
                shared,
                run_start_ns,
                steps: AtomicU64::new(0),
                missed: AtomicU64::new(0),
                mailbox: SnapshotMailbox::default(),
            },
            receivers,
        )
    }

    fn send_event(&self, event: LogEvent) {
        self.shared.tell(event, monotonic_ns());
    }
}

type CameraPublisher = Publisher<ipc::Service, CameraFrame, ()>;

/// The physics thread's channels.
pub struct PhysicsPorts {
    state: Publisher<ipc::Service, RobotState, ()>,
    commands: Subscriber<ipc::Service, TorqueCommand, ()>,
    target: Publisher<ipc::Service, TargetMeasurement, ()>,
    /// Camera frames rendered on the physics thread (lockstep).
    frames: Option<CameraPublisher>,
    /// Tells the controller a state was published (its cycle starts from it).
    state_ready: Notifier<ipc::Service>,
    /// Tells the planner a target measurement was published (its plan starts from it).
    target_ready: Notifier<ipc::Service>,
}

impl PhysicsPorts {
    /// Opens the state, command and target channels, and the camera's when frames are
    /// rendered on the physics thread.
    pub fn open(
        node: &Node<ipc::Service>,
        names: &StackNames,
        inline_camera: bool,
    ) -> Result<Self, ChannelError> {
        Ok(Self {
            state: publisher::<RobotState>(node, names, Channel::RobotState)?,
            commands: subscriber::<TorqueCommand>(node, names, Channel::TorqueCommand)?,
            target: publisher::<TargetMeasurement>(node, names, Channel::Target)?,
            frames: if inline_camera {
                Some(publisher::<CameraFrame>(node, names, Channel::CameraFrame)?)
            } else {
                None
            },
            state_ready: notifier(node, names, Signal::StateReady)?,
            target_ready: notifier(node, names, Signal::TargetReady)?,
        })
    }
}

/// How the physics loop runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopSettings {
    /// Step when the command answering the latest state has arrived, not on the clock.
    pub lockstep: bool,
    /// Render camera frames (on the physics thread in lockstep, else via the mailbox).
    pub camera: bool,
    pub timestep_ns: u64,
    pub frame_period_ns: u64,
    /// Stop at this simulated time (the scenario's end) or after this many steps.
    pub duration_ns: Option<u64>,
    pub max_steps: Option<u64>,
    /// Lockstep: how long to wait for the answering command once any came.
    pub lockstep_timeout_ns: u64,
}

/// What the physics loop did, for the exit report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhysicsReport {
    pub steps: u64,
    pub sim_time_s: f64,
    pub mocap_measurements: u64,
    pub rejected_commands: u64,
    pub foreign_commands: u64,
    pub brake_engagements: u64,
    /// Lockstep steps taken without the answering command (the wait timed out or the
    /// controller was already missing): a run with any is not deterministic.
    pub lockstep_steps_unanswered: u64,
    /// What the arm must never do, counted at every step (see [`crate::plant`]).
    pub safety: SafetyCounters,
    /// Frames rendered on the physics thread.
    pub frames: u64,
    pub missed_deadlines: MissedDeadlines,
    /// Wall-clock time from the loop's start to this report (s). Against `sim_time_s` it
    /// says how far the simulation fell behind real time: a step whose deadline passed is
    /// skipped, not caught up ([`realtime::cycle`]), so every missed deadline is a step of
    /// wall time the simulation did not live.
    pub wall_time_s: f64,
}

/// Publish times of recent states, by sequence number, for the command round trip.
const PUBLISHED_RING: usize = 1024;

/// The physics thread's state between steps.
pub struct PhysicsLoop<'m> {
    plant: Plant<'m>,
    mocap: MotionCaptureEmulator,
    /// The camera when frames are rendered on the physics thread (lockstep).
    inline_camera: Option<RgbdCamera<'m>>,
    ports: PhysicsPorts,
    settings: LoopSettings,
    clock: LoopClock,
    /// When [`PhysicsLoop::start`] ran (monotonic ns; 0 before).
    started_ns: u64,
    state_published_ns: [u64; PUBLISHED_RING],
    next_frame_ns: u64,
    frames: u64,
    mocap_measurements: u64,
    brake_engagements: u64,
    foreign_commands: u64,
    any_command: bool,
    /// The state the newest command answers.
    answered_state_seq: Option<u64>,
    lockstep_steps_unanswered: u64,
    /// Lockstep: the last wait timed out; wait one timestep per step until a command
    /// answers in time (so a missing controller costs real time, not a timeout a step).
    controller_missing: bool,
    faults: TransferFaults,
}

impl<'m> PhysicsLoop<'m> {
    /// The loop on `plant`; `inline_camera` renders on this thread (lockstep), and needs
    /// ports opened with the camera channel.
    pub fn new(
        mut plant: Plant<'m>,
        mocap: MotionCaptureEmulator,
        inline_camera: Option<RgbdCamera<'m>>,
        ports: PhysicsPorts,
        settings: LoopSettings,
    ) -> Self {
        plant.set_lockstep(settings.lockstep);
        Self {
            plant,
            mocap,
            inline_camera,
            ports,
            settings,
            clock: LoopClock::new(settings.timestep_ns),
            started_ns: 0,
            state_published_ns: [0; PUBLISHED_RING],
            next_frame_ns: 0,
            frames: 0,
            mocap_measurements: 0,
            brake_engagements: 0,
            foreign_commands: 0,
            any_command: false,
            answered_state_seq: None,
            lockstep_steps_unanswered: 0,
            controller_missing: false,
            faults: TransferFaults::new(TRANSFER_GIVE_UP_NS),
        }
    }

    pub fn plant(&self) -> &Plant<'m> {
        &self.plant
    }

    /// Publishes the sensors and the initial state (before the first step).
    pub fn start(&mut self, link: &LoopLink) -> Result<(), TransferError> {
        self.started_ns = monotonic_ns();
        self.sense_and_publish(link);
        self.faults
            .close_cycle(monotonic_ns(), &link.shared.transfers)
    }

    /// One step of the loop: returns why it stops instead if it must (nothing stepped).
    /// Waits for the step's trigger (the next deadline; in lockstep, the command answering
    /// the latest state), takes the newest command, steps, publishes sensors and state,
    /// and sends the step's timing sample. A failed transfer is counted and the step goes
    /// on with the data it had (a failed send is lost; the next step publishes afresh); an
    /// error only when transfers have failed in every step for [`TRANSFER_GIVE_UP_NS`].
    pub fn step(&mut self, link: &LoopLink) -> Result<Option<StopReason>, TransferError> {
        if link.shared.stopping() {
            return Ok(Some(StopReason::Requested));
        }
        if self
            .settings
            .max_steps
            .is_some_and(|max| self.plant.steps() >= max)
        {
            return Ok(Some(StopReason::MaxSteps));
        }
        if self
            .settings
            .duration_ns
            .is_some_and(|d| self.plant.state().sim_time_ns >= d)
        {
            return Ok(Some(StopReason::ScenarioEnd));
        }
        let mut sample = [NO_VALUE; PLANT_METRICS.len()];
        let mut new_command = None;
        let started = if self.settings.lockstep {
            // Wait for the command answering the state just published; before the first
            // command ever (the stack still starting) wait without a timeout.
            let waiting_for = self.plant.state().seq;
            let patience = if self.controller_missing {
                self.settings.timestep_ns
            } else {
                self.settings.lockstep_timeout_ns
            };
            let give_up = monotonic_ns() + patience;
            let mut backoff = PollBackoff::new();
            let answered = loop {
                self.receive_newest(&mut new_command);
                if new_command.is_some_and(|c: TorqueCommand| c.state_seq >= waiting_for) {
                    break true;
                }
                if link.shared.stopping() || (self.any_command && monotonic_ns() >= give_up) {
                    break false;
                }
                let _ = self.ports.state.update_connections();
                backoff.pause();
            };
            if !answered && !link.shared.stopping() {
                self.lockstep_steps_unanswered += 1;
                if !self.controller_missing {
                    self.controller_missing = true;
                    link.send_event(LogEvent::LockstepTimeout {
                        state_seq: waiting_for,
                    });
                }
            } else if answered && self.controller_missing {
                self.controller_missing = false;
                link.send_event(LogEvent::LockstepResumed {
                    state_seq: waiting_for,
                });
            }
            monotonic_ns()
        } else {
            let tick = self.clock.wait();
            link.missed
                .store(self.clock.missed().total, Ordering::Relaxed);
            sample[WAKE] = tick.latency_ns;
            sample[PERIOD] = tick.period_ns.unwrap_or(NO_VALUE);
            let started = monotonic_ns();
            self.receive_newest(&mut new_command);
            started
        };
        // A command published before this run started, or answering a state this run has
        // not produced, was meant for another plant (e.g. left in the channel's history by
        // a controller of an earlier run): it must not release the brakes.
        if let Some(c) = new_command
            && (c.publish_time_ns < link.run_start_ns || c.state_seq > self.plant.state().seq)
        {
            new_command = None;
            self.foreign_commands += 1;
            if self.foreign_commands == 1 {
                link.send_event(LogEvent::ForeignCommand {
                    command_seq: c.seq,
                    state_seq: c.state_seq,
                });
            }
        }
        self.any_command |= new_command.is_some();
        if let Some(c) = new_command {
            self.answered_state_seq = Some(c.state_seq);
        }
        if let Some(answered) = self.answered_state_seq {
            let behind = self.plant.state().seq.saturating_sub(answered);
            sample[LAG] = behind * self.settings.timestep_ns;
        }
        if let Some(c) = new_command {
            let published = self.state_published_ns[(c.state_seq % PUBLISHED_RING as u64) as usize];
            if self.plant.state().seq - c.state_seq < PUBLISHED_RING as u64 && published > 0 {
                sample[ROUND_TRIP] = started.saturating_sub(published);
                sample[RESPONSE] = c.publish_time_ns.saturating_sub(published);
            }
        }
        let brake_engagements = &mut self.brake_engagements;
        self.plant.step(new_command.as_ref(), &mut |event| {
            if matches!(event, PlantEvent::BrakesEngaged { .. }) {
                *brake_engagements += 1;
            }
            link.send_event(LogEvent::Plant(event));
        });
        self.sense_and_publish(link);
        sample[COMPUTE] = monotonic_ns() - started;
        link.shared.sample(sample);
        link.steps.store(self.plant.steps(), Ordering::Relaxed);
        self.faults
            .close_cycle(monotonic_ns(), &link.shared.transfers)?;
        Ok(None)
    }

    /// The test hook of [`realtime::setup::DIE_IN_TRANSFER_VAR`]: loans a robot-state
    /// sample and, holding it unsent, ends the process with SIGKILL.
    pub fn die_in_transfer(&self) -> ! {
        let _held = self.ports.state.loan_uninit();
        realtime::setup::die_by_sigkill()
    }

    pub fn report(&self) -> PhysicsReport {
        PhysicsReport {
            steps: self.plant.steps(),
            sim_time_s: self.plant.sim_time(),
            mocap_measurements: self.mocap_measurements,
            rejected_commands: self.plant.state().rejected_commands,
            foreign_commands: self.foreign_commands,
            brake_engagements: self.brake_engagements,
            lockstep_steps_unanswered: self.lockstep_steps_unanswered,
            safety: self.plant.state().safety,
            frames: self.frames,
            missed_deadlines: self.clock.missed(),
            wall_time_s: if self.started_ns == 0 {
                0.0
            } else {
                monotonic_ns().saturating_sub(self.started_ns) as f64 * 1e-9
            },
        }
    }

    fn receive_newest(&mut self, newest: &mut Option<TorqueCommand>) {
        let received = receive_newest(&self.ports.commands, Channel::TorqueCommand, newest);
        self.faults.absorb(received);
    }

    /// Sensors first, then the state: whoever reacts to state k finds the measurements of
    /// step k already published. The sensors see the world as the latest step left it.
    fn sense_and_publish(&mut self, link: &LoopLink) {
        let sim_ns = self.plant.state().sim_time_ns;
        let (position, orientation) = self.plant.target_pose();
        let (target, target_ready, count, faults) = (
            &self.ports.target,
            &self.ports.target_ready,
            &mut self.mocap_measurements,
            &mut self.faults,
        );
        self.mocap.on_step(sim_ns, position, orientation, |m| {
            let mut m = *m;
            m.publish_time_ns = monotonic_ns();
            faults.send_and_notify(
                target,
                m,
                Channel::Target,
                target_ready,
                Signal::TargetReady,
            );
            *count += 1;
        });
        if self.settings.camera && sim_ns >= self.next_frame_ns {
            let seq = sim_ns / self.settings.frame_period_ns;
            self.next_frame_ns = (seq + 1) * self.settings.frame_period_ns;
            let snapshot = SceneSnapshot::capture(self.plant.data(), sim_ns);
            match (&mut self.inline_camera, &self.ports.frames) {
                (Some(camera), Some(publisher)) => {
                    let rendered = render_and_send(camera, publisher, &snapshot, seq);
                    if let Some(ns) = self.faults.absorb(rendered) {
                        let mut sample = [NO_VALUE; PLANT_METRICS.len()];
                        sample[RENDER] = ns;
                        link.shared.sample(sample);
                        self.frames += 1;
                    }
                }
                _ => link.mailbox.post(&snapshot),
            }
        }
        let mut state = *self.plant.state();
        state.publish_time_ns = monotonic_ns();
        self.state_published_ns[(state.seq % PUBLISHED_RING as u64) as usize] =
            state.publish_time_ns;
        self.faults.send_and_notify(
            &self.ports.state,
            state,
            Channel::RobotState,
            &self.ports.state_ready,
            Signal::StateReady,
        );
    }
}

/// Renders `snapshot` straight into a loaned camera sample and sends it; returns the render
/// time in ns.
fn render_and_send(
    camera: &mut RgbdCamera,
    publisher: &CameraPublisher,
    snapshot: &SceneSnapshot,
    seq: u64,
) -> Result<u64, TransferError> {
    let t0 = monotonic_ns();
    let mut sample =
        loan_default_frame(publisher).map_err(TransferError::loan(Channel::CameraFrame))?;
    camera.render(snapshot, seq, sample.payload_mut());
    let render_ns = monotonic_ns() - t0;
    sample.payload_mut().publish_time_ns = monotonic_ns();
    sample
        .send()
        .map_err(TransferError::send(Channel::CameraFrame))?;
    Ok(render_ns)
}

/// The render thread's body: renders and sends a frame from the mailbox's snapshot if one
/// newer than `seen` was posted (then updates `seen`); returns whether it sent one. A failed
/// loan or send is counted in `faults` (the frame is lost); an error only when every frame
/// has failed for [`TRANSFER_GIVE_UP_NS`].
pub fn render_pending(
    camera: &mut RgbdCamera,
    publisher: &CameraPublisher,
    link: &LoopLink,
    frame_period_ns: u64,
    seen: &mut u64,
    faults: &mut TransferFaults,
) -> Result<bool, TransferError> {
    let Some((version, snapshot)) = link.mailbox.take_newer(*seen) else {
        return Ok(false);
    };
    *seen = version;
    let seq = snapshot.sim_time_ns / frame_period_ns;
    let rendered = render_and_send(camera, publisher, &snapshot, seq);
    let sent = faults.absorb(rendered).map(|ns| {
        let mut sample = [NO_VALUE; PLANT_METRICS.len()];
        sample[RENDER] = ns;
        link.shared.sample(sample);
    });
    faults.close_cycle(monotonic_ns(), &link.shared.transfers)?;
    Ok(sent.is_some())
}
