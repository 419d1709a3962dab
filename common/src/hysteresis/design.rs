//! The normal equations identification is built on, accumulated once per record so that every
//! fold, regularisation and refinement step of the search costs a small solve, not a pass.
//!
//! One design row per (kept) sample holds the play regressors `H_i − H_{i+1}` (the prefix-sum
//! form, `Σ c_i (H_i − H_{i+1}) = Σ w_i H_i`), the Duhem regressors in the ± pair that keeps the
//! extended model invertible (see [`Design::build`]), the inverse-saturation regressors of
//! Kuhnen's equation error, its target, the measured output and a constant. Gram matrices of
//! these rows are kept per contiguous segment (the folds) and per band of the measured output
//! (so the refinement's output-slope weights cost a weighted sum of Grams).
//!
//! The play stage's solves on these sums are in `play_fit`, the dead-zone stage's in
//! `dead_zone_fit`.

use nalgebra::DMatrix;

use super::dead_zone_fit::{DeadZonePart, DzStats};
use super::duhem::duhem_step;
use super::figures::span;
use super::operators::{dead_zone, play};

/// Bands of the measured output for the refinement's weights.
const BANDS: usize = 24;

/// How the play weights are first estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Method {
    /// Kuhnen's equation error `p + b = S⁻¹(x)`, linear in the play and inverse-saturation
    /// weights together.
    Kuhnen,
    /// The output itself, with a linear saturation: `x = p + offset`.
    Direct,
}

/// The Duhem operators' fixed grid: rates (in units of 1/input span) and asymmetries.
pub(crate) const DUHEM_RATES_PER_SPAN: [f64; 2] = [1.0, 3.0];
pub(crate) const DUHEM_ASYMMETRY: [f64; 3] = [-0.5, 0.0, 0.5];

/// Everything the search needs about one record.
pub(crate) struct Design {
    pub n: usize,
    pub j: usize,
    /// Inverse-saturation columns of the equation error (m − 1).
    pub mb: usize,
    pub rows: usize,
    /// Play and Duhem regressors (`n + 2j` columns), column-major: `a[i * rows + k]`.
    pub(super) a: Vec<f64>,
    pub x: Vec<f64>,
    pub(super) band: Vec<u8>,
    /// Row ranges of the segments.
    pub segments: Vec<(usize, usize)>,
    /// Gram of the full rows of each fold's training rows (index `folds`: every row).
    fold_grams: Vec<DMatrix<f64>>,
    /// Per fold and band, the training rows' Gram of the play/Duhem columns and the constant
    /// (`(nvar + 1)²` each, full), for the refinement's weighted sums.
    band_grams: Vec<Vec<f64>>,
    pub(super) band_centre: Vec<f64>,
    pub duhem_rates: Vec<f64>,
    pub duhem_asym: Vec<f64>,
    pub eps_play: f64,
    pub eps_sat_inv: f64,
}

impl Design {
    /// Builds the rows from the input `u` (already minus its minimum) and output `x`, from rest
    /// at `start_u` (plays centred there, Duhem operators demagnetised), keeping samples
    /// `first, first + stride, …`, with `folds` segments.
    ///
    /// Duhem columns: `ω = ω⁺ − ω⁻` with `ω± ≥ 0` and the play prefix sums shifted by
    /// `Σ s_j ω⁻_j` (`s_j` = the operator's slope bound), so a negative Duhem weight always
    /// comes with the linear slope that keeps the model increasing: the `ω⁻` regressor is
    /// `s_j·u − D_j` (`Σ_i (H_i − H_{i+1}) = H_0 = u`).
    #[allow(clippy::too_many_arguments)]
    pub fn build(
        u: &[f64],
        x: &[f64],
        r: &[f64],
        start_u: f64,
        m: usize,
        with_duhem: bool,
        first: usize,
        stride: usize,
        folds: usize,
    ) -> Design {
        let n = r.len();
        let u_span = span(u).max(1e-300);
        let (duhem_rates, duhem_asym): (Vec<f64>, Vec<f64>) = if with_duhem {
            DUHEM_RATES_PER_SPAN
                .iter()
                .flat_map(|&k| DUHEM_ASYMMETRY.iter().map(move |&a| (k / u_span, a)))
                .unzip()
        } else {
            (vec![], vec![])
        };
        let j = duhem_rates.len();
        let mb = m - 1;
        let nvar = n + 2 * j;
        let cols = nvar + mb + 3;
        let x_min = x.iter().copied().fold(f64::INFINITY, f64::min);
        let x_max = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let x_range = (x_max - x_min).max(1e-300);
        let d_inv: Vec<f64> = (0..m).map(|i| i as f64 * x_range / m as f64).collect();
        let band_w = x_range / BANDS as f64;
        let kept: Vec<usize> = (first..u.len()).step_by(stride.max(1)).collect();
        let rows = kept.len();
        let folds = folds.clamp(1, rows.max(1));
        let segments: Vec<(usize, usize)> = (0..folds)
            .map(|f| (rows * f / folds, rows * (f + 1) / folds))
            .collect();
        let mut a = vec![0.0; rows * nvar];
        let mut xs = Vec::with_capacity(rows);
        let mut band = Vec::with_capacity(rows);
        let mut grams = vec![0.0; folds * BANDS * cols * cols];
        let mut ps = vec![start_u; n];
        let mut ds = vec![0.0; j];
        let mut u_prev = start_u;
        let mut full = vec![0.0; cols];
        let mut sat = vec![0.0; m + 1];
        let mut next = 0;
        let mut seg = 0;
        // The operators are rate-independent: a monotone run of samples is one step, so the
        // states are advanced only at turning points of the input and at kept rows.
        let mut pending = start_u;
        let apply = |target: f64, ps: &mut [f64], ds: &mut [f64], applied: &mut f64| {
            if target == *applied {
                return;
            }
            for (y, &ri) in ps.iter_mut().zip(r) {
                *y = play(target, ri, *y);
            }
            let du = target - *applied;
            for (jj, y) in ds.iter_mut().enumerate() {
                *y = duhem_step(*y, du, duhem_rates[jj], duhem_asym[jj]);
            }
            *applied = target;
        };
        for (k, (&uk, &xk)) in u.iter().zip(x).enumerate() {
            if (pending - u_prev) * (uk - pending) < 0.0 {
                apply(pending, &mut ps, &mut ds, &mut u_prev);
            }
            pending = uk;
            if next >= rows || kept[next] != k {
                continue;
            }
            apply(uk, &mut ps, &mut ds, &mut u_prev);
            let row = next;
            next += 1;
            while row >= segments[seg].1 {
                seg += 1;
            }
            for i in 0..n {
                full[i] = ps[i] - ps.get(i + 1).copied().unwrap_or(0.0);
            }
            for jj in 0..j {
                let s_max = 2.0 / (1.0 + duhem_asym[jj]);
                full[n + jj] = ds[jj];
                full[n + j + jj] = s_max * uk - ds[jj];
            }
            let z = xk - x_min;
            for (s, &d) in sat.iter_mut().zip(&d_inv) {
                *s = dead_zone(z, d);
            }
            sat[m] = 0.0;
            for jj in 1..m {
                full[nvar + jj - 1] = -(sat[jj] - sat[jj + 1]);
            }
            full[nvar + mb] = sat[0] - sat[1];
            full[nvar + mb + 1] = xk;
            full[nvar + mb + 2] = 1.0;
            for (i, &f) in full[..nvar].iter().enumerate() {
                a[i * rows + row] = f;
            }
            xs.push(xk);
            let bi = ((z / band_w) as usize).min(BANDS - 1);
            band.push(bi as u8);
            let g = &mut grams[(seg * BANDS + bi) * cols * cols..][..cols * cols];
            for i in 0..cols {
                let fi = full[i];
                if fi == 0.0 {
                    continue;
                }
                for (gij, &fj) in g[i * cols + i..(i + 1) * cols].iter_mut().zip(&full[i..]) {
                    *gij += fi * fj;
                }
            }
        }
        let band_centre = (0..BANDS)
            .map(|b| x_min + (b as f64 + 0.5) * band_w)
            .collect();
        let (fold_grams, band_grams) = fold_sums(&grams, folds, cols, nvar);
        Design {
            n,
            j,
            mb,
            rows,
            a,
            x: xs,
            band,
            segments,
            fold_grams,
            band_grams,
            band_centre,
            duhem_rates,
            duhem_asym,
            eps_play: 1e-3 * x_range / u_span,
            eps_sat_inv: 1e-3,
        }
    }

    pub fn nvar(&self) -> usize {
        self.n + 2 * self.j
    }

    pub(super) fn col_x(&self) -> usize {
        self.nvar() + self.mb + 1
    }
    pub(super) fn col_one(&self) -> usize {
        self.nvar() + self.mb + 2
    }

    fn fold_index(&self, fold: Option<usize>) -> usize {
        fold.unwrap_or(self.segments.len())
    }

    /// The training rows' Gram of every column.
    pub(super) fn gram(&self, fold: Option<usize>) -> &DMatrix<f64> {
        &self.fold_grams[self.fold_index(fold)]
    }

    /// The training rows' Gram of the play/Duhem columns and the constant, band `b` weighted
    /// by `w_b`.
    pub(super) fn weighted_gram(&self, fold: Option<usize>, w: &[f64]) -> DMatrix<f64> {
        let k = self.nvar() + 1;
        let mut acc = vec![0.0; k * k];
        for (b, &wb) in w.iter().enumerate() {
            let src = &self.band_grams[self.fold_index(fold)][b * k * k..(b + 1) * k * k];
            for (a, &v) in acc.iter_mut().zip(src) {
                *a += wb * v;
            }
        }
        DMatrix::from_row_slice(k, k, &acc)
    }

    /// Sums of the dead-zone fit over the training rows, thresholds `j·step`.
    pub fn dz_stats(&self, fold: Option<usize>, p: &[f64], b: f64, step: f64, m: usize) -> DzStats {
        let mut st = DzStats::new(step, b, m);
        for (lo, hi) in self.train_ranges(fold) {
            st.add(&p[lo..hi], &self.x[lo..hi]);
        }
        st
    }

    /// The row ranges that train the model of `fold`.
    pub(super) fn train_ranges(&self, fold: Option<usize>) -> [(usize, usize); 2] {
        match fold {
            Some(f) => {
                let (lo, hi) = self.segments[f];
                [(0, lo), (hi, self.rows)]
            }
            None => [(0, self.rows), (self.rows, self.rows)],
        }
    }

    /// Sum of squared output errors on the training rows.
    pub fn train_sse(&self, fold: Option<usize>, p: &[f64], dz: &DeadZonePart) -> f64 {
        let mut sse = 0.0;
        for (lo, hi) in self.train_ranges(fold) {
            for (&pk, &xk) in p[lo..hi].iter().zip(&self.x[lo..hi]) {
                let e = dz.eval(pk + dz.b) + dz.offset - xk;
                sse += e * e;
            }
        }
        sse
    }

    /// Errors on the held-out segment `fold` after removing their mean (the offset between
    /// recordings): (sum of squares, rows, max |error|).
    pub fn held_out(&self, fold: usize, p: &[f64], dz: &DeadZonePart) -> (f64, usize, f64) {
        let (lo, hi) = self.segments[fold];
        let e: Vec<f64> = (lo..hi)
            .map(|k| dz.eval(p[k] + dz.b) + dz.offset - self.x[k])
            .collect();
        let mean = e.iter().sum::<f64>() / e.len().max(1) as f64;
        let ss = e.iter().map(|v| (v - mean) * (v - mean)).sum();
        let max = e.iter().map(|v| (v - mean).abs()).fold(0.0, f64::max);
        (ss, e.len(), max)
    }
}

/// From the (segment, band) Grams (upper triangles): each fold's training Gram of every column
/// (full), and each fold's per-band Grams of the play/Duhem columns and the constant (full);
/// the last entry of both is over every row.
fn fold_sums(
    grams: &[f64],
    folds: usize,
    cols: usize,
    nvar: usize,
) -> (Vec<DMatrix<f64>>, Vec<Vec<f64>>) {
    let cc = cols * cols;
    let k = nvar + 1;
    // Column of the constant in the full layout.
    let one = cols - 1;
    let pick = |i: usize| if i < nvar { i } else { one };
    let mut band_total = vec![0.0; BANDS * cc];
    for s in 0..folds {
        for (t, v) in band_total
            .iter_mut()
            .zip(&grams[s * BANDS * cc..(s + 1) * BANDS * cc])
        {
            *t += v;
        }
    }
    let upper = |g: &[f64], i: usize, j: usize| {
        if i <= j {
            g[i * cols + j]
        } else {
            g[j * cols + i]
        }
    };
    let mut fold_grams = Vec::with_capacity(folds + 1);
    let mut band_grams = Vec::with_capacity(folds + 1);
    for f in 0..=folds {
        let mut full = DMatrix::zeros(cols, cols);
        let mut per_band = vec![0.0; BANDS * k * k];
        for b in 0..BANDS {
            let total = &band_total[b * cc..(b + 1) * cc];
            let own = (f < folds).then(|| &grams[(f * BANDS + b) * cc..(f * BANDS + b + 1) * cc]);
            let at = |i: usize, j: usize| upper(total, i, j) - own.map_or(0.0, |g| upper(g, i, j));
            for i in 0..cols {
                for j in 0..cols {
                    full[(i, j)] += at(i, j);
                }
            }
            for i in 0..k {
                for j in 0..k {
                    per_band[b * k * k + i * k + j] = at(pick(i), pick(j));
                }
            }
        }
        fold_grams.push(full);
        band_grams.push(per_band);
    }
    (fold_grams, band_grams)
}
