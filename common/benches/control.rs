//! Control benchmarks: one master step, one slave step (with the inverse-PI feedforward and
//! P_est), and the simulator at the default rates (real-time factor = simulated / wall time):
//! 10 s tasks, the default 60 s contact run of `teleop sim`, a 10 s contact task on a Bouc–Wen
//! stage (the extended class's feedforward, identified at start-up), and a parallel sweep.
//! Run: `cargo bench -p teleop-common --bench control`.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use teleop_common::config::Config;
use teleop_common::controller::{
    Compensator, FeedforwardModel, MasterController, MasterInputs, SlaveController, SlaveInputs,
    SlaveReference,
};
use teleop_common::plant::{HysteresisFamily, Scenario};
use teleop_common::sim::{self, ModelSource, SimOptions, SweepRun};
use teleop_common::stage_identification::startup_model;

fn bench(c: &mut Criterion) {
    let cfg = Config::default();
    let (model, linear) = startup_model(&cfg.slave.stage, &cfg.identification).unwrap();

    let mut master = MasterController::new(
        cfg.master_model(),
        cfg.master.impedance.clone(),
        cfg.teleop.kf,
        cfg.master.control.velocity_filter_hz,
    );
    let mut k = 0u64;
    c.bench_function("master_controller_step", |b| {
        b.iter(|| {
            k += 1;
            let i = MasterInputs {
                theta_rad: 1.0 + 1e-4 * (k % 100) as f64,
                f_h_n: 0.3,
                f_e_d_n: 0.002,
                feedback: 1.0,
            };
            black_box(master.step(black_box(&i), 1e-3))
        })
    });

    let st = &cfg.slave.stage;
    let comp = Compensator::new(
        FeedforwardModel::Pi(model.clone()),
        st.voltage_min_v,
        st.voltage_max_v,
        0.0,
    );
    let mut slave = SlaveController::new(
        cfg.slave.nominal.clone(),
        cfg.slave.impedance.clone(),
        &cfg.slave.control,
        comp,
    );
    let mut n = 0u64;
    c.bench_function("slave_controller_step_pi_feedforward", |b| {
        b.iter(|| {
            n += 1;
            let x = 40e-6 + 10e-6 * ((n % 20_000) as f64 * 3.14e-4).sin();
            let i = SlaveInputs {
                x_m: x + 1e-8,
                f_e_n: 0.001,
                reference: SlaveReference {
                    x_m: x,
                    v_m_s: 1e-5,
                    a_m_s2: 0.0,
                },
            };
            black_box(slave.step(black_box(&i), 1e-4))
        })
    });

    let mut g = c.benchmark_group("simulator");
    g.sample_size(10);
    for scenario in [Scenario::Contact, Scenario::FreeMotion] {
        let name = format!("simulate_10s_{scenario:?}_1kHz_master_10kHz_slave");
        g.bench_function(name, |b| {
            b.iter(|| {
                let ff = FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear);
                let opts = SimOptions {
                    scenario,
                    duration_s: 10.0,
                    seed: 1,
                    ..Default::default()
                };
                black_box(sim::run(&cfg, ff, &opts).unwrap().metrics)
            })
        });
    }
    // The default `teleop sim` run: 60 s task, 66 s simulated.
    g.bench_function("simulate_60s_Contact_default_run", |b| {
        b.iter(|| {
            let ff = FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear);
            black_box(sim::run(&cfg, ff, &SimOptions::default()).unwrap().metrics)
        })
    });
    // A Bouc–Wen stage: its start-up identification picks the extended class (Duhem
    // operators), whose inverse is a Newton solve each tick.
    let mut bw = cfg.clone();
    bw.slave.stage.hysteresis = HysteresisFamily::BoucWen;
    let (bw_model, bw_linear) = startup_model(&bw.slave.stage, &bw.identification).unwrap();
    assert!(
        bw_model.duhem().is_some(),
        "the Bouc–Wen stage's model is extended"
    );
    g.bench_function("simulate_10s_Contact_bouc_wen_stage_extended_class", |b| {
        b.iter(|| {
            let ff = FeedforwardModel::select(bw.slave.control.feedforward, &bw_model, &bw_linear);
            let opts = SimOptions {
                duration_s: 10.0,
                ..Default::default()
            };
            black_box(sim::run(&bw, ff, &opts).unwrap().metrics)
        })
    });
    // Eight independent 10 s contact runs (kf and seed varied) through the sweep runner, on
    // every core; the model is given, so no start-up identification is timed.
    let runs: Vec<SweepRun> = (0..8)
        .map(|i| SweepRun {
            duration_s: 10.0,
            seed: i + 1,
            ..SweepRun::new(format!("kf {}", 10 * (i + 1))).with("teleop.kf", 10.0 * (i + 1) as f64)
        })
        .collect();
    let fixed = ModelSource::Fixed(Box::new(model.clone()), linear);
    g.bench_function("sweep_8x10s_Contact_parallel", |b| {
        b.iter(|| black_box(sim::sweep(&cfg, &runs, &fixed, &|_| {}).unwrap()))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
