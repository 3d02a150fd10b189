//! The online planning step and the planner's settings: plans start at the measured state
//! and respect the acceleration bounds; joints beyond their limits still get a braking
//! plan; bad states and goals are refused with the reason;
//! a model for another task and bad settings are refused with the file and field named.

mod common;

use common::{repo, settings};

use std::path::Path;

use planner::config::{BEYOND_REACH, PlannerConfig, TOO_CLOSE, TOO_LOW};
use planner::goal::{Goal, Sphere};
use planner::mpc::{BOUND_TOLERANCE, Refusal};
use planner::obstacle::{ObstacleClearance, knot_enters};
use planner::process::{PlannerProcessError, load_step};
use planner::surfaces::SupportSurfaces;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use shm_schema::messages::{Plan, RobotState};
use trajectory_qp::qp::{RELAXATION_SLACK_Q, RELAXATION_SLACK_V};

fn state(q: [f64; 7], v: [f64; 7]) -> RobotState {
    RobotState {
        seq: 3,
        sim_time_ns: 1_000_000,
        publish_time_ns: 0,
        q,
        v,
        ..RobotState::default()
    }
}

#[test]
fn plans_start_at_the_state_and_respect_the_bounds() {
    let mut step = load_step(&settings()).unwrap();
    let spec = step.spec().clone();
    let mut rng = StdRng::seed_from_u64(2);
    let mut plan = Plan::from_accelerations(0, &state([0.0; 7], [0.0; 7]), 0.05, &[], 0);
    let (mut at_bound, mut below_surface) = (0, 0);
    for _ in 0..200 {
        let q = std::array::from_fn(|j| {
            [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0][j] + rng.random_range(-0.4..0.4)
        });
        let v = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
        let s = state(q, v);
        // Over the table: at least the surface margin above its top.
        let goal = Goal::reach([
            rng.random_range(0.4..0.7),
            rng.random_range(-0.4..0.4),
            rng.random_range(0.35..0.7),
        ]);
        let timing = match step.plan(&s, &goal, &mut plan, &mut realtime::clock::monotonic_ns) {
            Ok(timing) => timing,
            // A random velocity may carry the arm down towards the table faster than
            // the bounds can stop it: such plans are refused, never published.
            Err(Refusal::PlanBelowSurface) => {
                below_surface += 1;
                continue;
            }
            Err(other) => panic!("{other:?}"),
        };
        assert!(timing.network_ns > 0 && timing.qp_ns > 0);
        assert_eq!(plan.knots as usize, spec.steps + 1);
        assert_eq!(plan.state_seq, 3);
        assert_eq!(plan.q[0], s.q);
        assert_eq!(plan.v[0], s.v);
        assert_eq!(plan.dt, spec.dt);
        for t in 0..spec.steps {
            for j in 0..7 {
                let a = plan.a[t][j].abs();
                assert!(a <= spec.a_max[j] + BOUND_TOLERANCE, "a[{t}][{j}] = {a}");
                at_bound += usize::from(a > spec.a_max[j] - 1e-6);
            }
        }
    }
    // Large initial velocities drive some accelerations onto their bounds: the bound
    // check above is exercised where it matters.
    assert!(at_bound > 0, "no acceleration reached its bound");
    eprintln!("{below_surface} of 200 plans refused as going below the table margin");
    assert!(below_surface < 100, "{below_surface} of 200 refused");
}

#[test]
fn bad_states_and_goals_are_refused_with_the_reason() {
    let mut step = load_step(&settings()).unwrap();
    let mut plan = Plan::from_accelerations(0, &state([0.0; 7], [0.0; 7]), 0.05, &[], 0);
    let good = state([0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0], [0.0; 7]);
    let mut clock = realtime::clock::monotonic_ns;
    let mut nan = good;
    nan.v[2] = f64::NAN;
    let goal = Goal::reach([0.6, 0.0, 0.5]);
    assert_eq!(
        step.plan(&nan, &goal, &mut plan, &mut clock),
        Err(Refusal::StateNotFinite)
    );
    for (p, why) in [
        ([2.0, 0.0, 0.5], BEYOND_REACH),
        ([0.1, 0.05, 0.5], TOO_CLOSE),
        ([0.6, 0.0, -0.2], TOO_LOW),
    ] {
        assert_eq!(
            step.plan(&good, &Goal::reach(p), &mut plan, &mut clock),
            Err(Refusal::GoalOutsideWorkspace(why)),
            "{p:?}"
        );
    }
    assert_eq!(
        step.plan(
            &good,
            &Goal::reach([0.6, f64::INFINITY, 0.5]),
            &mut plan,
            &mut clock
        ),
        Err(Refusal::GoalNotFinite)
    );
    let bad_obstacle = Goal::avoiding(
        [0.6, 0.0, 0.5],
        Sphere {
            centre: [f64::NAN; 3],
            radius: 0.1,
        },
    );
    assert_eq!(
        step.plan(&good, &bad_obstacle, &mut plan, &mut clock),
        Err(Refusal::GoalNotFinite)
    );
    // Nothing was written by the refusals: the buffer still holds no plan.
    assert_eq!(plan.knots, 1);
    assert!(step.plan(&good, &goal, &mut plan, &mut clock).is_ok());
    // A plan that would put the arm inside an obstacle is not let out. (The reaching
    // network ignores obstacles; the check does not.) The sphere lies just ahead of where
    // the plan from a swinging arm takes the flange, clear of the arm where it starts.
    let swinging = state(good.q, [0.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert!(step.plan(&swinging, &goal, &mut plan, &mut clock).is_ok());
    let robot = robot_model::Model::from_urdf_file(repo().join("assets/iiwa14.urdf")).unwrap();
    let mut data = robot_model::Data::new(&robot);
    let mut flange_at = |q: &[f64; 7]| {
        robot_model::forward_kinematics(&robot, &mut data, q);
        data.frame_in_world[robot.tip_frame().0].translation
    };
    let (from, to) = (
        flange_at(&plan.q[0]),
        flange_at(&plan.q[plan.knots as usize - 1]),
    );
    let radius = 0.03;
    let centre = to + (to - from).normalize() * radius;
    let mut ahead = goal;
    ahead.obstacle = Some(Sphere {
        centre: centre.into(),
        radius,
    });
    let mut check = ObstacleClearance::new(&robot, vec![(centre.into(), [radius; 3])]).unwrap();
    assert!(
        check.clearance(&robot, &swinging.q) > 0.0,
        "the arm starts clear"
    );
    assert_eq!(
        step.plan(&swinging, &ahead, &mut plan, &mut clock),
        Err(Refusal::PlanEntersObstacle)
    );
    // An arm already inside an obstacle (pushed there) is not held there: a plan that goes
    // no deeper is let out, one that goes deeper is not.
    assert!(!knot_enters(-0.02, -0.01));
    assert!(!knot_enters(0.05, 0.01));
    assert!(knot_enters(-0.01, -0.02));
    assert!(knot_enters(0.05, 0.0));
    let mut far = goal;
    far.obstacle = Some(Sphere {
        centre: [-0.6, 0.0, 0.3],
        radius: 0.1,
    });
    assert!(step.plan(&good, &far, &mut plan, &mut clock).is_ok());
}

#[test]
fn goals_and_plans_keep_the_margin_above_the_table_read_from_the_scene() {
    let config = settings();
    let surfaces = SupportSurfaces::from_scene_file(&config.scene, 0.08).unwrap();
    // scene.toml: the table's centre is at z 0.125 with half-height 0.125.
    assert_eq!(surfaces.table_top_z(), 0.25);
    assert!((surfaces.clearance(&[0.6, 0.0, 0.4].into()) - 0.15).abs() < 1e-12);
    assert!((surfaces.clearance(&[-0.6, 0.0, 0.4].into()) - 0.4).abs() < 1e-12);
    let mut step = load_step(&config).unwrap();
    let mut plan = Plan::from_accelerations(0, &state([0.0; 7], [0.0; 7]), 0.05, &[], 0);
    let mut clock = realtime::clock::monotonic_ns;
    let good = state([0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0], [0.0; 7]);
    // Over the table 5 cm above its top: too low; beside it at the same height: fine.
    assert_eq!(
        step.plan(&good, &Goal::reach([0.6, 0.0, 0.3]), &mut plan, &mut clock),
        Err(Refusal::GoalOutsideWorkspace(TOO_LOW))
    );
    assert!(
        step.plan(&good, &Goal::reach([0.3, 0.5, 0.3]), &mut plan, &mut clock)
            .is_ok()
    );
    // The arm leaning over the table, its shoulder swinging down at 1.2 rad/s: the
    // acceleration bounds cannot stop the wrist above the margin, so no plan is let out
    // whatever the goal; at rest there, a plan is.
    let low = [0.0, 1.25, 0.0, -1.1, 0.0, 0.6, 0.0];
    let mut falling_v = [0.0; 7];
    falling_v[1] = 1.2;
    let goal = Goal::reach([0.6, 0.0, 0.6]);
    assert_eq!(
        step.plan(&state(low, falling_v), &goal, &mut plan, &mut clock),
        Err(Refusal::PlanBelowSurface)
    );
    assert!(
        step.plan(&state(low, [0.0; 7]), &goal, &mut plan, &mut clock)
            .is_ok()
    );
}

#[test]
fn a_scene_without_a_usable_table_is_refused_naming_the_field() {
    let dir = std::env::temp_dir().join(format!("vocam-surfaces-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("scene.toml");
    let scene = std::fs::read_to_string(repo().join("assets/scene.toml")).unwrap();
    std::fs::write(
        &path,
        scene.replace(
            "half_size = [0.25, 0.45, 0.125]",
            "half_size = [0.25, 0.0, 0.125]",
        ),
    )
    .unwrap();
    let err = SupportSurfaces::from_scene_file(&path, 0.08).unwrap_err();
    assert!(err.to_string().contains("table.half_size"), "{err}");
    assert!(err.to_string().contains(path.to_str().unwrap()), "{err}");
    std::fs::write(&path, "[floor]\nhalf_size = [2.0, 2.0]\n").unwrap();
    let err = SupportSurfaces::from_scene_file(&path, 0.08).unwrap_err();
    assert!(err.to_string().contains("table"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_model_is_used_inside_its_trained_joint_limits_and_refused_outside_them() {
    // The shipped settings narrow joint 6 inside what the model was trained for: loaded.
    let mut config = settings();
    load_step(&config).expect("limits inside the model's");
    // Wider position limits than the model's (no margin at all): refused, naming the field.
    config.joint_limits.position_margin_rad = 0.0;
    config.joint_limits.position_overrides.clear();
    let err = load_step(&config)
        .err()
        .expect("limits wider than the model's");
    assert!(
        matches!(err, PlannerProcessError::Model(_)) && err.to_string().contains("knot_limits"),
        "{err}"
    );
}

#[test]
fn a_model_for_another_task_is_refused() {
    let mut config = settings();
    config.task = planner::goal::TaskKind::Pose;
    let err = load_step(&config)
        .err()
        .expect("a reach model for the pose task");
    assert!(
        matches!(err, PlannerProcessError::WrongTask { .. }),
        "{err}"
    );
    assert!(err.to_string().contains("reach task"), "{err}");
    config.model = repo().join("models/missing.safetensors");
    let err = load_step(&config).err().expect("a missing model");
    assert!(err.to_string().contains("missing.safetensors"), "{err}");
}

#[test]
fn bad_settings_are_refused_with_the_field_named() {
    let text = std::fs::read_to_string(repo().join("assets/planner.toml")).unwrap();
    let path = Path::new("planner.toml");
    for (from, to, field) in [
        ("rate_hz = 50.0", "rate_hz = 0.5", "loop.rate_hz"),
        ("budget_ms = 2.0", "budget_ms = -1.0", "limits.budget_ms"),
        ("task = \"reach\"", "task = \"fly\"", "task"),
        (
            "goal_source = \"motion_capture\"",
            "goal_source = \"sonar\"",
            "goal_source",
        ),
        (
            "max_reach_m = 0.95",
            "max_reach_m = 0.1",
            "workspace.max_reach_m",
        ),
        ("priority = 60", "priority = 120", "loop.priority"),
        (
            "position_margin_rad = 0.05",
            "position_margin_rad = -0.1",
            "joint_limits.position_margin_rad",
        ),
        (
            "velocity_margin_fraction = 0.1",
            "velocity_margin_fraction = 1.5",
            "joint_limits.velocity_margin_fraction",
        ),
    ] {
        assert!(text.contains(from), "{from}");
        let err = PlannerConfig::from_toml(&text.replace(from, to), path).unwrap_err();
        assert!(err.to_string().contains(field), "{field}: {err}");
        assert!(err.to_string().contains("planner.toml"), "{err}");
    }
    let err = PlannerConfig::from_toml(&text.replace("[limits]", "[limits]\nextra = 1"), path)
        .unwrap_err();
    assert!(err.to_string().contains("extra"), "{err}");
    // Vision is a reaching network: another task with it is refused.
    let vision = text.replace(
        "goal_source = \"motion_capture\"",
        "goal_source = \"vision\"",
    );
    let err =
        PlannerConfig::from_toml(&vision.replace("task = \"reach\"", "task = \"pose\""), path)
            .unwrap_err();
    assert!(err.to_string().contains("goal_source"), "{err}");
    let config = PlannerConfig::from_toml(&vision, path).unwrap();
    assert_eq!(config.model, Path::new("models/qpnet-vision.safetensors"));
    let config = PlannerConfig::from_toml(&text, path).unwrap();
    assert_eq!(config.model, Path::new("models/qpnet-reach.safetensors"));
    assert_eq!(config.period_ns(), Some(20_000_000));
    // The QP's knot limits are the URDF's (joint 6's narrowed by its override) less the
    // margins.
    let robot = robot_model::Model::from_urdf_file(repo().join("assets/iiwa14.urdf")).unwrap();
    let limits = config.qp_spec(&robot).unwrap().knot_limits.unwrap();
    for (j, l) in robot.limits.iter().enumerate() {
        let (lower, upper) = if j == 5 {
            (-2.0, 2.0)
        } else {
            (l.lower, l.upper)
        };
        assert!(
            (limits.q_max[j] - (upper - 0.05)).abs() < 1e-12,
            "joint {}",
            j + 1
        );
        assert!(
            (limits.q_min[j] - (lower + 0.05)).abs() < 1e-12,
            "joint {}",
            j + 1
        );
        assert!((limits.v_max[j] - 0.9 * l.velocity).abs() < 1e-12);
    }
    // Overrides are refused with the joint named unless they narrow a joint of the URDF.
    let with = |entry: &str| {
        let text = text.replace("iiwa_joint_6 = [-2.0, 2.0]", entry);
        let config = PlannerConfig::from_toml(&text, path).unwrap();
        config.qp_spec(&robot).unwrap_err().to_string()
    };
    let err = with("iiwa_joint_9 = [-1.0, 1.0]");
    assert!(
        err.contains("position_overrides.iiwa_joint_9") && err.contains("no such joint"),
        "{err}"
    );
    let err = with("iiwa_joint_6 = [-2.5, 2.0]");
    assert!(err.contains("inside the URDF's limits"), "{err}");
    let err = with("iiwa_joint_6 = [1.0, 1.05]");
    assert!(err.contains("no range inside the position margin"), "{err}");
    let err = with("iiwa_joint_6 = [1.0, -1.0]");
    assert!(err.contains("lower < upper"), "{err}");
}

/// From states the joint limits cannot hold (beyond a limit, or too fast to stop inside
/// it) the planner still plans: the QP's limits give way only as far as the fastest
/// braking needs, so the plan brakes the joint at least that hard.
#[test]
fn a_joint_beyond_its_limit_or_too_fast_to_stop_still_gets_a_braking_plan() {
    let mut step = load_step(&settings()).unwrap();
    let spec = step.spec().clone();
    let limits = spec.knot_limits.clone().unwrap();
    let mut plan = Plan::from_accelerations(0, &state([0.0; 7], [0.0; 7]), 0.05, &[], 0);
    let goal = Goal::reach([0.55, 0.1, 0.55]);
    // Joint 7 (the flange's roll: the watched frames stay where they are, so no surface
    // check refuses the plan): beyond its upper limit and moving out, and inside it but
    // too fast to stop before it (2 rad/s, stopping takes 2 rad at 1 rad/s^2).
    let base = [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0];
    for (q6, v6) in [(limits.q_max[6] + 0.03, 0.5), (limits.q_max[6] - 0.2, 2.0)] {
        let mut q = base;
        q[6] = q6;
        let mut v = [0.0; 7];
        v[6] = v6;
        let s = state(q, v);
        step.plan(&s, &goal, &mut plan, &mut realtime::clock::monotonic_ns)
            .unwrap_or_else(|r| panic!("q6 {q6}, v6 {v6}: refused: {r:?}"));
        // (Only joint 7 moves: the braking reference brakes it at its own bound.)
        let mut reference = trajectory_qp::BrakingReference::new(&spec);
        spec.braking_reference(&s.q, &s.v, &mut reference);
        let braking: Vec<f64> = (0..spec.steps).map(|t| reference.a[t * 7 + 6]).collect();
        // The slack of the relaxed limits lets the last knot's velocity exceed braking's by
        // at most 2 slack_q / dt (an acceleration slack_q / (dt^2 / 2) less than braking
        // in the last interval) plus slack_v.
        let tolerance = 2.0 * RELAXATION_SLACK_Q / spec.dt + RELAXATION_SLACK_V + 1e-9;
        let mut v_braking = v6;
        for (k, a) in braking.iter().enumerate() {
            v_braking += a * spec.dt;
            assert!(
                plan.v[k + 1][6] <= v_braking + tolerance,
                "q6 {q6}: knot {}: v {} where braking gives {v_braking}",
                k + 1,
                plan.v[k + 1][6]
            );
        }
        // And no position beyond what braking reaches (plus its slack).
        let mut bounds = vec![trajectory_qp::KnotBounds::default(); spec.steps];
        spec.knot_bounds(6, &reference, &mut bounds);
        for (k, b) in bounds.iter().enumerate() {
            assert!(plan.q[k + 1][6] <= b.q_hi + 1e-9);
        }
        assert!(
            bounds[spec.steps - 1].q_hi > limits.q_max[6],
            "the limit gave way"
        );
    }
}
