//! The plant's hot path allocates nothing once set up: physics steps with command checks
//! and brakes, the motion-capture emulator, the camera render, the snapshot mailbox, the
//! event and timing-sample queues, missed-deadline accounting, and the iceoryx2 transfers of state, commands and frames.
//! A counting global allocator sees zero Rust allocations over many cycles in vocam's code.
//! (MuJoCo's own C code works inside the arena of its mjData and does not go through this
//! allocator.)
//!
//! iceoryx2 0.10 itself allocates one small reference-counted handle (48 bytes, from the
//! allocator's thread cache) per loaned sample, inside `loan_uninit`; `send_copy` loans
//! too. That is outside our control; the test pins it to exactly one allocation per sent
//! message so that any growth, there or here, fails.

use realtime::alloc_count::{CountingAllocator, allocations};
use std::cell::Cell;
use std::path::{Path, PathBuf};

use iceoryx2::prelude::*;
use plant_sim::camera::{RgbdCamera, SceneSnapshot};
use plant_sim::mailbox::SnapshotMailbox;
use plant_sim::mocap::MotionCaptureEmulator;
use plant_sim::plant::{Plant, PlantEvent};
use plant_sim::scenario::Scenario;
use plant_sim::scene::{SceneConfig, scene_model};
use realtime::{MissedDeadlines, Wake};
use shm_schema::messages::{CameraFrame, JOINTS, RobotState, TorqueCommand, command_mode};
use shm_schema::{Channel, StackNames, open_channel};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../assets")
        .join(name)
}

#[test]
fn the_plant_hot_path_allocates_nothing() {
    let scene = SceneConfig::from_file(asset("scene.toml")).unwrap();
    let model = scene_model(&asset("iiwa14.urdf"), &scene).unwrap();
    let robot = robot_model::Model::from_urdf_file(asset("iiwa14.urdf")).unwrap();
    let effort: [f64; JOINTS] = std::array::from_fn(|j| robot.limits[j].effort);
    let text = "[[push]]\nstart_s = 0.05\nduration_s = 0.05\nbody = \"iiwa_link_4\"\nforce = [0.0, 30.0, 0.0]\n";
    let scenario = Scenario::from_toml(text, Path::new("push.toml"), &scene).unwrap();
    let mut plant = Plant::new(&model, &scene.plant, scenario, effort).unwrap();
    let mut mocap = MotionCaptureEmulator::new(&scene.motion_capture, 1).unwrap();
    let mut camera = RgbdCamera::new(&model, &scene.camera, 1).unwrap();
    let mailbox = SnapshotMailbox::default();
    let mut missed = MissedDeadlines::default();
    let (samples, sample_rx) = std::sync::mpsc::sync_channel::<[u64; 6]>(64);
    let (events, event_rx) = std::sync::mpsc::sync_channel::<PlantEvent>(64);

    let names = StackNames::new(format!("vt{}_noalloc_", std::process::id()), "vocam");
    let node = names.node().unwrap();
    let state_chan = open_channel::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let command_chan =
        open_channel::<TorqueCommand>(&node, &names, Channel::TorqueCommand).unwrap();
    let frame_chan = open_channel::<CameraFrame>(&node, &names, Channel::CameraFrame).unwrap();
    let (state_pub, state_sub) = (
        state_chan.publisher().unwrap(),
        state_chan.subscriber().unwrap(),
    );
    let (command_pub, command_sub) = (
        command_chan.publisher().unwrap(),
        command_chan.subscriber().unwrap(),
    );
    let (frame_pub, frame_sub) = (
        frame_chan.publisher().unwrap(),
        frame_chan.subscriber().unwrap(),
    );

    let mut gravity = robot_model::Data::new(&robot);
    let mut tau = [[0.0; JOINTS]; 2];
    tau[1][3] = f64::NAN; // every 7th command is rejected
    let ipc_allocations = Cell::new(0);
    let sends = Cell::new(0);
    // Runs one iceoryx2 transfer, booking its allocations apart from vocam's own.
    let mut ipc = |f: &mut dyn FnMut() -> usize| {
        let before = allocations();
        sends.set(sends.get() + f());
        ipc_allocations.set(ipc_allocations.get() + allocations() - before);
    };
    let mut cycle = |k: u64, plant: &mut Plant, ipc: &mut dyn FnMut(&mut dyn FnMut() -> usize)| {
        let g = robot_model::gravity_torques(&robot, &mut gravity, &plant.state().q);
        let mut command = TorqueCommand {
            seq: k + 1,
            state_seq: plant.state().seq,
            publish_time_ns: 0,
            tau: std::array::from_fn(|j| g[j] + tau[0][j]),
            mode: command_mode::TRACK,
            _reserved: 0,
        };
        if k % 7 == 6 {
            command.tau = tau[1];
        }
        // Commands stop for a while in the middle, to engage and release the brakes.
        if !(300..330).contains(&k) {
            ipc(&mut || {
                command_pub.send_copy(command).unwrap();
                1
            });
        }
        let mut received = None;
        ipc(&mut || {
            while let Some(sample) = command_sub.receive().unwrap() {
                received = Some(*sample.payload());
            }
            0
        });
        plant.step(received.as_ref(), &mut |e| {
            let _ = events.try_send(e);
        });
        ipc(&mut || {
            state_pub.send_copy(*plant.state()).unwrap();
            let _ = state_sub.receive().unwrap();
            1
        });
        let (p, q) = plant.target_pose();
        mocap.on_step(plant.state().sim_time_ns, p, q, |_| {});
        let snapshot = SceneSnapshot::capture(plant.data(), plant.state().sim_time_ns);
        mailbox.post(&snapshot);
        if k.is_multiple_of(33) {
            let (_, snapshot) = mailbox.take_newer(0).unwrap();
            let mut loaned = None;
            ipc(&mut || {
                loaned = Some(frame_pub.loan_uninit().unwrap());
                1
            });
            let mut sample = loaned.take().unwrap();
            unsafe { CameraFrame::placement_default(sample.payload_mut().as_mut_ptr()) };
            let mut sample = unsafe { sample.assume_init() };
            camera.render(&snapshot, k, sample.payload_mut());
            let mut sample = Some(sample);
            ipc(&mut || {
                sample.take().unwrap().send().unwrap();
                let _ = frame_sub.receive().unwrap();
                0
            });
        }
        let wake = Wake {
            deadline_ns: k * 1_000_000,
            woke_ns: k * 1_000_000 + 20_000,
            missed: 0,
        };
        missed.record(&wake);
        let _ = samples.try_send([wake.latency_ns(), 1_000_000, 15_000 + k, 0, 0, 0]);
        while sample_rx.try_recv().is_ok() {}
        while event_rx.try_recv().is_ok() {}
    };
    // Warm up (first-use initialisation inside iceoryx2 and std), then count.
    for k in 0..50 {
        cycle(k, &mut plant, &mut ipc);
    }
    let before = allocations();
    let (ipc_before, sends_before) = (ipc_allocations.get(), sends.get());
    for k in 50..1000 {
        cycle(k, &mut plant, &mut ipc);
    }
    let total = allocations() - before;
    let (ipc_allocs, sent) = (
        ipc_allocations.get() - ipc_before,
        sends.get() - sends_before,
    );
    assert!(plant.state().rejected_commands > 100);
    assert_eq!(
        total - ipc_allocs,
        0,
        "vocam allocations in 950 plant cycles"
    );
    assert_eq!(
        ipc_allocs, sent,
        "iceoryx2: one handle per loaned sample, no more"
    );
    drop((
        state_pub,
        state_sub,
        command_pub,
        command_sub,
        frame_pub,
        frame_sub,
    ));
    drop((state_chan, command_chan, frame_chan, node));
    names.remove_shared_memory_files();
}
