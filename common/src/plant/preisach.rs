//! A classical Preisach hysteresis with a smooth, non-separable density: the default "true"
//! hysteresis of the simulated stage. It is *not* a Prandtl–Ishlinskii model (its density
//! depends on the mean switching level as well as on the loop width, which no play-operator
//! superposition with an output nonlinearity reproduces exactly), yet it has the wiping-out
//! property real piezo stacks show. Evaluated exactly on the memory staircase with a tabulated
//! Everett function, so one update costs a few interpolations.

use serde::{Deserialize, Serialize};

/// The largest travel (µm) of the simulated stage: 10 mm.
pub const MAX_TRAVEL_UM: f64 = 1e4;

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
        // A piezo stage travels micrometres to a millimetre or so.
        if self.travel_um > MAX_TRAVEL_UM {
            return Err(format!(
                "travel_um = {:e}: at most {MAX_TRAVEL_UM} µm",
                self.travel_um
            ));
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
    /// `1/step` of the grid (the evaluation multiplies: it is on the plant's critical path).
    per_step: f64,
    g: usize,
    /// `g − 1`, the largest grid coordinate, and `g − 2`, the index of the last cell.
    max_index: f64,
    top_cell: u32,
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
        Everett {
            lo,
            per_step: 1.0 / step,
            g,
            max_index: (g - 1) as f64,
            top_cell: (g - 2) as u32,
            table,
        }
    }

    /// Bilinear interpolation of `E(α, β)`; zero when `α ≤ β`.
    fn eval(&self, alpha: f64, beta: f64) -> f64 {
        if alpha <= beta {
            return 0.0;
        }
        self.eval_cells(self.cell(alpha), self.cell(beta))
    }

    /// The grid cell of an input and the position in it: a pure function of the input, so a
    /// staircase extremum keeps its cell, and each update locates only the moving input.
    #[inline(always)]
    fn cell(&self, v: f64) -> Cell {
        // Grid coordinate clamped to [0, g − 1] (written as comparisons: single min/max
        // instructions, where `f64::clamp` checks its bounds and minds NaN).
        let max = self.max_index;
        let f = (v - self.lo) * self.per_step;
        let f = if f > 0.0 { f } else { 0.0 };
        let f = if f < max { f } else { max };
        // `f ∈ [0, g − 1]`, g ≤ 2001: the 32-bit conversion is exact, and one instruction on
        // the baseline target (a 64-bit unsigned one is not).
        let i = (f as u32).min(self.top_cell);
        Cell {
            i,
            t: f - f64::from(i),
        }
    }

    /// [`Everett::eval`] on the cells of `α > β`. Inline: it runs once per stage update, on
    /// the plant's critical path.
    #[inline(always)]
    fn eval_cells(&self, a: Cell, b: Cell) -> f64 {
        let (ta, tb) = (a.t, b.t);
        // The cell's four corners, one bounds check for all of them.
        let g = self.g;
        let base = a.i as usize * g + b.i as usize;
        let t = &self.table[base..base + g + 2];
        let e =
            (1.0 - ta) * ((1.0 - tb) * t[0] + tb * t[1]) + ta * ((1.0 - tb) * t[g] + tb * t[g + 1]);
        if e > 0.0 {
            e
        } else {
            0.0
        }
    }
}

/// An input's cell of the Everett grid (`Everett::cell`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Cell {
    i: u32,
    t: f64,
}

/// One step of the memory staircase: a dominant extremum and the sum of the Everett
/// contributions of every extremum up to and including it.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Extremum {
    at_v: f64,
    completed: f64,
    /// `at_v`'s grid cell.
    cell: Cell,
}

/// Preisach hysteresis state: the memory staircase of dominant extrema and the present input.
#[derive(Debug, Clone)]
pub struct Preisach {
    everett: Everett,
    lo: f64,
    hi: f64,
    /// Reversible displacement `∫ g(v) dv` from `lo`, `rev_scale·(exp(κ_r u) − 1)/κ_r` with
    /// `u = (v − lo)/half`, kept as `a·exp(c·(v − lo)) − a` (`a = rev_scale/κ_r`,
    /// `c = κ_r/half`); linear, `slope·(v − lo)`, for `κ_r = 0`.
    rev_amp_um: f64,
    rev_rate_per_v: f64,
    rev_slope_um_per_v: Option<f64>,
    hysteretic_um: f64,
    /// Alternating extrema `[m0 = lo, M1, m1, M2, …]`; odd length ⇒ the last is a minimum.
    stair: Vec<Extremum>,
    v: f64,
    /// `v`'s grid cell.
    v_cell: Cell,
    /// The last extremum's partial contribution at the present input, `±E` between the two:
    /// when the input reverses, that is exactly the contribution of the extremum it leaves.
    partial: f64,
}

impl Preisach {
    /// A demagnetised stage at the bottom of its range (every relay off).
    pub fn new(p: &PreisachParams, lo: f64, hi: f64) -> Preisach {
        let half = 0.5 * (hi - lo);
        let rev_scale_um = {
            let rev = p.travel_um * (1.0 - p.hysteretic_fraction);
            let k = p.reversible_skew * 2.0; // over the full span u goes 0 → 2
            if k.abs() < 1e-12 {
                rev
            } else {
                rev * p.reversible_skew / (k.exp() - 1.0)
            }
        };
        let everett = Everett::new(p, lo, hi);
        let lo_cell = everett.cell(lo);
        let mut stair = Vec::with_capacity(64);
        stair.push(Extremum {
            at_v: lo,
            completed: 0.0,
            cell: lo_cell,
        });
        Preisach {
            everett,
            lo,
            hi,
            rev_amp_um: rev_scale_um / p.reversible_skew,
            rev_rate_per_v: p.reversible_skew / half,
            rev_slope_um_per_v: (p.reversible_skew.abs() < 1e-12)
                .then_some(rev_scale_um / (2.0 * half)),
            hysteretic_um: p.travel_um * p.hysteretic_fraction,
            stair,
            v: lo,
            v_cell: lo_cell,
            partial: 0.0,
        }
    }

    fn last_is_min(&self) -> bool {
        self.stair.len() % 2 == 1
    }

    /// The last extremum (the staircase always holds the bottom of the range).
    fn last(&self) -> Extremum {
        self.stair[self.stair.len() - 1]
    }

    /// Contribution of extremum `k` given its predecessor: `+E(M, m_prev)` for a maximum,
    /// `−E(M_prev, m)` for a minimum.
    fn contribution(&self, k: usize) -> f64 {
        let (prev, this) = (self.stair[k - 1].at_v, self.stair[k].at_v);
        if k % 2 == 1 {
            self.everett.eval(this, prev)
        } else {
            -self.everett.eval(prev, this)
        }
    }

    /// The present input becomes an extremum (the input reverses there).
    fn push_present(&mut self) {
        let completed = self.last().completed + self.partial;
        self.stair.push(Extremum {
            at_v: self.v,
            completed,
            cell: self.v_cell,
        });
        debug_assert_eq!(
            self.contribution(self.stair.len() - 1).to_bits(),
            self.partial.to_bits()
        );
    }

    /// Moves the input to `v` (clamped to the range) and returns the displacement (µm).
    pub fn update(&mut self, v: f64) -> f64 {
        // Clamped (comparisons: no bound check or NaN handling; the stage never passes NaN).
        let u = if v > self.lo { v } else { self.lo };
        let u = if u < self.hi { u } else { self.hi };
        if self.last_is_min() {
            if u < self.v {
                self.push_present();
            }
        } else if u > self.v {
            self.push_present();
        }
        self.v = u;
        self.v_cell = self.everett.cell(u);
        // Wiping-out: passing a previous extremum of the same kind erases that loop.
        let n = |s: &Self| s.stair.len();
        if self.last_is_min() {
            while n(self) >= 3 && u >= self.stair[n(self) - 2].at_v {
                self.stair.truncate(n(self) - 2);
            }
        } else {
            while n(self) >= 3 && u <= self.stair[n(self) - 2].at_v {
                self.stair.truncate(n(self) - 2);
            }
        }
        self.partial = self.partial_now();
        self.displacement_um()
    }

    /// The displacement at the present input (µm).
    pub fn displacement_um(&self) -> f64 {
        let on = self.last().completed + self.partial;
        self.reversible_um() + self.hysteretic_um * on
    }

    /// `everett.eval(v, last)` after a minimum, `−everett.eval(last, v)` after a maximum, on
    /// the cells already known.
    fn partial_now(&self) -> f64 {
        let last = self.last();
        let e = &self.everett;
        if self.last_is_min() {
            if self.v <= last.at_v {
                0.0
            } else {
                e.eval_cells(self.v_cell, last.cell)
            }
        } else if last.at_v <= self.v {
            -0.0
        } else {
            -e.eval_cells(last.cell, self.v_cell)
        }
    }

    fn reversible_um(&self) -> f64 {
        let dv = self.v - self.lo;
        match self.rev_slope_um_per_v {
            Some(slope) => slope * dv,
            None => self.rev_amp_um * (self.rev_rate_per_v * dv).exp() - self.rev_amp_um,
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
        assert_eq!(a.stair, b.stair);
        // Minor loops close: returning to a reversal point returns to its output.
        let mut c = model();
        c.update(70.0);
        let x_at_30 = c.update(30.0);
        c.update(55.0);
        let back = c.update(30.0);
        assert!((back - x_at_30).abs() < 1e-9);
    }

    #[test]
    fn cached_cells_give_the_evaluations_bit_for_bit() {
        let mut p = model();
        for k in 0..20_000 {
            let t = k as f64 * 1e-3;
            let v = 50.0 + 55.0 * (0.7 * t).sin() + 0.3 * ((k * 7919 % 113) as f64 - 56.0) / 56.0;
            p.update(v);
            let last = p.last().at_v;
            let want = if p.last_is_min() {
                p.everett.eval(p.v, last)
            } else {
                -p.everett.eval(last, p.v)
            };
            assert_eq!(p.partial.to_bits(), want.to_bits(), "step {k}");
            assert_eq!(p.v_cell, p.everett.cell(p.v));
        }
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
