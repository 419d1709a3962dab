//! One side of the teleoperator per struct — everything a master or slave does each control
//! period, between the hardware (sensors in, command out) and the link (messages in and out).
//! The simulator and the real-time nodes drive exactly these, so they compute the same thing.

use crate::controller::{
    master_acceleration_rad_s2, Compensator, MasterController, MasterImpedance, MasterInputs,
    MasterModel, MasterOutput, ReferenceHold, SlaveControlParams, SlaveController, SlaveImpedance,
    SlaveInputs, SlaveNominal, SlaveOutput, SlaveReference,
};
use crate::driver::{MasterSensors, OperatorState, SlaveSensors};
use crate::engage::{EngageParams, ForceFade, OscillationWatch, SlaveEngage, SlaveMode};
use crate::pair::{PairCheck, SharedParams};
use crate::protocol::{MasterToSlave, SlaveToMaster, FLAG_ESTOP, FLAG_SLAVE_STREAM_LIVE};
use crate::recording::{MasterRecord, RowTiming, SlaveRecord};
use crate::stability::{
    AdaptiveDamping, DelayGuard, GuardChange, PassivityController, StabilizerKind, TdpaParams,
};

/// Everything the slave side computes with: its law, the engage state machine, the scaling,
/// and the master's desired impedance (the slave rebuilds `θ̈_m^d` from it, eq 46, with the
/// `b̄m` each master message carries).
#[derive(Debug, Clone, PartialEq)]
pub struct SlaveSideParams {
    pub nominal: SlaveNominal,
    pub impedance: SlaveImpedance,
    pub control: SlaveControlParams,
    pub engage: EngageParams,
    pub kp_um_per_rad: f64,
    pub slave_offset_um: f64,
    pub kf: f64,
    pub master_impedance: MasterImpedance,
    pub master_lever_arm_m: f64,
    /// The slave port's passivity controller (on while the master says it runs `tdpa`).
    pub tdpa: TdpaParams,
    /// What the master must share (`pair`): no engagement while its digest differs.
    pub shared: SharedParams,
}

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

/// The slave's per-period work: reference from the newest master message (first-order hold),
/// engage state machine, SMBIC law, and the running total variation of the voltage.
#[derive(Debug, Clone)]
pub struct SlaveSide {
    kp_um: f64,
    offset_um: f64,
    lever_m: f64,
    kf: f64,
    master_imp: MasterImpedance,
    safe_slew_v_per_s: f64,
    controller: SlaveController,
    engage: SlaveEngage,
    hold: ReferenceHold,
    has_master: bool,
    prev_setpoint_um: f64,
    voltage_tv_v: f64,
    prev_voltage_v: f64,
    last_out: SlaveOutput,
    last_mode: SlaveMode,
    /// The slave port's passivity observer and controller.
    tdpa: PassivityController,
    /// The master's newest message says it runs `tdpa`.
    tdpa_active: bool,
    /// `engage.max_reference_speed_um_s` and `…_accel_um_s2`, in m/s and m/s².
    max_reference_speed_m_s: f64,
    max_reference_accel_m_s2: f64,
    /// Periods whose master reference was past those bounds (not followed).
    implausible_periods: u64,
    /// The stage's own loop oscillating: latched down as an E-stop, counted.
    watch: OscillationWatch,
    oscillation_trips: u64,
    /// The master's shared parameters against this side's.
    pair: PairCheck,
}

/// What one slave period decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveTick {
    pub mode: SlaveMode,
    pub reference: SlaveReference,
    /// The master's command this period, before any stabiliser moved it (µm); NaN before the
    /// first master message.
    pub command_um: f64,
    pub out: SlaveOutput,
    /// The mode changed on this period.
    pub changed: bool,
}

impl SlaveTick {
    /// The recording's row for this period: `applied_v` is what the hardware really applied,
    /// `voltage_tv_v` the running total variation, `t_s` the node's (or simulator's) time.
    pub fn record(
        &self,
        t_s: f64,
        s: &SlaveSensors,
        applied_v: f64,
        voltage_tv_v: f64,
        timing: RowTiming,
    ) -> SlaveRecord {
        SlaveRecord {
            t_s,
            mode: self.mode.code(),
            x_ref_um: self.reference.x_m * 1e6,
            x_s_um: s.x_um,
            f_e_n: s.f_e_n,
            voltage_v: applied_v,
            command_v: self.out.voltage_v,
            voltage_tv_v,
            s_m_s: self.out.s_m_s,
            p_est_n: self.out.p_est_n,
            rtt_s: timing.rtt_s,
            peer_age_s: timing.peer_age_s,
            misses: timing.misses,
            x_cmd_um: self.command_um,
        }
    }
}

impl SlaveSide {
    /// `compensator` holds the slave's hysteresis model; `x0_um` is where the stage rests.
    pub fn new(
        p: &SlaveSideParams,
        compensator: Compensator,
        x0_um: f64,
        exchange_period_s: f64,
    ) -> SlaveSide {
        let v0 = compensator.last_voltage();
        SlaveSide {
            kp_um: p.kp_um_per_rad,
            offset_um: p.slave_offset_um,
            lever_m: p.master_lever_arm_m,
            kf: p.kf,
            master_imp: p.master_impedance.clone(),
            safe_slew_v_per_s: p.control.safe_slew_v_per_s,
            controller: SlaveController::new(
                p.nominal.clone(),
                p.impedance.clone(),
                &p.control,
                compensator,
            ),
            engage: SlaveEngage::new(p.engage.clone(), x0_um),
            hold: ReferenceHold::new(2.0 * exchange_period_s),
            has_master: false,
            prev_setpoint_um: x0_um,
            voltage_tv_v: 0.0,
            prev_voltage_v: v0,
            last_out: SlaveOutput::default(),
            last_mode: SlaveMode::Waiting,
            tdpa: {
                let mut c = PassivityController::new(&p.tdpa);
                c.set_scale(p.kp_um_per_rad, p.master_lever_arm_m * p.kf);
                c
            },
            tdpa_active: false,
            max_reference_speed_m_s: p.engage.max_reference_speed_um_s * 1e-6,
            max_reference_accel_m_s2: p.engage.max_reference_accel_um_s2 * 1e-6,
            implausible_periods: 0,
            watch: OscillationWatch::new(&p.engage),
            oscillation_trips: 0,
            pair: PairCheck::new(p.shared),
        }
    }

    /// A new (accepted) master message: `θ_m^d, θ̇_m^d, F_h^d` and the echoed `F_e^dd` define the
    /// reference, with `θ̈_m^d` from the desired master dynamics as (46) does, with the damping
    /// the master rendered (its stabiliser's choice, carried in the message).
    pub fn on_master(&mut self, m: &MasterToSlave) {
        self.master_imp.damping_n_m_s_per_rad = m.damping_n_m_s_per_rad;
        self.tdpa_active = m.stabilizer == StabilizerKind::Tdpa.code();
        self.tdpa.on_peer(m.session, m.energy_in_j);
        self.pair
            .on_peer(m.session, m.params_digest, m.param_index, m.param_value);
        let a = master_acceleration_rad_s2(
            &self.master_imp,
            self.lever_m,
            self.kf,
            m.theta_rad,
            m.theta_dot_rad_s,
            m.f_h_n,
            m.f_e_d_echo_n,
        );
        let kp = self.kp_um * 1e-6;
        self.hold.set(SlaveReference {
            x_m: (self.kp_um * m.theta_rad + self.offset_um) * 1e-6,
            v_m_s: kp * m.theta_dot_rad_s,
            a_m_s2: kp * a,
        });
        self.has_master = true;
        if m.flags & FLAG_ESTOP != 0 {
            self.estop();
        }
    }

    /// Latches the emergency stop: from the next step on, the voltage ramps down at the safe
    /// slew limit, whatever the streams do, until [`SlaveSide::release_estop`].
    pub fn estop(&mut self) {
        self.engage.latch_estop();
    }

    /// The node is stopping: from the next step on, the voltage ramps down at the safe slew
    /// limit as for an E-stop, for good ([`SlaveSide::ramped_down`] says when it is down).
    pub fn begin_stop(&mut self) {
        self.engage.begin_stop();
    }

    /// The voltage is at the bottom of its range (where an E-stop or a stop ramps it to).
    pub fn ramped_down(&self) -> bool {
        self.controller.last_voltage() <= self.controller.voltage_min()
    }

    /// Releases a latched E-stop: safe, holding the stage at `x_um`, then aligning again.
    pub fn release_estop(&mut self, x_um: f64) {
        self.engage.release_estop(x_um);
        self.prev_setpoint_um = x_um;
    }

    /// Periods whose master reference was faster, or accelerated faster, than the engage
    /// bounds allow, and was therefore not followed.
    pub fn implausible_reference_periods(&self) -> u64 {
        self.implausible_periods
    }

    /// Times the stage's own loop oscillated (`engage.oscillation_*`) and the slave latched down.
    pub fn oscillation_trips(&self) -> u64 {
        self.oscillation_trips
    }

    /// Whether any master message has arrived.
    pub fn has_master(&self) -> bool {
        self.has_master
    }

    /// One period: `streams_live` is true while both directions are fresh.
    #[inline]
    pub fn step(&mut self, dt_s: f64, s: &SlaveSensors, streams_live: bool) -> SlaveTick {
        let master_ref = self.hold.advance(dt_s);
        // A reference no hand gives (one message with an absurd velocity, force or damping)
        // is no target: engaged, the slave goes safe, as for a target out of range.
        let plausible = master_ref.v_m_s.abs() <= self.max_reference_speed_m_s
            && master_ref.a_m_s2.abs() <= self.max_reference_accel_m_s2;
        if self.has_master && !plausible {
            self.implausible_periods += 1;
        }
        // A master whose shared parameters differ gives no target: its command means
        // something else here.
        let target =
            (self.has_master && plausible && self.pair.agrees()).then_some(master_ref.x_m * 1e6);
        let command_um = if self.has_master {
            master_ref.x_m * 1e6
        } else {
            f64::NAN
        };
        let d = self.engage.step(dt_s, streams_live, target, s.x_um);
        let changed = d.mode != self.last_mode;
        if d.mode.ramps_down() {
            let out = self.controller.ramp_down(self.safe_slew_v_per_s, dt_s);
            self.prev_setpoint_um = d.setpoint_um;
            self.last_out = out;
            self.last_mode = d.mode;
            return SlaveTick {
                mode: d.mode,
                reference: SlaveReference {
                    x_m: d.setpoint_um * 1e-6,
                    ..SlaveReference::default()
                },
                command_um,
                out,
                changed,
            };
        }
        if self.last_mode == SlaveMode::EStop {
            // The estimators were not fed while the voltage ramped: restart them here.
            self.controller.reset_estimators(s.x_um * 1e-6);
        }
        let engaged = d.mode == SlaveMode::Engaged;
        // The slave port of the channel: while engaged, the reference's increment flows out
        // here against the environment's torque at the master's scale (what the slave
        // follows, the hold's jumps included, not the velocity the master sent).
        let kp_m = self.kp_um * 1e-6;
        let torque_n_m = self.lever_m * self.kf * s.f_e_n;
        let c = self.tdpa.slave_step(
            torque_n_m,
            master_ref.x_m / kp_m,
            dt_s,
            engaged,
            self.tdpa_active,
        );
        let reference = if engaged {
            SlaveReference {
                x_m: if c.drift_rad == 0.0 {
                    master_ref.x_m
                } else {
                    master_ref.x_m - kp_m * c.drift_rad
                },
                // The command's own rate while the reference is on it; what the reference
                // really did while the controller moves it.
                v_m_s: if c.corrected {
                    kp_m * c.step_rad / dt_s
                } else {
                    master_ref.v_m_s
                },
                a_m_s2: master_ref.a_m_s2,
            }
        } else {
            // The setpoint's rate, except where the mode changed: leaving `Engaged` the
            // setpoint jumps from the master's position to the stage's, which is a new hold,
            // not a velocity (one period of it is a spike of tens of mm/s into the law).
            let v_m_s = if d.changed {
                0.0
            } else {
                (d.setpoint_um - self.prev_setpoint_um) * 1e-6 / dt_s
            };
            SlaveReference {
                x_m: d.setpoint_um * 1e-6,
                v_m_s,
                a_m_s2: 0.0,
            }
        };
        self.prev_setpoint_um = d.setpoint_um;
        if d.changed || changed {
            self.watch.reset();
        }
        if self.watch.step(dt_s, s.x_um - reference.x_m * 1e6) {
            // The loop limit-cycles on its own (a stage stiffer or of more gain than its model,
            // a starved host): no reference makes that safe, so the voltage ramps down.
            self.oscillation_trips += 1;
            self.engage.latch_estop();
            self.watch.reset();
        }
        if d.changed || changed {
            self.controller.align_surface(s.x_um * 1e-6, &reference);
            self.controller
                .set_slew_limit((d.mode == SlaveMode::Safe).then_some(self.safe_slew_v_per_s));
        }
        let out = self.controller.step(
            &SlaveInputs {
                x_m: s.x_um * 1e-6,
                f_e_n: s.f_e_n,
                reference,
            },
            dt_s,
        );
        self.last_out = out;
        self.last_mode = d.mode;
        SlaveTick {
            mode: d.mode,
            reference,
            command_um,
            out,
            changed,
        }
    }

    /// The rig stopped answering: no reading to control with, so the last voltage is held
    /// (constant, hence within range and slew-limited) and the mode is Safe, holding the last
    /// position read. The tick's output carries only the held voltage.
    pub fn hold_for_hardware_loss(&mut self, last_x_um: f64) -> SlaveTick {
        let changed = !matches!(
            self.last_mode,
            SlaveMode::Safe | SlaveMode::EStop | SlaveMode::Stopping
        );
        if changed {
            self.engage.force_safe(last_x_um);
            self.prev_setpoint_um = last_x_um;
            self.controller.set_slew_limit(Some(self.safe_slew_v_per_s));
            self.last_mode = SlaveMode::Safe;
        }
        SlaveTick {
            mode: self.last_mode,
            reference: SlaveReference {
                x_m: last_x_um * 1e-6,
                ..SlaveReference::default()
            },
            command_um: if self.has_master {
                self.hold.peek_um()
            } else {
                f64::NAN
            },
            out: SlaveOutput {
                voltage_v: self.controller.last_voltage(),
                ..SlaveOutput::default()
            },
            changed,
        }
    }

    /// Readings are back: restart the estimators at the new reading; the next step re-aligns.
    pub fn resume_after_hardware_loss(&mut self, s: &SlaveSensors) {
        self.controller.reset_estimators(s.x_um * 1e-6);
    }

    /// Records the voltage the hardware really applied (the running total variation counts it).
    pub fn applied(&mut self, v: f64) {
        self.voltage_tv_v += (v - self.prev_voltage_v).abs();
        self.prev_voltage_v = v;
    }

    pub fn voltage_tv_v(&self) -> f64 {
        self.voltage_tv_v
    }

    pub fn mode(&self) -> SlaveMode {
        self.last_mode
    }

    /// Fills the outgoing slave → master message (the stamp is the link's business).
    pub fn fill(&self, s: &SlaveSensors, msg: &mut SlaveToMaster) {
        msg.x_s_um = s.x_um;
        msg.xdot_s_um_s = self.last_out.xdot_m_s * 1e6;
        msg.f_e_n = s.f_e_n;
        msg.mode = self.last_mode.code();
        let e = self.tdpa.energy();
        msg.energy_in_j = e.in_j;
        msg.energy_out_j = e.out_j;
        fill_params(&self.pair, msg.stamp.seq, |d, i, v| {
            (msg.params_digest, msg.param_index, msg.param_value) = (d, i, v)
        });
    }

    /// The master's shared parameters against this side's (`agrees`, the one report of a
    /// mismatch for the node's log).
    pub fn pair(&self) -> &PairCheck {
        &self.pair
    }

    pub fn pair_mut(&mut self) -> &mut PairCheck {
        &mut self.pair
    }

    /// The slave port's passivity controller (its energies, drift and dissipation).
    pub fn passivity(&self) -> &PassivityController {
        &self.tdpa
    }

    /// Time the slave port let energy leave unpaid (its drift limit reached): passivity not
    /// enforced there (s).
    pub fn passivity_unenforced_s(&self) -> f64 {
        self.tdpa.unenforced_s()
    }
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
        fill_params(&self.pair, msg.stamp.seq, |d, i, v| {
            (msg.params_digest, msg.param_index, msg.param_value) = (d, i, v)
        });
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

/// Both sides' messages end with the sender's parameter digest and one value in rotation.
#[inline]
fn fill_params(pair: &PairCheck, seq: u64, set: impl FnOnce(u64, u8, f64)) {
    let (i, v) = pair.own().slot(seq);
    set(pair.own_digest(), i, v);
}
