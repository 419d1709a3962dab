//! Hysteresis feedforward `H_F⁻¹` of the slave law: the inverse of the identified modified PI
//! model, with the amplifier clamp handled so that the model keeps tracking the voltage that
//! was really applied (`H_x(v(t − δ))` in `P_est` is the model's output for that voltage).

use super::incremental_pi::IncrementalPi;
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
#[derive(Debug, Clone)]
pub struct Compensator {
    kind: Kind,
    v_min: f64,
    v_max: f64,
    last_v: f64,
    last_x_um: f64,
}

#[derive(Debug, Clone)]
enum Kind {
    Pi(Box<IncrementalPi>),
    Linear(LinearModel),
}

impl Compensator {
    /// Starts with the stage at rest at `v0` (within `[v_min, v_max]`, the amplifier range).
    pub fn new(model: FeedforwardModel, v_min: f64, v_max: f64, v0: f64) -> Compensator {
        let v0 = v0.clamp(v_min, v_max);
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
        }
    }

    /// The voltage for a desired displacement (µm), clamped to the amplifier range. The model
    /// then advances with the clamped voltage and the inverse is re-synchronised to it (eq 21),
    /// so a clamp never leaves the two out of step. No allocation.
    #[inline]
    pub fn command(&mut self, x_desired_um: f64) -> f64 {
        let (v_min, v_max) = (self.v_min, self.v_max);
        match &mut self.kind {
            Kind::Pi(pi) => {
                let v = pi.invert(x_desired_um);
                let v = if v.is_finite() {
                    v.clamp(v_min, v_max)
                } else {
                    self.last_v
                };
                self.last_x_um = pi.step(v);
                self.last_v = v;
            }
            Kind::Linear(l) => {
                let v = l.invert(x_desired_um);
                let v = if v.is_finite() {
                    v.clamp(v_min, v_max)
                } else {
                    self.last_v
                };
                self.last_x_um = l.predict(v);
                self.last_v = v;
            }
        }
        self.last_v
    }

    /// Holds a voltage (the safe state's slew-limited output) and keeps the model in step.
    pub fn apply(&mut self, v: f64) -> f64 {
        let v = v.clamp(self.v_min, self.v_max);
        match &mut self.kind {
            Kind::Pi(pi) => self.last_x_um = pi.step(v),
            Kind::Linear(l) => self.last_x_um = l.predict(v),
        }
        self.last_v = v;
        v
    }

    /// The model's displacement (µm) for the last applied voltage: `H_x(v(t − δ))`.
    pub fn model_output_um(&self) -> f64 {
        self.last_x_um
    }

    pub fn last_voltage(&self) -> f64 {
        self.last_v
    }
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
        let m = model();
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
}
