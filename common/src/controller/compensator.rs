//! Hysteresis feedforward `H_F⁻¹` of the slave law: the inverse of the identified modified PI
//! model, with the amplifier clamp handled so that the model keeps tracking the voltage that
//! was really applied (`H_x(v(t − δ))` in `P_est` is the model's output for that voltage).

use super::incremental_pi::IncrementalPi;
use crate::checks::clamp_ordered;
use crate::hysteresis::{LinearModel, ModifiedPi};

/// The model the feedforward inverts.
#[derive(Debug, Clone)]
pub enum FeedforwardModel {
    /// The identified modified PI model (the paper's scheme).
    Pi(ModifiedPi),
    /// A straight line through the same record (the "no hysteresis compensation" ablation).
    Linear(LinearModel),
}

impl FeedforwardModel {
    /// The PI model (the paper's scheme), or the linear ablation when `use_pi` is false.
    pub fn select(use_pi: bool, model: &ModifiedPi, linear: &LinearModel) -> FeedforwardModel {
        if use_pi {
            FeedforwardModel::Pi(model.clone())
        } else {
            FeedforwardModel::Linear(*linear)
        }
    }
}

/// Streaming inverse with preallocated states (updated incrementally: `incremental_pi`).
///
/// With a bandwidth set ([`Compensator::set_inverse_bandwidth`]) the desired displacement is
/// split: its low-passed part goes through the hysteresis inverse, the rest through the model's
/// mean slope (its loading curve from one end of the range to the other). The loop's
/// small-signal gain is then the stage's over that slope, whatever branch the inverse is on:
/// sensor noise no longer makes a micro-reversal of the inverse at every tick, whose slope
/// after a reversal is a fraction of its mean (0.23 against 1.0 µm/V for the start-up model),
/// so a stage with less hysteresis than the model does not see its loop gain multiplied.
#[derive(Debug, Clone)]
pub struct Compensator {
    kind: Kind,
    v_min: f64,
    v_max: f64,
    last_v: f64,
    last_x_um: f64,
    mean_slope_um_per_v: Option<f64>,
    split: Option<Split>,
}

/// The state of the split: the low-pass, the slope, and the inverse's share.
#[derive(Debug, Clone, Copy)]
struct Split {
    /// `e^(−dt/τ)` of the low-pass.
    keep: f64,
    x_lp_um: f64,
    slope_um_per_v: f64,
    /// The voltage and displacement of the inverse's share (the model's state follows it).
    v_ff: f64,
    x_ff_um: f64,
}

#[derive(Debug, Clone)]
enum Kind {
    /// The modified PI model, with or without the extended class's Duhem operators.
    Pi(Box<IncrementalPi>),
    Linear(LinearModel),
}

impl Compensator {
    /// Starts with the stage at rest at `v0` (within `[v_min, v_max]`, the amplifier range).
    pub fn new(model: FeedforwardModel, v_min: f64, v_max: f64, v0: f64) -> Compensator {
        let v0 = v0.clamp(v_min, v_max);
        let mean_slope_um_per_v = match &model {
            FeedforwardModel::Pi(m) => {
                let mut st = m.rest_state(v_min);
                let x0 = m.step(&mut st, v_min);
                let slope = (ramp_to(m, &mut st, v_min, v_max) - x0) / (v_max - v_min);
                (slope.is_finite() && slope > 0.0).then_some(slope)
            }
            FeedforwardModel::Linear(_) => None,
        };
        let (kind, x0) = match model {
            FeedforwardModel::Pi(model) => {
                let (pi, x0) = IncrementalPi::at_rest(&model, v0);
                (Kind::Pi(Box::new(pi)), x0)
            }
            FeedforwardModel::Linear(l) => (Kind::Linear(l), l.predict(v0)),
        };
        Compensator {
            kind,
            v_min,
            v_max,
            last_v: v0,
            last_x_um: x0,
            mean_slope_um_per_v,
            split: None,
        }
    }

    /// The model's mean slope (µm/V): its loading curve from rest at the bottom of the range
    /// to the top, end to end. `None` for a linear model (its slope is the inverse's).
    pub fn mean_slope_um_per_v(&self) -> Option<f64> {
        self.mean_slope_um_per_v
    }

    /// Splits every command from now on: the desired displacement low-passed at `cutoff_hz`
    /// (sampled every `dt_s`) through the inverse, the rest through the mean slope. No effect
    /// on a linear model, or with a cut-off of 0 (then the whole command goes through the
    /// inverse, as without a split).
    pub fn set_inverse_bandwidth(&mut self, cutoff_hz: f64, dt_s: f64) {
        self.split = match self.mean_slope_um_per_v() {
            Some(slope) if cutoff_hz > 0.0 && dt_s > 0.0 => Some(Split {
                keep: (-std::f64::consts::TAU * cutoff_hz * dt_s).exp(),
                x_lp_um: self.last_x_um,
                slope_um_per_v: slope,
                v_ff: self.last_v,
                x_ff_um: self.last_x_um,
            }),
            _ => None,
        };
    }

    /// The voltage for a desired displacement (µm), clamped to the amplifier range. The model
    /// then advances with the clamped voltage and the inverse is re-synchronised to it (eq 21),
    /// so a clamp never leaves the two out of step. No allocation.
    #[inline]
    pub fn command(&mut self, x_desired_um: f64) -> f64 {
        self.command_within(x_desired_um, None)
    }

    /// As [`Compensator::command`], with the voltage also kept within `window` (V, e.g. a slew
    /// limit around the last voltage) before the model advances: one step, to the voltage
    /// really applied.
    #[inline]
    pub fn command_within(&mut self, x_desired_um: f64, window: Option<(f64, f64)>) -> f64 {
        let (v_min, v_max) = match window {
            Some((lo, hi)) => (
                lo.max(self.v_min),
                hi.min(self.v_max).max(lo.max(self.v_min)),
            ),
            None => (self.v_min, self.v_max),
        };
        if let Some(sp) = self.split {
            return self.command_split(sp, x_desired_um, v_min, v_max);
        }
        let raw = match &mut self.kind {
            Kind::Pi(pi) => pi.invert(x_desired_um),
            Kind::Linear(l) => l.invert(x_desired_um),
        };
        let v = if raw.is_finite() {
            clamp_ordered(raw, v_min, v_max)
        } else {
            self.last_v
        };
        self.advance(v);
        self.last_v
    }

    /// The split command: the inverse's share within the amplifier range (the model steps to
    /// it), the remainder over the mean slope, the sum within `[v_min, v_max]`. The model's
    /// displacement for the applied voltage is its share's plus the slope times the remainder.
    #[inline]
    fn command_split(&mut self, mut sp: Split, x_desired_um: f64, v_min: f64, v_max: f64) -> f64 {
        if !x_desired_um.is_finite() {
            return self.last_v;
        }
        sp.x_lp_um = sp.keep * sp.x_lp_um + (1.0 - sp.keep) * x_desired_um;
        let raw = match &mut self.kind {
            Kind::Pi(pi) => pi.invert(sp.x_lp_um),
            Kind::Linear(l) => l.invert(sp.x_lp_um),
        };
        let v_ff = if raw.is_finite() {
            clamp_ordered(raw, self.v_min, self.v_max)
        } else {
            sp.v_ff
        };
        sp.x_ff_um = self.step_model(v_ff);
        sp.v_ff = v_ff;
        let v = clamp_ordered(
            v_ff + (x_desired_um - sp.x_ff_um) / sp.slope_um_per_v,
            v_min,
            v_max,
        );
        self.last_v = v;
        self.last_x_um = sp.x_ff_um + sp.slope_um_per_v * (v - v_ff);
        self.split = Some(sp);
        v
    }

    /// Moves the voltage toward `v_target` (V) within `window` (V, a slew limit around the last
    /// voltage) and the amplifier range, with the model following: an open-loop ramp.
    pub fn ramp(&mut self, v_target: f64, window: (f64, f64)) -> f64 {
        let lo = window.0.max(self.v_min);
        let hi = window.1.min(self.v_max).max(lo);
        let v = v_target.clamp(lo, hi);
        self.advance(v);
        v
    }

    /// The model follows the voltage applied (with a split, the inverse's share restarts at
    /// it: an open-loop ramp leaves no remainder).
    #[inline]
    fn advance(&mut self, v: f64) {
        self.last_x_um = self.step_model(v);
        self.last_v = v;
        if let Some(sp) = &mut self.split {
            sp.v_ff = v;
            sp.x_ff_um = self.last_x_um;
            sp.x_lp_um = self.last_x_um;
        }
    }

    #[inline]
    fn step_model(&mut self, v: f64) -> f64 {
        match &mut self.kind {
            Kind::Pi(pi) => pi.step(v),
            Kind::Linear(l) => l.predict(v),
        }
    }

    /// The low end of the amplifier range (V).
    pub fn voltage_min(&self) -> f64 {
        self.v_min
    }

    /// The model's displacement (µm) for the last applied voltage: `H_x(v(t − δ))`.
    pub fn model_output_um(&self) -> f64 {
        self.last_x_um
    }

    pub fn last_voltage(&self) -> f64 {
        self.last_v
    }
}

/// Steps `model` from `from` to `to` (V) in small increments; the last displacement (µm).
fn ramp_to(model: &ModifiedPi, state: &mut [f64], from: f64, to: f64) -> f64 {
    let n = 200;
    let mut x = 0.0;
    for i in 1..=n {
        x = model.step(state, from + (to - from) * i as f64 / n as f64);
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hysteresis::{DeadZoneSuperposition, PlaySuperposition, Units};

    fn model() -> ModifiedPi {
        let play =
            PlaySuperposition::new(vec![0.0, 10.0, 20.0, 30.0], vec![0.6, 0.2, 0.2, 0.1]).unwrap();
        let dz = DeadZoneSuperposition::new(vec![0.0, 40.0], vec![1.0, -0.3]).unwrap();
        ModifiedPi::new(play, dz, 0.0, 0.0, 0.0, Units::default()).unwrap()
    }

    #[test]
    fn unclamped_commands_are_exact_and_clamped_ones_stay_consistent() {
        commands_are_exact_for(model());
    }

    /// The extended class (Duhem operators) takes the model's own inverse: the same identities.
    #[test]
    fn extended_models_are_inverted_exactly_too() {
        let d = crate::hysteresis::DuhemSuperposition::new(vec![0.025], vec![-0.3], vec![-0.12])
            .unwrap();
        commands_are_exact_for(model().with_duhem(d).unwrap());
    }

    fn commands_are_exact_for(m: ModifiedPi) {
        let mut c = Compensator::new(FeedforwardModel::Pi(m.clone()), 0.0, 100.0, 0.0);
        let mut fwd = m.rest_state(0.0);
        m.step(&mut fwd, 0.0);
        // Desired path that overshoots the amplifier range, then comes back.
        let path: Vec<f64> = (0..400)
            .map(|k| 60.0 * (k as f64 * 0.02).sin().abs() * 2.0)
            .collect();
        for &x_d in &path {
            let v = c.command(x_d);
            assert!((0.0..=100.0).contains(&v));
            let x = m.step(&mut fwd, v);
            assert!(
                (x - c.model_output_um()).abs() < 1e-9,
                "model out of step with the stage"
            );
            if v > 0.0 && v < 100.0 {
                assert!(
                    (x - x_d).abs() < 1e-9,
                    "inside the range the inverse is exact"
                );
            }
        }
    }

    /// With a slew window the model steps once per command, to the voltage applied: it stays
    /// equal to a model driven by the applied voltages alone.
    #[test]
    fn a_windowed_command_moves_the_model_straight_to_the_applied_voltage() {
        let m = model();
        let mut c = Compensator::new(FeedforwardModel::Pi(m.clone()), 0.0, 100.0, 10.0);
        let mut fwd = m.rest_state(10.0);
        m.step(&mut fwd, 10.0);
        let mut v_prev = 10.0;
        for k in 0..300 {
            let x_d = if k % 50 < 25 { 70.0 } else { 5.0 };
            let v = c.command_within(x_d, Some((v_prev - 0.5, v_prev + 0.5)));
            assert!((v - v_prev).abs() <= 0.5 + 1e-12);
            let x = m.step(&mut fwd, v);
            assert!((x - c.model_output_um()).abs() < 1e-9, "step {k}");
            v_prev = v;
        }
    }
}
