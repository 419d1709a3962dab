//! The dead-zone stage of the fit: the rows' sums per threshold interval, their penalised solve
//! for the prefix sums and the output offset, and the fitted saturation with its O(1)
//! evaluation, slope and inverse.

use nalgebra::{DMatrix, DVector};

use super::normal::Normal;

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

/// Sums of a dead-zone fit over every row of `p` and `x`, thresholds `j·step`.
pub(crate) fn dz_stats_of(p: &[f64], x: &[f64], b: f64, step: f64, m: usize) -> DzStats {
    let mut st = DzStats::new(step, b, m);
    st.add(p, x);
    st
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
    pub(super) fn new(step: f64, b: f64, m: usize) -> DzStats {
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

    pub(super) fn add(&mut self, p: &[f64], x: &[f64]) {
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
