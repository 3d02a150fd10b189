//! realtime: what every periodic vocam loop needs from the operating system and nothing
//! else: the monotonic clock, sleeping to an absolute deadline ([`clock`]), a periodic
//! cycle timer that never drifts ([`CycleTimer`]), and cycle-timing histograms
//! ([`CycleStats`]) that record without allocating.

pub mod clock;
mod cycle;
pub mod report;
mod stats;

pub use cycle::{CycleTimer, Wake};
pub use stats::{CycleStats, CycleSummary, Percentiles, percentiles};
