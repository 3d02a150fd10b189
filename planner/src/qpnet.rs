//! QPNet: the network that predicts the QP's cost (w, x_nom) from the state and the goal.
//! The reference's architecture: 17 -> 512 -> 1024 -> 512 -> 238, each hidden layer
//! Linear -> BatchNorm -> SiLU, dropout 0.5 after the second, trained with an L1 loss on
//! normalised inputs and targets (candle, CPU).
//!
//! For inference the batch norms are folded into their linear layers and the network runs
//! as plain f32 matrix-vector products into preallocated buffers ([`QpNet::predict`], no
//! allocation, no threads). Models are saved as safetensors with their normalisation
//! constants and a metadata header (task, QP dimensions and limits, schema version), and a
//! model made for another QP is refused at load with the field named.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{
    BatchNorm, BatchNormConfig, Linear, Module, ModuleT, Optimizer, ParamsAdamW, VarBuilder,
    VarMap, batch_norm, linear,
};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::dataset::Dataset;
use crate::qp::QpSpec;

pub const MODEL_FORMAT: &str = "vocam.qpnet/v1";
pub const HIDDEN: [usize; 3] = [512, 1024, 512];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelMeta {
    pub format: String,
    pub schema_version: String,
    pub task: String,
    pub joints: usize,
    pub steps: usize,
    pub dt: f64,
    pub a_max: Vec<f64>,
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
}

#[derive(Debug, thiserror::Error)]
pub enum QpNetError {
    #[error("cannot read model {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write model {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("model {path} is not a readable safetensors file (truncated or corrupt?): {detail}")]
    Corrupt { path: PathBuf, detail: String },
    #[error(
        "model {path}: {field} is {found} in the model, {expected} here: it was trained for another QP; retrain it"
    )]
    Mismatch {
        path: PathBuf,
        field: &'static str,
        found: String,
        expected: String,
    },
    #[error("model {path}: {why}")]
    Invalid { path: PathBuf, why: String },
    #[error("training: {0}")]
    Training(String),
}

fn training(e: impl std::fmt::Display) -> QpNetError {
    QpNetError::Training(e.to_string())
}

/// A dense layer `y = W x + b` (row-major W, rows = outputs).
#[derive(Debug, Clone, PartialEq)]
struct Dense {
    weight: Vec<f32>,
    bias: Vec<f32>,
    rows: usize,
    cols: usize,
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
}

/// Dot product in eight independent lanes, so the compiler can vectorise it (a single
/// running sum forces one addition after another).
fn dot(w: &[f32], x: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (wc, wr) = w.split_at(w.len() / 8 * 8);
    let (xc, xr) = x[..w.len()].split_at(wc.len());
    for (wk, xk) in wc.chunks_exact(8).zip(xc.chunks_exact(8)) {
        for l in 0..8 {
            lanes[l] += wk[l] * xk[l];
        }
    }
    let mut sum: f32 = lanes.iter().sum();
    for (a, b) in wr.iter().zip(xr) {
        sum += a * b;
    }
    sum
}

fn silu(x: f32) -> f32 {
    x / (1.0 + (-x).exp())
}

impl QpNet {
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
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            b.clear();
            for r in 0..layer.rows {
                let row = &layer.weight[r * layer.cols..(r + 1) * layer.cols];
                let sum = layer.bias[r] + dot(row, a);
                b.push(if i < last { silu(sum) } else { sum });
            }
            std::mem::swap(a, b);
        }
    }

    pub fn save(&self, path: &Path) -> Result<(), QpNetError> {
        let corrupt = |detail: String| QpNetError::Corrupt {
            path: path.to_path_buf(),
            detail,
        };
        let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let mut named: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        for (k, l) in self.layers.iter().enumerate() {
            named.push((
                format!("layer{k}.weight"),
                vec![l.rows, l.cols],
                bytes(&l.weight),
            ));
            named.push((format!("layer{k}.bias"), vec![l.rows], bytes(&l.bias)));
        }
        for (name, v) in [
            ("norm.input_mean", &self.input_mean),
            ("norm.input_std", &self.input_std),
            ("norm.target_mean", &self.target_mean),
            ("norm.target_std", &self.target_std),
        ] {
            named.push((name.to_string(), vec![v.len()], bytes(v)));
        }
        let views = named
            .iter()
            .map(|(n, shape, data)| {
                TensorView::new(Dtype::F32, shape.clone(), data)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| corrupt(format!("{e:?}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let meta = serde_json::to_string(&self.meta).map_err(|e| corrupt(e.to_string()))?;
        let header = std::collections::HashMap::from([("vocam".to_string(), meta)]);
        let data =
            safetensors::serialize(views, Some(header)).map_err(|e| corrupt(format!("{e:?}")))?;
        realtime::report::write_atomically(path, &data).map_err(|source| QpNetError::Write {
            path: path.to_path_buf(),
            source,
        })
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
    pub fn task(&self) -> crate::goal::TaskKind {
        crate::goal::TaskKind::parse(&self.meta.task).expect("checked at load")
    }

    fn load_checked(path: &Path, spec: &QpSpec, task: Option<&str>) -> Result<Self, QpNetError> {
        let data = std::fs::read(path).map_err(|source| QpNetError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let corrupt = |detail: String| QpNetError::Corrupt {
            path: path.to_path_buf(),
            detail,
        };
        let invalid = |why: String| QpNetError::Invalid {
            path: path.to_path_buf(),
            why,
        };
        let tensors = SafeTensors::deserialize(&data).map_err(|e| corrupt(format!("{e:?}")))?;
        let (_, header) =
            SafeTensors::read_metadata(&data).map_err(|e| corrupt(format!("{e:?}")))?;
        let meta: ModelMeta = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("vocam"))
            .ok_or_else(|| invalid("no 'vocam' metadata: not a vocam model".into()))
            .and_then(|j| serde_json::from_str(j).map_err(|e| invalid(format!("metadata: {e}"))))?;
        let mismatch = |field, found: String, expected: String| QpNetError::Mismatch {
            path: path.to_path_buf(),
            field,
            found,
            expected,
        };
        if meta.format != MODEL_FORMAT {
            return Err(mismatch("format", meta.format.clone(), MODEL_FORMAT.into()));
        }
        if meta.schema_version != shm_schema::SCHEMA_VERSION {
            return Err(mismatch(
                "schema_version",
                meta.schema_version.clone(),
                shm_schema::SCHEMA_VERSION.into(),
            ));
        }
        let task = task.unwrap_or(&meta.task);
        if meta.task != task {
            return Err(mismatch("task", meta.task.clone(), task.into()));
        }
        let Some(kind) = crate::goal::TaskKind::parse(task) else {
            return Err(invalid(format!(
                "task '{task}' is none of reach, obstacle, pose"
            )));
        };
        for (field, found, expected) in [
            ("joints", meta.joints, spec.joints),
            ("steps", meta.steps, spec.steps),
            (
                "input_width",
                meta.input_width,
                kind.input_width(spec.joints),
            ),
            ("output_width", meta.output_width, 2 * spec.vars()),
        ] {
            if found != expected {
                return Err(mismatch(field, found.to_string(), expected.to_string()));
            }
        }
        if (meta.dt - spec.dt).abs() > 1e-12 {
            return Err(mismatch("dt", meta.dt.to_string(), spec.dt.to_string()));
        }
        if meta.a_max != spec.a_max {
            return Err(mismatch(
                "a_max",
                format!("{:?}", meta.a_max),
                format!("{:?}", spec.a_max),
            ));
        }
        let read = |name: &str, shape: &[usize]| -> Result<Vec<f32>, QpNetError> {
            let view = tensors
                .tensor(name)
                .map_err(|e| invalid(format!("tensor '{name}': {e:?}")))?;
            if view.dtype() != Dtype::F32 || view.shape() != shape {
                return Err(invalid(format!(
                    "tensor '{name}' is {:?} {:?}, expected F32 {shape:?}",
                    view.dtype(),
                    view.shape()
                )));
            }
            let v: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect();
            if v.iter().any(|x| !x.is_finite()) {
                return Err(invalid(format!(
                    "tensor '{name}' holds NaN or infinite values"
                )));
            }
            Ok(v)
        };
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
            meta,
        })
    }
}

/// How to train.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    pub epochs: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub validation_fraction: f64,
    pub seed: u64,
    /// Dropout after the second hidden layer (the reference: 0.5).
    pub dropout: f32,
    /// Lower the learning rate along a cosine to `final_lr_fraction` of its start by the
    /// last epoch (1 keeps it constant, as the reference does).
    pub final_lr_fraction: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 40,
            batch_size: 256,
            learning_rate: 1e-3,
            validation_fraction: 0.1,
            seed: 1,
            dropout: 0.5,
            final_lr_fraction: 1.0,
        }
    }
}

struct TrainNet {
    linears: Vec<Linear>,
    norms: Vec<BatchNorm>,
}

impl TrainNet {
    fn new(vb: VarBuilder, dims: &[usize]) -> candle_core::Result<Self> {
        let mut linears = Vec::new();
        let mut norms = Vec::new();
        for k in 0..dims.len() - 1 {
            linears.push(linear(dims[k], dims[k + 1], vb.pp(format!("l{k}")))?);
            if k < dims.len() - 2 {
                norms.push(batch_norm(
                    dims[k + 1],
                    BatchNormConfig::default(),
                    vb.pp(format!("bn{k}")),
                )?);
            }
        }
        Ok(Self { linears, norms })
    }

    fn forward(&self, x: &Tensor, train: bool, dropout: f32) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for (k, l) in self.linears.iter().enumerate() {
            h = l.forward(&h)?;
            if k < self.norms.len() {
                h = candle_nn::ops::silu(&self.norms[k].forward_t(&h, train)?)?;
                if k == 1 && train && dropout > 0.0 {
                    h = candle_nn::ops::dropout(&h, dropout)?;
                }
            }
        }
        Ok(h)
    }

    /// The layers with each batch norm folded into the linear layer before it.
    fn fold(&self) -> candle_core::Result<Vec<Dense>> {
        let mut out = Vec::new();
        for (k, l) in self.linears.iter().enumerate() {
            let w = l.weight().to_dtype(DType::F32)?.to_vec2::<f32>()?;
            let b = l
                .bias()
                .map(|b| b.to_dtype(DType::F32)?.to_vec1::<f32>())
                .transpose()?
                .unwrap_or_else(|| vec![0.0; w.len()]);
            let (rows, cols) = (w.len(), w[0].len());
            let (mut weight, mut bias) = (w.concat(), b);
            if k < self.norms.len() {
                let bn = &self.norms[k];
                let mean = bn.running_mean().to_vec1::<f32>()?;
                let var = bn.running_var().to_vec1::<f32>()?;
                let (gamma, beta) = match bn.weight_and_bias() {
                    Some((g, b)) => (g.to_vec1::<f32>()?, b.to_vec1::<f32>()?),
                    None => (vec![1.0; rows], vec![0.0; rows]),
                };
                for r in 0..rows {
                    let scale = gamma[r] / (var[r] + bn.eps() as f32).sqrt();
                    for c in 0..cols {
                        weight[r * cols + c] *= scale;
                    }
                    bias[r] = (bias[r] - mean[r]) * scale + beta[r];
                }
            }
            out.push(Dense {
                weight,
                bias,
                rows,
                cols,
            });
        }
        Ok(out)
    }
}

/// Per-column mean and standard deviation of a row-major matrix; the deviation is floored
/// at 1e-3 so that (nearly) constant columns do not blow up when normalised.
fn column_stats(data: &[f64], width: usize, rows: &[usize]) -> (Vec<f32>, Vec<f32>) {
    let n = rows.len().max(1) as f64;
    let mut mean = vec![0.0f64; width];
    for &r in rows {
        for c in 0..width {
            mean[c] += data[r * width + c] / n;
        }
    }
    let mut var = vec![0.0f64; width];
    for &r in rows {
        for c in 0..width {
            var[c] += (data[r * width + c] - mean[c]).powi(2) / n;
        }
    }
    (
        mean.iter().map(|m| *m as f32).collect(),
        var.iter().map(|v| v.sqrt().max(1e-3) as f32).collect(),
    )
}

/// One epoch's figures: L1 per entry on the normalised targets.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpochReport {
    pub epoch: usize,
    pub train_l1: f64,
    pub validation_l1: f64,
}

/// Trains QPNet on `data`; `on_epoch` sees each epoch's losses. Returns the folded model.
pub fn train(
    data: &Dataset,
    cfg: &TrainConfig,
    mut on_epoch: impl FnMut(&EpochReport),
) -> Result<QpNet, QpNetError> {
    let meta = &data.meta;
    let (iw, ow) = (meta.input_width(), meta.target_width());
    let n = meta.samples;
    if n < 4 {
        return Err(training(format!("{n} samples: too few to train")));
    }
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = StdRng::seed_from_u64(cfg.seed);
    order.shuffle(&mut rng);
    let n_val = ((n as f64 * cfg.validation_fraction).round() as usize).clamp(1, n - 2);
    let (val_rows, train_rows) = order.split_at(n_val);
    let (in_mean, in_std) = column_stats(&data.inputs, iw, train_rows);
    let (out_mean, out_std) = column_stats(&data.targets, ow, train_rows);
    let normalised = |rows: &[usize], src: &[f64], width: usize, mean: &[f32], std: &[f32]| {
        let mut v = Vec::with_capacity(rows.len() * width);
        for &r in rows {
            for c in 0..width {
                v.push((src[r * width + c] as f32 - mean[c]) / std[c]);
            }
        }
        v
    };
    let device = Device::Cpu;
    let tensor = |v: Vec<f32>, rows: usize, width: usize| {
        Tensor::from_vec(v, (rows, width), &device).map_err(training)
    };
    let val_x = tensor(
        normalised(val_rows, &data.inputs, iw, &in_mean, &in_std),
        n_val,
        iw,
    )?;
    let val_y = tensor(
        normalised(val_rows, &data.targets, ow, &out_mean, &out_std),
        n_val,
        ow,
    )?;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
    let mut dims = vec![iw];
    dims.extend(HIDDEN);
    dims.push(ow);
    let net = TrainNet::new(vb, &dims).map_err(training)?;
    let mut opt = candle_nn::AdamW::new(
        varmap.all_vars(),
        ParamsAdamW {
            lr: cfg.learning_rate,
            weight_decay: 0.0, // plain Adam, as in the reference
            ..ParamsAdamW::default()
        },
    )
    .map_err(training)?;
    let mut train_order = train_rows.to_vec();
    let mut validation_l1 = f64::INFINITY;
    for epoch in 1..=cfg.epochs {
        let progress = (epoch - 1) as f64 / (cfg.epochs.max(2) - 1) as f64;
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        opt.set_learning_rate(
            cfg.learning_rate * (cfg.final_lr_fraction + (1.0 - cfg.final_lr_fraction) * cosine),
        );
        train_order.shuffle(&mut rng);
        let (mut sum, mut batches) = (0.0, 0);
        for chunk in train_order.chunks(cfg.batch_size.max(2)) {
            if chunk.len() < 2 {
                continue; // batch norm needs two samples
            }
            let x = tensor(
                normalised(chunk, &data.inputs, iw, &in_mean, &in_std),
                chunk.len(),
                iw,
            )?;
            let y = tensor(
                normalised(chunk, &data.targets, ow, &out_mean, &out_std),
                chunk.len(),
                ow,
            )?;
            let pred = net.forward(&x, true, cfg.dropout).map_err(training)?;
            let loss = (pred - &y)
                .map_err(training)?
                .abs()
                .map_err(training)?
                .mean_all()
                .map_err(training)?;
            opt.backward_step(&loss).map_err(training)?;
            sum += loss.to_scalar::<f32>().map_err(training)? as f64;
            batches += 1;
        }
        let val_pred = net.forward(&val_x, false, 0.0).map_err(training)?;
        validation_l1 = (val_pred - &val_y)
            .and_then(|d| d.abs())
            .and_then(|d| d.mean_all())
            .and_then(|d| d.to_scalar::<f32>())
            .map_err(training)? as f64;
        on_epoch(&EpochReport {
            epoch,
            train_l1: sum / batches.max(1) as f64,
            validation_l1,
        });
    }
    let layers = net.fold().map_err(training)?;
    let width = *dims.iter().max().expect("non-empty");
    let mut model = QpNet {
        meta: ModelMeta {
            format: MODEL_FORMAT.into(),
            schema_version: shm_schema::SCHEMA_VERSION.into(),
            task: meta.task.clone(),
            joints: meta.joints,
            steps: meta.steps,
            dt: meta.dt,
            a_max: meta.a_max.clone(),
            input_width: iw,
            output_width: ow,
            hidden: HIDDEN.to_vec(),
            epochs: cfg.epochs,
            train_samples: train_rows.len(),
            validation_samples: n_val,
            validation_l1,
            fold_error: 0.0,
            seed: cfg.seed,
        },
        layers,
        input_mean: in_mean,
        input_std: in_std,
        target_mean: out_mean,
        target_std: out_std,
        buffers: [Vec::with_capacity(width), Vec::with_capacity(width)],
    };
    // Check the folding: the inference network must give what the trained one gives.
    let reference = net
        .forward(&val_x, false, 0.0)
        .and_then(|t| t.to_vec2::<f32>())
        .map_err(training)?;
    let mut fold_error = 0.0f64;
    for (i, &r) in val_rows.iter().enumerate() {
        model.forward_normalised(&data.inputs[r * iw..(r + 1) * iw]);
        for (folded, trained) in model.buffers[0].iter().zip(&reference[i]) {
            fold_error = fold_error.max((folded - trained).abs() as f64);
        }
    }
    model.meta.fold_error = fold_error;
    if fold_error > 1e-3 {
        return Err(training(format!(
            "folding the batch norms changed the outputs by {fold_error}"
        )));
    }
    Ok(model)
}
