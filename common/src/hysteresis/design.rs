//! The normal equations identification is built on, accumulated once per record so that every
//! fold, regularisation and refinement step of the search costs a small solve, not a pass.
//!
//! One design row per (kept) sample holds the play regressors `H_i − H_{i+1}` (the prefix-sum
//! form, `Σ c_i (H_i − H_{i+1}) = Σ w_i H_i`), the Duhem regressors in the ± pair that keeps the
//! extended model invertible (see [`Design::build`]), the inverse-saturation regressors of
//! Kuhnen's equation error, its target, the measured output and a constant. Gram matrices of
//! these rows are kept per contiguous segment (the folds) and per band of the measured output
//! (so the refinement's output-slope weights cost a weighted sum of Grams).

use nalgebra::{DMatrix, DVector};

use super::duhem::duhem_step;
use super::operators::{dead_zone, play};
use crate::nnls::{nnls_gram, nnls_gram_warm};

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
    a: Vec<f64>,
    pub x: Vec<f64>,
    band: Vec<u8>,
    /// Row ranges of the segments.
    pub segments: Vec<(usize, usize)>,
    /// Gram of the full rows of each fold's training rows (index `folds`: every row).
    fold_grams: Vec<DMatrix<f64>>,
    /// Per fold and band, the training rows' Gram of the play/Duhem columns and the constant
    /// (`(nvar + 1)²` each, full), for the refinement's weighted sums.
    band_grams: Vec<Vec<f64>>,
    band_centre: Vec<f64>,
    pub duhem_rates: Vec<f64>,
    pub duhem_asym: Vec<f64>,
    pub eps_play: f64,
    pub eps_sat_inv: f64,
}

/// Play-stage result in design form: prefix sums `c` of the play weights and signed Duhem
/// weights.
#[derive(Debug, Clone)]
pub(crate) struct PlayPart {
    pub c: Vec<f64>,
    pub omega: Vec<f64>,
    /// The variables as solved (play `θ`, Duhem `ω⁺`, `ω⁻`), the design's coefficients.
    coef: Vec<f64>,
}

/// A dead-zone stage: equal thresholds over `[0, q_max)`, prefix sums `e`, output offset.
#[derive(Debug, Clone)]
pub(crate) struct DeadZonePart {
    pub b: f64,
    pub step: f64,
    pub e: Vec<f64>,
    pub offset: f64,
    /// `S(d_I)` and the intercepts `Σ_{j≤I} w_j d_j`, for O(1) evaluation.
    knots: Vec<f64>,
    intercepts: Vec<f64>,
}

/// Per-interval sums of a dead-zone fit (interval `m` holds the rows with `q < 0`).
pub(crate) struct DzStats {
    step: f64,
    b: f64,
    m: usize,
    cnt: Vec<f64>,
    s1: Vec<f64>,
    s2: Vec<f64>,
    sx: Vec<f64>,
    sxs: Vec<f64>,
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
        let u_span = super::identify::span(u).max(1e-300);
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

    fn col_x(&self) -> usize {
        self.nvar() + self.mb + 1
    }
    fn col_one(&self) -> usize {
        self.nvar() + self.mb + 2
    }

    fn fold_index(&self, fold: Option<usize>) -> usize {
        fold.unwrap_or(self.segments.len())
    }

    /// The training rows' Gram of every column.
    fn gram(&self, fold: Option<usize>) -> &DMatrix<f64> {
        &self.fold_grams[self.fold_index(fold)]
    }

    /// The training rows' Gram of the play/Duhem columns and the constant, band `b` weighted
    /// by `w_b`.
    fn weighted_gram(&self, fold: Option<usize>, w: &[f64]) -> DMatrix<f64> {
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

    /// The play-stage variables of a class: plays, and with Duhem operators their ± pairs.
    fn play_vars(&self, extended: bool) -> Vec<usize> {
        let count = if extended { self.nvar() } else { self.n };
        (0..count).collect()
    }

    /// Play weights (and Duhem weights) by `method`, with the smoothness penalty on the play
    /// weights' differences; `lambda_u2` is `λ_p` times the input span squared (the penalty per
    /// row, in the output's units squared).
    pub fn play_stage(
        &self,
        fold: Option<usize>,
        extended: bool,
        method: Method,
        lambda_u2: f64,
        warm: &mut Option<Vec<bool>>,
    ) -> PlayPart {
        let g = self.gram(fold);
        let mut vars = self.play_vars(extended);
        let mut shift = vec![self.eps_play; self.n];
        shift.resize(vars.len(), 0.0);
        let target = match method {
            Method::Kuhnen => {
                for jj in 0..self.mb {
                    vars.push(self.nvar() + jj);
                    shift.push(-self.eps_sat_inv);
                }
                self.nvar() + self.mb
            }
            Method::Direct => self.col_x(),
        };
        let normal = Normal::from_gram(g, &vars, target, self.col_one());
        let count = normal.count;
        let pen = play_penalty(self.n, vars.len());
        let theta = normal.solve(&shift, true, &pen, lambda_u2 * count, warm);
        self.play_part(&theta.0[..self.play_vars(extended).len()])
    }

    /// Converts solved variables (`θ` with its shift added back, `ω⁺`, `ω⁻`) to prefix sums and
    /// signed Duhem weights.
    fn play_part(&self, coef: &[f64]) -> PlayPart {
        let (n, j) = (self.n, self.j);
        let extended = coef.len() > n;
        let mut lift = 0.0;
        let mut omega = vec![0.0; if extended { j } else { 0 }];
        if extended {
            for jj in 0..j {
                let s_max = 2.0 / (1.0 + self.duhem_asym[jj]);
                lift += s_max * coef[n + j + jj];
                omega[jj] = coef[n + jj] - coef[n + j + jj];
            }
        }
        let c = coef[..n].iter().map(|&ci| ci + lift).collect();
        PlayPart {
            c,
            omega,
            coef: coef.to_vec(),
        }
    }

    /// `p` on every row for a play part.
    pub fn play_outputs(&self, part: &PlayPart) -> Vec<f64> {
        let mut p = vec![0.0; self.rows];
        for (col, &c) in self.a.chunks_exact(self.rows).zip(&part.coef) {
            if c != 0.0 {
                for (pk, &a) in p.iter_mut().zip(col) {
                    *pk += c * a;
                }
            }
        }
        p
    }

    /// `a + λ(b − a)` of two play parts (coefficients ≥ 0 stay so).
    pub fn blend(&self, a: &PlayPart, b: &PlayPart, lambda: f64) -> PlayPart {
        let coef: Vec<f64> = a
            .coef
            .iter()
            .zip(&b.coef)
            .map(|(x, y)| x + lambda * (y - x))
            .collect();
        self.play_part(&coef)
    }

    /// Sums of the dead-zone fit over the training rows, thresholds `j·step`.
    pub fn dz_stats(&self, fold: Option<usize>, p: &[f64], b: f64, step: f64, m: usize) -> DzStats {
        let mut st = DzStats::new(step, b, m);
        for (lo, hi) in self.train_ranges(fold) {
            st.add(&p[lo..hi], &self.x[lo..hi]);
        }
        st
    }

    /// Output-slope weights of the refinement per band of the measured output.
    pub fn band_weights(&self, dz: &DeadZonePart) -> Vec<f64> {
        self.band_centre
            .iter()
            .map(|&xc| {
                let g = dz.slope(dz.inverse(xc - dz.offset));
                g * g
            })
            .collect()
    }

    /// One Gauss–Newton refinement step from the fit `(p, dz)`: play (and Duhem) weights by
    /// least squares of the linearised output error, `p' + b' ≈ q + (x − x̂)/S'(q)` weighted by
    /// `S'²` (taken per band of the measured output, so the Gram is a weighted sum of band
    /// Grams). Returns the new play part and the change of `b`.
    pub fn refine_play(
        &self,
        fold: Option<usize>,
        extended: bool,
        dz: &DeadZonePart,
        p: &[f64],
        lambda_u2: f64,
        warm: &mut Option<Vec<bool>>,
    ) -> (PlayPart, f64) {
        let w = self.band_weights(dz);
        let g = self.weighted_gram(fold, &w);
        let vars = self.play_vars(extended);
        let one = self.nvar();
        let mut normal = Normal::from_gram(&g, &vars, one, one);
        // The target changes with the fit: its sums take one pass.
        normal.h.fill(0.0);
        normal.t_sum = 0.0;
        let k_vars = vars.len();
        let mut t = vec![0.0; self.rows];
        let mut rows = 0.0;
        for (lo, hi) in self.train_ranges(fold) {
            for k in lo..hi {
                let (x_hat, slope) = dz.eval_slope(p[k] + dz.b);
                t[k] = w[self.band[k] as usize] * (p[k] + (self.x[k] - x_hat - dz.offset) / slope);
            }
            rows += (hi - lo) as f64;
        }
        normal.t_sum = t.iter().sum();
        normal.h = DVector::from_iterator(
            k_vars,
            self.a
                .chunks_exact(self.rows)
                .take(k_vars)
                .map(|col| dot(col, &t)),
        );
        normal.count_unweighted = rows;
        let mut shift = vec![self.eps_play; self.n];
        shift.resize(vars.len(), 0.0);
        let pen = play_penalty(self.n, vars.len());
        // The weights are ~S'²: scale the penalty alike so λ_p means the same as in the first
        // stage.
        let mean_w = normal.count / normal.count_unweighted.max(1.0);
        let theta = normal.solve(
            &shift,
            true,
            &pen,
            lambda_u2 * mean_w * normal.count_unweighted,
            warm,
        );
        (self.play_part(&theta.0), theta.1)
    }

    /// The row ranges that train the model of `fold`.
    fn train_ranges(&self, fold: Option<usize>) -> [(usize, usize); 2] {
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

/// Gram of Kuhnen's equation-error rows `[H_i − H_{i+1} | −B_j | B_0 | 1]` (the inverse
/// saturation's regressors of the measured output over `m` equal bands of its range) over the
/// samples `from..to` (every `stride`-th), the play states from rest at `start_u`: the
/// start-state search's criterion, linear in every weight yet aware of the saturation.
pub(crate) fn start_gram(
    u: &[f64],
    x: &[f64],
    r: &[f64],
    start_u: f64,
    m: usize,
    (from, to, stride): (usize, usize, usize),
) -> DMatrix<f64> {
    let n = r.len();
    let c = n + m + 1;
    let x_min = x.iter().copied().fold(f64::INFINITY, f64::min);
    let band = (super::identify::span(x) / m as f64).max(1e-300);
    let mut g = vec![0.0; c * c];
    let mut ps = vec![start_u; n];
    let mut row = vec![0.0; c];
    for (k, (&uk, &xk)) in u.iter().zip(x).enumerate().take(to) {
        for (y, &ri) in ps.iter_mut().zip(r) {
            *y = play(uk, ri, *y);
        }
        if k < from || (k - from) % stride.max(1) != 0 {
            continue;
        }
        for i in 0..n {
            row[i] = ps[i] - ps.get(i + 1).copied().unwrap_or(0.0);
        }
        // B_j = S_{d_j}(z) − S_{d_{j+1}}(z): the band width below z's band, z − d_J in it.
        let z = xk - x_min;
        let top = ((z / band) as usize).min(m - 1);
        for j in 0..m {
            let bj = match j.cmp(&top) {
                std::cmp::Ordering::Less => band,
                std::cmp::Ordering::Equal => z - j as f64 * band,
                std::cmp::Ordering::Greater => 0.0,
            };
            if j == 0 {
                row[n + m - 1] = bj;
            } else {
                row[n + j - 1] = -bj;
            }
        }
        row[n + m] = 1.0;
        for i in 0..c {
            if row[i] == 0.0 {
                continue;
            }
            for j in i..c {
                g[i * c + j] += row[i] * row[j];
            }
        }
    }
    DMatrix::from_fn(
        c,
        c,
        |i, j| if i <= j { g[i * c + j] } else { g[j * c + i] },
    )
}

/// The least error sum of squares of the last-but-one column by the others (weights ≥ 0) and
/// a free intercept (the last column), from their Gram.
pub(crate) fn start_sse(g: &DMatrix<f64>) -> f64 {
    let c = g.nrows();
    let t = c - 2;
    let vars: Vec<usize> = (0..t).collect();
    let normal = Normal::from_gram(g, &vars, t, t + 1);
    let count = normal.count.max(1.0);
    let mean = &normal.s / count;
    let t_mean = normal.t_sum / count;
    let gc = &normal.g - count * &mean * mean.transpose();
    let hc = &normal.h - count * t_mean * &mean;
    let theta = nnls_gram(&gc, &hc);
    let tt = g[(t, t)] - count * t_mean * t_mean;
    (tt - 2.0 * theta.dot(&hc) + (theta.transpose() * &gc * &theta)[(0, 0)]).max(0.0)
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

/// Sums of a dead-zone fit over every row of `p` and `x`, thresholds `j·step`.
pub(crate) fn dz_stats_of(p: &[f64], x: &[f64], b: f64, step: f64, m: usize) -> DzStats {
    let mut st = DzStats::new(step, b, m);
    st.add(p, x);
    st
}

/// The penalty rows on the play prefix sums: differences of consecutive weights from `w_1` on,
/// and the last weight itself (a lone weight at the widest operator is what overfits).
fn play_penalty(n: usize, nvars: usize) -> DMatrix<f64> {
    let mut rows: Vec<Vec<f64>> = Vec::new();
    // w_i = c_i − c_{i−1}; rows: w_{i+1} − w_i = c_{i+1} − 2c_i + c_{i−1} for i ≥ 1, and w_{n−1}.
    for i in 1..n.saturating_sub(1) {
        let mut r = vec![0.0; nvars];
        r[i + 1] += 1.0;
        r[i] -= 2.0;
        r[i - 1] += 1.0;
        rows.push(r);
    }
    if n >= 2 {
        let mut r = vec![0.0; nvars];
        r[n - 1] += 1.0;
        r[n - 2] -= 1.0;
        rows.push(r);
    }
    if rows.is_empty() {
        return DMatrix::zeros(1, nvars);
    }
    DMatrix::from_fn(rows.len(), nvars, |i, jj| rows[i][jj])
}

/// The dead-zone penalty rows: differences of consecutive weights from `w_1` on (a saturation
/// of constant curvature is free; alternating weights are not).
fn dz_penalty(m: usize) -> DMatrix<f64> {
    if m < 3 {
        return DMatrix::zeros(1, m);
    }
    // w_j = e_j − e_{j−1}; rows w_{j+1} − w_j = e_{j+1} − 2e_j + e_{j−1}, j ≥ 1.
    DMatrix::from_fn(m - 2, m, |i, jj| {
        let j = i + 1;
        if jj == j + 1 || jj == j - 1 {
            1.0
        } else if jj == j {
            -2.0
        } else {
            0.0
        }
    })
}

/// A dot product in four independent sums (the compiler may not reorder one sum).
#[inline]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0; 4];
    let (ca, ra) = a.split_at(a.len() - a.len() % 4);
    let (cb, rb) = b.split_at(ca.len());
    for (x, y) in ca.chunks_exact(4).zip(cb.chunks_exact(4)) {
        for i in 0..4 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// Interval index of `q` among thresholds `j·step` (index `m` for `q < 0`) and `q − d_I`;
/// `inv` is `1/step`.
#[inline]
fn interval(q: f64, step: f64, inv: f64, m: usize) -> (usize, f64) {
    if q < 0.0 {
        (m, q)
    } else {
        let i = ((q * inv) as usize).min(m - 1);
        (i, q - i as f64 * step)
    }
}

impl DzStats {
    fn new(step: f64, b: f64, m: usize) -> DzStats {
        debug_assert!(m >= 1);
        DzStats {
            step,
            b,
            m,
            cnt: vec![0.0; m + 1],
            s1: vec![0.0; m + 1],
            s2: vec![0.0; m + 1],
            sx: vec![0.0; m + 1],
            sxs: vec![0.0; m + 1],
        }
    }

    fn add(&mut self, p: &[f64], x: &[f64]) {
        let inv = 1.0 / self.step;
        for (&pk, &xk) in p.iter().zip(x) {
            let (i, s) = interval(pk + self.b, self.step, inv, self.m);
            self.cnt[i] += 1.0;
            self.s1[i] += s;
            self.s2[i] += s * s;
            self.sx[i] += xk;
            self.sxs[i] += xk * s;
        }
    }

    /// Dead-zone prefix sums `e ≥ ε` and the output offset, with the smoothness penalty `λ_d`.
    pub fn solve(
        &self,
        lambda_dz: f64,
        x_range: f64,
        warm: &mut Option<Vec<bool>>,
    ) -> DeadZonePart {
        let m = self.m;
        let step = self.step;
        let q_max = step * m as f64;
        // Counts and output sums of the intervals above each threshold (interval m, q < 0, is
        // above none).
        let mut c_above = vec![0.0; m];
        let mut x_above = vec![0.0; m];
        for l in (0..m.saturating_sub(1)).rev() {
            c_above[l] = c_above[l + 1] + self.cnt[l + 1];
            x_above[l] = x_above[l + 1] + self.sx[l + 1];
        }
        let mut g = DMatrix::zeros(m, m);
        let mut h = DVector::zeros(m);
        let mut s = DVector::zeros(m);
        for l in 0..m {
            let base = step * step * c_above[l];
            for jj in 0..l {
                g[(jj, l)] = base + step * self.s1[l];
                g[(l, jj)] = g[(jj, l)];
            }
            g[(l, l)] = base + self.s2[l];
            h[l] = step * x_above[l] + self.sxs[l];
            s[l] = step * c_above[l] + self.s1[l];
        }
        // Rows with q < 0 see only the first column (the identity dead-zone), with value q.
        g[(0, 0)] += self.s2[m];
        h[0] += self.sxs[m];
        s[0] += self.s1[m];
        let count: f64 = self.cnt.iter().sum();
        let t_sum: f64 = self.sx.iter().sum();
        let normal = Normal {
            g,
            h,
            s,
            t_sum,
            count,
            count_unweighted: count,
        };
        let eps = 1e-3 * x_range.max(1e-12) / q_max;
        let (e, offset) = normal.solve(
            &vec![eps; m],
            true,
            &dz_penalty(m),
            lambda_dz * count * q_max * q_max,
            warm,
        );
        DeadZonePart::new(self.b, step, e, offset)
    }
}

impl DeadZonePart {
    pub fn new(b: f64, step: f64, e: Vec<f64>, offset: f64) -> DeadZonePart {
        let m = e.len();
        let mut intercepts = Vec::with_capacity(m);
        let mut prev = 0.0;
        let mut icpt = 0.0;
        for (jj, &ej) in e.iter().enumerate() {
            icpt += (ej - prev) * jj as f64 * step;
            prev = ej;
            intercepts.push(icpt);
        }
        // S at each threshold, from the piece below it (S is continuous).
        let knots = (0..m)
            .map(|jj| {
                if jj == 0 {
                    0.0
                } else {
                    e[jj - 1] * jj as f64 * step - intercepts[jj - 1]
                }
            })
            .collect();
        DeadZonePart {
            b,
            step,
            e,
            offset,
            knots,
            intercepts,
        }
    }

    /// `S(q)`: on interval `I`, `e_I q − Σ_{j≤I} w_j d_j`; below 0 the identity dead-zone alone.
    #[inline]
    pub fn eval(&self, q: f64) -> f64 {
        let m = self.e.len();
        if q < 0.0 {
            return self.e[0] * q;
        }
        let i = ((q / self.step) as usize).min(m - 1);
        self.e[i] * q - self.intercepts[i]
    }

    /// `S(q)` and `S'(q)`.
    #[inline]
    pub fn eval_slope(&self, q: f64) -> (f64, f64) {
        let m = self.e.len();
        if q < 0.0 {
            return (self.e[0] * q, self.e[0]);
        }
        let i = ((q / self.step) as usize).min(m - 1);
        (self.e[i] * q - self.intercepts[i], self.e[i])
    }

    /// The slope `S'(q)`.
    pub fn slope(&self, q: f64) -> f64 {
        let m = self.e.len();
        if q < 0.0 {
            return self.e[0];
        }
        self.e[((q / self.step) as usize).min(m - 1)]
    }

    /// `S⁻¹(z)` (S is increasing: every prefix sum is positive).
    pub fn inverse(&self, z: f64) -> f64 {
        let i = self.knots.partition_point(|&k| k <= z).max(1) - 1;
        if z < 0.0 {
            return z / self.e[0];
        }
        (z + self.intercepts[i]) / self.e[i]
    }

    pub fn thresholds(&self) -> Vec<f64> {
        (0..self.e.len()).map(|j| j as f64 * self.step).collect()
    }
}

/// Normal equations of a least-squares problem with an optional free intercept, in the
/// variables' own columns: `g = AᵀA`, `h = Aᵀt`, column sums `s`, target sum, row count.
struct Normal {
    g: DMatrix<f64>,
    h: DVector<f64>,
    s: DVector<f64>,
    t_sum: f64,
    /// Weighted row count (the intercept's own Gram entry).
    count: f64,
    count_unweighted: f64,
}

impl Normal {
    fn from_gram(g: &DMatrix<f64>, vars: &[usize], target: usize, one: usize) -> Normal {
        let k = vars.len();
        Normal {
            g: DMatrix::from_fn(k, k, |a, b| g[(vars[a], vars[b])]),
            h: DVector::from_fn(k, |a, _| g[(vars[a], target)]),
            s: DVector::from_fn(k, |a, _| g[(vars[a], one)]),
            t_sum: g[(target, one)],
            count: g[(one, one)],
            count_unweighted: g[(one, one)],
        }
    }

    /// Minimises `‖A(θ + shift) − t + intercept‖² + μ‖P(θ + shift)‖²` over `θ ≥ 0`; returns
    /// `θ + shift` and the intercept.
    /// `warm` carries the positive set from a neighbouring problem in and this one's out.
    fn solve(
        &self,
        shift: &[f64],
        intercept: bool,
        penalty: &DMatrix<f64>,
        mu: f64,
        warm: &mut Option<Vec<bool>>,
    ) -> (Vec<f64>, f64) {
        let k = self.h.len();
        let sh = DVector::from_column_slice(shift);
        // The shifted target t − A·shift.
        let mut h = &self.h - &self.g * &sh;
        let mut t_sum = self.t_sum - self.s.dot(&sh);
        let mut g = self.g.clone();
        let n = self.count.max(1e-300);
        let mean = &self.s / n;
        if intercept {
            g -= n * &mean * mean.transpose();
            h -= n * (t_sum / n) * &mean;
        } else {
            t_sum = 0.0;
        }
        if mu > 0.0 {
            let ptp = penalty.transpose() * penalty;
            // The penalty acts on θ + shift: its gradient at the shift moves to the right side.
            h -= mu * &ptp * &sh;
            g += mu * ptp;
        }
        let (theta, support) = nnls_gram_warm(&g, &h, warm.as_deref());
        *warm = Some(support);
        let icpt = if intercept {
            (t_sum - theta.dot(&self.s)) / n
        } else {
            0.0
        };
        let out: Vec<f64> = (0..k).map(|i| theta[i] + shift[i]).collect();
        (out, icpt)
    }
}
