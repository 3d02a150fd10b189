//! `vocam train encoder`: the perception encoder (`perception::encoder`) trained with candle
//! on an image set from `vocam datagen images` to regress the target cube's position (and
//! whether it is visible) from the 4-channel RGB-D image; then exported to the encoder file
//! the perception process runs, and checked against candle's forward pass on the
//! validation images.
//!
//! Loss: mean squared error of the normalised position over the images where the cube is at
//! least [`POSITION_MIN_VISIBLE`] visible, plus the binary cross-entropy of the visibility
//! logit against "at least [`VISIBLE_LABEL`] visible".

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Linear, Optimizer, VarBuilder, VarMap};
use perception::encoder::{
    ENCODER_FORMAT, Encoder, EncoderData, EncoderMeta, HEAD_OUTPUTS, INPUT_CHANNELS,
    KEYPOINT_DEPTH_EPS, Layer, Readout, cell_centre, depth_cells, encode, frame_input,
};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use serde::Serialize;

use crate::conv_op;
use crate::image_set::ImageSet;

/// The cube counts as visible (label 1) when at least this share of it is in view.
pub const VISIBLE_LABEL: f32 = 0.3;
/// The position loss and the figures cover images with at least this much cube in view.
pub const POSITION_MIN_VISIBLE: f32 = 0.1;

/// The default architecture: the paper's first six 3x3 convolutions (64, 64, 128, 128,
/// 256, 256 channels, pooling after the 2nd and 4th) at an eighth of the widths, on 64x64
/// images, read out as keypoints on the 16x16 map: 6 x 32 = 192 values. Pooling on to the
/// paper's 2x2 map, flattened (`--readout flatten` with the paper's nine layers,
/// [`PAPER_CHANNELS`]), loses where the cube is: 13.7 cm mean error after 10 epochs
/// (MODELS.md).
pub const CHANNELS: [usize; 6] = [8, 8, 16, 16, 32, 32];
pub const POOL_AFTER: [usize; 2] = [1, 3];
pub const HIDDEN: usize = 256;
/// Weight of the keypoint channel's cross-entropy against the cube's cell, beside the
/// position and visibility losses.
pub const KEYPOINT_LOSS_WEIGHT: f64 = 0.2;
/// The keypoint softmax's starting inverse temperature (learnt from there).
pub const KEYPOINT_INITIAL_SCALE: f64 = 1.0;
/// All nine of the paper's convolutions at an eighth of the widths, pooled to 2x2.
pub const PAPER_CHANNELS: [usize; 9] = [8, 8, 16, 16, 32, 32, 32, 64, 64];
pub const PAPER_POOL_AFTER: [usize; 5] = [1, 3, 4, 5, 6];

/// How training runs the convolution layers (convolution, bias, ReLU, pooling): the same
/// functions either way, gradients included (`tests/conv_op.rs`); `vocam bench conv`
/// measures both.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum ConvBackend {
    /// Fused custom ops on gemm with their own backward passes ([`crate::conv_op`]).
    #[default]
    Gemm,
    /// candle's conv2d, ReLU and max_pool2d (the conv2d's backward through
    /// conv_transpose2d): the reference.
    Candle,
}

#[derive(Debug, Clone)]
pub struct EncoderTrainConfig {
    pub epochs: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub validation_fraction: f64,
    pub seed: u64,
    pub channels: Vec<usize>,
    pub pool_after: Vec<usize>,
    pub hidden: usize,
    pub readout: Readout,
    /// The keypoint softmax's starting inverse temperature.
    pub keypoint_initial_scale: f64,
    /// Fold the frame into blocks of this side before the first convolution
    /// ([`EncoderMeta::input_block`]; 1: none).
    pub input_block: usize,
    /// An encoder to go on training (its architecture and normalisation replace these). If
    /// its frames are a whole factor smaller than the set's, it is folded into blocks of
    /// that factor ([`Encoder::folded_for_larger_frames`]).
    pub init: Option<Encoder>,
    pub conv: ConvBackend,
}

impl Default for EncoderTrainConfig {
    fn default() -> Self {
        Self {
            epochs: 30,
            batch_size: 64,
            learning_rate: 1e-3,
            validation_fraction: 0.1,
            seed: 1,
            channels: CHANNELS.to_vec(),
            pool_after: POOL_AFTER.to_vec(),
            hidden: HIDDEN,
            readout: Readout::Keypoints,
            keypoint_initial_scale: KEYPOINT_INITIAL_SCALE,
            input_block: 1,
            init: None,
            conv: ConvBackend::default(),
        }
    }
}

/// The network as candle trains it.
struct EncoderNet {
    convs: Vec<Conv2d>,
    conv_backend: ConvBackend,
    /// Per convolution: followed by a ReLU ([`EncoderMeta::relu_after`]).
    relu_after: Vec<bool>,
    pool_after: Vec<usize>,
    readout: Readout,
    /// Keypoint readout: a learnt scale per channel (its log, [C]) on the last
    /// convolution's output: the softmax's inverse temperature. ReLU and max pooling
    /// commute with a positive scale, so the export folds it into that convolution.
    keypoint_log_scale: Tensor,
    /// Keypoint readout: the cells' centres u and v, [1, 1, cells] each.
    cell_u: Tensor,
    cell_v: Tensor,
    fc1: Linear,
    fc2: Linear,
}

/// One batch: inputs, depth cells and labels.
struct Batch {
    x: Tensor,
    cells: DepthCells,
    /// Normalised cube position [B, 3], where it counts [B, 1], visibility label [B].
    y: Tensor,
    mask: Tensor,
    visible: Tensor,
    /// Keypoint readout: the cube's cell [B, 1] (u32) and whether it has one [B, 1].
    cube_cell: Tensor,
    cube_seen: Tensor,
}

/// A pinhole camera as `plant_sim::camera::RgbdCamera` renders (x right, y up, looking
/// along -z; pixel (u, v) covers [u, u+1) x [v, v+1), v down), stored in an image set's
/// metadata by `vocam datagen images`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct PinholeCamera {
    pub position: [f64; 3],
    pub x_axis: [f64; 3],
    pub y_axis: [f64; 3],
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl PinholeCamera {
    /// Where world point `p` falls in the image (continuous pixel coordinates), if in
    /// front of the camera.
    pub fn pixel(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        let r: [f64; 3] = std::array::from_fn(|k| p[k] - self.position[k]);
        let dot = |a: &[f64; 3]| a[0] * r[0] + a[1] * r[1] + a[2] * r[2];
        let (x, y) = (dot(&self.x_axis), dot(&self.y_axis));
        let z_axis = [
            self.x_axis[1] * self.y_axis[2] - self.x_axis[2] * self.y_axis[1],
            self.x_axis[2] * self.y_axis[0] - self.x_axis[0] * self.y_axis[2],
            self.x_axis[0] * self.y_axis[1] - self.x_axis[1] * self.y_axis[0],
        ];
        let depth = -dot(&z_axis);
        (depth > 1e-6).then(|| [self.cx + self.fx * x / depth, self.cy - self.fy * y / depth])
    }
}

/// The depth cells ([`depth_cells`]) of a batch: nearest valid depth and whether there
/// is one, [B, cells].
struct DepthCells {
    nearest: Tensor,
    has: Tensor,
}

impl DepthCells {
    /// Of the depth images `depths`, in order.
    fn of(meta: &EncoderMeta, depths: &[&[f32]]) -> candle_core::Result<Self> {
        let (_, h, w) = meta.conv_shapes();
        let (cells, n) = (h * w, depths.len());
        let (mut nearest, mut has) = (vec![0.0; n * cells], vec![0.0; n * cells]);
        for (k, depth) in depths.iter().enumerate() {
            let span = k * cells..(k + 1) * cells;
            depth_cells(meta, depth, &mut nearest[span.clone()], &mut has[span]);
        }
        Ok(Self {
            nearest: Tensor::from_vec(nearest, (n, cells), &Device::Cpu)?,
            has: Tensor::from_vec(has, (n, cells), &Device::Cpu)?,
        })
    }
}

impl EncoderNet {
    fn new(
        vb: VarBuilder,
        meta: &EncoderMeta,
        initial_scale: f64,
        conv_backend: ConvBackend,
    ) -> candle_core::Result<Self> {
        let config = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let mut convs = Vec::new();
        let mut inputs = meta.input_shape().0;
        for (i, &out) in meta.channels.iter().enumerate() {
            convs.push(candle_nn::conv2d(
                inputs,
                out,
                3,
                config,
                vb.pp(format!("conv{i}")),
            )?);
            inputs = out;
        }
        let (_, h, w) = meta.conv_shapes();
        let (u, v): (Vec<f32>, Vec<f32>) = (0..h * w).map(|c| cell_centre(h, w, c)).unzip();
        let device = vb.device().clone();
        let keypoint_log_scale = vb.get_with_hints(
            inputs,
            "keypoint_log_scale",
            candle_nn::Init::Const(initial_scale.ln()),
        )?;
        Ok(Self {
            relu_after: (0..convs.len()).map(|i| meta.relu_after(i)).collect(),
            convs,
            conv_backend,
            pool_after: meta.pool_after.clone(),
            readout: meta.readout,
            keypoint_log_scale,
            cell_u: Tensor::from_vec(u, (1, 1, h * w), &device)?,
            cell_v: Tensor::from_vec(v, (1, 1, h * w), &device)?,
            fc1: candle_nn::linear(meta.embedding_len(), meta.hidden, vb.pp("fc1"))?,
            fc2: candle_nn::linear(meta.hidden, HEAD_OUTPUTS, vb.pp("fc2"))?,
        })
    }

    /// (embedding [B, E], head [B, 4], keypoint logits [B, C, cells] if keypoints) of `x`
    /// [B, 4, H, W] with its depth cells.
    fn forward(
        &self,
        x: &Tensor,
        cells: &DepthCells,
    ) -> candle_core::Result<(Tensor, Tensor, Option<Tensor>)> {
        let mut h = x.clone();
        for (i, conv) in self.convs.iter().enumerate() {
            let pool = self.pool_after.contains(&i);
            match self.conv_backend {
                ConvBackend::Candle => {
                    h = conv.forward(&h)?;
                    if self.relu_after[i] {
                        h = h.relu()?;
                    }
                    if pool {
                        h = h.max_pool2d(2)?;
                    }
                }
                ConvBackend::Gemm => {
                    let bias = conv.bias().ok_or_else(|| {
                        candle_core::Error::Msg("convolution without bias".into())
                    })?;
                    h = conv_op::conv_layer(&h, conv.weight(), bias, self.relu_after[i])?;
                    if pool {
                        h = conv_op::max_pool2(&h)?;
                    }
                }
            }
        }
        let (embedding, logits) = match self.readout {
            Readout::Flatten => (h.flatten_from(1)?, None),
            Readout::Keypoints => {
                // perception::encoder's keypoints(), as tensors.
                let scale = self.keypoint_log_scale.exp()?.reshape((1, (), 1, 1))?;
                let map = h.broadcast_mul(&scale)?.flatten_from(2)?;
                let p = candle_nn::ops::softmax(&map, candle_core::D::Minus1)?;
                let expect = |t: &Tensor| p.broadcast_mul(t)?.sum(2);
                let (u, v) = (expect(&self.cell_u)?, expect(&self.cell_v)?);
                let s = expect(&cells.nearest.unsqueeze(1)?)?;
                let n = expect(&cells.has.unsqueeze(1)?)?;
                let d = (s / (n + KEYPOINT_DEPTH_EPS as f64)?)?;
                let (du, dv) = ((&d * &u)?, (&d * &v)?);
                let largest = map.max(2)?;
                (Tensor::cat(&[u, v, d, du, dv, largest], 1)?, Some(map))
            }
        };
        let head = self.fc2.forward(&self.fc1.forward(&embedding)?.relu()?)?;
        Ok((embedding, head, logits))
    }

    fn export(&self, meta: EncoderMeta) -> anyhow::Result<Encoder> {
        let layer = |w: &Tensor, b: Option<&Tensor>| -> anyhow::Result<Layer> {
            Ok(Layer {
                weight: w.flatten_all()?.to_vec1::<f32>()?,
                bias: b.context("layer without bias")?.to_vec1::<f32>()?,
            })
        };
        let mut convs = self
            .convs
            .iter()
            .map(|c| layer(c.weight(), c.bias()))
            .collect::<anyhow::Result<Vec<_>>>()?;
        if self.readout == Readout::Keypoints
            && let Some(last) = convs.last_mut()
        {
            let scale = self.keypoint_log_scale.exp()?.to_vec1::<f32>()?;
            let per_row = last.weight.len() / scale.len();
            for (c, s) in scale.iter().enumerate() {
                last.weight[c * per_row..(c + 1) * per_row]
                    .iter_mut()
                    .for_each(|w| *w *= s);
                last.bias[c] *= s;
            }
        }
        let fc1 = layer(self.fc1.weight(), self.fc1.bias())?;
        let fc2 = layer(self.fc2.weight(), self.fc2.bias())?;
        Encoder::from_parts(meta, convs, fc1, fc2).map_err(|e| anyhow::anyhow!(e))
    }
}

/// An exported [`Encoder`] run by candle again: the reference `vocam bench encoder`
/// measures the perception kernels against (one image per call, as perception runs).
pub struct CandleEncoder {
    net: EncoderNet,
    meta: EncoderMeta,
    input: Vec<f32>,
}

impl CandleEncoder {
    pub fn from_encoder(encoder: &Encoder) -> anyhow::Result<Self> {
        let meta = &encoder.meta;
        let device = Device::Cpu;
        let (shapes, _, _) = meta.conv_shapes();
        let mut tensors = std::collections::HashMap::new();
        for (i, (layer, shape)) in encoder.convs.iter().zip(&shapes).enumerate() {
            let dims = (shape.out_channels, shape.in_channels, 3, 3);
            tensors.insert(
                format!("conv{i}.weight"),
                Tensor::from_slice(&layer.weight, dims, &device)?,
            );
            tensors.insert(
                format!("conv{i}.bias"),
                Tensor::from_slice(&layer.bias, shape.out_channels, &device)?,
            );
        }
        for (name, layer, inputs) in [
            ("fc1", &encoder.fc1, meta.embedding_len()),
            ("fc2", &encoder.fc2, meta.hidden),
        ] {
            let outputs = layer.bias.len();
            tensors.insert(
                format!("{name}.weight"),
                Tensor::from_slice(&layer.weight, (outputs, inputs), &device)?,
            );
            tensors.insert(
                format!("{name}.bias"),
                Tensor::from_slice(&layer.bias, outputs, &device)?,
            );
        }
        // The export folded the keypoint scale into the last convolution.
        let last = meta.channels.last().copied().unwrap_or(0);
        tensors.insert(
            "keypoint_log_scale".into(),
            Tensor::zeros(last, DType::F32, &device)?,
        );
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &device);
        Ok(Self {
            // candle's own convolution: this is the reference the kernels are measured by.
            net: EncoderNet::new(vb, meta, 1.0, ConvBackend::Candle)?,
            meta: meta.clone(),
            input: vec![0.0; INPUT_CHANNELS * meta.width * meta.height],
        })
    }

    /// The head's outputs (normalised position, visibility logit) for one frame.
    pub fn forward(&mut self, rgb: &[u8], depth_m: &[f32]) -> anyhow::Result<Vec<f32>> {
        frame_input(&self.meta, rgb, depth_m, &mut self.input);
        let x =
            Tensor::from_slice(&self.input, self.meta.input_shape(), &Device::Cpu)?.unsqueeze(0)?;
        let cells = DepthCells::of(&self.meta, &[depth_m])?;
        let (_, head, _) = self.net.forward(&x, &cells)?;
        Ok(head.flatten_all()?.to_vec1::<f32>()?)
    }
}

/// The nominal camera an image set was rendered with (`vocam datagen images` records it;
/// sets made before keypoints have none).
pub fn camera_of(set: &ImageSet) -> Option<PinholeCamera> {
    set.meta
        .generation
        .get("camera")
        .cloned()
        .and_then(|c| serde_json::from_value(c).ok())
}

/// How far (cm) an estimate of the cube's centre is from the image set's label.
pub fn position_error_cm(estimate: &[f64; 3], truth: &[f32; 3]) -> f64 {
    100.0
        * estimate
            .iter()
            .zip(truth)
            .map(|(e, t)| (e - *t as f64).powi(2))
            .sum::<f64>()
            .sqrt()
}

/// Position errors (cm) of a group of images (training's validation images, the bench's).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ErrorFigures {
    pub images: usize,
    pub mean_cm: f64,
    pub p50_cm: f64,
    pub p95_cm: f64,
    pub max_cm: f64,
}

impl ErrorFigures {
    /// The figures of `errors` (cm): percentiles by nearest rank, NaN for none.
    pub fn of(mut errors: Vec<f64>) -> Self {
        errors.sort_by(f64::total_cmp);
        let at = |p: f64| {
            if errors.is_empty() {
                f64::NAN
            } else {
                errors[((p * errors.len() as f64).ceil() as usize).clamp(1, errors.len()) - 1]
            }
        };
        Self {
            images: errors.len(),
            mean_cm: errors.iter().sum::<f64>() / errors.len().max(1) as f64,
            p50_cm: at(0.5),
            p95_cm: at(0.95),
            max_cm: errors.last().copied().unwrap_or(f64::NAN),
        }
    }
}

/// What training measured on the validation images, with the exported encoder.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EncoderFigures {
    /// The cube fully in view (at least 90% visible).
    pub unoccluded: ErrorFigures,
    /// The arm or a distractor hides part of it (10-90% visible).
    pub partly_hidden: ErrorFigures,
    /// Share of validation images whose visibility (>= VISIBLE_LABEL) is judged right.
    pub visibility_accuracy: f64,
    /// Largest difference between the exported encoder's head and candle's (normalised).
    pub export_error: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpochReport {
    pub epoch: usize,
    pub train_loss: f64,
    pub validation_loss: f64,
    /// Since training began.
    pub seconds: f64,
    /// This epoch's training pass alone (forward, backward and step over its images).
    pub train_seconds: f64,
    pub train_images: usize,
}

/// Builds the normalised inputs of `rows` through the encoder's own preprocessing:
/// [n, 4, H, W], or [n, 4 b^2, H / b, W / b] folded into blocks ([`frame_input`]).
fn inputs_of(set: &ImageSet, meta: &EncoderMeta, rows: &[usize]) -> Vec<f32> {
    let per = INPUT_CHANNELS * set.pixels();
    let mut v = vec![0.0; rows.len() * per];
    for (k, &r) in rows.iter().enumerate() {
        let (rgb, depth) = set.image(r);
        frame_input(meta, rgb, depth, &mut v[k * per..(k + 1) * per]);
    }
    v
}

/// Per-channel mean and standard deviation of the raw inputs (0-1 colour, depth in m)
/// over `rows`.
fn input_statistics(set: &ImageSet, rows: &[usize]) -> ([f32; 4], [f32; 4]) {
    let (mut sum, mut sq, mut n) = ([0f64; 4], [0f64; 4], 0f64);
    for &r in rows {
        let (rgb, depth) = set.image(r);
        for p in 0..set.pixels() {
            let x = [
                rgb[3 * p] as f64 / 255.0,
                rgb[3 * p + 1] as f64 / 255.0,
                rgb[3 * p + 2] as f64 / 255.0,
                depth[p] as f64,
            ];
            for c in 0..4 {
                sum[c] += x[c];
                sq[c] += x[c] * x[c];
            }
            n += 1.0;
        }
    }
    let mean = std::array::from_fn(|c| (sum[c] / n) as f32);
    let std = std::array::from_fn(|c| ((sq[c] / n - (sum[c] / n).powi(2)).max(1e-8)).sqrt() as f32);
    (mean, std)
}

/// Trains an encoder on `set`; `on_epoch` is called after every epoch.
pub fn train_encoder(
    set: &ImageSet,
    cfg: &EncoderTrainConfig,
    source: &Path,
    mut on_epoch: impl FnMut(&EpochReport),
) -> anyhow::Result<(Encoder, EncoderFigures)> {
    let n = set.meta.count;
    anyhow::ensure!(
        n >= 10,
        "image set {}: {n} images, need at least 10",
        source.display()
    );
    let mut rng = StdRng::seed_from_u64(cfg.seed);
    let mut rows: Vec<usize> = (0..n).collect();
    rows.shuffle(&mut rng);
    let n_val = ((n as f64 * cfg.validation_fraction).round() as usize).clamp(1, n - 1);
    let (val_rows, train_rows) = rows.split_at(n_val);
    let (input_mean, input_std) = input_statistics(set, train_rows);
    let seen: Vec<[f32; 3]> = train_rows
        .iter()
        .filter(|&&r| set.visible_fraction[r] >= POSITION_MIN_VISIBLE)
        .map(|&r| set.cube_position[r])
        .collect();
    anyhow::ensure!(
        !seen.is_empty(),
        "image set {}: the cube is visible in no training image",
        source.display()
    );
    let position_mean: [f32; 3] =
        std::array::from_fn(|k| seen.iter().map(|p| p[k]).sum::<f32>() / seen.len() as f32);
    let position_std: [f32; 3] = std::array::from_fn(|k| {
        (seen
            .iter()
            .map(|p| (p[k] - position_mean[k]).powi(2))
            .sum::<f32>()
            / seen.len() as f32)
            .sqrt()
            .max(1e-3)
    });
    // An unfolded encoder of frames a whole factor smaller goes on at the set's frames,
    // folded into blocks of that factor (it starts computing what it did on the block
    // means).
    let init = match &cfg.init {
        Some(init) if init.meta.width != set.meta.width || init.meta.height != set.meta.height => {
            let block = set.meta.width / init.meta.width.max(1);
            anyhow::ensure!(
                init.meta.input_block == 1
                    && block > 1
                    && init.meta.width * block == set.meta.width
                    && init.meta.height * block == set.meta.height,
                "--init: an encoder of {}x{} images (input block {}), the set's are {}x{}: \
                 an unfolded encoder of the same frames or of frames a whole factor smaller is needed",
                init.meta.width,
                init.meta.height,
                init.meta.input_block,
                set.meta.width,
                set.meta.height
            );
            Some(
                init.folded_for_larger_frames(block)
                    .map_err(|e| anyhow::anyhow!("--init: {e}"))?,
            )
        }
        other => other.clone(),
    };
    let mut meta = match &init {
        Some(init) => EncoderMeta {
            training: serde_json::Value::Null,
            ..init.meta.clone()
        },
        None => {
            let b = cfg.input_block;
            anyhow::ensure!(
                (1..=4).contains(&b)
                    && set.meta.width.is_multiple_of(b)
                    && set.meta.height.is_multiple_of(b),
                "--input-block {b}: must be 1 to 4 and divide the set's {}x{} frames",
                set.meta.width,
                set.meta.height
            );
            EncoderMeta {
                format: ENCODER_FORMAT.into(),
                width: set.meta.width,
                height: set.meta.height,
                input_block: cfg.input_block,
                channels: cfg.channels.clone(),
                pool_after: cfg.pool_after.clone(),
                hidden: cfg.hidden,
                readout: cfg.readout,
                input_mean,
                input_std,
                position_mean,
                position_std,
                training: serde_json::Value::Null,
            }
        }
    };
    let (position_mean, position_std) = (meta.position_mean, meta.position_std);
    let device = Device::Cpu;
    // Keypoint readout: channel 0 is taught to fire at the cube (the cell its centre
    // projects to through the image set's nominal camera).
    let cube_cells: Option<Vec<Option<u32>>> = match meta.readout {
        Readout::Flatten => None,
        Readout::Keypoints => {
            let camera = camera_of(set).with_context(|| {
                    format!(
                        "image set {}: no camera in its metadata (made before keypoints; make it again with vocam datagen images)",
                        source.display()
                    )
                })?;
            let size = meta.cell_size();
            let (cells_h, cells_w) = meta.feature_map();
            Some(
                (0..n)
                    .map(|r| {
                        let p = set.cube_position[r].map(f64::from);
                        let [px, py] = camera.pixel(p)?;
                        let (x, y) = ((px / size as f64).floor(), (py / size as f64).floor());
                        let inside = (0.0..cells_w as f64).contains(&x)
                            && (0.0..cells_h as f64).contains(&y)
                            && set.visible_fraction[r] >= POSITION_MIN_VISIBLE;
                        inside.then(|| y as u32 * cells_w as u32 + x as u32)
                    })
                    .collect(),
            )
        }
    };
    let batch = |rows: &[usize]| -> candle_core::Result<Batch> {
        let (c, h, w) = meta.input_shape();
        let x = Tensor::from_vec(inputs_of(set, &meta, rows), (rows.len(), c, h, w), &device)?;
        let depths: Vec<&[f32]> = rows.iter().map(|&r| set.image(r).1).collect();
        let cells = DepthCells::of(&meta, &depths)?;
        let mut y = Vec::with_capacity(3 * rows.len());
        let (mut mask, mut visible) = (Vec::new(), Vec::new());
        for &r in rows {
            let f = set.visible_fraction[r];
            for k in 0..3 {
                y.push((set.cube_position[r][k] - position_mean[k]) / position_std[k]);
            }
            mask.push(if f >= POSITION_MIN_VISIBLE {
                1.0f32
            } else {
                0.0
            });
            visible.push(if f >= VISIBLE_LABEL { 1.0f32 } else { 0.0 });
        }
        let (mut cube_cell, mut cube_seen) = (Vec::new(), Vec::new());
        for &r in rows {
            let cell = cube_cells.as_ref().and_then(|c| c[r]);
            cube_cell.push(cell.unwrap_or(0));
            cube_seen.push(if cell.is_some() { 1.0f32 } else { 0.0 });
        }
        Ok(Batch {
            x,
            cells,
            y: Tensor::from_vec(y, (rows.len(), 3), &device)?,
            mask: Tensor::from_vec(mask, (rows.len(), 1), &device)?,
            visible: Tensor::from_vec(visible, rows.len(), &device)?,
            cube_cell: Tensor::from_vec(cube_cell, (rows.len(), 1), &device)?,
            cube_seen: Tensor::from_vec(cube_seen, (rows.len(), 1), &device)?,
        })
    };
    let loss_of =
        |head: &Tensor, logits: Option<&Tensor>, b: &Batch| -> candle_core::Result<Tensor> {
            let (y, mask, visible) = (&b.y, &b.mask, &b.visible);
            let position = head.narrow(1, 0, 3)?;
            let squared = (position - y)?.sqr()?.broadcast_mul(mask)?;
            let position_loss =
                (squared.sum_all()? / (mask.sum_all()?.to_scalar::<f32>()? as f64 * 3.0).max(1.0))?;
            let logit = head.narrow(1, 3, 1)?.squeeze(1)?;
            // Binary cross-entropy with logits, written stably: max(l, 0) - l y + log(1 + e^-|l|).
            let bce = ((logit.relu()? - (&logit * visible)?)?
                + (logit.abs()?.neg()?.exp()? + 1.0)?.log()?)?
            .mean_all()?;
            let loss = (position_loss + bce)?;
            match logits {
                // Cross-entropy of channel 0's softmax against the cube's cell.
                Some(logits) => {
                    let log_p =
                        candle_nn::ops::log_softmax(&logits.narrow(1, 0, 1)?.squeeze(1)?, 1)?;
                    let at_cube = log_p.gather(&b.cube_cell, 1)?.broadcast_mul(&b.cube_seen)?;
                    let seen = b.cube_seen.sum_all()?.to_scalar::<f32>()? as f64;
                    let ce = (at_cube.sum_all()?.neg()? / seen.max(1.0))?;
                    loss + (ce * KEYPOINT_LOSS_WEIGHT)?
                }
                None => Ok(loss),
            }
        };
    let mut varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
    let net = EncoderNet::new(vb, &meta, cfg.keypoint_initial_scale, cfg.conv)?;
    if let Some(init) = &init {
        // Its keypoint scale is folded into its last convolution: the scale starts at 1.
        let last = meta.channels.last().copied().unwrap_or(0);
        varmap.set_one(
            "keypoint_log_scale",
            Tensor::zeros(last, DType::F32, &device)?,
        )?;
        for (name, shape, layer) in init.tensors() {
            let rows = shape[0];
            varmap.set_one(
                format!("{name}.weight"),
                Tensor::from_slice(&layer.weight, shape, &device)?,
            )?;
            varmap.set_one(
                format!("{name}.bias"),
                Tensor::from_slice(&layer.bias, rows, &device)?,
            )?;
        }
    }
    let mut opt = crate::train::adam(varmap.all_vars(), cfg.learning_rate)?;
    let mut order = train_rows.to_vec();
    let started = std::time::Instant::now();
    let evaluate = |rows: &[usize]| -> candle_core::Result<(f64, Vec<Vec<f32>>)> {
        let (mut sum, mut heads) = (0.0, Vec::with_capacity(rows.len()));
        for chunk in rows.chunks(256) {
            let b = batch(chunk)?;
            let (_, head, logits) = net.forward(&b.x, &b.cells)?;
            sum += loss_of(&head, logits.as_ref(), &b)?.to_scalar::<f32>()? as f64
                * chunk.len() as f64;
            heads.extend(head.to_vec2::<f32>()?);
        }
        Ok((sum / rows.len() as f64, heads))
    };
    for epoch in 1..=cfg.epochs {
        // Cosine decay to 5% of the start.
        let progress = (epoch - 1) as f64 / (cfg.epochs.max(2) - 1) as f64;
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        opt.set_learning_rate(cfg.learning_rate * (0.05 + 0.95 * cosine));
        order.shuffle(&mut rng);
        let epoch_started = std::time::Instant::now();
        let (mut sum, mut batches) = (0.0, 0);
        for chunk in order.chunks(cfg.batch_size.max(1)) {
            let b = batch(chunk)?;
            let (_, head, logits) = net.forward(&b.x, &b.cells)?;
            let loss = loss_of(&head, logits.as_ref(), &b)?;
            opt.backward_step(&loss)?;
            sum += loss.to_scalar::<f32>()? as f64;
            batches += 1;
        }
        let train_seconds = epoch_started.elapsed().as_secs_f64();
        let (validation_loss, _) = evaluate(val_rows)?;
        on_epoch(&EpochReport {
            epoch,
            train_loss: sum / batches.max(1) as f64,
            validation_loss,
            seconds: started.elapsed().as_secs_f64(),
            train_seconds,
            train_images: order.len(),
        });
    }
    let (_, heads) = evaluate(val_rows)?;
    // Figures and the export check, through the exported encoder.
    meta.training = serde_json::json!({ "pending": true });
    let mut encoder = net.export(meta.clone())?;
    let mut data = EncoderData::new(&encoder);
    let (mut unoccluded, mut partly, mut right) = (Vec::new(), Vec::new(), 0usize);
    let mut export_error = 0.0f64;
    for (k, &r) in val_rows.iter().enumerate() {
        let (rgb, depth) = set.image(r);
        let decoded = encode(&encoder, &mut data, rgb, depth);
        for (i, trained) in heads[k].iter().enumerate().take(3) {
            let exported = (decoded.position[i] as f32 - position_mean[i]) / position_std[i];
            export_error = export_error.max((exported - trained).abs() as f64);
        }
        let f = set.visible_fraction[r];
        if (decoded.visible >= 0.5) == (f >= VISIBLE_LABEL) {
            right += 1;
        }
        let error_cm = position_error_cm(&decoded.position, &set.cube_position[r]);
        if f >= 0.9 {
            unoccluded.push(error_cm);
        } else if f >= POSITION_MIN_VISIBLE {
            partly.push(error_cm);
        }
    }
    let figures = EncoderFigures {
        unoccluded: ErrorFigures::of(unoccluded),
        partly_hidden: ErrorFigures::of(partly),
        visibility_accuracy: right as f64 / val_rows.len() as f64,
        export_error,
    };
    encoder.meta.training = serde_json::json!({
        "images": source,
        "image_set_seed": set.meta.seed,
        "train_images": train_rows.len(),
        "validation_images": n_val,
        "epochs": cfg.epochs,
        "batch_size": cfg.batch_size,
        "conv": format!("{:?}", cfg.conv),
        "learning_rate": cfg.learning_rate,
        "seed": cfg.seed,
        "init": cfg.init.as_ref().map(|e| e.meta.training.clone()),
        "init_folded_into_blocks": init
            .as_ref()
            .filter(|e| cfg.init.as_ref().is_some_and(|i| i.meta.width != e.meta.width))
            .map(|e| e.meta.input_block),
        "figures": figures,
    });
    Ok((encoder, figures))
}

/// Train the perception encoder on an image set from `vocam datagen images`.
#[derive(Debug, clap::Args)]
pub struct TrainEncoderArgs {
    #[arg(long, default_value = "runs/images.safetensors")]
    data: PathBuf,
    #[arg(long, default_value = "runs/encoder.safetensors")]
    out: PathBuf,
    #[arg(long, default_value_t = 30)]
    epochs: usize,
    #[arg(long, default_value_t = 64)]
    batch_size: usize,
    #[arg(long, default_value_t = 1e-3)]
    learning_rate: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// keypoints (default: six convolutions, a spatial softmax per channel on the 16x16
    /// map) or flatten (the paper's nine convolutions pooled to 2x2, flattened).
    #[arg(long, default_value = "keypoints")]
    readout: String,
    /// The keypoint softmax's starting inverse temperature.
    #[arg(long, default_value_t = KEYPOINT_INITIAL_SCALE)]
    keypoint_scale: f64,
    /// The convolutions' output channels, comma-separated (default: the readout's
    /// architecture, [`CHANNELS`] or [`PAPER_CHANNELS`]).
    #[arg(long, value_delimiter = ',')]
    channels: Option<Vec<usize>>,
    /// After which convolutions (0-based, comma-separated) a 2x2 max pooling halves the
    /// map (default: the readout's, [`POOL_AFTER`] or [`PAPER_POOL_AFTER`]); e.g. `0,1,3`
    /// for 128x128 frames read out on the same 16x16 map as 64x64 ones.
    #[arg(long, value_delimiter = ',')]
    pool_after: Option<Vec<usize>>,
    /// Fold each b x b block of pixels into channels before the first convolution
    /// (space to depth): `2` reads 128x128 frames at the first layer's cost at 64x64.
    #[arg(long, default_value_t = 1)]
    input_block: usize,
    /// Go on training this encoder (its architecture and normalisation; `--readout` and
    /// `--input-block` are then ignored). An encoder of frames a whole factor smaller than
    /// the set's is folded into blocks of that factor first.
    #[arg(long)]
    init: Option<PathBuf>,
    /// How training runs the convolution layers: gemm (fused custom ops with their own
    /// backward passes, fast) or candle (candle's conv2d, ReLU and pooling, the reference).
    #[arg(long, default_value = "gemm")]
    conv: String,
}

impl TrainEncoderArgs {
    pub fn run(self) -> anyhow::Result<()> {
        realtime::cli::warn_if_debug_build();
        let (readout, channels, pool_after) = match self.readout.as_str() {
            "keypoints" => (Readout::Keypoints, CHANNELS.to_vec(), POOL_AFTER.to_vec()),
            "flatten" => (
                Readout::Flatten,
                PAPER_CHANNELS.to_vec(),
                PAPER_POOL_AFTER.to_vec(),
            ),
            other => anyhow::bail!("--readout {other}: expected keypoints or flatten"),
        };
        let channels = self.channels.unwrap_or(channels);
        let pool_after = self.pool_after.unwrap_or(pool_after);
        if let Some(i) = pool_after.iter().find(|&&i| i >= channels.len()) {
            anyhow::bail!(
                "--pool-after {pool_after:?}: there is no convolution {i} to pool after ({} convolutions)",
                channels.len()
            );
        }
        let conv = match self.conv.as_str() {
            "gemm" => ConvBackend::Gemm,
            "candle" => ConvBackend::Candle,
            other => anyhow::bail!("--conv {other}: expected gemm or candle"),
        };
        let set = ImageSet::load(&self.data)?;
        let cfg = EncoderTrainConfig {
            conv,
            epochs: self.epochs,
            batch_size: self.batch_size,
            learning_rate: self.learning_rate,
            seed: self.seed,
            readout,
            channels,
            pool_after,
            keypoint_initial_scale: self.keypoint_scale,
            input_block: self.input_block,
            init: self.init.as_deref().map(Encoder::load).transpose()?,
            ..Default::default()
        };
        let bar = indicatif::ProgressBar::new(self.epochs as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("epoch {pos}/{len} [{bar:30}] {msg} ETA {eta}")
                .expect("constant template")
                .progress_chars("=> "),
        );
        let (encoder, figures) = train_encoder(&set, &cfg, &self.data, |e| {
            bar.set_message(format!(
                "train {:.4} validation {:.4}",
                e.train_loss, e.validation_loss
            ));
            bar.inc(1);
            // suspend + eprintln: the line reaches a log file too (a hidden bar's println
            // would drop it).
            bar.suspend(|| {
                eprintln!(
                    "epoch {}: train loss {:.4}, validation loss {:.4} ({:.0} s; {:.0} training images/s)",
                    e.epoch,
                    e.train_loss,
                    e.validation_loss,
                    e.seconds,
                    e.train_images as f64 / e.train_seconds
                )
            });
        })?;
        bar.finish_and_clear();
        encoder.save(&self.out)?;
        eprintln!(
            "vocam train encoder: {} -> {}\n  cube position error on validation images: unoccluded {:.2} cm mean, p50 {:.2}, p95 {:.2} ({} images); partly hidden {:.2} cm mean, p95 {:.2} ({} images)\n  visibility judged right in {:.1}%; exported encoder within {:.1e} of candle",
            self.data.display(),
            self.out.display(),
            figures.unoccluded.mean_cm,
            figures.unoccluded.p50_cm,
            figures.unoccluded.p95_cm,
            figures.unoccluded.images,
            figures.partly_hidden.mean_cm,
            figures.partly_hidden.p95_cm,
            figures.partly_hidden.images,
            100.0 * figures.visibility_accuracy,
            figures.export_error,
        );
        Ok(())
    }
}
