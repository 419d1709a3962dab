//! Recording off the control loop: the loop pushes fixed-size rows into a lock-free ring, one
//! writer thread writes them to every file asked for: CSV (`teleop_common::recording`: serde
//! through the `csv` crate) and MCAP (`crate::mcap_record`). Each file is flushed every second
//! (MCAP: its chunk closed, so a killed process leaves it readable up to there) and completed
//! (flushed and synced; MCAP: summary and footer) when the recorder stops, so a recording
//! survives SIGINT/SIGTERM whole.
//!
//! No file is touched before every one is open, and none is replaced before the run starts:
//! each recording is written to a new file in its target's folder, unnamed until placed
//! (`O_TMPFILE`, so a killed process leaves nothing behind; a named temporary file where the
//! file system has no unnamed ones; a device such as /dev/full is written in place), and
//! all of them are put in their targets' places together
//! when the first row arrives (or, if none does, when the recorder stops). A bad second
//! `--record` path then leaves the first file as it was, while from the first row on the rows
//! go to the file under its own name, so a failure mid-run (disk full: the recording is kept,
//! marked incomplete) or a kill (MCAP: readable up to its last chunk) loses nothing written.

mod csv_file;
mod mcap_file;
mod output;
mod ring;
mod run_info;
mod staging;

use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub use ring::{RecordSink, Row};
pub use run_info::RunInfo;

use output::Output;
use staging::{stage, Place};

/// The writer thread.
pub struct Recorder {
    paths: Vec<PathBuf>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<Written>>,
    dropped: Arc<AtomicU64>,
}

/// The format a path records in: MCAP for `.mcap`, CSV otherwise.
pub fn is_mcap(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("mcap"))
}

/// Opens every path (`.mcap` as MCAP, anything else as CSV; each staged beside its target, see
/// the module's comment), writes the headers, and starts the one writer thread that writes
/// every row to all of them. An error names the path; no target has been touched then.
pub fn start<R: Row>(
    paths: &[PathBuf],
    capacity: usize,
    run: RunInfo,
) -> std::io::Result<(RecordSink<R>, Recorder)> {
    let mut outputs = Vec::new();
    let mut staged = Vec::new();
    for p in paths {
        let shown = p.display().to_string();
        let (file, place) = stage(p).map_err(|e| {
            let why = teleop_common::exit::io_message(&e);
            std::io::Error::new(e.kind(), format!("{shown}: {why}"))
        })?;
        staged.push(place);
        let out = BufWriter::with_capacity(1 << 20, file);
        outputs.push(if is_mcap(p) {
            Output::mcap(out, &run, &shown)
        } else {
            Output::csv(out, &shown)
        });
    }
    let (mut producer, mut consumer) = rtrb::RingBuffer::<R>::new(capacity.max(1024));
    crate::rt::prefault_ring(&mut producer, &mut consumer, R::default);
    let stop = Arc::new(AtomicBool::new(false));
    let dropped = Arc::new(AtomicU64::new(0));
    let origin_ns = Arc::new(AtomicU64::new(0));
    let stop2 = Arc::clone(&stop);
    let origin2 = Arc::clone(&origin_ns);
    let handle = std::thread::Builder::new()
        .name("recorder".into())
        .spawn(move || write_rows::<R>(outputs, staged, consumer, &stop2, &origin2, &run))?;
    Ok((
        RecordSink {
            producer: Some(producer),
            dropped: Arc::clone(&dropped),
            origin_ns,
        },
        Recorder {
            paths: paths.to_vec(),
            stop,
            handle: Some(handle),
            dropped,
        },
    ))
}

/// Puts every staged file in its target's place, once: an output whose placing fails ends
/// there (as a write error would).
fn place_all<R: Row>(outputs: &mut [Output<R>], staged: &mut [Place]) {
    for (o, place) in outputs.iter_mut().zip(staged.iter_mut()) {
        if let Err(e) = place.place() {
            o.check(Err(e));
        }
    }
}

/// What the writer thread did.
struct Written {
    rows: u64,
    lost_rows: u64,
    mcap_messages: Option<u64>,
    error: Option<String>,
}

/// The writer thread: rows to the files until `stop` and the ring is empty. A write error (a
/// full disk) ends that file there, is logged once, and the rows that keep coming are drained
/// and counted as lost, so the control loop never notices.
fn write_rows<R: Row>(
    mut outputs: Vec<Output<R>>,
    mut staged: Vec<Place>,
    mut consumer: rtrb::Consumer<R>,
    stop: &AtomicBool,
    origin_ns: &AtomicU64,
    run: &RunInfo,
) -> Written {
    let mut done = Written {
        rows: 0,
        lost_rows: 0,
        mcap_messages: None,
        error: None,
    };
    let mut last_flush = Instant::now();
    loop {
        let stopping = stop.load(Ordering::Acquire);
        let mut any = false;
        while let Ok(row) = consumer.pop() {
            if !any {
                // The run has started: the recordings replace their targets now.
                place_all(&mut outputs, &mut staged);
            }
            any = true;
            let origin = origin_ns.load(Ordering::Relaxed);
            let mut all = true;
            for o in outputs.iter_mut() {
                all &= o.write(&row, origin, run);
            }
            if all {
                done.rows += 1;
            } else {
                done.lost_rows += 1;
            }
        }
        if last_flush.elapsed() > Duration::from_secs(1) {
            for o in outputs.iter_mut() {
                o.flush();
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
    place_all(&mut outputs, &mut staged);
    let origin = origin_ns.load(Ordering::Relaxed);
    for o in outputs {
        let (error, messages) = o.close(origin, run);
        if let Some(n) = messages {
            *done.mcap_messages.get_or_insert(0) += n;
        }
        if done.error.is_none() {
            done.error = error;
        }
    }
    done
}

/// What a finished recording holds.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RecordingSummary {
    /// The first file (CSV or MCAP), and all of them.
    pub path: String,
    pub files: Vec<String>,
    /// Rows written; the file holds exactly these when `complete`.
    pub rows: u64,
    /// Rows the control loop could not queue (the writer fell behind).
    pub dropped_rows: u64,
    /// Rows that came after a write error, not written.
    pub lost_rows: u64,
    /// Messages in the MCAP file(s): one per channel of a row's signal groups, and the events.
    pub mcap_messages: Option<u64>,
    /// Every row reached every file and they were synced.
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
                mcap_messages: None,
                error: Some("the recorder thread panicked".into()),
            },
            None => Written {
                rows: 0,
                lost_rows: 0,
                mcap_messages: None,
                error: None,
            },
        };
        let dropped_rows = self.dropped.load(Ordering::Relaxed);
        RecordingSummary {
            path: self
                .paths
                .first()
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
            files: self.paths.iter().map(|p| p.display().to_string()).collect(),
            rows: done.rows,
            mcap_messages: done.mcap_messages,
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
    use crate::mcap_record::Attachment;
    use teleop_common::recording::{parse_slave, SlaveRecord};

    #[test]
    fn every_pushed_row_is_in_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.csv");
        let (mut sink, rec) =
            start::<SlaveRecord>(std::slice::from_ref(&path), 4096, RunInfo::default()).unwrap();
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

    /// One ring, two files: the MCAP file holds a state, a link and a loop message per CSV
    /// row, the configuration attached and the clock origin in its metadata.
    #[test]
    fn csv_and_mcap_from_the_same_rows() {
        let dir = tempfile::tempdir().unwrap();
        let (csv_path, mcap_path) = (dir.path().join("r.csv"), dir.path().join("r.mcap"));
        let run = RunInfo {
            info: vec![("role", "slave".into())],
            attachments: vec![Attachment::text(
                "config.toml",
                "application/toml",
                "a = 1\n".into(),
            )],
        };
        let (mut sink, rec) =
            start::<SlaveRecord>(&[csv_path.clone(), mcap_path.clone()], 4096, run).unwrap();
        sink.set_origin(5_000_000_000);
        for k in 0..2500 {
            sink.push(SlaveRecord {
                t_s: k as f64 * 1e-3,
                ..Default::default()
            });
            if k % 500 == 0 {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        drop(sink);
        let s = rec.finish();
        assert!(s.complete, "{s:?}");
        assert_eq!(s.rows, 2500);
        // Three messages a row and the first row's mode event.
        assert_eq!(s.mcap_messages, Some(3 * 2500 + 1));
        assert_eq!(
            parse_slave(&std::fs::read_to_string(&csv_path).unwrap())
                .unwrap()
                .len(),
            2500
        );
        let bytes = std::fs::read(&mcap_path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert_eq!(summary.stats.as_ref().unwrap().message_count, 3 * 2500 + 1);
        let meta = mcap::read::metadata(&bytes, &summary.metadata_indexes[0]).unwrap();
        assert_eq!(meta.metadata["clock_origin_ns"], "5000000000");
        assert_eq!(meta.metadata["role"], "slave");
        let first = mcap::MessageStream::new(&bytes)
            .unwrap()
            .next()
            .unwrap()
            .unwrap();
        assert_eq!(first.log_time, 5_000_000_000);
        assert_eq!(summary.attachment_indexes[0].name, "config.toml");
    }

    /// A path that cannot be opened fails the start before any file is touched: the first,
    /// existing file keeps its contents (it was truncated to a header) and no temporary file
    /// is left behind; the error names the path given.
    #[test]
    fn a_bad_second_path_leaves_the_first_file_as_it_was() {
        let dir = tempfile::tempdir().unwrap();
        let old = dir.path().join("old.csv");
        std::fs::write(&old, "precious,data\n1,2\n").unwrap();
        let bad = dir.path().join("no-such-folder/x.csv");
        let e = start::<SlaveRecord>(&[old.clone(), bad.clone()], 1024, RunInfo::default())
            .err()
            .unwrap()
            .to_string();
        assert!(e.starts_with(&bad.display().to_string()), "{e}");
        assert!(!e.contains(".rec"), "the temporary file is named: {e}");
        assert_eq!(
            std::fs::read_to_string(&old).unwrap(),
            "precious,data\n1,2\n"
        );
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    /// An existing file is replaced when the run's first row arrives, not when the recorder
    /// opens it, and keeps its permissions.
    #[test]
    fn an_existing_file_is_replaced_when_the_first_row_arrives() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.csv");
        std::fs::write(&path, "old\n").unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o640)).unwrap();
        let (mut sink, rec) =
            start::<SlaveRecord>(std::slice::from_ref(&path), 1024, RunInfo::default()).unwrap();
        std::thread::sleep(Duration::from_millis(30));
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "old\n");
        // The new file has no name yet: a process killed now leaves the folder as it was.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        sink.push(SlaveRecord::default());
        let s = rec.finish();
        assert!(s.complete && s.rows == 1, "{s:?}");
        assert_eq!(
            parse_slave(&std::fs::read_to_string(&path).unwrap())
                .unwrap()
                .len(),
            1
        );
        let mode = std::fs::metadata(&path).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o640);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    /// A `--record` that is a symbolic link records into the file it points to, a dangling
    /// one too (a `latest.csv` pointing at the next run's file): the link stays a link.
    #[test]
    fn a_symbolic_link_records_into_its_file_and_stays() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("runs")).unwrap();
        let (live, dangling) = (dir.path().join("live.csv"), dir.path().join("latest.csv"));
        std::fs::write(dir.path().join("runs/a.csv"), "old\n").unwrap();
        std::os::unix::fs::symlink("runs/a.csv", &live).unwrap();
        std::os::unix::fs::symlink("runs/b.csv", &dangling).unwrap();
        let (mut sink, rec) =
            start::<SlaveRecord>(&[live.clone(), dangling.clone()], 1024, RunInfo::default())
                .unwrap();
        sink.push(SlaveRecord::default());
        let s = rec.finish();
        assert!(s.complete && s.rows == 1, "{s:?}");
        for (link, file) in [(&live, "runs/a.csv"), (&dangling, "runs/b.csv")] {
            let meta = std::fs::symlink_metadata(link).unwrap();
            assert!(
                meta.file_type().is_symlink(),
                "{} was replaced",
                link.display()
            );
            let text = std::fs::read_to_string(dir.path().join(file)).unwrap();
            assert_eq!(parse_slave(&text).unwrap().len(), 1, "{file}");
        }
        assert_eq!(
            std::fs::read_dir(dir.path().join("runs")).unwrap().count(),
            2
        );
    }

    /// A full disk (/dev/full): the writer stops at the first error, logs it, and the rows that
    /// keep coming are drained and counted as lost; pushing never blocks.
    #[test]
    fn a_full_disk_ends_the_recording_and_the_loop_goes_on() {
        let path = Path::new("/dev/full");
        if !path.exists() {
            return;
        }
        let (mut sink, rec) =
            start::<SlaveRecord>(&[path.to_path_buf()], 1024, RunInfo::default()).unwrap();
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
