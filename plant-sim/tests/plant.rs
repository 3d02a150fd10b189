//! The plant's physics core, in one process: brakes counted in steps, invalid commands never
//! reaching the physics, pushes, the motion-capture emulator and scenarios.

use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;
use plant_sim::mocap::MotionCaptureEmulator;
use plant_sim::plant::{Plant, PlantEvent, RejectReason};
use plant_sim::scenario::{Scenario, ScenarioError};
use plant_sim::scene::{MotionCapture, SceneConfig, scene_model};
use realtime::max_abs_diff;
use shm_schema::messages::{JOINTS, TorqueCommand, command_mode, contact, status};

fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../assets")
        .join(name)
}

struct World {
    scene: SceneConfig,
    model: MjModel,
    robot: robot_model::Model,
}

fn world() -> World {
    let scene = SceneConfig::from_file(asset("scene.toml")).unwrap();
    let model = scene_model(&asset("iiwa14.urdf"), &scene).unwrap();
    let robot = robot_model::Model::from_urdf_file(asset("iiwa14.urdf")).unwrap();
    World {
        scene,
        model,
        robot,
    }
}

fn plant<'m>(w: &'m World, scenario: Scenario) -> Plant<'m> {
    Plant::new(&w.model, &w.scene.plant, scenario, &w.robot.limits).unwrap()
}

/// Gravity compensation plus a light spring to `q_ref` (the joints' own damping damps it).
struct Controller {
    robot: robot_model::Model,
    data: robot_model::Data,
    seq: u64,
}

impl Controller {
    fn new(robot: &robot_model::Model) -> Self {
        Self {
            robot: robot.clone(),
            data: robot_model::Data::new(robot),
            seq: 0,
        }
    }

    fn command(&mut self, plant: &Plant, q_ref: &[f64; JOINTS]) -> TorqueCommand {
        let s = plant.state();
        let g = robot_model::gravity_torques(&self.robot, &mut self.data, &s.q);
        self.seq += 1;
        TorqueCommand {
            seq: self.seq,
            state_seq: s.seq,
            publish_time_ns: 0,
            tau: std::array::from_fn(|j| g[j] + 10.0 * (q_ref[j] - s.q[j])),
            mode: command_mode::TRACK,
            ..Default::default()
        }
    }
}

#[test]
fn brakes_hold_from_start_engage_after_timeout_and_release_on_fresh_commands() {
    let w = world();
    let scenario = Scenario::hold(&w.scene);
    let q0 = scenario.initial_q;
    let mut plant = plant(&w, scenario);
    let mut events = Vec::new();
    let brake_steps = plant.brake_steps();
    assert_eq!(brake_steps, 10, "default 10 ms at 1 kHz");

    // No command yet: braked, and the arm does not fall under gravity.
    assert_ne!(plant.state().status & status::BRAKES_ENGAGED, 0);
    for _ in 0..500 {
        plant.step(None, &mut |e| events.push(e));
    }
    assert_ne!(plant.state().status & status::BRAKES_ENGAGED, 0);
    assert!(
        max_abs_diff(&plant.state().q, &q0) < 2e-3,
        "{:?}",
        plant.state().q
    );
    assert!(events.is_empty(), "{events:?}");

    // Fresh commands release the brakes at once.
    let mut controller = Controller::new(&w.robot);
    for i in 0..100 {
        let c = controller.command(&plant, &q0);
        plant.step(Some(&c), &mut |e| events.push(e));
        assert_eq!(plant.state().status & status::BRAKES_ENGAGED, 0, "step {i}");
        assert_eq!(
            plant.state().last_command_seq,
            c.seq,
            "{events:?} {:?}",
            c.tau
        );
    }
    assert!(matches!(
        events.as_slice(),
        [PlantEvent::BrakesReleased {
            step: 500,
            command_seq: 1
        }]
    ));
    events.clear();

    // Commands stop: the last one is held for brake_steps - 1 steps, then the brakes engage.
    let last_tau = plant.state().tau_applied;
    for k in 1..=brake_steps + 20 {
        plant.step(None, &mut |e| events.push(e));
        let braked = plant.state().status & status::BRAKES_ENGAGED != 0;
        assert_eq!(braked, k >= brake_steps, "step {k} without command");
        if !braked {
            assert_eq!(plant.state().tau_applied, last_tau, "zero-order hold");
        }
    }
    assert_eq!(
        events,
        vec![PlantEvent::BrakesEngaged {
            step: 600 + brake_steps - 1,
            steps_without_command: brake_steps
        }]
    );
    let held = plant.state().q;
    for _ in 0..1000 {
        plant.step(None, &mut |_| {});
    }
    assert!(max_abs_diff(&plant.state().q, &held) < 2e-3);

    // A resent command (same sequence number) is not fresh; a new one releases.
    let c = controller.command(&plant, &q0);
    plant.step(Some(&c), &mut |_| {});
    assert_eq!(plant.state().status & status::BRAKES_ENGAGED, 0);
    for _ in 0..brake_steps {
        plant.step(Some(&c), &mut |_| {});
    }
    assert_ne!(plant.state().status & status::BRAKES_ENGAGED, 0);
}

#[test]
fn invalid_commands_never_reach_the_physics() {
    let w = world();
    let scenario = Scenario::hold(&w.scene);
    let q0 = scenario.initial_q;
    let mut plant = plant(&w, scenario.clone());
    let mut twin = self::plant(&w, scenario);
    let mut controller = Controller::new(&w.robot);
    let mut events = Vec::new();

    let good = controller.command(&plant, &q0);
    plant.step(Some(&good), &mut |_| {});
    twin.step(Some(&good), &mut |_| {});

    let limit = w.robot.limits[2].effort;
    let mut bad = Vec::new();
    for (k, value) in [
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        limit * 1.01,
        -limit * 5.0,
    ]
    .into_iter()
    .enumerate()
    {
        let mut c = good;
        c.seq = 100 + k as u64;
        c.tau[2] = value;
        bad.push(c);
    }
    // Fewer than brake_steps bad commands: the good one stays applied, bit for bit like a
    // twin plant that never received them.
    for c in &bad {
        plant.step(Some(c), &mut |e| events.push(e));
        twin.step(None, &mut |_| {});
        let s = plant.state();
        assert_ne!(s.status & status::COMMAND_REJECTED, 0);
        assert_eq!(s.tau_applied, good.tau);
        assert!(s.tau_applied.iter().all(|t| t.is_finite()));
        assert_eq!(s.q, twin.state().q);
        assert_eq!(s.v, twin.state().v);
    }
    assert_eq!(plant.state().rejected_commands, bad.len() as u64);
    assert_eq!(plant.state().last_command_seq, good.seq);
    // One log event for the whole episode, naming the first reason.
    assert_eq!(events.len(), 1, "{events:?}");
    assert!(matches!(
        events[0],
        PlantEvent::RejectionStarted {
            command_seq: 100,
            reason: RejectReason::NotFinite { joint: 2 },
            ..
        }
    ));

    // Only rejected commands for a while: brakes engage (rejected is not fresh).
    for k in 0..20 {
        let mut c = bad[k % bad.len()];
        c.seq = 200 + k as u64;
        plant.step(Some(&c), &mut |e| events.push(e));
    }
    assert_ne!(plant.state().status & status::BRAKES_ENGAGED, 0);
    assert!(plant.state().tau_applied.iter().all(|t| t.is_finite()));

    // A valid command ends the episode and releases the brakes.
    let c = controller.command(&plant, &q0);
    plant.step(Some(&c), &mut |e| events.push(e));
    let s = plant.state();
    assert_eq!(
        s.status & (status::COMMAND_REJECTED | status::BRAKES_ENGAGED),
        0
    );
    assert_eq!(s.rejected_commands, bad.len() as u64 + 20);
    assert!(
        events
            .iter()
            .any(|e| matches!(e, PlantEvent::RejectionEnded { rejected: 25, .. }))
    );
    assert_eq!(
        events
            .iter()
            .filter(|e| matches!(e, PlantEvent::RejectionStarted { .. }))
            .count(),
        1
    );
}

#[test]
fn a_scripted_push_moves_the_arm_and_stops_at_its_end() {
    let w = world();
    let text = r#"
        [[push]]
        start_s = 0.1
        duration_s = 0.2
        body = "iiwa_link_4"
        force = [0.0, 60.0, 0.0]
    "#;
    let pushed = Scenario::from_toml(text, Path::new("push.toml"), &w.scene).unwrap();
    let still = Scenario::hold(&w.scene);
    let q0 = still.initial_q;
    let mut a = plant(&w, pushed);
    let mut b = plant(&w, still);
    let (mut ca, mut cb) = (Controller::new(&w.robot), Controller::new(&w.robot));
    let mut deviation: f64 = 0.0;
    let mut push_events = Vec::new();
    for step in 0..600 {
        let c = ca.command(&a, &q0);
        a.step(Some(&c), &mut |e| {
            if matches!(
                e,
                PlantEvent::PushStarted { .. } | PlantEvent::PushEnded { .. }
            ) {
                push_events.push(e);
            }
        });
        let c = cb.command(&b, &q0);
        b.step(Some(&c), &mut |_| {});
        let link4 = w
            .model
            .name_to_id(MjtObjBase::mjOBJ_BODY, "iiwa_link_4")
            .unwrap();
        let applied = a.data().xfrc_applied()[link4][1];
        let t = step as f64 * 0.001;
        assert_eq!(
            applied,
            if (0.1..0.3).contains(&t) { 60.0 } else { 0.0 },
            "t {t}"
        );
        deviation = deviation.max(max_abs_diff(&a.state().q, &b.state().q));
    }
    assert!(
        deviation > 0.01,
        "the push moved the arm by {deviation} rad only"
    );
    // The push's start and end are reported once each, at the steps where they happen
    // (step k runs from t = k ms).
    assert_eq!(
        push_events,
        [
            PlantEvent::PushStarted {
                step: 100,
                index: 0
            },
            PlantEvent::PushEnded {
                step: 300,
                index: 0
            }
        ]
    );
}

#[test]
fn push_on_an_unknown_body_is_refused_by_name() {
    let w = world();
    let text = "[[push]]\nstart_s = 0.0\nduration_s = 1.0\nbody = \"iiwa_link_9\"\nforce = [1.0, 0.0, 0.0]\n";
    let scenario = Scenario::from_toml(text, Path::new("push.toml"), &w.scene).unwrap();
    let err = Plant::new(&w.model, &w.scene.plant, scenario, &w.robot.limits)
        .err()
        .unwrap();
    assert!(err.to_string().contains("iiwa_link_9"), "{err}");
}

#[test]
fn motion_capture_samples_at_its_rate_after_its_latency() {
    let settings = MotionCapture {
        rate_hz: 200.0,
        latency_s: 0.020,
        position_noise_m: 0.0,
        orientation_noise_rad: 0.0,
    };
    let mut mocap = MotionCaptureEmulator::new(&settings, 1).unwrap();
    let mut released = Vec::new();
    for step in 0..1000u64 {
        let t = step * 1_000_000;
        let position = [t as f64 * 1e-9, 0.0, 0.0];
        mocap.on_step(t, position, [1.0, 0.0, 0.0, 0.0], |m| {
            released.push((step, *m))
        });
    }
    // One sample every 5 ms, each released 20 ms after it was true.
    assert_eq!(released.len(), 200 - 4);
    for (i, (step, m)) in released.iter().enumerate() {
        assert_eq!(m.seq, i as u64 + 1);
        assert_eq!(m.sim_time_ns, i as u64 * 5_000_000);
        assert_eq!(*step, i as u64 * 5 + 20);
        assert_eq!(m.position[0], m.sim_time_ns as f64 * 1e-9);
    }
}

#[test]
fn motion_capture_noise_has_the_configured_spread_and_a_seed_repeats_it() {
    let settings = MotionCapture {
        rate_hz: 1000.0,
        latency_s: 0.0,
        position_noise_m: 0.002,
        orientation_noise_rad: 0.01,
    };
    let run = |seed| {
        let mut mocap = MotionCaptureEmulator::new(&settings, seed).unwrap();
        let mut out = Vec::new();
        for step in 0..20_000u64 {
            mocap.on_step(
                step * 1_000_000,
                [0.5, 0.0, 0.5],
                [1.0, 0.0, 0.0, 0.0],
                |m| out.push(*m),
            );
        }
        out
    };
    let a = run(7);
    assert_eq!(a, run(7));
    assert_ne!(a, run(8));
    let n = a.len() as f64;
    let dx: Vec<f64> = a.iter().map(|m| m.position[0] - 0.5).collect();
    let mean = dx.iter().sum::<f64>() / n;
    let std = (dx.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / n).sqrt();
    assert!(mean.abs() < 1e-4, "{mean}");
    assert!((std - 0.002).abs() < 1e-4, "{std}");
    let angle_std = (a
        .iter()
        .map(|m| (2.0 * m.orientation_wxyz[0].clamp(-1.0, 1.0).acos()).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    assert!((angle_std - 0.01).abs() < 1e-3, "{angle_std}");
}

#[test]
fn too_long_a_motion_capture_latency_is_refused() {
    let settings = MotionCapture {
        rate_hz: 1000.0,
        latency_s: 1.0,
        ..MotionCapture::default()
    };
    let err = MotionCaptureEmulator::new(&settings, 0).err().unwrap();
    assert!(err.to_string().contains("latency_s = 1"), "{err}");
}

#[test]
fn scenario_targets_step_or_interpolate_and_random_mode_is_seeded() {
    let w = world();
    let step = r#"
        seed = 3
        [[target]]
        t = 0.0
        position = [0.5, 0.0, 0.5]
        [[target]]
        t = 1.0
        position = [0.6, 0.2, 0.4]
        [random]
        count = 5
        interval_s = 2.0
        region_min = [0.3, -0.3, 0.3]
        region_max = [0.7, 0.3, 0.8]
    "#;
    let s = Scenario::from_toml(step, Path::new("s.toml"), &w.scene).unwrap();
    assert_eq!(s.target_at(0.999).0, [0.5, 0.0, 0.5]);
    assert_eq!(s.target_at(1.0).0, [0.6, 0.2, 0.4]);
    assert_eq!(s.targets.len(), 7);
    assert_eq!(s.targets[6].t, 11.0);
    for t in &s.targets[2..] {
        for k in 0..3 {
            assert!((-0.3..=0.8).contains(&t.position[k]));
        }
    }
    let again = Scenario::from_toml(step, Path::new("s.toml"), &w.scene).unwrap();
    assert_eq!(s, again);
    let other = Scenario::from_toml(
        &step.replace("seed = 3", "seed = 4"),
        Path::new("s.toml"),
        &w.scene,
    )
    .unwrap();
    assert_ne!(s.targets[2..], other.targets[2..]);

    let linear = step.replace("seed = 3", "seed = 3\ninterpolation = \"linear\"");
    let s = Scenario::from_toml(&linear, Path::new("s.toml"), &w.scene).unwrap();
    let (p, q) = s.target_at(0.5);
    assert!(max_abs_diff(&p, &[0.55, 0.1, 0.45]) < 1e-12);
    assert_eq!(q, [1.0, 0.0, 0.0, 0.0]);
}

#[test]
fn bad_scenarios_are_refused_naming_file_and_field() {
    let w = world();
    let cases = [
        (
            "[[target]]\nt = 1.0\nposition = [0.5, 0.0, 0.5]\n[[target]]\nt = 0.5\nposition = [0.5, 0.0, 0.5]\n",
            "target[1].t",
        ),
        (
            "[[target]]\nt = 0.0\nposition = [0.5, nan, 0.5]\n",
            "target[0].position",
        ),
        (
            "[[target]]\nt = 0.0\nposition = [0.5, 0.0, 0.5]\norientation_wxyz = [0.0, 0.0, 0.0, 0.0]\n",
            "orientation_wxyz",
        ),
        ("duration_s = -1.0\n", "duration_s"),
        (
            "[[push]]\nstart_s = 0.0\nduration_s = 0.0\nbody = \"iiwa_link_3\"\nforce = [1.0, 0.0, 0.0]\n",
            "push[0].duration_s",
        ),
        (
            "[obstacle]\nposition = [0.5, 0.0, 0.5]\nradius = 0.0\n",
            "obstacle.radius",
        ),
        (
            "[random]\ncount = 1\ninterval_s = 1.0\nregion_min = [1.0, 0.0, 0.0]\nregion_max = [0.0, 1.0, 1.0]\n",
            "random.region_max",
        ),
        ("speed = 3\n", "unknown field"),
        (
            "[[fault]]\nat_s = -2.0\nprocess = \"planner\"\nsignal = \"KILL\"\n",
            "fault[0].at_s",
        ),
        (
            "[[fault]]\nat_s = 2.0\nprocess = \"planner\"\nsignal = \"KILL\"\nfor_s = 1.0\n",
            "fault[0].for_s",
        ),
        (
            "[[fault]]\nat_s = 2.0\nprocess = \"planner\"\nsignal = \"HUP\"\n",
            "signal",
        ),
    ];
    for (text, field) in cases {
        let err = Scenario::from_toml(text, Path::new("bad.toml"), &w.scene).unwrap_err();
        let message = err.to_string();
        assert!(message.contains("bad.toml"), "{message}");
        assert!(message.contains(field), "{field}: {message}");
        assert!(matches!(
            err,
            ScenarioError::Invalid { .. } | ScenarioError::Parse { .. }
        ));
    }
}

#[test]
fn every_scenario_in_the_repository_loads_and_runs() {
    let w = world();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios");
    let mut count = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        let scenario = Scenario::from_file(&path, &w.scene)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let scene = scenario.apply_to_scene(&w.scene);
        let model = scene_model(&asset("iiwa14.urdf"), &scene).unwrap();
        let mut plant = Plant::new(&model, &scene.plant, scenario, &w.robot.limits)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        for _ in 0..100 {
            plant.step(None, &mut |_| {});
        }
        assert!(plant.state().q.iter().all(|q| q.is_finite()));
        count += 1;
    }
    assert!(count >= 5, "{count} scenarios in {}", dir.display());
}

#[test]
fn scheduled_faults_are_read_in_time_order() {
    let w = world();
    let text = "[[fault]]\nat_s = 9.0\nprocess = \"planner\"\nsignal = \"STOP\"\nfor_s = 0.5\n[[fault]]\nat_s = 3.0\nprocess = \"rt-controller\"\nsignal = \"KILL\"\n";
    let s = Scenario::from_toml(text, Path::new("faults.toml"), &w.scene).unwrap();
    let order: Vec<(f64, &str, &str, Option<f64>)> = s
        .faults
        .iter()
        .map(|f| (f.at_s, f.process.as_str(), f.signal.name(), f.for_s))
        .collect();
    assert_eq!(
        order,
        [
            (3.0, "rt-controller", "KILL", None),
            (9.0, "planner", "STOP", Some(0.5))
        ]
    );
}

/// Drives the plant with gravity compensation plus a stiff PD to `q_ref` for `steps`
/// steps, returning how many published states had each contact bit and a joint at a limit.
fn drive(
    w: &World,
    plant: &mut Plant,
    q_ref: &[f64; JOINTS],
    kp: f64,
    steps: u64,
) -> ([u64; contact::KINDS], u64) {
    drive_with_events(w, plant, q_ref, kp, steps, &mut |_| {})
}

/// [`drive`], handing the plant's events to `on_event`.
fn drive_with_events(
    w: &World,
    plant: &mut Plant,
    q_ref: &[f64; JOINTS],
    kp: f64,
    steps: u64,
    on_event: &mut dyn FnMut(PlantEvent),
) -> ([u64; contact::KINDS], u64) {
    let mut data = robot_model::Data::new(&w.robot);
    let mut contact_states = [0; contact::KINDS];
    let mut limit_states = 0;
    for k in 0..steps {
        let s = *plant.state();
        let a: [f64; JOINTS] =
            std::array::from_fn(|j| kp * (q_ref[j] - s.q[j]) - 2.0 * kp.sqrt() * s.v[j]);
        let inverse_dynamics = robot_model::rnea(&w.robot, &mut data, &s.q, &s.v, &a);
        let tau = std::array::from_fn(|j| {
            let effort = w.robot.limits[j].effort;
            inverse_dynamics[j].clamp(-effort, effort)
        });
        let command = TorqueCommand {
            seq: k + 1,
            state_seq: s.seq,
            publish_time_ns: 0,
            tau,
            mode: command_mode::TRACK,
            ..Default::default()
        };
        plant.step(Some(&command), &mut |e| on_event(e));
        let s = plant.state();
        for (kind, n) in contact_states.iter_mut().enumerate() {
            *n += u64::from(s.contacts & (1 << kind) != 0);
        }
        limit_states += u64::from(s.joints_at_limit != 0);
    }
    (contact_states, limit_states)
}

#[test]
fn holding_the_start_posture_counts_no_violation() {
    let w = world();
    let mut p = plant(&w, Scenario::hold(&w.scene));
    let q0 = p.state().q;
    let (contacts, at_limit) = drive(&w, &mut p, &q0, 100.0, 1000);
    let safety = p.state().safety;
    assert_eq!(contacts, [0; contact::KINDS]);
    assert_eq!(at_limit, 0);
    assert_eq!(safety.contact_steps, [0; contact::KINDS], "{safety:?}");
    assert_eq!(safety.joint_limit_steps, 0);
    assert_eq!(safety.velocity_limit_steps, 0);
    // The release of the brakes at the first command is the only jolt.
    assert!(
        safety.max_acceleration.iter().all(|&a| a < 5.0),
        "{safety:?}"
    );
}

#[test]
fn folding_the_wrist_inside_its_joint_limit_counts_link_5_touching_link_7() {
    // The link 5 and link 7 collision cylinders of the URDF meet at |q6| = 2.029 rad, inside
    // joint 6's limit of 2.0944 rad (and inside the planner's 2.0444 with its 0.05 margin):
    // found by the lockstep replay of the soak's scenario (BENCHMARKS.md, issue 14 item 4).
    let w = world();
    let mut p = plant(&w, Scenario::hold(&w.scene));
    let folded = [0.0, 0.5, 0.0, -1.2, 0.0, 2.07, 0.0];
    let mut events = Vec::new();
    let (contacts, at_limit) = drive_with_events(&w, &mut p, &folded, 100.0, 2000, &mut |e| {
        if let PlantEvent::ContactStarted {
            kind, body1, body2, ..
        } = e
        {
            events.push((kind, body1, body2));
        }
    });
    assert!(contacts[contact::SELF] > 100, "{contacts:?}");
    assert_eq!(contacts[contact::TABLE], 0, "{contacts:?}");
    assert_eq!(at_limit, 0, "2.07 rad is not within the limit watch");
    let name = |b: usize| w.model.id_to_name(MjtObjBase::mjOBJ_BODY, b).unwrap_or("?");
    let mut pair = events
        .iter()
        .find(|(k, _, _)| *k == contact::SELF)
        .map(|&(_, a, b)| [name(a), name(b)])
        .expect("a self-contact event");
    pair.sort();
    assert_eq!(pair, ["iiwa_link_5", "iiwa_link_7"]);
}

#[test]
fn pressing_the_arm_onto_the_table_counts_table_contact_steps() {
    let w = world();
    let mut p = plant(&w, Scenario::hold(&w.scene));
    // Shoulder forward, elbow down: the forearm and the wrist meet the table top.
    let into_table = [0.0, 1.5, 0.0, -1.0, 0.0, 0.8, 0.0];
    let mut began = Vec::new();
    let (contacts, at_limit) = drive_with_events(&w, &mut p, &into_table, 100.0, 2000, &mut |e| {
        if let PlantEvent::ContactStarted {
            kind, body1, body2, ..
        } = e
        {
            began.push((kind, body1, body2));
        }
    });
    let safety = p.state().safety;
    assert!(contacts[contact::TABLE] > 500, "{contacts:?}");
    // The contact's beginning is an event naming the bodies (the table is the world's).
    assert!(
        began
            .iter()
            .any(|&(k, b1, b2)| k == contact::TABLE && (b1 == 0) != (b2 == 0)),
        "{began:?}"
    );
    // Counted at every step, as the published states show them.
    assert_eq!(safety.contact_steps, contacts);
    assert_eq!(safety.contact_steps[contact::FLOOR], 0);
    assert_eq!(safety.contact_steps[contact::OBSTACLE], 0);
    assert_eq!(at_limit, 0);
}

#[test]
fn driving_a_joint_past_its_position_limit_counts_limit_steps() {
    let w = world();
    let mut p = plant(&w, Scenario::hold(&w.scene));
    let mut beyond = p.state().q;
    beyond[0] = w.robot.limits[0].upper + 0.2;
    let (contacts, at_limit) = drive(&w, &mut p, &beyond, 100.0, 2000);
    let s = p.state();
    assert_eq!(s.joints_at_limit, 1 << 0, "joint 1 rests at its limit");
    assert!(at_limit > 500, "{at_limit} states at a limit");
    assert_eq!(s.safety.joint_limit_steps, at_limit);
    assert_eq!(contacts, [0; contact::KINDS]);
    // MuJoCo's limit constraint stops the joint within the margin of its URDF limit.
    let margin = w.scene.plant.joint_limit_margin_rad;
    assert!(s.q[0] > w.robot.limits[0].upper - margin, "q1 = {}", s.q[0]);
}

#[test]
fn joints_faster_than_their_velocity_limit_are_counted_and_slower_ones_not() {
    let w = world();
    // A 1 rad turn of the base joint: stiff, it overshoots joint 1's 1.48 rad/s limit;
    // soft, it stays below it.
    let mut goal = plant_sim::scenario::DEFAULT_INITIAL_Q;
    goal[0] += 1.0;
    let mut stiff = plant(&w, Scenario::hold(&w.scene));
    drive(&w, &mut stiff, &goal, 100.0, 1500);
    let fast = stiff.state().safety;
    assert!(fast.velocity_limit_steps > 50, "{fast:?}");
    // The first step's acceleration is the commanded kp * 1 rad, measured from the states.
    assert!(
        (fast.max_acceleration[0] - 100.0).abs() < 5.0,
        "{:?}",
        fast.max_acceleration
    );
    assert_eq!(fast.contact_steps_total(), 0, "{fast:?}");
    let mut soft = plant(&w, Scenario::hold(&w.scene));
    drive(&w, &mut soft, &goal, 1.0, 1500);
    let slow = soft.state().safety;
    assert_eq!(slow.velocity_limit_steps, 0, "{slow:?}");
    assert!(
        slow.max_acceleration[0] < 1.5,
        "{:?}",
        slow.max_acceleration
    );
}

/// Steps the plant `steps` times with a stiff (`kp`) computed-torque command towards `q_ref`,
/// numbering the commands on from `seq` (each one fresh); returns the next number.
fn command_towards(
    w: &World,
    plant: &mut Plant,
    q_ref: &[f64; JOINTS],
    kp: f64,
    steps: u64,
    seq: u64,
) -> u64 {
    let mut data = robot_model::Data::new(&w.robot);
    for k in 0..steps {
        let s = *plant.state();
        let a: [f64; JOINTS] =
            std::array::from_fn(|j| kp * (q_ref[j] - s.q[j]) - 2.0 * kp.sqrt() * s.v[j]);
        let tau = robot_model::rnea(&w.robot, &mut data, &s.q, &s.v, &a);
        let command = TorqueCommand {
            seq: seq + k,
            state_seq: s.seq,
            tau: std::array::from_fn(|j| tau[j]),
            mode: command_mode::TRACK,
            ..Default::default()
        };
        plant.step(Some(&command), &mut |_| {});
    }
    seq + steps
}

#[test]
fn a_jump_when_the_brakes_let_go_is_counted_in_the_release_window_and_nothing_later() {
    let w = world();
    let q0 = plant_sim::scenario::DEFAULT_INITIAL_Q;
    let mut turned = q0;
    turned[0] += 1.0;
    let window = shm_schema::messages::RELEASE_WATCH_NS / 1_000_000; // steps at 1 kHz

    // A stiff command at the release: its first step's acceleration (kp * 1 rad) is the
    // release's jump.
    let mut jump = plant(&w, Scenario::hold(&w.scene));
    command_towards(&w, &mut jump, &turned, 100.0, 50, 1);
    let s = jump.state().safety;
    assert_eq!(s.brake_releases, 1, "{s:?}");
    assert!(
        (s.release_max_acceleration[0] - 100.0).abs() < 5.0,
        "{:?}",
        s.release_max_acceleration
    );

    // The same jump once the window has passed: counted at any time, not at the release.
    let mut later = plant(&w, Scenario::hold(&w.scene));
    let next = command_towards(&w, &mut later, &q0, 100.0, window + 10, 1);
    command_towards(&w, &mut later, &turned, 100.0, 50, next);
    let s = later.state().safety;
    assert_eq!(s.brake_releases, 1);
    assert!(s.max_acceleration[0] > 95.0, "{:?}", s.max_acceleration);
    assert!(
        s.release_max_acceleration[0] < 1.0,
        "{:?}",
        s.release_max_acceleration
    );

    // Brakes that engage again inside the window end it: their stop of a moving arm is not a
    // jump at the release, and the next release opens a window of its own.
    let mut braked = plant(&w, Scenario::hold(&w.scene));
    let next = command_towards(&w, &mut braked, &turned, 4.0, 60, 1);
    let moving = braked.state().v[0];
    for _ in 0..braked.brake_steps() + 20 {
        braked.step(None, &mut |_| {});
    }
    let s = braked.state().safety;
    assert_ne!(braked.state().status & status::BRAKES_ENGAGED, 0);
    eprintln!(
        "joint 1 at {moving:.3} rad/s when the commands stopped; release window {:?}, any time {:?}",
        s.release_max_acceleration, s.max_acceleration
    );
    assert!(
        s.max_acceleration[0] > 2.0 * s.release_max_acceleration[0],
        "the brakes' stop: {:?} against the release's {:?}",
        s.max_acceleration,
        s.release_max_acceleration
    );
    command_towards(&w, &mut braked, &turned, 100.0, 20, next);
    let s = braked.state().safety;
    assert_eq!(s.brake_releases, 2);
    assert!(s.release_max_acceleration[0] > 50.0, "{s:?}");
}

#[test]
fn steps_without_a_fresh_command_in_a_release_window_are_counted_and_none_outside_it() {
    let w = world();
    let q0 = plant_sim::scenario::DEFAULT_INITIAL_Q;
    let window = shm_schema::messages::RELEASE_WATCH_NS / 1_000_000; // steps at 1 kHz
    let mut arm = plant(&w, Scenario::hold(&w.scene));
    // Every step fresh after the release: nothing counted.
    let next = command_towards(&w, &mut arm, &q0, 100.0, 20, 1);
    assert_eq!(arm.state().safety.brake_releases, 1);
    assert_eq!(arm.state().safety.release_steps_without_command, 0);
    // A controller 3 cycles late inside the window (fewer than the brakes wait for): the
    // plant applies the last command again 3 times, and counts each.
    let late = 3;
    assert!(late < arm.brake_steps());
    for _ in 0..late {
        arm.step(None, &mut |_| {});
    }
    let next = command_towards(&w, &mut arm, &q0, 100.0, window, next);
    let s = arm.state().safety;
    assert_eq!(s.brake_releases, 1, "{s:?}");
    assert_eq!(s.release_steps_without_command, late, "{s:?}");
    // The same lateness once the window has passed is not the release's.
    for _ in 0..late {
        arm.step(None, &mut |_| {});
    }
    command_towards(&w, &mut arm, &q0, 100.0, 10, next);
    assert_eq!(arm.state().safety.release_steps_without_command, late);
    // Commands that stop inside the window: counted until the brakes engage, which ends it.
    let mut braked = plant(&w, Scenario::hold(&w.scene));
    command_towards(&w, &mut braked, &q0, 100.0, 20, 1);
    for _ in 0..braked.brake_steps() + 20 {
        braked.step(None, &mut |_| {});
    }
    assert_ne!(braked.state().status & status::BRAKES_ENGAGED, 0);
    assert_eq!(
        braked.state().safety.release_steps_without_command,
        braked.brake_steps() - 1
    );
}
