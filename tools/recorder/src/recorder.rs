//! [`Recorder`]: the messages the taps received ([`Received`]) into a [`Recording`], as
//! the stack's own bytes (for replay) and as Foxglove's types (for viewing), the views
//! decimated to a rate.

use std::path::Path;

use robot_model::Model;
use shm_schema::Channel;
use shm_schema::messages::{
    CameraFrame, Heartbeat, ImageEmbedding, ObstacleDescription, Plan, PlanRefusal, RobotState,
    TargetMeasurement, TorqueCommand,
};
use shm_schema::raw::{RawError, RawMessage, zeroed};

use crate::recording::{ChannelCount, ChannelId, Recording, RecordingError};
use crate::taps::Received;
use crate::views::{self, Views, topic};

/// The topic of a stack channel's own messages, e.g. `/vocam/robot_state`.
pub fn raw_topic(channel: Channel) -> String {
    format!("/vocam/{}", channel.leaf())
}

#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// A message whose bytes do not read as its channel's type (a tap's bug, not input).
    #[error(transparent)]
    Decode(#[from] RawError),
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

/// The messages the views are made of, decoded into (a frame is too large to copy about).
struct Scratch {
    state: RobotState,
    plan: Plan,
    target: TargetMeasurement,
    obstacles: ObstacleDescription,
    frame: Box<CameraFrame>,
}

pub struct Recorder {
    recording: Recording,
    /// Each stack channel's raw channel in the file, in `Channel::ALL`'s order.
    raw_channels: [ChannelId; Channel::ALL.len()],
    views: Views,
    view_channels: ViewChannels,
    scratch: Scratch,
    state_views: Decimate,
    plan_views: Decimate,
    target_views: Decimate,
    obstacle_views: Decimate,
}

fn raw<T: RawMessage>(recording: &mut Recording) -> Result<ChannelId, RecordingError> {
    recording.raw_channel::<T>(&raw_topic(T::CHANNEL))
}

impl Recorder {
    /// A raw channel for each of the stack's channels in `recording`, and the views (link
    /// frames, plan path, target, obstacles) at most `view_rate_hz` each, images at camera
    /// rate.
    pub fn new(
        model: Model,
        mut recording: Recording,
        view_rate_hz: f64,
    ) -> Result<Self, RecorderError> {
        use foxglove::messages::{
            FrameTransforms, JointStates, PoseInFrame, RawImage, SceneUpdate,
        };
        let mut raw_channels = [None; Channel::ALL.len()];
        for channel in Channel::ALL {
            let id = match channel {
                Channel::RobotState => raw::<RobotState>(&mut recording)?,
                Channel::TorqueCommand => raw::<TorqueCommand>(&mut recording)?,
                Channel::Plan => raw::<Plan>(&mut recording)?,
                Channel::PlanRefusal => raw::<PlanRefusal>(&mut recording)?,
                Channel::Target => raw::<TargetMeasurement>(&mut recording)?,
                Channel::Obstacles => raw::<ObstacleDescription>(&mut recording)?,
                Channel::CameraFrame => raw::<CameraFrame>(&mut recording)?,
                Channel::ImageEmbedding => raw::<ImageEmbedding>(&mut recording)?,
                Channel::Heartbeat => raw::<Heartbeat>(&mut recording)?,
            };
            raw_channels[channel as usize] = Some(id);
        }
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
            recording,
            raw_channels: raw_channels.map(|id| id.expect("every channel was added")),
            views: Views::new(model),
            view_channels,
            scratch: Scratch {
                state: zeroed(),
                plan: zeroed(),
                target: zeroed(),
                obstacles: zeroed(),
                frame: CameraFrame::boxed(),
            },
            state_views: Decimate::new(view_rate_hz),
            plan_views: Decimate::new(view_rate_hz),
            target_views: Decimate::new(view_rate_hz),
            obstacle_views: Decimate::new(view_rate_hz),
        })
    }

    /// Writes one received message, and its views when they are due.
    pub fn write(&mut self, m: &Received) -> Result<(), RecorderError> {
        let t = m.publish_time_ns;
        let channel = self.raw_channels[m.channel as usize];
        self.recording.write_bytes(channel, t, t, &m.bytes)?;
        let (rec, vc, views, scratch) = (
            &mut self.recording,
            &self.view_channels,
            &mut self.views,
            &mut self.scratch,
        );
        let topic = || raw_topic(m.channel);
        match m.channel {
            Channel::RobotState if self.state_views.due(t) => {
                RobotState::decode_into(&m.bytes, &mut scratch.state, &topic())?;
                rec.write_foxglove(vc.joint_states, t, &views.joint_states(&scratch.state))?;
                rec.write_foxglove(vc.transforms, t, &views.transforms(&scratch.state))?;
            }
            Channel::Plan if self.plan_views.due(t) => {
                Plan::decode_into(&m.bytes, &mut scratch.plan, &topic())?;
                rec.write_foxglove(vc.flange_path, t, &views.flange_path(&scratch.plan))?;
            }
            Channel::Target if self.target_views.due(t) => {
                TargetMeasurement::decode_into(&m.bytes, &mut scratch.target, &topic())?;
                rec.write_foxglove(vc.target, t, &views::target_pose(&scratch.target))?;
            }
            Channel::Obstacles if self.obstacle_views.due(t) => {
                ObstacleDescription::decode_into(&m.bytes, &mut scratch.obstacles, &topic())?;
                rec.write_foxglove(vc.obstacles, t, &views::obstacles(&scratch.obstacles))?;
            }
            Channel::CameraFrame => {
                CameraFrame::decode_into(&m.bytes, &mut scratch.frame, &topic())?;
                let (rgb, depth, camera) = views::camera(&scratch.frame);
                rec.write_foxglove(vc.rgb, t, &rgb)?;
                rec.write_foxglove(vc.depth, t, &depth)?;
                rec.write_foxglove(
                    vc.transforms,
                    t,
                    &foxglove::messages::FrameTransforms {
                        transforms: vec![camera],
                    },
                )?;
            }
            _ => {}
        }
        Ok(())
    }

    pub fn flush(&mut self) -> Result<(), RecorderError> {
        Ok(self.recording.flush()?)
    }

    pub fn recording_path(&self) -> &Path {
        self.recording.partial()
    }

    /// Ends the recording (summary, index, final name).
    pub fn finish(self) -> Result<(std::path::PathBuf, Vec<ChannelCount>), RecorderError> {
        Ok(self.recording.finish()?)
    }
}
