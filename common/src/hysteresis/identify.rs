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

use super::design::{self, DeadZonePart, Design, Method, PlayPart};
use super::duhem::DuhemSuperposition;
use super::model::{ModifiedPi, Units};
use super::operators::{DeadZoneSuperposition, PlaySuperposition};

/// Most samples the search works on; longer records are thinned to this many rows.
pub const MAX_ROWS: usize = 6_000;
/// Smoothness penalties tried on the play weights (relative: see `design`).
const LAMBDA_PLAY: [f64; 3] = [0.0, 1e-4, 1e-3];
/// Penalties tried on the dead-zone weights' changes.
const LAMBDA_DZ: [f64; 5] = [0.0, 1e-6, 1e-5, 1e-4, 1e-3];
/// Step halvings of a refinement round before it counts as converged.
const LINE_SEARCH_STEPS: usize = 3;
/// Start levels tried between the first sample ± the widest play threshold.
const START_LEVELS: usize = 16;
/// A record whose first sample lies within this share of the span from an end of its range
/// starts at rest.
const AT_REST: f64 = 0.01;
/// A refinement round that keeps more than this share of the training error ends the rounds.
const CONVERGED: f64 = 0.995;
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

/// Error figures of a prediction against a measurement, in the output's units and in % of
/// the measured output range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FitReport {
    pub samples: usize,
    pub rms: f64,
    pub max: f64,
    pub range: f64,
    pub rms_pct: f64,
    pub max_pct: f64,
}

impl FitReport {
    /// Errors of `predicted` against `measured`, as % of `range` (pass the travel to compare
    /// records on one scale, or `None` to use the measured record's own range).
    pub fn new(measured: &[f64], predicted: &[f64], range: Option<f64>) -> FitReport {
        let n = measured.len().min(predicted.len());
        let mut sum2 = 0.0;
        let mut max: f64 = 0.0;
        for (m, p) in measured.iter().zip(predicted) {
            let e = p - m;
            sum2 += e * e;
            max = max.max(e.abs());
        }
        let range = range.unwrap_or_else(|| span(&measured[..n]));
        let rms = if n > 0 { (sum2 / n as f64).sqrt() } else { 0.0 };
        let pct = |v: f64| if range > 0.0 { 100.0 * v / range } else { 0.0 };
        FitReport {
            samples: n,
            rms,
            max,
            range,
            rms_pct: pct(rms),
            max_pct: pct(max),
        }
    }
}

/// The best straight line `x = gain·v + offset` through a record: the no-hysteresis baseline.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LinearModel {
    pub gain: f64,
    pub offset: f64,
}

impl LinearModel {
    /// Ordinary least squares; `None` when the input is constant.
    pub fn fit(input: &[f64], output: &[f64]) -> Option<LinearModel> {
        let n = input.len().min(output.len()) as f64;
        let mx = input.iter().sum::<f64>() / n;
        let my = output.iter().sum::<f64>() / n;
        let mut sxx = 0.0;
        let mut sxy = 0.0;
        for (x, y) in input.iter().zip(output) {
            sxx += (x - mx) * (x - mx);
            sxy += (x - mx) * (y - my);
        }
        (sxx > 0.0).then(|| {
            let gain = sxy / sxx;
            LinearModel {
                gain,
                offset: my - gain * mx,
            }
        })
    }
    pub fn predict(&self, v: f64) -> f64 {
        self.gain * v + self.offset
    }
    pub fn invert(&self, x: f64) -> f64 {
        (x - self.offset) / self.gain
    }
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

/// The design rows one fold of the validation needs with `n` play and `m` dead-zone
/// operators: twice the 4 a weight its training part must fit.
pub fn fold_rows(n: usize, m: usize) -> usize {
    2 * 4 * (n + m)
}

/// How many folds the search validates on for a record of `samples` samples with `n` play and
/// `m` dead-zone operators: `folds`, or 1 (no validation) when a fold's training rows would not
/// fit the weights comfortably. Each fold needs [`fold_rows`] of the design's rows, and the
/// design keeps at most [`MAX_ROWS`], however long the record: with 5 folds, n + m ≤ 150.
pub fn validation_folds(samples: usize, n: usize, m: usize, folds: usize) -> usize {
    let rows = samples.div_ceil(samples.div_ceil(MAX_ROWS).max(1));
    if folds >= 2 && rows >= folds.saturating_mul(fold_rows(n, m)) {
        folds
    } else {
        1
    }
}

/// The most operators of each family (`n`, `m`): the design keeps at most [`MAX_ROWS`] rows,
/// which must be 4 per weight, so more would fit fewer rows than weights (and the Grams grow
/// with the square: `--n 100000` exhausted the memory).
pub const MAX_OPERATORS: usize = 500;

/// The largest sample magnitude identification takes: squares of a million samples of it
/// stay far from overflow (a stage's record is in volts and µm, at most thousands).
pub const MAX_MAGNITUDE: f64 = 1e9;

/// Cross-validation figures: the held-out segments' errors pooled over the folds, in the
/// output's units and in % of the record's output range.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Validation {
    pub folds: usize,
    pub samples: usize,
    pub rms: f64,
    pub max: f64,
    pub range: f64,
    pub rms_pct: f64,
    pub max_pct: f64,
    /// RMS of each fold's held-out segment, % of range, in record order.
    pub fold_rms_pct: Vec<f64>,
}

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

/// A candidate's settings in the search.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Settings {
    extended: bool,
    method: Method,
    lambda_play: f64,
    lambda_dz: f64,
    rounds: usize,
}

/// The record and the quantities every part of the search shares.
struct Record<'a> {
    output: &'a [f64],
    u: Vec<f64>,
    r: Vec<f64>,
    v_min: f64,
    u_span: f64,
    x_range: f64,
    m: usize,
}

/// One fitted model in design form.
#[derive(Debug, Clone)]
struct Fit {
    part: PlayPart,
    dz: DeadZonePart,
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

/// The settings of one class: by the search when the record allows folds, else the defaults.
fn search_class(
    rec: &Record,
    design: &Design,
    extended: bool,
    max_rounds: usize,
) -> (Settings, Option<Validation>) {
    let folds = design.segments.len();
    if folds >= 2 {
        let (s, score) = search(rec, design, extended, max_rounds);
        (s, Some(validation(rec, folds, &score)))
    } else {
        let s = Settings {
            extended,
            method: Method::Kuhnen,
            lambda_play: 0.0,
            lambda_dz: LAMBDA_DZ[1],
            rounds: max_rounds,
        };
        (s, None)
    }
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
        fit.dz = design::dz_stats_of(&p, rec.output, fit.dz.b, fit.dz.step, rec.m).solve(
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

/// Pooled held-out sums over the folds, and each fold's mean square.
#[derive(Debug, Clone, Default)]
struct Score {
    ss: f64,
    rows: usize,
    max: f64,
    fold_ms: Vec<f64>,
}

impl Score {
    fn add(&mut self, (ss, rows, max): (f64, usize, f64)) {
        self.ss += ss;
        self.rows += rows;
        self.max = self.max.max(max);
        self.fold_ms.push(ss / rows.max(1) as f64);
    }
    fn rms(&self) -> f64 {
        (self.ss / self.rows.max(1) as f64).sqrt()
    }
    /// Whether `self` predicts no worse than `best` within the folds' noise: the mean of the
    /// per-fold differences of mean squares is at most one standard error of that mean (the
    /// folds are paired, so what every fold agrees on counts, not the folds' spread).
    fn within_noise_of(&self, best: &Score) -> bool {
        let d: Vec<f64> = self
            .fold_ms
            .iter()
            .zip(&best.fold_ms)
            .map(|(a, b)| a - b)
            .collect();
        let k = d.len() as f64;
        let mean = d.iter().sum::<f64>() / k;
        let var = d.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (k - 1.0).max(1.0);
        mean <= (var / k).sqrt()
    }
}

/// The search: the plain fit (first step × penalties) that validates best, then its
/// refinement rounds, the fewest that validate within noise of the best round count (a round
/// is kept only when validation says it helps).
fn search(rec: &Record, design: &Design, extended: bool, max_rounds: usize) -> (Settings, Score) {
    let folds = design.segments.len();
    let candidates: Vec<(Method, f64)> = [Method::Kuhnen, Method::Direct]
        .into_iter()
        .flat_map(|method| LAMBDA_PLAY.iter().map(move |&l| (method, l)))
        .collect();
    // Candidates are independent (warm starts stay within one): scored in parallel, kept in order.
    let plain: Vec<(Settings, Score)> = candidates
        .par_iter()
        .flat_map_iter(|&(method, lambda_play)| {
            let mut scores = vec![Score::default(); LAMBDA_DZ.len()];
            // The folds' problems are neighbours: each starts from the last one's positive set.
            let mut warm_play = None;
            for f in 0..folds {
                let part = design.play_stage(
                    Some(f),
                    extended,
                    method,
                    lambda_play * rec.u_span * rec.u_span,
                    &mut warm_play,
                );
                let p = design.play_outputs(&part);
                let (b, step) = placement(&p, rec.m);
                let stats = design.dz_stats(Some(f), &p, b, step, rec.m);
                let mut warm_dz = None;
                for (score, &lambda_dz) in scores.iter_mut().zip(&LAMBDA_DZ) {
                    let dz = stats.solve(lambda_dz, rec.x_range, &mut warm_dz);
                    score.add(design.held_out(f, &p, &dz));
                }
            }
            scores
                .into_iter()
                .zip(&LAMBDA_DZ)
                .map(move |(score, &lambda_dz)| {
                    let s = Settings {
                        extended,
                        method,
                        lambda_play,
                        lambda_dz,
                        rounds: 0,
                    };
                    (s, score)
                })
        })
        .collect();
    let (s, _) = plain
        .iter()
        .min_by(|a, b| a.1.rms().total_cmp(&b.1.rms()))
        .expect("candidates")
        .clone();
    // Validation after each round of every fold's refinement; the folds refine in parallel and
    // are pooled in fold order, so the sums are the serial ones.
    let held_out: Vec<Vec<(f64, usize, f64)>> = (0..folds)
        .into_par_iter()
        .map(|f| {
            let mut now = State::plain(rec, design, Some(f), s);
            let mut rounds = Vec::with_capacity(max_rounds + 1);
            rounds.push(design.held_out(f, &now.p, &now.fit.dz));
            let mut converged = false;
            let mut warm = None;
            for _ in 0..max_rounds {
                if !converged {
                    match refine(rec, design, Some(f), s, &now, &mut warm) {
                        Some(next) => {
                            converged = next.sse > CONVERGED * now.sse;
                            now = next;
                        }
                        None => converged = true,
                    }
                }
                rounds.push(design.held_out(f, &now.p, &now.fit.dz));
            }
            rounds
        })
        .collect();
    let mut per_round = vec![Score::default(); max_rounds + 1];
    for fold in held_out {
        for (score, h) in per_round.iter_mut().zip(fold) {
            score.add(h);
        }
    }
    let best_round = per_round
        .iter()
        .min_by(|a, b| a.rms().total_cmp(&b.rms()))
        .expect("rounds")
        .clone();
    let rounds = per_round
        .iter()
        .position(|score| score.within_noise_of(&best_round))
        .expect("the best round validates within noise of itself");
    (Settings { rounds, ..s }, per_round.swap_remove(rounds))
}

/// Pooled validation figures of a score.
fn validation(rec: &Record, folds: usize, score: &Score) -> Validation {
    let pct = |v: f64| 100.0 * v / rec.x_range;
    Validation {
        folds,
        samples: score.rows,
        rms: score.rms(),
        max: score.max,
        range: rec.x_range,
        rms_pct: pct(score.rms()),
        max_pct: pct(score.max),
        fold_rms_pct: score.fold_ms.iter().map(|&v| pct(v.sqrt())).collect(),
    }
}

/// The plain fit (first step, then the dead-zones) of a fold (`None`: every row).
fn fit_plain(rec: &Record, design: &Design, fold: Option<usize>, s: Settings) -> Fit {
    let part = design.play_stage(
        fold,
        s.extended,
        s.method,
        s.lambda_play * rec.u_span * rec.u_span,
        &mut None,
    );
    let p = design.play_outputs(&part);
    let (b, step) = placement(&p, rec.m);
    let dz = design
        .dz_stats(fold, &p, b, step, rec.m)
        .solve(s.lambda_dz, rec.x_range, &mut None);
    Fit { part, dz }
}

/// The plain fit followed by the setting's refinement rounds.
fn fit_settings(rec: &Record, design: &Design, fold: Option<usize>, s: Settings) -> Fit {
    let mut now = State::plain(rec, design, fold, s);
    let mut warm = None;
    for _ in 0..s.rounds {
        match refine(rec, design, fold, s, &now, &mut warm) {
            Some(next) => {
                let converged = next.sse > CONVERGED * now.sse;
                now = next;
                if converged {
                    break;
                }
            }
            None => break,
        }
    }
    now.fit
}

/// A fit during refinement: the model, its play output on every row, its training error.
struct State {
    fit: Fit,
    p: Vec<f64>,
    sse: f64,
}

impl State {
    fn plain(rec: &Record, design: &Design, fold: Option<usize>, s: Settings) -> State {
        let fit = fit_plain(rec, design, fold, s);
        let p = design.play_outputs(&fit.part);
        let sse = design.train_sse(fold, &p, &fit.dz);
        State { fit, p, sse }
    }
}

/// One refinement round with step halving; `None` when no step lowers the training error.
fn refine(
    rec: &Record,
    design: &Design,
    fold: Option<usize>,
    s: Settings,
    now: &State,
    warm: &mut Option<Vec<bool>>,
) -> Option<State> {
    let (target, db) = design.refine_play(
        fold,
        s.extended,
        &now.fit.dz,
        &now.p,
        s.lambda_play * rec.u_span * rec.u_span,
        warm,
    );
    // p is linear in the coefficients: every trial step is a blend of two outputs.
    let p_target = design.play_outputs(&target);
    let mut warm_dz = None;
    let mut lambda = 1.0;
    for _ in 0..LINE_SEARCH_STEPS {
        let part = design.blend(&now.fit.part, &target, lambda);
        let p: Vec<f64> = now
            .p
            .iter()
            .zip(&p_target)
            .map(|(a, b)| a + lambda * (b - a))
            .collect();
        let b = now.fit.dz.b + lambda * db;
        let dz = design.dz_stats(fold, &p, b, now.fit.dz.step, rec.m).solve(
            s.lambda_dz,
            rec.x_range,
            &mut warm_dz,
        );
        let sse = design.train_sse(fold, &p, &dz);
        if sse < now.sse {
            return Some(State {
                fit: Fit { part, dz },
                p,
                sse,
            });
        }
        lambda *= 0.5;
    }
    None
}

/// The play-output offset `b = −min p` and the dead-zone threshold step over `[0, max q)`.
fn placement(p: &[f64], m: usize) -> (f64, f64) {
    let b = -p.iter().copied().fold(f64::INFINITY, f64::min);
    let q_max = p.iter().map(|v| v + b).fold(0.0, f64::max).max(1e-12);
    (b, q_max / m as f64)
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

/// The index after which the input has visited both ends of its range: from there on every
/// play state is the same whatever the state before the first sample was.
fn wipe_out_index(u: &[f64]) -> usize {
    let (mut i_min, mut i_max) = (0, 0);
    for (k, &v) in u.iter().enumerate() {
        if v < u[i_min] {
            i_min = k;
        }
        if v > u[i_max] {
            i_max = k;
        }
    }
    i_min.max(i_max)
}

/// The rest level (in `u`) before the first sample: the one whose states make Kuhnen's
/// equation error over the whole record least, the samples before the wipe-out index being the
/// ones it changes. Rest at the first sample when the record starts at an end
/// of its range, or never wipes out early enough to leave samples to fit on.
fn estimate_start(rec: &Record, needed: usize) -> f64 {
    let u = &rec.u;
    // A record that starts at an end of its range starts at rest there (the stage sat at the
    // amplifier's limit); only a mid-range start leaves the state open.
    let at_end = u[0].min(rec.u_span - u[0]) <= AT_REST * rec.u_span;
    let k_w = wipe_out_index(u);
    if at_end || u.len() - k_w < 2 * needed || k_w > u.len() / 2 {
        return u[0];
    }
    let stride = (u.len() - k_w).div_ceil(MAX_ROWS / 4);
    let after = design::start_gram(u, rec.output, &rec.r, u[0], rec.m, (k_w, u.len(), stride));
    // Levels farther than the widest threshold from the first sample give the same states.
    let r_max = rec.r.last().copied().unwrap_or(0.0);
    let (lo, hi) = ((u[0] - r_max).max(0.0), (u[0] + r_max).min(rec.u_span));
    let candidates = (0..=START_LEVELS)
        .map(|i| lo + i as f64 * (hi - lo) / START_LEVELS as f64)
        .chain(std::iter::once(u[0]));
    let mut best = (f64::INFINITY, u[0]);
    for a in candidates {
        let g = &after + design::start_gram(u, rec.output, &rec.r, a, rec.m, (0, k_w, 1));
        let sse = design::start_sse(&g);
        if sse < best.0 {
            best = (sse, a);
        }
    }
    // Every level below `lo` (above `hi`) gives the same states: say "from the bottom (top)".
    match best.1 {
        a if a <= lo && a != u[0] => 0.0,
        a if a >= hi && a != u[0] => rec.u_span,
        a => a,
    }
}

/// How a start state is matched to a measured record whose absolute level may differ from
/// the model's (sensor offset drift between recordings).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OffsetMode {
    /// Compare as measured.
    Known,
    /// Remove the mean error over the samples after the wipe-out index first.
    Remove,
}

/// The rest level (V) before the first sample of `input` that makes `model` predict the
/// measured samples before the wipe-out index best; without a measurement, or when the
/// record never wipes out, the bottom of the model's input range (the stage at rest there).
pub fn start_level(
    model: &ModifiedPi,
    input: &[f64],
    measured: Option<&[f64]>,
    offset: OffsetMode,
) -> f64 {
    let bottom = model.input_offset();
    let Some(x) = measured else {
        return bottom;
    };
    let n = input.len().min(x.len());
    let u: Vec<f64> = input[..n].iter().map(|v| v - bottom).collect();
    let k_w = wipe_out_index(&u);
    if n == 0 || k_w == 0 || k_w >= n {
        return bottom;
    }
    // The samples after k_w do not depend on the start: they fix the offset once.
    let shift = match offset {
        OffsetMode::Known => 0.0,
        OffsetMode::Remove => {
            let pred = model.predict(&input[..n], &mut model.rest_state(input[0]));
            pred[k_w..]
                .iter()
                .zip(&x[k_w..n])
                .map(|(p, m)| p - m)
                .sum::<f64>()
                / (n - k_w) as f64
        }
    };
    let (lo, hi) = input[..n]
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    let candidates = (0..=32)
        .map(|i| lo + i as f64 * (hi - lo) / 32.0)
        .chain([bottom, input[0]]);
    let mut best = (f64::INFINITY, bottom);
    for a in candidates {
        let mut state = model.rest_state(a);
        let sse: f64 = input[..k_w]
            .iter()
            .zip(&x[..k_w])
            .map(|(&v, &xm)| {
                let e = model.step(&mut state, v) - shift - xm;
                e * e
            })
            .sum();
        if sse < best.0 {
            best = (sse, a);
        }
    }
    best.1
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

/// `max − min` of a slice (0 for an empty one).
pub fn span(xs: &[f64]) -> f64 {
    let (lo, hi) = xs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if hi >= lo {
        hi - lo
    } else {
        0.0
    }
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
