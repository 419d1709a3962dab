//! Release threads: hold packets until their scheduled send time, then send.
//!
//! One thread per (link, direction) for UDP and per (connection, direction)
//! for TCP (a blocked TCP write must not delay other connections). It waits
//! on a condition variable until shortly before the earliest deadline (1 ns
//! timer slack makes that wake-up accurate) and busy-waits the rest.
//! Producers only wake it when their packet is due before the one it waits
//! for, so a steady stream costs one wake-up per release, not two. A packet
//! that is already due while nothing is queued is sent from the caller's
//! thread instead (no thread hand-off at zero delay).

use std::collections::BinaryHeap;
use std::io;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use crate::stats::LinkCounters;
use crate::timing::{self, Clock, Nanos};

/// Where released packets go.
pub(crate) trait Sink: Send + 'static {
    type Route: Send + 'static;
    /// Sends `data`; returns whether it counts as a data packet in the stats.
    fn deliver(&mut self, route: &Self::Route, data: &[u8]) -> io::Result<bool>;
    /// True while releases must be held (TCP partition).
    fn hold(&self) -> bool {
        false
    }
}

pub(crate) struct Job<R> {
    pub at: Nanos,
    pub arrival: Nanos,
    pub data: Vec<u8>,
    pub route: R,
}

struct Entry<R> {
    seq: u64,
    job: Job<R>,
}

impl<R> PartialEq for Entry<R> {
    fn eq(&self, o: &Self) -> bool {
        (self.job.at, self.seq) == (o.job.at, o.seq)
    }
}
impl<R> Eq for Entry<R> {}
impl<R> PartialOrd for Entry<R> {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl<R> Ord for Entry<R> {
    // Reversed: BinaryHeap is a max-heap; earliest (at, seq) first, so equal
    // release times keep submission order.
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        (o.job.at, o.seq).cmp(&(self.job.at, self.seq))
    }
}

/// The queue, guarded by `Shared::queue`.
struct Queue<R> {
    heap: BinaryHeap<Entry<R>>,
    seq: u64,
    /// Deadline the release thread is sleeping towards; producers notify only
    /// for earlier jobs. 0 = not sleeping (it re-checks the heap anyway).
    waiting_for: Nanos,
    producers: usize,
}

struct Shared<S: Sink> {
    sink: Mutex<S>,
    queue: Mutex<Queue<S::Route>>,
    cv: Condvar,
    pending: AtomicUsize,
    pending_bytes: AtomicUsize,
    counters: Arc<LinkCounters>,
    up: bool,
    clock: Clock,
}

impl<S: Sink> Shared<S> {
    fn lock_queue(&self) -> MutexGuard<'_, Queue<S::Route>> {
        self.queue.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn held(&self) -> bool {
        self.sink.lock().map(|s| s.hold()).unwrap_or(false)
    }

    fn deliver(&self, job: &Job<S::Route>) {
        let dir = self.counters.dir(self.up);
        let r = match self.sink.lock() {
            Ok(mut s) => s.deliver(&job.route, &job.data),
            Err(_) => Err(io::Error::other("sink poisoned")),
        };
        let t = self.clock.now();
        match r {
            Ok(true) => dir.sent(
                job.data.len(),
                t.saturating_sub(job.arrival),
                t.saturating_sub(job.at),
            ),
            Ok(false) => {}
            Err(e) => {
                dir.send_error();
                tracing::debug!("send failed: {e}");
            }
        }
    }

    fn finish(&self, bytes: usize) {
        self.pending_bytes.fetch_sub(bytes, Ordering::AcqRel);
        self.pending.fetch_sub(1, Ordering::AcqRel);
        self.counters.dir(self.up).queued_delta(-1);
    }
}

/// Timing options of release threads.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ReleaseTiming {
    pub clock: Clock,
    /// Busy-wait this long before each deadline.
    pub spin: Duration,
    /// SCHED_FIFO priority for packet threads, if wanted.
    pub rt_priority: Option<i32>,
}

impl ReleaseTiming {
    /// Prepares the calling packet-handling thread: 1 ns timer slack and, if
    /// configured, real-time priority (arrival timestamps and releases both
    /// suffer when such a thread waits behind busy normal threads).
    pub fn tune_thread(&self) {
        timing::set_thread_timer_slack_min();
        if let Some(prio) = self.rt_priority {
            if let Err(e) = timing::set_thread_realtime(prio) {
                static WARNED: AtomicBool = AtomicBool::new(false);
                if !WARNED.swap(true, Ordering::Relaxed) {
                    tracing::warn!(
                        "cannot set real-time priority {prio} (needs root or CAP_SYS_NICE): {e}"
                    );
                }
            }
        }
    }
}

/// Producer handle of a release thread. The thread ends once every handle
/// is dropped and the queue is empty (or at `stop`).
pub(crate) struct Releaser<S: Sink> {
    shared: Arc<Shared<S>>,
}

impl<S: Sink> Clone for Releaser<S> {
    fn clone(&self) -> Self {
        self.shared.lock_queue().producers += 1;
        Self {
            shared: self.shared.clone(),
        }
    }
}

impl<S: Sink> Drop for Releaser<S> {
    fn drop(&mut self) {
        self.shared.lock_queue().producers -= 1;
        self.shared.cv.notify_one();
    }
}

impl<S: Sink> Releaser<S> {
    /// Starts a release thread named `name`.
    pub fn spawn(
        name: String,
        sink: S,
        counters: Arc<LinkCounters>,
        up: bool,
        timing: ReleaseTiming,
        stop: Arc<AtomicBool>,
    ) -> io::Result<(Self, JoinHandle<()>)> {
        let shared = Arc::new(Shared {
            sink: Mutex::new(sink),
            queue: Mutex::new(Queue {
                heap: BinaryHeap::new(),
                seq: 0,
                waiting_for: 0,
                producers: 1,
            }),
            cv: Condvar::new(),
            pending: AtomicUsize::new(0),
            pending_bytes: AtomicUsize::new(0),
            counters,
            up,
            clock: timing.clock,
        });
        let sh = shared.clone();
        let h = std::thread::Builder::new()
            .name(name)
            .spawn(move || release_loop(&sh, timing, &stop))?;
        Ok((Self { shared }, h))
    }

    /// Queues a packet, or sends it right away if it is due and nothing
    /// older is waiting (which keeps the order).
    pub fn submit(&self, job: Job<S::Route>) {
        let sh = &self.shared;
        if sh.pending.load(Ordering::Acquire) == 0 && job.at <= sh.clock.now() && !sh.held() {
            sh.deliver(&job);
            return;
        }
        sh.pending.fetch_add(1, Ordering::AcqRel);
        sh.pending_bytes.fetch_add(job.data.len(), Ordering::AcqRel);
        sh.counters.dir(sh.up).queued_delta(1);
        let at = job.at;
        let wake = {
            let mut q = sh.lock_queue();
            let seq = q.seq;
            q.seq += 1;
            q.heap.push(Entry { seq, job });
            at < q.waiting_for
        };
        if wake {
            sh.cv.notify_one();
        }
    }

    /// Bytes waiting for release (for TCP back-pressure).
    pub fn pending_bytes(&self) -> usize {
        self.shared.pending_bytes.load(Ordering::Acquire)
    }

    /// Packets waiting for release.
    pub fn pending(&self) -> usize {
        self.shared.pending.load(Ordering::Acquire)
    }
}

/// Cap on the wake-up latency estimate, so a loaded machine cannot turn the
/// final busy-wait into a long spin.
const MAX_WAKE_EST: Nanos = 200_000;

/// Longest single wait, so `stop` is noticed promptly.
const POLL: Duration = Duration::from_millis(100);

fn release_loop<S: Sink>(sh: &Shared<S>, opts: ReleaseTiming, stop: &AtomicBool) {
    opts.tune_thread();
    let spin_ns = opts.spin.as_nanos() as Nanos;
    // Estimated lateness of a timed wake-up (~50 µs on a small VM).
    let mut wake_est: Nanos = 50_000;
    let mut q = sh.lock_queue();
    loop {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let Some(at) = q.heap.peek().map(|e| e.job.at) else {
            if q.producers == 0 {
                break;
            }
            q.waiting_for = Nanos::MAX;
            q = sh
                .cv
                .wait_timeout(q, POLL)
                .unwrap_or_else(|p| p.into_inner())
                .0;
            q.waiting_for = 0;
            continue;
        };
        let now = sh.clock.now();
        // Wake early by the typical wake-up latency plus the spin budget, so
        // the busy-wait stays ~spin long whatever the machine's timer latency.
        let early = wake_est + spin_ns;
        if at > now + early {
            let target = at - early;
            let d = Duration::from_nanos(target - now);
            q.waiting_for = at;
            let (g, res) = sh
                .cv
                .wait_timeout(q, d.min(POLL))
                .unwrap_or_else(|p| p.into_inner());
            q = g;
            q.waiting_for = 0;
            if res.timed_out() && d <= POLL {
                let late = sh.clock.now().saturating_sub(target).min(MAX_WAKE_EST);
                // EWMA with gain 1/16: follows load changes, ignores single outliers.
                wake_est = (wake_est * 15 + late) / 16;
            }
            continue;
        }
        // Spin without the lock so producers are not blocked meanwhile.
        drop(q);
        timing::spin_until(&sh.clock, at);
        if sh.held() {
            // Partitioned TCP: keep everything until healed.
            std::thread::sleep(Duration::from_millis(2));
            q = sh.lock_queue();
            continue;
        }
        q = sh.lock_queue();
        // The top may now be an even earlier job submitted meanwhile: also due.
        let Some(e) = q.heap.pop() else { continue };
        drop(q);
        sh.deliver(&e.job);
        sh.finish(e.job.data.len());
        q = sh.lock_queue();
    }
    // Stopping: discard what is left so the counters end consistent.
    let left: Vec<Entry<S::Route>> = q.heap.drain().collect();
    drop(q);
    for e in left {
        sh.finish(e.job.data.len());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(clock: Clock) -> ReleaseTiming {
        ReleaseTiming {
            clock,
            spin: Duration::from_micros(50),
            rt_priority: None,
        }
    }

    struct Rec(Arc<Mutex<Vec<(u8, Nanos)>>>, Clock);
    impl Sink for Rec {
        type Route = ();
        fn deliver(&mut self, _: &(), data: &[u8]) -> io::Result<bool> {
            if let Ok(mut v) = self.0.lock() {
                v.push((data[0], self.1.now()));
            }
            Ok(true)
        }
    }

    #[test]
    fn releases_in_time_order_close_to_deadline() {
        let clock = Clock::new();
        let log = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(LinkCounters::default());
        let (r, h) = Releaser::spawn(
            "t".into(),
            Rec(log.clone(), clock),
            counters.clone(),
            true,
            opts(clock),
            stop,
        )
        .unwrap();
        let t0 = clock.now() + 20_000_000;
        // Submitted out of order; equal deadlines keep submission order.
        for (tag, off) in [(3u8, 6), (1, 2), (2, 4), (4, 6)] {
            r.submit(Job {
                at: t0 + off * 1_000_000,
                arrival: t0,
                data: vec![tag],
                route: (),
            });
        }
        drop(r);
        h.join().unwrap();
        let v = log.lock().unwrap().clone();
        let tags: Vec<u8> = v.iter().map(|x| x.0).collect();
        assert_eq!(tags, vec![1, 2, 3, 4]);
        for (i, (_, t)) in v.iter().enumerate() {
            let want = t0 + [2, 4, 6, 6][i] * 1_000_000;
            assert!(*t >= want, "released early");
            // Generous bound: this is a unit test on a shared 2-core box.
            assert!(
                *t - want < 5_000_000,
                "released {} µs late",
                (*t - want) / 1000
            );
        }
        let s = counters.up.snapshot();
        assert_eq!((s.packets_out, s.queued), (4, 0));
    }

    #[test]
    fn due_packet_with_empty_queue_goes_out_inline() {
        let clock = Clock::new();
        let log = Arc::new(Mutex::new(Vec::new()));
        let (r, h) = Releaser::spawn(
            "t".into(),
            Rec(log.clone(), clock),
            Arc::new(LinkCounters::default()),
            false,
            opts(clock),
            Arc::new(AtomicBool::new(false)),
        )
        .unwrap();
        let now = clock.now();
        r.submit(Job {
            at: now,
            arrival: now,
            data: vec![9],
            route: (),
        });
        // Delivered synchronously: visible before any thread hand-off.
        assert_eq!(log.lock().unwrap().len(), 1);
        drop(r);
        h.join().unwrap();
    }
}
