//! On-rig calibration of a stage (`teleop calibrate`), the pure part: the experiment's plan
//! (a safe ramp, the paper's 0.5 Hz sawtooth, PRBS excitation around a few operating points),
//! the analysis of its record (the modified PI model by `hysteresis::identify`, the mean gain,
//! the linear dynamics by an output-error fit, the sensor noise), the rule that derives the
//! controller's nominal plant and gains from them, and the calibration file. The I/O (the udp
//! driver, the loop, the CSV) is the CLI's.

use serde::{Deserialize, Serialize};

use crate::checks;
use crate::controller::margins::{margins, LinearStage, SlaveLaw};
use crate::controller::{SlaveControlParams, SlaveImpedance, SlaveNominal};
use crate::hysteresis::{identify, FitReport, IdentifyOptions, LinearModel, ModifiedPi};
use crate::signals::sawtooth;

pub mod master;

pub use master::{MasterCalibration, MasterCalibrationParams};

/// `format` of a calibration file, and the version this build writes and reads.
pub const CALIBRATION_FORMAT: &str = "teleop-calibration";
pub const CALIBRATION_VERSION: u32 = 1;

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
    /// perturbation estimate's loop gain is m̂/m, README "Bring your own stage").
    pub mass_fraction: f64,
    /// The gain interval the rule must guarantee (the loop stable for true small-signal gains
    /// from `required_gain_low` to `required_gain_high` × the model's mean slope).
    pub required_gain_low: f64,
    pub required_gain_high: f64,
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

/// A phase's place in its plan's time (s): the slave's and the master's plans find their
/// phases and their length the same way through it.
pub(crate) trait Timed {
    fn start_and_duration_s(&self) -> (f64, f64);
}

impl Timed for Phase {
    fn start_and_duration_s(&self) -> (f64, f64) {
        (self.start_s, self.duration_s)
    }
}

/// Where a plan of `phases` (in order) ends (s).
pub(crate) fn plan_end_s<P: Timed>(phases: &[P]) -> f64 {
    phases.last().map_or(0.0, |p| {
        let (start, duration) = p.start_and_duration_s();
        start + duration
    })
}

/// Control periods at `rate_hz` of a plan `duration_s` long, its last command included.
pub(crate) fn plan_ticks(duration_s: f64, rate_hz: f64) -> usize {
    (duration_s * rate_hz).ceil() as usize + 1
}

/// The time (s) of control period `k` at `rate_hz` and the phase (index) it falls in: the
/// last one begun by then (1e-12 s of rounding allowed).
pub(crate) fn phase_at<P: Timed>(phases: &[P], rate_hz: f64, k: usize) -> (usize, f64) {
    let t = k as f64 / rate_hz;
    let i = phases
        .iter()
        .rposition(|p| p.start_and_duration_s().0 <= t + 1e-12)
        .unwrap_or(0);
    (i, t)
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

/// A maximal-length 15-bit PRBS (x¹⁵ + x¹⁴ + 1), one period.
pub fn prbs15() -> Vec<bool> {
    let mut s: u16 = 1;
    (0..32767)
        .map(|_| {
            let bit = ((s >> 14) ^ (s >> 13)) & 1;
            s = ((s << 1) | bit) & 0x7fff;
            bit == 1
        })
        .collect()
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

/// The next command of a ramp from `v` toward `target` at `slew` (V/s) over `dt` (s).
pub fn ramp_toward(v: f64, target: f64, slew_v_per_s: f64, dt_s: f64) -> f64 {
    let step = slew_v_per_s * dt_s;
    v + (target - v).clamp(-step, step)
}

/// One control period of the record: the command sent, and the rig's answer if it came.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    pub phase: usize,
    /// When the command was sent (node's clock, s from the start).
    pub node_time_s: f64,
    pub command_v: f64,
    /// The answer: when the rig measured (its clock, s; `None` when it reports none), the
    /// position measured on the command's arrival (the previous command's result), the force,
    /// and the voltage the rig applies for this command.
    pub reply: Option<Reply>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reply {
    pub rig_time_s: Option<f64>,
    pub x_um: f64,
    pub f_e_n: f64,
    pub applied_v: f64,
}

/// Why the experiment must stop, checked on every answer.
pub fn check_reply(p: &CalibrationParams, command_v: f64, r: &Reply) -> Result<(), String> {
    if (r.applied_v - command_v).abs() > p.saturation_tolerance_v {
        return Err(format!(
            "the rig applies {:.3} V for a command of {:.3} V: the amplifier saturates",
            r.applied_v, command_v
        ));
    }
    if !(p.position_min_um..=p.position_max_um).contains(&r.x_um) {
        return Err(format!(
            "the stage reads {:.3} um, outside position_min_um … position_max_um = {} … {} um",
            r.x_um, p.position_min_um, p.position_max_um
        ));
    }
    Ok(())
}

/// The fit of the linear dynamics at one operating point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointFit {
    pub point_v: f64,
    pub small_signal_gain_um_per_v: f64,
    pub resonance_hz: f64,
    pub damping_ratio: f64,
    /// Periods by which the reported position lags the command's arrival.
    pub sensor_age_periods: usize,
    /// `100·(1 − ‖residual‖/‖x − mean x‖)`.
    pub fit_pct: f64,
}

/// What the experiment found about the stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageFit {
    /// Mean gain over the sawtooth (slope of the best straight line), µm/V.
    pub gain_um_per_v: f64,
    /// The PI model on its sawtooth record: RMS and max error, % of the travel.
    pub model_rms_pct: f64,
    pub model_max_pct: f64,
    pub travel_um: f64,
    /// Medians over the operating points.
    pub small_signal_gain_um_per_v: f64,
    pub resonance_hz: f64,
    pub damping_ratio: f64,
    pub sensor_age_periods: usize,
    /// Largest deviation of one point's estimate from the median (%): how far the figures
    /// move across the travel, the confidence of the figure.
    pub resonance_spread_pct: f64,
    pub damping_spread_pct: f64,
    pub small_signal_gain_spread_pct: f64,
    /// The worst point's fit (%).
    pub fit_pct: f64,
    /// Sensor noise, standard deviation (µm), from the hold.
    pub sensor_noise_um: f64,
    /// 0–1: the worst fit over 100 times one minus the largest spread (1: every point agrees
    /// and the model explains the record).
    pub confidence: f64,
    pub points: Vec<PointFit>,
}

/// The loop's margins at the calibrated stage (`controller::margins`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MarginSummary {
    /// The sensor age the margins assume: the udp driver's one period plus the rig's own.
    pub sensor_age_periods: usize,
    pub gain_margin_low: f64,
    pub gain_margin_high: f64,
    pub resonance_margin_pct: f64,
    pub damping_margin_pct: f64,
    pub stable_with_sensor_age: bool,
    /// The stage's small-signal gain over the model's mean slope: where the loop sits inside
    /// the gain interval.
    pub small_signal_gain_ratio: f64,
}

/// The controller settings the rule derived (the rest of `[slave.control]` stays).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibratedControl {
    pub perturbation_filter_hz: f64,
    pub mass_fraction: f64,
}

/// The slave's part of a calibration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlaveCalibration {
    pub rig: String,
    pub amplifier_range_v: (f64, f64),
    pub stage: StageFit,
    pub nominal: SlaveNominal,
    pub control: CalibratedControl,
    pub margins: MarginSummary,
    /// The modified PI model, as `teleop identify` writes it.
    pub model: serde_json::Value,
}

/// A calibration file: versioned; one role's part (`slave` or `master`), as the role's
/// `teleop calibrate` wrote it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    pub format: String,
    pub version: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slave: Option<SlaveCalibration>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub master: Option<MasterCalibration>,
}

impl CalibrationFile {
    pub fn new(slave: SlaveCalibration) -> CalibrationFile {
        CalibrationFile {
            format: CALIBRATION_FORMAT.into(),
            version: CALIBRATION_VERSION,
            slave: Some(slave),
            master: None,
        }
    }

    pub fn new_master(master: MasterCalibration) -> CalibrationFile {
        CalibrationFile {
            format: CALIBRATION_FORMAT.into(),
            version: CALIBRATION_VERSION,
            slave: None,
            master: Some(master),
        }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Parses and validates; an error names the field.
    pub fn from_json(text: &str) -> Result<CalibrationFile, String> {
        let f: CalibrationFile = serde_json::from_str(text).map_err(|e| e.to_string())?;
        if f.format != CALIBRATION_FORMAT {
            return Err(format!(
                "format: {:?}, expected {CALIBRATION_FORMAT:?}",
                f.format
            ));
        }
        if f.version != CALIBRATION_VERSION {
            return Err(format!(
                "version: {}, this build reads {CALIBRATION_VERSION}",
                f.version
            ));
        }
        if let Some(s) = &f.slave {
            s.validate()?;
        }
        if let Some(m) = &f.master {
            m.validate()?;
        }
        if f.slave.is_none() && f.master.is_none() {
            return Err("neither a slave nor a master part".into());
        }
        Ok(f)
    }

    /// The slave part, or an error saying it is missing (a master's file, say).
    pub fn slave(&self) -> Result<&SlaveCalibration, String> {
        self.slave.as_ref().ok_or_else(|| {
            if self.master.is_some() {
                "this is a master calibration (teleop calibrate --role master); the slave needs its stage's, from teleop calibrate --role slave".to_string()
            } else {
                "slave: missing (calibrate with --role slave)".to_string()
            }
        })
    }

    /// The master part, or an error saying it is missing (a slave's file, say).
    pub fn master(&self) -> Result<&MasterCalibration, String> {
        self.master.as_ref().ok_or_else(|| {
            if self.slave.is_some() {
                "this is a slave calibration (teleop calibrate --role slave); the master needs its device's, from teleop calibrate --role master".to_string()
            } else {
                "master: missing (calibrate with --role master)".to_string()
            }
        })
    }
}

impl SlaveCalibration {
    pub fn validate(&self) -> Result<(), String> {
        checks::in_section("slave.nominal", self.nominal.validate())?;
        checks::in_section(
            "slave.stage",
            checks::positive(&[
                ("gain_um_per_v", self.stage.gain_um_per_v),
                ("resonance_hz", self.stage.resonance_hz),
                ("damping_ratio", self.stage.damping_ratio),
            ]),
        )?;
        checks::in_section(
            "slave.control",
            checks::positive(&[(
                "perturbation_filter_hz",
                self.control.perturbation_filter_hz,
            )]),
        )?;
        self.model().map(|_| ())
    }

    /// The stage's feedforward model (volts to micrometres: a calibration's model drives its
    /// stage).
    pub fn model(&self) -> Result<ModifiedPi, String> {
        ModifiedPi::stage_model_from_json(&self.model.to_string())
            .map_err(|e| format!("slave.model: {e}"))
    }

    /// The controller with this calibration: its nominal plant and derived gains.
    pub fn apply(&self, nominal: &mut SlaveNominal, control: &mut SlaveControlParams) {
        *nominal = self.nominal.clone();
        control.perturbation_filter_hz = self.control.perturbation_filter_hz;
    }

    /// The stage as the analysis sees it: k̂ and the identified resonance and damping.
    pub fn linear_stage(&self, sensor_age_periods: usize) -> LinearStage {
        identified_stage(
            self.nominal.stiffness_n_per_m,
            self.stage.resonance_hz,
            self.stage.damping_ratio,
            sensor_age_periods,
        )
    }
}

/// The stage of stiffness `k` (the datasheet's: position alone cannot tell force scale) with
/// the identified resonance and damping ratio.
pub fn identified_stage(k: f64, resonance_hz: f64, zeta: f64, age: usize) -> LinearStage {
    let w = std::f64::consts::TAU * resonance_hz;
    let m = k / (w * w);
    LinearStage {
        mass_kg: m,
        damping_n_s_per_m: 2.0 * zeta * (k * m).sqrt(),
        stiffness_n_per_m: k,
        gain_ratio: 1.0,
        inverse_gain_ratio: 1.0,
        sensor_age_periods: age,
        environment_n_per_m: 0.0,
    }
}

/// The response, per volt of gain, of `ẍ + 2ζω ẋ + ω² x = ω² u` from rest to the inputs
/// `u[j]` each held over `[t[j], t[j+1])`: `y[j]` at `t[j]` (exact, any step lengths).
fn simulate(t: &[f64], u: &[f64], f_hz: f64, zeta: f64, y: &mut Vec<f64>) {
    let w = std::f64::consts::TAU * f_hz;
    let z = zeta.min(0.999);
    let sigma = z * w;
    let wd = w * (1.0 - z * z).sqrt();
    y.clear();
    let (mut x, mut v) = (0.0f64, 0.0f64);
    y.push(0.0);
    for j in 0..u.len().min(t.len().saturating_sub(1)) {
        let h = t[j + 1] - t[j];
        let e0 = x - u[j];
        let (s, c) = (wd * h).sin_cos();
        let d = (-sigma * h).exp();
        let e = d * (e0 * (c + sigma / wd * s) + v * s / wd);
        v = d * (-e0 * w * w / wd * s + v * (c - sigma / wd * s));
        x = u[j] + e;
        y.push(x);
    }
}

/// One segment of the small-signal record: times of the commands' arrival (s), the voltage
/// applied from each on (deviation from the operating point), the position measured at each
/// (NaN where the rig did not answer).
#[derive(Debug, Clone, Default)]
pub struct Segment {
    pub point_v: f64,
    pub t_s: Vec<f64>,
    pub u_v: Vec<f64>,
    pub x_um: Vec<f64>,
}

/// The least-squares `x ≈ g·y(shifted by age) + c + s·t`, its residual sum of squares.
fn project(seg: &Segment, y: &[f64], age: usize) -> (f64, f64) {
    // Normal equations of three unknowns.
    let mut a = [[0.0f64; 3]; 3];
    let mut b = [0.0f64; 3];
    let t0 = seg.t_s[0];
    let mut n = 0usize;
    for j in age..seg.x_um.len().min(y.len() + age) {
        let xm = seg.x_um[j];
        if !xm.is_finite() {
            continue;
        }
        let r = [y[j - age], 1.0, seg.t_s[j] - t0];
        for p in 0..3 {
            b[p] += r[p] * xm;
            for q in 0..3 {
                a[p][q] += r[p] * r[q];
            }
        }
        n += 1;
    }
    let m = nalgebra::Matrix3::from_fn(|i, j| a[i][j]);
    let Some(inv) = m.try_inverse() else {
        return (0.0, f64::INFINITY);
    };
    let sol = inv * nalgebra::Vector3::new(b[0], b[1], b[2]);
    let (g, c, s) = (sol[0], sol[1], sol[2]);
    let mut ssr = 0.0;
    for j in age..seg.x_um.len().min(y.len() + age) {
        let xm = seg.x_um[j];
        if xm.is_finite() {
            let e = xm - (g * y[j - age] + c + s * (seg.t_s[j] - t0));
            ssr += e * e;
        }
    }
    if n < 10 {
        return (g, f64::INFINITY);
    }
    (g, ssr)
}

/// Output-error fit of a second-order stage with gain, resonance, damping and sensor age
/// (0…3 periods) to one segment: a grid over (resonance 60–3000 Hz, ζ 0.01–0.9), then
/// Nelder–Mead in their logs.
pub fn fit_segment(seg: &Segment) -> Option<PointFit> {
    fit_segment_in(seg, (60.0, 3000.0), (0.01, 0.9)).map(|(p, _)| p)
}

/// [`fit_segment`] over a given resonance band (Hz) and damping-ratio range (below 1: the
/// model is the underdamped response); also returns the residual over the signal's variance
/// (`1 − VAF`).
pub fn fit_segment_in(
    seg: &Segment,
    band_hz: (f64, f64),
    zeta_range: (f64, f64),
) -> Option<(PointFit, f64)> {
    if seg.t_s.len() < 50 {
        return None;
    }
    let mut y = Vec::with_capacity(seg.t_s.len());
    let mut cost = |lf: f64, lz: f64| -> (f64, f64, usize) {
        simulate(&seg.t_s, &seg.u_v, lf.exp(), lz.exp(), &mut y);
        (0..4)
            .map(|age| {
                let (g, ssr) = project(seg, &y, age);
                (ssr, g, age)
            })
            .fold(
                (f64::INFINITY, 0.0, 0),
                |best, c| {
                    if c.0 < best.0 {
                        c
                    } else {
                        best
                    }
                },
            )
    };
    let (mut best, mut at) = ((f64::INFINITY, 0.0, 0), (0.0, 0.0));
    let nf = 36;
    let nz = 16;
    for i in 0..nf {
        let lf = band_hz.0.ln() + (band_hz.1 / band_hz.0).ln() * i as f64 / (nf - 1) as f64;
        for j in 0..nz {
            let lz =
                zeta_range.0.ln() + (zeta_range.1 / zeta_range.0).ln() * j as f64 / (nz - 1) as f64;
            let c = cost(lf, lz);
            if c.0 < best.0 {
                best = c;
                at = (lf, lz);
            }
        }
    }
    // Nelder–Mead from the grid's best, in (ln f, ln ζ).
    let mut simplex = [
        (at, best.0),
        ((at.0 + 0.05, at.1), 0.0),
        ((at.0, at.1 + 0.15), 0.0),
    ];
    for s in simplex.iter_mut().skip(1) {
        s.1 = cost(s.0 .0, s.0 .1).0;
    }
    for _ in 0..120 {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        let (b0, b1, w) = (simplex[0].0, simplex[1].0, simplex[2].0);
        let c = ((b0.0 + b1.0) / 2.0, (b0.1 + b1.1) / 2.0);
        let pt = |k: f64| (c.0 + k * (w.0 - c.0), c.1 + k * (w.1 - c.1));
        let r = pt(-1.0);
        let fr = cost(r.0, r.1).0;
        if fr < simplex[0].1 {
            let e = pt(-2.0);
            let fe = cost(e.0, e.1).0;
            simplex[2] = if fe < fr { (e, fe) } else { (r, fr) };
        } else if fr < simplex[1].1 {
            simplex[2] = (r, fr);
        } else {
            let k = pt(0.5);
            let fk = cost(k.0, k.1).0;
            if fk < simplex[2].1 {
                simplex[2] = (k, fk);
            } else {
                for s in simplex.iter_mut().skip(1) {
                    let q = ((s.0 .0 + b0.0) / 2.0, (s.0 .1 + b0.1) / 2.0);
                    *s = (q, cost(q.0, q.1).0);
                }
            }
        }
        if (simplex[2].1 - simplex[0].1).abs() <= 1e-10 * simplex[0].1.max(1e-30) {
            break;
        }
    }
    simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
    let (lf, lz) = simplex[0].0;
    let (ssr, g, age) = cost(lf, lz);
    let xs: Vec<f64> = seg.x_um.iter().copied().filter(|v| v.is_finite()).collect();
    let mean = xs.iter().sum::<f64>() / xs.len().max(1) as f64;
    let sst: f64 = xs.iter().map(|x| (x - mean) * (x - mean)).sum();
    let lz = lz.min(0.999f64.ln());
    Some((
        PointFit {
            point_v: seg.point_v,
            small_signal_gain_um_per_v: g,
            resonance_hz: lf.exp(),
            damping_ratio: lz.exp(),
            sensor_age_periods: age,
            fit_pct: 100.0 * (1.0 - (ssr / sst.max(1e-30)).sqrt()),
        },
        ssr / sst.max(1e-30),
    ))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn spread_pct(v: &[f64], mid: f64) -> f64 {
    v.iter()
        .map(|x| 100.0 * (x - mid).abs() / mid.abs().max(1e-30))
        .fold(0.0, f64::max)
}

/// The record's times on one clock: the rig's where it answered with a time, elsewhere the
/// node's plus the median offset between the two.
fn times(rows: &[Row]) -> Vec<f64> {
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
    let mut out: Vec<f64> = rows
        .iter()
        .map(|r| {
            r.reply
                .and_then(|p| p.rig_time_s)
                .unwrap_or(r.node_time_s + offset)
        })
        .collect();
    // A rig clock that steps back is not usable: fall back to the node's.
    if out.windows(2).any(|w| w[1] <= w[0]) {
        out = rows.iter().map(|r| r.node_time_s).collect();
    }
    out
}

/// Why an analysis failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    #[error("{0}")]
    Record(String),
    #[error("identification of the hysteresis model: {0}")]
    Identify(String),
    #[error("{0}")]
    Rule(String),
}

/// Everything the analysis needs besides the record.
pub struct AnalysisInputs<'a> {
    pub params: &'a CalibrationParams,
    pub identify: IdentifyOptions,
    /// k̂: the stage's stiffness (datasheet, `[slave.nominal]`).
    pub nominal_stiffness_n_per_m: f64,
    pub impedance: &'a SlaveImpedance,
    pub control: &'a SlaveControlParams,
    /// Periods of sensor age the node's driver adds (udp: 1).
    pub driver_sensor_age: usize,
}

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
    let d: Vec<f64> = hold.windows(2).map(|w| w[1] - w[0]).collect();
    let md = d.iter().sum::<f64>() / d.len() as f64;
    let noise = (d.iter().map(|x| (x - md) * (x - md)).sum::<f64>() / d.len() as f64).sqrt()
        / std::f64::consts::SQRT_2;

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

/// The perturbation-filter cut-offs the rule tries, highest (fastest estimate) first (Hz).
pub const FILTER_CANDIDATES_HZ: [f64; 5] = [150.0, 120.0, 100.0, 75.0, 50.0];

/// The documented gain rule (README "Bring your own stage"): k̂ from `[slave.nominal]`
/// (position alone cannot tell the force scale); the identified mass `k̂/ω²` and damping
/// `2ζ√(k̂ m)`; m̂ = `mass_fraction` × that mass, b̂ = that damping; then the first
/// perturbation-filter cut-off of [`FILTER_CANDIDATES_HZ`] (and, failing those, smaller mass
/// fractions down to a fifth of the configured one) whose sampled loop, at the calibrated
/// stage with the driver's and the rig's sensor age, is stable for true gains over
/// `required_gain_low … required_gain_high` × the model's mean slope and for the stage's
/// measured small-signal gain.
pub fn gain_rule(
    inp: &AnalysisInputs,
    stage: &StageFit,
    mean_gain_um_per_v: f64,
) -> Result<(SlaveNominal, CalibratedControl, MarginSummary), CalibrationError> {
    let k = inp.nominal_stiffness_n_per_m;
    let age = inp.driver_sensor_age + stage.sensor_age_periods;
    let st = identified_stage(k, stage.resonance_hz, stage.damping_ratio, age);
    let ratio = stage.small_signal_gain_um_per_v / mean_gain_um_per_v;
    let p = inp.params;
    for shrink in [1.0, 0.8, 0.6, 0.4, 0.2] {
        let fraction = p.mass_fraction * shrink;
        let nominal = SlaveNominal {
            mass_kg: fraction * st.mass_kg,
            damping_n_s_per_m: st.damping_n_s_per_m,
            stiffness_n_per_m: k,
        };
        for f in FILTER_CANDIDATES_HZ {
            let control = SlaveControlParams {
                perturbation_filter_hz: f,
                ..inp.control.clone()
            };
            let law = SlaveLaw {
                nominal: &nominal,
                impedance: inp.impedance,
                control: &control,
            };
            let m = margins(&law, &st);
            if m.stable
                && m.gain_margin_low <= p.required_gain_low
                && m.gain_margin_high >= p.required_gain_high
                && (m.gain_margin_low..=m.gain_margin_high).contains(&ratio)
            {
                return Ok((
                    nominal,
                    CalibratedControl {
                        perturbation_filter_hz: f,
                        mass_fraction: fraction,
                    },
                    MarginSummary {
                        sensor_age_periods: age,
                        gain_margin_low: m.gain_margin_low,
                        gain_margin_high: m.gain_margin_high,
                        resonance_margin_pct: m.resonance_margin_pct,
                        damping_margin_pct: m.damping_margin_pct,
                        stable_with_sensor_age: m.stable_with_sensor_age,
                        small_signal_gain_ratio: ratio,
                    },
                ));
            }
        }
    }
    Err(CalibrationError::Rule(format!(
        "no nominal mass and perturbation filter keep the loop stable over {}x … {}x of the gain on a stage at {:.0} Hz, ζ {:.3}, sensor age {age}",
        p.required_gain_low, p.required_gain_high, stage.resonance_hz, stage.damping_ratio
    )))
}

/// The plan run in-process against the simulated stage, answering as a udp rig does
/// (PROTOCOL.md: measure on the command's arrival, answer, then apply), with `rig_age` commands
/// of the rig's own sensor age: the record `teleop calibrate` would take of that stage, on a
/// perfect clock (the plant-family test calibrates each stage with it).
pub fn record_on_simulated_stage(
    plan: &Plan,
    params: &crate::driver::SimSlaveParams,
    seed: u64,
    rig_age: usize,
) -> Vec<Row> {
    use crate::driver::{Hardware, SimSlave, SlaveDriver};
    let dt = 1.0 / plan.rate_hz;
    let mut rig = SimSlave::new(params, false, seed);
    let mut aged = std::collections::VecDeque::with_capacity(rig_age + 1);
    (0..plan.ticks())
        .map(|k| {
            let (phase, v) = plan.command(k);
            let s = rig.read(dt).unwrap_or_default();
            if aged.len() > rig_age {
                aged.pop_front();
            }
            aged.push_back(s);
            let m = aged.front().copied().unwrap_or(s);
            let applied = rig.write(v).unwrap_or(v);
            let t = k as f64 * dt;
            Row {
                phase,
                node_time_s: t,
                command_v: v,
                reply: Some(Reply {
                    rig_time_s: Some(t),
                    x_um: m.x_um,
                    f_e_n: m.f_e_n,
                    applied_v: applied,
                }),
            }
        })
        .collect()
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

    /// The output-error fit recovers a linear stage's gain, resonance, damping and sensor age
    /// from a PRBS record with jittered sample times and noise.
    #[test]
    fn the_small_signal_fit_recovers_a_second_order_stage() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let prbs = prbs15();
        let n = 15_000;
        let t: Vec<f64> = (0..n)
            .map(|k| k as f64 * 1e-4 + rng.gen_range(0.0..2e-5))
            .collect();
        let u: Vec<f64> = (0..n)
            .map(|k| if prbs[k / 2] { 2.0 } else { -2.0 })
            .collect();
        let mut y = vec![];
        simulate(&t, &u, 420.0, 0.08, &mut y);
        let age = 1;
        let x: Vec<f64> = (0..n)
            .map(|j| {
                let clean = if j >= age { 1.3 * y[j - age] } else { 0.0 };
                clean + 30.0 + 5e-3 * (rng.gen::<f64>() - 0.5)
            })
            .collect();
        let fit = fit_segment(&Segment {
            point_v: 50.0,
            t_s: t,
            u_v: u,
            x_um: x,
        })
        .unwrap();
        assert!((fit.resonance_hz / 420.0 - 1.0).abs() < 0.01, "{fit:?}");
        assert!((fit.damping_ratio / 0.08 - 1.0).abs() < 0.05, "{fit:?}");
        assert!(
            (fit.small_signal_gain_um_per_v / 1.3 - 1.0).abs() < 0.01,
            "{fit:?}"
        );
        assert_eq!(fit.sensor_age_periods, 1);
        assert!(fit.fit_pct > 99.0, "{fit:?}");
    }

    #[test]
    fn the_gain_rule_guarantees_the_required_interval_across_the_family() {
        let params = CalibrationParams::default();
        let (imp, ctl) = (SlaveImpedance::default(), SlaveControlParams::default());
        let inp = AnalysisInputs {
            params: &params,
            identify: IdentifyOptions::default(),
            nominal_stiffness_n_per_m: 2.2e5,
            impedance: &imp,
            control: &ctl,
            driver_sensor_age: 1,
        };
        for (f, z) in [(250.0, 0.05), (325.0, 0.15), (550.0, 0.25), (400.0, 0.1)] {
            let stage = StageFit {
                gain_um_per_v: 1.0,
                model_rms_pct: 0.0,
                model_max_pct: 0.0,
                travel_um: 100.0,
                small_signal_gain_um_per_v: 0.8,
                resonance_hz: f,
                damping_ratio: z,
                sensor_age_periods: 0,
                resonance_spread_pct: 0.0,
                damping_spread_pct: 0.0,
                small_signal_gain_spread_pct: 0.0,
                fit_pct: 100.0,
                sensor_noise_um: 0.002,
                confidence: 1.0,
                points: vec![],
            };
            let (_, _, m) = gain_rule(&inp, &stage, 1.0).unwrap();
            assert!(
                m.gain_margin_low <= 0.5 && m.gain_margin_high >= 2.0,
                "{f} Hz: {m:?}"
            );
        }
    }

    #[test]
    fn a_bad_file_names_the_field() {
        let e = CalibrationFile::from_json(
            r#"{"format":"teleop-calibration","version":7,"slave":null}"#,
        )
        .unwrap_err();
        assert!(e.contains("version"), "{e}");
        let e = CalibrationFile::from_json(r#"{"format":"x","version":1}"#).unwrap_err();
        assert!(e.contains("slave") || e.contains("format"), "{e}");
    }
}
