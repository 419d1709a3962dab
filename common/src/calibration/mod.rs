//! On-rig calibration of a stage (`teleop calibrate`), the pure part: the experiment's plan
//! (a safe ramp, the paper's 0.5 Hz sawtooth, PRBS excitation around a few operating points),
//! the analysis of its record (the modified PI model by `hysteresis::identify`, the mean gain,
//! the linear dynamics by an output-error fit, the sensor noise), the rule that derives the
//! controller's nominal plant and gains from them, and the calibration file. The I/O (the udp
//! driver, the loop, the CSV) is the CLI's.
//!
//! Map, lowest first (a file imports only those before it): [`excitation`] (the PRBS, the safe
//! ramp) and [`schedule`] (a plan's phases in time), shared with [`master`]; [`fit`] (the
//! output-error fit of the linear dynamics, the noise); [`master`] (the master device's
//! calibration); [`plan`] (the `[calibration]` section and the experiment's phases); [`record`]
//! (the rows, the abort check, the simulated rig); [`rule`] (the gain rule and its inputs);
//! [`file`] (the calibration file); [`analysis`] (the record into the slave's calibration).

mod analysis;
mod excitation;
mod file;
mod fit;
pub mod master;
mod plan;
mod record;
mod rule;
mod schedule;

pub use analysis::analyse;
pub use excitation::{prbs15, ramp_toward};
pub use file::{CalibrationFile, SlaveCalibration, CALIBRATION_FORMAT, CALIBRATION_VERSION};
pub use fit::{fit_segment, fit_segment_in, PointFit, Segment, StageFit};
pub use master::{MasterCalibration, MasterCalibrationParams};
pub use plan::{CalibrationParams, Phase, PhaseKind, Plan};
pub use record::{check_reply, record_on_simulated_stage, Reply, Row};
pub use rule::{
    gain_rule, identified_stage, AnalysisInputs, CalibratedControl, CalibrationError,
    MarginSummary, FILTER_CANDIDATES_HZ,
};
