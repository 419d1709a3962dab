//! Identification against the simulated stage: the model a slave starts with when no model
//! file is given (identified, as the paper does, from the stage's sawtooth record), and the
//! honest figures of identification and feedforward there (training on the paper's sawtooth,
//! testing on a held-out record with minor loops), each next to a linear model's.

use serde::{Deserialize, Serialize};

use crate::hysteresis::identify::{span, Choice, MAX_OPERATORS};
use crate::hysteresis::{
    identify, Alternative, FitReport, IdentifyError, IdentifyOptions, LinearModel, ModifiedPi,
    Validation,
};
use crate::plant::PiezoStageParams;
use crate::stage_records::{
    identification_record, replay_voltage, validation_record, StageRecord, RECORD_RATE_HZ,
};

/// The start-up identification experiment and the model's orders.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdentificationParams {
    pub n_play: usize,
    pub n_dead_zone: usize,
    /// Length of the identification sawtooth record (s).
    pub record_s: f64,
    pub seed: u64,
}

impl Default for IdentificationParams {
    fn default() -> Self {
        IdentificationParams {
            n_play: 25,
            n_dead_zone: 15,
            record_s: 10.0,
            seed: 1,
        }
    }
}

impl IdentificationParams {
    pub fn validate(&self) -> Result<(), String> {
        crate::checks::positive(&[("record_s", self.record_s)])?;
        if self.record_s > 1000.0 {
            return Err(format!(
                "record_s = {}: at most 1000 s (the paper's record is a few sawtooth periods)",
                self.record_s
            ));
        }
        for (k, v) in [("n_play", self.n_play), ("n_dead_zone", self.n_dead_zone)] {
            if !(1..=MAX_OPERATORS).contains(&v) {
                return Err(format!("{k} = {v}: must be within 1 … {MAX_OPERATORS}"));
            }
        }
        let min_s = min_record_s(self.n_play, self.n_dead_zone);
        if self.record_s < min_s {
            return Err(format!(
                "record_s = {}: at least {min_s} s for n_play + n_dead_zone = {} (4 samples a weight at {RECORD_RATE_HZ} Hz)",
                crate::checks::shown(self.record_s),
                self.n_play + self.n_dead_zone
            ));
        }
        Ok(())
    }
}

/// The shortest record (s) of the simulated stage that identification of `n` play and `m`
/// dead-zone operators takes: 4 samples a weight (`n`, `m` at most [`MAX_OPERATORS`]).
pub fn min_record_s(n: usize, m: usize) -> f64 {
    (4 * (n + m)) as f64 / RECORD_RATE_HZ
}

/// The hysteresis model a slave starts with when no model file is given, and the linear model
/// of the same record (the no-feedforward ablation): identified from the simulated stage's
/// sawtooth record, in the class validation prefers (the Duhem extension only where it
/// predicts the held-out segments clearly better).
pub fn startup_model(
    stage: &PiezoStageParams,
    id: &IdentificationParams,
) -> Result<(ModifiedPi, LinearModel), IdentifyError> {
    let rec = identification_record(stage, id.record_s, id.seed);
    let opts = IdentifyOptions {
        n_play: id.n_play,
        n_dead_zone: id.n_dead_zone,
        ..IdentifyOptions::default()
    };
    let model = identify(&rec.voltage_v, &rec.displacement_um, opts)?.model;
    let lin = LinearModel::fit(&rec.voltage_v, &rec.displacement_um)
        .ok_or(IdentifyError::Constant { what: "input" })?;
    Ok((model, lin))
}

/// Figures of one evaluation on the simulated stage, all in % of the training record's travel.
#[derive(Debug, Clone, Serialize)]
pub struct StageEvaluation {
    pub travel_um: f64,
    pub training_fit: FitReport,
    /// k-fold cross-validation by segments of the training record (% of its own range).
    pub validation: Option<Validation>,
    pub choice: Choice,
    pub alternative: Option<Alternative>,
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
    let (validation, choice, alternative) = (id.validation, id.choice, id.alternative);
    let model = id.model;
    let pct =
        |measured: &[f64], predicted: &[f64]| FitReport::new(measured, predicted, Some(travel));

    // Both records start with the stage at rest at the bottom of its range: the held-out one
    // starts in the state identification found the training record to start in.
    let start = id.start_level;
    let open_loop_linear = pct(&train.displacement_um, &lin_on(&train));
    let held_out_pi = pct(
        &test.displacement_um,
        &model.predict(&test.voltage_v, &mut model.rest_state(start)),
    );
    let held_out_linear = pct(&test.displacement_um, &lin_on(&test));

    // Feedforward: the held-out displacement is the desired trajectory → inverse → stage.
    let desired = &test.displacement_um;
    let inverse = model.inverse();
    let mut state = vec![0.0; inverse.n_play()];
    let mut forward = model.rest_state(start);
    model.step(&mut forward, test.voltage_v[0]);
    inverse.state_from_forward(&forward, &mut state);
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
        validation,
        choice,
        alternative,
        training_fit: FitReport::new(
            &train.displacement_um,
            &model.predict(&train.voltage_v, &mut model.rest_state(start)),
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
