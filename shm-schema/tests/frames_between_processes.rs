//! Camera frames (the largest message, written in place through loans) cross between two
//! processes intact: this test sends frames of several sizes, up to the schema's maximum,
//! to a second process (this same test binary, started as an echo peer), which sends each
//! back through its own loan; every returned frame must match the checksum of the original.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::port::update_connections::UpdateConnections as _;
use shm_schema::messages::{CameraFrame, IMAGE_MAX_HEIGHT, IMAGE_MAX_WIDTH};
use shm_schema::{Channel, StackNames, loan_default_frame, publisher, subscriber};

const PEER_ENV: &str = "VOCAM_FRAME_ECHO_PREFIX";
const STOP: u64 = u64::MAX;

fn names(prefix: &str) -> (StackNames, StackNames) {
    (
        StackNames::new(prefix, "ping"),
        StackNames::new(prefix, "pong"),
    )
}

/// Deterministic contents for frame `seq`: every valid byte depends on seq and position.
fn fill(frame: &mut CameraFrame, seq: u64, width: u32, height: u32) {
    frame.seq = seq;
    frame.width = width;
    frame.height = height;
    frame.fx = seq as f64 * 0.5;
    let mut x = seq.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    let n = frame.pixels();
    for b in &mut frame.rgb[..3 * n] {
        *b = next() as u8;
    }
    for d in &mut frame.depth_m[..n] {
        *d = (next() % 4000) as f32 * 1e-3;
    }
}

/// FNV-1a over the header fields and the valid pixels.
fn checksum(frame: &CameraFrame) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h = (h ^ *b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    eat(&frame.seq.to_le_bytes());
    eat(&frame.width.to_le_bytes());
    eat(&frame.height.to_le_bytes());
    eat(&frame.fx.to_le_bytes());
    let n = frame.pixels();
    eat(&frame.rgb[..3 * n]);
    for d in &frame.depth_m[..n] {
        eat(&d.to_le_bytes());
    }
    h
}

/// The echo side, run in a child process by the test below (ignored when run directly).
#[test]
#[ignore = "started by camera_frames_round_trip_between_two_processes_intact"]
fn frame_echo_peer() {
    let Ok(prefix) = std::env::var(PEER_ENV) else {
        return;
    };
    let (ping, pong) = names(&prefix);
    let node = ping.node().unwrap();
    let inbox = subscriber::<CameraFrame>(&node, &ping, Channel::CameraFrame).unwrap();
    let outbox = publisher::<CameraFrame>(&node, &pong, Channel::CameraFrame).unwrap();
    let give_up = Instant::now() + Duration::from_secs(60);
    while Instant::now() < give_up {
        let Some(sample) = inbox.receive().unwrap() else {
            std::thread::sleep(Duration::from_micros(50));
            continue;
        };
        if sample.seq == STOP {
            return;
        }
        let mut reply = outbox.loan_uninit().unwrap();
        // SAFETY: a CameraFrame is plain data; copying all its bytes initialises it fully.
        let reply = unsafe {
            std::ptr::copy_nonoverlapping(
                sample.payload() as *const CameraFrame,
                reply.payload_mut().as_mut_ptr(),
                1,
            );
            reply.assume_init()
        };
        reply.send().unwrap();
    }
    panic!("echo peer: no stop frame within 60 s");
}

#[test]
fn camera_frames_round_trip_between_two_processes_intact() {
    let prefix = format!("vt{}_frames_", std::process::id());
    let (ping, pong) = names(&prefix);
    struct Cleanup(StackNames);
    impl Drop for Cleanup {
        fn drop(&mut self) {
            self.0.remove_shared_memory_files();
        }
    }
    let _cleanup = Cleanup(ping.clone());
    let node = ping.node().unwrap();
    let outbox = publisher::<CameraFrame>(&node, &ping, Channel::CameraFrame).unwrap();
    let inbox = subscriber::<CameraFrame>(&node, &pong, Channel::CameraFrame).unwrap();
    let mut peer = Command::new(std::env::current_exe().unwrap())
        .args(["frame_echo_peer", "--exact", "--ignored", "--nocapture"])
        .env(PEER_ENV, &prefix)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();

    let sizes = [
        (64, 64),
        (IMAGE_MAX_WIDTH as u32, IMAGE_MAX_HEIGHT as u32),
        (17, 9),
        (128, 1),
        (1, 1),
    ];
    let mut returned = 0;
    for seq in 1..=100u64 {
        let (w, h) = sizes[seq as usize % sizes.len()];
        let mut sample = loan_default_frame(&outbox).unwrap();
        fill(sample.payload_mut(), seq, w, h);
        let sent = checksum(sample.payload());
        sample.send().unwrap();

        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            if let Some(echo) = inbox.receive().unwrap()
                && echo.seq == seq
            {
                assert_eq!((echo.width, echo.height), (w, h));
                assert_eq!(checksum(echo.payload()), sent, "frame {seq} ({w}x{h})");
                returned += 1;
                break;
            }
            assert!(
                Instant::now() < deadline,
                "frame {seq} did not come back (peer exited: {:?})",
                peer.try_wait()
            );
            let _ = outbox.update_connections();
            std::thread::sleep(Duration::from_micros(50));
        }
    }
    let mut stop = loan_default_frame(&outbox).unwrap();
    stop.seq = STOP;
    stop.send().unwrap();
    assert!(peer.wait().unwrap().success());
    assert_eq!(returned, 100);
}
