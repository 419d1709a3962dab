//! The slave loop on a family of stages it was not tuned on (issue 10): 24 stages drawn, seeded,
//! across gain 0.6–1.6 µm/V, resonance 250–550 Hz, ζ 0.05–0.25, hysteresis Preisach /
//! asymmetric Bouc–Wen / none, sensor noise 1–10 nm and sensor age 0–1 period. Each stage is
//! calibrated as `teleop calibrate` would on its rig (`calibration::record_on_simulated_stage`:
//! the same plan, answered in-process as a udp rig answers, with the stage's sensor age; then
//! `calibration::analyse`: its PI model, nominal m̂, b̂, k̂ and P_est filter); with that
//! calibration, free motion without delay tracks within 0.05 µm RMSE, chatters at most 2× the
//! built-in stage at the same sensor noise (per µm/V of gain), and delayed contact stays
//! stable. With the built-in stage's model instead, on stages whose gain is off by up to
//! ±40 %, the loop stays stable within 0.5 µm RMSE. Prints the tables.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use teleop_common::calibration::{analyse, record_on_simulated_stage, AnalysisInputs, Plan};
use teleop_common::config::Config;
use teleop_common::hysteresis::{IdentifyOptions, LinearModel};
use teleop_common::plant::Scenario;
use teleop_common::sim::{self, ModelSource, SweepResult, SweepRun};
use teleop_common::stage_identification::startup_model;

#[derive(Debug, Clone)]
struct Stage {
    name: String,
    gain_um_per_v: f64,
    resonance_hz: f64,
    zeta: f64,
    family: &'static str,
    noise_nm: f64,
    age: usize,
}

fn draw(n: usize, seed: u64) -> Vec<Stage> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let families = ["preisach", "bouc-wen", "none"];
    (0..n)
        .map(|i| Stage {
            name: format!("stage {i:02}"),
            gain_um_per_v: rng.gen_range(0.6..1.6),
            resonance_hz: rng.gen_range(250.0..550.0),
            zeta: rng.gen_range(0.05..0.25),
            // Every family eight times.
            family: families[i % 3],
            noise_nm: rng.gen_range(1.0..10.0),
            age: i % 2,
        })
        .collect()
}

/// The run of `stage`: its dynamics (the built-in mass; stiffness and damping from the
/// resonance and ζ), hysteresis at its gain, noise; a task that fits its travel.
fn run_of(s: &Stage, scenario: Scenario) -> SweepRun {
    let mass = 0.06;
    let w = std::f64::consts::TAU * s.resonance_hz;
    let k = mass * w * w;
    let b = 2.0 * s.zeta * mass * w;
    let mut r = SweepRun {
        scenario,
        duration_s: 20.0,
        delay_s: (scenario == Scenario::FreeMotion).then_some((0.0, 0.0)),
        sensor_age_periods: s.age,
        ..SweepRun::new(format!("{} {scenario:?}", s.name))
    }
    .with("slave.stage.mass_kg", mass)
    .with("slave.stage.stiffness_n_per_m", k)
    .with("slave.stage.damping_n_s_per_m", b)
    .with("slave.stage.sensor_noise_um", s.noise_nm * 1e-3);
    // Free motion spans home … home + 2·amplitude: keep its top below ~90 % of the travel.
    let travel_um = 100.0 * s.gain_um_per_v;
    let amplitude = (0.5 * (0.9 * travel_um - 20.0)).min(20.0);
    r = r.with("operator.free_amplitude_um", amplitude);
    match s.family {
        "preisach" => r
            .with("slave.stage.hysteresis", "preisach")
            .with("slave.stage.preisach.travel_um", travel_um),
        "bouc-wen" => r
            .with("slave.stage.hysteresis", "bouc-wen")
            // The default Bouc–Wen loop (α 0.3, asymmetric γ) has a mean slope of ~1/1.22 of g.
            .with("slave.stage.bouc_wen.gain_um_per_v", 1.22 * s.gain_um_per_v),
        _ => r
            .with("slave.stage.hysteresis", "bouc-wen")
            .with("slave.stage.bouc_wen.gain_um_per_v", s.gain_um_per_v)
            .with("slave.stage.bouc_wen.alpha", 0.0)
            .with("slave.stage.bouc_wen.gamma_per_v", 0.0),
    }
}

fn sweep(runs: &[SweepRun], models: &ModelSource) -> Vec<SweepResult> {
    sim::sweep(&Config::default(), runs, models, &|_| {}).unwrap()
}

/// The built-in stage with `s`'s sensor noise and age: what the chattering of a loop without a
/// limit cycle is at that noise (the noise passes through the law into the voltage).
fn reference_of(s: &Stage) -> SweepRun {
    SweepRun {
        scenario: Scenario::FreeMotion,
        duration_s: 20.0,
        delay_s: Some((0.0, 0.0)),
        sensor_age_periods: s.age,
        ..SweepRun::new(format!("built-in, {} nm, age {}", s.noise_nm, s.age))
    }
    .with("slave.stage.sensor_noise_um", s.noise_nm * 1e-3)
}

/// "No limit cycle" is the chattering at most 2× the built-in stage's at the same sensor noise
/// and age, times 1 µm/V over the stage's gain (the same position noise needs 1/g as many
/// volts). Against the built-in stage at its own 2 nm of noise alone, the noisier stages fail
/// by noise, not by a limit cycle: at 9.8 nm a calibrated stage chatters 319 V/s where the
/// built-in one at 9.8 nm chatters about as much.
/// `s` calibrated on its simulated rig: the model, and the overrides of the nominal plant and
/// the P_est filter the gain rule derived.
fn calibrate(s: &Stage) -> (teleop_common::calibration::SlaveCalibration, SweepRun) {
    let base = Config::default();
    let free = run_of(s, Scenario::FreeMotion);
    let (cfg, _) = free.resolve(&base).unwrap();
    let st = &cfg.slave.stage;
    let range = (st.voltage_min_v, st.voltage_max_v);
    let rate = cfg.slave.control.rate_hz;
    let plan = Plan::new(&cfg.calibration, range, range.0, rate).unwrap();
    let rows = record_on_simulated_stage(&plan, &cfg.sim_slave(), 77, s.age);
    let inputs = AnalysisInputs {
        params: &cfg.calibration,
        identify: IdentifyOptions {
            n_play: cfg.identification.n_play,
            n_dead_zone: cfg.identification.n_dead_zone,
            ..IdentifyOptions::default()
        },
        nominal_stiffness_n_per_m: cfg.slave.nominal.stiffness_n_per_m,
        impedance: &cfg.slave.impedance,
        control: &cfg.slave.control,
        // The sim driver reads in lockstep: no age beyond the rig's own.
        driver_sensor_age: 0,
    };
    let cal = analyse(&plan, &rows, &inputs, "simulated", range)
        .unwrap_or_else(|e| panic!("{}: {e}", s.name));
    (cal, free)
}

fn calibrated(run: SweepRun, cal: &teleop_common::calibration::SlaveCalibration) -> SweepRun {
    run.with("slave.nominal.mass_kg", cal.nominal.mass_kg)
        .with(
            "slave.nominal.damping_n_s_per_m",
            cal.nominal.damping_n_s_per_m,
        )
        .with(
            "slave.nominal.stiffness_n_per_m",
            cal.nominal.stiffness_n_per_m,
        )
        .with(
            "slave.control.perturbation_filter_hz",
            cal.control.perturbation_filter_hz,
        )
}

#[test]
fn calibrated_stages_of_the_family_track_without_limit_cycles_and_stay_stable_in_contact() {
    let stages = draw(24, 10);
    let cals: Vec<_> = stages.par_iter().map(calibrate).collect();
    let builtin = Config::default();
    let reference_model = startup_model(&builtin.slave.stage, &builtin.identification).unwrap();
    let mut runs = vec![];
    let mut models = vec![];
    for (s, (cal, free)) in stages.iter().zip(&cals) {
        let model = cal.model().unwrap();
        let linear = LinearModel {
            gain: cal.stage.gain_um_per_v,
            offset: 0.0,
        };
        runs.push(calibrated(free.clone(), cal));
        runs.push(calibrated(run_of(s, Scenario::Contact), cal));
        runs.push(reference_of(s));
        models.push((model.clone(), linear));
        models.push((model, linear));
        models.push(reference_model.clone());
    }
    println!("| stage | gain um/V | calibrated | resonance Hz | calibrated | zeta | calibrated | age | calibrated | noise nm | calibrated |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for (s, (cal, _)) in stages.iter().zip(&cals) {
        let f = &cal.stage;
        println!(
            "| {} | {:.3} | {:.3} | {:.1} | {:.1} | {:.3} | {:.3} | {} | {} | {:.1} | {:.1} |",
            s.name,
            s.gain_um_per_v,
            f.gain_um_per_v,
            s.resonance_hz,
            f.resonance_hz,
            s.zeta,
            f.damping_ratio,
            s.age,
            f.sensor_age_periods,
            s.noise_nm,
            f.sensor_noise_um * 1e3
        );
        // The calibration finds the stage: the mean gain within 3 % (the Bouc–Wen loop's mean
        // slope is not exactly g/1.22), resonance 1 %, ζ 10 %, the age, the noise within 0.5 nm.
        let near = |got: f64, want: f64, rel: f64| (got / want - 1.0).abs() <= rel;
        assert!(
            near(f.gain_um_per_v, s.gain_um_per_v, 0.03)
                && near(f.resonance_hz, s.resonance_hz, 0.01)
                && near(f.damping_ratio, s.zeta, 0.10)
                && f.sensor_age_periods == s.age
                && (f.sensor_noise_um * 1e3 - s.noise_nm).abs() <= 0.5,
            "{}: {f:?}",
            s.name
        );
    }
    let results = sweep(&runs, &ModelSource::PerRun(models));
    println!("| stage | gain um/V | resonance Hz | zeta | hysteresis | noise nm | age | free RMSE um | free max um | chattering V/s | built-in at that noise V/s | contact stable | contact RMSE um |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut failures = vec![];
    for (s, set) in stages.iter().zip(results.chunks(3)) {
        let (free, contact, reference) = (&set[0].metrics, &set[1].metrics, &set[2].metrics);
        println!(
            "| {} | {:.2} | {:.0} | {:.3} | {} | {:.1} | {} | {:.4} | {:.3} | {:.1} | {:.1} | {} | {:.3} |",
            s.name,
            s.gain_um_per_v,
            s.resonance_hz,
            s.zeta,
            s.family,
            s.noise_nm,
            s.age,
            free.position_rmse_um,
            free.position_max_error_um,
            free.chattering_v_per_s,
            reference.chattering_v_per_s,
            contact.stable,
            contact.position_rmse_um
        );
        let tv_bound = 2.0 * reference.chattering_v_per_s / s.gain_um_per_v;
        if !(free.stable
            && free.position_rmse_um <= 0.05
            && free.chattering_v_per_s <= tv_bound
            && contact.stable)
        {
            failures.push(s.name.clone());
        }
    }
    assert!(failures.is_empty(), "failed: {failures:?}");
}

#[test]
fn uncalibrated_with_the_gain_off_by_up_to_40_percent_stays_stable() {
    let builtin = Config::default();
    let (model, linear) = startup_model(&builtin.slave.stage, &builtin.identification).unwrap();
    let fixed = ModelSource::Fixed(Box::new(model), linear);
    let scales = [0.6, 0.7, 0.8, 0.9, 1.1, 1.2, 1.3, 1.4];
    let mut runs = vec![];
    for &g in &scales {
        for age in [0, 1] {
            let s = Stage {
                name: format!("preisach x{g} age {age}"),
                gain_um_per_v: g,
                resonance_hz: builtin.slave.stage.resonance_hz(),
                zeta: 0.151,
                family: "preisach",
                noise_nm: 2.0,
                age,
            };
            runs.push(run_of(&s, Scenario::FreeMotion));
        }
    }
    let results = sweep(&runs, &fixed);
    println!("| stage (built-in model) | free RMSE um | max um | chattering V/s | stable |");
    println!("|---|---|---|---|---|");
    for r in &results {
        let m = &r.metrics;
        println!(
            "| {} | {:.4} | {:.3} | {:.1} | {} |",
            r.run.name, m.position_rmse_um, m.position_max_error_um, m.chattering_v_per_s, m.stable
        );
    }
    for r in &results {
        assert!(r.metrics.stable, "{}: {:?}", r.run.name, r.metrics);
        assert!(
            r.metrics.position_rmse_um <= 0.5,
            "{}: RMSE {}",
            r.run.name,
            r.metrics.position_rmse_um
        );
    }
}
