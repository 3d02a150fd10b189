//! plant-sim and rt-controller together in real time, as separate processes: the arm holds
//! still without a plan, tracks hand-given plans (`vocam hand-plan`), and stops and holds
//! when they stop; both processes leave readable interval logs.

use std::time::{Duration, Instant};

use base64::prelude::*;
use bench::hand_plan::swing_acceleration;
use hdrhistogram::Histogram;
use hdrhistogram::serialization::Deserializer;
use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
use iceoryx2::port::update_connections::UpdateConnections as _;
use realtime::max_abs_diff;
use rt_controller::config::ControllerConfig;
use rt_controller::controller::interpolate;
use shm_schema::messages::{
    Heartbeat, Plan, RobotState, TorqueCommand, command_mode, heartbeat_flags, status,
};
use shm_schema::{Channel, publisher, recording_subscriber, subscriber};
use vocam_tests::{StackProcess, TempDir, asset, stack_names, start_lockstep_plant};

/// Counts per tag in an interval log, and the number of intervals per tag.
fn interval_counts(path: &std::path::Path) -> Vec<(String, u64, u64)> {
    let text = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut decoder = Deserializer::new();
    let mut out: Vec<(String, u64, u64)> = Vec::new();
    for entry in IntervalLogIterator::new(&text) {
        if let LogEntry::Interval(h) = entry.unwrap() {
            let tag = h.tag().unwrap().as_str().to_string();
            let bytes = BASE64_STANDARD.decode(h.encoded_histogram()).unwrap();
            let hist: Histogram<u64> = decoder.deserialize(&mut bytes.as_slice()).unwrap();
            match out.iter_mut().find(|(t, ..)| *t == tag) {
                Some(row) => {
                    row.1 += hist.len();
                    row.2 += 1;
                }
                None => out.push((tag, hist.len(), 1)),
            }
        }
    }
    out
}

#[test]
fn the_stack_holds_tracks_hand_given_plans_and_holds_again_in_real_time() {
    let names = stack_names("stack");
    let dir = TempDir::new("stack");
    let node = names.node().unwrap();
    let states = subscriber::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let plans = subscriber::<Plan>(&node, &names, Channel::Plan).unwrap();
    let beats = subscriber::<Heartbeat>(&node, &names, Channel::Heartbeat).unwrap();
    let commands = subscriber::<TorqueCommand>(&node, &names, Channel::TorqueCommand).unwrap();
    let plant_dir = dir.path("plant");
    let controller_dir = dir.path("controller");
    // On the controller's core below it, as `assets/stack.toml` places them.
    let mut plant = StackProcess::start(
        "plant-sim",
        &names,
        &[
            "--no-camera",
            "--run-dir",
            plant_dir.to_str().unwrap(),
            "--cpu",
            "1",
            "--priority",
            "70",
        ],
    );
    let mut controller = StackProcess::start(
        "rt-controller",
        &names,
        &["--run-dir", controller_dir.to_str().unwrap()],
    );

    let mut seen_states: Vec<RobotState> = Vec::new();
    let mut seen_plans: Vec<Plan> = Vec::new();
    let mut controller_beat = None;
    let mut seen_commands: Vec<TorqueCommand> = Vec::new();
    let mut poll = |seen_states: &mut Vec<RobotState>, seen_plans: &mut Vec<Plan>| {
        while let Some(c) = commands.receive().unwrap() {
            seen_commands.push(*c.payload());
        }
        while let Some(s) = states.receive().unwrap() {
            seen_states.push(*s.payload());
        }
        while let Some(p) = plans.receive().unwrap() {
            seen_plans.push(*p.payload());
        }
        while let Some(h) = beats.receive().unwrap() {
            if h.process.starts_with(b"rt-controller") {
                controller_beat = Some(*h.payload());
            }
        }
    };
    let sim_s = |seen: &Vec<RobotState>| seen.last().map_or(0.0, |s| s.sim_time_ns as f64 * 1e-9);
    let wait_until = |t: f64,
                      poll: &mut dyn FnMut(&mut Vec<RobotState>, &mut Vec<Plan>),
                      seen_states: &mut Vec<RobotState>,
                      seen_plans: &mut Vec<Plan>| {
        let give_up = Instant::now() + Duration::from_secs(60);
        while sim_s(seen_states) < t {
            assert!(
                Instant::now() < give_up,
                "the plant stopped at {} s",
                sim_s(seen_states)
            );
            poll(seen_states, seen_plans);
            std::thread::sleep(Duration::from_micros(100));
        }
    };

    // Hold: no plan yet.
    wait_until(1.5, &mut poll, &mut seen_states, &mut seen_plans);
    // Track: hand-given plans for 3 s.
    let mut hand = StackProcess::start_raw(
        "vocam",
        &names,
        &[
            "hand-plan",
            "--prefix",
            &names.prefix,
            "--root",
            &names.root,
            "--duration-s",
            "3",
        ],
    );
    let give_up = Instant::now() + Duration::from_secs(60);
    while !hand.exited() {
        assert!(Instant::now() < give_up);
        poll(&mut seen_states, &mut seen_plans);
        std::thread::sleep(Duration::from_micros(100));
    }
    let hand_out = hand.finish();
    // Hold again once the last plan has run out (0.75 s horizon).
    let after = sim_s(&seen_states) + 2.0;
    wait_until(after, &mut poll, &mut seen_states, &mut seen_plans);
    let beat = controller_beat.expect("a heartbeat from rt-controller");
    controller.terminate();
    let controller_out = controller.finish();
    plant.terminate();
    let plant_out = plant.finish();

    // 1. Hold: still, brakes off.
    let hold: Vec<&RobotState> = seen_states
        .iter()
        .filter(|s| (0.3..1.4).contains(&(s.sim_time_ns as f64 * 1e-9)))
        .collect();
    assert!(hold.len() > 500, "{} hold states seen", hold.len());
    for s in &hold {
        assert_eq!(s.status & status::BRAKES_ENGAGED, 0, "state {}", s.seq);
        assert!(
            max_abs_diff(&s.q, &hold[0].q) < 2e-3,
            "drift at state {}",
            s.seq
        );
    }

    // 2. Track: each state against the newest plan the controller could have had.
    assert!(
        seen_plans.len() > 40,
        "{} plans seen; hand-plan said {hand_out}",
        seen_plans.len()
    );
    let first_plan_ns = seen_plans[0].state_sim_time_ns;
    let last_plan_ns = seen_plans.last().unwrap().state_sim_time_ns;
    let (mut worst, mut compared) = (0.0f64, 0);
    for s in &seen_states {
        if s.sim_time_ns < first_plan_ns + 200_000_000 || s.sim_time_ns > last_plan_ns {
            continue;
        }
        let Some(plan) = seen_plans
            .iter()
            .rev()
            .find(|p| p.state_sim_time_ns + 5_000_000 <= s.sim_time_ns)
        else {
            continue;
        };
        let t = (s.sim_time_ns - plan.state_sim_time_ns) as f64 * 1e-9;
        if let Some(d) = interpolate(plan, t) {
            worst = worst.max(max_abs_diff(&s.q, &d.q));
            compared += 1;
        }
    }
    eprintln!("real-time tracking: worst error {worst:.5} rad over {compared} states");
    assert!(compared > 1000, "{compared} states compared");
    assert!(worst < 0.02, "worst tracking error {worst} rad");
    let swing = seen_states
        .iter()
        .filter(|s| s.sim_time_ns > first_plan_ns)
        .map(|s| (s.q[0] - hold[0].q[0]).abs())
        .fold(0.0, f64::max);
    assert!(swing > 0.2, "joint 1 swung by {swing} rad only");

    // 3. Hold again: the controller says so; the hold stops the arm from the motion the
    // last plan ended with, each joint at its hold deceleration, and the arm then stays
    // where it stopped.
    assert_eq!(beat.mode, command_mode::HOLD, "{controller_out}");
    assert_ne!(beat.flags & heartbeat_flags::DEGRADED, 0);
    let last_plan = seen_plans.last().unwrap();
    let hold_from_ns =
        last_plan_ns + (rt_controller::controller::horizon_s(last_plan) * 1e9) as u64;
    let at_hold = seen_states
        .iter()
        .find(|s| s.sim_time_ns >= hold_from_ns)
        .expect("states after the last plan ran out");
    let deceleration = ControllerConfig::from_file(asset("controller.toml"))
        .unwrap()
        .hold
        .deceleration;
    let stop_s = (0..at_hold.v.len())
        .map(|j| at_hold.v[j].abs() / deceleration[j])
        .fold(0.0, f64::max);
    // Stopped, with 0.1 s for the tracking error to settle.
    let still_from_ns = at_hold.sim_time_ns + ((stop_s + 0.1) * 1e9) as u64;
    let tail: Vec<&RobotState> = seen_states
        .iter()
        .filter(|s| s.sim_time_ns >= still_from_ns)
        .collect();
    assert!(
        tail.len() > 300,
        "{} states after the stop ({stop_s:.3} s from {:.3} s)",
        tail.len(),
        at_hold.sim_time_ns as f64 * 1e-9
    );
    for s in &tail {
        assert!(
            max_abs_diff(&s.q, &tail[0].q) < 2e-3,
            "drift at state {}: {:.5} rad from state {} (stop of {stop_s:.3} s from {:.3} s)",
            s.seq,
            max_abs_diff(&s.q, &tail[0].q),
            tail[0].seq,
            at_hold.sim_time_ns as f64 * 1e-9
        );
        assert_eq!(s.status & status::BRAKES_ENGAGED, 0);
    }
    assert!(
        controller_out.contains("hold -> track (a fresh plan)"),
        "{controller_out}"
    );
    assert!(
        controller_out.contains("track -> hold (the plan ran past its horizon)"),
        "{controller_out}"
    );

    // 4. A cycle per state: each command answers a state published before it, and a
    // later state than the command before it, except for the cycles the controller ran
    // without a new state (its missed deadlines).
    let published: std::collections::HashMap<u64, u64> = seen_states
        .iter()
        .map(|s| (s.seq, s.publish_time_ns))
        .collect();
    let (mut checked, mut repeats) = (0, 0);
    for pair in seen_commands.windows(2) {
        let (before, c) = (&pair[0], &pair[1]);
        assert!(
            c.state_seq >= before.state_seq,
            "command {} went back",
            c.seq
        );
        if c.seq == before.seq + 1 && c.state_seq == before.state_seq {
            repeats += 1;
        }
        if let Some(t) = published.get(&c.state_seq) {
            assert!(
                c.publish_time_ns >= *t,
                "command {} answers state {}, published after it",
                c.seq,
                c.state_seq
            );
            checked += 1;
        }
    }
    assert!(checked > 1000, "{checked} commands checked");
    let summary: serde_json::Value = serde_json::from_slice(
        &std::fs::read(controller_dir.join("rt-controller-summary.json")).unwrap(),
    )
    .unwrap();
    let missed = summary["missed_deadlines"]["total"].as_u64().unwrap();
    assert!(
        repeats <= missed,
        "{repeats} consecutive commands answered the same state; the controller ran {missed} \
         cycles without a new one"
    );

    // 5. The interval logs read back, one interval a second.
    let c = interval_counts(&controller_dir.join("rt-controller.hlog"));
    let wake = c.iter().find(|(t, ..)| t == "wake_latency").unwrap();
    assert!(
        wake.1 > 4000 && wake.2 >= 4,
        "controller wake_latency {wake:?}"
    );
    let p = interval_counts(&plant_dir.join("plant-sim.hlog"));
    let round_trip = p.iter().find(|(t, ..)| t == "command_round_trip").unwrap();
    assert!(
        round_trip.1 > 4000,
        "plant command_round_trip {round_trip:?}; {plant_out}"
    );
    assert!(summary["cycles"].as_u64().unwrap() > 4000);
    assert_eq!(summary["final_mode"], "hold");
    let events = std::fs::read_to_string(controller_dir.join("rt-controller-events.log")).unwrap();
    assert!(events.contains("hold -> track"), "{events}");
}

#[test]
fn in_lockstep_the_arm_tracks_a_plan_over_its_horizon_then_holds() {
    let names = stack_names("lockstep_ctl");
    let node = names.node().unwrap();
    // A recording subscriber: with a latest-value buffer a lockstep run at full speed on a
    // loaded machine outran this observer (2 states seen, in a fresh-clone CI).
    let states = recording_subscriber::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let plans = publisher::<Plan>(&node, &names, Channel::Plan).unwrap();
    let beats = subscriber::<Heartbeat>(&node, &names, Channel::Heartbeat).unwrap();
    // The plan is made from the plant's known first state (the start posture, at rest, at
    // t = 0) and is in place before the plant starts: lockstep runs far faster than this
    // test could answer the first state.
    let first = RobotState {
        seq: 0,
        sim_time_ns: 0,
        publish_time_ns: 0,
        q: plant_sim::scenario::DEFAULT_INITIAL_Q,
        v: [0.0; 7],
        ..RobotState::default()
    };
    let amplitude = [0.25, 0.0, 0.0, -0.1, 0.0, 0.2, 0.0];
    let accelerations: Vec<[f64; 7]> = (0..15)
        .map(|k| swing_acceleration(&amplitude, 2.0, k as f64 * 0.05))
        .collect();
    let plan = Plan::from_accelerations(1, &first, 0.05, &accelerations, 0);
    plans.send_copy(plan).unwrap();
    let mut controller = StackProcess::start("rt-controller", &names, &["--lockstep"]);
    // Once the controller is up, keep offering the plan (history reaches a new subscriber
    // on the publisher's next update) for a moment before the plant starts.
    let give_up = Instant::now() + Duration::from_secs(30);
    while beats.receive().unwrap().is_none() {
        assert!(Instant::now() < give_up, "no heartbeat from rt-controller");
        let _ = plans.update_connections();
        std::thread::sleep(Duration::from_millis(1));
    }
    for _ in 0..300 {
        let _ = plans.update_connections();
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut plant = start_lockstep_plant(&names, &["--max-steps", "1500"]);
    let mut seen: Vec<RobotState> = Vec::new();
    let give_up = Instant::now() + Duration::from_secs(60);
    while !plant.exited() {
        assert!(Instant::now() < give_up, "lockstep run did not finish");
        while let Some(s) = states.receive().unwrap() {
            seen.push(*s.payload());
        }
        std::thread::sleep(Duration::from_micros(50));
    }
    while let Some(s) = states.receive().unwrap() {
        seen.push(*s.payload());
    }
    plant.finish();
    controller.terminate();
    let out = controller.finish();
    // Tracked from the first cycle: its one change into tracking is the first cycle's.
    assert_eq!(out.matches("hold -> track").count(), 1, "{out}");
    assert!(out.contains("cycle 0: hold -> track"), "{out}");
    // The plant and the controller run in lockstep; this observer is not part of it and
    // may miss states, but sees the run to its last step.
    assert_eq!(seen.last().unwrap().seq, 1500);
    assert!(seen.len() > 300, "{} states seen", seen.len());
    let mut worst = 0.0f64;
    for s in seen.iter().filter(|s| s.seq <= 740) {
        let t = (s.sim_time_ns - plan.state_sim_time_ns) as f64 * 1e-9;
        let d = interpolate(&plan, t).unwrap();
        worst = worst.max(max_abs_diff(&s.q, &d.q));
    }
    eprintln!("lockstep tracking: worst error {worst:.5} rad");
    // One plan, no replanning. The plan is the exact motion of its accelerations, so what
    // is left is the controller's tracking of MuJoCo's arm. Measured: 0.11 mrad (5.6 mrad
    // with the former semi-implicit plans, read with q = q_k + v_{k+1} s, which no motion
    // with the plan's own accelerations follows).
    assert!(worst < 0.001, "worst tracking error {worst} rad");
    assert!(
        out.contains("track -> hold (the plan ran past its horizon)"),
        "{out}"
    );
    let tail: Vec<&RobotState> = seen.iter().filter(|s| s.seq >= 1250).collect();
    for s in &tail {
        assert!(
            max_abs_diff(&s.q, &tail[0].q) < 2e-3,
            "drift in the hold at {}",
            s.seq
        );
    }
}

#[test]
fn a_refused_real_time_set_up_is_said_loudly_and_flagged_in_the_heartbeat() {
    let names = stack_names("refused");
    let node = names.node().unwrap();
    let beats = subscriber::<Heartbeat>(&node, &names, Channel::Heartbeat).unwrap();
    // No CPU 99 to pin to, and no SCHED_FIFO asked for: the loop runs anyway.
    let mut controller = StackProcess::start(
        "rt-controller",
        &names,
        &["--cpu", "99", "--priority", "0", "--max-cycles", "2000"],
    );
    let mut flags = None;
    let give_up = Instant::now() + Duration::from_secs(60);
    while !controller.exited() {
        assert!(Instant::now() < give_up);
        while let Some(h) = beats.receive().unwrap() {
            flags = Some(h.flags);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let out = controller.finish();
    let flags = flags.expect("a heartbeat");
    assert_ne!(flags & heartbeat_flags::PINNING_REFUSED, 0, "{flags:b}");
    assert_ne!(
        flags & heartbeat_flags::RT_SCHEDULING_REFUSED,
        0,
        "{flags:b}"
    );
    assert!(
        out.contains("WARNING: running WITHOUT full real-time set-up"),
        "{out}"
    );
    assert!(out.contains("pinning refused: no CPU 99"), "{out}");
    assert!(out.contains("SCHED_FIFO refused"), "{out}");
    assert!(out.contains("stopped after 2000 cycles"), "{out}");
}
