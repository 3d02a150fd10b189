//! The classical camera baseline (`colour`) in `vocam eval`'s closed loop: it places the
//! cube in the plant's rendered frames by colour and depth, and the motion-capture network
//! planning to that estimate ends where the same network ends with the true goal, to about
//! the pixel grid's resolution (except where a cube just over the goals' surface margin is
//! estimated under it and refused); it plans from the camera, not from the goal, and
//! follows a cube that moves while the arm reaches. The network planning to the committed
//! encoder's estimate (`encoder-goal`) ends within the encoder's measured accuracy.

use evaluation::eval::{EvalPlan, EvalSetup, VisionFiles, evaluate};
use evaluation::planners::{PlannerKind, PlannerTuning};
use learning::datagen::GoalRegion;
use planner::goal::TaskKind;
use vocam_tests::ENCODER_P95_M;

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

/// The width (m) of one pixel of the scene's camera at the distance of `p`.
fn pixel_at(setup: &EvalSetup, p: &[f64; 3]) -> f64 {
    let c = &setup.scene.camera;
    let k =
        plant_sim::camera::Intrinsics::from_fovy(c.width as usize, c.height as usize, c.fovy_deg);
    (nalgebra::Vector3::from(*p) - nalgebra::Vector3::from(c.position)).norm() / k.fy
}

#[test]
fn the_colour_baseline_reaches_where_the_network_reaches_with_the_true_goal() {
    let setup = setup();
    let report = evaluate(&setup, &plan(8, false, 4.0)).unwrap();
    let (network, colour) = (&report.outcomes[0], &report.outcomes[1]);
    assert_eq!(colour.len(), 8);
    // Measured on this seed (camera of 2026-12-24, in front of the table): 0.03-3.05 cm
    // from the network's own end, mean 1.05 cm, in the 7 episodes below; the pixel is
    // 2.5-3.2 cm at these goals (64x64 frames). Each within 1.5 pixels at its goal, the
    // mean within half a pixel at the workspace's centre.
    let mut excess_cm = Vec::new();
    let mut margin_holds = 0;
    for (n, c) in network.iter().zip(colour) {
        let (n_cm, c_cm) = (100.0 * n.final_distance, 100.0 * c.final_distance);
        assert!(c.plans > 0, "episode {}: no plan from the camera", c.index);
        let above_margin = setup.surfaces.clearance(&c.goal.into()) - setup.surfaces.margin_m();
        let too_low = c
            .refusals
            .iter()
            .any(|(why, _)| *why == planner::config::TOO_LOW);
        if too_low && above_margin < 0.02 {
            // A cube less than 2 cm over the goals' surface margin: an estimate a pixel
            // low is under it, and the planner refuses it (the arm holds short of the
            // cube). Measured: episode 3, 1.2 cm over the margin, ends 5.44 cm off (the
            // network 0.60 cm). This is the planner's rule, not the baseline's precision.
            margin_holds += 1;
            continue;
        }
        let bound_cm = 150.0 * pixel_at(&setup, &c.goal);
        assert!(
            (c_cm - n_cm).abs() < bound_cm,
            "episode {}: the baseline ends {c_cm:.2} cm from the goal, the network {n_cm:.2} cm (1.5 pixels: {bound_cm:.2} cm)",
            c.index
        );
        excess_cm.push(c_cm - n_cm);
    }
    let mean_excess = excess_cm.iter().sum::<f64>() / excess_cm.len() as f64;
    let half_pixel_cm = 50.0 * pixel_at(&setup, &[0.55, 0.0, 0.35]);
    assert!(
        mean_excess < half_pixel_cm,
        "the baseline ends {mean_excess:.2} cm farther than the network on average (half a pixel: {half_pixel_cm:.2} cm)"
    );
    // The baseline plans from the frames (every episode judged some), and its estimates
    // get refused where the true goal never is. (From this camera the hand hid the cube
    // long enough to refuse a plan in none of these episodes; from the earlier corner
    // camera it did.)
    assert!(colour.iter().all(|o| o.judged_frames > 0));
    assert_eq!(margin_holds, 1, "the episode by the margin is held");
    assert!(network.iter().all(|o| o.refusals.is_empty()));
}

#[test]
fn the_colour_baseline_follows_a_moving_cube_it_sees() {
    // The cube glides to a second goal while the arm reaches: the baseline can end there
    // only by seeing it move (the plan's goal comes from the frames alone).
    let report = evaluate(&setup(), &plan(4, true, 6.0)).unwrap();
    let (network, colour) = (&report.outcomes[0], &report.outcomes[1]);
    // Measured on this seed: 1.78, 3.98, 0.48 and 2.92 cm from the moved cube (the network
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
    // estimate. Measured on this seed: 0.75-8.02 cm from the goal, mean 3.89 cm (the
    // network with the true goal: 0.06-5.42 cm); at most 7.40 cm beyond the network's own
    // end (episode 3). Each end is bound by the network's own plus the encoder's p95 on
    // held-out unoccluded images (`vocam_tests::ENCODER_P95_M`).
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
            e_cm < n_cm + 100.0 * ENCODER_P95_M,
            "episode {}: {e_cm:.2} cm from the goal through the encoder, the network {n_cm:.2} cm",
            e.index
        );
        assert!(e.plans > 0 && e.judged_frames > 0, "episode {}", e.index);
        sum_cm += e_cm;
    }
    assert!(sum_cm / 8.0 < 5.0, "mean {:.2} cm", sum_cm / 8.0);
}
