//! The vision QPNet's data set: each kept sample is the reaching sample's state and expert
//! costs with the goal replaced by the committed encoder's embedding of the scene (the
//! cube at the goal), the encoder's cube estimate is near the goal, samples with the cube
//! out of view are left out, a cube the hand hides gets a remembered sighting (the cube
//! seen with the arm at another posture), the set records the encoder's hash and saves and loads as a
//! vision set; a vision set is refused as the input of another.

use imaging::vision_set::{VisionSetSettings, vision_set};
use learning::dataset::{Dataset, DatasetMeta};
use perception::encoder::Encoder;
use plant_sim::scene::SceneConfig;
use trajectory_qp::qp::QpSpec;
// The committed encoder's p95 on held-out unoccluded images: its estimates of cubes in
// view lie within this of the goal.
use vocam_tests::{ENCODER_P95_M, repo};

/// Seed 1, perception's threshold 0.5, `remember_attempts` postures for a hidden cube.
fn settings(remember_attempts: usize) -> VisionSetSettings {
    VisionSetSettings {
        seed: 1,
        min_visibility: 0.5,
        remember_attempts,
    }
}

/// A reaching set of `goals` from the plant's default posture, with recognisable targets.
fn reaching_set(goals: &[[f64; 3]]) -> Dataset {
    let q0 = plant_sim::scenario::DEFAULT_INITIAL_Q;
    let samples: Vec<_> = goals.iter().map(|g| (q0, *g)).collect();
    reaching_set_at(&samples)
}

/// A reaching set of (posture, goal) samples, with recognisable targets.
fn reaching_set_at(samples: &[([f64; 7], [f64; 3])]) -> Dataset {
    let spec = QpSpec::default();
    let tw = 2 * spec.vars();
    let mut inputs = Vec::new();
    let mut targets = Vec::new();
    for (i, (q, g)) in samples.iter().enumerate() {
        inputs.extend_from_slice(q);
        inputs.extend((0..7).map(|j| 0.01 * (i + j) as f64));
        inputs.extend_from_slice(g);
        targets.extend((0..tw).map(|k| (1000 * i + k) as f64));
    }
    Dataset {
        meta: DatasetMeta {
            samples: samples.len(),
            mean_final_distance: Some(0.0),
            ..DatasetMeta::new("reach", &spec, 0)
        },
        inputs,
        targets,
    }
}

#[test]
fn embeddings_replace_the_goals_and_the_unseen_samples_are_left_out() {
    let encoder = Encoder::load(&repo().join("models/encoder.safetensors")).unwrap();
    let scene = SceneConfig::from_file(repo().join("assets/scene.toml")).unwrap();
    let urdf = repo().join("assets/iiwa14.urdf");
    // In view of the camera, and one far behind it (out of the image).
    let goals = [
        [0.55, 0.3, 0.45],
        [0.6, -0.2, 0.5],
        [0.45, 0.1, 0.4],
        [-3.0, 3.0, 0.5],
    ];
    let set = reaching_set(&goals);
    let (vision, counts) = vision_set(&set, &encoder, &urdf, &scene, settings(8), || ()).unwrap();
    assert_eq!(counts.not_visible, 1, "{counts:?}");
    assert_eq!(counts.kept, 3);
    assert!(
        counts.mean_estimate_error_m < ENCODER_P95_M,
        "the encoder's estimates {:.3} m from the goals on average (its p95: {ENCODER_P95_M} m)",
        counts.mean_estimate_error_m
    );
    let embedding = vision.meta.embedding.expect("a vision set");
    assert_eq!(embedding.width, encoder.meta.embedding_len());
    assert_eq!(embedding.encoder_hash, encoder.file_hash);
    assert_ne!(encoder.file_hash, 0);
    let (iw, tw) = (vision.meta.input_width(), vision.meta.target_width());
    assert_eq!(iw, 14 + embedding.width);
    assert_eq!(vision.meta.samples, 3);
    for k in 0..3 {
        // Kept in order: the state and the expert's costs unchanged.
        assert_eq!(
            vision.inputs[k * iw..k * iw + 14],
            set.inputs[k * 17..k * 17 + 14]
        );
        assert_eq!(
            vision.targets[k * tw..(k + 1) * tw],
            set.targets[k * tw..(k + 1) * tw]
        );
        let e = &vision.inputs[k * iw + 14..(k + 1) * iw];
        assert!(e.iter().all(|x| x.is_finite()), "finite features");
        assert!(e.iter().any(|x| *x != 0.0), "an embedding, not zeros");
    }
    // Different scenes, different embeddings.
    assert_ne!(vision.inputs[14..iw], vision.inputs[iw + 14..2 * iw]);

    let dir = std::env::temp_dir().join(format!("vocam-vision-set-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("vision.safetensors");
    vision.save(&path).unwrap();
    let loaded = Dataset::load(&path).unwrap();
    assert_eq!(loaded, vision);
    let err = vision_set(&loaded, &encoder, &urdf, &scene, settings(0), || ())
        .expect_err("a vision set is not a reaching set");
    assert!(err.to_string().contains("already a vision set"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_cube_the_hand_hides_is_seen_with_the_arm_at_another_posture() {
    let encoder = Encoder::load(&repo().join("models/encoder.safetensors")).unwrap();
    let scene = SceneConfig::from_file(repo().join("assets/scene.toml")).unwrap();
    let urdf = repo().join("assets/iiwa14.urdf");
    let robot = robot_model::Model::from_urdf_file(&urdf).unwrap();
    // The arm turned to the left and leaning forward, the cube 3 cm inside its hand (in the
    // training region): the camera sees none of it (0% of its pixels). With the arm at the
    // default posture, all of it. (Leaning forward: upright, the hand holds the cube at
    // z = 0.60 m, the region's top edge, where the encoder of 2026-12-24 judges the whole
    // cube hidden, visibility 0.36; MODELS.md, issue 30, third part.)
    let q0 = plant_sim::scenario::DEFAULT_INITIAL_Q;
    let mut turned = q0;
    turned[0] += 1.0;
    turned[1] += 0.3;
    let mut data = robot_model::Data::new(&robot);
    robot_model::forward_kinematics(&robot, &mut data, &turned);
    let hand = data.frame_in_world[robot.tip_frame().0];
    let in_hand: [f64; 3] =
        (hand.translation - hand.rotation * nalgebra::Vector3::z() * 0.03).into();
    let set = reaching_set_at(&[(turned, in_hand), (q0, [0.55, -0.3, 0.45])]);

    let (_, never) = vision_set(&set, &encoder, &urdf, &scene, settings(0), || ()).unwrap();
    assert_eq!(
        (never.kept, never.remembered, never.not_visible),
        (1, 0, 1),
        "{never:?}"
    );
    let (vision, remembered) =
        vision_set(&set, &encoder, &urdf, &scene, settings(8), || ()).unwrap();
    assert_eq!(
        (
            remembered.kept,
            remembered.remembered,
            remembered.not_visible
        ),
        (2, 1, 0),
        "{remembered:?}"
    );
    // The hidden sample keeps its own state (the turned arm) and targets.
    let iw = vision.meta.input_width();
    assert_eq!(vision.inputs[..14], set.inputs[..14]);
    assert_eq!(
        vision.targets[..vision.meta.target_width()],
        set.targets[..vision.meta.target_width()]
    );
    assert!(vision.inputs[14..iw].iter().all(|x| x.is_finite()));
}
