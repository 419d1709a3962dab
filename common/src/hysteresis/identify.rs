//! Identification of the modified PI model from an input/output record, with constraints that
//! guarantee an invertible model (NOTES §3), validated on held-out segments of the record, and
//! the linear baseline it is compared against.
//!
//! Thresholds are placed at equal intervals as in the paper: play thresholds `r` over
//! `[0, span/2)` of the input, dead-zone thresholds `d` over `[0, max q)` of the (offset) play
//! output. The weights are fitted through their prefix sums `c_i = Σ_{j≤i} w_j ≥ ε`, which keeps
//! each step a non-negative least-squares problem:
//!
//! 1. play weights, either from Kuhnen's equation error `Σ w_h H_r[u] + b ≈ Σ w'_s S_d'[x]` or
//!    from the output with a linear saturation, with a smoothness penalty on the play weights;
//! 2. dead-zone weights and the output offset from the output error of (13), with a penalty on
//!    the changes of consecutive dead-zone weights (the ill-conditioned direction);
//! 3. refinement rounds: play weights against `S⁻¹(x)` weighted by `S'²` (the output error to
//!    first order), then step 2 again, each kept only if the training error falls.
//!
//! Which first step, which penalties, how many refinement rounds and whether the Duhem
//! operators of the extended class are added are chosen by k-fold cross-validation over
//! contiguous segments of the record: the model of each fold is fitted without its segment,
//! runs through the whole drive (its state follows the input) and is scored on the segment
//! after removing the mean offset there. The record's start state (rest at some level, then
//! the first sample) is estimated from the samples before the input has visited both ends of
//! its range, where it matters, so a record that starts mid-range is not predicted from rest.
//! Records longer than [`MAX_ROWS`] samples are thinned for the search and the play weights;
//! the play states follow every sample, and the dead-zone weights, the offsets and the figures
//! use every sample. With [`IdentifyOptions::parallel`] the search's candidates and folds run
//! on rayon's pool; they are pooled in the serial order, so the result does not depend on the
//! number of threads.

use rayon::prelude::*;
use serde::Serialize;

use super::dead_zone_fit::dz_stats_of;
use super::design::{Design, Method};
use super::duhem::DuhemSuperposition;
use super::model::{ModifiedPi, Units};
use super::operators::{DeadZoneSuperposition, PlaySuperposition};
use super::search::{fit_settings, search_class, Fit, Record, Settings};
use super::start::estimate_start;

// Here before the split: `hysteresis::identify::…` still names them (the CLI takes
// MAX_MAGNITUDE from here).
pub use super::figures::{span, FitReport, LinearModel};
pub use super::model::MAX_MAGNITUDE;
pub use super::start::{start_level, OffsetMode};
pub use super::validation::{fold_rows, validation_folds, Validation, MAX_ROWS};

/// The extended class is chosen only if it lowers the validation RMS by this factor.
/// (A class with more operators fits noise too; a clear gain says it predicts better.)
const EXTENDED_GAIN: f64 = 0.9;

/// Orders, refinement and validation of the fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IdentifyOptions {
    /// Number of play operators `n` (paper: 25).
    pub n_play: usize,
    /// Number of dead-zone operators `m` (paper: 15).
    pub n_dead_zone: usize,
    /// Most refinement rounds; validation keeps only the rounds that lower its error.
    pub refine_rounds: usize,
    /// Contiguous segments of the k-fold cross-validation; below 2, no validation and the
    /// default settings (Kuhnen's first step, the smallest dead-zone penalty, every round that
    /// lowers the training error).
    pub folds: usize,
    /// Model class, or the one validation prefers.
    pub class: ClassChoice,
    /// Whether the search may use every core of rayon's pool. Off (the default), it runs on
    /// one thread: the start-up identification of a node, calibration and the simulator share
    /// the machine with real-time loops. The result is the same either way.
    pub parallel: bool,
}

impl Default for IdentifyOptions {
    fn default() -> Self {
        IdentifyOptions {
            n_play: 25,
            n_dead_zone: 15,
            refine_rounds: 8,
            folds: 5,
            class: ClassChoice::Auto,
            parallel: false,
        }
    }
}

/// Which model classes identification may return.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ClassChoice {
    /// The modified PI model of the paper.
    Pi,
    /// The modified PI model with Duhem operators.
    Extended,
    /// The extended class only where validation says it predicts better (by 10 %).
    Auto,
}

/// The class of an identified model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelClass {
    Pi,
    PiDuhem,
}

/// Why identification failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum IdentifyError {
    #[error("input has {input} samples but output has {output}")]
    LengthMismatch { input: usize, output: usize },
    #[error("{samples} samples are too few to fit {weights} weights (need at least {needed})")]
    TooFewSamples {
        samples: usize,
        weights: usize,
        needed: usize,
    },
    #[error("{what} sample {index} is not a finite number")]
    NonFinite { what: &'static str, index: usize },
    #[error("{what} sample {index} is {value:e}: beyond ±{MAX_MAGNITUDE:e}, where the fit's sums of squares overflow (volts and µm expected)")]
    TooLarge {
        what: &'static str,
        index: usize,
        value: f64,
    },
    #[error("the {what} is constant: nothing to identify")]
    Constant { what: &'static str },
    #[error("n and m must be within 1 … {MAX_OPERATORS} (got n = {n}, m = {m})")]
    BadOrder { n: usize, m: usize },
}

/// The most operators of each family (`n`, `m`): the design keeps at most [`MAX_ROWS`] rows,
/// which must be 4 per weight, so more would fit fewer rows than weights (and the Grams grow
/// with the square: `--n 100000` exhausted the memory).
pub const MAX_OPERATORS: usize = 500;

/// What the search chose.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Choice {
    pub class: ModelClass,
    /// `kuhnen` (equation error) or `direct` (output error with a linear saturation).
    pub first_step: &'static str,
    pub lambda_play: f64,
    pub lambda_dead_zone: f64,
    pub refine_rounds: usize,
}

/// An identified model with its fit on the training record and, when the record allows it,
/// its cross-validation figures.
#[derive(Debug, Clone)]
pub struct Identified {
    pub model: ModifiedPi,
    pub fit: FitReport,
    /// The model's state before the first sample is rest at this input level (V).
    pub start_level: f64,
    pub validation: Option<Validation>,
    pub choice: Choice,
    /// With [`ClassChoice::Auto`], what the search found for the class it did not choose.
    pub alternative: Option<Alternative>,
}

/// The best setting of the class not chosen, and its validation.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Alternative {
    pub choice: Choice,
    pub validation: Validation,
}

/// The selection rule between the classes: the extended class only when its validation RMS
/// is at least 10 % below the modified PI model's.
pub fn prefers_extended(pi: &Validation, extended: &Validation) -> bool {
    extended.rms < EXTENDED_GAIN * pi.rms
}

impl Identified {
    /// The model's prediction of the record it was identified on, from its start state.
    pub fn predict(&self, input: &[f64]) -> Vec<f64> {
        self.model
            .predict(input, &mut self.model.rest_state(self.start_level))
    }
}

/// Identifies a modified PI model from `input` (V) and `output` (µm) sampled together.
pub fn identify(
    input: &[f64],
    output: &[f64],
    opts: IdentifyOptions,
) -> Result<Identified, IdentifyError> {
    if !opts.parallel {
        // A pool of one thread of its own, so the search never takes a second core. If no
        // thread can be spawned, the caller's pool gives the same model (tests/identification:
        // serial and parallel agree), only not confined to one core.
        if let Ok(one) = rayon::ThreadPoolBuilder::new().num_threads(1).build() {
            return one.install(|| identify_on_pool(input, output, opts));
        }
    }
    identify_on_pool(input, output, opts)
}

/// [`identify`] on the current rayon pool.
fn identify_on_pool(
    input: &[f64],
    output: &[f64],
    opts: IdentifyOptions,
) -> Result<Identified, IdentifyError> {
    let (n, m) = (opts.n_play, opts.n_dead_zone);
    if !(1..=MAX_OPERATORS).contains(&n) || !(1..=MAX_OPERATORS).contains(&m) {
        return Err(IdentifyError::BadOrder { n, m });
    }
    if input.len() != output.len() {
        return Err(IdentifyError::LengthMismatch {
            input: input.len(),
            output: output.len(),
        });
    }
    let needed = 4 * (n + m);
    if input.len() < needed {
        return Err(IdentifyError::TooFewSamples {
            samples: input.len(),
            weights: n + m,
            needed,
        });
    }
    for (what, xs) in [("input", input), ("output", output)] {
        if let Some(index) = xs.iter().position(|v| !v.is_finite()) {
            return Err(IdentifyError::NonFinite { what, index });
        }
        if let Some(index) = xs.iter().position(|v| v.abs() > MAX_MAGNITUDE) {
            let value = xs[index];
            return Err(IdentifyError::TooLarge { what, index, value });
        }
    }
    let v_min = input.iter().copied().fold(f64::INFINITY, f64::min);
    let u_span = span(input);
    let x_range = span(output);
    if u_span <= 0.0 {
        return Err(IdentifyError::Constant { what: "input" });
    }
    if x_range <= 0.0 {
        return Err(IdentifyError::Constant { what: "output" });
    }
    // Play thresholds at equal intervals over [0, span/2): r_i = i·span/(2n).
    let r: Vec<f64> = (0..n)
        .map(|i| i as f64 * u_span / (2.0 * n as f64))
        .collect();
    let rec = Record {
        output,
        u: input.iter().map(|v| v - v_min).collect(),
        r,
        v_min,
        u_span,
        x_range,
        m,
    };
    let start_u = estimate_start(&rec, needed);
    let stride = input.len().div_ceil(MAX_ROWS);
    let folds = validation_folds(input.len(), n, m, opts.folds);
    let with_duhem = opts.class != ClassChoice::Pi;
    let design = Design::build(
        &rec.u, output, &rec.r, start_u, m, with_duhem, 0, stride, folds,
    );
    let classes: &[bool] = match opts.class {
        ClassChoice::Pi => &[false],
        ClassChoice::Extended => &[true],
        ClassChoice::Auto => &[false, true],
    };
    let searched: Vec<(Settings, Option<Validation>)> = classes
        .par_iter()
        .map(|&extended| search_class(&rec, &design, extended, opts.refine_rounds))
        .collect();
    let (chosen, alternative) = match searched.as_slice() {
        [(pi, Some(v_pi)), (ext, Some(v_ext))] => {
            let (c, o, vo) = if prefers_extended(v_pi, v_ext) {
                (1, pi, v_pi)
            } else {
                (0, ext, v_ext)
            };
            let alt = Alternative {
                choice: choice(o),
                validation: vo.clone(),
            };
            (c, Some(alt))
        }
        // Without validation the modified PI model of the paper.
        _ => (0, None),
    };
    let (settings, validation) = searched[chosen].clone();
    let mut id = finalize(&rec, &design, settings, validation, start_u, stride);
    id.alternative = alternative;
    Ok(id)
}

fn choice(s: &Settings) -> Choice {
    Choice {
        class: if s.extended {
            ModelClass::PiDuhem
        } else {
            ModelClass::Pi
        },
        first_step: match s.method {
            Method::Kuhnen => "kuhnen",
            Method::Direct => "direct",
        },
        lambda_play: s.lambda_play,
        lambda_dead_zone: s.lambda_dz,
        refine_rounds: s.rounds,
    }
}

/// The fit of the chosen settings on every row; for a thinned record the dead-zone weights
/// and offsets again over every sample. The fit figures are over every sample.
fn finalize(
    rec: &Record,
    design: &Design,
    settings: Settings,
    validation: Option<Validation>,
    start_u: f64,
    stride: usize,
) -> Identified {
    let mut fit = fit_settings(rec, design, None, settings);
    let p = if stride > 1 {
        let p = every_play_output(rec, start_u, &to_model(rec, design, &fit));
        fit.dz = dz_stats_of(&p, rec.output, fit.dz.b, fit.dz.step, rec.m).solve(
            settings.lambda_dz,
            rec.x_range,
            &mut None,
        );
        p
    } else {
        design.play_outputs(&fit.part)
    };
    // The model's prediction from its start state, in the design's terms (the same sums).
    let pred: Vec<f64> = p
        .iter()
        .map(|&pk| fit.dz.eval(pk + fit.dz.b) + fit.dz.offset)
        .collect();
    Identified {
        fit: FitReport::new(rec.output, &pred, None),
        model: to_model(rec, design, &fit),
        start_level: start_u + rec.v_min,
        validation,
        choice: choice(&settings),
        alternative: None,
    }
}

/// The play output (with Duhem operators) of `model` at every sample, from rest at `start_u`.
fn every_play_output(rec: &Record, start_u: f64, model: &ModifiedPi) -> Vec<f64> {
    let n = rec.r.len();
    let mut state = model.rest_state(start_u + rec.v_min);
    let duhem = model.duhem();
    rec.u
        .iter()
        .map(|&u| {
            let mut pk = model.play().step(&mut state[..n], u);
            if let Some(d) = duhem {
                let du = u - state[n];
                state[n] = u;
                pk += d.step(&mut state[n + 1..], du);
            }
            pk
        })
        .collect()
}

/// The model of a fit.
fn to_model(rec: &Record, design: &Design, fit: &Fit) -> ModifiedPi {
    let play = PlaySuperposition::new(rec.r.clone(), weights_from_prefix(&fit.part.c))
        .expect("prefix sums ≥ ε > 0 and increasing thresholds from 0 are valid");
    let dz = DeadZoneSuperposition::new(fit.dz.thresholds(), weights_from_prefix(&fit.dz.e))
        .expect("increasing thresholds from 0 and prefix sums ≥ ε are valid");
    let model = ModifiedPi::new(
        play,
        dz,
        rec.v_min,
        fit.dz.b,
        fit.dz.offset,
        Units::default(),
    )
    .expect("offsets computed from finite data are finite");
    if fit.part.omega.is_empty() {
        return model;
    }
    let duhem = DuhemSuperposition::new(
        design.duhem_rates.clone(),
        design.duhem_asym.clone(),
        fit.part.omega.clone(),
    )
    .expect("positive rates and asymmetries in (-1, 1) are valid");
    model
        .with_duhem(duhem)
        .expect("the play prefix sums carry the negative Duhem weights' slope plus ε")
}

fn weights_from_prefix(c: &[f64]) -> Vec<f64> {
    let mut prev = 0.0;
    c.iter()
        .map(|&ci| {
            let w = ci - prev;
            prev = ci;
            w
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `4 * (n + m)` overflowed past the length check (a panic), and a large order exhausted
    /// the memory: both are refused before any arithmetic on them.
    #[test]
    fn orders_beyond_the_bound_are_refused_without_overflow() {
        let x: Vec<f64> = (0..100).map(f64::from).collect();
        for (n, m) in [
            (usize::MAX / 2, 15),
            (25, usize::MAX),
            (MAX_OPERATORS + 1, 1),
        ] {
            let opts = IdentifyOptions {
                n_play: n,
                n_dead_zone: m,
                ..IdentifyOptions::default()
            };
            let e = identify(&x, &x, opts).unwrap_err();
            assert_eq!(e, IdentifyError::BadOrder { n, m });
        }
    }
}
