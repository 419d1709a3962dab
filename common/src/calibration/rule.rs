//! The gain rule (docs/hardware-in-the-loop.md, "Bring your own stage"): from the fitted stage, the controller's nominal
//! plant m̂, b̂, k̂ and the perturbation estimate's filter, checked by the loop's margins at the
//! calibrated stage. The analysis's inputs and error live here, below the analysis, because the
//! rule takes the one and fails with the other.

use serde::{Deserialize, Serialize};

use super::fit::StageFit;
use super::plan::CalibrationParams;
use crate::controller::margins::{margins, stable_wall_limit, LinearStage, SlaveLaw};
use crate::controller::{SlaveControlParams, SlaveImpedance, SlaveNominal};
use crate::hysteresis::IdentifyOptions;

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
    /// The stiffest wall (N/m, up to 1e7) below which every wall leaves the loop stable in
    /// contact, with this sensor age and one period more (0 in files from before it existed).
    #[serde(default)]
    pub stable_wall_limit_n_per_m: f64,
}

/// The controller settings the rule derived (the rest of `[slave.control]` stays).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibratedControl {
    pub perturbation_filter_hz: f64,
    pub mass_fraction: f64,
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

/// The stiffest wall the rule reports (N/m).
pub const WALL_LIMIT_UP_TO_N_PER_M: f64 = 1e7;

/// The perturbation-filter cut-offs the rule tries, highest (fastest estimate) first (Hz).
pub const FILTER_CANDIDATES_HZ: [f64; 5] = [150.0, 120.0, 100.0, 75.0, 50.0];

/// The documented gain rule (docs/hardware-in-the-loop.md, "Bring your own stage"): k̂ from `[slave.nominal]`
/// (position alone cannot tell the force scale); the identified mass `k̂/ω²` and damping
/// `2ζ√(k̂ m)`; m̂ = `mass_fraction` × that mass, b̂ = that damping; then the first
/// perturbation-filter cut-off of [`FILTER_CANDIDATES_HZ`] (and, failing those, smaller mass
/// fractions down to a fifth of the configured one) whose sampled loop, at the calibrated
/// stage with the driver's and the rig's sensor age, is stable for true gains over
/// `required_gain_low … required_gain_high` × the model's mean slope and for the stage's
/// measured small-signal gain, and, in contact (`[slave.impedance]`'s contact impedance),
/// against every wall up to `required_wall_stiffness_n_per_m` with that sensor age and one
/// period more.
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
            if !(m.stable
                && m.gain_margin_low <= p.required_gain_low
                && m.gain_margin_high >= p.required_gain_high
                && (m.gain_margin_low..=m.gain_margin_high).contains(&ratio))
            {
                continue;
            }
            let aged = LinearStage {
                sensor_age_periods: age + 1,
                ..st
            };
            let walls = stable_wall_limit(&law, &st, WALL_LIMIT_UP_TO_N_PER_M)
                .min(stable_wall_limit(&law, &aged, WALL_LIMIT_UP_TO_N_PER_M));
            if walls >= p.required_wall_stiffness_n_per_m * (1.0 - 1e-9) {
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
                        stable_wall_limit_n_per_m: walls,
                    },
                ));
            }
        }
    }
    // A fit at the grid's damping end is no flexure stage (a first-order lag, as the toy rig's):
    // say what the nodes can do with it instead.
    let overdamped = if stage.damping_ratio > 0.95 {
        "; a response this damped is not a second-order stage (a first-order lag, as examples/rig_toy.py's), which the law is not designed for: run the nodes with --allow-uncalibrated or a hysteresis --model"
    } else {
        ""
    };
    Err(CalibrationError::Rule(format!(
        "no nominal mass and perturbation filter keep the loop stable over {}x … {}x of the gain and against walls up to {:.0e} N/m on a stage at {:.0} Hz, ζ {:.3}, sensor age {age}{overdamped}",
        p.required_gain_low, p.required_gain_high, p.required_wall_stiffness_n_per_m, stage.resonance_hz, stage.damping_ratio
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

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
            assert!(m.stable_wall_limit_n_per_m >= 1e6, "{f} Hz: {m:?}");
        }
    }
}
