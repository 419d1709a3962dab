//! Hysteresis benchmarks: one streaming forward + inverse step (n = 25, m = 15) and the
//! identification of a 100 000-sample record. Run: `cargo bench -p teleop-common --bench hysteresis`.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use teleop_common::hysteresis::{identify, IdentifyOptions};
use teleop_common::plant::PiezoStageParams;
use teleop_common::stage_records::identification_record;

fn bench(c: &mut Criterion) {
    let params = PiezoStageParams::default();
    let rec = identification_record(&params, 99.999, 7);
    assert_eq!(rec.voltage_v.len(), 100_000);
    let id = identify(
        &rec.voltage_v,
        &rec.displacement_um,
        IdentifyOptions::default(),
    )
    .unwrap();
    let model = id.model;
    let inverse = model.inverse();
    let mut fwd = model.rest_state(0.0);
    let mut inv = vec![0.0; inverse.n_play()];
    inverse.state_from_forward(&fwd, &mut inv);
    let mut k = 0usize;
    c.bench_function("hysteresis_step_forward_plus_inverse_n25_m15", |b| {
        b.iter(|| {
            k = k.wrapping_add(1);
            let x_d = 50.0 + 40.0 * ((k % 2000) as f64 * 0.00314).sin();
            let v = inverse.step(&mut inv, black_box(x_d));
            black_box(model.step(&mut fwd, v))
        })
    });
    let mut g = c.benchmark_group("identification");
    g.sample_size(10);
    g.bench_function("identify_100k_samples_n25_m15", |b| {
        b.iter(|| {
            identify(
                black_box(&rec.voltage_v),
                black_box(&rec.displacement_um),
                IdentifyOptions {
                    parallel: true,
                    ..IdentifyOptions::default()
                },
            )
            .unwrap()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
