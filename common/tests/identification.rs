//! Identification on records of known models: the figures it reports are the model's own
//! prediction, a record that starts mid-range gets a start state consistent with its first
//! samples, and cross-validation picks the extended class only where it predicts better.

use teleop_common::hysteresis::{
    identify, start_level, ClassChoice, DeadZoneSuperposition, DuhemSuperposition, FitReport,
    IdentifyOptions, ModelClass, ModifiedPi, OffsetMode, PlaySuperposition, Units,
};

/// A PI model with a saturating output, over inputs 0…100.
fn pi_truth() -> ModifiedPi {
    let n = 8;
    let r: Vec<f64> = (0..n)
        .map(|i| i as f64 * 100.0 / (2.0 * n as f64))
        .collect();
    let play =
        PlaySuperposition::new(r, vec![0.5, 0.2, 0.15, 0.1, 0.08, 0.05, 0.03, 0.02]).unwrap();
    let sat = DeadZoneSuperposition::new(vec![0.0, 20.0, 40.0], vec![1.0, -0.3, -0.2]).unwrap();
    ModifiedPi::new(play, sat, 0.0, 0.0, 5.0, Units::default()).unwrap()
}

/// A triangle wave between 0 and `amp(t)` at 0.5 Hz, 1 kHz samples, starting at 0.
fn triangle(seconds: f64, amp: impl Fn(f64) -> f64) -> Vec<f64> {
    (0..(seconds * 1000.0) as usize)
        .map(|k| {
            let t = k as f64 / 1000.0;
            amp(t) * (1.0 - (2.0 * (t * 0.5).fract() - 1.0).abs())
        })
        .collect()
}

/// A deterministic ±`amp` disturbance (sensor noise stand-in).
fn noise(k: usize, amp: f64) -> f64 {
    amp * ((k as f64 * 12.9898).sin() * 43_758.545).fract()
}

/// `truth`'s output from rest at 0 under `input`, with the ±`amp` disturbance added.
fn measured(truth: &ModifiedPi, input: &[f64], amp: f64) -> Vec<f64> {
    truth
        .predict(input, &mut truth.rest_state(0.0))
        .iter()
        .enumerate()
        .map(|(k, x)| x + noise(k, amp))
        .collect()
}

fn opts(n: usize, class: ClassChoice) -> IdentifyOptions {
    IdentifyOptions {
        n_play: n,
        n_dead_zone: 15,
        class,
        ..Default::default()
    }
}

#[test]
fn the_reported_fit_is_the_models_own_prediction_also_for_thinned_records() {
    // 20 000 samples: longer than the search works on, so the record is thinned.
    let input = triangle(20.0, |t| 100.0 - 3.0 * t);
    let output = measured(&pi_truth(), &input, 0.05);
    for class in [ClassChoice::Pi, ClassChoice::Extended] {
        let id = identify(&input, &output, opts(8, class)).unwrap();
        let again = FitReport::new(&output, &id.predict(&input), None);
        assert!(
            (again.rms - id.fit.rms).abs() <= 1e-9 * (1.0 + id.fit.rms)
                && (again.max - id.fit.max).abs() <= 1e-9 * (1.0 + id.fit.max),
            "{class:?}: reported {:?}, model {again:?}",
            id.fit
        );
        assert!(id.fit.rms_pct < 0.2, "{class:?}: {:?}", id.fit);
        let v = id.validation.expect("a 20 000-sample record has folds");
        assert_eq!(v.folds, 5);
        assert_eq!(v.fold_rms_pct.len(), 5);
        assert!(v.rms_pct < 0.2, "{class:?}: {v:?}");
    }
}

#[test]
fn a_record_that_starts_mid_range_starts_from_a_state_consistent_with_its_first_samples() {
    let truth = pi_truth();
    // The stage rests at 0; the record starts when the drive is already at 60 (a sine
    // around it), as a recording started after the amplifier's first step does.
    let input: Vec<f64> = (0..8000)
        .map(|k| 50.0 + 48.0 * (std::f64::consts::TAU * k as f64 / 1000.0 + 0.2).sin())
        .collect();
    let output = truth.predict(&input, &mut truth.rest_state(0.0));
    let id = identify(&input, &output, opts(8, ClassChoice::Pi)).unwrap();
    assert_eq!(
        id.start_level,
        input.iter().copied().fold(f64::INFINITY, f64::min),
        "the state of a stage that came from below its range"
    );
    let range = id.fit.range;
    let first = (id.predict(&input)[0] - output[0]).abs();
    let from_rest = {
        let m = &id.model;
        (m.predict(&input[..1], &mut m.rest_state(input[0]))[0] - output[0]).abs()
    };
    assert!(
        first < 0.01 * range && from_rest > 0.05 * range,
        "sample 0: {first} from the estimated state, {from_rest} from rest at the first sample (range {range})"
    );
    // The same estimate for a new record of the model, with an unknown sensor offset.
    let shifted: Vec<f64> = output.iter().map(|x| x - 40.0).collect();
    let level = start_level(&id.model, &input, Some(&shifted), OffsetMode::Remove);
    assert!(level < input[0] - 40.0, "estimated {level} V");
    assert_eq!(
        start_level(&id.model, &input, None, OffsetMode::Remove),
        id.model.input_offset()
    );
}

#[test]
fn validation_picks_the_extended_class_only_where_it_predicts_better() {
    let input = triangle(12.0, |t| 100.0 - 4.0 * t);
    // A PI stage: the modified PI model is kept.
    let output = measured(&pi_truth(), &input, 0.02);
    let id = identify(&input, &output, opts(8, ClassChoice::Auto)).unwrap();
    assert_eq!(id.choice.class, ModelClass::Pi, "{:?}", id.choice);
    let alt = id.alternative.expect("both classes are searched");
    assert_eq!(alt.choice.class, ModelClass::PiDuhem);

    // A stage with a Bouc–Wen-type memory (an operator off the identification's grid): the
    // extended class predicts the held-out segments several times better.
    let d = DuhemSuperposition::new(vec![0.025], vec![-0.3], vec![-0.12]).unwrap();
    let truth = pi_truth().with_duhem(d).unwrap();
    let output = measured(&truth, &input, 0.02);
    let id = identify(&input, &output, opts(8, ClassChoice::Auto)).unwrap();
    assert_eq!(id.choice.class, ModelClass::PiDuhem, "{:?}", id.choice);
    assert!(id.model.duhem().is_some());
    // And it predicts an excitation it never saw (minor loops around mid-range) better.
    let pi = identify(&input, &output, opts(8, ClassChoice::Pi)).unwrap();
    let held: Vec<f64> = (0..6000)
        .map(|k| {
            let t = k as f64 / 1000.0;
            50.0 - 45.0 * (0.9f64.powf(t)) * (std::f64::consts::TAU * 0.7 * t).cos()
                + 8.0 * (std::f64::consts::TAU * 3.1 * t).sin()
        })
        .collect();
    let want = truth.predict(&held, &mut truth.rest_state(0.0));
    let err = |m: &ModifiedPi| {
        FitReport::new(&want, &m.predict(&held, &mut m.rest_state(0.0)), None).rms_pct
    };
    let (e_ext, e_pi) = (err(&id.model), err(&pi.model));
    assert!(
        e_ext < 0.5 * e_pi,
        "held-out RMS {e_ext:.3} % with Duhem operators, {e_pi:.3} % without"
    );
}

#[test]
fn the_result_does_not_depend_on_the_number_of_threads() {
    // In parallel the search scores its candidates and refines its folds on the pool; the
    // pooled sums are taken in the serial order, so one thread and four give the same model
    // bit for bit, and the same as the default (one thread of its own).
    let input = triangle(12.0, |t| 100.0 - 4.0 * t);
    let output = measured(&pi_truth(), &input, 0.05);
    let on = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let parallel = IdentifyOptions {
            parallel: true,
            ..opts(8, ClassChoice::Auto)
        };
        pool.install(|| format!("{:?}", identify(&input, &output, parallel)))
    };
    let one = on(1);
    assert!(one.starts_with("Ok("), "{one}");
    assert_eq!(one, on(4));
    let serial = identify(&input, &output, opts(8, ClassChoice::Auto));
    assert_eq!(one, format!("{serial:?}"));
}
