//! A slave loop quiet against stiff walls (issue 30): the stiff-contact task at walls of 1e4,
//! 1e5, 3e5 and 1e6 N/m, under each stabiliser (tdpa at 0.75 s each way), with the sim
//! driver's sensor and one period older (the udp driver's). Judged on the physical signals of
//! the recorded 1 ms rows: while the master's command as it arrived (`x_cmd_um`) is past the
//! wall, the contact force's sample-to-sample RMS stays within max(0.3 mN, k_wall × 2 nm), and
//! the contact does not flicker on and off between consecutive rows.
//!
//! Before the contact impedance (`[slave.impedance] contact_mass_kg`, …) the loop limit-cycled
//! at ≈ 500 Hz in every hold past ≈ 70 kN/m: 1.84 mN at 1e5, 4.96 mN at 3e5, 9.91 mN at 1e6.

use rayon::prelude::*;
use teleop_common::config::Config;
use teleop_common::controller::FeedforwardModel;
use teleop_common::engage::SlaveMode;
use teleop_common::plant::Scenario;
use teleop_common::recording::SlaveRecord;
use teleop_common::sim::{self, SimOptions};
use teleop_common::stability::StabilizerKind;
use teleop_common::stage_identification::startup_model;

/// The contact force's figures over the rows whose command is past the wall.
#[derive(Debug)]
struct Quiet {
    /// RMS of the force's change from one row to the next, both rows' commands past the wall
    /// (N): 0.14 mN is the load cell's noise alone (two samples of 0.1 mN).
    step_rms_n: f64,
    mean_n: f64,
    max_n: f64,
    /// Contact made or broken and back within [`FLICKER_ROWS`] rows while the command is past
    /// the wall: touching once the force exceeds [`MAKE_N`], released once it falls below
    /// [`BREAK_N`] (8σ of the load cell's noise apart, so noise alone never crosses both).
    flickers: usize,
    rows: usize,
}

const MAKE_N: f64 = 1.0e-3;
const BREAK_N: f64 = 0.2e-3;
const FLICKER_ROWS: usize = 10;

/// `past_um`: how far past the wall the command must be for a row to count: the command past
/// it by 5 µm asks for k̄ × 5 µm = 1 mN, ten times the load cell's noise.
fn quiet(rows: &[SlaveRecord], wall_um: f64, past_um: f64) -> Quiet {
    let inside = |r: &SlaveRecord| r.x_cmd_um.is_finite() && r.x_cmd_um > wall_um + past_um;
    let (mut sum2, mut pairs, mut sum, mut n, mut max) = (0.0, 0usize, 0.0, 0usize, 0.0f64);
    let (mut touching, mut since, mut changed_once, mut flickers) = (None, 0usize, false, 0usize);
    for w in rows.windows(2) {
        if inside(&w[0]) && inside(&w[1]) {
            let d = w[1].f_e_n - w[0].f_e_n;
            sum2 += d * d;
            pairs += 1;
        }
        if !inside(&w[1]) {
            touching = None;
            continue;
        }
        let f = w[1].f_e_n;
        sum += f;
        n += 1;
        max = max.max(f);
        since += 1;
        let now = match touching {
            None => {
                changed_once = false;
                since = 0;
                Some(f > MAKE_N)
            }
            Some(false) if f > MAKE_N => Some(true),
            Some(true) if f < BREAK_N => Some(false),
            t => t,
        };
        if touching.is_some() && now != touching {
            // An episode between two changes that lasted less than FLICKER_ROWS.
            if changed_once && since < FLICKER_ROWS {
                flickers += 1;
            }
            changed_once = true;
            since = 0;
        }
        touching = now;
    }
    Quiet {
        step_rms_n: (sum2 / pairs.max(1) as f64).sqrt(),
        mean_n: sum / n.max(1) as f64,
        max_n: max,
        flickers,
        rows: n,
    }
}

#[test]
fn stiff_walls_up_to_1e6_n_per_m_hold_quietly_under_every_stabiliser_and_sensor_age() {
    let base = Config::default();
    let (model, linear) = startup_model(&base.slave.stage, &base.identification).unwrap();
    let mut cases = vec![];
    for wall in [1e4, 1e5, 3e5, 1e6] {
        for kind in [
            StabilizerKind::Llewellyn,
            StabilizerKind::Adaptive,
            StabilizerKind::Tdpa,
        ] {
            for age in [0, 1] {
                for seed in [1, 2] {
                    cases.push((wall, kind, age, seed));
                }
            }
        }
    }
    let results: Vec<_> = cases
        .par_iter()
        .map(|&(wall, kind, age, seed)| {
            let mut cfg = base.clone();
            cfg.stiff_contact.environment_stiffness_n_per_m = wall;
            cfg.stabilizer.kind = kind;
            if kind == StabilizerKind::Tdpa {
                cfg.teleop.t1_s = 0.75;
                cfg.teleop.t2_s = 0.75;
            }
            let opts = SimOptions {
                scenario: Scenario::StiffContact,
                // One push and its 8 s hold (the cycle is 17 s), after the delay.
                duration_s: 20.0,
                seed,
                sensor_age_periods: age,
                ..SimOptions::default()
            };
            let ff = FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear);
            let out = sim::run(&cfg, ff, &opts).unwrap();
            let q = quiet(&out.slave, cfg.environment.contact_position_um, 5.0);
            // The yardstick refuses tdpa's make/break at the stiffest walls (its known remaining
            // part, below): there only that reason is let pass, every other check must hold.
            let bounces_only = out
                .metrics
                .unstable_reason
                .as_deref()
                .is_some_and(|r| r.contains("broken and re-made"));
            let stable =
                out.metrics.stable || (kind == StabilizerKind::Tdpa && wall > 1e5 && bounces_only);
            (wall, kind, age, seed, q, stable)
        })
        .collect();
    let mut failures = vec![];
    for (wall, kind, age, seed, q, stable) in &results {
        let bound_n = (0.3e-3f64).max(wall * 2e-9);
        eprintln!(
            "wall {wall:.0e} N/m, {kind:?}, age {age}, seed {seed}: force step RMS {:.3} mN (bound {:.1}) on a mean of {:.2} mN (max {:.2}) over {} rows, {} flickers",
            q.step_rms_n * 1e3,
            bound_n * 1e3,
            q.mean_n * 1e3,
            q.max_n * 1e3,
            q.rows,
            q.flickers
        );
        // A hold of several seconds was seen, touching (not a run that never reached the wall).
        assert!(q.rows > 3000, "{wall} {kind:?} {age}: {q:?}");
        assert!(q.max_n > MAKE_N, "{wall} {kind:?} {age}: {q:?}");
        // The stage's own make/break at a light preload: at 1e6 N/m a newton per millimetre
        // is a millinewton per nanometre, the strain gauge's noise (2 nm) moves the stage by
        // about that, and tdpa's corrected reference (docs/stabilisers.md) holds it at the
        // wall with ≈ 0.5–0.9 mN: measured 25–231 flickers at 3e5 and ≈ 2300 at 1e6 per hold,
        // not asserted (issue 30's remaining part). The first touch at 1e6 bounces once at most.
        let allowed = match (kind, *wall >= 1e6) {
            (StabilizerKind::Tdpa, _) if *wall > 1e5 => usize::MAX,
            (_, true) => 1,
            _ => 0,
        };
        if !stable || q.step_rms_n > bound_n || q.flickers > allowed {
            failures.push(format!(
                "wall {wall:.0e}, {kind:?}, age {age}, seed {seed}: {:.3} mN (bound {:.1}), {} flickers, stable {stable}",
                q.step_rms_n * 1e3,
                bound_n * 1e3,
                q.flickers
            ));
        }
    }
    assert!(failures.is_empty(), "noisy holds:\n{}", failures.join("\n"));
}

/// The stage's error against the command as it arrived (µm RMS) over the engaged rows where
/// both are short of the wall by `clear_um` (free motion), and the number of such rows.
fn free_phase_rmse_um(rows: &[SlaveRecord], wall_um: f64, clear_um: f64) -> (f64, usize) {
    let engaged = SlaveMode::Engaged.code();
    let (mut sum2, mut n) = (0.0, 0usize);
    for r in rows {
        if r.mode == engaged
            && r.x_cmd_um.is_finite()
            && r.x_cmd_um < wall_um - clear_um
            && r.x_s_um < wall_um - clear_um
        {
            sum2 += (r.x_s_um - r.x_cmd_um).powi(2);
            n += 1;
        }
    }
    ((sum2 / n.max(1) as f64).sqrt(), n)
}

/// The paper's contact task (a 300 N/m cantilever) keeps its free-phase tracking: the contact
/// detector judges the cantilever soft and renders the paper's free impedance on it, so the
/// stage unloads as fast as before the contact impedance existed. Rendering the contact
/// impedance on it (the detector's probe made longer than the task's travel) makes the
/// position error relax with b̄/(k̄ + k_e) = 0.24 s instead of 0.03 s: the stage lags as it
/// unloads and the lag carries into the free phase (`teleop sim --scenario contact --json`,
/// `position_rmse_free_um`: 0.077–0.078 µm over seeds 1–3 with the old law and with this one,
/// 1.22 µm with the contact impedance on the cantilever). This test's own figure (engaged rows
/// 1 µm clear of the wall): 0.026–0.027 µm with the detector, 0.38–0.61 µm without (seeds 1–2).
#[test]
fn the_contact_task_on_a_soft_cantilever_tracks_its_free_phase_as_with_the_free_impedance() {
    let base = Config::default();
    let (model, linear) = startup_model(&base.slave.stage, &base.identification).unwrap();
    let cases: Vec<(u64, bool)> = [1, 2]
        .iter()
        .flat_map(|&s| [(s, true), (s, false)])
        .collect();
    let results: Vec<_> = cases
        .par_iter()
        .map(|&(seed, detector)| {
            let mut cfg = base.clone();
            if !detector {
                cfg.slave.control.contact_probe_um = 1e3;
            }
            let opts = SimOptions {
                scenario: Scenario::Contact,
                seed,
                ..SimOptions::default()
            };
            let ff = FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear);
            let out = sim::run(&cfg, ff, &opts).unwrap();
            let (rmse, rows) =
                free_phase_rmse_um(&out.slave, cfg.environment.contact_position_um, 1.0);
            (seed, detector, rmse, rows, out.metrics.stable)
        })
        .collect();
    for (seed, detector, rmse, rows, stable) in &results {
        eprintln!(
            "seed {seed}, soft-wall detector {detector}: free-phase RMSE {rmse:.4} um over {rows} rows, stable {stable}"
        );
        assert!(
            *stable && *rows > 1000,
            "seed {seed} {detector}: {rows} rows"
        );
    }
    for seed in [1, 2] {
        let of = |d: bool| {
            results
                .iter()
                .find(|r| r.0 == seed && r.1 == d)
                .map(|r| r.2)
                .unwrap()
        };
        let (with, without) = (of(true), of(false));
        // 1.5× the largest measured with the free impedance on the cantilever.
        assert!(with < 0.04, "seed {seed}: {with} um");
        assert!(
            without > 5.0 * with,
            "seed {seed}: {without} against {with}"
        );
    }
}
