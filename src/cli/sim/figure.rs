//! The figures of a run in the paper's layout: positions, forces, the control signal and the
//! hysteresis loop without and with compensation (Figs 4–5, 11–18), for `teleop sim --plot`
//! and the demo's demo.png.

use std::path::Path;

use teleop_common::exit::CliResult;
use teleop_common::hysteresis::{LinearModel, ModifiedPi};
use teleop_common::metrics::Metrics;
use teleop_common::plant::PiezoStageParams;
use teleop_common::recording::{MasterRecord, SlaveRecord};
use teleop_common::signals::sawtooth;
use teleop_common::stage_records::replay_voltage;

use crate::plot::{thin, write_png, Panel, Series, BLUE_, GREEN_, ORANGE_, RED_};

/// Displacement against the desired displacement for a triangle between 10 % and 90 % of the
/// range, driven open loop through a linear inverse (the hysteresis as it is) and through the
/// PI inverse (after compensation): Figs 4(c) and 5 in one panel.
pub struct Loops {
    pub uncompensated: Vec<(f64, f64)>,
    pub compensated: Vec<(f64, f64)>,
}

pub fn hysteresis_loops(
    stage: &PiezoStageParams,
    model: &ModifiedPi,
    linear: &LinearModel,
    seed: u64,
) -> Loops {
    let t: Vec<f64> = (0..6001).map(|k| k as f64 * 1e-3).collect();
    // 10 % … 90 % of the linear model's travel over the amplifier range.
    let (lo, hi) = (
        linear.predict(stage.voltage_min_v),
        linear.predict(stage.voltage_max_v),
    );
    let (lo, hi) = (lo.max(0.0), hi);
    let desired: Vec<f64> = t
        .iter()
        .map(|&s| sawtooth(s, 0.5, lo + 0.1 * (hi - lo), lo + 0.9 * (hi - lo)))
        .collect();
    let v_lin: Vec<f64> = desired.iter().map(|&x| linear.invert(x)).collect();
    let inverse = model.inverse();
    let mut state = vec![0.0; inverse.n_play()];
    inverse.state_from_forward(&model.rest_state(model.input_offset()), &mut state);
    let v_pi = inverse.invert(&desired, &mut state);
    let run = |v: &[f64]| -> Vec<(f64, f64)> {
        let rec = replay_voltage(stage, &t, v, seed);
        desired
            .iter()
            .copied()
            .zip(rec.displacement_um)
            .skip(2000)
            .collect()
    };
    Loops {
        uncompensated: run(&v_lin),
        compensated: run(&v_pi),
    }
}

/// The run's figure: positions, forces, control signal, hysteresis loops, and the stabiliser
/// (`stabilizer` names it; its b̄m, the force feedback gain and the energy it dissipated, with
/// the transparency figures of `metrics` in the panel's title).
pub fn plot_run(
    path: &Path,
    slave: &[SlaveRecord],
    master: &[MasterRecord],
    loops: &Loops,
    title: &str,
    stabilizer: &str,
    metrics: &Metrics,
) -> CliResult {
    let sp =
        |f: &dyn Fn(&SlaveRecord) -> f64| thin(slave.iter().map(|r| (r.t_s, f(r))).collect(), 4000);
    let mp = |f: &dyn Fn(&MasterRecord) -> f64| {
        thin(master.iter().map(|r| (r.t_s, f(r))).collect(), 4000)
    };
    let positions = format!("Master/slave positions: {title}");
    let figure = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    let stab_title = format!(
        "Stabiliser {stabilizer}: drag {} N, force tracking {} N RMS",
        figure(metrics.drag_n),
        figure(metrics.force_tracking_rmse_n)
    );
    let panels = [
        Panel {
            title: &positions,
            x_label: "t (s)",
            y_label: "position (um)",
            series: vec![
                Series {
                    label: "kp·θm^d (slave reference)",
                    color: BLUE_,
                    points: sp(&|r| r.x_ref_um),
                },
                Series {
                    label: "x_s (slave)",
                    color: ORANGE_,
                    points: sp(&|r| r.x_s_um),
                },
            ],
        },
        Panel {
            title: "Master/slave forces at the handle",
            x_label: "t (s)",
            y_label: "force (N)",
            series: vec![
                Series {
                    label: "F_h (operator)",
                    color: BLUE_,
                    points: mp(&|r| r.f_h_n),
                },
                Series {
                    label: "kf·F_e^d (reflected)",
                    color: RED_,
                    points: mp(&|r| r.reflected_n),
                },
            ],
        },
        Panel {
            title: "Slave control signal",
            x_label: "t (s)",
            y_label: "drive voltage (V)",
            series: vec![Series {
                label: "v (SMBIC)",
                color: GREEN_,
                points: sp(&|r| r.voltage_v),
            }],
        },
        Panel {
            title: "Hysteresis without / with inverse-PI compensation",
            x_label: "desired displacement (um)",
            y_label: "displacement (um)",
            series: vec![
                Series {
                    label: "linear inverse (uncompensated)",
                    color: RED_,
                    points: loops.uncompensated.clone(),
                },
                Series {
                    label: "inverse PI (compensated)",
                    color: BLUE_,
                    points: loops.compensated.clone(),
                },
            ],
        },
        Panel {
            title: &stab_title,
            x_label: "t (s)",
            y_label: "b̄m (N·m·s/rad), feedback gain (0–1)",
            series: vec![
                Series {
                    label: "b̄m rendered",
                    color: BLUE_,
                    points: mp(&|r| r.bm_n_m_s_per_rad),
                },
                Series {
                    label: "force feedback gain",
                    color: ORANGE_,
                    points: mp(&|r| r.feedback),
                },
            ],
        },
        Panel {
            title: "Energy the master's damping dissipated",
            x_label: "t (s)",
            y_label: "energy (J)",
            series: vec![Series {
                label: "stabiliser energy",
                color: GREEN_,
                points: mp(&|r| r.damper_energy_j),
            }],
        },
    ];
    write_png(path, &panels, 2, 1600, 1500)
}
