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

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;
use teleop_common::recording;

use crate::mcap_record::{Attachment, Clock, McapRecording, McapRow, Side};

/// A row a recorder can write: plain numbers, serialised by field name (CSV) and split into
/// the side's channels (MCAP).
pub trait Row: Copy + Send + Serialize + Default + McapRow + 'static {}

impl<R: Copy + Send + Serialize + Default + McapRow + 'static> Row for R {}

/// The loop's end: pushing never blocks; a full ring drops the row and counts it.
pub struct RecordSink<R: Row> {
    producer: Option<rtrb::Producer<R>>,
    dropped: Arc<AtomicU64>,
    origin_ns: Arc<AtomicU64>,
}

impl<R: Row> RecordSink<R> {
    /// A sink that records nothing (no `--record` given).
    pub fn none() -> RecordSink<R> {
        RecordSink {
            producer: None,
            dropped: Arc::new(AtomicU64::new(0)),
            origin_ns: Arc::new(AtomicU64::new(0)),
        }
    }

    /// The steady clock's reading (CLOCK_MONOTONIC ns) the rows' `t_s` count from: set before
    /// the first push (the ring makes it visible to the writer with the first row).
    pub fn set_origin(&mut self, origin_ns: u64) {
        self.origin_ns.store(origin_ns, Ordering::Relaxed);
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
    paths: Vec<PathBuf>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<Written>>,
    dropped: Arc<AtomicU64>,
}

/// What an MCAP recording carries besides the rows: the `run` metadata's entries (role,
/// pair, …) and the attached files (configuration, calibration).
#[derive(Debug, Clone, Default)]
pub struct RunInfo {
    pub info: Vec<(&'static str, String)>,
    pub attachments: Vec<Attachment>,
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
    prefault(&mut producer, &mut consumer);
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

/// Where a staged recording goes when the run starts.
enum Place {
    /// Written in place (a device, a FIFO), or already placed.
    Itself,
    /// An unnamed file in the target's folder (Linux `O_TMPFILE`; a duplicate of the
    /// writer's descriptor): it gets a name only when placed, so a process killed before its
    /// first row leaves nothing behind.
    Unnamed(File, PathBuf),
    /// A named temporary file beside the target, where the folder's file system has no
    /// unnamed files.
    Named(tempfile::TempPath, PathBuf),
}

/// The file to write `path`'s recording to, and where to put it when the run starts: a new
/// file in the target's folder (an existing target's permissions kept; a symbolic link
/// followed, so the file it points to is replaced), or a device, FIFO or other non-regular
/// file itself, opened for writing as `File::create` would.
fn stage(path: &Path) -> std::io::Result<(File, Place)> {
    let target = crate::node::write_target(path);
    let existing = std::fs::metadata(&target).ok();
    if existing.as_ref().is_some_and(|m| !m.is_file()) {
        return Ok((File::options().write(true).open(&target)?, Place::Itself));
    }
    let dir = match target.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
    // Read too: a CSV cut back after a write error finds its last whole row.
    let unnamed = File::options()
        .read(true)
        .write(true)
        .custom_flags(libc::O_TMPFILE)
        .mode(0o666)
        .open(dir);
    let (file, place) = match unnamed.and_then(|f| Ok((f.try_clone()?, f))) {
        Ok((file, kept)) => (file, Place::Unnamed(kept, target)),
        Err(_) => {
            let tmp = tempfile::Builder::new()
                .prefix(".rec")
                .permissions(std::fs::Permissions::from_mode(0o666))
                .tempfile_in(dir)?;
            let (file, tmp_path) = tmp.into_parts();
            (file, Place::Named(tmp_path, target))
        }
    };
    if let Some(m) = existing {
        file.set_permissions(m.permissions())?;
    }
    Ok((file, place))
}

/// Gives an unnamed file a name beside `target` and renames it over `target`.
fn name_and_place(file: &File, target: &Path) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    let dir = target.parent().unwrap_or(Path::new("."));
    let fd = file.as_raw_fd();
    let mut last = std::io::Error::from(std::io::ErrorKind::AlreadyExists);
    for attempt in 0..16u32 {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        let name = dir.join(format!(".rec{}-{nanos:x}-{attempt}", std::process::id()));
        match link_descriptor(fd, &name) {
            Ok(()) => {
                return std::fs::rename(&name, target).inspect_err(|_| {
                    let _ = std::fs::remove_file(&name);
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => last = e,
            Err(e) => return Err(e),
        }
    }
    Err(last)
}

/// `linkat` of an open descriptor through `/proc/self/fd` (how `open(2)` says to name an
/// `O_TMPFILE` file without privileges); std's `hard_link` does not follow that link.
#[allow(unsafe_code)]
fn link_descriptor(fd: std::os::fd::RawFd, at: &Path) -> std::io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let from = std::ffi::CString::new(format!("/proc/self/fd/{fd}"))?;
    let to = std::ffi::CString::new(at.as_os_str().as_bytes())?;
    // SAFETY: both are valid NUL-terminated paths that outlive the call; linkat only reads them.
    let r = unsafe {
        libc::linkat(
            libc::AT_FDCWD,
            from.as_ptr(),
            libc::AT_FDCWD,
            to.as_ptr(),
            libc::AT_SYMLINK_FOLLOW,
        )
    };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Puts every staged file in its target's place, once: an output whose placing fails ends
/// there (as a write error would).
fn place_all<R: Row>(outputs: &mut [Output<R>], staged: &mut [Place]) {
    for (o, place) in outputs.iter_mut().zip(staged.iter_mut()) {
        match std::mem::replace(place, Place::Itself) {
            Place::Itself => {}
            Place::Unnamed(file, target) => {
                if let Err(e) = name_and_place(&file, &target) {
                    o.check(Err(e.to_string()));
                }
            }
            Place::Named(tmp, target) => {
                if let Err(e) = tmp.persist(&target) {
                    o.check(Err(e.error.to_string()));
                }
            }
        }
    }
}

/// Fills the ring once and empties it: every slot is written, so its pages are mapped before
/// the loop runs. Otherwise the loop's pushes touch the ring's pages for the first time for as
/// long as it takes to go round once (65 s at 1 kHz), a page fault every few dozen rows.
fn prefault<R: Row>(producer: &mut rtrb::Producer<R>, consumer: &mut rtrb::Consumer<R>) {
    while producer.push(R::default()).is_ok() {}
    while consumer.pop().is_ok() {}
}

/// What the writer thread did.
struct Written {
    rows: u64,
    lost_rows: u64,
    mcap_messages: Option<u64>,
    error: Option<String>,
}

/// An MCAP file being written, and the channels of its side.
type McapOut<R> = Box<(McapRecording<BufWriter<File>>, Side<R>)>;

/// One file being written; `None` once it failed.
enum Output<R: Row> {
    Csv {
        w: Option<Box<csv::Writer<BufWriter<File>>>>,
        path: String,
        /// The file again, and its length after the last flush that succeeded: a write error
        /// (a full disk) cuts it back to its last whole row ([`cut_to_last_row`]).
        file: Option<File>,
        good_len: u64,
    },
    Mcap {
        w: Option<McapOut<R>>,
        path: String,
        /// The `run` metadata (which needs the clock origin) is written with the first row.
        started: bool,
        messages: u64,
    },
    Failed {
        error: String,
    },
}

impl<R: Row> Output<R> {
    fn csv(mut out: BufWriter<File>, path: &str) -> Output<R> {
        // A device or FIFO is not cut back.
        let file = out
            .get_ref()
            .try_clone()
            .ok()
            .filter(|f| f.metadata().is_ok_and(|m| m.is_file()));
        // The header on disk at once: a cut never goes below it.
        match writeln!(out, "{}", recording::header::<R>()).and_then(|()| out.flush()) {
            Ok(()) => Output::Csv {
                good_len: file
                    .as_ref()
                    .and_then(|f| f.metadata().ok())
                    .map_or(0, |m| m.len()),
                w: Some(Box::new(recording::row_writer(out))),
                path: path.into(),
                file,
            },
            Err(e) => Output::failed(path, &e),
        }
    }

    fn mcap(out: BufWriter<File>, run: &RunInfo, path: &str) -> Output<R> {
        let opened = McapRecording::create(out).and_then(|mut m| {
            let side = m.side::<R>()?;
            for a in &run.attachments {
                m.attach(a)?;
            }
            Ok(Box::new((m, side)))
        });
        match opened {
            Ok(w) => Output::Mcap {
                w: Some(w),
                path: path.into(),
                started: false,
                messages: 0,
            },
            Err(e) => Output::failed(path, &e),
        }
    }

    fn failed(path: &str, e: &dyn std::fmt::Display) -> Output<R> {
        let error = format!("{path}: {e}");
        tracing::error!("recording stopped, the run goes on: {error}");
        Output::Failed { error }
    }

    /// Writes one row; false if this output has failed (now or before).
    fn write(&mut self, row: &R, origin_ns: u64, run: &RunInfo) -> bool {
        let result = match self {
            Output::Csv { w: Some(w), .. } => w.serialize(row).map_err(|e| e.to_string()),
            Output::Mcap {
                w: Some(w),
                started,
                ..
            } => {
                let (m, side) = &mut **w;
                let begun = if *started {
                    Ok(())
                } else {
                    *started = true;
                    m.run_info(Clock::steady(origin_ns), &run.info)
                };
                begun
                    .and_then(|()| m.row(side, row))
                    .map_err(|e| e.to_string())
            }
            _ => return false,
        };
        self.check(result)
    }

    /// Flushes (MCAP: closes the chunk, so a crash keeps everything so far).
    fn flush(&mut self) {
        let result = match self {
            Output::Csv {
                w: Some(w),
                file,
                good_len,
                ..
            } => w.flush().map_err(|e| e.to_string()).inspect(|()| {
                if let Some(len) = file.as_ref().and_then(|f| f.metadata().ok()) {
                    *good_len = len.len();
                }
            }),
            Output::Mcap { w: Some(w), .. } => w.0.end_chunk().map_err(|e| e.to_string()),
            _ => return,
        };
        self.check(result);
    }

    fn check(&mut self, result: Result<(), String>) -> bool {
        match result {
            Ok(()) => true,
            Err(e) => {
                if let Output::Csv {
                    w,
                    file: Some(f),
                    good_len,
                    ..
                } = self
                {
                    // The writers first: dropping them flushes what they hold. Then back to
                    // the last whole row (shrinking needs no space, even on a full disk).
                    drop(w.take());
                    cut_to_last_row(f, *good_len);
                }
                let path = match self {
                    Output::Csv { path, .. } | Output::Mcap { path, .. } => path.clone(),
                    Output::Failed { .. } => return false,
                };
                *self = Output::failed(&path, &e);
                false
            }
        }
    }

    /// Completes the file (flushed and synced; MCAP: summary and footer). The error, if any,
    /// and the MCAP messages written.
    fn close(self, origin_ns: u64, run: &RunInfo) -> (Option<String>, Option<u64>) {
        let sync = |path: &str, b: BufWriter<File>| -> Option<String> {
            b.into_inner()
                .map_err(|e| e.error().to_string())
                .and_then(|f| f.sync_all().map_err(|e| e.to_string()))
                .err()
                .map(|e| format!("{path}: {e}"))
        };
        match self {
            Output::Csv {
                w: Some(w),
                path,
                file,
                good_len,
            } => {
                // A failed write (not a failed sync) cuts the file back to its last whole row,
                // once the writers holding the rest are gone.
                let cut = |error: String| {
                    if let Some(f) = &file {
                        cut_to_last_row(f, good_len);
                    }
                    Some(error)
                };
                let error = match (*w).into_inner().map(BufWriter::into_inner) {
                    Ok(Ok(f)) => f.sync_all().err().map(|e| format!("{path}: {e}")),
                    Ok(Err(e)) => cut(format!("{path}: {}", e.into_error())),
                    Err(e) => cut(format!("{path}: {}", e.into_error())),
                };
                (error, None)
            }
            Output::Mcap {
                w: Some(w),
                path,
                started,
                ..
            } => {
                let (mut m, _) = *w;
                let begun = if started {
                    Ok(())
                } else {
                    m.run_info(Clock::steady(origin_ns), &run.info)
                };
                let messages = m.messages();
                let closed = begun.and_then(|()| m.finish());
                (
                    match closed {
                        Ok(b) => sync(&path, b),
                        Err(e) => Some(format!("{path}: {e}")),
                    },
                    Some(messages),
                )
            }
            Output::Mcap { messages, .. } => (None, Some(messages)),
            Output::Csv { .. } => (None, None),
            Output::Failed { error, .. } => (Some(error), None),
        }
    }
}

/// Cuts a CSV back to just after its last newline, searching from `good_len` (a row boundary:
/// the length after the last flush that succeeded), so whole rows written since stay.
fn cut_to_last_row(f: &File, good_len: u64) {
    use std::os::unix::fs::FileExt;
    let Ok(len) = f.metadata().map(|m| m.len()) else {
        return;
    };
    let mut end = good_len.min(len);
    let mut buf = vec![0u8; 64 * 1024];
    let mut at = end;
    while at < len {
        let n = match f.read_at(&mut buf, at) {
            Ok(0) | Err(_) => break,
            Ok(n) => n,
        };
        if let Some(i) = buf[..n].iter().rposition(|&b| b == b'\n') {
            end = at + i as u64 + 1;
        }
        at += n as u64;
    }
    let _ = f.set_len(end);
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
