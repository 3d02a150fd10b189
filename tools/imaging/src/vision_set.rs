//! `vocam datagen vision`: the vision QPNet's data set from a motion-capture reaching set.
//! Every sample's scene (the arm at the sample's joint positions, the cube at its goal) is
//! rendered by the plant's live camera (`RgbdCamera::render`: nominal pose and light, the
//! live depth noise and dropouts) and encoded by the perception encoder; the goal's
//! features in the inputs are replaced by the embedding, `[q, v, embedding]`, and the
//! targets (the bi-level expert's costs for the true goal) are kept.
//!
//! Where the encoder does not see the cube (below the perception settings'
//! `min_visibility`; near the goal the hand hides it), perception sends the last sighting's
//! embedding (`perception::target_memory`): the cube where it is, the arm where it was
//! then. That is emulated here by the same cube seen with the arm at other postures of the
//! set (up to `--remember-attempts`, seeded); a sample whose cube no such render shows is
//! left out.
//!
//! Parallel (rayon); sample `i`'s depth noise depends on the seed and `i` only.

use std::path::PathBuf;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use learning::dataset::Dataset;
use mujoco_rs::prelude::MjtObjBase;
use perception::config::PerceptionConfig;
use perception::encoder::{Encoder, EncoderData, encode};
use planner::goal::TaskKind;
use planner::qpnet::EmbeddingInput;
use plant_sim::camera::{RgbdCamera, SceneSnapshot};
use plant_sim::scene::{SceneConfig, TARGET_BODY, scene_model};
use rayon::prelude::*;
use shm_schema::messages::{CameraFrame, JOINTS};

/// `vocam datagen vision`: a reaching data set with image embeddings for goals.
#[derive(clap::Args, Debug)]
pub struct VisionDatagenArgs {
    /// A reaching data set (`vocam datagen --task reach`, `vocam dagger`).
    #[arg(long)]
    data: PathBuf,
    /// The encoder whose embeddings the network will read (the perception process's).
    #[arg(long, default_value = perception::config::DEFAULT_ENCODER)]
    encoder: PathBuf,
    /// The perception settings: samples below their `frames.min_visibility` are left out.
    #[arg(long, default_value = "assets/perception.toml")]
    perception_config: PathBuf,
    #[arg(long, default_value = "assets/scene.toml")]
    scene: PathBuf,
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: PathBuf,
    /// Seeds the depth noise of the renders and the remembered postures.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Postures tried for a hidden cube's remembered embedding (0: leave such samples out,
    /// as a perception that never remembers would have the planner refuse them).
    #[arg(long, default_value_t = 8)]
    remember_attempts: usize,
    #[arg(long, default_value = "runs/dataset-vision.safetensors")]
    out: PathBuf,
}

/// What [`vision_set`] kept and left out.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct VisionSetCounts {
    pub kept: usize,
    /// Of the kept, those whose embedding is a remembered sighting (the cube hidden in the
    /// sample's own image).
    pub remembered: usize,
    pub not_visible: usize,
    /// Mean distance of the encoder's cube estimate from the true goal over the kept
    /// samples (m).
    pub mean_estimate_error_m: f64,
}

/// How [`vision_set`] renders and judges.
#[derive(Debug, Clone, Copy)]
pub struct VisionSetSettings {
    /// Seeds the depth noise and the remembered postures.
    pub seed: u64,
    /// Perception's visibility threshold.
    pub min_visibility: f32,
    /// Postures tried for a hidden cube's remembered sighting (0: none).
    pub remember_attempts: usize,
}

/// The vision data set of the reaching set `data`, rendered in `scene` and encoded by
/// `encoder`; `progress` is called once per sample.
pub fn vision_set(
    data: &Dataset,
    encoder: &Encoder,
    urdf: &std::path::Path,
    scene: &SceneConfig,
    settings: VisionSetSettings,
    progress: impl Fn() + Sync,
) -> anyhow::Result<(Dataset, VisionSetCounts)> {
    let VisionSetSettings {
        seed,
        min_visibility,
        remember_attempts,
    } = settings;
    anyhow::ensure!(
        data.meta.kind() == Some(TaskKind::Reach) && data.meta.embedding.is_none(),
        "the vision set is made from a motion-capture reaching set; this one is {} ({})",
        data.meta.task,
        if data.meta.embedding.is_some() {
            "already a vision set"
        } else {
            "goal features"
        }
    );
    let model = scene_model(urdf, scene)?;
    let target_body = model
        .name_to_id(MjtObjBase::mjOBJ_BODY, TARGET_BODY)
        .with_context(|| format!("the scene has no body '{TARGET_BODY}'"))?;
    let target_mocap = usize::try_from(model.body_mocapid()[target_body])
        .with_context(|| format!("body '{TARGET_BODY}' is not a mocap body"))?;
    let (iw, tw) = (data.meta.input_width(), data.meta.target_width());
    let width = encoder.meta.embedding_len();
    const CHUNK: usize = 64;
    let chunks: Vec<_> = (0..data.meta.samples.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| -> anyhow::Result<_> {
            let mut camera = RgbdCamera::new(&model, &scene.camera, seed ^ c as u64)?;
            let mut frame = CameraFrame::boxed();
            let mut buffers = EncoderData::new(encoder);
            // The live scene as it stands at rest: everything but the arm and the cube.
            let mut snapshot = SceneSnapshot::capture(&model.make_data(), 0);
            let range = c * CHUNK..((c + 1) * CHUNK).min(data.meta.samples);
            let (mut inputs, mut targets) = (Vec::new(), Vec::new());
            let (mut not_visible, mut remembered, mut error_sum) = (0usize, 0usize, 0.0f64);
            for r in range {
                let row = &data.inputs[r * iw..(r + 1) * iw];
                let goal = [row[2 * JOINTS], row[2 * JOINTS + 1], row[2 * JOINTS + 2]];
                snapshot.mocap_pos[target_mocap] = goal;
                // The sample's own posture first, then the remembered ones.
                let mut decoded = None;
                for attempt in 0..=remember_attempts {
                    let posture = if attempt == 0 {
                        r
                    } else {
                        remembered_posture(seed, r, attempt, data.meta.samples)
                    };
                    snapshot
                        .qpos
                        .copy_from_slice(&data.inputs[posture * iw..posture * iw + JOINTS]);
                    let render = (r * (remember_attempts + 1) + attempt) as u64;
                    camera.render(&snapshot, render, &mut frame);
                    let n = frame.width as usize * frame.height as usize;
                    let d = encode(
                        encoder,
                        &mut buffers,
                        &frame.rgb[..3 * n],
                        &frame.depth_m[..n],
                    );
                    if d.visible >= min_visibility {
                        remembered += usize::from(attempt > 0);
                        decoded = Some(d);
                        break;
                    }
                }
                progress();
                let Some(decoded) = decoded else {
                    not_visible += 1;
                    continue;
                };
                error_sum += (0..3)
                    .map(|k| (decoded.position[k] - goal[k]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                inputs.extend_from_slice(&row[..2 * JOINTS]);
                inputs.extend(buffers.embedding.iter().map(|&e| e as f64));
                targets.extend_from_slice(&data.targets[r * tw..(r + 1) * tw]);
            }
            Ok((inputs, targets, not_visible, remembered, error_sum))
        })
        .collect::<anyhow::Result<_>>()?;
    let mut meta = data.meta.clone();
    meta.embedding = Some(EmbeddingInput {
        width,
        encoder_hash: encoder.file_hash,
    });
    let (mut inputs, mut targets) = (Vec::new(), Vec::new());
    let (mut not_visible, mut remembered, mut error_sum) = (0, 0, 0.0);
    for (i, t, nv, rm, e) in chunks {
        inputs.extend(i);
        targets.extend(t);
        not_visible += nv;
        remembered += rm;
        error_sum += e;
    }
    let kept = targets.len() / tw;
    meta.samples = kept;
    let counts = VisionSetCounts {
        kept,
        remembered,
        not_visible,
        mean_estimate_error_m: error_sum / kept.max(1) as f64,
    };
    meta.generation = serde_json::json!({
        "from": data.meta.generation,
        "from_samples": data.meta.samples,
        "vision": {
            "renderer": "plant_sim::camera::RgbdCamera::render (the live camera)",
            "encoder_hash": encoder.file_hash,
            "seed": seed,
            "min_visibility": min_visibility,
            "remember_attempts": remember_attempts,
            "counts": counts,
        },
    });
    Ok((
        Dataset {
            meta,
            inputs,
            targets,
        },
        counts,
    ))
}

/// The sample whose posture stands for the arm when the cube of sample `r` was last seen,
/// at `attempt` (1-based): a seeded pseudo-random pick (splitmix64).
fn remembered_posture(seed: u64, r: usize, attempt: usize, samples: usize) -> usize {
    let mut z = seed
        .wrapping_add((r as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15))
        .wrapping_add(attempt as u64);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^= z >> 31;
    (z % samples as u64) as usize
}

impl VisionDatagenArgs {
    pub fn run(self) -> anyhow::Result<()> {
        realtime::cli::warn_if_debug_build();
        let data = Dataset::load(&self.data)?;
        let encoder = Encoder::load(&self.encoder)?;
        let scene = SceneConfig::from_file(&self.scene)?;
        let min_visibility = PerceptionConfig::load(&self.perception_config)?
            .frames
            .min_visibility as f32;
        let bar = ProgressBar::new(data.meta.samples as u64);
        bar.set_style(
            ProgressStyle::with_template(
                "vision samples [{bar:30}] {human_pos}/{human_len} {per_sec} ETA {eta}",
            )
            .expect("constant template")
            .progress_chars("=> "),
        );
        let started = std::time::Instant::now();
        let (set, counts) = vision_set(
            &data,
            &encoder,
            &self.urdf,
            &scene,
            VisionSetSettings {
                seed: self.seed,
                min_visibility,
                remember_attempts: self.remember_attempts,
            },
            || bar.inc(1),
        )?;
        bar.finish_and_clear();
        anyhow::ensure!(
            counts.kept >= 4,
            "{}: the encoder saw the cube in only {} of {} images; is {} the encoder for this scene?",
            self.data.display(),
            counts.kept,
            data.meta.samples,
            self.encoder.display()
        );
        set.save(&self.out)?;
        eprintln!(
            "vocam datagen vision: {} -> {}: {} samples kept ({} of them with a remembered sighting), {} left out (cube not visible to the encoder); encoder's cube estimate {:.2} cm from the goal on average; {:.1} s",
            self.data.display(),
            self.out.display(),
            counts.kept,
            counts.remembered,
            counts.not_visible,
            100.0 * counts.mean_estimate_error_m,
            started.elapsed().as_secs_f64()
        );
        Ok(())
    }
}
