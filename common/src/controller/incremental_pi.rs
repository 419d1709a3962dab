//! The feedforward's streaming modified PI model and its inverse, in time proportional to the
//! play operators that move rather than to all of them. The same functions as
//! `ModifiedPi::step` and `InverseModel::step` (Kuhnen's inverse with its states kept by eq 21),
//! exactly in real arithmetic:
//!
//! - a play step changes a *prefix* of the operators: the thresholds increase and the states of
//!   a play superposition satisfy `|y_{i+1} − y_i| ≤ r_{i+1} − r_i`, so once one operator holds,
//!   every wider one holds too;
//! - the weighted sum is kept as suffix sums `S_i = S_{i+1} + w_i y_i`, so a step recomputes
//!   them over the moved prefix only;
//! - with the memory fixed, the play superposition is a continuous, strictly increasing,
//!   piecewise-linear function of its input (every prefix sum of the weights is positive: the
//!   invertibility condition), so Kuhnen's inverse is its unique solution. Moving up with
//!   operators `0..k` riding, `P(u) = c_{k−1} u − R_k + S_k` (`c` prefix sums of the weights,
//!   `R_k = Σ_{i<k} w_i r_i`), valid while operator `k` holds: one product for the usual step;
//! - a dead-zone superposition is piecewise linear with breaks at its thresholds: on
//!   `[d_k, d_{k+1})` it is `C_k·y − D_k`, `C_k = Σ_{j≤k} w_j`, `D_k = Σ_{j≤k} w_j d_j`.
//!
//! - the extended class adds Duhem operators to the play output; its inverse is the same
//!   monotone Newton solve as `InverseModel`'s (`solve_monotone`), with the play part of each
//!   trial evaluated on the moved prefix alone (`Plays::trial`), not on every operator.
//!
//! The rounding differs from the left-to-right sums of `hysteresis` by a few ulps of the result.

use crate::hysteresis::model::solve_monotone;
use crate::hysteresis::operators::play_finite as play;
use crate::hysteresis::{DeadZoneSuperposition, DuhemSuperposition, ModifiedPi, PlaySuperposition};

/// One linear piece of a dead-zone superposition: `slope·y − offset` on `[from, to)`.
#[derive(Debug, Clone, Copy)]
struct Segment {
    from: f64,
    to: f64,
    slope: f64,
    offset: f64,
}

/// `y ↦ Σ w_j S_{d_j}[y + shift_in] + shift_out` as the piecewise-linear function it is (the
/// model's offsets folded in), with the segment of the last input remembered: consecutive
/// inputs of a control loop mostly stay on one segment.
#[derive(Debug, Clone)]
struct Segments {
    segments: Vec<Segment>,
    last: usize,
}

impl Segments {
    fn new(dz: &DeadZoneSuperposition, shift_in: f64, shift_out: f64) -> Segments {
        let (d, w) = (dz.thresholds(), dz.weights());
        let (mut slope, mut offset) = (0.0, 0.0);
        let segments = (0..d.len())
            .map(|j| {
                slope += w[j];
                offset += w[j] * d[j];
                Segment {
                    // The first operator is the identity (d_0 = 0): its segment also covers
                    // every input below the first threshold.
                    from: if j == 0 {
                        f64::NEG_INFINITY
                    } else {
                        d[j] - shift_in
                    },
                    to: d.get(j + 1).map_or(f64::INFINITY, |&n| n - shift_in),
                    slope,
                    offset: offset - slope * shift_in - shift_out,
                }
            })
            .collect();
        Segments { segments, last: 0 }
    }

    /// A NaN input stays on the last segment and gives NaN, as the sum does.
    #[inline]
    fn eval(&mut self, y: f64) -> f64 {
        let seg = &self.segments;
        let mut k = self.last;
        if !(seg[k].from <= y && y < seg[k].to) {
            while k + 1 < seg.len() && y >= seg[k].to {
                k += 1;
            }
            while k > 0 && y < seg[k].from {
                k -= 1;
            }
            self.last = k;
        }
        seg[k].slope * y - seg[k].offset
    }
}

/// One play operator: threshold, weight and state, the suffix sum from it on
/// (`s = w·y + s` of the next operator), and for solving the inverse with it and every
/// narrower operator riding: `c`, `1/c` and `R` of the prefix that ends with it.
#[derive(Debug, Clone, Copy)]
struct Play {
    r: f64,
    w: f64,
    y: f64,
    s: f64,
    prefix_w: f64,
    per_prefix: f64,
    prefix_wr: f64,
}

/// The operators of one play superposition, wider last, and a sentinel that never moves
/// (infinite threshold, no weight): scans stop at it without a length check, and its `s = 0`
/// ends the suffix sums. `ops[0].s` is the superposition's output.
#[derive(Debug, Clone)]
struct Plays {
    ops: Vec<Play>,
}

impl Plays {
    fn new(p: &PlaySuperposition, y: &[f64]) -> Plays {
        let (mut c, mut wr) = (0.0, 0.0);
        let mut ops: Vec<Play> = p
            .thresholds()
            .iter()
            .zip(p.weights())
            .zip(y)
            .map(|((&r, &w), &y)| {
                c += w;
                wr += w * r;
                Play {
                    r,
                    w,
                    y,
                    s: 0.0,
                    prefix_w: c,
                    per_prefix: 1.0 / c,
                    prefix_wr: wr,
                }
            })
            .collect();
        ops.push(Play {
            r: f64::INFINITY,
            w: 0.0,
            y: 0.0,
            s: 0.0,
            prefix_w: 0.0,
            per_prefix: 0.0,
            prefix_wr: 0.0,
        });
        let mut plays = Plays { ops };
        plays.resum(p.len());
        plays
    }

    /// Moves the operators with input `u`, widest last, up to the first that holds (a prefix);
    /// returns how many moved.
    #[inline]
    fn advance(&mut self, u: f64) -> usize {
        let mut k = 0;
        loop {
            let op = &mut self.ops[k];
            let y = play(u, op.r, op.y);
            if y == op.y {
                return k;
            }
            op.y = y;
            k += 1;
        }
    }

    /// Recomputes the suffix sums below `k` (the operators at and above `k` did not change).
    #[inline]
    fn resum(&mut self, k: usize) {
        let ops = &mut self.ops[..=k];
        for i in (0..k).rev() {
            ops[i].s = ops[i + 1].s + ops[i].w * ops[i].y;
        }
    }

    /// The output and slope if the input moved to `u` in direction `dir` (±1), the memory
    /// unchanged: the operators the move pushes are a prefix `0..k`, riding at `u ∓ r`, so the
    /// output is `c·u ∓ R` of that prefix plus the held suffix's sum.
    #[inline]
    fn trial(&self, u: f64, dir: f64) -> (f64, f64) {
        let ops = &self.ops;
        let mut k = 0;
        if dir > 0.0 {
            while u - ops[k].r > ops[k].y {
                k += 1;
            }
        } else {
            while u + ops[k].r < ops[k].y {
                k += 1;
            }
        }
        if k == 0 {
            return (ops[0].s, 0.0);
        }
        let ride = &ops[k - 1];
        (
            ride.prefix_w * u - dir * ride.prefix_wr + ops[k].s,
            ride.prefix_w,
        )
    }

    /// The slope at input `u` (the last one) for a move in direction `dir`: the weight of the
    /// operators riding on it, which the move pushes from the start.
    fn slope_at(&self, u: f64, dir: f64) -> f64 {
        let ops = &self.ops;
        let mut k = 0;
        while dir * (u - ops[k].y) >= ops[k].r {
            k += 1;
        }
        if k == 0 {
            0.0
        } else {
            ops[k - 1].prefix_w
        }
    }

    /// The input `u` at which the superposition's output would be `p`, the memory as it is.
    /// `p` is finite.
    #[inline]
    fn solve(&self, p: f64) -> f64 {
        let ops = &self.ops;
        let mut k = 1;
        if p >= ops[0].s {
            // Rising: operators 0..k ride at y = u − r while operator k holds (u ≤ y_k + r_k).
            loop {
                let (ride, hold) = (&ops[k - 1], &ops[k]);
                let u = (p + ride.prefix_wr - hold.s) * ride.per_prefix;
                if u <= hold.y + hold.r {
                    return u;
                }
                k += 1;
            }
        } else {
            // Falling: they ride at y = u + r while u ≥ y_k − r_k.
            loop {
                let (ride, hold) = (&ops[k - 1], &ops[k]);
                let u = (p - ride.prefix_wr - hold.s) * ride.per_prefix;
                if u >= hold.y - hold.r {
                    return u;
                }
                k += 1;
            }
        }
    }
}

/// The forward model's play states (the memory) and both dead-zone superpositions.
#[derive(Debug, Clone)]
pub(super) struct IncrementalPi {
    plays: Plays,
    /// Play output → model output, `dz(P + play_offset) + output_offset`.
    dead_zone: Segments,
    /// Desired output → play output, `dz'(x − output_offset) − play_offset` (Kuhnen's inverse
    /// of the dead-zone superposition).
    inverse_dead_zone: Segments,
    input_offset: f64,
    /// The extended class's Duhem operators, added to the play output.
    duhem: Option<Box<DuhemPart>>,
}

/// Duhem operators with their states, the last play input, their output, and the extended
/// model's least slope along a move (`ModifiedPi::extended_slope_min`).
#[derive(Debug, Clone)]
struct DuhemPart {
    operators: DuhemSuperposition,
    y: Vec<f64>,
    u: f64,
    out: f64,
    slope_min: f64,
}

impl IncrementalPi {
    /// At rest at input `v0` (every play operator centred on it); returns the model and its
    /// output there.
    pub(super) fn at_rest(model: &ModifiedPi, v0: f64) -> (IncrementalPi, f64) {
        let mut pi = IncrementalPi {
            plays: Plays::new(model.play(), &model.rest_state(v0)),
            dead_zone: Segments::new(
                model.dead_zone(),
                model.play_offset(),
                model.output_offset(),
            ),
            inverse_dead_zone: Segments::new(
                &model.dead_zone().inverse(),
                -model.output_offset(),
                -model.play_offset(),
            ),
            input_offset: model.input_offset(),
            duhem: model
                .duhem()
                .zip(model.extended_slope_min())
                .map(|(d, slope_min)| {
                    Box::new(DuhemPart {
                        operators: d.clone(),
                        // Demagnetised, at the rest input (`ModifiedPi::rest_state`).
                        y: vec![0.0; d.len()],
                        u: v0 - model.input_offset(),
                        out: 0.0,
                        slope_min,
                    })
                }),
        };
        let x0 = pi.output();
        (pi, x0)
    }

    /// The play output and the Duhem operators' (none for the PI class).
    #[inline]
    fn play_output(&self) -> f64 {
        let p = self.plays.ops[0].s;
        match &self.duhem {
            Some(d) => p + d.out,
            None => p,
        }
    }

    #[inline]
    fn output(&mut self) -> f64 {
        let p = self.play_output();
        self.dead_zone.eval(p)
    }

    /// The model input that gives `x_desired` (`InverseModel::step`), without advancing the
    /// memory (the forward step with the voltage really applied does). NaN for a non-finite
    /// desired output, which the compensator answers by holding its voltage.
    #[inline]
    pub(super) fn invert(&mut self, x_desired: f64) -> f64 {
        let p = self.inverse_dead_zone.eval(x_desired);
        if !p.is_finite() {
            return f64::NAN;
        }
        let u = match &self.duhem {
            None => self.plays.solve(p),
            Some(d) => self.solve_extended(d, p),
        };
        u + self.input_offset
    }

    /// The play input at which play and Duhem output together would be `p` (the extended
    /// class's one-step monotone solve, as `InverseModel::step` does it on the full state).
    fn solve_extended(&self, d: &DuhemPart, p: f64) -> f64 {
        let u0 = d.u;
        let gap = p - self.play_output();
        if gap == 0.0 {
            return u0;
        }
        let dir = gap.signum();
        let slope_start = self.plays.slope_at(u0, dir) + d.operators.slope_at(&d.y, dir);
        let t = solve_monotone(gap.abs(), slope_start, d.slope_min, u0.abs(), |t| {
            let u = u0 + dir * t;
            let (play, play_slope) = self.plays.trial(u, dir);
            let (duhem, duhem_slope) = d.operators.trial(&d.y, u - u0);
            (dir * (play + duhem - p), play_slope + duhem_slope)
        });
        u0 + dir * t
    }

    /// Advances the memory with input `v` (`ModifiedPi::step`) and returns the output.
    #[inline]
    pub(super) fn step(&mut self, v: f64) -> f64 {
        let u = v - self.input_offset;
        let k = self.plays.advance(u);
        self.plays.resum(k);
        if let Some(d) = &mut self.duhem {
            d.out = d.operators.step(&mut d.y, u - d.u);
            d.u = u;
        }
        self.output()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hysteresis::Units;

    fn model() -> ModifiedPi {
        let play = PlaySuperposition::new(
            vec![0.0, 3.0, 7.0, 12.0, 20.0, 31.0],
            vec![0.5, 0.2, 0.15, -0.05, 0.1, 0.08],
        )
        .unwrap();
        let dz = DeadZoneSuperposition::new(vec![0.0, 15.0, 40.0], vec![1.0, -0.3, 0.2]).unwrap();
        ModifiedPi::new(play, dz, 2.0, 4.0, -1.0, Units::default()).unwrap()
    }

    /// The extended class: the same model with Duhem operators of either sign (their states
    /// relax against the motion and cross zero along the path's reversals).
    fn extended() -> ModifiedPi {
        let d = DuhemSuperposition::new(
            vec![0.01, 0.03, 0.03, 0.01],
            vec![-0.5, 0.0, 0.5, 0.0],
            vec![-0.04, 0.2, -0.1, 0.06],
        )
        .unwrap();
        model().with_duhem(d).unwrap()
    }

    /// A path with large sweeps, minor loops and sample-to-sample noise.
    fn path(k: usize) -> f64 {
        let t = k as f64 * 1e-3;
        50.0 + 45.0 * (0.7 * t).sin() * (0.13 * t).cos()
            + 3.0 * (11.0 * t).sin()
            + 0.05 * ((k * 7919 % 113) as f64 - 56.0) / 56.0
    }

    #[test]
    fn forward_steps_match_the_model_to_rounding() {
        for (name, m) in [("pi", model()), ("extended", extended())] {
            let (mut pi, x0) = IncrementalPi::at_rest(&m, 10.0);
            let mut state = m.rest_state(10.0);
            assert!((m.step(&mut state, 10.0) - x0).abs() < 1e-12, "{name}");
            for k in 0..20_000 {
                let v = path(k);
                let (a, b) = (pi.step(v), m.step(&mut state, v));
                assert!((a - b).abs() < 1e-11, "{name} step {k}: {a} against {b}");
                let n = m.play().len();
                for (i, (p, q)) in pi.plays.ops.iter().zip(&state[..n]).enumerate() {
                    assert!(
                        (p.y - q).abs() < 1e-11,
                        "{name} step {k}, state {i}: {} against {q}",
                        p.y
                    );
                }
                if let Some(d) = &pi.duhem {
                    assert_eq!(d.u.to_bits(), state[n].to_bits(), "{name} step {k}");
                    assert_eq!(d.y, state[n + 1..], "{name} step {k}");
                }
            }
        }
    }

    /// Kuhnen's inverse for the PI class, the full-state Newton solve (`InverseModel::step`)
    /// for the extended class: the same voltages, and the model steps to the desired output.
    #[test]
    fn inverse_matches_the_kuhnen_inverse_and_inverts_the_model() {
        for (name, m) in [("pi", model()), ("extended", extended())] {
            let inverse = m.inverse();
            let (mut pi, _) = IncrementalPi::at_rest(&m, 0.0);
            let mut state = m.rest_state(0.0);
            m.step(&mut state, 0.0);
            let mut inv_state = vec![0.0; inverse.n_play()];
            for k in 0..20_000 {
                let x_d = 0.6 * path(k);
                inverse.state_from_forward(&state, &mut inv_state);
                let want = inverse.step(&mut inv_state, x_d);
                let v = pi.invert(x_d);
                assert!(
                    (v - want).abs() < 1e-10,
                    "{name} step {k}: {v} against {want}"
                );
                let x = pi.step(v);
                assert!(
                    (x - x_d).abs() < 1e-10,
                    "{name} step {k}: model gives {x} for {x_d}"
                );
                m.step(&mut state, v);
            }
            assert!(
                pi.invert(f64::NAN).is_nan() && pi.invert(f64::INFINITY).is_nan(),
                "{name}"
            );
        }
    }

    #[test]
    fn dead_zone_segments_equal_the_sum_on_every_segment_and_at_the_breaks() {
        let dz = DeadZoneSuperposition::new(vec![0.0, 15.0, 40.0], vec![1.0, -0.3, 0.2]).unwrap();
        let mut seg = Segments::new(&dz, 0.0, 0.0);
        let mut shifted = Segments::new(&dz, 2.5, -7.0);
        for y in [
            -5.0, 0.0, 7.0, 15.0, 39.999, 40.0, 80.0, 3.0, -1.0, 41.0, 14.0, 12.5, 37.5,
        ] {
            assert!((seg.eval(y) - dz.eval(y)).abs() < 1e-12, "y = {y}");
            let want = dz.eval(y + 2.5) - 7.0;
            assert!((shifted.eval(y) - want).abs() < 1e-12, "shifted, y = {y}");
        }
        assert!(seg.eval(f64::NAN).is_nan());
    }
}
