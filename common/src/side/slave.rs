//! The slave's side of a period: the reference from the newest master message, the engage
//! state machine, the SMBIC law, the slave port's passivity controller and the pair check.

use crate::controller::{
    master_acceleration_rad_s2, Compensator, MasterImpedance, ReferenceHold, SlaveControlParams,
    SlaveController, SlaveImpedance, SlaveInputs, SlaveNominal, SlaveOutput, SlaveReference,
};
use crate::driver::SlaveSensors;
use crate::engage::{EngageParams, OscillationWatch, SlaveEngage, SlaveMode};
use crate::pair::{PairCheck, SharedParams};
use crate::protocol::{MasterToSlave, SlaveToMaster, FLAG_ESTOP};
use crate::recording::{RowTiming, SlaveRecord};
use crate::stability::{PassivityController, StabilizerKind, TdpaParams};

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
        (msg.params_digest, msg.param_index, msg.param_value) = self.pair.outgoing(msg.stamp.seq);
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
