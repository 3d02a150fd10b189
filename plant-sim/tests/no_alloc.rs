//! The plant's hot path allocates nothing once set up. The test drives the loop bodies the
//! process's threads run ([`PhysicsLoop::step`] and [`render_pending`]) on real iceoryx2
//! channels, in both modes: real time (1 kHz deadlines, frames through the snapshot
//! mailbox to the render body) and lockstep (frames rendered on the physics thread), with
//! command checks (a NaN command every 7th step), brakes engaging and releasing (commands
//! stop for 30 steps), a push, motion capture, missed-deadline accounting and the event
//! and timing-sample queues. A counting global allocator sees every Rust allocation.
//! (MuJoCo's own C code works inside the arena of its mjData and does not go through this
//! allocator.)
//!
//! iceoryx2 0.10 itself allocates one small reference-counted handle (48 bytes, from the
//! allocator's thread cache) per loaned sample, inside `loan_uninit`; `send_copy` loans
//! too. That is outside our control. The test measures it apart, on a publisher of its
//! own (exactly one allocation per message), and then requires the loop's allocations to
//! be exactly one per message the loop and the test sent: any growth, in iceoryx2 or in
//! vocam's code, fails.

use realtime::alloc_count::{CountingAllocator, allocations};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;

use plant_sim::camera::RgbdCamera;
use plant_sim::mocap::MotionCaptureEmulator;
use plant_sim::physics_loop::{
    LoopLink, LoopSettings, PhysicsLoop, PhysicsPorts, PlantReceivers, render_pending,
};
use plant_sim::plant::Plant;
use plant_sim::scenario::Scenario;
use plant_sim::scene::{SceneConfig, scene_model};
use shm_schema::messages::{CameraFrame, JOINTS, RobotState, TorqueCommand, command_mode};
use shm_schema::transfer::{TRANSFER_GIVE_UP_NS, TransferFaults};
use shm_schema::{Channel, StackNames, open_channel, publisher, subscriber};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../assets")
        .join(name)
}

/// Messages the loops sent so far: states, motion-capture samples, frames.
fn messages_sent(physics: &PhysicsLoop, rendered: u64) -> u64 {
    let r = physics.report();
    (r.steps + 1) + r.mocap_measurements + r.frames + rendered
}

#[test]
fn the_plant_loop_bodies_allocate_nothing() {
    let scene = SceneConfig::from_file(asset("scene.toml")).unwrap();
    let model = scene_model(&asset("iiwa14.urdf"), &scene).unwrap();
    let robot = robot_model::Model::from_urdf_file(asset("iiwa14.urdf")).unwrap();
    let text = "[[push]]\nstart_s = 0.05\nduration_s = 0.05\nbody = \"iiwa_link_4\"\nforce = [0.0, 30.0, 0.0]\n";
    let scenario = Scenario::from_toml(text, Path::new("push.toml"), &scene).unwrap();
    let settings = |lockstep| LoopSettings {
        lockstep,
        camera: true,
        timestep_ns: 1_000_000,
        // A frame every 10 steps, so the counted window renders many.
        frame_period_ns: 10_000_000,
        duration_ns: None,
        max_steps: None,
        lockstep_timeout_ns: 100_000_000,
    };

    let names = StackNames::new(format!("vt{}_noalloc_", std::process::id()), "vocam");
    let node = names.node().unwrap();
    let (
        link,
        PlantReceivers {
            events, samples, ..
        },
    ) = LoopLink::new(0);
    // Real time: frames go through the mailbox to the render body.
    let ports = PhysicsPorts::open(&node, &names, false).unwrap();
    let plant = Plant::new(&model, &scene.plant, scenario.clone(), &robot.limits).unwrap();
    let mocap = MotionCaptureEmulator::new(&scene.motion_capture, 1).unwrap();
    let mut real_time = PhysicsLoop::new(plant, mocap, None, ports, settings(false));
    let frame_pub = publisher::<CameraFrame>(&node, &names, Channel::CameraFrame).unwrap();
    let mut render_camera = RgbdCamera::new(&model, &scene.camera, 1).unwrap();
    let command_chan =
        open_channel::<TorqueCommand>(&node, &names, Channel::TorqueCommand).unwrap();
    let command_pub = command_chan.publisher().unwrap();
    let state_sub = subscriber::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let frame_sub = subscriber::<CameraFrame>(&node, &names, Channel::CameraFrame).unwrap();

    let mut gravity = robot_model::Data::new(&robot);
    let mut nan = [0.0; JOINTS];
    nan[3] = f64::NAN;
    let commands_sent = std::cell::Cell::new(0u64);
    // The controller's side of one step: answer the newest state (gravity compensation),
    // except when commands stop (brakes) and every 7th command, which is NaN (refused).
    let mut answer = |k: u64, state: &RobotState| {
        if (300..330).contains(&k) {
            return;
        }
        let g = robot_model::gravity_torques(&robot, &mut gravity, &state.q);
        let command = TorqueCommand {
            seq: k + 1,
            state_seq: state.seq,
            publish_time_ns: realtime::clock::monotonic_ns(),
            tau: if k % 7 == 6 {
                nan
            } else {
                std::array::from_fn(|j| g[j])
            },
            mode: command_mode::TRACK,
            ..Default::default()
        };
        command_pub.send_copy(command).unwrap();
        commands_sent.set(commands_sent.get() + 1);
    };
    let mut drain = || {
        while state_sub.receive().unwrap().is_some() {}
        while frame_sub.receive().unwrap().is_some() {}
        while events.try_recv().is_ok() {}
        while samples.try_recv().is_ok() {}
    };

    let mut seen = 0;
    let mut rendered = 0u64;
    let mut render_faults = TransferFaults::new(TRANSFER_GIVE_UP_NS);
    let mut real_time_steps = |physics: &mut PhysicsLoop,
                               range: std::ops::Range<u64>,
                               rendered: &mut u64,
                               answer: &mut dyn FnMut(u64, &RobotState),
                               drain: &mut dyn FnMut()| {
        for k in range {
            answer(k, physics.plant().state());
            assert_eq!(physics.step(&link).unwrap(), None);
            if render_pending(
                &mut render_camera,
                &frame_pub,
                &link,
                10_000_000,
                &mut seen,
                &mut render_faults,
            )
            .unwrap()
            {
                *rendered += 1;
            }
            drain();
        }
    };
    real_time.start(&link).unwrap();
    // Warm up (first-use initialisation inside iceoryx2 and std), then count.
    real_time_steps(
        &mut real_time,
        0..50,
        &mut rendered,
        &mut answer,
        &mut drain,
    );
    let before = allocations();
    let (sent_before, commands_before) = (messages_sent(&real_time, rendered), commands_sent.get());
    real_time_steps(
        &mut real_time,
        50..1000,
        &mut rendered,
        &mut answer,
        &mut drain,
    );
    let real_time_allocations = (allocations() - before) as u64;
    let real_time_messages =
        messages_sent(&real_time, rendered) - sent_before + commands_sent.get() - commands_before;
    let report = real_time.report();
    assert!(report.rejected_commands > 100, "{report:?}");
    assert_eq!(
        report.brake_engagements, 1,
        "the gap in the commands: {report:?}"
    );
    assert!(
        rendered > 80,
        "{rendered} frames rendered by the render body"
    );
    assert_eq!(
        link.steps.load(Ordering::Relaxed),
        1000,
        "every step counted"
    );
    drop(real_time);

    // Lockstep: frames rendered on the physics thread, one step per answering command.
    let ports = PhysicsPorts::open(&node, &names, true).unwrap();
    let plant = Plant::new(&model, &scene.plant, scenario, &robot.limits).unwrap();
    let mocap = MotionCaptureEmulator::new(&scene.motion_capture, 1).unwrap();
    let camera = RgbdCamera::new(&model, &scene.camera, 1).unwrap();
    let mut lockstep = PhysicsLoop::new(plant, mocap, Some(camera), ports, settings(true));
    let lockstep_steps = |physics: &mut PhysicsLoop,
                          range: std::ops::Range<u64>,
                          answer: &mut dyn FnMut(u64, &RobotState),
                          drain: &mut dyn FnMut()| {
        for k in range {
            answer(k, physics.plant().state());
            assert_eq!(physics.step(&link).unwrap(), None);
            drain();
        }
    };
    lockstep.start(&link).unwrap();
    lockstep_steps(&mut lockstep, 0..50, &mut answer, &mut drain);
    let before = allocations();
    let (sent_before, commands_before) = (messages_sent(&lockstep, 0), commands_sent.get());
    lockstep_steps(&mut lockstep, 50..290, &mut answer, &mut drain);
    let lockstep_allocations = (allocations() - before) as u64;
    let lockstep_messages =
        messages_sent(&lockstep, 0) - sent_before + commands_sent.get() - commands_before;
    assert!(lockstep.report().frames > 20, "{:?}", lockstep.report());

    // iceoryx2's own share, measured apart: one allocation per loaned message.
    let state = *lockstep.plant().state();
    let before = allocations();
    for _ in 0..100 {
        command_pub
            .send_copy(TorqueCommand {
                seq: 0,
                state_seq: state.seq,
                publish_time_ns: 0,
                tau: [0.0; JOINTS],
                mode: command_mode::HOLD,
                ..Default::default()
            })
            .unwrap();
    }
    assert_eq!(
        allocations() - before,
        100,
        "iceoryx2: one handle per loaned sample, no more"
    );
    assert_eq!(
        real_time_allocations, real_time_messages,
        "real time: allocations beyond iceoryx2's one per message ({real_time_messages} messages)"
    );
    assert_eq!(
        lockstep_allocations, lockstep_messages,
        "lockstep: allocations beyond iceoryx2's one per message ({lockstep_messages} messages)"
    );
    drop((lockstep, frame_pub, command_pub, state_sub, frame_sub));
    drop((command_chan, node));
    names.remove_shared_memory_files();
}
