//! trajectory-qp: the lower-level trajectory QP of the paper, used online (the planner's
//! step) and offline (the bi-level solver behind the data sets).
//!
//! - [`qp`]: the double-integrator trajectory QP, its layout ([`QpSpec`]), its braking
//!   reference ([`BrakingReference`]), the rows that couple the joints ([`CoupledRows`]) and
//!   the cost parameterisation, solved in the full space by clarabel ([`ClarabelQp`], the
//!   reference).
//! - [`condensed`]: the same QP on the accelerations only, split into one box QP per joint
//!   where no coupled row binds, else solved over all accelerations, by an active-set
//!   method into a preallocated workspace ([`CondensedQp::solve_coupled_in`],
//!   allocation-free), and its implicit-differentiation backward pass
//!   ([`CondensedQp::backward_coupled`]).
//! - `active_set`: the one active-set solver both use.

mod active_set;
pub mod condensed;
pub mod qp;

pub use condensed::{ActiveConstraint, CondensedQp, CondensedWorkspace, Constraint};
pub use qp::{
    BrakingReference, ClarabelQp, CoupledRows, KnotBounds, KnotLimits, QpError, QpSpec, StopBounds,
};
