//! A CSV recording being written: its header on disk at open, the rows through `csv`, and the
//! cut back to the last whole row after a write error (a full disk).

use std::fs::File;
use std::io::{BufWriter, Write};

use serde::Serialize;
use teleop_common::recording;

/// One CSV file being written.
pub(super) struct CsvFile {
    w: Box<csv::Writer<BufWriter<File>>>,
    pub(super) path: String,
    /// The file again, and its length after the last flush that succeeded: a write error
    /// (a full disk) cuts it back to its last whole row ([`cut_to_last_row`]).
    file: Option<File>,
    good_len: u64,
}

impl CsvFile {
    /// Writes the header of rows `R` and flushes it.
    pub(super) fn open<R: Serialize + Default>(
        mut out: BufWriter<File>,
        path: &str,
    ) -> std::io::Result<CsvFile> {
        // A device or FIFO is not cut back.
        let file = out
            .get_ref()
            .try_clone()
            .ok()
            .filter(|f| f.metadata().is_ok_and(|m| m.is_file()));
        // The header on disk at once: a cut never goes below it.
        writeln!(out, "{}", recording::header::<R>()).and_then(|()| out.flush())?;
        Ok(CsvFile {
            good_len: file
                .as_ref()
                .and_then(|f| f.metadata().ok())
                .map_or(0, |m| m.len()),
            w: Box::new(recording::row_writer(out)),
            path: path.into(),
            file,
        })
    }

    pub(super) fn write<R: Serialize>(&mut self, row: &R) -> Result<(), String> {
        self.w.serialize(row).map_err(|e| e.to_string())
    }

    /// Flushes; the length flushed is the whole rows a later cut keeps.
    pub(super) fn flush(&mut self) -> Result<(), String> {
        self.w.flush().map_err(|e| e.to_string()).inspect(|()| {
            if let Some(len) = self.file.as_ref().and_then(|f| f.metadata().ok()) {
                self.good_len = len.len();
            }
        })
    }

    /// Ends the file after a write error, at its last whole row; hands back its path.
    pub(super) fn end_at_last_row(self) -> String {
        // The writers first: dropping them flushes what they hold. Then back to the last
        // whole row (shrinking needs no space, even on a full disk).
        drop(self.w);
        if let Some(f) = &self.file {
            cut_to_last_row(f, self.good_len);
        }
        self.path
    }

    /// Completes the file (flushed and synced); the error, if any.
    pub(super) fn close(self) -> Option<String> {
        let CsvFile {
            w,
            path,
            file,
            good_len,
        } = self;
        // A failed write (not a failed sync) cuts the file back to its last whole row,
        // once the writers holding the rest are gone.
        let cut = |error: String| {
            if let Some(f) = &file {
                cut_to_last_row(f, good_len);
            }
            Some(error)
        };
        match (*w).into_inner().map(BufWriter::into_inner) {
            Ok(Ok(f)) => f.sync_all().err().map(|e| format!("{path}: {e}")),
            Ok(Err(e)) => cut(format!("{path}: {}", e.into_error())),
            Err(e) => cut(format!("{path}: {}", e.into_error())),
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
