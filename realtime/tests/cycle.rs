//! The cycle timer keeps to its grid of absolute deadlines and never wakes early; missed
//! deadlines and metrics report what they were given, and the interval log reads back.

use base64::prelude::*;
use hdrhistogram::Histogram;
use hdrhistogram::serialization::Deserializer;
use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
use realtime::clock::{monotonic_ns, sleep_ns};
use realtime::metrics::{MetricsLog, NO_VALUE};
use realtime::{CycleTimer, MissedDeadlines, Wake};

#[test]
fn deadlines_stay_on_the_grid_and_overruns_are_skipped_not_bursted() {
    let period = 200_000;
    let mut timer = CycleTimer::new(period);
    let first = timer.wait();
    assert!(first.woke_ns >= first.deadline_ns);
    let mut previous = first;
    for k in 0..20 {
        if k == 10 {
            // Overrun three whole periods: the timer must skip to the next future deadline.
            sleep_ns(3 * period + period / 2);
        }
        let wake = timer.wait();
        assert!(wake.woke_ns >= wake.deadline_ns, "woke early");
        assert_eq!(
            (wake.deadline_ns - first.deadline_ns) % period,
            0,
            "off the grid"
        );
        let advanced = (wake.deadline_ns - previous.deadline_ns) / period;
        assert_eq!(
            advanced,
            1 + previous.missed,
            "deadline {k} advanced {advanced} periods"
        );
        previous = wake;
    }
}

/// The calling thread's voluntary context switches: how many times it gave up its CPU to
/// wait (a sleep that blocks adds one; one that returns at once adds none).
fn voluntary_switches() -> i64 {
    // SAFETY: `usage` is a valid rusage for getrusage to fill.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut usage) };
    assert_eq!(rc, 0, "getrusage(RUSAGE_THREAD)");
    usage.ru_nvcsw
}

#[test]
fn sleeping_to_a_past_deadline_returns_at_once_and_the_clock_moves_forward() {
    // Past deadlines (1 ms ago, and the clock's zero) never block: not one of 2000 sleeps
    // gives up the CPU. Counted by the kernel, not timed.
    let before = voluntary_switches();
    for _ in 0..1000 {
        realtime::clock::sleep_until_ns(monotonic_ns().saturating_sub(1_000_000));
        realtime::clock::sleep_until_ns(0);
    }
    assert_eq!(voluntary_switches() - before, 0, "a past deadline blocked");
    // The count can fail: a deadline 1 ms ahead blocks, and the clock reads at least the
    // deadline afterwards (it moves forward and the sleep never ends early).
    let before = voluntary_switches();
    let deadline = monotonic_ns() + 1_000_000;
    realtime::clock::sleep_until_ns(deadline);
    assert!(monotonic_ns() >= deadline, "woke before the deadline");
    assert!(
        voluntary_switches() > before,
        "a future deadline did not block"
    );
}

#[test]
fn missed_deadlines_count_all_and_the_longest_streak() {
    let mut missed = MissedDeadlines::default();
    let wake = |missed| Wake {
        deadline_ns: 0,
        woke_ns: 0,
        missed,
    };
    for m in [0, 2, 1, 0, 0, 4, 0, 1, 1, 1, 1] {
        missed.record(&wake(m));
    }
    assert_eq!(missed.total, 11);
    assert_eq!(missed.longest_streak, 4);
}

#[test]
fn metrics_are_summarised_and_saved_one_interval_at_a_time() {
    let dir = std::env::temp_dir().join(format!("vocam-metrics-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("loop.hlog");
    let mut log = MetricsLog::create(Some(&path), ["wake", "compute"], "test loop").unwrap();
    for k in 0..1000u64 {
        log.record(&[10_000 + k, if k % 2 == 0 { 20_000 } else { NO_VALUE }]);
    }
    log.write_interval().unwrap();
    for _ in 0..10 {
        log.record(&[50_000, 30_000]);
    }
    log.write_interval().unwrap();
    let summary = log.summary();
    assert_eq!(summary[0].0, "wake");
    assert_eq!(summary[0].1.count, 1010);
    assert_eq!(summary[1].1.count, 510);
    assert!((49_900..=50_100).contains(&summary[0].1.max));

    // The file is a standard interval log: two intervals of two tagged histograms each.
    let text = std::fs::read(&path).unwrap();
    let intervals: Vec<_> = IntervalLogIterator::new(&text)
        .filter_map(|e| match e.unwrap() {
            LogEntry::Interval(h) => Some(h),
            _ => None,
        })
        .collect();
    assert_eq!(intervals.len(), 4);
    let tags: Vec<&str> = intervals
        .iter()
        .map(|h| h.tag().unwrap().as_str())
        .collect();
    assert_eq!(tags, ["wake", "compute", "wake", "compute"]);
    let mut decoder = Deserializer::new();
    let first: Histogram<u64> = decoder
        .deserialize(
            &mut BASE64_STANDARD
                .decode(intervals[0].encoded_histogram())
                .unwrap()
                .as_slice(),
        )
        .unwrap();
    assert_eq!(first.len(), 1000);
    std::fs::remove_dir_all(&dir).unwrap();
}
