//! Whether a goal can be held at all, by geometry alone: a posture inside the QP's knot
//! joint limits that puts the flange within [`POSITION_TOLERANCE_M`] of the goal (a pose
//! goal: and within [`ROTATION_TOLERANCE_RAD`] of its orientation) with every watched link
//! keeping the planner's Cartesian margins from the table, the floor, the base and the
//! obstacle (`planner::safety::CartesianRows::posture_clearances`, the rows every plan
//! keeps).
//!
//! Searched by damped least-squares inverse kinematics from several starts (the episode's
//! start posture, the nominal one and seeded random ones), each iteration followed by a
//! step that pushes the links back out of their margins. A goal no start can hold is
//! unreachable for every planner, and the figures say how the planners did on the others;
//! found postures are proof, a miss is the search's verdict (it can miss a posture that
//! exists, never accept one that does not).

use planner::goal::Goal;
use planner::safety::CartesianRows;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use robot_model::Model;
use shm_schema::messages::JOINTS;

use crate::eval::EvalSetup;
use crate::ik::InverseKinematics;

/// A held posture's flange within this of the goal position (m).
pub const POSITION_TOLERANCE_M: f64 = 0.01;
/// ... and, for a pose goal, of its orientation (rad).
pub const ROTATION_TOLERANCE_RAD: f64 = 0.02;
/// Random starts besides the episode's and the nominal posture.
const RANDOM_STARTS: usize = 10;
const ITERATIONS: usize = 150;
/// The push-out step aims this far beyond a margin (m), so the IK step after it does not
/// put the link straight back.
const PUSH_BEYOND_M: f64 = 0.005;

/// The search's workspace (one per thread).
pub struct Reachability {
    rows: CartesianRows,
    ik: InverseKinematics,
    push: [f64; JOINTS],
}

impl Reachability {
    pub fn new(setup: &EvalSetup) -> anyhow::Result<Self> {
        Ok(Self {
            rows: CartesianRows::new(
                &setup.robot,
                &setup.spec,
                setup.surfaces,
                setup.planner.safety,
            )
            .map_err(|e| anyhow::anyhow!("the watched frames of the rows: {e:?}"))?,
            ik: InverseKinematics::new(&setup.robot, &setup.spec),
            push: [0.0; JOINTS],
        })
    }

    /// A posture that holds `goal` with every margin kept, if the search finds one
    /// (`start`: the episode's start posture; `seed` seeds the random starts).
    pub fn holding_posture(
        &mut self,
        model: &Model,
        goal: &Goal,
        start: &[f64; JOINTS],
        seed: u64,
    ) -> Option<[f64; JOINTS]> {
        let mut rng = StdRng::seed_from_u64(seed);
        let obstacles: Vec<_> = goal
            .obstacle
            .iter()
            .map(|s| (s.centre, [s.radius; 3]))
            .collect();
        for attempt in 0..RANDOM_STARTS + 2 {
            self.ik.q = match attempt {
                0 => start.to_vec(),
                1 => learning::datagen::Q_NOMINAL.to_vec(),
                _ => (0..JOINTS)
                    .map(|j| rng.random_range(self.ik.q_min[j]..self.ik.q_max[j]))
                    .collect(),
            };
            for _ in 0..ITERATIONS {
                self.ik.step(model, goal);
                self.push_out(model, &obstacles);
            }
            if self.holds(model, goal, &obstacles) {
                return Some(std::array::from_fn(|j| self.ik.q[j]));
            }
        }
        None
    }

    /// Whether the current posture holds `goal` with every margin kept.
    fn holds(&mut self, model: &Model, goal: &Goal, obstacles: &[([f64; 3], [f64; 3])]) -> bool {
        let error = self.ik.error(model, goal);
        let mut clear = true;
        self.rows
            .posture_clearances(model, &self.ik.q, obstacles, &mut |value, _| {
                clear &= value >= 0.0;
            });
        clear && error.position <= POSITION_TOLERANCE_M && error.rotation <= ROTATION_TOLERANCE_RAD
    }

    /// Moves the posture so that every link inside a margin (or within
    /// [`PUSH_BEYOND_M`] of it) gets that far beyond it, to first order.
    fn push_out(&mut self, model: &Model, obstacles: &[([f64; 3], [f64; 3])]) {
        self.push = [0.0; JOINTS];
        let push = &mut self.push;
        self.rows
            .posture_clearances(model, &self.ik.q, obstacles, &mut |value, gradient| {
                let short = PUSH_BEYOND_M - value;
                let norm2: f64 = gradient.iter().map(|g| g * g).sum();
                if short > 0.0 && norm2 > 1e-12 {
                    for (p, g) in push.iter_mut().zip(gradient) {
                        *p += short * g / norm2;
                    }
                }
            });
        let largest = self.push.iter().fold(0.0f64, |m, p| m.max(p.abs()));
        let scale = (0.2 / largest.max(1e-12)).min(1.0);
        for (j, q) in self.ik.q.iter_mut().enumerate() {
            *q = (*q + scale * self.push[j]).clamp(self.ik.q_min[j], self.ik.q_max[j]);
        }
    }
}
