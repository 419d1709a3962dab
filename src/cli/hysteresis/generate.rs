//! `teleop generate`: open-loop records of the simulated stage (the paper's sawtooth, a
//! held-out multisine, a replayed voltage column).

use std::path::Path;

use teleop_common::exit::{CliError, CliResult};
use teleop_common::stage_records::{
    identification_record, replay_voltage, validation_record, StageRecord,
};
use teleop_common::table::Table;

use super::super::io::{column, read_table, refuse_output_over_input, write_atomic};
use super::{positive_seconds, GenerateCmd};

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
                positive_seconds("--duration", a.duration, 10.0)?,
                a.seed,
            ),
            &a.output,
        ),
        GenerateCmd::Multisine(a) => (
            validation_record(
                &a.stage.params()?,
                positive_seconds("--duration", a.duration, 20.0)?,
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
