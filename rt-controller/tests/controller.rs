//! The control law and the watchdogs against an in-process plant, counted in cycles:
//! holding still, tracking plans, the plan and state watchdogs with their blends, and
//! rejected input.

mod common;

use common::{cycle, plan_from, swing, world};
use realtime::max_abs_diff;
use rt_controller::controller::{ControllerEvent, Mode, Reason, interpolate};
use shm_schema::messages::{JOINTS, command_mode, status};

#[test]
fn gravity_compensation_holds_a_static_posture() {
    let w = world();
    let mut plant = w.plant();
    let mut controller = w.controller();
    let q0 = plant.state().q;
    let mut events = Vec::new();
    for k in 0..3000 {
        let command = cycle(&mut controller, &mut plant, None, &mut events).unwrap();
        assert_eq!(command.mode, command_mode::HOLD);
        if k > 0 {
            // The controller's commands are fresh: the plant's brakes stay off.
            assert_eq!(plant.state().status & status::BRAKES_ENGAGED, 0);
        }
    }
    let drift = max_abs_diff(&plant.state().q, &q0);
    assert!(drift < 1e-3, "drifted {drift} rad in 3 s of hold");
    assert!(events.is_empty(), "{events:?}");
    assert_eq!(controller.mode(), Mode::Hold);
}

#[test]
fn interpolation_meets_every_knot_and_is_the_motion_of_the_plans_accelerations() {
    let w = world();
    let plant = w.plant();
    let plan = plan_from(plant.state(), 1, 0.05, 6, swing);
    for k in 0..6 {
        let d = interpolate(&plan, k as f64 * 0.05).unwrap();
        assert!(max_abs_diff(&d.q, &plan.q[k]) < 1e-12, "knot {k}");
        assert!(max_abs_diff(&d.v, &plan.v[k]) < 1e-12, "knot {k}");
    }
    let mid = interpolate(&plan, 0.075).unwrap();
    for j in 0..JOINTS {
        let (q, v, a) = (plan.q[1][j], plan.v[1][j], plan.a[1][j]);
        assert!((mid.q[j] - (q + v * 0.025 + 0.5 * a * 0.025 * 0.025)).abs() < 1e-12);
        assert!((mid.v[j] - (v + a * 0.025)).abs() < 1e-12);
        assert_eq!(mid.a[j], a);
    }
    assert!(interpolate(&plan, 0.2501).is_none(), "past the horizon");
}

/// An arm that moves exactly as the plan's accelerations say (integrated here on its own,
/// 100 trapezoidal sub-steps per millisecond, not through `interpolate`) is where the plan
/// wants it at every cycle: the controller then commands the inverse-dynamics torque alone,
/// with no position or velocity feedback. (Read with the former semi-implicit Euler's
/// `q = q_k + v_{k+1} s`, the same plan gave a feedback torque of 2.8 N m here.)
#[test]
fn an_arm_that_follows_the_plan_exactly_gets_only_the_inverse_dynamics_torque() {
    let w = world();
    let plant = w.plant();
    let mut controller = w.controller();
    let mut robot_data = robot_model::Data::new(&w.robot);
    let start = *plant.state();
    let plan = plan_from(&start, 1, 0.05, 6, swing);
    let (mut q, mut v) = (start.q, start.v);
    let mut state = start;
    let mut worst = 0.0f64;
    let mut compared = 0;
    let mut events = Vec::new();
    let h = 1e-5;
    for k in 0..=250u64 {
        state.seq = start.seq + k;
        state.sim_time_ns = start.sim_time_ns + k * 1_000_000;
        state.q = q;
        state.v = v;
        if k > 0 {
            // The plant's brakes let go at the first command.
            state.status &= !status::BRAKES_ENGAGED;
        }
        let command = *controller
            .cycle(Some(&state), Some(&plan), 0, &mut |e| events.push(e))
            .unwrap();
        if controller.mode() == Mode::Track && !controller.blending() {
            let a_des = controller.desired().unwrap().a;
            let id = robot_model::rnea_with_damping(&w.robot, &mut robot_data, &q, &v, &a_des);
            worst = worst.max(max_abs_diff(&command.tau, id));
            compared += 1;
        }
        // The arm's motion over the next millisecond under the plan's acceleration.
        let t0 = k as f64 * 1e-3;
        for sub in 0..100 {
            let t = t0 + sub as f64 * h;
            let interval = ((t + 0.5 * h) / 0.05).floor().min(4.0) as usize;
            for j in 0..JOINTS {
                let a = plan.a[interval][j];
                let v_next = v[j] + a * h;
                q[j] += 0.5 * (v[j] + v_next) * h;
                v[j] = v_next;
            }
        }
    }
    eprintln!("{compared} tracked cycles: largest feedback torque {worst:.2e} N m");
    assert!(compared > 200, "{compared} cycles compared ({events:?})");
    assert!(
        worst < 1e-6,
        "feedback torque {worst} N m on an arm exactly on the plan"
    );
}

#[test]
fn the_arm_tracks_replanned_plans_within_tolerance() {
    let w = world();
    let mut plant = w.plant();
    let mut controller = w.controller();
    let mut events = Vec::new();
    let start_ns = plant.state().sim_time_ns;
    let mut plan = None;
    let (mut worst, mut sum_sq, mut n) = (0.0f64, 0.0, 0);
    for k in 0..3000u64 {
        // A new plan from the current state every 50 cycles (20 Hz), 16 knots 50 ms apart.
        if k.is_multiple_of(50) {
            let s = *plant.state();
            let t0 = (s.sim_time_ns - start_ns) as f64 * 1e-9;
            plan = Some(plan_from(&s, k / 50 + 1, 0.05, 16, |t| swing(t0 + t)));
        }
        cycle(&mut controller, &mut plant, plan.as_ref(), &mut events);
        assert_eq!(controller.mode(), Mode::Track, "cycle {k}");
        let desired = controller.desired().unwrap();
        // The command of cycle k acts during step k; compare the resulting state with the
        // next cycle's desired position instead of this one's: use this one's error on the
        // state the command was computed from.
        let state = plant.state();
        if k > 20 {
            let e = max_abs_diff(&state.q, &desired.q);
            worst = worst.max(e);
            sum_sq += e * e;
            n += 1;
        }
    }
    let rms = (sum_sq / n as f64).sqrt();
    eprintln!("tracking error over 3 s: worst {worst:.5} rad, rms {rms:.5} rad");
    // Joint 1 swings 0.5 rad peak to peak at 0.5 Hz (up to 0.8 rad/s).
    assert!(
        worst < 0.005,
        "worst tracking error {worst} rad (rms {rms})"
    );
    assert!(rms < 0.002, "rms tracking error {rms} rad");
    assert_eq!(controller.counters().saturated_commands, 0);
    assert!(
        events
            .iter()
            .all(|e| !matches!(e, ControllerEvent::ModeChanged { to: Mode::Hold, .. })),
        "{events:?}"
    );
}

#[test]
fn a_plan_that_runs_out_ends_in_a_blended_hold_and_a_fresh_plan_is_tracked_at_once() {
    let w = world();
    let mut plant = w.plant();
    let mut controller = w.controller();
    let step = w.config.watchdog.max_torque_step;
    let blend = w.config.watchdog.blend_cycles;
    let mut events = Vec::new();
    let plan = plan_from(plant.state(), 1, 0.05, 16, swing); // 0.75 s = 750 cycles
    let mut modes = Vec::new();
    let mut blending = Vec::new();
    let mut taus: Vec<[f64; JOINTS]> = Vec::new();
    let mut followed = Vec::new();
    for k in 0..1500u64 {
        // The plan arrives once; a second one at cycle 1200, each from its own measurement.
        let fresh = if k == 1200 {
            let mut p = plan_from(plant.state(), 2, 0.05, 16, swing);
            p.measurement_time_ns = 2_000;
            Some(p)
        } else {
            None
        };
        let mut first = plan;
        first.measurement_time_ns = 1_000;
        let offered = if k == 0 { Some(first) } else { fresh };
        let command = cycle(&mut controller, &mut plant, offered.as_ref(), &mut events).unwrap();
        modes.push(controller.mode());
        blending.push(controller.blending());
        taus.push(command.tau);
        followed.push((command.plan_seq, command.plan_measurement_time_ns));
    }
    // Each command names the plan it followed and its measurement; a hold follows none.
    assert!(followed[..=750].iter().all(|f| *f == (1, 1_000)));
    assert!(followed[751..1200].iter().all(|f| *f == (0, 0)));
    assert!(followed[1200..].iter().all(|f| *f == (2, 2_000)));
    // Track while the plan lasts (states 0..=750 are within its 0.75 s), then hold.
    assert!(modes[..=750].iter().all(|m| *m == Mode::Track));
    assert!(modes[751..1200].iter().all(|m| *m == Mode::Hold));
    assert!(modes[1200..].iter().all(|m| *m == Mode::Track));
    let changes: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            ControllerEvent::ModeChanged { cycle, to, why, .. } => Some((*cycle, *to, *why)),
            _ => None,
        })
        .collect();
    // The first cycle tracks the plan it is offered: a change from the hold the controller
    // starts in, logged like any other (a restarted controller beside a running planner).
    assert_eq!(
        changes,
        vec![
            (0, Mode::Track, Reason::FreshPlan),
            (751, Mode::Hold, Reason::PlanRanOut),
            (1200, Mode::Track, Reason::FreshPlan)
        ]
    );
    // Into the hold: no torque step beyond the bound while it blends, and the blend ends.
    // (`blending` after a cycle: whether cycles are left to blend.)
    let end = 751 + blend as usize;
    assert!(blending[751..end - 1].iter().all(|b| *b));
    assert!(!blending[end - 1]);
    for k in 751..end + 5 {
        for j in 0..JOINTS {
            let d = (taus[k][j] - taus[k - 1][j]).abs();
            assert!(
                d <= step[j] + 1e-9,
                "cycle {k} joint {j}: step {d} > {}",
                step[j]
            );
        }
    }
    // Into tracking: the fresh plan's own law from its first cycle on.
    assert!(blending[1200..].iter().all(|b| !*b));
}

/// Tracks `plan` (constant accelerations `a_plan`) for 240 cycles and checks that the arm,
/// measured step by step, accelerated no more than 1% beyond it on any joint.
fn track_without_overshooting(
    controller: &mut rt_controller::controller::Controller,
    plant: &mut plant_sim::plant::Plant,
    plan: &shm_schema::messages::Plan,
    a_plan: [f64; JOINTS],
    events: &mut Vec<ControllerEvent>,
) {
    let mut worst = [0.0f64; JOINTS];
    let mut previous = *plant.state();
    for _ in 0..240 {
        cycle(controller, plant, Some(plan), events);
        let state = *plant.state();
        for (w, (v, v_before)) in worst.iter_mut().zip(state.v.iter().zip(&previous.v)) {
            *w = w.max((v - v_before).abs() / 1e-3);
        }
        previous = state;
    }
    assert_eq!(controller.mode(), Mode::Track, "{events:?}");
    eprintln!("largest acceleration per joint: {worst:.3?} rad/s^2 (plan {a_plan:?})");
    for j in 0..JOINTS {
        assert!(
            worst[j] <= a_plan[j].abs() * 1.01 + 0.01,
            "joint {}: {} rad/s^2 against the plan's {}",
            j + 1,
            worst[j],
            a_plan[j]
        );
    }
}

/// Right after a hold (a brake release, a restarted planner) the first plan often asks for
/// the whole acceleration bound from rest. The arm follows it: a blend from the hold's torque
/// made it lag the plan, and the PD's catch-up then accelerated it well beyond the plan
/// (4.1 rad/s^2 against 2.5 in the supervisor's test); so did reading the plan on its own
/// clock, a planner's latency ahead of the arm the hold kept at rest (2.65 rad/s^2 there).
#[test]
fn an_arm_at_rest_follows_a_plan_at_its_acceleration_bound_without_overshooting_it() {
    let w = world();
    let mut plant = w.plant();
    let mut controller = w.controller();
    let mut events = Vec::new();
    // The planner plans from the state of cycle 197; its plan arrives 3 cycles later.
    let mut planned_from = *plant.state();
    for k in 0..200 {
        if k == 197 {
            planned_from = *plant.state();
        }
        cycle(&mut controller, &mut plant, None, &mut events);
    }
    assert_eq!(controller.mode(), Mode::Hold);
    // The bounds of the planner's reference QP on joints 1, 2 and 4, away from the table.
    let a_plan = [2.5, -2.5, 0.0, 1.5, 0.0, 0.0, 0.0];
    let plan = plan_from(&planned_from, 1, 0.05, 6, |_| a_plan); // 0.25 s
    track_without_overshooting(&mut controller, &mut plant, &plan, a_plan, &mut events);
}

/// The same entry when the command that entered tracking came too late for its step: a
/// cycle that overran answered its state with the hold, the plant stepped on that, and a
/// second cycle on the same state (no new one yet) found the plan and tracked it. The plan's
/// clock chosen at that state put it a step ahead of the arm the hold kept at rest, and the
/// PD's catch-up took joints 1 and 3 to 2.60 rad/s^2 against the plan's 2.5 (2 of 44 soak
/// runs of the supervisor's test, on a loaded machine); the next state, which says the
/// plant applied the hold's command, chooses the clock again.
#[test]
fn a_tracking_command_too_late_for_its_step_does_not_put_the_plan_ahead_of_the_arm() {
    let w = world();
    let mut plant = w.plant();
    let mut controller = w.controller();
    let mut events = Vec::new();
    for _ in 0..200 {
        cycle(&mut controller, &mut plant, None, &mut events);
    }
    let planned_from = *plant.state();
    let a_plan = [2.5, -2.5, 2.5, 1.5, 0.0, 0.0, 0.0];
    let plan = plan_from(&planned_from, 1, 0.05, 6, |_| a_plan);
    // The overrun: the hold's answer is applied; the tracking one to the same state is not.
    let hold = controller
        .cycle(Some(&planned_from), None, 0, &mut |e| events.push(e))
        .copied();
    plant.step(hold.as_ref(), &mut |_| {});
    let late = *controller
        .cycle(None, Some(&plan), 0, &mut |e| events.push(e))
        .unwrap();
    assert_eq!(
        (late.state_seq, late.mode),
        (planned_from.seq, command_mode::TRACK),
        "tracking entered on the state already answered"
    );
    assert!(plant.state().last_command_seq < late.seq, "not applied");
    track_without_overshooting(&mut controller, &mut plant, &plan, a_plan, &mut events);
}

/// A restarted controller whose first command (tracking at once: the planner's plan was
/// there) came too late for its step: the plant, which outlived the old controller, still
/// reports the old one's last command, a larger seq than any of the new one's. That is not
/// one of this entry's commands, and the clock is chosen again at the next state.
#[test]
fn a_restarted_controllers_late_first_command_is_not_taken_for_one_the_plant_applied() {
    let w = world();
    let mut plant = w.plant();
    let mut events = Vec::new();
    let mut old = w.controller();
    for _ in 0..200 {
        cycle(&mut old, &mut plant, None, &mut events);
    }
    let planned_from = *plant.state();
    assert_eq!(planned_from.last_command_seq, 200);
    let a_plan = [2.5, -2.5, 2.5, 1.5, 0.0, 0.0, 0.0];
    let plan = plan_from(&planned_from, 1, 0.05, 6, |_| a_plan);
    let mut restarted = w.controller();
    let first = *restarted
        .cycle(Some(&planned_from), Some(&plan), 0, &mut |e| events.push(e))
        .unwrap();
    assert_eq!((first.seq, first.mode), (1, command_mode::TRACK));
    // Too late: the plant steps on the old controller's last torque (the hold's).
    plant.step(None, &mut |_| {});
    assert_eq!(plant.state().last_command_seq, 200);
    track_without_overshooting(&mut restarted, &mut plant, &plan, a_plan, &mut events);
}

/// A plan that first arrives after its horizon (a planner that stalled mid-publish) has run
/// out: the hold reads plans from their first knot only while they still last.
#[test]
fn a_plan_that_arrives_after_its_horizon_is_not_tracked_from_its_first_knot() {
    let w = world();
    let mut plant = w.plant();
    let mut controller = w.controller();
    let mut events = Vec::new();
    let plan = plan_from(plant.state(), 1, 0.05, 6, swing); // 0.25 s from cycle 0
    for k in 0..400u64 {
        let offered = (k == 300).then_some(plan);
        cycle(&mut controller, &mut plant, offered.as_ref(), &mut events);
        assert_eq!(controller.mode(), Mode::Hold, "cycle {k}: {events:?}");
    }
}

#[test]
fn a_plan_older_than_the_age_limit_is_refused_and_counted_and_the_good_one_goes_on() {
    let w = world();
    assert_eq!(w.config.watchdog.max_plan_age_ms, 20.0);
    let mut plant = w.plant();
    let mut controller = w.controller();
    let mut events = Vec::new();
    let first = plan_from(plant.state(), 1, 0.05, 6, swing);
    let (mut at_70, mut at_105) = (None, None);
    for k in 0..500u64 {
        // Made from the state of cycle 70, arriving at cycle 100 (30 ms old); made from
        // cycle 105's, arriving at 120 (15 ms).
        let offered = match k {
            0 => Some(first),
            100 => Some(plan_from(&at_70.unwrap(), 2, 0.05, 6, swing)),
            120 => Some(plan_from(&at_105.unwrap(), 3, 0.05, 6, swing)),
            _ => None,
        };
        match k {
            70 => at_70 = Some(*plant.state()),
            105 => at_105 = Some(*plant.state()),
            _ => {}
        }
        cycle(&mut controller, &mut plant, offered.as_ref(), &mut events);
        let counted = controller.counters().old_plans;
        assert_eq!(counted, u64::from(k >= 100), "cycle {k}");
        // The first plan goes on past the refusal; the third, from cycle 105, runs to 355.
        let expected = if k <= 355 { Mode::Track } else { Mode::Hold };
        assert_eq!(controller.mode(), expected, "cycle {k}: {events:?}");
    }
    assert_eq!(controller.counters().rejected_plans, 1);
    assert!(
        events.iter().any(|e| matches!(
            e,
            ControllerEvent::PlanRejected {
                plan_seq: 2,
                why: Reason::PlanTooOld,
                ..
            }
        )),
        "{events:?}"
    );
}

#[test]
fn the_grace_period_delays_the_hold_by_its_cycles() {
    let mut w = world();
    w.config.watchdog.plan_grace_cycles = 40;
    let mut plant = w.plant();
    let mut controller = w.controller();
    let mut events = Vec::new();
    let plan = plan_from(plant.state(), 1, 0.05, 6, swing); // 0.25 s
    for k in 0..400u64 {
        let offered = (k == 0).then_some(plan);
        cycle(&mut controller, &mut plant, offered.as_ref(), &mut events);
        let expected = if k <= 250 + 40 {
            Mode::Track
        } else {
            Mode::Hold
        };
        assert_eq!(controller.mode(), expected, "cycle {k}");
    }
}

#[test]
fn nan_and_malformed_plans_are_rejected_and_change_nothing() {
    let w = world();
    let mut plant = w.plant();
    let mut twin_plant = w.plant();
    let mut controller = w.controller();
    let mut twin = w.controller();
    let mut events = Vec::new();
    let good = plan_from(plant.state(), 1, 0.05, 16, swing);
    let mut bad = Vec::new();
    let mut nan = plan_from(plant.state(), 2, 0.05, 16, swing);
    nan.a[3][2] = f64::NAN;
    bad.push((nan, Reason::NotFinite));
    let mut inf = plan_from(plant.state(), 3, 0.05, 16, swing);
    inf.q[15][0] = f64::INFINITY;
    bad.push((inf, Reason::NotFinite));
    let mut one_knot = plan_from(plant.state(), 4, 0.05, 16, swing);
    one_knot.knots = 1;
    bad.push((one_knot, Reason::BadKnots));
    let mut too_many = plan_from(plant.state(), 5, 0.05, 16, swing);
    too_many.knots = 17;
    bad.push((too_many, Reason::BadKnots));
    let mut zero_dt = plan_from(plant.state(), 6, 0.05, 16, swing);
    zero_dt.dt = 0.0;
    bad.push((zero_dt, Reason::BadDt));
    let mut twin_events = Vec::new();
    for k in 0..300usize {
        let offered = match k {
            0 => Some(good),
            100..=104 => Some(bad[k - 100].0),
            _ => None,
        };
        let a = cycle(&mut controller, &mut plant, offered.as_ref(), &mut events).unwrap();
        let twin_offered = (k == 0).then_some(good);
        let b = cycle(
            &mut twin,
            &mut twin_plant,
            twin_offered.as_ref(),
            &mut twin_events,
        )
        .unwrap();
        assert_eq!(
            a.tau, b.tau,
            "cycle {k}: a rejected plan changed the command"
        );
    }
    assert_eq!(controller.counters().rejected_plans, 5);
    assert_eq!(controller.mode(), Mode::Track);
    // One event for the episode, naming the first reason.
    let rejections: Vec<_> = events
        .iter()
        .filter(|e| matches!(e, ControllerEvent::PlanRejected { .. }))
        .collect();
    assert_eq!(
        rejections,
        vec![&ControllerEvent::PlanRejected {
            cycle: 100,
            plan_seq: 2,
            why: Reason::NotFinite
        }]
    );
}

#[test]
fn a_stale_state_gives_a_zero_velocity_hold_and_bad_states_are_rejected() {
    let w = world();
    let mut plant = w.plant();
    let mut controller = w.controller();
    let stale_after = w.config.watchdog.state_stale_cycles;
    let mut events = Vec::new();
    let plan = plan_from(plant.state(), 1, 0.05, 16, swing);
    for k in 0..100 {
        let offered = (k == 0).then_some(plan);
        cycle(&mut controller, &mut plant, offered.as_ref(), &mut events);
    }
    assert_eq!(controller.mode(), Mode::Track);
    // The states stop: the same one is offered again (the plant keeps stepping on the
    // controller's commands).
    let frozen = *plant.state();
    let mut taus = Vec::new();
    for k in 0..200u64 {
        let command = *controller
            .cycle(Some(&frozen), None, 0, &mut |e| events.push(e))
            .unwrap();
        plant.step(Some(&command), &mut |_| {});
        let expected = if k < stale_after {
            Mode::Track
        } else {
            Mode::StaleStateHold
        };
        assert_eq!(controller.mode(), expected, "cycle {k} without a new state");
        assert_eq!(command.state_seq, frozen.seq);
        if controller.mode() == Mode::StaleStateHold && !controller.blending() {
            taus.push(command.tau);
        }
    }
    // Past the blend the command is constant: gravity at the last known q, nothing
    // integrated from the frozen state.
    assert!(!taus.is_empty());
    assert!(taus.windows(2).all(|w| w[0] == w[1]));
    let mut data = robot_model::Data::new(&w.robot);
    let g = robot_model::gravity_torques(&w.robot, &mut data, &frozen.q);
    assert!(max_abs_diff(&taus[0], g) < 1e-9);

    // A NaN state is rejected; the good ones bring tracking back.
    let mut nan = *plant.state();
    nan.q[4] = f64::NAN;
    controller.cycle(Some(&nan), None, 0, &mut |e| events.push(e));
    assert_eq!(controller.counters().rejected_states, 1);
    for _ in 0..10 {
        cycle(&mut controller, &mut plant, None, &mut events);
    }
    // The plan ran on meanwhile; within its horizon tracking resumes.
    assert_eq!(controller.mode(), Mode::Track);
    assert!(events.iter().any(|e| matches!(
        e,
        ControllerEvent::StateRejected {
            why: Reason::NotFinite,
            ..
        }
    )));
    assert!(events.iter().any(|e| matches!(
        e,
        ControllerEvent::ModeChanged {
            to: Mode::StaleStateHold,
            why: Reason::StateStale,
            ..
        }
    )));
}

#[test]
fn commands_stay_within_the_effort_limits() {
    let w = world();
    let mut plant = w.plant();
    let mut controller = w.controller();
    let mut events = Vec::new();
    // A plan that asks for far too much acceleration.
    let wild = plan_from(plant.state(), 1, 0.05, 16, |_| [200.0; JOINTS]);
    let mut clamped = 0;
    for k in 0..200 {
        let offered = (k == 0).then_some(wild);
        let c = cycle(&mut controller, &mut plant, offered.as_ref(), &mut events).unwrap();
        for j in 0..JOINTS {
            assert!(
                c.tau[j].abs() <= w.robot.limits[j].effort,
                "cycle {k} joint {j}"
            );
            // A joint marked saturated sits exactly at its limit.
            if c.saturated_joints & (1 << j) != 0 {
                assert_eq!(c.tau[j].abs(), w.robot.limits[j].effort);
            }
        }
        clamped += u64::from(c.saturated_joints != 0);
        // Each command carries the running count, so nobody sampling them loses any.
        assert_eq!(c.saturated_commands, clamped, "cycle {k}");
    }
    // Saturated (counted), never rejected by the plant.
    assert!(clamped > 0);
    assert_eq!(controller.counters().saturated_commands, clamped);
    assert_eq!(plant.state().rejected_commands, 0);
}

#[test]
fn after_a_plant_restart_the_controller_starts_afresh_and_old_plans_are_dropped() {
    let w = world();
    let mut plant = w.plant();
    let mut controller = w.controller();
    let mut events = Vec::new();
    // Track a plan that lifts the shoulder (joint 2) by about 0.3 rad and the elbow (joint
    // 4) likewise, far from the start posture, then hold there.
    let lift = |t: f64| {
        let a = if t < 0.5 {
            1.2
        } else if t < 1.0 {
            -1.2
        } else {
            0.0
        };
        [0.0, a, 0.0, a, 0.0, 0.0, 0.0]
    };
    let plan = plan_from(plant.state(), 1, 0.1, 16, lift); // 1.5 s
    let mut late_plan = None;
    for k in 0..1600u64 {
        if k == 1450 {
            late_plan = Some(plan_from(plant.state(), 2, 0.1, 16, swing));
        }
        let offered = (k == 0).then_some(plan);
        cycle(&mut controller, &mut plant, offered.as_ref(), &mut events);
    }
    assert!(max_abs_diff(&plant.state().q, &w.plant().state().q) > 0.25);
    assert_eq!(controller.mode(), Mode::Hold, "the plan ran out");
    // The plant restarts from its start (simulated time 0, on its brakes): the controller
    // starts afresh, holding the new arm where it is; neither the old plan nor a blend from
    // the torque that held the old posture reaches it.
    let mut restarted = w.plant();
    let start_q = restarted.state().q;
    events.clear();
    for _ in 0..100 {
        cycle(&mut controller, &mut restarted, None, &mut events);
    }
    assert_eq!(controller.mode(), Mode::Hold);
    assert!(matches!(
        events.first(),
        Some(ControllerEvent::PlantRestarted {
            cycle: 1600,
            from_seq: 1599,
            to_seq: 0
        })
    ));
    // A plan the planner made from the old plant's states and sent late lies in the new
    // run's future: it is dropped, not tracked from its first knot.
    events.clear();
    for _ in 0..100 {
        cycle(
            &mut controller,
            &mut restarted,
            late_plan.as_ref(),
            &mut events,
        );
    }
    assert_eq!(controller.mode(), Mode::Hold);
    assert!(events.iter().any(|e| matches!(
        e,
        ControllerEvent::PlanRejected {
            plan_seq: 2,
            why: Reason::PlanAheadOfState,
            ..
        }
    )));
    let moved = max_abs_diff(&restarted.state().q, &start_q);
    assert!(moved < 0.002, "the restarted arm moved by {moved} rad");
    // A plan from the new run's states is tracked again.
    let fresh = plan_from(restarted.state(), 3, 0.05, 16, swing);
    cycle(&mut controller, &mut restarted, Some(&fresh), &mut events);
    assert_eq!(controller.mode(), Mode::Track);
}

/// Largest joint acceleration, per joint, between consecutive plant states `dt` apart.
fn accelerations(v0: &[f64; JOINTS], v1: &[f64; JOINTS], dt: f64) -> [f64; JOINTS] {
    std::array::from_fn(|j| (v1[j] - v0[j]).abs() / dt)
}

/// Tracks the swing to its fastest point, then the commands stop reaching the plant until
/// its brakes engage; then the controller answers every state again, its commands reaching
/// the plant `latency` steps later (0 in lockstep, 1 or 2 in real time), with a plan made
/// before the brakes arriving late. Returns the largest acceleration of each joint over
/// the 0.6 s after the release, the controller's events then, and the final speed.
fn brake_and_release(latency: usize) -> ([f64; JOINTS], Vec<ControllerEvent>, f64) {
    let w = world();
    let mut plant = w.plant();
    let mut controller = w.controller();
    let mut events = Vec::new();
    let dt = w.scene.physics.timestep;
    let start_ns = plant.state().sim_time_ns;
    let swing_plan = |state: &shm_schema::messages::RobotState, seq: u64| {
        let t0 = (state.sim_time_ns - start_ns) as f64 * 1e-9;
        plan_from(state, seq, 0.05, 16, |t| swing(t0 + t))
    };
    // Track the swing, replanned at 20 Hz, to its fastest point (joint 1 at 0.79 rad/s).
    let mut plan = None;
    for k in 0..500u64 {
        if k.is_multiple_of(50) {
            plan = Some(swing_plan(plant.state(), k / 50 + 1));
        }
        cycle(&mut controller, &mut plant, plan.as_ref(), &mut events);
    }
    assert_eq!(controller.mode(), Mode::Track);
    let speed = plant.state().v[0];
    assert!(speed > 0.7, "joint 1 at {speed} rad/s");
    // A plan made now reaches the controller late, after what follows.
    let late_plan = swing_plan(plant.state(), 100);
    // The controller's commands stop reaching the plant (a starved core): the plant steps
    // on without them and its brakes engage, stopping the arm their own way.
    for _ in 0..plant.brake_steps() + 2 {
        plant.step(None, &mut |_| {});
    }
    assert_ne!(plant.state().status & status::BRAKES_ENGAGED, 0);
    let braked_speed = plant.state().v[0];
    assert!(
        braked_speed > 0.2,
        "joint 1 at {braked_speed} rad/s on the brakes"
    );
    events.clear();
    let mut worst = [0.0f64; JOINTS];
    let mut previous = plant.state().v;
    let mut in_flight = std::collections::VecDeque::new();
    for _ in 0..600 {
        let state = *plant.state();
        let command = controller
            .cycle(Some(&state), Some(&late_plan), 0, &mut |e| events.push(e))
            .copied();
        in_flight.push_back(command);
        let arriving = if in_flight.len() > latency {
            in_flight.pop_front().flatten()
        } else {
            None
        };
        plant.step(arriving.as_ref(), &mut |_| {});
        // Each step the plant's command drove (the state after it has the brakes off).
        if plant.state().status & status::BRAKES_ENGAGED == 0 {
            let a = accelerations(&previous, &plant.state().v, dt);
            for j in 0..JOINTS {
                worst[j] = worst[j].max(a[j]);
            }
        }
        previous = plant.state().v;
        assert_eq!(controller.mode(), Mode::Hold);
    }
    assert_eq!(plant.state().status & status::BRAKES_ENGAGED, 0);
    let still = plant.state().v.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    // A plan from a state after the brakes is tracked again.
    let fresh = swing_plan(plant.state(), 101);
    cycle(&mut controller, &mut plant, Some(&fresh), &mut events);
    assert_eq!(controller.mode(), Mode::Track);
    (worst, events, still)
}

#[test]
fn when_the_brakes_stop_a_moving_arm_the_hold_goes_on_from_there_and_the_release_does_not_jump() {
    let deceleration = world().config.hold.deceleration;
    // The plans' largest acceleration bound (what the supervisor's run check allows too).
    let plan_bound = trajectory_qp::qp::REFERENCE_A_MAX
        .iter()
        .fold(0.0f64, |m, a| m.max(*a));
    for latency in 0..=1 {
        let (worst, events, still) = brake_and_release(latency);
        eprintln!(
            "commands {latency} step(s) late: largest accelerations after the release {worst:.3?} rad/s²"
        );
        // The brakes let go; the controller holds from where they left the arm, refuses
        // the plan from before them, and stops the arm at its hold deceleration, not with
        // a jump back onto the plan.
        assert!(
            events.iter().any(|e| matches!(
                e,
                ControllerEvent::ModeChanged {
                    from: Mode::Track,
                    to: Mode::Hold,
                    why: Reason::BrakesEngaged,
                    ..
                }
            )),
            "{events:?}"
        );
        assert!(events.iter().any(|e| matches!(
            e,
            ControllerEvent::PlanRejected {
                plan_seq: 100,
                why: Reason::PlannedBeforeBrakes,
                ..
            }
        )));
        for j in 0..JOINTS {
            // In lockstep the stop is the hold's (the dynamics' coupling adds a little);
            // a step late, the loop's delay adds a ring, still within what plans may do.
            let bound = if latency == 0 {
                1.25 * deceleration[j]
            } else {
                plan_bound
            };
            assert!(
                worst[j] < bound,
                "commands {latency} step(s) late, joint {}: {} rad/s² after the release \
                 (bound {bound})",
                j + 1,
                worst[j],
            );
        }
        assert!(still < 1e-3, "still moving at {still} rad/s");
    }
}

/// Joint 1 swung towards its upper limit at 1.3 rad/s, then no more plans: the hold's
/// gentle stop (1.5 rad/s^2) would take 0.56 rad, past the limit; the stop brakes harder
/// where it must, and the plant counts no step at the limit. With the stop held to its
/// gentle deceleration (and no overspeed stop, which a joint running at its limit starts)
/// the plant counts the joint at its limit (the check can fail).
fn run_into_joint_1_limit(max_deceleration: Option<[f64; JOINTS]>) -> (u64, f64) {
    let mut w = world();
    if let Some(m) = max_deceleration {
        w.config.hold.max_deceleration = m;
        w.config.hold.overspeed_deceleration = m;
        w.config.hold.overspeed_stop = false;
    }
    let mut plant = w.plant();
    let mut controller = w.controller();
    let mut events = Vec::new();
    let speed_up = |_: f64| [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let coast = |_: f64| [0.0; JOINTS];
    let mut highest = f64::NEG_INFINITY;
    for k in 0..4500u64 {
        // Plans of 0.1 s, one after the other: 1.3 s at 1 rad/s^2, then 1.3 s coasting.
        let plan = (k % 100 == 0 && k < 2600).then(|| {
            let seq = k / 100 + 1;
            if k < 1300 {
                plan_from(plant.state(), seq, 0.05, 3, speed_up)
            } else {
                plan_from(plant.state(), seq, 0.05, 3, coast)
            }
        });
        cycle(&mut controller, &mut plant, plan.as_ref(), &mut events);
        highest = highest.max(plant.state().q[0]);
    }
    assert_eq!(controller.mode(), Mode::Hold);
    assert_eq!(plant.state().safety.contact_steps_total(), 0);
    (plant.state().safety.joint_limit_steps, highest)
}

#[test]
fn the_holds_stop_brakes_harder_rather_than_run_a_joint_into_its_limit() {
    let upper = world().robot.limits[0].upper;
    let (limit_steps, highest) = run_into_joint_1_limit(None);
    assert_eq!(limit_steps, 0, "joint 1 reached {highest:.3} of {upper:.3}");
    assert!(
        highest > upper - 0.2,
        "the test must come near the limit: {highest:.3}"
    );
    let gentle = world().config.hold.deceleration;
    let (limit_steps, highest) = run_into_joint_1_limit(Some(gentle));
    assert!(
        limit_steps > 0,
        "the gentle stop ran joint 1 to {highest:.3} of {upper:.3} without a limit step counted"
    );
}

/// What a push did, counted by the plant: velocity-limit and joint-limit steps and contact
/// steps after the push ended, the largest joint acceleration then (rad/s^2), the fastest
/// joint speed over the run relative to its limit, and the controller's events.
struct PushOutcome {
    after: (u64, u64, u64),
    max_acceleration_after: f64,
    fastest: f64,
    events: Vec<ControllerEvent>,
    overspeed_stops: u64,
}

/// The arm holds its start posture on plans that coast from each measured state (the
/// most yielding planner there is: whatever speed a push gives, it keeps), replanned at
/// 50 Hz, and is pushed: 60 N on link 7 for 0.2 s. Then 1.5 s more.
fn push_the_wrist(
    config: impl FnOnce(&mut rt_controller::config::ControllerConfig),
) -> PushOutcome {
    let mut w = world();
    config(&mut w.config);
    let mut scenario = plant_sim::scenario::Scenario::hold(&w.scene);
    scenario.pushes = vec![plant_sim::scenario::Push {
        start_s: 0.5,
        duration_s: 0.2,
        body: "iiwa_link_7".into(),
        force: [0.0, 60.0, 0.0],
        torque: [0.0; 3],
    }];
    let mut plant =
        plant_sim::plant::Plant::new(&w.model, &w.scene.plant, scenario, &w.robot.limits).unwrap();
    let mut controller = w.controller();
    let dt = w.scene.physics.timestep;
    let coast = |_: f64| [0.0; JOINTS];
    let (mut pushing, mut pushed) = (false, false);
    let mut at_push_end = None;
    let mut max_acceleration_after = 0.0f64;
    let mut fastest = 0.0f64;
    let mut events = Vec::new();
    for k in 0..2200u64 {
        let state = *plant.state();
        let plan = k
            .is_multiple_of(20)
            .then(|| plan_from(&state, k / 20 + 1, 0.05, 6, coast));
        let command = controller
            .cycle(Some(&state), plan.as_ref(), 0, &mut |e| events.push(e))
            .copied();
        plant.step(command.as_ref(), &mut |e| match e {
            plant_sim::plant::PlantEvent::PushStarted { .. } => (pushing, pushed) = (true, true),
            plant_sim::plant::PlantEvent::PushEnded { .. } => pushing = false,
            _ => {}
        });
        let after = *plant.state();
        for j in 0..JOINTS {
            fastest = fastest.max(after.v[j].abs() / w.robot.limits[j].velocity);
        }
        if pushed && !pushing {
            at_push_end.get_or_insert(state.safety);
            let a = accelerations(&state.v, &after.v, dt);
            max_acceleration_after = a.iter().fold(max_acceleration_after, |m, x| m.max(*x));
        }
    }
    assert!(pushed, "the push must have acted");
    let end = at_push_end.expect("the push ended");
    let s = plant.state().safety;
    PushOutcome {
        after: (
            s.velocity_limit_steps - end.velocity_limit_steps,
            s.joint_limit_steps - end.joint_limit_steps,
            s.contact_steps_total() - end.contact_steps_total(),
        ),
        max_acceleration_after,
        fastest,
        events,
        overspeed_stops: controller.counters().overspeed_stops,
    }
}

#[test]
fn a_pushed_arm_is_stopped_hard_and_nothing_is_counted_after_the_push() {
    let config = world().config;
    let bound = config
        .hold
        .overspeed_deceleration
        .iter()
        .fold(0.0f64, |m, a| m.max(*a));
    let o = push_the_wrist(|_| {});
    eprintln!(
        "overspeed stop: after the push {:?} (velocity-limit, joint-limit, contact steps), largest acceleration {:.1} rad/s², fastest joint {:.2}x its limit, {} stops",
        o.after, o.max_acceleration_after, o.fastest, o.overspeed_stops
    );
    assert!(o.overspeed_stops >= 1);
    assert!(o.events.iter().any(|e| matches!(
        e,
        ControllerEvent::ModeChanged {
            from: Mode::Track,
            to: Mode::Hold,
            why: Reason::Overspeed,
            ..
        }
    )));
    assert!(o.events.iter().any(|e| matches!(
        e,
        ControllerEvent::PlanRejected {
            why: Reason::PlannedWhileOverspeed,
            ..
        }
    )));
    assert_eq!(o.after, (0, 0, 0), "steps counted after the push");
    assert!(
        o.max_acceleration_after <= 1.05 * bound,
        "{} rad/s² after the push (the stop's bound {bound})",
        o.max_acceleration_after
    );
    // The check can fail: without the stop the same push leaves the arm too fast after it
    // has ended, and the plant counts it.
    let weak = push_the_wrist(|c| c.hold.overspeed_stop = false);
    eprintln!(
        "no overspeed stop: after the push {:?}, fastest joint {:.2}x its limit",
        weak.after, weak.fastest
    );
    assert!(weak.after.0 > 0, "{:?}", weak.after);
}

#[test]
fn the_overspeed_stop_keeps_the_direction_of_motion_and_stops_every_joint_together() {
    let w = world();
    let limits = rt_controller::controller::StopLimits {
        lower: std::array::from_fn(|j| w.robot.limits[j].lower),
        upper: std::array::from_fn(|j| w.robot.limits[j].upper),
        max_deceleration: w.config.hold.max_deceleration,
    };
    let bound = w.config.hold.overspeed_deceleration;
    let state = shm_schema::messages::RobotState {
        q: [0.0, 0.5, 0.0, -1.0, 0.0, 0.5, 0.0],
        v: [0.3, -0.2, 0.0, 0.5, 2.0, -6.0, 1.0],
        sim_time_ns: 1_000_000_000,
        ..Default::default()
    };
    let stop = rt_controller::controller::StopProfile::along_one_path(&state, &bound, &limits);
    // Joint 6 is the fastest for its bound: it brakes at the bound, the others slower.
    let t_stop: f64 = 6.0 / bound[5];
    for (j, d) in stop.deceleration.iter().enumerate() {
        assert!(
            *d <= bound[j] + 1e-12,
            "joint {}: {d} over {}",
            j + 1,
            bound[j]
        );
    }
    assert!((stop.deceleration[5] - bound[5]).abs() < 1e-9);
    for step in 0..=10 {
        let t = t_stop * step as f64 / 10.0;
        let d = stop.desired(state.sim_time_ns + (t * 1e9) as u64);
        // Every joint's speed is the same share of where it began: one joint-space line.
        let share = 1.0 - t / t_stop;
        for j in 0..JOINTS {
            assert!(
                (d.v[j] - share * state.v[j]).abs() < 1e-6,
                "t {t:.4}: joint {} at {} rad/s, {} on the line",
                j + 1,
                d.v[j],
                share * state.v[j]
            );
        }
    }
}
