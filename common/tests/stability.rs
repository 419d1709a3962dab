//! The Llewellyn analyzer against a brute dense evaluation of η(ω) that knows nothing of its
//! bounds: over seeded random two-ports, near the limit on both sides, and for `--design`.
//!
//! The dense reference samples η from the complex h-parameters (`TwoPort::eta`, `TwoPort::h`)
//! with a phase step of the delay term of at most `PHASE_STEP` and a relative frequency step of
//! at most `REL_STEP`, so it can miss a trough by at most (PHASE_STEP/2)²/2 ≈ 1.1e-4 in η: its
//! minimum is an upper bound of the true one, and above it by at most `DENSE_ERROR`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use teleop_common::config::Config;
use teleop_common::stability::{
    analyze, min_master_damping, Analysis, EtaCondition, TwoPort, ETA_TOLERANCE,
};

const PHASE_STEP: f64 = 0.03;
const REL_STEP: f64 = 1e-3;
/// How far above the true minimum of η the dense minimum can be (troughs and g's curvature).
const DENSE_ERROR: f64 = 2e-4;

/// The dense frequencies of a band.
fn dense(lo: f64, hi: f64, total_delay_s: f64) -> Vec<f64> {
    let lin = if total_delay_s > 0.0 {
        PHASE_STEP / total_delay_s
    } else {
        f64::INFINITY
    };
    let mut w = lo;
    let mut out = vec![];
    while w < hi {
        out.push(w);
        w += (w * REL_STEP).min(lin);
    }
    out.push(hi);
    out
}

/// η sampled on the dense grid, split as `η = e0 + b̄m e1` (h11 is affine in b̄m; every other
/// term straight from the complex h-parameters) for the bisections on b̄m.
struct Dense {
    e0: Vec<f64>,
    e1: Vec<f64>,
    omega: Vec<f64>,
}

impl Dense {
    fn new(p: &TwoPort, band: (f64, f64)) -> Dense {
        let omega = dense(band.0, band.1, p.t1 + p.t2);
        let (mut e0, mut e1) = (vec![], vec![]);
        let mut p0 = *p;
        p0.bm = 0.0;
        for &w in &omega {
            let [h11, h12, h21, h22] = p0.h(w);
            let prod = h12 * h21;
            let mag = prod.norm();
            e0.push(2.0 * h11.re * h22.re / mag - prod.re / mag);
            e1.push(2.0 / p.lm * h22.re / mag);
        }
        Dense { e0, e1, omega }
    }

    fn eta_min(&self, bm: f64) -> f64 {
        self.e0
            .iter()
            .zip(&self.e1)
            .map(|(a, b)| a + bm * b)
            .fold(f64::INFINITY, f64::min)
    }

    /// The smallest b̄m with dense η_min ≥ 1, by bisection (η only grows with b̄m here).
    fn smallest_bm(&self) -> f64 {
        let (mut lo, mut hi) = (0.0, 1e-6);
        while self.eta_min(hi) < 1.0 {
            lo = hi;
            hi *= 2.0;
            assert!(hi < 1e12, "no b̄m passes");
        }
        while hi - lo > 1e-9 * hi {
            let mid = 0.5 * (lo + hi);
            if self.eta_min(mid) >= 1.0 {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        hi
    }
}

/// η's dense minimum straight from `TwoPort::eta`, and where.
fn dense_eta_min(p: &TwoPort, omega: &[f64]) -> (f64, f64) {
    omega
        .iter()
        .map(|&w| (p.eta(w), w))
        .fold((f64::INFINITY, 0.0), |a, b| if b.0 < a.0 { b } else { a })
}

/// A random two-port whose poles and Re h pass, so the verdict is η's alone.
fn random_two_port(rng: &mut ChaCha8Rng) -> (TwoPort, (f64, f64)) {
    fn log(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
        10f64.powf(rng.gen_range(lo..hi))
    }
    let mut p = TwoPort {
        jm: log(rng, -4.0, -1.0),
        bm: 1.0,
        km: 0.0,
        lm: log(rng, -1.7, -0.3),
        ms: log(rng, -3.0, -1.0),
        bs: log(rng, 0.0, 3.0),
        ks: log(rng, 1.0, 4.0),
        kp: log(rng, -6.0, -4.0),
        kf: log(rng, -1.0, 4.0),
        t1: 0.0,
        t2: 0.0,
    };
    let total = log(rng, -1.7, 0.3);
    let split = rng.gen_range(0.2..0.8);
    p.t1 = total * split;
    p.t2 = total * (1.0 - split);
    if rng.gen_bool(0.3) {
        p.km = log(rng, -2.0, 1.0);
    }
    if rng.gen_bool(0.2) {
        // No stiffness: η stays above 1 at ω → 0 instead of tending to it.
        p.ks = 0.0;
    }
    let lo = [1e-3, 0.1, 10.0][rng.gen_range(0..3)];
    (p, (lo, log(rng, 3.0, 4.5)))
}

fn check_against_dense(a: &Analysis, p: &TwoPort, dense_min: f64, what: &str) {
    // Never stable where the dense evaluation finds η < 1.
    if dense_min < 1.0 {
        assert!(
            !a.absolutely_stable,
            "{what}: stable, but dense η_min = {dense_min}"
        );
        assert_eq!(a.eta_condition, EtaCondition::Fails, "{what}");
    }
    // η_min is a value of η, no higher than the dense minimum (to the analyzer's tolerance), and
    // the proven bound is below every dense sample (to rounding: closed form against complex).
    assert!(
        (a.eta_min - p.eta(a.omega_at_eta_min)).abs() <= 1e-9,
        "{what}"
    );
    assert!(
        a.eta_min <= dense_min + ETA_TOLERANCE,
        "{what}: {} vs dense {dense_min}",
        a.eta_min
    );
    assert!(
        dense_min - a.eta_min <= DENSE_ERROR,
        "{what}: {} vs {dense_min}",
        a.eta_min
    );
    assert!(
        a.eta_min_lower_bound <= dense_min + 1e-12,
        "{what}: bound {} above a dense sample {dense_min} (analyzer {} at {}, dense at {})",
        a.eta_min_lower_bound,
        a.eta_min,
        a.omega_at_eta_min,
        dense_eta_min(p, &dense(a.omega_min_rad_s, a.omega_max_rad_s, p.t1 + p.t2)).1
    );
    assert!(a.eta_min_lower_bound <= a.eta_min, "{what}");
    if a.converged && a.eta_condition != EtaCondition::Holds {
        assert!(a.eta_min - a.eta_min_lower_bound <= ETA_TOLERANCE, "{what}");
    }
}

/// Random two-ports at a random b̄m and at 0.99× and 1.01× of the smallest b̄m the dense
/// evaluation passes: never stable when the dense η_min < 1; stable when the margin over the
/// dense limit exceeds the dense evaluation's own error, or when the dense η_min ≥ 1 + its error.
#[test]
fn verdict_agrees_with_a_dense_evaluation() {
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let mut cases: Vec<(TwoPort, (f64, f64))> = vec![];
    // The shipped impedances at the cases, then random ones.
    for (kf, t) in [(100.0, 1.5), (1.0, 1.5), (100.0, 0.1), (30.0, 1.2)] {
        let cfg = Config::default();
        let mut p = cfg.two_port();
        p.kf = kf;
        p.t1 = t * 0.8 / 1.5;
        p.t2 = t * 0.7 / 1.5;
        cases.push((p, cfg.analysis_band()));
    }
    for _ in 0..36 {
        cases.push(random_two_port(&mut rng));
    }
    let (mut unstable, mut stable, mut stable_by_eta) = (0, 0, 0);
    for (i, (p0, band)) in cases.iter().enumerate() {
        let d = Dense::new(p0, *band);
        let limit = d.smallest_bm();
        let random = limit * rng.gen_range(0.5..2.0);
        let per_decade = [200, 500, 2000][i % 3];
        for (bm, tag) in [
            (limit * 0.99, "0.99×"),
            (limit * 1.01, "1.01×"),
            (random, "random"),
        ] {
            let mut p = *p0;
            p.bm = bm;
            let (dense_min, _) = dense_eta_min(&p, &d.omega);
            let a = analyze(&p, band.0, band.1, per_decade);
            let what = format!("case {i} b̄m {bm} ({tag} of {limit}) {p:?} band {band:?}");
            check_against_dense(&a, &p, dense_min, &what);
            // The dense limit is below the true one by at most its sampling error (relative to
            // the delay term, at most 2): above it by more, the design passes.
            if bm >= limit * (1.0 + DENSE_ERROR) {
                assert!(a.absolutely_stable, "{what}: dense η_min {dense_min}");
                assert!(
                    a.margin.unwrap() >= bm / limit * (1.0 - DENSE_ERROR),
                    "{what}"
                );
                stable += 1;
            }
            if dense_min >= 1.0 + DENSE_ERROR {
                assert!(a.absolutely_stable, "{what}: dense η_min {dense_min}");
                stable_by_eta += 1;
            }
            if dense_min < 1.0 {
                unstable += 1;
            }
            eprintln!(
                "case {i:2} {tag:6} b̄m {bm:.4e}: dense η_min {dense_min:.6}, analyzer {:.6} ({:?}, {} evaluations), margin {:?}",
                a.eta_min, a.eta_condition, a.evaluations, a.margin
            );
        }
    }
    // Every branch was exercised.
    assert!(unstable >= cases.len(), "{unstable} unstable cases");
    assert!(stable >= cases.len(), "{stable} stable cases");
    assert!(stable_by_eta >= 1, "no case with η bounded away from 1");
}

/// `min_master_damping` (`teleop stability --design`) within 0.1 % of the smallest b̄m a dense
/// bisection passes, at the shipped impedances with kf ∈ {1, 100}, T1 + T2 ∈ {0.1, 1.5} s, and
/// on random two-ports; and the value it returns is one the analyzer proves.
#[test]
fn design_is_within_a_tenth_of_a_percent_of_the_dense_limit() {
    let mut sets = vec![];
    for kf in [1.0, 100.0] {
        for t in [0.1, 1.5] {
            let cfg = Config::default();
            let mut p = cfg.two_port();
            p.kf = kf;
            p.t1 = t * 0.8 / 1.5;
            p.t2 = t * 0.7 / 1.5;
            sets.push((p, cfg.analysis_band()));
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    for _ in 0..6 {
        sets.push(random_two_port(&mut rng));
    }
    let per_decade = Config::default().analysis.points_per_decade;
    for (p, band) in sets {
        let design = min_master_damping(&p, band.0, band.1, per_decade);
        let limit = Dense::new(&p, band).smallest_bm();
        let err = (design - limit) / limit;
        eprintln!(
            "kf {} T {:.3}: design {design:.6}, dense {limit:.6} ({:+.2e})",
            p.kf,
            p.t1 + p.t2,
            err
        );
        assert!(err.abs() <= 1e-3, "{p:?}: design {design}, dense {limit}");
        let mut q = p;
        q.bm = design;
        assert!(analyze(&q, band.0, band.1, per_decade).absolutely_stable);
    }
}
