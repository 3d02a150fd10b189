//! Real-time set-up of a process and of its loop thread: lock memory, pin the thread to a
//! core, ask for SCHED_FIFO, shrink the timer slack, pre-fault the stack. Each step says
//! whether the operating system granted it; callers run on regardless and must say so
//! (a loop that silently runs without real-time scheduling gives figures nobody can trust).

/// What the operating system granted a loop thread.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RealtimeGrants {
    /// `None` when granted; otherwise why not.
    pub memory_lock: Option<String>,
    pub pinning: Option<String>,
    pub fifo: Option<String>,
}

impl RealtimeGrants {
    pub fn all_granted(&self) -> bool {
        self.memory_lock.is_none() && self.pinning.is_none() && self.fifo.is_none()
    }

    /// The start-up log: one line if everything was granted, else a warning and one line
    /// per refusal.
    pub fn start_up_lines(&self) -> Vec<String> {
        if self.all_granted() {
            return vec!["real-time set-up complete: memory locked, pinned, SCHED_FIFO".into()];
        }
        let mut lines = vec![
            "WARNING: running WITHOUT full real-time set-up; timing is not guaranteed:".into(),
        ];
        lines.extend(self.refusals().iter().map(|l| format!("WARNING:   {l}")));
        lines
    }

    /// One line per refusal, for the start-up warning.
    pub fn refusals(&self) -> Vec<String> {
        let mut lines = Vec::new();
        if let Some(why) = &self.memory_lock {
            lines.push(format!("memory lock (mlockall) refused: {why}"));
        }
        if let Some(why) = &self.pinning {
            lines.push(format!("pinning refused: {why}"));
        }
        if let Some(why) = &self.fifo {
            lines.push(format!("SCHED_FIFO refused: {why}"));
        }
        lines
    }
}

/// Locks the process's current and future pages in RAM (no page faults in the loop).
pub fn lock_memory() -> Result<(), String> {
    // SAFETY: plain system call with flag arguments.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error().to_string())
    }
}

/// Pins the calling thread to `cpu`.
pub fn pin_to_cpu(cpu: usize) -> Result<(), String> {
    let cores = core_affinity::get_core_ids().unwrap_or_default();
    let Some(core) = cores.into_iter().find(|c| c.id == cpu) else {
        return Err(format!("no CPU {cpu} available to this process"));
    };
    if core_affinity::set_for_current(core) {
        Ok(())
    } else {
        Err(format!("sched_setaffinity to CPU {cpu} failed"))
    }
}

/// Puts the calling thread under SCHED_FIFO at `priority` (1..=99). Needs CAP_SYS_NICE (or
/// root, or an rtprio limit).
pub fn set_fifo_priority(priority: i32) -> Result<(), String> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pid 0 is the calling thread; `param` is a valid sched_param.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error().to_string())
    }
}

/// Sets the calling thread's timer slack (how much later than asked the kernel may wake it,
/// to batch wake-ups; 50 us by default). Periodic loops want it near zero.
pub fn set_timer_slack_ns(ns: u64) -> Result<(), String> {
    // SAFETY: PR_SET_TIMERSLACK takes one unsigned long argument.
    let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns as libc::c_ulong, 0, 0, 0) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error().to_string())
    }
}

/// Touches `bytes` of the calling thread's stack so its pages exist (and, with the memory
/// locked, stay) before the loop runs.
#[inline(never)]
pub fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 16 * 1024;
    let mut page = [0u8; CHUNK];
    std::hint::black_box(&mut page);
    if bytes > CHUNK {
        prefault_stack(bytes - CHUNK);
    }
}

/// The usual set-up of a loop thread: pin (if `cpu` is given), SCHED_FIFO (if `priority`
/// is above 0), timer slack 1 us, 512 KiB of stack pre-faulted. Memory locking is
/// process-wide: call [`lock_memory`] once before starting threads and pass its result in.
pub fn prepare_loop_thread(
    cpu: Option<usize>,
    priority: i32,
    memory_lock: Result<(), String>,
) -> RealtimeGrants {
    let pinning = match cpu {
        Some(cpu) => pin_to_cpu(cpu).err(),
        None => Some("no CPU configured".to_string()),
    };
    let fifo = if priority > 0 {
        set_fifo_priority(priority).err()
    } else {
        Some("no priority configured".to_string())
    };
    let _ = set_timer_slack_ns(1_000);
    prefault_stack(512 * 1024);
    RealtimeGrants {
        memory_lock: memory_lock.err(),
        pinning,
        fifo,
    }
}

/// The environment variable of the test hook that stalls a loop thread: `<process>:<s>`
/// makes the loop of `<process>` stop advancing `<s>` seconds after it starts, while its
/// main thread goes on beating (what a deadlocked or livelocked loop looks like to the
/// supervisor).
pub const STALL_LOOP_VAR: &str = "VOCAM_TEST_STALL_LOOP";

/// When (monotonic ns) the loop of `process` is to stall by [`STALL_LOOP_VAR`], if ever;
/// an error names the variable and its value when it is malformed.
pub fn stall_loop_at(process: &str) -> Result<Option<u64>, String> {
    let Ok(value) = std::env::var(STALL_LOOP_VAR) else {
        return Ok(None);
    };
    let malformed = || format!("{STALL_LOOP_VAR}={value}: expected <process>:<seconds>");
    let (name, seconds) = value.split_once(':').ok_or_else(malformed)?;
    let seconds: f64 = seconds.parse().map_err(|_| malformed())?;
    if !(seconds.is_finite() && seconds >= 0.0) {
        return Err(malformed());
    }
    Ok((name == process).then(|| crate::clock::monotonic_ns() + (seconds * 1e9) as u64))
}
