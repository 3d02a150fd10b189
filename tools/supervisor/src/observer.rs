//! The run observer: what a supervised run achieved and whether it stayed within its
//! limits, seen from outside the processes (the supervisor polls it between its own
//! checks; it never touches a real-time path).
//!
//! It subscribes to the robot state, the target, the plans and the torque commands, and
//! keeps:
//! - the scenario outcome, per target shown (a new target is a jump of the cube by more
//!   than 2 cm; a restarted plant starts its scenario again, so its targets count anew):
//!   reached or not (flange within the tolerance while shown), time to reach, the final
//!   error when the next target appeared, and the smallest error; when the planner runs
//!   the pose task, the flange's orientation too (against the cube's turned by the
//!   planner's own pose offset, as the planner makes its goal), within its own tolerance
//!   at the same state;
//! - the flange's distance to the target over time (`tracking.csv`, 50 samples a second);
//! - limit checks: commands the plant refused (summed over plant instances), commands seen
//!   beyond the joints' effort limits, plans seen beyond the acceleration bounds, and the
//!   largest joint acceleration in the 0.2 s after each release of the plant's brakes (a
//!   jump at release would show there);
//! - violations, as the plant counts them at every step in each state's safety counters
//!   (so nothing is lost between polls; summed over plant instances): contact steps by
//!   kind, steps at a joint limit, steps above a velocity limit, each joint's largest
//!   acceleration; and the commands the controller clamped (its own running count).
//!
//! Times are seconds since the supervisor started (the clock of `events.log`). The
//! channels keep only their latest value, so the observer sees a sample of the states and
//! commands (its poll period), every plan at the planner's usual rates, and the plant's
//! own count of refused commands exactly.

use std::path::{Path, PathBuf};

use anyhow::Context;
use nalgebra::Matrix3;
use planner::goal::TaskKind;
use report::outcome::{Observation, TargetOutcome, TrackingSample};
use robot_model::{Data, Model, forward_kinematics, rotation_angle};
use shm_schema::messages::{
    JOINTS, Plan, RobotState, SafetyCounters, TargetMeasurement, TorqueCommand, contact, status,
};
use shm_schema::{Channel, StackNames, subscriber};

type Subscriber<T> = iceoryx2::port::subscriber::Subscriber<iceoryx2::service::ipc::Service, T, ()>;

/// A jump of the cube larger than this is a new target.
const NEW_TARGET_M: f64 = 0.02;
/// With orientations judged: a turn of the goal larger than this is a new target too.
const NEW_TARGET_RAD: f64 = 0.1;
/// Tracking samples per second in `tracking.csv`.
const TRACKING_PERIOD_S: f64 = 0.02;

/// How the pose task's orientation is judged: the planner's pose offset (the flange's
/// desired orientation is the cube's turned by it) and the tolerance.
#[derive(Debug, Clone, Copy)]
pub struct OrientationJudgement {
    pub pose_offset: Matrix3<f64>,
    pub tolerance_rad: f64,
}

pub struct Observer {
    model: Model,
    data: Data,
    effort: [f64; JOINTS],
    a_max: [f64; JOINTS],
    origin_ns: u64,
    states: Subscriber<RobotState>,
    targets: Subscriber<TargetMeasurement>,
    plans: Subscriber<Plan>,
    commands: Subscriber<TorqueCommand>,
    tracking_path: PathBuf,
    outcome_path: PathBuf,
    observation: Observation,
    tracking: Vec<TrackingSample>,
    target: Option<[f64; 3]>,
    orientation: Option<OrientationJudgement>,
    /// The flange's desired orientation for the current target (pose task).
    target_rotation: Option<Matrix3<f64>>,
    last_state: Option<RobotState>,
    rejected_this_plant: u64,
    /// The latest safety counters of the current plant instance, and the sum of earlier ones.
    safety_this_plant: SafetyCounters,
    safety_before: SafetyCounters,
    /// The latest command and the saturation count of earlier controller instances.
    last_command: Option<TorqueCommand>,
    saturated_before: u64,
    // The tracking samples' clock.
    next_sample_s: f64,
}

impl Observer {
    /// An observer of the stack `names` on `node`; times count from `origin_ns` (monotonic);
    /// its files go to `run_dir`.
    pub fn new(
        node: &iceoryx2::node::Node<iceoryx2::service::ipc::Service>,
        names: &StackNames,
        urdf: &Path,
        run_dir: &Path,
        origin_ns: u64,
        reach_tolerance_m: f64,
        orientation: Option<OrientationJudgement>,
    ) -> anyhow::Result<Self> {
        let model = Model::from_urdf_file(urdf)
            .with_context(|| format!("the observer's robot model {}", urdf.display()))?;
        let mut effort = [0.0; JOINTS];
        for (e, l) in effort.iter_mut().zip(&model.limits) {
            *e = l.effort;
        }
        Ok(Self {
            data: Data::new(&model),
            model,
            effort,
            a_max: trajectory_qp::qp::REFERENCE_A_MAX,
            origin_ns,
            states: subscriber::<RobotState>(node, names, Channel::RobotState)?,
            targets: subscriber::<TargetMeasurement>(node, names, Channel::Target)?,
            plans: subscriber::<Plan>(node, names, Channel::Plan)?,
            commands: subscriber::<TorqueCommand>(node, names, Channel::TorqueCommand)?,
            tracking_path: run_dir.join("tracking.csv"),
            outcome_path: run_dir.join("outcome.json"),
            observation: Observation {
                reach_tolerance_m,
                reach_tolerance_rad: orientation.map(|o| o.tolerance_rad),
                ..Default::default()
            },
            tracking: Vec::new(),
            target: None,
            orientation,
            target_rotation: None,
            last_state: None,
            rejected_this_plant: 0,
            safety_this_plant: SafetyCounters::default(),
            safety_before: SafetyCounters::default(),
            last_command: None,
            saturated_before: 0,
            next_sample_s: 0.0,
        })
    }

    fn seconds(&self, monotonic_ns: u64) -> f64 {
        monotonic_ns.saturating_sub(self.origin_ns) as f64 * 1e-9
    }

    /// Takes what arrived since the last poll.
    pub fn poll(&mut self) -> anyhow::Result<()> {
        while let Some(m) = self
            .targets
            .receive()
            .context("observer: receiving targets")?
        {
            let m = *m.payload();
            let g = m.position;
            if !g.iter().all(|x| x.is_finite()) {
                continue;
            }
            // The goal orientation as the planner makes it (none: not a rotation, skipped).
            let rotation = match self.orientation {
                None => None,
                Some(o) => {
                    match planner::input::goal_from(TaskKind::Pose, &m, None, &o.pose_offset) {
                        Ok(goal) => goal.orientation,
                        Err(_) => continue,
                    }
                }
            };
            let turned = match (rotation, self.target_rotation) {
                (Some(r), Some(previous)) => rotation_angle(&previous, &r) > NEW_TARGET_RAD,
                _ => false,
            };
            if turned || self.target.is_none_or(|t| distance(&t, &g) > NEW_TARGET_M) {
                let t = self.seconds(m.publish_time_ns);
                self.close_target(t);
                self.observation.targets.push(TargetOutcome {
                    index: self.observation.targets.len(),
                    position: g,
                    shown_at_s: t,
                    shown_s: 0.0,
                    reached: false,
                    time_to_reach_s: None,
                    final_error_m: None,
                    min_error_m: None,
                    final_rotation_rad: None,
                    min_rotation_rad: None,
                });
            }
            self.target = Some(g);
            self.target_rotation = rotation;
        }
        while let Some(s) = self
            .states
            .receive()
            .context("observer: receiving states")?
        {
            let s = *s.payload();
            self.state(&s);
        }
        while let Some(p) = self.plans.receive().context("observer: receiving plans")? {
            let p = p.payload();
            self.observation.plans_seen += 1;
            let knots = (p.knots as usize).min(p.a.len());
            let beyond = p.a[..knots.saturating_sub(1)]
                .iter()
                .any(|a| (0..JOINTS).any(|j| a[j].is_nan() || a[j].abs() > self.a_max[j] + 1e-9));
            self.observation.plans_beyond_bounds += u64::from(beyond);
        }
        while let Some(c) = self
            .commands
            .receive()
            .context("observer: receiving commands")?
        {
            let c = *c.payload();
            if let Some(last) = self.last_command
                && c.seq < last.seq
            {
                // A new controller instance: its count starts again.
                self.saturated_before += last.saturated_commands;
            }
            self.last_command = Some(c);
            self.observation.commands_seen += 1;
            let beyond = (0..JOINTS).any(|j| c.tau[j].is_nan() || c.tau[j].abs() > self.effort[j]);
            self.observation.commands_beyond_effort += u64::from(beyond);
        }
        Ok(())
    }

    fn state(&mut self, s: &RobotState) {
        let o = &mut self.observation;
        o.states_seen += 1;
        let previous = self.last_state.filter(|p| p.seq < s.seq);
        if previous.is_none() {
            // The first state, or a new plant instance (its count starts again).
            o.plant_instances += 1;
            o.rejected_commands += self.rejected_this_plant;
            self.rejected_this_plant = 0;
            self.safety_before = add(&self.safety_before, &self.safety_this_plant);
        }
        self.rejected_this_plant = self.rejected_this_plant.max(s.rejected_commands);
        // Brake releases and the arm's accelerations are the plant's own, counted at every
        // step (`SafetyCounters`); the states seen here are samples of them.
        self.safety_this_plant = s.safety;
        self.last_state = Some(*s);
        let Some(g) = self.target else {
            return;
        };
        if !s.q.iter().all(|x| x.is_finite()) {
            return;
        }
        forward_kinematics(&self.model, &mut self.data, &s.q);
        let pose = &self.data.frame_in_world[self.model.tip_frame().0];
        let p = pose.translation;
        let flange = [p.x, p.y, p.z];
        let d = distance(&flange, &g);
        let rotation = self
            .target_rotation
            .map(|r| rotation_angle(&r, &pose.rotation));
        let t = self.seconds(s.publish_time_ns);
        if let Some(current) = self.observation.targets.last_mut() {
            current.final_error_m = Some(d);
            current.min_error_m = Some(current.min_error_m.map_or(d, |m| m.min(d)));
            if let Some(r) = rotation {
                current.final_rotation_rad = Some(r);
                current.min_rotation_rad = Some(current.min_rotation_rad.map_or(r, |m| m.min(r)));
            }
            let oriented = match (rotation, self.observation.reach_tolerance_rad) {
                (Some(r), Some(tolerance)) => r < tolerance,
                (None, Some(_)) => false,
                _ => true,
            };
            if !current.reached && d < self.observation.reach_tolerance_m && oriented {
                current.reached = true;
                current.time_to_reach_s = Some((t - current.shown_at_s).max(0.0));
            }
        }
        if t >= self.next_sample_s {
            self.tracking.push(TrackingSample {
                t_s: t,
                target: g,
                flange,
                distance_m: d,
                brakes: s.status & status::BRAKES_ENGAGED != 0,
            });
            self.next_sample_s = t + TRACKING_PERIOD_S;
        }
    }

    fn close_target(&mut self, t: f64) {
        if let Some(last) = self.observation.targets.last_mut() {
            last.shown_s = (t - last.shown_at_s).max(0.0);
        }
    }

    /// Ends the observation at monotonic time `now_ns`, writes `outcome.json` and
    /// `tracking.csv`, and returns what was seen.
    pub fn finish(mut self, now_ns: u64) -> anyhow::Result<(Observation, Vec<TrackingSample>)> {
        let _ = self.poll();
        let t = self.seconds(now_ns);
        self.close_target(t);
        self.observation.rejected_commands += self.rejected_this_plant;
        let safety = add(&self.safety_before, &self.safety_this_plant);
        let o = &mut self.observation;
        o.contact_steps = contact::NAMES
            .iter()
            .zip(safety.contact_steps)
            .map(|(kind, n)| (kind.to_string(), n))
            .collect();
        o.joint_limit_steps = safety.joint_limit_steps;
        o.velocity_limit_steps = safety.velocity_limit_steps;
        o.plant_max_acceleration = safety.max_acceleration.to_vec();
        o.brake_releases = safety.brake_releases;
        o.release_max_acceleration = safety.release_max_acceleration.to_vec();
        o.release_watch_s = shm_schema::messages::RELEASE_WATCH_NS as f64 * 1e-9;
        o.release_steps_without_command = safety.release_steps_without_command;
        o.saturated_commands =
            self.saturated_before + self.last_command.map_or(0, |c| c.saturated_commands);
        realtime::report::write_json(&self.outcome_path, &self.observation)
            .with_context(|| format!("writing {}", self.outcome_path.display()))?;
        let mut csv = String::from(
            "t_s,target_x,target_y,target_z,flange_x,flange_y,flange_z,distance_m,brakes\n",
        );
        for s in &self.tracking {
            csv.push_str(&format!(
                "{:.3},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{}\n",
                s.t_s,
                s.target[0],
                s.target[1],
                s.target[2],
                s.flange[0],
                s.flange[1],
                s.flange[2],
                s.distance_m,
                u8::from(s.brakes)
            ));
        }
        realtime::report::write_atomically(&self.tracking_path, csv.as_bytes())
            .with_context(|| format!("writing {}", self.tracking_path.display()))?;
        Ok((self.observation, self.tracking))
    }
}

/// Two plant instances' counts together: steps add, maxima take the larger.
fn add(a: &SafetyCounters, b: &SafetyCounters) -> SafetyCounters {
    SafetyCounters {
        contact_steps: std::array::from_fn(|k| a.contact_steps[k] + b.contact_steps[k]),
        joint_limit_steps: a.joint_limit_steps + b.joint_limit_steps,
        velocity_limit_steps: a.velocity_limit_steps + b.velocity_limit_steps,
        max_acceleration: std::array::from_fn(|j| a.max_acceleration[j].max(b.max_acceleration[j])),
        brake_releases: a.brake_releases + b.brake_releases,
        release_max_acceleration: std::array::from_fn(|j| {
            a.release_max_acceleration[j].max(b.release_max_acceleration[j])
        }),
        release_steps_without_command: a.release_steps_without_command
            + b.release_steps_without_command,
    }
}

fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}
