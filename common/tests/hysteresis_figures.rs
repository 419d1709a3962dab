//! The identification and feedforward figures the README quotes, checked against the targets:
//! on the simulated stage (whose hysteresis is not a PI model) and on the real record.

#[path = "../../tests/prerequisite.rs"]
mod prerequisite;

use std::path::PathBuf;

use teleop_common::hysteresis::evaluation::evaluate_split;
use teleop_common::hysteresis::IdentifyOptions;
use teleop_common::plant::PiezoStageParams;
use teleop_common::stage_identification::evaluate_on_stage;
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

#[test]
fn real_record_fits_and_generalises_to_its_second_half() {
    let path = real_data_dir().join("Model_Vi_Do.dat");
    let Ok(text) = std::fs::read_to_string(&path) else {
        prerequisite::skip(
            "data",
            "real_record_fits_and_generalises_to_its_second_half",
            &format!(
                "{} is absent (set TELEOP_REAL_DATA to the folder holding Model_Vi_Do.dat)",
                path.display()
            ),
        );
        return;
    };
    let t = Table::parse(&text).unwrap();
    let v = t.column(&ColumnRef::Index(1)).unwrap();
    let x = t.column(&ColumnRef::Index(5)).unwrap();
    let ev = evaluate_split(v, x, IdentifyOptions::default()).unwrap();
    eprintln!(
        "real record: whole fit RMS {:.2} % of range; second half (trained on the first) RMS {:.2} %, max {:.2} %; linear RMS {:.2} %",
        ev.whole_fit.rms_pct, ev.second_half.rms_pct, ev.second_half.max_pct, ev.second_half_linear.rms_pct
    );
    assert!(ev.whole_fit.rms_pct < 1.5, "{:?}", ev.whole_fit);
    assert!(ev.second_half.rms_pct < 1.5, "{:?}", ev.second_half);
    assert!(ev.second_half.rms_pct < ev.second_half_linear.rms_pct / 4.0);
}
