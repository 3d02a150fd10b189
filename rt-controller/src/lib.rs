//! rt-controller: the 1 kHz inverse-dynamics torque loop that tracks the planner's
//! trajectory on the plant, with watchdogs and jitter accounting.
//!
//! - [`config`]: the settings file (gains, watchdogs, real-time set-up), checked by field.
//! - [`controller`]: one control cycle (plan interpolation, control law, watchdogs,
//!   blending), no IPC and no timing, so tests run it against an in-process plant.
//! - [`control_loop`]: the loop thread's body ([`control_loop::ControlLoop::cycle`]: trigger,
//!   newest state and plan, control law, command), run by the process and by the allocation
//!   test.
//! - [`process`]: the process: the real-time loop thread, metrics, events, heartbeat.

pub mod config;
pub mod control_loop;
pub mod controller;
pub mod process;
