//! planner: the online planner process. QPNet (read from its model file) predicts the
//! trajectory QP's cost from the robot state and the goal; the QP (crate `trajectory-qp`)
//! is solved on it; the plan is checked and published. The offline side (task losses, the
//! bi-level problem, data sets, training) is the `learning` crate; nothing here links a
//! training framework.
//!
//! - [`cli`]: the process's command line and the settings it makes of it.
//! - [`config`]: the planner process's settings (`assets/planner.toml`).
//! - [`goal`]: the three tasks (reach, obstacle, pose), their goals and how a goal is
//!   written into the network's input.
//! - [`input`]: goals from the newest measurements (motion capture, obstacles).
//! - [`mpc`]: one online planning step (QPNet, QP, plan checks), allocation-free.
//! - [`obstacle`]: the arm's clearance from obstacles, which every plan is checked against.
//! - [`planning_loop`]: the loop thread's body ([`planning_loop::PlanningLoop::step`]:
//!   trigger, inputs, refusals, plan, publication), run by the process and by the
//!   allocation test.
//! - [`plausibility`]: the camera planners' goal plausibility check (implausible cube
//!   estimates refused, the last accepted goal held).
//! - [`process`]: the planner process: threads, metrics, refusal lines, heartbeat, summary.
//! - [`qpnet`]: QPNet inference (folded batch norms, plain f32) and its model file.
//! - [`safety`]: the hard Cartesian rows of every plan (table, floor, obstacles, the
//!   links' own pairs) and the QP with them ([`safety::SafeQp`]).

pub mod cli;
pub mod config;
pub mod goal;
pub mod input;
pub mod mpc;
pub mod obstacle;
pub mod planning_loop;
pub mod plausibility;
pub mod process;
pub mod qpnet;
pub mod safety;
pub mod surfaces;
