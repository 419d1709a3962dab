//! Reading a recording's state channels back into rows (`teleop analyze`): `/slave/state` and
//! `/master/state` of a simulator's file, a node's, or the demo's join, with the `run`
//! metadata. A file cut short (a killed node) is read up to its last readable message.

use std::collections::BTreeMap;

use serde::Deserialize;
use teleop_common::recording::{MasterRecord, SlaveRecord};

/// The rows a recording holds, and its `run` metadata (keys of every `run` record; a joined
/// file's are prefixed by the node's file name, `slave/run`).
#[derive(Debug, Default)]
pub struct StateRows {
    pub slave: Vec<SlaveRecord>,
    pub master: Vec<MasterRecord>,
    pub metadata: BTreeMap<String, String>,
    /// Why reading stopped before the end of the file (a cut-off chunk), if it did.
    pub truncated: Option<String>,
}

/// `/slave/state` as written (null: not known).
#[derive(Deserialize)]
struct SlaveState {
    t_s: f64,
    mode: u8,
    x_ref_um: Option<f64>,
    x_s_um: Option<f64>,
    f_e_n: Option<f64>,
    voltage_v: Option<f64>,
    command_v: Option<f64>,
    voltage_tv_v: Option<f64>,
    s_m_s: Option<f64>,
    p_est_n: Option<f64>,
    #[serde(default)]
    x_cmd_um: Option<f64>,
}

#[derive(Deserialize)]
struct MasterState {
    t_s: f64,
    feedback: Option<f64>,
    f_h_n: Option<f64>,
    reflected_n: Option<f64>,
    f_e_d_n: Option<f64>,
    x_s_d_um: Option<f64>,
    slave_mode: u8,
    theta_rad: Option<f64>,
    x_master_um: Option<f64>,
    x_intended_um: Option<f64>,
    task_s: Option<f64>,
    u_n_m: Option<f64>,
}

fn v(x: Option<f64>) -> f64 {
    x.unwrap_or(f64::NAN)
}

/// Reads `bytes` (a whole MCAP file). Errors name what is wrong; a file whose messages stop
/// early is returned with what was read and `truncated` set.
pub fn read_states(bytes: &[u8]) -> Result<StateRows, String> {
    let mut out = StateRows::default();
    if let Ok(Some(summary)) = mcap::Summary::read(bytes) {
        for idx in &summary.metadata_indexes {
            if let Ok(m) = mcap::read::metadata(bytes, idx) {
                if m.name.ends_with("run") {
                    let prefix = m.name.strip_suffix("run").unwrap_or_default();
                    for (k, val) in m.metadata {
                        out.metadata.insert(format!("{prefix}{k}"), val);
                    }
                }
            }
        }
    }
    let stream = mcap::MessageStream::new(bytes).map_err(|e| format!("not an MCAP file: {e}"))?;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                out.truncated = Some(e.to_string());
                break;
            }
        };
        let topic = m.channel.topic.as_str();
        let bad = |e: serde_json::Error| format!("{topic} message {}: {e}", m.sequence);
        if topic.ends_with("/slave/state") || topic == "/slave/state" {
            let s: SlaveState = serde_json::from_slice(&m.data).map_err(bad)?;
            out.slave.push(SlaveRecord {
                t_s: s.t_s,
                mode: s.mode,
                x_ref_um: v(s.x_ref_um),
                x_s_um: v(s.x_s_um),
                f_e_n: v(s.f_e_n),
                voltage_v: v(s.voltage_v),
                command_v: v(s.command_v),
                voltage_tv_v: v(s.voltage_tv_v),
                s_m_s: v(s.s_m_s),
                p_est_n: v(s.p_est_n),
                rtt_s: f64::NAN,
                peer_age_s: f64::NAN,
                misses: 0,
                x_cmd_um: v(s.x_cmd_um),
            });
        } else if topic.ends_with("/master/state") || topic == "/master/state" {
            let s: MasterState = serde_json::from_slice(&m.data).map_err(bad)?;
            out.master.push(MasterRecord {
                t_s: s.t_s,
                feedback: v(s.feedback),
                f_h_n: v(s.f_h_n),
                reflected_n: v(s.reflected_n),
                f_e_d_n: v(s.f_e_d_n),
                x_s_d_um: v(s.x_s_d_um),
                slave_mode: s.slave_mode,
                theta_rad: v(s.theta_rad),
                x_master_um: v(s.x_master_um),
                x_intended_um: v(s.x_intended_um),
                task_s: v(s.task_s),
                u_n_m: v(s.u_n_m),
                rtt_s: f64::NAN,
                peer_age_s: f64::NAN,
                misses: 0,
                bm_n_m_s_per_rad: f64::NAN,
                damper_energy_j: f64::NAN,
            });
        }
    }
    Ok(out)
}
