//! Per-link, per-direction counters and a recent window of achieved delays.

use std::sync::atomic::{AtomicI64, AtomicU64, Ordering::Relaxed};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};
use teleop_common::histogram::rank;

use crate::pipeline::DropCause;
use crate::timing::Nanos;

/// Number of most recent samples the delay percentiles are computed over.
pub const WINDOW: usize = 4096;

/// Ring buffer of the last [`WINDOW`] samples, ns.
#[derive(Debug, Default)]
struct Ring {
    buf: Vec<Nanos>,
    next: usize,
}

impl Ring {
    fn push(&mut self, v: Nanos) {
        if self.buf.len() < WINDOW {
            self.buf.push(v);
        } else {
            self.buf[self.next] = v;
        }
        self.next = (self.next + 1) % WINDOW;
    }
}

/// Percentiles over the recent window, µs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    pub samples: usize,
    pub mean: f64,
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

impl Percentiles {
    pub fn of_ns(v: &[Nanos]) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        let mut s = v.to_vec();
        s.sort_unstable();
        // The project's one quantile rule (nearest rank).
        let q = |p: f64| s[rank(s.len(), p)] as f64 / 1e3;
        Self {
            samples: s.len(),
            mean: s.iter().map(|&x| x as f64).sum::<f64>() / s.len() as f64 / 1e3,
            p50: q(0.5),
            p99: q(0.99),
            max: q(1.0),
        }
    }
}

/// Live counters of one direction (shared by all its threads).
#[derive(Debug, Default)]
pub struct DirCounters {
    packets_in: AtomicU64,
    bytes_in: AtomicU64,
    packets_out: AtomicU64,
    bytes_out: AtomicU64,
    dropped_loss: AtomicU64,
    dropped_blackhole: AtomicU64,
    dropped_queue: AtomicU64,
    send_errors: AtomicU64,
    duplicated: AtomicU64,
    reordered: AtomicU64,
    queued: AtomicI64,
    window: Mutex<(Ring, Ring)>,
}

impl DirCounters {
    pub fn arrived(&self, bytes: usize) {
        self.packets_in.fetch_add(1, Relaxed);
        self.bytes_in.fetch_add(bytes as u64, Relaxed);
    }

    pub fn dropped(&self, cause: DropCause) {
        match cause {
            DropCause::Loss => &self.dropped_loss,
            DropCause::Blackhole => &self.dropped_blackhole,
            DropCause::Queue => &self.dropped_queue,
        }
        .fetch_add(1, Relaxed);
    }

    pub fn duplicated(&self) {
        self.duplicated.fetch_add(1, Relaxed);
    }

    pub fn reordered(&self) {
        self.reordered.fetch_add(1, Relaxed);
    }

    pub fn send_error(&self) {
        self.send_errors.fetch_add(1, Relaxed);
    }

    pub fn queued_delta(&self, d: i64) {
        self.queued.fetch_add(d, Relaxed);
    }

    /// Records a send: achieved delay (sent − arrival) and scheduling error
    /// (sent − scheduled release), both ns.
    pub fn sent(&self, bytes: usize, delay: Nanos, sched_error: Nanos) {
        self.packets_out.fetch_add(1, Relaxed);
        self.bytes_out.fetch_add(bytes as u64, Relaxed);
        if let Ok(mut w) = self.window.lock() {
            w.0.push(delay);
            w.1.push(sched_error);
        }
    }

    pub fn reset(&self) {
        for c in [
            &self.packets_in,
            &self.bytes_in,
            &self.packets_out,
            &self.bytes_out,
            &self.dropped_loss,
            &self.dropped_blackhole,
            &self.dropped_queue,
            &self.send_errors,
            &self.duplicated,
            &self.reordered,
        ] {
            c.store(0, Relaxed);
        }
        if let Ok(mut w) = self.window.lock() {
            *w = Default::default();
        }
    }

    pub fn snapshot(&self) -> DirStats {
        let (delay_us, sched_error_us) = match self.window.lock() {
            Ok(w) => (Percentiles::of_ns(&w.0.buf), Percentiles::of_ns(&w.1.buf)),
            Err(_) => Default::default(),
        };
        DirStats {
            packets_in: self.packets_in.load(Relaxed),
            bytes_in: self.bytes_in.load(Relaxed),
            packets_out: self.packets_out.load(Relaxed),
            bytes_out: self.bytes_out.load(Relaxed),
            dropped_loss: self.dropped_loss.load(Relaxed),
            dropped_blackhole: self.dropped_blackhole.load(Relaxed),
            dropped_queue: self.dropped_queue.load(Relaxed),
            send_errors: self.send_errors.load(Relaxed),
            duplicated: self.duplicated.load(Relaxed),
            reordered: self.reordered.load(Relaxed),
            queued: self.queued.load(Relaxed).max(0) as u64,
            delay_us,
            sched_error_us,
        }
    }
}

/// Snapshot of one direction. "Packets" are datagrams on UDP and read
/// chunks on TCP.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DirStats {
    pub packets_in: u64,
    pub bytes_in: u64,
    pub packets_out: u64,
    pub bytes_out: u64,
    pub dropped_loss: u64,
    pub dropped_blackhole: u64,
    pub dropped_queue: u64,
    pub send_errors: u64,
    pub duplicated: u64,
    pub reordered: u64,
    /// Packets currently waiting for release.
    pub queued: u64,
    /// Achieved delay = send time − arrival time, recent window, µs.
    pub delay_us: Percentiles,
    /// Send time − scheduled release time, recent window, µs.
    pub sched_error_us: Percentiles,
}

/// Live counters of one link.
#[derive(Debug, Default)]
pub struct LinkCounters {
    pub up: DirCounters,
    pub down: DirCounters,
    pub connections_total: AtomicU64,
    pub connections_active: AtomicI64,
    pub connections_rejected: AtomicU64,
}

impl LinkCounters {
    pub fn dir(&self, up: bool) -> &DirCounters {
        if up {
            &self.up
        } else {
            &self.down
        }
    }
}

/// Snapshot of one link.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LinkStats {
    pub name: String,
    pub proto: String,
    pub listen: String,
    pub upstream: String,
    /// TCP connections or UDP client mappings: ever created / open now.
    pub connections_total: u64,
    pub connections_active: u64,
    /// While the link had `MAX_CONNECTIONS` open: TCP connections closed at once, datagrams
    /// from a UDP source without a mapping dropped.
    #[serde(default)]
    pub connections_rejected: u64,
    pub up: DirStats,
    pub down: DirStats,
}

/// Live counters of the HTTP control API.
#[derive(Debug, Default)]
pub struct ControlCounters {
    requests: AtomicU64,
    rejected_malformed: AtomicU64,
    rejected_too_large: AtomicU64,
    rejected_timeout: AtomicU64,
    rejected_busy: AtomicU64,
}

/// Why the control API refused a connection or request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlReject {
    /// Not HTTP/1.x as the API speaks it (bad request line or header, chunked body).
    Malformed,
    /// Head or body over its limit.
    TooLarge,
    /// The whole request did not arrive within the deadline.
    Timeout,
    /// Every handler slot was taken.
    Busy,
}

impl ControlCounters {
    /// A request read completely (whatever the answer).
    pub fn request(&self) {
        self.requests.fetch_add(1, Relaxed);
    }

    pub fn rejected(&self, why: ControlReject) {
        match why {
            ControlReject::Malformed => &self.rejected_malformed,
            ControlReject::TooLarge => &self.rejected_too_large,
            ControlReject::Timeout => &self.rejected_timeout,
            ControlReject::Busy => &self.rejected_busy,
        }
        .fetch_add(1, Relaxed);
    }

    pub fn snapshot(&self) -> ControlStats {
        ControlStats {
            requests: self.requests.load(Relaxed),
            rejected_malformed: self.rejected_malformed.load(Relaxed),
            rejected_too_large: self.rejected_too_large.load(Relaxed),
            rejected_timeout: self.rejected_timeout.load(Relaxed),
            rejected_busy: self.rejected_busy.load(Relaxed),
        }
    }

    pub fn reset(&self) {
        for c in [
            &self.requests,
            &self.rejected_malformed,
            &self.rejected_too_large,
            &self.rejected_timeout,
            &self.rejected_busy,
        ] {
            c.store(0, Relaxed);
        }
    }
}

/// Snapshot of the control API's counters.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ControlStats {
    /// Requests read completely and answered.
    pub requests: u64,
    /// Connections refused for a malformed request (HTTP 400/411, or no answer).
    pub rejected_malformed: u64,
    /// Requests with a head or body over the limit (HTTP 431/413).
    pub rejected_too_large: u64,
    /// Requests not complete within the deadline (HTTP 408, connection closed).
    pub rejected_timeout: u64,
    /// Connections refused because every handler was busy (HTTP 503).
    pub rejected_busy: u64,
}

/// Snapshot of the whole proxy (`GET /stats`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub uptime_s: f64,
    pub seed: u64,
    pub links: Vec<LinkStats>,
    /// The control API's own counters (hostile or broken clients show here).
    #[serde(default)]
    pub control: ControlStats,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_and_window() {
        let c = DirCounters::default();
        for i in 0..(WINDOW as u64 + 100) {
            c.sent(10, (i % 100) * 1000, 5_000);
        }
        let s = c.snapshot();
        assert_eq!(s.packets_out, WINDOW as u64 + 100);
        assert_eq!(s.delay_us.samples, WINDOW);
        assert!((s.delay_us.p50 - 50.0).abs() <= 1.0);
        assert_eq!(s.delay_us.max, 99.0);
        assert_eq!(s.sched_error_us.p99, 5.0);
        c.dropped(DropCause::Queue);
        assert_eq!(c.snapshot().dropped_queue, 1);
        c.reset();
        assert_eq!(c.snapshot(), DirStats::default());
    }
}
