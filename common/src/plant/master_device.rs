//! Simulated master device of eq (1): a 1-DOF DC motor with a handle at lever arm `L_m`,
//! an incremental encoder (quantised angle) and a load cell measuring the handle force.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use serde::{Deserialize, Serialize};

use super::linear_step::{rk4, Rk4Map};
use super::piezo_stage::quantise;
use crate::checks;

/// The 1-DOF DC-motor master of eq (1): `j θ̈ + b θ̇ + k θ = u + L F_h`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MasterDeviceParams {
    /// Rotor + handle inertia `j_m` (kg·m²).
    pub inertia_kg_m2: f64,
    /// Viscous friction `b_m` (N·m·s/rad).
    pub damping_n_m_s_per_rad: f64,
    /// Return-spring stiffness `k_m` (N·m/rad).
    pub stiffness_n_m_per_rad: f64,
    /// Lever arm `L_m` between the handle force and the shaft (m).
    pub lever_arm_m: f64,
    /// Encoder counts per revolution (after quadrature).
    pub encoder_counts_per_rev: f64,
    /// Handle load-cell noise, standard deviation (N).
    pub force_noise_n: f64,
    /// Motor torque limit (N·m).
    pub torque_limit_n_m: f64,
}

impl Default for MasterDeviceParams {
    fn default() -> Self {
        MasterDeviceParams {
            // Off the controller's nominal model (`MasterModel::default()`, 2e-4, 1e-3, 0.01)
            // by a device's typical spread: inertia +15 %, friction +30 %, spring −10 %.
            inertia_kg_m2: 2.3e-4,
            damping_n_m_s_per_rad: 1.3e-3,
            stiffness_n_m_per_rad: 0.009,
            lever_arm_m: 0.1,
            encoder_counts_per_rev: 1048576.0,
            force_noise_n: 0.002,
            torque_limit_n_m: 5.0,
        }
    }
}

impl MasterDeviceParams {
    pub fn validate(&self) -> Result<(), String> {
        checks::positive(&[
            ("inertia_kg_m2", self.inertia_kg_m2),
            ("lever_arm_m", self.lever_arm_m),
            ("encoder_counts_per_rev", self.encoder_counts_per_rev),
            ("torque_limit_n_m", self.torque_limit_n_m),
        ])?;
        checks::non_negative(&[
            ("damping_n_m_s_per_rad", self.damping_n_m_s_per_rad),
            ("stiffness_n_m_per_rad", self.stiffness_n_m_per_rad),
            ("force_noise_n", self.force_noise_n),
        ])
    }
}

/// A linear hand on the handle: `F_h = k (θ_i − θ) + b (θ̇_i − θ̇)` toward an intended angle
/// and rate that are held over the period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandSpring {
    pub stiffness_n_per_rad: f64,
    pub damping_n_s_per_rad: f64,
    pub intended_rad: f64,
    pub intended_rad_s: f64,
}

#[derive(Debug, Clone)]
pub struct MasterDevice {
    p: MasterDeviceParams,
    theta_rad: f64,
    omega_rad_s: f64,
    torque_n_m: f64,
    rng: ChaCha8Rng,
    /// The RK4 map of the last period, sub-step count and hand impedance (`advance_with_hand`).
    map: Option<(f64, usize, f64, f64, Rk4Map)>,
}

impl MasterDevice {
    pub fn new(p: MasterDeviceParams, theta0_rad: f64, seed: u64) -> MasterDevice {
        MasterDevice {
            p,
            theta_rad: theta0_rad,
            omega_rad_s: 0.0,
            torque_n_m: 0.0,
            rng: ChaCha8Rng::seed_from_u64(seed),
            map: None,
        }
    }

    pub fn params(&self) -> &MasterDeviceParams {
        &self.p
    }

    /// Commands the motor torque (clamped to the motor's limit); returns the applied torque.
    pub fn set_torque(&mut self, u_n_m: f64) -> f64 {
        let lim = self.p.torque_limit_n_m;
        self.torque_n_m = if u_n_m.is_finite() {
            u_n_m.clamp(-lim, lim)
        } else {
            0.0
        };
        self.torque_n_m
    }

    /// Integrates eq (1) over `dt_s` (RK4, `substeps` steps) with the torque held and the
    /// handle force `f_h(θ, θ̇)` from the operator.
    pub fn advance(&mut self, dt_s: f64, substeps: usize, f_h: impl Fn(f64, f64) -> f64) {
        let p = &self.p;
        let u = self.torque_n_m;
        let acc = |th: f64, om: f64| {
            (u + p.lever_arm_m * f_h(th, om)
                - p.damping_n_m_s_per_rad * om
                - p.stiffness_n_m_per_rad * th)
                / p.inertia_kg_m2
        };
        rk4(
            &mut self.theta_rad,
            &mut self.omega_rad_s,
            dt_s,
            substeps,
            acc,
        );
    }

    /// [`Self::advance`] under a linear hand: the same RK4, computed as the affine map it is.
    pub fn advance_with_hand(&mut self, dt_s: f64, substeps: usize, hand: &HandSpring) {
        let (kh, bh) = (hand.stiffness_n_per_rad, hand.damping_n_s_per_rad);
        let p = &self.p;
        let (j, l) = (p.inertia_kg_m2, p.lever_arm_m);
        let map = match self.map {
            Some((dt, n, k, b, map)) if dt == dt_s && n == substeps && k == kh && b == bh => map,
            _ => {
                let n = substeps.max(1);
                let map = Rk4Map::new(
                    -(p.stiffness_n_m_per_rad + l * kh) / j,
                    -(p.damping_n_m_s_per_rad + l * bh) / j,
                    dt_s / n as f64,
                    n,
                );
                self.map = Some((dt_s, substeps, kh, bh, map));
                map
            }
        };
        let a0 = (self.torque_n_m + l * (kh * hand.intended_rad + bh * hand.intended_rad_s)) / j;
        (self.theta_rad, self.omega_rad_s) = map.apply(self.theta_rad, self.omega_rad_s, a0);
    }

    pub fn angle_rad(&self) -> f64 {
        self.theta_rad
    }
    pub fn velocity_rad_s(&self) -> f64 {
        self.omega_rad_s
    }

    /// The encoder reading: the angle quantised to one count.
    pub fn encoder_rad(&self) -> f64 {
        quantise(
            self.theta_rad,
            std::f64::consts::TAU / self.p.encoder_counts_per_rev,
        )
    }

    /// A load-cell reading of the true handle force.
    pub fn measure_force_n(&mut self, f_h_n: f64) -> f64 {
        let n: f64 = StandardNormal.sample(&mut self.rng);
        f_h_n + self.p.force_noise_n * n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_device_follows_eq_1_statically() {
        // Static balance of (1): k θ = u + L F_h.
        let p = MasterDeviceParams::default();
        let mut d = MasterDevice::new(p.clone(), 0.0, 1);
        d.set_torque(0.002);
        for _ in 0..20_000 {
            d.advance(1e-3, 2, |_, _| 0.01);
        }
        let want = (0.002 + p.lever_arm_m * 0.01) / p.stiffness_n_m_per_rad;
        assert!(
            (d.angle_rad() - want).abs() < 1e-6 * want.abs().max(1.0),
            "{} vs {want}",
            d.angle_rad()
        );
    }

    #[test]
    fn torque_is_limited_and_encoder_quantised() {
        let mut d = MasterDevice::new(MasterDeviceParams::default(), 0.123456, 1);
        assert_eq!(d.set_torque(1e9), 5.0);
        assert_eq!(d.set_torque(f64::NAN), 0.0);
        let count = std::f64::consts::TAU / MasterDeviceParams::default().encoder_counts_per_rev;
        let e = d.encoder_rad();
        assert!(
            (e / count - (e / count).round()).abs() < 1e-6 && (e - 0.123456).abs() <= count / 2.0
        );
    }
}
