//! Open-loop records of the simulated stage: the paper's identification experiment and the
//! held-out validation input, sampled like a data-acquisition board would.

use crate::plant::{PiezoStage, PiezoStageParams};
use crate::signals::{multisine, sawtooth};

/// A voltage/displacement record: time (s), drive voltage (V), measured displacement (µm).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StageRecord {
    pub t_s: Vec<f64>,
    pub voltage_v: Vec<f64>,
    pub displacement_um: Vec<f64>,
}

/// Drives the stage open loop with the voltage `drive(t)` for `seconds` and samples it at
/// `sample_rate_hz`. The stage itself is stepped at `sample_rate_hz × oversample` with the
/// input evaluated there, so the analogue drive is smooth and the record sees the stage's
/// dynamics as well as its hysteresis.
pub fn open_loop_record(
    params: &PiezoStageParams,
    drive: impl Fn(f64) -> f64,
    seconds: f64,
    sample_rate_hz: f64,
    oversample: usize,
    seed: u64,
) -> StageRecord {
    let mut stage = PiezoStage::new(params.clone(), seed);
    stage.set_voltage(drive(0.0));
    let samples = (seconds * sample_rate_hz).round() as usize + 1;
    let oversample = oversample.max(1);
    let dt = 1.0 / (sample_rate_hz * oversample as f64);
    let mut rec = StageRecord::default();
    for k in 0..samples {
        let t = k as f64 / sample_rate_hz;
        rec.t_s.push(t);
        rec.voltage_v.push(stage.voltage_v());
        rec.displacement_um.push(stage.measure_um());
        for j in 0..oversample {
            stage.advance_free(dt);
            stage.set_voltage(drive(t + (j + 1) as f64 * dt));
        }
    }
    rec
}

/// Internal oversampling of the generated records (stage stepped at 10 kHz for 1 kHz data).
pub const OVERSAMPLE: usize = 10;
/// Sample rate of the generated records.
pub const RECORD_RATE_HZ: f64 = 1000.0;

/// The paper's identification record (§3.5): 100 V peak-to-peak sawtooth at 0.5 Hz.
pub fn identification_record(params: &PiezoStageParams, seconds: f64, seed: u64) -> StageRecord {
    let (lo, hi) = (params.voltage_min_v, params.voltage_max_v);
    let hi = lo + (hi - lo).min(100.0);
    open_loop_record(
        params,
        |t| sawtooth(t, 0.5, lo, hi),
        seconds,
        RECORD_RATE_HZ,
        OVERSAMPLE,
        seed,
    )
}

/// The held-out validation record: decaying two-tone input with minor loops, from rest.
pub fn validation_record(params: &PiezoStageParams, seconds: f64, seed: u64) -> StageRecord {
    let (lo, hi) = (params.voltage_min_v, params.voltage_max_v);
    let hi = lo + (hi - lo).min(100.0);
    open_loop_record(
        params,
        |t| multisine(t, lo, hi, 8.0, 0.3),
        seconds,
        RECORD_RATE_HZ,
        OVERSAMPLE,
        seed,
    )
}

/// Replays a sampled voltage sequence (linear interpolation between samples) on the stage,
/// starting from rest, and records it at the same instants.
pub fn replay_voltage(
    params: &PiezoStageParams,
    t_s: &[f64],
    voltage_v: &[f64],
    seed: u64,
) -> StageRecord {
    let n = t_s.len().min(voltage_v.len());
    if n == 0 {
        return StageRecord::default();
    }
    let t0 = t_s[0];
    let interp = |t: f64| {
        let t = t + t0;
        let i = t_s[..n].partition_point(|&x| x <= t);
        if i == 0 {
            voltage_v[0]
        } else if i >= n {
            voltage_v[n - 1]
        } else {
            let (ta, tb) = (t_s[i - 1], t_s[i]);
            let a = if tb > ta { (t - ta) / (tb - ta) } else { 1.0 };
            voltage_v[i - 1] + a * (voltage_v[i] - voltage_v[i - 1])
        }
    };
    let duration = t_s[n - 1] - t0;
    let rate = if duration > 0.0 {
        (n - 1) as f64 / duration
    } else {
        RECORD_RATE_HZ
    };
    let mut rec = open_loop_record(params, interp, duration, rate, OVERSAMPLE, seed);
    rec.t_s.iter_mut().for_each(|t| *t += t0);
    rec.t_s.truncate(n);
    rec.voltage_v.truncate(n);
    rec.displacement_um.truncate(n);
    rec
}
