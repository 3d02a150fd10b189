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
