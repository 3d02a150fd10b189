//! The hand-over from the recorder's taps thread to its writer: a queue bounded by the
//! bytes it holds (a camera frame weighs a hundred states), so a writer stalled on the
//! disk costs at most the budget's memory, and what does not fit is counted, not waited
//! for (the taps must keep draining or the stack's buffers overwrite).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::time::Duration;

use crate::taps::Received;

/// The writer's queue: about 15 s of a whole stack with its camera (~4 MB/s).
pub const QUEUE_BUDGET_BYTES: u64 = 64 << 20;

struct Fill {
    bytes: AtomicU64,
    largest: AtomicU64,
}

/// The taps' end.
pub struct QueueSender {
    sender: Sender<Received>,
    fill: Arc<Fill>,
    budget: u64,
}

/// The writer's end.
pub struct QueueReceiver {
    receiver: Receiver<Received>,
    fill: Arc<Fill>,
}

/// A queue that holds at most `budget` bytes of messages.
pub fn queue(budget: u64) -> (QueueSender, QueueReceiver) {
    let (sender, receiver) = mpsc::channel();
    let fill = Arc::new(Fill {
        bytes: AtomicU64::new(0),
        largest: AtomicU64::new(0),
    });
    (
        QueueSender {
            sender,
            fill: fill.clone(),
            budget,
        },
        QueueReceiver { receiver, fill },
    )
}

impl QueueSender {
    /// Queues `message` if it fits in the budget (and the writer is still there).
    pub fn try_push(&self, message: Received) -> bool {
        let size = message.bytes.len() as u64;
        // Only this thread adds, so the fill can only have fallen since it was read.
        let before = self.fill.bytes.load(Ordering::Acquire);
        if before + size > self.budget {
            return false;
        }
        let after = self.fill.bytes.fetch_add(size, Ordering::AcqRel) + size;
        self.fill.largest.fetch_max(after, Ordering::Relaxed);
        if self.sender.send(message).is_err() {
            self.fill.bytes.fetch_sub(size, Ordering::AcqRel);
            return false;
        }
        true
    }

    /// The most bytes the queue has held.
    pub fn largest_fill(&self) -> u64 {
        self.fill.largest.load(Ordering::Relaxed)
    }
}

impl QueueReceiver {
    /// The next message, waiting at most `timeout`; `Disconnected` once the taps have
    /// ended and everything they queued has been taken.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<Received, RecvTimeoutError> {
        let message = self.receiver.recv_timeout(timeout)?;
        self.fill
            .bytes
            .fetch_sub(message.bytes.len() as u64, Ordering::AcqRel);
        Ok(message)
    }

    /// The most bytes the queue has held.
    pub fn largest_fill(&self) -> u64 {
        self.fill.largest.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_schema::Channel;

    fn message(seq: u64, size: usize) -> Received {
        Received {
            channel: Channel::RobotState,
            seq,
            publish_time_ns: seq,
            bytes: vec![0; size],
        }
    }

    #[test]
    fn what_does_not_fit_the_budget_is_refused_and_room_comes_back_as_the_writer_takes() {
        let (sender, receiver) = queue(250);
        assert!(sender.try_push(message(1, 100)));
        assert!(sender.try_push(message(2, 100)));
        assert!(
            !sender.try_push(message(3, 100)),
            "300 bytes of a 250 budget"
        );
        assert!(sender.try_push(message(4, 50)), "exactly the budget");
        assert_eq!(receiver.largest_fill(), 250);
        let first = receiver.recv_timeout(Duration::ZERO).unwrap();
        assert_eq!(first.seq, 1);
        assert!(sender.try_push(message(5, 100)));
        let order: Vec<u64> = std::iter::from_fn(|| receiver.recv_timeout(Duration::ZERO).ok())
            .map(|m| m.seq)
            .collect();
        assert_eq!(order, [2, 4, 5]);
        drop(sender);
        assert_eq!(
            receiver.recv_timeout(Duration::ZERO),
            Err(RecvTimeoutError::Disconnected)
        );
    }

    #[test]
    fn a_gone_writer_refuses_without_keeping_the_bytes() {
        let (sender, receiver) = queue(1000);
        drop(receiver);
        assert!(!sender.try_push(message(1, 100)));
        assert_eq!(sender.fill.bytes.load(Ordering::Relaxed), 0);
    }
}
