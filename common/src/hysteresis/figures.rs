//! What a fit is reported by: the error figures of a prediction against a measurement, in % of
//! the measured range (`span`), and the straight line a hysteresis model is compared against.

use serde::Serialize;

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
