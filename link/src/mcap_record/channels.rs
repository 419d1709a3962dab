//! The MCAP format of a recording: each side's channels (the signal groups), the JSON
//! message structs with their `jsonschema` schemas, and how each side's row splits into them.

use std::io::{Seek, Write};

use mcap::records::MessageHeader;
use mcap::{McapError, Writer};
use schemars::JsonSchema;
use serde::Serialize;
use teleop_common::engage::SlaveMode;
use teleop_common::recording::{MasterRecord, SlaveRecord};

/// The signal groups of one side, in channel order.
pub const GROUPS: [&str; 4] = ["state", "link", "loop", "events"];
const STATE: usize = 0;
const LINK: usize = 1;
const LOOP: usize = 2;
const EVENTS: usize = 3;

/// A recorded row that splits into the side's channels.
pub trait McapRow: Sized {
    /// The side: the topics' first segment (`slave`, `master`).
    const SIDE: &'static str;
    /// The JSON schema of each group's messages (name, schema), in [`GROUPS`] order.
    fn schemas() -> [(&'static str, serde_json::Value); 4];
    /// The row's time since the start (s).
    fn t_s(&self) -> f64;
    /// Writes this row's messages (`prev`: the row before, for the events).
    fn write_groups<W: Write + Seek>(
        &self,
        prev: Option<&Self>,
        out: &mut GroupSink<'_, W>,
    ) -> Result<(), McapError>;
}

/// Writes one row's messages at its log time.
pub struct GroupSink<'a, W: Write + Seek> {
    pub(super) writer: &'a mut Writer<W>,
    pub(super) side: &'a mut SideState,
    pub(super) buf: &'a mut Vec<u8>,
    pub(super) log_time: u64,
}

impl<W: Write + Seek> GroupSink<'_, W> {
    /// One message of `group` (an index into [`GROUPS`]).
    pub fn put<T: Serialize>(&mut self, group: usize, value: &T) -> Result<(), McapError> {
        self.buf.clear();
        serde_json::to_writer(&mut *self.buf, value)
            .map_err(|e| McapError::Io(std::io::Error::other(e)))?;
        let seq = &mut self.side.sequence[group];
        *seq = seq.wrapping_add(1);
        self.writer.write_to_known_channel(
            &MessageHeader {
                channel_id: self.side.channels[group],
                sequence: *seq,
                log_time: self.log_time,
                publish_time: self.log_time,
            },
            self.buf,
        )
    }
}

/// The channels of one side in an open recording.
pub struct SideState {
    pub(super) channels: [u16; 4],
    pub(super) sequence: [u32; 4],
}

/// The round trip and the peer's silence, as both sides record them (null before known).
#[derive(Debug, Serialize, JsonSchema)]
struct LinkStats {
    t_s: f64,
    /// Round trip from the echoed stamps (s); null before the first echo.
    rtt_s: Option<f64>,
    /// Time since the peer's last accepted message (s); null before the first.
    peer_age_s: Option<f64>,
}

/// The control loop's deadline misses.
#[derive(Debug, Serialize, JsonSchema)]
struct LoopTiming {
    t_s: f64,
    /// Deadline misses so far.
    misses: u64,
    /// Misses since the previous row.
    new_misses: u64,
}

/// A change of mode (or the first row's mode).
#[derive(Debug, Serialize, JsonSchema)]
struct Event {
    t_s: f64,
    /// What changed: `slave_mode`, `feedback`.
    kind: &'static str,
    /// The value before (null on the first row) and after.
    from: Option<String>,
    to: String,
}

/// The slave's state, one message per exchange period.
#[derive(Debug, Serialize, JsonSchema)]
struct SlaveState {
    t_s: f64,
    /// 0 waiting, 1 aligning, 2 engaged, 3 safe, 4 e-stop, 5 stopping.
    mode: u8,
    x_ref_um: f64,
    x_s_um: f64,
    f_e_n: f64,
    voltage_v: f64,
    command_v: f64,
    voltage_tv_v: f64,
    s_m_s: f64,
    p_est_n: f64,
    /// The master's command as it arrived, before any stabiliser moved it (µm).
    x_cmd_um: Option<f64>,
}

/// The master's state, one message per exchange period.
#[derive(Debug, Serialize, JsonSchema)]
struct MasterState {
    t_s: f64,
    /// 1 when force feedback is on.
    feedback: f64,
    f_h_n: f64,
    reflected_n: f64,
    f_e_d_n: f64,
    x_s_d_um: f64,
    /// The slave's mode as the master last heard it.
    slave_mode: u8,
    theta_rad: f64,
    x_master_um: f64,
    x_intended_um: f64,
    task_s: f64,
    u_n_m: f64,
}

fn schema_of<T: JsonSchema>() -> serde_json::Value {
    serde_json::to_value(schemars::schema_for!(T)).unwrap_or_default()
}

fn known(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

fn mode_name(code: u8) -> String {
    match SlaveMode::from_code(code) {
        Some(m) => m.name().to_string(),
        None => format!("unknown({code})"),
    }
}

fn link_loop<W: Write + Seek>(
    out: &mut GroupSink<'_, W>,
    t_s: f64,
    (rtt_s, peer_age_s, misses): (f64, f64, u64),
    prev_misses: Option<u64>,
) -> Result<(), McapError> {
    out.put(
        LINK,
        &LinkStats {
            t_s,
            rtt_s: known(rtt_s),
            peer_age_s: known(peer_age_s),
        },
    )?;
    out.put(
        LOOP,
        &LoopTiming {
            t_s,
            misses,
            new_misses: misses.saturating_sub(prev_misses.unwrap_or(0)),
        },
    )
}

impl McapRow for SlaveRecord {
    const SIDE: &'static str = "slave";

    fn schemas() -> [(&'static str, serde_json::Value); 4] {
        [
            ("teleop.SlaveState", schema_of::<SlaveState>()),
            ("teleop.LinkStats", schema_of::<LinkStats>()),
            ("teleop.LoopTiming", schema_of::<LoopTiming>()),
            ("teleop.Event", schema_of::<Event>()),
        ]
    }

    fn t_s(&self) -> f64 {
        self.t_s
    }

    fn write_groups<W: Write + Seek>(
        &self,
        prev: Option<&Self>,
        out: &mut GroupSink<'_, W>,
    ) -> Result<(), McapError> {
        let r = self;
        out.put(
            STATE,
            &SlaveState {
                t_s: r.t_s,
                mode: r.mode,
                x_ref_um: r.x_ref_um,
                x_s_um: r.x_s_um,
                f_e_n: r.f_e_n,
                voltage_v: r.voltage_v,
                command_v: r.command_v,
                voltage_tv_v: r.voltage_tv_v,
                s_m_s: r.s_m_s,
                p_est_n: r.p_est_n,
                x_cmd_um: known(r.x_cmd_um),
            },
        )?;
        link_loop(
            out,
            r.t_s,
            (r.rtt_s, r.peer_age_s, r.misses),
            prev.map(|p| p.misses),
        )?;
        if prev.is_none_or(|p| p.mode != r.mode) {
            out.put(
                EVENTS,
                &Event {
                    t_s: r.t_s,
                    kind: "slave_mode",
                    from: prev.map(|p| mode_name(p.mode)),
                    to: mode_name(r.mode),
                },
            )?;
        }
        Ok(())
    }
}

impl McapRow for MasterRecord {
    const SIDE: &'static str = "master";

    fn schemas() -> [(&'static str, serde_json::Value); 4] {
        [
            ("teleop.MasterState", schema_of::<MasterState>()),
            ("teleop.LinkStats", schema_of::<LinkStats>()),
            ("teleop.LoopTiming", schema_of::<LoopTiming>()),
            ("teleop.Event", schema_of::<Event>()),
        ]
    }

    fn t_s(&self) -> f64 {
        self.t_s
    }

    fn write_groups<W: Write + Seek>(
        &self,
        prev: Option<&Self>,
        out: &mut GroupSink<'_, W>,
    ) -> Result<(), McapError> {
        let r = self;
        out.put(
            STATE,
            &MasterState {
                t_s: r.t_s,
                feedback: r.feedback,
                f_h_n: r.f_h_n,
                reflected_n: r.reflected_n,
                f_e_d_n: r.f_e_d_n,
                x_s_d_um: r.x_s_d_um,
                slave_mode: r.slave_mode,
                theta_rad: r.theta_rad,
                x_master_um: r.x_master_um,
                x_intended_um: r.x_intended_um,
                task_s: r.task_s,
                u_n_m: r.u_n_m,
            },
        )?;
        link_loop(
            out,
            r.t_s,
            (r.rtt_s, r.peer_age_s, r.misses),
            prev.map(|p| p.misses),
        )?;
        let on = |f: f64| if f >= 1.0 { "on" } else { "off" };
        if prev.is_none_or(|p| on(p.feedback) != on(r.feedback)) {
            out.put(
                EVENTS,
                &Event {
                    t_s: r.t_s,
                    kind: "feedback",
                    from: prev.map(|p| on(p.feedback).to_string()),
                    to: on(r.feedback).to_string(),
                },
            )?;
        }
        if prev.is_none_or(|p| p.slave_mode != r.slave_mode) {
            out.put(
                EVENTS,
                &Event {
                    t_s: r.t_s,
                    kind: "slave_mode",
                    from: prev.map(|p| mode_name(p.slave_mode)),
                    to: mode_name(r.slave_mode),
                },
            )?;
        }
        Ok(())
    }
}
