//! Kinematics and dynamics of a fixed-base serial or tree robot parsed from a URDF.
//!
//! The design follows Pinocchio and MuJoCo: an immutable [`Model`] built once from the robot
//! description, a preallocated [`Data`] workspace made from it, and algorithms as plain
//! functions named after what they compute ([`forward_kinematics`], [`frame_jacobian`],
//! [`rnea`], [`crba`], ...). Once a `Data` exists none of the algorithms allocates, so they can
//! run inside the 1 kHz controller cycle and the planner's hot loop.
//!
//! Conventions:
//! - Joint vectors (`q`, `v`, `a`, `tau`) are ordered like the joints of the model, which is
//!   the depth-first order of the URDF tree from its root (for a chain, base to tip).
//! - Spatial vectors and Jacobian rows are ordered `[linear; angular]` (as in Pinocchio).
//! - The frame Jacobian is "world aligned": it maps joint velocities to the linear velocity
//!   of the frame's origin and the angular velocity of the frame, both expressed in world
//!   axes (Pinocchio's `LOCAL_WORLD_ALIGNED`).
//! - "World" is the frame of the URDF's root link; the root is fixed (no floating base).

mod dynamics;
mod error;
mod kinematics;
mod model;
mod pose;
mod urdf;

pub use dynamics::{crba, gravity_torques, rnea, rnea_with_damping};
pub use error::ModelError;
pub use kinematics::{
    forward_kinematics, frame_jacobian, frame_linear_velocity_dq, frame_velocity,
};
pub use model::{Body, Collision, Data, Frame, FrameId, JointLimits, Model, Shape};
pub use pose::{Pose, Twist, pose_error, rotation_angle, se3_exp, se3_log, se3_log_jacobian};

/// A 6 x nv Jacobian, rows `[linear; angular]`.
pub type Jacobian = nalgebra::Matrix6xX<f64>;
