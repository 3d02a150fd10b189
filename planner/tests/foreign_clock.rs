//! The planner with measurements from another host (`--foreign-clock`), on real iceoryx2
//! channels through [`PlanningLoop::step`]: publication times of another host's clock
//! (here: hours in this one's past) are no reason to refuse, where the planner on a shared
//! clock refuses the same state as stale; a target is judged by its age on the plant's
//! simulated clock; and a state that stops coming (a dead plant or link) is refused once
//! its arrival here is older than the limit.

mod common;

use common::settings;

use planner::planning_loop::{
    PlannerLink, PlannerPorts, PlannerReceivers, PlanningLoop, SKIP_REASONS,
};
use planner::process::load_step;
use shm_schema::messages::{NO_ROTATION_WXYZ, Plan, PlanRefusal, RobotState, TargetMeasurement};
use shm_schema::{Channel, StackNames, publisher, subscriber};

const Q: [f64; 7] = [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0];
/// A publication time of another host's clock: long before anything on this one.
const HOURS_AGO_NS: u64 = 5;

#[test]
fn another_hosts_clock_is_not_compared_with_this_ones() {
    let mut config = settings();
    config.timing.rate_hz = 0.0; // one plan per new measurement
    config.limits.budget_ms = 60_000.0; // this test times nothing
    let max_state_age = std::time::Duration::from_secs_f64(config.limits.max_state_age_ms * 1e-3);
    let names = StackNames::new(format!("vt{}_plan_foreign_", std::process::id()), "vocam");
    let node = names.node().unwrap();
    let state_pub = publisher::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let target_pub = publisher::<TargetMeasurement>(&node, &names, Channel::Target).unwrap();
    let plan_sub = subscriber::<Plan>(&node, &names, Channel::Plan).unwrap();
    let refusal_sub = subscriber::<PlanRefusal>(&node, &names, Channel::PlanRefusal).unwrap();
    let (link, PlannerReceivers { samples, .. }) = PlannerLink::new();
    let planning = |foreign: bool| {
        let ports = PlannerPorts::open(&node, &names).unwrap();
        let planning = PlanningLoop::new(load_step(&config).unwrap(), ports, &config, false);
        if foreign {
            planning.with_foreign_clock()
        } else {
            planning
        }
    };
    let (mut shared, mut foreign) = (planning(false), planning(true));
    // Stamped by another host's clock: hours before anything on this one.
    let state = |seq: u64, sim_ms: u64| RobotState {
        seq,
        sim_time_ns: sim_ms * 1_000_000,
        publish_time_ns: HOURS_AGO_NS,
        q: Q,
        ..RobotState::default()
    };
    let target = |seq: u64, sim_ms: u64| {
        TargetMeasurement::motion_capture(
            seq,
            sim_ms * 1_000_000,
            HOURS_AGO_NS,
            [0.55, 0.1, 0.5],
            NO_ROTATION_WXYZ,
        )
    };
    let step = |planning: &mut PlanningLoop| {
        planning.step(&link).unwrap();
        while samples.try_recv().is_ok() {}
        (
            plan_sub.receive().unwrap().map(|p| *p),
            refusal_sub
                .receive()
                .unwrap()
                .map(|r| SKIP_REASONS[r.reason as usize]),
        )
    };

    state_pub.send_copy(state(1, 1000)).unwrap();
    target_pub.send_copy(target(1, 1000)).unwrap();
    let (plan, refusal) = step(&mut shared);
    assert!(plan.is_none());
    assert_eq!(refusal, Some("robot state too old"));
    let (plan, refusal) = step(&mut foreign);
    let plan = plan.expect("a plan from the foreign-clock planner");
    assert_eq!((plan.state_seq, refusal), (1, None));

    // A target 200 ms of the plant's clock behind the state is too old, whatever its stamp.
    state_pub.send_copy(state(2, 1200)).unwrap();
    target_pub.send_copy(target(2, 1000)).unwrap();
    let (plan, refusal) = step(&mut foreign);
    assert_eq!(
        (plan.map(|p| p.seq), refusal),
        (None, Some("goal measurement too old"))
    );

    // No new state for longer than the limit: refused, though the target is new.
    std::thread::sleep(2 * max_state_age);
    target_pub.send_copy(target(3, 1200)).unwrap();
    let (plan, refusal) = step(&mut foreign);
    assert_eq!(
        (plan.map(|p| p.seq), refusal),
        (None, Some("robot state too old"))
    );
    // A new state: planned again.
    state_pub.send_copy(state(3, 1210)).unwrap();
    target_pub.send_copy(target(4, 1210)).unwrap();
    let (plan, refusal) = step(&mut foreign);
    assert_eq!((plan.map(|p| p.state_seq), refusal), (Some(3), None));
    drop((
        shared,
        foreign,
        state_pub,
        target_pub,
        plan_sub,
        refusal_sub,
        node,
    ));
    names.remove_shared_memory_files();
}
