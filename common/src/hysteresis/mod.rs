//! Modified Prandtl–Ishlinskii hysteresis (paper §3): the model (13), its exact analytical
//! inverse (14)–(21) for feedforward compensation, and constrained identification validated
//! on held-out segments of the record.
//!
//! Map, lowest first (a file imports only files before it): [`error`] why a model cannot be
//! built; [`operators`] the play and dead-zone operators and their superpositions; [`duhem`] the
//! Bouc–Wen-type operators of the extended class; [`model`] the offset-carrying forward and
//! inverse models, their streaming state and the JSON model file; [`figures`] a fit's error
//! figures and the linear baseline; [`validation`] the folds and the held-out score;
//! [`normal`] the least-squares problem every stage solves; [`dead_zone_fit`], [`design`] and
//! [`play_fit`] the normal equations identification is built on (the dead-zone stage, the
//! record's Grams, the play stage); [`search`] the candidates, the refinement and the
//! cross-validated choice of a class's setting; [`start`] the state before a record's first
//! sample; [`identify`] the fit with invertibility constraints and the choice of class;
//! [`evaluation`] the held-out figures on a real record (the simulated stage's are in
//! `stage_identification`, outside this module: hysteresis knows no plant).

mod dead_zone_fit;
mod design;
pub mod duhem;
mod error;
pub mod evaluation;
mod figures;
pub mod identify;
pub mod model;
mod normal;
pub mod operators;
mod play_fit;
mod search;
mod start;
mod validation;

pub use duhem::DuhemSuperposition;
pub use error::ModelError;
pub use figures::{FitReport, LinearModel};
pub use identify::{
    identify, prefers_extended, Alternative, Choice, ClassChoice, Identified, IdentifyError,
    IdentifyOptions, ModelClass, MAX_OPERATORS,
};
pub use model::{InverseModel, ModifiedPi, Units, MODEL_FORMAT};
pub use operators::{dead_zone, play, DeadZoneSuperposition, PlaySuperposition};
pub use start::{start_level, OffsetMode};
pub use validation::{fold_rows, validation_folds, Validation, MAX_ROWS};
