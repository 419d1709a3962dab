//! The periodic real-time loop: absolute deadlines on the steady clock, sleep until shortly
//! before each and spin the rest (with the thread's timer slack lowered), optional SCHED_FIFO,
//! and a lateness histogram. What a late tick does depends on the driver's timing: in lockstep
//! every tick runs (catch up); on hardware with its own clock the missed periods are skipped.

use serde::Serialize;
use teleop_common::driver::DriverTiming;
use teleop_common::histogram::Histogram;

/// Nanoseconds on CLOCK_MONOTONIC (the steady clock `clock_nanosleep` sleeps against).
#[inline]
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the valid, exclusively borrowed `ts`.
    #[allow(unsafe_code)]
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// CPU time the calling thread has used (ns, CLOCK_THREAD_CPUTIME_ID): what a spin costs.
pub fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the valid, exclusively borrowed `ts`.
    #[allow(unsafe_code)]
    unsafe {
        libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts);
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Fills a ring once with `item` and empties it: every slot is written, so its pages are
/// mapped before the loop runs. Otherwise the loop's pushes touch the ring's pages for the first
/// time for as long as it takes to go round once, a page fault every few dozen pushes (whether a
/// fresh allocation lands on pages already mapped is the allocator's business, not ours).
pub fn prefault_ring<T>(
    producer: &mut rtrb::Producer<T>,
    consumer: &mut rtrb::Consumer<T>,
    item: impl Fn() -> T,
) {
    while producer.push(item()).is_ok() {}
    while consumer.pop().is_ok() {}
}

/// Page faults the calling thread has taken (`getrusage(RUSAGE_THREAD)`): a first touch of
/// memory is a minor fault, some µs in a VM, so a loop should take none once running.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct PageFaults {
    pub minor: u64,
    pub major: u64,
}

impl PageFaults {
    /// The calling thread's faults so far (zero where the kernel cannot tell).
    pub fn of_this_thread() -> PageFaults {
        // SAFETY: `rusage` is plain integers; zeroed is a valid value.
        #[allow(unsafe_code)]
        let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
        // SAFETY: getrusage writes one rusage into the valid, exclusively borrowed `ru`.
        #[allow(unsafe_code)]
        let ok = unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut ru) } == 0;
        if !ok {
            return PageFaults::default();
        }
        PageFaults {
            minor: ru.ru_minflt as u64,
            major: ru.ru_majflt as u64,
        }
    }

    /// The faults since `earlier`.
    pub fn since(self, earlier: PageFaults) -> PageFaults {
        PageFaults {
            minor: self.minor.saturating_sub(earlier.minor),
            major: self.major.saturating_sub(earlier.major),
        }
    }
}

/// Sleeps until the absolute monotonic time `t_ns`.
fn sleep_until(t_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: `ts` is a valid timespec; a null remainder pointer is allowed with TIMER_ABSTIME.
    // An interrupted sleep (EINTR) just returns early; the spin below covers the rest.
    #[allow(unsafe_code)]
    unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        );
    }
}

/// What the calling thread was granted.
#[derive(Debug, Clone, Copy, Serialize, PartialEq, Eq)]
pub struct ThreadSetup {
    pub timer_slack_ns: Option<u64>,
    pub sched_fifo_priority: Option<i32>,
    /// Whether the process's memory is locked (`link.lock_memory`).
    pub memory_locked: bool,
}

/// Lowers the thread's timer slack and, if `rt_priority > 0`, asks for SCHED_FIFO. Refusals
/// (no privilege) are reported in the result, not errors: the loop still runs, just later.
pub fn setup_thread(timer_slack_ns: u64, rt_priority: i32) -> ThreadSetup {
    #[allow(unsafe_code)]
    // SAFETY: prctl(PR_SET_TIMERSLACK) takes a plain integer and affects only this thread.
    let slack_ok = unsafe {
        libc::prctl(
            libc::PR_SET_TIMERSLACK,
            timer_slack_ns.max(1) as libc::c_ulong,
            0,
            0,
            0,
        )
    } == 0;
    let fifo = if rt_priority > 0 {
        let param = libc::sched_param {
            sched_priority: rt_priority,
        };
        #[allow(unsafe_code)]
        // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
        let ok = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0;
        ok.then_some(rt_priority)
    } else {
        None
    };
    ThreadSetup {
        timer_slack_ns: slack_ok.then_some(timer_slack_ns.max(1)),
        sched_fifo_priority: fifo,
        memory_locked: false,
    }
}

/// Locks every page the process has and will map (`mlockall(MCL_CURRENT | MCL_FUTURE)`): none
/// is paged out, so none faults back in. The error is the system's (no privilege: `EPERM`;
/// over `RLIMIT_MEMLOCK`: `ENOMEM`).
pub fn lock_memory() -> Result<(), std::io::Error> {
    // SAFETY: mlockall takes flags only and changes no memory the program sees.
    #[allow(unsafe_code)]
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// The loop's timing figures for a node's summary: ticks, deadline misses (ticks that started
/// more than a period late) and lateness quantiles.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct LatenessSummary {
    pub ticks: u64,
    pub deadline_misses: u64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
}

/// What a loop does after waking up later than its next deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Overrun {
    /// Run every tick, back to back until the schedule is caught up: right when the plant
    /// advances in lockstep with the ticks (the `sim` drivers), where skipping would lose time.
    CatchUp,
    /// Run one tick now, covering the elapsed periods, and re-anchor the schedule: right for
    /// hardware that runs on its own clock, where a burst of ticks with the nominal period would
    /// feed the controller readings microseconds apart. The missed deadlines are counted.
    Skip,
}

impl Overrun {
    /// Lockstep plants catch up after a late tick; hardware on its own clock skips.
    pub fn for_driver(timing: DriverTiming) -> Overrun {
        match timing {
            DriverTiming::Lockstep => Overrun::CatchUp,
            DriverTiming::OwnClock => Overrun::Skip,
        }
    }
}

/// Longest lateness the histogram resolves (µs); later ticks land in its last bin.
const LATENESS_CEILING_US: usize = 20_000;

/// Fixed-rate loop timer on absolute deadlines.
pub struct LoopTimer {
    period_ns: u64,
    spin_ns: u64,
    next_ns: u64,
    overrun: Overrun,
    /// Deadlines passed over in `Skip` mode.
    pub skipped: u64,
    /// Ticks that started more than a period late.
    pub misses: u64,
    pub lateness: Histogram,
}

/// One tick: its index, how late it started, and how many periods it covers (1, or more
/// after a skip).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    pub index: u64,
    pub late_ns: u64,
    pub deadline_ns: u64,
    pub periods: u64,
}

impl LoopTimer {
    pub fn new(period_s: f64, spin_us: u64) -> LoopTimer {
        Self::with_overrun(period_s, spin_us, Overrun::CatchUp)
    }

    pub fn with_overrun(period_s: f64, spin_us: u64, overrun: Overrun) -> LoopTimer {
        let period_ns = (period_s * 1e9).round().max(1.0) as u64;
        LoopTimer {
            period_ns,
            spin_ns: spin_us * 1000,
            next_ns: monotonic_ns() + period_ns,
            overrun,
            skipped: 0,
            misses: 0,
            lateness: Histogram::new(LATENESS_CEILING_US),
        }
    }

    pub fn summary(&self) -> LatenessSummary {
        let q = self.lateness.quantiles();
        LatenessSummary {
            ticks: q.count,
            deadline_misses: self.misses,
            p50_us: q.p50_us,
            p99_us: q.p99_us,
            p999_us: q.p999_us,
            max_us: q.max_us,
        }
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Waits for the next deadline (returns at once when already late) and accounts for it.
    #[inline]
    pub fn wait(&mut self) -> Tick {
        let deadline = self.next_ns;
        let now = monotonic_ns();
        if now + self.spin_ns < deadline {
            sleep_until(deadline - self.spin_ns);
        }
        let mut now = monotonic_ns();
        while now < deadline {
            std::hint::spin_loop();
            now = monotonic_ns();
        }
        let late = now - deadline;
        self.lateness.add_ns(late);
        if late > self.period_ns {
            self.misses += 1;
        }
        let mut periods = 1;
        self.next_ns += self.period_ns;
        if self.overrun == Overrun::Skip && self.next_ns <= now {
            let behind = (now - self.next_ns) / self.period_ns + 1;
            self.skipped += behind;
            periods += behind;
            self.next_ns += behind * self.period_ns;
        }
        Tick {
            index: self.lateness.count() - 1,
            late_ns: late,
            deadline_ns: deadline,
            periods,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// After a late wake-up in skip mode, one tick covers the missed periods and the schedule
    /// is re-anchored: the next deadline is a whole number of periods after the last, and not
    /// in the past when that tick started. (No upper bound on lateness: the host can stall
    /// any thread; the accounting must hold whatever it does.)
    #[test]
    fn skip_mode_re_anchors_and_counts() {
        let _serial = serial();
        let mut t = LoopTimer::with_overrun(1e-3, 0, Overrun::Skip);
        t.wait();
        std::thread::sleep(std::time::Duration::from_millis(5));
        let tick = t.wait();
        let started = tick.deadline_ns + tick.late_ns;
        assert!(tick.periods >= 5, "{tick:?}");
        assert_eq!(t.skipped, tick.periods - 1);
        let next = t.wait();
        let gap = next.deadline_ns - tick.deadline_ns;
        assert_eq!(gap % t.period_ns(), 0, "{tick:?} {next:?}");
        assert_eq!(gap / t.period_ns(), tick.periods, "{tick:?} {next:?}");
        assert!(next.deadline_ns > started, "{tick:?} {next:?}");
        assert_eq!(t.skipped, tick.periods - 1 + (next.periods - 1));
    }

    /// The timing tests run one at a time (a 2-core machine).
    fn serial() -> std::sync::MutexGuard<'static, ()> {
        static ONE: std::sync::Mutex<()> = std::sync::Mutex::new(());
        ONE.lock().unwrap_or_else(|e| e.into_inner())
    }

    #[test]
    fn timer_keeps_the_rate_on_average() {
        let _serial = serial();
        setup_thread(1, 0);
        let mut t = LoopTimer::new(1e-3, 50);
        let start = monotonic_ns();
        for _ in 0..50 {
            t.wait();
        }
        let elapsed_ms = (monotonic_ns() - start) as f64 / 1e6;
        // 50 ticks of 1 ms: never early; late only by scheduling noise.
        assert!(elapsed_ms >= 49.0, "{elapsed_ms}");
        assert_eq!(t.summary().ticks, 50);
    }
}
