//! Cycle-timing statistics of a periodic loop, in HdrHistograms sized up front (1 ns to 10 s,
//! 3 significant digits) so recording never allocates: wake-up latency (cyclictest's
//! figure: how late a cycle started), the period between consecutive wake-ups, and the
//! compute time of a cycle.

use hdrhistogram::Histogram;
use serde::Serialize;

const MAX_NS: u64 = 10_000_000_000;

#[derive(Debug, Clone)]
pub struct CycleStats {
    pub wake_latency_ns: Histogram<u64>,
    pub period_ns: Histogram<u64>,
    pub compute_ns: Histogram<u64>,
    /// Deadlines skipped because a cycle overran.
    pub missed_deadlines: u64,
    last_wake_ns: Option<u64>,
}

/// Percentiles of one histogram, in nanoseconds.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Percentiles {
    pub count: u64,
    pub min: u64,
    pub p50: u64,
    pub p99: u64,
    pub p99_9: u64,
    pub max: u64,
    pub mean: f64,
}

/// What a loop reports at exit.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CycleSummary {
    pub wake_latency_ns: Percentiles,
    pub period_ns: Percentiles,
    pub compute_ns: Percentiles,
    pub missed_deadlines: u64,
}

fn histogram() -> Histogram<u64> {
    let mut h = Histogram::new_with_bounds(1, MAX_NS, 3).expect("constant bounds are valid");
    h.auto(false);
    h
}

impl Default for CycleStats {
    fn default() -> Self {
        Self::new()
    }
}

impl CycleStats {
    pub fn new() -> Self {
        Self {
            wake_latency_ns: histogram(),
            period_ns: histogram(),
            compute_ns: histogram(),
            missed_deadlines: 0,
            last_wake_ns: None,
        }
    }

    /// Records a wake-up (latency, and period since the previous one). Allocation-free.
    pub fn record_wake(&mut self, wake: &crate::Wake) {
        record(&mut self.wake_latency_ns, wake.latency_ns());
        if let Some(last) = self.last_wake_ns {
            record(&mut self.period_ns, wake.woke_ns.saturating_sub(last));
        }
        self.last_wake_ns = Some(wake.woke_ns);
        self.missed_deadlines += wake.missed;
    }

    /// Records the compute time of one cycle. Allocation-free.
    pub fn record_compute(&mut self, ns: u64) {
        record(&mut self.compute_ns, ns);
    }

    pub fn summary(&self) -> CycleSummary {
        CycleSummary {
            wake_latency_ns: percentiles(&self.wake_latency_ns),
            period_ns: percentiles(&self.period_ns),
            compute_ns: percentiles(&self.compute_ns),
            missed_deadlines: self.missed_deadlines,
        }
    }
}

fn record(h: &mut Histogram<u64>, ns: u64) {
    // Values are clamped into the bounds, so this cannot fail.
    h.saturating_record(ns.clamp(1, MAX_NS));
}

/// Percentiles of a histogram (all zero when it is empty).
pub fn percentiles(h: &Histogram<u64>) -> Percentiles {
    if h.is_empty() {
        return Percentiles {
            count: 0,
            min: 0,
            p50: 0,
            p99: 0,
            p99_9: 0,
            max: 0,
            mean: 0.0,
        };
    }
    Percentiles {
        count: h.len(),
        min: h.min(),
        p50: h.value_at_quantile(0.50),
        p99: h.value_at_quantile(0.99),
        p99_9: h.value_at_quantile(0.999),
        max: h.max(),
        mean: h.mean(),
    }
}

impl std::fmt::Display for Percentiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let us = |ns: u64| ns as f64 / 1000.0;
        write!(
            f,
            "n {} min {:.1} p50 {:.1} p99 {:.1} p99.9 {:.1} max {:.1} us",
            self.count,
            us(self.min),
            us(self.p50),
            us(self.p99),
            us(self.p99_9),
            us(self.max)
        )
    }
}
