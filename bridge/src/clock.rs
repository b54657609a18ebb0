//! The monotonic clock every stage stamps messages with: `CLOCK_MONOTONIC`
//! in nanoseconds, the same in every process of the machine, so latencies
//! between processes are differences of stamps; sleeping to absolute
//! deadlines, the thread's timer slack and scheduling class, and
//! [`WakeLead`], how much earlier than a moment a thread must ask to be
//! woken to be running at it.

/// Nanoseconds on the system's monotonic clock.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Nanoseconds since the Unix epoch on the system's wall clock (0 if the
/// clock reads before the epoch).
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

/// Sleeps until the monotonic clock reads `deadline_ns` (absolute, so a
/// loop of deadlines does not drift), returning at once if it has passed.
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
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

/// Sets the calling thread's timer slack to `ns` (Linux lets a normal
/// thread's timed sleeps end up to 50 µs late by default, to batch
/// wake-ups; a real-time thread has none).
pub fn set_timer_slack_ns(ns: u64) -> Result<(), String> {
    // SAFETY: PR_SET_TIMERSLACK takes one integer argument and touches no memory.
    let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns as libc::c_ulong, 0, 0, 0) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error().to_string())
    }
}

/// Busy-waits until the monotonic clock reads `deadline_ns` or `done()`
/// holds (checked first); returns whether `done()` held.
pub fn spin_until_ns(deadline_ns: u64, mut done: impl FnMut() -> bool) -> bool {
    loop {
        if done() {
            return true;
        }
        if now_ns() >= deadline_ns {
            return false;
        }
        std::hint::spin_loop();
    }
}

/// How much earlier than a moment a thread asks to be woken so that it is
/// running at the moment: a high percentile of how late its recent timed
/// wake-ups were ([`WakeLead::LATE_RANK`] of the last
/// [`WakeLead::WINDOW`]) plus [`WakeLead::MARGIN_NS`], within
/// [`WakeLead::MIN_NS`]..=[`WakeLead::MAX_NS`]. A thread that then
/// busy-waits the rest spends about the lead per wake-up; the bound keeps
/// that to a few percent of a core at 100 Hz.
#[derive(Debug, Clone)]
pub struct WakeLead {
    late_ns: [u64; Self::WINDOW],
    len: usize,
    next: usize,
    lead_ns: u64,
}

impl Default for WakeLead {
    fn default() -> Self {
        WakeLead {
            late_ns: [0; Self::WINDOW],
            len: 0,
            next: 0,
            lead_ns: Self::START_NS,
        }
    }
}

impl WakeLead {
    /// Wake-ups remembered.
    pub const WINDOW: usize = 64;
    /// Which of them sets the lead: the third latest (about the 95th percentile).
    pub const LATE_RANK: usize = 3;
    /// Added to that lateness (ns).
    pub const MARGIN_NS: u64 = 15_000;
    /// The smallest lead (ns).
    pub const MIN_NS: u64 = 20_000;
    /// The largest lead (ns): 3% of a core at 100 Hz.
    pub const MAX_NS: u64 = 300_000;
    /// The lead before any wake-up was seen (ns).
    pub const START_NS: u64 = 100_000;

    /// The lead now (ns).
    pub fn lead_ns(&self) -> u64 {
        self.lead_ns
    }

    /// Records a timed wake-up asked for `target_ns` that happened at `woke_ns`.
    pub fn woke(&mut self, target_ns: u64, woke_ns: u64) {
        self.late_ns[self.next] = woke_ns.saturating_sub(target_ns);
        self.next = (self.next + 1) % Self::WINDOW;
        self.len = (self.len + 1).min(Self::WINDOW);
        let mut recent = self.late_ns;
        let recent = &mut recent[..self.len];
        recent.sort_unstable();
        let late = recent[self.len.saturating_sub(Self::LATE_RANK)];
        self.lead_ns = (late + Self::MARGIN_NS).clamp(Self::MIN_NS, Self::MAX_NS);
    }
}

/// Puts the calling thread in the `SCHED_FIFO` real-time class at
/// `priority` (1-99), as control loops usually run; fails without the
/// privilege (root or `CAP_SYS_NICE`, or an `rtprio` limit).
pub fn set_realtime_priority(priority: i32) -> Result<(), String> {
    set_scheduler(libc::SCHED_FIFO, priority)
}

/// Gives the calling thread the lowest normal priority (nice 19): any
/// other thread that wakes preempts it, yet it still gets its small share
/// of a core that is never idle, which a `SCHED_IDLE` thread would not (for
/// housekeeping beside a control loop that must go on under load). Needs
/// no privilege.
pub fn set_background_priority() -> Result<(), String> {
    // SAFETY: gettid has no preconditions.
    let tid = unsafe { libc::gettid() };
    // SAFETY: setpriority on this thread's own id; Linux sets the nice
    // value of that one thread.
    let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS as _, tid as libc::id_t, 19) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error().to_string())
    }
}

/// Puts the calling thread in scheduling class `policy` at `priority`.
fn set_scheduler(policy: libc::c_int, priority: i32) -> Result<(), String> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
    let rc = unsafe { libc::sched_setscheduler(0, policy, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error().to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn background_priority_lowers_only_the_calling_thread() {
        // SAFETY: getpriority of this thread's own id.
        let nice = |tid: libc::pid_t| unsafe {
            libc::getpriority(libc::PRIO_PROCESS as _, tid as libc::id_t)
        };
        // SAFETY: gettid has no preconditions.
        let me = unsafe { libc::gettid() };
        let before = nice(me);
        let worker = std::thread::spawn(move || {
            set_background_priority().expect("nice 19");
            // SAFETY: as above.
            nice(unsafe { libc::gettid() })
        });
        assert_eq!(worker.join().expect("worker"), 19);
        assert_eq!(nice(me), before);
    }

    #[test]
    fn clock_is_monotonic_and_sleeps_to_deadlines() {
        let a = now_ns();
        sleep_until_ns(a + 2_000_000);
        let b = now_ns();
        assert!(b >= a + 2_000_000, "{a} {b}");
        sleep_until_ns(a); // in the past: returns at once
        assert!(now_ns() - b < 1_000_000_000);
    }

    #[test]
    fn spinning_ends_at_the_deadline_or_when_done() {
        let a = now_ns();
        assert!(!spin_until_ns(a + 200_000, || false));
        assert!(now_ns() >= a + 200_000);
        let mut calls = 0;
        assert!(spin_until_ns(u64::MAX, || {
            calls += 1;
            calls == 3
        }));
        set_timer_slack_ns(1).expect("timer slack");
    }

    #[test]
    fn the_wake_lead_follows_recent_lateness_within_its_bounds() {
        let mut w = WakeLead::default();
        assert_eq!(w.lead_ns(), WakeLead::START_NS);
        for _ in 0..WakeLead::WINDOW {
            w.woke(1_000_000, 1_010_000);
        }
        assert_eq!(w.lead_ns(), 10_000 + WakeLead::MARGIN_NS);
        // Two outliers in the window do not move it; many do, up to the bound.
        w.woke(1_000_000, 6_000_000);
        w.woke(1_000_000, 6_000_000);
        assert_eq!(w.lead_ns(), 10_000 + WakeLead::MARGIN_NS);
        for _ in 0..WakeLead::WINDOW {
            w.woke(1_000_000, 6_000_000);
        }
        assert_eq!(w.lead_ns(), WakeLead::MAX_NS);
        // Early or punctual wake-ups: the smallest lead.
        for _ in 0..WakeLead::WINDOW {
            w.woke(1_000_000, 900_000);
        }
        assert_eq!(w.lead_ns(), WakeLead::MIN_NS);
    }
}
