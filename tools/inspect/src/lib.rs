//! inspect: looking at the robot and the scene by hand.
//!
//! - [`model_report`]: `vocam model`, everything robot-model computes for one state.
//! - [`snapshot`]: `vocam snapshot`, what the plant's RGB-D camera sees, as a PNG.

pub mod model_report;
pub mod snapshot;
