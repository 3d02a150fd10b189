//! The bi-level solver: Adam through the differentiable QP lowers the task loss, and tasks
//! run in MPC fashion reach goals in the workspace; a seed repeats a run exactly.

mod common;

use common::surfaces;
use learning::bilevel::{BilevelSolver, TaskLoss};
use planner::goal::Goal;
use rand::SeedableRng;
use rand::rngs::StdRng;

fn iiwa() -> robot_model::Model {
    robot_model::Model::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../assets/iiwa14.urdf"
    ))
    .unwrap()
}

/// The reference's nominal posture.
const Q_NOM: [f64; 7] = [0.0218, 0.3321, -0.0001, -0.8714, 0.6033, -0.0014, 0.0001];

#[test]
fn adam_through_the_qp_lowers_the_task_loss() {
    let model = iiwa();
    let mut solver = common::expert(&model);
    let mut task =
        TaskLoss::for_goal(&Goal::reach([0.55, 0.25, 0.45]), &model, surfaces()).unwrap();
    let mut rng = StdRng::seed_from_u64(1);
    // One iteration only: the loss of the initial guess.
    solver.config.max_iterations = 1;
    let first = solver
        .solve_step(&model, &mut task, &Q_NOM, &[0.0; 7], &mut rng)
        .unwrap();
    solver.config.max_iterations = 100;
    let mut rng = StdRng::seed_from_u64(1);
    let tuned = solver
        .solve_step(&model, &mut task, &Q_NOM, &[0.0; 7], &mut rng)
        .unwrap();
    assert!(tuned.iterations > 1);
    // One 0.25 s horizon under the acceleration limits cannot cover the 0.5 m to the goal,
    // so the loss (dominated by 60 |ee - g| at the last knot) falls by what the arm can
    // move: the planned end point must come closer than the initial guess's.
    assert!(
        tuned.loss < first.loss - 1.0,
        "loss {} after {} iterations, {} at the start",
        tuned.loss,
        tuned.iterations,
        first.loss
    );
    let spec = solver.spec().clone();
    let end = |x: &[f64]| x[spec.q(spec.steps, 0)..spec.q(spec.steps, 0) + 7].to_vec();
    let d_first = task.reach.distance(&model, &end(&first.x));
    let d_tuned = task.reach.distance(&model, &end(&tuned.x));
    assert!(
        d_tuned < d_first - 0.02,
        "end point {d_tuned} m vs {d_first} m from the goal"
    );
    // The solution is the QP's for the returned cost: limits hold.
    for t in 0..spec.steps {
        for j in 0..7 {
            assert!(tuned.x[spec.a(t, j)].abs() <= spec.a_max[j] + 1e-9);
        }
    }
}

#[test]
fn a_task_in_mpc_fashion_reaches_its_goal_and_a_seed_repeats_it() {
    let model = iiwa();
    let mut solver = common::expert(&model);
    let goal = [0.5, 0.3, 0.5];
    let run = |solver: &mut BilevelSolver| {
        let mut task = TaskLoss::for_goal(&Goal::reach(goal), &model, surfaces()).unwrap();
        let mut rng = StdRng::seed_from_u64(7);
        solver
            .run_task(&model, &mut task, &Q_NOM, &[0.0; 7], &mut rng)
            .unwrap()
    };
    let mut task = TaskLoss::for_goal(&Goal::reach(goal), &model, surfaces()).unwrap();
    let start = task.reach.distance(&model, &Q_NOM);
    let result = run(&mut solver);
    eprintln!(
        "task: {:.3} m from the goal at the start, {:.3} m after {} steps",
        start,
        result.final_distance,
        result.steps.len()
    );
    assert_eq!(result.steps.len(), 20);
    assert!(start > 0.2);
    assert!(
        result.accepted,
        "ended {} m from the goal",
        result.final_distance
    );
    // Each step starts where the previous plan ended.
    let spec = solver.spec().clone();
    for pair in result.steps.windows(2) {
        let last_q = &pair[0].2.x[spec.q(spec.steps, 0)..spec.q(spec.steps, 0) + 7];
        assert_eq!(&pair[1].0[..], last_q);
    }
    // Same seed, same task (the solve times aside).
    let untimed = |mut r: learning::bilevel::TaskResult| {
        for step in &mut r.steps {
            step.2.solve_ns = 0;
        }
        r
    };
    assert_eq!(
        untimed(run(&mut solver)),
        untimed(result),
        "same seed, same task"
    );
}
