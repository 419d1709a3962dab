//! The impairment stages a packet goes through, each with its own state: loss (random,
//! Gilbert–Elliott, blackhole), the delay with its correlated jitter, the rate-limited
//! bottleneck, and the bound on what is held for later release.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use crate::settings::{DirSettings, JitterDist};
use crate::timing::Nanos;

use super::decision::DropCause;
use super::random::{standardized, Draws};

/// What a held datagram costs against `queue_bytes` on top of its payload: the
/// release queue's bookkeeping, so that even empty datagrams cannot pile up
/// without bound.
pub const DATAGRAM_OVERHEAD: u64 = 64;

/// Datagram loss: the Gilbert–Elliott chain's state.
#[derive(Debug, Clone, Default)]
pub(super) struct Loss {
    pub(super) ge_bad: bool,
}

impl Loss {
    /// Whether a datagram is dropped, and why.
    pub(super) fn drop_cause(&mut self, s: &DirSettings, d: &Draws) -> Option<DropCause> {
        // Advance the Gilbert–Elliott chain for every datagram (even a
        // blackholed one) so its state does not depend on other knobs.
        let p_loss = if self.ge_bad {
            s.ge_loss_bad
        } else {
            s.ge_loss_good
        };
        let ge_lost = d.ge_loss < p_loss;
        self.ge_bad = if self.ge_bad {
            d.ge_trans >= s.ge_r
        } else {
            d.ge_trans < s.ge_p
        };
        if s.blackhole {
            return Some(DropCause::Blackhole);
        }
        if d.loss < s.loss || ge_lost {
            return Some(DropCause::Loss);
        }
        None
    }
}

/// Delay + jitter: the AR(1) state of the standardized jitter.
#[derive(Debug, Clone, Default)]
pub(super) struct Jitter {
    z: f64,
}

impl Jitter {
    /// The next packet's delay, its jitter correlated with the one before.
    pub(super) fn delay(&mut self, s: &DirSettings, u: [f64; 3]) -> Nanos {
        let e = standardized(s.jitter_dist, u);
        let rho = s.jitter_correlation;
        self.z = rho * self.z + (1.0 - rho * rho).sqrt() * e;
        delay_ns(s, self.z)
    }
}

/// A delay with jitter independent of the stream's (a duplicate's).
pub(super) fn independent_delay(s: &DirSettings, u: [f64; 3]) -> Nanos {
    delay_ns(s, standardized(s.jitter_dist, u))
}

/// Delay in ns for a standardized jitter value `z`.
fn delay_ns(s: &DirSettings, z: f64) -> Nanos {
    // Uniform: ±jitter has std jitter/√3, so scale the standardized sample back.
    let scale = match s.jitter_dist {
        JitterDist::Uniform => s.jitter_ms / 3f64.sqrt(),
        _ => s.jitter_ms,
    };
    let ms = s.delay_ms + scale * z;
    if ms > 0.0 {
        (ms * 1e6).round() as Nanos
    } else {
        0
    }
}

/// The rate limit: a bottleneck link of `rate_kbit` with a FIFO of `queue_bytes`.
#[derive(Debug, Clone, Default)]
pub(super) struct Bottleneck {
    /// When the bottleneck finishes its current backlog.
    free_at: Nanos,
}

impl Bottleneck {
    /// When a packet of `size` arriving at `arrival` leaves the bottleneck, and when the
    /// bottleneck is free again (kept by [`Bottleneck::commit`] once the packet is not
    /// dropped); `None`: a datagram that does not fit in the FIFO.
    pub(super) fn pass(
        &self,
        s: &DirSettings,
        arrival: Nanos,
        size: usize,
        dgram: bool,
    ) -> Option<(Nanos, Nanos)> {
        if s.rate_kbit > 0.0 {
            let bytes_per_ns = bytes_per_ns(s.rate_kbit);
            let start = self.free_at.max(arrival);
            let backlog = (start - arrival) as f64 * bytes_per_ns;
            if dgram && backlog + size as f64 > s.queue_bytes as f64 {
                return None;
            }
            let free_at = start.saturating_add(ns_for(size as f64, bytes_per_ns));
            return Some((free_at, free_at));
        }
        Some((arrival, self.free_at))
    }

    pub(super) fn commit(&mut self, free_at: Nanos) {
        self.free_at = free_at;
    }

    /// Stream mode back-pressure: how long the reader should wait at `now`
    /// before reading more, so the rate queue stays within `queue_bytes`.
    pub(super) fn backpressure_wait(&self, s: &DirSettings, now: Nanos) -> Nanos {
        if s.rate_kbit <= 0.0 {
            return 0;
        }
        let allowed = ns_for(s.queue_bytes as f64, bytes_per_ns(s.rate_kbit));
        self.free_at.saturating_sub(now).saturating_sub(allowed)
    }
}

/// A rate in kbit/s (1 kbit = 1000 bit) as bytes per ns.
fn bytes_per_ns(rate_kbit: f64) -> f64 {
    rate_kbit * 1000.0 / 8.0 / 1e9
}

/// Time to serialize `bytes` at `bytes_per_ns`, saturating at `Nanos::MAX`
/// (the settings keep the rate >= 1 kbit/s, so that stays far off; an absurd
/// rate here must not wrap to "no limit").
pub(super) fn ns_for(bytes: f64, bytes_per_ns: f64) -> Nanos {
    let ns = (bytes / bytes_per_ns).round();
    if ns.is_nan() {
        Nanos::MAX
    } else {
        // `as` saturates: +inf and anything above u64::MAX become Nanos::MAX.
        ns as Nanos
    }
}

/// Datagram mode: (release time, cost) of every datagram still held, earliest first; at
/// most `queue_bytes / DATAGRAM_OVERHEAD` entries.
#[derive(Debug, Clone, Default)]
pub(super) struct Held {
    queue: BinaryHeap<Reverse<(Nanos, u64)>>,
    /// Sum of the costs in `queue`.
    pub(super) bytes: u64,
}

impl Held {
    /// Forgets the datagrams released by `now`.
    pub(super) fn expire(&mut self, now: Nanos) {
        while let Some(&Reverse((at, cost))) = self.queue.peek() {
            if at > now {
                break;
            }
            self.queue.pop();
            self.bytes = self.bytes.saturating_sub(cost);
        }
    }

    /// Holds a datagram of `cost` until `at` if it fits in `limit`; one due at
    /// `now` is sent at once and holds nothing.
    pub(super) fn hold(&mut self, now: Nanos, at: Nanos, cost: u64, limit: u64) -> bool {
        if at <= now {
            return true;
        }
        if self.bytes.saturating_add(cost) > limit {
            return false;
        }
        self.queue.push(Reverse((at, cost)));
        self.bytes += cost;
        true
    }

    /// Datagrams held.
    #[cfg(test)]
    pub(super) fn len(&self) -> usize {
        self.queue.len()
    }
}
