//! The MCAP writer: a chunked, zstd-compressed recording with the run's clock in its `run`
//! metadata, its attachments, and each side's rows as messages; the simulator's whole run.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::{Seek, Write};

use mcap::records::Metadata;
use mcap::{Compression, McapError, WriteOptions, Writer};
use teleop_common::recording::{MasterRecord, SlaveRecord};

use super::channels::{GroupSink, McapRow, SideState, GROUPS};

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

pub(super) fn write_options() -> WriteOptions {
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
