//! The controller's cycle allocates nothing: 10,000 cycles against an in-process plant,
//! through replanning, a plan running out, a NaN plan, a stale state and the blends, with
//! the timing-sample and event queues of the real loop, under a counting allocator.
//! (iceoryx2's own per-loan allocation is covered by plant-sim's allocation test; the
//! controller's IPC calls are the same `receive` and `send_copy`.)

mod common;

use common::{plan_from, swing, world};
use realtime::alloc_count::{CountingAllocator, allocations};
use rt_controller::controller::Mode;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn ten_thousand_controller_cycles_allocate_nothing() {
    let w = world();
    let mut plant = w.plant();
    let mut controller = w.controller();
    let (samples, sample_rx) = std::sync::mpsc::sync_channel::<[u64; 4]>(64);
    let (events, event_rx) = std::sync::mpsc::sync_channel(64);
    let mut modes_seen = [false; 3];
    let mut plans_made = 0u64;
    let mut run = |k: u64, plant: &mut plant_sim::plant::Plant| {
        let state = *plant.state();
        // Replan at 20 Hz, except from 2000 to 3500 (the plan runs out: hold); a NaN plan
        // at 5000; the state freezes from 7000 to 7200 (stale-state hold).
        let plan = (k.is_multiple_of(50) && !(2000..3500).contains(&k)).then(|| {
            plans_made += 1;
            let mut p = plan_from(&state, plans_made, 0.05, 16, |t| swing(k as f64 * 1e-3 + t));
            if k == 5000 {
                p.v[4][1] = f64::NAN;
            }
            p
        });
        let offered = if (7000..7200).contains(&k) {
            None
        } else {
            Some(&state)
        };
        let command = controller
            .cycle(offered, plan.as_ref(), k, &mut |e| {
                let _ = events.try_send(e);
            })
            .copied();
        plant.step(command.as_ref(), &mut |_| {});
        let _ = samples.try_send([k, k, k, k]);
        while sample_rx.try_recv().is_ok() {}
        while event_rx.try_recv().is_ok() {}
        modes_seen[controller.mode().command_mode() as usize] = true;
    };
    for k in 0..100 {
        run(k, &mut plant);
    }
    let before = allocations();
    for k in 100..10_100 {
        run(k, &mut plant);
    }
    let allocations = allocations() - before;
    assert_eq!(allocations, 0, "allocations in 10,000 controller cycles");
    assert!(
        modes_seen.iter().all(|m| *m),
        "every mode was exercised: {modes_seen:?}"
    );
    assert_eq!(controller.counters().rejected_plans, 1);
    assert_eq!(controller.mode(), Mode::Track);
}
