//! The classical camera baseline (`colour`) in `vocam eval`'s closed loop: it places the
//! cube in the plant's rendered frames by colour and depth, and the motion-capture network
//! planning to that estimate ends where the same network ends with the true goal, to about
//! the pixel grid's resolution; it plans from the camera (refusing while the cube is hidden
//! and not remembered), not from the goal, and follows a cube that moves while the arm
//! reaches. The network planning to the committed encoder's estimate (`encoder-goal`) ends
//! within the encoder's measured accuracy.

use evaluation::eval::{EvalPlan, VisionFiles, evaluate};
use evaluation::planners::{PlannerKind, PlannerTuning};
use learning::datagen::GoalRegion;
use planner::goal::TaskKind;

mod common;
use common::{repo, setup};

/// `planners` on `targets` reaching episodes of seed 41.
fn plan_of(
    planners: Vec<PlannerKind>,
    targets: usize,
    moving_cube: bool,
    seconds: f64,
) -> EvalPlan {
    let r = repo();
    EvalPlan {
        task: TaskKind::Reach,
        region: GoalRegion::Training,
        targets,
        expert_targets: None,
        tuning: PlannerTuning::default(),
        seed: 41,
        pushes: false,
        moving: false,
        moving_cube,
        model: r.join(TaskKind::Reach.default_model()),
        rate_hz: 50.0,
        seconds,
        planners,
        vision: Some(VisionFiles {
            model: r.join("models/qpnet-vision.safetensors"),
            encoder: r.join("models/encoder.safetensors"),
            perception_config: r.join("assets/perception.toml"),
        }),
    }
}

/// The network and the colour baseline on `targets` reaching episodes of seed 41.
fn plan(targets: usize, moving_cube: bool, seconds: f64) -> EvalPlan {
    plan_of(
        vec![PlannerKind::Network, PlannerKind::Colour],
        targets,
        moving_cube,
        seconds,
    )
}

#[test]
fn the_colour_baseline_reaches_where_the_network_reaches_with_the_true_goal() {
    let report = evaluate(&setup(), &plan(8, false, 4.0)).unwrap();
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

#[test]
fn the_colour_baseline_follows_a_moving_cube_it_sees() {
    // The cube glides to a second goal while the arm reaches: the baseline can end there
    // only by seeing it move (the plan's goal comes from the frames alone).
    let report = evaluate(&setup(), &plan(4, true, 6.0)).unwrap();
    let (network, colour) = (&report.outcomes[0], &report.outcomes[1]);
    // Measured on this seed: 1.71, 3.68, 1.23 and 0.71 cm from the moved cube (the network
    // given its position: 0.89, 0.11, 0.61, 0.05), each second goal at least 9.8 cm from
    // the first. A baseline that kept the first sighting, or lost the cube, ends far off.
    let mut sum_cm = 0.0;
    for (n, c) in network.iter().zip(colour) {
        let (n_cm, c_cm) = (100.0 * n.final_distance, 100.0 * c.final_distance);
        assert!(
            c_cm < 5.0,
            "episode {}: the baseline ends {c_cm:.2} cm from the moved cube (the network {n_cm:.2} cm)",
            c.index
        );
        assert!(c.judged_frames > 0);
        sum_cm += c_cm;
    }
    assert!(sum_cm / 4.0 < 3.0, "mean {:.2} cm", sum_cm / 4.0);
    let first_goals = evaluation::episodes::draw_episodes(
        TaskKind::Reach,
        GoalRegion::Training,
        4,
        41,
        evaluation::episodes::EpisodeExtras {
            moving_cube: true,
            ..Default::default()
        },
        &setup().robot,
        &setup().surfaces,
    );
    for (c, e) in colour.iter().zip(&first_goals) {
        let moved = nalgebra::Vector3::from(c.goal) - nalgebra::Vector3::from(e.goal_position);
        assert!(
            moved.norm() > 0.09,
            "episode {}: the cube moved only {:.3} m",
            c.index,
            moved.norm()
        );
    }
}

#[test]
fn the_network_reaches_the_encoders_estimate_to_the_encoders_accuracy() {
    // `encoder-goal`: the motion-capture network planning to the committed encoder's cube
    // estimate. Measured on this seed (release): 1.90-5.43 cm from the goal, mean 3.57 cm
    // (the network with the true goal: 0.06-5.42 cm). Each end is bound by the network's
    // own plus the encoder's p95 on held-out unoccluded images (8.72 cm, MODELS.md).
    let report = evaluate(
        &setup(),
        &plan_of(
            vec![PlannerKind::Network, PlannerKind::EncoderGoal],
            8,
            false,
            4.0,
        ),
    )
    .unwrap();
    let (network, estimate) = (&report.outcomes[0], &report.outcomes[1]);
    let mut sum_cm = 0.0;
    for (n, e) in network.iter().zip(estimate) {
        let (n_cm, e_cm) = (100.0 * n.final_distance, 100.0 * e.final_distance);
        assert!(
            e_cm < n_cm + 8.72,
            "episode {}: {e_cm:.2} cm from the goal through the encoder, the network {n_cm:.2} cm",
            e.index
        );
        assert!(e.plans > 0 && e.judged_frames > 0, "episode {}", e.index);
        sum_cm += e_cm;
    }
    assert!(sum_cm / 8.0 < 5.0, "mean {:.2} cm", sum_cm / 8.0);
}
