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

/// While alive, holds the kernel's CPU wake-up latency request (`/dev/cpu_dma_latency`,
/// PM QoS) at 0 us, as cyclictest does: the cores then stay out of the deep idle states
/// whose exit (tens to hundreds of microseconds) would be added to a sleeping loop's
/// wake-up. The request ends when this is dropped (the file closes).
#[derive(Debug)]
pub struct CpuWakeLatencyHold {
    _file: std::fs::File,
}

/// Asks for 0 us CPU wake-up latency for as long as the returned hold lives; an error says
/// why not (e.g. no permission to write `/dev/cpu_dma_latency`).
pub fn hold_cpu_wake_latency_zero() -> Result<CpuWakeLatencyHold, String> {
    use std::io::Write;
    const PATH: &str = "/dev/cpu_dma_latency";
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .open(PATH)
        .map_err(|e| format!("{PATH}: {e}"))?;
    file.write_all(&0i32.to_ne_bytes())
        .map_err(|e| format!("{PATH}: {e}"))?;
    Ok(CpuWakeLatencyHold { _file: file })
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
/// supervisor). Several as `<process>:<s>,<process>:<s>`, as for every test hook here.
pub const STALL_LOOP_VAR: &str = "VOCAM_TEST_STALL_LOOP";

/// The environment variable of the test hook that kills a process in the middle of a
/// transfer: `<process>:<s>` makes the loop of `<process>`, `<s>` seconds after it starts,
/// take a sample (the controller: receive a robot state; the plant: loan one) and end the
/// process with SIGKILL while holding it, leaving to its peers what a process killed
/// mid-transfer leaves (a sample never given back, ports never closed).
pub const DIE_IN_TRANSFER_VAR: &str = "VOCAM_TEST_DIE_IN_TRANSFER";

/// Ends this process with SIGKILL at once (the [`DIE_IN_TRANSFER_VAR`] hook): no unwinding,
/// no destructor, no port closed, as a `kill -9` from outside would.
pub fn die_by_sigkill() -> ! {
    // SAFETY: raise(2) on this process; SIGKILL cannot be caught, so it does not return.
    unsafe { libc::raise(libc::SIGKILL) };
    std::process::abort()
}

/// When (monotonic ns) the loop of `process` is to stall by [`STALL_LOOP_VAR`], if ever;
/// an error names the variable and its value when it is malformed.
pub fn stall_loop_at(process: &str) -> Result<Option<u64>, String> {
    test_hook_at(STALL_LOOP_VAR, process)
}

/// When (monotonic ns) the loop of `process` is to die by [`DIE_IN_TRANSFER_VAR`], if
/// ever; an error names the variable and its value when it is malformed.
pub fn die_in_transfer_at(process: &str) -> Result<Option<u64>, String> {
    test_hook_at(DIE_IN_TRANSFER_VAR, process)
}

/// The time of `process`'s entry in test-hook variable `var` (`<process>:<seconds>`,
/// comma-separated), counted from now.
fn test_hook_at(var: &str, process: &str) -> Result<Option<u64>, String> {
    let Ok(value) = std::env::var(var) else {
        return Ok(None);
    };
    let malformed =
        || format!("{var}={value}: expected <process>:<seconds>[,<process>:<seconds>...]");
    let mut at = None;
    for entry in value.split(',') {
        let (name, seconds) = entry.split_once(':').ok_or_else(malformed)?;
        let seconds: f64 = seconds.trim().parse().map_err(|_| malformed())?;
        if !(seconds.is_finite() && seconds >= 0.0) {
            return Err(malformed());
        }
        if name.trim() == process {
            at = Some(crate::clock::monotonic_ns() + (seconds * 1e9) as u64);
        }
    }
    Ok(at)
}
