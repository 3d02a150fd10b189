//! The monotonic clock (CLOCK_MONOTONIC, nanoseconds, comparable across the processes of one
//! machine) and sleeping to an absolute point on it. Absolute deadlines
//! (clock_nanosleep TIMER_ABSTIME) do not drift: an oversleep in one cycle does not push
//! every later cycle back.

/// Now on the monotonic clock, in nanoseconds.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until the monotonic clock reads `deadline_ns` (returns at once if it has passed).
/// Signals do not cut the sleep short.
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is valid; the remaining-time pointer may be null with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Waits until the file descriptor `fd` is readable (true) or the monotonic clock reads
/// `deadline_ns` (false; at once if it has passed). The timeout has the high-resolution
/// timers' precision (`ppoll`), unlike socket receive timeouts, which round to the kernel's
/// tick (4-8 ms measured here). A signal ends the wait early with false.
pub fn wait_readable_until(fd: i32, deadline_ns: u64) -> bool {
    let now = monotonic_ns();
    if now >= deadline_ns {
        return false;
    }
    let left = deadline_ns - now;
    let timeout = libc::timespec {
        tv_sec: (left / 1_000_000_000) as libc::time_t,
        tv_nsec: (left % 1_000_000_000) as libc::c_long,
    };
    let mut poll = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one valid pollfd, a valid timeout, no signal mask.
    let ready = unsafe { libc::ppoll(&mut poll, 1, &timeout, std::ptr::null()) };
    ready > 0 && poll.revents & libc::POLLIN != 0
}

/// Sleeps for `ns` nanoseconds (relative), e.g. between polls.
pub fn sleep_ns(ns: u64) {
    sleep_until_ns(monotonic_ns() + ns);
}

/// The pause between polls of a wait for a peer (lockstep): short while the answer is due
/// (a healthy peer answers within a few polls), longer once the wait has gone on, so that
/// processes waiting on each other on a loaded machine leave the CPU to the one working
/// (several lockstep stacks on two cores spent most of it waking up to find nothing).
#[derive(Debug, Clone, Copy, Default)]
pub struct PollBackoff {
    polls: u32,
}

impl PollBackoff {
    /// Polls at [`Self::SHORT_NS`] before switching to [`Self::LONG_NS`] (about 1 ms).
    pub const SHORT_POLLS: u32 = 50;
    pub const SHORT_NS: u64 = 20_000;
    pub const LONG_NS: u64 = 200_000;

    pub fn new() -> Self {
        Self::default()
    }

    /// Sleeps before the next poll.
    pub fn pause(&mut self) {
        sleep_ns(self.next_pause_ns());
    }

    /// The pause [`Self::pause`] takes now (and counts this poll).
    pub fn next_pause_ns(&mut self) -> u64 {
        self.polls = self.polls.saturating_add(1);
        if self.polls <= Self::SHORT_POLLS {
            Self::SHORT_NS
        } else {
            Self::LONG_NS
        }
    }

    /// The awaited thing came: the next wait starts short again.
    pub fn reset(&mut self) {
        self.polls = 0;
    }
}
