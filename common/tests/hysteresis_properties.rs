//! Property tests of the modified PI model and its extended class (with Duhem operators): the
//! exact inverse (both cascades, from any consistent state), the operators' laws,
//! inverse-of-inverse, and identification.

use proptest::prelude::*;
use teleop_common::hysteresis::{
    identify, play, DeadZoneSuperposition, DuhemSuperposition, IdentifyOptions, ModifiedPi,
    PlaySuperposition, Units,
};

/// Thresholds `0 = t0 < t1 < …` from positive increments.
fn thresholds(increments: &[f64]) -> Vec<f64> {
    let mut t = vec![0.0];
    for d in &increments[1..] {
        t.push(t.last().unwrap() + d);
    }
    t
}

/// Weights whose prefix sums are the given positive numbers.
fn weights(prefix: &[f64]) -> Vec<f64> {
    let mut prev = 0.0;
    prefix
        .iter()
        .map(|&c| {
            let w = c - prev;
            prev = c;
            w
        })
        .collect()
}

prop_compose! {
    fn arb_model()(n in 1usize..8, m in 1usize..6)(
        r_inc in prop::collection::vec(0.5f64..15.0, n),
        c in prop::collection::vec(0.1f64..2.0, n),
        d_inc in prop::collection::vec(0.5f64..20.0, m),
        e in prop::collection::vec(0.1f64..2.0, m),
        offsets in (-20.0f64..20.0, -10.0f64..10.0, -30.0f64..30.0),
    ) -> ModifiedPi {
        let play = PlaySuperposition::new(thresholds(&r_inc), weights(&c)).unwrap();
        let dz = DeadZoneSuperposition::new(thresholds(&d_inc), weights(&e)).unwrap();
        ModifiedPi::new(play, dz, offsets.0, offsets.1, offsets.2, Units::default()).unwrap()
    }
}

prop_compose! {
    /// A model of the extended class: Duhem operators whose negative weights take at most 90 %
    /// of the play part's smallest prefix sum off the slope (the invertibility condition).
    fn arb_extended()(base in arb_model(), j in 1usize..4)(
        base in Just(base),
        rates in prop::collection::vec(0.005f64..0.1, j),
        asym in prop::collection::vec(-0.8f64..0.8, j),
        share in prop::collection::vec(-1.0f64..1.0, j),
    ) -> ModifiedPi {
        let mut acc = 0.0;
        let min_prefix = base.play().weights().iter().fold(f64::INFINITY, |m, w| {
            acc += w;
            m.min(acc)
        });
        let weights: Vec<f64> = share.iter().zip(&asym).map(|(&f, &a)| {
            let s_max = 2.0 / (1.0 + a);
            // Positive weights are free; negative ones share 90 % of the margin.
            if f >= 0.0 { f } else { 0.9 * f * min_prefix / (s_max * share.len() as f64) }
        }).collect();
        let d = DuhemSuperposition::new(rates, asym, weights).unwrap();
        base.with_duhem(d).unwrap()
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * (1.0 + a.abs().max(b.abs()))
}

/// A forward state reached from rest by an arbitrary input history.
fn state_after(model: &ModifiedPi, history: &[f64]) -> Vec<f64> {
    let mut s = model.rest_state(0.0);
    for &v in history {
        model.step(&mut s, v);
    }
    s
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// H(H⁻¹(x_d)) = x_d from a state reached by an arbitrary history.
    #[test]
    fn forward_of_inverse_is_identity(
        model in arb_model(),
        history in prop::collection::vec(-50.0f64..150.0, 0..30),
        desired in prop::collection::vec(-80.0f64..250.0, 1..60),
    ) {
        let mut fwd = state_after(&model, &history);
        let inv = model.inverse();
        let mut inv_state = vec![0.0; inv.n_play()];
        inv.state_from_forward(&fwd, &mut inv_state);
        for &x_d in &desired {
            let v = inv.step(&mut inv_state, x_d);
            let x = model.step(&mut fwd, v);
            prop_assert!(close(x, x_d), "x {} x_d {}", x, x_d);
        }
    }

    /// H⁻¹(H(v)) = v from a state reached by an arbitrary history.
    #[test]
    fn inverse_of_forward_is_identity(
        model in arb_model(),
        history in prop::collection::vec(-50.0f64..150.0, 0..30),
        inputs in prop::collection::vec(-60.0f64..160.0, 1..60),
    ) {
        let mut fwd = state_after(&model, &history);
        let inv = model.inverse();
        let mut inv_state = vec![0.0; inv.n_play()];
        inv.state_from_forward(&fwd, &mut inv_state);
        for &v in &inputs {
            let x = model.step(&mut fwd, v);
            let back = inv.step(&mut inv_state, x);
            prop_assert!(close(back, v), "v {} back {}", v, back);
        }
    }

    /// The state map (21) and its reverse are inverse to each other.
    #[test]
    fn state_maps_round_trip(
        model in arb_model(),
        history in prop::collection::vec(-50.0f64..150.0, 1..30),
    ) {
        let fwd = state_after(&model, &history);
        let inv = model.inverse();
        let mut s = vec![0.0; inv.n_play()];
        let mut back = vec![0.0; inv.n_play()];
        inv.state_from_forward(&fwd, &mut s);
        inv.forward_state_from_inverse(&s, &mut back);
        prop_assert!(!fwd.is_empty() && fwd.len() == back.len(), "{} vs {}", fwd.len(), back.len());
        for (a, b) in fwd.iter().zip(&back) {
            prop_assert!(close(*a, *b));
        }
    }

    /// Kuhnen's inverse applied twice gives the original operators back.
    #[test]
    fn inverse_of_inverse_is_the_model(model in arb_model()) {
        let p2 = model.play().inverse().inverse();
        let d2 = model.dead_zone().inverse().inverse();
        let pairs = [
            (p2.weights(), model.play().weights()),
            (p2.thresholds(), model.play().thresholds()),
            (d2.weights(), model.dead_zone().weights()),
            (d2.thresholds(), model.dead_zone().thresholds()),
        ];
        for (got, want) in pairs {
            prop_assert!(!want.is_empty() && got.len() == want.len(), "{} vs {}", got.len(), want.len());
            for (a, b) in got.iter().zip(want) {
                prop_assert!(close(*a, *b), "{} vs {}", a, b);
            }
        }
    }

    /// The extended class: H(H⁻¹(x_d)) = x_d from a state reached by an arbitrary history.
    #[test]
    fn extended_forward_of_inverse_is_identity(
        model in arb_extended(),
        history in prop::collection::vec(-50.0f64..150.0, 0..30),
        desired in prop::collection::vec(-80.0f64..250.0, 1..60),
    ) {
        let mut fwd = state_after(&model, &history);
        let inv = model.inverse();
        let mut inv_state = vec![0.0; inv.n_play()];
        inv.state_from_forward(&fwd, &mut inv_state);
        for &x_d in &desired {
            let v = inv.step(&mut inv_state, x_d);
            let x = model.step(&mut fwd, v);
            prop_assert!(close(x, x_d), "x {} x_d {}", x, x_d);
        }
    }

    /// The extended class: H⁻¹(H(v)) = v (the one-step map is strictly increasing).
    #[test]
    fn extended_inverse_of_forward_is_identity(
        model in arb_extended(),
        history in prop::collection::vec(-50.0f64..150.0, 0..30),
        inputs in prop::collection::vec(-60.0f64..160.0, 1..60),
    ) {
        let mut fwd = state_after(&model, &history);
        let inv = model.inverse();
        let mut inv_state = vec![0.0; inv.n_play()];
        inv.state_from_forward(&fwd, &mut inv_state);
        for &v in &inputs {
            let x = model.step(&mut fwd, v);
            let back = inv.step(&mut inv_state, x);
            prop_assert!((back - v).abs() <= 1e-7 * (1.0 + v.abs()), "v {} back {}", v, back);
        }
    }

    /// The extended class's model file round-trips (to the JSON parser's last digit), and it
    /// is written as version 2.
    #[test]
    fn extended_json_round_trip(
        model in arb_extended(),
        path in prop::collection::vec(-50.0f64..150.0, 1..30),
    ) {
        let text = model.to_json(None);
        prop_assert!(text.contains("\"version\": 2"));
        let back = ModifiedPi::from_json(&text).unwrap();
        prop_assert_eq!(back.duhem().map(|d| d.len()), model.duhem().map(|d| d.len()));
        let a = model.predict(&path, &mut model.rest_state(0.0));
        let b = back.predict(&path, &mut back.rest_state(0.0));
        prop_assert!(!a.is_empty() && a.len() == b.len(), "{} vs {}", a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            prop_assert!(close(*x, *y), "{} vs {}", x, y);
        }
    }

    /// Rate independence of the Duhem operators: splitting a move into sub-steps changes
    /// nothing.
    #[test]
    fn duhem_is_rate_independent(
        model in arb_extended(),
        path in prop::collection::vec(-50.0f64..150.0, 1..20),
        splits in 1usize..10,
    ) {
        let mut coarse = model.rest_state(0.0);
        let mut fine = coarse.clone();
        let mut prev = 0.0;
        for &v in &path {
            let a = model.step(&mut coarse, v);
            let mut b = 0.0;
            for k in 1..=splits {
                b = model.step(&mut fine, prev + (v - prev) * k as f64 / splits as f64);
            }
            prop_assert!((a - b).abs() <= 1e-9 * (1.0 + a.abs()), "{} vs {}", a, b);
            prev = v;
        }
    }

    /// Rate independence: refining a step into monotone sub-steps changes nothing.
    #[test]
    fn play_is_rate_independent(
        r in 0.0f64..20.0, y0 in -30.0f64..30.0,
        path in prop::collection::vec(-50.0f64..50.0, 1..20),
        splits in 1usize..10,
    ) {
        let mut prev = path[0];
        let mut coarse = play(prev, r, y0);
        let mut fine = coarse;
        for &x in &path[1..] {
            coarse = play(x, r, coarse);
            for k in 1..=splits {
                fine = play(prev + (x - prev) * k as f64 / splits as f64, r, fine);
            }
            prev = x;
        }
        prop_assert!((coarse - fine).abs() < 1e-12);
    }

    /// Wiping-out: a minor loop inside [lo, hi] is erased once the input leaves that range.
    #[test]
    fn play_wipes_out_minor_loops(
        r in 0.0f64..20.0, lo in -40.0f64..0.0, hi in 0.0f64..40.0,
        inner in prop::collection::vec(0.0f64..1.0, 0..10), beyond in 0.0f64..30.0,
    ) {
        let (mut with, mut without) = (0.0, 0.0);
        for x in [lo, hi] {
            with = play(x, r, with);
            without = play(x, r, without);
        }
        for &f in &inner {
            with = play(lo + f * (hi - lo), r, with);
        }
        let last = hi + beyond;
        with = play(last, r, with);
        without = play(last, r, without);
        prop_assert!((with - without).abs() < 1e-12);
    }
}

/// A sawtooth from 0 whose amplitude shrinks, so every operator is exercised.
fn training_input() -> Vec<f64> {
    (0..6000)
        .map(|k| {
            let t = k as f64 / 1000.0;
            let amp = if t < 2.0 {
                100.0
            } else {
                100.0 - 12.0 * (t - 2.0)
            };
            amp * (1.0 - (2.0 * (t * 0.5).fract() - 1.0).abs())
        })
        .collect()
}

/// Identification recovers a known PI model from noiseless data: with one dead-zone (a linear
/// output) the play weights come back exactly (up to the output gain).
#[test]
fn identification_recovers_known_play_weights() {
    let n = 8;
    let r: Vec<f64> = (0..n)
        .map(|i| i as f64 * 100.0 / (2.0 * n as f64))
        .collect();
    let true_w = vec![0.5, 0.2, 0.15, 0.1, 0.08, 0.05, 0.03, 0.02];
    let play = PlaySuperposition::new(r, true_w.clone()).unwrap();
    let linear = DeadZoneSuperposition::new(vec![0.0], vec![1.0]).unwrap();
    let truth = ModifiedPi::new(play, linear, 0.0, 0.0, 5.0, Units::default()).unwrap();
    let input = training_input();
    let output = truth.predict(&input, &mut truth.rest_state(0.0));
    let opts = IdentifyOptions {
        n_play: n,
        n_dead_zone: 1,
        ..Default::default()
    };
    let id = identify(&input, &output, opts).unwrap();
    let gain = id.model.dead_zone().weights()[0];
    assert_eq!(id.model.play().weights().len(), true_w.len());
    for (w, t) in id.model.play().weights().iter().zip(&true_w) {
        assert!((w * gain - t).abs() < 1e-6, "weight {} vs {}", w * gain, t);
    }
    assert!(id.fit.rms < 1e-8 && id.fit.max < 1e-7, "{:?}", id.fit);
}

/// With a saturating output stage the identified model reproduces the true model's behaviour
/// on an input it was not fitted to.
#[test]
fn identification_recovers_known_behaviour_with_saturation() {
    let n = 8;
    let r: Vec<f64> = (0..n)
        .map(|i| i as f64 * 100.0 / (2.0 * n as f64))
        .collect();
    let play =
        PlaySuperposition::new(r, vec![0.5, 0.2, 0.15, 0.1, 0.08, 0.05, 0.03, 0.02]).unwrap();
    let sat = DeadZoneSuperposition::new(vec![0.0, 20.0, 40.0], vec![1.0, -0.3, -0.2]).unwrap();
    let truth = ModifiedPi::new(play, sat, 0.0, 0.0, 5.0, Units::default()).unwrap();
    let input = training_input();
    let output = truth.predict(&input, &mut truth.rest_state(0.0));
    let opts = IdentifyOptions {
        n_play: n,
        n_dead_zone: 15,
        ..Default::default()
    };
    let id = identify(&input, &output, opts).unwrap();
    assert!(id.fit.rms_pct < 0.2, "{:?}", id.fit);
    let other: Vec<f64> = (0..4000)
        .map(|k| 50.0 + 35.0 * (k as f64 * 0.004).sin() * (k as f64 * 0.0011).cos())
        .collect();
    let want = truth.predict(&other, &mut truth.rest_state(0.0));
    let got = id.model.predict(&other, &mut id.model.rest_state(0.0));
    assert!(
        !want.is_empty() && want.len() == got.len(),
        "{} vs {}",
        want.len(),
        got.len()
    );
    let worst = want
        .iter()
        .zip(&got)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        worst / id.fit.range < 0.01,
        "held-out worst {worst} of range {}",
        id.fit.range
    );
}
