//! The `tdpa` stabiliser: time-domain passivity of the delayed channel (Hannaford & Ryu 2002;
//! the two one-way energy flows of Ryu, Artigas & Preusche 2010, for a position–force
//! architecture). The channel between the master port (flow `θ̇_m` in, torque
//! `τ1 = L·k_f·F_e^d` out) and the slave port (the slave's reference angle out, torque
//! `τ2 = L·k_f·F_e` in) is passive when what leaves it at each port never exceeds what entered
//! it at the other: `E_out_slave(t) ≤ E_in_master(t − T1)` and
//! `E_out_master(t) ≤ E_in_slave(t − T2)`. Each side observes its inequality with the peer's
//! cumulative input energy as it last arrived (the state messages carry it) and, when it would
//! fail, keeps the deficit from leaving:
//!
//! - the master (its handle's velocity is the flow) with a variable damper `α θ̇` added to
//!   `b̄m`, capped at `damping_cap_n_m_s_per_rad` and idle below `velocity_floor_rad_s` (a slow
//!   hand gets no force spike); what the damper cannot take leaves unpaid, and that time is
//!   counted (`unenforced_s`);
//! - the slave books the flow it really follows: the increment of its position reference each
//!   period, whatever the hold made of the messages (a burst after a gap is a jump, and its
//!   energy is booked). The reference goes to the operator's command as far as the energy
//!   allows: motion into the contact force beyond what the master's input paid for is held
//!   back (the drift, command minus reference), motion away from it is free, and the drift
//!   returns at most `drift_return_um_s` faster than the command moves. The drift never exceeds
//!   `max_drift_um`: past it the reference follows the command unpaid, that energy is a debt
//!   charged to the input energy the slave reports (so the master's observer dissipates it),
//!   and the time is counted as passivity not enforced at the slave.
//!
//! Forces below `force_floor_n` at the slave (its load cell's noise) are neither booked nor
//! policed there. Energies are in J (torque × angle at the master's scale). Received energies
//! only ever grow within a peer session, so the largest one received is kept: a lost or
//! reordered message can only make a side believe less energy entered, which is conservative.
//! A new peer session (a restarted process) restarts the books: the peer's energy counts from
//! its first message of that session, this port's own books from then on too, while the
//! energies this side reports stay cumulative over its process (never decreasing). The
//! observer also looks at a sliding window (`window_s`, a ring of sub-window snapshots): a
//! reserve stored long ago cannot pay for a burst now; the larger deficit of the two is kept
//! from leaving.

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
    /// Below this contact force the slave port neither books nor holds back (N).
    pub force_floor_n: f64,
    /// The largest drift of the slave's reference behind the operator's command (µm).
    pub max_drift_um: f64,
    /// How much faster than the command the reference may move to bring the drift back (µm/s).
    pub drift_return_um_s: f64,
    /// The windowed observer's window (s).
    pub window_s: f64,
}

impl Default for TdpaParams {
    fn default() -> Self {
        TdpaParams {
            damping_n_m_s_per_rad: 0.02,
            velocity_floor_rad_s: 0.01,
            damping_cap_n_m_s_per_rad: 3.0,
            force_floor_n: 5e-4,
            max_drift_um: 1.5,
            drift_return_um_s: 20.0,
            window_s: 10.0,
        }
    }
}

impl TdpaParams {
    pub fn validate(&self) -> Result<(), String> {
        checks::non_negative(&[("damping_n_m_s_per_rad", self.damping_n_m_s_per_rad)])?;
        checks::positive(&[
            ("velocity_floor_rad_s", self.velocity_floor_rad_s),
            ("damping_cap_n_m_s_per_rad", self.damping_cap_n_m_s_per_rad),
            ("force_floor_n", self.force_floor_n),
            ("max_drift_um", self.max_drift_um),
            ("drift_return_um_s", self.drift_return_um_s),
            ("window_s", self.window_s),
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
        self.add_j(p_w * dt_s);
    }

    /// `e_j`: energy into the channel at this port (J; negative: out of it).
    #[inline]
    pub fn add_j(&mut self, e_j: f64) {
        if e_j > 0.0 {
            self.in_j += e_j;
        } else {
            self.out_j -= e_j;
        }
    }
}

/// A deficit smaller than this is rounding, not energy (J).
const ENERGY_TOL_J: f64 = 1e-12;

/// Snapshots of the windowed observer.
const BUCKETS: usize = 16;

/// One side's passivity observer and controller (the same for both ports; see the module).
#[derive(Debug, Clone, PartialEq)]
pub struct PassivityController {
    p: TdpaParams,
    /// This port's energies since the peer's session began (what the observer checks).
    own: PortEnergy,
    /// What this port booked under earlier peer sessions (the reported energies add it).
    before: PortEnergy,
    /// The input energy reported so far (J): never decreasing.
    reported_in_j: f64,
    /// Output that left unpaid (the slave past its drift limit), charged to the reported input.
    debt_j: f64,
    /// The peer's input energy since its session began, the largest received (J).
    peer_in_j: f64,
    /// The peer's cumulative input energy in its first message of this session (J).
    peer_base_j: Option<f64>,
    peer_session: Option<u64>,
    /// Energy this side's damper dissipated, and output it kept from leaving (J).
    dissipated_j: f64,
    withheld_j: f64,
    /// `(peer_in_j, net_out_j())` at each sub-window's start.
    ring: [(f64, f64); BUCKETS],
    slot: usize,
    slot_age_s: f64,
    bucket_s: f64,
    /// Time energy left this port unpaid: passivity not enforced (s), and that energy (J).
    unenforced_s: f64,
    unpaid_j: f64,
    /// The slave's reference and the command it follows, last period (rad, master angle).
    last_ref_rad: Option<(f64, f64)>,
    /// The slave's reference behind the command (rad).
    drift_rad: f64,
    /// `max_drift_um` and `drift_return_um_s` at the master's angle (`set_scale`).
    max_drift_rad: f64,
    drift_return_rad_s: f64,
    /// `force_floor_n` as a port torque (`set_scale`).
    torque_floor_n_m: f64,
}

/// What the slave's controller does to its reference this period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlaveCorrection {
    /// The reference to follow (rad, master angle).
    pub reference_rad: f64,
    /// How far the reference is behind the command (rad).
    pub drift_rad: f64,
    /// The reference's increment this period (rad): the flow booked.
    pub step_rad: f64,
    /// The reference is not the command, or the controller moved it this period.
    pub corrected: bool,
}

impl PassivityController {
    pub fn new(p: &TdpaParams) -> Self {
        PassivityController {
            p: p.clone(),
            own: PortEnergy::default(),
            before: PortEnergy::default(),
            reported_in_j: 0.0,
            debt_j: 0.0,
            peer_in_j: 0.0,
            peer_base_j: None,
            peer_session: None,
            dissipated_j: 0.0,
            withheld_j: 0.0,
            ring: [(0.0, 0.0); BUCKETS],
            slot: 0,
            slot_age_s: 0.0,
            bucket_s: p.window_s / BUCKETS as f64,
            unenforced_s: 0.0,
            unpaid_j: 0.0,
            last_ref_rad: None,
            drift_rad: 0.0,
            max_drift_rad: f64::INFINITY,
            drift_return_rad_s: 0.0,
            torque_floor_n_m: 0.0,
        }
    }

    /// The slave port's scales: `kp_um_per_rad` maps the master's angle to the stage, and
    /// `torque_per_n` (`L·k_f`) the contact force to the port's torque.
    pub fn set_scale(&mut self, kp_um_per_rad: f64, torque_per_n: f64) {
        self.max_drift_rad = self.p.max_drift_um / kp_um_per_rad;
        self.drift_return_rad_s = self.p.drift_return_um_s / kp_um_per_rad;
        self.torque_floor_n_m = self.p.force_floor_n * torque_per_n.abs();
    }

    /// A message from the peer's session `session`, carrying its cumulative input energy:
    /// the largest one since that session's first message is kept. A session not seen before
    /// restarts the books ([`PassivityController::restart`]).
    #[inline]
    pub fn on_peer(&mut self, session: u64, peer_in_j: f64) {
        if self.peer_session != Some(session) {
            self.restart();
            self.peer_session = Some(session);
        }
        let base = *self.peer_base_j.get_or_insert(peer_in_j);
        let since = peer_in_j - base;
        if since > self.peer_in_j {
            self.peer_in_j = since;
        }
    }

    /// A new peer session: its energy counts from its first message, this port's books from
    /// now; the energies this side reports go on from where they were; a debt is forgiven.
    pub fn restart(&mut self) {
        // What is reported next goes on from what was reported: input from now on adds to
        // it (a debt still unpaid to the old peer is forgiven, not charged to the new one).
        self.before.in_j = self.reported_in_j;
        self.before.out_j += self.own.out_j;
        self.own = PortEnergy::default();
        self.debt_j = 0.0;
        self.peer_in_j = 0.0;
        self.peer_base_j = None;
        self.dissipated_j = 0.0;
        self.ring = [(0.0, 0.0); BUCKETS];
        self.slot = 0;
        self.slot_age_s = 0.0;
    }

    /// This port's energies as the state message carries them: cumulative over this
    /// process, the input less any debt (never decreasing).
    pub fn energy(&self) -> PortEnergy {
        PortEnergy {
            in_j: self.reported_in_j,
            out_j: self.before.out_j + self.own.out_j,
        }
    }

    /// This port's energies since the peer's session began.
    pub fn books(&self) -> PortEnergy {
        self.own
    }

    /// The peer's input energy since its session began, as believed now (J).
    pub fn peer_in_j(&self) -> f64 {
        self.peer_in_j
    }

    /// Energy this side's damper dissipated since the peer's session began (J).
    pub fn dissipated_j(&self) -> f64 {
        self.dissipated_j
    }

    /// Output this side's controller kept from leaving (J, the slave's held-back reference).
    pub fn withheld_j(&self) -> f64 {
        self.withheld_j
    }

    /// Output that left unpaid and was charged to the reported input (J).
    pub fn debt_j(&self) -> f64 {
        self.debt_j
    }

    /// The observer: energy that may still leave at this port (J; negative: a deficit).
    pub fn observed_j(&self) -> f64 {
        self.peer_in_j - self.net_out_j()
    }

    /// What left at this port that the peer's input must pay for: the output, less what the
    /// damper dissipated and what was charged to the reported input instead (J).
    #[inline]
    fn net_out_j(&self) -> f64 {
        self.own.out_j - self.dissipated_j - self.debt_j
    }

    /// Time a deficit was left to leave at this port: passivity not enforced (s).
    pub fn unenforced_s(&self) -> f64 {
        self.unenforced_s
    }

    /// Energy that left this port unpaid (J).
    pub fn unpaid_j(&self) -> f64 {
        self.unpaid_j
    }

    pub fn drift_rad(&self) -> f64 {
        self.drift_rad
    }

    /// The deficit to keep from leaving if `extra_out_j` leaves now (0: none): the cumulative
    /// observer's, and while the windowed one is short too, at least this period's output
    /// (the window stops further output; what older input paid for is not asked back).
    #[inline]
    fn deficit_j(&self, extra_out_j: f64) -> f64 {
        let net_out = self.net_out_j() + extra_out_j;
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
            self.ring[self.slot] = (self.peer_in_j, self.net_out_j());
        }
    }

    #[inline]
    fn report(&mut self) {
        let now = self.before.in_j + self.own.in_j - self.debt_j;
        if now > self.reported_in_j {
            self.reported_in_j = now;
        }
    }

    /// The master port, one period: `torque_n_m` is the channel's torque on the master
    /// (`L × k_f F_e^d` as rendered), `theta_dot_rad_s` its velocity. Returns the damping the
    /// controller adds this period (N·m·s/rad; 0 unless `active`). A deficit the damper cannot
    /// take (capped, or the handle below the velocity floor) leaves unpaid: that time is
    /// counted ([`PassivityController::unenforced_s`]).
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
        let out_j = (-p).max(0.0) * dt_s;
        let mut alpha = 0.0;
        if active {
            let deficit = self.deficit_j(out_j);
            if deficit > 0.0 {
                if theta_dot_rad_s.abs() > self.p.velocity_floor_rad_s {
                    alpha = (deficit / (w2 * dt_s)).min(self.p.damping_cap_n_m_s_per_rad);
                }
                let rest = deficit - alpha * w2 * dt_s;
                // Energy is leaving now, unpaid (a deficit waiting for the hand to move is not
                // leaving).
                if rest > ENERGY_TOL_J + 1e-9 * deficit && out_j > 0.0 {
                    self.unenforced_s += dt_s;
                    self.unpaid_j += rest.min(out_j);
                }
            }
        }
        self.own.add(p, dt_s);
        self.dissipated_j += alpha * w2 * dt_s;
        self.report();
        alpha
    }

    /// The slave port, one period: `torque_n_m` is the environment's torque at the master's
    /// scale (`L × k_f F_e`), `command_rad` the operator's command as it arrived (master
    /// angle). Returns the reference to follow. `engaged`: the slave follows the master (else
    /// nothing flows here and the reference restarts at the command next time); `active`:
    /// the controller acts (else the reference is the command, the flow still booked).
    #[inline]
    pub fn slave_step(
        &mut self,
        torque_n_m: f64,
        command_rad: f64,
        dt_s: f64,
        engaged: bool,
        active: bool,
    ) -> SlaveCorrection {
        self.advance_window(dt_s);
        if !engaged {
            self.last_ref_rad = None;
            self.drift_rad = 0.0;
            return SlaveCorrection {
                reference_rad: command_rad,
                drift_rad: 0.0,
                step_rad: 0.0,
                corrected: false,
            };
        }
        let (prev_ref, prev_cmd) = self.last_ref_rad.unwrap_or((command_rad, command_rad));
        let booked = torque_n_m.abs() > self.torque_floor_n_m;
        let mut step = command_rad - prev_ref;
        if active {
            // The drift comes back at most `drift_return` faster than the command moves.
            let bound = (command_rad - prev_cmd).abs() + self.drift_return_rad_s * dt_s;
            step = step.clamp(-bound, bound);
            let cost = torque_n_m * step;
            if booked && cost > 0.0 {
                let deficit = self.deficit_j(cost);
                if deficit > 0.0 {
                    let kept = (cost - deficit).max(0.0) / cost;
                    self.withheld_j += cost * (1.0 - kept);
                    step *= kept;
                }
            }
            // Past the drift limit the reference follows the command unpaid: a debt.
            let drift = command_rad - (prev_ref + step);
            if drift.abs() > self.max_drift_rad {
                let limited = command_rad - self.max_drift_rad.copysign(drift) - prev_ref;
                let unpaid = torque_n_m * (limited - step);
                if booked && unpaid > ENERGY_TOL_J {
                    self.debt_j += unpaid;
                    self.unpaid_j += unpaid;
                    self.unenforced_s += dt_s;
                }
                step = limited;
            }
        }
        let reference = prev_ref + step;
        if booked {
            self.own.add_j(-torque_n_m * step);
        }
        self.report();
        self.last_ref_rad = Some((reference, command_rad));
        self.drift_rad = command_rad - reference;
        SlaveCorrection {
            reference_rad: reference,
            drift_rad: self.drift_rad,
            step_rad: step,
            corrected: reference != command_rad || reference - prev_ref != command_rad - prev_cmd,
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
            force_floor_n: 1e-9,
            damping_cap_n_m_s_per_rad: 1e6,
            max_drift_um: 1e9,
            drift_return_um_s: 1e9,
            ..TdpaParams::default()
        };
        for active in [false, true] {
            let mut m = PassivityController::new(&p);
            let mut s = PassivityController::new(&p);
            s.set_scale(1.0, 1.0);
            // (θ_m, E_in_m) on the way to the slave; (τ2, E_in_s) on the way back.
            let mut down: VecDeque<(f64, f64)> = VecDeque::from(vec![(0.0, 0.0); d1]);
            let mut up: VecDeque<(f64, f64)> = VecDeque::from(vec![(0.0, 0.0); d2]);
            let mut theta_s = 0.0; // the slave reference's angle
            let (mut net_m, mut net_s) = (0.0, 0.0); // energy into the channel, with control
            let periods = 10;
            let n = (periods as f64 * 3.0 / dt) as usize;
            for i in 0..n {
                let t = i as f64 * dt;
                let theta = a * (w * t).sin();
                let theta_dot = a * w * (w * t).cos();
                // Master port.
                let (tau1, peer_s) = up.pop_front().unwrap();
                m.on_peer(0, peer_s);
                let alpha = m.master_step(tau1, theta_dot, dt, active);
                net_m += (tau1 + alpha * theta_dot) * theta_dot * dt;
                down.push_back((theta, m.energy().in_j));
                // Slave port: a spring on the reference.
                let (theta_d, peer_m) = down.pop_front().unwrap();
                s.on_peer(0, peer_m);
                let tau2 = k * theta_s;
                let c = s.slave_step(tau2, theta_d, dt, true, active);
                net_s += -tau2 * (c.reference_rad - theta_s);
                theta_s = c.reference_rad;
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
                assert_eq!((s.dissipated_j(), s.withheld_j()), (0.0, 0.0));
                // Both one-way flows fail without control at this delay.
                assert!(
                    m.observed_j() < 0.0 || s.observed_j() < 0.0,
                    "{} {}",
                    m.observed_j(),
                    s.observed_j()
                );
            } else {
                assert!(m.dissipated_j() + s.withheld_j() > 0.0);
                assert_eq!((m.unenforced_s(), s.unenforced_s()), (0.0, 0.0));
            }
        }
    }

    /// The master's damper stays off below the velocity floor and never exceeds its cap, and
    /// the time energy leaves unpaid then is counted; a late or lost message (a smaller
    /// energy) never raises what the observer believes.
    #[test]
    fn safeguards_floor_cap_and_monotone_energies() {
        let p = TdpaParams::default();
        let mut m = PassivityController::new(&p);
        let dt = 1e-3;
        // Energy leaves at the master with nothing received: a deficit.
        let slow = m.master_step(-1.0, p.velocity_floor_rad_s * 0.5, dt, true);
        assert_eq!(slow, 0.0, "below the floor");
        assert_eq!(m.unenforced_s(), dt);
        let fast = m.master_step(-1.0, 0.02, dt, true);
        assert_eq!(
            fast, p.damping_cap_n_m_s_per_rad,
            "a large deficit is capped"
        );
        assert_eq!(m.unenforced_s(), 2.0 * dt);
        m.on_peer(7, 5.0);
        m.on_peer(7, 3.0);
        assert_eq!(
            m.peer_in_j(),
            0.0,
            "counted from the session's first message"
        );
        m.on_peer(7, 8.0);
        m.on_peer(7, 6.0);
        assert_eq!(m.peer_in_j(), 3.0);
        // Enough energy received: no damping.
        assert_eq!(m.master_step(-1.0, 0.1, dt, true), 0.0);
        // Inactive: the observer books, the controller does nothing.
        let mut idle = PassivityController::new(&p);
        assert_eq!(idle.master_step(-1.0, 0.5, dt, false), 0.0);
        assert_eq!(idle.unenforced_s(), 0.0, "not policed: not counted");
        assert!(idle.observed_j() < 0.0);
        let c = idle.slave_step(1.0, 0.5, dt, true, false);
        assert_eq!((c.reference_rad, c.drift_rad), (0.5, 0.0));
    }

    /// The slave's reference is held back from a command pushing into a force with nothing
    /// received, never by more than the drift limit (past it: a debt, the time counted); a
    /// command moving away from the force is followed at once and takes the drift back; energy
    /// that arrives brings the drift back at the return rate; the energy the slave reports is
    /// its input less the debt, never decreasing.
    #[test]
    fn the_slave_reference_drifts_within_its_limit_and_returns() {
        let p = TdpaParams::default();
        let kp = 31.83;
        let mut s = PassivityController::new(&p);
        s.set_scale(kp, 10.0);
        let max = p.max_drift_um / kp;
        let dt = 1e-4;
        let tau = 0.1;
        // Pushing into the force (the command rises 0.2 rad/s) with nothing received.
        let mut cmd = 0.0;
        let mut reported = 0.0;
        for k in 0..4000 {
            cmd += 0.2 * dt;
            let c = s.slave_step(tau, cmd, dt, true, true);
            assert!(
                c.drift_rad >= 0.0 && c.drift_rad <= max * (1.0 + 1e-12),
                "{k}: {c:?}"
            );
            assert!(s.energy().in_j >= reported);
            reported = s.energy().in_j;
        }
        assert!(
            (s.drift_rad() - max).abs() < 1e-12,
            "{} vs {max}",
            s.drift_rad()
        );
        assert!(s.unenforced_s() > 0.0 && s.debt_j() > 0.0);
        // Energy arrives: at rest the reference returns at the return rate.
        s.on_peer(1, 0.0);
        s.on_peer(1, 10.0);
        let d0 = s.drift_rad();
        let rate = p.drift_return_um_s / kp;
        let c = s.slave_step(tau, cmd, dt, true, true);
        assert!((d0 - c.drift_rad - rate * dt).abs() < 1e-12, "{c:?}");
        let steps = (d0 / (rate * dt)).ceil() as usize;
        for _ in 0..steps {
            s.slave_step(tau, cmd, dt, true, true);
        }
        assert_eq!(s.drift_rad(), 0.0);
        // A new session with nothing received: held back again; the command moving away
        // from the force takes the drift back at once.
        s.on_peer(2, 0.0);
        for _ in 0..500 {
            cmd += 0.2 * dt;
            s.slave_step(tau, cmd, dt, true, true);
        }
        assert!(s.drift_rad() > 0.0);
        let held = cmd - s.drift_rad();
        cmd = held - 1e-3;
        let c = s.slave_step(tau, cmd, dt, true, true);
        assert_eq!((c.reference_rad, c.drift_rad), (cmd, 0.0));
        // Below the force floor nothing is booked or held back.
        let before = s.books();
        let c = s.slave_step(p.force_floor_n * 10.0 * 0.5, cmd + 1.0, dt, true, true);
        assert_eq!(c.drift_rad, 0.0);
        assert_eq!(s.books(), before);
    }
}
