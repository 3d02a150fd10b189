//! What every process of a stack repeats around its loop, once, so that each process says
//! only what is its own (its loop body, its channels, its counts and its summary):
//! - [`LoopShared`] / [`LoopReceivers`]: what a loop thread hands its main thread without
//!   waiting (its real-time grants, timing samples, events, survived transfers) and the
//!   stop flag;
//! - [`ProcessBuilder`] -> [`LoopProcess`]: the main thread's side: the event log (teed to
//!   the process's own log), the metrics log `<name>.hlog`, the node and the heartbeat,
//!   the loop thread's start and supervision ([`LoopProcess::supervise`], with the
//!   process's [`LoopHooks`]), and the summary `<name>-summary.json`;
//! - [`HeartbeatPort`], [`loop_flags`], [`lock_memory_if`]: the heartbeat and the set-up
//!   flags; the heartbeat also for the processes without a real-time loop (link, view);
//! - [`ProcessLog`]: the event log alone (the recorder's).

mod heartbeat;
mod loop_shared;
mod skeleton;

pub use heartbeat::{HeartbeatPort, lock_memory_if, loop_flags};
pub use loop_shared::{LoopReceivers, LoopShared};
pub use skeleton::{
    LOOP_THREAD_STACK, LoopHooks, LoopProcess, ProcessBuilder, ProcessError, ProcessLog,
    ProcessTotals, spawn_named,
};

/// What a process's main thread uses of the skeleton, with the heartbeat's vocabulary its
/// [`LoopHooks`] fill in: `use realtime::process::prelude::*;`.
pub mod prelude {
    pub use super::{
        LoopHooks, ProcessBuilder, ProcessError, ProcessTotals, lock_memory_if, loop_flags,
        spawn_named,
    };
    pub use crate::MissedDeadlines;
    pub use crate::setup::RealtimeGrants;
    pub use shm_schema::messages::{Heartbeat, command_mode};
}
