//! `teleop hysteresis predict / invert / report`: an identified model's output for a voltage,
//! the voltage for a desired displacement, and the evaluation of identification and feedforward
//! on the simulated stage that docs/hysteresis.md quotes.

use serde_json::json;
use teleop_common::exit::{CliError, CliResult};
use teleop_common::hysteresis::{
    prefers_extended, start_level, ClassChoice, FitReport, IdentifyOptions, OffsetMode,
};
use teleop_common::stage_identification::{evaluate_on_stage, min_record_s};

use super::super::io::{print_json, read_table, refuse_output_over_input, write_atomic};
use super::identify::fit_text;
use super::{load_model, positive_seconds, stage_values, HysteresisCmd, ReportArgs};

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
    let train_s = positive_seconds("--train-duration", Some(a.train_duration), 10.0)?;
    let test_s = positive_seconds("--test-duration", Some(a.test_duration), 20.0)?;
    let o = IdentifyOptions::default();
    let min_s = min_record_s(o.n_play, o.n_dead_zone);
    if train_s < min_s {
        return Err(CliError::bad_input(format!(
            "--train-duration {train_s}: at least {min_s} s (4 samples a weight of the {} operators)",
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
