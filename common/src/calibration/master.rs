//! On-rig calibration of a master device (`teleop calibrate --role master`), the pure part:
//! the experiment's plan (a hold with no torque, then PRBS bursts of motor torque, each
//! followed by a hold), the checks of every answer, the analysis of the record (per burst an
//! output-error fit of `j θ̈ + b θ̇ + k θ = u` with the hand off the handle, the medians and
//! their spread, the encoder's and the load cell's noise) and the rule that makes the fit the
//! controller's `[master.nominal]`. The I/O (the udp driver, the loop, the CSV) is the CLI's.

use serde::{Deserialize, Serialize};

use super::excitation::prbs15;
use super::fit::{fit_segment_in, median, spread_pct, Segment};
use super::schedule::{phase_at, plan_end_s, plan_ticks, Timed};
use crate::checks;
use crate::controller::MasterModel;

/// The `[calibration.master]` section: the master experiment and its safety limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MasterCalibrationParams {
    /// Hold with no torque at the start (s): the handle must be still (nobody holds it) by its
    /// end, and its record gives the encoder's and the load cell's noise.
    pub still_s: f64,
    /// The handle counts as still when it moved less than this over the hold's last 0.2 s
    /// (rad/s, mean speed).
    pub still_max_rad_s: f64,
    /// One PRBS burst of ±amplitude per entry (N·m), each `excite_s` long with a bit every
    /// `prbs_bit_periods` control periods, then `settle_s` of no torque.
    pub torque_amplitudes_n_m: Vec<f64>,
    pub excite_s: f64,
    pub settle_s: f64,
    pub prbs_bit_periods: usize,
    /// Abort when the encoder reads beyond ± this (rad).
    pub angle_limit_rad: f64,
    /// Abort when the load cell reads beyond ± this (N): a hand is on the handle.
    pub handle_force_max_n: f64,
    /// Abort after this many missing replies in a row.
    pub max_missed_in_a_row: u32,
    /// Slew of the torque's ramp to 0 on an abort (N·m/s).
    pub ramp_n_m_per_s: f64,
    /// The fit's search ranges: resonance `√(k/j)/2π` (Hz) and damping ratio (below 1).
    pub resonance_min_hz: f64,
    pub resonance_max_hz: f64,
    pub damping_ratio_min: f64,
    pub damping_ratio_max: f64,
}

impl Default for MasterCalibrationParams {
    fn default() -> Self {
        MasterCalibrationParams {
            still_s: 2.0,
            still_max_rad_s: 0.05,
            torque_amplitudes_n_m: vec![0.002, 0.003, 0.004],
            excite_s: 6.0,
            settle_s: 2.0,
            prbs_bit_periods: 20,
            angle_limit_rad: 1.5,
            handle_force_max_n: 0.05,
            max_missed_in_a_row: 50,
            ramp_n_m_per_s: 0.05,
            resonance_min_hz: 0.1,
            resonance_max_hz: 30.0,
            damping_ratio_min: 0.01,
            damping_ratio_max: 0.99,
        }
    }
}

impl MasterCalibrationParams {
    pub fn validate(&self) -> Result<(), String> {
        checks::positive(&[
            ("still_s", self.still_s),
            ("still_max_rad_s", self.still_max_rad_s),
            ("excite_s", self.excite_s),
            ("angle_limit_rad", self.angle_limit_rad),
            ("handle_force_max_n", self.handle_force_max_n),
            ("ramp_n_m_per_s", self.ramp_n_m_per_s),
            ("resonance_min_hz", self.resonance_min_hz),
            ("damping_ratio_min", self.damping_ratio_min),
        ])?;
        checks::non_negative(&[("settle_s", self.settle_s)])?;
        if self.torque_amplitudes_n_m.is_empty()
            || self
                .torque_amplitudes_n_m
                .iter()
                .any(|a| !(a.is_finite() && *a > 0.0))
        {
            return Err("torque_amplitudes_n_m: at least one positive torque".into());
        }
        if self.prbs_bit_periods == 0 {
            return Err("prbs_bit_periods must be at least 1".into());
        }
        if self.resonance_max_hz <= self.resonance_min_hz || self.resonance_max_hz.is_nan() {
            return Err("resonance_max_hz must be above resonance_min_hz".into());
        }
        if self.damping_ratio_max <= self.damping_ratio_min
            || self.damping_ratio_max >= 1.0
            || self.damping_ratio_max.is_nan()
        {
            return Err(
                "damping_ratio_max must be above damping_ratio_min and below 1 (the fit's model is underdamped)"
                    .into(),
            );
        }
        Ok(())
    }
}

/// What a phase of the master experiment does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum MasterPhaseKind {
    /// No torque: the handle must come to rest; the noise is measured.
    Still,
    /// PRBS of motor torque.
    Excite,
    /// No torque after a burst (its record belongs to the burst's fit).
    Settle,
}

impl MasterPhaseKind {
    pub fn name(self) -> &'static str {
        match self {
            MasterPhaseKind::Still => "still (no torque)",
            MasterPhaseKind::Excite => "torque PRBS",
            MasterPhaseKind::Settle => "settle (no torque)",
        }
    }
}

/// One phase: from `start_s` for `duration_s`, the torque within ±`amplitude_n_m`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MasterPhase {
    pub kind: MasterPhaseKind,
    pub start_s: f64,
    pub duration_s: f64,
    pub amplitude_n_m: f64,
}

impl Timed for MasterPhase {
    fn start_and_duration_s(&self) -> (f64, f64) {
        (self.start_s, self.duration_s)
    }
}

/// The master experiment: every phase and the torque at every control period.
#[derive(Debug, Clone)]
pub struct MasterPlan {
    pub phases: Vec<MasterPhase>,
    pub rate_hz: f64,
    bit_periods: usize,
    prbs: Vec<bool>,
}

impl MasterPlan {
    /// The plan at the master's `rate_hz`; every torque within the motor's `torque_limit_n_m`
    /// or refused.
    pub fn new(
        p: &MasterCalibrationParams,
        torque_limit_n_m: f64,
        rate_hz: f64,
    ) -> Result<MasterPlan, String> {
        p.validate()?;
        if let Some(a) = p
            .torque_amplitudes_n_m
            .iter()
            .find(|a| **a > torque_limit_n_m)
        {
            return Err(format!(
                "torque_amplitudes_n_m: {a} N·m exceeds the motor's torque_limit_n_m = {torque_limit_n_m} N·m"
            ));
        }
        let mut phases = vec![];
        let mut t = 0.0;
        let mut push = |kind, duration_s: f64, amplitude_n_m| {
            phases.push(MasterPhase {
                kind,
                start_s: t,
                duration_s,
                amplitude_n_m,
            });
            t += duration_s;
        };
        push(MasterPhaseKind::Still, p.still_s, 0.0);
        for &a in &p.torque_amplitudes_n_m {
            push(MasterPhaseKind::Excite, p.excite_s, a);
            push(MasterPhaseKind::Settle, p.settle_s, 0.0);
        }
        Ok(MasterPlan {
            phases,
            rate_hz,
            bit_periods: p.prbs_bit_periods,
            prbs: prbs15(),
        })
    }

    pub fn duration_s(&self) -> f64 {
        plan_end_s(&self.phases)
    }

    /// Control periods of the whole plan (it ends with a command of no torque).
    pub fn ticks(&self) -> usize {
        plan_ticks(self.duration_s(), self.rate_hz)
    }

    /// The phase (index) and the torque of control period `k` (N·m).
    pub fn command(&self, k: usize) -> (usize, f64) {
        let (i, t) = phase_at(&self.phases, self.rate_hz, k);
        let ph = &self.phases[i];
        if ph.kind != MasterPhaseKind::Excite || t >= ph.start_s + ph.duration_s - 1e-12 {
            return (i, 0.0);
        }
        let local = ((t - ph.start_s) * self.rate_hz).round() as usize;
        // Each burst its own stretch of the sequence.
        let n = (local / self.bit_periods + 4099 * i) % self.prbs.len();
        (
            i,
            if self.prbs[n] {
                ph.amplitude_n_m
            } else {
                -ph.amplitude_n_m
            },
        )
    }
}

/// One control period of the master record: the torque sent, and the rig's answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MasterRow {
    pub phase: usize,
    /// When the command was sent (node's clock, s from the start).
    pub node_time_s: f64,
    pub command_n_m: f64,
    pub reply: Option<MasterReply>,
}

/// The answer: when the rig measured (its clock, s; `None`: it reports none), the encoder
/// angle and the load cell, measured on the command's arrival, before it is applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MasterReply {
    pub rig_time_s: Option<f64>,
    pub theta_rad: f64,
    pub f_h_n: f64,
}

/// Why the experiment must stop, checked on every answer: the angle beyond its limit, or a
/// force on the handle (somebody holds it). The master packets carry no applied torque, so
/// saturation is excluded by the plan (every torque within the motor's limit).
pub fn check_master_reply(p: &MasterCalibrationParams, r: &MasterReply) -> Result<(), String> {
    if r.theta_rad.abs() > p.angle_limit_rad {
        return Err(format!(
            "the handle is at {:.4} rad, beyond angle_limit_rad = ±{} rad",
            r.theta_rad, p.angle_limit_rad
        ));
    }
    if r.f_h_n.abs() > p.handle_force_max_n {
        return Err(format!(
            "the load cell reads {:.4} N, beyond handle_force_max_n = ±{} N: let go of the handle",
            r.f_h_n, p.handle_force_max_n
        ));
    }
    Ok(())
}

/// Whether the handle is still at the end of the `Still` phase: its mean speed over the
/// last 0.2 s of `rows` (answers only) below `still_max_rad_s`. `Err` says how fast it moves.
pub fn check_still(p: &MasterCalibrationParams, rows: &[MasterRow]) -> Result<(), String> {
    let answered: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| r.reply.map(|a| (r.node_time_s, a.theta_rad)))
        .collect();
    let Some(&(t1, th1)) = answered.last() else {
        return Err("no answer during the hold with no torque".into());
    };
    let Some(&(t0, th0)) = answered.iter().find(|(t, _)| *t >= t1 - 0.2) else {
        return Err("no answer during the hold with no torque".into());
    };
    let speed = if t1 > t0 {
        (th1 - th0).abs() / (t1 - t0)
    } else {
        0.0
    };
    if speed > p.still_max_rad_s {
        return Err(format!(
            "the handle still moves at {speed:.3} rad/s with no torque (still_max_rad_s = {}): let go of it and let it come to rest",
            p.still_max_rad_s
        ));
    }
    Ok(())
}

/// The fit of one burst (with the hold after it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BurstFit {
    pub amplitude_n_m: f64,
    pub inertia_kg_m2: f64,
    pub damping_n_m_s_per_rad: f64,
    pub stiffness_n_m_per_rad: f64,
    pub resonance_hz: f64,
    pub damping_ratio: f64,
    /// Periods by which the reported angle lags the command's arrival.
    pub sensor_age_periods: usize,
    /// `100·(1 − ‖residual‖/‖θ − mean θ‖)` (NRMSE fit) and the variance accounted for, %.
    pub fit_pct: f64,
    pub vaf_pct: f64,
}

/// What the experiment found about the device.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceFit {
    /// Medians over the bursts: Ĵ, b̂, k̂ and the resonance and damping ratio they make.
    pub inertia_kg_m2: f64,
    pub damping_n_m_s_per_rad: f64,
    pub stiffness_n_m_per_rad: f64,
    pub resonance_hz: f64,
    pub damping_ratio: f64,
    pub sensor_age_periods: usize,
    /// The confidence of each figure: the largest deviation of one burst's estimate from the
    /// median (%).
    pub inertia_spread_pct: f64,
    pub damping_spread_pct: f64,
    pub stiffness_spread_pct: f64,
    /// The worst burst's fit and variance accounted for (%).
    pub fit_pct: f64,
    pub vaf_pct: f64,
    /// Encoder noise (rad, standard deviation of the still hold's first differences over √2;
    /// 0 for an encoder that does not flicker) and its smallest step seen (rad; 0: none).
    pub encoder_noise_rad: f64,
    pub encoder_step_rad: f64,
    /// Load cell: standard deviation and mean over the still hold (N).
    pub force_noise_n: f64,
    pub force_offset_n: f64,
    /// 0–1: the worst fit over 100 times one minus the largest spread.
    pub confidence: f64,
    pub bursts: Vec<BurstFit>,
}

/// The master's part of a calibration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MasterCalibration {
    pub rig: String,
    pub device: DeviceFit,
    /// The controller's model: `[master.nominal]` with this calibration (the rule).
    pub nominal: MasterModel,
}

impl MasterCalibration {
    pub fn validate(&self) -> Result<(), String> {
        checks::in_section("master.nominal", self.nominal.validate())?;
        checks::in_section(
            "master.device",
            checks::positive(&[
                ("inertia_kg_m2", self.device.inertia_kg_m2),
                ("resonance_hz", self.device.resonance_hz),
            ]),
        )
    }

    /// The controller with this calibration: `[master.nominal]` is the file's; the desired
    /// impedance, the gains and the stabiliser stay the configured design.
    pub fn apply(&self, nominal: &mut MasterModel) {
        *nominal = self.nominal;
    }
}

/// The record's times on one clock: the rig's where it answered with a time, elsewhere the
/// node's plus the median offset (the node's alone if the rig's steps back).
fn master_times(rows: &[MasterRow]) -> Vec<f64> {
    let offset = median(
        rows.iter()
            .filter_map(|r| {
                r.reply
                    .and_then(|p| p.rig_time_s)
                    .map(|t| t - r.node_time_s)
            })
            .collect(),
    );
    let offset = if offset.is_finite() { offset } else { 0.0 };
    let out: Vec<f64> = rows
        .iter()
        .map(|r| {
            r.reply
                .and_then(|p| p.rig_time_s)
                .unwrap_or(r.node_time_s + offset)
        })
        .collect();
    if out.windows(2).any(|w| w[1] <= w[0]) {
        return rows.iter().map(|r| r.node_time_s).collect();
    }
    out
}

/// The analysis of a complete record into the master's calibration. The rule: `[master.nominal]`
/// becomes the medians Ĵ, b̂, k̂; the lever arm stays `lever_arm_m` (the configured one: with
/// the hand off, the experiment cannot tell the force scale).
pub fn analyse_master(
    plan: &MasterPlan,
    rows: &[MasterRow],
    p: &MasterCalibrationParams,
    lever_arm_m: f64,
    rig: &str,
) -> Result<MasterCalibration, String> {
    let t = master_times(rows);
    // Noise: the still hold's second half (the handle at rest).
    let still: Vec<MasterReply> = rows
        .iter()
        .filter(|r| {
            let ph = &plan.phases[r.phase];
            ph.kind == MasterPhaseKind::Still && r.node_time_s >= ph.start_s + 0.5 * ph.duration_s
        })
        .filter_map(|r| r.reply)
        .collect();
    if still.len() < 10 {
        return Err("too few answers during the hold with no torque".into());
    }
    let stats = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64).sqrt();
        (m, sd)
    };
    let f: Vec<f64> = still.iter().map(|r| r.f_h_n).collect();
    let (force_offset_n, force_noise_n) = stats(&f);
    let d: Vec<f64> = still
        .windows(2)
        .map(|w| w[1].theta_rad - w[0].theta_rad)
        .collect();
    let encoder_noise_rad = stats(&d).1 / std::f64::consts::SQRT_2;
    let encoder_step_rad = d
        .iter()
        .map(|x| x.abs())
        .filter(|x| *x > 0.0)
        .fold(f64::INFINITY, f64::min);
    let encoder_step_rad = if encoder_step_rad.is_finite() {
        encoder_step_rad
    } else {
        0.0
    };

    // One segment per burst: the burst and the hold after it.
    let mut bursts = vec![];
    for (pi, ph) in plan.phases.iter().enumerate() {
        if ph.kind != MasterPhaseKind::Excite {
            continue;
        }
        let idx: Vec<usize> = (0..rows.len())
            .filter(|&i| {
                rows[i].phase == pi
                    || (rows[i].phase == pi + 1
                        && plan.phases[pi + 1].kind == MasterPhaseKind::Settle)
            })
            .collect();
        let seg = Segment {
            point_v: ph.amplitude_n_m,
            t_s: idx.iter().map(|&i| t[i]).collect(),
            u_v: idx.iter().map(|&i| rows[i].command_n_m).collect(),
            x_um: idx
                .iter()
                .map(|&i| rows[i].reply.map_or(f64::NAN, |r| r.theta_rad))
                .collect(),
        };
        let Some((fit, unexplained)) = fit_segment_in(
            &seg,
            (p.resonance_min_hz, p.resonance_max_hz),
            (p.damping_ratio_min, p.damping_ratio_max),
        ) else {
            continue;
        };
        // θ'' + 2ζω θ' + ω² θ = ω² g u with g = 1/k: k = 1/g, j = k/ω², b = 2ζω j.
        let g = fit.small_signal_gain_um_per_v;
        if !(g.is_finite() && g > 0.0) {
            continue;
        }
        let w = std::f64::consts::TAU * fit.resonance_hz;
        let k = 1.0 / g;
        let j = k / (w * w);
        bursts.push(BurstFit {
            amplitude_n_m: ph.amplitude_n_m,
            inertia_kg_m2: j,
            damping_n_m_s_per_rad: 2.0 * fit.damping_ratio * w * j,
            stiffness_n_m_per_rad: k,
            resonance_hz: fit.resonance_hz,
            damping_ratio: fit.damping_ratio,
            sensor_age_periods: fit.sensor_age_periods,
            fit_pct: fit.fit_pct,
            vaf_pct: 100.0 * (1.0 - unexplained),
        });
    }
    if bursts.is_empty() {
        return Err("no torque burst could be fitted".into());
    }
    let col = |f: fn(&BurstFit) -> f64| bursts.iter().map(f).collect::<Vec<f64>>();
    let (js, bs, ks) = (
        col(|b| b.inertia_kg_m2),
        col(|b| b.damping_n_m_s_per_rad),
        col(|b| b.stiffness_n_m_per_rad),
    );
    let (j, b, k) = (median(js.clone()), median(bs.clone()), median(ks.clone()));
    let (sj, sb, sk) = (spread_pct(&js, j), spread_pct(&bs, b), spread_pct(&ks, k));
    let mut ages: Vec<usize> = bursts.iter().map(|b| b.sensor_age_periods).collect();
    ages.sort_unstable();
    let worst_fit = bursts.iter().map(|b| b.fit_pct).fold(100.0, f64::min);
    let worst_vaf = bursts.iter().map(|b| b.vaf_pct).fold(100.0, f64::min);
    let w = (k / j).sqrt();
    let device = DeviceFit {
        inertia_kg_m2: j,
        damping_n_m_s_per_rad: b,
        stiffness_n_m_per_rad: k,
        resonance_hz: w / std::f64::consts::TAU,
        damping_ratio: b / (2.0 * (k * j).sqrt()),
        sensor_age_periods: ages[ages.len() / 2],
        inertia_spread_pct: sj,
        damping_spread_pct: sb,
        stiffness_spread_pct: sk,
        fit_pct: worst_fit,
        vaf_pct: worst_vaf,
        encoder_noise_rad,
        encoder_step_rad,
        force_noise_n,
        force_offset_n,
        confidence: (worst_fit / 100.0 * (1.0 - sj.max(sb).max(sk) / 100.0)).clamp(0.0, 1.0),
        bursts,
    };
    let nominal = MasterModel {
        inertia_kg_m2: j,
        damping_n_m_s_per_rad: b,
        stiffness_n_m_per_rad: k,
        lever_arm_m,
    };
    nominal
        .validate()
        .map_err(|e| format!("the fitted device is not a device: {e}"))?;
    Ok(MasterCalibration {
        rig: rig.to_string(),
        device,
        nominal,
    })
}

/// The plan run in-process against the simulated device with the hand off the handle,
/// answering as a udp rig does (measure on the command's arrival, answer, then apply): the
/// record `teleop calibrate --role master` would take of that device, on a perfect clock.
pub fn record_on_simulated_master(
    plan: &MasterPlan,
    device: &crate::plant::MasterDeviceParams,
    seed: u64,
) -> Vec<MasterRow> {
    use crate::driver::{Hardware, MasterDriver, SimMaster};
    let dt = 1.0 / plan.rate_hz;
    let mut rig = SimMaster::without_operator(device, seed);
    (0..plan.ticks())
        .map(|k| {
            let (phase, u) = plan.command(k);
            let s = rig.read(dt).unwrap_or_default();
            let _ = rig.write(u);
            let t = k as f64 * dt;
            MasterRow {
                phase,
                node_time_s: t,
                command_n_m: u,
                reply: Some(MasterReply {
                    rig_time_s: Some(t),
                    theta_rad: s.theta_rad,
                    f_h_n: s.f_h_n,
                }),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::MasterDeviceParams;

    #[test]
    fn the_default_plan_is_short_and_within_the_torque_limit() {
        let p = MasterCalibrationParams::default();
        let plan = MasterPlan::new(&p, 5.0, 1000.0).unwrap();
        assert!(plan.duration_s() <= 60.0, "{}", plan.duration_s());
        let mut saw = (false, false);
        for k in 0..plan.ticks() {
            let (ph, u) = plan.command(k);
            let a = plan.phases[ph].amplitude_n_m;
            assert!(u.abs() <= a + 1e-15);
            if plan.phases[ph].kind != MasterPhaseKind::Excite {
                assert_eq!(u, 0.0);
            }
            saw.0 |= u > 0.0;
            saw.1 |= u < 0.0;
        }
        assert!(saw.0 && saw.1);
        assert_eq!(plan.command(plan.ticks() - 1).1, 0.0, "ends with no torque");
        assert!(MasterPlan::new(&p, 0.001, 1000.0)
            .unwrap_err()
            .contains("torque_limit_n_m"));
    }

    /// The fit recovers Ĵ, b̂, k̂ of a device 25 % heavier, 40 % more damped and 20 % softer
    /// than the nominal, through the 20-bit encoder and the load cell's noise (seeded):
    /// within 3 % each, the fit above 99 %.
    #[test]
    fn the_master_fit_recovers_an_off_nominal_device() {
        let p = MasterCalibrationParams::default();
        let plan = MasterPlan::new(&p, 5.0, 1000.0).unwrap();
        let dev = MasterDeviceParams {
            inertia_kg_m2: 2.5e-4,
            damping_n_m_s_per_rad: 1.4e-3,
            stiffness_n_m_per_rad: 0.008,
            ..MasterDeviceParams::default()
        };
        for seed in [1, 2] {
            let rows = record_on_simulated_master(&plan, &dev, seed);
            let cal = analyse_master(&plan, &rows, &p, 0.1, "sim").unwrap();
            let n = cal.nominal;
            let close = |got: f64, want: f64| (got / want - 1.0).abs() < 0.03;
            assert!(close(n.inertia_kg_m2, 2.5e-4), "{:?}", cal.device);
            assert!(close(n.damping_n_m_s_per_rad, 1.4e-3), "{:?}", cal.device);
            assert!(close(n.stiffness_n_m_per_rad, 0.008), "{:?}", cal.device);
            assert_eq!(n.lever_arm_m, 0.1);
            assert!(cal.device.fit_pct > 99.0, "{:?}", cal.device);
            assert!(
                (cal.device.force_noise_n / dev.force_noise_n - 1.0).abs() < 0.2,
                "{:?}",
                cal.device
            );
            assert!(cal.device.confidence > 0.9, "{:?}", cal.device);
        }
    }

    #[test]
    fn the_checks_stop_on_the_angle_and_a_hand() {
        let p = MasterCalibrationParams::default();
        let r = |theta_rad, f_h_n| MasterReply {
            rig_time_s: None,
            theta_rad,
            f_h_n,
        };
        assert!(check_master_reply(&p, &r(0.3, 0.001)).is_ok());
        assert!(check_master_reply(&p, &r(1.6, 0.0))
            .unwrap_err()
            .contains("angle_limit_rad"));
        assert!(check_master_reply(&p, &r(0.0, 0.2))
            .unwrap_err()
            .contains("let go"));
        let moving: Vec<MasterRow> = (0..300)
            .map(|k| MasterRow {
                phase: 0,
                node_time_s: k as f64 * 1e-3,
                command_n_m: 0.0,
                reply: Some(r(k as f64 * 1e-3, 0.0)),
            })
            .collect();
        assert!(check_still(&p, &moving).unwrap_err().contains("moves"));
    }
}
