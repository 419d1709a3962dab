//! The recorded signals of each side, one row per exchange period, as CSV through the `csv`
//! crate and serde: the header is the field names, every number is written so that it reads
//! back to the same value, and a value not measured yet (a round trip before the first echo)
//! is `NaN` in the file and NaN when read. Written by the simulator and by the nodes, read back
//! by `teleop demo` and the tests to compute the metrics.

use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::engage::SlaveMode;
use crate::metrics::{MasterSample, SlaveSample};

/// One slave-side row.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct SlaveRecord {
    pub t_s: f64,
    pub mode: u8,
    pub x_ref_um: f64,
    pub x_s_um: f64,
    pub f_e_n: f64,
    /// The voltage the hardware applied (after its clamp) and the controller's own command.
    pub voltage_v: f64,
    pub command_v: f64,
    pub voltage_tv_v: f64,
    pub s_m_s: f64,
    pub p_est_n: f64,
    /// Round trip measured from the echoed stamps (s); NaN before the first echo.
    pub rtt_s: f64,
    /// Time since the last accepted message from the peer (s); NaN before the first.
    pub peer_age_s: f64,
    /// Deadline misses of the control loop so far.
    pub misses: u64,
    /// The master's command as it arrived, `k_p θ_m^d` + offset (µm), before any stabiliser
    /// moved it: what the yardstick holds the stage against (`x_ref_um` minus this is TDPA's
    /// drift). NaN before the first master message, and in files written before it existed.
    #[serde(default = "not_recorded")]
    pub x_cmd_um: f64,
}

fn not_recorded() -> f64 {
    f64::NAN
}

/// One master-side row.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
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
    pub peer_age_s: f64,
    pub misses: u64,
    /// `b̄m` the master rendered (N·m·s/rad): the stabiliser's trace.
    #[serde(default)]
    pub bm_n_m_s_per_rad: f64,
    /// Energy the master's desired damping dissipated so far (J).
    #[serde(default)]
    pub damper_energy_j: f64,
}

/// The link and loop figures every row carries.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowTiming {
    /// Round trip (s), NaN before the first echo.
    pub rtt_s: f64,
    /// Time since the peer's last accepted message (s), NaN before the first.
    pub peer_age_s: f64,
    /// Deadline misses of the loop so far.
    pub misses: u64,
}

impl SlaveRecord {
    pub fn sample(&self) -> SlaveSample {
        SlaveSample {
            t_s: self.t_s,
            engaged: self.mode == SlaveMode::Engaged.code(),
            mode_name: SlaveMode::from_code(self.mode).map_or("unknown", SlaveMode::name),
            stopping: self.mode == SlaveMode::Stopping.code(),
            x_cmd_um: self.x_cmd_um,
            x_ref_um: self.x_ref_um,
            x_s_um: self.x_s_um,
            f_e_n: self.f_e_n,
            voltage_v: self.voltage_v,
            voltage_tv_v: self.voltage_tv_v,
        }
    }
}

impl MasterRecord {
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
            bm_n_m_s_per_rad: self.bm_n_m_s_per_rad,
            theta_rad: self.theta_rad,
            damper_energy_j: self.damper_energy_j,
        }
    }
}

/// Why a recording could not be read: the `csv` crate's message, which names the record,
/// line and field.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct RecordingError(String);

impl From<csv::Error> for RecordingError {
    fn from(e: csv::Error) -> RecordingError {
        RecordingError(e.to_string())
    }
}

/// The header line of a recording of `R` rows: its field names, comma-separated.
pub fn header<R: Serialize + Default>() -> String {
    let mut w = csv::WriterBuilder::new()
        .has_headers(true)
        .from_writer(Vec::new());
    // A row of plain numbers always serialises.
    let _ = w.serialize(R::default());
    let bytes = w.into_inner().unwrap_or_default();
    let text = String::from_utf8_lossy(&bytes);
    text.lines().next().unwrap_or_default().to_string()
}

/// A CSV writer for rows without a header (write [`header`] first).
pub fn row_writer<W: std::io::Write>(out: W) -> csv::Writer<W> {
    csv::WriterBuilder::new()
        .has_headers(false)
        .from_writer(out)
}

/// Parses a recording (CSV with a header naming the fields of `R`, in any order).
pub fn parse<R: DeserializeOwned>(text: &str) -> Result<Vec<R>, RecordingError> {
    let mut r = csv::Reader::from_reader(text.as_bytes());
    let rows = r.deserialize().collect::<Result<Vec<R>, _>>()?;
    Ok(rows)
}

/// Parses a slave recording.
pub fn parse_slave(text: &str) -> Result<Vec<SlaveRecord>, RecordingError> {
    parse(text)
}

/// Parses a master recording.
pub fn parse_master(text: &str) -> Result<Vec<MasterRecord>, RecordingError> {
    parse(text)
}

/// What a CSV recording holds, told by its header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CsvKind {
    /// `teleop sim --record`: both sides, the master's columns prefixed `m_`.
    Combined,
    Slave,
    Master,
}

impl CsvKind {
    pub fn name(self) -> &'static str {
        match self {
            CsvKind::Combined => "both sides (simulator)",
            CsvKind::Slave => "slave",
            CsvKind::Master => "master",
        }
    }
}

/// Parses any recording this project writes as CSV: a simulator's (both sides), a slave's or
/// a master's, told apart by the header. The side a file does not hold comes back empty.
pub fn parse_any(
    text: &str,
) -> Result<(CsvKind, Vec<SlaveRecord>, Vec<MasterRecord>), RecordingError> {
    let mut r = csv::Reader::from_reader(text.as_bytes());
    let headers = r.headers()?.clone();
    let has = |n: &str| headers.iter().any(|h| h == n);
    if has("m_t_s") {
        let split = |master: bool| -> (Vec<usize>, csv::StringRecord) {
            let idx: Vec<usize> = (0..headers.len())
                .filter(|&i| headers[i].starts_with("m_") == master)
                .collect();
            let names = idx
                .iter()
                .map(|&i| headers[i].strip_prefix("m_").unwrap_or(&headers[i]))
                .collect();
            (idx, names)
        };
        let ((si, sh), (mi, mh)) = (split(false), split(true));
        let (mut slave, mut master) = (Vec::new(), Vec::new());
        for rec in r.records() {
            let rec = rec?;
            let pick = |idx: &[usize]| idx.iter().map(|&i| &rec[i]).collect::<csv::StringRecord>();
            let mut srec = pick(&si);
            srec.set_position(rec.position().cloned());
            slave.push(srec.deserialize(Some(&sh))?);
            master.push(pick(&mi).deserialize(Some(&mh))?);
        }
        Ok((CsvKind::Combined, slave, master))
    } else if has("x_s_um") {
        Ok((CsvKind::Slave, parse_slave(text)?, Vec::new()))
    } else if has("theta_rad") {
        Ok((CsvKind::Master, Vec::new(), parse_master(text)?))
    } else {
        Err(RecordingError(
            "not a recording of this project: its header has neither x_s_um (a slave's) nor \
             theta_rad (a master's)"
                .into(),
        ))
    }
}

/// The last complete row of a recording that is still being written (the final line may be
/// cut mid-number, so it is not trusted).
pub fn last_complete_row<R: DeserializeOwned>(text: &str) -> Option<R> {
    let header = text.lines().next()?;
    let complete = text.rfind('\n').map(|i| &text[..i])?;
    let last = complete.lines().skip(1).last()?;
    parse::<R>(&format!("{header}\n{last}\n")).ok()?.pop()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn csv_of<R: Serialize + Default>(rows: &[R]) -> String {
        let mut w = row_writer(Vec::new());
        for r in rows {
            w.serialize(r).unwrap();
        }
        let body = String::from_utf8(w.into_inner().unwrap()).unwrap();
        format!("{}\n{body}", header::<R>())
    }

    #[test]
    fn any_recording_is_told_apart_by_its_header() {
        let s = SlaveRecord {
            t_s: 0.5,
            x_s_um: 3.0,
            x_cmd_um: 2.5,
            ..Default::default()
        };
        let m = MasterRecord {
            t_s: 0.5,
            theta_rad: 0.25,
            x_intended_um: f64::NAN,
            ..Default::default()
        };
        let names: Vec<String> = header::<MasterRecord>()
            .split(',')
            .map(|n| format!("m_{n}"))
            .collect();
        let mut w = row_writer(Vec::new());
        w.serialize((s, m)).unwrap();
        let body = String::from_utf8(w.into_inner().unwrap()).unwrap();
        let text = format!("{},{}\n{body}", header::<SlaveRecord>(), names.join(","));
        let (kind, sl, ma) = parse_any(&text).unwrap();
        assert_eq!(kind, CsvKind::Combined);
        assert_eq!(
            (sl[0].x_s_um, sl[0].x_cmd_um, ma[0].theta_rad),
            (3.0, 2.5, 0.25)
        );
        assert!(ma[0].x_intended_um.is_nan());
        let (kind, sl, ma) = parse_any(&csv_of(&[s])).unwrap();
        assert_eq!((kind, sl.len(), ma.len()), (CsvKind::Slave, 1, 0));
        let (kind, _, ma) = parse_any(&csv_of(&[m])).unwrap();
        assert_eq!((kind, ma.len()), (CsvKind::Master, 1));
        let e = parse_any("a,b\n1,2\n").unwrap_err().to_string();
        assert!(e.contains("neither x_s_um"), "{e}");
    }

    #[test]
    fn records_round_trip_through_csv_with_nan_kept_per_column() {
        let s = SlaveRecord {
            t_s: 1.25,
            mode: 2,
            x_ref_um: 20.5,
            x_s_um: 20.25,
            voltage_tv_v: 3.0,
            p_est_n: -1.0,
            rtt_s: f64::NAN,
            misses: 4,
            ..Default::default()
        };
        let text = csv_of(&[s]);
        assert!(text.starts_with("t_s,mode,x_ref_um,x_s_um,"), "{text}");
        let back = parse_slave(&text).unwrap();
        assert_eq!(back.len(), 1);
        assert!(back[0].rtt_s.is_nan(), "NaN stays NaN");
        assert_eq!(back[0].p_est_n, -1.0, "a real -1 stays -1");
        assert_eq!(
            (back[0].mode, back[0].misses, back[0].x_s_um),
            (2, 4, 20.25)
        );
        let m = MasterRecord {
            t_s: 2.0,
            feedback: 1.0,
            rtt_s: 1.5,
            x_s_d_um: 55.0,
            f_h_n: 0.1 + 0.2,
            ..Default::default()
        };
        let back = parse_master(&csv_of(&[m])).unwrap();
        assert_eq!(back[0], m, "every number reads back exactly");
        assert!(back[0].sample(Some(50.0)).in_contact);
    }

    #[test]
    fn bad_rows_are_named_and_cut_rows_are_not_trusted() {
        let mut text = csv_of(&[SlaveRecord::default(), SlaveRecord::default()]);
        assert_eq!(parse_slave(&text).unwrap().len(), 2);
        text.push_str("1.5,2,x");
        let e = parse_slave(&text).unwrap_err().to_string();
        assert!(e.contains("record 3") || e.contains("line: 4"), "{e}");
        let last: SlaveRecord = last_complete_row(&text).unwrap();
        assert_eq!(last, SlaveRecord::default());
        assert!(last_complete_row::<SlaveRecord>("t_s,mode\n").is_none());
    }
}
