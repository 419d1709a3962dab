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
    handle: Option<JoinHandle<Written>>,
    dropped: Arc<AtomicU64>,
}

/// Opens `path` (created or truncated), writes the header, and starts the writer.
pub fn start<R: Row>(path: &Path, capacity: usize) -> std::io::Result<(RecordSink<R>, Recorder)> {
    let file = File::create(path)?;
    let (producer, consumer) = rtrb::RingBuffer::<R>::new(capacity.max(1024));
    let stop = Arc::new(AtomicBool::new(false));
    let dropped = Arc::new(AtomicU64::new(0));
    let stop2 = Arc::clone(&stop);
    let shown = path.display().to_string();
    let handle = std::thread::Builder::new()
        .name("recorder".into())
        .spawn(move || write_rows::<R>(file, consumer, &stop2, &shown))?;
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

/// What the writer thread did.
struct Written {
    rows: u64,
    lost_rows: u64,
    error: Option<String>,
}

/// The writer thread: rows to the file until `stop` and the ring is empty. A write error (a
/// full disk) ends the file there, is logged once, and the rows that keep coming are drained
/// and counted as lost, so the control loop never notices.
fn write_rows<R: Row>(
    file: File,
    mut consumer: rtrb::Consumer<R>,
    stop: &AtomicBool,
    path: &str,
) -> Written {
    let mut done = Written {
        rows: 0,
        lost_rows: 0,
        error: None,
    };
    let mut w = None;
    let fail = |done: &mut Written, e: &dyn std::fmt::Display| {
        let msg = format!("{path}: {e}");
        tracing::error!("recording stopped, the run goes on: {msg}");
        done.error = Some(msg);
    };
    let mut out = BufWriter::with_capacity(1 << 20, file);
    match writeln!(out, "{}", recording::header::<R>()) {
        Ok(()) => w = Some(recording::row_writer(out)),
        Err(e) => fail(&mut done, &e),
    }
    let mut last_flush = Instant::now();
    loop {
        let stopping = stop.load(Ordering::Acquire);
        let mut any = false;
        while let Ok(row) = consumer.pop() {
            any = true;
            match w.as_mut().map(|w| w.serialize(row)) {
                Some(Ok(())) => done.rows += 1,
                Some(Err(e)) => {
                    fail(&mut done, &e);
                    w = None;
                    done.lost_rows += 1;
                }
                None => done.lost_rows += 1,
            }
        }
        if last_flush.elapsed() > Duration::from_secs(1) {
            if let Some(Err(e)) = w.as_mut().map(|w| w.flush()) {
                fail(&mut done, &e);
                w = None;
            }
            last_flush = Instant::now();
        }
        if stopping && consumer.is_empty() {
            break;
        }
        if !any {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    if let Some(w) = w {
        let closed = w
            .into_inner()
            .map_err(|e| e.to_string())
            .and_then(|b| b.into_inner().map_err(|e| e.error().to_string()))
            .and_then(|f| f.sync_all().map_err(|e| e.to_string()));
        if let Err(e) = closed {
            fail(&mut done, &e);
        }
    }
    done
}

/// What a finished recording holds.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RecordingSummary {
    pub path: String,
    /// Rows written; the file holds exactly these when `complete`.
    pub rows: u64,
    /// Rows the control loop could not queue (the writer fell behind).
    pub dropped_rows: u64,
    /// Rows that came after a write error, not written.
    pub lost_rows: u64,
    /// Every row reached the file and it was synced.
    pub complete: bool,
    pub error: Option<String>,
}

impl Recorder {
    /// Drains what is queued, flushes, syncs and closes the file.
    pub fn finish(mut self) -> RecordingSummary {
        self.stop.store(true, Ordering::Release);
        let done = match self.handle.take().map(|h| h.join()) {
            Some(Ok(done)) => done,
            Some(Err(_)) => Written {
                rows: 0,
                lost_rows: 0,
                error: Some("the recorder thread panicked".into()),
            },
            None => Written {
                rows: 0,
                lost_rows: 0,
                error: None,
            },
        };
        let dropped_rows = self.dropped.load(Ordering::Relaxed);
        RecordingSummary {
            path: self.path.display().to_string(),
            rows: done.rows,
            dropped_rows,
            lost_rows: done.lost_rows,
            complete: done.error.is_none() && dropped_rows == 0,
            error: done.error,
        }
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
        let s = rec.finish();
        assert_eq!((s.rows, s.dropped_rows, s.complete), (3000, 0, true));
        let rows = parse_slave(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(rows.len(), 3000);
        assert_eq!(rows[2999].t_s, 2999.0);
    }

    /// A full disk (/dev/full): the writer stops at the first error, logs it, and the rows that
    /// keep coming are drained and counted as lost; pushing never blocks.
    #[test]
    fn a_full_disk_ends_the_recording_and_the_loop_goes_on() {
        let path = Path::new("/dev/full");
        if !path.exists() {
            return;
        }
        let (mut sink, rec) = start::<SlaveRecord>(path, 1024).unwrap();
        for k in 0..100_000 {
            sink.push(SlaveRecord {
                t_s: k as f64,
                ..Default::default()
            });
            if k % 1000 == 0 {
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        let s = rec.finish();
        assert!(!s.complete);
        let e = s.error.unwrap();
        assert!(
            e.contains("/dev/full") && e.contains("No space left"),
            "{e}"
        );
        assert_eq!(s.rows + s.lost_rows + s.dropped_rows, 100_000);
    }
}
