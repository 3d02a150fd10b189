//! Timing metrics of a real-time loop, recorded off its critical path and saved as they go.
//!
//! The loop sends one fixed-size sample per cycle (`[u64; N]`, one value per metric,
//! [`NO_VALUE`] where a metric has nothing this cycle) through a bounded channel it only
//! `try_send`s to; a housekeeping thread owns a [`MetricsLog`], records the samples into
//! HdrHistograms and, once per interval (a second), appends each metric's interval
//! histogram to an HdrHistogram interval log (the standard `.hlog` text format, one line per
//! metric and interval, tagged with the metric's name; readable with HdrHistogram's
//! HistogramLogProcessor or `hdrhistogram::serialization::interval_log`). A killed process
//! loses at most the interval in progress. Totals stay in memory for the exit summary.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use hdrhistogram::Histogram;
use hdrhistogram::serialization::interval_log::{
    IntervalLogWriterBuilder, IntervalLogWriterError, Tag,
};
use hdrhistogram::serialization::{V2DeflateSerializeError, V2DeflateSerializer};

use crate::stats::{HISTOGRAM_MAX_NS, histogram};
use crate::{Percentiles, percentiles};

/// A sample entry without a value this cycle.
pub const NO_VALUE: u64 = u64::MAX;

#[derive(Debug, thiserror::Error)]
pub enum MetricsLogError {
    #[error("cannot write the metrics log {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot encode a histogram for {path}: {source}")]
    Encode {
        path: PathBuf,
        #[source]
        source: IntervalLogWriterError<V2DeflateSerializeError>,
    },
}

pub struct MetricsLog<const N: usize> {
    names: [&'static str; N],
    interval: [Histogram<u64>; N],
    total: [Histogram<u64>; N],
    file: Option<(PathBuf, File)>,
    log_start: Instant,
    interval_start: Instant,
    serializer: V2DeflateSerializer,
}

impl<const N: usize> MetricsLog<N> {
    /// A log of the metrics `names` (values in ns), written to `path` if given (created or
    /// truncated; its header names the metrics and the process).
    pub fn create(
        path: Option<&Path>,
        names: [&'static str; N],
        comment: &str,
    ) -> Result<Self, MetricsLogError> {
        let now = SystemTime::now();
        let file = match path {
            Some(path) => {
                let io = |source| MetricsLogError::Io {
                    path: path.to_path_buf(),
                    source,
                };
                let mut file = File::create(path).map_err(io)?;
                let mut header = Vec::new();
                let mut serializer = V2DeflateSerializer::new();
                let mut builder = IntervalLogWriterBuilder::new();
                builder
                    .add_comment(comment)
                    .add_comment(&format!("metrics (ns): {}", names.join(", ")))
                    .with_start_time(now)
                    .with_base_time(now);
                builder
                    .begin_log_with(&mut header, &mut serializer)
                    .map_err(io)?;
                file.write_all(&header).map_err(io)?;
                file.flush().map_err(io)?;
                Some((path.to_path_buf(), file))
            }
            None => None,
        };
        let start = Instant::now();
        Ok(Self {
            names,
            interval: std::array::from_fn(|_| histogram()),
            total: std::array::from_fn(|_| histogram()),
            file,
            log_start: start,
            interval_start: start,
            serializer: V2DeflateSerializer::new(),
        })
    }

    /// Records one cycle's sample (values in ns; [`NO_VALUE`] entries are skipped).
    pub fn record(&mut self, sample: &[u64; N]) {
        for (k, &value) in sample.iter().enumerate() {
            if value != NO_VALUE {
                let v = value.clamp(1, HISTOGRAM_MAX_NS);
                self.interval[k].saturating_record(v);
                self.total[k].saturating_record(v);
            }
        }
    }

    /// Whether the current interval has lasted `length` or more.
    pub fn interval_due(&self, length: Duration) -> bool {
        self.interval_start.elapsed() >= length
    }

    /// Appends the current interval's histograms to the log file (flushed) and starts a new
    /// interval.
    pub fn write_interval(&mut self) -> Result<(), MetricsLogError> {
        let now = Instant::now();
        let start = self.interval_start - self.log_start;
        let length = now - self.interval_start;
        if let Some((path, file)) = &mut self.file {
            let mut buf = Vec::new();
            {
                let mut writer = IntervalLogWriterBuilder::new()
                    .begin_log_with(&mut buf, &mut self.serializer)
                    .map_err(|source| MetricsLogError::Io {
                        path: path.clone(),
                        source,
                    })?;
                for (name, h) in self.names.iter().zip(&self.interval) {
                    writer
                        .write_histogram(h, start, length, Tag::new(name))
                        .map_err(|source| MetricsLogError::Encode {
                            path: path.clone(),
                            source,
                        })?;
                }
            }
            let io = |source| MetricsLogError::Io {
                path: path.clone(),
                source,
            };
            file.write_all(&buf).map_err(io)?;
            file.flush().map_err(io)?;
        }
        for h in &mut self.interval {
            h.reset();
        }
        self.interval_start = now;
        Ok(())
    }

    /// Percentiles of every metric over the whole run.
    pub fn summary(&self) -> Vec<(&'static str, Percentiles)> {
        self.names
            .iter()
            .zip(&self.total)
            .map(|(name, h)| (*name, percentiles(h)))
            .collect()
    }
}

/// The counters that are not zero, with their reasons (a process's summary of what it
/// refused or skipped, by reason).
pub fn nonzero_counts(
    reasons: &[&'static str],
    counters: &[std::sync::atomic::AtomicU64],
) -> Vec<(&'static str, u64)> {
    reasons
        .iter()
        .zip(counters)
        .map(|(r, c)| (*r, c.load(std::sync::atomic::Ordering::Relaxed)))
        .filter(|(_, c)| *c > 0)
        .collect()
}

/// A process's rate-limited refusal lines: for each reason whose counter grew since
/// `logged` (the counts last logged, updated here), one line "N {what}: {reason} (M in all)".
/// Called by a process's main thread once a second, off the real-time path.
pub fn log_grown_counts(
    what: &str,
    reasons: &[&str],
    counters: &[std::sync::atomic::AtomicU64],
    logged: &mut [u64],
    log: &mut dyn FnMut(&str),
) {
    for ((reason, counter), seen) in reasons.iter().zip(counters).zip(logged) {
        let now = counter.load(std::sync::atomic::Ordering::Relaxed);
        if now > *seen {
            log(&format!("{} {what}: {reason} ({now} in all)", now - *seen));
            *seen = now;
        }
    }
}

/// One count's rate-limited line: if `counter` grew since `logged` (the count last logged,
/// updated here), "N {what} (M in all)". Off the real-time path, like [`log_grown_counts`].
pub fn log_grown_count(
    what: &str,
    counter: &std::sync::atomic::AtomicU64,
    logged: &mut u64,
    log: &mut dyn FnMut(&str),
) {
    let now = counter.load(std::sync::atomic::Ordering::Relaxed);
    if now > *logged {
        log(&format!("{} {what} ({now} in all)", now - *logged));
        *logged = now;
    }
}

/// Declares a table of names, `TABLE: [&str; N]` (a loop's metrics, a process's refusal
/// reasons), and for each entry a `usize` constant holding its index: the names and the
/// indices a loop counts or times by are written once, side by side, and cannot drift
/// apart. Each entry is `INDEX => name,` with its own doc and visibility.
///
/// ```
/// realtime::name_table! {
///     /// Why a frame was skipped.
///     pub const REASONS = [
///         /// Older than the limit.
///         TOO_OLD => "frame too old",
///         pub WRONG_SIZE => "image of the wrong size",
///     ];
/// }
/// assert_eq!(REASONS[WRONG_SIZE], "image of the wrong size");
/// assert_eq!((TOO_OLD, REASONS.len()), (0, 2));
/// ```
#[macro_export]
macro_rules! name_table {
    (@count) => { 0usize };
    (@count $head:ident $($tail:ident)*) => { 1usize + $crate::name_table!(@count $($tail)*) };
    (@indices $n:expr; ) => {};
    (@indices $n:expr; $(#[$meta:meta])* $index_vis:vis $index:ident, $($rest:tt)*) => {
        $(#[$meta])*
        $index_vis const $index: usize = $n;
        $crate::name_table!(@indices $n + 1usize; $($rest)*);
    };
    (
        $(#[$table_meta:meta])*
        $table_vis:vis const $table:ident = [
            $( $(#[$meta:meta])* $index_vis:vis $index:ident => $name:expr, )+
        ];
    ) => {
        $(#[$table_meta])*
        $table_vis const $table: [&str; $crate::name_table!(@count $($index)+)] = [$($name),+];
        $crate::name_table!(@indices 0usize; $( $(#[$meta])* $index_vis $index, )+);
    };
}
