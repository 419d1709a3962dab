//! The recorded signals of each side, one row per exchange period, as CSV: written by the
//! simulator and by the nodes, read back by `teleop demo` to compute the metrics.

use std::fmt::Write as _;

use crate::engage::SlaveMode;
use crate::metrics::{MasterSample, SlaveSample};
use crate::table::{ColumnRef, Table, TableError};

/// One slave-side row.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlaveRecord {
    pub t_s: f64,
    pub mode: u8,
    pub x_ref_um: f64,
    pub x_s_um: f64,
    pub f_e_n: f64,
    pub voltage_v: f64,
    pub voltage_tv_v: f64,
    pub s_m_s: f64,
    pub p_est_n: f64,
    /// Round trip measured from the echoed stamps (s); NaN before the first echo.
    pub rtt_s: f64,
    /// Deadline misses of the control loop so far.
    pub misses: u64,
}

/// One master-side row.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MasterRecord {
    pub t_s: f64,
    pub feedback: f64,
    pub f_h_n: f64,
    pub reflected_n: f64,
    pub f_e_d_n: f64,
    pub x_s_d_um: f64,
    pub slave_mode: u8,
    pub theta_rad: f64,
    pub x_master_um: f64,
    pub x_intended_um: f64,
    pub task_s: f64,
    pub u_n_m: f64,
    pub rtt_s: f64,
    pub misses: u64,
}

impl SlaveRecord {
    pub const HEADER: &'static str =
        "t_s,mode,x_ref_um,x_s_um,f_e_n,voltage_v,voltage_tv_v,s_m_s,p_est_n,rtt_s,misses";

    pub fn write_csv(&self, out: &mut String) {
        let _ = writeln!(
            out,
            "{:.6},{},{},{},{},{},{},{},{},{},{}",
            self.t_s,
            self.mode,
            self.x_ref_um,
            self.x_s_um,
            self.f_e_n,
            self.voltage_v,
            self.voltage_tv_v,
            self.s_m_s,
            self.p_est_n,
            self.rtt_s,
            self.misses
        );
    }

    pub fn sample(&self) -> SlaveSample {
        SlaveSample {
            t_s: self.t_s,
            engaged: self.mode == SlaveMode::Engaged.code(),
            x_ref_um: self.x_ref_um,
            x_s_um: self.x_s_um,
            f_e_n: self.f_e_n,
            voltage_v: self.voltage_v,
            voltage_tv_v: self.voltage_tv_v,
        }
    }
}

impl MasterRecord {
    pub const HEADER: &'static str = "t_s,feedback,f_h_n,reflected_n,f_e_d_n,x_s_d_um,slave_mode,theta_rad,x_master_um,x_intended_um,task_s,u_n_m,rtt_s,misses";

    pub fn write_csv(&self, out: &mut String) {
        let _ = writeln!(
            out,
            "{:.6},{},{},{},{},{},{},{},{},{},{:.6},{},{},{}",
            self.t_s,
            self.feedback,
            self.f_h_n,
            self.reflected_n,
            self.f_e_d_n,
            self.x_s_d_um,
            self.slave_mode,
            self.theta_rad,
            self.x_master_um,
            self.x_intended_um,
            self.task_s,
            self.u_n_m,
            self.rtt_s,
            self.misses
        );
    }

    /// `wall_um`: contact position when the scenario has contact.
    pub fn sample(&self, wall_um: Option<f64>) -> MasterSample {
        MasterSample {
            t_s: self.t_s,
            feedback_on: self.feedback >= 1.0,
            f_h_n: self.f_h_n,
            reflected_n: self.reflected_n,
            in_contact: wall_um.is_some_and(|w| self.x_s_d_um > w),
            x_master_um: self.x_master_um,
            x_intended_um: self.x_intended_um,
        }
    }
}

fn col<'a>(t: &'a Table, name: &str) -> Result<&'a [f64], TableError> {
    t.column(&ColumnRef::Name(name.to_string()))
}

/// Parses a slave recording (CSV with the header of [`SlaveRecord::HEADER`]).
pub fn parse_slave(text: &str) -> Result<Vec<SlaveRecord>, TableError> {
    let t = Table::parse(&nan_safe(text))?;
    let c: Vec<&[f64]> = SlaveRecord::HEADER
        .split(',')
        .map(|n| col(&t, n))
        .collect::<Result<_, _>>()?;
    Ok((0..t.rows())
        .map(|i| SlaveRecord {
            t_s: c[0][i],
            mode: c[1][i] as u8,
            x_ref_um: c[2][i],
            x_s_um: c[3][i],
            f_e_n: c[4][i],
            voltage_v: c[5][i],
            voltage_tv_v: c[6][i],
            s_m_s: c[7][i],
            p_est_n: c[8][i],
            rtt_s: denan(c[9][i]),
            misses: c[10][i] as u64,
        })
        .collect())
}

/// Parses a master recording (CSV with the header of [`MasterRecord::HEADER`]).
pub fn parse_master(text: &str) -> Result<Vec<MasterRecord>, TableError> {
    let t = Table::parse(&nan_safe(text))?;
    let c: Vec<&[f64]> = MasterRecord::HEADER
        .split(',')
        .map(|n| col(&t, n))
        .collect::<Result<_, _>>()?;
    Ok((0..t.rows())
        .map(|i| MasterRecord {
            t_s: c[0][i],
            feedback: c[1][i],
            f_h_n: c[2][i],
            reflected_n: c[3][i],
            f_e_d_n: c[4][i],
            x_s_d_um: c[5][i],
            slave_mode: c[6][i] as u8,
            theta_rad: c[7][i],
            x_master_um: c[8][i],
            x_intended_um: c[9][i],
            task_s: c[10][i],
            u_n_m: c[11][i],
            rtt_s: denan(c[12][i]),
            misses: c[13][i] as u64,
        })
        .collect())
}

/// Recordings write a missing round trip as `NaN`; tables only hold finite numbers, so it is
/// read as −1 and mapped back.
fn nan_safe(text: &str) -> String {
    text.replace("NaN", "-1")
}

fn denan(v: f64) -> f64 {
    if v < 0.0 {
        f64::NAN
    } else {
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_through_csv() {
        let s = SlaveRecord {
            t_s: 1.25,
            mode: 2,
            x_ref_um: 20.5,
            x_s_um: 20.25,
            voltage_tv_v: 3.0,
            rtt_s: f64::NAN,
            misses: 4,
            ..Default::default()
        };
        let mut text = format!("{}\n", SlaveRecord::HEADER);
        s.write_csv(&mut text);
        let back = parse_slave(&text).unwrap();
        assert_eq!(back.len(), 1);
        assert!(back[0].rtt_s.is_nan());
        assert_eq!(
            (back[0].mode, back[0].misses, back[0].x_s_um),
            (2, 4, 20.25)
        );
        let m = MasterRecord {
            t_s: 2.0,
            feedback: 1.0,
            rtt_s: 1.5,
            x_s_d_um: 55.0,
            ..Default::default()
        };
        let mut text = format!("{}\n", MasterRecord::HEADER);
        m.write_csv(&mut text);
        let back = parse_master(&text).unwrap();
        assert_eq!(back[0].rtt_s, 1.5);
        assert!(back[0].sample(Some(50.0)).in_contact);
    }
}
