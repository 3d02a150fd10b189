//! `vocam datagen` end to end on a tiny set: the file is written whole and loads back with
//! its metadata, a seed repeats it byte for byte, and truncated or foreign files are
//! refused with the file named.

mod common;

use std::path::{Path, PathBuf};

use common::{planner_spec, surfaces};
use learning::bilevel::BilevelConfig;
use learning::bilevel::TaskLoss;
use learning::datagen::{
    DatagenConfig, Q_NOMINAL, datagen, random_goal, random_start, sample_goal,
};
use learning::dataset::Dataset;
use learning::task::ObstacleBarrier;
use planner::goal::Goal;
use planner::goal::TaskKind;
use rand::SeedableRng;
use rand::rngs::StdRng;
use tensor_file::TensorFileError;
use trajectory_qp::qp::QpSpec;

fn model() -> robot_model::Model {
    robot_model::Model::from_urdf_file(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/iiwa14.urdf"),
    )
    .unwrap()
}

fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vocam-datagen-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn config(task: &str) -> DatagenConfig {
    DatagenConfig {
        task: TaskKind::parse(task).unwrap(),
        samples: 40,
        seed: 3,
        chains: 2,
        spec: planner_spec(&model()),
        surfaces: surfaces(),
        bilevel: BilevelConfig::default(),
    }
}

#[test]
fn a_tiny_data_set_is_generated_loaded_and_repeated() {
    let dir = temp_dir("tiny");
    let model = model();
    let a = dir.join("a.safetensors");
    let b = dir.join("b.safetensors");
    let summary = datagen(&model, &config("reach"), &a).unwrap();
    assert_eq!(summary.accepted_tasks, 2, "one accepted task per chain");
    assert!(!summary.interrupted);
    assert!(summary.mean_final_distance < 0.05);
    datagen(&model, &config("reach"), &b).unwrap();
    assert_eq!(
        std::fs::read(&a).unwrap(),
        std::fs::read(&b).unwrap(),
        "same seed, same bytes"
    );

    let set = Dataset::load(&a).unwrap();
    assert_eq!(set.meta.samples, 40);
    assert_eq!(set.meta.task, "reach");
    assert_eq!(set.meta.input_width(), 17);
    assert_eq!(set.meta.target_width(), 238);
    assert_eq!(set.inputs.len(), 40 * 17);
    assert_eq!(set.targets.len(), 40 * 238);
    assert_eq!(set.meta.generation["chains"], 2);
    // Samples of one task share its goal and follow each other in time.
    assert_eq!(set.inputs[14..17], set.inputs[17 + 14..17 + 17]);
    // No temporary file left behind.
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.contains("partial")), "{names:?}");

    // A truncated copy is refused with its name, not a panic.
    let bytes = std::fs::read(&a).unwrap();
    let cut = dir.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = Dataset::load(&cut).unwrap_err();
    assert!(matches!(err, TensorFileError::Place { .. }), "{err}");
    assert!(err.to_string().contains("cut.safetensors"));
    std::fs::write(&cut, b"not a data set").unwrap();
    assert!(matches!(
        Dataset::load(&cut).unwrap_err(),
        TensorFileError::NotSafetensors { .. }
    ));
    assert!(matches!(
        Dataset::load(&dir.join("missing.safetensors")).unwrap_err(),
        TensorFileError::Read { .. }
    ));
    // Another format tag is refused by name.
    let mut other = set.clone();
    other.meta.format = "vocam.qpnet-dataset/v0".into();
    let foreign = dir.join("foreign.safetensors");
    other.save(&foreign).unwrap();
    let err = Dataset::load(&foreign).unwrap_err();
    assert!(err.to_string().contains("vocam.qpnet-dataset/v0"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn obstacle_and_pose_data_sets_carry_their_goals() {
    let dir = temp_dir("tasks");
    let model = model();
    for (task, width) in [("obstacle", 21), ("pose", 23)] {
        let path = dir.join(format!("{task}.safetensors"));
        let summary = datagen(&model, &config(task), &path).unwrap();
        assert_eq!(
            summary.accepted_tasks, 2,
            "{task}: one accepted task per chain"
        );
        let set = Dataset::load(&path).unwrap();
        assert_eq!(set.meta.task, task);
        assert_eq!(set.meta.input_width(), width);
        assert_eq!(set.inputs.len(), 40 * width);
        for row in set.inputs.chunks_exact(width) {
            let features = &row[14..];
            let goal = Goal::from_features(TaskKind::parse(task).unwrap(), features);
            let mut back = vec![0.0; width - 14];
            goal.write_features(&mut back);
            let diff = back.iter().zip(features).map(|(a, b)| (a - b).abs());
            assert!(
                diff.fold(0.0, f64::max) < 1e-9,
                "{task}: features round trip"
            );
            if let Some(o) = goal.obstacle {
                assert!((0.1..0.15).contains(&o.radius), "radius {}", o.radius);
                let to_goal = (0..3).map(|k| (goal.position[k] - o.centre[k]).powi(2));
                assert!(to_goal.sum::<f64>().sqrt() > o.radius + 0.05);
            }
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn obstacle_tasks_go_around_a_sphere_that_a_plain_reach_goes_through() {
    // Obstacles sampled on the way: without the barrier the flange's path enters some of
    // them; with it (and the via point) none is ever entered and the goal is still reached.
    let model = model();
    let mut rng = StdRng::seed_from_u64(11);
    let mut solver = common::expert(&model);
    let (mut entered_without, mut reached) = (0, 0);
    let tasks = 4;
    for _ in 0..tasks {
        let (q, v) = random_start(&model, &mut rng);
        let (goal, via) = sample_goal(TaskKind::Obstacle, &model, &surfaces(), &q, &mut rng);
        let mut avoiding = TaskLoss::for_goal(&goal, &model, surfaces()).unwrap();
        avoiding.via_point = via;
        let with = solver
            .run_task(&model, &mut avoiding, &q, &v, &mut rng)
            .unwrap();
        assert!(
            with.min_clearance > 0.0,
            "entered the sphere by {}",
            -with.min_clearance
        );
        reached += usize::from(with.final_distance < 0.05);
        // The same goal as a plain reach, its path measured against the same sphere.
        let mut plain =
            TaskLoss::for_goal(&Goal::reach(goal.position), &model, surfaces()).unwrap();
        let without = solver
            .run_task(&model, &mut plain, &q, &v, &mut rng)
            .unwrap();
        let sphere = goal.obstacle.unwrap();
        let mut barrier =
            ObstacleBarrier::new(&model, vec![(sphere.centre, [sphere.radius; 3])]).unwrap();
        let spec = solver.spec().clone();
        let entered = without.steps.iter().any(|(_, _, step)| {
            (0..=spec.steps)
                .any(|t| barrier.clearance(&model, &step.x[spec.q(t, 0)..spec.q(t, 0) + 7]) < 0.0)
        });
        entered_without += usize::from(entered);
    }
    assert!(
        entered_without > 0,
        "no sampled obstacle was in the way of a plain reach"
    );
    assert!(
        reached >= tasks - 1,
        "{reached} of {tasks} obstacle tasks reached the goal"
    );
}

#[test]
fn the_pipeline_connects_data_to_a_trained_model_that_drives_the_qp() {
    let dir = temp_dir("pipeline");
    let model = model();
    let data_path = dir.join("data.safetensors");
    let mut cfg = config("reach");
    cfg.samples = 60;
    cfg.chains = 3;
    datagen(&model, &cfg, &data_path).unwrap();
    let set = Dataset::load(&data_path).unwrap();
    let train_cfg = learning::train::TrainConfig {
        epochs: 3,
        batch_size: 16,
        learning_rate: 1e-3,
        validation_fraction: 0.2,
        seed: 1,
        dropout: 0.5,
        final_lr_fraction: 0.1,
        ..Default::default()
    };
    let mut epochs = Vec::new();
    let mut net = learning::train::train(&set, &train_cfg, |e| epochs.push(*e)).unwrap();
    assert_eq!(epochs.len(), 3);
    assert!(
        epochs
            .iter()
            .all(|e| e.train_l1.is_finite() && e.validation_l1.is_finite())
    );
    assert!(
        net.meta.fold_error < 1e-4,
        "folding error {}",
        net.meta.fold_error
    );
    let model_path = dir.join("qpnet.safetensors");
    net.save(&model_path).unwrap();
    let spec = planner_spec(&model);
    let mut loaded = planner::qpnet::QpNet::load(&model_path, &spec, "reach").unwrap();
    // The loaded network predicts what the trained one does, and its output drives the QP.
    let input = &set.inputs[..17];
    let (mut a, mut b) = (vec![0.0; 238], vec![0.0; 238]);
    net.predict(input, &mut a);
    loaded.predict(input, &mut b);
    assert_eq!(a, b);
    let mut qp = planner::safety::SafeQp::new(
        &model,
        spec.clone(),
        surfaces(),
        planner::safety::SafetySettings::default(),
    )
    .unwrap();
    let solution = qp
        .solve(
            &model,
            &input[..7],
            &input[7..14],
            &b[..119],
            &b[119..],
            &[],
        )
        .unwrap();
    assert!(solution.x.iter().all(|x| x.is_finite()));

    // Distillation: a smaller student trained on the teacher's predictions for the same
    // inputs, saved with its own layers and loaded by the planner as any model is.
    let mut relabelled = set.clone();
    learning::train::relabel_with_teacher(&mut relabelled, &mut loaded).unwrap();
    assert_ne!(
        relabelled.targets, set.targets,
        "the labels are the teacher's now"
    );
    for (input, target) in relabelled
        .inputs
        .chunks(17)
        .zip(relabelled.targets.chunks(238))
    {
        loaded.predict(input, &mut b);
        assert_eq!(target, &b[..]);
    }
    let student_cfg = learning::train::TrainConfig {
        hidden: vec![24, 16],
        ..train_cfg.clone()
    };
    let student = learning::train::train(&relabelled, &student_cfg, |_| {}).unwrap();
    assert_eq!(student.meta.hidden, vec![24, 16]);
    let dims: Vec<(usize, usize)> = student.layers().iter().map(|l| (l.rows, l.cols)).collect();
    assert_eq!(dims, vec![(24, 17), (16, 24), (238, 16)]);
    let student_path = dir.join("student.safetensors");
    student.save(&student_path).unwrap();
    let mut student_loaded = planner::qpnet::QpNet::load(&student_path, &spec, "reach").unwrap();
    student_loaded.predict(input, &mut a);
    assert!(a.iter().all(|x| x.is_finite()));
    // A teacher for other inputs is refused with both widths named.
    let mut narrow = relabelled.clone();
    narrow.meta.task = "pose".into();
    let err = learning::train::relabel_with_teacher(&mut narrow, &mut loaded).unwrap_err();
    assert!(err.to_string().contains("17 inputs"), "{err}");

    // A model for another QP is refused with the field named.
    let other = QpSpec {
        steps: 6,
        ..spec.clone()
    };
    let err = planner::qpnet::QpNet::load(&model_path, &other, "reach").unwrap_err();
    assert!(
        err.to_string().contains("steps is 5 in the model, 6 here"),
        "{err}"
    );
    // So is one trained for other joint limits (here: none).
    let err = planner::qpnet::QpNet::load(&model_path, &QpSpec::default(), "reach").unwrap_err();
    assert!(err.to_string().contains("knot_limits"), "{err}");
    let err = planner::qpnet::QpNet::load(&model_path, &spec, "obstacle").unwrap_err();
    assert!(err.to_string().contains("task"), "{err}");
    // A truncated model is refused, not a panic.
    let bytes = std::fs::read(&model_path).unwrap();
    let cut = dir.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() - 1000]).unwrap();
    let err = planner::qpnet::QpNet::load(&cut, &spec, "reach").unwrap_err();
    assert!(err.to_string().contains("cut.safetensors"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn goals_lie_above_the_table_and_the_surface_barrier_keeps_the_experts_plans_above_it() {
    let model = model();
    let s = surfaces();
    let mut rng = StdRng::seed_from_u64(21);
    for _ in 0..5000 {
        let goal = random_goal(&s, &mut rng);
        assert!(s.is_clear(&goal.into()), "{goal:?} is below the margin");
    }
    // A goal 2 cm above the table top, inside the margin (the planner refuses such goals;
    // here it shows what the loss and the QP's rows do). With the barrier the expert's
    // plans keep every watched frame above the margin; without it, but with the QP's hard
    // rows, too; with neither they go down to the goal.
    let goal = Goal::reach([0.6, 0.1, s.table_top_z() + 0.02]);
    let solver = |rows: bool| {
        learning::bilevel::BilevelSolver::new(
            &model,
            common::planner_spec(&model),
            common::surfaces(),
            learning::bilevel::BilevelConfig {
                safety: planner::safety::SafetySettings {
                    enabled: rows,
                    ..Default::default()
                },
                ..Default::default()
            },
        )
        .unwrap()
    };
    let mut with = TaskLoss::for_goal(&goal, &model, s).unwrap();
    let kept = solver(false)
        .run_task(&model, &mut with, &Q_NOMINAL, &[0.0; 7], &mut rng)
        .unwrap();
    let mut without = TaskLoss::for_goal(&goal, &model, s).unwrap();
    without.surfaces.weight = 0.0;
    let held = solver(true)
        .run_task(&model, &mut without, &Q_NOMINAL, &[0.0; 7], &mut rng)
        .unwrap();
    let dived = solver(false)
        .run_task(&model, &mut without, &Q_NOMINAL, &[0.0; 7], &mut rng)
        .unwrap();
    eprintln!(
        "final distance with the barrier {:.3} m, with the rows alone {:.3} m, with neither {:.3} m",
        kept.final_distance, held.final_distance, dived.final_distance
    );
    assert!(
        !kept.below_surface,
        "the barrier let a knot below the margin"
    );
    assert!(!held.below_surface, "the rows let a knot below the margin");
    assert!(
        dived.below_surface,
        "without the barrier and the rows the plans stayed above anyway"
    );
    assert!(dived.final_distance < kept.final_distance);
}

#[test]
fn via_candidates_lie_outside_the_sphere_over_it_first_then_square_to_the_way() {
    use learning::datagen::{FLANGE_CLEARANCE_M, via_candidates};
    use nalgebra::Vector3;
    let surfaces = surfaces();
    let sphere = planner::goal::Sphere {
        centre: [0.6, 0.0, 0.6],
        radius: 0.12,
    };
    let centre = Vector3::from(sphere.centre);
    let distance = sphere.radius + FLANGE_CLEARANCE_M;
    // A level way and a steep one (from above the sphere to below it).
    for (start, goal) in [
        (Vector3::new(0.6, 0.4, 0.6), Vector3::new(0.6, -0.4, 0.6)),
        (Vector3::new(0.6, 0.0, 1.0), Vector3::new(0.6, 0.02, 0.35)),
    ] {
        let line = (goal - start).normalize();
        let candidates = via_candidates(&start, &goal, &sphere, &surfaces);
        assert!(candidates.len() >= 6, "{candidates:?}");
        // The reference's first: straight over the sphere.
        assert!((Vector3::from(candidates[0]) - (centre + Vector3::z() * distance)).norm() < 1e-12);
        for c in &candidates {
            let offset = Vector3::from(*c) - centre;
            assert!((offset.norm() - distance).abs() < 1e-9, "{c:?}");
            assert!(surfaces.is_clear(&Vector3::from(*c)), "{c:?}");
        }
        // The others square to the way, on every side of it.
        for c in &candidates[1..] {
            let offset = Vector3::from(*c) - centre;
            assert!(offset.dot(&line).abs() < 1e-9, "{c:?}");
        }
        let spread = candidates[1..]
            .iter()
            .map(|c| (Vector3::from(*c) - centre).normalize())
            .fold(Vector3::zeros(), |sum, d| sum + d)
            .norm();
        assert!(
            spread < 0.5 * candidates.len() as f64,
            "all on one side: {candidates:?}"
        );
    }
}

#[test]
fn the_detour_point_leads_round_the_flanges_side_of_the_sphere_until_the_way_is_clear() {
    use learning::datagen::{DETOUR_LEAD_RAD, FLANGE_CLEARANCE_M, detour_point};
    use nalgebra::Vector3;
    let surfaces = surfaces();
    let sphere = planner::goal::Sphere {
        centre: [0.6, 0.0, 0.5],
        radius: 0.12,
    };
    let centre = Vector3::from(sphere.centre);
    let radius = sphere.radius + FLANGE_CLEARANCE_M;
    let goal = Vector3::new(0.6, -0.4, 0.5);
    // A way that passes 30 cm over the sphere's centre is clear: aim at the goal.
    assert_eq!(
        detour_point(
            &Vector3::new(0.6, 0.4, 0.8),
            &Vector3::new(0.6, -0.4, 0.8),
            &sphere,
            &surfaces
        ),
        None
    );
    // From straight behind the sphere, a little to one side (+x): round that side.
    let mut flange = Vector3::new(0.62, 0.4, 0.5);
    let first = Vector3::from(detour_point(&flange, &goal, &sphere, &surfaces).unwrap());
    assert!(((first - centre).norm() - radius).abs() < 1e-9, "{first:?}");
    assert!(
        first.x > centre.x + 0.1,
        "not on the flange's side: {first:?}"
    );
    assert!(
        (first.z - centre.z).abs() < 0.01,
        "left the plane: {first:?}"
    );
    let to_goal = (goal - centre).normalize();
    let angle = |p: &Vector3<f64>| (p - centre).normalize().dot(&to_goal).acos();
    assert!(
        (angle(&first) - (angle(&flange) - DETOUR_LEAD_RAD)).abs() < 1e-6,
        "{} rad ahead, not {DETOUR_LEAD_RAD}",
        angle(&flange) - angle(&first)
    );
    // Following it, the point moves on round the sphere and lets go within a few steps.
    let mut steps = 0;
    while let Some(p) = detour_point(&flange, &goal, &sphere, &surfaces) {
        let p = Vector3::from(p);
        assert!(
            angle(&p) < angle(&flange) - 1e-3,
            "no progress at {flange:?}"
        );
        flange = p;
        steps += 1;
        assert!(steps <= 4, "the detour never ends");
    }
    assert!(steps >= 1);
    // Under the sphere near the table the flange's side is blocked: over the sphere instead.
    let low = planner::goal::Sphere {
        centre: [
            0.6,
            0.0,
            surfaces.table_top_z() + surfaces.margin_m() + 0.15,
        ],
        radius: 0.12,
    };
    let (low_centre, low_goal) = (
        Vector3::from(low.centre),
        Vector3::new(0.6, -0.4, low.centre[2]),
    );
    let under = Vector3::new(0.6, 0.4, low.centre[2] - 0.02);
    let p = Vector3::from(detour_point(&under, &low_goal, &low, &surfaces).unwrap());
    assert!(p.z > low_centre.z, "went under: {p:?}");
    assert!(surfaces.is_clear(&p));
}
