//! `teleop identify`: the modified PI model (or the extended class) identified from a
//! voltage/displacement record, chosen by cross-validation, with its fit and validation.

use std::path::Path;

use serde_json::json;
use teleop_common::exit::{CliError, CliResult};
use teleop_common::hysteresis::{
    fold_rows, identify, validation_folds, FitReport, Identified, IdentifyOptions, LinearModel,
    Validation, MAX_OPERATORS, MAX_ROWS,
};

use super::super::io::{column, print_json, read_table, refuse_output_over_input, write_atomic};
use super::IdentifyArgs;

fn fit_json(f: &FitReport) -> serde_json::Value {
    json!({
        "samples": f.samples, "rms": f.rms, "max": f.max, "range": f.range,
        "rms_pct": f.rms_pct, "max_pct": f.max_pct,
    })
}

pub(super) fn fit_text(f: &FitReport, unit: &str) -> String {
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
