//! The elementary operators of the modified Prandtl–Ishlinskii model: play (backlash, eqs 7–11)
//! and one-sided dead-zone (eq 12), their weighted superpositions, and Kuhnen's analytical
//! inverses of those superpositions (eqs 16–21).

use serde::{Deserialize, Serialize};

use super::error::ModelError;

/// One play (backlash) operator step, eq (7): `y = max(x − r, min(x + r, y_prev))`.
/// Applied to the first sample with `y_prev = y0` it is also the initial condition (8).
#[inline(always)]
pub fn play(x: f64, r: f64, y_prev: f64) -> f64 {
    (x - r).max((x + r).min(y_prev))
}

/// [`play`] for finite values, with the comparisons written out: the same result, in one
/// instruction each instead of the NaN-aware `f64::max`/`min` sequences (for the streaming
/// steps of the feedforward, whose states are finite).
#[inline(always)]
pub fn play_finite(x: f64, r: f64, y_prev: f64) -> f64 {
    let (lo, hi) = (x - r, x + r);
    let c = if hi < y_prev { hi } else { y_prev };
    if lo > c {
        lo
    } else {
        c
    }
}

/// One-sided dead-zone, eq (12): `max(y − d, 0)` for `d > 0`, the identity for `d = 0`.
#[inline(always)]
pub fn dead_zone(y: f64, d: f64) -> f64 {
    if d == 0.0 {
        y
    } else {
        (y - d).max(0.0)
    }
}

/// Weighted superposition of play operators, eqs (10)–(11): `p = Σ w_i H_{r_i}[x]`.
///
/// Invariants (checked by [`PlaySuperposition::new`]): `0 = r_0 < r_1 < …`, finite values,
/// and every prefix sum `Σ_{j≤i} w_j > 0`, which is what makes Kuhnen's inverse exist.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawWeighted", into = "RawWeighted")]
pub struct PlaySuperposition {
    thresholds: Vec<f64>,
    weights: Vec<f64>,
}

/// Weighted superposition of one-sided dead-zones (the saturation operator of §3.2):
/// `z = Σ w_j S_{d_j}[y]`, with the same invariants as [`PlaySuperposition`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawWeighted", into = "RawWeighted")]
pub struct DeadZoneSuperposition {
    thresholds: Vec<f64>,
    weights: Vec<f64>,
}

/// Serialized form of both superpositions; validation happens on conversion.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawWeighted {
    pub thresholds: Vec<f64>,
    pub weights: Vec<f64>,
}

/// Checks the invertibility conditions shared by both operator families.
fn validate(what: &'static str, thresholds: &[f64], weights: &[f64]) -> Result<(), ModelError> {
    if thresholds.is_empty() {
        return Err(ModelError::Empty { what });
    }
    if thresholds.len() != weights.len() {
        return Err(ModelError::LengthMismatch {
            what,
            thresholds: thresholds.len(),
            weights: weights.len(),
        });
    }
    for (i, (&r, &w)) in thresholds.iter().zip(weights).enumerate() {
        if !r.is_finite() {
            return Err(ModelError::NonFinite {
                key: format!("{what}.thresholds[{i}]"),
            });
        }
        if !w.is_finite() {
            return Err(ModelError::NonFinite {
                key: format!("{what}.weights[{i}]"),
            });
        }
    }
    if thresholds[0] != 0.0 {
        return Err(ModelError::FirstThresholdNotZero {
            what,
            value: thresholds[0],
        });
    }
    for i in 1..thresholds.len() {
        if thresholds[i] <= thresholds[i - 1] {
            return Err(ModelError::NotIncreasing {
                what,
                index: i,
                value: thresholds[i],
                previous: thresholds[i - 1],
            });
        }
    }
    let mut sum = 0.0;
    for (i, &w) in weights.iter().enumerate() {
        sum += w;
        if sum <= 0.0 {
            return Err(ModelError::PrefixSumNotPositive {
                what,
                index: i,
                sum,
            });
        }
    }
    Ok(())
}

/// Kuhnen's weight and threshold transform, shared by both families (eqs 16–20):
/// `w'_0 = 1/w_0`, `w'_i = −w_i / (c_i c_{i−1})`, `t'_i = Σ_{j≤i} w_j (t_i − t_j)`,
/// with `c_i` the prefix sums of the weights.
fn kuhnen_inverse(thresholds: &[f64], weights: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let n = weights.len();
    let mut inv_w = Vec::with_capacity(n);
    let mut inv_t = Vec::with_capacity(n);
    let mut prefix_prev = 0.0;
    for i in 0..n {
        let prefix = prefix_prev + weights[i];
        inv_w.push(if i == 0 {
            1.0 / weights[0]
        } else {
            -weights[i] / (prefix * prefix_prev)
        });
        let t: f64 = (0..=i)
            .map(|j| weights[j] * (thresholds[i] - thresholds[j]))
            .sum();
        inv_t.push(t);
        prefix_prev = prefix;
    }
    // The transformed thresholds are increasing by construction; t'_0 is exactly 0.
    inv_t[0] = 0.0;
    (inv_t, inv_w)
}

macro_rules! common_api {
    ($ty:ident, $what:literal) => {
        impl $ty {
            /// Builds the superposition, or says which invertibility condition fails.
            pub fn new(thresholds: Vec<f64>, weights: Vec<f64>) -> Result<Self, ModelError> {
                validate($what, &thresholds, &weights)?;
                Ok(Self {
                    thresholds,
                    weights,
                })
            }
            pub fn thresholds(&self) -> &[f64] {
                &self.thresholds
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
            /// The analytical inverse, itself a superposition of the same family.
            pub fn inverse(&self) -> Self {
                let (t, w) = kuhnen_inverse(&self.thresholds, &self.weights);
                // Prefix sums of the inverse are 1/c_i > 0, thresholds stay increasing: the
                // conditions hold by construction, so no validation error can arise here.
                Self {
                    thresholds: t,
                    weights: w,
                }
            }
        }
        impl TryFrom<RawWeighted> for $ty {
            type Error = ModelError;
            fn try_from(raw: RawWeighted) -> Result<Self, ModelError> {
                Self::new(raw.thresholds, raw.weights)
            }
        }
        impl From<$ty> for RawWeighted {
            fn from(v: $ty) -> RawWeighted {
                RawWeighted {
                    thresholds: v.thresholds,
                    weights: v.weights,
                }
            }
        }
    };
}

common_api!(PlaySuperposition, "play");
common_api!(DeadZoneSuperposition, "dead_zone");

impl PlaySuperposition {
    /// Advances every play operator by one input sample, writing the new states into `state`,
    /// and returns the weighted sum. No allocation.
    #[inline]
    pub fn step(&self, state: &mut [f64], x: f64) -> f64 {
        debug_assert_eq!(state.len(), self.weights.len());
        let mut p = 0.0;
        for ((y, &r), &w) in state.iter_mut().zip(&self.thresholds).zip(&self.weights) {
            *y = play(x, r, *y);
            p += w * *y;
        }
        p
    }

    /// The weighted sum of given states, without advancing them.
    pub fn output(&self, state: &[f64]) -> f64 {
        state.iter().zip(&self.weights).map(|(y, w)| y * w).sum()
    }

    /// Eq (21): the states of the inverse superposition that correspond to the states `state`
    /// of this one, `y'_i = (Σ_{j≤i} w_j) y_i + Σ_{j>i} w_j y_j`. Applied with the inverse's
    /// weights to the inverse's states it maps back (the formula is its own inverse in that sense).
    pub fn inverse_state(&self, state: &[f64], out: &mut [f64]) {
        let n = self.weights.len();
        debug_assert!(state.len() == n && out.len() == n);
        // Forward pass stores the prefix sums, backward pass adds the suffix terms.
        let mut prefix = 0.0;
        for (o, &w) in out.iter_mut().zip(&self.weights) {
            prefix += w;
            *o = prefix;
        }
        let mut suffix = 0.0; // Σ_{j>i} w_j y_j
        for i in (0..n).rev() {
            out[i] = out[i] * state[i] + suffix;
            suffix += self.weights[i] * state[i];
        }
    }

    /// The state "at rest" at input `x` (every operator centred on it, as after a decaying
    /// oscillation around `x`); `rest_state(0.0)` is the paper's usual `y0 = 0`.
    pub fn rest_state(&self, x: f64) -> Vec<f64> {
        vec![x; self.weights.len()]
    }
}

impl DeadZoneSuperposition {
    /// The memory-free saturation output for play output `y`.
    #[inline]
    pub fn eval(&self, y: f64) -> f64 {
        let mut z = 0.0;
        for (&d, &w) in self.thresholds.iter().zip(&self.weights) {
            z += w * dead_zone(y, d);
        }
        z
    }
}
