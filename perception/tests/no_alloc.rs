//! The perception path allocates nothing: the encoder's forward pass once its workspace is
//! built, and [`PerceptionLoop::step`], the function the process's loop thread runs, on
//! real iceoryx2 channels (taking each frame in place, its checks, encoding, the published
//! embedding, the timing sample).
//!
//! iceoryx2 0.10 allocates one small handle per loaned message (measured apart in
//! plant-sim's allocation test): the allocations counted in the loop must be exactly the
//! messages sent, the test's frames and the loop's embeddings.

mod common;

use perception::encoder::{EncoderData, encode};
use perception::perception_loop::{PerceptionLink, PerceptionLoop, PerceptionPorts};
use realtime::alloc_count::{CountingAllocator, allocations};
use shm_schema::messages::{CameraFrame, ImageEmbedding};
use shm_schema::{Channel, StackNames, loan_default_frame, publisher, subscriber};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// One test, the encoder then the loop on this thread (the allocator counts per thread).
#[test]
fn the_encoder_and_the_loop_allocate_nothing() {
    encoding_frames_allocates_nothing();
    two_hundred_perception_steps_allocate_only_their_messages();
}

fn encoding_frames_allocates_nothing() {
    let encoder = common::random_encoder(1);
    // The same network folded into 2x2 blocks for 128x128 frames (the committed one's
    // shape), fed each frame's pixels twice over.
    let folded = encoder.folded_for_larger_frames(2).unwrap();
    let frames: Vec<_> = (0..3).map(common::random_frame).collect();
    let larger: Vec<_> = frames
        .iter()
        .map(|(rgb, depth)| (rgb.repeat(4), depth.repeat(4)))
        .collect();
    for (encoder, frames) in [(&encoder, &frames), (&folded, &larger)] {
        let mut data = EncoderData::new(encoder);
        encode(encoder, &mut data, &frames[0].0, &frames[0].1);
        let before = allocations();
        let mut sum = 0.0;
        for i in 0..30 {
            let (rgb, depth) = &frames[i % 3];
            sum += encode(encoder, &mut data, rgb, depth).position[0];
        }
        let after = allocations();
        assert!(sum.is_finite());
        assert_eq!(
            after - before,
            0,
            "allocations while encoding 30 frames of {}x{}",
            encoder.meta.width,
            encoder.meta.height
        );
    }
}

fn two_hundred_perception_steps_allocate_only_their_messages() {
    let names = StackNames::new(format!("vt{}_perc_noalloc_", std::process::id()), "vocam");
    let node = names.node().unwrap();
    let frames = publisher::<CameraFrame>(&node, &names, Channel::CameraFrame).unwrap();
    let embeddings = subscriber::<ImageEmbedding>(&node, &names, Channel::ImageEmbedding).unwrap();
    let (link, receivers) = PerceptionLink::new();
    let ports = PerceptionPorts::open(&node, &names).unwrap();
    let config = common::test_config();
    let mut perception = PerceptionLoop::new(common::random_encoder(2), ports, &config, false);
    let mut seen = 0u64;
    let mut run = |seq: u64, perception: &mut PerceptionLoop| {
        // Pixels written before the count starts would be the same; random_frame allocates,
        // so the frame's fields are varied in place instead.
        common_send(&frames, seq);
        perception.step(&link).unwrap();
        while embeddings.receive().unwrap().is_some() {
            seen += 1;
        }
        while receivers.samples.try_recv().is_ok() {}
    };
    run(1, &mut perception);
    let before = allocations() as u64;
    for seq in 2..=201 {
        run(seq, &mut perception);
    }
    let during = allocations() as u64 - before;
    assert_eq!(perception.published(), 201, "every frame encoded");
    assert_eq!(seen, 201, "every embedding published");
    assert_eq!(
        during,
        2 * 200,
        "allocations in 200 steps beyond one per message"
    );
    drop((perception, frames, embeddings, node));
    names.remove_shared_memory_files();
}

/// A well-formed frame written in place without allocating: a bright square moves with
/// the sequence number over a grey background at 1.5 m.
fn common_send(
    publisher: &iceoryx2::port::publisher::Publisher<
        iceoryx2::prelude::ipc::Service,
        CameraFrame,
        (),
    >,
    seq: u64,
) {
    let mut sample = loan_default_frame(publisher).unwrap();
    let f = sample.payload_mut();
    f.seq = seq;
    f.width = 64;
    f.height = 64;
    f.pixel_format = shm_schema::messages::pixel_format::RGB8_DEPTH_F32;
    let at = (seq % 56) as usize;
    for p in 0..64 * 64 {
        let (u, v) = (p % 64, p / 64);
        let inside = (at..at + 8).contains(&u) && (at..at + 8).contains(&v);
        let c = if inside { 220 } else { 90 };
        f.rgb[3 * p..3 * p + 3].copy_from_slice(&[c, 40, 40]);
        f.depth_m[p] = if inside { 1.2 } else { 1.5 };
    }
    f.publish_time_ns = realtime::clock::monotonic_ns();
    sample.send().unwrap();
}
