//! Simulated environment of the paper's task: a cantilever on a rigid wall, touched by the
//! stage's end effector (a unilateral spring–damper), measured by a load cell.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::checks;

/// The paper's cantilever on a rigid wall: a unilateral spring–damper, measured by a load cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvironmentParams {
    /// Stage position where contact begins (µm).
    pub contact_position_um: f64,
    /// Cantilever stiffness (N/m; "low stiffness" next to the 0.25 N/µm stage).
    pub stiffness_n_per_m: f64,
    pub damping_n_s_per_m: f64,
    /// Load-cell noise, standard deviation (N).
    pub force_noise_n: f64,
}

impl Default for EnvironmentParams {
    fn default() -> Self {
        EnvironmentParams {
            contact_position_um: 50.0,
            stiffness_n_per_m: 300.0,
            damping_n_s_per_m: 0.05,
            force_noise_n: 1.0e-4,
        }
    }
}

impl EnvironmentParams {
    pub fn validate(&self) -> Result<(), String> {
        checks::non_negative(&[
            ("stiffness_n_per_m", self.stiffness_n_per_m),
            ("damping_n_s_per_m", self.damping_n_s_per_m),
            ("force_noise_n", self.force_noise_n),
        ])?;
        checks::finite(&[("contact_position_um", self.contact_position_um)])
    }
}

/// The contact's force law: a unilateral spring–damper past `contact_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactLaw {
    /// Where contact begins (m; infinite: nowhere).
    pub contact_m: f64,
    pub stiffness_n_per_m: f64,
    pub damping_n_s_per_m: f64,
}

impl ContactLaw {
    /// Nothing to touch.
    pub const NONE: ContactLaw = ContactLaw {
        contact_m: f64::INFINITY,
        stiffness_n_per_m: 0.0,
        damping_n_s_per_m: 0.0,
    };

    /// Force on the end effector, pushing it back (≥ 0: it cannot pull).
    #[inline]
    pub fn force_n(&self, x_m: f64, v_m_s: f64) -> f64 {
        let pen = x_m - self.contact_m;
        if pen > 0.0 {
            (self.stiffness_n_per_m * pen + self.damping_n_s_per_m * v_m_s).max(0.0)
        } else {
            0.0
        }
    }

    /// The same law, bit for bit (cheaper than `==` on three floats, which minds NaN).
    #[inline]
    pub fn same_as(&self, other: &ContactLaw) -> bool {
        self.contact_m.to_bits() == other.contact_m.to_bits()
            && self.stiffness_n_per_m.to_bits() == other.stiffness_n_per_m.to_bits()
            && self.damping_n_s_per_m.to_bits() == other.damping_n_s_per_m.to_bits()
    }

    /// Whether it can exert any force at all.
    pub fn pushes(&self) -> bool {
        self.contact_m < f64::INFINITY
            && (self.stiffness_n_per_m > 0.0 || self.damping_n_s_per_m > 0.0)
    }
}

#[derive(Debug, Clone)]
pub struct Cantilever {
    law: ContactLaw,
    noise_n: f64,
    rng: ChaCha8Rng,
}

impl Cantilever {
    /// `enabled = false` for free motion: no contact anywhere.
    pub fn new(p: &EnvironmentParams, enabled: bool, seed: u64) -> Cantilever {
        Cantilever {
            law: ContactLaw {
                contact_m: if enabled {
                    p.contact_position_um * 1e-6
                } else {
                    f64::INFINITY
                },
                stiffness_n_per_m: p.stiffness_n_per_m,
                damping_n_s_per_m: p.damping_n_s_per_m,
            },
            noise_n: p.force_noise_n,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// Force the cantilever exerts on the end effector, pushing it back (≥ 0: it cannot pull).
    #[inline]
    pub fn force_n(&self, x_m: f64, v_m_s: f64) -> f64 {
        self.law.force_n(x_m, v_m_s)
    }

    pub fn law(&self) -> &ContactLaw {
        &self.law
    }

    /// A load-cell reading of the contact force.
    pub fn measure_n(&mut self, x_m: f64, v_m_s: f64) -> f64 {
        let n: f64 = StandardNormal.sample(&mut self.rng);
        self.force_n(x_m, v_m_s) + self.noise_n * n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contact_is_unilateral() {
        let p = EnvironmentParams::default();
        let c = Cantilever::new(&p, true, 1);
        assert_eq!(c.force_n(40e-6, 0.0), 0.0);
        assert!((c.force_n(60e-6, 0.0) - p.stiffness_n_per_m * 10e-6).abs() < 1e-12);
        assert_eq!(
            c.force_n(50.1e-6, -1.0),
            0.0,
            "a receding contact cannot pull"
        );
        let free = Cantilever::new(&p, false, 1);
        assert_eq!(free.force_n(1.0, 0.0), 0.0);
    }
}
