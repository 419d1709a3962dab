//! Monotonic clock and precise sleeping (timer slack + short final spin).
//!
//! tokio and default Linux threads have ~50 µs–1 ms of timer slack, far more
//! than the 200 µs accuracy budget. Release threads therefore set their slack
//! to 1 ns, sleep until `spin` before the deadline, and busy-wait only for that
//! last short stretch (the machine has 2 cores shared with a 10 kHz loop).

use std::time::{Duration, Instant};

/// Nanoseconds since a process-local origin; all pipeline times use this unit.
pub type Nanos = u64;

/// A monotonic clock with a fixed origin, shared by all threads of one proxy.
#[derive(Debug, Clone, Copy)]
pub struct Clock {
    origin: Instant,
}

impl Default for Clock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock {
    pub fn new() -> Self {
        Self {
            origin: Instant::now(),
        }
    }

    /// Current time in ns since the origin.
    pub fn now(&self) -> Nanos {
        // u64 ns overflows after 584 years of uptime.
        self.origin.elapsed().as_nanos() as Nanos
    }

    /// The `Instant` corresponding to a clock value.
    pub fn instant(&self, t: Nanos) -> Instant {
        self.origin + Duration::from_nanos(t)
    }
}

/// Sets the calling thread's timer slack to 1 ns so that timed sleeps and
/// futex waits wake close to their deadline. Returns false if unsupported.
pub fn set_thread_timer_slack_min() -> bool {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: PR_SET_TIMERSLACK takes one integer argument by value and
        // only changes a scalar attribute of the calling thread.
        #[allow(unsafe_code)]
        let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) };
        rc == 0
    }
    #[cfg(not(target_os = "linux"))]
    {
        false
    }
}

/// Gives the calling thread real-time FIFO priority `prio` (1..=99) so its
/// wake-ups are not queued behind busy normal threads (needs root or
/// CAP_SYS_NICE). Our RT threads sleep almost always and spin at most
/// `--spin-us`, and the kernel's RT throttling still bounds them.
pub fn set_thread_realtime(prio: i32) -> std::io::Result<()> {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param {
            sched_priority: prio,
        };
        // SAFETY: pthread_self() is always valid for the calling thread and
        // `param` outlives the call.
        #[allow(unsafe_code)]
        let rc =
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
        if rc == 0 {
            Ok(())
        } else {
            Err(std::io::Error::from_raw_os_error(rc))
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = prio;
        Err(std::io::Error::other(
            "real-time priority is only supported on Linux",
        ))
    }
}

/// Sleeps until `deadline`: OS sleep until `spin` before it, then busy-wait.
/// The caller should have called [`set_thread_timer_slack_min`] on this thread.
pub fn sleep_until(clock: &Clock, deadline: Nanos, spin: Duration) {
    let spin_ns = spin.as_nanos() as Nanos;
    loop {
        let now = clock.now();
        if now >= deadline {
            return;
        }
        let left = deadline - now;
        if left > spin_ns {
            std::thread::sleep(Duration::from_nanos(left - spin_ns));
        } else {
            spin_until(clock, deadline);
            return;
        }
    }
}

/// Busy-waits until `deadline` (meant for a few tens of µs at most).
pub fn spin_until(clock: &Clock, deadline: Nanos) {
    while clock.now() < deadline {
        std::hint::spin_loop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_is_monotonic_and_instant_roundtrips() {
        let c = Clock::new();
        let a = c.now();
        let b = c.now();
        assert!(b >= a);
        let i = c.instant(a);
        assert!(i.duration_since(c.origin).as_nanos() as u64 == a);
    }

    #[test]
    fn sleep_until_is_not_early() {
        set_thread_timer_slack_min();
        let c = Clock::new();
        for _ in 0..20 {
            let d = c.now() + 300_000;
            sleep_until(&c, d, Duration::from_micros(50));
            assert!(c.now() >= d);
        }
    }
}
