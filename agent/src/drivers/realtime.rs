//! Best-effort scheduling priority for the threads that carry the control loop's data: the loop itself,
//! the drivers' reader threads and (in tests) the device simulators. On a loaded machine a reader thread
//! that waits 8 ms for a core makes a fresh sample look 4 control cycles old, and the loop faults on it;
//! a real cell runs these threads under `SCHED_FIFO` for the same reason (UR's RTDE guide recommends a
//! real-time priority for the control thread).
//!
//! Every thread here sleeps or blocks after a few microseconds of work, so a fixed priority cannot
//! starve the machine. Without the privilege (`CAP_SYS_NICE`, or a container without a real-time budget)
//! it falls back to a lower nice value, and otherwise leaves the thread as it is: correctness never
//! depends on it, only the rate of false staleness faults does.

/// What [`elevate_current_thread`] obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Priority {
    /// `SCHED_FIFO` at this priority.
    Fifo(i32),
    /// The normal scheduler at this nice value.
    Nice(i32),
    /// Nothing was permitted: the thread keeps its priority.
    Unchanged,
}

/// `SCHED_FIFO` priorities, low among real-time priorities (1..=99) so kernel threads and anything set
/// up deliberately higher still win, above every normal thread, and ordered so that after a stall of the
/// whole machine (a VM's vCPU descheduled) data flows before it is judged: simulated devices (which stand
/// for hardware outside this machine, which would have kept sending) first, then the drivers' readers,
/// then the control loop.
pub const SIM_DEVICE_FIFO: i32 = 13;
/// The drivers' reader threads.
pub const DATA_THREAD_FIFO: i32 = 12;
/// The control loop's thread.
pub const LOOP_THREAD_FIFO: i32 = 11;
/// The fallback nice value.
pub const DATA_THREAD_NICE: i32 = -10;

/// Raises the calling thread to `SCHED_FIFO` at `fifo_priority`, else to nice [`DATA_THREAD_NICE`].
pub fn elevate_current_thread(fifo_priority: i32) -> Priority {
    let param = libc::sched_param { sched_priority: fifo_priority.clamp(1, 99) };
    // SAFETY: pid 0 is the calling thread; `param` is a valid sched_param.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
        return Priority::Fifo(param.sched_priority);
    }
    // SAFETY: gettid has no preconditions; setpriority on our own thread id.
    let r = unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, DATA_THREAD_NICE)
    };
    if r == 0 {
        Priority::Nice(DATA_THREAD_NICE)
    } else {
        Priority::Unchanged
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn elevation_reports_what_it_got_and_the_thread_still_runs() {
        let got = std::thread::spawn(|| {
            let p = elevate_current_thread(DATA_THREAD_FIFO);
            // The thread keeps working whatever it was granted.
            let policy = unsafe { libc::sched_getscheduler(0) };
            (p, policy)
        })
        .join()
        .unwrap();
        match got {
            (Priority::Fifo(p), policy) => {
                assert_eq!(p, DATA_THREAD_FIFO);
                assert_eq!(policy, libc::SCHED_FIFO);
            }
            (Priority::Nice(n), policy) => {
                assert_eq!(n, DATA_THREAD_NICE);
                assert_eq!(policy, libc::SCHED_OTHER);
            }
            (Priority::Unchanged, policy) => assert_eq!(policy, libc::SCHED_OTHER),
        }
    }
}
