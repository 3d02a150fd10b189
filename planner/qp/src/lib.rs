//! trajectory-qp: the lower-level trajectory QP of the paper, used online (the planner's
//! step) and offline (the bi-level solver behind the data sets).
//!
//! - [`qp`]: the double-integrator trajectory QP, its layout ([`QpSpec`]) and cost
//!   parameterisation, solved in the full space by clarabel ([`ClarabelQp`], the reference).
//! - [`condensed`]: the same QP on the accelerations only, split into one box QP per joint
//!   and solved exactly by an active-set method into a preallocated workspace
//!   ([`CondensedQp::solve_in`], allocation-free), and its implicit-differentiation
//!   backward pass ([`CondensedQp::backward`]).

pub mod condensed;
pub mod qp;

pub use condensed::{ActiveConstraint, CondensedQp, CondensedWorkspace, Constraint};
pub use qp::{ClarabelQp, KnotBounds, KnotLimits, QpError, QpSpec};
