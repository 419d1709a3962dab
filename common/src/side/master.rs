//! The master's side of a period: the impedance law with the reflected force faded in and out,
//! the stabilisers (adaptive b̄m, delay guard, the master port's passivity controller) and the
//! pair check.

use crate::controller::{
    MasterController, MasterImpedance, MasterInputs, MasterModel, MasterOutput,
};
use crate::driver::{MasterSensors, OperatorState};
use crate::engage::{ForceFade, SlaveMode};
use crate::pair::{PairCheck, SharedParams};
use crate::protocol::{MasterToSlave, SlaveToMaster, FLAG_ESTOP, FLAG_SLAVE_STREAM_LIVE};
use crate::recording::{MasterRecord, RowTiming};
use crate::stability::{
    AdaptiveDamping, DelayGuard, GuardChange, PassivityController, StabilizerKind, TdpaParams,
};

/// Everything the master side computes with.
#[derive(Debug, Clone, PartialEq)]
pub struct MasterSideParams {
    /// The controller's model of the device.
    pub model: MasterModel,
    pub impedance: MasterImpedance,
    pub kf: f64,
    pub velocity_filter_hz: f64,
    pub force_fade_s: f64,
    /// The `adaptive` stabiliser (its table designed at start-up); `None`: the fixed design.
    pub adaptive: Option<AdaptiveDamping>,
    /// The largest round trip the stabiliser is proven for (s): past it force feedback fades
    /// out (`stability::guard`); `None`: no limit.
    pub delay_limit_s: Option<f64>,
    /// Which stabiliser runs (`tdpa`: the master port's passivity controller is on).
    pub stabilizer: StabilizerKind,
    pub tdpa: TdpaParams,
    /// `engage.max_slave_force_n`: a slave force past it is not rendered.
    pub max_slave_force_n: f64,
    /// The motor's torque limit (`[master.device] torque_limit_n_m`): the command never
    /// exceeds it, whatever the law computes.
    pub torque_limit_n_m: f64,
    /// What the slave must share (`pair`): no force feedback while its digest differs.
    pub shared: SharedParams,
}

/// The master's per-period work: impedance law with the reflected force faded in and out with
/// the slave's engagement and stream freshness.
#[derive(Debug, Clone)]
pub struct MasterSide {
    controller: MasterController,
    fade: ForceFade,
    f_e_d_n: f64,
    x_s_d_um: f64,
    slave_mode: SlaveMode,
    has_slave: bool,
    /// Force feedback off past the largest round trip the gains pass for.
    guard: DelayGuard,
    last: MasterOutput,
    adaptive: Option<AdaptiveDamping>,
    /// Energy the desired damping `b̄m θ̇²` dissipated while engaged (J), the passivity
    /// controller's included.
    damper_energy_j: f64,
    stabilizer: StabilizerKind,
    /// The master port's passivity observer and controller (it acts under `tdpa`).
    tdpa: PassivityController,
    /// The damping the passivity controller added this period (N·m·s/rad).
    added_damping: f64,
    lever_m: f64,
    max_slave_force_n: f64,
    /// The newest slave message's force was plausible (within `max_slave_force_n`).
    slave_force_plausible: bool,
    implausible_force_messages: u64,
    torque_limit_n_m: f64,
    torque_limited_periods: u64,
    /// The slave's shared parameters against this side's.
    pair: PairCheck,
}

/// What one master period decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MasterTick {
    pub out: MasterOutput,
    pub feedback: f64,
    /// The slave reports engaged in its newest message and its stream is fresh.
    pub engaged: bool,
    pub f_e_d_n: f64,
    pub x_s_d_um: f64,
    pub slave_mode: SlaveMode,
    /// `b̄m` rendered this period (N·m·s/rad).
    pub damping: f64,
    /// Energy the desired damping dissipated so far (J).
    pub damper_energy_j: f64,
}

impl MasterTick {
    /// The recording's row for this period; `op` is the (simulated) operator's state.
    pub fn record(
        &self,
        t_s: f64,
        s: &MasterSensors,
        op: &OperatorState,
        timing: RowTiming,
    ) -> MasterRecord {
        MasterRecord {
            t_s,
            feedback: self.feedback,
            f_h_n: s.f_h_n,
            reflected_n: self.out.reflected_force_n,
            f_e_d_n: self.f_e_d_n,
            x_s_d_um: self.x_s_d_um,
            slave_mode: self.slave_mode.code(),
            theta_rad: s.theta_rad,
            x_master_um: op.master_um,
            x_intended_um: op.intended_um,
            task_s: op.task_s,
            u_n_m: self.out.u_n_m,
            rtt_s: timing.rtt_s,
            peer_age_s: timing.peer_age_s,
            misses: timing.misses,
            bm_n_m_s_per_rad: self.damping,
            damper_energy_j: self.damper_energy_j,
        }
    }
}

impl MasterSide {
    pub fn new(p: &MasterSideParams) -> MasterSide {
        MasterSide {
            controller: MasterController::new(
                p.model,
                p.impedance.clone(),
                p.kf,
                p.velocity_filter_hz,
            ),
            fade: ForceFade::new(p.force_fade_s),
            f_e_d_n: 0.0,
            x_s_d_um: 0.0,
            slave_mode: SlaveMode::Waiting,
            has_slave: false,
            guard: DelayGuard::new(p.delay_limit_s),
            last: MasterOutput::default(),
            adaptive: p.adaptive.clone(),
            damper_energy_j: 0.0,
            stabilizer: p.stabilizer,
            tdpa: PassivityController::new(&p.tdpa),
            added_damping: 0.0,
            lever_m: p.model.lever_arm_m,
            max_slave_force_n: p.max_slave_force_n,
            slave_force_plausible: true,
            implausible_force_messages: 0,
            torque_limit_n_m: p.torque_limit_n_m,
            torque_limited_periods: 0,
            pair: PairCheck::new(p.shared),
        }
    }

    /// Slave messages whose force was past `engage.max_slave_force_n` (not rendered).
    pub fn implausible_force_messages(&self) -> u64 {
        self.implausible_force_messages
    }

    /// Periods whose torque command the motor's limit cut (or a non-finite one set to 0).
    pub fn torque_limited_periods(&self) -> u64 {
        self.torque_limited_periods
    }

    /// The round trip just measured (s; NaN before the first echo): the delay guard judges it
    /// and the `adaptive` stabiliser re-designs `b̄m` from it. Returns the guard's change, if
    /// any, for the node to log.
    #[inline]
    pub fn observe_rtt(&mut self, rtt_s: f64, dt_s: f64) -> Option<GuardChange> {
        if let Some(a) = &mut self.adaptive {
            let b = a.step(rtt_s, dt_s);
            self.controller.set_damping(b);
        }
        self.guard.observe(rtt_s, dt_s)
    }

    /// The delay guard (its limit, the time spent over it and how often).
    pub fn guard(&self) -> &DelayGuard {
        &self.guard
    }

    /// The `adaptive` stabiliser, if it runs.
    pub fn adaptive(&self) -> Option<&AdaptiveDamping> {
        self.adaptive.as_ref()
    }

    /// The desired damping rendered now, the passivity controller's included (N·m·s/rad).
    pub fn damping(&self) -> f64 {
        self.controller.damping() + self.added_damping
    }

    pub fn stabilizer(&self) -> StabilizerKind {
        self.stabilizer
    }

    /// The master port's passivity controller (its energies and dissipation).
    pub fn passivity(&self) -> &PassivityController {
        &self.tdpa
    }

    /// Time the master port let energy leave unpaid (its damper capped, or the handle below
    /// the velocity floor): passivity not enforced there (s).
    pub fn passivity_unenforced_s(&self) -> f64 {
        self.tdpa.unenforced_s()
    }

    /// Energy dissipated by the desired damping so far, while engaged (J).
    pub fn damper_energy_j(&self) -> f64 {
        self.damper_energy_j
    }

    /// A new (accepted) slave message: `F_e^d` and the slave's state.
    pub fn on_slave(&mut self, m: &SlaveToMaster) {
        self.slave_mode = SlaveMode::from_code(m.mode).unwrap_or(SlaveMode::Safe);
        // A force no micro-stage measures is not rendered: feedback fades out (the last
        // plausible force ramped down) until a plausible one comes.
        self.slave_force_plausible = m.f_e_n.abs() <= self.max_slave_force_n;
        if !self.slave_force_plausible {
            self.implausible_force_messages += 1;
        }
        // Only a force measured while the slave followed the master is reflected: once it
        // holds on its own (safe, aligning), the fade-out ramps the last such force down
        // instead of rendering what the hold's transient measures.
        if self.slave_mode == SlaveMode::Engaged && self.slave_force_plausible {
            self.f_e_d_n = m.f_e_n;
        }
        self.x_s_d_um = m.x_s_um;
        self.has_slave = true;
        self.tdpa.on_peer(m.session, m.energy_in_j);
        self.pair
            .on_peer(m.session, m.params_digest, m.param_index, m.param_value);
    }

    #[inline]
    pub fn step(&mut self, dt_s: f64, s: &MasterSensors, slave_stream_live: bool) -> MasterTick {
        let engaged = slave_stream_live
            && self.has_slave
            && self.slave_mode == SlaveMode::Engaged
            && self.pair.agrees();
        let on = engaged && self.slave_force_plausible && self.guard.allows_feedback();
        let feedback = self.fade.step(dt_s, on);
        let mut out = self.controller.step(
            &MasterInputs {
                theta_rad: s.theta_rad,
                f_h_n: s.f_h_n,
                f_e_d_n: self.f_e_d_n,
                feedback,
            },
            dt_s,
        );
        // The master port of the channel: its torque on the handle against the handle's motion.
        let w = out.theta_dot_rad_s;
        // Policed while any force is reflected: engaged, and through the fade-out after it.
        self.added_damping = self.tdpa.master_step(
            self.lever_m * out.reflected_force_n,
            w,
            dt_s,
            (engaged || feedback > 0.0) && self.stabilizer == StabilizerKind::Tdpa,
        );
        if self.added_damping > 0.0 {
            let extra = self.controller.damping_torque(self.added_damping, w);
            out.u_n_m += extra;
            out.damping_term += extra;
        }
        // The motor's limit, whatever the law computed (a NaN is no command: none).
        let limited = if out.u_n_m.is_finite() {
            out.u_n_m
                .clamp(-self.torque_limit_n_m, self.torque_limit_n_m)
        } else {
            0.0
        };
        if limited != out.u_n_m {
            self.torque_limited_periods += 1;
            out.u_n_m = limited;
        }
        self.last = out;
        if engaged {
            self.damper_energy_j += self.damping() * w * w * dt_s;
        }
        MasterTick {
            out,
            feedback,
            damping: self.damping(),
            damper_energy_j: self.damper_energy_j,
            engaged,
            f_e_d_n: self.f_e_d_n,
            x_s_d_um: self.x_s_d_um,
            slave_mode: self.slave_mode,
        }
    }

    /// The device's readings are back after a loss: restart the velocity estimate.
    pub fn resume_after_hardware_loss(&mut self, s: &MasterSensors) {
        self.controller.reset_estimators(s.theta_rad);
    }

    /// Fills the outgoing master → slave message (the stamp is the link's business).
    pub fn fill(&self, s: &MasterSensors, slave_stream_live: bool, msg: &mut MasterToSlave) {
        msg.theta_rad = s.theta_rad;
        msg.theta_dot_rad_s = self.last.theta_dot_rad_s;
        msg.f_h_n = s.f_h_n;
        // Echo the force the master rendered (after the fade), which is what the desired
        // master dynamics the slave rebuilds (eq 46) were driven by.
        msg.f_e_d_echo_n = self.fade.gain() * self.f_e_d_n;
        msg.flags = if slave_stream_live {
            FLAG_SLAVE_STREAM_LIVE
        } else {
            0
        } | if s.estop_pressed { FLAG_ESTOP } else { 0 };
        msg.damping_n_m_s_per_rad = self.damping();
        let e = self.tdpa.energy();
        msg.energy_in_j = e.in_j;
        msg.energy_out_j = e.out_j;
        msg.stabilizer = self.stabilizer.code();
        (msg.params_digest, msg.param_index, msg.param_value) = self.pair.outgoing(msg.stamp.seq);
    }

    /// The slave's shared parameters against this side's (`agrees`, the one report of a
    /// mismatch for the node's log).
    pub fn pair(&self) -> &PairCheck {
        &self.pair
    }

    pub fn pair_mut(&mut self) -> &mut PairCheck {
        &mut self.pair
    }
}
