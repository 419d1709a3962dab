//! Live delay and stability: every interval, the node's measured round trip and the Llewellyn
//! margin of its running gains at that delay (`teleop stability` evaluated in the background),
//! with a warning when the delay exceeds the largest one the gains pass for.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use teleop_common::stability::{analyze, TwoPort};

/// The shared value the control loop updates: the round trip (ns; 0: not measured yet) and
/// when the message that measured it arrived (steady clock, ns).
#[derive(Clone, Default)]
pub struct RttCell(Arc<(AtomicU64, AtomicU64)>);

/// What the monitor has to say about the round trip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RttReading {
    NotYet,
    Current {
        rtt_s: f64,
    },
    /// No message from the peer for `age_s`: the last round trip is not the link's now.
    Stale {
        rtt_s: f64,
        age_s: f64,
    },
}

impl RttCell {
    #[inline]
    pub fn set(&self, rtt_ns: u64, rx_ns: u64) {
        self.0 .1.store(rx_ns, Ordering::Relaxed);
        self.0 .0.store(rtt_ns, Ordering::Relaxed);
    }
    pub fn get_s(&self) -> Option<f64> {
        let v = self.0 .0.load(Ordering::Relaxed);
        (v > 0).then_some(v as f64 * 1e-9)
    }
    /// The round trip at `now_ns`, stale when its message is older than `stale_ns`.
    pub fn reading(&self, now_ns: u64, stale_ns: u64) -> RttReading {
        let Some(rtt_s) = self.get_s() else {
            return RttReading::NotYet;
        };
        let age_ns = now_ns.saturating_sub(self.0 .1.load(Ordering::Relaxed));
        if age_ns > stale_ns {
            RttReading::Stale {
                rtt_s,
                age_s: age_ns as f64 * 1e-9,
            }
        } else {
            RttReading::Current { rtt_s }
        }
    }
}

pub struct Monitor {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

/// The Llewellyn verdict at a given total delay (the split between T1 and T2 does not change η).
pub fn margin_at(
    params: &TwoPort,
    rtt_s: f64,
    band: (f64, f64),
    per_decade: usize,
) -> (bool, Option<f64>) {
    let mut p = *params;
    p.t1 = rtt_s / 2.0;
    p.t2 = rtt_s / 2.0;
    let a = analyze(&p, band.0, band.1, per_decade);
    (a.absolutely_stable, a.margin)
}

impl Monitor {
    /// Starts logging every `interval` for node `name`; `waiting` (whether the peer is on the
    /// link, and what to log while it is not) replaces the round trip until the peer appears.
    pub fn start(
        name: &'static str,
        params: TwoPort,
        band: (f64, f64),
        rtt: RttCell,
        waiting: (Arc<AtomicBool>, String),
        interval: Duration,
    ) -> Monitor {
        let configured = analyze(&params, band.0, band.1, 500);
        let max_delay = configured.max_total_delay_s;
        tracing::info!(
            "{name}: gains pass Llewellyn's criterion for a total delay up to {} (configured T1+T2 = {} s, margin {})",
            max_delay.map_or("any".to_string(), |t| format!("{t:.3} s")),
            params.t1 + params.t2,
            configured.margin.map_or("unbounded".to_string(), |m| format!("{m:.3}"))
        );
        let stop = Arc::new(AtomicBool::new(false));
        let stop2 = Arc::clone(&stop);
        let handle = std::thread::Builder::new()
            .name(format!("{name}-monitor"))
            .spawn(move || {
                let mut warned = false;
                // A whole interval without a message: the last round trip is history.
                let stale_ns = interval.as_nanos().min(u128::from(u64::MAX)) as u64;
                while !stop2.load(Ordering::Relaxed) {
                    std::thread::park_timeout(interval);
                    if stop2.load(Ordering::Relaxed) {
                        break;
                    }
                    let rtt_s = match rtt.reading(crate::rt::monotonic_ns(), stale_ns) {
                        RttReading::NotYet if !waiting.0.load(Ordering::Relaxed) => {
                            tracing::info!("{name}: {}", waiting.1);
                            continue;
                        }
                        RttReading::NotYet => {
                            tracing::info!(
                                "{name}: round trip not measured yet (no echo from the peer)"
                            );
                            continue;
                        }
                        RttReading::Stale { rtt_s, age_s } => {
                            tracing::info!(
                                "{name}: no message from the peer for {age_s:.1} s (the last round trip measured {rtt_s:.4} s)"
                            );
                            continue;
                        }
                        RttReading::Current { rtt_s } => rtt_s,
                    };
                    let (ok, margin) = margin_at(&params, rtt_s, band, 200);
                    tracing::info!(
                        "{name}: measured round trip {:.4} s; Llewellyn at this delay: {} (margin {})",
                        rtt_s,
                        if ok { "absolutely stable" } else { "POTENTIALLY UNSTABLE" },
                        margin.map_or("unbounded".to_string(), |m| format!("{m:.3}"))
                    );
                    let over = max_delay.is_some_and(|t| rtt_s > t);
                    if over && !warned {
                        tracing::warn!(
                            "{name}: measured round trip {:.4} s exceeds the largest total delay these gains pass for ({:.4} s)",
                            rtt_s,
                            max_delay.unwrap_or(f64::INFINITY)
                        );
                    }
                    warned = over;
                }
            })
            .ok();
        Monitor { stop, handle }
    }

    pub fn stop(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            h.thread().unpark();
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A round trip whose message is older than the monitor's interval is reported as stale,
    /// not as the link's (it logged 0.2006 s "absolutely stable" through a 20 s partition).
    #[test]
    fn an_old_round_trip_reads_as_stale() {
        let cell = RttCell::default();
        assert_eq!(
            cell.reading(5_000_000_000, 2_000_000_000),
            RttReading::NotYet
        );
        cell.set(200_600_000, 10_000_000_000);
        assert_eq!(
            cell.reading(11_000_000_000, 2_000_000_000),
            RttReading::Current { rtt_s: 0.2006 }
        );
        assert_eq!(
            cell.reading(30_000_000_000, 2_000_000_000),
            RttReading::Stale {
                rtt_s: 0.2006,
                age_s: 20.0
            }
        );
    }

    /// The shipped impedances with kf = 100, T1 + T2 = 1.5 s: b̄m = 0.52 fails and 0.7 passes at
    /// the monitor's 200 points per decade as at 2000, with the same margin (the bounds decide,
    /// not the grid; the old grid called 0.52 stable).
    #[test]
    fn monitor_grid_does_not_change_the_verdict() {
        let p = teleop_common::config::Config::default().two_port();
        assert_eq!((p.kf, p.t1 + p.t2), (100.0, 1.5), "the shipped design");
        let band = (1e-3, std::f64::consts::PI * 1e4);
        for (bm, stable) in [(0.52, false), (0.7, true)] {
            let q = TwoPort { bm, ..p };
            let fine = analyze(&q, band.0, band.1, 2000);
            let (ok, margin) = margin_at(&q, 1.5, band, 200);
            assert_eq!(ok, stable, "b̄m {bm}");
            assert_eq!(fine.absolutely_stable, stable, "b̄m {bm}");
            let (m, m_fine) = (margin.unwrap(), fine.margin.unwrap());
            assert!(
                (m - m_fine).abs() <= 1e-5 * m_fine,
                "b̄m {bm}: {m} vs {m_fine}"
            );
        }
    }
}
