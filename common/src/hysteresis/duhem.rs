//! Rate-independent Duhem operators of the Bouc–Wen type, the extension of the modified PI
//! model for stages whose loops do not wipe out or are not congruent (NOTES §3: a PI model
//! has congruent minor loops; Bouc–Wen stages do not).
//!
//! One operator with rate `κ` (1/V) and asymmetry `ρ ∈ (−1, 1)` follows
//! `dy = du − κ|du| y − κρ du |y|`: after a reversal it relaxes exponentially toward
//! `±1/(κ(1+ρ))`, so its memory fades with travel instead of being wiped out. Along a
//! monotone move its slope `dy/du` lies in `[0, 2/(1+ρ)]` (from a state inside the asymptotes,
//! which rest at 0 is), the bound the invertibility condition of the extended model uses.

use serde::{Deserialize, Serialize};

use super::error::ModelError;

/// One Duhem operator step over a monotone input move `du`, solved exactly (rate-independent:
/// splitting the move changes nothing).
#[inline]
pub fn duhem_step(y: f64, du: f64, rate: f64, asymmetry: f64) -> f64 {
    if du == 0.0 {
        return y;
    }
    let s = du.signum();
    let mut t = du.abs();
    let mut y = y;
    if s * y < 0.0 {
        // Against the motion the state relaxes at κ(1−ρ) toward s/(κ(1−ρ)) and crosses zero
        // after t0; beyond it, it continues on the motion's side.
        let k = rate * (1.0 - asymmetry);
        let t0 = (k * y.abs()).ln_1p() / k;
        if t <= t0 {
            let target = s / k;
            return target + (y - target) * (-k * t).exp();
        }
        t -= t0;
        y = 0.0;
    }
    let k = rate * (1.0 + asymmetry);
    let target = s / k;
    target + (y - target) * (-k * t).exp()
}

/// The slope `dy/du` of an operator at state `y` moving in direction `s` (±1).
#[inline]
pub fn duhem_slope(y: f64, s: f64, rate: f64, asymmetry: f64) -> f64 {
    if s * y < 0.0 {
        1.0 + rate * (1.0 - asymmetry) * y.abs()
    } else {
        1.0 - rate * (1.0 + asymmetry) * y.abs()
    }
}

/// Weighted superposition `Σ ω_j D_{κ_j, ρ_j}[u]` of Duhem operators. The weights may have
/// either sign; the extended model checks that the play part's smallest prefix sum outweighs
/// the negative ones (see [`DuhemSuperposition::negative_slope_bound`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawDuhem", into = "RawDuhem")]
pub struct DuhemSuperposition {
    rates_per_v: Vec<f64>,
    asymmetry: Vec<f64>,
    weights: Vec<f64>,
}

/// Serialized form; validation happens on conversion.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawDuhem {
    pub rates_per_v: Vec<f64>,
    pub asymmetry: Vec<f64>,
    pub weights: Vec<f64>,
}

impl DuhemSuperposition {
    /// Builds the superposition, or says which value is out of range.
    pub fn new(
        rates_per_v: Vec<f64>,
        asymmetry: Vec<f64>,
        weights: Vec<f64>,
    ) -> Result<Self, ModelError> {
        if rates_per_v.is_empty() {
            return Err(ModelError::Empty { what: "duhem" });
        }
        if asymmetry.len() != rates_per_v.len() || weights.len() != rates_per_v.len() {
            return Err(ModelError::LengthMismatch {
                what: "duhem",
                thresholds: rates_per_v.len(),
                weights: weights.len().min(asymmetry.len()),
            });
        }
        for (j, ((&k, &a), &w)) in rates_per_v.iter().zip(&asymmetry).zip(&weights).enumerate() {
            if !(k.is_finite() && k > 0.0) {
                return Err(ModelError::DuhemValue {
                    key: format!("duhem.rates_per_v[{j}]"),
                    value: k,
                    condition: "a positive number",
                });
            }
            if !(a.is_finite() && a.abs() < 1.0) {
                return Err(ModelError::DuhemValue {
                    key: format!("duhem.asymmetry[{j}]"),
                    value: a,
                    condition: "within (-1, 1)",
                });
            }
            if !w.is_finite() {
                return Err(ModelError::NonFinite {
                    key: format!("duhem.weights[{j}]"),
                });
            }
        }
        Ok(DuhemSuperposition {
            rates_per_v,
            asymmetry,
            weights,
        })
    }

    pub fn rates_per_v(&self) -> &[f64] {
        &self.rates_per_v
    }
    pub fn asymmetry(&self) -> &[f64] {
        &self.asymmetry
    }
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }
    pub fn len(&self) -> usize {
        self.weights.len()
    }
    pub fn is_empty(&self) -> bool {
        self.weights.is_empty()
    }

    /// The largest slope `dy/du` operator `j` can have, `2/(1+ρ_j)`.
    pub fn slope_bound(&self, j: usize) -> f64 {
        2.0 / (1.0 + self.asymmetry[j])
    }

    /// `Σ_j max(−ω_j, 0)·2/(1+ρ_j)`: how much the negative weights can take off the slope of
    /// the output along a monotone move. The play part's smallest prefix sum must exceed it.
    pub fn negative_slope_bound(&self) -> f64 {
        (0..self.len())
            .map(|j| (-self.weights[j]).max(0.0) * self.slope_bound(j))
            .sum()
    }

    /// Advances every operator by the input move `du`, writing the states into `state`, and
    /// returns the weighted sum. No allocation.
    #[inline]
    pub fn step(&self, state: &mut [f64], du: f64) -> f64 {
        let mut p = 0.0;
        for (j, y) in state.iter_mut().enumerate() {
            *y = duhem_step(*y, du, self.rates_per_v[j], self.asymmetry[j]);
            p += self.weights[j] * *y;
        }
        p
    }

    /// The weighted sum of given states.
    pub fn output(&self, state: &[f64]) -> f64 {
        state.iter().zip(&self.weights).map(|(y, w)| y * w).sum()
    }

    /// The slope `d(output)/du` at `state` for a move in direction `s` (±1).
    pub fn slope_at(&self, state: &[f64], s: f64) -> f64 {
        state
            .iter()
            .enumerate()
            .map(|(j, &y)| {
                self.weights[j] * duhem_slope(y, s, self.rates_per_v[j], self.asymmetry[j])
            })
            .sum()
    }

    /// Output and slope `d(output)/du` after the move `du` from `state`, without changing it.
    #[inline]
    pub fn trial(&self, state: &[f64], du: f64) -> (f64, f64) {
        let s = if du >= 0.0 { 1.0 } else { -1.0 };
        let mut p = 0.0;
        let mut slope = 0.0;
        for (j, &y0) in state.iter().enumerate() {
            let (k, a, w) = (self.rates_per_v[j], self.asymmetry[j], self.weights[j]);
            let y = duhem_step(y0, du, k, a);
            p += w * y;
            slope += w * duhem_slope(y, s, k, a);
        }
        (p, slope)
    }
}

impl TryFrom<RawDuhem> for DuhemSuperposition {
    type Error = ModelError;
    fn try_from(raw: RawDuhem) -> Result<Self, ModelError> {
        DuhemSuperposition::new(raw.rates_per_v, raw.asymmetry, raw.weights)
    }
}

impl From<DuhemSuperposition> for RawDuhem {
    fn from(d: DuhemSuperposition) -> RawDuhem {
        RawDuhem {
            rates_per_v: d.rates_per_v,
            asymmetry: d.asymmetry,
            weights: d.weights,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fine explicit integration of the defining equation, the reference for the exact step.
    fn integrate(mut y: f64, du: f64, k: f64, a: f64) -> f64 {
        let steps = 200_000;
        let h = du / steps as f64;
        for _ in 0..steps {
            y += h - k * h.abs() * y - k * a * h * y.abs();
        }
        y
    }

    #[test]
    fn exact_step_matches_the_differential_equation_across_a_zero_crossing() {
        for &(y0, du, k, a) in &[
            (0.0, 30.0, 0.03, 0.0),
            (-20.0, 60.0, 0.02, 0.5),
            (15.0, -50.0, 0.05, -0.5),
            (5.0, 10.0, 0.01, 0.9),
        ] {
            let exact = duhem_step(y0, du, k, a);
            let fine = integrate(y0, du, k, a);
            assert!((exact - fine).abs() < 1e-3, "{y0} {du}: {exact} vs {fine}");
        }
    }

    #[test]
    fn the_step_is_rate_independent_and_its_slope_is_bounded() {
        let (k, a) = (0.04, -0.5);
        let mut coarse = -10.0;
        let mut fine = coarse;
        for &du in &[40.0, -25.0, 60.0, -90.0] {
            coarse = duhem_step(coarse, du, k, a);
            for _ in 0..37 {
                fine = duhem_step(fine, du / 37.0, k, a);
            }
            assert!((coarse - fine).abs() < 1e-9, "{coarse} vs {fine}");
            for s in [1.0, -1.0] {
                let slope = duhem_slope(coarse, s, k, a);
                assert!((0.0..=2.0 / (1.0 + a) + 1e-12).contains(&slope), "{slope}");
            }
        }
    }

    #[test]
    fn bad_values_name_their_key() {
        let e = DuhemSuperposition::new(vec![0.01, -1.0], vec![0.0, 0.0], vec![1.0, 1.0])
            .unwrap_err()
            .to_string();
        assert!(e.contains("duhem.rates_per_v[1]"), "{e}");
        let e = DuhemSuperposition::new(vec![0.01], vec![1.0], vec![1.0])
            .unwrap_err()
            .to_string();
        assert!(e.contains("duhem.asymmetry[0]"), "{e}");
    }
}
