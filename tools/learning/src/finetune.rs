//! Fine-tuning a trained QPNet through the QP on the task loss itself: for each sample's
//! state and goal, the network's cost `(w, x_nom)` is solved by the planner's QP, the
//! solution is scored by the task loss of the bi-level problem (the same loss the expert
//! minimises: reaching or pose, the obstacle barrier, the surfaces' barrier), and the
//! loss's gradient reaches the network through the QP's implicit differentiation
//! (`CondensedQp::backward`). Regression on the expert's `(w, x_nom)` asks the network for
//! one of many costs that solve the task equally well (the optimum is not unique, and the
//! expert starts each solve from random weights); the task loss asks only for a cost whose
//! plan does the task. An optional L1 term on the labels keeps the cost near the expert's.
//!
//! The network is trained as the planner runs it (batch norms folded, no dropout), starting
//! from a trained model; its normalisation is kept.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Linear, Module, Optimizer};
use planner::goal::{Goal, TaskKind};
use planner::qpnet::{Dense, QpNet};
use planner::safety::{SafeQp, SafetySettings};
use planner::surfaces::SupportSurfaces;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rayon::prelude::*;
use robot_model::Model;
use trajectory_qp::qp::QpSpec;

use crate::bilevel::TaskLoss;
use crate::dataset::Dataset;
use crate::train::TrainError;

/// How to fine-tune.
#[derive(Debug, Clone, PartialEq)]
pub struct FineTuneConfig {
    pub epochs: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    /// Weight of the task loss (0: regression alone, and no QP is solved in training).
    pub task_weight: f64,
    /// Weight of the L1 regression on the labels (normalised), beside the task loss.
    pub regression_weight: f64,
    pub validation_fraction: f64,
    pub seed: u64,
}

impl Default for FineTuneConfig {
    fn default() -> Self {
        Self {
            epochs: 20,
            batch_size: 256,
            learning_rate: 1e-4,
            task_weight: 1.0,
            regression_weight: 0.0,
            validation_fraction: 0.1,
            seed: 1,
        }
    }
}

/// One epoch's figures. Epoch 0 is the start: its `train_task_loss` is the expert's, the
/// median task loss of the labels' costs on the validation samples. Validation losses are
/// medians: the surfaces' exponential barrier makes a few states' losses astronomical
/// (states the closed loop visited near the table), which would swamp a mean.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FineTuneEpoch {
    pub epoch: usize,
    /// Mean task loss of the network's plans over the training samples (before each step).
    pub train_task_loss: f64,
    /// On the validation samples: the median task loss, and the mean distance of the
    /// flange at the plan's last knot from the goal (m).
    pub validation_task_loss: f64,
    pub validation_final_distance: f64,
    /// L1 of the normalised outputs against the labels (as `vocam train qpnet` reports).
    pub validation_l1: f64,
}

/// The task loss of the QP's plan for one sample's cost, and its gradient with respect to
/// the cost `[w, x_nom]` (into `grad`); also the distance at the last knot. None: the QP
/// failed (the sample is left out of the step).
pub fn task_loss_through_qp(
    model: &Model,
    qp: &mut SafeQp,
    surfaces: SupportSurfaces,
    kind: TaskKind,
    input: &[f64],
    cost: &[f64],
    grad: &mut [f64],
) -> Option<(f64, f64)> {
    let (nq, n) = (qp.spec().joints, qp.spec().vars());
    let (q, rest) = input.split_at(nq);
    let (v, features) = rest.split_at(nq);
    let goal = Goal::from_features(kind, features);
    let mut task = TaskLoss::for_goal(&goal, model, surfaces).ok()?;
    let (w, x_nom) = cost.split_at(n);
    qp.cartesian.set_surfaces(surfaces);
    qp.solve(model, q, v, w, x_nom, task.obstacles()).ok()?;
    let solution = &qp.ws.solution;
    let spec = qp.spec();
    let mut dl_dx = vec![0.0; n];
    let loss = task.loss_and_gradient(model, spec, &solution.x, &mut dl_dx);
    let g = qp.backward(w, x_nom, &dl_dx);
    let spec = qp.spec();
    let solution = &qp.ws.solution;
    grad[..n].copy_from_slice(&g.w);
    grad[n..2 * n].copy_from_slice(&g.x_nom);
    let qi = spec.q(spec.steps, 0);
    let distance = task.reach.distance(model, &solution.x[qi..qi + nq]);
    Some((loss, distance))
}

struct TunedNet {
    weights: Vec<Var>,
    biases: Vec<Var>,
}

impl TunedNet {
    fn from_layers(layers: &[Dense], device: &Device) -> candle_core::Result<Self> {
        let mut weights = Vec::new();
        let mut biases = Vec::new();
        for l in layers {
            weights.push(Var::from_tensor(&Tensor::from_vec(
                l.weight.clone(),
                (l.rows, l.cols),
                device,
            )?)?);
            biases.push(Var::from_tensor(&Tensor::from_vec(
                l.bias.clone(),
                l.rows,
                device,
            )?)?);
        }
        Ok(Self { weights, biases })
    }

    fn vars(&self) -> Vec<Var> {
        self.weights.iter().chain(&self.biases).cloned().collect()
    }

    /// SiLU after every layer but the last, as [`QpNet`] runs it.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let last = self.weights.len() - 1;
        let mut h = x.clone();
        for (k, (w, b)) in self.weights.iter().zip(&self.biases).enumerate() {
            h = Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone())).forward(&h)?;
            if k < last {
                h = candle_nn::ops::silu(&h)?;
            }
        }
        Ok(h)
    }

    fn layers(&self) -> candle_core::Result<Vec<Dense>> {
        self.weights
            .iter()
            .zip(&self.biases)
            .map(|(w, b)| {
                let (rows, cols) = w.dims2()?;
                Ok(Dense {
                    weight: w.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?,
                    bias: b.to_dtype(DType::F32)?.to_vec1::<f32>()?,
                    rows,
                    cols,
                })
            })
            .collect()
    }
}

/// Task losses, gradients and distances of a batch (rows of `inputs`), in parallel.
#[allow(clippy::too_many_arguments)]
fn batch_task_loss(
    model: &Model,
    spec: &QpSpec,
    surfaces: SupportSurfaces,
    kind: TaskKind,
    net: &QpNet,
    data: &Dataset,
    rows: &[usize],
    predicted: &[Vec<f32>],
) -> Vec<Option<(f64, f64, Vec<f64>)>> {
    let (iw, ow) = (data.meta.input_width(), data.meta.target_width());
    let norm = net.normalisation();
    rows.par_iter()
        .zip(predicted)
        .map_init(
            || safe_qp(model, spec, surfaces),
            |qp, (&r, p)| {
                let qp = qp.as_mut()?;
                let cost: Vec<f64> = p
                    .iter()
                    .enumerate()
                    .map(|(k, y)| (y * norm.target_std[k] + norm.target_mean[k]) as f64)
                    .collect();
                let mut grad = vec![0.0; ow];
                let input = &data.inputs[r * iw..(r + 1) * iw];
                task_loss_through_qp(model, qp, surfaces, kind, input, &cost, &mut grad).map(
                    |(loss, distance)| {
                        // To the network's (normalised) output.
                        for (k, g) in grad.iter_mut().enumerate() {
                            *g *= norm.target_std[k] as f64;
                        }
                        (loss, distance, grad)
                    },
                )
            },
        )
        .collect()
}

/// The planner's QP with its Cartesian rows (the default margins), as the labels were
/// made; `None` if it cannot be set up (the samples are then left out).
fn safe_qp(model: &Model, spec: &QpSpec, surfaces: SupportSurfaces) -> Option<SafeQp> {
    SafeQp::new(model, spec.clone(), surfaces, SafetySettings::default()).ok()
}

/// Fine-tunes `init` on `data`'s states and goals (see the module doc); `on_epoch` sees
/// each epoch's figures. Returns the tuned model (its metadata records the fine-tuning).
pub fn fine_tune(
    init: &QpNet,
    data: &Dataset,
    model: &Model,
    surfaces: SupportSurfaces,
    cfg: &FineTuneConfig,
    mut on_epoch: impl FnMut(&FineTuneEpoch),
) -> Result<QpNet, TrainError> {
    let meta = &data.meta;
    let kind = meta.kind().expect("a loaded data set names a known task");
    let (iw, ow) = (meta.input_width(), meta.target_width());
    let n = meta.samples;
    if n < 4 {
        return Err(TrainError::TooFewSamples(n));
    }
    let spec: QpSpec = init.spec();
    SafeQp::new(model, spec.clone(), surfaces, SafetySettings::default())
        .map_err(|e| TrainError::Qp(e.to_string()))?;
    let norm = init.normalisation();
    let device = Device::Cpu;
    let net = TunedNet::from_layers(init.layers(), &device)?;
    let mut opt = crate::train::adam(net.vars(), cfg.learning_rate)?;
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = StdRng::seed_from_u64(cfg.seed);
    order.shuffle(&mut rng);
    let n_val = ((n as f64 * cfg.validation_fraction).round() as usize).clamp(1, n - 2);
    let (val_rows, train_rows) = order.split_at(n_val);
    let mut train_rows = train_rows.to_vec();
    let normalised = |rows: &[usize], src: &[f64], width: usize, mean: &[f32], std: &[f32]| {
        let mut v = Vec::with_capacity(rows.len() * width);
        for &r in rows {
            for c in 0..width {
                v.push((src[r * width + c] as f32 - mean[c]) / std[c]);
            }
        }
        v
    };
    let inputs_of = |rows: &[usize]| {
        Tensor::from_vec(
            normalised(rows, &data.inputs, iw, &norm.input_mean, &norm.input_std),
            (rows.len(), iw),
            &device,
        )
    };
    let labels_of = |rows: &[usize]| {
        Tensor::from_vec(
            normalised(rows, &data.targets, ow, &norm.target_mean, &norm.target_std),
            (rows.len(), ow),
            &device,
        )
    };
    let mut current = init.clone();
    let evaluate = |net: &TunedNet, current: &QpNet| -> Result<(f64, f64, f64), TrainError> {
        let (mut losses, mut distance_sum) = (Vec::new(), 0.0);
        let mut l1 = (0.0, 0usize);
        for chunk in val_rows.chunks(cfg.batch_size.max(2)) {
            let pred = net.forward(&inputs_of(chunk)?)?;
            let y = labels_of(chunk)?;
            l1.0 += (&pred - &y)?.abs()?.sum_all()?.to_scalar::<f32>()? as f64;
            l1.1 += chunk.len() * ow;
            let predicted = pred.to_vec2::<f32>()?;
            for (loss, distance, _) in batch_task_loss(
                model, &spec, surfaces, kind, current, data, chunk, &predicted,
            )
            .into_iter()
            .flatten()
            {
                losses.push(loss);
                distance_sum += distance;
            }
        }
        let k = losses.len().max(1) as f64;
        Ok((median(losses), distance_sum / k, l1.0 / l1.1.max(1) as f64))
    };
    // Before any step: the network as it starts, and the expert's own costs (the labels).
    let (start_loss, start_distance, start_l1) = evaluate(&net, &current)?;
    let labels = val_rows
        .par_iter()
        .map_init(
            || safe_qp(model, &spec, surfaces),
            |qp, &r| {
                let mut grad = vec![0.0; ow];
                task_loss_through_qp(
                    model,
                    qp.as_mut()?,
                    surfaces,
                    kind,
                    &data.inputs[r * iw..(r + 1) * iw],
                    &data.targets[r * ow..(r + 1) * ow],
                    &mut grad,
                )
            },
        )
        .flatten()
        .collect::<Vec<_>>();
    on_epoch(&FineTuneEpoch {
        epoch: 0,
        train_task_loss: median(labels.iter().map(|l| l.0).collect()),
        validation_task_loss: start_loss,
        validation_final_distance: start_distance,
        validation_l1: start_l1,
    });
    for epoch in 1..=cfg.epochs {
        train_rows.shuffle(&mut rng);
        let (mut loss_sum, mut count) = (0.0, 0usize);
        for chunk in train_rows.chunks(cfg.batch_size.max(2)) {
            let x = inputs_of(chunk)?;
            let pred = net.forward(&x)?;
            let mut objective = Tensor::zeros((), DType::F32, &device)?;
            if cfg.task_weight > 0.0 {
                let predicted = pred.to_vec2::<f32>()?;
                let results = batch_task_loss(
                    model, &spec, surfaces, kind, &current, data, chunk, &predicted,
                );
                let used = results.iter().filter(|r| r.is_some()).count().max(1) as f64;
                let mut g = vec![0.0f32; chunk.len() * ow];
                for (i, r) in results.iter().enumerate() {
                    if let Some((loss, _, grad)) = r {
                        loss_sum += loss;
                        count += 1;
                        for (k, gk) in grad.iter().enumerate() {
                            g[i * ow + k] = (cfg.task_weight * gk / used) as f32;
                        }
                    }
                }
                // A surrogate whose gradient with respect to the output is the task loss's.
                let g = Tensor::from_vec(g, (chunk.len(), ow), &device)?;
                objective = (&pred * &g)?.sum_all()?;
            }
            if cfg.regression_weight > 0.0 {
                let y = labels_of(chunk)?;
                let l1 = (&pred - &y)?.abs()?.mean_all()?;
                objective = (objective + (l1 * cfg.regression_weight)?)?;
            }
            opt.backward_step(&objective)?;
        }
        current = QpNet::from_parts(current.meta.clone(), net.layers()?, norm.clone());
        let (validation_task_loss, validation_final_distance, validation_l1) =
            evaluate(&net, &current)?;
        on_epoch(&FineTuneEpoch {
            epoch,
            train_task_loss: loss_sum / count.max(1) as f64,
            validation_task_loss,
            validation_final_distance,
            validation_l1,
        });
    }
    let mut tuned = QpNet::from_parts(init.meta.clone(), net.layers()?, norm);
    tuned.meta.refinements.push(format!(
        "fine-tuned: {} epochs, {} samples ({} validation), batch {}, learning rate {}, task-loss weight {}, regression weight {}, seed {}",
        cfg.epochs,
        n - n_val,
        n_val,
        cfg.batch_size,
        cfg.learning_rate,
        cfg.task_weight,
        cfg.regression_weight,
        cfg.seed
    ));
    Ok(tuned)
}

/// The median of `values` (0 when empty).
fn median(mut values: Vec<f64>) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}
