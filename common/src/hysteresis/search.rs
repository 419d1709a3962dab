//! The search of identification: the candidates (first step × penalties) scored on the held-out
//! folds, the refinement rounds kept only where validation says they help, and the fit of a
//! chosen setting; the candidates and folds on rayon's pool, pooled in the serial order.

use rayon::prelude::*;

use super::dead_zone_fit::DeadZonePart;
use super::design::{Design, Method};
use super::play_fit::PlayPart;
use super::validation::{validation, Score, Validation};

/// Smoothness penalties tried on the play weights (relative: see `Design::play_stage`).
const LAMBDA_PLAY: [f64; 3] = [0.0, 1e-4, 1e-3];
/// Penalties tried on the dead-zone weights' changes.
const LAMBDA_DZ: [f64; 5] = [0.0, 1e-6, 1e-5, 1e-4, 1e-3];
/// Step halvings of a refinement round before it counts as converged.
const LINE_SEARCH_STEPS: usize = 3;
/// A refinement round that keeps more than this share of the training error ends the rounds.
const CONVERGED: f64 = 0.995;

/// A candidate's settings in the search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Settings {
    pub(super) extended: bool,
    pub(super) method: Method,
    pub(super) lambda_play: f64,
    pub(super) lambda_dz: f64,
    pub(super) rounds: usize,
}

/// The record and the quantities every part of the search shares.
pub(super) struct Record<'a> {
    pub(super) output: &'a [f64],
    pub(super) u: Vec<f64>,
    pub(super) r: Vec<f64>,
    pub(super) v_min: f64,
    pub(super) u_span: f64,
    pub(super) x_range: f64,
    pub(super) m: usize,
}

/// One fitted model in design form.
#[derive(Debug, Clone)]
pub(super) struct Fit {
    pub(super) part: PlayPart,
    pub(super) dz: DeadZonePart,
}

/// The settings of one class: by the search when the record allows folds, else the defaults.
pub(super) fn search_class(
    rec: &Record,
    design: &Design,
    extended: bool,
    max_rounds: usize,
) -> (Settings, Option<Validation>) {
    let folds = design.segments.len();
    if folds >= 2 {
        let (s, score) = search(rec, design, extended, max_rounds);
        (s, Some(validation(rec.x_range, folds, &score)))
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
pub(super) fn fit_settings(rec: &Record, design: &Design, fold: Option<usize>, s: Settings) -> Fit {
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
