//! The sweep runner against the simulator run by run: the same metrics bit for bit (each run is
//! seeded and independent, whatever thread it lands on), and bad keys refused by name before
//! anything runs.

use std::sync::atomic::{AtomicUsize, Ordering};

use teleop_common::config::Config;
use teleop_common::controller::FeedforwardModel;
use teleop_common::plant::Scenario;
use teleop_common::sim::{self, ModelSource, SweepRun};
use teleop_common::stage_identification::startup_model;

fn runs() -> Vec<SweepRun> {
    let short = |name: &str| SweepRun {
        duration_s: 3.0,
        ..SweepRun::new(name)
    };
    vec![
        short("default"),
        short("kf 1").with("teleop.kf", 1.0),
        SweepRun {
            seed: 7,
            scenario: Scenario::FreeMotion,
            delay_s: Some((0.2, 0.1)),
            ..short("free, other seed and delay")
        },
        short("softer stage")
            .with("slave.stage.stiffness_n_per_m", 2.0e5)
            .with("slave.control.switching", "sgn"),
        SweepRun {
            sensor_age_periods: 1,
            ..short("udp sensor age")
        },
    ]
}

#[test]
fn a_sweep_gives_the_metrics_of_its_runs_one_by_one() {
    let base = Config::default();
    let runs = runs();
    let finished = AtomicUsize::new(0);
    let results = sim::sweep(&base, &runs, &ModelSource::StartUp, &|_| {
        finished.fetch_add(1, Ordering::Relaxed);
    })
    .unwrap();
    assert_eq!(finished.load(Ordering::Relaxed), runs.len());
    assert_eq!(results.len(), runs.len());
    for (r, got) in runs.iter().zip(&results) {
        assert_eq!(&got.run, r, "results come back in the runs' order");
        let (cfg, opts) = r.resolve(&base).unwrap();
        let (model, linear) = startup_model(&cfg.slave.stage, &cfg.identification).unwrap();
        let ff = FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear);
        let alone = sim::run(&cfg, ff, &opts).unwrap();
        assert_eq!(got.metrics, alone.metrics, "{}", r.name);
        assert_eq!(got.simulated_s, alone.simulated_s, "{}", r.name);
        assert_eq!((got.kf, got.t1_s), (cfg.teleop.kf, cfg.teleop.t1_s));
    }
    // The runs differ where they should: the sweep did not run one configuration five times.
    assert_ne!(results[0].metrics, results[1].metrics);
    assert_ne!(results[0].metrics, results[3].metrics);
}

#[test]
fn a_bad_key_fails_the_sweep_before_any_run_with_the_run_and_key_named() {
    let mut runs = runs();
    runs.push(SweepRun::new("typo").with("slave.stage.stifness_n_per_m", 1.0));
    let started = AtomicUsize::new(0);
    let e = sim::sweep(&Config::default(), &runs, &ModelSource::StartUp, &|_| {
        started.fetch_add(1, Ordering::Relaxed);
    })
    .unwrap_err();
    assert!(
        e.contains("run \"typo\"") && e.contains("slave.stage.stifness_n_per_m"),
        "{e}"
    );
    assert_eq!(started.load(Ordering::Relaxed), 0, "nothing ran");
    let bad_value = [SweepRun::new("negative mass").with("slave.stage.mass_kg", -1.0)];
    let e = sim::sweep(
        &Config::default(),
        &bad_value,
        &ModelSource::StartUp,
        &|_| {},
    )
    .unwrap_err();
    assert!(e.contains("negative mass") && e.contains("mass_kg"), "{e}");
}
