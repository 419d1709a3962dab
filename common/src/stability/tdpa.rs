//! The `tdpa` stabiliser: time-domain passivity of the delayed channel (Hannaford & Ryu 2002;
//! the two one-way energy flows of Ryu, Artigas & Preusche 2010, for a position–force
//! architecture). The channel between the master port (flow `θ̇_m` in, torque
//! `τ1 = L·k_f·F_e^d` out) and the slave port (flow `θ̇_m^d` out, torque `τ2 = L·k_f·F_e` in) is
//! passive when what leaves it at each port never exceeds what entered it at the other:
//! `E_out_slave(t) ≤ E_in_master(t − T1)` and `E_out_master(t) ≤ E_in_slave(t − T2)`.
//! Each side observes its inequality with the peer's cumulative input energy as it last
//! arrived (the state messages carry it) and, when it would fail, dissipates the deficit:
//!
//! - the master (admittance-type port) with a variable damper `α θ̇` added to `b̄m`, capped at
//!   `damping_cap_n_m_s_per_rad` and idle below `velocity_floor_rad_s` (so a slow hand does not
//!   get a force spike: the deficit waits until it moves);
//! - the slave (impedance-type port) by slowing its reference, `θ̇' = θ̇^d − β τ2`, with
//!   `|β τ2| ≤ correction_cap_rad_s` and idle below `torque_floor_n_m`. The reference position
//!   that drifted from the master's is brought back over `drift_return_s`, in as far as the
//!   energy available pays for it (the return is part of the flow the observer checks).
//!
//! Energies are in J (torque × angle at the master's scale). Received energies only ever grow,
//! so the largest one received is kept: a lost or reordered message can only make a side
//! believe less energy entered, which is conservative. The observer also looks at a sliding
//! window (`window_s`, a ring of sub-window snapshots): a reserve stored long ago cannot pay
//! for a burst now; the larger deficit of the two is dissipated.

use serde::{Deserialize, Serialize};

use crate::checks;

/// `[stabilizer.tdpa]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TdpaParams {
    /// The fixed `b̄m` the master renders under `tdpa` (N·m·s/rad); its damper adds to it.
    pub damping_n_m_s_per_rad: f64,
    /// Below this master speed the master's damper stays off (rad/s).
    pub velocity_floor_rad_s: f64,
    /// The most damping the master's damper adds (N·m·s/rad).
    pub damping_cap_n_m_s_per_rad: f64,
    /// Below this port torque the slave does not correct its reference (N·m).
    pub torque_floor_n_m: f64,
    /// The largest correction of the slave's reference velocity (rad/s, master angle).
    pub correction_cap_rad_s: f64,
    /// The windowed observer's window (s).
    pub window_s: f64,
    /// Time constant of the slave reference's return to the master's position (s).
    pub drift_return_s: f64,
}

impl Default for TdpaParams {
    fn default() -> Self {
        TdpaParams {
            damping_n_m_s_per_rad: 0.02,
            velocity_floor_rad_s: 0.01,
            damping_cap_n_m_s_per_rad: 3.0,
            torque_floor_n_m: 1e-4,
            correction_cap_rad_s: 0.5,
            window_s: 10.0,
            drift_return_s: 2.0,
        }
    }
}

impl TdpaParams {
    pub fn validate(&self) -> Result<(), String> {
        checks::non_negative(&[("damping_n_m_s_per_rad", self.damping_n_m_s_per_rad)])?;
        checks::positive(&[
            ("velocity_floor_rad_s", self.velocity_floor_rad_s),
            ("damping_cap_n_m_s_per_rad", self.damping_cap_n_m_s_per_rad),
            ("torque_floor_n_m", self.torque_floor_n_m),
            ("correction_cap_rad_s", self.correction_cap_rad_s),
            ("window_s", self.window_s),
            ("drift_return_s", self.drift_return_s),
        ])
    }
}

/// One port's cumulative energies (J): what entered the channel there and what left it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PortEnergy {
    pub in_j: f64,
    pub out_j: f64,
}

impl PortEnergy {
    /// `p_w`: power into the channel at this port (W), held for `dt_s`.
    #[inline]
    pub fn add(&mut self, p_w: f64, dt_s: f64) {
        if p_w > 0.0 {
            self.in_j += p_w * dt_s;
        } else {
            self.out_j -= p_w * dt_s;
        }
    }
}

/// Snapshots of the windowed observer.
const BUCKETS: usize = 16;

/// One side's passivity observer and controller (the same for both ports; see the module).
#[derive(Debug, Clone, PartialEq)]
pub struct PassivityController {
    p: TdpaParams,
    own: PortEnergy,
    peer_in_j: f64,
    /// Energy this side's controller dissipated (J).
    dissipated_j: f64,
    /// `(peer_in_j, own.out_j − dissipated_j)` at each sub-window's start.
    ring: [(f64, f64); BUCKETS],
    slot: usize,
    slot_age_s: f64,
    bucket_s: f64,
    /// The slave's reference lag behind the master's position (rad).
    drift_rad: f64,
}

/// What the slave's controller does to its reference this period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlaveCorrection {
    /// The reference velocity to follow (rad/s, master angle).
    pub flow_rad_s: f64,
    /// How far the reference position is behind the master's (rad).
    pub drift_rad: f64,
}

impl PassivityController {
    pub fn new(p: &TdpaParams) -> Self {
        PassivityController {
            p: p.clone(),
            own: PortEnergy::default(),
            peer_in_j: 0.0,
            dissipated_j: 0.0,
            ring: [(0.0, 0.0); BUCKETS],
            slot: 0,
            slot_age_s: 0.0,
            bucket_s: p.window_s / BUCKETS as f64,
            drift_rad: 0.0,
        }
    }

    /// The peer's cumulative input energy as received: the largest one is kept.
    #[inline]
    pub fn on_peer(&mut self, peer_in_j: f64) {
        if peer_in_j > self.peer_in_j {
            self.peer_in_j = peer_in_j;
        }
    }

    /// This port's energies (what the state message carries).
    pub fn energy(&self) -> PortEnergy {
        self.own
    }

    /// The peer's input energy as believed now (J).
    pub fn peer_in_j(&self) -> f64 {
        self.peer_in_j
    }

    /// Energy this side's controller dissipated so far (J).
    pub fn dissipated_j(&self) -> f64 {
        self.dissipated_j
    }

    /// The observer: energy that may still leave at this port (J; negative: a deficit).
    pub fn observed_j(&self) -> f64 {
        self.peer_in_j - self.own.out_j + self.dissipated_j
    }

    pub fn drift_rad(&self) -> f64 {
        self.drift_rad
    }

    /// The deficit to dissipate if `extra_out_j` leaves now (0: none): the cumulative
    /// observer's, and while the windowed one is short too, at least this period's output
    /// (the window stops further output; what older input paid for is not asked back).
    #[inline]
    fn deficit_j(&self, extra_out_j: f64) -> f64 {
        let net_out = self.own.out_j - self.dissipated_j + extra_out_j;
        let (peer0, out0) = self.ring[(self.slot + 1) % BUCKETS];
        let whole = net_out - self.peer_in_j;
        let window = (net_out - out0) - (self.peer_in_j - peer0);
        whole.max(window.min(extra_out_j)).max(0.0)
    }

    #[inline]
    fn advance_window(&mut self, dt_s: f64) {
        self.slot_age_s += dt_s;
        if self.slot_age_s >= self.bucket_s {
            self.slot_age_s = 0.0;
            self.slot = (self.slot + 1) % BUCKETS;
            self.ring[self.slot] = (self.peer_in_j, self.own.out_j - self.dissipated_j);
        }
    }

    /// The master port, one period: `torque_n_m` is the channel's torque on the master
    /// (`L × k_f F_e^d` as rendered), `theta_dot_rad_s` its velocity. Returns the damping the
    /// controller adds this period (N·m·s/rad; 0 unless `active`).
    #[inline]
    pub fn master_step(
        &mut self,
        torque_n_m: f64,
        theta_dot_rad_s: f64,
        dt_s: f64,
        active: bool,
    ) -> f64 {
        self.advance_window(dt_s);
        let p = torque_n_m * theta_dot_rad_s;
        let w2 = theta_dot_rad_s * theta_dot_rad_s;
        let mut alpha = 0.0;
        if active && theta_dot_rad_s.abs() > self.p.velocity_floor_rad_s {
            let deficit = self.deficit_j((-p).max(0.0) * dt_s);
            alpha = (deficit / (w2 * dt_s)).min(self.p.damping_cap_n_m_s_per_rad);
        }
        self.own.add(p, dt_s);
        self.dissipated_j += alpha * w2 * dt_s;
        alpha
    }

    /// The slave port, one period: `torque_n_m` is the environment's torque at the master's
    /// scale (`L × k_f F_e`), `theta_dot_d_rad_s` the master's velocity as received. Returns
    /// the reference velocity to follow and the drift; without `active` (or while not engaged)
    /// the flow passes through and the drift is cleared.
    #[inline]
    pub fn slave_step(
        &mut self,
        torque_n_m: f64,
        theta_dot_d_rad_s: f64,
        dt_s: f64,
        active: bool,
    ) -> SlaveCorrection {
        self.advance_window(dt_s);
        if !active {
            self.drift_rad = 0.0;
            self.own.add(-torque_n_m * theta_dot_d_rad_s, dt_s);
            return SlaveCorrection {
                flow_rad_s: theta_dot_d_rad_s,
                drift_rad: 0.0,
            };
        }
        let flow = theta_dot_d_rad_s + self.drift_rad / self.p.drift_return_s;
        let p = -torque_n_m * flow;
        let t2 = torque_n_m * torque_n_m;
        let mut beta = 0.0;
        if torque_n_m.abs() > self.p.torque_floor_n_m {
            let deficit = self.deficit_j((-p).max(0.0) * dt_s);
            beta = (deficit / (t2 * dt_s)).min(self.p.correction_cap_rad_s / torque_n_m.abs());
        }
        let corrected = flow - beta * torque_n_m;
        self.own.add(p, dt_s);
        self.dissipated_j += beta * t2 * dt_s;
        self.drift_rad += (theta_dot_d_rad_s - corrected) * dt_s;
        SlaveCorrection {
            flow_rad_s: corrected,
            drift_rad: self.drift_rad,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::VecDeque;
    use std::f64::consts::PI;

    /// The observers' books on a known power: in − out is the integral, each split exact.
    #[test]
    fn port_energy_splits_the_power() {
        let mut e = PortEnergy::default();
        let dt = 1e-3;
        let n = 10_000;
        for k in 0..n {
            let t = k as f64 * dt;
            e.add((2.0 * PI * t).sin(), dt);
        }
        // ∫ over 10 periods of sin⁺ = 10/π, likewise sin⁻.
        assert!((e.in_j - 10.0 / PI).abs() < 1e-3, "{e:?}");
        assert!((e.out_j - 10.0 / PI).abs() < 1e-3, "{e:?}");
    }

    /// A known two-port: the delayed channel between a master moving `θ = A sin ωt` and a
    /// spring `τ2 = k θ^d` at the slave, T1 = 0.8 s, T2 = 0.7 s. Without control, the
    /// observers book exactly what the spring stores and returns (k A² in and out per period
    /// at the slave port) and the channel generates energy (what left it exceeds what entered:
    /// the delay makes it active). With both controllers on, every period ends with the
    /// channel passive on both one-way flows (out ≤ the peer's input as received, less what
    /// was dissipated), and the total energy balance of the two-port is non-negative.
    #[test]
    fn the_observers_balance_a_known_two_port() {
        let (a, w, k) = (1.0, 2.0 * PI / 3.0, 0.05);
        let (d1, d2) = (800usize, 700usize);
        let dt = 1e-3;
        let p = TdpaParams {
            velocity_floor_rad_s: 1e-6,
            torque_floor_n_m: 1e-9,
            damping_cap_n_m_s_per_rad: 1e6,
            correction_cap_rad_s: 1e6,
            ..TdpaParams::default()
        };
        for active in [false, true] {
            let mut m = PassivityController::new(&p);
            let mut s = PassivityController::new(&p);
            // (θ̇_m, E_in_m) on the way to the slave; (τ2, E_in_s) on the way back.
            let mut down: VecDeque<(f64, f64)> = VecDeque::from(vec![(0.0, 0.0); d1]);
            let mut up: VecDeque<(f64, f64)> = VecDeque::from(vec![(0.0, 0.0); d2]);
            let mut theta_s = 0.0; // the slave reference's angle
            let (mut net_m, mut net_s) = (0.0, 0.0); // energy into the channel, with control
            let periods = 10;
            let n = (periods as f64 * 3.0 / dt) as usize;
            for i in 0..n {
                let t = i as f64 * dt;
                let theta_dot = a * w * (w * t).cos();
                // Master port.
                let (tau1, peer_s) = up.pop_front().unwrap();
                m.on_peer(peer_s);
                let alpha = m.master_step(tau1, theta_dot, dt, active);
                net_m += (tau1 + alpha * theta_dot) * theta_dot * dt;
                down.push_back((theta_dot, m.energy().in_j));
                // Slave port: a spring on the reference.
                let (theta_dot_d, peer_m) = down.pop_front().unwrap();
                s.on_peer(peer_m);
                let tau2 = k * theta_s;
                let c = s.slave_step(tau2, theta_dot_d, dt, active);
                net_s += -tau2 * c.flow_rad_s * dt;
                theta_s += c.flow_rad_s * dt;
                up.push_back((tau2, s.energy().in_j));
                if active {
                    assert!(m.observed_j() > -1e-9, "t {t}: master {}", m.observed_j());
                    assert!(s.observed_j() > -1e-9, "t {t}: slave {}", s.observed_j());
                    assert!(net_m + net_s > -1e-9, "t {t}: the channel generated energy");
                }
            }
            if !active {
                // The spring's books: k A² in and out per period (the first 0.8 s missing).
                let full = (periods as f64 - 0.8 / 3.0) * k * a * a;
                let e = s.energy();
                assert!((e.out_j - full).abs() < 0.03 * full, "{e:?} vs {full}");
                assert!((e.in_j - full).abs() < 0.03 * full, "{e:?} vs {full}");
                assert_eq!(s.dissipated_j(), 0.0);
                // Both one-way flows fail without control at this delay.
                assert!(
                    m.observed_j() < 0.0 || s.observed_j() < 0.0,
                    "{} {}",
                    m.observed_j(),
                    s.observed_j()
                );
            } else {
                assert!(m.dissipated_j() + s.dissipated_j() > 0.0);
            }
        }
    }

    /// The master's damper stays off below the velocity floor and never exceeds its cap; a
    /// late or lost message (a smaller energy) never raises what the observer believes.
    #[test]
    fn safeguards_floor_cap_and_monotone_energies() {
        let p = TdpaParams::default();
        let mut m = PassivityController::new(&p);
        let dt = 1e-3;
        // Energy leaves at the master with nothing received: a deficit.
        let slow = m.master_step(-1.0, p.velocity_floor_rad_s * 0.5, dt, true);
        assert_eq!(slow, 0.0, "below the floor");
        let fast = m.master_step(-1.0, 0.02, dt, true);
        assert!(fast > 0.0 && fast <= p.damping_cap_n_m_s_per_rad, "{fast}");
        assert_eq!(
            fast, p.damping_cap_n_m_s_per_rad,
            "a large deficit is capped"
        );
        m.on_peer(5.0);
        m.on_peer(3.0);
        assert_eq!(m.peer_in_j(), 5.0);
        // Enough energy received: no damping.
        assert_eq!(m.master_step(-1.0, 0.1, dt, true), 0.0);
        // Inactive: the observer books, the controller does nothing.
        let mut idle = PassivityController::new(&p);
        assert_eq!(idle.master_step(-1.0, 0.5, dt, false), 0.0);
        assert!(idle.observed_j() < 0.0);
        let c = idle.slave_step(1.0, 0.5, dt, false);
        assert_eq!((c.flow_rad_s, c.drift_rad), (0.5, 0.0));
    }

    /// The slave's correction slows its reference by at most the cap, and the drift it leaves
    /// returns once energy is available again; once that energy is older than the window, the
    /// return stops (the windowed observer) and the drift neither returns nor grows.
    #[test]
    fn the_slave_reference_drifts_and_returns() {
        let p = TdpaParams::default();
        let mut s = PassivityController::new(&p);
        let dt = 1e-4;
        // Pushing into a force with nothing received: the reference is held back.
        for _ in 0..1000 {
            let c = s.slave_step(0.1, 0.2, dt, true);
            assert!(c.flow_rad_s >= 0.2 - p.correction_cap_rad_s - 1e-12);
            assert!(c.flow_rad_s < 0.2);
        }
        let lag = s.drift_rad();
        assert!(lag > 0.0, "{lag}");
        // Energy arrives; at rest the reference returns toward the master's position.
        s.on_peer(10.0);
        let steps = |s: &mut PassivityController, n: usize| {
            for _ in 0..n {
                s.slave_step(0.1, 0.0, dt, true);
            }
            s.drift_rad()
        };
        let after_4_s = steps(&mut s, 40_000);
        assert!(after_4_s < 0.15 * lag, "{after_4_s} of {lag}");
        let at_window = steps(&mut s, 80_000);
        let later = steps(&mut s, 50_000);
        assert!(later > 0.0 && later <= at_window, "{later} vs {at_window}");
        assert!(
            (later - at_window).abs() < 1e-9,
            "{later} vs {at_window}: still returning"
        );
        // New energy lets it return again.
        for k in 0..50_000 {
            s.on_peer(10.0 + k as f64 * 1e-6);
            s.slave_step(0.1, 0.0, dt, true);
        }
        assert!(s.drift_rad() < 0.2 * later, "{} of {later}", s.drift_rad());
    }
}
