//! The task losses: the reaching (3D and 6D), obstacle-barrier and surface-barrier
//! gradients against central finite differences, alone and through the trajectory QP (the
//! planner's, with its joint limits).

mod common;

use common::{planner_spec, surfaces};
use learning::bilevel::TaskLoss;
use learning::task::{ObstacleBarrier, ReachingLoss, SurfaceBarrier};
use planner::goal::Goal;
use planner::safety::{SafeQp, SafetySettings};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use trajectory_qp::QpSpec;

fn iiwa() -> robot_model::Model {
    robot_model::Model::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../assets/iiwa14.urdf"
    ))
    .unwrap()
}

#[test]
fn the_reaching_loss_gradient_matches_finite_differences() {
    check_reaching_gradient(false);
}

#[test]
fn the_6d_pose_loss_gradient_matches_finite_differences() {
    check_reaching_gradient(true);
}

/// The 3D (or 6D pose) reaching loss against central differences on random trajectories.
fn check_reaching_gradient(pose: bool) {
    let model = iiwa();
    let spec = QpSpec::default();
    let mut rng = StdRng::seed_from_u64(if pose { 14 } else { 4 });
    let n = spec.vars();
    for trial in 0..5 {
        let goal = [
            rng.random_range(0.3..0.8),
            rng.random_range(-0.4..0.4),
            rng.random_range(0.2..0.7),
        ];
        let mut task = if pose {
            let twist = robot_model::Twist::from_fn(|k, _| {
                if k < 3 {
                    goal[k]
                } else {
                    rng.random_range(-2.0..2.0)
                }
            });
            let mut target = robot_model::se3_exp(&twist);
            target.translation = goal.into();
            ReachingLoss::pose(&model, &target)
        } else {
            ReachingLoss::new(&model, goal)
        };
        let x: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut grad = vec![0.0; n];
        let loss = task.loss_and_gradient(&model, &spec, &x, &mut grad);
        assert!(loss.is_finite() && loss > 0.0);
        let mut scratch = vec![0.0; n];
        let h = 1e-6;
        for i in 0..n {
            let mut xp = x.clone();
            let mut xm = x.clone();
            xp[i] += h;
            xm[i] -= h;
            let fd = (task.loss_and_gradient(&model, &spec, &xp, &mut scratch)
                - task.loss_and_gradient(&model, &spec, &xm, &mut scratch))
                / (2.0 * h);
            let err = (fd - grad[i]).abs() / grad[i].abs().max(1.0);
            assert!(err < 1e-5, "trial {trial} x[{i}]: fd {fd} vs {}", grad[i]);
        }
    }
}

#[test]
fn the_task_gradient_through_the_qp_matches_finite_differences() {
    // The whole upper-level gradient: loss(x*(w, x_nom)) with x* from the planner's QP (its
    // joint limits), the loss with the surfaces' barrier, for a goal near the table.
    let model = iiwa();
    let spec = planner_spec(&model);
    let mut qp = SafeQp::new(&model, spec.clone(), surfaces(), SafetySettings::default()).unwrap();
    let mut rng = StdRng::seed_from_u64(5);
    let n = spec.vars();
    // A start state and a QP cost far enough from rest that some acceleration bounds bind.
    let (q0, v0): (Vec<f64>, Vec<f64>) = (0..spec.joints)
        .map(|_| (rng.random_range(-1.0..1.0), rng.random_range(-0.5..0.5)))
        .unzip();
    let w: Vec<f64> = (0..n)
        .map(|_| rng.random_range(0.05..3.0) * if rng.random_bool(0.2) { -1.0 } else { 1.0 })
        .collect();
    let x_nom: Vec<f64> = (0..n).map(|_| rng.random_range(-1.5..1.5)).collect();
    let mut task = TaskLoss::for_goal(&Goal::reach([0.6, 0.2, 0.36]), &model, surfaces()).unwrap();
    let sol = qp.solve(&model, &q0, &v0, &w, &x_nom, &[]).unwrap().clone();
    let mut g = vec![0.0; n];
    task.loss_and_gradient(&model, &spec, &sol.x, &mut g);
    let grad = qp.backward(&w, &x_nom, &g);
    let mut scratch = vec![0.0; n];
    let mut at = |w: &[f64], x_nom: &[f64]| {
        let s = qp.solve(&model, &q0, &v0, w, x_nom, &[]).unwrap();
        assert_eq!(
            s.active_set(),
            sol.active_set(),
            "the step changed the active set"
        );
        let x = s.x.clone();
        task.loss_and_gradient(&model, &spec, &x, &mut scratch)
    };
    let h = 1e-6;
    for i in (0..n).step_by(2) {
        let mut xp = x_nom.clone();
        let mut xm = x_nom.clone();
        xp[i] += h;
        xm[i] -= h;
        let fd = (at(&w, &xp) - at(&w, &xm)) / (2.0 * h);
        let err = (fd - grad.x_nom[i]).abs() / grad.x_nom[i].abs().max(1e-2);
        assert!(err < 1e-4, "dL/dx_nom[{i}]: fd {fd} vs {}", grad.x_nom[i]);
        let mut wp = w.clone();
        let mut wm = w.clone();
        wp[i] += h;
        wm[i] -= h;
        let fd = (at(&wp, &x_nom) - at(&wm, &x_nom)) / (2.0 * h);
        let err = (fd - grad.w[i]).abs() / grad.w[i].abs().max(1e-2);
        assert!(err < 1e-4, "dL/dw[{i}]: fd {fd} vs {}", grad.w[i]);
    }
}

/// A barrier's gradient `grad` at `x` (value `value`) against central differences of
/// `barrier(x, scratch)`, on every entry with a gradient.
fn assert_matches_finite_differences(
    x: &[f64],
    grad: &[f64],
    value: f64,
    trial: usize,
    mut barrier: impl FnMut(&[f64], &mut [f64]) -> f64,
) {
    let mut scratch = vec![0.0; x.len()];
    let h = 1e-7;
    for i in 0..x.len() {
        if grad[i] == 0.0 {
            continue;
        }
        let mut xp = x.to_vec();
        let mut xm = x.to_vec();
        xp[i] += h;
        xm[i] -= h;
        let fd = (barrier(&xp, &mut scratch) - barrier(&xm, &mut scratch)) / (2.0 * h);
        let err = (fd - grad[i]).abs() / grad[i].abs().max(1e-3 * value);
        assert!(err < 1e-4, "trial {trial} x[{i}]: fd {fd} vs {}", grad[i]);
    }
}

#[test]
fn the_surface_barrier_gradient_matches_finite_differences() {
    let model = iiwa();
    let spec = QpSpec::default();
    let mut rng = StdRng::seed_from_u64(7);
    let n = spec.vars();
    let mut barrier = SurfaceBarrier::new(&model, surfaces()).unwrap();
    let mut tested = 0;
    for trial in 0..6 {
        // Postures bent forward and down (joints 2 and 4), so that frames come near the
        // table top.
        let x: Vec<f64> = (0..n)
            .map(|i| {
                let joint = i % 7;
                let bend = if joint == 1 {
                    1.2
                } else if joint == 3 {
                    -1.0
                } else {
                    0.0
                };
                bend + rng.random_range(-0.5..0.5)
            })
            .collect();
        let mut grad = vec![0.0; n];
        let value = barrier.add_loss_and_gradient(&model, &spec, &x, &mut grad);
        assert!(value.is_finite());
        if value < 1e-6 {
            continue;
        }
        tested += 1;
        assert_matches_finite_differences(&x, &grad, value, trial, |x, scratch| {
            barrier.add_loss_and_gradient(&model, &spec, x, scratch)
        });
        // Knot 0 (the measured state) carries none: no cost can move it.
        assert!((0..7).all(|j| grad[spec.q(0, j)] == 0.0));
    }
    assert!(tested >= 3, "{tested} trajectories came near the surfaces");
}

#[test]
fn the_obstacle_barrier_gradient_matches_finite_differences() {
    let model = iiwa();
    let spec = QpSpec::default();
    let mut rng = StdRng::seed_from_u64(6);
    let n = spec.vars();
    // A sphere and an ellipsoid near the arm's reach, so the barrier is not negligible.
    let mut barrier = ObstacleBarrier::new(
        &model,
        vec![
            ([0.5, 0.0, 0.7], [0.15; 3]),
            ([0.3, 0.3, 0.5], [0.1, 0.2, 0.15]),
        ],
    )
    .unwrap();
    for trial in 0..4 {
        let x: Vec<f64> = (0..n).map(|_| rng.random_range(-0.8..0.8)).collect();
        let mut grad = vec![0.0; n];
        let value = barrier.add_loss_and_gradient(&model, &spec, &x, &mut grad);
        assert!(value.is_finite() && value > 0.0);
        assert_matches_finite_differences(&x, &grad, value, trial, |x, scratch| {
            barrier.add_loss_and_gradient(&model, &spec, x, scratch)
        });
        // Only positions carry a gradient.
        for t in 0..spec.steps {
            for j in 0..7 {
                assert_eq!(grad[spec.v(t, j)], 0.0);
                assert_eq!(grad[spec.a(t, j)], 0.0);
            }
        }
    }
    // Moving the arm away from an obstacle lowers the barrier.
    let far = ObstacleBarrier::new(&model, vec![([3.0, 3.0, 3.0], [0.15; 3])]);
    let mut far = far.unwrap();
    let x = vec![0.0; n];
    let mut g = vec![0.0; n];
    assert!(far.add_loss_and_gradient(&model, &spec, &x, &mut g) < 1e-50);
}
