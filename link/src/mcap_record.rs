//! Recordings as MCAP (the format Foxglove and PlotJuggler open), written from the same rows
//! as the CSV recordings. One channel per signal group of a side (`/slave/state`,
//! `/slave/link`, `/slave/loop`, `/slave/events`, and the same under `/master`), JSON messages
//! described by `jsonschema` schemas (derived from the message structs with `schemars`), log
//! and publish times on the steady clock (CLOCK_MONOTONIC ns for the nodes, simulated time for
//! the simulator) with the wall-clock start in the `run` metadata record, and the run's
//! configuration (and calibration) as attachments.
//!
//! The file is chunked and zstd-compressed; [`McapRecording::end_chunk`] closes the open chunk
//! and flushes, so a process killed afterwards leaves a file a streaming reader reads up to
//! that chunk (the recorder closes one every second). [`merge`] joins the nodes' files into one
//! (`teleop demo`'s `run.mcap`).

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::{Seek, Write};
use std::path::Path;

use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions, Writer};
use schemars::JsonSchema;
use serde::Serialize;
use teleop_common::engage::SlaveMode;
use teleop_common::recording::{MasterRecord, SlaveRecord};

pub use mcap::McapError;

/// Bytes after which a chunk is closed even within the second (the recorder closes one every
/// second whatever its size).
const CHUNK_BYTES: u64 = 1 << 20;

/// A file the recording carries beside its messages (configuration, calibration).
#[derive(Debug, Clone)]
pub struct Attachment {
    pub name: String,
    pub media_type: String,
    pub data: Vec<u8>,
}

impl Attachment {
    pub fn text(name: &str, media_type: &str, text: String) -> Attachment {
        Attachment {
            name: name.into(),
            media_type: media_type.into(),
            data: text.into_bytes(),
        }
    }
}

/// Where the recording's times come from: the `run` metadata record says it.
#[derive(Debug, Clone, Copy)]
pub enum Clock {
    /// CLOCK_MONOTONIC (ns) of the host; the loop started at `origin_ns`, which was
    /// `wall_start_unix_ns` on the wall clock.
    Steady {
        origin_ns: u64,
        wall_start_unix_ns: u64,
    },
    /// The simulator's time: log time = simulated time since the start (ns).
    Simulated,
}

impl Clock {
    /// The steady clock's reading `origin_ns` and the wall clock at the same instant.
    pub fn steady(origin_ns: u64) -> Clock {
        let now_mono = crate::rt::monotonic_ns();
        let now_wall = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        Clock::Steady {
            origin_ns,
            wall_start_unix_ns: now_wall.saturating_sub(now_mono.saturating_sub(origin_ns)),
        }
    }

    fn origin_ns(&self) -> u64 {
        match self {
            Clock::Steady { origin_ns, .. } => *origin_ns,
            Clock::Simulated => 0,
        }
    }

    fn metadata(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        match self {
            Clock::Steady {
                origin_ns,
                wall_start_unix_ns,
            } => {
                m.insert("clock".into(), "CLOCK_MONOTONIC".into());
                m.insert("clock_origin_ns".into(), origin_ns.to_string());
                m.insert("wall_start_unix_ns".into(), wall_start_unix_ns.to_string());
            }
            Clock::Simulated => {
                m.insert("clock".into(), "simulated".into());
                m.insert("clock_origin_ns".into(), "0".into());
            }
        }
        m
    }
}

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
    writer: &'a mut Writer<W>,
    side: &'a mut SideState,
    buf: &'a mut Vec<u8>,
    log_time: u64,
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
    channels: [u16; 4],
    sequence: [u32; 4],
}

/// One side's rows going into a recording.
pub struct Side<R: McapRow> {
    state: SideState,
    prev: Option<R>,
}

/// An MCAP recording being written.
pub struct McapRecording<W: Write + Seek> {
    writer: Writer<W>,
    origin_ns: u64,
    buf: Vec<u8>,
    messages: u64,
}

fn write_options() -> WriteOptions {
    WriteOptions::new()
        .compression(Some(Compression::Zstd))
        .chunk_size(Some(CHUNK_BYTES))
        .profile("")
        .library(concat!("teleop ", env!("CARGO_PKG_VERSION")))
}

impl<W: Write + Seek> McapRecording<W> {
    /// Starts a recording on `w` (the header is written at once).
    pub fn create(w: W) -> Result<McapRecording<W>, McapError> {
        Ok(McapRecording {
            writer: write_options().create(w)?,
            origin_ns: 0,
            buf: Vec::with_capacity(1024),
            messages: 0,
        })
    }

    /// The `run` metadata record: the clock, and `info` (role, pair, version…). Rows written
    /// after it take their log times from this clock.
    pub fn run_info(&mut self, clock: Clock, info: &[(&str, String)]) -> Result<(), McapError> {
        self.origin_ns = clock.origin_ns();
        let mut metadata = clock.metadata();
        metadata.insert(
            "tool".into(),
            concat!("teleop ", env!("CARGO_PKG_VERSION")).into(),
        );
        for (k, v) in info {
            metadata.insert((*k).into(), v.clone());
        }
        self.writer.write_metadata(&Metadata {
            name: "run".into(),
            metadata,
        })
    }

    pub fn attach(&mut self, a: &Attachment) -> Result<(), McapError> {
        self.writer.attach(&mcap::Attachment {
            log_time: self.origin_ns,
            create_time: self.origin_ns,
            name: a.name.clone(),
            media_type: a.media_type.clone(),
            data: Cow::Borrowed(&a.data),
        })
    }

    /// Adds the channels (and schemas) of side `R`.
    pub fn side<R: McapRow>(&mut self) -> Result<Side<R>, McapError> {
        let mut channels = [0u16; 4];
        for (k, (name, schema)) in R::schemas().iter().enumerate() {
            let data =
                serde_json::to_vec(schema).map_err(|e| McapError::Io(std::io::Error::other(e)))?;
            let schema_id = self.writer.add_schema(name, "jsonschema", &data)?;
            channels[k] = self.writer.add_channel(
                schema_id,
                &format!("/{}/{}", R::SIDE, GROUPS[k]),
                "json",
                &BTreeMap::new(),
            )?;
        }
        Ok(Side {
            state: SideState {
                channels,
                sequence: [0; 4],
            },
            prev: None,
        })
    }

    /// Writes one row's messages.
    pub fn row<R: McapRow + Copy>(&mut self, side: &mut Side<R>, row: &R) -> Result<(), McapError> {
        let t = row.t_s();
        let log_time = self.origin_ns + if t > 0.0 { (t * 1e9).round() as u64 } else { 0 };
        let before: u32 = side.state.sequence.iter().sum();
        let mut sink = GroupSink {
            writer: &mut self.writer,
            side: &mut side.state,
            buf: &mut self.buf,
            log_time,
        };
        row.write_groups(side.prev.as_ref(), &mut sink)?;
        let after: u32 = side.state.sequence.iter().sum();
        self.messages += u64::from(after.wrapping_sub(before));
        side.prev = Some(*row);
        Ok(())
    }

    /// Closes the open chunk and flushes the file: a crash after this leaves everything so far
    /// readable.
    pub fn end_chunk(&mut self) -> Result<(), McapError> {
        self.writer.flush()
    }

    /// Messages written so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Writes the summary and footer, and hands back the output.
    pub fn finish(mut self) -> Result<W, McapError> {
        self.writer.finish()?;
        Ok(self.writer.into_inner())
    }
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

/// Writes the simulator's run (both sides, simulated time) to `w`, with `attachments`.
pub fn write_sim<W: Write + Seek>(
    w: W,
    slave: &[SlaveRecord],
    master: &[MasterRecord],
    info: &[(&str, String)],
    attachments: &[Attachment],
) -> Result<W, McapError> {
    let mut rec = McapRecording::create(w)?;
    rec.run_info(Clock::Simulated, info)?;
    for a in attachments {
        rec.attach(a)?;
    }
    let mut s = rec.side::<SlaveRecord>()?;
    let mut m = rec.side::<MasterRecord>()?;
    // Both sides in time order (log times monotone across the file).
    let (mut i, mut j) = (0, 0);
    while i < slave.len() || j < master.len() {
        let take_slave = j >= master.len() || (i < slave.len() && slave[i].t_s <= master[j].t_s);
        if take_slave {
            rec.row(&mut s, &slave[i])?;
            i += 1;
        } else {
            rec.row(&mut m, &master[j])?;
            j += 1;
        }
    }
    rec.finish()
}

/// Joins complete MCAP files (the nodes' recordings) into `output`: every channel, messages in
/// log-time order, each file's metadata records and attachments, the names prefixed with the
/// file's stem (`slave/config.toml`). Returns the messages written.
pub fn merge(inputs: &[&Path], output: &Path) -> Result<u64, String> {
    let bufs = inputs
        .iter()
        .map(|p| std::fs::read(p).map_err(|e| format!("{}: {e}", p.display())))
        .collect::<Result<Vec<_>, _>>()?;
    let file = std::fs::File::create(output).map_err(|e| format!("{}: {e}", output.display()))?;
    let mut w = write_options()
        .create(std::io::BufWriter::new(file))
        .map_err(|e| format!("{}: {e}", output.display()))?;
    let mut streams = Vec::new();
    for (p, buf) in inputs.iter().zip(&bufs) {
        let name = |e: McapError| format!("{}: {e}", p.display());
        let stem = p
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let summary = mcap::Summary::read(buf)
            .map_err(name)?
            .ok_or_else(|| format!("{}: no summary (not a completed recording)", p.display()))?;
        for idx in &summary.metadata_indexes {
            let mut m = mcap::read::metadata(buf, idx).map_err(name)?;
            m.metadata.insert("file".into(), stem.clone());
            m.name = format!("{stem}/{}", m.name);
            w.write_metadata(&m).map_err(name)?;
        }
        for idx in &summary.attachment_indexes {
            let a = mcap::read::attachment(buf, idx).map_err(name)?;
            w.attach(&mcap::Attachment {
                name: format!("{stem}/{}", a.name),
                ..a
            })
            .map_err(name)?;
        }
        streams.push(mcap::MessageStream::new(buf).map_err(name)?.peekable());
    }
    let mut ids: BTreeMap<(usize, u16), u16> = BTreeMap::new();
    let mut written = 0u64;
    loop {
        // The stream whose next message is earliest.
        let mut best: Option<(usize, u64)> = None;
        for (k, s) in streams.iter_mut().enumerate() {
            match s.peek() {
                Some(Ok(m)) if best.is_none_or(|(_, t)| m.log_time < t) => {
                    best = Some((k, m.log_time))
                }
                Some(Err(_)) => best = Some((k, 0)),
                _ => {}
            }
        }
        let Some((k, _)) = best else { break };
        let m = match streams[k].next() {
            Some(Ok(m)) => m,
            Some(Err(e)) => return Err(format!("{}: {e}", inputs[k].display())),
            None => continue,
        };
        let id = match ids.get(&(k, m.channel.id)) {
            Some(id) => *id,
            None => {
                let schema_id = match &m.channel.schema {
                    Some(s) => w
                        .add_schema(&s.name, &s.encoding, &s.data)
                        .map_err(|e| e.to_string())?,
                    None => 0,
                };
                let id = w
                    .add_channel(
                        schema_id,
                        &m.channel.topic,
                        &m.channel.message_encoding,
                        &m.channel.metadata,
                    )
                    .map_err(|e| e.to_string())?;
                ids.insert((k, m.channel.id), id);
                id
            }
        };
        w.write_to_known_channel(
            &MessageHeader {
                channel_id: id,
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
            },
            &m.data,
        )
        .map_err(|e| format!("{}: {e}", output.display()))?;
        written += 1;
    }
    w.finish()
        .map_err(|e| format!("{}: {e}", output.display()))?;
    let mut out = w.into_inner();
    out.flush()
        .map_err(|e| format!("{}: {e}", output.display()))?;
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    fn slave_rows(n: usize) -> Vec<SlaveRecord> {
        (0..n)
            .map(|k| SlaveRecord {
                t_s: k as f64 * 1e-3,
                mode: if k < n / 2 { 0 } else { 2 },
                x_s_um: k as f64,
                rtt_s: if k < 3 { f64::NAN } else { 0.002 },
                peer_age_s: f64::NAN,
                misses: (k / 100) as u64,
                ..Default::default()
            })
            .collect()
    }

    #[test]
    fn a_recording_has_four_channels_per_side_with_json_schemas_and_monotone_times() {
        let slave = slave_rows(500);
        let master: Vec<MasterRecord> = (0..400)
            .map(|k| MasterRecord {
                t_s: k as f64 * 1.25e-3,
                feedback: if k > 100 { 1.0 } else { 0.0 },
                ..Default::default()
            })
            .collect();
        let cfg = Attachment::text("config.toml", "application/toml", "x = 1\n".into());
        let bytes = write_sim(
            Cursor::new(Vec::new()),
            &slave,
            &master,
            &[("role", "sim".into())],
            &[cfg],
        )
        .unwrap()
        .into_inner();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let mut topics: Vec<_> = summary.channels.values().map(|c| c.topic.clone()).collect();
        topics.sort();
        assert_eq!(
            topics,
            [
                "/master/events",
                "/master/link",
                "/master/loop",
                "/master/state",
                "/slave/events",
                "/slave/link",
                "/slave/loop",
                "/slave/state"
            ]
        );
        for c in summary.channels.values() {
            let s = c.schema.as_ref().unwrap();
            assert_eq!(
                (s.encoding.as_str(), c.message_encoding.as_str()),
                ("jsonschema", "json")
            );
            let schema: serde_json::Value = serde_json::from_slice(&s.data).unwrap();
            assert!(schema["properties"]["t_s"].is_object(), "{schema}");
        }
        let mut counts = BTreeMap::<String, usize>::new();
        let mut last = 0;
        let mut first_rtt = None;
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            assert!(m.log_time >= last, "log times go forward");
            last = m.log_time;
            *counts.entry(m.channel.topic.clone()).or_default() += 1;
            if m.channel.topic == "/slave/link" && first_rtt.is_none() {
                first_rtt = Some(serde_json::from_slice::<serde_json::Value>(&m.data).unwrap());
            }
        }
        assert_eq!(counts["/slave/state"], 500);
        assert_eq!(counts["/slave/link"], 500);
        assert_eq!(counts["/master/loop"], 400);
        // The first row and one change each: waiting → engaged, feedback off → on.
        assert_eq!(counts["/slave/events"], 2);
        assert_eq!(counts["/master/events"], 3);
        assert!(
            first_rtt.unwrap()["rtt_s"].is_null(),
            "NaN is recorded as null"
        );
        assert_eq!(summary.attachment_indexes.len(), 1);
        assert_eq!(summary.attachment_indexes[0].name, "config.toml");
    }

    /// A file cut inside the chunk after a closed one (as by a crash mid-chunk) still streams
    /// every message of the chunks before the cut.
    #[test]
    fn a_file_cut_after_a_chunk_reads_up_to_that_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cut.mcap");
        let slave = slave_rows(3000);
        let mut rec = McapRecording::create(std::fs::File::create(&path).unwrap()).unwrap();
        rec.run_info(Clock::Simulated, &[]).unwrap();
        let mut side = rec.side::<SlaveRecord>().unwrap();
        let mut closed = 0;
        for (k, r) in slave.iter().enumerate() {
            rec.row(&mut side, r).unwrap();
            if k == 1999 {
                rec.end_chunk().unwrap();
                closed = std::fs::metadata(&path).unwrap().len();
            }
        }
        rec.end_chunk().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.len() as u64 > closed + 1000);
        // Cut inside the next chunk.
        let cut = &bytes[..closed as usize + 40];
        let mut states = 0;
        for m in mcap::MessageStream::new(cut).unwrap() {
            match m {
                Ok(m) if m.channel.topic == "/slave/state" => states += 1,
                Ok(_) => {}
                Err(_) => break,
            }
        }
        assert_eq!(states, 2000);
    }
}
