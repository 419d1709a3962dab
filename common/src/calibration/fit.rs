//! The output-error fit of the stage's linear dynamics: per operating point, a second-order
//! response with gain, resonance, damping and sensor age fitted to one segment of the
//! small-signal record (the master's fit uses it too); the figures over the points (medians,
//! spreads) and the sensor noise of a hold.

use serde::{Deserialize, Serialize};

/// The fit of the linear dynamics at one operating point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointFit {
    pub point_v: f64,
    pub small_signal_gain_um_per_v: f64,
    pub resonance_hz: f64,
    pub damping_ratio: f64,
    /// Periods by which the reported position lags the command's arrival.
    pub sensor_age_periods: usize,
    /// `100·(1 − ‖residual‖/‖x − mean x‖)`.
    pub fit_pct: f64,
}

/// What the experiment found about the stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageFit {
    /// Mean gain over the sawtooth (slope of the best straight line), µm/V.
    pub gain_um_per_v: f64,
    /// The PI model on its sawtooth record: RMS and max error, % of the travel.
    pub model_rms_pct: f64,
    pub model_max_pct: f64,
    pub travel_um: f64,
    /// Medians over the operating points.
    pub small_signal_gain_um_per_v: f64,
    pub resonance_hz: f64,
    pub damping_ratio: f64,
    pub sensor_age_periods: usize,
    /// Largest deviation of one point's estimate from the median (%): how far the figures
    /// move across the travel, the confidence of the figure.
    pub resonance_spread_pct: f64,
    pub damping_spread_pct: f64,
    pub small_signal_gain_spread_pct: f64,
    /// The worst point's fit (%).
    pub fit_pct: f64,
    /// Sensor noise, standard deviation (µm), from the hold.
    pub sensor_noise_um: f64,
    /// 0–1: the worst fit over 100 times one minus the largest spread (1: every point agrees
    /// and the model explains the record).
    pub confidence: f64,
    pub points: Vec<PointFit>,
}

/// The response, per volt of gain, of `ẍ + 2ζω ẋ + ω² x = ω² u` from rest to the inputs
/// `u[j]` each held over `[t[j], t[j+1])`: `y[j]` at `t[j]` (exact, any step lengths).
fn simulate(t: &[f64], u: &[f64], f_hz: f64, zeta: f64, y: &mut Vec<f64>) {
    let w = std::f64::consts::TAU * f_hz;
    let z = zeta.min(0.999);
    let sigma = z * w;
    let wd = w * (1.0 - z * z).sqrt();
    y.clear();
    let (mut x, mut v) = (0.0f64, 0.0f64);
    y.push(0.0);
    for j in 0..u.len().min(t.len().saturating_sub(1)) {
        let h = t[j + 1] - t[j];
        let e0 = x - u[j];
        let (s, c) = (wd * h).sin_cos();
        let d = (-sigma * h).exp();
        let e = d * (e0 * (c + sigma / wd * s) + v * s / wd);
        v = d * (-e0 * w * w / wd * s + v * (c - sigma / wd * s));
        x = u[j] + e;
        y.push(x);
    }
}

/// One segment of the small-signal record: times of the commands' arrival (s), the voltage
/// applied from each on (deviation from the operating point), the position measured at each
/// (NaN where the rig did not answer).
#[derive(Debug, Clone, Default)]
pub struct Segment {
    pub point_v: f64,
    pub t_s: Vec<f64>,
    pub u_v: Vec<f64>,
    pub x_um: Vec<f64>,
}

/// The least-squares `x ≈ g·y(shifted by age) + c + s·t`, its residual sum of squares.
fn project(seg: &Segment, y: &[f64], age: usize) -> (f64, f64) {
    // Normal equations of three unknowns.
    let mut a = [[0.0f64; 3]; 3];
    let mut b = [0.0f64; 3];
    let t0 = seg.t_s[0];
    let mut n = 0usize;
    for j in age..seg.x_um.len().min(y.len() + age) {
        let xm = seg.x_um[j];
        if !xm.is_finite() {
            continue;
        }
        let r = [y[j - age], 1.0, seg.t_s[j] - t0];
        for p in 0..3 {
            b[p] += r[p] * xm;
            for q in 0..3 {
                a[p][q] += r[p] * r[q];
            }
        }
        n += 1;
    }
    let m = nalgebra::Matrix3::from_fn(|i, j| a[i][j]);
    let Some(inv) = m.try_inverse() else {
        return (0.0, f64::INFINITY);
    };
    let sol = inv * nalgebra::Vector3::new(b[0], b[1], b[2]);
    let (g, c, s) = (sol[0], sol[1], sol[2]);
    let mut ssr = 0.0;
    for j in age..seg.x_um.len().min(y.len() + age) {
        let xm = seg.x_um[j];
        if xm.is_finite() {
            let e = xm - (g * y[j - age] + c + s * (seg.t_s[j] - t0));
            ssr += e * e;
        }
    }
    if n < 10 {
        return (g, f64::INFINITY);
    }
    (g, ssr)
}

/// Output-error fit of a second-order stage with gain, resonance, damping and sensor age
/// (0…3 periods) to one segment: a grid over (resonance 60–3000 Hz, ζ 0.01–0.9), then
/// Nelder–Mead in their logs.
pub fn fit_segment(seg: &Segment) -> Option<PointFit> {
    fit_segment_in(seg, (60.0, 3000.0), (0.01, 0.9)).map(|(p, _)| p)
}

/// [`fit_segment`] over a given resonance band (Hz) and damping-ratio range (below 1: the
/// model is the underdamped response); also returns the residual over the signal's variance
/// (`1 − VAF`).
pub fn fit_segment_in(
    seg: &Segment,
    band_hz: (f64, f64),
    zeta_range: (f64, f64),
) -> Option<(PointFit, f64)> {
    if seg.t_s.len() < 50 {
        return None;
    }
    let mut y = Vec::with_capacity(seg.t_s.len());
    let mut cost = |lf: f64, lz: f64| -> (f64, f64, usize) {
        simulate(&seg.t_s, &seg.u_v, lf.exp(), lz.exp(), &mut y);
        (0..4)
            .map(|age| {
                let (g, ssr) = project(seg, &y, age);
                (ssr, g, age)
            })
            .fold(
                (f64::INFINITY, 0.0, 0),
                |best, c| {
                    if c.0 < best.0 {
                        c
                    } else {
                        best
                    }
                },
            )
    };
    let (mut best, mut at) = ((f64::INFINITY, 0.0, 0), (0.0, 0.0));
    let nf = 36;
    let nz = 16;
    for i in 0..nf {
        let lf = band_hz.0.ln() + (band_hz.1 / band_hz.0).ln() * i as f64 / (nf - 1) as f64;
        for j in 0..nz {
            let lz =
                zeta_range.0.ln() + (zeta_range.1 / zeta_range.0).ln() * j as f64 / (nz - 1) as f64;
            let c = cost(lf, lz);
            if c.0 < best.0 {
                best = c;
                at = (lf, lz);
            }
        }
    }
    // Nelder–Mead from the grid's best, in (ln f, ln ζ).
    let mut simplex = [
        (at, best.0),
        ((at.0 + 0.05, at.1), 0.0),
        ((at.0, at.1 + 0.15), 0.0),
    ];
    for s in simplex.iter_mut().skip(1) {
        s.1 = cost(s.0 .0, s.0 .1).0;
    }
    for _ in 0..120 {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        let (b0, b1, w) = (simplex[0].0, simplex[1].0, simplex[2].0);
        let c = ((b0.0 + b1.0) / 2.0, (b0.1 + b1.1) / 2.0);
        let pt = |k: f64| (c.0 + k * (w.0 - c.0), c.1 + k * (w.1 - c.1));
        let r = pt(-1.0);
        let fr = cost(r.0, r.1).0;
        if fr < simplex[0].1 {
            let e = pt(-2.0);
            let fe = cost(e.0, e.1).0;
            simplex[2] = if fe < fr { (e, fe) } else { (r, fr) };
        } else if fr < simplex[1].1 {
            simplex[2] = (r, fr);
        } else {
            let k = pt(0.5);
            let fk = cost(k.0, k.1).0;
            if fk < simplex[2].1 {
                simplex[2] = (k, fk);
            } else {
                for s in simplex.iter_mut().skip(1) {
                    let q = ((s.0 .0 + b0.0) / 2.0, (s.0 .1 + b0.1) / 2.0);
                    *s = (q, cost(q.0, q.1).0);
                }
            }
        }
        if (simplex[2].1 - simplex[0].1).abs() <= 1e-10 * simplex[0].1.max(1e-30) {
            break;
        }
    }
    simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
    let (lf, lz) = simplex[0].0;
    let (ssr, g, age) = cost(lf, lz);
    let xs: Vec<f64> = seg.x_um.iter().copied().filter(|v| v.is_finite()).collect();
    let mean = xs.iter().sum::<f64>() / xs.len().max(1) as f64;
    let sst: f64 = xs.iter().map(|x| (x - mean) * (x - mean)).sum();
    let lz = lz.min(0.999f64.ln());
    Some((
        PointFit {
            point_v: seg.point_v,
            small_signal_gain_um_per_v: g,
            resonance_hz: lf.exp(),
            damping_ratio: lz.exp(),
            sensor_age_periods: age,
            fit_pct: 100.0 * (1.0 - (ssr / sst.max(1e-30)).sqrt()),
        },
        ssr / sst.max(1e-30),
    ))
}

pub(super) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

pub(super) fn spread_pct(v: &[f64], mid: f64) -> f64 {
    v.iter()
        .map(|x| 100.0 * (x - mid).abs() / mid.abs().max(1e-30))
        .fold(0.0, f64::max)
}

/// The sensor noise (standard deviation) of a hold's positions: their first differences
/// (insensitive to creep), /√2.
pub(super) fn sensor_noise(hold: &[f64]) -> f64 {
    let d: Vec<f64> = hold.windows(2).map(|w| w[1] - w[0]).collect();
    let md = d.iter().sum::<f64>() / d.len() as f64;
    (d.iter().map(|x| (x - md) * (x - md)).sum::<f64>() / d.len() as f64).sqrt()
        / std::f64::consts::SQRT_2
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::excitation::prbs15;

    /// The output-error fit recovers a linear stage's gain, resonance, damping and sensor age
    /// from a PRBS record with jittered sample times and noise.
    #[test]
    fn the_small_signal_fit_recovers_a_second_order_stage() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let prbs = prbs15();
        let n = 15_000;
        let t: Vec<f64> = (0..n)
            .map(|k| k as f64 * 1e-4 + rng.gen_range(0.0..2e-5))
            .collect();
        let u: Vec<f64> = (0..n)
            .map(|k| if prbs[k / 2] { 2.0 } else { -2.0 })
            .collect();
        let mut y = vec![];
        simulate(&t, &u, 420.0, 0.08, &mut y);
        let age = 1;
        let x: Vec<f64> = (0..n)
            .map(|j| {
                let clean = if j >= age { 1.3 * y[j - age] } else { 0.0 };
                clean + 30.0 + 5e-3 * (rng.gen::<f64>() - 0.5)
            })
            .collect();
        let fit = fit_segment(&Segment {
            point_v: 50.0,
            t_s: t,
            u_v: u,
            x_um: x,
        })
        .unwrap();
        assert!((fit.resonance_hz / 420.0 - 1.0).abs() < 0.01, "{fit:?}");
        assert!((fit.damping_ratio / 0.08 - 1.0).abs() < 0.05, "{fit:?}");
        assert!(
            (fit.small_signal_gain_um_per_v / 1.3 - 1.0).abs() < 0.01,
            "{fit:?}"
        );
        assert_eq!(fit.sensor_age_periods, 1);
        assert!(fit.fit_pct > 99.0, "{fit:?}");
    }
}
