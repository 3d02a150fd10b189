//! The planner's joint ranges against the plant's collision geometry: at every joint-6
//! angle the planner may plan to (its knot limits, from `assets/planner.toml`), plus a
//! tracking tolerance, no link of the arm touches another; just past the URDF's own
//! limit's reach they do (so the check can fail). The contact between links 5 and 7
//! depends on q6 alone (link 7's cylinder is symmetric about joint 7's axis), and the
//! postures below vary the rest.

use planner::config::PlannerConfig;
use plant_sim::plant::Plant;
use plant_sim::scenario::Scenario;
use plant_sim::scene::{SceneConfig, scene_model};
use shm_schema::messages::contact;
use vocam_tests::repo;

/// How far past a knot limit the tracked arm may get (rad): the controller's tracking
/// error and a brake stop's overshoot are a few mrad here.
const TRACKING_TOLERANCE: f64 = 0.03;

#[test]
fn the_planners_joint_6_range_keeps_link_7_off_link_5() {
    let scene = SceneConfig::from_file(repo().join("assets/scene.toml")).unwrap();
    let model = scene_model(&repo().join("assets/iiwa14.urdf"), &scene).unwrap();
    let robot = robot_model::Model::from_urdf_file(repo().join("assets/iiwa14.urdf")).unwrap();
    let config = PlannerConfig::from_file(repo().join("assets/planner.toml")).unwrap();
    let limits = config.qp_spec(&robot).unwrap().knot_limits.unwrap();
    let self_contact = |posture: [f64; 7]| {
        let mut scenario = Scenario::hold(&scene);
        scenario.initial_q = posture;
        let plant = Plant::new(&model, &scene.plant, scenario, &robot.limits).unwrap();
        plant.state().contacts & (1 << contact::SELF) != 0
    };
    let postures = [
        [0.0, 0.5, 0.0, -1.2, 0.0, 0.0, 0.0],
        [0.8, 0.9, -0.6, -1.6, 1.2, 0.0, 2.0],
        [-1.0, 0.2, 1.0, -0.6, -2.0, 0.0, -1.5],
    ];
    let (lo, hi) = (
        limits.q_min[5] - TRACKING_TOLERANCE,
        limits.q_max[5] + TRACKING_TOLERANCE,
    );
    for posture in postures {
        for k in 0..=400 {
            let mut q = posture;
            q[5] = lo + (hi - lo) * k as f64 / 400.0;
            assert!(!self_contact(q), "self-contact at q = {q:?}");
        }
        // Inside the URDF's limit of 2.0944 rad, past the planner's range: they touch.
        for q6 in [2.07, -2.07] {
            let mut q = posture;
            q[5] = q6;
            assert!(self_contact(q), "no self-contact at q = {q:?}");
        }
    }
}
