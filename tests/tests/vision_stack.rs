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
//! embeddings whatever the processes' speeds. The outage's length in simulated time is
//! not fixed: the lockstep runs on while perception restarts, for as long as its start
//! takes on the wall clock. The hold holds for any length; the final error does not (it is
//! the same for the same length, and over 3 cm for some lengths: see `REACH_BOUND_M`, and
//! the ignored `reach_error_over_outage_lengths`, which measures it over a range of them).

use std::time::{Duration, Instant};

use robot_model::Model;
use shm_schema::messages::{PlanRefusal, RobotState, TorqueCommand, command_mode};
use shm_schema::{Channel, StackNames, subscriber};
use vocam_tests::{
    StackProcess, TempDir, asset, distance, flange, stack_names, start_lockstep_controller,
    wait_for_heartbeats,
};

/// Bound on the reaching error from images (m): issue 30's target. The committed pair
/// (the camera in front of the table, 2026-12-24) ended 1.5-3.6 cm off as the outage's
/// length varied (the arm never comes to rest from images: it wanders 1-4 cm around the
/// cube at up to 0.07 rad/s, and how depends on where it resumed); over 3 cm for 4 of 46
/// lengths from 0.85 to 3.1 s after the first refusal, all between 0.9 and 1.45 s, where
/// this test's restarts land (it failed 3 times in 100 soak runs). Not reached for every
/// outage: a defect of the vision models' accuracy, not of this test (BENCHMARKS.md). The
/// pair before it, with the corner camera, ended 4.5 cm off.
const REACH_BOUND_M: f64 = 0.03;
const GOAL: [f64; 3] = [0.6, -0.25, 0.45];
/// Perception is killed at this simulated time (mid-reach) ...
const KILL_AT_S: f64 = 0.25;
/// ... and the arm must stand still this long after the first stale refusal (the last
/// plan's 0.25 s run out, and the controller's stop done), until perception restarts at
/// `RESTART_AFTER_S` (simulated, from the first stale refusal).
const STILL_AFTER_S: f64 = 0.8;
const RESTART_AFTER_S: f64 = 1.0;
const RUN_S: f64 = 30.0;
/// Names a vision network for the planner in place of `models/qpnet-vision.safetensors`.
const VISION_MODEL_ENV: &str = "VOCAM_TEST_VISION_MODEL";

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
    let reach = reach_with_an_outage(RESTART_AFTER_S);
    assert!(
        reach.final_error_m < REACH_BOUND_M,
        "final error {:.4} m from images (start {:.3} m), bound {REACH_BOUND_M} m\n{}",
        reach.final_error_m,
        reach.start_distance_m,
        reach.planner_log
    );
}

/// The final error over outages of 0.85-3.1 s (restarts after the first stale refusal, in
/// steps of 50 ms), each with the hold checked as in the test above; prints a table of the
/// errors and the states tracking resumed at, then checks the bound on each. About 8 min.
#[test]
#[ignore = "8 min; known to fail: 4 of 46 outage lengths ended 3.06-3.59 cm off (BENCHMARKS.md)"]
fn reach_error_over_outage_lengths() {
    let rows: Vec<(f64, Reach)> = (0..46)
        .map(|k| {
            let restart_after_s = 0.85 + 0.05 * k as f64;
            (restart_after_s, reach_with_an_outage(restart_after_s))
        })
        .collect();
    eprintln!(
        "| restart after (s) | tracking again from state | final error (cm) |\n|---:|---:|---:|"
    );
    for (restart_after_s, r) in &rows {
        eprintln!(
            "| {restart_after_s:.2} | {} | {:.2} |",
            r.resumed_at_state,
            r.final_error_m * 100.0
        );
    }
    let over: Vec<String> = rows
        .iter()
        .filter(|(_, r)| r.final_error_m >= REACH_BOUND_M)
        .map(|(restart_after_s, r)| format!("{restart_after_s:.2} s: {:.4} m", r.final_error_m))
        .collect();
    assert!(
        over.is_empty(),
        "{} of {} outage lengths ended beyond {REACH_BOUND_M} m: {over:?}",
        over.len(),
        rows.len()
    );
}

/// What one run with an outage achieved.
struct Reach {
    final_error_m: f64,
    start_distance_m: f64,
    /// The robot state (its `seq`: one per 1 ms plant step) the first torque command
    /// tracking a plan after the restart answered.
    resumed_at_state: u64,
    planner_log: String,
}

/// One lockstep run: perception killed mid-reach, restarted `restart_after_s` of simulated
/// time after the planner's first stale refusal; checks the hold and the planner's summary,
/// and returns where the arm ended.
fn reach_with_an_outage(restart_after_s: f64) -> Reach {
    assert!(
        restart_after_s > STILL_AFTER_S,
        "no hold to check before the restart"
    );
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
    let states = subscriber::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let refusals = subscriber::<PlanRefusal>(&node, &names, Channel::PlanRefusal).unwrap();
    let commands = subscriber::<TorqueCommand>(&node, &names, Channel::TorqueCommand).unwrap();
    let controller_dir = dir.path("controller");
    let mut controller = start_lockstep_controller(&names, "0.02", Some(&controller_dir));
    let planner_dir = dir.path("planner");
    let planner_dir_arg = planner_dir.to_str().unwrap();
    let mut planner_args = vec![
        "--lockstep",
        "--goal-source",
        "vision",
        "--rate-hz",
        "50",
        "--run-dir",
        planner_dir_arg,
    ];
    // A candidate vision network to measure in place of the committed one (the ignored
    // sweep below, run by hand: `VOCAM_TEST_VISION_MODEL=path cargo test ... -- --ignored`).
    let candidate = std::env::var(VISION_MODEL_ENV).ok();
    if let Some(model) = &candidate {
        planner_args.extend(["--model", model]);
    }
    let mut planner = StackProcess::start("planner", &names, &planner_args);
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
    let mut resumed_at_state = None::<u64>;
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
                if t < t0 + restart_after_s {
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
            if restarted.is_some() && resumed_at_state.is_none() && c.mode == command_mode::TRACK {
                resumed_at_state = Some(c.state_seq);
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
    let final_error_m = distance(flange(&model, &last.q), GOAL);
    let resumed_at_state = resumed_at_state.expect("tracking after the restart");
    eprintln!(
        "vision reach {GOAL:?}: start {start_distance:.3} m, final {final_error_m:.4} m (bound {REACH_BOUND_M} m); killed at {:.2} s, stale from {t0:.2} s, restarted {restart_after_s:.2} s later, tracking again from state {resumed_at_state}",
        killed_at.unwrap()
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
    Reach {
        final_error_m,
        start_distance_m: start_distance,
        resumed_at_state,
        planner_log,
    }
}
