//! The `sim` drivers: the simulated plants behind the driver traits, advanced in lockstep with
//! the controller (a `read` first integrates the plant over the elapsed period under the last
//! command).

use super::{
    DriverError, DriverTiming, Hardware, MasterDriver, MasterSensors, OperatorState, SlaveDriver,
    SlaveSensors,
};
use crate::plant::{
    Cantilever, EnvironmentParams, HandSpring, MasterDevice, MasterDeviceParams, Operator,
    OperatorParams, PiezoStage, PiezoStageParams, Scenario,
};

/// What the simulated master hardware is made of: the device, the operator's hand and task,
/// and the scaling that maps the task (in slave micrometres) onto the master's angle.
#[derive(Debug, Clone, PartialEq)]
pub struct SimMasterParams {
    pub device: MasterDeviceParams,
    pub operator: OperatorParams,
    /// Where the wall is (µm): the contact task pushes past it.
    pub contact_position_um: f64,
    pub kp_um_per_rad: f64,
    pub slave_offset_um: f64,
}

/// What the simulated slave hardware is made of: the stage and the environment it touches.
#[derive(Debug, Clone, PartialEq)]
pub struct SimSlaveParams {
    pub stage: PiezoStageParams,
    pub environment: EnvironmentParams,
}

/// The simulated master hardware: the DC-motor device and the operator's hand holding it.
#[derive(Debug, Clone)]
pub struct SimMaster {
    device: MasterDevice,
    /// `None`: nobody holds the handle (`without_operator`).
    operator: Option<Operator>,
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
    pub fn new(p: &SimMasterParams, scenario: Scenario, seed: u64) -> SimMaster {
        let operator = Operator::new(p.operator.clone(), scenario, p.contact_position_um);
        let kp_um = p.kp_um_per_rad;
        let offset_um = p.slave_offset_um;
        let home = operator.intended_um(0.0).0;
        let theta0 = (home - offset_um) / kp_um;
        SimMaster {
            device: MasterDevice::new(p.device.clone(), theta0, seed),
            operator: Some(operator),
            lever_m: p.device.lever_arm_m,
            kp_um,
            offset_um,
            start_delay_s: p.operator.start_delay_s,
            substep_s: 1e-4,
            engaged_at: None,
            t_s: 0.0,
            intended: (theta0, 0.0),
        }
    }

    /// The device with nobody's hand on the handle, at rest at θ = 0 (its spring's rest): the
    /// rig a calibration drives (`teleop plant serve --role master --hand-off`). The load cell
    /// reads its noise around 0 N.
    pub fn without_operator(device: &MasterDeviceParams, seed: u64) -> SimMaster {
        SimMaster {
            device: MasterDevice::new(device.clone(), 0.0, seed),
            operator: None,
            lever_m: device.lever_arm_m,
            kp_um: 1.0,
            offset_um: 0.0,
            start_delay_s: 0.0,
            substep_s: 1e-4,
            engaged_at: None,
            t_s: 0.0,
            intended: (0.0, 0.0),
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
        let Some(op) = &self.operator else {
            return (0.0, 0.0);
        };
        let task = self.task_s();
        let (x, v) = op.intended_um(task.max(0.0));
        let v = if task > 0.0 { v } else { 0.0 };
        ((x - self.offset_um) / self.kp_um, v / self.kp_um)
    }
}

impl Hardware for SimMaster {
    type Sensors = MasterSensors;

    fn read(&mut self, period_s: f64) -> Result<MasterSensors, DriverError> {
        let hand = match &self.operator {
            Some(op) => op.hand_spring(self.lever_m, self.intended),
            None => HandSpring {
                stiffness_n_per_rad: 0.0,
                damping_n_s_per_rad: 0.0,
                intended_rad: 0.0,
                intended_rad_s: 0.0,
            },
        };
        let substeps = (period_s / self.substep_s).ceil().max(1.0) as usize;
        self.device.advance_with_hand(period_s, substeps, &hand);
        self.t_s += period_s;
        self.intended = self.intended_rad();
        let f_h = self.operator.as_ref().map_or(0.0, |op| {
            op.hand_force_n(
                self.lever_m,
                self.intended,
                self.device.angle_rad(),
                self.device.velocity_rad_s(),
            )
        });
        Ok(MasterSensors {
            theta_rad: self.device.encoder_rad(),
            f_h_n: self.device.measure_force_n(f_h),
            estop_pressed: false,
        })
    }

    fn name(&self) -> &'static str {
        "sim"
    }

    fn timing(&self) -> DriverTiming {
        DriverTiming::Lockstep
    }
}

impl MasterDriver for SimMaster {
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
        self.operator.as_ref()?;
        let task = self.task_s();
        Some(OperatorState {
            intended_um: self.kp_um * self.intended.0 + self.offset_um,
            master_um: self.kp_um * self.device.angle_rad() + self.offset_um,
            task_s: task.max(0.0),
            started: task > 0.0,
        })
    }
}

/// The simulated slave hardware: the piezo stage on its amplifier, and the environment.
#[derive(Debug, Clone)]
pub struct SimSlave {
    stage: PiezoStage,
    env: Cantilever,
}

impl SimSlave {
    pub fn new(p: &SimSlaveParams, contact: bool, seed: u64) -> SimSlave {
        SimSlave {
            stage: PiezoStage::new(p.stage.clone(), seed),
            env: Cantilever::new(&p.environment, contact, seed.wrapping_add(1)),
        }
    }

    pub fn stage(&self) -> &PiezoStage {
        &self.stage
    }
}

impl Hardware for SimSlave {
    type Sensors = SlaveSensors;

    fn read(&mut self, period_s: f64) -> Result<SlaveSensors, DriverError> {
        self.stage.advance_against(period_s, self.env.law());
        let (x, v) = (self.stage.position_m(), self.stage.velocity_m_s());
        Ok(SlaveSensors {
            x_um: self.stage.measure_um(),
            f_e_n: self.env.measure_n(x, v),
        })
    }

    fn name(&self) -> &'static str {
        "sim"
    }

    fn timing(&self) -> DriverTiming {
        DriverTiming::Lockstep
    }
}

impl SlaveDriver for SimSlave {
    fn write(&mut self, voltage_v: f64) -> Result<f64, DriverError> {
        Ok(self.stage.set_voltage(voltage_v))
    }
}
