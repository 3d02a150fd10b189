//! The QPNet data set on disk: a safetensors file with two f64 tensors and a metadata
//! header.
//! - `inputs` [N, 2 nq + goal width]: the state each sample starts from and its goal's
//!   features, `[q, v, goal]` (see [`crate::goal`]);
//! - `targets` [N, 2 n_vars]: the bi-level solution for it, `[w, x_nom]`;
//! - metadata key `vocam` (JSON, [`DatasetMeta`]): the format tag, the task, the QP's
//!   dimensions and limits, and how the set was generated (seed, settings, counts).
//!
//! Files are written atomically; loading checks the format, the dimensions and the
//! shapes, and every failure names the file.

use std::path::{Path, PathBuf};

use safetensors::SafeTensorError;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use realtime::report::write_atomically;

use planner::goal::TaskKind;
use trajectory_qp::qp::{KnotLimits, QpSpec};

/// The format tag every data-set file carries. v2: targets from the QP with exact
/// integration and knot limits (v1 sets were made on the semi-implicit QP).
pub const DATASET_FORMAT: &str = "vocam.qpnet-dataset/v2";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub format: String,
    /// "reach", "obstacle" or "pose" ([`TaskKind`]).
    pub task: String,
    pub samples: usize,
    pub joints: usize,
    pub steps: usize,
    pub dt: f64,
    pub a_max: Vec<f64>,
    /// The QP's joint limits at the knots (none: unlimited).
    pub knot_limits: Option<KnotLimits>,
    pub seed: u64,
    pub accepted_tasks: usize,
    pub rejected_tasks: usize,
    /// Mean distance of the flange from the goal at the end of accepted tasks (m); none
    /// when the set has no bi-level tasks (a DAgger set's labels: `generation` says how
    /// its rollouts ended). A DAgger set without `--merge` once wrote NaN here, which
    /// JSON holds as null: such files read as none.
    #[serde(default)]
    pub mean_final_distance: Option<f64>,
    /// The run was stopped early (by a signal); the samples are those finished.
    pub interrupted: bool,
    /// The generator's settings, for regeneration.
    pub generation: serde_json::Value,
    /// A vision set: the inputs' goal part is the image embedding of the scene (the
    /// perception encoder's), `[q, v, embedding]`. None: goal features.
    #[serde(default)]
    pub embedding: Option<planner::qpnet::EmbeddingInput>,
}

impl DatasetMeta {
    pub fn spec(&self) -> QpSpec {
        QpSpec {
            joints: self.joints,
            steps: self.steps,
            dt: self.dt,
            a_max: self.a_max.clone(),
            knot_limits: self.knot_limits.clone(),
        }
    }

    pub fn kind(&self) -> Option<TaskKind> {
        TaskKind::parse(&self.task)
    }

    /// 0 for an unknown task (refused at load).
    pub fn input_width(&self) -> usize {
        match (self.kind(), self.embedding) {
            (None, _) => 0,
            (Some(_), Some(e)) => 2 * self.joints + e.width,
            (Some(k), None) => k.input_width(self.joints),
        }
    }

    pub fn target_width(&self) -> usize {
        2 * self.spec().vars()
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub meta: DatasetMeta,
    /// Row-major [samples, input_width].
    pub inputs: Vec<f64>,
    /// Row-major [samples, target_width].
    pub targets: Vec<f64>,
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("cannot read data set {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write data set {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("data set {path} is not a readable safetensors file (truncated or corrupt?): {source}")]
    Corrupt {
        path: PathBuf,
        #[source]
        source: SafeTensorError,
    },
    #[error("data set {path}: cannot encode it as safetensors: {source}")]
    Encode {
        path: PathBuf,
        #[source]
        source: SafeTensorError,
    },
    #[error("data set {path}: its metadata header is not readable: {source}")]
    Metadata {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("data set {path}: tensor '{name}': {source}")]
    Tensor {
        path: PathBuf,
        name: String,
        #[source]
        source: SafeTensorError,
    },
    #[error("data set {path}: {why}")]
    Invalid { path: PathBuf, why: String },
}

fn bytes_of(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

impl Dataset {
    /// Writes the data set to `path` (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), DatasetError> {
        let n = self.meta.samples;
        let inputs = bytes_of(&self.inputs);
        let targets = bytes_of(&self.targets);
        let encode = |source| DatasetError::Encode {
            path: path.to_path_buf(),
            source,
        };
        let views = [
            (
                "inputs",
                TensorView::new(Dtype::F64, vec![n, self.meta.input_width()], &inputs)
                    .map_err(encode)?,
            ),
            (
                "targets",
                TensorView::new(Dtype::F64, vec![n, self.meta.target_width()], &targets)
                    .map_err(encode)?,
            ),
        ];
        let meta = serde_json::to_string(&self.meta).map_err(|source| DatasetError::Metadata {
            path: path.to_path_buf(),
            source,
        })?;
        let header = std::collections::HashMap::from([("vocam".to_string(), meta)]);
        let bytes = safetensors::serialize(views, Some(header)).map_err(encode)?;
        write_atomically(path, &bytes).map_err(|source| DatasetError::Write {
            path: path.to_path_buf(),
            source,
        })
    }

    pub fn load(path: &Path) -> Result<Self, DatasetError> {
        let bytes = std::fs::read(path).map_err(|source| DatasetError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let invalid = |why: String| DatasetError::Invalid {
            path: path.to_path_buf(),
            why,
        };
        let corrupt = |source| DatasetError::Corrupt {
            path: path.to_path_buf(),
            source,
        };
        let tensors = SafeTensors::deserialize(&bytes).map_err(corrupt)?;
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(corrupt)?;
        let meta_json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("vocam"))
            .ok_or_else(|| invalid("no 'vocam' metadata: not a vocam data set".into()))?;
        let meta: DatasetMeta =
            serde_json::from_str(meta_json).map_err(|source| DatasetError::Metadata {
                path: path.to_path_buf(),
                source,
            })?;
        if meta.format != DATASET_FORMAT {
            return Err(invalid(format!(
                "format '{}', this build reads '{DATASET_FORMAT}'",
                meta.format
            )));
        }
        if meta.kind().is_none() {
            return Err(invalid(format!(
                "task '{}' is none of reach, obstacle, pose",
                meta.task
            )));
        }
        meta.spec()
            .validate()
            .map_err(|e| invalid(format!("QP dimensions: {e}")))?;
        let read = |name: &str, width: usize| -> Result<Vec<f64>, DatasetError> {
            let view = tensors
                .tensor(name)
                .map_err(|source| DatasetError::Tensor {
                    path: path.to_path_buf(),
                    name: name.to_string(),
                    source,
                })?;
            if view.dtype() != Dtype::F64 || view.shape() != [meta.samples, width] {
                return Err(invalid(format!(
                    "tensor '{name}' is {:?} {:?}, expected F64 [{}, {width}]",
                    view.dtype(),
                    view.shape(),
                    meta.samples
                )));
            }
            Ok(view
                .data()
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect())
        };
        let inputs = read("inputs", meta.input_width())?;
        let targets = read("targets", meta.target_width())?;
        if inputs.iter().chain(&targets).any(|v| !v.is_finite()) {
            return Err(invalid("NaN or infinite values".into()));
        }
        Ok(Self {
            meta,
            inputs,
            targets,
        })
    }
}
