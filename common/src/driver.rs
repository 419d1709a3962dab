//! Hardware drivers behind one interface per role, in the shape of ros2_control: each control
//! period is `read → update → write`, the controller never sees a driver's internals. The `sim`
//! drivers here advance the simulated plants in lockstep with the controller (a `read` first
//! integrates the plant over the elapsed period under the last command); a real rig's driver
//! implements the same traits elsewhere.

use crate::config::Config;
use crate::plant::{Cantilever, MasterDevice, Operator, PiezoStage, Scenario};

/// What the master controller needs from its hardware each period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MasterSensors {
    /// Encoder angle (rad).
    pub theta_rad: f64,
    /// Handle load cell (N).
    pub f_h_n: f64,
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
    /// No (valid) reading this period; the node may reuse the last good one for a while.
    #[error("no reading from the hardware this period ({0})")]
    Missed(String),
    /// The hardware is gone.
    #[error("hardware failure: {0}")]
    Failed(String),
}

pub trait MasterDriver: Send {
    /// Advances to the end of the period and returns the sensors there.
    fn read(&mut self, period_s: f64) -> Result<MasterSensors, DriverError>;
    /// Applies the motor torque (N·m) for the next period.
    fn write(&mut self, u_n_m: f64) -> Result<(), DriverError>;
    /// Tells the hardware side that teleoperation is engaged (the simulated operator starts its
    /// task then; a real device ignores it).
    fn set_engaged(&mut self, _engaged: bool) {}
    /// The simulated operator's intended position and the task time, for the recording.
    fn operator(&self) -> Option<OperatorState> {
        None
    }
    fn name(&self) -> &'static str;
    /// Driver-specific counters for the node's summary.
    fn stats(&self) -> Option<serde_json::Value> {
        None
    }
}

pub trait SlaveDriver: Send {
    fn read(&mut self, period_s: f64) -> Result<SlaveSensors, DriverError>;
    /// Applies the drive voltage (V) for the next period; returns the voltage really applied
    /// (after the amplifier's clamp).
    fn write(&mut self, voltage_v: f64) -> Result<f64, DriverError>;
    fn name(&self) -> &'static str;
    /// Driver-specific counters for the node's summary.
    fn stats(&self) -> Option<serde_json::Value> {
        None
    }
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

/// The simulated master hardware: the DC-motor device and the operator's hand holding it.
#[derive(Debug, Clone)]
pub struct SimMaster {
    device: MasterDevice,
    operator: Operator,
    lever_m: f64,
    kp_um: f64,
    offset_um: f64,
    start_delay_s: f64,
    /// Integration sub-step of the device (s): fixed, whatever the period asked for.
    substep_s: f64,
    engaged_at: Option<f64>,
    t_s: f64,
    intended: (f64, f64),
}

impl SimMaster {
    pub fn new(cfg: &Config, scenario: Scenario, seed: u64) -> SimMaster {
        let operator = Operator::new(
            cfg.operator.clone(),
            scenario,
            cfg.environment.contact_position_um,
        );
        let kp_um = cfg.teleop.kp_um_per_rad;
        let offset_um = cfg.teleop.slave_offset_um;
        let home = operator.intended_um(0.0).0;
        let theta0 = (home - offset_um) / kp_um;
        SimMaster {
            device: MasterDevice::new(cfg.master.device.clone(), theta0, seed),
            operator,
            lever_m: cfg.master.device.lever_arm_m,
            kp_um,
            offset_um,
            start_delay_s: cfg.operator.start_delay_s,
            substep_s: 1e-4,
            engaged_at: None,
            t_s: 0.0,
            intended: (theta0, 0.0),
        }
    }

    /// Time since the operator started the task (negative before).
    pub fn task_s(&self) -> f64 {
        match self.engaged_at {
            Some(t0) => self.t_s - t0 - self.start_delay_s,
            None => f64::NEG_INFINITY,
        }
    }

    fn intended_rad(&self) -> (f64, f64) {
        let task = self.task_s();
        let (x, v) = self.operator.intended_um(task.max(0.0));
        let v = if task > 0.0 { v } else { 0.0 };
        ((x - self.offset_um) / self.kp_um, v / self.kp_um)
    }
}

impl MasterDriver for SimMaster {
    fn read(&mut self, period_s: f64) -> Result<MasterSensors, DriverError> {
        let intended = self.intended;
        let (op, lever) = (&self.operator, self.lever_m);
        let substeps = (period_s / self.substep_s).ceil().max(1.0) as usize;
        self.device.advance(period_s, substeps, |th, om| {
            op.hand_force_n(lever, intended, th, om)
        });
        self.t_s += period_s;
        self.intended = self.intended_rad();
        let f_h = self.operator.hand_force_n(
            self.lever_m,
            self.intended,
            self.device.angle_rad(),
            self.device.velocity_rad_s(),
        );
        Ok(MasterSensors {
            theta_rad: self.device.encoder_rad(),
            f_h_n: self.device.measure_force_n(f_h),
        })
    }

    fn write(&mut self, u_n_m: f64) -> Result<(), DriverError> {
        self.device.set_torque(u_n_m);
        Ok(())
    }

    fn set_engaged(&mut self, engaged: bool) {
        // The operator starts once, the first time the teleoperator is engaged.
        if engaged && self.engaged_at.is_none() {
            self.engaged_at = Some(self.t_s);
        }
    }

    fn operator(&self) -> Option<OperatorState> {
        let task = self.task_s();
        Some(OperatorState {
            intended_um: self.kp_um * self.intended.0 + self.offset_um,
            master_um: self.kp_um * self.device.angle_rad() + self.offset_um,
            task_s: task.max(0.0),
            started: task > 0.0,
        })
    }

    fn name(&self) -> &'static str {
        "sim"
    }
}

/// The simulated slave hardware: the piezo stage on its amplifier, and the environment.
#[derive(Debug, Clone)]
pub struct SimSlave {
    stage: PiezoStage,
    env: Cantilever,
}

impl SimSlave {
    pub fn new(cfg: &Config, contact: bool, seed: u64) -> SimSlave {
        SimSlave {
            stage: PiezoStage::new(cfg.slave.stage.clone(), seed),
            env: Cantilever::new(&cfg.environment, contact, seed.wrapping_add(1)),
        }
    }

    pub fn stage(&self) -> &PiezoStage {
        &self.stage
    }
}

impl SlaveDriver for SimSlave {
    fn read(&mut self, period_s: f64) -> Result<SlaveSensors, DriverError> {
        let env = &self.env;
        self.stage.advance(period_s, |x, v| env.force_n(x, v));
        let (x, v) = (self.stage.position_m(), self.stage.velocity_m_s());
        Ok(SlaveSensors {
            x_um: self.stage.measure_um(),
            f_e_n: self.env.measure_n(x, v),
        })
    }

    fn write(&mut self, voltage_v: f64) -> Result<f64, DriverError> {
        Ok(self.stage.set_voltage(voltage_v))
    }

    fn name(&self) -> &'static str {
        "sim"
    }
}
