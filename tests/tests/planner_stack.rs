//! The planner with plant-sim and rt-controller, all in lockstep as separate processes: the
//! arm reaches a motion-capture target within the error the same network reaches offline
//! (its QPNet + QP rolled out on the QP's own dynamics from the same start), every plan
//! respects the acceleration limits, a moving target is followed, a goal outside the
//! workspace is refused, counted and survived, and the committed obstacle and pose
//! scenarios (the planner of each one's task, at the stack's 50 Hz) reach every target
//! without a contact.
//!
//! The planner runs at 4 Hz of simulated time, so that each plan starts where the previous
//! one ends (a horizon of 5 x 0.05 s), as in the offline rollout. The controller waits at
//! each planning state for its plan, so a run is deterministic: the same states and plans
//! whatever the machine's load (tested).

use std::time::{Duration, Instant};

use planner::config::PlannerConfig;
use planner::goal::Goal;
use planner::qpnet::QpNet;
use planner::safety::{SafeQp, SafetySettings};
use robot_model::Model;
use shm_schema::messages::{Plan, PlanRefusal, RobotState, TorqueCommand};
use shm_schema::{Channel, recording_subscriber};
use trajectory_qp::qp::QpSpec;
use vocam_tests::{
    StackProcess, TempDir, asset, distance, flange, repo, stack_names, start_lockstep_controller,
    start_lockstep_plant, two_targets, wait_for_heartbeats,
};

const MODEL: &str = "models/qpnet-reach.safetensors";
/// Plans per simulated second: one per plan horizon.
const RATE_HZ: &str = "4";
const PLAN_PERIOD_S: &str = "0.25";

fn robot() -> Model {
    Model::from_urdf_file(asset("iiwa14.urdf")).unwrap()
}

/// The offline rollout (as `vocam eval-offline` does it): `plans` QPNet + QP plans, each
/// from the last knot of the one before; returns the final flange error.
fn offline_error(model: &Model, q0: &[f64], v0: &[f64], goal: [f64; 3], plans: usize) -> f64 {
    let spec = PlannerConfig::from_file(repo().join("assets/planner.toml"))
        .unwrap()
        .qp_spec(model)
        .unwrap();
    let mut net = QpNet::load(&repo().join(MODEL), &spec, "reach").unwrap();
    let surfaces = planner::surfaces::SupportSurfaces::from_scene_file(
        &repo().join("assets/scene.toml"),
        0.08,
    )
    .unwrap();
    let mut qp = SafeQp::new(model, spec.clone(), surfaces, SafetySettings::default()).unwrap();
    let (mut q, mut v) = (q0.to_vec(), v0.to_vec());
    let mut input = vec![0.0; net.meta.input_width];
    let mut output = vec![0.0; net.meta.output_width];
    for _ in 0..plans {
        Goal::reach(goal).write_input(&q, &v, &mut input);
        net.predict(&input, &mut output);
        let (w, x_nom) = output.split_at(spec.vars());
        let x = qp.solve(model, &q, &v, w, x_nom, &[]).unwrap().x.clone();
        let (qi, vi) = (spec.q(spec.steps, 0), spec.v(spec.steps, 0));
        q.copy_from_slice(&x[qi..qi + 7]);
        v.copy_from_slice(&x[vi..vi + 7]);
    }
    distance(flange(model, &q), goal)
}

/// What one lockstep run saw.
struct Run {
    states: Vec<RobotState>,
    plans: Vec<Plan>,
    refusals: Vec<PlanRefusal>,
    /// The controller's commands the observer caught (latest value wins).
    commands: Vec<TorqueCommand>,
    summary: serde_json::Value,
    planner_log: String,
    /// The plant's `--stats-out` and the controller's summary.
    plant_stats: serde_json::Value,
    controller_summary: serde_json::Value,
}

/// Runs the three processes in lockstep on `scenario` for `steps` plant steps, the planner
/// with the reaching network at 4 Hz.
fn run_stack(tag: &str, scenario: &str, steps: u64) -> Run {
    run_planner_stack(
        tag,
        scenario,
        steps,
        &["--rate-hz", RATE_HZ, "--model", MODEL],
        PLAN_PERIOD_S,
    )
}

/// Runs the three processes in lockstep on `scenario` for `steps` plant steps, the planner
/// with `planner_args` at a rate of one plan every `plan_period_s` of simulated time.
fn run_planner_stack(
    tag: &str,
    scenario: &str,
    steps: u64,
    planner_args: &[&str],
    plan_period_s: &str,
) -> Run {
    let names = stack_names(tag);
    let dir = TempDir::new(&format!("planner-{tag}"));
    let scenario_path = dir.path("scenario.toml");
    std::fs::write(&scenario_path, scenario).unwrap();
    let node = names.node().unwrap();
    let states = recording_subscriber::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let refusal_sub =
        recording_subscriber::<PlanRefusal>(&node, &names, Channel::PlanRefusal).unwrap();
    let command_sub =
        recording_subscriber::<TorqueCommand>(&node, &names, Channel::TorqueCommand).unwrap();
    // Recording subscribers (every message up to the channel's record buffer between two
    // drains): with a latest-value buffer a lockstep run at full speed overwrote plans
    // between the drains, and the repeatability test compared 4 of 13.
    let plan_sub = recording_subscriber::<Plan>(&node, &names, Channel::Plan).unwrap();
    let controller_dir = dir.path("controller");
    let mut controller = start_lockstep_controller(&names, plan_period_s, Some(&controller_dir));
    let run_dir = dir.path("planner");
    let mut args = vec!["--lockstep", "--run-dir", run_dir.to_str().unwrap()];
    args.extend(planner_args);
    let mut planner = StackProcess::start("planner", &names, &args);
    wait_for_heartbeats(&names, &["rt-controller", "planner"]);
    let steps_arg = steps.to_string();
    let plant_stats = dir.path("plant-stats.json");
    let mut plant = start_lockstep_plant(
        &names,
        &[
            "--stats-out",
            plant_stats.to_str().unwrap(),
            "--scenario",
            scenario_path.to_str().unwrap(),
            "--max-steps",
            &steps_arg,
        ],
    );
    let (mut seen_states, mut seen_plans) = (Vec::new(), Vec::new());
    let (mut refusals, mut commands) = (Vec::new(), Vec::new());
    let give_up = Instant::now() + Duration::from_secs(240);
    let mut drain = || {
        while let Some(s) = states.receive().unwrap() {
            seen_states.push(*s.payload());
        }
        while let Some(p) = plan_sub.receive().unwrap() {
            seen_plans.push(*p.payload());
        }
        while let Some(r) = refusal_sub.receive().unwrap() {
            refusals.push(*r.payload());
        }
        while let Some(c) = command_sub.receive().unwrap() {
            commands.push(*c.payload());
        }
    };
    while !plant.exited() {
        assert!(Instant::now() < give_up, "the lockstep run did not finish");
        drain();
        std::thread::sleep(Duration::from_micros(50));
    }
    drain();
    plant.finish();
    planner.terminate();
    let planner_log = planner.finish();
    controller.terminate();
    controller.finish();
    let json = |path: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    };
    let summary = json(&run_dir.join("planner-summary.json"));
    assert!(run_dir.join("planner.hlog").exists());
    assert_eq!(
        seen_states.last().unwrap().seq,
        steps,
        "the observer saw the last step"
    );
    Run {
        states: seen_states,
        plans: seen_plans,
        refusals,
        commands,
        summary,
        planner_log,
        plant_stats: json(&plant_stats),
        controller_summary: json(&controller_dir.join("rt-controller-summary.json")),
    }
}

/// Every plan seen keeps the QP's acceleration limits.
fn assert_within_limits(plans: &[Plan]) {
    let spec = QpSpec::default();
    for p in plans {
        for t in 0..p.knots as usize - 1 {
            for j in 0..7 {
                assert!(
                    p.a[t][j].abs() <= spec.a_max[j] + 1e-9,
                    "plan {} a[{t}][{j}] = {}",
                    p.seq,
                    p.a[t][j]
                );
            }
        }
    }
}

fn skipped(summary: &serde_json::Value, reason: &str) -> u64 {
    summary["skipped"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r[0] == reason)
        .map_or(0, |r| r[1].as_u64().unwrap())
}

#[test]
fn the_arm_reaches_a_motion_capture_target_as_well_as_offline() {
    let seconds = 6.0;
    let model = robot();
    let q0 = plant_sim::scenario::DEFAULT_INITIAL_Q;
    let plans = (seconds * 4.0) as usize;
    // Of a few goals in the training region, the one the network reaches best offline:
    // the comparison is only meaningful for a goal it reaches. All lie well above the
    // planner's margin (0.08 m) over the table top (0.25 m): near it, the planner refuses
    // plans the offline rollout (which knows no table) would follow.
    let (goal, offline) = [
        [0.55, 0.25, 0.45],
        [0.5, -0.3, 0.42],
        [0.65, 0.1, 0.42],
        [0.45, 0.4, 0.5],
        [0.6, -0.1, 0.55],
    ]
    .into_iter()
    .map(|g| (g, offline_error(&model, &q0, &[0.0; 7], g, plans)))
    .min_by(|a, b| a.1.total_cmp(&b.1))
    .unwrap();
    assert!(
        offline < 0.1,
        "offline error {offline} m at best: the model reaches none"
    );
    let scenario = format!(
        "duration_s = {seconds}\nseed = 1\ninterpolation = \"step\"\n[[target]]\nt = 0.0\nposition = {goal:?}\n"
    );
    let run = run_stack("reach", &scenario, (seconds * 1000.0) as u64);
    let last = run.states.last().unwrap();
    let live = distance(flange(&model, &last.q), goal);
    let start = distance(flange(&model, &q0), goal);
    eprintln!(
        "reach {goal:?}: start {start:.3} m, live final error {live:.4} m, offline {offline:.4} m; {} plans seen",
        run.plans.len()
    );
    // Allowance over the offline rollout: the controller's tracking error (mm), the
    // motion-capture noise, and plans made from the measured instead of the planned state.
    assert!(
        live <= offline + 0.02,
        "live error {live} m, offline {offline} m"
    );
    assert!(live < start / 3.0, "the arm did not approach the goal");
    let published = run.summary["plans"].as_u64().unwrap();
    assert!(published >= 20, "{published} plans published");
    assert!(
        run.plans.len() as u64 >= published / 2,
        "{} plans seen",
        run.plans.len()
    );
    assert_within_limits(&run.plans);
    // Plans carry the state they start from.
    for p in &run.plans {
        let s = run.states.iter().find(|s| s.seq == p.state_seq);
        if let Some(s) = s {
            assert_eq!(p.q[0], s.q);
        }
    }
}

#[test]
fn a_moving_target_is_followed() {
    // The cube sweeps 0.4 m sideways in 8 s, then stays 4 s.
    let scenario = "duration_s = 12.0\nseed = 2\ninterpolation = \"linear\"\n\
        [[target]]\nt = 0.0\nposition = [0.6, -0.2, 0.45]\n\
        [[target]]\nt = 8.0\nposition = [0.6, 0.2, 0.45]\n\
        [[target]]\nt = 12.0\nposition = [0.6, 0.2, 0.45]\n";
    let run = run_stack("moving", scenario, 12_000);
    let model = robot();
    let at = |t_ms: u64| {
        run.states
            .iter()
            .min_by_key(|s| (s.sim_time_ns / 1_000_000).abs_diff(t_ms))
            .unwrap()
    };
    let y = |s: &RobotState| flange(&model, &s.q)[1];
    let (early, late) = (at(2000), at(8000));
    let target_travel = 0.4 * (8.0 - 2.0) / 8.0;
    eprintln!(
        "moving: flange y {:.3} at 2 s, {:.3} at 8 s (target moved {target_travel:.2} m)",
        y(early),
        y(late)
    );
    assert!(
        y(late) - y(early) > 0.7 * target_travel,
        "the flange moved {} m while the target moved {target_travel} m",
        y(late) - y(early)
    );
    // After the target stops: as close as the offline rollout gets from where the arm
    // was when it stopped, plus the allowance of the reaching test.
    let goal = [0.6, 0.2, 0.45];
    let offline = offline_error(&model, &late.q, &late.v, goal, 16);
    let live = distance(flange(&model, &run.states.last().unwrap().q), goal);
    eprintln!("moving: final error {live:.4} m, offline {offline:.4} m");
    assert!(live <= offline + 0.02, "live {live} m, offline {offline} m");
    assert_within_limits(&run.plans);
}

#[test]
fn a_lockstep_run_is_repeatable() {
    // The same scenario twice: every state and every plan the same, bit for bit, whatever
    // the processes' speeds (the controller waits at each planning state for its plan).
    let scenario = two_targets(3.0, 3.0);
    let first = run_stack("repeat-a", &scenario, 3000);
    let second = run_stack("repeat-b", &scenario, 3000);
    // Nobody's patience ran out (the wall-clock fallbacks that would break the lockstep).
    for run in [&first, &second] {
        assert_eq!(
            run.plant_stats["lockstep_steps_unanswered"], 0,
            "{}",
            run.plant_stats
        );
        assert_eq!(
            run.controller_summary["lockstep_plan_timeouts"], 0,
            "{}",
            run.controller_summary
        );
    }
    let trajectory = |run: &Run| {
        run.states
            .iter()
            .map(|s| (s.seq, s.q, s.v, s.tau_applied))
            .collect::<Vec<_>>()
    };
    let plans = |run: &Run| {
        run.plans
            .iter()
            .map(|p| (p.seq, p.state_seq, p.q, p.v, p.a))
            .collect::<Vec<_>>()
    };
    // The observer (this test) may miss a message now and then (latest value wins):
    // compare what both runs saw, by sequence number.
    let (pa, pb) = (plans(&first), plans(&second));
    let mut plans_compared = 0;
    for x in &pa {
        if let Some(y) = pb.iter().find(|y| y.0 == x.0) {
            assert_eq!(x, y, "plan {} differs", x.0);
            plans_compared += 1;
        }
    }
    let published = first.summary["plans"].as_u64().unwrap();
    assert!(published >= 10, "{published} plans published");
    assert!(
        plans_compared as u64 >= published / 2,
        "{plans_compared} of {published} plans compared"
    );
    // Each plan is made from the planning state of its turn: every 250 ms from 0.
    for (seq, state_seq, ..) in pa.iter().chain(&pb) {
        assert_eq!(*state_seq, (seq - 1) * 250, "plan {seq}");
    }
    assert_eq!(
        first.summary["plans"], second.summary["plans"],
        "plans published"
    );
    let (a, b) = (trajectory(&first), trajectory(&second));
    // How many states the observer catches depends on the machine's load; the last one
    // it always sees (run_stack checks), and each plan above holds its start state.
    for s in &a {
        if let Some(t) = b.iter().find(|t| t.0 == s.0) {
            assert_eq!(s, t, "state {} differs", s.0);
        }
    }
    assert_eq!(a.last().map(|s| s.0), Some(3000));
    assert_eq!(a.last(), b.last(), "the last states differ");
    // And the controller's commands: each answers the state it was computed from (in
    // lockstep, command k answers state k - 1), the same torques in both runs.
    let mut commands_compared = 0;
    for c in &first.commands {
        assert_eq!(c.state_seq + 1, c.seq, "{c:?}");
        if let Some(d) = second.commands.iter().find(|d| d.seq == c.seq) {
            assert_eq!(
                (c.state_seq, c.tau),
                (d.state_seq, d.tau),
                "command {}",
                c.seq
            );
            commands_compared += 1;
        }
    }
    assert!(commands_compared > 0, "no command seen in both runs");
}

#[test]
fn a_goal_outside_the_workspace_is_refused_and_survived() {
    let scenario = "duration_s = 2.0\nseed = 3\ninterpolation = \"step\"\n\
        [[target]]\nt = 0.0\nposition = [1.6, 0.0, 0.5]\n";
    let run = run_stack("outside", scenario, 2000);
    assert_eq!(run.summary["plans"], 0, "{}", run.summary);
    let refused = skipped(&run.summary, "goal beyond the arm's reach");
    assert!(refused >= 4, "{refused} refusals: {}", run.summary);
    assert!(run.plans.is_empty());
    // At each planning state the planner's refusal released the lockstep controller at
    // once: it never waited out its timeout, and the plant never stepped without its
    // command.
    assert_eq!(
        run.controller_summary["lockstep_plan_timeouts"], 0,
        "{}",
        run.controller_summary
    );
    assert!(
        run.refusals.len() >= 4,
        "{} refusals seen",
        run.refusals.len()
    );
    for r in &run.refusals {
        assert_eq!(r.state_sim_time_ns % 250_000_000, 0, "{r:?}");
        assert_eq!(
            planner::planning_loop::SKIP_REASONS[r.reason as usize],
            "goal beyond the arm's reach"
        );
    }
    assert_eq!(
        run.plant_stats["lockstep_steps_unanswered"], 0,
        "{}",
        run.plant_stats
    );
    // Said in the log, rate-limited (one line a second at most, with counts).
    let lines = run
        .planner_log
        .lines()
        .filter(|l| l.contains("goal beyond the arm's reach"))
        .count();
    assert!(lines >= 1, "{}", run.planner_log);
    // The arm held still.
    let first = &run.states[0];
    let last = run.states.last().unwrap();
    let moved = (0..7)
        .map(|j| (last.q[j] - first.q[j]).abs())
        .fold(0.0, f64::max);
    assert!(moved < 0.01, "the arm moved {moved} rad");
}

#[test]
fn the_committed_obstacle_and_pose_scenarios_reach_every_target_without_a_contact() {
    // The scenarios `tools/stack up --scenario ...` runs, with the planner of the task each
    // names at the stack's 50 Hz, in lockstep. Judged at the last state before each
    // target gives way to the next (or the run ends): the flange within 5 cm (the stack's
    // reach tolerance) and, for the pose task, turned within 0.05 rad of the goal
    // orientation as the planner makes it; and no contact of any kind in the whole run.
    let model = robot();
    let config = PlannerConfig::from_file(repo().join("assets/planner.toml")).unwrap();
    let scene = plant_sim::scene::SceneConfig::from_file(repo().join("assets/scene.toml")).unwrap();
    for name in ["obstacle", "pose"] {
        let path = repo().join(format!("scenarios/{name}.toml"));
        let scenario = plant_sim::scenario::Scenario::from_file(&path, &scene).unwrap();
        assert_eq!(scenario.task.as_deref(), Some(name));
        let seconds = scenario.duration_s.unwrap();
        let steps = (seconds * 1000.0).round() as u64;
        let text = std::fs::read_to_string(&path).unwrap();
        let run = run_planner_stack(
            &format!("scenario-{name}"),
            &text,
            steps,
            &["--task", name, "--rate-hz", "50"],
            "0.02",
        );
        assert_eq!(run.controller_summary["lockstep_plan_timeouts"], 0);
        let task = planner::goal::TaskKind::parse(name).unwrap();
        let ends: Vec<f64> = scenario
            .targets
            .iter()
            .skip(1)
            .map(|t| t.t)
            .chain([seconds])
            .collect();
        for (k, (target, end)) in scenario.targets.iter().zip(ends).enumerate() {
            let end_ns = (end * 1e9).round() as u64;
            let last = run.states.iter().rfind(|s| s.sim_time_ns < end_ns).unwrap();
            // The pose goal as the planner makes it; the obstacle task's goal is a position.
            let measurement = shm_schema::messages::TargetMeasurement::motion_capture(
                0,
                0,
                0,
                target.position,
                target.orientation_wxyz,
            );
            let goal = match task {
                planner::goal::TaskKind::Pose => {
                    planner::input::goal_from(task, &measurement, None, &config.pose_offset())
                        .unwrap()
                }
                _ => Goal::reach(target.position),
            };
            let mut data = robot_model::Data::new(&model);
            robot_model::forward_kinematics(&model, &mut data, &last.q);
            let pose = data.frame_in_world[model.tip_frame().0];
            let error = (pose.translation - nalgebra::Vector3::from(goal.position)).norm();
            let turn = goal
                .orientation
                .map_or(0.0, |r| robot_model::rotation_angle(&r, &pose.rotation));
            eprintln!(
                "{name} target {k}: {:.2} cm, {turn:.4} rad at {:.2} s",
                error * 100.0,
                last.sim_time_ns as f64 * 1e-9
            );
            assert!(error < 0.05, "{name} target {k}: {error} m from it");
            assert!(turn < 0.05, "{name} target {k}: turned {turn} rad from it");
        }
        let safety = run.states.last().unwrap().safety;
        assert_eq!(
            safety.contact_steps,
            [0; shm_schema::messages::contact::NAMES.len()],
            "{name}: contact steps by kind {:?}",
            shm_schema::messages::contact::NAMES
        );
        assert_within_limits(&run.plans);
    }
}
