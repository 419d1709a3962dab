//! The slave loop on a family of stages it was not tuned on (issue 10): 24 stages drawn, seeded,
//! across gain 0.6–1.6 µm/V, resonance 250–550 Hz, ζ 0.05–0.25, hysteresis Preisach /
//! asymmetric Bouc–Wen / none, sensor noise 1–10 nm and sensor age 0–1 period. With the
//! hysteresis model identified on each stage's own sawtooth record (the start-up
//! identification, on that stage: the hysteresis part of a calibration; the nominal dynamics
//! stay the shipped ones), free motion without delay tracks within 0.05 µm RMSE, chatters at
//! most 2× the built-in stage at the same sensor noise (per µm/V of gain), and delayed contact
//! stays stable. With the built-in stage's
//! model instead, on stages whose gain is off by up to ±40 %, the loop stays stable within
//! 0.5 µm RMSE. Prints the table.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use teleop_common::config::Config;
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
#[test]
fn calibrated_stages_of_the_family_track_without_limit_cycles_and_stay_stable_in_contact() {
    let stages = draw(24, 10);
    let mut runs = vec![];
    for s in &stages {
        runs.push(run_of(s, Scenario::FreeMotion));
        runs.push(run_of(s, Scenario::Contact));
        runs.push(reference_of(s));
    }
    let results = sweep(&runs, &ModelSource::StartUp);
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
