//! Exact bounds of η's two terms over a frequency cell, and the branch and bound that turns them
//! into proven minima on the whole band, so no grid can step over a minimum of cos ω(T1+T2).
//!
//! With `u = ω²`: `Re h11 = b̄m/Lm` for every `J̄m`, `k̄m` (their terms are imaginary at
//! `s = jω`), `Re h22 = b̄s u/D(u) = b̄s/Q(u)` with `D(u) = (k̄s − m̄s u)² + b̄s² u` and
//! `Q(u) = D(u)/u = (k̄s − m̄s u)²/u + b̄s²`, so
//! `g = 2 Re h11 Re h22/|h12 h21| = K/Q(u)` and `γ = g/u = K/D(u)`, `K = 2 b̄m b̄s/(Lm kf kp)`.
//!
//! Everything below rests on facts that hold for every sign of the parameters:
//! - `Q = k̄s²/u − 2 k̄s m̄s + m̄s² u + b̄s²` is convex in `u > 0` and `D` is a convex quadratic (or
//!   linear) in `u`: on an interval both are largest at an end and smallest at an end or at their
//!   vertex, so the extremes of `g = K/Q` and `γ = K/D` on a cell are exact given the sign of `K`;
//! - `1 − cos φ` is monotone between consecutive multiples of π: on a cell it reaches 2 only where
//!   the cell holds an odd multiple of π/(T1+T2), 0 only at an even one, else at an end;
//! - `s(φ) = (1 − cos φ)/φ² = sinc²(φ/2)/2` decreases on `[0, 2π]`, which gives bounds that stay
//!   tight at low frequency, where `g` and `1 − cos` both vanish like `ω²`.

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::f64::consts::PI;

/// `Re h22` of `h22 = s/(m̄s s² + b̄s s + k̄s)` at `s = jω`, as `b̄s/Q(ω²)`.
#[derive(Debug, Clone, Copy)]
pub(super) struct SlaveReal {
    pub ms: f64,
    pub bs: f64,
    pub ks: f64,
}

impl SlaveReal {
    fn q(&self, u: f64) -> f64 {
        let r = self.ks - self.ms * u;
        r * r / u + self.bs * self.bs
    }

    fn d(&self, u: f64) -> f64 {
        let r = self.ks - self.ms * u;
        r * r + self.bs * self.bs * u
    }

    /// `(min, argmin u, max, argmax u)` of `Q` on `[u0, u1]`: the max at an end (convexity), the
    /// min at an end or at the vertex `u = |k̄s/m̄s|`.
    fn q_range(&self, u0: f64, u1: f64) -> (f64, f64, f64, f64) {
        let vertex = if self.ms != 0.0 {
            (self.ks / self.ms).abs()
        } else {
            f64::INFINITY
        };
        extremes(|u| self.q(u), u0, u1, vertex)
    }

    /// `(min, max)` of `D` on `[u0, u1]`: the max at an end, the min at an end or at the vertex of
    /// the quadratic `m̄s² u² + (b̄s² − 2 k̄s m̄s) u + k̄s²`.
    fn d_range(&self, u0: f64, u1: f64) -> (f64, f64) {
        let vertex = if self.ms != 0.0 {
            (2.0 * self.ks * self.ms - self.bs * self.bs) / (2.0 * self.ms * self.ms)
        } else {
            f64::INFINITY
        };
        let (lo, _, hi, _) = extremes(|u| self.d(u), u0, u1, vertex);
        (lo, hi)
    }

    /// `Re h22(ω)` (0 when `b̄s = 0`, also at an undamped resonance where `h22` has its pole).
    #[cfg(test)]
    pub fn re(&self, omega: f64) -> f64 {
        if self.bs == 0.0 {
            0.0
        } else {
            self.bs / self.q(omega * omega)
        }
    }

    /// The exact minimum of `Re h22` on `[ω0, ω1]`.
    pub fn re_min(&self, w0: f64, w1: f64) -> f64 {
        if self.bs == 0.0 {
            return 0.0;
        }
        let (qmin, _, qmax, _) = self.q_range(w0 * w0, w1 * w1);
        if self.bs > 0.0 {
            self.bs / qmax
        } else {
            self.bs / qmin
        }
    }
}

/// `(min, argmin, max, argmax)` of a function convex on `[a, b]` whose minimum is at an end or at
/// `vertex` (clamped into the interval).
fn extremes(f: impl Fn(f64) -> f64, a: f64, b: f64, vertex: f64) -> (f64, f64, f64, f64) {
    let (fa, fb) = (f(a), f(b));
    let (mut lo, mut at_lo) = if fa <= fb { (fa, a) } else { (fb, b) };
    let (hi, at_hi) = if fa >= fb { (fa, a) } else { (fb, b) };
    let v = vertex.clamp(a, b);
    if v > a && v < b {
        let fv = f(v);
        if fv < lo {
            lo = fv;
            at_lo = v;
        }
    }
    (lo, at_lo, hi, at_hi)
}

/// `g(ω) = K/Q(ω²)`: η without its delay term.
#[derive(Debug, Clone, Copy)]
pub(super) struct Coupling {
    /// `K = 2 b̄m b̄s/(Lm kf kp)` (SI; dimension of `Q`).
    k: f64,
    h22: SlaveReal,
}

impl Coupling {
    /// `None` when the ports are decoupled (`kf kp = 0`: η is infinite).
    pub fn new(bm: f64, lm: f64, kf_kp: f64, h22: SlaveReal) -> Option<Coupling> {
        (kf_kp != 0.0).then(|| Coupling {
            k: 2.0 * bm * h22.bs / (lm * kf_kp),
            h22,
        })
    }

    pub fn k(&self) -> f64 {
        self.k
    }

    pub fn g(&self, omega: f64) -> f64 {
        if self.k == 0.0 {
            0.0
        } else {
            self.k / self.h22.q(omega * omega)
        }
    }

    /// The exact minimum of `g` on `[ω0, ω1]` and a frequency where it is reached.
    pub fn g_min(&self, w0: f64, w1: f64) -> (f64, f64) {
        if self.k == 0.0 {
            return (0.0, w0);
        }
        let (qmin, at_qmin, qmax, at_qmax) = self.h22.q_range(w0 * w0, w1 * w1);
        if self.k > 0.0 {
            (self.k / qmax, at_qmax.sqrt())
        } else {
            (self.k / qmin, at_qmin.sqrt())
        }
    }

    /// The exact minimum of `γ = g/ω²` on `[ω0, ω1]`.
    pub fn gamma_min(&self, w0: f64, w1: f64) -> f64 {
        if self.k == 0.0 {
            return 0.0;
        }
        let (dmin, dmax) = self.h22.d_range(w0 * w0, w1 * w1);
        if self.k > 0.0 {
            self.k / dmax
        } else {
            self.k / dmin
        }
    }
}

/// `1 − cos φ`, written without cancellation at small φ.
pub(super) fn one_minus_cos(phi: f64) -> f64 {
    let h = (0.5 * phi).sin();
    2.0 * h * h
}

/// `(1 − cos φ)/φ²`, decreasing on `[0, 2π]`.
fn s(phi: f64) -> f64 {
    let x = 0.5 * phi;
    let sinc = if x == 0.0 { 1.0 } else { x.sin() / x };
    0.5 * sinc * sinc
}

/// The largest `1 − cos ωT` on `[ω0, ω1]` (2 when the cell holds an odd multiple of π/T).
fn delay_term_max(t: f64, w0: f64, w1: f64) -> f64 {
    if trough_nearest(t, w0, w1, w0).is_some() {
        2.0
    } else {
        one_minus_cos(w0 * t).max(one_minus_cos(w1 * t))
    }
}

/// The odd multiple of π/T in `[ω0, ω1]` nearest `target` (where `cos ωT = −1`), if any.
pub(super) fn trough_nearest(t: f64, w0: f64, w1: f64, target: f64) -> Option<f64> {
    if t <= 0.0 {
        return None;
    }
    let step = PI / t;
    // ω_k = (2k + 1) π/T; the first k with ω_k ≥ ω0 and the last with ω_k ≤ ω1.
    let k_lo = ((w0 / step - 1.0) * 0.5).ceil();
    let k_hi = ((w1 / step - 1.0) * 0.5).floor();
    if k_lo > k_hi {
        return None;
    }
    let k = ((target / step - 1.0) * 0.5).round().clamp(k_lo, k_hi);
    Some(((2.0 * k + 1.0) * step).clamp(w0, w1))
}

/// What the branch and bound minimises: values at points, and a lower bound over a cell that
/// holds for every point of it.
pub(super) trait Objective {
    fn value(&self, omega: f64) -> f64;
    fn lower(&self, w0: f64, w1: f64) -> f64;
    /// A point of the cell worth evaluating besides its ends (a trough of the delay term).
    fn candidate(&self, _w0: f64, _w1: f64) -> Option<f64> {
        None
    }
}

/// `η − 1 = g(ω) − (1 − cos ωT)`.
pub(super) struct EtaExcess {
    pub g: Coupling,
    pub t: f64,
}

impl Objective for EtaExcess {
    fn value(&self, omega: f64) -> f64 {
        self.g.g(omega) - one_minus_cos(omega * self.t)
    }

    fn lower(&self, w0: f64, w1: f64) -> f64 {
        // Each term at its own extreme.
        let mut lo = self.g.g_min(w0, w1).0 - delay_term_max(self.t, w0, w1);
        // Both terms as ω² times a factor: η − 1 = ω² (γ(ω²) − T² s(ωT)).
        if w1 * self.t <= 2.0 * PI {
            let bracket = self.g.gamma_min(w0, w1) - self.t * self.t * s(w0 * self.t);
            let w = if bracket >= 0.0 { w0 } else { w1 };
            lo = lo.max(bracket * w * w);
        }
        lo
    }

    fn candidate(&self, w0: f64, w1: f64) -> Option<f64> {
        trough_nearest(self.t, w0, w1, self.g.g_min(w0, w1).1)
    }
}

/// `g/(1 − cos ωT)` (∞ where the delay term is 0), for `K ≥ 0` and `T > 0`.
pub(super) struct DelayRatio {
    pub g: Coupling,
    pub t: f64,
}

impl Objective for DelayRatio {
    fn value(&self, omega: f64) -> f64 {
        let c = one_minus_cos(omega * self.t);
        if c > 0.0 {
            self.g.g(omega) / c
        } else {
            f64::INFINITY
        }
    }

    fn lower(&self, w0: f64, w1: f64) -> f64 {
        let cmax = delay_term_max(self.t, w0, w1);
        if cmax <= 0.0 {
            return f64::NEG_INFINITY;
        }
        let mut lo = self.g.g_min(w0, w1).0 / cmax;
        if w1 * self.t <= 2.0 * PI {
            lo = lo.max(self.g.gamma_min(w0, w1) / (self.t * self.t * s(w0 * self.t)));
        }
        lo
    }

    fn candidate(&self, w0: f64, w1: f64) -> Option<f64> {
        trough_nearest(self.t, w0, w1, self.g.g_min(w0, w1).1)
    }
}

/// The phase `a = 2 asin √(g/2)` where `cos` falls to `1 − g`, for `0 ≤ g < 2`.
fn phase_of(g: f64) -> f64 {
    2.0 * (0.5 * g.max(0.0)).sqrt().asin()
}

/// `a(ω)/ω`: the first total delay at which η(ω) < 1 (∞ where `g ≥ 2`), for `K > 0`. Its
/// infimum is the largest delay below which every delay passes.
pub(super) struct FirstFailingDelay {
    pub g: Coupling,
}

impl Objective for FirstFailingDelay {
    fn value(&self, omega: f64) -> f64 {
        let g = self.g.g(omega);
        if g >= 2.0 {
            f64::INFINITY
        } else {
            phase_of(g) / omega
        }
    }

    fn lower(&self, w0: f64, w1: f64) -> f64 {
        let gmin = self.g.g_min(w0, w1).0;
        if gmin >= 2.0 {
            return f64::INFINITY;
        }
        let plain = phase_of(gmin) / w1;
        // T ≤ min(π/ω1, a(ω0² γmin)/ω0) gives 1 − cos ωT = ω² T² s(ωT) ≤ ω² γmin ≤ g for every ω
        // of the cell, with ωT ≤ π: tight where g ∝ ω² (low frequency).
        let x = w0 * w0 * self.g.gamma_min(w0, w1);
        let ta = if x >= 2.0 { PI } else { phase_of(x) } / w0;
        plain.max(ta.min(PI / w1))
    }
}

/// When to stop refining.
#[derive(Debug, Clone, Copy)]
pub(super) enum Tolerance {
    /// Proven lower bound within this of the smallest value found.
    Absolute(f64),
    /// Within this fraction of it.
    Relative(f64),
}

impl Tolerance {
    fn met(self, lower: f64, best: f64) -> bool {
        if lower >= best {
            return true;
        }
        match self {
            Tolerance::Absolute(e) => lower >= best - e,
            Tolerance::Relative(e) => lower >= best - e * best.abs(),
        }
    }
}

/// The result of a minimisation on a band.
#[derive(Debug, Clone)]
pub(super) struct Minimum {
    /// Proven: the function is at least this everywhere on the band (up to rounding).
    pub lower: f64,
    /// The smallest value found, at `at`: the true minimum lies in `[lower, value]`.
    pub value: f64,
    pub at: f64,
    /// The lower bound of each grid cell before refinement (cell i is `[grid[i], grid[i+1]]`).
    pub cell_lower: Vec<f64>,
    /// Points evaluated.
    pub evaluations: usize,
    /// The tolerance was met (false only when the refinement budget ran out; `lower` still holds).
    pub converged: bool,
}

/// Cells split at most per minimisation: far more than the tests' cases need (under 6000), and
/// a bound on the time one live-monitor evaluation can take.
const MAX_SPLITS: usize = 200_000;

struct Cell {
    w0: f64,
    w1: f64,
    lower: f64,
}

impl PartialEq for Cell {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Cell {}
impl PartialOrd for Cell {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Cell {
    // The max-heap pops the smallest lower bound first.
    fn cmp(&self, o: &Self) -> Ordering {
        o.lower.total_cmp(&self.lower)
    }
}

/// Minimises `f` on `[grid[0], grid[last]]`: evaluates the grid, bounds each cell, then splits
/// the cell of smallest bound until the bound is within `tol` of the best value found.
pub(super) fn minimise(f: &impl Objective, grid: &[f64], tol: Tolerance) -> Minimum {
    let mut best = f64::INFINITY;
    let mut at = grid.first().copied().unwrap_or(0.0);
    let mut evaluations = 0;
    let mut eval = |w: f64, best: &mut f64, at: &mut f64| {
        evaluations += 1;
        let v = f.value(w);
        if v < *best {
            *best = v;
            *at = w;
        }
    };
    // An unknown bound is no bound.
    let bound = |w0: f64, w1: f64| {
        let lo = f.lower(w0, w1);
        if lo.is_nan() {
            f64::NEG_INFINITY
        } else {
            lo
        }
    };
    for &w in grid {
        eval(w, &mut best, &mut at);
    }
    let mut cell_lower = Vec::with_capacity(grid.len().saturating_sub(1));
    let mut open = BinaryHeap::new();
    // The smallest bound of the cells set aside: each was within tolerance of the best value at
    // the time, and the best value only falls.
    let mut settled = f64::INFINITY;
    for c in grid.windows(2) {
        let (w0, w1) = (c[0], c[1]);
        if let Some(w) = f.candidate(w0, w1) {
            eval(w, &mut best, &mut at);
        }
        let lower = bound(w0, w1);
        cell_lower.push(lower);
        open.push(Cell { w0, w1, lower });
    }
    let mut splits = 0;
    let mut converged = true;
    while let Some(c) = open.pop() {
        if tol.met(c.lower, best) {
            settled = settled.min(c.lower);
            break;
        }
        let mid = 0.5 * (c.w0 + c.w1);
        if splits >= MAX_SPLITS || !(c.w0 < mid && mid < c.w1) {
            // Out of budget or of floating-point resolution: keep the bound as it is.
            converged = false;
            settled = settled.min(c.lower);
            if splits >= MAX_SPLITS {
                break;
            }
            continue;
        }
        splits += 1;
        eval(mid, &mut best, &mut at);
        for (w0, w1) in [(c.w0, mid), (mid, c.w1)] {
            if let Some(w) = f.candidate(w0, w1) {
                eval(w, &mut best, &mut at);
            }
            open.push(Cell {
                w0,
                w1,
                lower: bound(w0, w1),
            });
        }
    }
    let rest = open.peek().map_or(f64::INFINITY, |c| c.lower);
    Minimum {
        lower: settled.min(rest).min(best),
        value: best,
        at,
        cell_lower,
        evaluations,
        converged,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Random h22 and coupling of every sign, `K` included.
    fn random_coupling(rng: &mut ChaCha8Rng) -> Coupling {
        let mut signed = |lo: f64, hi: f64| {
            let v = 10f64.powf(rng.gen_range(lo..hi));
            match rng.gen_range(0..6) {
                0 => -v,
                1 => 0.0,
                _ => v,
            }
        };
        let h22 = SlaveReal {
            ms: signed(-4.0, 0.0),
            bs: signed(-1.0, 3.0),
            ks: signed(0.0, 4.0),
        };
        Coupling::new(signed(-3.0, 1.0), 0.1, 3e-3, h22).unwrap()
    }

    /// The cell minimum of g is reached (at the point returned) and no dense sample of the cell
    /// is below it: it is the exact minimum. γ's minimum is a bound, exact at the ends for K > 0.
    #[test]
    fn cell_extremes_of_g_and_gamma_are_exact() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..3000 {
            let c = random_coupling(&mut rng);
            let w0 = 10f64.powf(rng.gen_range(-3.0..5.0));
            let w1 = w0 * (1.0 + 10f64.powf(rng.gen_range(-4.0..1.0)));
            let (gmin, at) = c.g_min(w0, w1);
            let gamma_min = c.gamma_min(w0, w1);
            assert!((w0..=w1).contains(&at));
            assert!((c.g(at) - gmin).abs() <= 1e-12 * gmin.abs().max(1e-300));
            let n = 400;
            for i in 0..=n {
                let w = w0 + (w1 - w0) * i as f64 / n as f64;
                let g = c.g(w);
                let slack = 1e-12 * g.abs();
                assert!(g >= gmin - slack, "g({w}) = {g} below min {gmin}");
                assert!(g / (w * w) >= gamma_min - slack / (w * w));
            }
            // With K > 0, γ = K/D is smallest where the convex D is largest: at an end.
            if c.k() > 0.0 {
                let ends = (c.g(w0) / (w0 * w0)).min(c.g(w1) / (w1 * w1));
                assert!(
                    (ends - gamma_min).abs() <= 1e-12 * gamma_min,
                    "{ends} vs {gamma_min}"
                );
            }
        }
    }

    #[test]
    fn troughs_are_the_odd_multiples_of_pi_over_t() {
        let t = 1.5;
        let w = trough_nearest(t, 31400.0, 31415.9, 31415.9).unwrap();
        assert!((w - 14999.0 * PI / 1.5).abs() < 1e-9, "{w}");
        assert!(((w * t).cos() + 1.0).abs() < 1e-12);
        assert!(trough_nearest(t, 1.0, 2.0, 1.5).is_none());
        assert_eq!(delay_term_max(t, 2.0, 2.2), 2.0);
        assert!(delay_term_max(t, 1.0, 2.0) < 2.0);
    }

    /// Each objective's cell bound holds at every dense sample of random cells.
    #[test]
    fn cell_bounds_hold_at_every_point() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..2000 {
            let g = random_coupling(&mut rng);
            let t = [0.0, 1e-4, 0.1, 1.5, 20.0][rng.gen_range(0..5)];
            let w0 = 10f64.powf(rng.gen_range(-3.0..4.5));
            let w1 = w0 * (1.0 + 10f64.powf(rng.gen_range(-4.0..0.5)));
            let (eta, ratio, delay) = (
                EtaExcess { g, t },
                DelayRatio { g, t },
                FirstFailingDelay { g },
            );
            let mut checks: Vec<(&dyn Objective, &str)> = vec![(&eta, "η − 1")];
            // The ratio and the delay are defined for K > 0 (and T > 0 for the ratio).
            if g.k() > 0.0 && t > 0.0 {
                checks.push((&ratio, "ratio"));
            }
            if g.k() > 0.0 {
                checks.push((&delay, "delay"));
            }
            for (f, name) in checks {
                let lo = f.lower(w0, w1);
                for i in 0..=500 {
                    let w = w0 + (w1 - w0) * i as f64 / 500.0;
                    let v = f.value(w);
                    // What computing g − (1 − cos) can lose.
                    let rounding = 1e-15 * (g.g(w).abs() + 2.0);
                    assert!(
                        v >= lo || lo - v <= 1e-12 * (v.abs() + lo.abs()) + rounding,
                        "{name}: value {v} at {w} below the cell bound {lo} on [{w0}, {w1}]"
                    );
                }
            }
        }
    }
}
