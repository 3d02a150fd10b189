//! supervisor: runs a stack of vocam processes as a robot cell's operator would, and watches
//! what it does.
//!
//! - [`supervise`]: the stack description (`assets/stack.toml`: `StackSpec`), ordered start
//!   on heartbeats, restart policies with backoff and window, heartbeat timeouts, scheduled
//!   faults from the scenario, the events log and `run.json`, orderly stop, dead-node
//!   cleanup; `status` and `current_pid` for `vocam status` and `vocam kill`.
//! - [`observer`]: the run observer the supervisor polls: per-target outcome,
//!   `tracking.csv`, limit checks and the acceleration after brake releases.
//! - [`soak`]: `vocam soak`, seeded random SIGKILLs; its figures come from the observer.
//! - [`cli`]: the commands `supervise`, `soak`, `status`, `kill`, `report`
//!   ([`cli::StackCommand`]), and `main.rs` the `vocam-stack` binary that runs them.

pub mod cli;
pub mod observer;
pub mod soak;
pub mod supervise;
