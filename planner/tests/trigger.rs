//! The measurement trigger, on real iceoryx2 channels through [`PlanningLoop::step`]: the
//! planner plans on the goal measurements themselves, announced on their event service, and
//! keeps its rate by planning on the first measurement at or after each multiple of its
//! period on their simulated clock (every fourth of 200 Hz motion capture at 50 Hz); a
//! restarted plant's clock starts the grid again; with `rate_hz = 0` every measurement is
//! planned; a measurement with no state to plan from is one refused trigger, not a loop
//! spinning on it. And the grid itself ([`SimTimeGrid`]).

mod common;

use common::settings;

use planner::config::PlanTrigger;
use planner::planning_loop::{
    PlannerLink, PlannerPorts, PlannerReceivers, PlanningLoop, SimTimeGrid,
};
use planner::process::load_step;
use realtime::clock::monotonic_ns;
use shm_schema::messages::{NO_ROTATION_WXYZ, Plan, RobotState, TargetMeasurement};
use shm_schema::{Channel, Signal, StackNames, notifier, publisher, subscriber};

#[test]
fn the_grid_says_yes_to_the_first_time_at_or_after_each_multiple() {
    let mut grid = SimTimeGrid::default();
    let period = 20;
    let due: Vec<u64> = (0..=100)
        .step_by(5)
        .filter(|t| grid.due(*t, period))
        .collect();
    assert_eq!(due, [0, 20, 40, 60, 80, 100]);
    // Times off the grid's phase: the first one past each multiple.
    let mut grid = SimTimeGrid::default();
    let due: Vec<u64> = [3, 17, 23, 39, 41, 44, 61]
        .into_iter()
        .filter(|t| grid.due(*t, period))
        .collect();
    assert_eq!(due, [3, 23, 41, 61]);
    // Asking again about the same time does not move it; a clock that went back (a
    // restarted plant) starts afresh.
    assert!(!grid.due(61, period));
    assert!(grid.due(2, period));
    assert!(!grid.due(19, period));
    assert!(grid.due(20, period));
}

/// Plans made when 40 targets come 5 ms apart on the simulated clock (200 Hz), each
/// announced, with the planner at `rate_hz` on the measurement trigger; and the simulated
/// times of the targets they were made from.
fn plans_from_targets(rate_hz: f64, restart_at: Option<usize>) -> Vec<u64> {
    let mut config = settings();
    assert_eq!(
        config.timing.trigger,
        PlanTrigger::Measurement,
        "the default"
    );
    config.timing.rate_hz = rate_hz;
    config.limits.budget_ms = 60_000.0; // this test times nothing
    config.limits.max_state_age_ms = 60_000.0;
    let names = StackNames::new(
        format!("vt{}_plan_trigger_{}_", std::process::id(), rate_hz as u64),
        "vocam",
    );
    let node = names.node().unwrap();
    let state_pub = publisher::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let target_pub = publisher::<TargetMeasurement>(&node, &names, Channel::Target).unwrap();
    let target_ready = notifier(&node, &names, Signal::TargetReady).unwrap();
    let plan_sub = subscriber::<Plan>(&node, &names, Channel::Plan).unwrap();
    let (link, PlannerReceivers { samples, .. }) = PlannerLink::new();
    let ports = PlannerPorts::open(&node, &names).unwrap();
    let mut planning = PlanningLoop::new(load_step(&config).unwrap(), ports, &config, false);

    // The simulated time of each target, by its publication time (what a plan names).
    let mut sent = Vec::new();
    let mut planned = Vec::new();
    let mut sim_ms = 1000;
    for k in 0..40 {
        if restart_at == Some(k) {
            sim_ms = 0; // a new plant: its clock starts at 0
        }
        let sim_time_ns = sim_ms * 1_000_000;
        let now = monotonic_ns();
        state_pub
            .send_copy(RobotState {
                seq: k as u64 + 1,
                sim_time_ns,
                publish_time_ns: now,
                q: [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0],
                ..RobotState::default()
            })
            .unwrap();
        target_pub
            .send_copy(TargetMeasurement::motion_capture(
                k as u64 + 1,
                sim_time_ns,
                now,
                [0.55, 0.1, 0.5],
                NO_ROTATION_WXYZ,
            ))
            .unwrap();
        target_ready.notify().unwrap();
        sent.push((now, sim_ms));
        // Two passes: the one that plans (or not) and one that finds nothing new.
        planning.step(&link).unwrap();
        planning.step(&link).unwrap();
        while let Some(p) = plan_sub.receive().unwrap() {
            let (_, sim) = sent
                .iter()
                .find(|(t, _)| *t == p.measurement_time_ns)
                .expect("a plan names the measurement it came from");
            planned.push(*sim);
        }
        while samples.try_recv().is_ok() {}
        sim_ms += 5;
    }
    drop((
        planning,
        state_pub,
        target_pub,
        target_ready,
        plan_sub,
        node,
    ));
    names.remove_shared_memory_files();
    planned
}

#[test]
fn the_planner_plans_on_the_measurements_on_its_rates_grid() {
    // 50 Hz: every fourth target (multiples of 20 ms), from the first.
    let planned = plans_from_targets(50.0, None);
    let expected: Vec<u64> = (1000..1200).step_by(20).collect();
    assert_eq!(planned, expected);
    // A restarted plant at target 22 (its clock back at 0): the grid starts again there.
    let planned = plans_from_targets(50.0, Some(22));
    let mut expected: Vec<u64> = (1000..1110).step_by(20).collect();
    expected.extend((0..90).step_by(20));
    assert_eq!(planned, expected);
    // No rate: every measurement.
    let planned = plans_from_targets(0.0, None);
    assert_eq!(planned, (1000..1200).step_by(5).collect::<Vec<u64>>());
}

#[test]
fn a_measurement_without_a_state_is_one_trigger_not_a_spin() {
    let mut config = settings();
    config.timing.rate_hz = 0.0;
    let names = StackNames::new(format!("vt{}_plan_nostate_", std::process::id()), "vocam");
    let node = names.node().unwrap();
    let target_pub = publisher::<TargetMeasurement>(&node, &names, Channel::Target).unwrap();
    let target_ready = notifier(&node, &names, Signal::TargetReady).unwrap();
    let (link, _receivers) = PlannerLink::new();
    let ports = PlannerPorts::open(&node, &names).unwrap();
    let mut planning = PlanningLoop::new(load_step(&config).unwrap(), ports, &config, false);
    target_pub
        .send_copy(TargetMeasurement::motion_capture(
            1,
            0,
            monotonic_ns(),
            [0.55, 0.1, 0.5],
            NO_ROTATION_WXYZ,
        ))
        .unwrap();
    target_ready.notify().unwrap();
    for _ in 0..3 {
        planning.step(&link).unwrap();
    }
    let count = |c: &std::sync::atomic::AtomicU64| c.load(std::sync::atomic::Ordering::Relaxed);
    // One trigger, refused for want of a state; the later passes wait for a new one.
    assert_eq!(count(&link.triggers), 1);
    assert_eq!(count(&link.skipped[0]), 1, "no robot state yet");
    assert_eq!(count(&link.passes), 3);
    drop((planning, target_pub, target_ready, node));
    names.remove_shared_memory_files();
}
