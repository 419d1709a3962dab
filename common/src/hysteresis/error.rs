//! Why a hysteresis model cannot be built, one error for the operators, the Duhem operators
//! and the model that hold them.

/// Why a hysteresis model cannot be built: each variant names the condition that fails.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    #[error("{what}: no operators")]
    Empty { what: &'static str },
    #[error("{what}: {thresholds} thresholds but {weights} weights")]
    LengthMismatch {
        what: &'static str,
        thresholds: usize,
        weights: usize,
    },
    #[error("{key} is not a finite number")]
    NonFinite { key: String },
    #[error("{what}.thresholds[0] is {value}, must be 0 (the first operator is the identity)")]
    FirstThresholdNotZero { what: &'static str, value: f64 },
    #[error("{what}.thresholds[{index}] = {value} is not greater than the previous one ({previous}): thresholds must be strictly increasing")]
    NotIncreasing {
        what: &'static str,
        index: usize,
        value: f64,
        previous: f64,
    },
    #[error("{what}.weights: prefix sum of weights 0..={index} is {sum} ≤ 0, so the model has no inverse")]
    PrefixSumNotPositive {
        what: &'static str,
        index: usize,
        sum: f64,
    },
    #[error("{key} = {value:e}: must be a finite number within ±1e9 (volts or µm)")]
    BadOffset { key: &'static str, value: f64 },
    #[error("inverse.{key} in the file does not match the inverse of the forward model (file {file}, computed {computed})")]
    InverseMismatch {
        key: String,
        file: f64,
        computed: f64,
    },
    #[error("format is {found:?}, expected {expected:?}")]
    Format {
        found: String,
        expected: &'static str,
    },
    #[error("state has {found} entries, the model has {expected} play operators")]
    StateLength { found: usize, expected: usize },
    #[error("{key} = {value} must be {condition}")]
    DuhemValue {
        key: String,
        value: f64,
        condition: &'static str,
    },
    #[error("duhem.weights: the negative Duhem weights can take {negative} off the slope, not less than the smallest prefix sum of the play weights ({min_prefix}), so the model has no inverse")]
    NotMonotone { min_prefix: f64, negative: f64 },
}
