//! Moving messages in a loop that must survive its peers' restarts: [`receive_newest`]
//! (drain a 'latest value wins' channel) and [`TransferFaults`], which counts the transfers
//! that failed and lets the loop go on with the last valid data.
//!
//! Why not fail on the first error: when a peer is killed and restarted, iceoryx2 cleans up
//! the dead process's ports and data segments while the living ones still see them, so a
//! receive can fail to map a segment that has just gone, or a send can find a connection
//! being torn down. Such a failure is over by the next cycle. A loop that died of it would
//! turn one peer's restart into its neighbours' as well. A failure that does not go away
//! (every cycle failing for [`TransferFaults::give_up_ns`]) is a broken port, not a restart:
//! then the loop ends with that error and its supervisor restarts it.
//!
//! [`SurvivedTransfers`] carries the count and each run's first failure from the loop
//! thread to the main thread, which logs them. Nothing here allocates.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::{Channel, Signal, TransferError};

/// Takes every sample waiting on `subscriber`, keeping the newest in `newest` (left as it
/// was if none came); returns how many came. On an error, `newest` keeps what had come
/// before it.
pub fn receive_newest<T: Copy + std::fmt::Debug + ZeroCopySend>(
    subscriber: &Subscriber<ipc::Service, T, ()>,
    channel: Channel,
    newest: &mut Option<T>,
) -> Result<usize, TransferError> {
    let mut count = 0;
    while let Some(sample) = subscriber
        .receive()
        .map_err(TransferError::receive(channel))?
    {
        *newest = Some(*sample.payload());
        count += 1;
    }
    Ok(count)
}

/// The failed transfers of one loop: counted, survived, and fatal only when they persist.
///
/// Each cycle passes its transfers' results through [`Self::absorb`] and ends with
/// [`Self::end_cycle`].
#[derive(Debug, Clone)]
pub struct TransferFaults {
    total: u64,
    /// Of `total`, how many [`Self::close_cycle`] has added to its [`SurvivedTransfers`].
    reported: u64,
    give_up_ns: u64,
    /// The first failure of the cycle under way.
    in_cycle: Option<TransferError>,
    /// When the current run of cycles with failures began.
    failing_since_ns: Option<u64>,
}

/// What [`TransferFaults::end_cycle`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CycleTransfers {
    /// Every transfer went through.
    Clean,
    /// Some failed, and the cycles before did not: the first failure of a new run (worth a
    /// line in the log).
    FirstFailure(TransferError),
    /// Some failed, as in the cycle before.
    StillFailing,
}

impl TransferFaults {
    /// Faults that become fatal when every cycle has failed for `give_up_ns`.
    pub const fn new(give_up_ns: u64) -> Self {
        Self {
            total: 0,
            reported: 0,
            give_up_ns,
            in_cycle: None,
            failing_since_ns: None,
        }
    }

    /// The value of a transfer that went through; a failed one is counted (the caller
    /// goes on with the data it had).
    pub fn absorb<T>(&mut self, result: Result<T, TransferError>) -> Option<T> {
        match result {
            Ok(value) => Some(value),
            Err(e) => {
                self.total += 1;
                self.in_cycle.get_or_insert(e);
                None
            }
        }
    }

    /// Sends `value` on `channel` and, once it went, notifies `signal`'s listeners; a
    /// failure of either is absorbed. Whether the value went.
    #[inline]
    pub fn send_and_notify<T: Copy + std::fmt::Debug + ZeroCopySend>(
        &mut self,
        publisher: &Publisher<ipc::Service, T, ()>,
        value: T,
        channel: Channel,
        notifier: &Notifier<ipc::Service>,
        signal: Signal,
    ) -> bool {
        let sent = publisher
            .send_copy(value)
            .map_err(TransferError::send(channel));
        if self.absorb(sent).is_none() {
            return false;
        }
        let notified = notifier.notify().map_err(TransferError::notify(signal));
        self.absorb(notified);
        true
    }

    /// Closes the cycle (at monotonic `now_ns`). An error when every cycle for
    /// [`Self::give_up_ns`] had a failed transfer: the last one.
    pub fn end_cycle(&mut self, now_ns: u64) -> Result<CycleTransfers, TransferError> {
        let Some(e) = self.in_cycle.take() else {
            self.failing_since_ns = None;
            return Ok(CycleTransfers::Clean);
        };
        match self.failing_since_ns {
            None => {
                self.failing_since_ns = Some(now_ns);
                Ok(CycleTransfers::FirstFailure(e))
            }
            Some(since) if now_ns.saturating_sub(since) >= self.give_up_ns => Err(e),
            Some(_) => Ok(CycleTransfers::StillFailing),
        }
    }

    /// [`Self::end_cycle`], handing the count and a new run's first failure to the main
    /// thread through `out`.
    pub fn close_cycle(
        &mut self,
        now_ns: u64,
        out: &SurvivedTransfers,
    ) -> Result<(), TransferError> {
        let outcome = self.end_cycle(now_ns)?;
        out.total
            .fetch_add(self.total - self.reported, Ordering::Relaxed);
        self.reported = self.total;
        if let CycleTransfers::FirstFailure(e) = outcome {
            let _ = out.first_failures.try_send((e, now_ns));
        }
        Ok(())
    }

    /// Failed transfers so far.
    pub fn total(&self) -> u64 {
        self.total
    }
}

/// A process's survived failures as its main thread sees them (one per process: loops on
/// several threads add to it): the count, and the first
/// failure of each run of failing cycles with its time (monotonic ns), through a bounded
/// queue that the loop only `try_send`s to.
pub struct SurvivedTransfers {
    total: AtomicU64,
    first_failures: SyncSender<(TransferError, u64)>,
}

impl SurvivedTransfers {
    pub fn new() -> (Self, Receiver<(TransferError, u64)>) {
        let (first_failures, receiver) = sync_channel(64);
        (
            Self {
                total: AtomicU64::new(0),
                first_failures,
            },
            receiver,
        )
    }

    /// Failed transfers the loop survived so far.
    pub fn total(&self) -> u64 {
        self.total.load(Ordering::Relaxed)
    }
}

/// How every process's log line of a survived failure begins (what `vocam soak` counts).
pub const SURVIVED_MARKER: &str = "transfer failed and survived";

/// The log line of a survived failure (the same in every process's events).
pub fn survived_line(e: &TransferError) -> String {
    format!("{SURVIVED_MARKER} (going on with the data it had): {e}")
}

/// How long every cycle of a loop may fail a transfer before the loop gives up: 1 s, far
/// longer than iceoryx2's clean-up of a dead peer takes, and short enough for the
/// supervisor to restart a process whose ports are broken before anyone waits on it.
pub const TRANSFER_GIVE_UP_NS: u64 = 1_000_000_000;

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::port::ReceiveError;

    fn failure() -> TransferError {
        TransferError::receive(Channel::Plan)(ReceiveError::ExceedsMaxBorrows)
    }

    #[test]
    fn failures_are_counted_and_fatal_only_when_every_cycle_fails_for_the_give_up_time() {
        let mut faults = TransferFaults::new(1_000);
        assert_eq!(faults.absorb(Ok::<_, TransferError>(3)), Some(3));
        assert_eq!(faults.end_cycle(0).unwrap(), CycleTransfers::Clean);
        // Two failures in one cycle: both counted, the first reported once.
        assert_eq!(faults.absorb::<()>(Err(failure())), None);
        assert_eq!(faults.absorb::<()>(Err(failure())), None);
        assert!(matches!(
            faults.end_cycle(100).unwrap(),
            CycleTransfers::FirstFailure(TransferError::Receive {
                channel: Channel::Plan,
                ..
            })
        ));
        faults.absorb::<()>(Err(failure()));
        assert_eq!(faults.end_cycle(600).unwrap(), CycleTransfers::StillFailing);
        // A clean cycle ends the run: the next failure starts a new one.
        assert_eq!(faults.end_cycle(700).unwrap(), CycleTransfers::Clean);
        faults.absorb::<()>(Err(failure()));
        assert!(matches!(
            faults.end_cycle(800).unwrap(),
            CycleTransfers::FirstFailure(_)
        ));
        faults.absorb::<()>(Err(failure()));
        assert_eq!(
            faults.end_cycle(1_799).unwrap(),
            CycleTransfers::StillFailing
        );
        faults.absorb::<()>(Err(failure()));
        assert!(faults.end_cycle(1_800).is_err(), "failing for 1000 ns");
        assert_eq!(faults.total(), 6);
    }
}
