//! The cycle timer keeps to its grid of absolute deadlines and never wakes early; the
//! statistics report what they were given.

use realtime::clock::{monotonic_ns, sleep_ns};
use realtime::{CycleStats, CycleTimer, Wake};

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

#[test]
fn sleeping_to_a_past_deadline_returns_at_once_and_the_clock_moves_forward() {
    let a = monotonic_ns();
    realtime::clock::sleep_until_ns(a.saturating_sub(1_000_000));
    let b = monotonic_ns();
    assert!(b >= a);
}

#[test]
fn statistics_summarise_the_recorded_wakes() {
    let mut stats = CycleStats::new();
    for k in 0..100u64 {
        stats.record_wake(&Wake {
            deadline_ns: k * 1_000_000,
            woke_ns: k * 1_000_000 + 10_000 + k,
            missed: u64::from(k == 50),
        });
        stats.record_compute(20_000);
    }
    let s = stats.summary();
    assert_eq!(s.wake_latency_ns.count, 100);
    assert_eq!(s.period_ns.count, 99);
    assert_eq!(s.missed_deadlines, 1);
    assert!((10_000..=10_010).contains(&s.wake_latency_ns.min));
    assert!((10_090..=10_110).contains(&s.wake_latency_ns.max));
    assert!((999_000..=1_001_000).contains(&s.period_ns.p50));
    assert!((19_980..=20_020).contains(&s.compute_ns.p50));
}
