//! The controller's loop body allocates nothing: [`ControlLoop::cycle`], the function the
//! process's loop thread runs, drives 10,000 cycles on real iceoryx2 channels against an
//! in-process plant, through replanning, a plan running out, a NaN plan, a stale state,
//! overspeed stops and the blends, with the timing-sample and event queues of the real loop, under a
//! counting allocator; then 500 cycles in lockstep mode and 500 triggered by each state. The clock runs at 5 kHz here so
//! the test is quick; the cycle is the same.
//!
//! iceoryx2 0.10 allocates one small handle per loaned message (measured apart in
//! plant-sim's allocation test); so the allocations counted here must be exactly the
//! messages sent: the controller's commands and the test's states and plans.

mod common;

use std::cell::Cell;
use std::ops::Range;

use common::{plan_from, swing, world};
use plant_sim::plant::Plant;
use realtime::alloc_count::{CountingAllocator, allocations};
use rt_controller::control_loop::{
    ControlLink, ControlLoop, ControlReceivers, ControllerPorts, Trigger,
};
use rt_controller::controller::Mode;
use shm_schema::messages::{Plan, RobotState, TorqueCommand};
use shm_schema::{Channel, Signal, StackNames, notifier, publisher, subscriber};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn ten_thousand_controller_cycles_allocate_nothing() {
    let w = world();
    let mut plant = w.plant();
    let names = StackNames::new(format!("vt{}_ctl_noalloc_", std::process::id()), "vocam");
    let node = names.node().unwrap();
    let state_pub = publisher::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let plan_pub = publisher::<Plan>(&node, &names, Channel::Plan).unwrap();
    let command_sub = subscriber::<TorqueCommand>(&node, &names, Channel::TorqueCommand).unwrap();
    // As the plant does: a notification after each state.
    let state_ready = notifier(&node, &names, Signal::StateReady).unwrap();
    let (
        link,
        ControlReceivers {
            events, samples, ..
        },
    ) = ControlLink::new();
    let ports = ControllerPorts::open(&node, &names).unwrap();
    let mut control = ControlLoop::new(w.controller(), ports, 200_000, Trigger::Clock);

    let sent = Cell::new(0u64);
    let (last_followed, first_commands, sensor_samples) =
        (Cell::new(0u64), Cell::new(0u64), Cell::new(0u64));
    let modes_seen = Cell::new([false; 3]);
    let tracked_after_stale = Cell::new(false);
    let mut plans_made = 0u64;
    let mut run = |k: u64, control: &mut ControlLoop, plant: &mut Plant| {
        let state = *plant.state();
        // Replan at 20 Hz, except from 2000 to 3500 (the plan runs out: hold); a NaN plan
        // at 5000; the state freezes from 7000 to 7200 (stale-state hold).
        if k.is_multiple_of(50) && !(2000..3500).contains(&k) {
            plans_made += 1;
            let mut p = plan_from(&state, plans_made, 0.05, 16, |t| swing(k as f64 * 1e-3 + t));
            if k == 5000 {
                p.v[4][1] = f64::NAN;
            }
            plan_pub.send_copy(p).unwrap();
            sent.set(sent.get() + 1);
        }
        if !(7000..7200).contains(&k) {
            state_pub.send_copy(state).unwrap();
            state_ready.notify().unwrap();
            sent.set(sent.get() + 1);
        }
        assert!(control.cycle(&link).unwrap());
        let mut command = None;
        while let Some(c) = command_sub.receive().unwrap() {
            command = Some(*c.payload());
            sent.set(sent.get() + 1);
        }
        // A plan's first command: the loop measures its way from the measurement once.
        if let Some(c) = command.filter(|c| c.plan_seq != 0 && c.plan_seq != last_followed.get()) {
            last_followed.set(c.plan_seq);
            first_commands.set(first_commands.get() + 1);
        }
        plant.step(command.as_ref(), &mut |_| {});
        while let Ok(sample) = samples.try_recv() {
            let sensor_to_torque = sample[6];
            if sensor_to_torque != realtime::metrics::NO_VALUE {
                assert_eq!(sample[7], realtime::metrics::NO_VALUE, "motion capture");
                sensor_samples.set(sensor_samples.get() + 1);
            }
        }
        while events.try_recv().is_ok() {}
        let mut seen = modes_seen.get();
        seen[control.controller().mode().command_mode() as usize] = true;
        modes_seen.set(seen);
        if k > 7200 && control.controller().mode() == Mode::Track {
            tracked_after_stale.set(true);
        }
    };
    let (allocations_real_time, messages_real_time) = counted_cycles(
        &mut run,
        &sent,
        (&mut control, &mut plant),
        0..100,
        100..10_100,
    );
    assert!(
        modes_seen.get().iter().all(|m| *m),
        "every mode was exercised: {:?}",
        modes_seen.get()
    );
    assert_eq!(control.controller().counters().rejected_plans, 1);
    assert_eq!(
        rt_controller::control_loop::CONTROLLER_METRICS[6..],
        ["sensor_to_torque", "camera_to_torque"]
    );
    assert!(first_commands.get() > 100, "{}", first_commands.get());
    assert_eq!(
        sensor_samples.get(),
        first_commands.get(),
        "one sensor-to-torque sample per plan followed, at its first command"
    );
    assert!(
        tracked_after_stale.get(),
        "tracking again after the stale state"
    );
    // The swing runs joint 6 towards its limit faster than the hold's hardest stop could
    // brake short of it: the overspeed stop's path ran in the counted cycles too.
    assert!(control.controller().counters().overspeed_stops > 0);
    assert_eq!(
        allocations_real_time, messages_real_time,
        "allocations in 10,000 controller cycles beyond iceoryx2's one per message"
    );

    // Lockstep: one cycle per new state (each published before the cycle, so it never
    // waits), the rest as above.
    let ports = ControllerPorts::open(&node, &names).unwrap();
    let trigger = Trigger::Lockstep {
        plan_period_ns: Some(50_000_000),
    };
    let mut control = ControlLoop::new(w.controller(), ports, 200_000, trigger);
    let (allocated, messages) = counted_cycles(
        &mut run,
        &sent,
        (&mut control, &mut plant),
        10_100..10_200,
        10_200..10_700,
    );
    assert_eq!(
        allocated, messages,
        "allocations in 500 lockstep cycles beyond iceoryx2's one per message"
    );
    assert_eq!(control.controller().counters().cycles, 600);

    // Triggered by each state, as in real time: a cycle finds the state already published
    // (the notifications pile up unread), and while states stop (7000..7200 of the run's
    // count again) it waits on the listener, taking the pending notifications, then runs
    // on the fallback.
    drop(control);
    let ports = ControllerPorts::open(&node, &names).unwrap();
    let mut control = ControlLoop::new(w.controller(), ports, 200_000, Trigger::State);
    let (allocated, messages) = counted_cycles(
        &mut run,
        &sent,
        (&mut control, &mut plant),
        6900..7000,
        7000..7500,
    );
    assert_eq!(
        allocated, messages,
        "allocations in 500 state-triggered cycles beyond iceoryx2's one per message"
    );
    assert_eq!(
        control.missed_deadlines().total,
        200,
        "cycles without a state"
    );
    drop((control, state_pub, plan_pub, command_sub, state_ready, node));
    names.remove_shared_memory_files();
}

/// Runs the cycles `warm_up`, then `counted`; returns the allocations in the counted cycles
/// and the messages sent meanwhile (iceoryx2 allocates once per message).
fn counted_cycles(
    run: &mut dyn FnMut(u64, &mut ControlLoop, &mut Plant),
    sent: &Cell<u64>,
    (control, plant): (&mut ControlLoop, &mut Plant),
    warm_up: Range<u64>,
    counted: Range<u64>,
) -> (u64, u64) {
    for k in warm_up {
        run(k, control, plant);
    }
    let (before, sent_before) = (allocations() as u64, sent.get());
    for k in counted {
        run(k, control, plant);
    }
    (allocations() as u64 - before, sent.get() - sent_before)
}
