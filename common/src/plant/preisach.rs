//! A classical Preisach hysteresis with a smooth, non-separable density: the default "true"
//! hysteresis of the simulated stage. It is *not* a Prandtl–Ishlinskii model (its density
//! depends on the mean switching level as well as on the loop width, which no play-operator
//! superposition with an output nonlinearity reproduces exactly), yet it has the wiping-out
//! property real piezo stacks show. Evaluated exactly on the memory staircase with a tabulated
//! Everett function, so one update costs a few interpolations.

use serde::{Deserialize, Serialize};

/// Parameters of the Preisach density `ρ(α, β) = (w/w0)^p·exp(−w/w0)·exp(κ·(μ − mid)/half)`,
/// `w = α − β` (loop width), `μ = (α + β)/2` (switching level), over the input range, plus a
/// reversible part whose slope varies with the level as `exp(κ_r·(v − mid)/half)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PreisachParams {
    /// Width scale of the density (V): larger gives rounder, wider loops.
    pub width_scale_v: f64,
    /// Power `p` of the width factor: 0 gives a density that is largest at small loops (as
    /// the Rayleigh law of soft ferroelectrics), 1 one that vanishes there.
    pub width_power: f64,
    /// Level skew `κ` of the density (> 0 puts more switching at high voltage: asymmetric loop).
    pub level_skew: f64,
    /// Level skew `κ_r` of the reversible slope.
    pub reversible_skew: f64,
    /// Share of the travel that is hysteretic (the rest is a reversible linear term).
    pub hysteretic_fraction: f64,
    /// Total displacement over the full input range on the ascending major branch (µm).
    pub travel_um: f64,
    /// Grid points per axis of the tabulated Everett function.
    pub grid: usize,
}

impl Default for PreisachParams {
    fn default() -> Self {
        PreisachParams {
            width_scale_v: 6.0,
            width_power: 0.5,
            level_skew: 1.0,
            reversible_skew: 0.8,
            hysteretic_fraction: 0.8,
            travel_um: 100.0,
            grid: 201,
        }
    }
}

impl PreisachParams {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.width_scale_v.is_finite() && self.width_scale_v > 0.0) {
            return Err(format!(
                "width_scale_v = {} must be positive",
                self.width_scale_v
            ));
        }
        for (k, v) in [
            ("level_skew", self.level_skew),
            ("reversible_skew", self.reversible_skew),
        ] {
            if !v.is_finite() || v.abs() > 5.0 {
                return Err(format!("{k} = {v} must be within [-5, 5]"));
            }
        }
        if !(0.0..=3.0).contains(&self.width_power) {
            return Err(format!(
                "width_power = {} must be within [0, 3]",
                self.width_power
            ));
        }
        if !(0.0..=1.0).contains(&self.hysteretic_fraction) {
            return Err(format!(
                "hysteretic_fraction = {} must be within [0, 1]",
                self.hysteretic_fraction
            ));
        }
        if !(self.travel_um.is_finite() && self.travel_um > 0.0) {
            return Err(format!("travel_um = {} must be positive", self.travel_um));
        }
        if !(11..=2001).contains(&self.grid) {
            return Err(format!("grid = {} must be within 11..=2001", self.grid));
        }
        Ok(())
    }
}

/// The tabulated Everett function `E(α, β)`: the density mass of the triangle
/// `{β ≤ β' ≤ α' ≤ α}`, normalised so that `E(hi, lo) = 1`.
#[derive(Debug, Clone)]
struct Everett {
    lo: f64,
    step: f64,
    g: usize,
    /// Row-major `g × g`, index `[i * g + j]` for `α = lo + i·step`, `β = lo + j·step`.
    table: Vec<f64>,
}

impl Everett {
    fn new(p: &PreisachParams, lo: f64, hi: f64) -> Everett {
        let g = p.grid;
        let step = (hi - lo) / (g - 1) as f64;
        let mid = 0.5 * (lo + hi);
        let half = 0.5 * (hi - lo);
        let density = |a: f64, b: f64| {
            let w = (a - b) / p.width_scale_v;
            let mu = 0.5 * (a + b);
            w.powf(p.width_power) * (-w).exp() * (p.level_skew * (mu - mid) / half).exp()
        };
        // Cell masses on the grid (cell (a, b) spans α ∈ [a, a+1], β ∈ [b, b+1]), midpoint rule;
        // diagonal cells are half inside the triangle.
        let cells = g - 1;
        let mut mass = vec![0.0; cells * cells];
        for a in 0..cells {
            for b in 0..=a {
                let (ac, bc) = (lo + (a as f64 + 0.5) * step, lo + (b as f64 + 0.5) * step);
                let m = if a == b {
                    // Centroid of the lower half-cell, at one third from the diagonal.
                    0.5 * density(ac + step / 6.0, bc - step / 6.0)
                } else {
                    density(ac, bc)
                };
                mass[a * cells + b] = m * step * step;
            }
        }
        // E(i, j) = Σ mass(a, b) over a < i, b ≥ j (b ≤ a implied), built row by row.
        let mut table = vec![0.0; g * g];
        let mut col_suffix = vec![0.0; g]; // Σ_{b ≥ j} mass(a, b) for the current row a
        for i in 1..g {
            let a = i - 1;
            col_suffix[g - 1] = 0.0;
            for j in (0..cells).rev() {
                col_suffix[j] = col_suffix[j + 1] + mass[a * cells + j];
            }
            for j in 0..g {
                table[i * g + j] = table[(i - 1) * g + j] + col_suffix[j];
            }
        }
        let total = table[(g - 1) * g];
        if total > 0.0 {
            table.iter_mut().for_each(|e| *e /= total);
        }
        Everett { lo, step, g, table }
    }

    /// Bilinear interpolation of `E(α, β)`; zero when `α ≤ β`.
    fn eval(&self, alpha: f64, beta: f64) -> f64 {
        if alpha <= beta {
            return 0.0;
        }
        let max = (self.g - 1) as f64;
        let fa = ((alpha - self.lo) / self.step).clamp(0.0, max);
        let fb = ((beta - self.lo) / self.step).clamp(0.0, max);
        let (ia, ib) = ((fa as usize).min(self.g - 2), (fb as usize).min(self.g - 2));
        let (ta, tb) = (fa - ia as f64, fb - ib as f64);
        let t = |i: usize, j: usize| self.table[i * self.g + j];
        let e = (1.0 - ta) * ((1.0 - tb) * t(ia, ib) + tb * t(ia, ib + 1))
            + ta * ((1.0 - tb) * t(ia + 1, ib) + tb * t(ia + 1, ib + 1));
        e.max(0.0)
    }
}

/// Preisach hysteresis state: the memory staircase of dominant extrema and the present input.
#[derive(Debug, Clone)]
pub struct Preisach {
    everett: Everett,
    lo: f64,
    hi: f64,
    /// Reversible displacement `∫ g(v) dv` from `lo`: `rev_scale·(exp(κ_r u) − 1)/κ_r` with
    /// `u = (v − lo)/half`, or linear for `κ_r = 0`.
    rev_scale_um: f64,
    rev_skew: f64,
    half: f64,
    hysteretic_um: f64,
    /// Alternating extrema `[m0 = lo, M1, m1, M2, …]`; odd length ⇒ the last is a minimum.
    extrema: Vec<f64>,
    /// Σ over completed extrema of their Everett contributions (kept incrementally).
    completed: Vec<f64>,
    v: f64,
}

impl Preisach {
    /// A demagnetised stage at the bottom of its range (every relay off).
    pub fn new(p: &PreisachParams, lo: f64, hi: f64) -> Preisach {
        let span = hi - lo;
        Preisach {
            everett: Everett::new(p, lo, hi),
            lo,
            hi,
            rev_scale_um: {
                let rev = p.travel_um * (1.0 - p.hysteretic_fraction);
                let k = p.reversible_skew * 2.0; // over the full span u goes 0 → 2
                if k.abs() < 1e-12 {
                    rev
                } else {
                    rev * p.reversible_skew / (k.exp() - 1.0)
                }
            },
            rev_skew: p.reversible_skew,
            half: 0.5 * span,
            hysteretic_um: p.travel_um * p.hysteretic_fraction,
            extrema: {
                let mut e = Vec::with_capacity(64);
                e.push(lo);
                e
            },
            completed: {
                let mut c = Vec::with_capacity(64);
                c.push(0.0);
                c
            },
            v: lo,
        }
    }

    fn last_is_min(&self) -> bool {
        self.extrema.len() % 2 == 1
    }

    /// Contribution of extremum `k` given its predecessor: `+E(M, m_prev)` for a maximum,
    /// `−E(M_prev, m)` for a minimum.
    fn contribution(&self, k: usize) -> f64 {
        let (prev, this) = (self.extrema[k - 1], self.extrema[k]);
        if k % 2 == 1 {
            self.everett.eval(this, prev)
        } else {
            -self.everett.eval(prev, this)
        }
    }

    fn push(&mut self, x: f64) {
        self.extrema.push(x);
        let k = self.extrema.len() - 1;
        let c = self.completed[k - 1] + self.contribution(k);
        self.completed.push(c);
    }

    fn pop2(&mut self) {
        self.extrema.truncate(self.extrema.len() - 2);
        self.completed.truncate(self.completed.len() - 2);
    }

    /// Moves the input to `v` (clamped to the range) and returns the displacement (µm).
    pub fn update(&mut self, v: f64) -> f64 {
        let u = v.clamp(self.lo, self.hi);
        if self.last_is_min() {
            if u < self.v {
                let top = self.v;
                self.push(top);
            }
        } else if u > self.v {
            let bottom = self.v;
            self.push(bottom);
        }
        self.v = u;
        // Wiping-out: passing a previous extremum of the same kind erases that loop.
        if self.last_is_min() {
            while self.extrema.len() >= 3 && u >= self.extrema[self.extrema.len() - 2] {
                self.pop2();
            }
        } else {
            while self.extrema.len() >= 3 && u <= self.extrema[self.extrema.len() - 2] {
                self.pop2();
            }
        }
        self.displacement_um()
    }

    pub fn displacement_um(&self) -> f64 {
        let k = self.extrema.len() - 1;
        let last = self.extrema[k];
        let partial = if self.last_is_min() {
            self.everett.eval(self.v, last)
        } else {
            -self.everett.eval(last, self.v)
        };
        let on = self.completed[k] + partial;
        self.reversible_um() + self.hysteretic_um * on
    }

    fn reversible_um(&self) -> f64 {
        let u = (self.v - self.lo) / self.half;
        if self.rev_skew.abs() < 1e-12 {
            self.rev_scale_um * u / 2.0
        } else {
            self.rev_scale_um * ((self.rev_skew * u).exp() - 1.0) / self.rev_skew
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> Preisach {
        Preisach::new(&PreisachParams::default(), 0.0, 100.0)
    }

    #[test]
    fn everett_is_normalised_and_monotone() {
        let e = Everett::new(&PreisachParams::default(), 0.0, 100.0);
        assert!((e.eval(100.0, 0.0) - 1.0).abs() < 1e-12);
        assert_eq!(e.eval(30.0, 30.0), 0.0);
        assert!(e.eval(60.0, 10.0) > e.eval(50.0, 10.0));
        assert!(e.eval(60.0, 10.0) > e.eval(60.0, 20.0));
    }

    #[test]
    fn major_loop_closes_and_spans_the_travel() {
        let mut p = model();
        let top = p.update(100.0);
        assert!((top - 100.0).abs() < 1e-9, "{top}");
        let bottom = p.update(0.0);
        assert!(bottom.abs() < 1e-9, "{bottom}");
        // Descending branch lies above the ascending one at mid-range.
        p.update(100.0);
        let down = p.update(50.0);
        let mut q = model();
        let up = q.update(50.0);
        assert!(down > up + 5.0, "down {down} up {up}");
    }

    #[test]
    fn wiping_out_erases_inner_loops() {
        let mut a = model();
        let mut b = model();
        for v in [80.0, 20.0, 60.0, 40.0, 50.0] {
            a.update(v);
        }
        // Exceeding 80 wipes every inner extremum: same state as a direct path.
        a.update(90.0);
        b.update(90.0);
        assert!((a.displacement_um() - b.displacement_um()).abs() < 1e-12);
        assert_eq!(a.extrema, b.extrema);
        // Minor loops close: returning to a reversal point returns to its output.
        let mut c = model();
        c.update(70.0);
        let x_at_30 = c.update(30.0);
        c.update(55.0);
        let back = c.update(30.0);
        assert!((back - x_at_30).abs() < 1e-9);
    }

    #[test]
    fn monotone_input_gives_monotone_output() {
        let mut p = model();
        let mut prev = p.update(0.0);
        for k in 1..=1000 {
            let x = p.update(k as f64 * 0.1);
            assert!(x >= prev - 1e-12);
            prev = x;
        }
        for k in (0..1000).rev() {
            let x = p.update(k as f64 * 0.1);
            assert!(x <= prev + 1e-12);
            prev = x;
        }
    }
}
