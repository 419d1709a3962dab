//! The slave's reference from the delayed master signals (eqs 22–23, 46): position, rate and
//! acceleration, with a first-order hold between network updates.

use super::master::MasterImpedance;

/// Position, velocity and acceleration the slave should follow (SI).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlaveReference {
    pub x_m: f64,
    pub v_m_s: f64,
    pub a_m_s2: f64,
}

/// `θ̈_m^d` as (45)→(46) replaces it: the desired master dynamics (24) driven by the delayed
/// master signals and the twice-delayed environment force.
#[inline]
pub fn master_acceleration_rad_s2(
    imp: &MasterImpedance,
    lever_m: f64,
    kf: f64,
    theta_d: f64,
    theta_dot_d: f64,
    f_h_d: f64,
    f_e_dd: f64,
) -> f64 {
    (-imp.damping_n_m_s_per_rad * theta_dot_d - imp.stiffness_n_m_per_rad * theta_d
        + lever_m * (f_h_d - kf * f_e_dd))
        / imp.inertia_kg_m2
}

/// Holds the last master sample between network updates, extrapolating the position with its
/// rate (a first-order hold) for at most `max_hold_s`, so the slave's 10 kHz reference does not
/// step at the 1 kHz message rate.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReferenceHold {
    base: SlaveReference,
    age_s: f64,
    max_hold_s: f64,
}

impl ReferenceHold {
    pub fn new(max_hold_s: f64) -> ReferenceHold {
        ReferenceHold {
            max_hold_s,
            ..Default::default()
        }
    }

    /// A new sample arrived.
    pub fn set(&mut self, r: SlaveReference) {
        self.base = r;
        self.age_s = 0.0;
    }

    /// The held position now, without advancing (µm).
    pub fn peek_um(&self) -> f64 {
        (self.base.x_m + self.base.v_m_s * self.age_s.min(self.max_hold_s)) * 1e6
    }

    /// The reference `dt_s` after the previous call.
    #[inline]
    pub fn advance(&mut self, dt_s: f64) -> SlaveReference {
        self.age_s += dt_s;
        let tau = self.age_s.min(self.max_hold_s);
        SlaveReference {
            x_m: self.base.x_m + self.base.v_m_s * tau,
            ..self.base
        }
    }
}
