//! The vision stack in lockstep as separate processes: plant-sim (its camera rendering at
//! 30 Hz of simulated time, inline), perception, the planner with `goal_source = vision`
//! and the controller. The planner never reads the motion capture: the arm reaches the
//! cube from images only, to within 3 cm, as issue 30 asks (near the cube the arm hides it
//! from the camera; perception remembers the last sighting, and the planner's plausibility
//! check holds the last accepted goal against estimates under the table or jumped away).
//! Then
//! perception is killed mid-reach: no embedding is new, the planner refuses the stale ones
//! and the controller holds the arm short of the cube; perception restarted, the arm goes
//! on and reaches it.
//!
//! In lockstep the planner waits at each planning state for the embedding of the newest
//! frame (`PlanningLoop::with_camera_period`), so until the kill a run sees the same
//! embeddings whatever the processes' speeds; after it, what is checked holds for any
//! length of the outage.

use std::time::{Duration, Instant};

use robot_model::Model;
use shm_schema::messages::{PlanRefusal, RobotState, TorqueCommand, command_mode};
use shm_schema::{Channel, StackNames, open_channel};
use vocam_tests::{
    StackProcess, TempDir, asset, distance, flange, stack_names, wait_for_heartbeats,
};

/// Bound on the reaching error from images (m): issue 30's target. The committed pair
/// (the camera in front of the table, 2026-12-24) ended 1.79-2.18 cm off in 8 runs; the
/// outage's length, which depends on how fast perception restarts, makes the spread. The
/// pair before it, with the corner camera, ended 4.5 cm off.
const REACH_BOUND_M: f64 = 0.03;
const GOAL: [f64; 3] = [0.6, -0.25, 0.45];
/// Perception is killed at this simulated time (mid-reach) ...
const KILL_AT_S: f64 = 0.25;
/// ... and the arm must stand still this long after the first stale refusal (the last
/// plan's 0.25 s run out, and the controller's stop done), until perception restarts at
/// `RESTART_AFTER_S`.
const STILL_AFTER_S: f64 = 0.8;
const RESTART_AFTER_S: f64 = 1.0;
const RUN_S: f64 = 30.0;

fn start_perception(names: &StackNames, dir: &TempDir, instance: &str) -> StackProcess {
    let run_dir = dir.path(instance);
    StackProcess::start(
        "perception",
        names,
        &[
            "--lockstep",
            "--priority",
            "0",
            "--run-dir",
            run_dir.to_str().unwrap(),
        ],
    )
}

#[test]
fn the_arm_reaches_the_cube_from_images_and_holds_while_perception_is_down() {
    let model = Model::from_urdf_file(asset("iiwa14.urdf")).unwrap();
    let names = stack_names("vision");
    let dir = TempDir::new("vision-stack");
    let scenario_path = dir.path("scenario.toml");
    std::fs::write(
        &scenario_path,
        format!(
            "duration_s = {RUN_S}\nseed = 1\ninterpolation = \"step\"\n[[target]]\nt = 0.0\nposition = {GOAL:?}\n"
        ),
    )
    .unwrap();
    let node = names.node().unwrap();
    let states = open_channel::<RobotState>(&node, &names, Channel::RobotState)
        .unwrap()
        .subscriber()
        .unwrap();
    let refusals = open_channel::<PlanRefusal>(&node, &names, Channel::PlanRefusal)
        .unwrap()
        .subscriber()
        .unwrap();
    let commands = open_channel::<TorqueCommand>(&node, &names, Channel::TorqueCommand)
        .unwrap()
        .subscriber()
        .unwrap();
    let controller_dir = dir.path("controller");
    let mut controller = StackProcess::start(
        "rt-controller",
        &names,
        &[
            "--lockstep",
            "--lockstep-plan-period-s",
            "0.02",
            "--run-dir",
            controller_dir.to_str().unwrap(),
        ],
    );
    let planner_dir = dir.path("planner");
    let mut planner = StackProcess::start(
        "planner",
        &names,
        &[
            "--lockstep",
            "--goal-source",
            "vision",
            "--rate-hz",
            "50",
            "--run-dir",
            planner_dir.to_str().unwrap(),
        ],
    );
    let mut perception = start_perception(&names, &dir, "perception");
    wait_for_heartbeats(&names, &["rt-controller", "planner", "perception"]);
    let mut plant = StackProcess::start(
        "plant-sim",
        &names,
        &[
            "--lockstep",
            "--scenario",
            scenario_path.to_str().unwrap(),
            "--max-steps",
            &((RUN_S * 1000.0) as u64).to_string(),
        ],
    );
    let stale = planner::planning_loop::SKIP_REASONS
        .iter()
        .position(|r| *r == "goal measurement too old")
        .unwrap() as u32;
    let start_distance = distance(
        flange(&model, &plant_sim::scenario::DEFAULT_INITIAL_Q),
        GOAL,
    );
    let give_up = Instant::now() + Duration::from_secs(300);
    let (mut last, mut killed_at, mut restarted) = (None::<RobotState>, None, None::<StackProcess>);
    // From the first stale refusal: the states and commands of the hold.
    let mut first_stale_s = None::<f64>;
    let (mut hold_states, mut hold_modes) = (Vec::new(), Vec::new());
    while !plant.exited() {
        assert!(Instant::now() < give_up, "the lockstep run did not finish");
        while let Some(s) = states.receive().unwrap() {
            let s = *s.payload();
            let t = s.sim_time_ns as f64 * 1e-9;
            if killed_at.is_none() && t >= KILL_AT_S {
                let d = distance(flange(&model, &s.q), GOAL);
                assert!(
                    d > 0.1,
                    "the arm is {d:.3} m from the cube at the kill: not mid-reach"
                );
                perception.child.kill().unwrap();
                perception.child.wait().unwrap();
                killed_at = Some(t);
            }
            if let Some(t0) = first_stale_s
                && restarted.is_none()
            {
                if t < t0 + RESTART_AFTER_S {
                    hold_states.push(s);
                } else {
                    restarted = Some(start_perception(&names, &dir, "perception.restart1"));
                }
            }
            last = Some(s);
        }
        while let Some(r) = refusals.receive().unwrap() {
            if r.reason == stale && killed_at.is_some() && first_stale_s.is_none() {
                first_stale_s = Some(r.state_sim_time_ns as f64 * 1e-9);
            }
        }
        while let Some(c) = commands.receive().unwrap() {
            if first_stale_s.is_some() && restarted.is_none() {
                hold_modes.push(c.mode);
            }
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    plant.finish();
    let mut perception = restarted.expect("perception was restarted before the run's end");
    perception.terminate();
    perception.finish();
    planner.terminate();
    let planner_log = planner.finish();
    controller.terminate();
    controller.finish();

    // The hold: after the plans stopped (the last plan's horizon run out, 0.25 s), the arm
    // stood still, short of the cube, and the controller said it held.
    let t0 = first_stale_s.expect("stale embeddings were refused after the kill");
    let held: Vec<&RobotState> = hold_states
        .iter()
        .filter(|s| s.sim_time_ns as f64 * 1e-9 >= t0 + STILL_AFTER_S)
        .collect();
    assert!(!held.is_empty(), "states of the hold seen");
    for s in &held {
        let speed = s.v.iter().map(|v| v.abs()).fold(0.0, f64::max);
        assert!(
            speed < 0.05,
            "joint speed {speed} rad/s during the hold at {s:?}"
        );
        let d = distance(flange(&model, &s.q), GOAL);
        assert!(
            d > 0.05,
            "the arm reached the cube ({d:.3} m) with perception down"
        );
    }
    assert!(
        hold_modes.contains(&command_mode::HOLD),
        "the controller never held: modes {hold_modes:?}"
    );
    // Restarted, perception's embeddings took the arm on to the cube.
    let last = last.unwrap();
    let live = distance(flange(&model, &last.q), GOAL);
    eprintln!(
        "vision reach {GOAL:?}: start {start_distance:.3} m, final {live:.4} m (bound {REACH_BOUND_M} m); killed at {:.2} s, stale from {t0:.2} s",
        killed_at.unwrap()
    );
    assert!(
        live < REACH_BOUND_M,
        "final error {live:.4} m from images (start {start_distance:.3} m), bound {REACH_BOUND_M} m\n{planner_log}"
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(planner_dir.join("planner-summary.json")).unwrap(),
    )
    .unwrap();
    assert!(summary["plans"].as_u64().unwrap() >= 20, "{summary}");
    // Until the kill, every plan waited for its frame's embedding: at most the one wait at
    // the kill timed out.
    assert!(
        summary["embedding_waits_timed_out"].as_u64().unwrap() <= 1,
        "{summary}"
    );
}
