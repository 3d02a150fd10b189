//! Fine-tuning through the QP: the task loss's gradient reaches the network, and a few
//! steps lower the task loss of the network's plans on the states it is trained on; the
//! tuned model says how it was made.

mod common;

use common::surfaces;
use learning::datagen::{random_goal, random_start};
use learning::dataset::{Dataset, DatasetMeta};
use learning::finetune::{FineTuneConfig, fine_tune};
use planner::goal::Goal;
use planner::qpnet::QpNet;
use rand::SeedableRng;
use rand::rngs::StdRng;

fn repo(path: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(path)
}

#[test]
fn fine_tuning_on_the_task_loss_lowers_it_on_the_states_it_is_trained_on() {
    let model = robot_model::Model::from_urdf_file(repo("assets/iiwa14.urdf")).unwrap();
    let spec = common::planner_spec(&model);
    let net = QpNet::load(&repo("models/qpnet-reach.safetensors"), &spec, "reach").unwrap();
    let surfaces = surfaces();
    let mut rng = StdRng::seed_from_u64(4);
    let samples = 40;
    let (mut inputs, mut targets) = (Vec::new(), Vec::new());
    let mut row = vec![0.0; net.meta.input_width];
    for _ in 0..samples {
        let (q, v) = random_start(&model, &mut rng);
        Goal::reach(random_goal(&surfaces, &mut rng)).write_input(&q, &v, &mut row);
        inputs.extend_from_slice(&row);
        // No labels are needed for the task loss (regression weight 0).
        targets.extend(std::iter::repeat_n(0.0, net.meta.output_width));
    }
    let learned = net.spec();
    let data = Dataset {
        meta: DatasetMeta {
            samples,
            mean_final_distance: Some(0.0),
            ..DatasetMeta::new("reach", &learned, 4)
        },
        inputs,
        targets,
    };
    let cfg = FineTuneConfig {
        epochs: 4,
        batch_size: 64,
        learning_rate: 1e-4,
        ..FineTuneConfig::default()
    };
    let mut epochs = Vec::new();
    let tuned = fine_tune(&net, &data, &model, surfaces, &cfg, |e| epochs.push(*e)).unwrap();
    assert_eq!(epochs.len(), 5, "the start and four epochs");
    // One batch per epoch: each epoch's training loss is the loss before its step.
    let (first, last) = (epochs[1].train_task_loss, epochs[4].train_task_loss);
    assert!(
        first.is_finite() && last < first,
        "task loss {first} -> {last}"
    );
    // The network's history gains this fine-tuning.
    assert_eq!(tuned.meta.refinements.len(), net.meta.refinements.len() + 1);
    assert!(
        tuned.meta.refinements.last().unwrap().contains("4 epochs"),
        "{:?}",
        tuned.meta.refinements
    );
    // The tuned network runs as the planner runs it.
    let mut tuned = tuned;
    let mut out = vec![0.0; tuned.meta.output_width];
    tuned.predict(&data.inputs[..tuned.meta.input_width], &mut out);
    assert!(out.iter().all(|x| x.is_finite()));
}
