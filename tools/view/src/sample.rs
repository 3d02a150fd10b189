//! What the page shows, sampled from the stack's channels at display rate: the arm's joint
//! angles, the target, the obstacles, the current plan's flange path, the flange's distance
//! to the target, the controller's state-to-command latency and the planner's compute
//! (for the scrolling plots), and each process's mode, heartbeat age and restarts.
//!
//! The states and commands are drained from recording subscribers (every message since the
//! last sample), so the controller's latency is each command's against the state it
//! answers, and its worst per sample is plotted; the rest is the latest value.

use std::collections::BTreeMap;

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use robot_model::{Data, Model, forward_kinematics};
use serde::Serialize;
use shm_schema::messages::{
    Heartbeat, JOINTS, ObstacleDescription, Plan, RobotState, TargetMeasurement, TorqueCommand,
    command_mode,
};
use shm_schema::{Channel, ChannelError, StackNames, recording_subscriber, subscriber};

/// One process as its heartbeats show it.
#[derive(Debug, Clone, Serialize)]
pub struct ProcessView {
    pub name: String,
    pub pid: u32,
    pub mode: &'static str,
    pub degraded: bool,
    /// Age of its last heartbeat when sampled (ms).
    pub heartbeat_age_ms: f64,
    /// Instances seen after the first (new pids).
    pub restarts: u32,
    pub loop_passes: u64,
}

/// One message to the page.
#[derive(Debug, Clone, Serialize)]
pub struct ViewState {
    /// Samples sent so far.
    pub sample: u64,
    pub joint_names: Vec<String>,
    /// The latest robot state's sequence number and joint positions (rad).
    pub state_seq: u64,
    pub q: [f64; JOINTS],
    pub sim_time_s: f64,
    pub flange: [f64; 3],
    pub target: Option<[f64; 3]>,
    /// Flange to target (m).
    pub distance_m: Option<f64>,
    /// Obstacles: centre and semi-axes (m).
    pub obstacles: Vec<([f64; 3], [f64; 3])>,
    /// The current plan's flange positions, knot by knot.
    pub plan_path: Vec<[f64; 3]>,
    /// The worst state-to-command latency of the controller since the last sample (us).
    pub controller_latency_us: Option<f64>,
    /// The latest plan's QPNet + QP time (us).
    pub planner_compute_us: Option<f64>,
    pub processes: Vec<ProcessView>,
}

type Sub<T> = Subscriber<ipc::Service, T, ()>;

struct Known {
    heartbeat: Heartbeat,
    pids: Vec<u32>,
}

pub struct Sampler {
    model: Model,
    data: Data,
    joint_names: Vec<String>,
    states: Sub<RobotState>,
    commands: Sub<TorqueCommand>,
    plans: Sub<Plan>,
    targets: Sub<TargetMeasurement>,
    obstacles: Sub<ObstacleDescription>,
    heartbeats: Sub<Heartbeat>,
    /// Publication times of recent states by sequence number (for the commands' latency).
    recent_states: BTreeMap<u64, u64>,
    state: Option<RobotState>,
    plan: Option<Plan>,
    target: Option<TargetMeasurement>,
    obstacle: Option<ObstacleDescription>,
    processes: BTreeMap<String, Known>,
    samples: u64,
}

fn mode_name(mode: u32) -> &'static str {
    match mode {
        command_mode::TRACK => "track",
        command_mode::HOLD => "hold",
        command_mode::STALE_STATE_HOLD => "stale-state hold",
        _ => "other",
    }
}

impl Sampler {
    pub fn new(
        node: &Node<ipc::Service>,
        names: &StackNames,
        model: Model,
    ) -> Result<Self, ChannelError> {
        Ok(Self {
            data: Data::new(&model),
            joint_names: model.joint_names().map(str::to_string).collect(),
            model,
            states: recording_subscriber(node, names, Channel::RobotState)?,
            commands: recording_subscriber(node, names, Channel::TorqueCommand)?,
            plans: subscriber(node, names, Channel::Plan)?,
            targets: subscriber(node, names, Channel::Target)?,
            obstacles: subscriber(node, names, Channel::Obstacles)?,
            heartbeats: recording_subscriber(node, names, Channel::Heartbeat)?,
            recent_states: BTreeMap::new(),
            state: None,
            plan: None,
            target: None,
            obstacle: None,
            processes: BTreeMap::new(),
            samples: 0,
        })
    }

    fn flange(&mut self, q: &[f64]) -> [f64; 3] {
        forward_kinematics(&self.model, &mut self.data, q);
        self.data
            .frame_pose(self.model.tip_frame())
            .translation
            .into()
    }

    /// Everything since the last sample; `now_ns` on the monotonic clock. Receive errors
    /// (a peer restarting) leave the last values as they were.
    pub fn sample(&mut self, now_ns: u64) -> ViewState {
        while let Ok(Some(s)) = self.states.receive() {
            let s = *s.payload();
            self.recent_states.insert(s.seq, s.publish_time_ns);
            self.state = Some(s);
        }
        let mut worst_latency: Option<f64> = None;
        while let Ok(Some(c)) = self.commands.receive() {
            let c = *c.payload();
            if let Some(&state_ns) = self.recent_states.get(&c.state_seq) {
                let us = c.publish_time_ns.saturating_sub(state_ns) as f64 * 1e-3;
                worst_latency = Some(worst_latency.map_or(us, |w| w.max(us)));
            }
        }
        // Keep the last second of states (a restarted plant counts from 0 again).
        if let Some(s) = self.state {
            self.recent_states
                .retain(|&seq, _| seq + 2000 >= s.seq && seq <= s.seq);
        }
        while let Ok(Some(p)) = self.plans.receive() {
            self.plan = Some(*p.payload());
        }
        while let Ok(Some(t)) = self.targets.receive() {
            self.target = Some(*t.payload());
        }
        while let Ok(Some(o)) = self.obstacles.receive() {
            self.obstacle = Some(*o.payload());
        }
        while let Ok(Some(b)) = self.heartbeats.receive() {
            let b = *b.payload();
            let name = String::from_utf8_lossy(&b.process)
                .trim_end_matches('\0')
                .to_string();
            let known = self.processes.entry(name).or_insert(Known {
                heartbeat: b,
                pids: Vec::new(),
            });
            if !known.pids.contains(&b.pid) {
                known.pids.push(b.pid);
            }
            known.heartbeat = b;
        }
        self.samples += 1;
        let q = self.state.map_or([0.0; JOINTS], |s| s.q);
        let flange = self.flange(&q);
        let target = self.target.map(|t| t.position);
        let distance_m = match (self.state, target) {
            (Some(_), Some(t)) => Some(
                (0..3)
                    .map(|i| (flange[i] - t[i]).powi(2))
                    .sum::<f64>()
                    .sqrt(),
            ),
            _ => None,
        };
        let plan_path = match self.plan {
            Some(p) => {
                let knots = (p.knots as usize).min(p.q.len());
                (0..knots).map(|k| self.flange(&p.q[k])).collect()
            }
            None => Vec::new(),
        };
        let obstacles = self.obstacle.map_or_else(Vec::new, |o| {
            (0..(o.count as usize).min(o.centers.len()))
                .map(|i| (o.centers[i], o.semi_axes[i]))
                .collect()
        });
        ViewState {
            sample: self.samples,
            joint_names: self.joint_names.clone(),
            state_seq: self.state.map_or(0, |s| s.seq),
            q,
            sim_time_s: self.state.map_or(0.0, |s| s.sim_time_ns as f64 * 1e-9),
            flange,
            target,
            distance_m,
            obstacles,
            plan_path,
            controller_latency_us: worst_latency,
            planner_compute_us: self.plan.map(|p| (p.network_ns + p.qp_ns) as f64 * 1e-3),
            processes: self
                .processes
                .iter()
                .map(|(name, k)| ProcessView {
                    name: name.clone(),
                    pid: k.heartbeat.pid,
                    mode: mode_name(k.heartbeat.mode),
                    degraded: k.heartbeat.flags & shm_schema::messages::heartbeat_flags::DEGRADED
                        != 0,
                    heartbeat_age_ms: now_ns.saturating_sub(k.heartbeat.publish_time_ns) as f64
                        * 1e-6,
                    restarts: k.pids.len().saturating_sub(1) as u32,
                    loop_passes: k.heartbeat.loop_passes,
                })
                .collect(),
        }
    }
}
