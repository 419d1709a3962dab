//! The join of the nodes' MCAP files into one (`teleop demo`'s `run.mcap`).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use mcap::records::MessageHeader;
use mcap::McapError;

use super::writer::write_options;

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
