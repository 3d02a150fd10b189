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

use std::path::Path;

use serde::{Deserialize, Serialize};
use tensor_file::{TensorFileError, TensorReader, TensorWriter};

use planner::goal::TaskKind;
use trajectory_qp::qp::QpSpec;

/// The format tag every data-set file carries. v2: targets from the QP with exact
/// integration and knot limits (v1 sets were made on the semi-implicit QP).
pub const DATASET_FORMAT: &str = "vocam.qpnet-dataset/v2";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub format: String,
    /// "reach", "obstacle" or "pose" ([`TaskKind`]).
    pub task: String,
    pub samples: usize,
    /// The QP it was made for (its fields at the top level of the metadata).
    #[serde(flatten)]
    pub qp: QpSpec,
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
    /// The header of an empty `task` set made on the QP `spec` from `seed`: no samples,
    /// no bi-level tasks, no generator settings, goal features.
    pub fn new(task: &str, spec: &QpSpec, seed: u64) -> Self {
        Self {
            format: DATASET_FORMAT.to_string(),
            task: task.to_string(),
            samples: 0,
            qp: spec.clone(),
            seed,
            accepted_tasks: 0,
            rejected_tasks: 0,
            mean_final_distance: None,
            interrupted: false,
            generation: serde_json::Value::Null,
            embedding: None,
        }
    }

    pub fn spec(&self) -> QpSpec {
        self.qp.clone()
    }

    pub fn kind(&self) -> Option<TaskKind> {
        TaskKind::parse(&self.task)
    }

    /// 0 for an unknown task (refused at load).
    pub fn input_width(&self) -> usize {
        match (self.kind(), self.embedding) {
            (None, _) => 0,
            (Some(_), Some(e)) => 2 * self.qp.joints + e.width,
            (Some(k), None) => k.input_width(self.qp.joints),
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

/// Why a data set file could not be read or written (its `Invalid`: what it holds is not valid).
pub type DatasetError = TensorFileError;

/// What a data set is called in errors.
const WHAT: &str = "data set";

impl Dataset {
    /// Writes the data set to `path` (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), DatasetError> {
        let n = self.meta.samples;
        TensorWriter::new()
            .f64("inputs", vec![n, self.meta.input_width()], &self.inputs)
            .f64("targets", vec![n, self.meta.target_width()], &self.targets)
            .write(WHAT, path, &self.meta)?;
        Ok(())
    }

    pub fn load(path: &Path) -> Result<Self, DatasetError> {
        let invalid = TensorFileError::invalid(WHAT, path);
        let mut file = TensorReader::open(WHAT, path)?;
        let meta: DatasetMeta = file.metadata()?;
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
        let inputs = file.f64("inputs", &[meta.samples, meta.input_width()])?;
        let targets = file.f64("targets", &[meta.samples, meta.target_width()])?;
        Ok(Self {
            meta,
            inputs,
            targets,
        })
    }
}
