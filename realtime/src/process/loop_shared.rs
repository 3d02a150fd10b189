//! [`LoopShared`]: what a real-time loop thread shares with its process's main thread,
//! whatever the loop's job: the stop flag, and bounded queues the loop only `try_send`s to
//! (its real-time grants once, a timing sample per cycle, its events with the time they
//! happened, the first failure of each run of survived transfers). What does not fit is
//! counted, never waited for. A process's own link (counters for its heartbeat and
//! summary) holds one of these beside its own fields.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};

use shm_schema::TransferError;
use shm_schema::transfer::SurvivedTransfers;

use crate::setup::{RealtimeGrants, prepare_loop_thread};

/// The loop thread's side. `N` metrics per sample; `E` its events (none: `Infallible`).
pub struct LoopShared<const N: usize, E = std::convert::Infallible> {
    /// Set by the main thread: the loop ends at its next pass.
    pub stop: AtomicBool,
    /// Samples lost because their queue was full (the main thread fell behind).
    pub dropped_samples: AtomicU64,
    pub dropped_events: AtomicU64,
    /// Transfers that failed and were survived (the loop went on with the data it had).
    pub transfers: SurvivedTransfers,
    grants: SyncSender<RealtimeGrants>,
    samples: SyncSender<[u64; N]>,
    events: SyncSender<(E, u64)>,
}

/// The main thread's ends of [`LoopShared`]'s queues.
pub struct LoopReceivers<const N: usize, E = std::convert::Infallible> {
    pub grants: Receiver<RealtimeGrants>,
    pub samples: Receiver<[u64; N]>,
    /// Events and when they happened (monotonic ns).
    pub events: Receiver<(E, u64)>,
    /// Each run of failed transfers' first failure and its time (see [`SurvivedTransfers`]).
    pub transfer_failures: Receiver<(TransferError, u64)>,
}

impl<const N: usize, E> LoopShared<N, E> {
    /// Queues of `sample_queue` samples (a few seconds of the loop's rate) and
    /// `event_queue` events.
    pub fn new(sample_queue: usize, event_queue: usize) -> (Self, LoopReceivers<N, E>) {
        // A queue of 0 is a rendezvous: its try_send would fail whenever the main thread is
        // not waiting in a receive, which it never is.
        assert!(sample_queue > 0 && event_queue > 0, "loop queues need room");
        let (grants, grants_rx) = sync_channel(1);
        let (samples, samples_rx) = sync_channel(sample_queue);
        let (events, events_rx) = sync_channel(event_queue);
        let (transfers, transfer_failures) = SurvivedTransfers::new();
        (
            Self {
                stop: AtomicBool::new(false),
                dropped_samples: AtomicU64::new(0),
                dropped_events: AtomicU64::new(0),
                transfers,
                grants,
                samples,
                events,
            },
            LoopReceivers {
                grants: grants_rx,
                samples: samples_rx,
                events: events_rx,
                transfer_failures,
            },
        )
    }

    /// Hands the loop thread's real-time grants to the main thread (once, at start).
    pub fn started(&self, grants: RealtimeGrants) {
        let _ = self.grants.try_send(grants);
    }

    /// On the loop thread, at its start: pins it to `cpu`, asks for SCHED_FIFO `priority`
    /// ([`prepare_loop_thread`], with the process's `memory_lock`) and hands what was
    /// granted to the main thread.
    pub fn prepare_this_thread(
        &self,
        cpu: Option<usize>,
        priority: i32,
        memory_lock: Result<(), String>,
    ) {
        self.started(prepare_loop_thread(cpu, priority, memory_lock));
    }

    /// Hands one timing sample to the main thread, counted as dropped if its queue is full.
    pub fn sample(&self, sample: [u64; N]) {
        if self.samples.try_send(sample).is_err() {
            self.dropped_samples.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Hands `event`, which happened at monotonic `at_ns`, to the main thread, counted as
    /// dropped if its queue is full.
    pub fn tell(&self, event: E, at_ns: u64) {
        if self.events.try_send((event, at_ns)).is_err() {
            self.dropped_events.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Whether the main thread asked the loop to end.
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn what_does_not_fit_its_queue_is_counted_not_waited_for() {
        let (shared, receivers) = LoopShared::<1, u32>::new(2, 1);
        for k in 0..5 {
            shared.sample([k]);
        }
        shared.tell(7, 100);
        shared.tell(8, 200);
        assert_eq!(shared.dropped_samples.load(Ordering::Relaxed), 3);
        assert_eq!(shared.dropped_events.load(Ordering::Relaxed), 1);
        let samples: Vec<_> = receivers.samples.try_iter().collect();
        assert_eq!(samples, [[0], [1]]);
        assert_eq!(receivers.events.try_iter().collect::<Vec<_>>(), [(7, 100)]);
    }
}
