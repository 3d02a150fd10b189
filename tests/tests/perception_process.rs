//! The perception process on its channels: a rogue publisher's corpus of bad frames
//! (wrong sizes, unknown pixel format, NaN or negative depth, no valid depth) is counted
//! by reason and skipped, with no crash and no embedding; then the plant's own camera
//! frames are encoded: each embedding is what the committed encoder makes of its frame
//! (the test encodes the frames it saw itself) and puts the cube within the encoder's
//! measured error of where the motion capture sees it. The process stops cleanly on
//! SIGTERM and its summary has the counts.
//!
//! Each bad frame is sent only once the previous one was counted (the heartbeat's
//! `overruns` is the process's skipped-frame count): the camera channel keeps only its
//! newest frame, so faster sending would lose frames to overwriting, not to the checks.

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use shm_schema::messages::{
    CameraFrame, Heartbeat, ImageEmbedding, TargetMeasurement, embedding_flags, pixel_format,
};
use shm_schema::{Channel, loan_default_frame, publisher, subscriber};
use vocam_tests::{ENCODER_P95_M, StackProcess, TempDir, camera_size, repo, stack_names};

/// Far beyond what a healthy process needs; a failure guard, not a timing check.
const PATIENCE: Duration = Duration::from_secs(60);

/// Fails if perception has exited, or if `PATIENCE` has run out since `start` (saying
/// `waited_for`).
fn keep_waiting(
    perception: &mut StackProcess,
    start: Instant,
    waited_for: impl FnOnce() -> String,
) {
    assert!(
        !perception.exited(),
        "perception exited: {}",
        perception.finish()
    );
    assert!(start.elapsed() < PATIENCE, "{}", waited_for());
}

/// Embeddings checked against the test's own encoding of their frame.
const CHECKED: usize = 20;

/// What a bad frame of the corpus changes in a well-formed one.
type Spoil = dyn Fn(&mut CameraFrame);

fn send_frame(
    publisher: &iceoryx2::port::publisher::Publisher<ipc::Service, CameraFrame, ()>,
    seq: u64,
    spoil: &Spoil,
) {
    let mut sample = loan_default_frame(publisher).unwrap();
    let f = sample.payload_mut();
    f.seq = seq;
    (f.width, f.height) = camera_size();
    f.pixel_format = pixel_format::RGB8_DEPTH_F32;
    for p in 0..f.pixels() {
        f.rgb[3 * p..3 * p + 3].copy_from_slice(&[90, 90, 100]);
        f.depth_m[p] = 1.5;
    }
    f.publish_time_ns = realtime::clock::monotonic_ns();
    spoil(f);
    sample.send().unwrap();
}

#[test]
fn bad_frames_are_counted_and_skipped_and_the_plants_frames_find_the_cube() {
    let names = stack_names("perception");
    let run = TempDir::new("perception-process");
    let run_dir = run.path("run");
    let run_dir_arg = run_dir.display().to_string();
    let node = names.node().unwrap();
    let heartbeats = subscriber::<Heartbeat>(&node, &names, Channel::Heartbeat).unwrap();
    let embeddings = subscriber::<ImageEmbedding>(&node, &names, Channel::ImageEmbedding).unwrap();
    let rogue = publisher::<CameraFrame>(&node, &names, Channel::CameraFrame).unwrap();
    let mut perception = StackProcess::start(
        "perception",
        &names,
        &["--priority", "0", "--run-dir", &run_dir_arg],
    );
    let perception_name = Heartbeat::encode_process_name("perception");
    // The perception process's heartbeats: waits for one newer than the last seen that
    // passes `ready`, and returns its skipped-frame count.
    let mut newest_beat = 0u64;
    let mut beat_when = |ready: &dyn Fn(&Heartbeat) -> bool, perception: &mut StackProcess| {
        let start = Instant::now();
        loop {
            while let Some(hb) = heartbeats.receive().unwrap() {
                if hb.process == perception_name && hb.seq > newest_beat {
                    newest_beat = hb.seq;
                    if ready(&hb) {
                        return hb.overruns;
                    }
                }
            }
            keep_waiting(perception, start, || {
                "no such heartbeat from perception".into()
            });
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    // Its loop runs (so its ports are open): a beat with loop passes.
    let mut skipped = beat_when(&|hb| hb.loop_passes > 0, &mut perception);
    assert_eq!(skipped, 0);

    let corpus: [(&str, &Spoil); 6] = [
        ("image size is not the encoder's", &|f| f.width = 48),
        ("image size is not the encoder's", &|f| f.height = 100_000),
        ("unknown pixel format", &|f| f.pixel_format = 0),
        ("depth not finite or negative", &|f| {
            f.depth_m[2000] = f32::NAN
        }),
        ("depth not finite or negative", &|f| {
            f.depth_m[7] = f32::NEG_INFINITY
        }),
        ("too few valid depth pixels", &|f| f.depth_m.fill(0.0)),
    ];
    for (k, (_, spoil)) in corpus.iter().enumerate() {
        send_frame(&rogue, k as u64 + 1, *spoil);
        let before = skipped;
        skipped = beat_when(&|hb| hb.overruns > before, &mut perception);
        assert_eq!(skipped, k as u64 + 1, "frame {} counted once", k + 1);
    }
    assert!(
        embeddings.receive().unwrap().is_none(),
        "a bad frame gave an embedding"
    );
    drop(rogue);

    // The plant's camera: the arm held by its brakes (no controller), the cube at the
    // scene's target moved 10 cm to the side. (At the scene's own target, (0.55, 0, 0.55),
    // the hand of the arm at rest hides two thirds of the cube from the camera in front
    // of the table: 3 of its 9 pixels in view, too few for the encoder to call it seen.)
    let default_scene = repo().join("assets/scene.toml");
    let text = std::fs::read_to_string(&default_scene).unwrap();
    let at_rest_target = "[target]\nposition = [0.55, 0.0, 0.55]";
    assert!(
        text.contains(at_rest_target),
        "the default scene's target moved"
    );
    let scene = run.path("scene.toml");
    std::fs::write(
        &scene,
        text.replace(at_rest_target, "[target]\nposition = [0.55, -0.1, 0.55]"),
    )
    .unwrap();
    let scene_arg = scene.display().to_string();
    let targets = subscriber::<TargetMeasurement>(&node, &names, Channel::Target).unwrap();
    let frames = subscriber::<CameraFrame>(&node, &names, Channel::CameraFrame).unwrap();
    let encoder =
        perception::encoder::Encoder::load(&repo().join("models/encoder.safetensors")).unwrap();
    assert_eq!(
        (encoder.meta.width as u32, encoder.meta.height as u32),
        camera_size(),
        "the committed encoder reads the default camera's frames"
    );
    let mut buffers = perception::encoder::EncoderData::new(&encoder);
    // The frames the test saw, by seq: what the encoder makes of each.
    let mut encoded: Vec<(u64, Vec<f32>)> = Vec::new();
    let mut plant = StackProcess::start(
        "plant-sim",
        &names,
        &["--max-steps", "60000", "--scene", &scene_arg],
    );
    let start = Instant::now();
    let mut target = None;
    let (mut checked, mut compared) = (0, 0);
    // The plant's first frame is frame 0.
    let mut last_frame: Option<u64> = None;
    while compared < CHECKED {
        if let Some(t) = targets.receive().unwrap() {
            target = Some(t.position);
        }
        if let Some(f) = frames.receive().unwrap() {
            let n = f.width as usize * f.height as usize;
            perception::encoder::encode(&encoder, &mut buffers, &f.rgb[..3 * n], &f.depth_m[..n]);
            encoded.push((f.seq, buffers.embedding.clone()));
            if encoded.len() > 16 {
                encoded.remove(0);
            }
        }
        if let Some(e) = embeddings.receive().unwrap()
            && let Some(truth) = target
        {
            assert_eq!(e.encoder_hash, encoder.file_hash, "the committed encoder");
            if let Some((_, mine)) = encoded.iter().find(|(seq, _)| *seq == e.frame_seq) {
                let differs = mine
                    .iter()
                    .zip(&e.values[..e.len as usize])
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                assert!(
                    differs <= 1e-4,
                    "frame {}: the embedding differs from the encoder's by {differs}",
                    e.frame_seq
                );
                compared += 1;
            }
            assert!(
                last_frame.is_none_or(|l| e.frame_seq > l),
                "frames in order"
            );
            last_frame = Some(e.frame_seq);
            assert_eq!(e.len as usize, encoder.meta.embedding_len());
            assert!(e.frame_publish_time_ns <= e.publish_time_ns);
            assert_eq!(
                e.flags & (embedding_flags::VALID | embedding_flags::REMEMBERED),
                embedding_flags::VALID,
                "the cube is in view, seen in this frame: {e:?}"
            );
            let error = (0..3)
                .map(|i| (e.cube_position[i] - truth[i]).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(
                error < ENCODER_P95_M,
                "embedding of frame {} puts the cube {error:.3} m from the motion capture's {truth:?}: {:?}",
                e.frame_seq,
                e.cube_position
            );
            checked += 1;
        }
        keep_waiting(&mut perception, start, || {
            format!(
                "{checked} embeddings of the plant's frames, {compared} compared with the test's own encoding"
            )
        });
        std::thread::sleep(Duration::from_millis(5));
    }
    plant.terminate();
    plant.finish();
    perception.terminate();
    let out = perception.finish();
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("perception-summary.json")).unwrap(),
    )
    .unwrap();
    for (reason, _) in corpus {
        let expected = corpus.iter().filter(|(r, _)| *r == reason).count() as u64;
        let counted = summary["skipped"]
            .as_array()
            .unwrap()
            .iter()
            .find(|entry| entry[0] == reason)
            .map(|entry| entry[1].as_u64().unwrap());
        assert_eq!(counted, Some(expected), "{reason}: {out}");
    }
    assert!(summary["embeddings"].as_u64().unwrap() >= 20, "{out}");
    assert!(out.contains("frame(s) skipped"), "{out}");
    assert!(repo().join("models/encoder.safetensors").exists());
}
