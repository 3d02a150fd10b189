//! The messages the vocam processes exchange: `#[repr(C)]`, fixed-size, with versioned type
//! names, so publisher and subscriber agree on the layout byte for byte. Times are
//! nanoseconds: `*_time_ns` on the monotonic clock (CLOCK_MONOTONIC, comparable across
//! processes on one machine), `sim_time_ns` on the plant's simulated clock.

use iceoryx2::prelude::*;

/// Joints of the arm (KUKA LBR iiwa 14).
pub const JOINTS: usize = 7;
/// Most knots a plan can carry (the QP horizon is 5 by default).
pub const PLAN_MAX_KNOTS: usize = 16;
/// Largest camera image the schema carries.
pub const IMAGE_MAX_WIDTH: usize = 128;
pub const IMAGE_MAX_HEIGHT: usize = 128;
pub const IMAGE_MAX_PIXELS: usize = IMAGE_MAX_WIDTH * IMAGE_MAX_HEIGHT;
/// Longest image embedding.
pub const EMBEDDING_MAX: usize = 256;
/// Most obstacles one description carries.
pub const OBSTACLES_MAX: usize = 4;
/// Bytes of a process name in a heartbeat (UTF-8, zero padded).
pub const PROCESS_NAME_MAX: usize = 32;

/// Bits of [`RobotState::status`].
pub mod status {
    /// The plant holds the arm with its brakes (no fresh torque command).
    pub const BRAKES_ENGAGED: u32 = 1 << 0;
    /// The latest command was rejected (NaN, infinite or beyond the effort limits).
    pub const COMMAND_REJECTED: u32 = 1 << 1;
    /// The plant runs in lockstep mode (steps when the command for its state arrived).
    pub const LOCKSTEP: u32 = 1 << 2;
}

/// What an arm geom can touch: the bit `1 << kind` of [`RobotState::contacts`] and the index
/// into [`SafetyCounters::contact_steps`].
pub mod contact {
    pub const TABLE: usize = 0;
    pub const FLOOR: usize = 1;
    pub const OBSTACLE: usize = 2;
    /// One arm link touching another (MuJoCo never checks a link against its parent).
    pub const SELF: usize = 3;
    pub const KINDS: usize = 4;
    pub const NAMES: [&str; KINDS] = ["table", "floor", "obstacle", "self"];
}

/// How long after a brake release the plant watches the arm's acceleration
/// ([`SafetyCounters::release_max_acceleration`]), in simulated nanoseconds.
pub const RELEASE_WATCH_NS: u64 = 200_000_000;

/// What the arm must never do, counted by the plant at every physics step since it started,
/// so that an observer polling the states now and then loses nothing.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("vocam.SafetyCounters/v2")]
pub struct SafetyCounters {
    /// Steps with an arm geom in contact, by [`contact`] kind.
    pub contact_steps: [u64; contact::KINDS],
    /// Steps with a joint within the plant's margin of its position limit (or beyond).
    pub joint_limit_steps: u64,
    /// Steps with a joint faster than its URDF velocity limit.
    pub velocity_limit_steps: u64,
    /// Largest |acceleration| of each joint over one step, (v_k - v_{k-1}) / dt (rad/s^2).
    pub max_acceleration: [f64; JOINTS],
    /// Times the brakes let go (the first fresh command after they held the arm).
    pub brake_releases: u64,
    /// Largest |acceleration| of each joint over one step in the [`RELEASE_WATCH_NS`] after
    /// a release, while the commands drive the arm (the window ends if the brakes engage
    /// again): a jump when the brakes let go, measured at every step, not sampled.
    pub release_max_acceleration: [f64; JOINTS],
    /// Steps in those windows the plant took without a fresh command (it applied the last
    /// one again): the controller was late while the arm left the brakes, so a jump there
    /// comes with its missed deadlines.
    pub release_steps_without_command: u64,
}

impl SafetyCounters {
    pub fn contact_steps_total(&self) -> u64 {
        self.contact_steps.iter().sum()
    }
}

/// Measured state of the arm, published by the plant after every physics step.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("vocam.RobotState/v4")]
pub struct RobotState {
    pub seq: u64,
    pub sim_time_ns: u64,
    pub publish_time_ns: u64,
    pub q: [f64; JOINTS],
    pub v: [f64; JOINTS],
    /// Joint torque as a torque sensor would measure it (applied minus damping).
    pub tau_measured: [f64; JOINTS],
    /// Torque the plant applied during the last step (command, brakes, or zero).
    pub tau_applied: [f64; JOINTS],
    /// Sequence number of the last torque command applied.
    pub last_command_seq: u64,
    /// Commands rejected since start.
    pub rejected_commands: u64,
    /// [`status`] bits.
    pub status: u32,
    /// Bit `1 << kind` set when an arm geom touches that [`contact`] kind in this state.
    pub contacts: u32,
    /// Bit `1 << j` set when joint j is within the plant's margin of a position limit.
    pub joints_at_limit: u32,
    pub _reserved: u32,
    /// Counted over every step since the plant started.
    pub safety: SafetyCounters,
}

/// Torque command modes ([`TorqueCommand::mode`]).
pub mod command_mode {
    /// Tracking a plan.
    pub const TRACK: u32 = 0;
    /// Hold: a controlled stop, then a damped spring with gravity compensation (plan
    /// missing or run out, or the plant's brakes stopped the arm).
    pub const HOLD: u32 = 1;
    /// State stale: hold/zero-velocity command.
    pub const STALE_STATE_HOLD: u32 = 2;
}

/// Joint torques from the controller, answering one robot state.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("vocam.TorqueCommand/v3")]
pub struct TorqueCommand {
    pub seq: u64,
    /// `seq` of the robot state this command answers.
    pub state_seq: u64,
    pub publish_time_ns: u64,
    /// `seq` of the plan this command tracked, 0 when it tracked none (a hold).
    pub plan_seq: u64,
    /// That plan's [`Plan::measurement_time_ns`] (0 with no plan): the first command of a
    /// plan, less this, is the sensor-to-torque latency.
    pub plan_measurement_time_ns: u64,
    pub tau: [f64; JOINTS],
    /// [`command_mode`] value.
    pub mode: u32,
    /// Bit `1 << j` set when the controller clamped joint j's torque to its effort limit.
    pub saturated_joints: u32,
    /// Commands the controller clamped since it started (this one included).
    pub saturated_commands: u64,
}

/// Where a plan's goal came from ([`Plan::source`], [`TargetMeasurement::source`]).
pub mod source {
    pub const MOTION_CAPTURE: u32 = 0;
    pub const VISION: u32 = 1;
}

/// A trajectory of the QP horizon: knots of q, v, a at spacing `dt`, starting at the state
/// it was planned from (knot 0 is that state).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("vocam.Plan/v2")]
pub struct Plan {
    pub seq: u64,
    /// The robot state the plan starts from, and that state's simulated time.
    pub state_seq: u64,
    pub state_sim_time_ns: u64,
    pub publish_time_ns: u64,
    /// Capture time of the measurement the goal came from, on the monotonic clock: the
    /// target's publish time, or for vision the camera frame's (so measurement-to-plan is
    /// camera-to-plan).
    pub measurement_time_ns: u64,
    /// Compute time split: network inference and QP solve.
    pub network_ns: u64,
    pub qp_ns: u64,
    pub dt: f64,
    /// Valid knots (<= PLAN_MAX_KNOTS).
    pub knots: u32,
    /// [`source`] value.
    pub source: u32,
    pub q: [[f64; JOINTS]; PLAN_MAX_KNOTS],
    pub v: [[f64; JOINTS]; PLAN_MAX_KNOTS],
    pub a: [[f64; JOINTS]; PLAN_MAX_KNOTS],
}

impl Plan {
    /// A plan from `state` whose knots follow the QP's dynamics, the contract every plan
    /// keeps: the exact motion under a piecewise-constant acceleration,
    /// `v_{k+1} = v_k + a_k dt`, `q_{k+1} = q_k + v_k dt + a_k dt^2 / 2`, knot 0 = the
    /// state, so `q = q_k + v_k s + a_k s^2 / 2`, `v = v_k + a_k s` between the knots. `accelerations` gives a_0..a_{n-1}, so the plan has n + 1 knots (at most
    /// [`PLAN_MAX_KNOTS`]; extra accelerations are ignored).
    pub fn from_accelerations(
        seq: u64,
        state: &RobotState,
        dt: f64,
        accelerations: &[[f64; JOINTS]],
        source: u32,
    ) -> Self {
        let n = accelerations.len().min(PLAN_MAX_KNOTS - 1);
        let mut plan = Plan {
            seq,
            state_seq: state.seq,
            state_sim_time_ns: state.sim_time_ns,
            publish_time_ns: 0,
            measurement_time_ns: 0,
            network_ns: 0,
            qp_ns: 0,
            dt,
            knots: n as u32 + 1,
            source,
            q: [[0.0; JOINTS]; PLAN_MAX_KNOTS],
            v: [[0.0; JOINTS]; PLAN_MAX_KNOTS],
            a: [[0.0; JOINTS]; PLAN_MAX_KNOTS],
        };
        plan.q[0] = state.q;
        plan.v[0] = state.v;
        for (k, a) in accelerations.iter().take(n).enumerate() {
            plan.a[k] = *a;
            for j in 0..JOINTS {
                let (q, v, a) = (plan.q[k][j], plan.v[k][j], plan.a[k][j]);
                plan.v[k + 1][j] = v + a * dt;
                plan.q[k + 1][j] = q + v * dt + 0.5 * a * dt * dt;
            }
        }
        plan
    }
}

/// Pose of the target cube as the (emulated) motion-capture system measured it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("vocam.TargetMeasurement/v1")]
pub struct TargetMeasurement {
    pub seq: u64,
    /// When the pose was true (simulated clock) and when it was published (monotonic).
    pub sim_time_ns: u64,
    pub publish_time_ns: u64,
    pub position: [f64; 3],
    pub orientation_wxyz: [f64; 4],
    /// [`source`] value.
    pub source: u32,
    pub _reserved: u32,
}

/// The orientation of a target not turned from the base frame (w, x, y, z).
pub const NO_ROTATION_WXYZ: [f64; 4] = [1.0, 0.0, 0.0, 0.0];

impl TargetMeasurement {
    /// A motion-capture measurement: the pose (`position`, `orientation_wxyz`) true at
    /// `sim_time_ns`, published at `publish_time_ns`.
    pub const fn motion_capture(
        seq: u64,
        sim_time_ns: u64,
        publish_time_ns: u64,
        position: [f64; 3],
        orientation_wxyz: [f64; 4],
    ) -> Self {
        Self {
            seq,
            sim_time_ns,
            publish_time_ns,
            position,
            orientation_wxyz,
            source: source::MOTION_CAPTURE,
            _reserved: 0,
        }
    }
}

/// Ellipsoidal obstacles in world coordinates (a sphere has three equal semi-axes).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("vocam.ObstacleDescription/v1")]
pub struct ObstacleDescription {
    pub seq: u64,
    pub publish_time_ns: u64,
    pub count: u32,
    pub _reserved: u32,
    pub centers: [[f64; 3]; OBSTACLES_MAX],
    pub semi_axes: [[f64; 3]; OBSTACLES_MAX],
}

/// Bytes of a camera name in a frame (UTF-8, zero padded).
pub const CAMERA_NAME_MAX: usize = 32;

/// Pixel layouts of [`CameraFrame::pixel_format`].
pub mod pixel_format {
    /// `rgb`: 8-bit colour triples (R, G, B); `depth_m`: planar z-depth in metres as f32,
    /// 0 where the sensor had no return. Both row-major from the top-left pixel.
    pub const RGB8_DEPTH_F32: u32 = 1;
}

/// One RGB-D frame of the fixed camera. Pixels are row-major from the top-left, only the
/// first `width * height` entries are valid. Depth is planar z-depth in metres; 0 marks an
/// invalid pixel (no return), as on a real depth camera.
/// Too large for the stack: publish it through `loan_uninit` and write it in place.
#[repr(C)]
#[derive(Debug, ZeroCopySend, PlacementDefault)]
#[type_name("vocam.CameraFrame/v2")]
pub struct CameraFrame {
    pub seq: u64,
    /// Simulated time the image shows (the capture instant).
    pub sim_time_ns: u64,
    /// Monotonic time the frame was published: its capture time for latency figures.
    pub publish_time_ns: u64,
    pub width: u32,
    pub height: u32,
    /// [`pixel_format`] value.
    pub pixel_format: u32,
    pub _reserved: u32,
    /// Name of the camera that took it, UTF-8, zero padded (the scene camera's name).
    pub camera: [u8; CAMERA_NAME_MAX],
    /// Pinhole intrinsics (pixels).
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Camera pose in world: position and row-major rotation (columns: x right, y up,
    /// z backwards, MuJoCo's camera convention).
    pub camera_position: [f64; 3],
    pub camera_rotation: [f64; 9],
    pub rgb: [u8; 3 * IMAGE_MAX_PIXELS],
    pub depth_m: [f32; IMAGE_MAX_PIXELS],
}

impl CameraFrame {
    /// A zeroed frame on the heap, built in place (the frame is too large for a stack).
    pub fn boxed() -> Box<Self> {
        let layout = std::alloc::Layout::new::<Self>();
        // SAFETY: the layout is non-zero-sized; placement_default initialises every field
        // before the Box takes ownership of the allocation.
        unsafe {
            let ptr = std::alloc::alloc(layout) as *mut Self;
            if ptr.is_null() {
                std::alloc::handle_alloc_error(layout);
            }
            Self::placement_default(ptr);
            Box::from_raw(ptr)
        }
    }

    /// Valid pixels (`width * height`, clamped to the maximum).
    pub fn pixels(&self) -> usize {
        (self.width as usize * self.height as usize).min(IMAGE_MAX_PIXELS)
    }
}

/// Bits of [`ImageEmbedding::flags`].
pub mod embedding_flags {
    /// The embedding may be planned from: the frame was well formed and the encoder saw
    /// the target.
    pub const VALID: u32 = 1 << 0;
    /// The encoder judged the target not (or too little) visible; `VALID` is then clear.
    pub const TARGET_NOT_VISIBLE: u32 = 1 << 1;
    /// With `VALID`: the encoder did not see the target in this frame; the values and the
    /// cube estimate are those of the last frame it did, seen recently enough
    /// (perception's `frames.remember_hidden_ms`). Readers that do not know the bit plan
    /// from it as from any valid embedding, which is what it is meant for.
    pub const REMEMBERED: u32 = 1 << 2;
}

/// Image embedding from the perception encoder, with the frame it came from.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("vocam.ImageEmbedding/v2")]
pub struct ImageEmbedding {
    pub seq: u64,
    pub frame_seq: u64,
    /// The frame's capture instant: simulated, and its publish time on the monotonic clock
    /// (a plan made from this embedding carries the latter as its measurement time).
    pub frame_sim_time_ns: u64,
    pub frame_publish_time_ns: u64,
    pub publish_time_ns: u64,
    /// Time the encoder took for this frame.
    pub encode_ns: u64,
    /// Identity of the encoder: [`content_hash`] of its model file. A vision network
    /// trained on another encoder's embeddings refuses these.
    pub encoder_hash: u64,
    /// [`embedding_flags`] bits.
    pub flags: u32,
    /// Valid entries of `values`.
    pub len: u32,
    /// The encoder's own estimate of the target cube's position in world (m), for
    /// monitoring; the planner reads `values`.
    pub cube_position: [f64; 3],
    pub values: [f32; EMBEDDING_MAX],
}

/// 64-bit FNV-1a hash of a file's bytes: the identity of a model file across processes
/// (not a cryptographic hash; it tells files apart, it does not authenticate them).
pub fn content_hash(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Bits of [`Heartbeat::flags`].
pub mod heartbeat_flags {
    /// The loop thread runs without SCHED_FIFO (timing figures are not real-time ones).
    pub const RT_SCHEDULING_REFUSED: u32 = 1 << 0;
    /// The loop thread could not be pinned to its core.
    pub const PINNING_REFUSED: u32 = 1 << 1;
    /// Memory could not be locked (page faults possible in the loop).
    pub const MEMORY_LOCK_REFUSED: u32 = 1 << 2;
    /// The process is in a degraded mode (e.g. the controller holds instead of tracking).
    pub const DEGRADED: u32 = 1 << 3;
    /// The loop waits on its peers (lockstep): a loop that does not advance may be waiting,
    /// not hung.
    pub const LOCKSTEP: u32 = 1 << 4;

    /// The flags of a loop thread's real-time set-up: which parts were refused.
    pub fn realtime_refusals(fifo: bool, pinning: bool, memory_lock: bool) -> u32 {
        (if fifo { RT_SCHEDULING_REFUSED } else { 0 })
            | (if pinning { PINNING_REFUSED } else { 0 })
            | (if memory_lock { MEMORY_LOCK_REFUSED } else { 0 })
    }
}

impl Heartbeat {
    /// The first heartbeat of this process, `name`, in `mode`: nothing counted yet.
    pub fn of_this_process(name: &str, mode: u32) -> Self {
        Self {
            seq: 0,
            publish_time_ns: 0,
            pid: std::process::id(),
            mode,
            cycles: 0,
            overruns: 0,
            loop_passes: 0,
            flags: 0,
            _reserved: 0,
            process: Self::encode_process_name(name),
        }
    }

    /// A process name as the heartbeat carries it (UTF-8, cut at [`PROCESS_NAME_MAX`] bytes
    /// on a character boundary, zero padded).
    pub fn encode_process_name(name: &str) -> [u8; PROCESS_NAME_MAX] {
        let mut bytes = [0u8; PROCESS_NAME_MAX];
        let mut n = name.len().min(PROCESS_NAME_MAX);
        while !name.is_char_boundary(n) {
            n -= 1;
        }
        bytes[..n].copy_from_slice(&name.as_bytes()[..n]);
        bytes
    }
}

/// The planner's answer to a planning trigger when it publishes no plan: the state it
/// would have planned from and why not. A lockstep controller waiting at that state for
/// its plan goes on at once (without it, it would wait out its timeout).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("vocam.PlanRefusal/v1")]
pub struct PlanRefusal {
    pub seq: u64,
    pub state_seq: u64,
    pub state_sim_time_ns: u64,
    pub publish_time_ns: u64,
    /// Index into the planner's `SKIP_REASONS`.
    pub reason: u32,
    pub _reserved: u32,
}

/// Liveness and health of one process, published about once per second and on change.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("vocam.Heartbeat/v2")]
pub struct Heartbeat {
    pub seq: u64,
    pub publish_time_ns: u64,
    pub pid: u32,
    /// Process-specific mode (e.g. the controller's watchdog mode).
    pub mode: u32,
    /// Cycles completed and deadline overruns since start.
    pub cycles: u64,
    pub overruns: u64,
    /// Passes of the loop thread since start, whether or not they produced anything: the
    /// supervisor takes a loop whose count stops while the heartbeats go on as hung.
    pub loop_passes: u64,
    /// [`heartbeat_flags`] bits.
    pub flags: u32,
    pub _reserved: u32,
    /// Process name, UTF-8, zero padded.
    pub process: [u8; PROCESS_NAME_MAX],
}
