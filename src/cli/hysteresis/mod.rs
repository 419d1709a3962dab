//! `teleop generate`, `teleop identify` and `teleop hysteresis …`: their flags and what they
//! share; records of the simulated stage in [`generate`], identification of the modified PI
//! model in [`identify`], prediction, inversion and the evaluation report in [`model`].

mod generate;
mod identify;
mod model;

pub use generate::generate;
pub use identify::identify_cmd;
pub use model::hysteresis;

use std::path::{Path, PathBuf};

use clap::{Args, Subcommand, ValueEnum};
use teleop_common::hysteresis::identify::MAX_MAGNITUDE;
use teleop_common::hysteresis::{ClassChoice, ModifiedPi};
use teleop_common::plant::{HysteresisFamily, PiezoStageParams};
use teleop_common::table::{ColumnRef, Table};

use teleop_common::exit::{CliError, CliResult};
use teleop_link::node::load_config;

use super::io::{column, read_text};

#[derive(Debug, Subcommand)]
pub enum GenerateCmd {
    /// The paper's identification record: 100 V peak-to-peak sawtooth at 0.5 Hz on the
    /// simulated stage, from rest. Columns t (s), voltage (V), displacement (µm), 1 kHz.
    Sawtooth(GenerateArgs),
    /// A held-out record: decaying two-tone input with minor loops, from rest.
    Multisine(GenerateArgs),
    /// Replays a voltage column on the simulated stage (e.g. the output of `hysteresis invert`),
    /// recorded at the same instants: the time column must be uniformly sampled.
    Drive(DriveArgs),
}

#[derive(Debug, Args)]
pub struct GenerateArgs {
    /// Output CSV file (written whole or not at all).
    #[arg(long, value_name = "FILE")]
    pub output: PathBuf,
    /// Duration of the record (s).
    #[arg(long, alias = "seconds")]
    pub duration: Option<f64>,
    /// Seed of the sensor noise.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub seed: u64,
    #[command(flatten)]
    pub stage: StageArgs,
}

#[derive(Debug, Args)]
pub struct DriveArgs {
    /// Input table with a time column (uniformly sampled) and a voltage column.
    #[arg(long)]
    pub input: PathBuf,
    /// Output CSV file: t, voltage, displacement.
    #[arg(long, value_name = "FILE")]
    pub output: PathBuf,
    /// Voltage column (name, or 1-based index for files without a header).
    #[arg(long, default_value = "voltage")]
    pub input_col: ColumnRef,
    /// Time column (s).
    #[arg(long, default_value = "t")]
    pub time_col: ColumnRef,
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub seed: u64,
    #[command(flatten)]
    pub stage: StageArgs,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Family {
    Preisach,
    BoucWen,
}

#[derive(Debug, Args)]
pub struct StageArgs {
    /// Family of the simulated stage's true hysteresis (never the PI model being identified).
    #[arg(long, value_enum, default_value_t = Family::Preisach)]
    pub family: Family,
    /// Configuration file whose [slave.stage] table sets the stage parameters.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

impl StageArgs {
    pub fn params(&self) -> CliResult<PiezoStageParams> {
        let mut p = match &self.config {
            Some(path) => load_config(Some(path))?.slave.stage,
            None => PiezoStageParams::default(),
        };
        p.hysteresis = match self.family {
            Family::Preisach => HysteresisFamily::Preisach,
            Family::BoucWen => HysteresisFamily::BoucWen,
        };
        p.validate()
            .map_err(|e| CliError::bad_input(format!("stage parameters: {e}")))?;
        Ok(p)
    }
}

#[derive(Debug, Args)]
pub struct IdentifyArgs {
    /// Input record: CSV with a header, or whitespace-separated numbers without one.
    #[arg(long)]
    pub input: PathBuf,
    /// Model file to write (JSON).
    #[arg(long, value_name = "FILE")]
    pub output: PathBuf,
    /// Number of play operators (1 … 500).
    #[arg(long, default_value_t = 25)]
    pub n: usize,
    /// Number of dead-zone operators (1 … 500).
    #[arg(long, default_value_t = 15)]
    pub m: usize,
    /// Drive voltage column (name, or 1-based index).
    #[arg(long, default_value = "voltage")]
    pub input_col: ColumnRef,
    /// Measured displacement column (name, or 1-based index).
    #[arg(long, default_value = "displacement")]
    pub output_col: ColumnRef,
    /// Model class: the modified PI model, with Duhem operators, or the one cross-validation
    /// prefers.
    #[arg(long, value_enum, default_value_t = Class::Auto)]
    pub class: Class,
    /// Contiguous segments of the k-fold cross-validation (below 2: no validation).
    #[arg(long, default_value_t = 5)]
    pub folds: usize,
    /// Print one JSON object with the figures instead of text.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Class {
    Pi,
    Extended,
    Auto,
}

impl From<Class> for ClassChoice {
    fn from(c: Class) -> ClassChoice {
        match c {
            Class::Pi => ClassChoice::Pi,
            Class::Extended => ClassChoice::Extended,
            Class::Auto => ClassChoice::Auto,
        }
    }
}

#[derive(Debug, Subcommand)]
pub enum HysteresisCmd {
    /// Predicts the displacement for a voltage column; writes the input's columns plus `predicted`.
    Predict(PredictArgs),
    /// Inverts the model: desired displacement in, the input's columns plus `voltage` out.
    Invert(InvertArgs),
    /// Evaluates identification and feedforward on the simulated stage (the figures of docs/hysteresis.md).
    Report(ReportArgs),
}

#[derive(Debug, Args)]
pub struct PredictArgs {
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long)]
    pub input: PathBuf,
    #[arg(long, value_name = "FILE")]
    pub output: PathBuf,
    /// Voltage column (name, or 1-based index).
    #[arg(long, default_value = "voltage")]
    pub input_col: ColumnRef,
    /// Measured displacement column to compare against, when the file has one.
    #[arg(long, default_value = "displacement")]
    pub measured_col: ColumnRef,
    /// Print the result as one JSON object on stdout (progress, if any, goes to stderr).
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct InvertArgs {
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long)]
    pub input: PathBuf,
    #[arg(long, value_name = "FILE")]
    pub output: PathBuf,
    /// Desired displacement column (name, or 1-based index).
    #[arg(long, default_value = "displacement")]
    pub input_col: ColumnRef,
    /// Print the result as one JSON object on stdout (progress, if any, goes to stderr).
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Seed of the records' sensor noise.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub seed: u64,
    /// Duration of the identification record (s).
    #[arg(long, default_value_t = 10.0, alias = "train-seconds")]
    pub train_duration: f64,
    /// Duration of the held-out record (s).
    #[arg(long, default_value_t = 20.0, alias = "test-seconds")]
    pub test_duration: f64,
    #[command(flatten)]
    pub stage: StageArgs,
    /// Print the result as one JSON object on stdout (progress, if any, goes to stderr).
    #[arg(long)]
    pub json: bool,
}

pub(super) fn positive_seconds(flag: &str, s: Option<f64>, default: f64) -> CliResult<f64> {
    let s = s.unwrap_or(default);
    super::io::seconds(flag, s, 1e5)?;
    Ok(s)
}

/// A column of volts or micrometres, each a finite number within what identification takes
/// (±[`MAX_MAGNITUDE`]): predict and invert took 1e300 and wrote 1e302 V.
pub(super) fn stage_values<'a>(
    table: &'a Table,
    col: &ColumnRef,
    path: &Path,
) -> CliResult<&'a [f64]> {
    let v = column(table, col, path)?;
    match v.iter().position(|x| !x.is_finite() || x.abs() > MAX_MAGNITUDE) {
        None => Ok(v),
        Some(i) => Err(CliError::bad_input(format!(
            "{}: column {col}, data row {}: {:e} is not a finite number within ±{MAX_MAGNITUDE:e} (volts or µm)",
            path.display(),
            i + 1,
            v[i]
        ))),
    }
}

/// Loads and validates a model file; errors name the file and the failing key or line.
pub fn load_model(path: &Path) -> CliResult<ModifiedPi> {
    let text = read_text(path)?;
    ModifiedPi::from_json(&text)
        .map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())))
}

/// [`load_model`] for a model that drives a stage: volts to micrometres.
pub fn load_stage_model(path: &Path) -> CliResult<ModifiedPi> {
    let text = read_text(path)?;
    ModifiedPi::stage_model_from_json(&text)
        .map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())))
}
