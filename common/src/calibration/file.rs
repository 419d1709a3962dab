//! The calibration file: versioned, one role's part (the slave's stage or the master's device),
//! written as JSON and read back with every part validated, an error naming the field.

use serde::{Deserialize, Serialize};

use super::fit::StageFit;
use super::master::MasterCalibration;
use super::rule::{identified_stage, CalibratedControl, MarginSummary};
use crate::checks;
use crate::controller::margins::LinearStage;
use crate::controller::{SlaveControlParams, SlaveNominal};
use crate::hysteresis::ModifiedPi;

/// `format` of a calibration file, and the version this build writes and reads.
pub const CALIBRATION_FORMAT: &str = "teleop-calibration";
pub const CALIBRATION_VERSION: u32 = 1;

/// The slave's part of a calibration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlaveCalibration {
    pub rig: String,
    pub amplifier_range_v: (f64, f64),
    pub stage: StageFit,
    pub nominal: SlaveNominal,
    pub control: CalibratedControl,
    pub margins: MarginSummary,
    /// The modified PI model, as `teleop identify` writes it.
    pub model: serde_json::Value,
}

/// A calibration file: versioned; one role's part (`slave` or `master`), as the role's
/// `teleop calibrate` wrote it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    pub format: String,
    pub version: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slave: Option<SlaveCalibration>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub master: Option<MasterCalibration>,
}

impl CalibrationFile {
    pub fn new(slave: SlaveCalibration) -> CalibrationFile {
        CalibrationFile {
            format: CALIBRATION_FORMAT.into(),
            version: CALIBRATION_VERSION,
            slave: Some(slave),
            master: None,
        }
    }

    pub fn new_master(master: MasterCalibration) -> CalibrationFile {
        CalibrationFile {
            format: CALIBRATION_FORMAT.into(),
            version: CALIBRATION_VERSION,
            slave: None,
            master: Some(master),
        }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Parses and validates; an error names the field.
    pub fn from_json(text: &str) -> Result<CalibrationFile, String> {
        let f: CalibrationFile = serde_json::from_str(text).map_err(|e| e.to_string())?;
        if f.format != CALIBRATION_FORMAT {
            return Err(format!(
                "format: {:?}, expected {CALIBRATION_FORMAT:?}",
                f.format
            ));
        }
        if f.version != CALIBRATION_VERSION {
            return Err(format!(
                "version: {}, this build reads {CALIBRATION_VERSION}",
                f.version
            ));
        }
        if let Some(s) = &f.slave {
            s.validate()?;
        }
        if let Some(m) = &f.master {
            m.validate()?;
        }
        if f.slave.is_none() && f.master.is_none() {
            return Err("neither a slave nor a master part".into());
        }
        Ok(f)
    }

    /// The slave part, or an error saying it is missing (a master's file, say).
    pub fn slave(&self) -> Result<&SlaveCalibration, String> {
        self.slave.as_ref().ok_or_else(|| {
            if self.master.is_some() {
                "this is a master calibration (teleop calibrate --role master); the slave needs its stage's, from teleop calibrate --role slave".to_string()
            } else {
                "slave: missing (calibrate with --role slave)".to_string()
            }
        })
    }

    /// The master part, or an error saying it is missing (a slave's file, say).
    pub fn master(&self) -> Result<&MasterCalibration, String> {
        self.master.as_ref().ok_or_else(|| {
            if self.slave.is_some() {
                "this is a slave calibration (teleop calibrate --role slave); the master needs its device's, from teleop calibrate --role master".to_string()
            } else {
                "master: missing (calibrate with --role master)".to_string()
            }
        })
    }
}

impl SlaveCalibration {
    pub fn validate(&self) -> Result<(), String> {
        checks::in_section("slave.nominal", self.nominal.validate())?;
        checks::in_section(
            "slave.stage",
            checks::positive(&[
                ("gain_um_per_v", self.stage.gain_um_per_v),
                ("resonance_hz", self.stage.resonance_hz),
                ("damping_ratio", self.stage.damping_ratio),
            ]),
        )?;
        checks::in_section(
            "slave.control",
            checks::positive(&[(
                "perturbation_filter_hz",
                self.control.perturbation_filter_hz,
            )]),
        )?;
        self.model().map(|_| ())
    }

    /// The stage's feedforward model (volts to micrometres: a calibration's model drives its
    /// stage).
    pub fn model(&self) -> Result<ModifiedPi, String> {
        ModifiedPi::stage_model_from_json(&self.model.to_string())
            .map_err(|e| format!("slave.model: {e}"))
    }

    /// The controller with this calibration: its nominal plant and derived gains.
    pub fn apply(&self, nominal: &mut SlaveNominal, control: &mut SlaveControlParams) {
        *nominal = self.nominal.clone();
        control.perturbation_filter_hz = self.control.perturbation_filter_hz;
    }

    /// The stage as the analysis sees it: k̂ and the identified resonance and damping.
    pub fn linear_stage(&self, sensor_age_periods: usize) -> LinearStage {
        identified_stage(
            self.nominal.stiffness_n_per_m,
            self.stage.resonance_hz,
            self.stage.damping_ratio,
            sensor_age_periods,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::master::{
        analyse_master, record_on_simulated_master, MasterCalibrationParams, MasterPlan,
    };
    use crate::plant::MasterDeviceParams;

    #[test]
    fn a_bad_file_names_the_field() {
        let e = CalibrationFile::from_json(
            r#"{"format":"teleop-calibration","version":7,"slave":null}"#,
        )
        .unwrap_err();
        assert!(e.contains("version"), "{e}");
        let e = CalibrationFile::from_json(r#"{"format":"x","version":1}"#).unwrap_err();
        assert!(e.contains("slave") || e.contains("format"), "{e}");
    }

    /// A master calibration file reads back as written, and the wrong role is refused with a
    /// message naming both.
    #[test]
    fn the_master_file_round_trips_and_refuses_the_wrong_role() {
        let p = MasterCalibrationParams::default();
        let plan = MasterPlan::new(&p, 5.0, 1000.0).unwrap();
        let rows = record_on_simulated_master(&plan, &MasterDeviceParams::default(), 3);
        let cal = analyse_master(&plan, &rows, &p, 0.1, "127.0.0.1:9").unwrap();
        let file = CalibrationFile::new_master(cal.clone());
        let text = file.to_json();
        let back = CalibrationFile::from_json(&text).unwrap();
        // serde_json reads a float to within its last digit.
        assert_eq!(back.master().unwrap().rig, cal.rig);
        assert_eq!(back.master().unwrap().device.bursts.len(), 3);
        let (a, b) = (back.master().unwrap().nominal, cal.nominal);
        for (x, y) in [
            (a.inertia_kg_m2, b.inertia_kg_m2),
            (a.damping_n_m_s_per_rad, b.damping_n_m_s_per_rad),
            (a.stiffness_n_m_per_rad, b.stiffness_n_m_per_rad),
            (a.lever_arm_m, b.lever_arm_m),
        ] {
            assert!((x / y - 1.0).abs() < 1e-14, "{x} vs {y}");
        }
        let e = back.slave().unwrap_err();
        assert!(
            e.contains("master calibration") && e.contains("--role slave"),
            "{e}"
        );
        let mut bad = cal;
        bad.nominal.inertia_kg_m2 = -1.0;
        let e =
            CalibrationFile::from_json(&CalibrationFile::new_master(bad).to_json()).unwrap_err();
        assert!(e.contains("master.nominal.inertia_kg_m2"), "{e}");
    }
}
