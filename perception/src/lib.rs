//! perception: RGB-D frame -> CNN encoder -> image embedding for the vision planner.
//!
//! - [`encoder`]: the encoder's model file, its workspace and the allocation-free
//!   [`encoder::encode`];
//! - [`conv`]: the single-threaded layer kernels it runs on;
//! - [`colour_locator`]: the classical baseline, the cube found by colour and placed by its
//!   depth through the camera model;
//! - [`config`], the settings of `assets/perception.toml`;
//! - [`perception_loop`]: the loop body, [`perception_loop::PerceptionLoop::step`] (frame
//!   in, checks, encode, embedding out);
//! - [`process`]: the process around it (real-time thread, heartbeat, metrics, summary).

pub mod colour_locator;
pub mod config;
pub mod conv;
pub mod encoder;
pub mod perception_loop;
pub mod process;
pub mod target_memory;
