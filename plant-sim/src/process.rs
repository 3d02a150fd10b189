//! The plant-sim process: the [`Plant`] on a 1 kHz schedule (absolute deadlines) or in
//! lockstep with its controller, connected to the stack's channels.
//!
//! Threads:
//! - physics: steps the plant, takes the latest torque command, publishes the robot state
//!   after every step and the motion-capture measurements, and records its cycle timing.
//!   Nothing on it allocates, locks or formats: events go to the main thread through a
//!   bounded channel it only `try_send`s to.
//! - render (real-time mode only): renders RGB-D frames from the snapshots the physics
//!   thread posts at the camera rate, so a 1-3 ms ray cast never delays a physics step. In
//!   lockstep mode frames are rendered on the physics thread at their simulated time, which
//!   keeps runs deterministic.
//! - main: logs events, publishes the heartbeat and the obstacle description, and turns
//!   SIGINT/SIGTERM into an orderly stop.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, sync_channel};
use std::time::Duration;

use iceoryx2::port::update_connections::UpdateConnections as _;
use iceoryx2::prelude::*;
use mujoco_rs::prelude::*;
use realtime::clock::{monotonic_ns, sleep_ns};
use realtime::events::EventFile;
use realtime::metrics::{MetricsLog, NO_VALUE};
use realtime::{CycleTimer, MissedDeadlines, Percentiles};
use shm_schema::messages::{
    CameraFrame, Heartbeat, JOINTS, OBSTACLES_MAX, ObstacleDescription, RobotState,
    TargetMeasurement, TorqueCommand,
};
use shm_schema::{Channel, ChannelError, StackNames, open_channel};

use crate::camera::{CameraError, RgbdCamera, SceneSnapshot};
use crate::mailbox::SnapshotMailbox;
use crate::mocap::{MocapLatencyTooLong, MotionCaptureEmulator};
use crate::plant::{Plant, PlantError, PlantEvent};
use crate::scenario::Scenario;
use crate::scene::{SceneConfig, SceneError, scene_model};

/// Heartbeat modes of the plant.
pub mod heartbeat_mode {
    pub const REAL_TIME: u32 = 0;
    pub const LOCKSTEP: u32 = 1;
}

/// The plant's timing metrics (ns), in the order of a sample.
pub const PLANT_METRICS: [&str; 6] = [
    // How late after its deadline a step started (real-time mode).
    "wake_latency",
    // Time between the starts of consecutive steps (real-time mode).
    "step_period",
    // Receive command, step, sensors, publish state.
    "step_compute",
    // From publishing a state to receiving the command that answers it.
    "command_round_trip",
    // From publishing a state to the answering command's own publish stamp.
    "command_response",
    // One RGB-D frame, on whichever thread renders it.
    "frame_render",
];
const WAKE: usize = 0;
const PERIOD: usize = 1;
const COMPUTE: usize = 2;
const ROUND_TRIP: usize = 3;
const RESPONSE: usize = 4;
const RENDER: usize = 5;
type Sample = [u64; PLANT_METRICS.len()];

/// How to run the plant.
#[derive(Debug, Clone)]
pub struct PlantOptions {
    pub urdf: PathBuf,
    pub scene: SceneConfig,
    pub scenario: Scenario,
    pub names: StackNames,
    pub lockstep: bool,
    /// Stop after this many physics steps.
    pub max_steps: Option<u64>,
    /// Seed of the sensor noise (motion capture, depth camera).
    pub seed: u64,
    /// Render and publish camera frames.
    pub camera: bool,
    /// Where to write the timing metrics as an interval log (`plant-sim.hlog`, one interval
    /// a second); none: only the exit report.
    pub run_dir: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum PlantProcessError {
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error("robot description {path}: {source}")]
    Robot {
        path: PathBuf,
        #[source]
        source: Box<robot_model::ModelError>,
    },
    #[error(transparent)]
    Plant(#[from] PlantError),
    #[error(transparent)]
    Camera(#[from] CameraError),
    #[error(transparent)]
    Mocap(#[from] MocapLatencyTooLong),
    #[error(transparent)]
    Channel(#[from] ChannelError),
    #[error("{what} on '{channel}' failed: {detail}")]
    Transfer {
        what: &'static str,
        channel: &'static str,
        detail: String,
    },
    #[error("cannot start the {0} thread: {1}")]
    Spawn(&'static str, std::io::Error),
    #[error("the {0} thread panicked")]
    Panicked(&'static str),
    #[error(transparent)]
    Metrics(#[from] realtime::metrics::MetricsLogError),
    #[error("event log: {0}")]
    Events(std::io::Error),
}

/// Why the plant stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    MaxSteps,
    ScenarioEnd,
    Requested,
}

/// What a run did, for the exit report.
#[derive(Debug, Clone)]
pub struct RunReport {
    pub stop: StopReason,
    pub steps: u64,
    pub sim_time_s: f64,
    pub frames: u64,
    pub mocap_measurements: u64,
    pub rejected_commands: u64,
    /// Commands ignored as meant for another run.
    pub foreign_commands: u64,
    pub brake_engagements: u64,
    pub dropped_events: u64,
    /// Samples lost because the metrics queue was full.
    pub dropped_samples: u64,
    pub missed_deadlines: MissedDeadlines,
    /// Percentiles over the run of each of [`PLANT_METRICS`].
    pub metrics: Vec<(&'static str, Percentiles)>,
}

struct Shared {
    /// When this run started (monotonic): older commands belong to another run.
    run_start_ns: u64,
    stop: AtomicBool,
    steps: AtomicU64,
    missed: AtomicU64,
    dropped_events: AtomicU64,
    dropped_samples: AtomicU64,
    mailbox: SnapshotMailbox,
}

impl Shared {
    fn send_sample(&self, samples: &SyncSender<Sample>, sample: Sample) {
        if samples.try_send(sample).is_err() {
            self.dropped_samples.fetch_add(1, Ordering::Relaxed);
        }
    }
}

struct PhysicsReport {
    stop: StopReason,
    steps: u64,
    sim_time_s: f64,
    mocap_measurements: u64,
    rejected_commands: u64,
    foreign_commands: u64,
    brake_engagements: u64,
    frames: u64,
    missed_deadlines: MissedDeadlines,
}

struct RenderReport {
    frames: u64,
}

/// Stack size of threads that create iceoryx2 nodes (creation alone needs > 230 KiB).
const THREAD_STACK: usize = 8 << 20;

/// Runs the plant until `max_steps`, the scenario's end, `stop`, or SIGINT/SIGTERM.
/// `log` receives the human-readable event lines.
pub fn run(
    options: &PlantOptions,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<RunReport, PlantProcessError> {
    let run_start_ns = monotonic_ns();
    // Every event line goes to the process's log and to its event file.
    let mut events = EventFile::create(options.run_dir.as_deref(), "plant-sim")
        .map_err(PlantProcessError::Events)?;
    // Stamped when it happened (physics events) or now.
    let outer_log = log;
    let say = &mut |at_ns: Option<u64>, line: &str| {
        outer_log(line);
        events.say_at(at_ns.unwrap_or_else(monotonic_ns), line);
    };
    let scene = options.scenario.apply_to_scene(&options.scene);
    let model = scene_model(&options.urdf, &scene)?;
    let robot = robot_model::Model::from_urdf_file(&options.urdf).map_err(|source| {
        PlantProcessError::Robot {
            path: options.urdf.clone(),
            source: Box::new(source),
        }
    })?;
    let mut effort = [0.0; JOINTS];
    for (e, limits) in effort.iter_mut().zip(&robot.limits) {
        *e = limits.effort;
    }
    // Fail before any thread starts: bad settings are reported, not half-run.
    Plant::new(&model, &scene.plant, options.scenario.clone(), effort)?;
    MotionCaptureEmulator::new(&scene.motion_capture, options.seed)?;
    if options.camera {
        RgbdCamera::new(&model, &scene.camera, options.seed)?;
    }

    let node = options.names.node()?;
    let heartbeat =
        open_channel::<Heartbeat>(&node, &options.names, Channel::Heartbeat)?.publisher()?;
    let obstacles = open_channel::<ObstacleDescription>(&node, &options.names, Channel::Obstacles)?
        .publisher()?;
    obstacles
        .send_copy(obstacle_description(&scene))
        .map_err(|e| transfer("send", "obstacles", e))?;

    let shared = Shared {
        run_start_ns,
        stop: AtomicBool::new(false),
        steps: AtomicU64::new(0),
        missed: AtomicU64::new(0),
        dropped_events: AtomicU64::new(0),
        dropped_samples: AtomicU64::new(0),
        mailbox: SnapshotMailbox::default(),
    };
    // Events with the time they happened (monotonic ns).
    let (event_tx, event_rx) = sync_channel::<(LogEvent, u64)>(256);
    let (sample_tx, sample_rx) = sync_channel::<Sample>(8192);
    let render_samples = sample_tx.clone();
    let mut metrics = MetricsLog::create(
        options
            .run_dir
            .as_ref()
            .map(|dir| dir.join("plant-sim.hlog"))
            .as_deref(),
        PLANT_METRICS,
        &format!("plant-sim pid {}", std::process::id()),
    )?;
    let model = &model;
    let scene = &scene;
    let shared = &shared;

    std::thread::scope(|s| {
        let physics = std::thread::Builder::new()
            .name("plant-physics".into())
            .stack_size(THREAD_STACK)
            .spawn_scoped(s, move || {
                physics_thread(options, model, scene, effort, shared, event_tx, sample_tx)
            })
            .map_err(|e| PlantProcessError::Spawn("physics", e))?;
        let render = if options.camera && !options.lockstep {
            Some(
                std::thread::Builder::new()
                    .name("plant-render".into())
                    .stack_size(THREAD_STACK)
                    .spawn_scoped(s, move || {
                        render_thread(options, model, scene, shared, render_samples)
                    })
                    .map_err(|e| PlantProcessError::Spawn("render", e))?,
            )
        } else {
            None
        };

        let mut hb = Heartbeat {
            seq: 0,
            publish_time_ns: 0,
            pid: std::process::id(),
            mode: if options.lockstep {
                heartbeat_mode::LOCKSTEP
            } else {
                heartbeat_mode::REAL_TIME
            },
            cycles: 0,
            overruns: 0,
            flags: 0,
            _reserved: 0,
            process: Heartbeat::encode_process_name("plant-sim"),
        };
        let mut next_heartbeat = 0;
        let mut missed_logged = 0;
        let mut render = render;
        let mut render_report = None;
        while !physics.is_finished() {
            drain_events(&event_rx, say);
            while let Ok(sample) = sample_rx.try_recv() {
                metrics.record(&sample);
            }
            if metrics.interval_due(Duration::from_secs(1)) {
                metrics.write_interval()?;
                let missed = shared.missed.load(Ordering::Relaxed);
                if missed > missed_logged {
                    say(
                        None,
                        &format!(
                            "{} missed step deadline(s) in the last second ({missed} in all)",
                            missed - missed_logged
                        ),
                    );
                    missed_logged = missed;
                }
            }
            if render.as_ref().is_some_and(|h| h.is_finished()) {
                // The camera failed; the arm must not stop for it. Say so and go on.
                match render.take().map(|h| h.join()) {
                    Some(Ok(Err(e))) => say(None, &format!("camera stopped, no more frames: {e}")),
                    Some(Err(_)) => say(
                        None,
                        "camera stopped, no more frames: the render thread panicked",
                    ),
                    Some(Ok(Ok(report))) => render_report = Some(report),
                    None => {}
                }
            }
            let now = monotonic_ns();
            if now >= next_heartbeat {
                hb.seq += 1;
                hb.publish_time_ns = now;
                hb.cycles = shared.steps.load(Ordering::Relaxed);
                hb.overruns = shared.missed.load(Ordering::Relaxed);
                heartbeat
                    .send_copy(hb)
                    .map_err(|e| transfer("send", "heartbeat", e))?;
                next_heartbeat = now + 1_000_000_000;
            }
            let _ = obstacles.update_connections();
            if stop.load(Ordering::Relaxed) || node.wait(Duration::from_millis(10)).is_err() {
                shared.stop.store(true, Ordering::Relaxed);
            }
        }
        shared.stop.store(true, Ordering::Relaxed);
        let physics = physics
            .join()
            .map_err(|_| PlantProcessError::Panicked("physics"))??;
        if let Some(handle) = render {
            render_report = Some(
                handle
                    .join()
                    .map_err(|_| PlantProcessError::Panicked("render"))??,
            );
        }
        drain_events(&event_rx, say);
        while let Ok(sample) = sample_rx.try_recv() {
            metrics.record(&sample);
        }
        metrics.write_interval()?;
        let frames = render_report.map_or(physics.frames, |r| r.frames);
        Ok(RunReport {
            stop: physics.stop,
            steps: physics.steps,
            sim_time_s: physics.sim_time_s,
            frames,
            mocap_measurements: physics.mocap_measurements,
            rejected_commands: physics.rejected_commands,
            foreign_commands: physics.foreign_commands,
            brake_engagements: physics.brake_engagements,
            dropped_events: shared.dropped_events.load(Ordering::Relaxed),
            dropped_samples: shared.dropped_samples.load(Ordering::Relaxed),
            missed_deadlines: physics.missed_deadlines,
            metrics: metrics.summary(),
        })
    })
}

fn drain_events(events: &Receiver<(LogEvent, u64)>, say: &mut dyn FnMut(Option<u64>, &str)) {
    loop {
        match events.try_recv() {
            Ok((event, at_ns)) => say(Some(at_ns), &describe(&event)),
            Err(TryRecvError::Empty | TryRecvError::Disconnected) => return,
        }
    }
}

/// What the physics thread tells the main thread to log.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LogEvent {
    Plant(PlantEvent),
    /// First command of the run that was meant for another plant run (ignored).
    ForeignCommand {
        command_seq: u64,
        state_seq: u64,
    },
}

/// The log line of an event.
pub fn describe(event: &LogEvent) -> String {
    let event = match event {
        LogEvent::Plant(event) => event,
        LogEvent::ForeignCommand {
            command_seq,
            state_seq,
        } => {
            return format!(
                "ignoring torque command {command_seq} (answers state {state_seq}): published before this run started or for a state it has not reached; such commands never count as fresh"
            );
        }
    };
    match event {
        PlantEvent::BrakesEngaged {
            step,
            steps_without_command,
        } => format!(
            "brakes engaged at step {step}: no fresh valid command for {steps_without_command} steps"
        ),
        PlantEvent::BrakesReleased { step, command_seq } => {
            format!("brakes released at step {step}: fresh command {command_seq}")
        }
        PlantEvent::RejectionStarted {
            step,
            command_seq,
            reason,
        } => format!(
            "rejecting torque commands from step {step} on (first: command {command_seq}, {reason}); they never reach the physics, the last valid command stays applied"
        ),
        PlantEvent::RejectionEnded { step, rejected } => {
            format!("valid torque commands again at step {step}, after {rejected} rejected")
        }
        PlantEvent::PushStarted { step, index } => {
            format!("push[{index}] starts at step {step}")
        }
        PlantEvent::PushEnded { step, index } => format!("push[{index}] ends at step {step}"),
    }
}

fn obstacle_description(scene: &SceneConfig) -> ObstacleDescription {
    let mut d = ObstacleDescription {
        seq: 1,
        publish_time_ns: monotonic_ns(),
        count: 0,
        _reserved: 0,
        centers: [[0.0; 3]; OBSTACLES_MAX],
        semi_axes: [[0.0; 3]; OBSTACLES_MAX],
    };
    if scene.obstacle.enabled {
        d.count = 1;
        d.centers[0] = scene.obstacle.position;
        d.semi_axes[0] = [scene.obstacle.radius; 3];
    }
    d
}

fn transfer(
    what: &'static str,
    channel: &'static str,
    e: impl std::fmt::Debug,
) -> PlantProcessError {
    PlantProcessError::Transfer {
        what,
        channel,
        detail: format!("{e:?}"),
    }
}

/// Renders `snapshot` straight into a loaned camera sample and sends it; returns the render
/// time in ns.
fn render_and_send(
    camera: &mut RgbdCamera,
    publisher: &iceoryx2::port::publisher::Publisher<ipc::Service, CameraFrame, ()>,
    snapshot: &SceneSnapshot,
    seq: u64,
) -> Result<u64, PlantProcessError> {
    let t0 = monotonic_ns();
    let mut sample = publisher
        .loan_uninit()
        .map_err(|e| transfer("loan", "camera_frame", e))?;
    // SAFETY: placement_default initialises every field of the frame in place.
    unsafe { CameraFrame::placement_default(sample.payload_mut().as_mut_ptr()) };
    // SAFETY: initialised just above.
    let mut sample = unsafe { sample.assume_init() };
    camera.render(snapshot, seq, sample.payload_mut());
    let render_ns = monotonic_ns() - t0;
    sample.payload_mut().publish_time_ns = monotonic_ns();
    sample
        .send()
        .map_err(|e| transfer("send", "camera_frame", e))?;
    Ok(render_ns)
}

fn render_thread(
    options: &PlantOptions,
    model: &MjModel,
    scene: &SceneConfig,
    shared: &Shared,
    samples: SyncSender<Sample>,
) -> Result<RenderReport, PlantProcessError> {
    let node = options.names.node()?;
    let publisher =
        open_channel::<CameraFrame>(&node, &options.names, Channel::CameraFrame)?.publisher()?;
    let mut camera = RgbdCamera::new(model, &scene.camera, options.seed)?;
    let frame_period_ns = (1e9 / scene.camera.rate_hz).round() as u64;
    let mut seen = 0;
    let mut frames = 0;
    while !shared.stop.load(Ordering::Relaxed) {
        match shared.mailbox.take_newer(seen) {
            Some((version, snapshot)) => {
                seen = version;
                let seq = snapshot.sim_time_ns / frame_period_ns;
                let ns = render_and_send(&mut camera, &publisher, &snapshot, seq)?;
                let mut sample = [NO_VALUE; PLANT_METRICS.len()];
                sample[RENDER] = ns;
                shared.send_sample(&samples, sample);
                frames += 1;
            }
            None => sleep_ns(500_000),
        }
    }
    Ok(RenderReport { frames })
}

fn physics_thread(
    options: &PlantOptions,
    model: &MjModel,
    scene: &SceneConfig,
    effort: [f64; JOINTS],
    shared: &Shared,
    events: SyncSender<(LogEvent, u64)>,
    samples: SyncSender<Sample>,
) -> Result<PhysicsReport, PlantProcessError> {
    // Best effort: a larger slack only makes wake-ups later, it breaks nothing.
    let _ = realtime::setup::set_timer_slack_ns(1_000);
    let names = &options.names;
    let node = names.node()?;
    let state_pub = open_channel::<RobotState>(&node, names, Channel::RobotState)?.publisher()?;
    let command_sub =
        open_channel::<TorqueCommand>(&node, names, Channel::TorqueCommand)?.subscriber()?;
    let target_pub =
        open_channel::<TargetMeasurement>(&node, names, Channel::Target)?.publisher()?;
    let mut inline_camera = if options.camera && options.lockstep {
        let publisher =
            open_channel::<CameraFrame>(&node, names, Channel::CameraFrame)?.publisher()?;
        Some((
            RgbdCamera::new(model, &scene.camera, options.seed)?,
            publisher,
        ))
    } else {
        None
    };

    let mut plant = Plant::new(model, &scene.plant, options.scenario.clone(), effort)?;
    plant.set_lockstep(options.lockstep);
    let mut mocap = MotionCaptureEmulator::new(&scene.motion_capture, options.seed)?;
    let timestep_ns = (model.opt().timestep * 1e9).round() as u64;
    let frame_period_ns = (1e9 / scene.camera.rate_hz).round() as u64;
    let duration_ns = options
        .scenario
        .duration_s
        .map(|d| (d * 1e9).round() as u64);
    let lockstep_timeout_ns = (scene.plant.lockstep_timeout_s * 1e9).round() as u64;

    let mut missed = MissedDeadlines::default();
    let mut last_wake_ns = None;
    // Publish times of recent states, by sequence number, for the command round trip.
    let mut state_published_ns = [0u64; 1024];
    let mut next_frame_ns = 0;
    let mut frames = 0;
    let mut mocap_count = 0;
    let mut brake_engagements = 0;
    let mut any_command = false;
    let mut timer = CycleTimer::new(timestep_ns);
    let mut foreign_commands = 0u64;

    let publish_state = |state: &RobotState, published: &mut [u64; 1024]| {
        let mut s = *state;
        s.publish_time_ns = monotonic_ns();
        published[(s.seq % 1024) as usize] = s.publish_time_ns;
        state_pub
            .send_copy(s)
            .map(|_| ())
            .map_err(|e| transfer("send", "robot_state", e))
    };
    // Sensors see the world as the latest step left it.
    let mut sense = |plant: &Plant,
                     mocap: &mut MotionCaptureEmulator,
                     inline_camera: &mut Option<(RgbdCamera, _)>|
     -> Result<(), PlantProcessError> {
        let sim_ns = plant.state().sim_time_ns;
        let (position, orientation) = plant.target_pose();
        let mut send_error = None;
        mocap.on_step(sim_ns, position, orientation, |m| {
            let mut m = *m;
            m.publish_time_ns = monotonic_ns();
            if let Err(e) = target_pub.send_copy(m) {
                send_error = Some(transfer("send", "target", e));
            }
            mocap_count += 1;
        });
        if let Some(e) = send_error {
            return Err(e);
        }
        if options.camera && sim_ns >= next_frame_ns {
            let seq = sim_ns / frame_period_ns;
            next_frame_ns = (seq + 1) * frame_period_ns;
            let snapshot = SceneSnapshot::capture(plant.data(), sim_ns);
            match inline_camera {
                Some((camera, publisher)) => {
                    let ns = render_and_send(camera, publisher, &snapshot, seq)?;
                    let mut sample = [NO_VALUE; PLANT_METRICS.len()];
                    sample[RENDER] = ns;
                    shared.send_sample(&samples, sample);
                    frames += 1;
                }
                None => shared.mailbox.post(&snapshot),
            }
        }
        Ok(())
    };

    // Sensors first, then the state: whoever reacts to state k finds the measurements
    // of step k already published.
    sense(&plant, &mut mocap, &mut inline_camera)?;
    publish_state(plant.state(), &mut state_published_ns)?;
    let stop = loop {
        if shared.stop.load(Ordering::Relaxed) {
            break StopReason::Requested;
        }
        if options.max_steps.is_some_and(|max| plant.steps() >= max) {
            break StopReason::MaxSteps;
        }
        if duration_ns.is_some_and(|d| plant.state().sim_time_ns >= d) {
            break StopReason::ScenarioEnd;
        }

        let mut new_command = None;
        let mut sample = [NO_VALUE; PLANT_METRICS.len()];
        let started;
        if options.lockstep {
            // Wait for the command answering the state just published; before the first
            // command ever (the stack still starting) wait without a timeout.
            let waiting_for = plant.state().seq;
            let give_up = monotonic_ns() + lockstep_timeout_ns;
            loop {
                while let Some(sample) = command_sub
                    .receive()
                    .map_err(|e| transfer("receive", "torque_command", e))?
                {
                    new_command = Some(*sample.payload());
                }
                if new_command.is_some_and(|c| c.state_seq >= waiting_for)
                    || shared.stop.load(Ordering::Relaxed)
                    || (any_command && monotonic_ns() >= give_up)
                {
                    break;
                }
                let _ = state_pub.update_connections();
                sleep_ns(20_000);
            }
            started = monotonic_ns();
        } else {
            let wake = timer.wait();
            missed.record(&wake);
            shared.missed.store(missed.total, Ordering::Relaxed);
            sample[WAKE] = wake.latency_ns();
            if let Some(last) = last_wake_ns {
                sample[PERIOD] = wake.woke_ns - last;
            }
            last_wake_ns = Some(wake.woke_ns);
            started = monotonic_ns();
            while let Some(sample) = command_sub
                .receive()
                .map_err(|e| transfer("receive", "torque_command", e))?
            {
                new_command = Some(*sample.payload());
            }
        }
        // A command published before this run started, or answering a state this run has
        // not produced, was meant for another plant (e.g. left in the channel's history by
        // a controller of an earlier run): it must not release the brakes.
        if let Some(c) = new_command
            && (c.publish_time_ns < shared.run_start_ns || c.state_seq > plant.state().seq)
        {
            new_command = None;
            foreign_commands += 1;
            if foreign_commands == 1
                && events
                    .try_send((
                        LogEvent::ForeignCommand {
                            command_seq: c.seq,
                            state_seq: c.state_seq,
                        },
                        monotonic_ns(),
                    ))
                    .is_err()
            {
                shared.dropped_events.fetch_add(1, Ordering::Relaxed);
            }
        }
        any_command |= new_command.is_some();
        if let Some(c) = new_command {
            let published = state_published_ns[(c.state_seq % 1024) as usize];
            if plant.state().seq - c.state_seq < 1024 && published > 0 {
                sample[ROUND_TRIP] = started.saturating_sub(published);
                sample[RESPONSE] = c.publish_time_ns.saturating_sub(published);
            }
        }

        plant.step(new_command.as_ref(), &mut |event| {
            if matches!(event, PlantEvent::BrakesEngaged { .. }) {
                brake_engagements += 1;
            }
            if events
                .try_send((LogEvent::Plant(event), monotonic_ns()))
                .is_err()
            {
                shared.dropped_events.fetch_add(1, Ordering::Relaxed);
            }
        });
        sense(&plant, &mut mocap, &mut inline_camera)?;
        publish_state(plant.state(), &mut state_published_ns)?;
        sample[COMPUTE] = monotonic_ns() - started;
        shared.send_sample(&samples, sample);
        shared.steps.store(plant.steps(), Ordering::Relaxed);
    };
    Ok(PhysicsReport {
        stop,
        steps: plant.steps(),
        sim_time_s: plant.sim_time(),
        mocap_measurements: mocap_count,
        rejected_commands: plant.state().rejected_commands,
        foreign_commands,
        brake_engagements,
        frames,
        missed_deadlines: missed,
    })
}
