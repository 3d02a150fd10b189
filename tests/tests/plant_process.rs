//! plant-sim as a process, driven by this test as its controller over the stack's channels:
//! brakes engage and release counted in steps, lockstep runs repeat bit for bit, and two
//! stacks with different prefixes run side by side without seeing each other.

use std::path::Path;
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections as _;
use iceoryx2::prelude::*;
use shm_schema::messages::{
    CameraFrame, Heartbeat, JOINTS, RobotState, TargetMeasurement, TorqueCommand, command_mode,
    status,
};
use shm_schema::{Channel, StackNames, publisher, subscriber};
use vocam_tests::{
    StackProcess, TempDir, camera_size, repo, stack_names as names, start_lockstep_plant,
};

struct ControllerPorts {
    states: Subscriber<ipc::Service, RobotState, ()>,
    commands: Publisher<ipc::Service, TorqueCommand, ()>,
    _node: Node<ipc::Service>,
}

fn controller_ports(names: &StackNames) -> ControllerPorts {
    let node = names.node().unwrap();
    let states = subscriber::<RobotState>(&node, names, Channel::RobotState).unwrap();
    let commands = publisher::<TorqueCommand>(&node, names, Channel::TorqueCommand).unwrap();
    ControllerPorts {
        states,
        commands,
        _node: node,
    }
}

/// Gravity compensation plus a soft spring to the start posture.
struct Controller {
    robot: robot_model::Model,
    data: robot_model::Data,
    seq: u64,
}

impl Controller {
    /// Computed torque to `q_ref`, stiff (`kp`) and critically damped, within the effort
    /// limits: strong enough to press the arm into whatever is in the way.
    fn drive(&mut self, s: &RobotState, q_ref: &[f64; JOINTS], kp: f64) -> TorqueCommand {
        let a: [f64; JOINTS] =
            std::array::from_fn(|j| kp * (q_ref[j] - s.q[j]) - 2.0 * kp.sqrt() * s.v[j]);
        let tau: [f64; JOINTS] = robot_model::rnea(&self.robot, &mut self.data, &s.q, &s.v, &a)
            .try_into()
            .unwrap();
        let mut command = self.answer(s);
        for (j, t) in command.tau.iter_mut().enumerate() {
            let effort = self.robot.limits[j].effort;
            *t = tau[j].clamp(-effort, effort);
        }
        command
    }

    fn new() -> Self {
        let robot = robot_model::Model::from_urdf_file(repo().join("assets/iiwa14.urdf")).unwrap();
        Self {
            data: robot_model::Data::new(&robot),
            robot,
            seq: 0,
        }
    }

    fn answer(&mut self, s: &RobotState) -> TorqueCommand {
        let q_ref = plant_sim::scenario::DEFAULT_INITIAL_Q;
        let g = robot_model::gravity_torques(&self.robot, &mut self.data, &s.q);
        self.seq += 1;
        TorqueCommand {
            seq: self.seq,
            state_seq: s.seq,
            publish_time_ns: realtime::clock::monotonic_ns(),
            tau: std::array::from_fn(|j| g[j] + 10.0 * (q_ref[j] - s.q[j])),
            mode: command_mode::TRACK,
            ..Default::default()
        }
    }
}

fn next_state(ports: &ControllerPorts, plant: &mut StackProcess) -> Option<RobotState> {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(sample) = ports.states.receive().unwrap() {
            return Some(*sample.payload());
        }
        if plant.exited() {
            return None;
        }
        assert!(Instant::now() < deadline, "no robot state for 30 s");
        std::thread::sleep(Duration::from_micros(20));
    }
}

#[test]
fn brakes_engage_when_commands_stop_and_release_when_they_resume_counted_in_steps() {
    let names = names("brakes");
    let ports = controller_ports(&names);
    // This test plays a controller that must not stall for 10 ms in the answered phases;
    // real-time priority (when allowed) keeps a loaded test machine from descheduling it.
    let _ = realtime::setup::set_fifo_priority(20);
    let mut plant =
        StackProcess::start("plant-sim", &names, &["--no-camera", "--max-steps", "1800"]);
    let mut controller = Controller::new();
    let mut states = Vec::new();
    let mut last_of_first_phase = None;
    let mut first_of_second_phase = None;
    while let Some(s) = next_state(&ports, &mut plant) {
        states.push(s);
        let answering = s.seq < 1000 || s.seq >= 1100;
        if answering {
            let c = controller.answer(&s);
            if s.seq < 1000 {
                last_of_first_phase = Some(c.seq);
            } else if first_of_second_phase.is_none() {
                first_of_second_phase = Some(c.seq);
            }
            ports.commands.send_copy(c).unwrap();
        }
    }
    let report = plant.finish();
    assert!(
        report.contains("stopped (MaxSteps) after 1800 steps"),
        "{report}"
    );
    let (last, first) = (last_of_first_phase.unwrap(), first_of_second_phase.unwrap());

    // The plant's log names the steps: engaged after 10 steps without a command, released
    // by the first command of phase two.
    let step_after = |prefix: &str| -> u64 {
        // The last such line: the first release is the one at start-up.
        let line = report
            .lines()
            .rfind(|l| l.contains(prefix))
            .unwrap_or_else(|| panic!("{report}"));
        let rest = &line[line.find(prefix).unwrap() + prefix.len()..];
        rest.split(|c: char| !c.is_ascii_digit())
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    // (A stall of this test process of 10 ms in phase one would engage the brakes briefly
    // too; the checks below are about the last episode, after phase one.)
    assert!(
        report.contains("no fresh valid command for 10 steps"),
        "{report}"
    );
    let engaged = step_after("brakes engaged at step ");
    let released = step_after("brakes released at step ");
    // Commands are 'latest value wins': when the test sends two between plant steps, the
    // plant sees the second. So the release comes with one of the first phase-two commands.
    let releasing = step_after("fresh command ");
    assert!(
        (first..first + 50).contains(&releasing),
        "released by command {releasing}, phase two began with {first}: {report}"
    );
    // Step k produces state k + 1, and the brakes engage nine steps after the step that
    // applied the last command of phase one. This test sees only the latest state when it
    // polls (the channel keeps one), so it may have missed the state of the applying step:
    // that step produced a state after the last one seen still carrying an older command,
    // and no later than the first one seen carrying this one. Seen without a gap, the two
    // bounds meet and the step is exact.
    let applied_at = states
        .iter()
        .position(|s| s.last_command_seq == last)
        .unwrap();
    let applied = states[applied_at];
    let seen_before = states[..applied_at].last().map_or(0, |s| s.seq);
    assert!(
        (seen_before + 1 + 9..=applied.seq + 9).contains(&engaged),
        "brakes engaged at step {engaged}; the last phase-one command was applied by the step \
         producing one of states {}..={}: {report}",
        seen_before + 1,
        applied.seq
    );
    for s in states.iter().filter(|s| s.seq >= applied.seq) {
        let braked = s.status & status::BRAKES_ENGAGED != 0;
        assert_eq!(
            braked,
            s.seq > engaged && s.seq <= released,
            "state {}",
            s.seq
        );
        if s.seq > engaged && s.seq <= released {
            assert_eq!(
                s.last_command_seq, last,
                "no command reached the plant meanwhile"
            );
        }
    }
    // Meanwhile the arm held its position.
    let held: Vec<&RobotState> = states
        .iter()
        .filter(|s| s.seq > engaged && s.seq <= released)
        .collect();
    // The episode lasts about 90 steps; the braked states this test happened to see (it
    // polls, and may miss some) span most of it.
    let span = held.last().map_or(0, |s| s.seq) - held.first().map_or(0, |s| s.seq);
    assert!(span > 50, "braked states seen span {span} steps");
    for s in &held {
        for j in 0..JOINTS {
            assert!(
                (s.q[j] - held[0].q[j]).abs() < 2e-3,
                "joint {j} drifted while braked"
            );
        }
    }
}

/// One lockstep run: (state trajectory bits, target measurement bits, frame depth checksums).
fn lockstep_run(tag: &str, scene: &Path, scenario: &Path) -> (Vec<u64>, Vec<u64>, Vec<u64>) {
    let names = names(tag);
    let ports = controller_ports(&names);
    let node = names.node().unwrap();
    let targets = subscriber::<TargetMeasurement>(&node, &names, Channel::Target).unwrap();
    let frames = subscriber::<CameraFrame>(&node, &names, Channel::CameraFrame).unwrap();
    let scene = scene.to_str().unwrap();
    let scenario = scenario.to_str().unwrap();
    let mut plant = StackProcess::start(
        "plant-sim",
        &names,
        &[
            "--lockstep",
            "--max-steps",
            "400",
            "--scene",
            scene,
            "--scenario",
            scenario,
        ],
    );
    let mut controller = Controller::new();
    let (mut trajectory, mut measured, mut depth) = (Vec::new(), Vec::new(), Vec::new());
    let mut expected_seq = 0;
    while let Some(s) = next_state(&ports, &mut plant) {
        assert_eq!(s.seq, expected_seq, "lockstep must not skip states");
        assert_ne!(s.status & status::LOCKSTEP, 0);
        expected_seq += 1;
        trajectory.push(s.sim_time_ns);
        trajectory.extend(
            s.q.iter()
                .chain(&s.v)
                .chain(&s.tau_applied)
                .map(|x| x.to_bits()),
        );
        while let Some(m) = targets.receive().unwrap() {
            measured.push(m.sim_time_ns);
            measured.extend(
                m.position
                    .iter()
                    .chain(&m.orientation_wxyz)
                    .map(|x| x.to_bits()),
            );
        }
        while let Some(f) = frames.receive().unwrap() {
            let n = f.pixels();
            let sum = f.depth_m[..n]
                .iter()
                .fold(f.seq, |h, d| h.rotate_left(5) ^ d.to_bits() as u64);
            depth.push(sum);
        }
        if s.seq < 400 {
            ports.commands.send_copy(controller.answer(&s)).unwrap();
        }
    }
    let report = plant.finish();
    assert!(report.contains("after 400 steps"), "{report}");
    assert_eq!(expected_seq, 401);
    (trajectory, measured, depth)
}

#[test]
fn lockstep_runs_with_the_same_seed_are_bit_identical() {
    let dir = TempDir::new("lockstep");
    // Sensor noise on, a push, random targets, and a patient lockstep timeout (a slow test
    // machine must not make the plant step without its command).
    let scene = std::fs::read_to_string(repo().join("assets/scene.toml"))
        .unwrap()
        .replace("position_noise_m = 0.0", "position_noise_m = 0.002")
        .replace(
            "orientation_noise_rad = 0.0",
            "orientation_noise_rad = 0.01",
        )
        .replace("lockstep_timeout_s = 2.0", "lockstep_timeout_s = 10.0");
    let scene_path = dir.path("scene.toml");
    std::fs::write(&scene_path, scene).unwrap();
    let scenario_path = dir.path("scenario.toml");
    std::fs::write(
        &scenario_path,
        r#"
seed = 42
[[push]]
start_s = 0.1
duration_s = 0.1
body = "iiwa_link_5"
force = [0.0, 40.0, 10.0]
[random]
count = 4
interval_s = 0.08
region_min = [0.4, -0.3, 0.3]
region_max = [0.7, 0.3, 0.7]
"#,
    )
    .unwrap();
    let a = lockstep_run("lock_a", &scene_path, &scenario_path);
    let b = lockstep_run("lock_b", &scene_path, &scenario_path);
    assert_eq!(a.0.len(), 401 * (1 + 3 * JOINTS));
    assert!(a.0 == b.0, "state trajectories differ");
    assert_eq!(a.1.len() / 8, 81, "200 Hz motion capture over 0.4 s");
    assert!(a.1 == b.1, "motion-capture measurements differ");
    assert_eq!(a.2.len(), 13, "30 Hz camera over 0.4 s");
    assert!(a.2 == b.2, "camera frames differ");
}

#[test]
fn a_lockstep_plant_whose_controller_goes_quiet_steps_on_braked_and_counts_it() {
    // The controller answers states 0..100, is silent for 100..400, then answers again.
    let dir = TempDir::new("lockstep-quiet");
    let scene = std::fs::read_to_string(repo().join("assets/scene.toml"))
        .unwrap()
        .replace("lockstep_timeout_s = 2.0", "lockstep_timeout_s = 0.2");
    let scene_path = dir.path("scene.toml");
    std::fs::write(&scene_path, scene).unwrap();
    let stats = dir.path("stats.json");
    let names = names("lockstep_quiet");
    let ports = controller_ports(&names);
    let mut plant = start_lockstep_plant(
        &names,
        &[
            "--max-steps",
            "600",
            "--scene",
            scene_path.to_str().unwrap(),
            "--stats-out",
            stats.to_str().unwrap(),
        ],
    );
    let mut controller = Controller::new();
    let mut braked_while_quiet = 0;
    while let Some(s) = next_state(&ports, &mut plant) {
        if (100..400).contains(&s.seq) {
            braked_while_quiet += u64::from(s.status & status::BRAKES_ENGAGED != 0);
        } else if s.seq < 600 {
            ports.commands.send_copy(controller.answer(&s)).unwrap();
        }
    }
    let log = plant.finish();
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let unanswered = stats["lockstep_steps_unanswered"].as_u64().unwrap();
    // Every silent state went unanswered; once answers came back the plant waited again.
    assert!((300..500).contains(&unanswered), "{stats}");
    assert!(
        log.contains("lockstep: no command answered state 100 in time"),
        "{log}"
    );
    assert!(log.contains("lockstep: a command answered state"), "{log}");
    assert!(stats["brake_engagements"].as_u64().unwrap() >= 1, "{stats}");
    assert!(braked_while_quiet > 0, "no braked state seen while quiet");
}

#[test]
fn the_observer_reports_the_contacts_and_limit_hits_the_plant_counted() {
    // Two plant instances (a restart): the first is pressed onto the table, the second
    // has joint 1 driven past its limit. The observer polls every 10 states, as the
    // supervisor does every 10 ms, and must report the plant's own counts, summed.
    let dir = TempDir::new("violations");
    let names = names("observed");
    let ports = controller_ports(&names);
    let mut node = None;
    let mut observer = None;
    let robot = robot_model::Model::from_urdf_file(repo().join("assets/iiwa14.urdf")).unwrap();
    let into_table = [0.0, 1.5, 0.0, -1.0, 0.0, 0.8, 0.0];
    let mut past_limit = plant_sim::scenario::DEFAULT_INITIAL_Q;
    past_limit[0] = robot.limits[0].upper + 0.2;
    let mut stats = Vec::new();
    for (run, q_ref) in [into_table, past_limit].iter().enumerate() {
        let stats_path = dir.path(&format!("stats-{run}.json"));
        let mut plant = start_lockstep_plant(
            &names,
            &[
                "--max-steps",
                "1500",
                "--stats-out",
                stats_path.to_str().unwrap(),
            ],
        );
        let mut controller = Controller::new();
        while let Some(s) = next_state(&ports, &mut plant) {
            // The supervisor opens its observer once the stack runs.
            let node = node.get_or_insert_with(|| names.node().unwrap());
            let observer = observer.get_or_insert_with(|| {
                supervisor::observer::Observer::new(
                    node,
                    &names,
                    &repo().join("assets/iiwa14.urdf"),
                    &dir.path(""),
                    realtime::clock::monotonic_ns(),
                    0.02,
                    None,
                )
                .unwrap()
            });
            if s.seq % 10 == 0 {
                observer.poll().unwrap();
            }
            if s.seq < 1500 {
                ports
                    .commands
                    .send_copy(controller.drive(&s, q_ref, 100.0))
                    .unwrap();
            }
        }
        plant.finish();
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&stats_path).unwrap()).unwrap();
        stats.push(json["safety"].clone());
    }
    let (o, _) = observer
        .unwrap()
        .finish(realtime::clock::monotonic_ns())
        .unwrap();
    eprintln!("{stats:?}\n{}", o.violations_markdown());
    assert_eq!(o.plant_instances, 2, "{o:?}");
    let count = |i: usize, key: &str| stats[i][key].as_u64().unwrap();
    let table = |i: usize| stats[i]["contact_steps"]["table"].as_u64().unwrap();
    assert!(table(0) > 500, "{stats:?}");
    assert_eq!(table(1), 0, "{stats:?}");
    assert!(count(1, "joint_limit_steps") > 500, "{stats:?}");
    assert_eq!(count(0, "joint_limit_steps"), 0, "{stats:?}");
    assert_eq!(o.contact_steps["table"], table(0) + table(1));
    assert_eq!(o.contact_steps["floor"], 0);
    assert_eq!(
        o.joint_limit_steps,
        count(0, "joint_limit_steps") + count(1, "joint_limit_steps")
    );
    assert_eq!(
        o.velocity_limit_steps,
        count(0, "velocity_limit_steps") + count(1, "velocity_limit_steps")
    );
    let md = o.violations_markdown();
    assert!(
        md.contains(&format!("table {}", o.contact_steps["table"])),
        "{md}"
    );
}

#[test]
fn two_stacks_with_different_prefixes_run_side_by_side() {
    let dir = TempDir::new("side");
    let mut stacks = Vec::new();
    // The first stack holds the machine for both.
    let first = names("side_a");
    let second = first.beside("side_b");
    for (tag, y, names) in [("side_a", 0.2, first), ("side_b", -0.2, second)] {
        let scenario = dir.path(&format!("{tag}.toml"));
        std::fs::write(
            &scenario,
            format!("[[target]]\nt = 0.0\nposition = [0.6, {y}, 0.5]\n"),
        )
        .unwrap();
        let node = names.node().unwrap();
        let targets = subscriber::<TargetMeasurement>(&node, &names, Channel::Target).unwrap();
        let frames = subscriber::<CameraFrame>(&node, &names, Channel::CameraFrame).unwrap();
        let beats = subscriber::<Heartbeat>(&node, &names, Channel::Heartbeat).unwrap();
        let ports = controller_ports(&names);
        let plant = StackProcess::start(
            "plant-sim",
            &names,
            &[
                "--max-steps",
                "1500",
                "--scenario",
                scenario.to_str().unwrap(),
            ],
        );
        // The names go with the stack: dropping them removes its shared memory.
        stacks.push((y, plant, ports, targets, frames, beats, node, names));
    }
    let mut seen = [(0u64, 0u64, 0u64, 0u32); 2]; // states, targets, frames, heartbeat pid
    loop {
        let mut running = false;
        for (k, (y, plant, ports, targets, frames, beats, _, _)) in stacks.iter_mut().enumerate() {
            running |= !plant.exited();
            while let Some(s) = ports.states.receive().unwrap() {
                assert!(s.seq >= seen[k].0, "state sequence went back");
                seen[k].0 = s.seq;
            }
            while let Some(m) = targets.receive().unwrap() {
                assert_eq!(
                    m.position,
                    [0.6, *y, 0.5],
                    "stack {k} saw another stack's cube"
                );
                seen[k].1 += 1;
            }
            while let Some(f) = frames.receive().unwrap() {
                assert_eq!((f.width, f.height), camera_size());
                assert!(f.depth_m[..f.pixels()].iter().any(|d| *d > 0.0));
                seen[k].2 += 1;
            }
            while let Some(h) = beats.receive().unwrap() {
                seen[k].3 = h.pid;
            }
        }
        if !running {
            break;
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    let pids: Vec<u32> = stacks.iter().map(|s| s.1.child.id()).collect();
    for (_, plant, ..) in &mut stacks {
        plant.finish();
    }
    for k in 0..2 {
        let (states, targets, frames, pid) = seen[k];
        assert_eq!(states, 1500, "stack {k}: last state");
        assert!(targets > 100, "stack {k}: {targets} target measurements");
        assert!(frames > 10, "stack {k}: {frames} frames");
        assert_eq!(pid, pids[k], "stack {k}: heartbeat from its own plant");
    }
}

#[test]
fn a_command_left_over_from_an_earlier_run_does_not_release_the_brakes() {
    let names = names("stale");
    let ports = controller_ports(&names);
    // A controller of an earlier run left a valid command in the channel's history.
    let mut controller = Controller::new();
    let mut old = controller.answer(&RobotState {
        seq: 0,
        sim_time_ns: 0,
        publish_time_ns: 0,
        q: plant_sim::scenario::DEFAULT_INITIAL_Q,
        v: [0.0; JOINTS],
        ..RobotState::default()
    });
    old.publish_time_ns = realtime::clock::monotonic_ns();
    ports.commands.send_copy(old).unwrap();
    let mut plant =
        StackProcess::start("plant-sim", &names, &["--no-camera", "--max-steps", "300"]);
    let mut seen = 0;
    while let Some(s) = next_state(&ports, &mut plant) {
        assert_ne!(s.status & status::BRAKES_ENGAGED, 0, "state {}", s.seq);
        assert_eq!(s.last_command_seq, 0);
        seen += 1;
        if seen < 100 {
            // The old publisher delivers its history to the plant's new subscriber on its
            // next update, as a still-running old controller would.
            let _ = ports.commands.update_connections();
        } else {
            // Then it keeps sending, fresh in time but answering states of its own run.
            let mut c = old;
            c.seq += seen;
            c.state_seq = 1_000_000 + seen;
            c.publish_time_ns = realtime::clock::monotonic_ns();
            ports.commands.send_copy(c).unwrap();
        }
    }
    let report = plant.finish();
    assert!(seen > 150, "{seen} states seen");
    assert!(
        report.contains("ignoring torque command 1 (answers state 0)"),
        "{report}"
    );
    assert!(
        report.contains("commands ignored as meant for another run"),
        "{report}"
    );
}
