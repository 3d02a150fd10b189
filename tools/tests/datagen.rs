//! `vocam datagen` end to end on a tiny set: the file is written whole and loads back with
//! its metadata, a seed repeats it byte for byte, and truncated or foreign files are
//! refused with the file named.

use std::path::{Path, PathBuf};

use planner::bilevel::BilevelConfig;
use planner::dataset::{Dataset, DatasetError};
use planner::qp::QpSpec;
use tools::datagen::{DatagenConfig, datagen};

fn model() -> robot_model::Model {
    robot_model::Model::from_urdf_file(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/iiwa14.urdf"),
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
        task: task.into(),
        samples: 40,
        seed: 3,
        chains: 2,
        spec: QpSpec::default(),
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
    assert!(matches!(err, DatasetError::Corrupt { .. }), "{err}");
    assert!(err.to_string().contains("cut.safetensors"));
    std::fs::write(&cut, b"not a data set").unwrap();
    assert!(matches!(
        Dataset::load(&cut).unwrap_err(),
        DatasetError::Corrupt { .. }
    ));
    assert!(matches!(
        Dataset::load(&dir.join("missing.safetensors")).unwrap_err(),
        DatasetError::Read { .. }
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
fn tasks_not_built_yet_are_refused_clearly() {
    let dir = temp_dir("refused");
    let err = datagen(&model(), &config("obstacle"), &dir.join("x.safetensors")).unwrap_err();
    assert!(
        err.to_string().contains("only 'reach' is implemented"),
        "{err}"
    );
    assert!(!dir.join("x.safetensors").exists());
    std::fs::remove_dir_all(&dir).unwrap();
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
    let train_cfg = planner::qpnet::TrainConfig {
        epochs: 3,
        batch_size: 16,
        learning_rate: 1e-3,
        validation_fraction: 0.2,
        seed: 1,
    };
    let mut epochs = Vec::new();
    let mut net = planner::qpnet::train(&set, &train_cfg, |e| epochs.push(*e)).unwrap();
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
    let spec = QpSpec::default();
    let mut loaded = planner::qpnet::QpNet::load(&model_path, &spec, "reach").unwrap();
    // The loaded network predicts what the trained one does, and its output drives the QP.
    let input = &set.inputs[..17];
    let (mut a, mut b) = (vec![0.0; 238], vec![0.0; 238]);
    net.predict(input, &mut a);
    loaded.predict(input, &mut b);
    assert_eq!(a, b);
    let qp = planner::condensed::CondensedQp::new(spec.clone()).unwrap();
    let solution = qp
        .solve(&input[..7], &input[7..14], &b[..119], &b[119..])
        .unwrap();
    assert!(solution.x.iter().all(|x| x.is_finite()));

    // A model for another QP is refused with the field named.
    let other = QpSpec {
        steps: 6,
        ..QpSpec::default()
    };
    let err = planner::qpnet::QpNet::load(&model_path, &other, "reach").unwrap_err();
    assert!(
        err.to_string().contains("steps is 5 in the model, 6 here"),
        "{err}"
    );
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
