//! The plant-sim process: the [`Plant`] on a 1 kHz schedule (absolute deadlines) or in
//! lockstep with its controller, connected to the stack's channels.
//!
//! Threads:
//! - physics: steps the plant, takes the latest torque command, publishes the robot state
//!   after every step and the motion-capture measurements, and records its cycle timing.
//!   Its body is [`PhysicsLoop::step`] (in [`crate::physics_loop`], also what the
//!   allocation test runs). Nothing on it allocates, locks or formats: events go to the main
//!   thread through a bounded channel it only `try_send`s to.
//! - render (real-time mode only): renders RGB-D frames from the snapshots the physics
//!   thread posts at the camera rate, so a 1-3 ms ray cast never delays a physics step. In
//!   lockstep mode frames are rendered on the physics thread at their simulated time, which
//!   keeps runs deterministic.
//! - main: the process skeleton's ([`realtime::process::LoopProcess`]): logs events and
//!   the physics thread's real-time grants, records the timing samples into
//!   `plant-sim.hlog`, publishes the heartbeat and the obstacle description, watches the
//!   render thread, and turns SIGINT/SIGTERM into an orderly stop.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::ScopedJoinHandle;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections as _;
use iceoryx2::prelude::ipc;
use mujoco_rs::prelude::*;
use realtime::clock::{monotonic_ns, sleep_ns};
use realtime::metrics::log_grown_count;
use realtime::process::prelude::*;
use shm_schema::messages::{CameraFrame, OBSTACLES_MAX, ObstacleDescription, contact};
use shm_schema::prelude::*;

use crate::camera::{CameraError, RgbdCamera};
use crate::mocap::{MocapLatencyTooLong, MotionCaptureEmulator};
pub use crate::physics_loop::{LogEvent, PLANT_METRICS, StopReason};
use crate::physics_loop::{
    LoopLink, LoopSettings, PhysicsLoop, PhysicsPorts, PhysicsReport, render_pending,
};
use crate::plant::{Plant, PlantError, PlantEvent};
use crate::scenario::Scenario;
use crate::scene::{SceneConfig, SceneError, scene_model};

/// Heartbeat modes of the plant.
pub mod heartbeat_mode {
    pub const REAL_TIME: u32 = 0;
    pub const LOCKSTEP: u32 = 1;
}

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
    /// Pin the physics thread to this core.
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority of the physics thread (0: none).
    pub priority: i32,
}

#[derive(Debug, thiserror::Error)]
pub enum PlantProcessError {
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// The URDF (its errors name the file).
    #[error(transparent)]
    Robot(#[from] Box<robot_model::ModelError>),
    #[error(transparent)]
    Plant(#[from] PlantError),
    #[error(transparent)]
    Camera(#[from] CameraError),
    #[error(transparent)]
    Mocap(#[from] MocapLatencyTooLong),
    #[error(transparent)]
    Channel(#[from] ChannelError),
    #[error(transparent)]
    Transfer(#[from] TransferError),
    #[error(transparent)]
    Process(#[from] ProcessError),
    #[error("{0}")]
    TestHook(String),
}

/// What a run did, for the exit report.
#[derive(Debug, Clone)]
pub struct RunReport {
    pub stop: StopReason,
    /// The physics loop's report, its `frames` those of the render thread when frames
    /// were rendered there.
    pub physics: PhysicsReport,
    pub dropped_events: u64,
    /// Samples lost, transfers survived (its loops' and the heartbeat's), real-time
    /// refusals, and the percentiles of each of [`PLANT_METRICS`].
    pub totals: ProcessTotals,
}

struct RenderReport {
    frames: u64,
}

type RenderHandle<'scope> = ScopedJoinHandle<'scope, Result<RenderReport, PlantProcessError>>;

/// The plant's part of the skeleton's supervision: its events' lines, its heartbeat, its
/// missed step deadlines once a second, and on every pass the obstacle description's new
/// subscribers and the render thread (a camera that failed is said; the arm goes on).
struct PlantHooks<'a, 'scope> {
    link: &'a LoopLink,
    model: &'a MjModel,
    lockstep: bool,
    missed_logged: u64,
    obstacles: Publisher<ipc::Service, ObstacleDescription, ()>,
    render: Option<RenderHandle<'scope>>,
    render_report: Option<RenderReport>,
    /// The render thread as the end of the run joined it.
    render_joined: Option<std::thread::Result<Result<RenderReport, PlantProcessError>>>,
}

impl LoopHooks<LogEvent> for PlantHooks<'_, '_> {
    fn describe(&mut self, event: &LogEvent) -> String {
        describe(event, self.model)
    }

    fn beat(&mut self, hb: &mut Heartbeat, grants: Option<&RealtimeGrants>) {
        hb.cycles = self.link.steps.load(Ordering::Relaxed);
        hb.loop_passes = hb.cycles;
        hb.overruns = self.link.missed.load(Ordering::Relaxed);
        hb.flags = loop_flags(grants, false, self.lockstep);
    }

    fn each_second(&mut self, say: &mut dyn FnMut(&str)) {
        log_grown_count(
            "missed step deadline(s) in the last second",
            &self.link.missed,
            &mut self.missed_logged,
            say,
        );
    }

    // The render thread's last samples and events are drained after this.
    fn loop_ended(&mut self) {
        if let Some(handle) = self.render.take() {
            self.render_joined = Some(handle.join());
        }
    }

    fn each_pass(&mut self, say: &mut dyn FnMut(&str)) {
        let _ = self.obstacles.update_connections();
        if self.render.as_ref().is_some_and(|h| h.is_finished()) {
            // The camera failed; the arm must not stop for it. Say so and go on.
            match self.render.take().map(|h| h.join()) {
                Some(Ok(Err(e))) => say(&format!("camera stopped, no more frames: {e}")),
                Some(Err(_)) => say("camera stopped, no more frames: the render thread panicked"),
                Some(Ok(Ok(report))) => self.render_report = Some(report),
                None => {}
            }
        }
    }
}

/// Runs the plant until `max_steps`, the scenario's end, `stop`, or SIGINT/SIGTERM.
/// `log` receives the human-readable event lines.
pub fn run(
    options: &PlantOptions,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<RunReport, PlantProcessError> {
    let run_start_ns = monotonic_ns();
    let scene = options.scenario.apply_to_scene(&options.scene);
    let model = scene_model(&options.urdf, &scene)?;
    let robot = robot_model::Model::from_urdf_file(&options.urdf).map_err(Box::new)?;
    // Fail before any thread starts: bad settings are reported, not half-run.
    Plant::new(
        &model,
        &scene.plant,
        options.scenario.clone(),
        &robot.limits,
    )?;
    MotionCaptureEmulator::new(&scene.motion_capture, options.seed)?;
    if options.camera {
        RgbdCamera::new(&model, &scene.camera, options.seed)?;
    }
    let mut process = ProcessBuilder::new("plant-sim", &options.names)
        .run_dir(options.run_dir.as_deref())
        .heartbeat_mode(if options.lockstep {
            heartbeat_mode::LOCKSTEP
        } else {
            heartbeat_mode::REAL_TIME
        })
        .create(PLANT_METRICS, log)?;
    let obstacles =
        publisher::<ObstacleDescription>(process.node(), &options.names, Channel::Obstacles)?;
    obstacles
        .send_copy(obstacle_description(&scene))
        .map_err(TransferError::send(Channel::Obstacles))?;
    let (link, receivers) = LoopLink::new(run_start_ns);
    let model = &model;
    let scene = &scene;
    let link = &link;

    std::thread::scope(|s| {
        let thread = "plant-physics";
        let physics = spawn_named(s, thread, move || {
            physics_thread(options, model, scene, &robot.limits, link)
        })?;
        let render = if options.camera && !options.lockstep {
            Some(spawn_named(s, "plant-render", move || {
                render_thread(options, model, scene, link)
            })?)
        } else {
            None
        };
        let mut hooks = PlantHooks {
            link,
            model,
            lockstep: options.lockstep,
            missed_logged: 0,
            obstacles,
            render,
            render_report: None,
            render_joined: None,
        };
        let (stop, physics) =
            process.supervise(thread, physics, &link.shared, &receivers, stop, &mut hooks)??;
        match hooks.render_joined.take() {
            Some(Ok(report)) => hooks.render_report = Some(report?),
            Some(Err(_)) => Err(ProcessError::Panicked {
                thread: "plant-render",
            })?,
            None => {}
        }
        let frames = hooks.render_report.map_or(physics.frames, |r| r.frames);
        Ok(RunReport {
            stop,
            physics: PhysicsReport { frames, ..physics },
            dropped_events: link.shared.dropped_events.load(Ordering::Relaxed),
            totals: process.totals(&link.shared),
        })
    })
}

/// The log line of an event (`model` names the bodies of a contact).
pub fn describe(event: &LogEvent, model: &MjModel) -> String {
    let event = match event {
        LogEvent::Plant(event) => event,
        LogEvent::LockstepTimeout { state_seq } => {
            return format!(
                "lockstep: no command answered state {state_seq} in time; stepping on without waiting until one does (the run is no longer deterministic)"
            );
        }
        LogEvent::LockstepResumed { state_seq } => {
            return format!("lockstep: a command answered state {state_seq}; waiting again");
        }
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
        PlantEvent::ContactStarted {
            step,
            kind,
            body1,
            body2,
        } => {
            let name = |b: usize| {
                model
                    .id_to_name(MjtObjBase::mjOBJ_BODY, b)
                    .map_or_else(|| format!("body {b}"), str::to_string)
            };
            format!(
                "CONTACT ({}) begins at step {step}: {} touches {}",
                contact::NAMES[*kind],
                name(*body1),
                name(*body2)
            )
        }
        PlantEvent::ContactEnded { step, kind, steps } => format!(
            "contact ({}) ends at step {step}, after {steps} steps",
            contact::NAMES[*kind]
        ),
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

fn render_thread(
    options: &PlantOptions,
    model: &MjModel,
    scene: &SceneConfig,
    link: &LoopLink,
) -> Result<RenderReport, PlantProcessError> {
    let node = options.names.node()?;
    let publisher = publisher::<CameraFrame>(&node, &options.names, Channel::CameraFrame)?;
    let mut camera = RgbdCamera::new(model, &scene.camera, options.seed)?;
    let frame_period_ns = (1e9 / scene.camera.rate_hz).round() as u64;
    let mut seen = 0;
    let mut frames = 0;
    let mut faults = TransferFaults::new(TRANSFER_GIVE_UP_NS);
    while !link.shared.stopping() {
        if render_pending(
            &mut camera,
            &publisher,
            link,
            frame_period_ns,
            &mut seen,
            &mut faults,
        )? {
            frames += 1;
        } else {
            sleep_ns(500_000);
        }
    }
    Ok(RenderReport { frames })
}

fn physics_thread(
    options: &PlantOptions,
    model: &MjModel,
    scene: &SceneConfig,
    limits: &[robot_model::JointLimits],
    link: &LoopLink,
) -> Result<(StopReason, PhysicsReport), PlantProcessError> {
    if options.cpu.is_some() || options.priority > 0 {
        // Set-up, before the loop: the grants (or refusals) go to the main thread's log.
        let grants = realtime::setup::prepare_loop_thread(
            options.cpu,
            options.priority,
            realtime::setup::lock_memory(),
        );
        link.shared.started(grants);
    } else {
        // Best effort: a larger slack only makes wake-ups later, it breaks nothing.
        let _ = realtime::setup::set_timer_slack_ns(1_000);
    }
    let node = options.names.node()?;
    let inline_camera = options.camera && options.lockstep;
    let ports = PhysicsPorts::open(&node, &options.names, inline_camera)?;
    let camera = if inline_camera {
        Some(RgbdCamera::new(model, &scene.camera, options.seed)?)
    } else {
        None
    };
    let plant = Plant::new(model, &scene.plant, options.scenario.clone(), limits)?;
    let mocap = MotionCaptureEmulator::new(&scene.motion_capture, options.seed)?;
    let mut physics = PhysicsLoop::new(
        plant,
        mocap,
        camera,
        ports,
        loop_settings(options, model, scene),
    );
    let die_at =
        realtime::setup::die_in_transfer_at("plant-sim").map_err(PlantProcessError::TestHook)?;
    physics.start(link)?;
    let stop = loop {
        if die_at.is_some_and(|t| monotonic_ns() >= t) {
            physics.die_in_transfer();
        }
        if let Some(stop) = physics.step(link)? {
            break stop;
        }
    };
    Ok((stop, physics.report()))
}

/// The physics loop's settings for these options, model and scene.
pub fn loop_settings(options: &PlantOptions, model: &MjModel, scene: &SceneConfig) -> LoopSettings {
    LoopSettings {
        lockstep: options.lockstep,
        camera: options.camera,
        timestep_ns: (model.opt().timestep * 1e9).round() as u64,
        frame_period_ns: (1e9 / scene.camera.rate_hz).round() as u64,
        duration_ns: options
            .scenario
            .duration_s
            .map(|d| (d * 1e9).round() as u64),
        max_steps: options.max_steps,
        lockstep_timeout_ns: (scene.plant.lockstep_timeout_s * 1e9).round() as u64,
    }
}
