//! Pure, deterministic impairment pipeline (no sockets, no clock).
//!
//! Given the settings, its own seeded RNG, the arrival time and the size of a
//! packet (UDP datagram) or chunk (one TCP read), it decides: drop (and why),
//! deliver at time T, or deliver twice at T1 and T2. The socket code only
//! executes these decisions, so every statistical property is unit-tested here.
//!
//! Per packet, in order:
//! 1. datagrams only: blackhole → drop; random loss; Gilbert–Elliott loss
//!    (decided by the state the packet arrives in, then the state transitions);
//! 2. rate limit: a bottleneck link of `rate_kbit` with a FIFO of `queue_bytes`;
//!    the packet leaves it after its serialization time (datagrams that do not
//!    fit are dropped; streams use [`Pipeline::backpressure_wait`] instead);
//! 3. delay + jitter (optionally AR(1)-correlated), clamped at >= 0;
//! 4. datagrams: `reorder` → skip the delay; `duplicate` → a second copy with
//!    an independent jitter sample; streams: release = max(previous release, T)
//!    so bytes are never reordered;
//! 5. datagrams: everything held for later release (rate queue and delay line
//!    together, each datagram costing its size + [`DATAGRAM_OVERHEAD`]) stays
//!    within `queue_bytes`, rate limit or not: a datagram that does not fit is
//!    dropped ([`DropCause::Queue`]; a duplicate that does not fit is not sent).
//!    Like Linux netem's `limit`, this bounds the memory a flood can take.
//!
//! A fixed number of random draws is consumed per packet whatever the
//! settings, so changing one knob does not reshuffle the others' decisions.

mod decision;
mod random;
mod stages;

pub use decision::{Decision, DropCause, Mode};
pub use random::stream_id;
pub use stages::DATAGRAM_OVERHEAD;

use crate::settings::DirSettings;
use crate::timing::Nanos;

use random::Source;
use stages::{independent_delay, Bottleneck, Held, Jitter, Loss};

/// The per-direction impairment state machine.
#[derive(Debug, Clone)]
pub struct Pipeline {
    mode: Mode,
    rng: Source,
    loss: Loss,
    jitter: Jitter,
    /// Stream mode: release time of the previous chunk.
    last_release: Nanos,
    rate: Bottleneck,
    held: Held,
}

impl Pipeline {
    /// A pipeline whose RNG is ChaCha8 seeded with `seed` on stream `stream`
    /// (use [`stream_id`] so each link, connection and direction differs).
    pub fn new(mode: Mode, seed: u64, stream: u64) -> Self {
        Self {
            mode,
            rng: Source::new(seed, stream),
            loss: Loss::default(),
            jitter: Jitter::default(),
            last_release: 0,
            rate: Bottleneck::default(),
            held: Held::default(),
        }
    }

    /// Bytes (with [`DATAGRAM_OVERHEAD`] each) of the datagrams held at the
    /// last decision: what counts against `queue_bytes`.
    pub fn held_bytes(&self) -> u64 {
        self.held.bytes
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Whether the Gilbert–Elliott chain is in the bad state.
    pub fn ge_bad(&self) -> bool {
        self.loss.ge_bad
    }

    /// Decides the fate of a packet of `size` bytes arriving at `arrival`.
    pub fn decide(&mut self, s: &DirSettings, arrival: Nanos, size: usize) -> Decision {
        let d = self.rng.draws();
        let delay = self.jitter.delay(s, d.jitter);

        let dgram = self.mode == Mode::Datagram;
        if dgram {
            if let Some(cause) = self.loss.drop_cause(s, &d) {
                return Decision::Drop(cause);
            }
        }

        let Some((base, link_free_at)) = self.rate.pass(s, arrival, size, dgram) else {
            return Decision::Drop(DropCause::Queue);
        };

        let mut at = base.saturating_add(delay);
        let mut reordered = false;
        let decision = match self.mode {
            Mode::Datagram => {
                if d.reorder < s.reorder && delay > 0 {
                    at = base;
                    reordered = true;
                }
                self.held.expire(arrival);
                let cost = (size as u64).saturating_add(DATAGRAM_OVERHEAD);
                if !self.held.hold(arrival, at, cost, s.queue_bytes) {
                    return Decision::Drop(DropCause::Queue);
                }
                let dup_at = base.saturating_add(independent_delay(s, d.dup_jitter));
                if d.dup < s.duplicate && self.held.hold(arrival, dup_at, cost, s.queue_bytes) {
                    Decision::Duplicate {
                        at,
                        dup_at,
                        reordered,
                    }
                } else {
                    Decision::Deliver { at, reordered }
                }
            }
            Mode::Stream => {
                at = at.max(self.last_release);
                self.last_release = at;
                Decision::Deliver { at, reordered }
            }
        };
        self.rate.commit(link_free_at);
        decision
    }

    /// Stream mode back-pressure: how long the reader should wait at `now`
    /// before reading more, so the rate queue stays within `queue_bytes`.
    pub fn backpressure_wait(&self, s: &DirSettings, now: Nanos) -> Nanos {
        self.rate.backpressure_wait(s, now)
    }
}

#[cfg(test)]
mod tests {
    use super::stages::ns_for;
    use super::*;
    use crate::settings::JitterDist;

    const MS: Nanos = 1_000_000;

    fn dir() -> DirSettings {
        DirSettings::default()
    }

    fn run(p: &mut Pipeline, s: &DirSettings, n: usize, gap: Nanos, size: usize) -> Vec<Decision> {
        (0..n)
            .map(|i| p.decide(s, i as Nanos * gap, size))
            .collect()
    }

    fn delays(p: &mut Pipeline, s: &DirSettings, n: usize) -> Vec<f64> {
        (0..n)
            .map(|i| {
                let t = i as Nanos * MS;
                match p.decide(s, t, 100) {
                    Decision::Deliver { at, .. } => (at - t) as f64 / 1e6,
                    other => panic!("unexpected {other:?}"),
                }
            })
            .collect()
    }

    fn mean_std(v: &[f64]) -> (f64, f64) {
        let n = v.len() as f64;
        let m = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
        (m, var.sqrt())
    }

    fn is_loss(d: &Decision) -> bool {
        matches!(d, Decision::Drop(DropCause::Loss))
    }

    #[test]
    fn zero_settings_deliver_at_arrival() {
        let mut p = Pipeline::new(Mode::Datagram, 1, 0);
        for d in run(&mut p, &dir(), 1000, 1000, 64).iter().enumerate() {
            assert_eq!(
                *d.1,
                Decision::Deliver {
                    at: d.0 as Nanos * 1000,
                    reordered: false
                }
            );
        }
    }

    #[test]
    fn loss_rate_within_binomial_bounds_over_seed_sweep() {
        let s = DirSettings { loss: 0.1, ..dir() };
        let n = 10_000usize;
        let sigma = (n as f64 * 0.1 * 0.9).sqrt();
        let mut total = 0usize;
        for seed in 0..20 {
            let mut p = Pipeline::new(Mode::Datagram, seed, 0);
            let lost = run(&mut p, &s, n, MS, 64)
                .iter()
                .filter(|d| is_loss(d))
                .count();
            // 4.5 sigma per seed: false alarm odds ~1e-5 per seed.
            assert!(
                (lost as f64 - 1000.0).abs() < 4.5 * sigma,
                "seed {seed}: {lost} lost of {n}"
            );
            total += lost;
        }
        let tsigma = (20.0 * n as f64 * 0.1 * 0.9).sqrt();
        assert!(
            (total as f64 - 20_000.0).abs() < 4.0 * tsigma,
            "total {total}"
        );
    }

    /// Loss outcomes and the mean length of runs of consecutive losses.
    fn loss_stats(ds: &[Decision]) -> (f64, f64) {
        let lost = ds.iter().filter(|d| is_loss(d)).count();
        let (mut bursts, mut run) = (0usize, false);
        for d in ds {
            let l = is_loss(d);
            if l && !run {
                bursts += 1;
            }
            run = l;
        }
        (
            lost as f64 / ds.len() as f64,
            lost as f64 / bursts.max(1) as f64,
        )
    }

    #[test]
    fn gilbert_elliott_matches_stationary_rate_and_is_bursty() {
        // Simple Gilbert: all lost in bad, none in good.
        let (p, r) = (0.05, 0.25);
        let s = DirSettings {
            ge_p: p,
            ge_r: r,
            ..dir()
        };
        let mut pl = Pipeline::new(Mode::Datagram, 7, 0);
        let ds = run(&mut pl, &s, 200_000, MS, 64);
        let (rate, burst) = loss_stats(&ds);
        let expect = p / (p + r);
        assert!((rate - expect).abs() < 0.01, "rate {rate} vs {expect}");
        assert!(
            (burst - 1.0 / r).abs() < 0.3,
            "burst {burst} vs {}",
            1.0 / r
        );
        // Bernoulli at the same rate would have bursts of 1/(1-rate) ≈ 1.2.
        let b = DirSettings {
            loss: expect,
            ..dir()
        };
        let mut pb = Pipeline::new(Mode::Datagram, 7, 0);
        let (_, bburst) = loss_stats(&run(&mut pb, &b, 200_000, MS, 64));
        assert!(bburst < 1.4 && burst > 2.5 * bburst, "{burst} vs {bburst}");

        // Full model: loss 1-k in good, 1-h in bad.
        let (p, r, lb, lg) = (0.02, 0.2, 0.8, 0.01);
        let s = DirSettings {
            ge_p: p,
            ge_r: r,
            ge_loss_bad: lb,
            ge_loss_good: lg,
            ..dir()
        };
        let mut pl = Pipeline::new(Mode::Datagram, 9, 0);
        let (rate, _) = loss_stats(&run(&mut pl, &s, 300_000, MS, 64));
        let pib = p / (p + r);
        let expect = (1.0 - pib) * lg + pib * lb;
        assert!((rate - expect).abs() < 0.006, "rate {rate} vs {expect}");
    }

    #[test]
    fn normal_and_uniform_jitter_have_configured_moments() {
        let s = DirSettings {
            delay_ms: 10.0,
            jitter_ms: 2.0,
            jitter_dist: JitterDist::Normal,
            ..dir()
        };
        let v = delays(&mut Pipeline::new(Mode::Datagram, 3, 0), &s, 50_000);
        let (m, sd) = mean_std(&v);
        assert!((m - 10.0).abs() < 0.05, "mean {m}");
        assert!((sd - 2.0).abs() < 0.05, "std {sd}");

        let s = DirSettings {
            jitter_dist: JitterDist::Uniform,
            ..s
        };
        let v = delays(&mut Pipeline::new(Mode::Datagram, 3, 0), &s, 50_000);
        let (m, sd) = mean_std(&v);
        assert!((m - 10.0).abs() < 0.05, "mean {m}");
        assert!((sd - 2.0 / 3f64.sqrt()).abs() < 0.03, "std {sd}");
        let (lo, hi) = v
            .iter()
            .fold((f64::MAX, f64::MIN), |a, &x| (a.0.min(x), a.1.max(x)));
        assert!(lo >= 8.0 - 1e-6 && hi <= 12.0 + 1e-6 && lo < 8.05 && hi > 11.95);
    }

    #[test]
    fn pareto_jitter_has_configured_mean_and_right_tail() {
        for dist in [JitterDist::Pareto, JitterDist::Paretonormal] {
            let s = DirSettings {
                delay_ms: 20.0,
                jitter_ms: 2.0,
                jitter_dist: dist,
                ..dir()
            };
            let mut v = delays(&mut Pipeline::new(Mode::Datagram, 5, 0), &s, 100_000);
            let (m, sd) = mean_std(&v);
            assert!((m - 20.0).abs() < 0.1, "{dist:?} mean {m}");
            assert!((sd - 2.0).abs() < 0.3, "{dist:?} std {sd}");
            v.sort_by(f64::total_cmp);
            let q = |p: f64| teleop_common::histogram::quantile_sorted(&v, p).unwrap();
            // Right-skewed: the upper tail is longer than the lower one.
            assert!(q(0.999) - q(0.5) > 2.0 * (q(0.5) - q(0.001)), "{dist:?}");
        }
    }

    #[test]
    fn correlated_jitter_keeps_std_and_has_lag1_autocorrelation() {
        let s = DirSettings {
            delay_ms: 10.0,
            jitter_ms: 1.0,
            jitter_dist: JitterDist::Normal,
            jitter_correlation: 0.8,
            ..dir()
        };
        let v = delays(&mut Pipeline::new(Mode::Datagram, 11, 0), &s, 100_000);
        let (m, sd) = mean_std(&v);
        assert!(
            (m - 10.0).abs() < 0.05 && (sd - 1.0).abs() < 0.05,
            "{m} {sd}"
        );
        let c = v.windows(2).map(|w| (w[0] - m) * (w[1] - m)).sum::<f64>()
            / ((v.len() - 1) as f64 * sd * sd);
        assert!((c - 0.8).abs() < 0.02, "lag-1 autocorrelation {c}");
    }

    #[test]
    fn stream_schedule_preserves_order_and_ignores_datagram_knobs() {
        let s = DirSettings {
            delay_ms: 5.0,
            jitter_ms: 3.0,
            loss: 0.5,
            duplicate: 0.5,
            reorder: 0.5,
            ge_p: 0.5,
            ..dir()
        };
        let mut p = Pipeline::new(Mode::Stream, 2, 0);
        let mut prev = 0;
        let mut held = 0;
        for i in 0..20_000u64 {
            let t = i * 100_000;
            match p.decide(&s, t, 1000) {
                Decision::Deliver { at, reordered } => {
                    assert!(at >= prev, "chunk {i} released before its predecessor");
                    assert!(at >= t + 2 * MS && at <= t + 8 * MS && !reordered);
                    if i > 0 && at == prev {
                        held += 1; // held back behind an earlier, later-jittered chunk
                    }
                    prev = at;
                }
                other => panic!("stream got {other:?}"),
            }
        }
        assert!(held > 0, "ordering constraint never bound");
    }

    #[test]
    fn rate_limit_datagram_throughput_queue_and_drops() {
        // 8000 kbit/s = 1 MB/s; offer 2 MB/s of 1000-byte datagrams.
        let s = DirSettings {
            rate_kbit: 8000.0,
            queue_bytes: 10_000,
            ..dir()
        };
        let mut p = Pipeline::new(Mode::Datagram, 1, 0);
        let ds = run(&mut p, &s, 20_000, 500_000, 1000);
        let ats: Vec<Nanos> = ds
            .iter()
            .filter_map(|d| match d {
                Decision::Deliver { at, .. } => Some(*at),
                _ => None,
            })
            .collect();
        let drops = ds
            .iter()
            .filter(|d| matches!(d, Decision::Drop(DropCause::Queue)))
            .count();
        let secs = (ats[ats.len() - 1] - ats[0]) as f64 / 1e9;
        let thr = (ats.len() - 1) as f64 * 1000.0 / secs;
        assert!((thr - 1e6).abs() < 0.01e6, "throughput {thr} B/s");
        assert!((drops as f64 - 10_000.0).abs() < 100.0, "drops {drops}");
        // Queueing delay is bounded by queue_bytes / rate = 10 ms (+1 serialization).
        for (i, d) in ds.iter().enumerate() {
            if let Decision::Deliver { at, .. } = d {
                assert!(at - i as Nanos * 500_000 <= 11 * MS);
            }
        }
        // A lone packet pays exactly its serialization time.
        let mut p = Pipeline::new(Mode::Datagram, 1, 0);
        assert_eq!(
            p.decide(&s, 0, 1000),
            Decision::Deliver {
                at: MS,
                reordered: false
            }
        );
    }

    #[test]
    fn rate_limit_stream_backpressure_achieves_rate_without_drops() {
        let s = DirSettings {
            rate_kbit: 4000.0, // 500 kB/s
            queue_bytes: 20_000,
            ..dir()
        };
        let mut p = Pipeline::new(Mode::Stream, 1, 0);
        let mut now: Nanos = 0;
        let mut last = 0;
        let n = 5_000;
        for _ in 0..n {
            now += p.backpressure_wait(&s, now); // a greedy reader that obeys
            match p.decide(&s, now, 1000) {
                Decision::Deliver { at, .. } => last = at,
                other => panic!("{other:?}"),
            }
            assert!(p.backpressure_wait(&s, now) <= 2 * MS);
        }
        let thr = n as f64 * 1000.0 / (last as f64 / 1e9);
        assert!((thr - 5e5).abs() < 0.01 * 5e5, "throughput {thr}");
    }

    #[test]
    fn duplication_and_reorder_rates() {
        let s = DirSettings {
            delay_ms: 10.0,
            duplicate: 0.2,
            reorder: 0.3,
            ..dir()
        };
        let n = 20_000;
        let mut p = Pipeline::new(Mode::Datagram, 4, 0);
        let (mut dup, mut reo) = (0usize, 0usize);
        for i in 0..n {
            let t = i as Nanos * MS;
            match p.decide(&s, t, 64) {
                Decision::Duplicate {
                    at,
                    dup_at,
                    reordered,
                } => {
                    dup += 1;
                    reo += usize::from(reordered);
                    assert_eq!(dup_at, t + 10 * MS);
                    assert!(at == t || at == t + 10 * MS);
                }
                Decision::Deliver { at, reordered } => {
                    reo += usize::from(reordered);
                    assert_eq!(at, if reordered { t } else { t + 10 * MS });
                }
                Decision::Drop(c) => panic!("{c:?}"),
            }
        }
        let bound = |p: f64| 4.5 * (n as f64 * p * (1.0 - p)).sqrt();
        assert!(
            (dup as f64 - 0.2 * n as f64).abs() < bound(0.2),
            "dup {dup}"
        );
        assert!(
            (reo as f64 - 0.3 * n as f64).abs() < bound(0.3),
            "reorder {reo}"
        );
    }

    #[test]
    fn blackhole_drops_datagrams_but_not_stream_decisions() {
        let s = DirSettings {
            blackhole: true,
            ..dir()
        };
        let mut p = Pipeline::new(Mode::Datagram, 1, 0);
        assert!(run(&mut p, &s, 100, MS, 10)
            .iter()
            .all(|d| *d == Decision::Drop(DropCause::Blackhole)));
        // TCP partitions are enforced by the proxy holding data, not by dropping.
        let mut p = Pipeline::new(Mode::Stream, 1, 0);
        assert!(matches!(p.decide(&s, 0, 10), Decision::Deliver { .. }));
    }

    #[test]
    fn same_seed_same_decisions_different_seed_differs() {
        let s = DirSettings {
            delay_ms: 5.0,
            jitter_ms: 2.0,
            loss: 0.1,
            duplicate: 0.05,
            reorder: 0.05,
            ge_p: 0.01,
            ge_r: 0.3,
            ..dir()
        };
        let go = |seed, stream| {
            run(
                &mut Pipeline::new(Mode::Datagram, seed, stream),
                &s,
                5000,
                MS,
                64,
            )
        };
        assert_eq!(go(42, 0), go(42, 0));
        assert_ne!(go(42, 0), go(43, 0));
        assert_ne!(go(42, 0), go(42, 1));
    }

    /// Without a rate limit, a flood into a long delay is bounded by
    /// `queue_bytes` (size + overhead per datagram), the excess dropped as
    /// `Queue`; once the held datagrams are released, new ones fit again.
    #[test]
    fn hold_limit_applies_without_a_rate_limit() {
        let s = DirSettings {
            delay_ms: 20_000.0,
            queue_bytes: 100_000,
            ..dir()
        };
        let mut p = Pipeline::new(Mode::Datagram, 1, 0);
        // 1000-byte datagrams every µs for 10 ms: 10 000 datagrams, ~10 MB.
        let ds = run(&mut p, &s, 10_000, 1000, 1000);
        let cost = 1000 + DATAGRAM_OVERHEAD;
        let kept = ds
            .iter()
            .filter(|d| matches!(d, Decision::Deliver { .. }))
            .count() as u64;
        let dropped = ds
            .iter()
            .filter(|d| matches!(d, Decision::Drop(DropCause::Queue)))
            .count() as u64;
        assert_eq!(kept, 100_000 / cost, "kept {kept}");
        assert_eq!(kept + dropped, 10_000);
        assert!(p.held_bytes() <= s.queue_bytes);
        assert!(p.held.len() as u64 <= s.queue_bytes / DATAGRAM_OVERHEAD);
        // Empty datagrams cost their overhead: they cannot pile up either.
        let mut e = Pipeline::new(Mode::Datagram, 1, 0);
        let kept0 = run(&mut e, &s, 10_000, 1, 0)
            .iter()
            .filter(|d| matches!(d, Decision::Deliver { .. }))
            .count() as u64;
        assert_eq!(kept0, 100_000 / DATAGRAM_OVERHEAD);
        // 20 s later the first ones are gone: room again.
        let later = 20_000 * MS + 5 * MS;
        assert!(matches!(
            p.decide(&s, later, 1000),
            Decision::Deliver { .. }
        ));
        // Zero delay holds nothing: a flood of due datagrams is never dropped.
        let z = DirSettings {
            queue_bytes: 1,
            ..dir()
        };
        let mut q = Pipeline::new(Mode::Datagram, 1, 0);
        assert!(run(&mut q, &z, 1000, 0, 1000)
            .iter()
            .all(|d| matches!(d, Decision::Deliver { .. })));
        // A duplicate that does not fit is simply not sent.
        let d = DirSettings {
            delay_ms: 1000.0,
            duplicate: 1.0,
            queue_bytes: 3 * cost,
            ..dir()
        };
        let mut q = Pipeline::new(Mode::Datagram, 1, 0);
        let ds = run(&mut q, &d, 3, 1000, 1000);
        assert!(matches!(ds[0], Decision::Duplicate { .. }), "{ds:?}");
        assert!(matches!(ds[1], Decision::Deliver { .. }), "{ds:?}");
        assert_eq!(ds[2], Decision::Drop(DropCause::Queue));
    }

    /// The pacing arithmetic saturates: a rate far below the validated minimum
    /// (which used to overflow `start + serialization` and turn the limiter
    /// off, or panic with overflow checks) neither panics nor wraps, and the
    /// hold limit still bounds what is queued.
    #[test]
    fn pacing_saturates_at_absurd_rates_and_is_exact_at_the_minimum() {
        let s = DirSettings {
            rate_kbit: 1e-300,
            queue_bytes: 10_000,
            ..dir()
        };
        let mut p = Pipeline::new(Mode::Datagram, 1, 0);
        let ds = run(&mut p, &s, 1000, MS, 1000);
        match ds[0] {
            Decision::Deliver { at, .. } => assert_eq!(at, Nanos::MAX),
            other => panic!("{other:?}"),
        }
        let kept = ds
            .iter()
            .filter(|d| matches!(d, Decision::Deliver { .. }))
            .count();
        assert!(kept <= 10, "kept {kept}");
        assert!(p.held_bytes() <= s.queue_bytes);
        // Streams: no wrap either.
        let mut t = Pipeline::new(Mode::Stream, 1, 0);
        assert!(matches!(t.decide(&s, 0, 1000), Decision::Deliver { .. }));
        let _ = t.backpressure_wait(&s, 0);
        let huge = DirSettings {
            delay_ms: 60_000.0,
            jitter_ms: 60_000.0,
            jitter_dist: JitterDist::Pareto,
            ..s
        };
        let _ = t.decide(&huge, Nanos::MAX - 5, 1000);
        // At the minimum rate, 1 kbit/s = 125 B/s: 125 bytes take exactly 1 s.
        let m = DirSettings {
            rate_kbit: crate::settings::MIN_RATE_KBIT,
            ..dir()
        };
        let mut p = Pipeline::new(Mode::Datagram, 1, 0);
        assert_eq!(
            p.decide(&m, 0, 125),
            Decision::Deliver {
                at: 1_000_000_000,
                reordered: false
            }
        );
        assert_eq!(ns_for(1.0, 0.0), Nanos::MAX);
        assert_eq!(ns_for(0.0, 0.0), Nanos::MAX);
    }
}
