//! The calibration experiment's plan: the `[calibration]` section and its checks, the phases
//! (a safe ramp, the settle and noise holds, the sawtooth, PRBS around each operating point) and
//! the command of every control period.

use serde::{Deserialize, Serialize};

use super::excitation::prbs15;
use super::master::MasterCalibrationParams;
use super::schedule::{phase_at, plan_end_s, plan_ticks, Timed};
use crate::checks;
use crate::signals::sawtooth;

/// The `[calibration]` section: the experiment, its safety limits and the gain rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationParams {
    /// The identification sawtooth (paper §3.5): frequency, peak-to-peak amplitude, centre,
    /// and how many periods.
    pub sawtooth_frequency_hz: f64,
    pub sawtooth_amplitude_v: f64,
    pub sawtooth_offset_v: f64,
    pub sawtooth_periods: usize,
    /// Hold after each ramp before anything is measured (s).
    pub settle_s: f64,
    /// Hold at the start point whose record gives the sensor noise (s).
    pub noise_hold_s: f64,
    /// Operating points of the small-signal excitation (V), each excited for
    /// `small_signal_s` by a PRBS of ±`small_signal_amplitude_v` with a bit every
    /// `prbs_bit_periods` control periods.
    pub small_signal_points_v: Vec<f64>,
    pub small_signal_amplitude_v: f64,
    pub small_signal_s: f64,
    pub prbs_bit_periods: usize,
    /// Slew of every ramp, and of the ramp down on an abort (V/s).
    pub ramp_slew_v_per_s: f64,
    /// Abort when the stage reads outside these (µm).
    pub position_min_um: f64,
    pub position_max_um: f64,
    /// Abort after this many missing replies in a row.
    pub max_missed_in_a_row: u32,
    /// Abort when the rig applies a voltage this far from the command (V): it saturates.
    pub saturation_tolerance_v: f64,
    /// The gain rule: the nominal mass is this fraction of the identified one (the
    /// perturbation estimate's loop gain is m̂/m, docs/hardware-in-the-loop.md, "Bring your own stage").
    pub mass_fraction: f64,
    /// The gain interval the rule must guarantee (the loop stable for true small-signal gains
    /// from `required_gain_low` to `required_gain_high` × the model's mean slope).
    pub required_gain_low: f64,
    pub required_gain_high: f64,
    /// … and for walls up to this stiffness (N/m), in contact (the law's contact impedance),
    /// with the driver's and the rig's sensor age and one period more.
    pub required_wall_stiffness_n_per_m: f64,
    /// `[calibration.master]`: the master device's experiment (`teleop calibrate --role
    /// master`).
    pub master: MasterCalibrationParams,
}

impl Default for CalibrationParams {
    fn default() -> Self {
        CalibrationParams {
            sawtooth_frequency_hz: 0.5,
            sawtooth_amplitude_v: 100.0,
            sawtooth_offset_v: 50.0,
            sawtooth_periods: 5,
            settle_s: 0.5,
            noise_hold_s: 1.0,
            small_signal_points_v: vec![25.0, 50.0, 75.0],
            small_signal_amplitude_v: 2.0,
            small_signal_s: 1.5,
            prbs_bit_periods: 2,
            ramp_slew_v_per_s: 200.0,
            position_min_um: -20.0,
            position_max_um: 200.0,
            max_missed_in_a_row: 500,
            saturation_tolerance_v: 0.01,
            mass_fraction: 0.5,
            required_gain_low: 0.5,
            required_gain_high: 2.0,
            required_wall_stiffness_n_per_m: 1.0e6,
            master: MasterCalibrationParams::default(),
        }
    }
}

impl CalibrationParams {
    pub fn validate(&self) -> Result<(), String> {
        checks::positive(&[
            ("sawtooth_frequency_hz", self.sawtooth_frequency_hz),
            ("sawtooth_amplitude_v", self.sawtooth_amplitude_v),
            ("small_signal_amplitude_v", self.small_signal_amplitude_v),
            ("small_signal_s", self.small_signal_s),
            ("ramp_slew_v_per_s", self.ramp_slew_v_per_s),
            ("saturation_tolerance_v", self.saturation_tolerance_v),
            ("mass_fraction", self.mass_fraction),
            ("required_gain_low", self.required_gain_low),
            ("required_gain_high", self.required_gain_high),
            (
                "required_wall_stiffness_n_per_m",
                self.required_wall_stiffness_n_per_m,
            ),
        ])?;
        checks::non_negative(&[
            ("settle_s", self.settle_s),
            ("noise_hold_s", self.noise_hold_s),
        ])?;
        checks::finite(&[
            ("sawtooth_offset_v", self.sawtooth_offset_v),
            ("position_min_um", self.position_min_um),
            ("position_max_um", self.position_max_um),
        ])?;
        if self.sawtooth_periods == 0 || self.prbs_bit_periods == 0 {
            return Err("sawtooth_periods and prbs_bit_periods must be at least 1".into());
        }
        if self.small_signal_points_v.is_empty()
            || self.small_signal_points_v.iter().any(|v| !v.is_finite())
        {
            return Err("small_signal_points_v: at least one finite voltage".into());
        }
        if self.position_max_um <= self.position_min_um {
            return Err("position_max_um must be above position_min_um".into());
        }
        if self.mass_fraction > 1.0 {
            return Err(format!("mass_fraction = {}: at most 1", self.mass_fraction));
        }
        if self.required_gain_high <= self.required_gain_low {
            return Err("required_gain_high must be above required_gain_low".into());
        }
        checks::in_section("master", self.master.validate())
    }
}

/// What a phase of the experiment does.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PhaseKind {
    /// A straight ramp at the safe slew.
    Ramp,
    /// A hold (nothing measured).
    Settle,
    /// A hold whose record gives the sensor noise.
    Noise,
    /// The identification sawtooth.
    Sawtooth,
    /// PRBS around one operating point.
    SmallSignal,
}

/// One phase: its voltages, from `start_s` for `duration_s`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Phase {
    pub kind: PhaseKind,
    pub start_s: f64,
    pub duration_s: f64,
    /// Ramps: from, to; holds: the held voltage twice; sawtooth: low, high; PRBS: the centre
    /// ± the amplitude.
    pub from_v: f64,
    pub to_v: f64,
}

impl Phase {
    pub fn v_range(&self) -> (f64, f64) {
        match self.kind {
            PhaseKind::SmallSignal => (self.from_v, self.to_v),
            _ => (self.from_v.min(self.to_v), self.from_v.max(self.to_v)),
        }
    }
}

impl Timed for Phase {
    fn start_and_duration_s(&self) -> (f64, f64) {
        (self.start_s, self.duration_s)
    }
}

/// The experiment: every phase and the command at every control period.
#[derive(Debug, Clone)]
pub struct Plan {
    pub phases: Vec<Phase>,
    pub rate_hz: f64,
    frequency_hz: f64,
    bit_periods: usize,
    prbs: Vec<bool>,
}

impl Plan {
    /// The plan from the stage at `v_start_v`, inside the amplifier range `amp_v`; the rest
    /// voltage at the end is the range's low end.
    pub fn new(
        p: &CalibrationParams,
        amp_v: (f64, f64),
        v_start_v: f64,
        rate_hz: f64,
    ) -> Result<Plan, String> {
        p.validate()?;
        let (lo, hi) = (
            p.sawtooth_offset_v - 0.5 * p.sawtooth_amplitude_v,
            p.sawtooth_offset_v + 0.5 * p.sawtooth_amplitude_v,
        );
        let inside = |v: f64| v >= amp_v.0 - 1e-9 && v <= amp_v.1 + 1e-9;
        if !(inside(lo) && inside(hi)) {
            return Err(format!(
                "the sawtooth {lo} … {hi} V leaves the amplifier range {} … {} V (sawtooth_offset_v, sawtooth_amplitude_v)",
                amp_v.0, amp_v.1
            ));
        }
        for &c in &p.small_signal_points_v {
            let (a, b) = (
                c - p.small_signal_amplitude_v,
                c + p.small_signal_amplitude_v,
            );
            if !(inside(a) && inside(b)) {
                return Err(format!(
                    "small_signal_points_v: {c} ± {} V leaves the amplifier range {} … {} V",
                    p.small_signal_amplitude_v, amp_v.0, amp_v.1
                ));
            }
        }
        let mut phases = vec![];
        let mut t = 0.0;
        let mut push = |kind, duration_s: f64, from_v, to_v, t: &mut f64| {
            phases.push(Phase {
                kind,
                start_s: *t,
                duration_s,
                from_v,
                to_v,
            });
            *t += duration_s;
        };
        let ramp = |a: f64, b: f64| (a - b).abs() / p.ramp_slew_v_per_s;
        let v0 = v_start_v.clamp(amp_v.0, amp_v.1);
        push(PhaseKind::Ramp, ramp(v0, lo), v0, lo, &mut t);
        push(PhaseKind::Settle, p.settle_s, lo, lo, &mut t);
        push(PhaseKind::Noise, p.noise_hold_s, lo, lo, &mut t);
        let saw_s = p.sawtooth_periods as f64 / p.sawtooth_frequency_hz;
        push(PhaseKind::Sawtooth, saw_s, lo, hi, &mut t);
        let mut at = lo;
        for &c in &p.small_signal_points_v {
            push(PhaseKind::Ramp, ramp(at, c), at, c, &mut t);
            push(PhaseKind::Settle, p.settle_s, c, c, &mut t);
            push(
                PhaseKind::SmallSignal,
                p.small_signal_s,
                c - p.small_signal_amplitude_v,
                c + p.small_signal_amplitude_v,
                &mut t,
            );
            at = c;
        }
        push(PhaseKind::Ramp, ramp(at, amp_v.0), at, amp_v.0, &mut t);
        Ok(Plan {
            phases,
            rate_hz,
            frequency_hz: p.sawtooth_frequency_hz,
            bit_periods: p.prbs_bit_periods,
            prbs: prbs15(),
        })
    }

    pub fn duration_s(&self) -> f64 {
        plan_end_s(&self.phases)
    }

    /// Control periods of the whole plan.
    pub fn ticks(&self) -> usize {
        plan_ticks(self.duration_s(), self.rate_hz)
    }

    /// The phase (index) and the command of control period `k`.
    pub fn command(&self, k: usize) -> (usize, f64) {
        let (i, t) = phase_at(&self.phases, self.rate_hz, k);
        let ph = &self.phases[i];
        let local = (t - ph.start_s).clamp(0.0, ph.duration_s);
        let v = match ph.kind {
            PhaseKind::Ramp if ph.duration_s > 0.0 => {
                ph.from_v + (ph.to_v - ph.from_v) * local / ph.duration_s
            }
            PhaseKind::Ramp => ph.to_v,
            PhaseKind::Settle | PhaseKind::Noise => ph.from_v,
            PhaseKind::Sawtooth => sawtooth(local, self.frequency_hz, ph.from_v, ph.to_v),
            PhaseKind::SmallSignal => {
                let n =
                    ((local * self.rate_hz).round() as usize / self.bit_periods) % self.prbs.len();
                if self.prbs[n] {
                    ph.to_v
                } else {
                    ph.from_v
                }
            }
        };
        (i, v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_plan_fits_the_amplifier_and_a_minute() {
        let p = CalibrationParams::default();
        let plan = Plan::new(&p, (0.0, 100.0), 37.0, 10_000.0).unwrap();
        assert!(plan.duration_s() <= 60.0, "{}", plan.duration_s());
        let mut last = 37.0;
        for k in 0..plan.ticks() {
            let (_, v) = plan.command(k);
            assert!((0.0..=100.0).contains(&v));
            let (ph, _) = plan.command(k);
            // Outside the PRBS no command jumps by more than the slew allows (plus rounding).
            if plan.phases[ph].kind != PhaseKind::SmallSignal && k > 0 {
                let (pp, _) = plan.command(k - 1);
                if plan.phases[pp].kind != PhaseKind::SmallSignal {
                    assert!((v - last).abs() <= 200.0 / 10_000.0 + 1e-9, "tick {k}");
                }
            }
            last = v;
        }
        assert_eq!(plan.command(plan.ticks() - 1).1, 0.0, "ends at rest");
        let bad = CalibrationParams {
            sawtooth_offset_v: 80.0,
            ..p
        };
        assert!(Plan::new(&bad, (0.0, 100.0), 0.0, 1e4)
            .unwrap_err()
            .contains("amplifier range"));
    }
}
