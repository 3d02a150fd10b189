//! A periodic timer on absolute deadlines: cycle `k` is due at `start + k * period`. When a
//! cycle runs so late that whole periods have passed, the missed deadlines are counted and
//! skipped rather than run back to back (a burst of catch-up cycles is worse for a plant or
//! a controller than one long cycle).

use crate::clock::{monotonic_ns, sleep_until_ns};

/// One wake-up of a [`CycleTimer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wake {
    /// The deadline this cycle was due at.
    pub deadline_ns: u64,
    /// When the thread actually woke up.
    pub woke_ns: u64,
    /// Deadlines skipped because the previous cycle overran them.
    pub missed: u64,
}

impl Wake {
    /// Wake-up latency: how late after its deadline the cycle started.
    pub fn latency_ns(&self) -> u64 {
        self.woke_ns.saturating_sub(self.deadline_ns)
    }
}

#[derive(Debug, Clone)]
pub struct CycleTimer {
    period_ns: u64,
    next_deadline_ns: u64,
}

impl CycleTimer {
    /// A timer whose first deadline is one period from now.
    pub fn new(period_ns: u64) -> Self {
        assert!(period_ns > 0, "period must be positive");
        Self {
            period_ns,
            next_deadline_ns: monotonic_ns() + period_ns,
        }
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Sleeps to the next deadline and reports the wake-up.
    pub fn wait(&mut self) -> Wake {
        let deadline_ns = self.next_deadline_ns;
        sleep_until_ns(deadline_ns);
        let woke_ns = monotonic_ns();
        let behind = woke_ns.saturating_sub(deadline_ns) / self.period_ns;
        self.next_deadline_ns = deadline_ns + (behind + 1) * self.period_ns;
        Wake {
            deadline_ns,
            woke_ns,
            missed: behind,
        }
    }
}

/// Deadlines a loop missed: in all, and the longest run of them without an on-time cycle
/// in between.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct MissedDeadlines {
    pub total: u64,
    pub longest_streak: u64,
    #[serde(skip)]
    current_streak: u64,
}

impl MissedDeadlines {
    /// Figures read back from a report.
    pub fn from_counts(total: u64, longest_streak: u64) -> Self {
        Self {
            total,
            longest_streak,
            current_streak: 0,
        }
    }

    pub fn record(&mut self, wake: &Wake) {
        self.record_count(wake.missed);
    }

    /// Counts `missed` deadlines (0: an on-time cycle, which ends a streak).
    pub fn record_count(&mut self, missed: u64) {
        if missed == 0 {
            self.current_streak = 0;
            return;
        }
        self.total += missed;
        self.current_streak += missed;
        self.longest_streak = self.longest_streak.max(self.current_streak);
    }
}

/// A periodic loop's clock: the [`CycleTimer`], the [`MissedDeadlines`] it accumulates,
/// and the time between consecutive wake-ups. Allocation-free.
#[derive(Debug, Clone)]
pub struct LoopClock {
    timer: CycleTimer,
    missed: MissedDeadlines,
    last_wake_ns: Option<u64>,
}

/// One wake-up of a [`LoopClock`], with its lateness and period.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// How late after its deadline the loop woke up.
    pub latency_ns: u64,
    /// Time since the previous wake-up (none at the first).
    pub period_ns: Option<u64>,
}

impl LoopClock {
    pub fn new(period_ns: u64) -> Self {
        Self {
            timer: CycleTimer::new(period_ns),
            missed: MissedDeadlines::default(),
            last_wake_ns: None,
        }
    }

    /// Sleeps to the next deadline, counts what was missed, and reports the wake-up.
    pub fn wait(&mut self) -> Tick {
        let wake = self.timer.wait();
        self.missed.record(&wake);
        let period_ns = self.last_wake_ns.map(|last| wake.woke_ns - last);
        self.last_wake_ns = Some(wake.woke_ns);
        Tick {
            latency_ns: wake.latency_ns(),
            period_ns,
        }
    }

    /// The deadlines missed so far.
    pub fn missed(&self) -> MissedDeadlines {
        self.missed
    }
}
