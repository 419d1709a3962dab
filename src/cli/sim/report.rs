//! What a run measured, as text and as JSON: the metrics block `teleop sim` and `teleop demo`
//! print, and the run's title.

use teleop_common::config::Config;
use teleop_common::metrics::Metrics;
use teleop_common::sim::SimOptions;

pub fn title(cfg: &Config, opts: &SimOptions) -> String {
    let age = match opts.sensor_age_periods {
        0 => String::new(),
        n => format!(", sensor age {n} periods"),
    };
    let step = match opts.delay_step {
        Some((at, t1, t2)) => format!(", delays step to {t1} s, {t2} s at {at} s"),
        None => String::new(),
    };
    format!(
        "{}, T1 = {} s, T2 = {} s, kf = {}, {} s, seed {}, stabilizer {}{age}{step}",
        opts.scenario.name(),
        cfg.teleop.t1_s,
        cfg.teleop.t2_s,
        cfg.teleop.kf,
        opts.duration_s,
        opts.seed,
        cfg.stabilizer.kind.name()
    )
}

/// Adds the metrics' fields to a JSON object.
pub fn merge(j: &mut serde_json::Value, m: &Metrics) {
    if let (Some(obj), Ok(serde_json::Value::Object(mm))) =
        (j.as_object_mut(), serde_json::to_value(m))
    {
        obj.extend(mm);
    }
}

pub fn print_metrics(m: &Metrics) {
    let opt = |v: Option<f64>, unit: &str| v.map_or("-".to_string(), |v| format!("{v:.4} {unit}"));
    outln!(
        "  position error (x_s vs kp·θm^d): RMSE {:.4} um, max {:.4} um",
        m.position_rmse_um,
        m.position_max_error_um
    );
    outln!(
        "    free motion: RMSE {}, max {}; in contact: RMSE {}, max {}",
        opt(m.position_rmse_free_um, "um"),
        opt(m.position_max_error_free_um, "um"),
        opt(m.position_rmse_contact_um, "um"),
        opt(m.position_max_error_contact_um, "um")
    );
    outln!(
        "  force error (F_h vs kf·F_e^d): RMSE {:.4} N; in contact {} (reflected force RMS there {})",
        m.force_rmse_n,
        opt(m.force_rmse_contact_n, "N"),
        opt(m.reflected_force_rms_contact_n, "N")
    );
    outln!(
        "  transparency: drag in free motion {} RMS, force tracking in contact {} RMS",
        opt(m.drag_n, "N"),
        opt(m.force_tracking_rmse_n, "N"),
    );
    outln!(
        "  force rendering error (F_h vs the desired impedance's, the master's model error): in contact {} RMS, handle held {} RMS",
        opt(m.force_rendering_error_n, "N"),
        opt(m.force_rendering_error_held_n, "N")
    );
    outln!(
        "  stabiliser: b̄m {}…{} N·m·s/rad, energy dissipated by the master's damping {:.4} J",
        m.bm_min_n_m_s_per_rad
            .map_or("-".to_string(), |v| format!("{v:.4}")),
        m.bm_max_n_m_s_per_rad
            .map_or("-".to_string(), |v| format!("{v:.4}")),
        m.stabilizer_energy_j
    );
    outln!(
        "  slave control signal: max {:.2} V, chattering (total variation) {:.1} V/s",
        m.max_voltage_v,
        m.chattering_v_per_s
    );
    outln!(
        "  oscillation against the operator's intent {:.3} um (push-back {:.3} um, hold excursion {:.3} um)",
        m.oscillation_um, m.pushback_um, m.hold_excursion_um
    );
    outln!(
        "  stable: {}{}; engaged for {:.2} s",
        m.stable,
        m.unstable_reason
            .as_ref()
            .map(|r| format!(" ({r})"))
            .unwrap_or_default(),
        m.engaged_s
    );
}
