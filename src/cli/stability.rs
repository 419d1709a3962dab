//! `teleop stability`: Llewellyn's absolute-stability analysis of the configured gains (or of
//! any values given as flags), and the design helper for the master damping.

use std::path::PathBuf;

use clap::Args;
use serde_json::json;
use teleop_common::stability::{
    analyze, min_master_damping, Analysis, EtaCondition, ETA_TOLERANCE, RELATIVE_TOLERANCE,
};

use teleop_common::calibration::CalibrationFile;
use teleop_common::controller::margins::{margins, stable_wall_limit, LinearStage, SlaveLaw};
use teleop_common::exit::{CliError, CliResult};
use teleop_link::node::load_config;

use super::io::print_json;

#[derive(Debug, Args)]
pub struct StabilityArgs {
    /// Configuration file (TOML); flags override its values.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Desired master inertia J̄m (kg·m²).
    #[arg(long, allow_negative_numbers = true)]
    pub jm: Option<f64>,
    /// Desired master damping b̄m (N·m·s/rad).
    #[arg(long, allow_negative_numbers = true)]
    pub bm: Option<f64>,
    /// Desired master stiffness k̄m (N·m/rad).
    #[arg(long, allow_negative_numbers = true)]
    pub km: Option<f64>,
    /// Master lever arm Lm (m).
    #[arg(long, allow_negative_numbers = true)]
    pub lm: Option<f64>,
    /// Desired slave mass m̄s (kg).
    #[arg(long, allow_negative_numbers = true)]
    pub ms: Option<f64>,
    /// Desired slave damping b̄s (N·s/m).
    #[arg(long, allow_negative_numbers = true)]
    pub bs: Option<f64>,
    /// Desired slave stiffness k̄s (N/m).
    #[arg(long, allow_negative_numbers = true)]
    pub ks: Option<f64>,
    /// Position scale kp (µm/rad; the paper's 180° = 100 µm is 31.83).
    #[arg(long, allow_negative_numbers = true)]
    pub kp: Option<f64>,
    /// Force scale kf.
    #[arg(long, allow_negative_numbers = true)]
    pub kf: Option<f64>,
    /// Delays T1,T2 in seconds (master → slave, slave → master), as `teleop sim --delay`.
    #[arg(long, value_name = "T1,T2", value_parser = teleop_link::node::parse_delay)]
    pub delay: Option<(f64, f64)>,
    /// The master → slave delay alone (s; `--delay T1,T2` is the name for both).
    #[arg(
        long,
        allow_negative_numbers = true,
        hide = true,
        conflicts_with = "delay"
    )]
    pub t1: Option<f64>,
    /// The slave → master delay alone (s; `--delay T1,T2` is the name for both).
    #[arg(
        long,
        allow_negative_numbers = true,
        hide = true,
        conflicts_with = "delay"
    )]
    pub t2: Option<f64>,
    /// Lower end of the band (rad/s).
    #[arg(long)]
    pub omega_min: Option<f64>,
    /// Upper end of the band (rad/s); default: the slave loop's Nyquist frequency π·rate.
    #[arg(long)]
    pub omega_max: Option<f64>,
    /// Also report the smallest master damping b̄m that passes at this delay and kf.
    #[arg(long)]
    pub design: bool,
    /// Instead of the two-port: the robust stability of the sampled slave loop (SMBIC + P_est
    /// with its filters, the one-step input delay, the sensor age) on the configured stage's
    /// dynamics ([slave.stage]) against a gain, resonance and damping error: gain_margin_low,
    /// gain_margin_high (the true stage's small-signal gain over the model's mean slope),
    /// resonance_margin_pct, damping_margin_pct, stable_with_sensor_age (one more period).
    #[arg(long)]
    pub slave: bool,
    /// With --slave: periods by which the reading lags the stage (0: the sim driver; 1: the
    /// udp driver, which uses the rig's answer to the previous command), as `teleop sim
    /// --sensor-age-periods`. Default 0, or with --calibration the calibration's (the udp
    /// driver's one plus the rig's).
    #[arg(long, value_name = "N", requires = "slave", alias = "sensor-age")]
    pub sensor_age_periods: Option<usize>,
    /// With --slave: the stage and the law from a calibration file (`teleop calibrate`): its
    /// resonance and damping with k̂, its nominal plant and perturbation filter.
    #[arg(long, value_name = "CAL.json", requires = "slave")]
    pub calibration: Option<PathBuf>,
    /// With --slave: the stage pressed on a wall of this stiffness (N/m; default 0, free
    /// motion), as `[stiff_contact] environment_stiffness_n_per_m`: the loop the law closes in
    /// contact, with its contact impedance ([slave.impedance] contact_mass_kg,
    /// contact_damping_n_s_per_m) and the load cell read with the position's age. The report
    /// also gives the stiffest wall (up to 1e7 N/m) below which every wall is stable.
    #[arg(
        long,
        value_name = "N_PER_M",
        requires = "slave",
        allow_negative_numbers = true
    )]
    pub environment_stiffness: Option<f64>,
    /// Print the result as one JSON object on stdout (progress, if any, goes to stderr).
    #[arg(long)]
    pub json: bool,
}

/// The exit status of an analysis whose verdict is not stable: 1, after the report (2 stays
/// bad input), so a script can gate on it.
fn verdict(stable: bool, what: &str) -> CliResult {
    if stable {
        Ok(())
    } else {
        Err(CliError::failure(format!("{what} (exit status 1)")))
    }
}

pub fn stability(a: &StabilityArgs) -> CliResult {
    let cfg = load_config(a.config.as_deref())?;
    if a.slave {
        return slave_margins(&cfg, a);
    }
    let mut p = cfg.two_port();
    let set = |slot: &mut f64, v: Option<f64>| {
        if let Some(v) = v {
            *slot = v;
        }
    };
    set(&mut p.jm, a.jm);
    set(&mut p.bm, a.bm);
    set(&mut p.km, a.km);
    set(&mut p.lm, a.lm);
    set(&mut p.ms, a.ms);
    set(&mut p.bs, a.bs);
    set(&mut p.ks, a.ks);
    set(&mut p.kf, a.kf);
    set(&mut p.t1, a.delay.map(|d| d.0).or(a.t1));
    set(&mut p.t2, a.delay.map(|d| d.1).or(a.t2));
    if let Some(kp_um) = a.kp {
        // Checked as typed (µm/rad), not as the m/rad it becomes.
        if !(kp_um.is_finite() && kp_um > 0.0) {
            return Err(CliError::bad_input(format!(
                "--kp {kp_um}: must be a positive number of µm/rad"
            )));
        }
        p.kp = kp_um * 1e-6;
    }
    p.validate().map_err(CliError::bad_input)?;
    let (band_lo, band_hi) = cfg.analysis_band();
    let w_lo = a.omega_min.unwrap_or(band_lo);
    let w_hi = a.omega_max.unwrap_or(band_hi);
    if !(w_lo >= 1e-6 && w_hi <= 1e9 && w_hi > w_lo) {
        let from = if a.omega_min.is_some() || a.omega_max.is_some() {
            "--omega-min / --omega-max"
        } else {
            "[analysis] omega_min_rad_s / omega_max_rad_s (0: the slave loop's Nyquist frequency)"
        };
        return Err(CliError::bad_input(format!(
            "band {w_lo} … {w_hi} rad/s from {from}: need 1e-6 ≤ ω_min < ω_max ≤ 1e9"
        )));
    }
    let per_decade = cfg.analysis.points_per_decade;
    let an = analyze(&p, w_lo, w_hi, per_decade);
    let design = a
        .design
        .then(|| min_master_damping(&p, w_lo, w_hi, per_decade));
    if a.json {
        let mut j = serde_json::to_value(&an).unwrap_or_default();
        j["min_master_damping_n_m_s_per_rad"] = json!(design);
        print_json(&j);
    } else {
        print_text(&an, design);
    }
    verdict(
        an.absolutely_stable,
        "the two-port is not proven absolutely stable on the band",
    )
}

fn print_text(an: &Analysis, design: Option<f64>) {
    let p = &an.params;
    outln!(
        "two-port: J̄m {} kg·m², b̄m {} N·m·s/rad, k̄m {} N·m/rad, Lm {} m | m̄s {} kg, b̄s {} N·s/m, k̄s {} N/m | kp {:.4} um/rad, kf {} | T1 {} s, T2 {} s",
        p.jm, p.bm, p.km, p.lm, p.ms, p.bs, p.ks, p.kp * 1e6, p.kf, p.t1, p.t2
    );
    outln!(
        "band checked: {:.3e} … {:.3e} rad/s ({} points)",
        an.omega_min_rad_s,
        an.omega_max_rad_s,
        an.grid_points
    );
    let yes = |b: bool| if b { "holds" } else { "FAILS" };
    outln!(
        "  condition 1 (no right half-plane poles of h11, h22): {}",
        yes(an.poles.no_rhp_poles)
    );
    outln!(
        "  condition 2 (imaginary-axis poles simple, positive residues): {}",
        yes(an.poles.imaginary_poles_ok)
    );
    for n in &an.poles.notes {
        outln!("    {n}");
    }
    outln!(
        "  condition 3: Re h11 ≥ 0 and Re h22 ≥ 0: {} (min {:.3e}, {:.3e})",
        yes(an.min_re_h11 >= 0.0 && an.min_re_h22 >= 0.0),
        an.min_re_h11,
        an.min_re_h22
    );
    let where_ = |w: f64| {
        // Say so when the minimum sits on a trough of the delay term.
        let trough = ((w * (p.t1 + p.t2)).cos() + 1.0).abs() < 1e-9;
        format!(
            "ω = {w:.4e} rad/s{}",
            if trough {
                ", where cos ω(T1+T2) = −1"
            } else {
                ""
            }
        )
    };
    outln!(
        "               η(ω) ≥ 1: {} (η_min = {:.4} at {}; proven η ≥ {:.4} on the whole band)",
        match an.eta_condition {
            EtaCondition::Holds => "holds",
            EtaCondition::Fails => "FAILS",
            EtaCondition::Unresolved => "NOT PROVEN (margin within the tolerance of 1)",
        },
        an.eta_min,
        where_(an.omega_at_eta_min),
        an.eta_min_lower_bound
    );
    if !an.eta_bands_rad_s.is_empty() && an.eta_condition != EtaCondition::Holds {
        let bands: Vec<String> = an
            .eta_bands_rad_s
            .iter()
            .take(8)
            .map(|(a, b)| format!("[{a:.3e}, {b:.3e}]"))
            .collect();
        let more = an.eta_bands_rad_s.len().saturating_sub(8);
        outln!(
            "    η ≥ 1 proven on {}{}",
            bands.join(" "),
            if more > 0 {
                format!(" and {more} more bands")
            } else {
                String::new()
            }
        );
    }
    outln!(
        "verdict: {}",
        if an.absolutely_stable {
            "ABSOLUTELY STABLE on the band checked"
        } else {
            "POTENTIALLY UNSTABLE"
        }
    );
    outln!(
        "  (proven at every frequency of the band, not sampled: η within {ETA_TOLERANCE:.0e}, margin and delay within {RELATIVE_TOLERANCE:.0e} relative; {} evaluations{})",
        an.evaluations,
        if an.converged { "" } else { "; refinement budget exhausted, bounds looser" }
    );
    if let Some(m) = an.margin {
        outln!(
            "margin: the coupling terms are {m:.3}x what η ≥ 1 needs at this delay (≥ 1 passes; = b̄m / smallest passing b̄m){}",
            an.omega_at_margin_rad_s
                .map(|w| format!(", smallest at {}", where_(w)))
                .unwrap_or_default()
        );
    }
    match an.max_total_delay_s {
        Some(t) => {
            outln!(
                "largest total delay T1+T2 below which every delay passes η ≥ 1: {}{}",
                if t >= 0.01 {
                    format!("{t:.4} s")
                } else {
                    format!("{t:.3e} s")
                },
                an.omega_at_max_delay_rad_s
                    .map(|w| format!(" (just above it η fails first at ω = {w:.4e} rad/s)"))
                    .unwrap_or_default()
            );
            if an.eta_condition == EtaCondition::Holds && p.t1 + p.t2 > t {
                outln!("  the configured delay passes, but some shorter ones do not: the passing delays are not an interval");
            }
        }
        None => {
            outln!("largest total delay T1+T2 below which every delay passes η ≥ 1: unbounded")
        }
    }
    let delay_free = an.poles.no_rhp_poles
        && an.poles.imaginary_poles_ok
        && an.min_re_h11 >= 0.0
        && an.min_re_h22 >= 0.0;
    if !delay_free {
        outln!("  (conditions 1–2 or Re h ≥ 0 fail, at any delay)");
    }
    let q = &an.quartic;
    outln!(
        "paper's quartic test (57)-(62): A {:.4e}, B {:.4e}, C {:.4e}; B < 0 {}, B²−4AC > 0 {} → {}",
        q.a,
        q.b,
        q.c,
        yes(q.b_negative),
        yes(q.discriminant_positive),
        if q.passes { "passes" } else { "fails" }
    );
    if let Some((lo, hi)) = q.band_rad_s {
        outln!("  its inequality Aω⁴+Bω²+C ≤ 0 holds only for ω in [{lo:.4e}, {hi:.4e}] rad/s");
    }
    if let Some(d) = &an.disagreement {
        outln!("note: {d}");
    }
    if let Some(b) = design {
        outln!(
            "design: the smallest master damping b̄m that passes at T1+T2 = {} s, kf = {} is {:.4} N·m·s/rad (now {})",
            p.t1 + p.t2,
            p.kf,
            b,
            p.bm
        );
    }
}

/// The stiffest wall `--slave` looks for (N/m).
const WALL_LIMIT_UP_TO_N_PER_M: f64 = 1e7;

fn print_wall_limits((now, aged): (f64, f64)) {
    let say = |k: f64| {
        if k >= WALL_LIMIT_UP_TO_N_PER_M {
            format!("every wall up to {WALL_LIMIT_UP_TO_N_PER_M:.0e} N/m (the largest checked)")
        } else if k == 0.0 {
            "not even the softest wall (1e3 N/m) or free motion".to_string()
        } else {
            format!("every wall up to {k:.3e} N/m (eight a decade from 1e3)")
        }
    };
    outln!("  stable against {}", say(now));
    outln!("  with one more period of sensor age: {}", say(aged));
}

/// `teleop stability --slave`: the slave loop's margins on the configured stage.
fn slave_margins(cfg: &teleop_common::config::Config, a: &StabilityArgs) -> CliResult {
    let mut cfg = cfg.clone();
    let cal = match &a.calibration {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| CliError::bad_input(format!("{}: {e}", p.display())))?;
            let bad = |e: String| CliError::bad_input(format!("{}: {e}", p.display()));
            let file = CalibrationFile::from_json(&text).map_err(bad)?;
            let s = file.slave().map_err(bad)?.clone();
            s.apply(&mut cfg.slave.nominal, &mut cfg.slave.control);
            Some(s)
        }
        None => None,
    };
    let age = a
        .sensor_age_periods
        .unwrap_or_else(|| cal.as_ref().map_or(0, |c| c.margins.sensor_age_periods));
    if age > 100 {
        let from = match (&a.sensor_age_periods, &a.calibration) {
            (None, Some(p)) => format!("{}: margins.sensor_age_periods", p.display()),
            _ => "--sensor-age-periods".to_string(),
        };
        return Err(CliError::bad_input(format!(
            "{from} {age}: at most 100 periods"
        )));
    }
    let wall = a.environment_stiffness.unwrap_or(0.0);
    if !(wall.is_finite() && (0.0..=1e9).contains(&wall)) {
        return Err(CliError::bad_input(format!(
            "--environment-stiffness {wall}: must be a wall stiffness of 0 … 1e9 N/m"
        )));
    }
    let st = &cfg.slave.stage;
    let stage = match &cal {
        Some(c) => LinearStage {
            environment_n_per_m: wall,
            ..c.linear_stage(age)
        },
        None => LinearStage {
            mass_kg: st.mass_kg,
            damping_n_s_per_m: st.damping_n_s_per_m,
            stiffness_n_per_m: st.stiffness_n_per_m,
            gain_ratio: 1.0,
            inverse_gain_ratio: 1.0,
            sensor_age_periods: age,
            environment_n_per_m: wall,
        },
    };
    let law = SlaveLaw {
        nominal: &cfg.slave.nominal,
        impedance: &cfg.slave.impedance,
        control: &cfg.slave.control,
    };
    let m = margins(&law, &stage);
    let free = LinearStage {
        environment_n_per_m: 0.0,
        ..stage
    };
    let aged = LinearStage {
        sensor_age_periods: age + 1,
        ..free
    };
    let limits = (
        stable_wall_limit(&law, &free, WALL_LIMIT_UP_TO_N_PER_M),
        stable_wall_limit(&law, &aged, WALL_LIMIT_UP_TO_N_PER_M),
    );
    if a.json {
        let mut j = serde_json::to_value(&m).unwrap_or_default();
        j["stable_wall_limit_n_per_m"] = serde_json::json!(limits.0);
        j["stable_wall_limit_with_sensor_age_n_per_m"] = serde_json::json!(limits.1);
        if let Some(c) = &cal {
            j["small_signal_gain_ratio"] = serde_json::json!(c.margins.small_signal_gain_ratio);
        }
        print_json(&j);
        return verdict(m.stable, "the slave loop is unstable at the nominal gain");
    }
    outln!(
        "slave loop at {} Hz on {} stage of {:.5} kg, {:.2} N·s/m, {} N/m ({:.0} Hz, ζ {:.3}), sensor age {} period(s)",
        cfg.slave.control.rate_hz,
        if cal.is_some() { "the calibrated" } else { "a" },
        stage.mass_kg,
        stage.damping_n_s_per_m,
        stage.stiffness_n_per_m,
        stage.resonance_hz(),
        stage.damping_ratio(),
        age
    );
    if wall > 0.0 {
        let (mbar, bbar) = cfg.slave.impedance.rendered(true);
        let bound = cfg.slave.control.soft_wall_bound_n_per_m();
        outln!(
            "  in contact with a wall of {wall} N/m: the law renders m̄ {mbar} kg, b̄ {bbar} N·s/m, k̄ {} N/m{}",
            cfg.slave.impedance.stiffness_n_per_m,
            if wall <= bound {
                format!(
                    ", or the free m̄, b̄ once it judged the wall soft (it can up to {bound:.0} N/m): the radius is the larger"
                )
            } else {
                String::new()
            }
        );
    }
    if let Some(c) = &cal {
        outln!(
            "  law from the calibration: m̂ {:.5} kg, b̂ {:.2} N·s/m, k̂ {} N/m, P_est filter {} Hz; the stage's small-signal gain is {:.3}x the model's mean slope",
            cfg.slave.nominal.mass_kg,
            cfg.slave.nominal.damping_n_s_per_m,
            cfg.slave.nominal.stiffness_n_per_m,
            cfg.slave.control.perturbation_filter_hz,
            c.margins.small_signal_gain_ratio
        );
    }
    outln!(
        "  spectral radius {:.6}: {}",
        m.spectral_radius,
        if m.stable { "stable" } else { "UNSTABLE" }
    );
    if !m.stable {
        print_wall_limits(limits);
        // The margins are measured from a stable nominal; an unstable one has none.
        outln!("  no margins: the loop is unstable at the nominal gain itself");
        return verdict(false, "the slave loop is unstable at the nominal gain");
    }
    outln!(
        "  gain margin: stable for {:.3}x … {:.3}x the model's mean slope",
        m.gain_margin_low,
        m.gain_margin_high
    );
    outln!(
        "  resonance margin {:.0} %, damping margin {:.0} %",
        m.resonance_margin_pct,
        m.damping_margin_pct
    );
    if m.stable_with_sensor_age {
        outln!(
            "  one more period of sensor age: stable (gain {:.3}x … {:.3}x)",
            m.gain_margin_low_with_age,
            m.gain_margin_high_with_age
        );
    } else {
        outln!("  one more period of sensor age: UNSTABLE");
    }
    print_wall_limits(limits);
    Ok(())
}
