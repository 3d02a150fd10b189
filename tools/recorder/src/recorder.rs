//! [`Recorder`]: every channel of a stack into a [`Recording`], as the stack's own messages
//! (for replay) and as Foxglove's types (for viewing), one poll at a time.
//!
//! It subscribes with recording subscribers (a buffer of about a second of each channel,
//! `Channel::record_buffer`), so a poll takes every message published since the last one;
//! when it falls further behind, the oldest are overwritten (the publishers never wait for
//! it) and the sequence gaps are counted as missed. It publishes nothing on the stack's
//! channels.

use std::path::Path;

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use robot_model::Model;
use serde::Serialize;
use shm_schema::messages::{
    CameraFrame, Heartbeat, ImageEmbedding, ObstacleDescription, Plan, PlanRefusal, RobotState,
    TargetMeasurement, TorqueCommand,
};
use shm_schema::{Channel, ChannelError, StackNames, open_channel};

use crate::recording::{ChannelId, Recording, RecordingError};
use crate::views::{self, Views, topic};
use shm_schema::raw::RawMessage;

/// The topic of a stack channel's own messages, e.g. `/vocam/robot_state`.
pub fn raw_topic(channel: Channel) -> String {
    format!("/vocam/{}", channel.leaf())
}

#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error(transparent)]
    Channel(#[from] ChannelError),
    #[error(transparent)]
    Recording(#[from] RecordingError),
}

/// What the recorder saw of one channel.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TapCount {
    pub channel: &'static str,
    pub received: u64,
    /// Messages the sequence numbers say were published but never reached the recorder.
    pub missed: u64,
    pub receive_errors: u64,
    /// The most messages one poll found waiting: at the subscriber's buffer size
    /// (`buffer`), the buffer was full and the oldest were overwritten.
    pub largest_backlog: u64,
    pub buffer: u64,
    /// The first gap in the sequence numbers: the last number received before it and the
    /// first after.
    pub first_gap: Option<[u64; 2]>,
}

struct Tap<T: RawMessage> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    channel: ChannelId,
    count: TapCount,
    last_seq: Option<u64>,
}

impl<T: RawMessage> Tap<T> {
    fn open(
        node: &Node<ipc::Service>,
        names: &StackNames,
        recording: &mut Recording,
    ) -> Result<Self, RecorderError> {
        let subscriber = open_channel::<T>(node, names, T::CHANNEL)?.recording_subscriber()?;
        Ok(Self {
            subscriber,
            channel: recording.raw_channel::<T>(&raw_topic(T::CHANNEL))?,
            count: TapCount {
                channel: T::CHANNEL.leaf(),
                buffer: T::CHANNEL.record_buffer() as u64,
                ..TapCount::default()
            },
            last_seq: None,
        })
    }

    /// Records every waiting message, handing each to `view` after it is written.
    fn drain(
        &mut self,
        recording: &mut Recording,
        mut view: impl FnMut(&mut Recording, &T) -> Result<(), RecordingError>,
    ) -> Result<(), RecordingError> {
        let mut backlog = 0u64;
        loop {
            let sample = match self.subscriber.receive() {
                Ok(Some(sample)) => sample,
                Ok(None) => return Ok(()),
                // A peer's restart tears its segments down under us: over by the next poll.
                Err(_) => {
                    self.count.receive_errors += 1;
                    return Ok(());
                }
            };
            backlog += 1;
            self.count.largest_backlog = self.count.largest_backlog.max(backlog);
            let message = sample.payload();
            self.count.received += 1;
            // Heartbeats come from many processes, each counting its own.
            if T::CHANNEL != Channel::Heartbeat {
                let seq = message.seq();
                if let Some(last) = self.last_seq
                    && seq > last + 1
                {
                    self.count.missed += seq - last - 1;
                    self.count.first_gap.get_or_insert([last, seq]);
                }
                // A lower number is a restarted publisher counting anew.
                self.last_seq = Some(seq);
            }
            recording.write_raw(self.channel, message.publish_time_ns(), message)?;
            view(recording, message)?;
        }
    }
}

/// At most one view message per period of the source's publication time.
struct Decimate {
    period_ns: u64,
    next_ns: u64,
}

impl Decimate {
    fn new(rate_hz: f64) -> Self {
        Self {
            period_ns: (1e9 / rate_hz.max(1e-3)) as u64,
            next_ns: 0,
        }
    }

    fn due(&mut self, t_ns: u64) -> bool {
        // A restarted publisher's clock is the same monotonic clock: no reset needed.
        if t_ns < self.next_ns {
            return false;
        }
        self.next_ns = t_ns + self.period_ns;
        true
    }
}

struct ViewChannels {
    transforms: ChannelId,
    joint_states: ChannelId,
    target: ChannelId,
    obstacles: ChannelId,
    flange_path: ChannelId,
    rgb: ChannelId,
    depth: ChannelId,
}

/// Everything the recorder has, counted.
#[derive(Debug, Clone, Serialize)]
pub struct RecorderCounts {
    pub taps: Vec<TapCount>,
    pub polls: u64,
}

pub struct Recorder {
    recording: Recording,
    views: Views,
    view_channels: ViewChannels,
    states: Tap<RobotState>,
    commands: Tap<TorqueCommand>,
    plans: Tap<Plan>,
    refusals: Tap<PlanRefusal>,
    targets: Tap<TargetMeasurement>,
    obstacles: Tap<ObstacleDescription>,
    frames: Tap<CameraFrame>,
    embeddings: Tap<ImageEmbedding>,
    heartbeats: Tap<Heartbeat>,
    state_views: Decimate,
    plan_views: Decimate,
    target_views: Decimate,
    obstacle_views: Decimate,
    polls: u64,
}

impl Recorder {
    /// Subscribes to every channel of `names` into `recording`; the views (link frames,
    /// plan path, target, obstacles) at most `view_rate_hz` each, images at camera rate.
    pub fn new(
        node: &Node<ipc::Service>,
        names: &StackNames,
        model: Model,
        mut recording: Recording,
        view_rate_hz: f64,
    ) -> Result<Self, RecorderError> {
        use foxglove::messages::{
            FrameTransforms, JointStates, PoseInFrame, RawImage, SceneUpdate,
        };
        let view_channels = ViewChannels {
            transforms: recording.foxglove_channel::<FrameTransforms>(topic::TRANSFORMS)?,
            joint_states: recording.foxglove_channel::<JointStates>(topic::JOINT_STATES)?,
            target: recording.foxglove_channel::<PoseInFrame>(topic::TARGET)?,
            obstacles: recording.foxglove_channel::<SceneUpdate>(topic::OBSTACLES)?,
            flange_path: recording.foxglove_channel::<SceneUpdate>(topic::FLANGE_PATH)?,
            rgb: recording.foxglove_channel::<RawImage>(topic::RGB)?,
            depth: recording.foxglove_channel::<RawImage>(topic::DEPTH)?,
        };
        Ok(Self {
            states: Tap::open(node, names, &mut recording)?,
            commands: Tap::open(node, names, &mut recording)?,
            plans: Tap::open(node, names, &mut recording)?,
            refusals: Tap::open(node, names, &mut recording)?,
            targets: Tap::open(node, names, &mut recording)?,
            obstacles: Tap::open(node, names, &mut recording)?,
            frames: Tap::open(node, names, &mut recording)?,
            embeddings: Tap::open(node, names, &mut recording)?,
            heartbeats: Tap::open(node, names, &mut recording)?,
            recording,
            views: Views::new(model),
            view_channels,
            state_views: Decimate::new(view_rate_hz),
            plan_views: Decimate::new(view_rate_hz),
            target_views: Decimate::new(view_rate_hz),
            obstacle_views: Decimate::new(view_rate_hz),
            polls: 0,
        })
    }

    /// Records everything published since the last poll.
    pub fn poll(&mut self) -> Result<(), RecorderError> {
        self.polls += 1;
        let (views, vc) = (&mut self.views, &self.view_channels);
        let decimate = &mut self.state_views;
        self.states.drain(&mut self.recording, |rec, s| {
            if decimate.due(s.publish_time_ns) {
                let t = s.publish_time_ns;
                rec.write_foxglove(vc.joint_states, t, &views.joint_states(s))?;
                rec.write_foxglove(vc.transforms, t, &views.transforms(s))?;
            }
            Ok(())
        })?;
        self.commands.drain(&mut self.recording, |_, _| Ok(()))?;
        let decimate = &mut self.plan_views;
        self.plans.drain(&mut self.recording, |rec, p| {
            if decimate.due(p.publish_time_ns) {
                rec.write_foxglove(vc.flange_path, p.publish_time_ns, &views.flange_path(p))?;
            }
            Ok(())
        })?;
        self.refusals.drain(&mut self.recording, |_, _| Ok(()))?;
        let decimate = &mut self.target_views;
        self.targets.drain(&mut self.recording, |rec, t| {
            if decimate.due(t.publish_time_ns) {
                rec.write_foxglove(vc.target, t.publish_time_ns, &views::target_pose(t))?;
            }
            Ok(())
        })?;
        let decimate = &mut self.obstacle_views;
        self.obstacles.drain(&mut self.recording, |rec, o| {
            if decimate.due(o.publish_time_ns) {
                rec.write_foxglove(vc.obstacles, o.publish_time_ns, &views::obstacles(o))?;
            }
            Ok(())
        })?;
        self.frames.drain(&mut self.recording, |rec, f| {
            let (rgb, depth, camera) = views::camera(f);
            let t = f.publish_time_ns;
            rec.write_foxglove(vc.rgb, t, &rgb)?;
            rec.write_foxglove(vc.depth, t, &depth)?;
            rec.write_foxglove(
                vc.transforms,
                t,
                &foxglove::messages::FrameTransforms {
                    transforms: vec![camera],
                },
            )
        })?;
        self.embeddings.drain(&mut self.recording, |_, _| Ok(()))?;
        self.heartbeats.drain(&mut self.recording, |_, _| Ok(()))?;
        Ok(())
    }

    pub fn flush(&mut self) -> Result<(), RecorderError> {
        Ok(self.recording.flush()?)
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

    pub fn recording_path(&self) -> &Path {
        self.recording.partial()
    }

    /// Ends the recording (summary, index, final name).
    pub fn finish(
        self,
    ) -> Result<(std::path::PathBuf, Vec<crate::recording::ChannelCount>), RecorderError> {
        Ok(self.recording.finish()?)
    }
}
