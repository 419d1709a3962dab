//! The analysis of a complete record into the slave's calibration: the sensor noise of the hold,
//! the modified PI model and the mean gain of the sawtooth, the output-error fit at every
//! operating point and its medians, then the gain rule.

use super::file::SlaveCalibration;
use super::fit::{fit_segment, median, sensor_noise, spread_pct, PointFit, Segment, StageFit};
use super::plan::{PhaseKind, Plan};
use super::record::{times, Row};
use super::rule::{gain_rule, AnalysisInputs, CalibrationError};
use crate::hysteresis::{identify, FitReport, LinearModel};

/// The analysis of a complete record into the slave's calibration.
pub fn analyse(
    plan: &Plan,
    rows: &[Row],
    inp: &AnalysisInputs,
    rig: &str,
    amplifier_range_v: (f64, f64),
) -> Result<SlaveCalibration, CalibrationError> {
    let t = times(rows);
    let of = |kind: PhaseKind| -> Vec<usize> {
        (0..rows.len())
            .filter(|&i| plan.phases[rows[i].phase].kind == kind)
            .collect()
    };
    // Sensor noise: the hold's first differences (insensitive to creep), /√2.
    let hold: Vec<f64> = of(PhaseKind::Noise)
        .iter()
        .filter_map(|&i| rows[i].reply.map(|r| r.x_um))
        .collect();
    if hold.len() < 10 {
        return Err(CalibrationError::Record(
            "too few answers during the noise hold".into(),
        ));
    }
    let noise = sensor_noise(&hold);

    // The sawtooth at 1 kHz: the voltage applied for command i, against the position the
    // answer to command i+1 measured (the result of i, held).
    let saw = of(PhaseKind::Sawtooth);
    let every = (plan.rate_hz / crate::stage_records::RECORD_RATE_HZ)
        .round()
        .max(1.0) as usize;
    let (mut v, mut x) = (vec![], vec![]);
    for (n, &i) in saw.iter().enumerate() {
        if n % every != 0 || i + 1 >= rows.len() {
            continue;
        }
        if let (Some(a), Some(b)) = (rows[i].reply, rows[i + 1].reply) {
            v.push(a.applied_v);
            x.push(b.x_um);
        }
    }
    if v.len() < 100 {
        return Err(CalibrationError::Record(
            "too few answers during the sawtooth".into(),
        ));
    }
    let id =
        identify(&v, &x, inp.identify).map_err(|e| CalibrationError::Identify(e.to_string()))?;
    let model = id.model;
    let lin = LinearModel::fit(&v, &x)
        .ok_or_else(|| CalibrationError::Record("the sawtooth's voltage is constant".into()))?;
    let travel = crate::hysteresis::identify::span(&x);
    let fit = FitReport::new(
        &x,
        &model.predict(&v, &mut model.rest_state(id.start_level)),
        Some(travel),
    );

    // The small-signal segments, one per operating point.
    let mut points = vec![];
    for (pi, ph) in plan.phases.iter().enumerate() {
        if ph.kind != PhaseKind::SmallSignal {
            continue;
        }
        let idx: Vec<usize> = (0..rows.len()).filter(|&i| rows[i].phase == pi).collect();
        let centre = 0.5 * (ph.from_v + ph.to_v);
        let seg = Segment {
            point_v: centre,
            t_s: idx.iter().map(|&i| t[i]).collect(),
            u_v: idx
                .iter()
                .map(|&i| rows[i].reply.map_or(rows[i].command_v, |r| r.applied_v) - centre)
                .collect(),
            x_um: idx
                .iter()
                .map(|&i| rows[i].reply.map_or(f64::NAN, |r| r.x_um))
                .collect(),
        };
        if let Some(p) = fit_segment(&seg) {
            points.push(p);
        }
    }
    if points.is_empty() {
        return Err(CalibrationError::Record(
            "no small-signal segment could be fitted".into(),
        ));
    }
    let col = |f: fn(&PointFit) -> f64| points.iter().map(f).collect::<Vec<f64>>();
    let (fs, zs, gs) = (
        col(|p| p.resonance_hz),
        col(|p| p.damping_ratio),
        col(|p| p.small_signal_gain_um_per_v),
    );
    let (f_hz, zeta, g_ss) = (median(fs.clone()), median(zs.clone()), median(gs.clone()));
    let mut ages: Vec<usize> = points.iter().map(|p| p.sensor_age_periods).collect();
    ages.sort_unstable();
    let age = ages[ages.len() / 2];
    let worst_fit = points.iter().map(|p| p.fit_pct).fold(100.0, f64::min);
    let (sf, sz, sg) = (
        spread_pct(&fs, f_hz),
        spread_pct(&zs, zeta),
        spread_pct(&gs, g_ss),
    );
    let stage = StageFit {
        gain_um_per_v: lin.gain,
        model_rms_pct: fit.rms,
        model_max_pct: fit.max,
        travel_um: travel,
        small_signal_gain_um_per_v: g_ss,
        resonance_hz: f_hz,
        damping_ratio: zeta,
        sensor_age_periods: age,
        resonance_spread_pct: sf,
        damping_spread_pct: sz,
        small_signal_gain_spread_pct: sg,
        fit_pct: worst_fit,
        sensor_noise_um: noise,
        confidence: (worst_fit / 100.0 * (1.0 - sf.max(sz) / 100.0)).clamp(0.0, 1.0),
        points,
    };
    let (nominal, control, margins) = gain_rule(inp, &stage, lin.gain)?;
    Ok(SlaveCalibration {
        rig: rig.to_string(),
        amplifier_range_v,
        stage,
        nominal,
        control,
        margins,
        model: serde_json::from_str(&model.to_json(None)).unwrap_or_default(),
    })
}
