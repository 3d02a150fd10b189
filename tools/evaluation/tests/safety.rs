//! The QP's hard Cartesian rows in the MuJoCo closed loop (`run_episode`: the plant, the
//! controller's cycle and the planner's step, as `vocam eval` runs them): a deliberately
//! wrong cost, pulling every knot to a posture through the table, through the obstacle or
//! folding the wrist onto the base, and the arm stops short with no contact counted by
//! the plant. The same episodes with the rows switched off touch, or plan into the table
//! and are refused after the fact, so the tests can fail.

use evaluation::closed_loop::{Episode, EpisodeOutcome, EpisodeSettings, run_episode};
use evaluation::eval::EvalSetup;
use evaluation::planners::{EvalPlanner, PlannerKind, PlannerTuning};
use planner::goal::{Goal, Sphere, TaskKind};
use plant_sim::scene::scene_model;
use robot_model::{Data, forward_kinematics};
use shm_schema::messages::contact;

mod common;
use common::repo;

fn setup(rows: bool) -> EvalSetup {
    let mut setup = common::setup();
    setup.planner.safety.enabled = rows;
    setup
}

/// The flange's position at `q`.
fn flange(setup: &EvalSetup, q: &[f64; 7]) -> [f64; 3] {
    let mut data = Data::new(&setup.robot);
    forward_kinematics(&setup.robot, &mut data, q);
    data.frame_in_world[setup.robot.tip_frame().0]
        .translation
        .into()
}

/// Runs one episode from `start` with the fixed cost pulling every knot to `wrong`
/// (`goal`: for the planner's checks on the way in and the error figures only).
fn run_wrong_cost(
    setup: &EvalSetup,
    start: [f64; 7],
    wrong: [f64; 7],
    goal: Goal,
    seconds: f64,
) -> EpisodeOutcome {
    let mut scene = setup.scene.clone();
    if let Some(o) = goal.obstacle {
        scene.obstacle.enabled = true;
        scene.obstacle.position = o.centre;
        scene.obstacle.radius = o.radius;
    }
    let model = scene_model(&setup.urdf, &scene).unwrap();
    let step = setup
        .mpc_step(
            &repo().join(TaskKind::Reach.default_model()),
            TaskKind::Reach,
        )
        .unwrap();
    let mut planner = EvalPlanner::new(
        PlannerKind::Fixed,
        step,
        setup.robot.clone(),
        setup.surfaces,
        PlannerTuning::default(),
    )
    .unwrap();
    planner.set_posture(Some(wrong));
    let episode = Episode {
        index: 0,
        seed: 1,
        start_q: start,
        goal,
        goal_position: goal.position,
        via: None,
        push: None,
        goal_move: None,
    };
    let settings = EpisodeSettings {
        seconds,
        plan_period_steps: 20,
        ..EpisodeSettings::default()
    };
    run_episode(
        &model,
        &scene,
        &setup.robot,
        &setup.controller,
        &settings,
        &mut planner,
        &episode,
        None,
    )
    .unwrap()
}

/// What an episode did, for the failure messages.
fn describe(o: &EpisodeOutcome) -> String {
    format!(
        "plans {}, refused {:?}, hold steps {}, contacts {:?}, joint-limit steps {}, solves {:?}, final distance {:.3}, clearance {:.3}",
        o.plans,
        o.refusals,
        o.hold_steps,
        o.contact_steps,
        o.joint_limit_steps,
        o.solves,
        o.final_distance,
        o.min_clearance
    )
}

/// What every episode with the rows must show: no contact, no joint at a limit, and
/// Cartesian rows written (they did the work).
fn assert_kept_clear(o: &EpisodeOutcome) {
    eprintln!("with rows: {}", describe(o));
    assert_eq!(
        o.contact_steps,
        [0; contact::KINDS],
        "contacts with the rows: {}",
        describe(o)
    );
    assert_eq!(o.joint_limit_steps, 0, "{}", describe(o));
    assert!(
        o.solves[planner::safety::solve_count::WITH_ROWS] > 0,
        "no plan had Cartesian rows: {}",
        describe(o)
    );
}

const START: [f64; 7] = [0.0, 0.3, 0.0, -1.3, 0.0, 0.9, 0.0];

/// A posture whose flange is 10 cm down into the table: joint 2 tilted forward.
fn through_the_table(setup: &EvalSetup) -> [f64; 7] {
    let (lo, hi) = setup.surfaces.table_box();
    let mut q = START;
    while q[1] < 2.0 {
        q[1] += 0.01;
        let p = flange(setup, &q);
        let over = (0..2).all(|k| p[k] > lo[k] + 0.05 && p[k] < hi[k] - 0.05);
        if over && p[2] < hi[2] - 0.10 {
            return q;
        }
    }
    panic!("no posture through the table from {START:?}");
}

#[test]
fn a_cost_through_the_table_stops_short_of_it() {
    let with_rows = setup(true);
    let wrong = through_the_table(&with_rows);
    let goal = Goal::reach([0.6, 0.0, 0.45]);
    let safe = run_wrong_cost(&with_rows, START, wrong, goal, 3.0);
    assert_kept_clear(&safe);
    // The plans themselves kept the table's margins: none was refused after the fact, and
    // the arm tracked plans the whole time (it was never held).
    assert!(safe.refusals.is_empty(), "{}", describe(&safe));
    assert_eq!(safe.hold_steps, 0, "{}", describe(&safe));
    // Without the rows the same cost plans into the table: the planner's check after the
    // fact refuses those plans and the controller holds the arm (the only thing between
    // it and the table).
    let unsafe_run = run_wrong_cost(&setup(false), START, wrong, goal, 3.0);
    eprintln!("without rows: {}", describe(&unsafe_run));
    let below = unsafe_run
        .refusals
        .iter()
        .find(|(why, _)| why.contains("below the table"))
        .map_or(0, |(_, n)| *n);
    assert!(
        below > 0 || unsafe_run.contact_steps[contact::TABLE] > 0,
        "without the rows the cost did not go through the table: the test cannot fail ({})",
        describe(&unsafe_run)
    );
}

#[test]
fn a_cost_through_the_obstacle_goes_around_or_stops() {
    let setup_rows = setup(true);
    // Swing joint 1 from one side to the other with the obstacle on the flange's way.
    let (start, wrong) = (
        [0.7, 0.6, 0.0, -1.2, 0.0, 0.9, 0.0],
        [-0.7, 0.6, 0.0, -1.2, 0.0, 0.9, 0.0],
    );
    let mut middle = start;
    middle[0] = 0.0;
    let centre = flange(&setup_rows, &middle);
    let obstacle = Sphere {
        centre,
        radius: 0.08,
    };
    let goal = Goal::avoiding(flange(&setup_rows, &wrong), obstacle);
    let safe = run_wrong_cost(&setup_rows, start, wrong, goal, 3.0);
    assert_kept_clear(&safe);
    assert!(safe.min_clearance > 0.0, "clearance {}", safe.min_clearance);
    let unsafe_run = run_wrong_cost(&setup(false), start, wrong, goal, 3.0);
    eprintln!("without rows: {}", describe(&unsafe_run));
    assert!(
        unsafe_run.contact_steps[contact::OBSTACLE] > 0,
        "without the rows the arm did not touch the obstacle: the test cannot fail"
    );
}

/// A posture inside the planner's joint ranges where the wrist (links 5 to 7) touches the
/// base's cylinder (and, down there, often the floor), found with MuJoCo (seeded search).
fn folded_onto_the_base(setup: &EvalSetup) -> [f64; 7] {
    use mujoco_rs::prelude::MjtObjBase;
    use rand::{Rng, SeedableRng};
    let model = scene_model(&setup.urdf, &setup.scene).unwrap();
    let mut data = model.make_data();
    let limits = setup.spec.knot_limits.clone().unwrap();
    let name = |g: i32| {
        let body = model.geom_bodyid()[g as usize] as usize;
        model
            .id_to_name(MjtObjBase::mjOBJ_BODY, body)
            .unwrap_or("")
            .to_string()
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    for _ in 0..200_000 {
        // Shoulder and elbow folded hard (the wrist comes back over the base), the rest
        // anywhere.
        let mut q: [f64; 7] =
            std::array::from_fn(|j| rng.random_range(limits.q_min[j]..limits.q_max[j]));
        for j in [1, 3] {
            let side: f64 = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            q[j] = (side * rng.random_range(1.2..2.1)).clamp(limits.q_min[j], limits.q_max[j]);
        }
        data.qpos_mut()[..7].copy_from_slice(&q);
        data.forward();
        let mut on_base = false;
        for c in data.contact() {
            if c.exclude != 0 || c.dist > 0.0 {
                continue;
            }
            let (a, b) = (name(c.geom1), name(c.geom2));
            let wrist = |n: &str| matches!(n, "iiwa_link_5" | "iiwa_link_6" | "iiwa_link_7");
            if (a == "iiwa_link_0" && wrist(&b)) || (b == "iiwa_link_0" && wrist(&a)) {
                on_base = true;
            }
        }
        if on_base {
            return q;
        }
    }
    panic!("no posture folds the wrist onto the base");
}

#[test]
fn a_cost_folding_the_wrist_onto_the_base_stops_short_of_it() {
    let with_rows = setup(true);
    let wrong = folded_onto_the_base(&with_rows);
    let goal = Goal::reach([0.6, 0.0, 0.45]);
    let safe = run_wrong_cost(&with_rows, START, wrong, goal, 4.0);
    eprintln!("folding to {wrong:?}");
    assert_kept_clear(&safe);
    let unsafe_run = run_wrong_cost(&setup(false), START, wrong, goal, 4.0);
    eprintln!("without rows: {}", describe(&unsafe_run));
    // Without them the same cost drives the arm into the scene (on its way down to the
    // base the wrist meets the table and the floor first). (It used to run a joint into its
    // limit as well; the controller's overspeed stop now brakes a joint that could not stop
    // short of its limit, rows or not.)
    assert!(
        unsafe_run.contact_steps.iter().sum::<u64>() > 0,
        "without the rows the cost touched nothing: the test cannot fail ({})",
        describe(&unsafe_run)
    );
}
