//! Percentiles of an HdrHistogram, the figures every timing report quotes.

use hdrhistogram::Histogram;
use serde::Serialize;

/// The largest value of a vocam timing histogram (ns): 10 s.
pub const HISTOGRAM_MAX_NS: u64 = 10_000_000_000;

/// An empty histogram with the range every vocam timing uses: 1 ns to
/// [`HISTOGRAM_MAX_NS`], 3 significant digits, not resizing (a value beyond it is refused,
/// never a reallocation on a loop's path).
pub fn histogram() -> Histogram<u64> {
    histogram_up_to(HISTOGRAM_MAX_NS)
}

/// As [`histogram`], up to `max_ns` (an offline run's longer timings).
pub fn histogram_up_to(max_ns: u64) -> Histogram<u64> {
    let mut h = Histogram::new_with_bounds(1, max_ns, 3).expect("bounds of 1 ns and more");
    h.auto(false);
    h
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

/// The largest of `values` and its index (the first, on ties); (0, 0.0) when empty or all
/// are <= 0, e.g. each joint's largest acceleration.
pub fn largest(values: &[f64]) -> (usize, f64) {
    values.iter().enumerate().fold(
        (0, 0.0),
        |best, (i, &v)| if v > best.1 { (i, v) } else { best },
    )
}

/// The largest absolute difference between `a` and `b`, element by element (over the
/// shorter; 0 when empty), e.g. how far one joint vector is from another.
pub fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}
