//! A process's heartbeat ([`HeartbeatPort`]: the beat's number and time, a failed send
//! counted and told), the flags of its loop's real-time set-up ([`loop_flags`]) and its
//! memory lock as its settings ask ([`lock_memory_if`]). Each process fills in only what is
//! its own (its mode and counts).

use iceoryx2::node::Node;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::ipc;
use shm_schema::messages::{Heartbeat, heartbeat_flags};
use shm_schema::transfer::survived_line;
use shm_schema::{Channel, ChannelError, StackNames, TransferError, publisher};

use crate::setup::RealtimeGrants;

/// A process's heartbeat: published every `period_ns` (when [`Self::due`]), numbered and
/// stamped here; what it counts is the process's to fill in.
pub struct HeartbeatPort {
    publisher: Publisher<ipc::Service, Heartbeat, ()>,
    beat: Heartbeat,
    period_ns: u64,
    next_ns: u64,
    errors: u64,
}

impl HeartbeatPort {
    /// The heartbeat of process `name` on `names`' stack, starting in `mode`, every
    /// `period_ns` (the first at once).
    pub fn open(
        node: &Node<ipc::Service>,
        names: &StackNames,
        name: &str,
        mode: u32,
        period_ns: u64,
    ) -> Result<Self, ChannelError> {
        Ok(Self {
            publisher: publisher::<Heartbeat>(node, names, Channel::Heartbeat)?,
            beat: Heartbeat::of_this_process(name, mode),
            period_ns,
            next_ns: 0,
            errors: 0,
        })
    }

    /// Whether a beat is due at monotonic `now_ns`.
    pub fn due(&self, now_ns: u64) -> bool {
        now_ns >= self.next_ns
    }

    /// Publishes the next beat at `now_ns`, as `fill` leaves it (its number and time are
    /// set here). A send that failed is counted and its line returned for the log: the
    /// supervisor misses one beat, and the next may go through.
    pub fn send(&mut self, now_ns: u64, fill: impl FnOnce(&mut Heartbeat)) -> Option<String> {
        self.beat.seq += 1;
        self.beat.publish_time_ns = now_ns;
        fill(&mut self.beat);
        self.next_ns = now_ns + self.period_ns;
        match self.publisher.send_copy(self.beat) {
            Ok(_) => None,
            Err(e) => {
                self.errors += 1;
                Some(survived_line(&TransferError::send(Channel::Heartbeat)(e)))
            }
        }
    }

    /// The beats whose send failed.
    pub fn errors(&self) -> u64 {
        self.errors
    }
}

/// A loop's heartbeat flags: what its real-time set-up was refused (`grants`, once the
/// loop thread said), whether it is degraded (not doing its job: holding, not publishing)
/// and whether it runs in lockstep.
pub fn loop_flags(grants: Option<&RealtimeGrants>, degraded: bool, lockstep: bool) -> u32 {
    grants.map_or(0, |g| {
        heartbeat_flags::realtime_refusals(
            g.fifo.is_some(),
            g.pinning.is_some(),
            g.memory_lock.is_some(),
        )
    }) | if degraded {
        heartbeat_flags::DEGRADED
    } else {
        0
    } | if lockstep {
        heartbeat_flags::LOCKSTEP
    } else {
        0
    }
}

/// The memory lock a process's settings ask for (`asked`), or why there is none: the loop
/// thread's set-up reports either.
pub fn lock_memory_if(asked: bool) -> Result<(), String> {
    if asked {
        crate::setup::lock_memory()
    } else {
        Err("not asked for (loop.lock_memory = false)".into())
    }
}
