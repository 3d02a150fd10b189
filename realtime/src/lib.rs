//! realtime: what every periodic vocam loop needs from the operating system and nothing
//! else: the monotonic clock and sleeping to an absolute deadline ([`clock`]), a periodic
//! cycle timer that never drifts ([`CycleTimer`]), the real-time set-up of a loop thread
//! ([`setup`]: memory lock, pinning, SCHED_FIFO), and timing metrics recorded off the
//! loop and saved as interval logs ([`metrics`]), and the event log every process keeps in
//! its run folder ([`events`]); reading a settings file with its path in every error
//! ([`settings`]); and what the commands share ([`cli`]: JSON figures to a
//! named file, the debug-build warning, the folder of sibling binaries, every process's
//! `StackArgs`, `LoopArgs` and `main`); and what every process repeats around its loop
//! ([`process`]: its heartbeat, its memory lock).

pub mod alloc_count;
pub mod cli;
pub mod clock;
mod cycle;
pub mod events;
pub mod metrics;
pub mod process;
pub mod report;
pub mod settings;
pub mod setup;
mod stats;

pub use cycle::{CycleTimer, LoopClock, MissedDeadlines, Tick, Wake};
pub use stats::{
    HISTOGRAM_MAX_NS, Percentiles, histogram, histogram_up_to, largest, max_abs_diff, percentiles,
};
