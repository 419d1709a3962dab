//! Discrete filters for the control loops: first-order low-pass and filtered differentiator.
//! Allocation-free, explicit time step, no clock of their own.

use std::f64::consts::TAU;

/// First-order low-pass, exact discretisation of `τ ẏ + y = x` for a held input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LowPass {
    cutoff_hz: f64,
    y: f64,
    primed: bool,
    /// The step the coefficients were computed for (a zero step to begin with: keep 1, gain 0).
    /// The loops run at a fixed period, so the `exp` is paid once instead of every sample.
    coeff_dt_s: f64,
    /// `e^(−dt/τ)` and `1 − e^(−dt/τ)`: `y ← keep·y + gain·x`, so a new sample reaches the
    /// output through one product and one sum (the filters sit on the control loop's critical
    /// path).
    keep: f64,
    gain: f64,
}

impl LowPass {
    pub fn new(cutoff_hz: f64) -> LowPass {
        LowPass {
            cutoff_hz,
            y: 0.0,
            primed: false,
            coeff_dt_s: 0.0,
            keep: 1.0,
            gain: 0.0,
        }
    }

    /// Filters one sample; the first sample initialises the output (no start-up transient).
    #[inline]
    pub fn update(&mut self, x: f64, dt_s: f64) -> f64 {
        if self.primed && dt_s.to_bits() == self.coeff_dt_s.to_bits() {
            self.y = self.keep * self.y + self.gain * x;
        } else {
            self.first_or_new_step(x, dt_s);
        }
        self.y
    }

    #[cold]
    fn first_or_new_step(&mut self, x: f64, dt_s: f64) {
        if dt_s.to_bits() != self.coeff_dt_s.to_bits() {
            self.keep = (-TAU * self.cutoff_hz * dt_s).exp();
            self.gain = 1.0 - self.keep;
            self.coeff_dt_s = dt_s;
        }
        if self.primed {
            self.y = self.keep * self.y + self.gain * x;
        } else {
            self.y = x;
            self.primed = true;
        }
    }

    pub fn value(&self) -> f64 {
        self.y
    }

    pub fn reset(&mut self, y: f64) {
        self.y = y;
        self.primed = true;
    }
}

/// Backward difference followed by a first-order low-pass: a derivative estimate that does
/// not amplify sensor noise without bound.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Differentiator {
    prev: Option<f64>,
    lpf: LowPass,
    /// `1/dt` of the step the low-pass's coefficients are for, valid when `steady`: a previous
    /// sample, a primed low-pass and a positive step. Then a sample costs one check.
    per_dt: f64,
    steady: bool,
}

impl Differentiator {
    pub fn new(cutoff_hz: f64) -> Differentiator {
        Differentiator {
            prev: None,
            lpf: LowPass::new(cutoff_hz),
            per_dt: 0.0,
            steady: false,
        }
    }

    /// The derivative estimate after sample `x`; 0 on the first sample.
    #[inline]
    pub fn update(&mut self, x: f64, dt_s: f64) -> f64 {
        match self.prev {
            Some(p) if self.steady && dt_s.to_bits() == self.lpf.coeff_dt_s.to_bits() => {
                self.prev = Some(x);
                let f = &mut self.lpf;
                f.y = f.keep * f.y + f.gain * ((x - p) * self.per_dt);
                f.y
            }
            _ => self.update_cold(x, dt_s),
        }
    }

    #[cold]
    fn update_cold(&mut self, x: f64, dt_s: f64) -> f64 {
        let raw = match self.prev {
            Some(p) if dt_s > 0.0 => (x - p) * (1.0 / dt_s),
            _ => 0.0,
        };
        self.prev = Some(x);
        let y = self.lpf.update(raw, dt_s);
        self.steady = dt_s > 0.0;
        self.per_dt = 1.0 / dt_s;
        y
    }

    pub fn value(&self) -> f64 {
        self.lpf.value()
    }

    /// Restarts from sample `x` with derivative `dx`.
    pub fn reset(&mut self, x: f64, dx: f64) {
        self.prev = Some(x);
        self.lpf.reset(dx);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn low_pass_has_unit_dc_gain_and_the_right_time_constant() {
        let mut f = LowPass::new(10.0);
        f.update(0.0, 1e-3);
        let tau = 1.0 / (TAU * 10.0);
        let steps = (tau / 1e-3).round() as usize;
        let mut y = 0.0;
        for _ in 0..steps {
            y = f.update(1.0, 1e-3);
        }
        assert!((y - (1.0 - (-1.0f64).exp())).abs() < 0.02, "{y}");
        for _ in 0..10_000 {
            y = f.update(1.0, 1e-3);
        }
        assert!((y - 1.0).abs() < 1e-9);
    }

    #[test]
    fn differentiator_tracks_a_ramp() {
        let mut d = Differentiator::new(100.0);
        let mut v = 0.0;
        for k in 0..2000 {
            v = d.update(3.0 * k as f64 * 1e-4, 1e-4);
        }
        assert!((v - 3.0).abs() < 1e-9, "{v}");
    }
}
