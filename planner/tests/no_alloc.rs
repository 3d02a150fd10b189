//! The planner's loop body allocates nothing: [`PlanningLoop::step`], the function the
//! process's loop thread runs, drives 300 triggers (one per new measurement) on real
//! iceoryx2 channels with the committed reaching model, from varied states and goals:
//! receiving the inputs, QPNet inference, the QP with its Cartesian rows (half the states
//! lean over the table, so the coupled QP is solved), the plan and its checks, the
//! publication and the timing sample.
//!
//! The targets are announced as the plant announces them (an event after each), and every
//! tenth step comes without a new target, so the measurement trigger's sleep on its event
//! is counted too.
//!
//! iceoryx2 0.10 allocates one small handle per loaned message (measured apart in
//! plant-sim's allocation test); so the allocations counted here must be exactly the
//! messages sent: the test's states and targets and the loop's plans. The budget and the
//! age limits are widened: the test counts allocations, it does not time anything.

mod common;

use common::settings;

use planner::planning_loop::{PlannerLink, PlannerPorts, PlannerReceivers, PlanningLoop};
use planner::process::load_step;
use realtime::alloc_count::{CountingAllocator, allocations};
use realtime::clock::monotonic_ns;
use shm_schema::messages::{NO_ROTATION_WXYZ, Plan, RobotState, TargetMeasurement};
use shm_schema::{Channel, Signal, StackNames, notifier, publisher, subscriber};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn three_hundred_planning_steps_allocate_nothing() {
    let mut config = settings();
    config.timing.rate_hz = 0.0; // one plan per new measurement
    config.limits.budget_ms = 60_000.0;
    config.limits.max_state_age_ms = 60_000.0;
    config.limits.max_measurement_age_ms = 60_000.0;
    let step = load_step(&config).unwrap();

    let names = StackNames::new(format!("vt{}_plan_noalloc_", std::process::id()), "vocam");
    let node = names.node().unwrap();
    let state_pub = publisher::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let target_pub = publisher::<TargetMeasurement>(&node, &names, Channel::Target).unwrap();
    let plan_sub = subscriber::<Plan>(&node, &names, Channel::Plan).unwrap();
    let target_ready = notifier(&node, &names, Signal::TargetReady).unwrap();
    let (link, PlannerReceivers { samples, .. }) = PlannerLink::new();
    let ports = PlannerPorts::open(&node, &names).unwrap();
    let mut planning = PlanningLoop::new(step, ports, &config, false);

    let mut state = RobotState {
        seq: 1,
        sim_time_ns: 0,
        publish_time_ns: 0,
        q: [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0],
        v: [0.0; 7],
        ..RobotState::default()
    };
    let mut target = TargetMeasurement::motion_capture(0, 0, 0, [0.5, -0.2, 0.4], NO_ROTATION_WXYZ);
    let mut plans_seen = 0u64;
    let mut run = |k: usize, planning: &mut PlanningLoop| {
        state.seq += 1;
        state.q[0] = -0.5 + 0.001 * k as f64;
        state.v[1] = 0.3 * ((k % 7) as f64 - 3.0) / 3.0;
        // Every other step leaning over the table, moving down: the QP's Cartesian rows
        // bind there and the coupled QP is solved.
        (state.q[1], state.q[3], state.v[3]) = if k.is_multiple_of(2) {
            (0.9, -1.0, -0.3)
        } else {
            (0.5, -1.2, 0.0)
        };
        state.publish_time_ns = monotonic_ns();
        state_pub.send_copy(state).unwrap();
        target.seq += 1;
        target.position = [
            0.5 + 0.02 * (k % 10) as f64,
            -0.2 + 0.04 * (k % 10) as f64,
            0.4,
        ];
        target.publish_time_ns = monotonic_ns();
        target_pub.send_copy(target).unwrap();
        target_ready.notify().unwrap();
        planning.step(&link).unwrap();
        if k.is_multiple_of(10) {
            // Nothing new: the trigger sleeps on its event (until its timeout).
            planning.step(&link).unwrap();
        }
        while plan_sub.receive().unwrap().is_some() {
            plans_seen += 1;
        }
        while samples.try_recv().is_ok() {}
    };
    run(0, &mut planning);
    let (before, published_before) = (allocations() as u64, planning.published());
    for k in 1..=300 {
        run(k, &mut planning);
    }
    let during = allocations() as u64 - before;
    let planned = planning.published() - published_before;

    assert_eq!(planned, 300, "every step planned");
    assert_eq!(plans_seen, 301, "every plan published");
    // Per step: a state and a target sent by the test, a plan by the loop.
    assert_eq!(
        during,
        3 * 300,
        "allocations in 300 planning steps beyond iceoryx2's one per message"
    );
    let counted = |i: usize| link.cartesian[i].load(std::sync::atomic::Ordering::Relaxed);
    let (with_rows, coupled) = (counted(0), counted(2));
    assert!(
        with_rows > 100 && coupled > 20,
        "the steps exercised the Cartesian rows ({with_rows} plans with rows, {coupled} coupled solves)"
    );
    drop((planning, state_pub, target_pub, plan_sub, node));
    names.remove_shared_memory_files();
}
