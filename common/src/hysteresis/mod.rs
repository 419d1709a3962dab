//! Modified Prandtl–Ishlinskii hysteresis (paper §3): the model (13), its exact analytical
//! inverse (14)–(21) for feedforward compensation, and constrained identification.
//!
//! Map: [`operators`] holds the play and dead-zone operators and their superpositions;
//! [`model`] the offset-carrying forward and inverse models, their streaming state and the
//! JSON model file; [`identify`] the least-squares fit with invertibility constraints;
//! [`evaluation`] the held-out figures on a real record (the simulated stage's are in
//! `stage_identification`, outside this module: hysteresis knows no plant).

pub mod evaluation;
pub mod identify;
pub mod model;
pub mod operators;

pub use identify::{identify, FitReport, IdentifyError, IdentifyOptions, LinearModel};
pub use model::{InverseModel, ModifiedPi, Units, MODEL_FORMAT};
pub use operators::{dead_zone, play, DeadZoneSuperposition, PlaySuperposition};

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
    #[error("{key} = {value} is not finite")]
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
}
