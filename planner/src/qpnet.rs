//! QPNet inference: the network that predicts the QP's cost (w, x_nom) from the state and
//! the goal, read from its model file. The reference's architecture: 17 -> 512 -> 1024 ->
//! 512 -> 238 (the committed reaching network is a student of a quarter of that, 256 ->
//! 512 -> 256: the layers are the model file's), each hidden layer Linear -> BatchNorm -> SiLU (trained with candle by the
//! `learning` crate, which hands its folded layers to [`QpNet::from_parts`]).
//!
//! Here the batch norms are already folded into their linear layers and the network runs
//! as plain f32 matrix-vector products into preallocated buffers ([`QpNet::predict`], no
//! allocation, no threads). Models are safetensors files with their normalisation
//! constants and a metadata header (task, QP dimensions and limits, schema version), and a
//! model made for another QP is refused at load with the field named. Format v2: the QP
//! with exact integration and knot limits (v1 models were trained on the semi-implicit
//! QP without joint limits and are refused).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tensor_file::{TensorFileError, TensorReader, TensorWriter};
use trajectory_qp::qp::{QpSpec, knot_limits_within};

use crate::goal::TaskKind;

pub const MODEL_FORMAT: &str = "vocam.qpnet/v2";
/// Version of the network's input and output layout (`[q, v, goal features]` in,
/// `[w, x_nom]` out), kept in the metadata's `schema_version` field. It was the message
/// schema's version until the two were told apart (message schema 2 changed camera frames
/// and embeddings, not what a QPNet reads).
pub const QPNET_IO_VERSION: &str = "1";
pub const HIDDEN: [usize; 3] = [512, 1024, 512];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelMeta {
    pub format: String,
    pub schema_version: String,
    pub task: String,
    /// The QP it was made for (its fields at the top level of the metadata).
    #[serde(flatten)]
    pub qp: QpSpec,
    pub input_width: usize,
    pub output_width: usize,
    pub hidden: Vec<usize>,
    pub epochs: usize,
    pub train_samples: usize,
    pub validation_samples: usize,
    /// L1 on the normalised targets, per entry.
    pub validation_l1: f64,
    /// Largest difference, on the normalised outputs of the validation set, between the
    /// folded inference network and the trained one in evaluation mode.
    pub fold_error: f64,
    pub seed: u64,
    /// What was done to the network after its training, in order (e.g. fine-tuning).
    #[serde(default)]
    pub refinements: Vec<String>,
    /// A vision network: the goal enters as the perception encoder's image embedding
    /// (`[q, v, embedding]`), not as goal features. None: a motion-capture network.
    #[serde(default)]
    pub embedding: Option<EmbeddingInput>,
}

/// The image embedding a vision network reads in place of the goal's features.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EmbeddingInput {
    /// Values of the embedding.
    pub width: usize,
    /// [`shm_schema::messages::content_hash`] of the encoder file that made the training
    /// embeddings: embeddings from another encoder mean nothing to this network.
    pub encoder_hash: u64,
}

impl ModelMeta {
    /// The network's input width for `joints` joints: the state and the goal's features, or
    /// the state and the embedding.
    pub fn expected_input_width(&self, kind: TaskKind, joints: usize) -> usize {
        match self.embedding {
            Some(e) => 2 * joints + e.width,
            None => kind.input_width(joints),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum QpNetError {
    #[error(transparent)]
    File(#[from] TensorFileError),
    #[error(
        "model {path}: {field} is {found} in the model, {expected} here: it was trained for another QP; retrain it"
    )]
    Mismatch {
        path: PathBuf,
        field: &'static str,
        found: String,
        expected: String,
    },
}

/// What a QPNet file is called in errors.
const WHAT: &str = "model";

/// A dense layer `y = W x + b` (row-major W, rows = outputs).
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub rows: usize,
    pub cols: usize,
}

/// Per-entry normalisation of the network's inputs and outputs: `(x - mean) / std`.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalisation {
    pub input_mean: Vec<f32>,
    pub input_std: Vec<f32>,
    pub target_mean: Vec<f32>,
    pub target_std: Vec<f32>,
}

/// The inference network (batch norms folded) with its normalisation and buffers.
#[derive(Debug, Clone)]
pub struct QpNet {
    pub meta: ModelMeta,
    layers: Vec<Dense>,
    input_mean: Vec<f32>,
    input_std: Vec<f32>,
    target_mean: Vec<f32>,
    target_std: Vec<f32>,
    buffers: [Vec<f32>; 2],
    /// The layers run in the kernel compiled for AVX2 (chosen at load where the CPU has
    /// it): the same operations in the same order as the baseline x86-64 one, 8 lanes wide
    /// instead of 4, so both give the same bits (no fused multiply-add is formed).
    avx2: bool,
    /// The weights rounded to bfloat16, run instead of the f32 ones when present (the
    /// planner's `network_weights = "bf16"`: half the bytes to read).
    bf16: Option<Vec<Vec<u16>>>,
}

/// Dot product in eight independent lanes, so the compiler can vectorise it (a single
/// running sum forces one addition after another); `value` reads a weight (an f32 as it
/// is, a bfloat16 widened).
#[inline(always)]
fn dot<W: Copy>(w: &[W], x: &[f32], value: impl Fn(W) -> f32) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (wc, wr) = w.split_at(w.len() / 8 * 8);
    let (xc, xr) = x[..w.len()].split_at(wc.len());
    for (wk, xk) in wc.chunks_exact(8).zip(xc.chunks_exact(8)) {
        for l in 0..8 {
            lanes[l] += value(wk[l]) * xk[l];
        }
    }
    let mut sum: f32 = lanes.iter().sum();
    for (a, b) in wr.iter().zip(xr) {
        sum += value(*a) * b;
    }
    sum
}

#[inline(always)]
fn silu(x: f32) -> f32 {
    x / (1.0 + (-x).exp())
}

/// A bfloat16's value (the upper half of an f32's bits).
#[inline(always)]
fn bf16_value(w: u16) -> f32 {
    f32::from_bits(u32::from(w) << 16)
}

/// `x` rounded to the nearest bfloat16 (ties to even).
fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    let rounded = bits.wrapping_add(0x7fff + ((bits >> 16) & 1));
    (rounded >> 16) as u16
}

/// The layers on `a` (the normalised input), leaving the output in `a`; `b` is scratch.
/// `weights(k)` are layer k's weights, read by `value`.
#[inline(always)]
fn run_layers<'w, W: Copy + 'w>(
    layers: &[Dense],
    weights: impl Fn(usize) -> &'w [W],
    value: impl Fn(W) -> f32 + Copy,
    a: &mut Vec<f32>,
    b: &mut Vec<f32>,
) {
    let last = layers.len() - 1;
    for (i, layer) in layers.iter().enumerate() {
        let w = weights(i);
        b.clear();
        for r in 0..layer.rows {
            let row = &w[r * layer.cols..(r + 1) * layer.cols];
            let sum = layer.bias[r] + dot(row, a, value);
            b.push(if i < last { silu(sum) } else { sum });
        }
        std::mem::swap(a, b);
    }
}

/// The layers with their f32 weights.
#[inline(always)]
fn run_f32(layers: &[Dense], a: &mut Vec<f32>, b: &mut Vec<f32>) {
    run_layers(layers, |k| &layers[k].weight[..], |w: f32| w, a, b)
}

/// The layers with bfloat16 weights.
#[inline(always)]
fn run_bf16(layers: &[Dense], weights: &[Vec<u16>], a: &mut Vec<f32>, b: &mut Vec<f32>) {
    run_layers(layers, |k| &weights[k][..], bf16_value, a, b)
}

/// [`run_f32`] compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn run_f32_avx2(layers: &[Dense], a: &mut Vec<f32>, b: &mut Vec<f32>) {
    run_f32(layers, a, b)
}

/// [`run_bf16`] compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn run_bf16_avx2(layers: &[Dense], weights: &[Vec<u16>], a: &mut Vec<f32>, b: &mut Vec<f32>) {
    run_bf16(layers, weights, a, b)
}

/// Whether this CPU runs the AVX2 kernel.
fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

impl QpNet {
    /// The inference network of `layers` (batch norms already folded; SiLU after every layer
    /// but the last) with its normalisation; buffers are sized here, once.
    pub fn from_parts(meta: ModelMeta, layers: Vec<Dense>, norm: Normalisation) -> Self {
        let width = layers.iter().map(|l| l.rows.max(l.cols)).max().unwrap_or(0);
        Self {
            meta,
            layers,
            input_mean: norm.input_mean,
            input_std: norm.input_std,
            target_mean: norm.target_mean,
            target_std: norm.target_std,
            buffers: [Vec::with_capacity(width), Vec::with_capacity(width)],
            avx2: has_avx2(),
            bf16: None,
        }
    }

    /// The kernel the layers run in: "AVX2" or "baseline x86-64".
    pub fn kernel_name(&self) -> &'static str {
        if self.avx2 { "AVX2" } else { "baseline x86-64" }
    }

    /// Runs the baseline kernel even where the CPU has AVX2 (`vocam bench qpnet` compares
    /// the two; both give the same bits).
    pub fn use_baseline_kernel(&mut self) {
        self.avx2 = false;
    }

    /// Runs with the weights rounded to bfloat16 from now on (`vocam bench qpnet`
    /// measures its speed and how far its outputs move).
    pub fn use_bf16_weights(&mut self) {
        self.bf16 = Some(
            self.layers
                .iter()
                .map(|l| l.weight.iter().map(|w| to_bf16(*w)).collect())
                .collect(),
        );
    }

    /// Reads one value from every cache line of the weights, so that the next inference
    /// finds them in the cache (`vocam bench qpnet`'s "warmed" case: the planner warming
    /// them 5 ms before a plan at 50 Hz made no difference live; BENCHMARKS.md).
    /// Allocation-free.
    pub fn warm(&self) {
        const PER_LINE: usize = 64 / std::mem::size_of::<f32>();
        let mut sum = 0.0f32;
        for (k, layer) in self.layers.iter().enumerate() {
            match &self.bf16 {
                Some(w) => {
                    sum += w[k]
                        .iter()
                        .step_by(2 * PER_LINE)
                        .map(|x| bf16_value(*x))
                        .sum::<f32>()
                }
                None => sum += layer.weight.iter().step_by(PER_LINE).sum::<f32>(),
            }
            sum += layer.bias.iter().step_by(PER_LINE).sum::<f32>();
        }
        std::hint::black_box(sum);
    }

    /// The layers (batch norms folded).
    pub fn layers(&self) -> &[Dense] {
        &self.layers
    }

    /// The inputs' and targets' normalisation.
    pub fn normalisation(&self) -> Normalisation {
        Normalisation {
            input_mean: self.input_mean.clone(),
            input_std: self.input_std.clone(),
            target_mean: self.target_mean.clone(),
            target_std: self.target_std.clone(),
        }
    }

    /// The QP the model was trained for (from its metadata).
    pub fn spec(&self) -> QpSpec {
        self.meta.qp.clone()
    }

    /// The network's output on `input` before the targets' normalisation is undone.
    /// Allocation-free.
    pub fn predict_normalised(&mut self, input: &[f64]) -> &[f32] {
        self.forward_normalised(input);
        &self.buffers[0]
    }

    /// Predicts `[w, x_nom]` (output_width values) for `[q, v, g]`. Allocation-free.
    pub fn predict(&mut self, input: &[f64], output: &mut [f64]) {
        self.forward_normalised(input);
        let out = &self.buffers[0];
        for (k, o) in output.iter_mut().enumerate() {
            *o = (out[k] * self.target_std[k] + self.target_mean[k]) as f64;
        }
    }

    /// Runs the layers; the normalised output is left in `buffers[0]`.
    fn forward_normalised(&mut self, input: &[f64]) {
        assert_eq!(input.len(), self.meta.input_width, "input width");
        let [a, b] = &mut self.buffers;
        a.clear();
        a.extend(
            input
                .iter()
                .enumerate()
                .map(|(k, x)| (*x as f32 - self.input_mean[k]) / self.input_std[k]),
        );
        let layers = &self.layers;
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: `avx2` is only set where the CPU has AVX2 (`has_avx2`).
            match &self.bf16 {
                Some(weights) => unsafe { run_bf16_avx2(layers, weights, a, b) },
                None => unsafe { run_f32_avx2(layers, a, b) },
            }
            return;
        }
        match &self.bf16 {
            Some(weights) => run_bf16(layers, weights, a, b),
            None => run_f32(layers, a, b),
        }
    }

    pub fn save(&self, path: &Path) -> Result<(), QpNetError> {
        let mut file = TensorWriter::new();
        for (k, l) in self.layers.iter().enumerate() {
            file.f32(format!("layer{k}.weight"), vec![l.rows, l.cols], &l.weight)
                .f32(format!("layer{k}.bias"), vec![l.rows], &l.bias);
        }
        for (name, v) in [
            ("norm.input_mean", &self.input_mean),
            ("norm.input_std", &self.input_std),
            ("norm.target_mean", &self.target_mean),
            ("norm.target_std", &self.target_std),
        ] {
            file.f32(name, vec![v.len()], v);
        }
        file.write(WHAT, path, &self.meta)?;
        Ok(())
    }

    /// Loads a model and checks it was made for `spec` and `task`.
    pub fn load(path: &Path, spec: &QpSpec, task: &str) -> Result<Self, QpNetError> {
        Self::load_checked(path, spec, Some(task))
    }

    /// Loads a model made for `spec`, for whichever task it was trained on
    /// ([`QpNet::task`] says which).
    pub fn load_any_task(path: &Path, spec: &QpSpec) -> Result<Self, QpNetError> {
        Self::load_checked(path, spec, None)
    }

    /// The task the model was trained for.
    pub fn task(&self) -> TaskKind {
        TaskKind::parse(&self.meta.task).expect("checked at load")
    }

    fn load_checked(path: &Path, spec: &QpSpec, task: Option<&str>) -> Result<Self, QpNetError> {
        let invalid = |why| QpNetError::File(TensorFileError::invalid(WHAT, path)(why));
        let mut file = TensorReader::open(WHAT, path)?;
        let meta: ModelMeta = file.metadata()?;
        let mismatch = |field, found: String, expected: String| QpNetError::Mismatch {
            path: path.to_path_buf(),
            field,
            found,
            expected,
        };
        if meta.format != MODEL_FORMAT {
            return Err(mismatch("format", meta.format.clone(), MODEL_FORMAT.into()));
        }
        if meta.schema_version != QPNET_IO_VERSION {
            return Err(mismatch(
                "schema_version",
                meta.schema_version.clone(),
                QPNET_IO_VERSION.into(),
            ));
        }
        let task = task.unwrap_or(&meta.task);
        if meta.task != task {
            return Err(mismatch("task", meta.task.clone(), task.into()));
        }
        let Some(kind) = TaskKind::parse(task) else {
            return Err(invalid(format!(
                "task '{task}' is none of reach, obstacle, pose"
            )));
        };
        for (field, found, expected) in [
            ("joints", meta.qp.joints, spec.joints),
            ("steps", meta.qp.steps, spec.steps),
            (
                "input_width",
                meta.input_width,
                meta.expected_input_width(kind, spec.joints),
            ),
            ("output_width", meta.output_width, 2 * spec.vars()),
        ] {
            if found != expected {
                return Err(mismatch(field, found.to_string(), expected.to_string()));
            }
        }
        if (meta.qp.dt - spec.dt).abs() > 1e-12 {
            return Err(mismatch("dt", meta.qp.dt.to_string(), spec.dt.to_string()));
        }
        if meta.qp.a_max != spec.a_max {
            return Err(mismatch(
                "a_max",
                format!("{:?}", meta.qp.a_max),
                format!("{:?}", spec.a_max),
            ));
        }
        // Limits inside the trained ones are safe to plan with (the QP enforces them
        // exactly); wider ones would send the network where it was never trained.
        if !knot_limits_within(spec.knot_limits.as_ref(), meta.qp.knot_limits.as_ref()) {
            return Err(mismatch(
                "knot_limits (the settings' must lie inside the model's)",
                format!("{:?}", meta.qp.knot_limits),
                format!("{:?}", spec.knot_limits),
            ));
        }
        let mut read = |name: &str, shape: &[usize]| file.f32(name, shape);
        let mut dims = vec![meta.input_width];
        dims.extend(&meta.hidden);
        dims.push(meta.output_width);
        let mut layers = Vec::new();
        for k in 0..dims.len() - 1 {
            let (cols, rows) = (dims[k], dims[k + 1]);
            layers.push(Dense {
                weight: read(&format!("layer{k}.weight"), &[rows, cols])?,
                bias: read(&format!("layer{k}.bias"), &[rows])?,
                rows,
                cols,
            });
        }
        let width = *dims.iter().max().expect("non-empty");
        Ok(Self {
            input_mean: read("norm.input_mean", &[meta.input_width])?,
            input_std: read("norm.input_std", &[meta.input_width])?,
            target_mean: read("norm.target_mean", &[meta.output_width])?,
            target_std: read("norm.target_std", &[meta.output_width])?,
            layers,
            buffers: [Vec::with_capacity(width), Vec::with_capacity(width)],
            avx2: has_avx2(),
            bf16: None,
            meta,
        })
    }
}
