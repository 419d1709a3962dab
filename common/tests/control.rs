//! The control core against the paper's claims: closed loops that match their desired
//! impedances, free-motion accuracy against each ablation, delayed contact that stays stable
//! and reflects the force, and Llewellyn's verdict agreeing with simulation.

use teleop_common::config::Config;
use teleop_common::controller::{
    Compensator, FeedforwardModel, MasterController, MasterImpedance, MasterInputs,
    SlaveController, SlaveInputs, SlaveReference, Switching,
};
use teleop_common::driver::{MasterSensors, SlaveSensors};
use teleop_common::engage::SlaveMode;
use teleop_common::hysteresis::{
    DeadZoneSuperposition, LinearModel, ModifiedPi, PlaySuperposition, Units,
};
use teleop_common::metrics::Metrics;
use teleop_common::plant::{MasterDeviceParams, Scenario};
use teleop_common::protocol::{MasterToSlave, SlaveToMaster, Stamp, FLAG_SLAVE_STREAM_LIVE};
use teleop_common::side::{MasterSide, SlaveSide};
use teleop_common::sim::{self, SimOptions, SimOutput};
use teleop_common::stability::analyze;
use teleop_common::stage_identification::startup_model;

/// Master device + law, integrated finely, against the desired impedance (24) driven by the
/// same hand force and reflected force: the two trajectories coincide.
#[test]
fn master_closed_loop_matches_the_desired_impedance() {
    let device = MasterDeviceParams {
        encoder_counts_per_rev: 1e12,
        ..MasterDeviceParams::default()
    };
    let imp = MasterImpedance {
        stiffness_n_m_per_rad: 0.5,
        ..MasterImpedance::default()
    };
    let kf = 100.0;
    // The controller's model is the device itself (`[master.nominal]` set to `[master.device]`;
    // the default nominal is off the device, the subject of
    // `the_master_models_error_shows_in_force_rendering_and_a_calibration_removes_it`).
    let model = Config::default().with_exact_master_model().master_model();
    assert_eq!(model.inertia_kg_m2, device.inertia_kg_m2);
    let mut ctrl = MasterController::new(model, imp.clone(), kf, 1e6);
    let dt = 1e-5;
    let (mut th, mut om) = (0.0f64, 0.0f64); // plant (1) under the law
    let (mut th_d, mut om_d) = (0.0f64, 0.0f64); // desired (24)
    let l = device.lever_arm_m;
    let mut worst: f64 = 0.0;
    let mut peak: f64 = 0.0;
    for k in 0..200_000 {
        let t = k as f64 * dt;
        let f_h = 2.0 * (3.0 * t).sin() + if t > 0.5 { 1.0 } else { 0.0 };
        let f_e = 0.005 * (1.3 * t).sin().max(0.0);
        // The law sees the true velocity here, so the test checks the algebra, not the filter.
        let u = ctrl.law(th, om, f_h, f_e, 1.0).u_n_m;
        let _ = ctrl.step(
            &MasterInputs {
                theta_rad: th,
                f_h_n: f_h,
                f_e_d_n: f_e,
                feedback: 1.0,
            },
            dt,
        );
        let acc =
            (u + l * f_h - device.damping_n_m_s_per_rad * om - device.stiffness_n_m_per_rad * th)
                / device.inertia_kg_m2;
        let acc_d = (l * (f_h - kf * f_e)
            - imp.damping_n_m_s_per_rad * om_d
            - imp.stiffness_n_m_per_rad * th_d)
            / imp.inertia_kg_m2;
        om += acc * dt;
        th += om * dt;
        om_d += acc_d * dt;
        th_d += om_d * dt;
        worst = worst.max((th - th_d).abs());
        peak = peak.max(th_d.abs());
    }
    assert!(
        worst < 1e-6 * peak.max(1.0),
        "master deviates from (24) by {worst} rad (peak {peak})"
    );
}

/// A PI model without dead-zones: its exact inverse makes the stage's hysteresis the model's
/// own, so this is the nominal plant the derivation assumes.
fn nominal_hysteresis() -> ModifiedPi {
    let play =
        PlaySuperposition::new(vec![0.0, 5.0, 10.0, 20.0], vec![0.6, 0.2, 0.15, 0.1]).unwrap();
    let dz = DeadZoneSuperposition::new(vec![0.0], vec![1.0]).unwrap();
    ModifiedPi::new(play, dz, 0.0, 0.0, 0.0, Units::default()).unwrap()
}

/// Slave law on its nominal plant (6) with the model's own hysteresis and no noise: the
/// position error follows the desired impedance (26) driven by the same environment force (the
/// contact impedance, `[slave.impedance] contact_*`, once the force exceeds
/// `contact_on_force_n`), and the sliding variable stays inside its boundary layer.
#[test]
fn slave_closed_loop_matches_the_desired_impedance_inside_the_boundary_layer() {
    let cfg = Config::default();
    let nominal = cfg.slave.nominal.clone();
    let imp = cfg.slave.impedance.clone();
    let control = cfg.slave.control.clone();
    let model = nominal_hysteresis();
    let comp = Compensator::new(FeedforwardModel::Pi(model.clone()), -1e3, 1e3, 40.0);
    let mut ctrl = SlaveController::new(nominal.clone(), imp.clone(), &control, comp);
    let (m, b, k) = (
        nominal.mass_kg,
        nominal.damping_n_s_per_m,
        nominal.stiffness_n_per_m,
    );
    let dt = 1.0 / control.rate_hz;
    let mut fwd = model.rest_state(40.0);
    let x0 = model.step(&mut fwd, 40.0) * 1e-6;
    let (mut x, mut v) = (x0, 0.0f64);
    // The desired impedance's own error state, integrated alongside.
    let (mut e_d, mut de_d) = (0.0f64, 0.0f64);
    let (mut worst_dev, mut peak_err, mut worst_s): (f64, f64, f64) = (0.0, 0.0, 0.0);
    let sub = 20;
    let steps = (3.0 / dt) as usize;
    let reference = |t: f64| {
        let w = std::f64::consts::TAU * 0.5;
        SlaveReference {
            x_m: x0 + 10e-6 * (w * t).sin(),
            v_m_s: 10e-6 * w * (w * t).cos(),
            a_m_s2: -10e-6 * w * w * (w * t).sin(),
        }
    };
    ctrl.align_surface(x, &reference(0.0));
    for n in 0..steps {
        let t = n as f64 * dt;
        // A smooth push of up to 5 mN from the environment.
        let f_e = 0.005 * (0.5 - 0.5 * (std::f64::consts::TAU * 0.7 * t).cos());
        let r = reference(t);
        let out = ctrl.step(
            &SlaveInputs {
                x_m: x,
                f_e_n: f_e,
                reference: r,
            },
            dt,
        );
        let drive = k * model.step(&mut fwd, out.voltage_v) * 1e-6;
        let h = dt / sub as f64;
        for _ in 0..sub {
            let acc = (drive - b * v - k * x - f_e) / m;
            v += acc * h;
            x += v * h;
            // The impedance the law renders now: the contact one once it sees the force.
            let (mbar, bbar) = imp.rendered(ctrl.in_contact());
            let acc_d = (-f_e - bbar * de_d - imp.stiffness_n_per_m * e_d) / mbar;
            de_d += acc_d * h;
            e_d += de_d * h;
        }
        let err = x - reference(t + dt).x_m;
        if t > 0.2 {
            worst_dev = worst_dev.max((err - e_d).abs());
            worst_s = worst_s.max(out.s_m_s.abs());
        }
        peak_err = peak_err.max(e_d.abs());
    }
    assert!(
        peak_err > 5e-6,
        "the test force must produce a real impedance response ({peak_err})"
    );
    assert!(
        worst_dev < 0.05 * peak_err,
        "position error deviates from the desired impedance by {:.3} um (peak {:.3} um)",
        worst_dev * 1e6,
        peak_err * 1e6
    );
    assert!(
        worst_s < control.boundary_layer_m_s,
        "|S| reached {worst_s} > φ = {}",
        control.boundary_layer_m_s
    );
}

/// One run of the slave law against a plant of eq (6) whose mass, damping, stiffness and
/// hysteresis gain (times the model's own hysteresis) are the given ones, while the law keeps
/// its nominal model, with a sinusoidal reference and a smooth environment push. Returns the worst deviation of the
/// position error from the desired impedance's (m), the peak of the desired error (m), and
/// the RMS of the true perturbation and of P_est's error against it (N), after 0.2 s.
fn perturbed_closed_loop(plant: (f64, f64, f64, f64), p_est_on: bool) -> (f64, f64, f64, f64) {
    let cfg = Config::default();
    let nominal = cfg.slave.nominal.clone();
    let imp = cfg.slave.impedance.clone();
    let mut control = cfg.slave.control.clone();
    control.perturbation_estimation = p_est_on;
    let model = nominal_hysteresis();
    let comp = Compensator::new(FeedforwardModel::Pi(model.clone()), -1e3, 1e3, 40.0);
    let mut ctrl = SlaveController::new(nominal.clone(), imp.clone(), &control, comp);
    let (m_hat, b_hat, k_hat) = (
        nominal.mass_kg,
        nominal.damping_n_s_per_m,
        nominal.stiffness_n_per_m,
    );
    let (m, b, k, gain) = plant;
    let dt = 1.0 / control.rate_hz;
    let mut fwd = model.rest_state(40.0);
    // The law's model output H (m); the plant's drive is gain·H.
    let h0 = model.step(&mut fwd, 40.0) * 1e-6;
    // Start at the plant's equilibrium under the rest voltage.
    let x0 = gain * h0;
    let (mut x, mut v) = (x0, 0.0f64);
    let (mut e_d, mut de_d) = (0.0f64, 0.0f64);
    let mut p_true_lp = teleop_common::filters::LowPass::new(control.perturbation_filter_hz);
    let (mut worst_dev, mut peak_err): (f64, f64) = (0.0, 0.0);
    let (mut sum_p2, mut sum_err2, mut n_p) = (0.0f64, 0.0f64, 0usize);
    let mut h_applied = h0;
    let sub = 20;
    let reference = |t: f64| {
        let w = std::f64::consts::TAU * 0.5;
        SlaveReference {
            x_m: x0 + 10e-6 * (w * t).sin(),
            v_m_s: 10e-6 * w * (w * t).cos(),
            a_m_s2: -10e-6 * w * w * (w * t).sin(),
        }
    };
    ctrl.align_surface(x, &reference(0.0));
    for n in 0..(3.0 / dt) as usize {
        let t = n as f64 * dt;
        let f_e = 0.005 * (0.5 - 0.5 * (std::f64::consts::TAU * 0.7 * t).cos());
        // The true perturbation in the law's terms, P = m̂ẍ + b̂ẋ + k̂x − k̂ H(v(t−δ)) + F_e,
        // with the plant's own acceleration (eq 6 solved for ẍ).
        let acc_now = (k * gain * h_applied - b * v - k * x - f_e) / m;
        let p_true = m_hat * acc_now + b_hat * v + k_hat * x - k_hat * h_applied + f_e;
        let p_ref = p_true_lp.update(p_true, dt);
        let out = ctrl.step(
            &SlaveInputs {
                x_m: x,
                f_e_n: f_e,
                reference: reference(t),
            },
            dt,
        );
        h_applied = model.step(&mut fwd, out.voltage_v) * 1e-6;
        let h = dt / sub as f64;
        for _ in 0..sub {
            let acc = (k * gain * h_applied - b * v - k * x - f_e) / m;
            v += acc * h;
            x += v * h;
            // The impedance the law renders now: the contact one once it sees the force.
            let (mbar, bbar) = imp.rendered(ctrl.in_contact());
            let acc_d = (-f_e - bbar * de_d - imp.stiffness_n_per_m * e_d) / mbar;
            de_d += acc_d * h;
            e_d += de_d * h;
        }
        if t > 0.2 {
            worst_dev = worst_dev.max((x - reference(t + dt).x_m - e_d).abs());
            sum_p2 += p_ref * p_ref;
            sum_err2 += (out.p_est_n - p_ref).powi(2);
            n_p += 1;
        }
        peak_err = peak_err.max(e_d.abs());
    }
    let rms = |s: f64| (s / n_p as f64).sqrt();
    (worst_dev, peak_err, rms(sum_p2), rms(sum_err2))
}

/// The same law on a plant off its nominal model (the simulated stage's 0.06 kg, 37 N·s/m,
/// 2.5e5 N/m against the nominal 0.03 kg, 30 N·s/m, 2.2e5 N/m, and a hysteresis 20 % steeper
/// than the model the inverse uses): the perturbation P is real, P_est tracks it, and with
/// P_est the closed loop still follows the desired impedance, which it does not without.
#[test]
fn perturbation_estimate_tracks_a_real_perturbation_and_restores_the_impedance() {
    let plant = (0.06, 37.0, 2.5e5, 1.2);
    let (dev_on, peak, p_rms, p_err_rms) = perturbed_closed_loop(plant, true);
    let (dev_off, _, _, _) = perturbed_closed_loop(plant, false);
    eprintln!(
        "P rms {:.4} N, P_est error rms {:.4} N; impedance deviation {:.3} um with P_est, {:.3} um without (peak {:.3} um)",
        p_rms, p_err_rms, dev_on * 1e6, dev_off * 1e6, peak * 1e6
    );
    // Measured: P 1.49 N rms, P_est off by 0.0126 N rms; 0.036 µm from the impedance with
    // P_est, 1376 µm without (peak 24 µm). The bounds are a few times those figures. (With the
    // whole command through the inverse, `inverse_bandwidth_hz = 0`, P_est was off by 0.0002 N
    // and the loop 0.003 µm from the impedance: the split's fast part goes through the mean
    // slope, so the law's belief of the force applied is no longer the model's H(v) exactly.)
    assert!(
        p_rms > 0.5,
        "the plant must really be off its nominal model ({p_rms} N)"
    );
    assert!(
        p_err_rms < 0.03 * p_rms,
        "P_est misses P by {p_err_rms} N rms"
    );
    assert!(
        dev_on < 0.1e-6,
        "with P_est: {} um off the impedance",
        dev_on * 1e6
    );
    assert!(dev_off > 10.0 * peak, "without P_est: {} um", dev_off * 1e6);
}

fn run(cfg: &Config, scenario: Scenario, duration_s: f64) -> SimOutput {
    let (model, linear) = startup_model(&cfg.slave.stage, &cfg.identification).unwrap();
    let ff = FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear);
    sim::run(
        cfg,
        ff,
        &SimOptions {
            scenario,
            duration_s,
            seed: 1,
            ..Default::default()
        },
    )
    .unwrap()
}

fn no_delay() -> Config {
    let mut cfg = Config::default();
    cfg.teleop.t1_s = 0.0;
    cfg.teleop.t2_s = 0.0;
    cfg
}

#[test]
fn free_motion_is_accurate_and_beats_every_ablation() {
    let full = run(&no_delay(), Scenario::FreeMotion, 30.0).metrics;
    assert!(full.stable, "{full:?}");
    // Measured 0.0133 µm, set by the load cell's noise through the impedance law.
    assert!(
        full.position_rmse_um < 0.04,
        "RMSE {} um",
        full.position_rmse_um
    );
    let ablate = |f: &dyn Fn(&mut Config)| -> Metrics {
        let mut cfg = no_delay();
        f(&mut cfg);
        run(&cfg, Scenario::FreeMotion, 30.0).metrics
    };
    let no_ff = ablate(&|c| c.slave.control.feedforward = false);
    let no_pest = ablate(&|c| c.slave.control.perturbation_estimation = false);
    let sgn = ablate(&|c| c.slave.control.switching = Switching::Sgn);
    eprintln!(
        "free motion RMSE: full {:.4} um, no feedforward {:.4}, no P_est {:.4}, sgn {:.4}; chattering full {:.0} V/s, sgn {:.0} V/s",
        full.position_rmse_um, no_ff.position_rmse_um, no_pest.position_rmse_um, sgn.position_rmse_um,
        full.chattering_v_per_s, sgn.chattering_v_per_s
    );
    // Without feedforward the gap is at the noise's level: the next test is what tells an
    // inverse from a broken one.
    for (name, m) in [
        ("without feedforward", &no_ff),
        ("without P_est", &no_pest),
        ("with sgn", &sgn),
    ] {
        assert!(
            full.position_rmse_um < m.position_rmse_um,
            "full scheme is not better than {name}"
        );
    }
    assert!(
        sgn.chattering_v_per_s > 5.0 * full.chattering_v_per_s,
        "sgn must chatter"
    );
}

/// The feedforward's own share. With P_est the loop absorbs the hysteresis as a perturbation,
/// so the ablation above differs at the load cell's noise (0.0136 against 0.0137 µm at seed
/// 1), and an identity inverse passes it (0.0135 µm). Without P_est the hysteresis is left to
/// the feedforward alone: the inverse must take it out, on every seed.
#[test]
fn without_p_est_the_inverse_feedforward_removes_the_hysteresis() {
    let run_seed = |feedforward: bool, seed: u64| -> Metrics {
        let mut cfg = no_delay();
        cfg.slave.control.perturbation_estimation = false;
        cfg.slave.control.feedforward = feedforward;
        let (model, linear) = startup_model(&cfg.slave.stage, &cfg.identification).unwrap();
        let ff = FeedforwardModel::select(feedforward, &model, &linear);
        let opts = SimOptions {
            scenario: Scenario::FreeMotion,
            duration_s: 30.0,
            seed,
            ..Default::default()
        };
        sim::run(&cfg, ff, &opts).unwrap().metrics
    };
    for seed in 1..=5 {
        let (with, without) = (run_seed(true, seed), run_seed(false, seed));
        let (w, wo) = (with.position_rmse_um, without.position_rmse_um);
        eprintln!("no P_est, seed {seed}: RMSE {w:.5} um with the inverse, {wo:.5} um linear");
        // Measured over seeds 1–5: 0.1604–0.1621 µm with the inverse (spread 0.0017), 25.618–
        // 25.625 µm linear, 32.09 µm with an identity inverse. 0.2 µm is the worst seed plus
        // 20 spreads; 20× is an eighth of the smallest ratio seen (158×).
        assert!(w < 0.2, "seed {seed}: {w} um with the inverse");
        assert!(
            wo > 20.0 * w,
            "seed {seed}: the inverse ({w} um) is not far better than linear ({wo} um)"
        );
        // The linear run passes the free-space limit (20 µm); the inverse's must not.
        assert!(with.stable, "seed {seed}: {with:?}");
    }
}

/// The `udp` driver's extra period of sensor age: with the default nominal mass (half the
/// true one) the slave stays accurate and chattering-free; with a nominal mass twice the true
/// one on a hysteresis-free stage, which `teleop stability --slave --sensor-age 1` finds unstable (P_est closes a
/// time-delay-control loop of gain m̂/m), it limit-cycles. At 0.05 kg the analysis gives a gain
/// margin of 2.03× at this age (controller/slave.rs, docs/hardware-in-the-loop.md).
#[test]
fn one_period_of_sensor_age_needs_the_reduced_nominal_mass() {
    use teleop_common::controller::margins::{margins, LinearStage, SlaveLaw};
    // `linear`: a hysteresis-free 1 µm/V stage with an exact linear model, the analysis's plant
    // exactly (on the built-in stage the fast part of the command meets a small-signal slope
    // below the model's mean, which lowers the loop gain and hides the instability).
    let aged = |mass_kg: f64, linear_stage: bool| -> (Metrics, bool) {
        let mut cfg = no_delay();
        cfg.slave.nominal.mass_kg = mass_kg;
        let ff = if linear_stage {
            cfg.slave.stage.hysteresis = teleop_common::plant::HysteresisFamily::BoucWen;
            cfg.slave.stage.bouc_wen.gain_um_per_v = 1.0;
            cfg.slave.stage.bouc_wen.alpha = 0.0;
            cfg.slave.stage.bouc_wen.gamma_per_v = 0.0;
            FeedforwardModel::Linear(LinearModel {
                gain: 1.0,
                offset: 0.0,
            })
        } else {
            let (model, linear) = startup_model(&cfg.slave.stage, &cfg.identification).unwrap();
            FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear)
        };
        let opts = SimOptions {
            scenario: Scenario::FreeMotion,
            duration_s: 30.0,
            sensor_age_periods: 1,
            ..Default::default()
        };
        let st = &cfg.slave.stage;
        let stage = LinearStage {
            mass_kg: st.mass_kg,
            damping_n_s_per_m: st.damping_n_s_per_m,
            stiffness_n_per_m: st.stiffness_n_per_m,
            gain_ratio: 1.0,
            inverse_gain_ratio: 1.0,
            sensor_age_periods: 1,
            environment_n_per_m: 0.0,
        };
        let law = SlaveLaw {
            nominal: &cfg.slave.nominal,
            impedance: &cfg.slave.impedance,
            control: &cfg.slave.control,
        };
        let predicted = margins(&law, &stage).stable;
        (sim::run(&cfg, ff, &opts).unwrap().metrics, predicted)
    };
    let fresh = run(&no_delay(), Scenario::FreeMotion, 30.0).metrics;
    let (default, default_predicted) = aged(Config::default().slave.nominal.mass_kg, false);
    let (heavy, heavy_predicted) = aged(0.12, true);
    eprintln!(
        "sensor age 1: RMSE {:.4} um / chattering {:.0} V/s at the default nominal mass, {:.4} um / {:.0} V/s at 0.12 kg on a linear stage (no age: {:.4} um / {:.0} V/s)",
        default.position_rmse_um, default.chattering_v_per_s,
        heavy.position_rmse_um, heavy.chattering_v_per_s,
        fresh.position_rmse_um, fresh.chattering_v_per_s
    );
    assert!(default_predicted && !heavy_predicted);
    assert!(default.stable, "{default:?}");
    assert!(default.position_rmse_um < 1.2 * fresh.position_rmse_um);
    assert!(default.chattering_v_per_s < 1.5 * fresh.chattering_v_per_s);
    assert!(
        !heavy.stable || heavy.chattering_v_per_s > 10.0 * default.chattering_v_per_s,
        "a nominal mass the analysis finds unstable limit-cycles with one period of sensor age"
    );
}

/// Means of F_h and of k_f F_e^d over the second half of each contact hold, with the standard
/// error of the F_h mean (from 0.25 s block means: the load-cell noise, amplified by J̄/j and
/// low-passed by the hand, is correlated over a few hundred milliseconds), and the mean angle.
fn hold_forces(out: &SimOutput, cfg: &Config) -> Vec<(f64, f64, f64, f64)> {
    let wall = cfg.environment.contact_position_um;
    let mut res = vec![];
    let rows = &out.master;
    let mut start = 0;
    for i in 1..=rows.len() {
        if i == rows.len() || rows[i].x_intended_um != rows[start].x_intended_um {
            let seg = &rows[start..i];
            let long = seg.len() > 1000
                && seg[seg.len() - 1].t_s - seg[0].t_s >= 0.9 * cfg.operator.hold_s;
            if long && seg.iter().all(|r| r.x_s_d_um > wall && r.feedback >= 1.0) {
                let tail = &seg[seg.len() / 2..];
                let n = tail.len() as f64;
                let mean_h = tail.iter().map(|r| r.f_h_n).sum::<f64>() / n;
                let blocks: Vec<f64> = tail
                    .chunks(250)
                    .filter(|c| c.len() == 250)
                    .map(|c| c.iter().map(|r| r.f_h_n).sum::<f64>() / 250.0)
                    .collect();
                let nb = blocks.len() as f64;
                let var =
                    blocks.iter().map(|b| (b - mean_h).powi(2)).sum::<f64>() / (nb - 1.0).max(1.0);
                res.push((
                    mean_h,
                    tail.iter().map(|r| r.reflected_n).sum::<f64>() / n,
                    (var / nb).sqrt(),
                    tail.iter().map(|r| r.theta_rad).sum::<f64>() / n,
                ));
            }
            start = i;
        }
    }
    res
}

/// With the controller's model equal to its device, a held handle in contact feels exactly
/// `k_f F_e^d`; with the default device, off `[master.nominal]`, the law leaves the static
/// error `(J̄/ĵ)(k − k̂) θ/L` on top (−0.22 N at θ ≈ 2.2 rad), whatever kf.
#[test]
fn delayed_contact_is_stable_and_reflects_the_scaled_force() {
    for (kf, exact) in [(1.0, true), (100.0, true), (1.0, false), (100.0, false)] {
        let mut cfg = Config::default();
        cfg.teleop.t1_s = 0.8;
        cfg.teleop.t2_s = 0.7;
        cfg.teleop.kf = kf;
        if exact {
            cfg = cfg.with_exact_master_model();
        }
        let out = run(&cfg, Scenario::Contact, 60.0);
        let m = &out.metrics;
        assert!(m.stable, "kf = {kf}: {m:?}");
        let holds = hold_forces(&out, &cfg);
        assert!(
            holds.len() >= 3,
            "kf = {kf}: only {} contact holds",
            holds.len()
        );
        let (n, d) = (&cfg.master.nominal, &cfg.master.device);
        let static_n_per_rad = cfg.master.impedance.inertia_kg_m2 / n.inertia_kg_m2
            * (d.stiffness_n_m_per_rad - n.stiffness_n_m_per_rad)
            / n.lever_arm_m;
        // At rest the master's impedance (k̄m = 0) leaves F_h = k_f F_e^d plus the model's
        // static error.
        let want = |h: &(f64, f64, f64, f64)| h.1 + static_n_per_rad * h.3;
        for &(_, reflected, se, _) in &holds {
            assert!(reflected > 0.0, "kf = {kf}: no force reflected in contact");
            assert!(
                se < 0.5 * reflected.max(2e-3),
                "kf = {kf}: the hold is too noisy to judge (± {se} N)"
            );
        }
        // The mean over the holds within 10 % of the reflected force, plus three standard
        // errors of that mean from the spread between holds. (One hold's block standard error
        // misses the load-cell noise that the hand low-passes over seconds: at kf = 1, 2.4 mN
        // reflected against 2 mN of noise, single holds of the same run scatter by ±0.9 mN
        // across seeds.)
        let n = holds.len() as f64;
        let diffs: Vec<f64> = holds.iter().map(|h| h.0 - want(h)).collect();
        let mean_diff = diffs.iter().sum::<f64>() / n;
        let spread =
            (diffs.iter().map(|d| (d - mean_diff).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        let reflected = holds.iter().map(|h| h.1).sum::<f64>() / n;
        assert!(
            mean_diff.abs() < 0.1 * reflected + 3.0 * spread / n.sqrt(),
            "kf = {kf}, exact model {exact}: hand force off the expected by {mean_diff} N on average (reflected {reflected} N, spread {spread} N over {n} holds)"
        );
        if kf >= 100.0 {
            // Where the force stands well above the noise, every hold on its own.
            for h in &holds {
                let (f_h, reflected, se, _) = *h;
                assert!(
                    (f_h - want(h)).abs() < 0.1 * reflected + 3.0 * se,
                    "kf = {kf}, exact model {exact}: hand force {f_h} N (± {se}) vs {} N (reflected {reflected} N)",
                    want(h)
                );
            }
        }
    }
}

#[test]
fn llewellyn_verdict_agrees_with_simulation() {
    let (mut rejected_and_unstable, mut passed_and_stable) = (0, 0);
    for &(kf, bm) in &[
        (1.0, 0.7),
        (100.0, 0.7),
        (100.0, 0.3),
        (1e4, 0.02),
        (3e4, 0.02),
        (3e4, 0.7),
    ] {
        for &t in &[0.0, 1.5] {
            let mut cfg = Config::default();
            // The design itself, without the guard that would fade feedback out past its limit.
            cfg.stabilizer.delay_guard = false;
            cfg.teleop.kf = kf;
            cfg.master.impedance.damping_n_m_s_per_rad = bm;
            cfg.teleop.t1_s = t * 0.8 / 1.5;
            cfg.teleop.t2_s = t * 0.7 / 1.5;
            let verdict =
                analyze(&cfg.two_port(), 1e-3, cfg.analysis_band().1, 500).absolutely_stable;
            let m = run(&cfg, Scenario::Contact, 40.0).metrics;
            eprintln!(
                "kf {kf}, b̄m {bm}, T1+T2 {t}: analyzer {verdict}, simulation stable {} ({:?})",
                m.stable, m.unstable_reason
            );
            assert!(
                !verdict || m.stable,
                "analyzer says stable but the simulation is not: kf {kf}, b̄m {bm}, T {t}"
            );
            if !verdict && !m.stable {
                rejected_and_unstable += 1;
            }
            if verdict && m.stable {
                passed_and_stable += 1;
            }
            // Without delay η = g + 1 ≥ 1 for any passive gains; with the paper's delay the
            // shipped damping passes at kf = 1 and 100 and a 35× smaller one does not.
            let expected = match (t > 0.0, kf, bm) {
                (false, _, _) => Some(true),
                (true, k, b) if k <= 100.0 && b == 0.7 => Some(true),
                (true, _, 0.02) => Some(false),
                _ => None,
            };
            if let Some(e) = expected {
                assert_eq!(verdict, e, "analyzer verdict for kf {kf}, b̄m {bm}, T {t}");
            }
        }
    }
    // Both kinds of agreement occur, so neither a constant "stable" nor "unstable" passes.
    assert!(
        rejected_and_unstable >= 3,
        "only {rejected_and_unstable} rejected sets went unstable in simulation"
    );
    assert!(
        passed_and_stable >= 6,
        "only {passed_and_stable} passing sets were stable in simulation"
    );
}

/// A 10⁵ N/m wall holds the compliant slave about 20 µm off its reference (x̃ = −F_e/k̄s by
/// design): with the paper's damping and with 35× less, the run is stable, although that
/// error is above the old 20 µm "divergence" threshold.
#[test]
fn a_compliant_slave_held_by_a_stiff_wall_is_stable() {
    for bm in [0.7, 0.02] {
        let mut cfg = Config::default();
        cfg.environment.stiffness_n_per_m = 1e5;
        cfg.master.impedance.damping_n_m_s_per_rad = bm;
        let m = run(&cfg, Scenario::Contact, 40.0).metrics;
        assert!(
            m.position_max_error_um > 19.0,
            "b̄m {bm}: the wall should hold the slave off ({} um)",
            m.position_max_error_um
        );
        assert!(m.stable, "b̄m {bm}: {:?}", m.unstable_reason);
        assert!(m.oscillation_um < 1.0, "b̄m {bm}: {}", m.oscillation_um);
    }
}

/// `stiff-contact` at T1 + T2 = 1.5 s: the fixed low-damping design (b̄m = 0.02, 26× below
/// Llewellyn's 0.53) oscillates unguarded, with the reason given; the shipped Llewellyn design
/// does not. With the delay guard on (the default) the low design never reflects force (its
/// Llewellyn limit is below any delay), so it stays stable, decoupled.
#[test]
fn stiff_contact_diverges_with_low_damping_and_not_with_the_llewellyn_design() {
    let mut low = Config::default();
    low.master.impedance.damping_n_m_s_per_rad = 0.02;
    low.stabilizer.delay_guard = false;
    let m = run(&low, Scenario::StiffContact, 40.0).metrics;
    assert!(!m.stable, "{m:?}");
    let reason = m.unstable_reason.clone().unwrap_or_default();
    assert!(reason.contains("oscillated"), "{reason}");
    // Measured 9.7 µm of motion out, back and out again (limit 2 µm).
    assert!(m.oscillation_um > 5.0, "{}", m.oscillation_um);
    low.stabilizer.delay_guard = true;
    let guarded = run(&low, Scenario::StiffContact, 40.0);
    assert!(
        guarded.metrics.stable,
        "{:?}",
        guarded.metrics.unstable_reason
    );
    assert!(guarded.master.iter().all(|r| r.feedback == 0.0));
    let m = run(&Config::default(), Scenario::StiffContact, 40.0).metrics;
    assert!(m.stable, "{:?}", m.unstable_reason);
    assert!(m.oscillation_um < 0.5, "{}", m.oscillation_um);
    // The Llewellyn design's price: the drag of 70 N·s/m at the handle.
    assert!(m.force_tracking_rmse_n.is_some() && m.drag_n.unwrap() > 0.3);
}

/// `adaptive` through a delay step 0.2 s → 3 s mid-run in `stiff-contact`: every period it
/// renders at least Llewellyn's smallest b̄m for the round trip the master measured (straight
/// from the analysis, not the table) times the margin, rises at once at the step, and stays
/// stable, where the fixed low-damping design oscillates through the same step.
#[test]
fn adaptive_never_renders_less_than_llewellyn_needs_for_the_measured_round_trip() {
    use teleop_common::stability::{min_master_damping, StabilizerKind};
    let mut cfg = Config::default();
    cfg.teleop.t1_s = 0.1;
    cfg.teleop.t2_s = 0.1;
    cfg.stabilizer.kind = StabilizerKind::Adaptive;
    let run_step = |cfg: &Config| {
        let (model, linear) = startup_model(&cfg.slave.stage, &cfg.identification).unwrap();
        let ff = FeedforwardModel::select(true, &model, &linear);
        let opts = SimOptions {
            scenario: Scenario::StiffContact,
            duration_s: 50.0,
            delay_step: Some((20.0, 1.6, 1.4)),
            // The step's gap sends the slave safe on purpose: judged, not refused, by it.
            limits: fault_limits(),
            ..Default::default()
        };
        sim::run(cfg, ff, &opts).unwrap()
    };
    let out = run_step(&cfg);
    let band = cfg.analysis_band();
    let need = |rtt: f64| {
        let mut p = cfg.two_port();
        p.t1 = rtt * 0.5;
        p.t2 = rtt * 0.5;
        min_master_damping(&p, band.0, band.1, cfg.analysis.points_per_decade)
            * cfg.stabilizer.margin
    };
    let (n02, n3) = (need(0.2), need(3.0));
    assert!(n3 > 3.0 * n02, "{n3} vs {n02}");
    let mut seen = (0, 0);
    for r in out.master.iter().filter(|r| r.rtt_s.is_finite()) {
        let n = if r.rtt_s < 1.0 { n02 } else { n3 };
        assert!(
            r.bm_n_m_s_per_rad >= n * (1.0 - 1e-9),
            "t {} s: b̄m {} under {n} for a {} s round trip",
            r.t_s,
            r.bm_n_m_s_per_rad,
            r.rtt_s
        );
        if r.rtt_s < 1.0 {
            seen.0 += 1;
        } else {
            seen.1 += 1;
        }
    }
    assert!(seen.0 > 10_000 && seen.1 > 10_000, "{seen:?}");
    let m = &out.metrics;
    assert!(m.stable, "{:?}", m.unstable_reason);
    assert!(m.bm_max_n_m_s_per_rad.unwrap() >= n3 * (1.0 - 1e-9));
    let mut low = Config::default();
    low.teleop.t1_s = 0.1;
    low.teleop.t2_s = 0.1;
    low.master.impedance.damping_n_m_s_per_rad = 0.02;
    low.stabilizer.delay_guard = false;
    let m = run_step(&low).metrics;
    assert!(!m.stable, "{m:?}");
}

/// `tdpa` (time-domain passivity over b̄m = 0.02) in `stiff-contact` at T1 + T2 = 1.5 s and
/// 3 s, where the same fixed low damping alone oscillates (docs/stabilisers.md: 15.3 and
/// 23.8 µm out, back and out again): the passivity controllers keep the master from
/// oscillating (measured 0 and 0.27 µm, `teleop sim --duration 40 --json --scenario
/// stiff-contact --delay 0.8,0.7 --stabilizer tdpa`, and `--delay 1.5,1.5`: it is pushed back
/// by the delayed contact force, 5.7 and 15.8 µm, and rests there),
/// dissipating energy to do so, and the master still renders the low damping in free motion.
#[test]
fn tdpa_is_stable_in_stiff_contact_where_the_fixed_low_damping_diverges() {
    use teleop_common::stability::StabilizerKind;
    for (t1, t2) in [(0.8, 0.7), (1.5, 1.5)] {
        let mut low = Config::default();
        low.teleop.t1_s = t1;
        low.teleop.t2_s = t2;
        low.master.impedance.damping_n_m_s_per_rad = 0.02;
        low.stabilizer.delay_guard = false;
        let fixed = run(&low, Scenario::StiffContact, 40.0).metrics;
        assert!(!fixed.stable, "{t1},{t2}: {fixed:?}");
        let mut cfg = low.clone();
        cfg.master.impedance = Config::default().master.impedance;
        cfg.stabilizer = Config::default().stabilizer;
        cfg.stabilizer.kind = StabilizerKind::Tdpa;
        let out = run(&cfg, Scenario::StiffContact, 40.0);
        let m = &out.metrics;
        assert!(m.stable, "{t1},{t2}: {:?}", m.unstable_reason);
        assert!(
            m.oscillation_um < 0.2 * fixed.oscillation_um,
            "{t1},{t2}: {} vs {}",
            m.oscillation_um,
            fixed.oscillation_um
        );
        // The master's damper acted (b̄m above the base at times), and never past its cap.
        let base = cfg.stabilizer.tdpa.damping_n_m_s_per_rad;
        let cap = base + cfg.stabilizer.tdpa.damping_cap_n_m_s_per_rad;
        assert!(out.master.iter().any(|r| r.bm_n_m_s_per_rad > base));
        assert!(out
            .master
            .iter()
            .all(|r| r.bm_n_m_s_per_rad >= base && r.bm_n_m_s_per_rad <= cap + 1e-12));
    }
}

/// The goal at T1 + T2 = 1.5 s, kf = 100, in `contact`: `tdpa` has at most a third of
/// the fixed Llewellyn design's drag and force-tracking error (measured 0.135 N against
/// 3.135 N, and 0.442 N against 2.690 N, `teleop sim --duration 40 --json --stabilizer
/// tdpa|llewellyn`), and stays stable.
#[test]
fn tdpa_has_a_third_of_the_llewellyn_designs_drag_and_force_error() {
    use teleop_common::stability::StabilizerKind;
    let fixed = run(&Config::default(), Scenario::Contact, 40.0).metrics;
    let mut cfg = Config::default();
    cfg.stabilizer.kind = StabilizerKind::Tdpa;
    let m = run(&cfg, Scenario::Contact, 40.0).metrics;
    assert!(m.stable && fixed.stable, "{:?}", m.unstable_reason);
    let (d, df) = (m.drag_n.unwrap(), fixed.drag_n.unwrap());
    let (f, ff) = (
        m.force_tracking_rmse_n.unwrap(),
        fixed.force_tracking_rmse_n.unwrap(),
    );
    assert!(d <= df / 3.0, "drag {d} vs {df}");
    assert!(f <= ff / 3.0, "force tracking {f} vs {ff}");
}

/// 10 % of the messages lost each way (`SimOptions::loss`): `tdpa` keeps what each side
/// believes of the other's energy to the largest received, so it stays stable in `contact`
/// with the same third of the fixed design's drag and force error.
#[test]
fn tdpa_keeps_its_goal_with_ten_percent_loss() {
    use teleop_common::stability::StabilizerKind;
    let mut cfg = Config::default();
    cfg.stabilizer.kind = StabilizerKind::Tdpa;
    let (model, linear) = startup_model(&cfg.slave.stage, &cfg.identification).unwrap();
    let ff = FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear);
    let opts = |loss| SimOptions {
        scenario: Scenario::Contact,
        duration_s: 40.0,
        loss,
        ..Default::default()
    };
    let lossy = sim::run(&cfg, ff.clone(), &opts(0.1)).unwrap();
    let clean = sim::run(&cfg, ff.clone(), &opts(0.0)).unwrap();
    // The loss is real: the slave's newest master message is older than one exchange period
    // far more often.
    let stale = |o: &SimOutput| o.slave.iter().filter(|r| r.peer_age_s > 1.5e-3).count();
    assert!(
        stale(&lossy) > 10 * stale(&clean).max(1),
        "{} vs {}",
        stale(&lossy),
        stale(&clean)
    );
    let m = &lossy.metrics;
    assert!(m.stable, "{:?}", m.unstable_reason);
    let fixed = run(&Config::default(), Scenario::Contact, 40.0).metrics;
    assert!(m.drag_n.unwrap() <= fixed.drag_n.unwrap() / 3.0);
    assert!(m.force_tracking_rmse_n.unwrap() <= fixed.force_tracking_rmse_n.unwrap() / 3.0);
    assert!(
        sim::run(&cfg, ff, &opts(1.5)).is_err(),
        "a loss over 1 is refused"
    );
}

/// A delay step 0.2 s → 3 s leaves a 1.5 s gap in the master's stream. As in the nodes, the
/// simulated slave judges the stream stale after `[engage] stale_timeout_s`, goes safe holding
/// the stage where it is, and aligns and engages again once the stream is back. Held off the
/// stiff wall at the moment it goes safe, the stage stays put (it used to dip 29 µm: the
/// jump of the setpoint from the master's position to the stage's entered the law as a
/// velocity), and `tdpa` stays stable across the re-engagement.
#[test]
fn a_stale_stream_makes_the_simulated_slave_hold_where_it_is_and_engage_again() {
    use teleop_common::stability::StabilizerKind;
    let mut cfg = Config::default();
    cfg.teleop.t1_s = 0.1;
    cfg.teleop.t2_s = 0.1;
    cfg.stabilizer.kind = StabilizerKind::Tdpa;
    let (model, linear) = startup_model(&cfg.slave.stage, &cfg.identification).unwrap();
    let ff = FeedforwardModel::select(true, &model, &linear);
    let opts = SimOptions {
        scenario: Scenario::StiffContact,
        duration_s: 40.0,
        // Mid-hold: the stage rests on the wall, its reference past it.
        delay_step: Some((12.0, 1.6, 1.4)),
        limits: fault_limits(),
        ..Default::default()
    };
    let out = sim::run(&cfg, ff, &opts).unwrap();
    let safe = SlaveMode::Safe.code();
    let engaged = SlaveMode::Engaged.code();
    let first_safe = out.slave.iter().position(|r| r.mode == safe);
    let i = first_safe.expect("the slave never went safe across a 1.5 s gap");
    assert!(out.slave[i].t_s > 12.0, "safe at {} s", out.slave[i].t_s);
    let held: Vec<_> = out.slave[i..]
        .iter()
        .take_while(|r| r.mode == safe)
        .collect();
    let x0 = out.slave[i].x_s_um;
    let wall = cfg.environment.contact_position_um;
    assert!(
        x0 > wall - 0.5 && out.slave[i - 1].x_ref_um > wall + 2.0,
        "not held off the wall when it went safe: stage {x0} um, reference {} um",
        out.slave[i - 1].x_ref_um
    );
    let worst = held
        .iter()
        .map(|r| (r.x_s_um - x0).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1.0, "the held stage moved {worst} um from {x0} um");
    assert!(
        out.slave[i + held.len()..]
            .iter()
            .any(|r| r.mode == engaged),
        "never engaged again"
    );
    assert!(out.metrics.stable, "{:?}", out.metrics.unstable_reason);
}

/// The master's model error shows in the force it renders, and a calibration removes it: in the
/// contact task, with `[master.nominal]` equal to the simulated device the handle force held in
/// contact is the desired impedance's within the load cell's noise; with the default device
/// (off the nominal: inertia +15 %, friction +30 %, spring −10 %) the held error is the law's
/// `(J̄/ĵ)(k − k̂) θ/L` at the held angle; with the nominal from `calibration::master` on that
/// device (the record the rig would give, seeded) it falls back to the exact model's.
#[test]
fn the_master_models_error_shows_in_force_rendering_and_a_calibration_removes_it() {
    use teleop_common::calibration::master::{
        analyse_master, record_on_simulated_master, MasterPlan,
    };
    let base = Config::default();
    let exact = run(&base.with_exact_master_model(), Scenario::Contact, 20.0).metrics;
    let off = run(&base, Scenario::Contact, 20.0).metrics;
    let p = &base.calibration.master;
    let plan = MasterPlan::new(p, base.master.device.torque_limit_n_m, 1000.0).unwrap();
    let rows = record_on_simulated_master(&plan, &base.master.device, 5);
    let cal = analyse_master(&plan, &rows, p, base.master.nominal.lever_arm_m, "sim").unwrap();
    let mut calibrated = base.clone();
    cal.apply(&mut calibrated.master.nominal);
    let fixed = run(&calibrated, Scenario::Contact, 20.0).metrics;
    let held = |m: &teleop_common::metrics::Metrics| m.force_rendering_error_held_n.unwrap();
    let all = |m: &teleop_common::metrics::Metrics| m.force_rendering_error_n.unwrap();
    eprintln!(
        "held: exact {:.4} N, off-nominal {:.4} N, calibrated {:.4} N; in contact: {:.4}, {:.4}, {:.4} N",
        held(&exact),
        held(&off),
        held(&fixed),
        all(&exact),
        all(&off),
        all(&fixed)
    );
    assert!(exact.stable && off.stable && fixed.stable);
    assert!(held(&exact) < 0.02, "{exact:?}");
    // (J̄/ĵ)(k − k̂) θ/L at the held θ ≈ 2.2 rad: 10 · 0.001 · 2.2 / 0.1 = 0.22 N.
    let (nominal, dev) = (&base.master.nominal, &base.master.device);
    let predicted = base.master.impedance.inertia_kg_m2 / nominal.inertia_kg_m2
        * (nominal.stiffness_n_m_per_rad - dev.stiffness_n_m_per_rad)
        * 2.2
        / nominal.lever_arm_m;
    assert!(
        (held(&off) / predicted - 1.0).abs() < 0.1,
        "{} vs {predicted}",
        held(&off)
    );
    assert!(held(&off) > 10.0 * held(&exact));
    assert!(held(&fixed) < 0.03, "{fixed:?}");
    assert!(all(&fixed) < 1.5 * all(&exact), "{fixed:?}");
}

// ---------- the slave side against what arrives from the network ----------

/// A slave engaged at 20 µm on a stage that follows its reference exactly (a linear
/// feedforward: 1 µm per volt), and the master message that holds it there.
fn engaged_at_20_um() -> (SlaveSide, MasterToSlave, SlaveSensors) {
    let mut cfg = Config::default();
    cfg.engage.settle_s = 0.0;
    let linear = LinearModel {
        gain: 1.0,
        offset: 0.0,
    };
    let comp = Compensator::new(FeedforwardModel::Linear(linear), 0.0, 100.0, 20.0);
    let mut side = SlaveSide::new(&cfg.slave_side(), comp, 20.0, 1e-3);
    let mut m = MasterToSlave::new(Stamp::default());
    m.theta_rad = (20.0 - cfg.teleop.slave_offset_um) / cfg.teleop.kp_um_per_rad;
    m.damping_n_m_s_per_rad = cfg.master.impedance.damping_n_m_s_per_rad;
    m.flags = FLAG_SLAVE_STREAM_LIVE;
    m.params_digest = cfg.shared_params().digest();
    let s = SlaveSensors {
        x_um: 20.0,
        f_e_n: 0.0,
    };
    side.on_master(&m);
    for _ in 0..10 {
        side.step(1e-4, &s, true);
    }
    assert_eq!(side.step(1e-4, &s, true).mode, SlaveMode::Engaged);
    (side, m, s)
}

/// One master message asking for a rate no hand gives (an absurd velocity, hand force or
/// damping, each finite) does not drive the amplifier to its rail: the slave goes safe
/// where the stage is, its voltage slew-limited, and engages again on the next good one.
#[test]
fn an_absurd_reference_rate_sends_the_slave_safe_not_to_the_rail() {
    type Edit = fn(&mut MasterToSlave);
    let edits: [(&str, Edit); 4] = [
        ("velocity", |m| m.theta_dot_rad_s = 1e6),
        ("hand force", |m| m.f_h_n = 1e9),
        ("damping", |m| {
            m.damping_n_m_s_per_rad = 1e300;
            m.theta_dot_rad_s = 0.01;
        }),
        ("echoed force", |m| m.f_e_d_echo_n = -1e9),
    ];
    for (what, edit) in edits {
        let (mut side, good, s) = engaged_at_20_um();
        let v0 = side.step(1e-4, &s, true).out.voltage_v;
        let mut bad = good;
        edit(&mut bad);
        side.on_master(&bad);
        let slew = Config::default().slave.control.safe_slew_v_per_s * 1e-4;
        for k in 0..5 {
            let t = side.step(1e-4, &s, true);
            assert_eq!(t.mode, SlaveMode::Safe, "{what}, step {k}");
            let dv = t.out.voltage_v - v0;
            assert!(
                dv.abs() <= (k + 1) as f64 * slew + 1e-9,
                "{what}, step {k}: {} V from {v0} V",
                t.out.voltage_v
            );
        }
        assert!(
            side.implausible_reference_periods() >= 1,
            "{what}: not counted"
        );
        side.on_master(&good);
        let engaged = (0..100).any(|_| side.step(1e-4, &s, true).mode == SlaveMode::Engaged);
        assert!(engaged, "{what}: never engaged again");
    }
}

/// The bounds leave an honest reference alone: the ones a hand gives are followed.
#[test]
fn a_fast_hand_is_still_followed() {
    let (mut side, mut m, s) = engaged_at_20_um();
    m.theta_dot_rad_s = 10.0;
    m.f_h_n = 50.0;
    side.on_master(&m);
    assert_eq!(side.step(1e-4, &s, true).mode, SlaveMode::Engaged);
    assert_eq!(side.implausible_reference_periods(), 0);
}

fn engaged_slave_msg(f_e_n: f64) -> SlaveToMaster {
    SlaveToMaster {
        mode: SlaveMode::Engaged.code(),
        f_e_n,
        params_digest: Config::default().shared_params().digest(),
        ..SlaveToMaster::new(Stamp::default())
    }
}

/// A force past `max_slave_force_n` is not rendered: the last plausible one fades out, it
/// is counted, and a plausible force brings feedback back. The motor's limit bounds the
/// command whatever force is rendered.
#[test]
fn the_master_renders_no_implausible_force_and_no_torque_past_the_motors_limit() {
    let cfg = Config::default();
    let p = cfg.master_side();
    let mut m = MasterSide::new(&p);
    let s = MasterSensors {
        theta_rad: 0.1,
        f_h_n: 0.0,
        estop_pressed: false,
    };
    let dt = 1.0 / cfg.master.control.rate_hz;
    let run = |m: &mut MasterSide, f: f64, periods: usize| {
        let mut last = None;
        for _ in 0..periods {
            m.on_slave(&engaged_slave_msg(f));
            last = Some(m.step(dt, &s, true));
        }
        last.unwrap()
    };
    let fade = (cfg.master.control.force_fade_s / dt).ceil() as usize + 2;
    let t = run(&mut m, 0.05, fade);
    assert_eq!((t.feedback, t.f_e_d_n), (1.0, 0.05));
    for f in [1e306, f64::MAX, -p.max_slave_force_n * 1.01] {
        let t = run(&mut m, f, fade);
        assert_eq!(t.feedback, 0.0, "{f}");
        assert_eq!(t.f_e_d_n, 0.05, "the last plausible force is kept: {f}");
        assert!(t.out.u_n_m.abs() <= p.torque_limit_n_m);
    }
    assert_eq!(m.implausible_force_messages(), 3 * fade as u64);
    assert_eq!(m.torque_limited_periods(), 0);
    // Plausible but more than the motor gives at this scale: cut to the limit.
    let f = 0.9 * p.max_slave_force_n;
    assert!(p.kf * f * p.model.lever_arm_m > p.torque_limit_n_m);
    let t = run(&mut m, f, fade);
    assert_eq!((t.feedback, t.f_e_d_n), (1.0, f));
    assert_eq!(t.out.u_n_m.abs(), p.torque_limit_n_m);
    assert!(m.torque_limited_periods() > 0);
    assert_eq!(m.implausible_force_messages(), 3 * fade as u64);
}

/// The limits of a run whose safe entry the test causes itself (a delay step's gap): the
/// yardstick reports the disengagement without refusing the run for it.
fn fault_limits() -> teleop_common::metrics::StabilityLimits {
    let mut l = teleop_common::metrics::StabilityLimits::default();
    l.yardstick.allow_disengagement = true;
    l
}
