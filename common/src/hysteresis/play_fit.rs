//! The play stage of the fit on the design's sums: the play (and Duhem) weights from Kuhnen's
//! equation error or the output itself, with the smoothness penalty, the play output on every
//! row, and the refinement's Gauss–Newton step weighted by the output slope. Its methods are an
//! `impl Design` of their own, next to the play part they make.

use nalgebra::{DMatrix, DVector};

use super::dead_zone_fit::DeadZonePart;
use super::design::{Design, Method};
use super::normal::Normal;

/// Play-stage result in design form: prefix sums `c` of the play weights and signed Duhem
/// weights.
#[derive(Debug, Clone)]
pub(crate) struct PlayPart {
    pub c: Vec<f64>,
    pub omega: Vec<f64>,
    /// The variables as solved (play `θ`, Duhem `ω⁺`, `ω⁻`), the design's coefficients.
    coef: Vec<f64>,
}

impl Design {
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
