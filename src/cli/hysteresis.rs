//! `teleop generate`, `teleop identify` and `teleop hysteresis …`: records of the simulated
//! stage, identification of the modified PI model, prediction, inversion, and the evaluation
//! report that README/BENCHMARKS quote.

use std::path::{Path, PathBuf};

use clap::{Args, Subcommand, ValueEnum};
use serde_json::json;
use teleop_common::hysteresis::identify::MAX_MAGNITUDE;
use teleop_common::hysteresis::{
    fold_rows, identify, prefers_extended, start_level, validation_folds, ClassChoice, FitReport,
    Identified, IdentifyOptions, LinearModel, ModifiedPi, OffsetMode, Validation, MAX_OPERATORS,
    MAX_ROWS,
};
use teleop_common::plant::{HysteresisFamily, PiezoStageParams};
use teleop_common::stage_identification::{evaluate_on_stage, min_record_s};
use teleop_common::stage_records::{
    identification_record, replay_voltage, validation_record, StageRecord,
};
use teleop_common::table::{ColumnRef, Table};

use teleop_common::exit::{CliError, CliResult};
use teleop_link::node::load_config;

use super::io::{
    column, print_json, read_table, read_text, refuse_output_over_input, write_atomic,
};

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
    #[arg(long)]
    pub output: PathBuf,
    /// Duration of the record (s).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Seed of the sensor noise.
    #[arg(long, default_value_t = 1)]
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
    #[arg(long)]
    pub output: PathBuf,
    /// Voltage column (name, or 1-based index for files without a header).
    #[arg(long, default_value = "voltage")]
    pub input_col: ColumnRef,
    /// Time column (s).
    #[arg(long, default_value = "t")]
    pub time_col: ColumnRef,
    #[arg(long, default_value_t = 1)]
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
    #[arg(long)]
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
    #[arg(long)]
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
    /// Evaluates identification and feedforward on the simulated stage (the README figures).
    Report(ReportArgs),
}

#[derive(Debug, Args)]
pub struct PredictArgs {
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long)]
    pub input: PathBuf,
    #[arg(long)]
    pub output: PathBuf,
    /// Voltage column (name, or 1-based index).
    #[arg(long, default_value = "voltage")]
    pub input_col: ColumnRef,
    /// Measured displacement column to compare against, when the file has one.
    #[arg(long, default_value = "displacement")]
    pub measured_col: ColumnRef,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct InvertArgs {
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long)]
    pub input: PathBuf,
    #[arg(long)]
    pub output: PathBuf,
    /// Desired displacement column (name, or 1-based index).
    #[arg(long, default_value = "displacement")]
    pub input_col: ColumnRef,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Seed of the records' sensor noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Length of the identification record (s).
    #[arg(long, default_value_t = 10.0)]
    pub train_seconds: f64,
    /// Length of the held-out record (s).
    #[arg(long, default_value_t = 20.0)]
    pub test_seconds: f64,
    #[command(flatten)]
    pub stage: StageArgs,
    #[arg(long)]
    pub json: bool,
}

fn record_table(rec: &StageRecord) -> Table {
    Table {
        names: vec!["t".into(), "voltage".into(), "displacement".into()],
        columns: vec![
            rec.t_s.clone(),
            rec.voltage_v.clone(),
            rec.displacement_um.clone(),
        ],
        has_header: true,
    }
}

fn positive_seconds(flag: &str, s: Option<f64>, default: f64) -> CliResult<f64> {
    let s = s.unwrap_or(default);
    super::io::seconds(flag, s, 1e5)?;
    Ok(s)
}

pub fn generate(cmd: &GenerateCmd) -> CliResult {
    let (output, stage, input) = match cmd {
        GenerateCmd::Sawtooth(a) | GenerateCmd::Multisine(a) => (&a.output, &a.stage, None),
        GenerateCmd::Drive(a) => (&a.output, &a.stage, Some(a.input.as_path())),
    };
    let inputs: Vec<(&str, &Path)> = [("--input", input), ("--config", stage.config.as_deref())]
        .into_iter()
        .filter_map(|(f, p)| Some((f, p?)))
        .collect();
    refuse_output_over_input(("--output", output), &inputs)?;
    let (rec, output) = match cmd {
        GenerateCmd::Sawtooth(a) => (
            identification_record(
                &a.stage.params()?,
                positive_seconds("--seconds", a.seconds, 10.0)?,
                a.seed,
            ),
            &a.output,
        ),
        GenerateCmd::Multisine(a) => (
            validation_record(
                &a.stage.params()?,
                positive_seconds("--seconds", a.seconds, 20.0)?,
                a.seed,
            ),
            &a.output,
        ),
        GenerateCmd::Drive(a) => {
            let table = read_table(&a.input)?;
            let t = column(&table, &a.time_col, &a.input)?;
            let v = column(&table, &a.input_col, &a.input)?;
            if let Some(k) = t.windows(2).position(|w| w[1] <= w[0]) {
                return Err(CliError::bad_input(format!(
                    "{}: time column is not increasing at data row {}",
                    a.input.display(),
                    k + 2
                )));
            }
            // The stage is sampled at uniform instants (`replay_voltage`): a column that is
            // not would come back at other instants than it gave, its voltages interpolated.
            if let Some((k, dt)) = non_uniform_interval(t) {
                return Err(CliError::bad_input(format!(
                    "{}: the time column is not uniformly sampled (data row {} is {dt} s after the one before, the mean interval {} s); resample it first",
                    a.input.display(),
                    k + 1,
                    (t[t.len() - 1] - t[0]) / (t.len() - 1) as f64
                )));
            }
            // Every gap is integrated: as `generate sawtooth`, at most 100000 s.
            let span_s = t.last().copied().unwrap_or(0.0) - t.first().copied().unwrap_or(0.0);
            if span_s > 1e5 {
                return Err(CliError::bad_input(format!(
                    "{}: the time column spans {span_s} s; at most 100000 s",
                    a.input.display()
                )));
            }
            (replay_voltage(&a.stage.params()?, t, v, a.seed), &a.output)
        }
    };
    write_atomic(output, record_table(&rec).to_csv().as_bytes())?;
    eprintln!(
        "wrote {} samples ({:.1} s) to {}",
        rec.t_s.len(),
        rec.t_s.last().copied().unwrap_or(0.0),
        output.display()
    );
    Ok(())
}

/// The first interval of an increasing time column off its mean by more than 0.1 % (rounding
/// in a written file stays well inside), as (index of the later sample, interval).
fn non_uniform_interval(t: &[f64]) -> Option<(usize, f64)> {
    let n = t.len();
    if n < 3 {
        return None;
    }
    let mean = (t[n - 1] - t[0]) / (n - 1) as f64;
    t.windows(2)
        .map(|w| w[1] - w[0])
        .position(|dt| (dt - mean).abs() > 1e-3 * mean)
        .map(|k| (k + 1, t[k + 1] - t[k]))
}

fn fit_json(f: &FitReport) -> serde_json::Value {
    json!({
        "samples": f.samples, "rms": f.rms, "max": f.max, "range": f.range,
        "rms_pct": f.rms_pct, "max_pct": f.max_pct,
    })
}

fn fit_text(f: &FitReport, unit: &str) -> String {
    format!(
        "RMS {:.3} {unit} ({:.2} % of range), max {:.3} {unit} ({:.2} %)",
        f.rms, f.rms_pct, f.max, f.max_pct
    )
}

fn validation_json(v: &Validation) -> serde_json::Value {
    json!({
        "folds": v.folds, "samples": v.samples, "rms": v.rms, "max": v.max, "range": v.range,
        "rms_pct": v.rms_pct, "max_pct": v.max_pct, "fold_rms_pct": v.fold_rms_pct,
    })
}

/// Identifies from two columns, mapping the library's errors to bad-input errors on `path`.
pub fn identify_columns(
    v: &[f64],
    x: &[f64],
    opts: IdentifyOptions,
    path: &Path,
) -> CliResult<Identified> {
    // A spinner with the elapsed time on stderr while a large search runs (n + m = 1000 on a
    // 100 s record takes about 15 s); indicatif draws nothing off a terminal.
    let spinner = if opts.n_play + opts.n_dead_zone > 100 {
        let bar = indicatif::ProgressBar::new_spinner();
        bar.set_style(
            indicatif::ProgressStyle::with_template("{spinner} {msg}, {elapsed}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
        );
        bar.set_message(format!(
            "identifying n = {}, m = {} from {} samples",
            opts.n_play,
            opts.n_dead_zone,
            v.len()
        ));
        bar.enable_steady_tick(std::time::Duration::from_millis(200));
        Some(bar)
    } else {
        None
    };
    let id =
        identify(v, x, opts).map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())));
    if let Some(bar) = spinner {
        bar.finish_and_clear();
    }
    id
}

pub fn identify_cmd(a: &IdentifyArgs) -> CliResult {
    for (flag, v) in [("--n", a.n), ("--m", a.m)] {
        if !(1..=MAX_OPERATORS).contains(&v) {
            return Err(CliError::bad_input(format!(
                "{flag} {v}: must be within 1 … {MAX_OPERATORS} operators"
            )));
        }
    }
    refuse_output_over_input(("--output", &a.output), &[("--input", &a.input)])?;
    let table = read_table(&a.input)?;
    let v = column(&table, &a.input_col, &a.input)?;
    let x = column(&table, &a.output_col, &a.input)?;
    // One column as both would fit the identity exactly and say nothing.
    if table.index_of(&a.input_col).ok() == table.index_of(&a.output_col).ok() {
        return Err(CliError::bad_input(format!(
            "--input-col {} and --output-col {} are the same column of {}",
            a.input_col,
            a.output_col,
            a.input.display()
        )));
    }
    let opts = IdentifyOptions {
        n_play: a.n,
        n_dead_zone: a.m,
        folds: a.folds,
        class: a.class.into(),
        // A command of its own: every core (`RAYON_NUM_THREADS` to limit).
        parallel: true,
        ..IdentifyOptions::default()
    };
    let id = identify_columns(v, x, opts, &a.input)?;
    let lin = LinearModel::fit(v, x);
    let lin_fit = lin.map(|l| {
        let pred: Vec<f64> = v.iter().map(|&vv| l.predict(vv)).collect();
        FitReport::new(x, &pred, None)
    });
    let validation = id.validation.as_ref().map(validation_json);
    let choice = serde_json::to_value(&id.choice).unwrap_or_default();
    let alternative = id.alternative.as_ref().map(|alt| {
        json!({
            "choice": serde_json::to_value(&alt.choice).unwrap_or_default(),
            "validation": validation_json(&alt.validation),
        })
    });
    let meta = json!({
        "source": a.input.display().to_string(),
        "input_col": a.input_col.to_string(), "output_col": a.output_col.to_string(),
        "n": a.n, "m": a.m, "fit": fit_json(&id.fit), "validation": validation,
        "choice": choice, "start_level_v": id.start_level,
    });
    write_atomic(&a.output, id.model.to_json(Some(meta)).as_bytes())?;
    if a.json {
        print_json(&json!({
            "model": a.output.display().to_string(), "n": a.n, "m": a.m,
            "samples": id.fit.samples, "rms": id.fit.rms, "max": id.fit.max,
            "range": id.fit.range, "rms_pct": id.fit.rms_pct, "max_pct": id.fit.max_pct,
            "linear": lin_fit.as_ref().map(fit_json),
            "validation": validation, "choice": choice, "alternative": alternative,
            "start_level_v": id.start_level,
        }));
    } else {
        let class = match id.model.duhem() {
            Some(d) => format!("modified PI model with {} Duhem operators", d.len()),
            None => "modified PI model".to_string(),
        };
        outln!(
            "identified a {class} (n = {}, m = {}) from {} samples of {}",
            a.n,
            a.m,
            id.fit.samples,
            a.input.display()
        );
        outln!("  fit on the record:  {}", fit_text(&id.fit, "um"));
        match &id.validation {
            Some(val) => outln!(
                "  validation, {} held-out segments (offset removed): RMS {:.3} um ({:.2} % of range), max {:.3} um ({:.2} %)",
                val.folds, val.rms, val.rms_pct, val.max, val.max_pct
            ),
            // Said, not left out: the user asked for folds and should know none were held out.
            None if a.folds >= 2 => {
                let per_fold = fold_rows(a.n, a.m);
                // Not even a record the search keeps all its rows of would validate: the
                // design's rows are capped, a longer record would not help.
                if validation_folds(MAX_ROWS, a.n, a.m, a.folds) < 2 {
                    let max_folds = MAX_ROWS / per_fold;
                    let instead = if max_folds >= 2 {
                        format!("--folds {max_folds} or fewer would validate")
                    } else {
                        format!(
                            "n + m ≤ {} would validate on 2 folds",
                            MAX_ROWS / (2 * fold_rows(1, 0))
                        )
                    };
                    outln!(
                        "  no validation: {} folds of {per_fold} rows each (8 a weight) do not fit the search's {MAX_ROWS} rows, however long the record ({instead}); the search's default settings were used",
                        a.folds
                    )
                } else {
                    outln!(
                        "  no validation: the record is too short for {} folds of {per_fold} samples each; the search's default settings were used",
                        a.folds
                    )
                }
            }
            None => {}
        }
        outln!(
            "  {}: first step {}, penalties {:e} (play) and {:e} (dead-zone), {} refinement rounds",
            if id.validation.is_some() {
                "chosen by validation"
            } else {
                "the defaults"
            },
            id.choice.first_step,
            id.choice.lambda_play,
            id.choice.lambda_dead_zone,
            id.choice.refine_rounds
        );
        if let Some(alt) = &id.alternative {
            outln!(
                "  the other class ({:?}) validates at RMS {:.2} % of range",
                alt.choice.class,
                alt.validation.rms_pct
            );
        }
        if id.start_level != v[0] {
            outln!(
                "  the record starts mid-range: its state is rest at {:.3} V, then the first sample",
                id.start_level
            );
        }
        if let Some(l) = &lin_fit {
            outln!("  linear model, same: {}", fit_text(l, "um"));
        }
        outln!("  wrote {}", a.output.display());
    }
    Ok(())
}

/// A column of volts or micrometres, each a finite number within what identification takes
/// (±[`MAX_MAGNITUDE`]): predict and invert took 1e300 and wrote 1e302 V.
fn stage_values<'a>(table: &'a Table, col: &ColumnRef, path: &Path) -> CliResult<&'a [f64]> {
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

pub fn hysteresis(cmd: &HysteresisCmd) -> CliResult {
    match cmd {
        HysteresisCmd::Predict(a) => {
            let inputs = [("--model", a.model.as_path()), ("--input", &a.input)];
            refuse_output_over_input(("--output", &a.output), &inputs)?;
            let model = load_model(&a.model)?;
            let table = read_table(&a.input)?;
            let v = stage_values(&table, &a.input_col, &a.input)?;
            let measured = table.column(&a.measured_col).ok();
            // The state before the first sample: the one that predicts the measured samples up
            // to where the input has covered its range best (the offset between recordings
            // removed), or without a measurement the stage at rest at the bottom of its range.
            let level = start_level(&model, v, measured, OffsetMode::Remove);
            let pred = model.predict(v, &mut model.rest_state(level));
            let fit = measured.map(|x| FitReport::new(x, &pred, None));
            let out = table.clone().with_column("predicted", pred);
            write_atomic(&a.output, out.to_csv().as_bytes())?;
            if a.json {
                let mut j = json!({"samples": v.len(), "output": a.output.display().to_string(),
                    "start_level_v": level});
                if let Some(f) = &fit {
                    j = json!({"samples": f.samples, "rms": f.rms, "max": f.max, "range": f.range,
                        "rms_pct": f.rms_pct, "max_pct": f.max_pct,
                        "output": a.output.display().to_string(), "start_level_v": level});
                }
                print_json(&j);
            } else {
                outln!("predicted {} samples into {}", v.len(), a.output.display());
                if let Some(f) = &fit {
                    outln!("  against column {}: {}", a.measured_col, fit_text(f, "um"));
                }
            }
            Ok(())
        }
        HysteresisCmd::Invert(a) => {
            let inputs = [("--model", a.model.as_path()), ("--input", &a.input)];
            refuse_output_over_input(("--output", &a.output), &inputs)?;
            let model = load_model(&a.model)?;
            let table = read_table(&a.input)?;
            let x = stage_values(&table, &a.input_col, &a.input)?;
            let inverse = model.inverse();
            // The stage is taken at rest at the bottom of the model's input range, the
            // demagnetised state the identification record starts from.
            let rest = model.rest_state(model.input_offset());
            let mut state = vec![0.0; inverse.n_play()];
            inverse.state_from_forward(&rest, &mut state);
            let volts = inverse.invert(x, &mut state);
            if table.names.iter().any(|n| n == "voltage") {
                eprintln!(
                    "note: {} already has a voltage column; the output replaces it",
                    a.input.display()
                );
            }
            let (lo, hi) = volts
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
                    (l.min(v), h.max(v))
                });
            let out = table.clone().with_column("voltage", volts);
            write_atomic(&a.output, out.to_csv().as_bytes())?;
            if a.json {
                print_json(
                    &json!({"samples": x.len(), "voltage_min": lo, "voltage_max": hi,
                    "output": a.output.display().to_string()}),
                );
            } else {
                outln!(
                    "inverted {} samples into {} (voltage {:.2} … {:.2} V)",
                    x.len(),
                    a.output.display(),
                    lo,
                    hi
                );
            }
            Ok(())
        }
        HysteresisCmd::Report(a) => report(a),
    }
}

/// The evaluation of identification and feedforward on the simulated stage, each figure next
/// to the same figure for a linear (no-hysteresis) model fitted to the same record, for the
/// modified PI model and for the extended class, and which of the two validation selects.
pub fn report(a: &ReportArgs) -> CliResult {
    let params = a.stage.params()?;
    let train_s = positive_seconds("--train-seconds", Some(a.train_seconds), 10.0)?;
    let test_s = positive_seconds("--test-seconds", Some(a.test_seconds), 20.0)?;
    let o = IdentifyOptions::default();
    let min_s = min_record_s(o.n_play, o.n_dead_zone);
    if train_s < min_s {
        return Err(CliError::bad_input(format!(
            "--train-seconds {train_s}: at least {min_s} s (4 samples a weight of the {} operators)",
            o.n_play + o.n_dead_zone
        )));
    }
    let t0 = std::time::Instant::now();
    let evaluate = |class| {
        let opts = IdentifyOptions {
            class,
            ..IdentifyOptions::default()
        };
        evaluate_on_stage(&params, a.seed, train_s, test_s, opts)
            .map_err(|e| CliError::failure(format!("identification: {e}")))
    };
    let ev = evaluate(ClassChoice::Pi)?;
    let ext = evaluate(ClassChoice::Extended)?;
    let elapsed_s = t0.elapsed().as_secs_f64();
    let selected_extended = match (&ev.validation, &ext.validation) {
        (Some(pi), Some(e)) => prefers_extended(pi, e),
        _ => false,
    };
    if a.json {
        let mut j = serde_json::to_value(&ev).unwrap_or_default();
        j["family"] = json!(format!("{:?}", a.stage.family));
        j["seed"] = json!(a.seed);
        j["extended"] = serde_json::to_value(&ext).unwrap_or_default();
        j["selected"] = json!(if selected_extended { "pi-duhem" } else { "pi" });
        print_json(&j);
        return Ok(());
    }
    outln!(
        "simulated stage ({:?} hysteresis), travel {:.1} um: identified on {:.0} s of the 0.5 Hz sawtooth, tested on a {:.0} s held-out multisine ({:.2} s)",
        a.stage.family, ev.travel_um, train_s, test_s, elapsed_s
    );
    outln!("  % of travel                           modified PI          with Duhem operators   linear");
    let row = |name: &str, pi: &FitReport, ex: &FitReport, lin: &FitReport| {
        outln!(
            "  {name:<36} RMS {:5.2}  max {:5.2}   RMS {:5.2}  max {:5.2}    RMS {:5.2}  max {:5.2}",
            pi.rms_pct, pi.max_pct, ex.rms_pct, ex.max_pct, lin.rms_pct, lin.max_pct
        )
    };
    row(
        "fit on the training record",
        &ev.training_fit,
        &ext.training_fit,
        &ev.open_loop_linear,
    );
    if let (Some(vp), Some(ve)) = (&ev.validation, &ext.validation) {
        outln!(
            "  {:<36} RMS {:5.2}  max {:5.2}   RMS {:5.2}  max {:5.2}    (% of the record's range)",
            format!("validation, {} held-out segments", vp.folds),
            vp.rms_pct,
            vp.max_pct,
            ve.rms_pct,
            ve.max_pct
        );
    }
    row(
        "model on the held-out record",
        &ev.held_out_pi,
        &ext.held_out_pi,
        &ev.held_out_linear,
    );
    row(
        "feedforward on the held-out record",
        &ev.feedforward_pi,
        &ext.feedforward_pi,
        &ev.feedforward_linear,
    );
    outln!(
        "  selected by validation: {}",
        if selected_extended {
            "with Duhem operators"
        } else {
            "modified PI"
        }
    );
    outln!(
        "  open-loop hysteresis (max |x - best linear fit|): {:.2} % of travel",
        ev.open_loop_linear.max_pct
    );
    outln!(
        "  feedforward max error, linear / model: {:.1}x (modified PI), {:.1}x (with Duhem operators)",
        ev.feedforward_max_ratio, ext.feedforward_max_ratio
    );
    Ok(())
}
