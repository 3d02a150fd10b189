//! planner: QPNet -> QP -> plan. The lower-level trajectory QP of the paper and its
//! differentiation, the task losses and the bi-level problem behind the data set, the
//! network, and the planner process that runs them online.
//!
//! - [`config`]: the planner process's settings (`assets/planner.toml`).
//! - [`mpc`]: one online planning step (QPNet, QP, plan checks), allocation-free.
//! - [`process`]: the planner process: triggers, refusals, publication, metrics.
//! - [`qp`]: the double-integrator trajectory QP and its cost parameterisation, solved by
//!   clarabel in the full space ([`qp::ClarabelQp`]).
//! - [`condensed`]: the same QP on the accelerations only, solved exactly by an active-set
//!   method, and its implicit-differentiation backward pass.
//! - [`bilevel`]: Adam on the QP cost through the differentiable QP, and tasks run in
//!   MPC fashion (the samples of the data set).
//! - [`dataset`]: the QPNet data set file (safetensors + metadata), written atomically.
//! - [`goal`]: the three tasks (reach, obstacle, pose), their goals and how a goal is
//!   written into the network's input.
//! - [`qpnet`]: the network (candle for training; folded batch norms and plain f32 for
//!   inference), saved as safetensors with metadata checked at load.
//! - [`task`]: task losses of the trajectory with analytic gradients (3D and 6D reaching,
//!   and the obstacle barrier).

pub mod bilevel;
pub mod condensed;
pub mod config;
pub mod dataset;
pub mod goal;
pub mod mpc;
pub mod process;
pub mod qp;
pub mod qpnet;
pub mod task;
