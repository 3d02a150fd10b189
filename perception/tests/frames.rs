//! The perception loop body ([`PerceptionLoop::step`], what the process's thread runs) on
//! real iceoryx2 channels: a rogue publisher's malformed or old frames are counted by
//! their reason and give no embedding, good frames give embeddings that name their frame,
//! its capture times and the encoder, and gaps in the camera's sequence are counted.

mod common;

use std::sync::atomic::Ordering;

use perception::encoder::{EncoderData, encode};
use perception::perception_loop::{PerceptionLink, PerceptionLoop, PerceptionPorts, SKIP_REASONS};
use shm_schema::messages::{CameraFrame, ImageEmbedding, embedding_flags};
use shm_schema::{Channel, StackNames, publisher, subscriber};

/// What a bad frame changes in a well-formed one.
type Spoil = dyn Fn(&mut CameraFrame);

fn skipped(link: &PerceptionLink, reason: &str) -> u64 {
    let k = SKIP_REASONS.iter().position(|r| *r == reason).unwrap();
    link.skipped[k].load(Ordering::Relaxed)
}

#[test]
fn bad_frames_are_counted_and_skipped_and_good_ones_encoded() {
    let names = StackNames::new(format!("vt{}_perc_frames_", std::process::id()), "vocam");
    let node = names.node().unwrap();
    let frames = publisher::<CameraFrame>(&node, &names, Channel::CameraFrame).unwrap();
    let embeddings = subscriber::<ImageEmbedding>(&node, &names, Channel::ImageEmbedding).unwrap();
    let encoder = common::random_encoder(3);
    let hash = 0x1234_5678_9abc_def0;
    let mut reference = EncoderData::new(&encoder);
    let config = common::test_config();
    let (link, _receivers) = PerceptionLink::new();
    let ports = PerceptionPorts::open(&node, &names).unwrap();
    let mut encoder = encoder;
    encoder.file_hash = hash;
    let reference_encoder = encoder.clone();
    let mut perception = PerceptionLoop::new(encoder, ports, &config, false);
    // A pass with no frame publishes nothing.
    perception.step(&link).unwrap();
    assert!(embeddings.receive().unwrap().is_none());

    let bad: [(&str, Box<Spoil>); 7] = [
        (
            "image size is not the encoder's",
            Box::new(|f| f.width = 32),
        ),
        (
            "image size is not the encoder's",
            Box::new(|f| f.height = u32::MAX),
        ),
        ("unknown pixel format", Box::new(|f| f.pixel_format = 7)),
        (
            "depth not finite or negative",
            Box::new(|f| f.depth_m[100] = f32::NAN),
        ),
        (
            "depth not finite or negative",
            Box::new(|f| f.depth_m[5] = -1.0),
        ),
        (
            "too few valid depth pixels",
            Box::new(|f| f.depth_m.fill(0.0)),
        ),
        (
            "frame too old",
            Box::new(|f| f.publish_time_ns = f.publish_time_ns.saturating_sub(2_000_000_000)),
        ),
    ];
    for (seq, (_, spoil)) in bad.iter().enumerate() {
        common::send_frame(&frames, seq as u64 + 1, spoil);
        perception.step(&link).unwrap();
        assert!(
            embeddings.receive().unwrap().is_none(),
            "frame {} gave an embedding",
            seq + 1
        );
    }
    for reason in SKIP_REASONS {
        let expected = bad.iter().filter(|(r, _)| *r == reason).count() as u64;
        assert_eq!(skipped(&link, reason), expected, "{reason}");
    }
    assert_eq!(link.frames.load(Ordering::Relaxed), 7);

    // Good frames, with a gap of three in the camera's sequence.
    let mut published = 0;
    for seq in [8u64, 9, 13] {
        common::send_frame(&frames, seq, |_| ());
        perception.step(&link).unwrap();
        let e = *embeddings
            .receive()
            .unwrap()
            .expect("an embedding")
            .payload();
        published += 1;
        assert_eq!(e.seq, published);
        assert_eq!(e.frame_seq, seq);
        assert_eq!(e.frame_sim_time_ns, seq * 33_333_333);
        assert!(e.frame_publish_time_ns > 0 && e.publish_time_ns >= e.frame_publish_time_ns);
        assert_eq!(e.encoder_hash, hash);
        // The embedding is the encoder's on the frame's pixels.
        let (rgb, depth) = common::random_frame(seq);
        let decoded = encode(&reference_encoder, &mut reference, &rgb, &depth);
        assert_eq!(e.len as usize, reference.embedding.len());
        assert_eq!(&e.values[..e.len as usize], &reference.embedding[..]);
        assert_eq!(e.cube_position, decoded.position);
        let visible = decoded.visible >= 0.5;
        assert_eq!(e.flags & embedding_flags::VALID != 0, visible);
        assert_eq!(e.flags & embedding_flags::TARGET_NOT_VISIBLE != 0, !visible);
    }
    assert_eq!(link.missed_frames.load(Ordering::Relaxed), 3);
    assert_eq!(link.embeddings.load(Ordering::Relaxed), 3);
    drop((perception, frames, embeddings, node));
    names.remove_shared_memory_files();
}
