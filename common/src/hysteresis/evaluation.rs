//! Honest evaluations of identification and feedforward: on the simulated stage (training on
//! the paper's sawtooth, testing on a held-out record with minor loops), each figure next to
//! the same figure for a linear model; and on a real record split in halves.

use serde::Serialize;

use super::identify::{identify, span, FitReport, IdentifyError, IdentifyOptions, LinearModel};
use super::model::ModifiedPi;
use crate::plant::PiezoStageParams;
use crate::records::{identification_record, replay_voltage, validation_record, StageRecord};

/// Figures of one evaluation on the simulated stage, all in % of the training record's travel.
#[derive(Debug, Clone, Serialize)]
pub struct StageEvaluation {
    pub travel_um: f64,
    pub training_fit: FitReport,
    /// Linear model on its own training record: `max` is the open-loop hysteresis figure
    /// (max |x − best linear fit|).
    pub open_loop_linear: FitReport,
    pub held_out_pi: FitReport,
    pub held_out_linear: FitReport,
    pub feedforward_pi: FitReport,
    pub feedforward_linear: FitReport,
    /// `feedforward_linear.max / feedforward_pi.max`.
    pub feedforward_max_ratio: f64,
    #[serde(skip)]
    pub model: ModifiedPi,
}

/// Identifies on `train_s` seconds of the sawtooth record and tests on `test_s` seconds of the
/// held-out record, both from the simulated stage with noise seeds derived from `seed`.
pub fn evaluate_on_stage(
    params: &PiezoStageParams,
    seed: u64,
    train_s: f64,
    test_s: f64,
    opts: IdentifyOptions,
) -> Result<StageEvaluation, IdentifyError> {
    let train = identification_record(params, train_s, seed);
    let test = validation_record(params, test_s, seed.wrapping_add(1));
    let id = identify(&train.voltage_v, &train.displacement_um, opts)?;
    let travel = span(&train.displacement_um);
    let lin = LinearModel::fit(&train.voltage_v, &train.displacement_um)
        .ok_or(IdentifyError::Constant { what: "input" })?;
    let lin_on =
        |rec: &StageRecord| -> Vec<f64> { rec.voltage_v.iter().map(|&v| lin.predict(v)).collect() };
    let model = id.model;
    let pct =
        |measured: &[f64], predicted: &[f64]| FitReport::new(measured, predicted, Some(travel));

    let open_loop_linear = pct(&train.displacement_um, &lin_on(&train));
    let held_out_pi = pct(
        &test.displacement_um,
        &model.predict(&test.voltage_v, &mut model.rest_state(test.voltage_v[0])),
    );
    let held_out_linear = pct(&test.displacement_um, &lin_on(&test));

    // Feedforward: the held-out displacement is the desired trajectory → inverse → stage.
    let desired = &test.displacement_um;
    let inverse = model.inverse();
    let mut state = vec![0.0; inverse.n_play()];
    inverse.state_from_forward(&model.rest_state(model.input_offset()), &mut state);
    let v_pi = inverse.invert(desired, &mut state);
    let replay_seed = seed.wrapping_add(2);
    let feedforward_pi = pct(
        desired,
        &replay_voltage(params, &test.t_s, &v_pi, replay_seed).displacement_um,
    );
    let v_lin: Vec<f64> = desired.iter().map(|&x| lin.invert(x)).collect();
    let feedforward_linear = pct(
        desired,
        &replay_voltage(params, &test.t_s, &v_lin, replay_seed).displacement_um,
    );
    Ok(StageEvaluation {
        travel_um: travel,
        training_fit: FitReport::new(
            &train.displacement_um,
            &model.predict(&train.voltage_v, &mut model.rest_state(train.voltage_v[0])),
            Some(travel),
        ),
        open_loop_linear,
        held_out_pi,
        held_out_linear,
        feedforward_max_ratio: feedforward_linear.max / feedforward_pi.max.max(1e-12),
        feedforward_pi,
        feedforward_linear,
        model,
    })
}

/// Identification on a real record: the fit on the whole record, and the error on its second
/// half of a model trained on the first half. The model runs through the whole input (its
/// state follows the known drive), the error counts on the second half only, and the mean
/// offset between the halves (sensor drift between recordings) is removed.
#[derive(Debug, Clone, Serialize)]
pub struct SplitEvaluation {
    pub whole_fit: FitReport,
    pub second_half: FitReport,
    pub second_half_linear: FitReport,
    pub offset_removed: f64,
}

pub fn evaluate_split(
    input: &[f64],
    output: &[f64],
    opts: IdentifyOptions,
) -> Result<SplitEvaluation, IdentifyError> {
    let whole = identify(input, output, opts)?;
    let half = input.len() / 2;
    let first = identify(&input[..half], &output[..half], opts)?;
    let m = &first.model;
    let pred = m.predict(input, &mut m.rest_state(input[0]));
    let offset = (half..input.len())
        .map(|k| pred[k] - output[k])
        .sum::<f64>()
        / (input.len() - half) as f64;
    let pred2: Vec<f64> = pred[half..].iter().map(|p| p - offset).collect();
    let second_half = FitReport::new(&output[half..], &pred2, None);
    let lin = LinearModel::fit(&input[..half], &output[..half])
        .ok_or(IdentifyError::Constant { what: "input" })?;
    let lin_pred: Vec<f64> = input[half..].iter().map(|&v| lin.predict(v)).collect();
    let lin_off = lin_pred
        .iter()
        .zip(&output[half..])
        .map(|(p, x)| p - x)
        .sum::<f64>()
        / lin_pred.len() as f64;
    let lin_pred: Vec<f64> = lin_pred.iter().map(|p| p - lin_off).collect();
    Ok(SplitEvaluation {
        whole_fit: whole.fit,
        second_half,
        second_half_linear: FitReport::new(&output[half..], &lin_pred, None),
        offset_removed: offset,
    })
}
