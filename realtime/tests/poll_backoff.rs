//! The lockstep waits' poll pause: short while an answer is due, long once the wait has
//! gone on, short again after the awaited thing came.

use realtime::clock::PollBackoff;

#[test]
fn pauses_are_short_for_the_first_polls_then_long_until_reset() {
    let mut backoff = PollBackoff::new();
    let pauses: Vec<u64> = (0..60).map(|_| backoff.next_pause_ns()).collect();
    let short = PollBackoff::SHORT_POLLS as usize;
    assert!(pauses[..short].iter().all(|&p| p == PollBackoff::SHORT_NS));
    assert!(pauses[short..].iter().all(|&p| p == PollBackoff::LONG_NS));
    backoff.reset();
    assert_eq!(backoff.next_pause_ns(), PollBackoff::SHORT_NS);
}
