//! The body of the perception process's loop thread, one function that the process and
//! the allocation test both call: [`PerceptionLoop::step`], from a poll of the camera
//! channel to the published embedding (take the newest frame in place in shared memory,
//! skip what is malformed or too old, encode, publish, count).
//!
//! Nothing here allocates, locks or formats: skips are counted in atomics, timing samples
//! leave through a bounded queue that is only `try_send`-ed to.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use realtime::clock::{PollBackoff, monotonic_ns};
use realtime::process::{LoopReceivers, LoopShared};
use shm_schema::messages::{
    CameraFrame, EMBEDDING_MAX, ImageEmbedding, embedding_flags, pixel_format,
};
use shm_schema::prelude::*;

use crate::config::PerceptionConfig;
use crate::encoder::{Encoder, EncoderData, encode};
use crate::target_memory::{Sighting, TargetMemory};

/// The perception loop's timing metrics (ns), in the order of a sample.
pub const PERCEPTION_METRICS: [&str; 3] = [
    // The encoder's forward pass on one frame.
    "encode",
    // From the frame's publication (its capture on the stack's clock) to the embedding's.
    "frame_to_embedding",
    // Age of the frame when the loop took it.
    "frame_age",
];
/// One timing sample: a value per [`PERCEPTION_METRICS`] entry.
pub type Sample = [u64; PERCEPTION_METRICS.len()];

realtime::name_table! {
    /// Why a frame gave no embedding; one counter each.
    pub const SKIP_REASONS = [
        TOO_OLD => "frame too old",
        PIXEL_FORMAT => "unknown pixel format",
        SIZE => "image size is not the encoder's",
        DEPTH_NOT_FINITE => "depth not finite or negative",
        FEW_DEPTH => "too few valid depth pixels",
    ];
}

/// What the loop thread shares with the main thread: the skeleton's part (the stop flag,
/// the grants and sample queues) and perception's counters.
pub struct PerceptionLink {
    pub shared: LoopShared<{ PERCEPTION_METRICS.len() }>,
    /// Passes of the loop (each [`PerceptionLoop::step`]), for the heartbeat's liveness.
    pub passes: AtomicU64,
    /// Frames taken from the channel.
    pub frames: AtomicU64,
    /// Frames that never reached the loop (gaps in the camera's sequence numbers).
    pub missed_frames: AtomicU64,
    /// Embeddings published, and of them those flagged "target not visible" and those
    /// carrying the remembered target.
    pub embeddings: AtomicU64,
    pub not_visible: AtomicU64,
    pub remembered: AtomicU64,
    /// Whether an embedding went out within the silence time (the heartbeat's health).
    pub publishing: AtomicBool,
    /// Frames without an embedding, by [`SKIP_REASONS`] index.
    pub skipped: [AtomicU64; SKIP_REASONS.len()],
}

/// The main thread's ends of [`PerceptionLink`]'s queues.
pub type PerceptionReceivers = LoopReceivers<{ PERCEPTION_METRICS.len() }>;

impl PerceptionLink {
    pub fn new() -> (Self, PerceptionReceivers) {
        let (shared, receivers) = LoopShared::new(4096, 1);
        (
            Self {
                shared,
                passes: AtomicU64::new(0),
                frames: AtomicU64::new(0),
                missed_frames: AtomicU64::new(0),
                embeddings: AtomicU64::new(0),
                not_visible: AtomicU64::new(0),
                remembered: AtomicU64::new(0),
                publishing: AtomicBool::new(false),
                skipped: std::array::from_fn(|_| AtomicU64::new(0)),
            },
            receivers,
        )
    }

    /// Frames skipped so far, all reasons.
    pub fn skipped_total(&self) -> u64 {
        self.skipped.iter().map(|c| c.load(Ordering::Relaxed)).sum()
    }
}

/// The loop thread's channels.
pub struct PerceptionPorts {
    frames: Subscriber<ipc::Service, CameraFrame, ()>,
    embeddings: Publisher<ipc::Service, ImageEmbedding, ()>,
    /// Tells the vision planner an embedding was published (its plan starts from it).
    embedding_ready: Notifier<ipc::Service>,
}

impl PerceptionPorts {
    pub fn open(node: &Node<ipc::Service>, names: &StackNames) -> Result<Self, ChannelError> {
        Ok(Self {
            frames: subscriber::<CameraFrame>(node, names, Channel::CameraFrame)?,
            embeddings: publisher::<ImageEmbedding>(node, names, Channel::ImageEmbedding)?,
            embedding_ready: notifier(node, names, Signal::EmbeddingReady)?,
        })
    }
}

/// The encoder on its channels, with the state of the frame stream.
pub struct PerceptionLoop {
    encoder: Encoder,
    data: EncoderData,
    ports: PerceptionPorts,
    max_frame_age_ns: u64,
    silence_after_ns: u64,
    min_valid_depth_fraction: f64,
    memory: TargetMemory,
    /// Frame ages on the wall clock are not checked (a lockstep plant's frames come when
    /// its simulation gets there, not at their rate).
    lockstep: bool,
    /// The frames' publication times are another host's monotonic clock (see
    /// [`PerceptionLoop::with_foreign_clock`]).
    foreign_clock: bool,
    last_frame_seq: Option<u64>,
    /// When the newest frame that passed its checks was taken (0: none yet).
    last_valid_ns: u64,
    embedding: ImageEmbedding,
    backoff: PollBackoff,
    faults: TransferFaults,
}

impl PerceptionLoop {
    pub fn new(
        encoder: Encoder,
        ports: PerceptionPorts,
        config: &PerceptionConfig,
        lockstep: bool,
    ) -> Self {
        let data = EncoderData::new(&encoder);
        Self {
            data,
            ports,
            max_frame_age_ns: config.max_frame_age_ns(),
            silence_after_ns: config.silence_after_ns(),
            min_valid_depth_fraction: config.frames.min_valid_depth_fraction,
            memory: TargetMemory::new(
                config.frames.min_visibility as f32,
                config.remember_hidden_ns(),
            ),
            lockstep,
            foreign_clock: false,
            last_frame_seq: None,
            last_valid_ns: 0,
            embedding: ImageEmbedding {
                seq: 0,
                frame_seq: 0,
                frame_sim_time_ns: 0,
                frame_publish_time_ns: 0,
                publish_time_ns: 0,
                encode_ns: 0,
                encoder_hash: encoder.file_hash,
                flags: 0,
                len: 0,
                cube_position: [0.0; 3],
                values: [0.0; EMBEDDING_MAX],
            },
            encoder,
            backoff: PollBackoff::new(),
            faults: TransferFaults::new(TRANSFER_GIVE_UP_NS),
        }
    }

    /// The frames come from another host (over the Zenoh link), whose monotonic clock is
    /// not comparable with this one's: a frame's age is not judged here. The planner, on
    /// the camera's host, refuses embeddings whose frame is too old on that host's clock.
    pub fn with_foreign_clock(mut self) -> Self {
        self.foreign_clock = true;
        self
    }

    /// Embeddings published so far.
    pub fn published(&self) -> u64 {
        self.embedding.seq
    }

    /// The encoder's identity, as every embedding carries it.
    pub fn encoder_hash(&self) -> u64 {
        self.encoder.file_hash
    }

    /// One pass: takes the newest frame, in place in shared memory; if there is none,
    /// sleeps (20 us while a frame may be due, 200 us once the wait has gone on). A frame
    /// that is malformed or too old is counted by its reason and gives no embedding; a
    /// good one is encoded and its embedding published, `VALID` when the encoder sees the
    /// target or remembers it ([`TargetMemory`]), else "target not visible". With no good frame for the silence time nothing is
    /// published: the planner's staleness check and the controller's watchdog act.
    pub fn step(&mut self, link: &PerceptionLink) -> Result<(), TransferError> {
        link.passes.fetch_add(1, Ordering::Relaxed);
        let received = self
            .ports
            .frames
            .receive()
            .map_err(TransferError::receive(Channel::CameraFrame));
        let sample = self.faults.absorb(received).flatten();
        let taken = monotonic_ns();
        match sample {
            Some(sample) => {
                self.backoff.reset();
                self.take_frame(sample.payload(), taken, link);
            }
            None => {
                if self.last_valid_ns != 0
                    && taken.saturating_sub(self.last_valid_ns) > self.silence_after_ns
                {
                    link.publishing.store(false, Ordering::Relaxed);
                }
                self.backoff.pause();
            }
        }
        self.faults
            .close_cycle(monotonic_ns(), &link.shared.transfers)
    }

    fn take_frame(&mut self, frame: &CameraFrame, taken: u64, link: &PerceptionLink) {
        link.frames.fetch_add(1, Ordering::Relaxed);
        if let Some(last) = self.last_frame_seq
            && frame.seq > last + 1
        {
            link.missed_frames
                .fetch_add(frame.seq - last - 1, Ordering::Relaxed);
        }
        // A smaller sequence number is a restarted camera: counting starts again.
        self.last_frame_seq = Some(frame.seq);
        let age = taken.saturating_sub(frame.publish_time_ns);
        if let Err(reason) = self.check(frame, age) {
            link.skipped[reason].fetch_add(1, Ordering::Relaxed);
            return;
        }
        self.last_valid_ns = taken;
        let pixels = frame.pixels();
        let started = monotonic_ns();
        let mut decoded = encode(
            &self.encoder,
            &mut self.data,
            &frame.rgb[..3 * pixels],
            &frame.depth_m[..pixels],
        );
        let encoded = monotonic_ns();
        let sighting = self
            .memory
            .judge(frame.sim_time_ns, &mut decoded, &mut self.data.embedding);
        let e = &mut self.embedding;
        let len = self.data.embedding.len().min(EMBEDDING_MAX);
        e.values[..len].copy_from_slice(&self.data.embedding[..len]);
        e.len = len as u32;
        e.seq += 1;
        e.frame_seq = frame.seq;
        e.frame_sim_time_ns = frame.sim_time_ns;
        e.frame_publish_time_ns = frame.publish_time_ns;
        e.encode_ns = encoded - started;
        e.cube_position = decoded.position;
        e.flags = match sighting {
            Sighting::Seen => embedding_flags::VALID,
            Sighting::Remembered => {
                link.remembered.fetch_add(1, Ordering::Relaxed);
                embedding_flags::VALID | embedding_flags::REMEMBERED
            }
            Sighting::NotVisible => {
                link.not_visible.fetch_add(1, Ordering::Relaxed);
                embedding_flags::TARGET_NOT_VISIBLE
            }
        };
        e.publish_time_ns = monotonic_ns();
        self.faults.send_and_notify(
            &self.ports.embeddings,
            *e,
            Channel::ImageEmbedding,
            &self.ports.embedding_ready,
            Signal::EmbeddingReady,
        );
        link.embeddings.store(e.seq, Ordering::Relaxed);
        link.publishing.store(true, Ordering::Relaxed);
        let sample: Sample = [
            e.encode_ns,
            e.publish_time_ns.saturating_sub(frame.publish_time_ns),
            age.max(1),
        ];
        link.shared.sample(sample);
    }

    /// `Err(reason)` ([`SKIP_REASONS`] index) for a frame the encoder must not see.
    fn check(&self, frame: &CameraFrame, age_ns: u64) -> Result<(), usize> {
        if !self.lockstep && !self.foreign_clock && age_ns > self.max_frame_age_ns {
            return Err(TOO_OLD);
        }
        if frame.pixel_format != pixel_format::RGB8_DEPTH_F32 {
            return Err(PIXEL_FORMAT);
        }
        let meta = &self.encoder.meta;
        if frame.width as usize != meta.width || frame.height as usize != meta.height {
            return Err(SIZE);
        }
        let depth = &frame.depth_m[..frame.pixels()];
        let mut valid = 0usize;
        for &d in depth {
            if !d.is_finite() || d < 0.0 {
                return Err(DEPTH_NOT_FINITE);
            }
            valid += usize::from(d > 0.0);
        }
        if (valid as f64) < self.min_valid_depth_fraction * depth.len() as f64 {
            return Err(FEW_DEPTH);
        }
        Ok(())
    }
}
