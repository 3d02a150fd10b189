//! The classical camera baseline (`colour`) in `vocam eval`'s closed loop: it places the
//! cube in the plant's rendered frames by colour and depth, and the motion-capture network
//! planning to that estimate ends where the same network ends with the true goal, to about
//! the pixel grid's resolution; it plans from the camera (refusing while the cube is hidden
//! and not remembered), not from the goal.

use std::path::{Path, PathBuf};

use evaluation::eval::{EvalPlan, EvalSetup, VisionFiles, evaluate};
use evaluation::planners::{PlannerKind, PlannerTuning};
use learning::datagen::GoalRegion;
use planner::goal::TaskKind;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

#[test]
fn the_colour_baseline_reaches_where_the_network_reaches_with_the_true_goal() {
    let r = repo();
    let setup = EvalSetup::load(
        &r.join("assets/iiwa14.urdf"),
        &r.join("assets/planner.toml"),
        &r.join("assets/controller.toml"),
        &r.join("assets/scene.toml"),
    )
    .unwrap();
    let plan = EvalPlan {
        task: TaskKind::Reach,
        region: GoalRegion::Training,
        targets: 8,
        expert_targets: None,
        tuning: PlannerTuning::default(),
        seed: 41,
        pushes: false,
        moving: false,
        model: r.join(TaskKind::Reach.default_model()),
        rate_hz: 50.0,
        seconds: 4.0,
        planners: vec![PlannerKind::Network, PlannerKind::Colour],
        vision: Some(VisionFiles {
            model: r.join("models/qpnet-vision.safetensors"),
            encoder: r.join("models/encoder.safetensors"),
            perception_config: r.join("assets/perception.toml"),
        }),
    };
    let report = evaluate(&setup, &plan).unwrap();
    let (network, colour) = (&report.outcomes[0], &report.outcomes[1]);
    assert_eq!(colour.len(), 8);
    let mut sum_cm = 0.0;
    for (n, c) in network.iter().zip(colour) {
        let (n_cm, c_cm) = (100.0 * n.final_distance, 100.0 * c.final_distance);
        // Measured on this seed: within 1.6 cm of the network's own end in every episode
        // (the pixel is 2.4 cm at the workspace; 64x64 frames).
        assert!(
            (c_cm - n_cm).abs() < 3.0,
            "episode {}: the baseline ends {c_cm:.2} cm from the goal, the network {n_cm:.2} cm",
            c.index
        );
        assert!(c.plans > 0, "episode {}: no plan from the camera", c.index);
        sum_cm += c_cm;
    }
    assert!(sum_cm / 8.0 < 3.0, "mean {:.2} cm", sum_cm / 8.0);
    // Near the goal the hand hides the cube: the baseline refuses some plans (after the
    // memory's time), which a planner given the goal never does.
    let refused: u64 = colour
        .iter()
        .flat_map(|o| o.refusals.iter().map(|(_, n)| n))
        .sum();
    assert!(refused > 0, "the baseline never lost sight of the cube");
    assert!(network.iter().all(|o| o.refusals.is_empty()));
}
