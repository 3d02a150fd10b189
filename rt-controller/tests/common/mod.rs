//! A plant in the same process (lockstep by construction) and plans to track, shared by the
//! controller tests.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;
use plant_sim::plant::Plant;
use plant_sim::scenario::Scenario;
use plant_sim::scene::{SceneConfig, scene_model};
use rt_controller::config::ControllerConfig;
use rt_controller::controller::{Controller, ControllerEvent};
use shm_schema::messages::{JOINTS, PLAN_MAX_KNOTS, Plan, RobotState, TorqueCommand, source};

pub fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../assets")
        .join(name)
}

pub struct World {
    pub scene: SceneConfig,
    pub model: MjModel,
    pub robot: robot_model::Model,
    pub config: ControllerConfig,
}

pub fn world() -> World {
    let scene = SceneConfig::from_file(asset("scene.toml")).unwrap();
    World {
        model: scene_model(&asset("iiwa14.urdf"), &scene).unwrap(),
        robot: robot_model::Model::from_urdf_file(asset("iiwa14.urdf")).unwrap(),
        config: ControllerConfig::from_file(asset("controller.toml")).unwrap(),
        scene,
    }
}

impl World {
    pub fn plant(&self) -> Plant<'_> {
        Plant::new(
            &self.model,
            &self.scene.plant,
            Scenario::hold(&self.scene),
            &self.robot.limits,
        )
        .unwrap()
    }

    pub fn controller(&self) -> Controller {
        Controller::new(self.robot.clone(), self.config.clone())
    }
}

/// A plan from `state`: `knots` knots `dt` apart, accelerations `accel(t)` (t from the
/// state's time), integrated as the QP does (the exact motion under each constant acceleration).
pub fn plan_from(
    state: &RobotState,
    seq: u64,
    dt: f64,
    knots: usize,
    accel: impl Fn(f64) -> [f64; JOINTS],
) -> Plan {
    // A fixed array, not a Vec: the allocation test builds plans inside its counted cycles.
    let accelerations: [[f64; JOINTS]; PLAN_MAX_KNOTS - 1] =
        std::array::from_fn(|k| accel(k as f64 * dt));
    Plan::from_accelerations(
        seq,
        state,
        dt,
        &accelerations[..knots - 1],
        source::MOTION_CAPTURE,
    )
}

/// A smooth back-and-forth motion (0.5 Hz) of joints 1 (0.25 rad), 4 (0.1 rad) and 6
/// (0.2 rad) about the start posture, clear of the table, for plans to follow.
pub fn swing(t_since_start: f64) -> [f64; JOINTS] {
    let w = std::f64::consts::TAU / 2.0;
    let a = 0.25 * w * w * (w * t_since_start).cos();
    [a, 0.0, 0.0, -0.4 * a, 0.0, 0.8 * a, 0.0]
}

/// One lockstep cycle: the controller answers the plant's state, the plant steps.
pub fn cycle(
    controller: &mut Controller,
    plant: &mut Plant,
    plan: Option<&Plan>,
    events: &mut Vec<ControllerEvent>,
) -> Option<TorqueCommand> {
    let state = *plant.state();
    let command = controller
        .cycle(Some(&state), plan, 0, &mut |e| events.push(e))
        .copied();
    plant.step(command.as_ref(), &mut |_| {});
    command
}
