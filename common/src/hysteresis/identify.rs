//! Identification of the modified PI model from an input/output record, with constraints that
//! guarantee an invertible model (NOTES §3), and the linear baseline it is compared against.
//!
//! Thresholds are placed at equal intervals as in the paper: play thresholds `r` over
//! `[0, span/2)` of the input, dead-zone thresholds `d` over `[0, max q)` of the (offset) play
//! output. The weights are fitted through their prefix sums `c_i = Σ_{j≤i} w_j ≥ ε`, which keeps
//! each step a non-negative least-squares problem:
//!
//! 1. play weights from Kuhnen's equation error `Σ w_h H_r[u] + b ≈ Σ w'_s S_d'[x − x_min]`
//!    (the inverse saturation is linear in its weights; `w'_s0 = 1` fixes the scale);
//! 2. dead-zone weights and the output offset from the output error of (13) itself;
//! 3. a few alternating refinements (play weights against `S⁻¹(x)`, then step 2 again), keeping
//!    the model with the smallest output error on the record.

use nalgebra::{DMatrix, DVector};
use serde::Serialize;

use super::model::{ModifiedPi, Units};
use super::operators::{dead_zone, DeadZoneSuperposition, PlaySuperposition};
use crate::nnls::nnls_gram;

/// Orders and refinement of the fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IdentifyOptions {
    /// Number of play operators `n` (paper: 25).
    pub n_play: usize,
    /// Number of dead-zone operators `m` (paper: 15).
    pub n_dead_zone: usize,
    /// Refinement rounds (Gauss–Newton on the play weights, exact refit of the dead-zones).
    pub refine_rounds: usize,
}

impl Default for IdentifyOptions {
    fn default() -> Self {
        IdentifyOptions {
            n_play: 25,
            n_dead_zone: 15,
            refine_rounds: 20,
        }
    }
}

/// Error figures of a prediction against a measurement, in the output's units and in % of
/// the measured output range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FitReport {
    pub samples: usize,
    pub rms: f64,
    pub max: f64,
    pub range: f64,
    pub rms_pct: f64,
    pub max_pct: f64,
}

impl FitReport {
    /// Errors of `predicted` against `measured`, as % of `range` (pass the travel to compare
    /// records on one scale, or `None` to use the measured record's own range).
    pub fn new(measured: &[f64], predicted: &[f64], range: Option<f64>) -> FitReport {
        let n = measured.len().min(predicted.len());
        let mut sum2 = 0.0;
        let mut max: f64 = 0.0;
        for (m, p) in measured.iter().zip(predicted) {
            let e = p - m;
            sum2 += e * e;
            max = max.max(e.abs());
        }
        let range = range.unwrap_or_else(|| span(&measured[..n]));
        let rms = if n > 0 { (sum2 / n as f64).sqrt() } else { 0.0 };
        let pct = |v: f64| if range > 0.0 { 100.0 * v / range } else { 0.0 };
        FitReport {
            samples: n,
            rms,
            max,
            range,
            rms_pct: pct(rms),
            max_pct: pct(max),
        }
    }
}

/// The best straight line `x = gain·v + offset` through a record: the no-hysteresis baseline.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LinearModel {
    pub gain: f64,
    pub offset: f64,
}

impl LinearModel {
    /// Ordinary least squares; `None` when the input is constant.
    pub fn fit(input: &[f64], output: &[f64]) -> Option<LinearModel> {
        let n = input.len().min(output.len()) as f64;
        let mx = input.iter().sum::<f64>() / n;
        let my = output.iter().sum::<f64>() / n;
        let mut sxx = 0.0;
        let mut sxy = 0.0;
        for (x, y) in input.iter().zip(output) {
            sxx += (x - mx) * (x - mx);
            sxy += (x - mx) * (y - my);
        }
        (sxx > 0.0).then(|| {
            let gain = sxy / sxx;
            LinearModel {
                gain,
                offset: my - gain * mx,
            }
        })
    }
    pub fn predict(&self, v: f64) -> f64 {
        self.gain * v + self.offset
    }
    pub fn invert(&self, x: f64) -> f64 {
        (x - self.offset) / self.gain
    }
}

/// Why identification failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum IdentifyError {
    #[error("input has {input} samples but output has {output}")]
    LengthMismatch { input: usize, output: usize },
    #[error("{samples} samples are too few to fit {weights} weights (need at least {needed})")]
    TooFewSamples {
        samples: usize,
        weights: usize,
        needed: usize,
    },
    #[error("{what} sample {index} is not a finite number")]
    NonFinite { what: &'static str, index: usize },
    #[error("the {what} is constant: nothing to identify")]
    Constant { what: &'static str },
    #[error("n and m must be at least 1 (got n = {n}, m = {m})")]
    BadOrder { n: usize, m: usize },
}

/// An identified model with its fit on the training record.
#[derive(Debug, Clone)]
pub struct Identified {
    pub model: ModifiedPi,
    pub fit: FitReport,
}

/// Identifies a modified PI model from `input` (V) and `output` (µm) sampled together.
/// The prediction starts from rest at the first input sample.
pub fn identify(
    input: &[f64],
    output: &[f64],
    opts: IdentifyOptions,
) -> Result<Identified, IdentifyError> {
    let (n, m) = (opts.n_play, opts.n_dead_zone);
    if n == 0 || m == 0 {
        return Err(IdentifyError::BadOrder { n, m });
    }
    if input.len() != output.len() {
        return Err(IdentifyError::LengthMismatch {
            input: input.len(),
            output: output.len(),
        });
    }
    let needed = 4 * (n + m);
    if input.len() < needed {
        return Err(IdentifyError::TooFewSamples {
            samples: input.len(),
            weights: n + m,
            needed,
        });
    }
    for (what, xs) in [("input", input), ("output", output)] {
        if let Some(index) = xs.iter().position(|v| !v.is_finite()) {
            return Err(IdentifyError::NonFinite { what, index });
        }
    }
    let v_min = input.iter().copied().fold(f64::INFINITY, f64::min);
    let u_span = span(input);
    let x_min = output.iter().copied().fold(f64::INFINITY, f64::min);
    let x_range = span(output);
    if u_span <= 0.0 {
        return Err(IdentifyError::Constant { what: "input" });
    }
    if x_range <= 0.0 {
        return Err(IdentifyError::Constant { what: "output" });
    }

    // Play thresholds at equal intervals over [0, span/2): r_i = i·span/(2n).
    let r: Vec<f64> = (0..n)
        .map(|i| i as f64 * u_span / (2.0 * n as f64))
        .collect();
    let u: Vec<f64> = input.iter().map(|v| v - v_min).collect();
    let play_states = play_matrix(&u, &r);
    // Prefix-sum regressors: Σ w_i y_i = Σ c_i (y_i − y_{i+1}), with y_n = 0.
    let play_regressors = differences(&play_states, n);
    let eps_play = 1e-3 * x_range / u_span;

    // Step 1: Kuhnen's equation error `Σ c_i A_i + b = Σ e_j B_j` (B from the inverse
    // saturation of the measured output), linear in (c, e); e_0 = 1 fixes the scale.
    let d_inv: Vec<f64> = (0..m).map(|j| j as f64 * x_range / m as f64).collect();
    let eps_sat_inv = 1e-3;
    let mut eq = NormalEquations::new(n + m - 1);
    let mut row = vec![0.0; n + m - 1];
    let mut sat = vec![0.0; m];
    for (k, &x) in output.iter().enumerate() {
        let z = x - x_min;
        for (s, &d) in sat.iter_mut().zip(&d_inv) {
            *s = dead_zone(z, d);
        }
        let mut t = sat[0] - sat.get(1).copied().unwrap_or(0.0);
        for i in 0..n {
            let a = play_regressors[k * n + i];
            row[i] = a;
            t -= eps_play * a;
        }
        for j in 1..m {
            let b = sat[j] - sat.get(j + 1).copied().unwrap_or(0.0);
            row[n + j - 1] = -b;
            t += eps_sat_inv * b;
        }
        eq.add(&row, t);
    }
    let (theta, _) = eq.solve_centred();
    let c: Vec<f64> = (0..n).map(|i| theta[i] + eps_play).collect();

    // Step 2 on these play weights places d over the play output range.
    let play = PlaySuperposition::new(r.clone(), weights_from_prefix(&c))
        .expect("prefix sums ≥ ε > 0 and increasing thresholds from 0 are valid");
    let p = play_outputs(&play, &play_states);
    let b = -p.iter().copied().fold(f64::INFINITY, f64::min);
    let q_max = p.iter().map(|v| v + b).fold(0.0, f64::max).max(1e-12);
    let d: Vec<f64> = (0..m).map(|j| j as f64 * q_max / m as f64).collect();
    let mut model = fit_dead_zone_weights(play, &p, b, d, output, v_min);
    let mut rms = rms_on_record(&model, &p, output);

    // Step 3: alternate a Gauss–Newton step on the play prefix sums and the play offset (the
    // output is piecewise linear in them, with the local slope of the saturation as gain) with
    // the exact least-squares refit of the dead-zone weights; keep only improving steps.
    let mut row = vec![0.0; n + 2];
    for _ in 0..opts.refine_rounds {
        let b = model.play_offset();
        let p_now = play_outputs(model.play(), &play_states);
        // The offset is free: it gets a ± pair of columns so NNLS can give it either sign.
        let mut eq = NormalEquations::new(n + 2);
        for (k, &x) in output.iter().enumerate() {
            let q = p_now[k] + b;
            let g = saturation_slope(model.dead_zone(), q);
            let x_hat = model.dead_zone().eval(q) + model.output_offset();
            // Linearised: x ≈ x̂ + g·(Σ (c'_i − c_i) A_i + (b' − b)).
            let mut t = x - x_hat + g * q;
            for i in 0..n {
                let reg = g * play_regressors[k * n + i];
                row[i] = reg;
                t -= eps_play * reg;
            }
            row[n] = g;
            row[n + 1] = -g;
            eq.add(&row, t);
        }
        let th = eq.solve();
        let c_new: Vec<f64> = (0..n).map(|i| th[i] + eps_play).collect();
        let b_new = th[n] - th[n + 1];
        let c_old = prefix_sums(model.play().weights());
        let mut improved = false;
        // Step halving toward the current point while the step does not reduce the error.
        let mut lambda = 1.0;
        for _ in 0..6 {
            let c_try: Vec<f64> = c_old
                .iter()
                .zip(&c_new)
                .map(|(o, nw)| o + lambda * (nw - o))
                .collect();
            let b_try = b + lambda * (b_new - b);
            let play = PlaySuperposition::new(r.clone(), weights_from_prefix(&c_try))
                .expect("a convex combination of valid prefix sums is valid");
            let p_try = play_outputs(&play, &play_states);
            let d = model.dead_zone().thresholds().to_vec();
            let cand = fit_dead_zone_weights(play, &p_try, b_try, d, output, v_min);
            let rms_try = rms_on_record(&cand, &p_try, output);
            if rms_try < rms {
                // Converged once a round gains less than 1 % of the error.
                improved = rms_try < rms * (1.0 - 1e-2);
                model = cand;
                rms = rms_try;
                break;
            }
            lambda *= 0.5;
        }
        if !improved {
            break;
        }
    }
    let pred = model.predict(input, &mut model.rest_state(input[0]));
    let fit = FitReport::new(output, &pred, None);
    Ok(Identified { model, fit })
}

/// Output RMS of `model` on the record, given its play outputs there (the record's play states
/// are those of the model from rest at the first sample, so this equals a full prediction).
fn rms_on_record(model: &ModifiedPi, p: &[f64], output: &[f64]) -> f64 {
    let dz = model.dead_zone();
    let (b, off) = (model.play_offset(), model.output_offset());
    let sum2: f64 = p
        .iter()
        .zip(output)
        .map(|(&pk, &x)| {
            let e = dz.eval(pk + b) + off - x;
            e * e
        })
        .sum();
    (sum2 / p.len().max(1) as f64).sqrt()
}

/// Local slope `dz/dq` of the saturation (the sum of the weights of the active dead-zones).
fn saturation_slope(dz: &DeadZoneSuperposition, q: f64) -> f64 {
    dz.thresholds()
        .iter()
        .zip(dz.weights())
        .filter(|(&d, _)| d == 0.0 || q > d)
        .map(|(_, &w)| w)
        .sum()
}

fn play_outputs(play: &PlaySuperposition, states: &[f64]) -> Vec<f64> {
    states
        .chunks_exact(play.len())
        .map(|s| play.output(s))
        .collect()
}

fn prefix_sums(w: &[f64]) -> Vec<f64> {
    let mut acc = 0.0;
    w.iter()
        .map(|w| {
            acc += w;
            acc
        })
        .collect()
}

/// Dead-zone prefix sums (≥ ε) and output offset by least squares of (13), thresholds given.
fn fit_dead_zone_weights(
    play: PlaySuperposition,
    p: &[f64],
    b: f64,
    d: Vec<f64>,
    output: &[f64],
    v_min: f64,
) -> ModifiedPi {
    let m = d.len();
    let q_max = p.iter().map(|v| v + b).fold(0.0, f64::max).max(1e-12);
    let eps = 1e-3 * span(output).max(1e-12) / q_max;
    let mut eq = NormalEquations::new(m);
    let mut sat = vec![0.0; m];
    let mut row = vec![0.0; m];
    for (&pk, &x) in p.iter().zip(output) {
        for (s, &dj) in sat.iter_mut().zip(&d) {
            *s = dead_zone(pk + b, dj);
        }
        let mut t = x;
        for j in 0..m {
            let reg = sat[j] - sat.get(j + 1).copied().unwrap_or(0.0);
            row[j] = reg;
            t -= eps * reg;
        }
        eq.add(&row, t);
    }
    let (theta, offset) = eq.solve_centred();
    let e: Vec<f64> = (0..m).map(|j| theta[j] + eps).collect();
    let dz = DeadZoneSuperposition::new(d, weights_from_prefix(&e))
        .expect("increasing thresholds from 0 and prefix sums ≥ ε are valid");
    ModifiedPi::new(play, dz, v_min, b, offset, Units::default())
        .expect("offsets computed from finite data are finite")
}

/// Normal equations accumulated row by row (no design matrix is stored): `AᵀA`, `Aᵀt`, and the
/// column and target sums needed to eliminate a free intercept.
struct NormalEquations {
    p: usize,
    gram: Vec<f64>,
    rhs: Vec<f64>,
    col_sum: Vec<f64>,
    t_sum: f64,
    rows: f64,
}

impl NormalEquations {
    fn new(p: usize) -> Self {
        NormalEquations {
            p,
            gram: vec![0.0; p * p],
            rhs: vec![0.0; p],
            col_sum: vec![0.0; p],
            t_sum: 0.0,
            rows: 0.0,
        }
    }

    fn add(&mut self, row: &[f64], t: f64) {
        let p = self.p;
        for i in 0..p {
            let ri = row[i];
            // Upper triangle only; mirrored in `gram_matrix`.
            let g = &mut self.gram[i * p + i..i * p + p];
            for (gij, &rj) in g.iter_mut().zip(&row[i..p]) {
                *gij += ri * rj;
            }
            self.rhs[i] += ri * t;
            self.col_sum[i] += ri;
        }
        self.t_sum += t;
        self.rows += 1.0;
    }

    fn gram_matrix(&self) -> DMatrix<f64> {
        let p = self.p;
        DMatrix::from_fn(p, p, |i, j| {
            let (a, b) = if i <= j { (i, j) } else { (j, i) };
            self.gram[a * p + b]
        })
    }

    /// Non-negative solution without intercept.
    fn solve(&self) -> DVector<f64> {
        nnls_gram(&self.gram_matrix(), &DVector::from_column_slice(&self.rhs))
    }

    /// Non-negative solution with a free intercept (the centred problem), and the intercept.
    fn solve_centred(&self) -> (DVector<f64>, f64) {
        let n = self.rows.max(1.0);
        let mean = DVector::from_fn(self.p, |i, _| self.col_sum[i] / n);
        let t_mean = self.t_sum / n;
        let g = self.gram_matrix() - n * &mean * mean.transpose();
        let h = DVector::from_column_slice(&self.rhs) - n * t_mean * &mean;
        let theta = nnls_gram(&g, &h);
        let intercept = t_mean - theta.dot(&mean);
        (theta, intercept)
    }
}

/// Play states for every sample (row-major, `n` per row), from rest at the first sample.
fn play_matrix(u: &[f64], r: &[f64]) -> Vec<f64> {
    let n = r.len();
    let mut out = Vec::with_capacity(u.len() * n);
    let mut state = vec![u.first().copied().unwrap_or(0.0); n];
    for &x in u {
        for (y, &ri) in state.iter_mut().zip(r) {
            *y = super::operators::play(x, ri, *y);
        }
        out.extend_from_slice(&state);
    }
    out
}

/// Row-wise `s_i − s_{i+1}` (with `s_n = 0`): regressors of the prefix sums.
fn differences(rows: &[f64], n: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(rows.len());
    for row in rows.chunks_exact(n) {
        for i in 0..n {
            let next = if i + 1 < n { row[i + 1] } else { 0.0 };
            out.push(row[i] - next);
        }
    }
    out
}

fn weights_from_prefix(c: &[f64]) -> Vec<f64> {
    let mut prev = 0.0;
    c.iter()
        .map(|&ci| {
            let w = ci - prev;
            prev = ci;
            w
        })
        .collect()
}

/// `max − min` of a slice (0 for an empty one).
pub fn span(xs: &[f64]) -> f64 {
    let (lo, hi) = xs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if hi >= lo {
        hi - lo
    } else {
        0.0
    }
}
