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
use trajectory_qp::qp::KnotLimits;
use vocam_tests::repo;

/// The shipped scene, its MuJoCo model, the robot and the planner's knot limits.
struct Shipped {
    scene: SceneConfig,
    model: mujoco_rs::wrappers::MjModel,
    robot: robot_model::Model,
    limits: KnotLimits,
}

fn shipped() -> Shipped {
    let scene = SceneConfig::from_file(repo().join("assets/scene.toml")).unwrap();
    let model = scene_model(&repo().join("assets/iiwa14.urdf"), &scene).unwrap();
    let robot = robot_model::Model::from_urdf_file(repo().join("assets/iiwa14.urdf")).unwrap();
    let config = PlannerConfig::from_file(repo().join("assets/planner.toml")).unwrap();
    let limits = config.qp_spec(&robot).unwrap().knot_limits.unwrap();
    Shipped {
        scene,
        model,
        robot,
        limits,
    }
}

/// How far past a knot limit the tracked arm may get (rad): the controller's tracking
/// error and a brake stop's overshoot are a few mrad here.
const TRACKING_TOLERANCE: f64 = 0.03;

#[test]
fn the_planners_joint_6_range_keeps_link_7_off_link_5() {
    let Shipped {
        scene,
        model,
        robot,
        limits,
    } = shipped();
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

/// Which of the arm's links touch one another at postures inside the planner's joint
/// ranges (plus the tracking tolerance), found with MuJoCo on the plant's geometry: every
/// such pair must be one the planner's Cartesian rows keep apart (a watched link of
/// `planner::safety::BASE_LINKS` against the base), or a plan could fold the arm onto
/// itself. The
/// postures are random, half of them with joint 6 near its limits (where link 7 folds onto
/// link 5), half with joints 2 and 4 folded hard (where the wrist comes back to the upper
/// arm).
#[test]
fn every_link_pair_that_can_touch_is_kept_apart_by_the_planner() {
    use mujoco_rs::prelude::MjtObjBase;
    use planner::obstacle::WATCHED_FRAMES;
    use planner::safety::{BASE_FRAME, BASE_LINKS};
    use rand::{Rng, SeedableRng};

    let Shipped { model, limits, .. } = shipped();
    let mut data = model.make_data();
    let arm_body = |name: &str| name.starts_with("iiwa_link_");
    let body_name = |b: i32| {
        model
            .id_to_name(MjtObjBase::mjOBJ_BODY, b as usize)
            .unwrap_or("?")
            .to_string()
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let mut touching: Vec<(String, String)> = Vec::new();
    for sample in 0..30_000 {
        let mut q: [f64; 7] = std::array::from_fn(|j| {
            rng.random_range(
                limits.q_min[j] - TRACKING_TOLERANCE..limits.q_max[j] + TRACKING_TOLERANCE,
            )
        });
        match sample % 4 {
            0 => {
                q[5] = if rng.random_bool(0.5) { 1.0 } else { -1.0 }
                    * rng.random_range(1.7..limits.q_max[5] + TRACKING_TOLERANCE)
            }
            1 => {
                q[1] = rng.random_range(1.6..limits.q_max[1] + TRACKING_TOLERANCE)
                    * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                q[3] = rng.random_range(1.6..limits.q_max[3] + TRACKING_TOLERANCE)
                    * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            }
            _ => {}
        }
        data.qpos_mut()[..7].copy_from_slice(&q);
        data.forward();
        for c in data.contact() {
            if c.exclude != 0 || c.dist > 0.0 {
                continue;
            }
            let (a, b) = (
                body_name(model.geom_bodyid()[c.geom1 as usize]),
                body_name(model.geom_bodyid()[c.geom2 as usize]),
            );
            if arm_body(&a) && arm_body(&b) {
                let pair = if a < b { (a, b) } else { (b, a) };
                if !touching.contains(&pair) {
                    touching.push(pair);
                }
            }
        }
    }
    touching.sort();
    let kept: Vec<(String, String)> = BASE_LINKS
        .iter()
        .map(|&l| {
            let (a, b) = (WATCHED_FRAMES[l].to_string(), BASE_FRAME.to_string());
            if a < b { (a, b) } else { (b, a) }
        })
        .collect();
    eprintln!("link pairs that touched: {touching:?}");
    assert!(
        !touching.is_empty(),
        "no posture folded the arm onto itself"
    );
    for pair in &touching {
        assert!(
            kept.contains(pair),
            "links {pair:?} touch inside the planner's ranges; the planner keeps {kept:?} apart"
        );
    }
}
