//! `vocam bench conv`: the encoder's training layers (convolution, bias, ReLU), candle's
//! against vocam's custom ops on gemm (`learning::conv_op`), forward and backward, layer by
//! layer at each image size asked, in interleaved rounds in one run; then, on an image set,
//! one training epoch of the whole encoder with each, as images per second and the wall time
//! that makes for an epoch of 150,000 images.
//!
//! Work is counted as 2 x batch x out x in x 9 x H x W per convolution; the backward pass
//! as twice that (input and weight gradients), but once for the first layer, whose input
//! (the image) needs no gradient (candle computes it anyway: its time counts).

use std::path::PathBuf;

use anyhow::Context;
use candle_core::{Device, Tensor, Var};
use indicatif::{ProgressBar, ProgressStyle};
use learning::conv_op::conv_layer;
use learning::encoder_train::{
    CHANNELS, ConvBackend, EncoderTrainConfig, POOL_AFTER, train_encoder,
};
use learning::image_set::ImageSet;
use perception::encoder::INPUT_CHANNELS;
use realtime::clock::monotonic_ns;
use serde::Serialize;

/// A layer's (in channels, out channels, height, width).
type LayerShape = (usize, usize, usize, usize);

/// One layer's times (median over the rounds) and rates.
#[derive(Debug, Clone, Serialize)]
pub struct ConvLayerRow {
    pub image: usize,
    pub layer: usize,
    pub in_channels: usize,
    pub out_channels: usize,
    pub height: usize,
    pub width: usize,
    pub forward_gflop: f64,
    pub backward_gflop: f64,
    pub candle_forward_ms: f64,
    pub candle_backward_ms: f64,
    pub ours_forward_ms: f64,
    pub ours_backward_ms: f64,
}

/// One epoch of the whole encoder's training per convolution.
#[derive(Debug, Clone, Serialize)]
pub struct EpochRow {
    pub conv: String,
    pub train_images: usize,
    pub train_seconds: f64,
    pub images_per_second: f64,
    /// The wall time of one epoch of 150,000 such images at that rate.
    pub minutes_per_150k: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct ConvBenchReport {
    pub batch: usize,
    pub rounds: usize,
    pub threads: usize,
    pub layers: Vec<ConvLayerRow>,
    pub epochs: Vec<EpochRow>,
    pub images: Option<PathBuf>,
}

fn random(shape: &[usize], seed: u64) -> candle_core::Result<Tensor> {
    let n: usize = shape.iter().product();
    let mut state = seed;
    let v: Vec<f32> = (0..n)
        .map(|_| {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// candle's layer: conv2d, bias, ReLU.
fn candle_layer(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    x.conv2d(w, 1, 1, 1, 1)?
        .broadcast_add(&b.reshape((1, (), 1, 1))?)?
        .relu()
}

/// Times one layer (convolution, bias, ReLU): forward, then backward of `sum(y * r)`,
/// candle's and ours alternating. The backward of `sum(v * r)` for a variable `v` of the
/// output's shape is timed in the same round and subtracted from both: it is the test
/// loss's own cost, not the layer's.
fn bench_layer(
    image: usize,
    layer: usize,
    (c, o, h, w): LayerShape,
    batch: usize,
    rounds: usize,
) -> anyhow::Result<ConvLayerRow> {
    let x_value = random(&[batch, c, h, w], 1 + layer as u64)?;
    // The first layer's input is the image, a constant; later ones are activations.
    let x_var = Var::from_tensor(&x_value)?;
    let x: &Tensor = if layer == 0 { &x_value } else { &x_var };
    let weight = Var::from_tensor(&random(&[o, c, 3, 3], 100 + layer as u64)?)?;
    let bias = Var::from_tensor(&random(&[o], 300 + layer as u64)?)?;
    let r = random(&[batch, o, h, w], 200 + layer as u64)?;
    let v = Var::from_tensor(&random(&[batch, o, h, w], 400 + layer as u64)?)?;
    let (mut cf, mut cb, mut of, mut ob) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let ms = |t0: u64, t1: u64| (t1 - t0) as f64 / 1e6;
    for _ in 0..rounds + 1 {
        let t0 = monotonic_ns();
        let y = candle_layer(x, &weight, &bias)?;
        let t1 = monotonic_ns();
        let loss = (&y * &r)?.sum_all()?;
        let t2 = monotonic_ns();
        std::hint::black_box(loss.backward()?);
        let t3 = monotonic_ns();
        let y = conv_layer(x, &weight, &bias, true)?;
        let t4 = monotonic_ns();
        let loss = (&y * &r)?.sum_all()?;
        let t5 = monotonic_ns();
        std::hint::black_box(loss.backward()?);
        let t6 = monotonic_ns();
        let loss = (v.as_tensor() * &r)?.sum_all()?;
        let t7 = monotonic_ns();
        std::hint::black_box(loss.backward()?);
        let t8 = monotonic_ns();
        let overhead = ms(t7, t8);
        cf.push(ms(t0, t1));
        cb.push(ms(t2, t3) - overhead);
        of.push(ms(t3, t4));
        ob.push(ms(t5, t6) - overhead);
    }
    // The first round warms caches and the thread pool.
    for v in [&mut cf, &mut cb, &mut of, &mut ob] {
        v.remove(0);
    }
    let forward_gflop = 2.0 * (batch * o * c * 9 * h * w) as f64 / 1e9;
    let backward_gflop = if layer == 0 {
        forward_gflop
    } else {
        2.0 * forward_gflop
    };
    Ok(ConvLayerRow {
        image,
        layer,
        in_channels: c,
        out_channels: o,
        height: h,
        width: w,
        forward_gflop,
        backward_gflop,
        candle_forward_ms: median(cf),
        candle_backward_ms: median(cb),
        ours_forward_ms: median(of),
        ours_backward_ms: median(ob),
    })
}

/// The default encoder's convolutions on `image` x `image` frames: (in, out, H, W).
fn layer_shapes(image: usize) -> Vec<LayerShape> {
    let (mut c, mut s) = (INPUT_CHANNELS, image);
    CHANNELS
        .iter()
        .enumerate()
        .map(|(i, &o)| {
            let shape = (c, o, s, s);
            c = o;
            if POOL_AFTER.contains(&i) {
                s /= 2;
            }
            shape
        })
        .collect()
}

pub fn to_markdown(report: &ConvBenchReport) -> String {
    let rate = |gflop: f64, ms: f64| gflop / (ms / 1e3);
    let mut out = format!(
        "Batch {}, median of {} rounds, {} threads; a layer is convolution, bias and ReLU.\n\n\
         | image | layer | in -> out | H x W | candle fwd ms | ours fwd ms | candle fwd GFLOP/s | ours fwd GFLOP/s | candle bwd ms | ours bwd ms | candle bwd GFLOP/s | ours bwd GFLOP/s |\n\
         |---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        report.batch, report.rounds, report.threads
    );
    let mut by_image: Vec<(usize, [f64; 6])> = Vec::new();
    for r in &report.layers {
        out += &format!(
            "| {} | {} | {} -> {} | {}x{} | {:.2} | {:.2} | {:.1} | {:.1} | {:.2} | {:.2} | {:.1} | {:.1} |\n",
            r.image,
            r.layer,
            r.in_channels,
            r.out_channels,
            r.height,
            r.width,
            r.candle_forward_ms,
            r.ours_forward_ms,
            rate(r.forward_gflop, r.candle_forward_ms),
            rate(r.forward_gflop, r.ours_forward_ms),
            r.candle_backward_ms,
            r.ours_backward_ms,
            rate(r.backward_gflop, r.candle_backward_ms),
            rate(r.backward_gflop, r.ours_backward_ms),
        );
        let sums = [
            r.forward_gflop,
            r.backward_gflop,
            r.candle_forward_ms,
            r.ours_forward_ms,
            r.candle_backward_ms,
            r.ours_backward_ms,
        ];
        match by_image.iter_mut().find(|(i, _)| *i == r.image) {
            Some((_, acc)) => acc.iter_mut().zip(sums).for_each(|(a, s)| *a += s),
            None => by_image.push((r.image, sums)),
        }
    }
    out += "\n| image | all layers | candle GFLOP/s | ours GFLOP/s | ours / candle |\n|---:|---|---:|---:|---:|\n";
    for (image, [fg, bg, cf, of, cb, ob]) in by_image {
        for (what, gflop, c, o) in [
            ("forward", fg, cf, of),
            ("backward", bg, cb, ob),
            ("forward + backward", fg + bg, cf + cb, of + ob),
        ] {
            out += &format!(
                "| {image} | {what} | {:.1} | {:.1} | {:.1}x |\n",
                rate(gflop, c),
                rate(gflop, o),
                c / o
            );
        }
    }
    if !report.epochs.is_empty() {
        out += "\n| one training epoch, convolution by | train images | seconds | images/s | minutes per 150,000 images |\n|---|---:|---:|---:|---:|\n";
        for e in &report.epochs {
            out += &format!(
                "| {} | {} | {:.1} | {:.1} | {:.1} |\n",
                e.conv, e.train_images, e.train_seconds, e.images_per_second, e.minutes_per_150k
            );
        }
    }
    out
}

/// Time the encoder's training layers: candle's against vocam's custom ops on gemm,
/// forward and backward, and a training epoch with each.
#[derive(Debug, clap::Args)]
pub struct ConvBenchArgs {
    /// Image sizes (square) whose layers to time.
    #[arg(long, value_delimiter = ',', default_value = "64,128")]
    sizes: Vec<usize>,
    #[arg(long, default_value_t = 64)]
    batch: usize,
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// Also train one epoch on these images with each convolution (none: layers only).
    #[arg(long)]
    images: Option<PathBuf>,
    /// Also write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

impl ConvBenchArgs {
    pub fn run(self) -> anyhow::Result<()> {
        realtime::cli::warn_if_debug_build();
        anyhow::ensure!(self.rounds > 0, "--rounds must be at least 1");
        anyhow::ensure!(self.batch > 0, "--batch must be at least 1");
        for &s in &self.sizes {
            anyhow::ensure!(
                s >= 8 && s % 4 == 0,
                "--sizes {s}: an image side must be a multiple of 4, at least 8"
            );
        }
        let set = self
            .images
            .as_deref()
            .map(|p| {
                ImageSet::load(p).with_context(|| {
                    format!(
                        "(make it with: vocam datagen images --count 2000 --seed 2 --out {})",
                        p.display()
                    )
                })
            })
            .transpose()?;
        let shapes: Vec<(usize, usize, LayerShape)> = self
            .sizes
            .iter()
            .flat_map(|&s| {
                layer_shapes(s)
                    .into_iter()
                    .enumerate()
                    .map(move |(i, shape)| (s, i, shape))
            })
            .collect();
        let bar = ProgressBar::new(shapes.len() as u64 + 2 * set.is_some() as u64);
        bar.set_style(
            ProgressStyle::with_template("conv [{bar:30}] {pos}/{len} {msg} ETA {eta}")
                .expect("constant template")
                .progress_chars("=> "),
        );
        let mut layers = Vec::new();
        for (image, layer, shape) in shapes {
            bar.set_message(format!("{image}x{image} layer {layer}"));
            layers.push(bench_layer(image, layer, shape, self.batch, self.rounds)?);
            bar.inc(1);
        }
        let mut epochs = Vec::new();
        if let (Some(set), Some(path)) = (&set, &self.images) {
            for (name, conv) in [
                ("candle conv2d", ConvBackend::Candle),
                ("vocam's layers on gemm (custom ops)", ConvBackend::Gemm),
            ] {
                bar.set_message(format!("epoch, {name}"));
                let cfg = EncoderTrainConfig {
                    epochs: 1,
                    batch_size: self.batch,
                    conv,
                    ..Default::default()
                };
                let mut seconds = f64::NAN;
                let mut images = 0;
                train_encoder(set, &cfg, path, |e| {
                    seconds = e.train_seconds;
                    images = e.train_images;
                })?;
                epochs.push(EpochRow {
                    conv: name.into(),
                    train_images: images,
                    train_seconds: seconds,
                    images_per_second: images as f64 / seconds,
                    minutes_per_150k: 150_000.0 / (images as f64 / seconds) / 60.0,
                });
                bar.inc(1);
            }
        }
        bar.finish_and_clear();
        let report = ConvBenchReport {
            batch: self.batch,
            rounds: self.rounds,
            threads: rayon::current_num_threads(),
            layers,
            epochs,
            images: self.images.clone(),
        };
        println!("{}", to_markdown(&report));
        if let Some(path) = &self.json {
            realtime::report::write_json(path, &report)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        Ok(())
    }
}
