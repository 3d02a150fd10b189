//! The episodes of an evaluation, drawn from the seed alone (so every planner gets the same
//! ones): a start posture at rest (data generation's start distribution, the velocity set
//! to zero: an arm starts still), a goal of the task from the region (data generation's
//! sampler; `wide`: only beyond the training region), with `--pushes` one push per
//! episode while the arm should be holding at the goal, with `--moving` a second goal
//! the first one jumps to while the arm is on its way (the live scenarios' jumps), and
//! with `--moving-cube` the same second goal, the cube itself gliding there in the scene
//! (what the camera sees and motion capture measures).

use learning::datagen::{GoalRegion, random_start, sample_goal_in};
use planner::goal::TaskKind;
use planner::surfaces::SupportSurfaces;
use plant_sim::scenario::Push;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use robot_model::Model;

use crate::closed_loop::{Episode, GoalMove};

/// When a moving goal jumps: U(0.5, 2.0) s, while the arm is usually still moving (it comes
/// within 5 cm after about 1.2 s, RESULTS.md).
pub const GOAL_MOVE_S: (f64, f64) = (0.5, 2.0);
/// How fast a moving cube glides to its second goal (m/s), as a hand carries it ...
pub const CUBE_SPEED_M_S: f64 = 0.3;
/// ... or faster, so that it arrives within this (s) and the arm has time to settle
/// (it starts by 2 s; an episode lasts 6 s).
pub const CUBE_GLIDE_MAX_S: f64 = 2.5;

/// What an evaluation's episodes have besides a start and a goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EpisodeExtras {
    /// One push per episode.
    pub pushes: bool,
    /// The goal jumps once to a second one of the same region (reaching only).
    pub moving: bool,
    /// The cube glides to a second goal of the same region (reaching only).
    pub moving_cube: bool,
}

/// How pushes are drawn (one per episode): start U(3.0, 3.5) s, so the arm has reached
/// and is holding; duration U(0.05, 0.2) s; a force of U(20, 60) N in a direction uniform
/// on the sphere, at the centre of mass of one of links 3..7.
pub const PUSH_START_S: (f64, f64) = (3.0, 3.5);
pub const PUSH_DURATION_S: (f64, f64) = (0.05, 0.2);
pub const PUSH_FORCE_N: (f64, f64) = (20.0, 60.0);
pub const PUSH_LINKS: [&str; 5] = [
    "iiwa_link_3",
    "iiwa_link_4",
    "iiwa_link_5",
    "iiwa_link_6",
    "iiwa_link_7",
];

/// A random push (see the constants).
pub fn random_push(rng: &mut impl Rng) -> Push {
    let direction = loop {
        let d = nalgebra::Vector3::<f64>::from_fn(|_, _| rng.random_range(-1.0..1.0));
        let n = d.norm();
        if n > 0.1 && n <= 1.0 {
            break d / n;
        }
    };
    let force: nalgebra::Vector3<f64> =
        direction * rng.random_range(PUSH_FORCE_N.0..PUSH_FORCE_N.1);
    Push {
        start_s: rng.random_range(PUSH_START_S.0..PUSH_START_S.1),
        duration_s: rng.random_range(PUSH_DURATION_S.0..PUSH_DURATION_S.1),
        body: PUSH_LINKS[rng.random_range(0..PUSH_LINKS.len())].to_string(),
        force: force.into(),
        torque: [0.0; 3],
    }
}

/// `count` episodes of `task` from `seed`.
pub fn draw_episodes(
    task: TaskKind,
    region: GoalRegion,
    count: usize,
    seed: u64,
    extras: EpisodeExtras,
    robot: &Model,
    surfaces: &SupportSurfaces,
) -> Vec<Episode> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..count)
        .map(|index| {
            let (q, _) = random_start(robot, &mut rng);
            let (goal, via) = sample_goal_in(region, task, robot, surfaces, &q, &mut rng);
            let push = extras.pushes.then(|| random_push(&mut rng));
            let goal_move = ((extras.moving || extras.moving_cube) && task == TaskKind::Reach)
                .then(|| {
                    let at_s = rng.random_range(GOAL_MOVE_S.0..GOAL_MOVE_S.1);
                    let (second, _) = sample_goal_in(region, task, robot, surfaces, &q, &mut rng);
                    let way = nalgebra::Vector3::from(second.position)
                        - nalgebra::Vector3::from(goal.position);
                    GoalMove {
                        at_s,
                        duration_s: if extras.moving_cube {
                            (way.norm() / CUBE_SPEED_M_S).min(CUBE_GLIDE_MAX_S)
                        } else {
                            0.0
                        },
                        goal: second,
                        goal_position: second.position,
                    }
                });
            Episode {
                index,
                seed: rng.random(),
                start_q: std::array::from_fn(|j| q[j]),
                goal,
                goal_position: goal.position,
                via,
                push,
                goal_move,
            }
        })
        .collect()
}
