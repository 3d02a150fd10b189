//! `vocam bench encoder`: time per frame of the perception encoder on one core, with the
//! kernels the process picks (AVX2+FMA where the CPU has them), with the baseline x86-64
//! kernels, and through candle (the framework it was trained with), on the same images in
//! one run; and the encoder's cube-position error on those images (an image set the
//! encoder was not trained on), for an unoccluded and a partly hidden cube, beside the
//! classical baseline's on the same images (`perception::colour_locator`: the cube found
//! by colour, placed by its depth through the set's nominal camera).

use std::hint::black_box;
use std::path::PathBuf;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use learning::encoder_train::{
    CandleEncoder, ErrorFigures, POSITION_MIN_VISIBLE, camera_of, position_error_cm,
};
use learning::image_set::ImageSet;
use perception::colour_locator::{CameraModel, ColourLocator, ColourTarget};
use perception::conv::Kernel;
use perception::encoder::{Encoder, EncoderData, encode};
use realtime::clock::monotonic_ns;
use realtime::{Percentiles, histogram, percentiles};
use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct EncoderBenchRow {
    pub what: String,
    pub frames: usize,
    pub time_ns: Percentiles,
}

/// Position errors (cm) of a group of images, as training measures them.
pub type PositionErrors = ErrorFigures;

#[derive(Debug, Clone, Serialize)]
pub struct EncoderBenchReport {
    pub encoder: PathBuf,
    pub images: PathBuf,
    pub rows: Vec<EncoderBenchRow>,
    /// The cube at least 90% in view, and 10-90% in view (the arm or the frame's edge
    /// hiding the rest).
    pub unoccluded: PositionErrors,
    pub partly_hidden: PositionErrors,
    /// Largest difference between the perception kernels' and candle's head outputs.
    pub max_difference_to_candle: f64,
    /// The classical baseline on the same images: unoccluded, partly hidden, and the
    /// images (of either group) in which it found nothing of the cube's colour.
    pub colour_unoccluded: PositionErrors,
    pub colour_partly_hidden: PositionErrors,
    pub colour_not_found: usize,
}

/// The classical baseline's errors (cm) on `set`: [unoccluded, partly hidden], and how many
/// images of those groups it found nothing in (counted as not placed, not as an error).
pub fn bench_colour_baseline(
    set: &ImageSet,
    camera: &CameraModel,
    target: ColourTarget,
) -> ([PositionErrors; 2], usize) {
    let mut locator = ColourLocator::new(target, set.pixels());
    let (mut unoccluded, mut partly, mut not_found) = (Vec::new(), Vec::new(), 0);
    for i in 0..set.meta.count {
        let f = set.visible_fraction[i];
        if f < POSITION_MIN_VISIBLE {
            continue;
        }
        let (rgb, depth) = set.image(i);
        let Some(found) = locator.locate(camera, set.meta.width, set.meta.height, rgb, depth)
        else {
            not_found += 1;
            continue;
        };
        let cm = position_error_cm(&found.position, &set.cube_position[i]);
        if f >= 0.9 {
            unoccluded.push(cm);
        } else {
            partly.push(cm);
        }
    }
    (
        [ErrorFigures::of(unoccluded), ErrorFigures::of(partly)],
        not_found,
    )
}

/// Encodes each of the first `frames` images of `set` (cycling) with each kernel and with
/// candle, one after the other per image, so that all three see the same cache state.
pub fn bench_encoder(
    encoder: &Encoder,
    set: &ImageSet,
    frames: usize,
) -> anyhow::Result<(Vec<EncoderBenchRow>, [PositionErrors; 2], f64)> {
    let detected = encoder.clone().with_kernel(Kernel::detect());
    let baseline = encoder.clone().with_kernel(Kernel::Baseline);
    let mut candle = CandleEncoder::from_encoder(encoder)?;
    let (mut data_a, mut data_b) = (EncoderData::new(&detected), EncoderData::new(&baseline));
    let (mut ha, mut hb, mut hc) = (histogram(), histogram(), histogram());
    let (mut unoccluded, mut partly) = (Vec::new(), Vec::new());
    let mut worst = 0.0f64;
    let meta = &encoder.meta;
    let bar = ProgressBar::new(frames as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "encode [{bar:30}] {human_pos}/{human_len} {per_sec} ETA {eta}",
        )
        .expect("constant template")
        .progress_chars("=> "),
    );
    for k in 0..frames {
        let i = k % set.meta.count;
        let (rgb, depth) = set.image(i);
        let t0 = monotonic_ns();
        let decoded = encode(&detected, &mut data_a, rgb, depth);
        let t1 = monotonic_ns();
        black_box(encode(&baseline, &mut data_b, rgb, depth));
        let t2 = monotonic_ns();
        let head = candle.forward(rgb, depth)?;
        let t3 = monotonic_ns();
        ha.saturating_record((t1 - t0).max(1));
        hb.saturating_record((t2 - t1).max(1));
        hc.saturating_record((t3 - t2).max(1));
        if k < set.meta.count {
            for (axis, trained) in head.iter().enumerate().take(3) {
                let ours = (decoded.position[axis] as f32 - meta.position_mean[axis])
                    / meta.position_std[axis];
                worst = worst.max((ours - trained).abs() as f64);
            }
            let cm = position_error_cm(&decoded.position, &set.cube_position[i]);
            let f = set.visible_fraction[i];
            if f >= 0.9 {
                unoccluded.push(cm);
            } else if f >= POSITION_MIN_VISIBLE {
                partly.push(cm);
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let rows = vec![
        EncoderBenchRow {
            what: format!(
                "perception kernels, {} (the process's)",
                Kernel::detect().name()
            ),
            frames,
            time_ns: percentiles(&ha),
        },
        EncoderBenchRow {
            what: format!("perception kernels, {}", Kernel::Baseline.name()),
            frames,
            time_ns: percentiles(&hb),
        },
        EncoderBenchRow {
            what: "candle 0.11 forward pass (reference, batch of one)".into(),
            frames,
            time_ns: percentiles(&hc),
        },
    ];
    Ok((
        rows,
        [ErrorFigures::of(unoccluded), ErrorFigures::of(partly)],
        worst,
    ))
}

pub fn to_markdown(report: &EncoderBenchReport) -> String {
    let us = |ns: u64| format!("{:.1}", ns as f64 / 1000.0);
    let mut out = String::from(
        "| encoder run by | frames | p50 us | p99 us | p99.9 us | max us |\n|---|---:|---:|---:|---:|---:|\n",
    );
    for r in &report.rows {
        out += &format!(
            "| {} | {} | {} | {} | {} | {} |\n",
            r.what,
            r.frames,
            us(r.time_ns.p50),
            us(r.time_ns.p99),
            us(r.time_ns.p99_9),
            us(r.time_ns.max)
        );
    }
    out +=
        "\n| cube | images | error mean (cm) | p50 | p95 | max |\n|---|---:|---:|---:|---:|---:|\n";
    for (name, e) in [
        ("encoder, at least 90% in view", &report.unoccluded),
        (
            "encoder, 10-90% in view (partly hidden)",
            &report.partly_hidden,
        ),
        (
            "colour + depth baseline, at least 90% in view",
            &report.colour_unoccluded,
        ),
        (
            "colour + depth baseline, 10-90% in view",
            &report.colour_partly_hidden,
        ),
    ] {
        out += &format!(
            "| {name} | {} | {:.2} | {:.2} | {:.2} | {:.2} |\n",
            e.images, e.mean_cm, e.p50_cm, e.p95_cm, e.max_cm
        );
    }
    out += &format!(
        "\nThe colour + depth baseline found nothing of the cube's colour in {} of those images.\n",
        report.colour_not_found
    );
    out += &format!(
        "\nLargest difference between the perception kernels' and candle's outputs: {:.1e}\n",
        report.max_difference_to_candle
    );
    out
}

/// The nominal camera and the cube's colour and size of the scene an image set was
/// rendered in (its metadata names both).
pub fn colour_baseline_of(
    set: &ImageSet,
    path: &std::path::Path,
) -> anyhow::Result<(CameraModel, ColourTarget)> {
    let camera = camera_of(set)
        .with_context(|| format!("image set {}: no camera in its metadata", path.display()))?;
    let scene_path: PathBuf = set
        .meta
        .generation
        .get("scene")
        .and_then(|s| s.as_str())
        .map(PathBuf::from)
        .with_context(|| format!("image set {}: no scene in its metadata", path.display()))?;
    let scene = plant_sim::scene::SceneConfig::from_file(&scene_path).with_context(|| {
        format!(
            "image set {}: its scene {}",
            path.display(),
            scene_path.display()
        )
    })?;
    let t = &scene.target;
    Ok((
        CameraModel::from_axes(
            camera.position,
            camera.x_axis,
            camera.y_axis,
            [camera.fx, camera.fy, camera.cx, camera.cy],
        ),
        ColourTarget::new([t.rgba[0], t.rgba[1], t.rgba[2]], t.half_size as f32),
    ))
}

/// Time the perception encoder per frame (one core) against candle, and its accuracy on
/// an image set it was not trained on.
#[derive(Debug, clap::Args)]
pub struct EncoderBenchArgs {
    #[arg(long, default_value = "models/encoder.safetensors")]
    encoder: PathBuf,
    /// Images from `vocam datagen images` with another seed than the training set's.
    #[arg(long, default_value = "runs/bench-images.safetensors")]
    images: PathBuf,
    /// Frames to time (the image set is cycled).
    #[arg(long, default_value_t = 5000)]
    frames: usize,
    /// Also write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

impl EncoderBenchArgs {
    pub fn run(self) -> anyhow::Result<()> {
        realtime::cli::warn_if_debug_build();
        anyhow::ensure!(self.frames > 0, "--frames must be at least 1");
        let encoder = Encoder::load(&self.encoder)?;
        let set = ImageSet::load(&self.images).with_context(|| {
            format!(
                "(make it with: vocam datagen images --count 2000 --seed 2 --out {})",
                self.images.display()
            )
        })?;
        anyhow::ensure!(
            set.meta.width == encoder.meta.width && set.meta.height == encoder.meta.height,
            "images {} are {}x{}, the encoder {} takes {}x{}",
            self.images.display(),
            set.meta.width,
            set.meta.height,
            self.encoder.display(),
            encoder.meta.width,
            encoder.meta.height
        );
        if let Some(cpu) = core_affinity::get_core_ids().and_then(|ids| ids.into_iter().last()) {
            core_affinity::set_for_current(cpu);
        }
        let (rows, [unoccluded, partly_hidden], worst) =
            bench_encoder(&encoder, &set, self.frames)?;
        let (camera, target) = colour_baseline_of(&set, &self.images)?;
        let ([colour_unoccluded, colour_partly_hidden], colour_not_found) =
            bench_colour_baseline(&set, &camera, target);
        let report = EncoderBenchReport {
            encoder: self.encoder.clone(),
            images: self.images.clone(),
            rows,
            unoccluded,
            partly_hidden,
            max_difference_to_candle: worst,
            colour_unoccluded,
            colour_partly_hidden,
            colour_not_found,
        };
        println!("{}", to_markdown(&report));
        if let Some(path) = &self.json {
            realtime::report::write_json(path, &report)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        Ok(())
    }
}
