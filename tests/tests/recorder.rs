//! The recorder process against a stack this test plays: every channel in the file with
//! its schema, the stack's messages back bit for bit, missed messages counted, Foxglove's
//! views decodable and right, and a recorder killed mid-run leaving a file readable up to
//! its last flush (a restarted one starting a new file beside it); and a recorded lockstep
//! run replayed (`vocam replay --pace lockstep`) into a fresh planner makes the same plans.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::time::{Duration, Instant};

use foxglove::Decode;
use recorder::read::for_each_message;
use recorder::recorder::raw_topic;
use recorder::views::topic;
use robot_model::Model;
use shm_schema::messages::{
    CameraFrame, Heartbeat, JOINTS, NO_ROTATION_WXYZ, Plan, RobotState, TargetMeasurement,
    TorqueCommand,
};
use shm_schema::raw::{RawMessage, check_channel};
use shm_schema::{Channel, StackNames, loan_default_frame, publisher, subscriber};
use vocam_tests::{StackProcess, TempDir, asset, stack_names, start_lockstep_plant, two_targets};

fn state(seq: u64) -> RobotState {
    RobotState {
        seq,
        sim_time_ns: seq * 1_000_000,
        publish_time_ns: 1_000_000_000 + seq * 1_000_000,
        q: std::array::from_fn(|j| 0.01 * seq as f64 + 0.1 * j as f64),
        v: [0.25; JOINTS],
        ..RobotState::default()
    }
}

/// Waits for the recorder's heartbeat saying it has recorded `at_least` of the stack's
/// messages, then for the heartbeat after it: the recorder flushes more often than it
/// beats, so everything recorded by the first has been flushed by the second.
fn wait_until_recorded_and_flushed(names: &StackNames, at_least: u64) {
    let node = names.node().unwrap();
    let beats = subscriber::<Heartbeat>(&node, names, Channel::Heartbeat).unwrap();
    let give_up = Instant::now() + Duration::from_secs(60);
    let mut recorded_at: Option<u64> = None;
    loop {
        assert!(
            Instant::now() < give_up,
            "the recorder did not record {at_least} messages"
        );
        while let Some(b) = beats.receive().unwrap() {
            let b = b.payload();
            match recorded_at {
                None if b.cycles >= at_least => recorded_at = Some(b.seq),
                Some(seq) if b.seq > seq => return,
                _ => {}
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The robot states of a recording, decoded, in file order.
fn recorded_states(path: &std::path::Path) -> (Vec<RobotState>, recorder::read::ReadEnd) {
    let mut states = Vec::new();
    let end = for_each_message(path, |m| {
        if m.topic == raw_topic(Channel::RobotState) {
            check_channel::<RobotState>(m.topic, m.schema, m.metadata).unwrap();
            let mut s = RobotState::default();
            RobotState::decode_into(m.data, &mut s, m.topic).unwrap();
            states.push(s);
        }
        ControlFlow::Continue(())
    })
    .unwrap();
    (states, end)
}

#[test]
fn every_channel_is_recorded_with_its_schema_and_a_killed_recorder_leaves_a_readable_file() {
    let names = stack_names("recorder");
    let dir = TempDir::new("recorder");
    let run_dir = dir.path("rec");
    let node = names.node().unwrap();
    let states = publisher::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let targets = publisher::<TargetMeasurement>(&node, &names, Channel::Target).unwrap();
    let plans = publisher::<Plan>(&node, &names, Channel::Plan).unwrap();
    let frames = publisher::<CameraFrame>(&node, &names, Channel::CameraFrame).unwrap();
    let start = |names: &StackNames| {
        StackProcess::start(
            "recorder",
            names,
            &[
                "--run-dir",
                run_dir.to_str().unwrap(),
                "--flush-ms",
                "100",
                "--poll-ms",
                "2",
                // As the stack descriptions place it: off the controller's and plant's core.
                "--cpu",
                "0",
            ],
        )
    };

    // First recorder: a batch recorded and flushed, a second batch, then SIGKILL.
    let mut first = start(&names);
    vocam_tests::wait_for_heartbeats(&names, &["recorder"]);
    for seq in 1..=300 {
        states.send_copy(state(seq)).unwrap();
    }
    for seq in 1..=10 {
        targets
            .send_copy(TargetMeasurement::motion_capture(
                seq,
                seq * 30_000_000,
                1_000_000_000 + seq * 30_000_000,
                [0.5, 0.1 * seq as f64, 0.4],
                NO_ROTATION_WXYZ,
            ))
            .unwrap();
    }
    let mut plan = Plan::from_accelerations(1, &state(0), 0.05, &[[0.0; JOINTS]; 3], 0);
    plan.publish_time_ns = 1_200_000_000;
    plan.knots = 3;
    for k in 0..3 {
        plan.q[k] = state(100 * k as u64).q;
    }
    plans.send_copy(plan).unwrap();
    let mut sample = loan_default_frame(&frames).unwrap();
    let frame = sample.payload_mut();
    frame.seq = 1;
    frame.publish_time_ns = 1_100_000_000;
    (frame.width, frame.height) = (64, 64);
    frame.camera_rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    for i in 0..64 * 64 {
        frame.rgb[3 * i] = (i % 251) as u8;
        frame.depth_m[i] = 1.0 + i as f32 * 1e-4;
    }
    sample.send().unwrap();
    wait_until_recorded_and_flushed(&names, 300 + 10 + 1 + 1);
    for seq in 301..=400 {
        states.send_copy(state(seq)).unwrap();
    }
    first.child.kill().unwrap();
    first.child.wait().unwrap();

    let partial = run_dir.join("run.mcap.partial");
    assert!(
        !run_dir.join("run.mcap").exists(),
        "a killed recorder's file has its final name"
    );
    let (seen, end) = recorded_states(&partial);
    assert!(
        end.cut_off.is_some(),
        "a killed recorder's file reads as whole: {end:?}"
    );
    let seqs: Vec<u64> = seen.iter().map(|s| s.seq).collect();
    assert!(
        seqs.len() >= 300 && seqs[..300] == (1..=300).collect::<Vec<_>>()[..],
        "the flushed batch is in the file in order: {} states, first {:?}",
        seqs.len(),
        &seqs[..seqs.len().min(5)]
    );
    assert!(
        seen.iter()
            .all(|s| s.q == state(s.seq).q && s.v == state(s.seq).v),
        "states come back bit for bit"
    );

    // Second recorder, same run folder: a file of its own; seq 425 never published.
    let mut second = start(&names);
    vocam_tests::wait_for_heartbeats(&names, &["recorder"]);
    for seq in (401..=450).filter(|&s| s != 425) {
        states.send_copy(state(seq)).unwrap();
    }
    wait_until_recorded_and_flushed(&names, 49);
    second.terminate();
    let out = second.finish();
    let path = run_dir.join("run-2.mcap");
    assert!(path.exists(), "the restarted recorder's file: {out}");
    assert!(!recorder::recording::partial_path(&path).exists());

    // The summary (written by a clean stop) lists every channel with its schema.
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a cleanly stopped recording has a summary");
    let listed: BTreeMap<String, String> = summary
        .channels
        .values()
        .map(|c| {
            let schema = c.schema.as_ref().map_or("", |s| s.name.as_str());
            (c.topic.clone(), schema.to_string())
        })
        .collect();
    for channel in Channel::ALL {
        assert!(
            listed
                .get(&raw_topic(channel))
                .is_some_and(|s| s.starts_with("vocam.")),
            "{} missing or without its schema: {listed:?}",
            raw_topic(channel)
        );
    }
    for (t, schema) in [
        (topic::TRANSFORMS, "foxglove.FrameTransforms"),
        (topic::JOINT_STATES, "foxglove.JointStates"),
        (topic::TARGET, "foxglove.PoseInFrame"),
        (topic::OBSTACLES, "foxglove.SceneUpdate"),
        (topic::FLANGE_PATH, "foxglove.SceneUpdate"),
        (topic::RGB, "foxglove.RawImage"),
        (topic::DEPTH, "foxglove.RawImage"),
    ] {
        assert_eq!(listed.get(t).map(String::as_str), Some(schema), "{t}");
    }
    let summary_json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("recorder-summary.json")).unwrap(),
    )
    .unwrap();
    let state_tap = summary_json["counts"]["taps"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["channel"] == "robot_state")
        .unwrap()
        .clone();
    assert_eq!(
        state_tap["missed"], 1,
        "the unpublished seq 425: {state_tap}"
    );
    let (seen, end) = recorded_states(&path);
    assert_eq!(end.cut_off, None);
    assert_eq!(seen.last().map(|s| s.seq), Some(450));
    // The same file cut where its summary starts ends on a record's boundary, as a recorder
    // killed just after a flush leaves it: every message reads, and it is still cut off.
    let footer = mcap::read::footer(&bytes).unwrap();
    let cut = dir.path("cut.mcap");
    std::fs::write(&cut, &bytes[..footer.summary_start as usize]).unwrap();
    let (cut_seen, cut_end) = recorded_states(&cut);
    assert_eq!(cut_seen.len(), seen.len());
    assert!(cut_end.cut_off.is_some(), "{cut_end:?}");

    // The first file's views: the link frames and joint states of a recorded state.
    let model = Model::from_urdf_file(asset("iiwa14.urdf")).unwrap();
    let (mut transforms, mut joints, mut images, mut paths) = (None, None, 0, None);
    for_each_message(&partial, |m| {
        match m.topic {
            t if t == topic::TRANSFORMS && transforms.is_none() => {
                let tf = foxglove::messages::FrameTransforms::decode(m.data).unwrap();
                if tf.transforms.len() > 1 {
                    transforms = Some(tf);
                }
            }
            t if t == topic::JOINT_STATES && joints.is_none() => {
                joints = Some(foxglove::messages::JointStates::decode(m.data).unwrap());
            }
            t if t == topic::RGB || t == topic::DEPTH => {
                let image = foxglove::messages::RawImage::decode(m.data).unwrap();
                assert_eq!((image.width, image.height), (64, 64));
                let bytes_per_pixel = if t == topic::RGB { 3 } else { 4 };
                assert_eq!(image.data.len(), 64 * 64 * bytes_per_pixel);
                if t == topic::DEPTH {
                    let d = f32::from_le_bytes(image.data[4..8].try_into().unwrap());
                    assert_eq!(d, 1.0 + 1e-4);
                }
                images += 1;
            }
            t if t == topic::FLANGE_PATH => {
                paths = Some(foxglove::messages::SceneUpdate::decode(m.data).unwrap());
            }
            _ => {}
        }
        ControlFlow::Continue(())
    })
    .unwrap();
    let transforms = transforms.expect("link frames recorded");
    let children: Vec<&str> = transforms
        .transforms
        .iter()
        .map(|t| t.child_frame_id.as_str())
        .collect();
    for frame in &model.frames {
        assert!(
            children.contains(&frame.name.as_str()),
            "{} not in {children:?}",
            frame.name
        );
    }
    let joints = joints.expect("joint states recorded");
    let first_state = state(1);
    let positions: Vec<f64> = joints.joints.iter().map(|j| j.position.unwrap()).collect();
    assert_eq!(positions, first_state.q.to_vec());
    assert_eq!(images, 2, "one RGB and one depth image");
    // The plan's flange path: one point per knot, where the model puts the flange.
    let update = paths.expect("the plan's flange path");
    let points = &update.entities[0].lines[0].points;
    assert_eq!(points.len(), 3);
    for (k, p) in points.iter().enumerate() {
        let flange = vocam_tests::flange(&model, &state(100 * k as u64).q);
        assert_eq!([p.x, p.y, p.z], flange, "knot {k}");
    }
}

#[test]
fn a_recorder_that_falls_a_whole_buffer_behind_counts_what_was_overwritten() {
    // The recorder's taps keep the newest `record_buffer` messages (iceoryx2's safe
    // overflow): a stall longer than that overwrites the oldest without an error, and the
    // sequence numbers name what was lost. The largest backlog shows it was the buffer.
    let names = stack_names("rec-overflow");
    let node = names.node().unwrap();
    let commands = publisher::<TorqueCommand>(&node, &names, Channel::TorqueCommand).unwrap();
    let mut taps = recorder::taps::Taps::open(&node, &names).unwrap();
    let command = |seq| TorqueCommand {
        seq,
        publish_time_ns: seq * 1_000_000,
        ..TorqueCommand::default()
    };
    let buffer = Channel::TorqueCommand.record_buffer() as u64;
    let tap =
        |taps: &recorder::taps::Taps| taps.counts().tap(Channel::TorqueCommand).unwrap().clone();
    let mut kept = Vec::new();
    // Polled after each one: nothing missed, one waiting at a time.
    for seq in 1..=10 {
        commands.send_copy(command(seq)).unwrap();
        taps.poll(&mut |m| {
            kept.push(m.seq);
            true
        });
    }
    let t = tap(&taps);
    assert_eq!((t.received, t.missed, t.largest_backlog), (10, 0, 1));
    assert_eq!(kept, (1..=10).collect::<Vec<_>>());
    // A stall of a buffer and 14: the 14 oldest are gone, counted, and the poll after it
    // found the buffer full.
    for seq in 11..=10 + buffer + 14 {
        commands.send_copy(command(seq)).unwrap();
    }
    taps.poll(&mut |m| {
        kept.push(m.seq);
        true
    });
    let t = tap(&taps);
    assert_eq!(t.received, 10 + buffer, "{t:?}");
    assert_eq!(t.missed, 14, "{t:?}");
    assert_eq!(t.first_gap, Some([10, 25]), "{t:?}");
    assert_eq!((t.largest_backlog, t.buffer), (buffer, buffer), "{t:?}");
    assert_eq!(kept.last(), Some(&(10 + buffer + 14)));
    // A writer with no room: received, and counted as dropped, not as missed.
    for seq in 10 + buffer + 15..10 + buffer + 18 {
        commands.send_copy(command(seq)).unwrap();
    }
    taps.poll(&mut |_| false);
    let t = tap(&taps);
    assert_eq!(
        (t.received, t.missed, t.dropped),
        (10 + buffer + 3, 14, 3),
        "{t:?}"
    );
}

/// A summary file of a process, as JSON.
fn json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The recorded lockstep run's length.
const PLANT_STEPS: u64 = 2000;

#[test]
fn a_recorded_lockstep_run_replayed_into_a_fresh_planner_gives_the_same_plans_bit_for_bit() {
    // Record a lockstep run of plant, controller and planner (two targets, so the plans
    // change), then publish its states and targets into a fresh planner on another stack.
    let names = stack_names("record-run");
    let dir = TempDir::new("record-run");
    let scenario = dir.path("scenario.toml");
    std::fs::write(&scenario, two_targets(2.0, 2.0)).unwrap();
    let rec_dir = dir.path("rec");
    let mut recorder = StackProcess::start(
        "recorder",
        &names,
        // As the stack descriptions place it: off the core where the lockstep controller
        // and plant run flat out at SCHED_FIFO (a thread at normal priority there gets 5%).
        &[
            "--run-dir",
            rec_dir.to_str().unwrap(),
            "--poll-ms",
            "2",
            "--cpu",
            "0",
        ],
    );
    vocam_tests::wait_for_heartbeats(&names, &["recorder"]);
    let mut planner = vocam_tests::start_lockstep_planner(&names, Some(&dir.path("planner")));
    let mut controller = vocam_tests::start_lockstep_controller(&names, "0.25", None);
    vocam_tests::wait_for_heartbeats(&names, &["recorder", "planner", "rt-controller"]);
    let mut plant = start_lockstep_plant(
        &names,
        &[
            "--scenario",
            scenario.to_str().unwrap(),
            "--max-steps",
            &PLANT_STEPS.to_string(),
        ],
    );
    plant.finish();
    planner.terminate();
    planner.finish();
    controller.terminate();
    let controller_out = controller.finish();
    recorder.terminate();
    let recorder_out = recorder.finish();
    // The controller's commands reached the plant and the recorder from the first to the
    // plant's last step (after it, the plant is gone): a publisher that loses a
    // subscriber's connection sends on without an error, and only the count of subscribers
    // a send reached says so.
    let deliveries: Vec<&str> = controller_out
        .lines()
        .filter(|l| l.contains("torque commands reach"))
        .collect();
    let from_command = |line: &str| -> u64 {
        line.rsplit("from command ")
            .next()
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    };
    assert!(
        deliveries
            .first()
            .is_some_and(|l| l.contains("reach 2 subscribers (were 0) from command 1"))
            && deliveries[1..]
                .iter()
                .all(|l| from_command(l) > PLANT_STEPS),
        "the controller's commands did not reach plant and recorder throughout: {deliveries:?}"
    );
    let recorded_plans = json(&dir.path("planner").join("planner-summary.json"))["plans"]
        .as_u64()
        .unwrap();
    assert!(
        recorded_plans >= 8,
        "{recorded_plans} plans in the recorded run"
    );
    let summary = json(&rec_dir.join("recorder-summary.json"));
    let taps = &summary["counts"]["taps"];
    for tap in taps.as_array().unwrap() {
        // On a miss the tap says how many one poll took (`largest_backlog`, of its
        // `buffer`): a full buffer is a recorder that fell behind, anything less a lost send.
        assert_eq!(
            (&tap["missed"], &tap["dropped"]),
            (&serde_json::json!(0), &serde_json::json!(0)),
            "the recorder missed messages: {tap}\nall taps: {taps}\nrecorder:\n{recorder_out}\ncontroller:\n{controller_out}"
        );
    }
    assert_eq!(
        summary["unwritten"], 0,
        "queued but not written at the stop"
    );

    // The replay: a fresh lockstep planner, the recorded states and targets.
    let fresh = names.beside("replayed");
    let mut fresh_planner =
        vocam_tests::start_lockstep_planner(&fresh, Some(&dir.path("fresh-planner")));
    vocam_tests::wait_for_heartbeats(&fresh, &["planner"]);
    let recording = rec_dir.join("run.mcap");
    let mut replay = StackProcess::start_raw(
        "vocam",
        &fresh,
        &[
            "replay",
            recording.to_str().unwrap(),
            "--prefix",
            &fresh.prefix,
            "--root",
            &fresh.root,
            "--channels",
            "robot_state,target,obstacles",
            "--pace",
            "lockstep",
            "--expect-same-plans",
        ],
    );
    let out = replay.finish();
    let line = out
        .lines()
        .find(|l| l.contains("plans the same bit for bit"))
        .unwrap_or_else(|| panic!("no comparison in:\n{out}"));
    // `--expect-same-plans` made the replay fail otherwise; the line says how many.
    let numbers: Vec<u64> = line
        .split(|c: char| !c.is_ascii_digit())
        .filter_map(|w| w.parse().ok())
        .collect();
    let (states, answered, same) = (numbers[0], numbers[1], numbers[2]);
    assert!(
        states >= recorded_plans && answered == states && same == states,
        "{line} ({recorded_plans} plans published in the recorded run)"
    );
    fresh_planner.terminate();
    fresh_planner.finish();

    // The comparison can fail: without the targets, a fresh planner answers otherwise.
    let blind = names.beside("blind");
    let mut blind_planner = vocam_tests::start_lockstep_planner(&blind, None);
    vocam_tests::wait_for_heartbeats(&blind, &["planner"]);
    let replay = std::process::Command::new(vocam_tests::binary("vocam"))
        .current_dir(vocam_tests::repo())
        .args([
            "replay",
            recording.to_str().unwrap(),
            "--prefix",
            &blind.prefix,
            "--channels",
            "robot_state",
            "--pace",
            "lockstep",
            "--expect-same-plans",
        ])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&replay.stderr).to_string()
        + &String::from_utf8_lossy(&replay.stdout);
    assert!(
        !replay.status.success() && text.contains("did not make the recorded plans"),
        "a replay without targets passed:\n{text}"
    );
    blind_planner.terminate();
    blind_planner.finish();
}
