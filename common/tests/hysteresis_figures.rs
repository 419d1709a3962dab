//! The identification and feedforward figures docs/hysteresis.md quotes, checked against the targets:
//! on the simulated stages (whose hysteresis is not a PI model: Preisach, and Bouc–Wen where the
//! extended class is selected) and on the real record, with k-fold cross-validation by
//! segments on each.

#[path = "../../tests/prerequisite.rs"]
mod prerequisite;

use std::path::PathBuf;

use teleop_common::hysteresis::evaluation::evaluate_split;
use teleop_common::hysteresis::{identify, ClassChoice, IdentifyOptions, ModelClass};
use teleop_common::plant::{HysteresisFamily, PiezoStageParams};
use teleop_common::stage_identification::evaluate_on_stage;
use teleop_common::stage_records::identification_record;
use teleop_common::table::{ColumnRef, Table};

#[test]
fn simulated_stage_meets_the_identification_and_feedforward_targets() {
    for seed in [1, 2, 3] {
        let ev = evaluate_on_stage(
            &PiezoStageParams::default(),
            seed,
            10.0,
            20.0,
            IdentifyOptions::default(),
        )
        .unwrap();
        let ol = ev.open_loop_linear.max_pct;
        assert!(
            ol >= 10.0,
            "seed {seed}: open-loop hysteresis {ol:.2} % < 10 %"
        );
        let (h, f) = (&ev.held_out_pi, &ev.feedforward_pi);
        assert!(
            h.rms_pct < 2.0 && h.max_pct < 5.0,
            "seed {seed}: held-out model {h:?}"
        );
        assert!(
            f.rms_pct < 2.0 && f.max_pct < 5.0,
            "seed {seed}: feedforward {f:?}"
        );
        // Each figure is better than the linear model's, and the feedforward max error by 4×.
        assert!(h.rms_pct < ev.held_out_linear.rms_pct && h.max_pct < ev.held_out_linear.max_pct);
        assert!(
            ev.feedforward_max_ratio >= 4.0,
            "seed {seed}: ratio {:.2}",
            ev.feedforward_max_ratio
        );
    }
}

/// `../shared/data/piezo-real` seen from the repository root, or `TELEOP_REAL_DATA`.
fn real_data_dir() -> PathBuf {
    std::env::var_os("TELEOP_REAL_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/piezo-real")
        })
}

/// The real record's drive (column 1, V) and displacement (column 5, µm), or `None` after a
/// visible skip (a failure where `TELEOP_REQUIRE` names `data`).
fn real_record(test: &str) -> Option<(Vec<f64>, Vec<f64>)> {
    let path = real_data_dir().join("Model_Vi_Do.dat");
    let Ok(text) = std::fs::read_to_string(&path) else {
        prerequisite::skip(
            "data",
            test,
            &format!(
                "{} is absent (set TELEOP_REAL_DATA to the folder holding Model_Vi_Do.dat)",
                path.display()
            ),
        );
        return None;
    };
    let t = Table::parse(&text).unwrap();
    let v = t.column(&ColumnRef::Index(1)).unwrap().to_vec();
    let x = t.column(&ColumnRef::Index(5)).unwrap().to_vec();
    Some((v, x))
}

#[test]
fn real_record_fits_and_generalises_to_its_second_half() {
    let Some((v, x)) = real_record("real_record_fits_and_generalises_to_its_second_half") else {
        return;
    };
    let (v, x) = (&v[..], &x[..]);
    let ev = evaluate_split(v, x, IdentifyOptions::default()).unwrap();
    eprintln!(
        "real record: whole fit RMS {:.2} % of range; second half (trained on the first) RMS {:.2} %, max {:.2} %; linear RMS {:.2} %",
        ev.whole_fit.rms_pct, ev.second_half.rms_pct, ev.second_half.max_pct, ev.second_half_linear.rms_pct
    );
    assert!(ev.whole_fit.rms_pct < 1.5, "{:?}", ev.whole_fit);
    assert!(ev.second_half.rms_pct < 1.5, "{:?}", ev.second_half);
    assert!(ev.second_half.rms_pct < ev.second_half_linear.rms_pct / 4.0);
}

/// k-fold cross-validation by contiguous segments of the real record: each fold's model is
/// fitted without its segment, runs through the whole drive and is scored on the segment with
/// the offset removed. The held-out error stays within 1.5× of the fit; the saturation is not
/// the ill-conditioned, alternating one; the record's mid-range start is predicted from the
/// state of a stage that rested at 0 V.
#[test]
fn real_record_k_fold_validation_stays_within_one_and_a_half_times_the_fit() {
    let Some((v, x)) =
        real_record("real_record_k_fold_validation_stays_within_one_and_a_half_times_the_fit")
    else {
        return;
    };
    let id = identify(&v, &x, IdentifyOptions::default()).unwrap();
    let val = id
        .validation
        .as_ref()
        .expect("the record is long enough for folds");
    eprintln!(
        "real record: fit RMS {:.2} % of range, max {:.2} %; validation ({} segments) RMS {:.2} %, max {:.2} %, per segment {:?}; {:?}; start level {} V",
        id.fit.rms_pct, id.fit.max_pct, val.folds, val.rms_pct, val.max_pct, val.fold_rms_pct, id.choice, id.start_level
    );
    assert_eq!(val.folds, 5);
    assert!(
        val.rms_pct <= 1.5 * id.fit.rms_pct,
        "validation {:.3} % vs fit {:.3} %",
        val.rms_pct,
        id.fit.rms_pct
    );
    assert!(val.rms_pct < 1.0, "{val:?}");
    // The saturation's slope (the dead-zone prefix sums) varies by less than 1.5× over the
    // range (the unregularised fit's swung by 2.1×, with weights alternating in sign).
    let mut acc = 0.0;
    let slopes: Vec<f64> = id
        .model
        .dead_zone()
        .weights()
        .iter()
        .map(|w| {
            acc += w;
            acc
        })
        .collect();
    let (lo, hi) = slopes
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(l, h), &s| (l.min(s), h.max(s)));
    assert!(hi / lo < 1.5, "saturation slopes {slopes:?}");
    // The drive starts at 1.8 V with the stage at rest at 0 V.
    assert!(id.start_level < 0.1, "start level {} V", id.start_level);
    let m = &id.model;
    let e0 = (id.predict(&v)[0] - x[0]).abs();
    let e0_rest = (m.predict(&v[..1], &mut m.rest_state(v[0]))[0] - x[0]).abs();
    assert!(
        e0 < 0.5 * e0_rest,
        "sample 0: {e0} um, {e0_rest} um from rest there"
    );
}

/// k-fold cross-validation on the simulated stages (seeded): on the Preisach stage the modified
/// PI model is kept and validates within half a percent; on the Bouc–Wen stage (memory that
/// fades instead of wiping out) validation selects the Duhem extension, which predicts the
/// held-out multisine and feeds it forward several times better.
#[test]
fn simulated_stages_k_fold_validation_selects_the_class_that_predicts() {
    for seed in [1, 2] {
        let pre = PiezoStageParams::default();
        let rec = identification_record(&pre, 10.0, seed);
        let id = identify(
            &rec.voltage_v,
            &rec.displacement_um,
            IdentifyOptions::default(),
        )
        .unwrap();
        let val = id.validation.as_ref().unwrap();
        eprintln!(
            "Preisach seed {seed}: fit {:.3} %, validation {:.3} % (per segment {:?}), {:?}",
            id.fit.rms_pct, val.rms_pct, val.fold_rms_pct, id.choice
        );
        assert_eq!(id.choice.class, ModelClass::Pi, "seed {seed}");
        assert!(val.rms_pct < 0.5, "seed {seed}: {val:?}");

        let bw = PiezoStageParams {
            hysteresis: HysteresisFamily::BoucWen,
            ..PiezoStageParams::default()
        };
        let rec = identification_record(&bw, 10.0, seed);
        let id = identify(
            &rec.voltage_v,
            &rec.displacement_um,
            IdentifyOptions::default(),
        )
        .unwrap();
        let (v_ext, v_pi) = (
            id.validation.as_ref().unwrap().rms_pct,
            id.alternative.as_ref().unwrap().validation.rms_pct,
        );
        eprintln!("Bouc-Wen seed {seed}: validation {v_ext:.3} % with Duhem operators, {v_pi:.3} % without");
        assert_eq!(id.choice.class, ModelClass::PiDuhem, "seed {seed}");
        assert!(v_ext < 0.5 * v_pi, "seed {seed}: {v_ext} vs {v_pi}");
        let on = |class| {
            let opts = IdentifyOptions {
                class,
                ..IdentifyOptions::default()
            };
            evaluate_on_stage(&bw, seed, 10.0, 20.0, opts).unwrap()
        };
        let (pi, ext) = (on(ClassChoice::Pi), on(ClassChoice::Extended));
        eprintln!(
            "Bouc-Wen seed {seed}: held-out {:.2} / {:.2} %, feedforward {:.2} / {:.2} % (modified PI / with Duhem operators)",
            pi.held_out_pi.rms_pct, ext.held_out_pi.rms_pct, pi.feedforward_pi.rms_pct, ext.feedforward_pi.rms_pct
        );
        assert!(ext.held_out_pi.rms_pct < 0.3 * pi.held_out_pi.rms_pct);
        assert!(ext.feedforward_pi.rms_pct < 0.3 * pi.feedforward_pi.rms_pct);
        assert!(ext.feedforward_max_ratio > 2.0 * pi.feedforward_max_ratio);
    }
}

/// The strongly asymmetric Bouc–Wen stage (γ = −0.95 β): the modified PI model leaves ~8 % RMS
/// after feedforward; the Duhem extension, which validation selects, less than half of it.
#[test]
fn strongly_asymmetric_bouc_wen_stage_is_fed_forward_better_with_the_extended_class() {
    let mut hard = PiezoStageParams {
        hysteresis: HysteresisFamily::BoucWen,
        ..PiezoStageParams::default()
    };
    hard.bouc_wen.gamma_per_v = -0.019;
    let on = |class| {
        let opts = IdentifyOptions {
            class,
            ..IdentifyOptions::default()
        };
        evaluate_on_stage(&hard, 1, 10.0, 20.0, opts).unwrap()
    };
    let (pi, ext, auto) = (
        on(ClassChoice::Pi),
        on(ClassChoice::Extended),
        on(ClassChoice::Auto),
    );
    eprintln!(
        "hard Bouc-Wen: feedforward RMS {:.2} % (modified PI), {:.2} % (with Duhem operators); validation {:.2} / {:.2} %",
        pi.feedforward_pi.rms_pct,
        ext.feedforward_pi.rms_pct,
        pi.validation.as_ref().unwrap().rms_pct,
        ext.validation.as_ref().unwrap().rms_pct
    );
    assert_eq!(auto.choice.class, ModelClass::PiDuhem);
    assert!(pi.feedforward_pi.rms_pct > 5.0, "{:?}", pi.feedforward_pi);
    assert!(ext.feedforward_pi.rms_pct < 0.5 * pi.feedforward_pi.rms_pct);
}
