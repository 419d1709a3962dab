//! What `teleop calibrate` prints without `--json`: the identified stage or device, its nominal
//! model and its margins, in a few lines.

use std::fmt::Write as _;

use teleop_common::calibration::master::MasterCalibration;
use teleop_common::calibration::SlaveCalibration;

/// The slave calibration as `teleop calibrate` prints it without `--json`.
pub(super) fn slave_summary(s: &SlaveCalibration) -> String {
    let mut out = String::new();
    let f = &s.stage;
    let _ = writeln!(
        out,
        "stage: mean gain {:.4} um/V (PI model: RMS {:.2} %, max {:.2} % of {:.1} um), small-signal gain {:.4} um/V, resonance {:.1} Hz, ζ {:.4}, sensor age {} period(s), noise {:.2} nm",
        f.gain_um_per_v,
        f.model_rms_pct,
        f.model_max_pct,
        f.travel_um,
        f.small_signal_gain_um_per_v,
        f.resonance_hz,
        f.damping_ratio,
        f.sensor_age_periods,
        f.sensor_noise_um * 1e3
    );
    let _ = writeln!(
        out,
        "  fit {:.1} % (worst point); across the points resonance ±{:.1} %, ζ ±{:.1} %, small-signal gain ±{:.1} %; confidence {:.2}",
        f.fit_pct,
        f.resonance_spread_pct,
        f.damping_spread_pct,
        f.small_signal_gain_spread_pct,
        f.confidence
    );
    let _ = writeln!(
        out,
        "nominal: m̂ {:.5} kg ({} × identified), b̂ {:.2} N·s/m, k̂ {} N/m; perturbation filter {} Hz",
        s.nominal.mass_kg,
        s.control.mass_fraction,
        s.nominal.damping_n_s_per_m,
        s.nominal.stiffness_n_per_m,
        s.control.perturbation_filter_hz
    );
    let m = &s.margins;
    let _ = writeln!(
        out,
        "margins (sensor age {}): gain {:.3}x … {:.3}x (the stage sits at {:.3}x), resonance {:.0} %, damping {:.0} %",
        m.sensor_age_periods,
        m.gain_margin_low,
        m.gain_margin_high,
        m.small_signal_gain_ratio,
        m.resonance_margin_pct,
        m.damping_margin_pct
    );
    let _ = writeln!(
        out,
        "in contact: stable against every wall up to {:.3e} N/m (with this sensor age and one period more; checked up to 1e7)",
        m.stable_wall_limit_n_per_m
    );
    out
}

/// The master calibration as `teleop calibrate --role master` prints it without `--json`.
pub(super) fn master_summary(m: &MasterCalibration) -> String {
    let mut out = String::new();
    let f = &m.device;
    let _ = writeln!(
        out,
        "device: Ĵ {:.4e} kg·m² (±{:.1} %), b̂ {:.4e} N·m·s/rad (±{:.1} %), k̂ {:.4e} N·m/rad (±{:.1} %): resonance {:.3} Hz, ζ {:.3}, sensor age {} period(s)",
        f.inertia_kg_m2,
        f.inertia_spread_pct,
        f.damping_n_m_s_per_rad,
        f.damping_spread_pct,
        f.stiffness_n_m_per_rad,
        f.stiffness_spread_pct,
        f.resonance_hz,
        f.damping_ratio,
        f.sensor_age_periods
    );
    let _ = writeln!(
        out,
        "  fit {:.2} % (worst burst, NRMSE), VAF {:.3} %; confidence {:.2}; encoder noise {:.2e} rad (step {:.2e} rad), load cell noise {:.4} N (offset {:.4} N)",
        f.fit_pct,
        f.vaf_pct,
        f.confidence,
        f.encoder_noise_rad,
        f.encoder_step_rad,
        f.force_noise_n,
        f.force_offset_n
    );
    let _ = writeln!(
        out,
        "nominal: [master.nominal] = these Ĵ, b̂, k̂ with lever arm {} m (configured); the desired impedance and the stabiliser stay the configured design",
        m.nominal.lever_arm_m
    );
    out
}
