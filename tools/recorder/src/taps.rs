//! [`Taps`]: a recording subscriber on every channel of a stack, drained into [`Received`]
//! messages (the stack's own bytes) for the writer, with what was missed counted.
//!
//! The recorder's process drains on a thread of its own: the taps only copy bytes out of
//! shared memory, so they keep up while the writer (views, MCAP, flushes to disk) is
//! delayed. A tap's buffer is about a second of its channel (`Channel::record_buffer`);
//! when it is not drained for longer, the oldest messages are overwritten (the publishers
//! never wait for the recorder) and the sequence gaps are counted as missed. The taps take
//! turns of at most [`TURN`] messages each: a channel that streams in as fast as the taps
//! drain it (a lockstep stack runs flat out, and the recorder runs at normal priority)
//! would otherwise keep one poll on it while the channels after it overflow. It publishes
//! nothing on the stack's channels.

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use serde::Serialize;
use shm_schema::messages::{
    CameraFrame, Heartbeat, ImageEmbedding, ObstacleDescription, Plan, PlanRefusal, RobotState,
    TargetMeasurement, TorqueCommand,
};
use shm_schema::raw::RawMessage;
use shm_schema::{Channel, ChannelError, StackNames, recording_subscriber};

/// One message as a tap took it: its channel, publication time and recorded bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    pub channel: Channel,
    pub seq: u64,
    pub publish_time_ns: u64,
    pub bytes: Vec<u8>,
}

/// What the recorder saw of one channel.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TapCount {
    pub channel: &'static str,
    pub received: u64,
    /// Messages the sequence numbers say were published but never reached the recorder.
    pub missed: u64,
    /// Messages received but not recorded: the writer's queue was full.
    pub dropped: u64,
    pub receive_errors: u64,
    /// The most messages one poll took (over its turns): at the subscriber's buffer size
    /// (`buffer`) or more, the buffer was full and the oldest were overwritten.
    pub largest_backlog: u64,
    pub buffer: u64,
    /// The first gap in the sequence numbers: the last number received before it and the
    /// first after.
    pub first_gap: Option<[u64; 2]>,
}

/// Everything the taps have, counted.
#[derive(Debug, Clone, Serialize)]
pub struct RecorderCounts {
    pub taps: Vec<TapCount>,
    pub polls: u64,
}

impl RecorderCounts {
    pub fn tap(&self, channel: Channel) -> Option<&TapCount> {
        self.taps.iter().find(|t| t.channel == channel.leaf())
    }

    /// Messages received, and those missed or dropped, over all channels.
    pub fn totals(&self) -> (u64, u64) {
        let received = self.taps.iter().map(|t| t.received).sum();
        let lost = self.taps.iter().map(|t| t.missed + t.dropped).sum();
        (received, lost)
    }
}

/// The most messages one tap hands over before the next tap's turn.
pub const TURN: usize = 64;
/// The most turns of every tap in one poll, before it returns to beat and check for the
/// stop (a second of the fastest channels in lockstep, many times more than in real time).
const TURNS_PER_POLL: usize = 64;

struct Tap<T: RawMessage> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    count: TapCount,
    last_seq: Option<u64>,
    /// Messages taken in the current poll (over its turns).
    this_poll: u64,
}

impl<T: RawMessage> Tap<T> {
    fn open(node: &Node<ipc::Service>, names: &StackNames) -> Result<Self, ChannelError> {
        let subscriber = recording_subscriber::<T>(node, names, T::CHANNEL)?;
        Ok(Self {
            subscriber,
            count: TapCount {
                channel: T::CHANNEL.leaf(),
                buffer: T::CHANNEL.record_buffer() as u64,
                ..TapCount::default()
            },
            last_seq: None,
            this_poll: 0,
        })
    }

    /// One turn: hands up to [`TURN`] waiting messages to `keep` (false: no room, counted
    /// as dropped). Whether it took a whole turn (more may be waiting).
    fn take_turn(&mut self, keep: &mut dyn FnMut(Received) -> bool) -> bool {
        for _ in 0..TURN {
            let sample = match self.subscriber.receive() {
                Ok(Some(sample)) => sample,
                Ok(None) => return false,
                // A peer's restart tears its segments down under us: over by the next poll.
                Err(_) => {
                    self.count.receive_errors += 1;
                    return false;
                }
            };
            self.this_poll += 1;
            self.count.largest_backlog = self.count.largest_backlog.max(self.this_poll);
            let message = sample.payload();
            self.count.received += 1;
            let seq = message.seq();
            // Heartbeats come from many processes, each counting its own.
            if T::CHANNEL != Channel::Heartbeat {
                if let Some(last) = self.last_seq
                    && seq > last + 1
                {
                    self.count.missed += seq - last - 1;
                    self.count.first_gap.get_or_insert([last, seq]);
                }
                // A lower number is a restarted publisher counting anew.
                self.last_seq = Some(seq);
            }
            let mut bytes = Vec::with_capacity(T::recorded_size());
            message.encode(&mut bytes);
            let received = Received {
                channel: T::CHANNEL,
                seq,
                publish_time_ns: message.publish_time_ns(),
                bytes,
            };
            if !keep(received) {
                self.count.dropped += 1;
            }
        }
        true
    }
}

/// A tap, whatever its message type.
trait AnyTap {
    fn start_poll(&mut self);
    fn take_turn(&mut self, keep: &mut dyn FnMut(Received) -> bool) -> bool;
}

impl<T: RawMessage> AnyTap for Tap<T> {
    fn start_poll(&mut self) {
        self.this_poll = 0;
    }

    fn take_turn(&mut self, keep: &mut dyn FnMut(Received) -> bool) -> bool {
        Tap::take_turn(self, keep)
    }
}

/// A recording subscriber on each of the stack's channels.
pub struct Taps {
    states: Tap<RobotState>,
    commands: Tap<TorqueCommand>,
    plans: Tap<Plan>,
    refusals: Tap<PlanRefusal>,
    targets: Tap<TargetMeasurement>,
    obstacles: Tap<ObstacleDescription>,
    frames: Tap<CameraFrame>,
    embeddings: Tap<ImageEmbedding>,
    heartbeats: Tap<Heartbeat>,
    polls: u64,
}

impl Taps {
    /// Subscribes to every channel of `names`; from here on nothing published is lost
    /// without being counted.
    pub fn open(node: &Node<ipc::Service>, names: &StackNames) -> Result<Self, ChannelError> {
        Ok(Self {
            states: Tap::open(node, names)?,
            commands: Tap::open(node, names)?,
            plans: Tap::open(node, names)?,
            refusals: Tap::open(node, names)?,
            targets: Tap::open(node, names)?,
            obstacles: Tap::open(node, names)?,
            frames: Tap::open(node, names)?,
            embeddings: Tap::open(node, names)?,
            heartbeats: Tap::open(node, names)?,
            polls: 0,
        })
    }

    /// Hands what was published since the last poll to `keep`, the channels taking turns
    /// (`keep` returns false when it has no room: the message is counted as dropped).
    /// Whether every channel was drained; false after [`TURNS_PER_POLL`] turns with
    /// messages still coming (poll again at once).
    pub fn poll(&mut self, keep: &mut dyn FnMut(Received) -> bool) -> bool {
        self.polls += 1;
        self.for_each_tap(&mut |tap| tap.start_poll());
        for _ in 0..TURNS_PER_POLL {
            let mut more = false;
            self.for_each_tap(&mut |tap| more |= tap.take_turn(keep));
            if !more {
                return true;
            }
        }
        false
    }

    fn for_each_tap(&mut self, f: &mut dyn FnMut(&mut dyn AnyTap)) {
        f(&mut self.states);
        f(&mut self.commands);
        f(&mut self.plans);
        f(&mut self.refusals);
        f(&mut self.targets);
        f(&mut self.obstacles);
        f(&mut self.frames);
        f(&mut self.embeddings);
        f(&mut self.heartbeats);
    }

    pub fn counts(&self) -> RecorderCounts {
        RecorderCounts {
            taps: vec![
                self.states.count.clone(),
                self.commands.count.clone(),
                self.plans.count.clone(),
                self.refusals.count.clone(),
                self.targets.count.clone(),
                self.obstacles.count.clone(),
                self.frames.count.clone(),
                self.embeddings.count.clone(),
                self.heartbeats.count.clone(),
            ],
            polls: self.polls,
        }
    }
}
