//! The contract holds: old layouts are refused by version, other types by layout, stacks
//! with other prefixes do not see each other, only the latest value is delivered (a
//! recording subscriber gets every message up to its buffer), and large
//! camera frames written in place arrive intact.

use iceoryx2::port::update_connections::UpdateConnections;
use shm_schema::messages::{CameraFrame, IMAGE_MAX_PIXELS, JOINTS, RobotState, TorqueCommand};
use shm_schema::{
    Channel, ChannelError, SCHEMA_VERSION, StackNames, loan_default_frame, open_channel,
    open_with_version,
};

/// A stack of its own per test (parallel tests must not share shared memory).
fn stack(tag: &str) -> StackNames {
    StackNames::new(format!("vt{}_{tag}_", std::process::id()), "vocam")
}

/// Removes the one management file iceoryx2 leaves in /dev/shm per prefix, once the test's
/// nodes are gone (declare it before them so it drops after them).
struct RemoveLeftovers(StackNames);

impl Drop for RemoveLeftovers {
    fn drop(&mut self) {
        self.0.remove_shared_memory_files();
    }
}

fn cleanup(names: &StackNames) -> RemoveLeftovers {
    RemoveLeftovers(names.clone())
}

fn state(seq: u64) -> RobotState {
    RobotState {
        seq,
        sim_time_ns: seq * 1_000_000,
        publish_time_ns: 0,
        q: [seq as f64; JOINTS],
        v: [0.0; JOINTS],
        ..RobotState::default()
    }
}

#[test]
fn another_schema_version_is_refused_naming_both_versions() {
    let names = stack("ver");
    let _cleanup = cleanup(&names);
    let node = names.node().unwrap();
    let _old = open_with_version::<RobotState>(&node, &names, Channel::RobotState, "0").unwrap();
    let err = open_channel::<RobotState>(&node, &names, Channel::RobotState)
        .err()
        .expect("a service of schema version 0 was accepted");
    match &err {
        ChannelError::SchemaMismatch { ours, found, .. } => {
            assert_eq!(*ours, SCHEMA_VERSION);
            assert_eq!(found, "0");
        }
        other => panic!("unexpected error {other}"),
    }
    let text = err.to_string();
    assert!(
        text.contains("version 0") && text.contains(&format!("version {SCHEMA_VERSION}")),
        "{text}"
    );
}

#[test]
fn another_message_type_on_a_channel_is_refused() {
    let names = stack("type");
    let _cleanup = cleanup(&names);
    let node = names.node().unwrap();
    let _state = open_channel::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    // Same service name, other type: as if a process were built from other sources.
    let err = open_channel::<TorqueCommand>(&node, &names, Channel::RobotState)
        .err()
        .expect("a TorqueCommand port was opened on the RobotState service");
    assert!(
        matches!(err, ChannelError::IncompatibleType { .. }),
        "{err}"
    );
}

#[test]
fn latest_value_wins() {
    let names = stack("latest");
    let _cleanup = cleanup(&names);
    let node = names.node().unwrap();
    let channel = open_channel::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let publisher = channel.publisher().unwrap();
    let subscriber = channel.subscriber().unwrap();
    for seq in 0..10 {
        publisher.send_copy(state(seq)).unwrap();
    }
    let first = subscriber.receive().unwrap().expect("a sample");
    assert_eq!(first.payload().seq, 9);
    drop(first);
    assert!(subscriber.receive().unwrap().is_none());
    // A subscriber that joins late still gets the last value (history 1), delivered when
    // the publisher next updates its connections.
    let late = channel.subscriber().unwrap();
    publisher.update_connections().unwrap();
    assert_eq!(late.receive().unwrap().expect("history").payload().seq, 9);
}

#[test]
fn a_recording_subscriber_keeps_every_message_up_to_its_buffer_beside_a_latest_value_one() {
    let names = stack("record");
    let _cleanup = cleanup(&names);
    let node = names.node().unwrap();
    let channel = open_channel::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let publisher = channel.publisher().unwrap();
    let latest = channel.subscriber().unwrap();
    let recording = channel.recording_subscriber().unwrap();
    let buffer = Channel::RobotState.record_buffer() as u64;
    // More than the buffer holds: the oldest are overwritten, the publisher never waits.
    let sent = buffer + 10;
    for seq in 0..sent {
        publisher.send_copy(state(seq)).unwrap();
    }
    let mut seqs = Vec::new();
    while let Some(sample) = recording.receive().unwrap() {
        seqs.push(sample.payload().seq);
    }
    assert_eq!(seqs, (sent - buffer..sent).collect::<Vec<_>>());
    assert_eq!(
        latest.receive().unwrap().expect("a sample").payload().seq,
        sent - 1
    );
    assert!(latest.receive().unwrap().is_none());
}
#[test]
fn stacks_with_different_prefixes_do_not_see_each_other() {
    let a = stack("side_a");
    let b = stack("side_b");
    let _cleanup = (cleanup(&a), cleanup(&b));
    let node_a = a.node().unwrap();
    let node_b = b.node().unwrap();
    let chan_a = open_channel::<RobotState>(&node_a, &a, Channel::RobotState).unwrap();
    let chan_b = open_channel::<RobotState>(&node_b, &b, Channel::RobotState).unwrap();
    let sub_a = chan_a.subscriber().unwrap();
    let sub_b = chan_b.subscriber().unwrap();
    let pub_a = chan_a.publisher().unwrap();
    let pub_b = chan_b.publisher().unwrap();
    pub_a.send_copy(state(1)).unwrap();
    pub_b.send_copy(state(2)).unwrap();
    assert_eq!(sub_a.receive().unwrap().unwrap().payload().seq, 1);
    assert_eq!(sub_b.receive().unwrap().unwrap().payload().seq, 2);
    assert!(sub_a.receive().unwrap().is_none());
    assert!(sub_b.receive().unwrap().is_none());
}

#[test]
fn camera_frames_written_in_place_arrive_intact() {
    let names = stack("image");
    let _cleanup = cleanup(&names);
    let node = names.node().unwrap();
    let channel = open_channel::<CameraFrame>(&node, &names, Channel::CameraFrame).unwrap();
    let publisher = channel.publisher().unwrap();
    let subscriber = channel.subscriber().unwrap();
    let pattern = |i: usize| (i.wrapping_mul(2654435761) >> 7) as u8;
    let mut sample = loan_default_frame(&publisher).unwrap();
    let frame = sample.payload_mut();
    frame.seq = 42;
    frame.width = 128;
    frame.height = 128;
    for (i, px) in frame.rgb.iter_mut().enumerate() {
        *px = pattern(i);
    }
    for (i, d) in frame.depth_m.iter_mut().enumerate() {
        *d = i as f32 * 1e-4;
    }
    let sent_sum: u64 = frame.rgb.iter().map(|b| *b as u64).sum();
    sample.send().unwrap();

    let got = subscriber.receive().unwrap().expect("a frame");
    let frame = got.payload();
    assert_eq!((frame.seq, frame.width, frame.height), (42, 128, 128));
    let sum: u64 = frame.rgb.iter().map(|b| *b as u64).sum();
    assert_eq!(sum, sent_sum);
    assert!(
        frame
            .rgb
            .iter()
            .enumerate()
            .all(|(i, px)| *px == pattern(i))
    );
    assert_eq!(
        frame.depth_m[IMAGE_MAX_PIXELS - 1],
        (IMAGE_MAX_PIXELS - 1) as f32 * 1e-4
    );
}

#[test]
fn bad_prefixes_are_refused_with_the_value() {
    let names = StackNames::new("bad/prefix", "vocam");
    let err = names.config().unwrap_err();
    assert!(err.to_string().contains("bad/prefix"), "{err}");
}

#[test]
fn only_empty_objects_count_as_half_created_and_the_listing_says_size_and_mode() {
    use std::os::unix::fs::PermissionsExt as _;
    let names = stack("half");
    let _cleanup = cleanup(&names);
    let file = |name: &str, bytes: &[u8], mode: u32| {
        let path = std::path::Path::new("/dev/shm").join(format!("{}{name}", names.prefix));
        std::fs::write(&path, bytes).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        path
    };
    // What a kill between `shm_open` and `ftruncate` leaves (empty, in the creation mode or,
    // for an object made with other permissions, in another), and two that are not that:
    // created and sized, sized still in the creation mode (bounded by iceoryx2's timeout).
    let half = file("a.connection", b"", 0o200);
    let whole = file("b.connection", b"data", 0o600);
    let empty = file("c.global_mgmt", b"", 0o666);
    let sized = file("d.connection", b"data", 0o200);
    let other_stack = std::path::Path::new("/dev/shm").join(format!("x{}e", names.prefix));
    std::fs::write(&other_stack, b"").unwrap();
    std::fs::set_permissions(&other_stack, std::fs::Permissions::from_mode(0o200)).unwrap();
    let listed = names.describe_shared_memory();
    assert!(listed.contains("a.connection 0 bytes 200\n"), "{listed}");
    assert!(listed.contains("b.connection 4 bytes 600\n"), "{listed}");
    assert!(!listed.contains(&format!("x{}", names.prefix)), "{listed}");
    // Both empty ones changed just now.
    let age = names.youngest_empty_object_age().unwrap();
    assert!(age < std::time::Duration::from_secs(60), "{age:?}");
    // Changed just now: as a live process's object between its two calls, kept while
    // only objects unchanged for a while may go.
    assert_eq!(
        names.remove_half_created_shared_memory(std::time::Duration::from_secs(60)),
        0
    );
    // Unchanged for two minutes, as an earlier run's kill left it; and one dated an hour
    // ahead (the clock set back since).
    let dated = |path: &std::path::Path, t: std::time::SystemTime| {
        std::fs::File::options()
            .write(true)
            .open(path)
            .unwrap()
            .set_modified(t)
            .unwrap();
    };
    let now = std::time::SystemTime::now();
    dated(&half, now - std::time::Duration::from_secs(120));
    dated(&empty, now + std::time::Duration::from_secs(3600));
    // The youngest: the one dated ahead, counted as changed just now.
    assert_eq!(
        names.youngest_empty_object_age(),
        Some(std::time::Duration::ZERO)
    );
    assert_eq!(
        names.remove_half_created_shared_memory(std::time::Duration::from_secs(60)),
        1
    );
    assert!(!half.exists() && empty.exists());
    // With no process of the stack running, every empty one goes, whatever its date.
    assert_eq!(
        names.remove_half_created_shared_memory(std::time::Duration::ZERO),
        1
    );
    assert!(!empty.exists());
    assert_eq!(
        names.youngest_empty_object_age(),
        None,
        "no empty object left"
    );
    for kept in [&whole, &sized, &other_stack] {
        assert!(kept.exists(), "{}", kept.display());
    }
    std::fs::remove_file(&other_stack).unwrap();
}
