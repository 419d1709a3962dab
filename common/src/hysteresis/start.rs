//! The state before a record's first sample: for identification, the rest level that makes
//! Kuhnen's equation error least over the samples before the input wipes the memory out; for a
//! given model on a measured record, the rest level that predicts those samples best.

use nalgebra::DMatrix;

use super::figures::span;
use super::model::ModifiedPi;
use super::normal::Normal;
use super::operators::play;
use super::search::Record;
use super::validation::MAX_ROWS;
use crate::nnls::nnls_gram;

/// Start levels tried between the first sample ± the widest play threshold.
const START_LEVELS: usize = 16;
/// A record whose first sample lies within this share of the span from an end of its range
/// starts at rest.
const AT_REST: f64 = 0.01;

/// The index after which the input has visited both ends of its range: from there on every
/// play state is the same whatever the state before the first sample was.
fn wipe_out_index(u: &[f64]) -> usize {
    let (mut i_min, mut i_max) = (0, 0);
    for (k, &v) in u.iter().enumerate() {
        if v < u[i_min] {
            i_min = k;
        }
        if v > u[i_max] {
            i_max = k;
        }
    }
    i_min.max(i_max)
}

/// The rest level (in `u`) before the first sample: the one whose states make Kuhnen's
/// equation error over the whole record least, the samples before the wipe-out index being the
/// ones it changes. Rest at the first sample when the record starts at an end
/// of its range, or never wipes out early enough to leave samples to fit on.
pub(super) fn estimate_start(rec: &Record, needed: usize) -> f64 {
    let u = &rec.u;
    // A record that starts at an end of its range starts at rest there (the stage sat at the
    // amplifier's limit); only a mid-range start leaves the state open.
    let at_end = u[0].min(rec.u_span - u[0]) <= AT_REST * rec.u_span;
    let k_w = wipe_out_index(u);
    if at_end || u.len() - k_w < 2 * needed || k_w > u.len() / 2 {
        return u[0];
    }
    let stride = (u.len() - k_w).div_ceil(MAX_ROWS / 4);
    let after = start_gram(u, rec.output, &rec.r, u[0], rec.m, (k_w, u.len(), stride));
    // Levels farther than the widest threshold from the first sample give the same states.
    let r_max = rec.r.last().copied().unwrap_or(0.0);
    let (lo, hi) = ((u[0] - r_max).max(0.0), (u[0] + r_max).min(rec.u_span));
    let candidates = (0..=START_LEVELS)
        .map(|i| lo + i as f64 * (hi - lo) / START_LEVELS as f64)
        .chain(std::iter::once(u[0]));
    let mut best = (f64::INFINITY, u[0]);
    for a in candidates {
        let g = &after + start_gram(u, rec.output, &rec.r, a, rec.m, (0, k_w, 1));
        let sse = start_sse(&g);
        if sse < best.0 {
            best = (sse, a);
        }
    }
    // Every level below `lo` (above `hi`) gives the same states: say "from the bottom (top)".
    match best.1 {
        a if a <= lo && a != u[0] => 0.0,
        a if a >= hi && a != u[0] => rec.u_span,
        a => a,
    }
}

/// How a start state is matched to a measured record whose absolute level may differ from
/// the model's (sensor offset drift between recordings).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OffsetMode {
    /// Compare as measured.
    Known,
    /// Remove the mean error over the samples after the wipe-out index first.
    Remove,
}

/// The rest level (V) before the first sample of `input` that makes `model` predict the
/// measured samples before the wipe-out index best; without a measurement, or when the
/// record never wipes out, the bottom of the model's input range (the stage at rest there).
pub fn start_level(
    model: &ModifiedPi,
    input: &[f64],
    measured: Option<&[f64]>,
    offset: OffsetMode,
) -> f64 {
    let bottom = model.input_offset();
    let Some(x) = measured else {
        return bottom;
    };
    let n = input.len().min(x.len());
    let u: Vec<f64> = input[..n].iter().map(|v| v - bottom).collect();
    let k_w = wipe_out_index(&u);
    if n == 0 || k_w == 0 || k_w >= n {
        return bottom;
    }
    // The samples after k_w do not depend on the start: they fix the offset once.
    let shift = match offset {
        OffsetMode::Known => 0.0,
        OffsetMode::Remove => {
            let pred = model.predict(&input[..n], &mut model.rest_state(input[0]));
            pred[k_w..]
                .iter()
                .zip(&x[k_w..n])
                .map(|(p, m)| p - m)
                .sum::<f64>()
                / (n - k_w) as f64
        }
    };
    let (lo, hi) = input[..n]
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    let candidates = (0..=32)
        .map(|i| lo + i as f64 * (hi - lo) / 32.0)
        .chain([bottom, input[0]]);
    let mut best = (f64::INFINITY, bottom);
    for a in candidates {
        let mut state = model.rest_state(a);
        let sse: f64 = input[..k_w]
            .iter()
            .zip(&x[..k_w])
            .map(|(&v, &xm)| {
                let e = model.step(&mut state, v) - shift - xm;
                e * e
            })
            .sum();
        if sse < best.0 {
            best = (sse, a);
        }
    }
    best.1
}

/// Gram of Kuhnen's equation-error rows `[H_i − H_{i+1} | −B_j | B_0 | 1]` (the inverse
/// saturation's regressors of the measured output over `m` equal bands of its range) over the
/// samples `from..to` (every `stride`-th), the play states from rest at `start_u`: the
/// start-state search's criterion, linear in every weight yet aware of the saturation.
fn start_gram(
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
    let band = (span(x) / m as f64).max(1e-300);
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
fn start_sse(g: &DMatrix<f64>) -> f64 {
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
