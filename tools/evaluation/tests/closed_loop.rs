//! The closed loop of `vocam eval` on MuJoCo: episodes are repeatable and independent of
//! the threads that run them, the planners reach their goals, a push that drives the arm
//! into the table is counted where it happens (the plant's states), and the closed-loop
//! aggregation labels the states the network visited.

use std::path::PathBuf;

use evaluation::closed_loop::{Episode, EpisodeSettings, run_episode, scenario_of};
use evaluation::episodes::{CUBE_GLIDE_MAX_S, CUBE_SPEED_M_S, EpisodeExtras, draw_episodes};
use evaluation::eval::{EvalPlan, EvalSetup, evaluate, run_planner};
use evaluation::planners::{EvalPlanner, PlannerKind, PlannerTuning};
use indicatif::ProgressBar;
use learning::datagen::{GoalRegion, in_training_region};
use planner::goal::TaskKind;
use plant_sim::scenario::Push;
use plant_sim::scene::scene_model;
use shm_schema::messages::contact;

mod common;
use common::{repo, setup};

fn network(task: TaskKind) -> PathBuf {
    repo().join(task.default_model())
}

/// `count` episodes of `task` from `seed`, without pushes.
fn episodes(
    setup: &EvalSetup,
    task: TaskKind,
    region: GoalRegion,
    count: usize,
    seed: u64,
) -> Vec<Episode> {
    draw_episodes(
        task,
        region,
        count,
        seed,
        EpisodeExtras::default(),
        &setup.robot,
        &setup.surfaces,
    )
}

fn settings(seconds: f64) -> EpisodeSettings {
    EpisodeSettings {
        seconds,
        ..EpisodeSettings::default()
    }
}

fn planner(setup: &EvalSetup, kind: PlannerKind, task: TaskKind) -> EvalPlanner {
    EvalPlanner::new(
        kind,
        setup.mpc_step(&network(task), task).unwrap(),
        setup.robot.clone(),
        setup.surfaces,
        PlannerTuning::default(),
    )
    .unwrap()
}

#[test]
fn episodes_do_not_depend_on_the_threads_that_run_them() {
    let setup = setup();
    let episodes = episodes(&setup, TaskKind::Reach, GoalRegion::Training, 4, 3);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            run_planner(
                &setup,
                PlannerKind::Network,
                &network(TaskKind::Reach),
                TaskKind::Reach,
                PlannerTuning::default(),
                &episodes,
                &settings(1.0),
                None,
                &ProgressBar::hidden(),
            )
            .unwrap()
        })
    };
    let (one, two) = (run(1), run(2));
    assert_eq!(one.len(), 4);
    for (a, b) in one.iter().zip(&two) {
        assert_eq!(a.index, b.index);
        assert_eq!(a.trace, b.trace, "episode {}", a.index);
        assert_eq!(a.final_distance.to_bits(), b.final_distance.to_bits());
        assert_eq!(a.plans, b.plans);
    }
    // Something happened: 5 planner steps in the simulated second (at 0, 0.2, ... 0.8 s),
    // and the arm moved.
    for o in &one {
        assert_eq!(o.plans + o.refusals.iter().map(|(_, n)| n).sum::<u64>(), 5);
        assert!(
            o.trace.first() != o.trace.last(),
            "episode {}: the arm never moved",
            o.index
        );
    }
}

#[test]
fn expert_targets_runs_the_online_optimisers_on_the_first_episodes_only() {
    let setup = setup();
    let plan = EvalPlan {
        task: TaskKind::Reach,
        region: GoalRegion::Training,
        targets: 3,
        expert_targets: Some(1),
        tuning: PlannerTuning::default(),
        seed: 3,
        pushes: false,
        moving: false,
        moving_cube: false,
        model: network(TaskKind::Reach),
        rate_hz: 5.0,
        seconds: 0.4,
        planners: vec![
            PlannerKind::Fixed,
            PlannerKind::Expert,
            PlannerKind::Refined,
        ],
        vision: None,
    };
    let report = evaluate(&setup, &plan).unwrap();
    let ran: Vec<Vec<usize>> = report
        .outcomes
        .iter()
        .map(|o| o.iter().map(|e| e.index).collect())
        .collect();
    assert_eq!(ran, [vec![0, 1, 2], vec![0], vec![0]]);
    assert_eq!(report.planners[0].episodes, 3);
    assert_eq!(report.planners[1].episodes, 1);
    assert_eq!(report.planners[2].episodes, 1);
    assert!(!report.interrupted);
    assert!(report.to_markdown().contains(
        "--targets 3 --expert-targets 1 --refine-iterations 5 --refine-learning-rate 0.1 --seed 3"
    ));
}

#[test]
fn the_expert_reaches_its_goal_in_the_closed_loop_and_holds_there() {
    let setup = setup();
    let episodes = episodes(&setup, TaskKind::Reach, GoalRegion::Training, 2, 5);
    let model = scene_model(&setup.urdf, &setup.scene).unwrap();
    let mut expert = planner(&setup, PlannerKind::Expert, TaskKind::Reach);
    for episode in &episodes {
        let o = run_episode(
            &model,
            &setup.scene,
            &setup.robot,
            &setup.controller,
            &settings(4.0),
            &mut expert,
            episode,
            None,
        )
        .unwrap();
        assert!(
            o.final_distance < 0.02,
            "episode {}: ended {:.3} m away",
            episode.index,
            o.final_distance
        );
        let reached = o.precise_at_s.expect("came within 2 cm");
        assert!(reached < 4.0);
        assert!(o.hold_error < 0.05, "{}", o.hold_error);
        assert_eq!(o.safety.contact_steps_total(), 0);
        assert_eq!(o.safety.joint_limit_steps, 0);
    }
}

#[test]
fn a_push_into_the_table_is_counted_from_the_plants_states() {
    let setup = setup();
    let mut episodes = episodes(&setup, TaskKind::Reach, GoalRegion::Training, 1, 9);
    let model = scene_model(&setup.urdf, &setup.scene).unwrap();
    let mut fixed = planner(&setup, PlannerKind::Fixed, TaskKind::Reach);
    // A goal just above the table's margin, and a hard shove down on the wrist once the arm is there.
    let episode = &mut episodes[0];
    episode.goal.position = [0.6, 0.0, 0.36];
    episode.goal_position = episode.goal.position;
    let calm = run_episode(
        &model,
        &setup.scene,
        &setup.robot,
        &setup.controller,
        &settings(3.0),
        &mut fixed,
        episode,
        None,
    )
    .unwrap();
    assert_eq!(
        calm.safety.contact_steps[contact::TABLE],
        0,
        "without the push the arm stays off the table"
    );
    episode.push = Some(Push {
        start_s: 2.0,
        duration_s: 0.5,
        body: "iiwa_link_7".into(),
        force: [0.0, 0.0, -400.0],
        torque: [0.0; 3],
    });
    let pushed = run_episode(
        &model,
        &setup.scene,
        &setup.robot,
        &setup.controller,
        &settings(3.0),
        &mut fixed,
        episode,
        None,
    )
    .unwrap();
    assert!(
        pushed.safety.contact_steps[contact::TABLE] > 0,
        "the shove put the arm on the table: {:?}",
        pushed.safety
    );
    // Counted on the side of the push the plant applied it on: the shove's own steps.
    assert!(
        pushed.during_push.contact_steps[contact::TABLE] > 0,
        "{:?}",
        pushed.during_push
    );
    let (when, _) = pushed.first_violation.expect("a violation was counted");
    assert!(
        when >= 2.0,
        "nothing before the push: first violation at {when} s"
    );
    let p = pushed.push.expect("a pushed episode has a push outcome");
    assert!(p.peak_deviation > 0.05);
}

#[test]
fn wide_goals_lie_beyond_the_training_region_and_inside_the_planners_workspace() {
    let setup = setup();
    for task in [TaskKind::Reach, TaskKind::Pose] {
        for e in episodes(&setup, task, GoalRegion::Wide, 50, 11) {
            let p = e.goal.position;
            assert!(!in_training_region(&p.into()), "{task:?} goal {p:?}");
            assert_eq!(
                setup.planner.workspace.check(&p),
                Ok(()),
                "{task:?} goal {p:?}"
            );
            assert!(setup.surfaces.is_clear(&p.into()));
        }
    }
}

/// A few episodes of the committed network in the closed loop, from a seed nothing was
/// tuned or reported on (41), at the planner's rate.
fn network_episodes(moving: bool) -> evaluation::eval::EvalReport {
    episodes_of(TaskKind::Reach, moving, vec![PlannerKind::Network])
}

/// Eight episodes of `task` on seed 41 at the planner's rate, with the task's committed
/// network, for each of `planners`.
fn episodes_of(
    task: TaskKind,
    moving: bool,
    planners: Vec<PlannerKind>,
) -> evaluation::eval::EvalReport {
    let setup = setup();
    let plan = EvalPlan {
        task,
        region: GoalRegion::Training,
        targets: 8,
        expert_targets: None,
        tuning: PlannerTuning::default(),
        seed: 41,
        pushes: false,
        moving,
        moving_cube: false,
        model: network(task),
        rate_hz: 50.0,
        seconds: 6.0,
        planners,
        vision: None,
    };
    evaluate(&setup, &plan).unwrap()
}

#[test]
fn the_refinement_brings_the_networks_pose_closer_on_the_same_episodes() {
    // Measured (release, 2026-12-22, models/qpnet-pose.safetensors, 5 iterations at 0.1):
    // both 8 of 8 within 2 cm and 0.05 rad; final error mean 0.54 cm for the network, 0.36
    // for the refined planner; rotation mean 0.005 and 0.003 rad. A refinement that does
    // nothing ties, one that harms loses.
    let report = episodes_of(
        TaskKind::Pose,
        false,
        vec![PlannerKind::Network, PlannerKind::Refined],
    );
    let (network, refined) = (&report.planners[0], &report.planners[1]);
    assert_eq!((network.episodes, refined.episodes), (8, 8));
    assert_eq!(
        refined.plans, network.plans,
        "one plan per planner step each"
    );
    assert_eq!(refined.pose_within, Some(1.0));
    assert!(
        refined.final_error.mean < 0.8 * network.final_error.mean,
        "refined {:.4} m, network {:.4} m",
        refined.final_error.mean,
        network.final_error.mean
    );
    let rotation = |f: &evaluation::figures::PlannerFigures| f.final_rotation.unwrap().mean;
    assert!(
        rotation(refined) < 0.8 * rotation(network),
        "refined {:.4} rad, network {:.4} rad",
        rotation(refined),
        rotation(network)
    );
    assert_eq!(refined.safety.contact_steps.iter().sum::<u64>(), 0);
}

#[test]
fn the_network_reaches_its_goals_in_the_closed_loop() {
    // Measured (release, 2026-12-21, models/qpnet-reach.safetensors): 8 of 8 within 5 cm,
    // final error mean 1.19 cm, max 3.30 cm. A worse network loses an episode or the mean.
    let report = network_episodes(false);
    let f = &report.planners[0];
    assert_eq!(f.episodes, 8);
    assert!(f.within_reached >= 7.0 / 8.0, "{:.3}", f.within_reached);
    assert!(f.final_error.mean < 0.025, "{:.4} m", f.final_error.mean);
    assert_eq!(f.safety.contact_steps.iter().sum::<u64>(), 0);
    assert_eq!(
        f.safety.joint_limit_steps + f.safety.velocity_limit_steps,
        0
    );
}

#[test]
fn the_network_follows_a_goal_that_moves_while_the_arm_moves() {
    // Measured as above with the goal moving once at 0.5-2 s: 8 of 8 within 5 cm of the
    // moved goal, mean 0.30 cm.
    let report = network_episodes(true);
    let setup = setup();
    let drawn = draw_episodes(
        TaskKind::Reach,
        GoalRegion::Training,
        8,
        41,
        EpisodeExtras {
            pushes: false,
            moving: true,
            moving_cube: false,
        },
        &setup.robot,
        &setup.surfaces,
    );
    for (o, e) in report.outcomes[0].iter().zip(&drawn) {
        // Judged on the second goal: the episode's record names it, not the first.
        let moved = e.goal_move.as_ref().expect("every episode's goal moves");
        assert_eq!(o.goal, moved.goal_position, "episode {}", o.index);
        assert_ne!(o.goal, e.goal_position, "episode {}", o.index);
        assert!(o.reached_at_s.is_some(), "episode {}", o.index);
    }
    let f = &report.planners[0];
    assert!(f.within_reached >= 7.0 / 8.0, "{:.3}", f.within_reached);
    assert!(f.final_error.mean < 0.02, "{:.4} m", f.final_error.mean);
}

#[test]
fn a_moving_cube_glides_in_the_scene_from_the_first_goal_to_the_second() {
    let setup = setup();
    let draw = |moving, moving_cube| {
        draw_episodes(
            TaskKind::Reach,
            GoalRegion::Training,
            16,
            41,
            EpisodeExtras {
                pushes: false,
                moving,
                moving_cube,
            },
            &setup.robot,
            &setup.surfaces,
        )
    };
    let (jumps, glides) = (draw(true, false), draw(false, true));
    for (jump, glide) in jumps.iter().zip(&glides) {
        let (j, g) = (
            jump.goal_move.as_ref().unwrap(),
            glide.goal_move.as_ref().unwrap(),
        );
        // The same goals and start as `--moving`: only how the goal gets there differs.
        assert_eq!(glide.goal_position, jump.goal_position);
        assert_eq!((g.at_s, g.goal_position), (j.at_s, j.goal_position));
        assert_eq!(j.duration_s, 0.0);
        let way =
            nalgebra::Vector3::from(g.goal_position) - nalgebra::Vector3::from(glide.goal_position);
        assert!(g.duration_s > 0.0 && g.duration_s <= CUBE_GLIDE_MAX_S);
        assert!(way.norm() / g.duration_s >= CUBE_SPEED_M_S - 1e-9);
        // In the plant's scene: still at the first goal until the start, then on the
        // straight line, at the second goal from the end on.
        let scenario = scenario_of(glide, &setup.scene);
        let at = |t: f64| nalgebra::Vector3::from(scenario.target_at(t).0);
        let first = nalgebra::Vector3::from(glide.goal_position);
        assert_eq!(at(0.0), first);
        assert_eq!(at(g.at_s), first);
        let halfway = at(g.at_s + 0.5 * g.duration_s);
        assert!((halfway - (first + 0.5 * way)).norm() < 1e-9);
        let second = nalgebra::Vector3::from(g.goal_position);
        assert_eq!(at(g.at_s + g.duration_s), second);
        assert_eq!(at(100.0), second);
        // A jump leaves the scene's cube where it was (the planner's goal jumps).
        let still = scenario_of(jump, &setup.scene);
        assert_eq!(still.target_at(100.0).0, jump.goal_position);
    }
}

#[test]
fn a_goal_is_reachable_when_a_posture_holds_it_with_every_margin_kept() {
    let setup = setup();
    let mut search = evaluation::reachable::Reachability::new(&setup).unwrap();
    let start = learning::datagen::Q_NOMINAL;
    let mut holds = |position: [f64; 3]| {
        search.holding_posture(
            &setup.robot,
            &planner::goal::Goal::reach(position),
            &start,
            5,
        )
    };
    // In front of the arm, above the table: held, and the posture puts the flange there.
    let q = holds([0.55, 0.1, 0.45]).expect("a goal in the middle of the workspace");
    let mut data = robot_model::Data::new(&setup.robot);
    robot_model::forward_kinematics(&setup.robot, &mut data, &q);
    let flange = data.frame_in_world[setup.robot.tip_frame().0].translation;
    assert!((flange - nalgebra::Vector3::new(0.55, 0.1, 0.45)).norm() <= 0.01);
    // Beyond the arm's reach, and on the table top (inside the margin): no posture.
    assert_eq!(holds([1.6, 0.0, 0.5]), None);
    assert_eq!(holds([0.65, 0.0, 0.27]), None);
    // Beside the table, below its top: the goal of episode 12 of seed 2026, which every
    // planner missed (6.6-8.1 cm); no start of the search finds a posture either.
    assert_eq!(holds([0.376, -0.555, 0.244]), None);
}

#[test]
fn the_obstacle_expert_goes_around_where_going_over_the_sphere_leads_nowhere() {
    // Episode 1 of seed 7 (a selection seed): the flange starts above the sphere and the
    // goal lies below it, so the reference's via point over the sphere is passed at once
    // and the arm sits on the sphere (0.57 m from the goal at the end of the closed loop,
    // measured). The expert's roll-outs choose another side, and the closed loop ends at
    // the goal (measured 0.5 cm) without touching the sphere.
    let setup = setup();
    let episode = episodes(&setup, TaskKind::Obstacle, GoalRegion::Training, 2, 7)
        .pop()
        .unwrap();
    let sphere = episode.goal.obstacle.expect("an obstacle task");
    let reference = episode.via.expect("the reference's via point");
    assert!(
        (reference[2] - sphere.centre[2] - sphere.radius - learning::datagen::FLANGE_CLEARANCE_M)
            .abs()
            < 1e-12,
        "the reference's via point is straight over the sphere"
    );
    let mut expert = planner(&setup, PlannerKind::Expert, TaskKind::Obstacle);
    assert_reaches_round_the_sphere(&setup, &mut expert, &episode);
    // Its choice is not the reference's, and with the reference's alone its roll-out (the
    // QP's dynamics) ends far from the goal.
    // The expert's own solver: the planner's QP and Cartesian rows.
    let step = setup
        .mpc_step(&network(TaskKind::Obstacle), TaskKind::Obstacle)
        .unwrap();
    let mut solver = learning::bilevel::BilevelSolver::new(
        &setup.robot,
        step.spec().clone(),
        setup.surfaces,
        learning::bilevel::BilevelConfig {
            safety: step.safety(),
            ..Default::default()
        },
    )
    .unwrap();
    let mut task =
        learning::bilevel::TaskLoss::for_goal(&episode.goal, &setup.robot, setup.surfaces).unwrap();
    let start = shm_schema::messages::RobotState {
        q: episode.start_q,
        ..Default::default()
    };
    let chosen = evaluation::planners::expert_via(
        &mut solver,
        &setup.robot,
        &mut task,
        &episode.goal,
        &setup.surfaces,
        &start,
        episode.seed,
    )
    .unwrap();
    assert_ne!(chosen, Some(reference));
    task.via_point = Some(reference);
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(episode.seed);
    let over = solver
        .run_task(
            &setup.robot,
            &mut task,
            &episode.start_q,
            &[0.0; 7],
            &mut rng,
        )
        .unwrap();
    assert!(
        over.final_distance > 0.2,
        "over the sphere: {:.3} m",
        over.final_distance
    );
}

#[test]
fn the_detour_expert_goes_round_the_sphere_where_the_reference_via_point_leads_nowhere() {
    // Episode 4 of seed 7 (a selection seed): with the reference's via point over the
    // sphere the expert ended 0.56 m from the goal (measured, 2026-12-21); the detour rule,
    // from the present positions alone, ended at the goal (measured 0.003 cm).
    let setup = setup();
    let episode = episodes(&setup, TaskKind::Obstacle, GoalRegion::Training, 5, 7)
        .pop()
        .unwrap();
    assert_eq!(episode.index, 4);
    let reference = episode.via.expect("the reference's via point");
    let start_via = evaluation::planners::detour_via(
        &setup.robot,
        &episode.goal,
        &setup.surfaces,
        &episode.start_q,
    )
    .expect("the straight way crosses the sphere");
    assert!(
        (nalgebra::Vector3::from(start_via) - nalgebra::Vector3::from(reference)).norm() > 0.05,
        "the detour starts over the sphere, as the reference does"
    );
    let mut expert = EvalPlanner::new(
        PlannerKind::Expert,
        setup
            .mpc_step(&network(TaskKind::Obstacle), TaskKind::Obstacle)
            .unwrap(),
        setup.robot.clone(),
        setup.surfaces,
        PlannerTuning {
            via_rule: evaluation::planners::ViaRule::Detour,
            ..PlannerTuning::default()
        },
    )
    .unwrap();
    assert_reaches_round_the_sphere(&setup, &mut expert, &episode);
}

/// Runs the obstacle `episode` for 6 s in the plant's scene with its sphere in it (as
/// `vocam eval` runs it) and asserts that the flange ends within 5 cm of the goal without
/// a watched frame entering the sphere or a contact.
fn assert_reaches_round_the_sphere(
    setup: &EvalSetup,
    planner: &mut EvalPlanner,
    episode: &Episode,
) {
    let scene = scenario_of(episode, &setup.scene).apply_to_scene(&setup.scene);
    let model = scene_model(&setup.urdf, &scene).unwrap();
    let o = run_episode(
        &model,
        &scene,
        &setup.robot,
        &setup.controller,
        &settings(6.0),
        planner,
        episode,
        None,
    )
    .unwrap();
    assert!(
        o.final_distance < 0.05,
        "ended {:.3} m from the goal",
        o.final_distance
    );
    assert!(o.min_clearance > 0.0, "clearance {}", o.min_clearance);
    assert_eq!(o.safety.contact_steps_total(), 0);
}

#[test]
fn a_dagger_set_made_without_merge_loads_back_for_training() {
    // `vocam dagger` without `--merge` wrote NaN as the set's mean final distance (it has
    // no bi-level tasks), JSON's null, and `vocam train` could not read the file back.
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        dagger: evaluation::aggregate::DaggerArgs,
    }
    let r = repo();
    let out = std::env::temp_dir().join(format!("vocam-dagger-{}.safetensors", std::process::id()));
    let path = |p: &str| r.join(p).display().to_string();
    let cli = <Cli as clap::Parser>::try_parse_from([
        "dagger".to_string(),
        "--task".into(),
        "reach".into(),
        "--model".into(),
        path("models/qpnet-reach.safetensors"),
        "--episodes".into(),
        "2".into(),
        "--seconds".into(),
        "0.4".into(),
        "--seed".into(),
        "5".into(),
        "--out".into(),
        out.display().to_string(),
        "--urdf".into(),
        path("assets/iiwa14.urdf"),
        "--planner-config".into(),
        path("assets/planner.toml"),
        "--controller-config".into(),
        path("assets/controller.toml"),
        "--scene".into(),
        path("assets/scene.toml"),
    ])
    .unwrap();
    cli.dagger.run().unwrap();
    let set = learning::dataset::Dataset::load(&out).unwrap();
    std::fs::remove_file(&out).unwrap();
    // 20 planner steps per episode at 50 Hz, every 10th labelled.
    assert_eq!(set.meta.samples, 4);
    assert_eq!(set.meta.mean_final_distance, None);
    assert_eq!(set.meta.generation["dagger"]["episodes"], 2);
}
