//! Master impedance control: the law that makes the device of eq (1) behave exactly like the
//! desired impedance (24). Derived by solving (24) for θ̈ and substituting it into (1); unlike
//! the paper's (25) it keeps the device's own stiffness term `+k_m θ` (NOTES §1.1):
//!
//! `u = (b − (j/J̄) b̄) θ̇ + (j/J̄ − 1) L F_h − (j/J̄)(k_f L F_e^d + k̄ θ) + k θ`

use serde::{Deserialize, Serialize};

use crate::checks;
use crate::filters::Differentiator;

/// What the controller believes the device of eq (1) is: `ĵ θ̈ + b̂ θ̇ + k̂ θ = u + L F_h`,
/// the `[master.nominal]` section (the datasheet's figures, or `teleop calibrate --role
/// master`'s), apart from `[master.device]`, the simulated device the controller meets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MasterModel {
    /// Rotor + handle inertia (kg·m²).
    pub inertia_kg_m2: f64,
    /// Viscous friction (N·m·s/rad).
    pub damping_n_m_s_per_rad: f64,
    /// Return-spring stiffness (N·m/rad).
    pub stiffness_n_m_per_rad: f64,
    /// Lever arm between the handle force and the shaft (m).
    pub lever_arm_m: f64,
}

/// The `[master.nominal]` section is the controller's model of its device.
pub type MasterNominal = MasterModel;

impl Default for MasterModel {
    /// The datasheet's device: the figures the simulated device is off by documented amounts
    /// (`[master.device]`, config/teleop.toml).
    fn default() -> Self {
        MasterModel {
            inertia_kg_m2: 2.0e-4,
            damping_n_m_s_per_rad: 1.0e-3,
            stiffness_n_m_per_rad: 0.01,
            lever_arm_m: 0.1,
        }
    }
}

impl MasterModel {
    pub fn validate(&self) -> Result<(), String> {
        checks::positive(&[
            ("inertia_kg_m2", self.inertia_kg_m2),
            ("lever_arm_m", self.lever_arm_m),
        ])?;
        checks::non_negative(&[
            ("damping_n_m_s_per_rad", self.damping_n_m_s_per_rad),
            ("stiffness_n_m_per_rad", self.stiffness_n_m_per_rad),
        ])
    }
}

/// Desired master impedance (24): `J̄ θ̈ + b̄ θ̇ + k̄ θ = L (F_h − k_f F_e^d)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MasterImpedance {
    pub inertia_kg_m2: f64,
    pub damping_n_m_s_per_rad: f64,
    pub stiffness_n_m_per_rad: f64,
}

impl Default for MasterImpedance {
    fn default() -> Self {
        MasterImpedance {
            inertia_kg_m2: 0.002,
            damping_n_m_s_per_rad: 0.7,
            stiffness_n_m_per_rad: 0.0,
        }
    }
}

impl MasterImpedance {
    pub fn validate(&self) -> Result<(), String> {
        checks::positive(&[("inertia_kg_m2", self.inertia_kg_m2)])?;
        checks::non_negative(&[
            ("damping_n_m_s_per_rad", self.damping_n_m_s_per_rad),
            ("stiffness_n_m_per_rad", self.stiffness_n_m_per_rad),
        ])
    }
}

/// The master's loop: its rate, the velocity estimate and the force-feedback fade.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MasterControlParams {
    /// Control loop rate (Hz), 10 … 100000.
    pub rate_hz: f64,
    /// Cut-off of the encoder velocity filter (Hz).
    pub velocity_filter_hz: f64,
    /// Time over which force feedback fades out when the slave stream goes stale (s).
    pub force_fade_s: f64,
}

impl Default for MasterControlParams {
    fn default() -> Self {
        MasterControlParams {
            rate_hz: 1000.0,
            velocity_filter_hz: 200.0,
            force_fade_s: 0.2,
        }
    }
}

impl MasterControlParams {
    pub fn validate(&self) -> Result<(), String> {
        checks::control_rate("rate_hz", self.rate_hz)?;
        checks::positive(&[("velocity_filter_hz", self.velocity_filter_hz)])?;
        checks::non_negative(&[("force_fade_s", self.force_fade_s)])
    }
}

#[derive(Debug, Clone)]
pub struct MasterController {
    device: MasterModel,
    imp: MasterImpedance,
    kf: f64,
    velocity: Differentiator,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MasterInputs {
    /// Encoder angle (rad).
    pub theta_rad: f64,
    /// Handle load cell (N).
    pub f_h_n: f64,
    /// Environment force from the slave, delayed by T2 (N, slave side, before scaling).
    pub f_e_d_n: f64,
    /// Force-feedback gain in [0, 1]: 1 engaged, fading to 0 when the slave stream is stale.
    pub feedback: f64,
}

/// The torque and each term of the law (N·m), and the velocity estimate it used.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MasterOutput {
    pub u_n_m: f64,
    pub theta_dot_rad_s: f64,
    pub damping_term: f64,
    pub hand_term: f64,
    pub feedback_term: f64,
    pub stiffness_term: f64,
    /// `k_f F_e^d` as actually reflected (after the fade), N.
    pub reflected_force_n: f64,
}

impl MasterController {
    pub fn new(
        device: MasterModel,
        imp: MasterImpedance,
        kf: f64,
        velocity_filter_hz: f64,
    ) -> Self {
        MasterController {
            device,
            imp,
            kf,
            velocity: Differentiator::new(velocity_filter_hz),
        }
    }

    /// One control step. No allocation, no I/O.
    #[inline]
    pub fn step(&mut self, i: &MasterInputs, dt_s: f64) -> MasterOutput {
        let theta_dot = self.velocity.update(i.theta_rad, dt_s);
        self.law(i.theta_rad, theta_dot, i.f_h_n, i.f_e_d_n, i.feedback)
    }

    /// The law itself for given signals (used by `step` and by the substitution tests).
    #[inline]
    pub fn law(
        &self,
        theta: f64,
        theta_dot: f64,
        f_h: f64,
        f_e_d: f64,
        feedback: f64,
    ) -> MasterOutput {
        let d = self.device;
        let r = d.inertia_kg_m2 / self.imp.inertia_kg_m2; // j / J̄
        let l = d.lever_arm_m;
        let reflected = feedback.clamp(0.0, 1.0) * self.kf * f_e_d;
        let damping_term =
            (d.damping_n_m_s_per_rad - r * self.imp.damping_n_m_s_per_rad) * theta_dot;
        let hand_term = (r - 1.0) * l * f_h;
        let feedback_term = -r * l * reflected;
        let stiffness_term = (d.stiffness_n_m_per_rad - r * self.imp.stiffness_n_m_per_rad) * theta;
        MasterOutput {
            u_n_m: damping_term + hand_term + feedback_term + stiffness_term,
            theta_dot_rad_s: theta_dot,
            damping_term,
            hand_term,
            feedback_term,
            stiffness_term,
            reflected_force_n: reflected,
        }
    }

    /// Restarts the velocity estimate at `theta_rad` (after the encoder was lost).
    pub fn reset_estimators(&mut self, theta_rad: f64) {
        self.velocity.reset(theta_rad, 0.0);
    }

    pub fn kf(&self) -> f64 {
        self.kf
    }

    /// The desired damping `b̄m` rendered from the next step on (a stabiliser's choice).
    #[inline]
    pub fn set_damping(&mut self, b_n_m_s_per_rad: f64) {
        self.imp.damping_n_m_s_per_rad = b_n_m_s_per_rad;
    }

    /// The desired damping `b̄m` rendered now (N·m·s/rad).
    pub fn damping(&self) -> f64 {
        self.imp.damping_n_m_s_per_rad
    }

    /// The torque that renders an extra desired damping `b` at velocity `theta_dot` (N·m): the
    /// law's damping term for `b` alone (a passivity controller's damper).
    #[inline]
    pub fn damping_torque(&self, b_n_m_s_per_rad: f64, theta_dot_rad_s: f64) -> f64 {
        -(self.device.inertia_kg_m2 / self.imp.inertia_kg_m2) * b_n_m_s_per_rad * theta_dot_rad_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A device like the simulated one (its parameters live with the plant).
    fn device() -> MasterModel {
        MasterModel {
            inertia_kg_m2: 2.0e-4,
            damping_n_m_s_per_rad: 1.0e-3,
            stiffness_n_m_per_rad: 0.01,
            lever_arm_m: 0.1,
        }
    }

    /// Substitution: with the law applied to eq (1), θ̈ equals the θ̈ of (24) for any state.
    #[test]
    fn closed_loop_equals_the_desired_impedance() {
        let d = device();
        let imp = MasterImpedance {
            stiffness_n_m_per_rad: 0.3,
            ..MasterImpedance::default()
        };
        let c = MasterController::new(d, imp.clone(), 100.0, 50.0);
        for &(th, om, fh, fe) in &[
            (0.1, -0.5, 2.0, 0.01),
            (-1.2, 3.0, -0.5, 0.0),
            (0.7, 0.0, 0.0, 0.03),
        ] {
            let u = c.law(th, om, fh, fe, 1.0).u_n_m;
            let plant = (u + d.lever_arm_m * fh
                - d.damping_n_m_s_per_rad * om
                - d.stiffness_n_m_per_rad * th)
                / d.inertia_kg_m2;
            let desired = (d.lever_arm_m * (fh - 100.0 * fe)
                - imp.damping_n_m_s_per_rad * om
                - imp.stiffness_n_m_per_rad * th)
                / imp.inertia_kg_m2;
            assert!(
                (plant - desired).abs() < 1e-9 * (1.0 + desired.abs()),
                "{plant} vs {desired}"
            );
        }
    }

    /// The paper's (25), which drops `+k_m θ`, does not: it leaves `−(j/J̄)… k_m θ` behind.
    #[test]
    fn the_papers_law_misses_the_device_stiffness() {
        let d = device();
        let imp = MasterImpedance::default();
        let c = MasterController::new(d, imp.clone(), 1.0, 50.0);
        let th = 1.0;
        let ours = c.law(th, 0.0, 0.0, 0.0, 1.0).u_n_m;
        let r = d.inertia_kg_m2 / imp.inertia_kg_m2;
        let papers = -r * imp.stiffness_n_m_per_rad * th;
        assert!((ours - papers - d.stiffness_n_m_per_rad * th).abs() < 1e-12);
    }
}
