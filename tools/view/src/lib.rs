//! view: the live browser view of a running stack (`tools/stack up --view`).
//!
//! - [`sample`]: what the page shows, sampled from the channels at display rate;
//! - [`server`]: HTTP for the page and its scripts, a WebSocket for the samples;
//! - [`process`]: the process: checks, the server thread, the sampling loop, heartbeat.
//!
//! The `view` process runs at normal priority on no core of its own and publishes nothing
//! but its heartbeat; stopping it, or a browser that stops reading, never reaches the stack.

pub mod process;
pub mod sample;
pub mod server;
