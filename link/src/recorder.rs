//! Recording off the control loop: the loop pushes fixed-size rows into a lock-free ring, a
//! writer thread writes them as CSV (`teleop_common::recording`: serde through the `csv`
//! crate). The file is flushed every second and completed (flushed and synced) when the
//! recorder stops, so a recording survives SIGINT/SIGTERM whole.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;
use teleop_common::recording;

/// A row a recorder can write: plain numbers, serialised by field name.
pub trait Row: Copy + Send + Serialize + Default + 'static {}

impl<R: Copy + Send + Serialize + Default + 'static> Row for R {}

/// The loop's end: pushing never blocks; a full ring drops the row and counts it.
pub struct RecordSink<R: Row> {
    producer: Option<rtrb::Producer<R>>,
    dropped: Arc<AtomicU64>,
}

impl<R: Row> RecordSink<R> {
    /// A sink that records nothing (no `--record` given).
    pub fn none() -> RecordSink<R> {
        RecordSink {
            producer: None,
            dropped: Arc::new(AtomicU64::new(0)),
        }
    }

    #[inline]
    pub fn push(&mut self, row: R) {
        if let Some(p) = self.producer.as_mut() {
            if p.push(row).is_err() {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// The writer thread.
pub struct Recorder {
    path: PathBuf,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<std::io::Result<u64>>>,
    dropped: Arc<AtomicU64>,
}

/// Opens `path` (created or truncated), writes the header, and starts the writer.
pub fn start<R: Row>(path: &Path, capacity: usize) -> std::io::Result<(RecordSink<R>, Recorder)> {
    let file = File::create(path)?;
    let (producer, mut consumer) = rtrb::RingBuffer::<R>::new(capacity.max(1024));
    let stop = Arc::new(AtomicBool::new(false));
    let dropped = Arc::new(AtomicU64::new(0));
    let stop2 = Arc::clone(&stop);
    let handle = std::thread::Builder::new()
        .name("recorder".into())
        .spawn(move || {
            let mut out = BufWriter::with_capacity(1 << 20, file);
            writeln!(out, "{}", recording::header::<R>())?;
            let mut w = recording::row_writer(out);
            let mut rows = 0u64;
            let mut last_flush = Instant::now();
            loop {
                let stopping = stop2.load(Ordering::Acquire);
                let mut any = false;
                while let Ok(row) = consumer.pop() {
                    w.serialize(row).map_err(std::io::Error::other)?;
                    rows += 1;
                    any = true;
                }
                if last_flush.elapsed() > Duration::from_secs(1) {
                    w.flush()?;
                    last_flush = Instant::now();
                }
                if stopping && consumer.is_empty() {
                    break;
                }
                if !any {
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
            w.flush()?;
            let file = w
                .into_inner()
                .map_err(|e| std::io::Error::other(e.to_string()))?
                .into_inner()
                .map_err(|e| e.into_error())?;
            file.sync_all()?;
            Ok(rows)
        })?;
    Ok((
        RecordSink {
            producer: Some(producer),
            dropped: Arc::clone(&dropped),
        },
        Recorder {
            path: path.to_path_buf(),
            stop,
            handle: Some(handle),
            dropped,
        },
    ))
}

/// What a finished recording holds.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RecordingSummary {
    pub path: String,
    pub rows: u64,
    pub dropped_rows: u64,
}

impl Recorder {
    /// Drains what is queued, flushes, syncs and closes the file.
    pub fn finish(mut self) -> std::io::Result<RecordingSummary> {
        self.stop.store(true, Ordering::Release);
        let rows = match self.handle.take() {
            Some(h) => h
                .join()
                .map_err(|_| std::io::Error::other("recorder thread panicked"))??,
            None => 0,
        };
        Ok(RecordingSummary {
            path: self.path.display().to_string(),
            rows,
            dropped_rows: self.dropped.load(Ordering::Relaxed),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_common::recording::{parse_slave, SlaveRecord};

    #[test]
    fn every_pushed_row_is_in_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.csv");
        let (mut sink, rec) = start::<SlaveRecord>(&path, 4096).unwrap();
        for k in 0..3000 {
            sink.push(SlaveRecord {
                t_s: k as f64,
                ..Default::default()
            });
            if k % 1000 == 0 {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        let s = rec.finish().unwrap();
        assert_eq!((s.rows, s.dropped_rows), (3000, 0));
        let rows = parse_slave(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(rows.len(), 3000);
        assert_eq!(rows[2999].t_s, 2999.0);
    }
}
