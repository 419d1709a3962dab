//! The slave loop's robust-stability analysis (`controller::margins`) against the simulator:
//! the default gains cover 0.5×–2× the nominal gain with and without the udp driver's period
//! of sensor age; a stage whose gain is just inside the computed margin settles, just outside
//! it limit-cycles; and the stage of issue 10 (linear, 1.22 µm/V, the built-in resonance and
//! damping) holds with the start-up model the built-in stage gives.

use teleop_common::config::Config;
use teleop_common::controller::margins::{margins, LinearStage, SlaveLaw};
use teleop_common::controller::FeedforwardModel;
use teleop_common::hysteresis::LinearModel;
use teleop_common::metrics::Metrics;
use teleop_common::plant::{HysteresisFamily, Scenario};
use teleop_common::sim::{self, SimOptions};
use teleop_common::stage_identification::startup_model;

fn stage_of(cfg: &Config, age: usize) -> LinearStage {
    let st = &cfg.slave.stage;
    LinearStage {
        mass_kg: st.mass_kg,
        damping_n_s_per_m: st.damping_n_s_per_m,
        stiffness_n_per_m: st.stiffness_n_per_m,
        gain_ratio: 1.0,
        inverse_gain_ratio: 1.0,
        sensor_age_periods: age,
        environment_n_per_m: 0.0,
    }
}

fn law(cfg: &Config) -> SlaveLaw<'_> {
    SlaveLaw {
        nominal: &cfg.slave.nominal,
        impedance: &cfg.slave.impedance,
        control: &cfg.slave.control,
    }
}

/// A hysteresis-free stage of 1 µm/V with the configured dynamics (Bouc–Wen with α = 0).
fn linear_stage(gain_um_per_v: f64) -> Config {
    let mut cfg = Config::default();
    cfg.teleop.t1_s = 0.0;
    cfg.teleop.t2_s = 0.0;
    cfg.slave.stage.hysteresis = HysteresisFamily::BoucWen;
    cfg.slave.stage.bouc_wen.gain_um_per_v = gain_um_per_v;
    cfg.slave.stage.bouc_wen.alpha = 0.0;
    cfg.slave.stage.bouc_wen.gamma_per_v = 0.0;
    // These runs check what the analysis predicts of the loop itself, a limit cycle past its
    // margin included: the slave's oscillation watch, which would latch that down within
    // tens of ms (`engage::OscillationWatch`), is off.
    cfg.engage.oscillation_swings = 0;
    cfg
}

fn free_motion(cfg: &Config, ff: FeedforwardModel, age: usize) -> Metrics {
    let opts = SimOptions {
        scenario: Scenario::FreeMotion,
        duration_s: 10.0,
        sensor_age_periods: age,
        ..SimOptions::default()
    };
    sim::run(cfg, ff, &opts).unwrap().metrics
}

#[test]
fn default_gains_cover_half_to_twice_the_nominal_gain_with_and_without_sensor_age() {
    let cfg = Config::default();
    for age in [0, 1] {
        let m = margins(&law(&cfg), &stage_of(&cfg, age));
        eprintln!("sensor age {age}: {m:?}");
        assert!(m.stable);
        assert!(
            m.gain_margin_low <= 0.5 && m.gain_margin_high >= 2.0,
            "age {age}: gain margin {} … {}",
            m.gain_margin_low,
            m.gain_margin_high
        );
        assert!(m.resonance_margin_pct >= 30.0, "{m:?}");
    }
    // The udp driver's age with one more period on top is still stable.
    assert!(margins(&law(&cfg), &stage_of(&cfg, 1)).stable_with_sensor_age);
}

/// The analysis predicts the simulator: the stage's gain 0.9× the computed upper margin
/// settles (tracking as at the nominal gain), 1.1× limit-cycles. A linear feedforward model
/// makes the gain error exact: stage 1 µm/V, model 1/r µm/V.
#[test]
fn a_gain_just_inside_the_margin_settles_and_just_outside_limit_cycles() {
    let cfg = linear_stage(1.0);
    for age in [0, 1] {
        let high = margins(&law(&cfg), &stage_of(&cfg, age)).gain_margin_high;
        let at = |r: f64| {
            let ff = FeedforwardModel::Linear(LinearModel {
                gain: 1.0 / r,
                offset: 0.0,
            });
            free_motion(&cfg, ff, age)
        };
        let (nominal, inside, outside) = (at(1.0), at(0.9 * high), at(1.1 * high));
        eprintln!(
            "age {age}: margin {high:.3}; chattering {:.0} V/s at 1x, {:.0} V/s at {:.2}x, {:.0} V/s at {:.2}x (RMSE {:.4}, {:.4}, {:.4} um)",
            nominal.chattering_v_per_s,
            inside.chattering_v_per_s,
            0.9 * high,
            outside.chattering_v_per_s,
            1.1 * high,
            nominal.position_rmse_um,
            inside.position_rmse_um,
            outside.position_rmse_um
        );
        assert!(nominal.stable && inside.stable, "{inside:?}");
        assert!(inside.position_rmse_um < 0.05, "{inside:?}");
        // Just inside, the loop's slowest-decaying mode is barely damped, so the sensor noise
        // keeps it ringing (measured: 20× the nominal chattering at age 0); just outside it
        // grows into a limit cycle bounded by the boundary layer and the clamp.
        assert!(
            !outside.stable || outside.chattering_v_per_s > 10.0 * inside.chattering_v_per_s,
            "outside the margin the loop limit-cycles: {outside:?}"
        );
        assert!(outside.position_rmse_um > 5.0 * inside.position_rmse_um);
    }
}

/// Issue 10's stage: hysteresis-free, 1.22 µm/V, with the built-in stage's start-up model
/// (whose small-signal slope after a reversal is 0.23 µm/V): with the split inverse the loop
/// holds, with and without the udp driver's sensor age; with the whole command through the
/// inverse (the paper's scheme) it limit-cycles.
#[test]
fn the_linear_stage_of_issue_10_holds_with_the_built_in_start_up_model() {
    let builtin = Config::default();
    let (model, _) = startup_model(&builtin.slave.stage, &builtin.identification).unwrap();
    let cfg = linear_stage(1.22);
    let reference = free_motion(&cfg, FeedforwardModel::Pi(model.clone()), 0);
    for age in [0, 1] {
        let m = free_motion(&cfg, FeedforwardModel::Pi(model.clone()), age);
        eprintln!(
            "age {age}: RMSE {:.4} um, max {:.4} um, chattering {:.0} V/s",
            m.position_rmse_um, m.position_max_error_um, m.chattering_v_per_s
        );
        assert!(m.stable);
        assert!(m.position_rmse_um < 0.05, "{m:?}");
        assert!(m.chattering_v_per_s < 2.0 * reference.chattering_v_per_s);
    }
    let mut whole = cfg.clone();
    whole.slave.control.inverse_bandwidth_hz = 0.0;
    let m = free_motion(&whole, FeedforwardModel::Pi(model), 1);
    eprintln!(
        "whole command through the inverse, age 1: RMSE {:.4} um, chattering {:.0} V/s",
        m.position_rmse_um, m.chattering_v_per_s
    );
    assert!(m.chattering_v_per_s > 10.0 * reference.chattering_v_per_s);
}

/// Issue 30: against a wall the loop runs the contact impedance; with it the sampled loop's
/// spectral radius stays below one from free motion up to 1e6 N/m (eight walls a decade from
/// 1e3), with the sim driver's sensor and the udp driver's period of age, for the shipped gains
/// and for the gains the calibration's rule derives across a family of stages. With the free
/// impedance in contact (m̄ = 5 g, as before) it is not: |z| 1.022 at 1e5 N/m.
#[test]
fn the_contact_loop_is_stable_against_walls_up_to_1e6_n_per_m() {
    use teleop_common::calibration::{gain_rule, AnalysisInputs, CalibrationParams, StageFit};
    use teleop_common::controller::margins::{spectral_radius, wall_grid};
    use teleop_common::hysteresis::IdentifyOptions;
    let cfg = Config::default();
    let worst = |law: &SlaveLaw, stage: &LinearStage| {
        std::iter::once(0.0)
            .chain(wall_grid(1e6))
            .map(|k| {
                spectral_radius(
                    law,
                    &LinearStage {
                        environment_n_per_m: k,
                        ..*stage
                    },
                )
            })
            .fold(0.0, f64::max)
    };
    for age in [0, 1] {
        let rho = worst(&law(&cfg), &stage_of(&cfg, age));
        eprintln!("shipped gains, age {age}: largest spectral radius {rho:.5}");
        assert!(rho < 1.0, "age {age}: {rho}");
    }
    // The free impedance rendered in contact: the defect of issue 30.
    let mut free_in_contact = cfg.clone();
    free_in_contact.slave.impedance.contact_mass_kg = cfg.slave.impedance.mass_kg;
    free_in_contact.slave.impedance.contact_damping_n_s_per_m =
        cfg.slave.impedance.damping_n_s_per_m;
    let at_1e5 = spectral_radius(
        &law(&free_in_contact),
        &LinearStage {
            environment_n_per_m: 1e5,
            ..stage_of(&cfg, 0)
        },
    );
    assert!((at_1e5 - 1.022).abs() < 0.001, "{at_1e5}");
    // The rule's output across stages of other resonances and damping.
    let params = CalibrationParams::default();
    for age in [0, 1] {
        let inp = AnalysisInputs {
            params: &params,
            identify: IdentifyOptions::default(),
            nominal_stiffness_n_per_m: cfg.slave.nominal.stiffness_n_per_m,
            impedance: &cfg.slave.impedance,
            control: &cfg.slave.control,
            driver_sensor_age: age,
        };
        for (f, z) in [(250.0, 0.05), (325.0, 0.15), (400.0, 0.1), (550.0, 0.25)] {
            let fit = StageFit {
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
            let (nominal, control, summary) = gain_rule(&inp, &fit, 1.0).unwrap();
            let control = teleop_common::controller::SlaveControlParams {
                perturbation_filter_hz: control.perturbation_filter_hz,
                ..cfg.slave.control.clone()
            };
            let rule_law = SlaveLaw {
                nominal: &nominal,
                impedance: &cfg.slave.impedance,
                control: &control,
            };
            let st =
                teleop_common::calibration::identified_stage(nominal.stiffness_n_per_m, f, z, age);
            for extra in [0, 1] {
                let rho = worst(
                    &rule_law,
                    &LinearStage {
                        sensor_age_periods: age + extra,
                        ..st
                    },
                );
                eprintln!(
                    "rule at {f} Hz, ζ {z}, age {}: {rho:.5}, reported limit {:.2e} N/m",
                    age + extra,
                    summary.stable_wall_limit_n_per_m
                );
                assert!(rho < 1.0, "{f} Hz age {}: {rho}", age + extra);
            }
            assert!(summary.stable_wall_limit_n_per_m >= 1e6, "{summary:?}");
        }
    }
}

/// The contact detector renders the paper's free impedance against a wall it judged soft
/// (`contact_soft_wall_n_per_m`), which it can for walls up to `soft_wall_bound_n_per_m`
/// (10 kN/m with the shipped settings): the free impedance must be stable against all of
/// those, the contact task's 300 N/m cantilever among them, with and without the udp driver's
/// period of sensor age, with room to spare (the free impedance against a wall is a force
/// feedback of gain m̂/m̄ that fails somewhere above, ≈ 34 kN/m with sensor age).
#[test]
fn the_free_impedance_is_stable_against_every_wall_the_detector_can_judge_soft() {
    use teleop_common::controller::margins::spectral_radius_rendering;
    let cfg = Config::default();
    let bound = cfg.slave.control.soft_wall_bound_n_per_m();
    assert!(bound >= 5e3, "{bound}");
    for age in [0, 1, 2] {
        let at = |k: f64| {
            spectral_radius_rendering(
                &law(&cfg),
                &LinearStage {
                    environment_n_per_m: k,
                    ..stage_of(&cfg, age)
                },
                false,
            )
        };
        // The stiffest wall (1 % steps) the free impedance holds.
        let mut limit = bound;
        while at(limit * 1.01) < 1.0 && limit < 1e7 {
            limit *= 1.01;
        }
        eprintln!(
            "age {age}: free impedance stable against walls up to {limit:.3e} N/m; the detector may render it up to {bound:.3e}; 300 N/m: {:.6}",
            at(300.0)
        );
        for k in [300.0, 1e3, 3e3, bound] {
            assert!(at(k) < 1.0, "age {age}, wall {k}: {}", at(k));
        }
        // Twice the bound (the udp driver's age and one period more included).
        assert!(limit >= 2.0 * bound, "age {age}: {limit} against {bound}");
    }
}
