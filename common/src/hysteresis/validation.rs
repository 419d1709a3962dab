//! The validation of identification: how many contiguous folds a record allows, the held-out
//! score of a candidate pooled over the folds, and its figures.

use serde::Serialize;

/// Most samples the search works on; longer records are thinned to this many rows.
pub const MAX_ROWS: usize = 6_000;

/// The design rows one fold of the validation needs with `n` play and `m` dead-zone
/// operators: twice the 4 a weight its training part must fit.
pub fn fold_rows(n: usize, m: usize) -> usize {
    2 * 4 * (n + m)
}

/// How many folds the search validates on for a record of `samples` samples with `n` play and
/// `m` dead-zone operators: `folds`, or 1 (no validation) when a fold's training rows would not
/// fit the weights comfortably. Each fold needs [`fold_rows`] of the design's rows, and the
/// design keeps at most [`MAX_ROWS`], however long the record: with 5 folds, n + m ≤ 150.
pub fn validation_folds(samples: usize, n: usize, m: usize, folds: usize) -> usize {
    let rows = samples.div_ceil(samples.div_ceil(MAX_ROWS).max(1));
    if folds >= 2 && rows >= folds.saturating_mul(fold_rows(n, m)) {
        folds
    } else {
        1
    }
}

/// Cross-validation figures: the held-out segments' errors pooled over the folds, in the
/// output's units and in % of the record's output range.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Validation {
    pub folds: usize,
    pub samples: usize,
    pub rms: f64,
    pub max: f64,
    pub range: f64,
    pub rms_pct: f64,
    pub max_pct: f64,
    /// RMS of each fold's held-out segment, % of range, in record order.
    pub fold_rms_pct: Vec<f64>,
}

/// Pooled held-out sums over the folds, and each fold's mean square.
#[derive(Debug, Clone, Default)]
pub(super) struct Score {
    ss: f64,
    rows: usize,
    max: f64,
    fold_ms: Vec<f64>,
}

impl Score {
    pub(super) fn add(&mut self, (ss, rows, max): (f64, usize, f64)) {
        self.ss += ss;
        self.rows += rows;
        self.max = self.max.max(max);
        self.fold_ms.push(ss / rows.max(1) as f64);
    }
    pub(super) fn rms(&self) -> f64 {
        (self.ss / self.rows.max(1) as f64).sqrt()
    }
    /// Whether `self` predicts no worse than `best` within the folds' noise: the mean of the
    /// per-fold differences of mean squares is at most one standard error of that mean (the
    /// folds are paired, so what every fold agrees on counts, not the folds' spread).
    pub(super) fn within_noise_of(&self, best: &Score) -> bool {
        let d: Vec<f64> = self
            .fold_ms
            .iter()
            .zip(&best.fold_ms)
            .map(|(a, b)| a - b)
            .collect();
        let k = d.len() as f64;
        let mean = d.iter().sum::<f64>() / k;
        let var = d.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (k - 1.0).max(1.0);
        mean <= (var / k).sqrt()
    }
}

/// Pooled validation figures of a score.
pub(super) fn validation(x_range: f64, folds: usize, score: &Score) -> Validation {
    let pct = |v: f64| 100.0 * v / x_range;
    Validation {
        folds,
        samples: score.rows,
        rms: score.rms(),
        max: score.max,
        range: x_range,
        rms_pct: pct(score.rms()),
        max_pct: pct(score.max),
        fold_rms_pct: score.fold_ms.iter().map(|&v| pct(v.sqrt())).collect(),
    }
}
