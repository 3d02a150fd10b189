//! The vision QPNet's data set: each kept sample is the reaching sample's state and expert
//! costs with the goal replaced by the committed encoder's embedding of the scene (the
//! cube at the goal), the encoder's cube estimate is near the goal, samples with the cube
//! out of view are left out, the set records the encoder's hash and saves and loads as a
//! vision set; a vision set is refused as the input of another.

use std::path::{Path, PathBuf};

use imaging::vision_set::vision_set;
use learning::dataset::{DATASET_FORMAT, Dataset, DatasetMeta};
use perception::encoder::Encoder;
use plant_sim::scene::SceneConfig;
use trajectory_qp::qp::QpSpec;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A reaching set of `goals` from the plant's default posture, with recognisable targets.
fn reaching_set(goals: &[[f64; 3]]) -> Dataset {
    let spec = QpSpec::default();
    let tw = 2 * spec.vars();
    let q0 = plant_sim::scenario::DEFAULT_INITIAL_Q;
    let mut inputs = Vec::new();
    let mut targets = Vec::new();
    for (i, g) in goals.iter().enumerate() {
        inputs.extend_from_slice(&q0);
        inputs.extend((0..7).map(|j| 0.01 * (i + j) as f64));
        inputs.extend_from_slice(g);
        targets.extend((0..tw).map(|k| (1000 * i + k) as f64));
    }
    Dataset {
        meta: DatasetMeta {
            format: DATASET_FORMAT.into(),
            task: "reach".into(),
            samples: goals.len(),
            joints: spec.joints,
            steps: spec.steps,
            dt: spec.dt,
            a_max: spec.a_max.clone(),
            knot_limits: spec.knot_limits.clone(),
            seed: 0,
            accepted_tasks: 0,
            rejected_tasks: 0,
            mean_final_distance: 0.0,
            interrupted: false,
            generation: serde_json::Value::Null,
            embedding: None,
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
    let (vision, counts) = vision_set(&set, &encoder, &urdf, &scene, 1, 0.5, || ()).unwrap();
    assert_eq!(counts.not_visible, 1, "{counts:?}");
    assert_eq!(counts.kept, 3);
    assert!(
        counts.mean_estimate_error_m < 0.05,
        "the encoder's estimates {:.3} m from the goals on average",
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
        assert!(
            e.iter().all(|x| x.is_finite() && *x >= 0.0),
            "ReLU features"
        );
        assert!(e.iter().any(|x| *x > 0.0), "an embedding, not zeros");
    }
    // Different scenes, different embeddings.
    assert_ne!(vision.inputs[14..iw], vision.inputs[iw + 14..2 * iw]);

    let dir = std::env::temp_dir().join(format!("vocam-vision-set-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("vision.safetensors");
    vision.save(&path).unwrap();
    let loaded = Dataset::load(&path).unwrap();
    assert_eq!(loaded, vision);
    let err = vision_set(&loaded, &encoder, &urdf, &scene, 1, 0.5, || ())
        .expect_err("a vision set is not a reaching set");
    assert!(err.to_string().contains("already a vision set"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
