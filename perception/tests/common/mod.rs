//! A small encoder with pseudo-random weights, frames and settings for the perception tests
//! (no training). Each test binary uses part of it.
#![allow(dead_code)]

use perception::encoder::{ENCODER_FORMAT, Encoder, EncoderMeta, HEAD_OUTPUTS, Layer, Readout};

/// Uniform values in [-scale, scale) from a fixed sequence.
pub fn values(seed: u64, n: usize, scale: f32) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

/// The shipped architecture: six convolutions read out as keypoints on the 16x16 map.
pub fn meta() -> EncoderMeta {
    EncoderMeta {
        format: ENCODER_FORMAT.into(),
        width: 64,
        height: 64,
        input_block: 1,
        channels: vec![8, 8, 16, 16, 32, 32],
        pool_after: vec![1, 3],
        hidden: 32,
        readout: Readout::Keypoints,
        input_mean: [0.4, 0.4, 0.4, 1.5],
        input_std: [0.2, 0.2, 0.2, 0.6],
        position_mean: [0.6, 0.0, 0.4],
        position_std: [0.2, 0.4, 0.15],
        training: serde_json::Value::Null,
    }
}

/// The paper's nine convolutions pooled to 2x2, flattened.
pub fn flatten_meta() -> EncoderMeta {
    EncoderMeta {
        channels: vec![8, 8, 16, 16, 32, 32, 32, 64, 64],
        pool_after: vec![1, 3, 4, 5, 6],
        readout: Readout::Flatten,
        ..meta()
    }
}

/// An encoder of the shipped architecture with pseudo-random weights.
pub fn random_encoder(seed: u64) -> Encoder {
    random_encoder_of(meta(), seed)
}

pub fn random_encoder_of(meta: EncoderMeta, seed: u64) -> Encoder {
    let (shapes, _, _) = meta.conv_shapes();
    let layer = |k: u64, rows: usize, cols: usize| Layer {
        // He-like scale keeps the activations of nine ReLU layers in range.
        weight: values(seed + k, rows * cols, (6.0 / cols as f32).sqrt()),
        bias: values(seed + 100 + k, rows, 0.1),
    };
    let convs = shapes
        .iter()
        .enumerate()
        .map(|(i, s)| layer(i as u64, s.out_channels, s.patch()))
        .collect();
    let fc1 = layer(50, meta.hidden, meta.embedding_len());
    let fc2 = layer(51, HEAD_OUTPUTS, meta.hidden);
    Encoder::from_parts(meta, convs, fc1, fc2).unwrap()
}

/// A frame's pixels: bytes and depths (some invalid).
pub fn random_frame(seed: u64) -> (Vec<u8>, Vec<f32>) {
    let rgb = values(seed, 3 * 64 * 64, 1.0)
        .iter()
        .map(|v| ((v + 1.0) * 127.5) as u8)
        .collect();
    let depth = values(seed + 7, 64 * 64, 1.0)
        .iter()
        .map(|v| if *v > 0.95 { 0.0 } else { 1.5 + v })
        .collect();
    (rgb, depth)
}

/// Publishes a frame written in place (as the plant does): `fill` sets its fields after a
/// well-formed 64x64 frame of `seq` was written (pixels of [`random_frame`], published now).
pub fn send_frame(
    publisher: &iceoryx2::port::publisher::Publisher<
        iceoryx2::prelude::ipc::Service,
        shm_schema::messages::CameraFrame,
        (),
    >,
    seq: u64,
    fill: impl FnOnce(&mut shm_schema::messages::CameraFrame),
) {
    use shm_schema::loan_default_frame;
    use shm_schema::messages::pixel_format;
    let mut sample = loan_default_frame(publisher).unwrap();
    let frame = sample.payload_mut();
    let (rgb, depth) = random_frame(seq);
    frame.seq = seq;
    frame.sim_time_ns = seq * 33_333_333;
    frame.width = 64;
    frame.height = 64;
    frame.pixel_format = pixel_format::RGB8_DEPTH_F32;
    frame.rgb[..rgb.len()].copy_from_slice(&rgb);
    frame.depth_m[..depth.len()].copy_from_slice(&depth);
    frame.publish_time_ns = realtime::clock::monotonic_ns();
    fill(frame);
    sample.send().unwrap();
}

/// Perception settings for tests: nothing pinned or locked, generous frame ages.
pub fn test_config() -> perception::config::PerceptionConfig {
    let text = r#"
[loop]
priority = 0
lock_memory = false
[frames]
max_frame_age_ms = 500.0
silence_after_ms = 200.0
min_valid_depth_fraction = 0.5
min_visibility = 0.5
remember_hidden_ms = 0.0
"#;
    perception::config::PerceptionConfig::from_toml(text, std::path::Path::new("test.toml"))
        .unwrap()
}
