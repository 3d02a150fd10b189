//! QPNet training (candle, CPU): the reference's L1 loss on normalised inputs and targets,
//! Adam, a validation split, dropout after the second hidden layer, an optional cosine
//! learning-rate decay. The trained network's batch norms are folded into its linear layers
//! and the result, checked against the trained network on the validation set, is the
//! planner's inference network ([`planner::qpnet::QpNet`]).

use candle_core::{DType, Device, Tensor};
use candle_nn::{
    BatchNorm, BatchNormConfig, Linear, Module, ModuleT, Optimizer, ParamsAdamW, VarBuilder,
    VarMap, batch_norm, linear,
};
use planner::qpnet::{Dense, HIDDEN, MODEL_FORMAT, ModelMeta, Normalisation, QpNet};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;

use crate::dataset::Dataset;

/// Why training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{0} samples: too few to train")]
    TooFewSamples(usize),
    #[error("training: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("folding the batch norms changed the outputs by {0}")]
    Folding(f64),
    #[error("the model's QP: {0}")]
    Qp(String),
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
    /// The hidden layers' widths (the reference: [`HIDDEN`]).
    pub hidden: Vec<usize>,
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
            hidden: HIDDEN.to_vec(),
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

/// The optimiser of every training here: plain Adam (AdamW without weight decay), as in
/// the paper's reference code.
pub fn adam(
    vars: Vec<candle_core::Var>,
    learning_rate: f64,
) -> candle_core::Result<candle_nn::AdamW> {
    candle_nn::AdamW::new(
        vars,
        ParamsAdamW {
            lr: learning_rate,
            weight_decay: 0.0,
            ..ParamsAdamW::default()
        },
    )
}

/// Distillation's labels: each sample's targets replaced by what `teacher` predicts for its
/// inputs, so that a smaller network learns the teacher's function (consistent labels, no
/// expert's noise) rather than the expert's labels. The teacher must have been made for
/// the set's QP and task (`QpNet::load` checks both).
pub fn relabel_with_teacher(set: &mut Dataset, teacher: &mut QpNet) -> Result<(), TrainError> {
    let (iw, ow) = (set.meta.input_width(), set.meta.target_width());
    if teacher.meta.input_width != iw || teacher.meta.output_width != ow {
        return Err(TrainError::Qp(format!(
            "the teacher maps {} inputs to {} outputs, the data set has {iw} and {ow}",
            teacher.meta.input_width, teacher.meta.output_width
        )));
    }
    for (input, target) in set
        .inputs
        .chunks_exact(iw)
        .zip(set.targets.chunks_exact_mut(ow))
    {
        teacher.predict(input, target);
    }
    Ok(())
}

/// Trains QPNet on `data`; `on_epoch` sees each epoch's losses. Returns the folded model.
pub fn train(
    data: &Dataset,
    cfg: &TrainConfig,
    mut on_epoch: impl FnMut(&EpochReport),
) -> Result<QpNet, TrainError> {
    let meta = &data.meta;
    let (iw, ow) = (meta.input_width(), meta.target_width());
    let n = meta.samples;
    if n < 4 {
        return Err(TrainError::TooFewSamples(n));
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
    let tensor =
        |v: Vec<f32>, rows: usize, width: usize| Tensor::from_vec(v, (rows, width), &device);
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
    dims.extend(&cfg.hidden);
    dims.push(ow);
    let net = TrainNet::new(vb, &dims)?;
    let mut opt = crate::train::adam(varmap.all_vars(), cfg.learning_rate)?;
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
            let pred = net.forward(&x, true, cfg.dropout)?;
            let loss = (pred - &y)?.abs()?.mean_all()?;
            opt.backward_step(&loss)?;
            sum += loss.to_scalar::<f32>()? as f64;
            batches += 1;
        }
        let val_pred = net.forward(&val_x, false, 0.0)?;
        validation_l1 = (val_pred - &val_y)
            .and_then(|d| d.abs())
            .and_then(|d| d.mean_all())
            .and_then(|d| d.to_scalar::<f32>())? as f64;
        on_epoch(&EpochReport {
            epoch,
            train_l1: sum / batches.max(1) as f64,
            validation_l1,
        });
    }
    let layers = net.fold()?;
    let model_meta = ModelMeta {
        format: MODEL_FORMAT.into(),
        schema_version: planner::qpnet::QPNET_IO_VERSION.into(),
        task: meta.task.clone(),
        qp: meta.qp.clone(),
        input_width: iw,
        output_width: ow,
        hidden: cfg.hidden.clone(),
        epochs: cfg.epochs,
        train_samples: train_rows.len(),
        validation_samples: n_val,
        validation_l1,
        fold_error: 0.0,
        seed: cfg.seed,
        refinements: Vec::new(),
        embedding: meta.embedding,
    };
    let norm = Normalisation {
        input_mean: in_mean,
        input_std: in_std,
        target_mean: out_mean,
        target_std: out_std,
    };
    let mut model = QpNet::from_parts(model_meta, layers, norm);
    // Check the folding: the inference network must give what the trained one gives.
    let reference = net
        .forward(&val_x, false, 0.0)
        .and_then(|t| t.to_vec2::<f32>())?;
    let mut fold_error = 0.0f64;
    for (i, &r) in val_rows.iter().enumerate() {
        let folded = model.predict_normalised(&data.inputs[r * iw..(r + 1) * iw]);
        for (folded, trained) in folded.iter().zip(&reference[i]) {
            fold_error = fold_error.max((folded - trained).abs() as f64);
        }
    }
    model.meta.fold_error = fold_error;
    if fold_error > 1e-3 {
        return Err(TrainError::Folding(fold_error));
    }
    Ok(model)
}

/// `vocam train ...`: train a network.
#[derive(Debug, clap::Subcommand)]
pub enum TrainCommand {
    Qpnet(TrainQpnetArgs),
    Encoder(crate::encoder_train::TrainEncoderArgs),
}

impl TrainCommand {
    pub fn run(self) -> anyhow::Result<()> {
        match self {
            TrainCommand::Qpnet(a) => a.run(),
            TrainCommand::Encoder(a) => a.run(),
        }
    }
}

/// QPNet on a data set from `vocam datagen` (L1 loss, Adam, validation split).
#[derive(Debug, clap::Args)]
pub struct TrainQpnetArgs {
    #[arg(long, default_value = "runs/dataset-reach.safetensors")]
    data: std::path::PathBuf,
    #[arg(long, default_value = "runs/qpnet-reach.safetensors")]
    out: std::path::PathBuf,
    #[arg(long, default_value_t = 40)]
    epochs: usize,
    #[arg(long, default_value_t = 256)]
    batch_size: usize,
    #[arg(long, default_value_t = 1e-3)]
    learning_rate: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Dropout after the second hidden layer.
    #[arg(long, default_value_t = 0.5)]
    dropout: f32,
    /// Cosine learning-rate decay to this fraction of the start (1: constant).
    #[arg(long, default_value_t = 1.0)]
    final_lr_fraction: f64,
    /// What to minimise: `regression` (L1 on the expert's normalised costs, from fresh
    /// weights) or `task` (the task loss through the QP, fine-tuning `--init`;
    /// `learning::finetune`).
    #[arg(long, value_enum, default_value = "regression")]
    objective: Objective,
    /// The trained model to fine-tune (`--objective task`).
    #[arg(long)]
    init: Option<std::path::PathBuf>,
    /// `--objective task`: weight of the L1 regression on the labels beside the task loss.
    #[arg(long, default_value_t = 0.0)]
    regression_weight: f64,
    /// `--objective task`: weight of the task loss (0 with a regression weight: fine-tune
    /// `--init` by regression alone).
    #[arg(long, default_value_t = 1.0)]
    task_weight: f64,
    /// `--objective task`: the robot and the planner's settings (the scene's surfaces).
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: std::path::PathBuf,
    #[arg(long, default_value = "assets/planner.toml")]
    planner_config: std::path::PathBuf,
    /// Train the vision network: the data set must be a vision set (`vocam datagen
    /// vision`: image embeddings for goals); without it, it must not be.
    #[arg(long)]
    vision: bool,
    /// The hidden layers' widths, comma-separated (regression from fresh weights; the
    /// reference's 512,1024,512 by default).
    #[arg(long, value_delimiter = ',', default_values_t = HIDDEN)]
    hidden: Vec<usize>,
    /// Distil this trained model: train (or fine-tune `--init`) on its predictions for the
    /// data set's inputs instead of the set's labels (`relabel_with_teacher`).
    #[arg(long)]
    teacher: Option<std::path::PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Objective {
    Regression,
    Task,
}

impl TrainQpnetArgs {
    pub fn run(self) -> anyhow::Result<()> {
        use anyhow::Context as _;
        let TrainQpnetArgs {
            data,
            out,
            epochs,
            batch_size,
            learning_rate,
            seed,
            dropout,
            final_lr_fraction,
            objective,
            init,
            regression_weight,
            task_weight,
            urdf,
            planner_config,
            vision,
            hidden,
            teacher,
        } = self;
        anyhow::ensure!(
            epochs > 0 && batch_size >= 2,
            "--epochs > 0 and --batch-size >= 2"
        );
        anyhow::ensure!(
            learning_rate.is_finite() && learning_rate > 0.0,
            "--learning-rate must be > 0"
        );
        anyhow::ensure!((0.0..1.0).contains(&dropout), "--dropout must be in [0, 1)");
        anyhow::ensure!(
            final_lr_fraction > 0.0 && final_lr_fraction <= 1.0,
            "--final-lr-fraction must be in (0, 1]"
        );
        anyhow::ensure!(
            !hidden.is_empty() && hidden.iter().all(|&w| w > 0),
            "--hidden must list one or more widths > 0, not {hidden:?}"
        );
        realtime::cli::warn_if_debug_build();
        let mut set = Dataset::load(&data)?;
        match (vision, set.meta.embedding.is_some()) {
            (true, false) => anyhow::bail!(
                "--vision: {} has goal features, not image embeddings (make a vision set with `vocam datagen vision`)",
                data.display()
            ),
            (false, true) => anyhow::bail!(
                "{} is a vision set (image embeddings for goals): give --vision",
                data.display()
            ),
            _ => {}
        }
        anyhow::ensure!(
            !(vision && objective == Objective::Task),
            "--vision trains by regression: the task loss needs the goal, which a vision set does not hold"
        );
        // Relabelled once the set is known to suit the command (a refusal costs no pass).
        if let Some(teacher) = &teacher {
            let mut net = QpNet::load(teacher, &set.meta.spec(), &set.meta.task)
                .with_context(|| format!("the teacher, for data set {}", data.display()))?;
            relabel_with_teacher(&mut set, &mut net)
                .with_context(|| format!("the teacher {}", teacher.display()))?;
            println!(
                "{}: {} samples relabelled by the teacher {}",
                data.display(),
                set.meta.samples,
                teacher.display()
            );
        }
        if objective == Objective::Task {
            anyhow::ensure!(
                hidden == HIDDEN,
                "--hidden is for --objective regression (fine-tuning keeps --init's layers)"
            );
            let init = init.context("--objective task fine-tunes a trained model: give --init")?;
            anyhow::ensure!(
                regression_weight.is_finite()
                    && regression_weight >= 0.0
                    && task_weight.is_finite()
                    && task_weight >= 0.0
                    && regression_weight + task_weight > 0.0,
                "--regression-weight and --task-weight must be >= 0, not both 0"
            );
            let robot = robot_model::Model::from_urdf_file(&urdf)?;
            let planner = planner::config::PlannerConfig::from_file(&planner_config)?;
            let surfaces = planner.support_surfaces()?;
            let start =
                QpNet::load(&init, &set.meta.spec(), &set.meta.task).with_context(|| {
                    format!("the model to fine-tune, for data set {}", data.display())
                })?;
            let cfg = crate::finetune::FineTuneConfig {
                epochs,
                batch_size,
                learning_rate,
                task_weight,
                regression_weight,
                validation_fraction: 0.1,
                seed,
            };
            let bar = indicatif::ProgressBar::new(epochs as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "epoch {pos}/{len} [{bar:30}] {msg} ETA {eta}",
                )
                .expect("constant template")
                .progress_chars("=> "),
            );
            let model = crate::finetune::fine_tune(&start, &set, &robot, surfaces, &cfg, |e| {
                bar.set_message(format!(
                    "validation task loss {:.3}, last-knot distance {:.4} m",
                    e.validation_task_loss, e.validation_final_distance
                ));
                bar.suspend(|| {
                    if e.epoch == 0 {
                        println!(
                            "start: validation task loss {:.4}, last-knot distance {:.4} m, L1 {:.4} (the set's labels: task loss {:.4})",
                            e.validation_task_loss, e.validation_final_distance, e.validation_l1, e.train_task_loss
                        )
                    } else {
                        println!(
                            "epoch {:3}: train task loss {:.4}, validation task loss {:.4}, last-knot distance {:.4} m, L1 {:.4}",
                            e.epoch, e.train_task_loss, e.validation_task_loss, e.validation_final_distance, e.validation_l1
                        )
                    }
                });
                if e.epoch > 0 {
                    bar.inc(1);
                }
            })?;
            bar.finish_and_clear();
            model.save(&out)?;
            println!("{}: fine-tuned from {}", out.display(), init.display());
            return Ok(());
        }
        anyhow::ensure!(
            init.is_none(),
            "--init is for --objective task (regression trains from fresh weights)"
        );
        let cfg = TrainConfig {
            epochs,
            batch_size,
            learning_rate,
            validation_fraction: 0.1,
            seed,
            dropout,
            final_lr_fraction,
            hidden,
        };
        let bar = indicatif::ProgressBar::new(epochs as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("epoch {pos}/{len} [{bar:30}] {msg} ETA {eta}")
                .expect("constant template")
                .progress_chars("=> "),
        );
        let model = train(&set, &cfg, |e| {
            bar.set_message(format!(
                "train L1 {:.4}, validation L1 {:.4}",
                e.train_l1, e.validation_l1
            ));
            // Printed also when the bar is hidden (output not a terminal).
            bar.suspend(|| {
                println!(
                    "epoch {:3}: train L1 {:.4}, validation L1 {:.4}",
                    e.epoch, e.train_l1, e.validation_l1
                )
            });
            bar.inc(1);
        })?;
        bar.finish_and_clear();
        model.save(&out)?;
        println!(
            "{}: {} samples ({} validation), validation L1 {:.4} (normalised), batch-norm folding error {:.1e}",
            out.display(),
            set.meta.samples,
            model.meta.validation_samples,
            model.meta.validation_l1,
            model.meta.fold_error
        );
        Ok(())
    }
}
