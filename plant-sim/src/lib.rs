//! plant-sim: the simulated KUKA LBR iiwa 14 and its world, on MuJoCo, behaving like a
//! torque-controlled arm behind its real-time interface.
//!
//! - [`scene`]: the world (URDF plus floor, table, target cube, obstacle, camera) and the
//!   sensor and plant settings, from TOML.
//! - [`scenario`]: scripted or seeded-random target motion, obstacle and pushes over time.
//! - [`plant`]: one physics step with command checks and brakes (no IPC, no timing).
//! - [`mocap`]: the emulated motion-capture system (rate, noise, latency).
//! - [`camera`]: the ray-cast RGB-D camera.
//! - [`mailbox`]: hands scene snapshots from the physics thread to the render thread.
//! - [`physics_loop`]: the bodies of the loop threads ([`physics_loop::PhysicsLoop::step`],
//!   [`physics_loop::render_pending`]), run by the process and by the allocation test.
//! - [`process`]: the process: threads, channels, heartbeat, logs, exit report.
//!
//! Without the `simulation` feature (on by default) only what needs no MuJoCo is built:
//! [`scene`]'s description, [`scenario`] and [`mocap`]. The supervisor reads scenarios
//! and their faults that way, without linking MuJoCo.

#[cfg(feature = "simulation")]
pub mod camera;
#[cfg(feature = "simulation")]
pub mod mailbox;
pub mod mocap;
#[cfg(feature = "simulation")]
pub mod physics_loop;
#[cfg(feature = "simulation")]
pub mod plant;
#[cfg(feature = "simulation")]
pub mod process;
pub mod scenario;
pub mod scene;
