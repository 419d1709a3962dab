//! Hardware drivers behind one interface per role, in the shape of ros2_control: each control
//! period is `read → update → write`, the controller never sees a driver's internals. The
//! [`sim`] drivers advance the simulated plants in lockstep with the controller; a real rig's
//! driver (the `udp` drivers of `teleop-link`) implements the same traits elsewhere.

pub mod sim;

use serde::{Deserialize, Serialize};

pub use sim::{SimMaster, SimMasterParams, SimSlave, SimSlaveParams};

/// What the master controller needs from its hardware each period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MasterSensors {
    /// Encoder angle (rad).
    pub theta_rad: f64,
    /// Handle load cell (N).
    pub f_h_n: f64,
    /// The device's E-stop button is pressed (a rig reports it; the simulated device has none).
    pub estop_pressed: bool,
}

/// What the slave controller needs from its hardware each period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlaveSensors {
    /// Strain-gauge position (µm).
    pub x_um: f64,
    /// Environment load cell (N).
    pub f_e_n: f64,
}

/// Why a driver could not deliver a reading or take a command.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriverError {
    /// No (valid) reading this period; the node may reuse the last good one for a while. The
    /// reason is static: a miss happens in the loop, which does not allocate.
    #[error("no reading from the hardware this period ({0})")]
    Missed(&'static str),
    /// The hardware is gone.
    #[error("hardware failure: {0}")]
    Failed(String),
}

/// How a driver's hardware keeps time, which decides what a node's loop does after a late
/// wake-up (see `teleop-link`'s loop timer).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum DriverTiming {
    /// The plant advances only when the loop reads it: every tick must run, late ones too.
    Lockstep,
    /// The hardware runs on its own clock: a late tick covers the periods it missed.
    OwnClock,
}

/// What every driver does, whatever its role: read the sensors at the end of a period, say
/// who it is and how it keeps time, and report its own counters.
pub trait Hardware: Send {
    type Sensors: Copy + Send;
    /// Advances to the end of the period and returns the sensors there.
    fn read(&mut self, period_s: f64) -> Result<Self::Sensors, DriverError>;
    fn name(&self) -> &'static str;
    fn timing(&self) -> DriverTiming;
    /// Driver-specific counters for the node's summary.
    fn stats(&self) -> Option<serde_json::Value> {
        None
    }
}

/// The master's hardware: the haptic device (and, simulated, the operator's hand).
pub trait MasterDriver: Hardware<Sensors = MasterSensors> {
    /// Applies the motor torque (N·m) for the next period.
    fn write(&mut self, u_n_m: f64) -> Result<(), DriverError>;
    /// Tells the hardware side that teleoperation is engaged (the simulated operator starts its
    /// task then; a real device ignores it).
    fn set_engaged(&mut self, _engaged: bool) {}
    /// The simulated operator's intended position and the task time, for the recording.
    fn operator(&self) -> Option<OperatorState> {
        None
    }
}

/// The slave's hardware: the stage on its amplifier, and the load cell.
pub trait SlaveDriver: Hardware<Sensors = SlaveSensors> {
    /// Applies the drive voltage (V) for the next period; returns the voltage really applied
    /// (after the amplifier's clamp).
    fn write(&mut self, voltage_v: f64) -> Result<f64, DriverError>;
}

/// The simulated operator's state, in slave micrometres.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OperatorState {
    pub intended_um: f64,
    pub master_um: f64,
    /// Time since the operator started the task (s), 0 before.
    pub task_s: f64,
    pub started: bool,
}

/// Which hardware driver a node uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DriverKind {
    /// The built-in simulated plant, in lockstep with the node's loop.
    Sim,
    /// An external rig or plant process over UDP (PROTOCOL.md, "Hardware-in-the-loop").
    Udp,
}

/// A node's hardware driver and, for `udp`, how it reaches the rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DriverParams {
    pub kind: DriverKind,
    /// The rig's address (`udp`).
    pub peer: String,
    /// Local address the driver binds (`udp`).
    pub bind: String,
    /// How long, inside each control period, the node waits for the rig's answer (µs).
    pub reply_budget_us: u64,
    /// For how many periods without an answer the last good reading is reused before the node
    /// goes to its safe state.
    pub max_missed_periods: u32,
    /// A reply with a position past ± this is not acted on (µm): the slave's stage position,
    /// the master's handle (its angle times `kp`) and the simulated operator's intended one.
    pub max_position_um: f64,
    /// A reply with a force past ± this is not acted on (N): the slave's load cell, the
    /// master's handle force.
    pub max_force_n: f64,
}

impl Default for DriverParams {
    fn default() -> Self {
        DriverParams {
            kind: DriverKind::Sim,
            peer: "127.0.0.1:9100".into(),
            bind: "0.0.0.0:0".into(),
            reply_budget_us: 60,
            max_missed_periods: 100,
            max_position_um: 10_000.0,
            max_force_n: 1_000.0,
        }
    }
}

impl DriverParams {
    /// `period_s`: the node's control period, which the reply budget must fit in.
    pub fn validate(&self, period_s: f64) -> Result<(), String> {
        for (k, v) in [("peer", &self.peer), ("bind", &self.bind)] {
            if v.parse::<std::net::SocketAddr>().is_err() {
                return Err(format!("{k} = {v:?}: expected IP:PORT"));
            }
        }
        if self.reply_budget_us == 0 || self.reply_budget_us as f64 * 1e-6 >= period_s {
            return Err(format!(
                "reply_budget_us = {}: must be positive and shorter than the control period ({:.0} us)",
                self.reply_budget_us,
                period_s * 1e6
            ));
        }
        if self.max_missed_periods == 0 {
            return Err("max_missed_periods must be at least 1".into());
        }
        for (k, v) in [
            ("max_position_um", self.max_position_um),
            ("max_force_n", self.max_force_n),
        ] {
            if !(v.is_normal() && v > 0.0) {
                return Err(format!("{k} = {v:e}: must be a positive number"));
            }
        }
        Ok(())
    }
}
