//! Modified Prandtl–Ishlinskii hysteresis (paper §3): the model (13), its exact analytical
//! inverse (14)–(21) for feedforward compensation, and constrained identification validated
//! on held-out segments of the record.
//!
//! Map: [`operators`] holds the play and dead-zone operators and their superpositions;
//! [`duhem`] the Bouc–Wen-type operators of the extended class; [`model`] the offset-carrying
//! forward and inverse models, their streaming state and the JSON model file; [`identify`] the
//! fit with invertibility constraints, its cross-validation and the choice of regularisation,
//! refinement and class; [`design`] the normal equations it is built on; [`evaluation`] the
//! held-out figures on a real record (the simulated stage's are in `stage_identification`,
//! outside this module: hysteresis knows no plant).

mod design;
pub mod duhem;
pub mod evaluation;
pub mod identify;
pub mod model;
pub mod operators;

pub use duhem::DuhemSuperposition;
pub use identify::{
    fold_rows, identify, prefers_extended, start_level, validation_folds, Alternative, Choice,
    ClassChoice, FitReport, Identified, IdentifyError, IdentifyOptions, LinearModel, ModelClass,
    OffsetMode, Validation, MAX_OPERATORS, MAX_ROWS,
};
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
