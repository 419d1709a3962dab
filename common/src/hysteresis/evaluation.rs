//! Honest evaluation of identification on a real record: the fit on the whole record and its
//! k-fold cross-validation by segments, next to the error on its second half of a model trained
//! on the first half.

use serde::Serialize;

use super::figures::{FitReport, LinearModel};
use super::identify::{identify, IdentifyError, IdentifyOptions};
use super::validation::Validation;

/// Identification on a real record: the fit on the whole record with its cross-validation,
/// and the error on its second half of a model trained on the first half. The model runs
/// through the whole input (its state follows the known drive, from the start state
/// identification found), the error counts on the second half only, and the mean offset
/// between the halves (sensor drift between recordings) is removed.
#[derive(Debug, Clone, Serialize)]
pub struct SplitEvaluation {
    pub whole_fit: FitReport,
    pub whole_validation: Option<Validation>,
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
    let pred = first.predict(input);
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
        whole_validation: whole.validation,
        second_half,
        second_half_linear: FitReport::new(&output[half..], &lin_pred, None),
        offset_removed: offset,
    })
}
