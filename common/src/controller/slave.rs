//! Slave sliding-mode-based impedance control with perturbation estimation (paper §5.2),
//! derived from plant (6) and the desired impedance (26) rather than copied (NOTES §1.2–1.3):
//!
//! - desired acceleration: `ẍ_des = ẍ_ref − (b̄ ẋ̃ + k̄ x̃ + F_e)/m̄` (the desired `b̄, k̄`, not
//!   the plant's `b_s, k_s` the paper writes in (27)/(36)), with `ẍ_ref = k_p θ̈_m^d` from (46);
//! - perturbation estimate with the one-step-delayed input and the environment force:
//!   `P_est = m ẍ + b ẋ + k x − k H_x(v(t−δ)) + F_e`, low-pass filtered (NOTES §6);
//! - sliding variable `S = (1/m̄) ∫ I_e dt = ẋ̃ + (b̄ x̃ + ∫(k̄ x̃ + F_e) dt)/m̄` (m/s);
//! - law (45): `k H_x(v) = m ẍ_des + b ẋ + k x + F_e − P_est − γ sat(S/φ) − λ S`, then
//!   `v = H_x⁻¹(·/k)` through the hysteresis compensator.
//!
//! With this law, `m Ṡ = −γ sat(S/φ) − λ S − P̃`: inside the boundary layer the closed loop
//! is the desired impedance up to the estimation error.

use serde::{Deserialize, Serialize};

use super::compensator::Compensator;
use super::reference::SlaveReference;
use crate::checks;
use crate::filters::{Differentiator, LowPass};

/// The controller's nominal model of the stage (eq 6): what it believes `m_s, b_s, k_s` are.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlaveNominal {
    pub mass_kg: f64,
    pub damping_n_s_per_m: f64,
    pub stiffness_n_per_m: f64,
}

impl Default for SlaveNominal {
    fn default() -> Self {
        // Off the simulated stage (0.06 kg, 37 N·s/m, 2.5e5 N/m): P_est absorbs the difference.
        // The mass is taken at half the true one on purpose: the perturbation estimate closes a
        // time-delay-control loop whose gain is m̂/m; with the one period of sensor age the udp
        // driver adds, the gain margin is 3.80× at 0.5 and 2.03× at 0.83 (`controller::margins`).
        SlaveNominal {
            mass_kg: 0.03,
            damping_n_s_per_m: 30.0,
            stiffness_n_per_m: 2.2e5,
        }
    }
}

impl SlaveNominal {
    pub fn validate(&self) -> Result<(), String> {
        checks::positive(&[
            ("mass_kg", self.mass_kg),
            ("stiffness_n_per_m", self.stiffness_n_per_m),
        ])?;
        checks::non_negative(&[("damping_n_s_per_m", self.damping_n_s_per_m)])
    }
}

/// Desired slave impedance (26): `m̄ ẍ̃ + b̄ ẋ̃ + k̄ x̃ = −F_e`, `x̃ = x_s − k_p θ_m^d`.
///
/// In contact (the measured force past `slave.control.contact_on_force_n`) the law renders
/// `contact_mass_kg` and `contact_damping_n_s_per_m` in place of `m̄, b̄`, with the same `k̄`
/// (so the static force against the command, `F_e = −k̄ x̃`, is the same): the free-motion
/// `m̄` of 5 g asks the sampled loop for a force feedback of gain `m̂/m̄` = 6 through the wall,
/// and a contact mode at `√(k_e/m̄)` (712 Hz at 1e5 N/m, 2.25 kHz at 1e6) that a 10 kHz loop
/// whose perturbation estimate is filtered at 150 Hz cannot render: that loop is unstable
/// above ≈ 70 kN/m (`teleop stability --slave --environment-stiffness`, docs/stability.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlaveImpedance {
    pub mass_kg: f64,
    pub damping_n_s_per_m: f64,
    pub stiffness_n_per_m: f64,
    /// `m̄` in contact (kg): the stage's own mass, so the law no longer makes it look lighter.
    pub contact_mass_kg: f64,
    /// `b̄` in contact (N·s/m): damps the contact mode (ζ ≈ 0.25 at 1e6 N/m with 0.06 kg).
    pub contact_damping_n_s_per_m: f64,
}

impl Default for SlaveImpedance {
    fn default() -> Self {
        SlaveImpedance {
            mass_kg: 0.005,
            damping_n_s_per_m: 15.0,
            stiffness_n_per_m: 200.0,
            contact_mass_kg: 0.06,
            contact_damping_n_s_per_m: 120.0,
        }
    }
}

impl SlaveImpedance {
    pub fn validate(&self) -> Result<(), String> {
        checks::positive(&[
            ("mass_kg", self.mass_kg),
            ("contact_mass_kg", self.contact_mass_kg),
        ])?;
        checks::non_negative(&[
            ("damping_n_s_per_m", self.damping_n_s_per_m),
            ("stiffness_n_per_m", self.stiffness_n_per_m),
            ("contact_damping_n_s_per_m", self.contact_damping_n_s_per_m),
        ])
    }

    /// `(m̄, b̄)` as the law renders them, in contact or not.
    pub fn rendered(&self, in_contact: bool) -> (f64, f64) {
        if in_contact {
            (self.contact_mass_kg, self.contact_damping_n_s_per_m)
        } else {
            (self.mass_kg, self.damping_n_s_per_m)
        }
    }
}

/// How the sliding-mode term switches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Switching {
    /// Boundary layer `sat(S/φ)` (chattering-free, eq 45).
    Sat,
    /// The discontinuous `sgn(S)` of eq (37) (chatters; kept for the ablation).
    Sgn,
}

/// Gains, filters and switches of the slave law, and its loop rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlaveControlParams {
    /// Control loop rate (Hz). Below ~5 kHz the loop cannot hold the stage (NOTES §6).
    pub rate_hz: f64,
    /// Switching gain `γ` (N).
    pub gamma_n: f64,
    /// Sliding-surface gain `λ` (N·s/m).
    pub lambda_n_s_per_m: f64,
    /// Boundary-layer thickness `φ` (m/s; `S` has units of velocity).
    pub boundary_layer_m_s: f64,
    pub switching: Switching,
    /// Cut-off of the low-pass on the perturbation estimate (Hz).
    pub perturbation_filter_hz: f64,
    /// Cut-off of the velocity estimate from the strain gauge (Hz).
    pub velocity_filter_hz: f64,
    /// Cut-off of the acceleration estimate (Hz).
    pub acceleration_filter_hz: f64,
    /// Use the inverse-PI feedforward (off: a linear inverse `x/gain`; ablation).
    pub feedforward: bool,
    /// The inverse-PI feedforward sees the desired displacement low-passed at this (Hz); the
    /// rest goes through the model's mean slope, so the loop's small-signal gain does not
    /// depend on the branch the inverse is on (`Compensator::set_inverse_bandwidth`). 0: the
    /// whole command through the inverse (the paper's scheme; its loop gain on a stage with
    /// less hysteresis than the model is up to 4× the nominal one).
    pub inverse_bandwidth_hz: f64,
    /// Use the perturbation estimate `P_est` (off: ablation).
    pub perturbation_estimation: bool,
    /// Voltage slew limit in the safe state (V/s).
    pub safe_slew_v_per_s: f64,
    /// The law renders the contact impedance once the measured force exceeds this (N): five
    /// standard deviations of the simulated load cell's noise.
    pub contact_on_force_n: f64,
    /// … and the free one again once the force has stayed below this (N), with the stage more
    /// than `contact_margin_um` short of where it last made contact, for `contact_release_s`.
    /// Within that margin of the wall it stays in contact even at no force, so a stage held
    /// lightly at a stiff wall (where the free impedance is unstable) does not toggle.
    pub contact_off_force_n: f64,
    pub contact_margin_um: f64,
    pub contact_release_s: f64,
    /// The wall's stiffness is judged online from the force's rise against the stage's travel
    /// since the contact was made: once the stage has pressed `contact_probe_um` past that
    /// point and the force rose less than `contact_soft_wall_n_per_m` × its travel, the wall
    /// is soft (a cantilever, a cell) and the law renders the free impedance again until the
    /// contact is released: against a soft wall the free impedance is stable, and the contact
    /// damping would slow the position error's relaxation (`b̄/(k̄ + k_e)`, 0.24 s at 300 N/m).
    pub contact_soft_wall_n_per_m: f64,
    pub contact_probe_um: f64,
}

impl Default for SlaveControlParams {
    fn default() -> Self {
        SlaveControlParams {
            rate_hz: 10_000.0,
            gamma_n: 0.05,
            lambda_n_s_per_m: 10.0,
            boundary_layer_m_s: 0.002,
            switching: Switching::Sat,
            perturbation_filter_hz: 150.0,
            velocity_filter_hz: 1000.0,
            acceleration_filter_hz: 500.0,
            feedforward: true,
            inverse_bandwidth_hz: 20.0,
            perturbation_estimation: true,
            safe_slew_v_per_s: 200.0,
            contact_on_force_n: 5.0e-4,
            contact_off_force_n: 2.0e-4,
            contact_margin_um: 1.0,
            contact_release_s: 0.02,
            contact_soft_wall_n_per_m: 5000.0,
            contact_probe_um: 0.2,
        }
    }
}

impl SlaveControlParams {
    pub fn validate(&self) -> Result<(), String> {
        checks::positive(&[
            ("rate_hz", self.rate_hz),
            ("boundary_layer_m_s", self.boundary_layer_m_s),
            ("perturbation_filter_hz", self.perturbation_filter_hz),
            ("velocity_filter_hz", self.velocity_filter_hz),
            ("acceleration_filter_hz", self.acceleration_filter_hz),
            ("safe_slew_v_per_s", self.safe_slew_v_per_s),
            ("contact_on_force_n", self.contact_on_force_n),
            ("contact_probe_um", self.contact_probe_um),
        ])?;
        checks::non_negative(&[
            ("gamma_n", self.gamma_n),
            ("lambda_n_s_per_m", self.lambda_n_s_per_m),
            ("inverse_bandwidth_hz", self.inverse_bandwidth_hz),
            ("contact_off_force_n", self.contact_off_force_n),
            ("contact_margin_um", self.contact_margin_um),
            ("contact_release_s", self.contact_release_s),
            ("contact_soft_wall_n_per_m", self.contact_soft_wall_n_per_m),
        ])?;
        if self.contact_off_force_n >= self.contact_on_force_n {
            return Err(format!(
                "contact_off_force_n = {} must be below contact_on_force_n = {}",
                self.contact_off_force_n, self.contact_on_force_n
            ));
        }
        Ok(())
    }

    /// The stiffest wall the contact detector can judge soft (N/m), against which the law may
    /// render the free impedance: `contact_soft_wall_n_per_m` plus what the load cell's noise
    /// can hide over the probe's travel (two readings, each within `contact_on_force_n`, the
    /// noise's 5σ).
    pub fn soft_wall_bound_n_per_m(&self) -> f64 {
        self.contact_soft_wall_n_per_m
            + 2.0 * self.contact_on_force_n / (self.contact_probe_um * 1e-6)
    }
}

#[derive(Debug, Clone)]
pub struct SlaveController {
    nominal: SlaveNominal,
    imp: SlaveImpedance,
    gamma: f64,
    lambda: f64,
    switching: Switching,
    use_p_est: bool,
    velocity: Differentiator,
    acceleration: Differentiator,
    p_est_filter: LowPass,
    /// `∫ (k̄ x̃ + F_e) dt` (N·s).
    integral: f64,
    compensator: Compensator,
    slew_limit_v_per_s: Option<f64>,
    /// `1/m̄`, `1/φ` and `10⁶/k` (µm per N of actuator force): the step multiplies, since the
    /// law sits on the loop's critical path.
    per_mass: f64,
    per_phi: f64,
    um_per_n: f64,
    /// The contact detector: whether the stage is in contact, whether the wall was judged soft
    /// (then the free impedance is rendered in contact too), its thresholds, the position where
    /// the stage last made contact (m; infinite before the first) and the force read there
    /// (N), and how long the release's conditions have held (s).
    in_contact: bool,
    soft_wall: bool,
    soft_wall_n_per_m: f64,
    probe_m: f64,
    contact_at_n: f64,
    contact_on_n: f64,
    contact_off_n: f64,
    contact_margin_m: f64,
    contact_at_m: f64,
    release_s: f64,
    below_off_s: f64,
}

/// Measurements and reference for one step (SI).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlaveInputs {
    /// Strain-gauge position (m).
    pub x_m: f64,
    /// Environment load cell (N).
    pub f_e_n: f64,
    pub reference: SlaveReference,
}

/// The voltage and each term of the law, for recording and tests.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlaveOutput {
    pub voltage_v: f64,
    /// Sliding variable `S` (m/s).
    pub s_m_s: f64,
    /// Filtered perturbation estimate (N).
    pub p_est_n: f64,
    /// Force demanded of the actuator, `k H_x(v)` before the inverse (N).
    pub force_cmd_n: f64,
    /// Switching term `γ sat(S/φ)` (N).
    pub switching_n: f64,
    pub xdot_m_s: f64,
    pub xddot_m_s2: f64,
    /// Position error `x̃ = x − x_ref` (m).
    pub x_err_m: f64,
}

impl SlaveController {
    pub fn new(
        nominal: SlaveNominal,
        imp: SlaveImpedance,
        c: &SlaveControlParams,
        mut compensator: Compensator,
    ) -> SlaveController {
        compensator.set_inverse_bandwidth(c.inverse_bandwidth_hz, 1.0 / c.rate_hz);
        SlaveController {
            gamma: c.gamma_n,
            lambda: c.lambda_n_s_per_m,
            switching: c.switching,
            use_p_est: c.perturbation_estimation,
            velocity: Differentiator::new(c.velocity_filter_hz),
            acceleration: Differentiator::new(c.acceleration_filter_hz),
            p_est_filter: LowPass::new(c.perturbation_filter_hz),
            integral: 0.0,
            compensator,
            slew_limit_v_per_s: None,
            per_mass: 1.0 / imp.mass_kg,
            per_phi: 1.0 / c.boundary_layer_m_s,
            um_per_n: 1e6 / nominal.stiffness_n_per_m,
            in_contact: false,
            soft_wall: false,
            soft_wall_n_per_m: c.contact_soft_wall_n_per_m,
            probe_m: c.contact_probe_um * 1e-6,
            contact_at_n: 0.0,
            contact_on_n: c.contact_on_force_n,
            contact_off_n: c.contact_off_force_n,
            contact_margin_m: c.contact_margin_um * 1e-6,
            contact_at_m: f64::INFINITY,
            release_s: c.contact_release_s,
            below_off_s: 0.0,
            nominal,
            imp,
        }
    }

    /// Whether the law renders the contact impedance now.
    pub fn in_contact(&self) -> bool {
        self.renders_contact()
    }

    #[inline]
    fn renders_contact(&self) -> bool {
        self.in_contact && !self.soft_wall
    }

    /// The contact detector's step on the measured force; on a change of the rendered
    /// `m̄, b̄` the integral is re-based so that `S` is continuous (no jump in the command).
    #[inline]
    fn update_contact(&mut self, f_e_n: f64, x_m: f64, x_err: f64, dt_s: f64) {
        let was = self.renders_contact();
        if f_e_n > self.contact_on_n {
            if !self.in_contact || x_m < self.contact_at_m {
                self.contact_at_m = x_m;
                self.contact_at_n = f_e_n;
            }
            self.in_contact = true;
            self.below_off_s = 0.0;
        } else if self.in_contact {
            if f_e_n < self.contact_off_n && x_m < self.contact_at_m - self.contact_margin_m {
                self.below_off_s += dt_s;
                if self.below_off_s >= self.release_s {
                    self.in_contact = false;
                    self.soft_wall = false;
                }
            } else {
                self.below_off_s = 0.0;
            }
        }
        if self.in_contact && !self.soft_wall {
            let travel_m = x_m - self.contact_at_m;
            self.soft_wall = travel_m > self.probe_m
                && f_e_n - self.contact_at_n < self.soft_wall_n_per_m * travel_m;
        }
        let now = self.renders_contact();
        if was != now {
            let (m_old, b_old) = self.imp.rendered(was);
            let (m_new, b_new) = self.imp.rendered(now);
            let q = (b_old * x_err + self.integral) / m_old;
            self.integral = m_new * q - b_new * x_err;
            self.per_mass = 1.0 / m_new;
        }
    }

    /// Re-initialises the sliding surface so that `S = 0` for the present error: engaging, or
    /// changing the reference source, then causes no jump in the command.
    pub fn align_surface(&mut self, x_m: f64, reference: &SlaveReference) {
        let x_err = x_m - reference.x_m;
        let v_err = self.velocity.value() - reference.v_m_s;
        let (mbar, bbar) = self.imp.rendered(self.renders_contact());
        self.integral = -mbar * v_err - bbar * x_err;
    }

    /// Restarts the velocity and acceleration estimates at `x_m` (after the sensor was lost:
    /// differentiating across the gap would invent a velocity).
    pub fn reset_estimators(&mut self, x_m: f64) {
        self.velocity.reset(x_m, 0.0);
        self.acceleration.reset(0.0, 0.0);
    }

    /// Limits the voltage's rate of change (the safe state), or lifts the limit with `None`.
    pub fn set_slew_limit(&mut self, limit_v_per_s: Option<f64>) {
        self.slew_limit_v_per_s = limit_v_per_s;
    }

    pub fn last_voltage(&self) -> f64 {
        self.compensator.last_voltage()
    }

    /// The amplifier's low end, where [`SlaveController::ramp_down`] takes the voltage.
    pub fn voltage_min(&self) -> f64 {
        self.compensator.voltage_min()
    }

    /// The emergency stop's step: the voltage ramps toward the amplifier's low end at
    /// `rate_v_per_s`, open loop (the model follows, so a later release starts from the truth).
    pub fn ramp_down(&mut self, rate_v_per_s: f64, dt_s: f64) -> SlaveOutput {
        let prev = self.compensator.last_voltage();
        let dv = rate_v_per_s * dt_s;
        let v = self
            .compensator
            .ramp(self.compensator.voltage_min(), (prev - dv, prev + dv));
        SlaveOutput {
            voltage_v: v,
            ..SlaveOutput::default()
        }
    }

    /// One control step. No allocation, no I/O.
    #[inline]
    pub fn step(&mut self, i: &SlaveInputs, dt_s: f64) -> SlaveOutput {
        let (m, b, k) = (
            self.nominal.mass_kg,
            self.nominal.damping_n_s_per_m,
            self.nominal.stiffness_n_per_m,
        );
        let x = i.x_m;
        let xdot = self.velocity.update(x, dt_s);
        let xddot = self.acceleration.update(xdot, dt_s);
        let r = &i.reference;
        let x_err = x - r.x_m;
        let v_err = xdot - r.v_m_s;
        self.update_contact(i.f_e_n, x, x_err, dt_s);
        let bb = self.imp.rendered(self.renders_contact()).1;
        let kb = self.imp.stiffness_n_per_m;

        // P_est with the force the model says the previous voltage produced: k H_x(v(t − δ)).
        // Sums add the filtered derivatives last: they end the loop's critical path.
        let f_prev = k * self.compensator.model_output_um() * 1e-6;
        let p_raw = k * x - f_prev + i.f_e_n + b * xdot + m * xddot;
        let p_est = if self.use_p_est {
            self.p_est_filter.update(p_raw, dt_s)
        } else {
            0.0
        };

        self.integral += (kb * x_err + i.f_e_n) * dt_s;
        let s = v_err + (bb * x_err + self.integral) * self.per_mass;
        let switch = match self.switching {
            Switching::Sat => (s * self.per_phi).clamp(-1.0, 1.0),
            Switching::Sgn => {
                if s > 0.0 {
                    1.0
                } else if s < 0.0 {
                    -1.0
                } else {
                    0.0
                }
            }
        };
        let switching_n = self.gamma * switch;
        let xddot_des = r.a_m_s2 - (kb * x_err + i.f_e_n + bb * v_err) * self.per_mass;
        let force_cmd =
            k * x + i.f_e_n + b * xdot + m * xddot_des - self.lambda * s - switching_n - p_est;

        // Both limits (amplifier range, and the slew limit in the safe state) are applied
        // before the model steps, so its state goes from the previous voltage straight to
        // the one applied (a detour through the unlimited voltage would move its operators).
        let window = self.slew_limit_v_per_s.map(|rate| {
            let prev_v = self.compensator.last_voltage();
            (prev_v - rate * dt_s, prev_v + rate * dt_s)
        });
        let v = self
            .compensator
            .command_within(force_cmd * self.um_per_n, window);
        SlaveOutput {
            voltage_v: v,
            s_m_s: s,
            p_est_n: p_est,
            force_cmd_n: force_cmd,
            switching_n,
            xdot_m_s: xdot,
            xddot_m_s2: xddot,
            x_err_m: x_err,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::compensator::FeedforwardModel;
    use crate::hysteresis::LinearModel;

    fn controller(v0: f64) -> SlaveController {
        let linear = LinearModel {
            gain: 1.0,
            offset: 0.0,
        };
        let comp = Compensator::new(FeedforwardModel::Linear(linear), 0.0, 100.0, v0);
        SlaveController::new(
            SlaveNominal::default(),
            SlaveImpedance::default(),
            &SlaveControlParams::default(),
            comp,
        )
    }

    /// A reference 60 µm away asks for a large voltage step: with the safe state's slew limit
    /// the command moves by at most rate·dt per step, stays in range, and gets there.
    #[test]
    fn the_slew_limit_bounds_every_step_of_a_large_commanded_step() {
        let dt = 1e-4;
        let rate = SlaveControlParams::default().safe_slew_v_per_s;
        let mut c = controller(20.0);
        c.set_slew_limit(Some(rate));
        let reference = SlaveReference {
            x_m: 80e-6,
            ..SlaveReference::default()
        };
        let mut prev = c.last_voltage();
        let mut largest: f64 = 0.0;
        for _ in 0..20_000 {
            let out = c.step(
                &SlaveInputs {
                    x_m: 20e-6,
                    f_e_n: 0.0,
                    reference,
                },
                dt,
            );
            assert!((0.0..=100.0).contains(&out.voltage_v), "{}", out.voltage_v);
            largest = largest.max((out.voltage_v - prev).abs());
            assert!(
                (out.voltage_v - prev).abs() <= rate * dt * (1.0 + 1e-12),
                "stepped {} V in one period",
                out.voltage_v - prev
            );
            prev = out.voltage_v;
        }
        assert!((largest - rate * dt).abs() < 1e-9, "the limit was reached");
        assert_eq!(prev, 100.0, "the command ramps all the way to the clamp");
        // Without the limit the first step jumps.
        let mut free = controller(20.0);
        let out = free.step(
            &SlaveInputs {
                x_m: 20e-6,
                f_e_n: 0.0,
                reference,
            },
            dt,
        );
        assert!(out.voltage_v - 20.0 > 10.0 * rate * dt, "{}", out.voltage_v);
    }
}
