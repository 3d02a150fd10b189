//! The encoder's kernels compute the convolution they claim (against a direct sum), the
//! keypoint readout finds where a channel fires and the depth there, the vectorised and
//! baseline kernels agree, a frame folded into pixel blocks lands where the first layer
//! reads it and a folded encoder computes what the unfolded one does, files round-trip
//! with their identity, and bad files are refused naming the file and what is wrong.

mod common;

use perception::conv::{ConvShape, Kernel, conv3x3};
use perception::encoder::{
    ENCODER_FORMAT, Encoder, EncoderData, EncoderMeta, HEAD_OUTPUTS, KEYPOINT_FEATURES, Layer,
    Readout, encode, frame_input,
};
use shm_schema::messages::content_hash;

#[test]
fn a_convolution_layer_is_the_direct_sum_with_zero_padding_with_or_without_relu() {
    let shape = ConvShape {
        in_channels: 3,
        out_channels: 8,
        height: 7,
        width: 5,
    };
    let input = common::values(1, 3 * 7 * 5, 1.0);
    let weight = common::values(2, 8 * 27, 0.5);
    let bias = common::values(3, 8, 0.2);
    let mut col = vec![0.0; shape.patch() * shape.pixels()];
    let mut out = vec![0.0; 8 * 35];
    for (kernel, relu) in [
        (Kernel::Baseline, true),
        (Kernel::detect(), true),
        (Kernel::Baseline, false),
        (Kernel::detect(), false),
    ] {
        conv3x3(
            kernel, &shape, &weight, &bias, &input, &mut col, relu, &mut out,
        );
        for o in 0..8 {
            for y in 0..7i32 {
                for x in 0..5i32 {
                    let mut sum = bias[o];
                    for c in 0..3 {
                        for dy in 0..3i32 {
                            for dx in 0..3i32 {
                                let (sy, sx) = (y + dy - 1, x + dx - 1);
                                if (0..7).contains(&sy) && (0..5).contains(&sx) {
                                    sum += weight[o * 27 + c * 9 + (dy * 3 + dx) as usize]
                                        * input[c * 35 + (sy * 5 + sx) as usize];
                                }
                            }
                        }
                    }
                    let got = out[o * 35 + (y * 5 + x) as usize];
                    let want = if relu { sum.max(0.0) } else { sum };
                    assert!(
                        (got - want).abs() < 1e-5,
                        "{kernel:?} relu {relu} channel {o} at ({x}, {y}): {got} against {want}"
                    );
                }
            }
        }
    }
}

#[test]
fn the_keypoint_readout_finds_where_a_channel_fires_and_the_depth_there() {
    // An 8x8 image, one convolution of 4 channels pooled to a 4x4 map (2x2-pixel cells).
    // Channel 0 fires on near depth: relu(70 - 20 d) at the centre tap of the depth input,
    // so the cell (2, 1) whose pixels are 1 m away (one without a return) beats the rest at
    // 3 m by 40 before the softmax; the other channels are zero everywhere. The depth
    // there is the cell's nearest, 1 m, though the pixel without a return fired most.
    let meta = EncoderMeta {
        format: ENCODER_FORMAT.into(),
        width: 8,
        height: 8,
        input_block: 1,
        channels: vec![4],
        pool_after: vec![0],
        hidden: 4,
        readout: Readout::Keypoints,
        input_mean: [0.0; 4],
        input_std: [1.0; 4],
        position_mean: [0.0; 3],
        position_std: [1.0; 3],
        training: serde_json::Value::Null,
    };
    let mut weight = vec![0.0; 4 * 4 * 9];
    weight[3 * 9 + 4] = -20.0;
    let mut bias = vec![0.0; 4];
    bias[0] = 70.0;
    let zeros = |rows: usize, cols: usize| Layer {
        weight: vec![0.0; rows * cols],
        bias: vec![0.0; rows],
    };
    let encoder = Encoder::from_parts(
        meta.clone(),
        vec![Layer { weight, bias }],
        zeros(4, KEYPOINT_FEATURES * 4),
        zeros(HEAD_OUTPUTS, 4),
    )
    .unwrap();
    assert_eq!(meta.embedding_len(), KEYPOINT_FEATURES * 4);
    let rgb = vec![0u8; 3 * 64];
    let mut depth = vec![3.0f32; 64];
    for (y, x) in [(2, 4), (2, 5), (3, 4), (3, 5)] {
        depth[y * 8 + x] = 1.0;
    }
    depth[3 * 8 + 5] = 0.0;
    let mut data = EncoderData::new(&encoder);
    encode(&encoder, &mut data, &rgb, &depth);
    let feature = |f: usize, c: usize| data.embedding[f * 4 + c];
    // Cell (x 2, y 1) of 4: centre u = 5/4 - 1, v = 3/4 - 1.
    let expected = [0.25, -0.25, 1.0, 0.25, -0.25, 70.0];
    for (f, want) in expected.iter().enumerate() {
        assert!(
            (feature(f, 0) - want).abs() < 1e-5,
            "feature {f}: {} against {want}",
            feature(f, 0)
        );
    }
    // A channel firing nowhere: a uniform softmax, the centre of the image, the mean of
    // the cells' nearest depths (15 at 3 m, one at 1 m), largest value 0.
    let mean_depth = (15.0 * 3.0 + 1.0) / 16.0;
    for (f, want) in [0.0, 0.0, mean_depth, 0.0, 0.0, 0.0].iter().enumerate() {
        assert!(
            (feature(f, 1) - want).abs() < 1e-5,
            "feature {f}: {} against {want}",
            feature(f, 1)
        );
    }
}

#[test]
fn the_vectorised_and_baseline_kernels_encode_alike() {
    for (meta, embedding) in [
        (common::meta(), KEYPOINT_FEATURES * 32),
        (common::flatten_meta(), 256),
    ] {
        let encoder = common::random_encoder_of(meta, 5);
        let baseline = encoder.clone().with_kernel(Kernel::Baseline);
        let (mut a, mut b) = (EncoderData::new(&encoder), EncoderData::new(&baseline));
        for seed in 0..4 {
            let (rgb, depth) = common::random_frame(seed);
            let x = encode(&encoder, &mut a, &rgb, &depth);
            let y = encode(&baseline, &mut b, &rgb, &depth);
            assert_eq!(a.embedding.len(), embedding);
            let scale = a.embedding.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
            for (p, q) in a.embedding.iter().zip(&b.embedding) {
                assert!(
                    (p - q).abs() <= 1e-4 * scale,
                    "{p} against {q} (scale {scale})"
                );
            }
            assert!(
                a.embedding.iter().any(|v| *v > 0.0),
                "an embedding of zeros"
            );
            for k in 0..3 {
                assert!((x.position[k] - y.position[k]).abs() < 1e-4);
            }
        }
    }
}

#[test]
fn a_frame_folded_into_blocks_puts_each_pixel_in_its_block_channel() {
    // A 4x4 frame folded into 2x2 blocks: 16 channels of a 2x2 map. Pixel (y, x) of colour
    // channel c goes to channel (c * 2 + y % 2) * 2 + x % 2, cell (y / 2, x / 2).
    let meta = EncoderMeta {
        width: 4,
        height: 4,
        input_block: 2,
        input_mean: [0.0; 4],
        input_std: [1.0; 4],
        ..common::meta()
    };
    assert_eq!(meta.input_shape(), (16, 2, 2));
    let rgb: Vec<u8> = (0..48).map(|i| i as u8).collect();
    let depth: Vec<f32> = (0..16).map(|p| 10.0 + p as f32).collect();
    let mut out = vec![f32::NAN; 64];
    frame_input(&meta, &rgb, &depth, &mut out);
    for y in 0..4 {
        for x in 0..4 {
            let p = y * 4 + x;
            let cell = (y / 2) * 2 + x / 2;
            for c in 0..4 {
                let channel = (c * 2 + y % 2) * 2 + x % 2;
                let want = if c < 3 {
                    rgb[3 * p + c] as f32 / 255.0
                } else {
                    depth[p]
                };
                assert_eq!(
                    out[channel * 4 + cell],
                    want,
                    "pixel ({y}, {x}) channel {c}"
                );
            }
        }
    }
}

#[test]
fn a_folded_encoder_on_a_frame_of_uniform_blocks_computes_what_the_unfolded_one_does() {
    let encoder = common::random_encoder_of(common::meta(), 9);
    let folded = encoder.folded_for_larger_frames(2).unwrap();
    assert_eq!((folded.meta.width, folded.meta.height), (128, 128));
    assert_eq!(folded.meta.input_shape(), (16, 64, 64));
    assert_eq!(folded.meta.embedding_len(), encoder.meta.embedding_len());
    assert!(folded.folded_for_larger_frames(2).is_err(), "folded twice");
    let (mut a, mut b) = (EncoderData::new(&encoder), EncoderData::new(&folded));
    for seed in 0..3 {
        let (rgb, depth) = common::random_frame(seed);
        // Each pixel repeated over a 2x2 block.
        let (mut rgb2, mut depth2) = (vec![0u8; 4 * rgb.len()], vec![0f32; 4 * depth.len()]);
        for y in 0..128 {
            for x in 0..128 {
                let (p, q) = ((y / 2) * 64 + x / 2, y * 128 + x);
                rgb2[3 * q..3 * q + 3].copy_from_slice(&rgb[3 * p..3 * p + 3]);
                depth2[q] = depth[p];
            }
        }
        let x = encode(&encoder, &mut a, &rgb, &depth);
        let y = encode(&folded, &mut b, &rgb2, &depth2);
        let scale = a.embedding.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        for (p, q) in a.embedding.iter().zip(&b.embedding) {
            assert!(
                (p - q).abs() <= 1e-4 * scale,
                "{p} against {q} (scale {scale})"
            );
        }
        for k in 0..3 {
            assert!((x.position[k] - y.position[k]).abs() < 1e-4);
        }
    }
}

#[test]
fn an_encoder_file_round_trips_and_carries_its_content_hash() {
    let dir = std::env::temp_dir().join(format!("vocam-encoder-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("encoder.safetensors");
    for meta in [common::meta(), common::flatten_meta()] {
        let encoder = common::random_encoder_of(meta, 9);
        encoder.save(&path).unwrap();
        let loaded = Encoder::load(&path).unwrap();
        assert_eq!(loaded.convs, encoder.convs);
        assert_eq!((&loaded.fc1, &loaded.fc2), (&encoder.fc1, &encoder.fc2));
        assert_eq!(loaded.meta, encoder.meta);
    }
    let encoder = common::random_encoder(9);
    encoder.save(&path).unwrap();
    let loaded = Encoder::load(&path).unwrap();
    assert_eq!(
        loaded.file_hash,
        content_hash(&std::fs::read(&path).unwrap())
    );
    assert_ne!(loaded.file_hash, 0);
    let other = dir.join("other.safetensors");
    common::random_encoder(10).save(&other).unwrap();
    assert_ne!(Encoder::load(&other).unwrap().file_hash, loaded.file_hash);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_encoder_files_are_refused_naming_the_file_and_the_fault() {
    let dir = std::env::temp_dir().join(format!("vocam-encoder-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = dir.join("good.safetensors");
    common::random_encoder(3).save(&good).unwrap();
    let bytes = std::fs::read(&good).unwrap();

    let truncated = dir.join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let e = Encoder::load(&truncated).unwrap_err().to_string();
    assert!(
        e.contains("truncated.safetensors") && e.contains("truncated or corrupt"),
        "{e}"
    );

    let missing = dir.join("missing.safetensors");
    let e = Encoder::load(&missing).unwrap_err().to_string();
    assert!(e.contains("missing.safetensors"), "{e}");

    // Metadata edits keep the tensors: a wrong format, and channels the kernels refuse.
    let rewrite = |name: &str, edit: &dyn Fn(&mut perception::encoder::EncoderMeta)| {
        let mut e = common::random_encoder(3);
        edit(&mut e.meta);
        let path = dir.join(name);
        e.save(&path).unwrap();
        Encoder::load(&path).unwrap_err().to_string()
    };
    let e = rewrite("format.safetensors", &|m| {
        m.format = "vocam.encoder/v0".into()
    });
    assert!(
        e.contains("format.safetensors") && e.contains("vocam.encoder/v0"),
        "{e}"
    );
    let e = rewrite("std.safetensors", &|m| m.input_std[3] = 0.0);
    assert!(
        e.contains("std.safetensors") && e.contains("standard deviations"),
        "{e}"
    );

    let mut nan = common::random_encoder(3);
    nan.convs[4].weight[17] = f32::NAN; // conv4 of six
    let path = dir.join("nan.safetensors");
    nan.save(&path).unwrap();
    let e = Encoder::load(&path).unwrap_err().to_string();
    assert!(
        e.contains("nan.safetensors")
            && e.contains("tensor 'conv4.weight' holds NaN or infinite values (element 17)"),
        "{e}"
    );

    let parts = common::random_encoder(3);
    let mut meta = parts.meta.clone();
    meta.channels[2] = 10;
    let e = Encoder::from_parts(meta, parts.convs, parts.fc1, parts.fc2).unwrap_err();
    assert!(e.contains("10 is not a positive multiple of 4"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
