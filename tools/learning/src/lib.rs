//! learning: the offline side of the paper's method, from the bi-level problem to trained
//! networks (the vision encoder's training will join it). Nothing here runs in a real-time
//! process; the planner only reads the model files written here.
//!
//! - [`task`]: task losses of the trajectory with analytic gradients (3D and 6D reaching,
//!   and the obstacle barrier on the planner's clearance geometry).
//! - [`bilevel`]: Adam on the QP cost through the differentiable QP, and tasks run in MPC
//!   fashion (the samples of the data set).
//! - [`dataset`]: the QPNet data set file (safetensors + metadata), written atomically.
//! - [`datagen`]: `vocam datagen`, seeded chains of bi-level tasks in parallel (rayon),
//!   interrupt-safe; `sample_goal` for the three tasks.
//! - [`train`]: `vocam train qpnet`, candle training, batch norms folded into the planner's
//!   inference network.
//! - [`finetune`]: fine-tuning a trained QPNet through the QP on the task loss.
//! - [`eval_offline`]: `vocam eval-offline`, QPNet + QP against the bi-level optimiser on
//!   the same random goals.

pub mod bilevel;
pub mod conv_op;
pub mod datagen;
pub mod dataset;
pub mod encoder_train;
pub mod eval_offline;
pub mod finetune;
pub mod image_set;
pub mod task;
pub mod train;
