//! The planner's hot path allocates nothing: 300 planning steps (QPNet inference, the
//! condensed QP, the plan and its checks) from varied states and goals, with the committed
//! reaching model.

use planner::config::PlannerConfig;
use planner::goal::Goal;
use planner::process::load_step;
use realtime::alloc_count::{CountingAllocator, allocations};
use shm_schema::messages::{Plan, RobotState};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn a_planning_step_allocates_nothing() {
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut config = PlannerConfig::from_file(repo.join("assets/planner.toml")).unwrap();
    config.model = repo.join(&config.model);
    config.urdf = repo.join(&config.urdf);
    let mut step = load_step(&config).unwrap();
    let mut state = RobotState {
        seq: 1,
        sim_time_ns: 0,
        publish_time_ns: 0,
        q: [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0],
        v: [0.0; 7],
        tau_measured: [0.0; 7],
        tau_applied: [0.0; 7],
        last_command_seq: 0,
        rejected_commands: 0,
        status: 0,
        _reserved: 0,
    };
    let mut plan = Plan::from_accelerations(0, &state, 0.05, &[], 0);
    let mut clock = realtime::clock::monotonic_ns;
    let goals: Vec<Goal> = (0..10)
        .map(|k| Goal::reach([0.5 + 0.02 * k as f64, -0.2 + 0.04 * k as f64, 0.4]))
        .collect();
    step.plan(&state, &goals[0], &mut plan, &mut clock).unwrap();
    let before = allocations();
    let mut planned = 0;
    for k in 0..300 {
        state.q[0] = -0.5 + 0.001 * k as f64;
        state.v[1] = 0.3 * ((k % 7) as f64 - 3.0) / 3.0;
        if step
            .plan(&state, &goals[k % 10], &mut plan, &mut clock)
            .is_ok()
        {
            planned += 1;
        }
    }
    let during = allocations() - before;
    assert_eq!(planned, 300, "every step planned");
    assert_eq!(during, 0, "{during} allocations in 300 planning steps");
}
