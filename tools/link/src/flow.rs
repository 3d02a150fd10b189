//! What crosses the link, counted in this domain: a subscriber on every forwarded channel.
//!
//! Opening these channels is also what makes the link safe to start in either order: the
//! tunnel mirrors a remote service with its settings but without its attributes, so a
//! channel it created first would refuse the stack's processes (their schema-version
//! check). The link opens every forwarded channel through [`shm_schema::open_channel`]
//! before it starts the tunnel, and holds it.

use iceoryx2::node::Node;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::ipc;
use serde::Serialize;
use shm_schema::messages::{
    CameraFrame, ImageEmbedding, ObstacleDescription, Plan, PlanRefusal, RobotState,
    TargetMeasurement,
};
use shm_schema::raw::RawMessage;
use shm_schema::{Channel, ChannelError, StackNames, recording_subscriber};

/// Which way a forwarded channel's messages go, seen from this domain.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Direction {
    /// Published here, carried to the other domain.
    Out,
    /// Published in the other domain, arriving here through the tunnel.
    In,
}

/// Why a channel may not be forwarded.
#[derive(Debug, thiserror::Error)]
pub enum ForwardError {
    #[error("--{direction} '{leaf}': no such channel (the channels are {known})")]
    Unknown {
        direction: &'static str,
        leaf: String,
        known: String,
    },
    #[error(
        "--{direction} torque_command: the torque loop stays on the real-time host (the controller and the plant share a domain)"
    )]
    TorqueCommand { direction: &'static str },
    #[error(
        "--{direction} heartbeat: heartbeats stay in their domain (each domain's supervisor watches its own processes)"
    )]
    Heartbeat { direction: &'static str },
    #[error("'{leaf}' is given both --out and --in")]
    Twice { leaf: String },
}

/// The channels of `out` and `inbound` (channel names such as `robot_state`), checked.
pub fn forwarded(
    out: &[String],
    inbound: &[String],
) -> Result<Vec<(Channel, Direction)>, ForwardError> {
    let mut channels: Vec<(Channel, Direction)> = Vec::new();
    for (leaves, direction, flag) in [(out, Direction::Out, "out"), (inbound, Direction::In, "in")]
    {
        for leaf in leaves {
            let channel = Channel::ALL
                .into_iter()
                .find(|c| c.leaf() == leaf)
                .ok_or_else(|| ForwardError::Unknown {
                    direction: flag,
                    leaf: leaf.clone(),
                    known: Channel::ALL.map(|c| c.leaf()).join(", "),
                })?;
            match channel {
                Channel::TorqueCommand => {
                    return Err(ForwardError::TorqueCommand { direction: flag });
                }
                Channel::Heartbeat => return Err(ForwardError::Heartbeat { direction: flag }),
                _ => {}
            }
            if channels.iter().any(|(c, _)| *c == channel) {
                return Err(ForwardError::Twice { leaf: leaf.clone() });
            }
            channels.push((channel, direction));
        }
    }
    Ok(channels)
}

/// One channel's count.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelFlow {
    pub channel: &'static str,
    pub direction: Direction,
    pub received: u64,
    /// Messages the sequence numbers say were published but never seen here.
    pub missed: u64,
}

trait Watch {
    fn drain(&mut self);
    fn flow(&self) -> &ChannelFlow;
}

struct Watched<T: RawMessage> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    flow: ChannelFlow,
    last_seq: Option<u64>,
}

impl<T: RawMessage> Watch for Watched<T> {
    fn drain(&mut self) {
        // A receive error is a peer's restart tearing its segments down: over by the next poll.
        while let Ok(Some(sample)) = self.subscriber.receive() {
            let seq = sample.payload().seq();
            self.flow.received += 1;
            if let Some(last) = self.last_seq
                && seq > last + 1
            {
                self.flow.missed += seq - last - 1;
            }
            // A lower number is a restarted publisher counting anew.
            self.last_seq = Some(seq);
        }
    }

    fn flow(&self) -> &ChannelFlow {
        &self.flow
    }
}

fn watch<T: RawMessage>(
    node: &Node<ipc::Service>,
    names: &StackNames,
    direction: Direction,
) -> Result<Box<dyn Watch>, ChannelError> {
    Ok(Box::new(Watched::<T> {
        // A deep buffer: every message between two polls is counted.
        subscriber: recording_subscriber::<T>(node, names, T::CHANNEL)?,
        flow: ChannelFlow {
            channel: T::CHANNEL.leaf(),
            direction,
            received: 0,
            missed: 0,
        },
        last_seq: None,
    }))
}

/// The forwarded channels of one domain, opened and counted.
pub struct Flow {
    watched: Vec<Box<dyn Watch>>,
}

impl Flow {
    /// Opens (creating where needed) every channel of `channels` in this domain.
    pub fn open(
        node: &Node<ipc::Service>,
        names: &StackNames,
        channels: &[(Channel, Direction)],
    ) -> Result<Self, ChannelError> {
        let mut watched = Vec::new();
        for &(channel, direction) in channels {
            watched.push(match channel {
                Channel::RobotState => watch::<RobotState>(node, names, direction)?,
                Channel::Plan => watch::<Plan>(node, names, direction)?,
                Channel::PlanRefusal => watch::<PlanRefusal>(node, names, direction)?,
                Channel::Target => watch::<TargetMeasurement>(node, names, direction)?,
                Channel::Obstacles => watch::<ObstacleDescription>(node, names, direction)?,
                Channel::CameraFrame => watch::<CameraFrame>(node, names, direction)?,
                Channel::ImageEmbedding => watch::<ImageEmbedding>(node, names, direction)?,
                // Refused by `forwarded`.
                Channel::TorqueCommand | Channel::Heartbeat => continue,
            });
        }
        Ok(Self { watched })
    }

    /// Counts what arrived since the last poll.
    pub fn poll(&mut self) {
        for w in &mut self.watched {
            w.drain();
        }
    }

    pub fn channels(&self) -> Vec<ChannelFlow> {
        self.watched.iter().map(|w| w.flow().clone()).collect()
    }

    /// Messages that came in through the tunnel so far.
    pub fn inbound(&self) -> u64 {
        self.watched
            .iter()
            .map(|w| w.flow())
            .filter(|f| f.direction == Direction::In)
            .map(|f| f.received)
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn strings(s: &[&str]) -> Vec<String> {
        s.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn the_real_time_loop_and_heartbeats_are_never_forwarded() {
        let e = forwarded(&strings(&["robot_state", "torque_command"]), &[]).unwrap_err();
        assert!(e.to_string().contains("stays on the real-time host"), "{e}");
        let e = forwarded(&[], &strings(&["heartbeat"])).unwrap_err();
        assert!(e.to_string().contains("stay in their domain"), "{e}");
        let e = forwarded(&strings(&["robot_stat"]), &[]).unwrap_err();
        assert!(
            e.to_string().contains("'robot_stat': no such channel"),
            "{e}"
        );
        let e = forwarded(&strings(&["plan"]), &strings(&["plan"])).unwrap_err();
        assert!(e.to_string().contains("both --out and --in"), "{e}");
        let ok = forwarded(&strings(&["robot_state", "target"]), &strings(&["plan"])).unwrap();
        assert_eq!(
            ok,
            vec![
                (Channel::RobotState, Direction::Out),
                (Channel::Target, Direction::Out),
                (Channel::Plan, Direction::In)
            ]
        );
    }
}
