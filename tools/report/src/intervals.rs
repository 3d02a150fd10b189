//! Reading the processes' HdrHistogram interval logs (`*.hlog`, one interval a second per
//! metric): per-interval histograms with their Unix start times, and whole-run totals.

use std::path::Path;

use anyhow::Context;
use base64::prelude::*;
use hdrhistogram::Histogram;
use hdrhistogram::serialization::Deserializer;
use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};

pub use realtime::histogram;

/// The histograms of metric `tag` in an interval log, each with its interval's start in
/// Unix seconds (the log's base time plus the interval's offset).
pub fn read_intervals(path: &Path, tag: &str) -> anyhow::Result<Vec<(f64, Histogram<u64>)>> {
    let text = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let mut decoder = Deserializer::new();
    let mut base_s = 0.0;
    let mut intervals = Vec::new();
    for entry in IntervalLogIterator::new(&text) {
        let entry = entry.map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))?;
        match entry {
            LogEntry::BaseTime(t) => base_s = t.as_secs_f64(),
            LogEntry::Interval(h) if h.tag().is_some_and(|t| t.as_str() == tag) => {
                let bytes = BASE64_STANDARD.decode(h.encoded_histogram())?;
                let interval: Histogram<u64> = decoder
                    .deserialize(&mut bytes.as_slice())
                    .map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))?;
                intervals.push((base_s + h.start_timestamp().as_secs_f64(), interval));
            }
            _ => {}
        }
    }
    Ok(intervals)
}

/// Metric `tag` over the whole interval log.
pub fn read_total(path: &Path, tag: &str) -> anyhow::Result<Histogram<u64>> {
    let mut total = histogram();
    for (_, interval) in read_intervals(path, tag)? {
        total.add(&interval)?;
    }
    Ok(total)
}
