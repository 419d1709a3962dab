//! One recording file as the writer thread sees it, CSV or MCAP: a write error ends it there
//! (logged once, the run goes on).

use std::fs::File;
use std::io::BufWriter;

use super::csv_file::CsvFile;
use super::mcap_file::McapFile;
use super::ring::Row;
use super::run_info::RunInfo;

/// One file being written; `Failed` once it failed.
pub(super) enum Output<R: Row> {
    Csv(CsvFile),
    Mcap(McapFile<R>),
    Failed { error: String },
}

impl<R: Row> Output<R> {
    pub(super) fn csv(out: BufWriter<File>, path: &str) -> Output<R> {
        match CsvFile::open::<R>(out, path) {
            Ok(c) => Output::Csv(c),
            Err(e) => Output::failed(path, &e),
        }
    }

    pub(super) fn mcap(out: BufWriter<File>, run: &RunInfo, path: &str) -> Output<R> {
        match McapFile::open(out, run, path) {
            Ok(m) => Output::Mcap(m),
            Err(e) => Output::failed(path, &e),
        }
    }

    fn failed(path: &str, e: &dyn std::fmt::Display) -> Output<R> {
        let error = format!("{path}: {e}");
        tracing::error!("recording stopped, the run goes on: {error}");
        Output::Failed { error }
    }

    /// Writes one row; false if this output has failed (now or before).
    pub(super) fn write(&mut self, row: &R, origin_ns: u64, run: &RunInfo) -> bool {
        let result = match self {
            Output::Csv(c) => c.write(row),
            Output::Mcap(m) => m.write(row, origin_ns, run),
            Output::Failed { .. } => return false,
        };
        self.check(result)
    }

    /// Flushes (MCAP: closes the chunk, so a crash keeps everything so far).
    pub(super) fn flush(&mut self) {
        let result = match self {
            Output::Csv(c) => c.flush(),
            Output::Mcap(m) => m.end_chunk(),
            Output::Failed { .. } => return,
        };
        self.check(result);
    }

    /// An error ends the output (a CSV at its last whole row); false then.
    pub(super) fn check(&mut self, result: Result<(), String>) -> bool {
        let Err(e) = result else {
            return true;
        };
        let path = match std::mem::replace(
            self,
            Output::Failed {
                error: String::new(),
            },
        ) {
            Output::Csv(c) => c.end_at_last_row(),
            Output::Mcap(m) => m.path,
            failed @ Output::Failed { .. } => {
                *self = failed;
                return false;
            }
        };
        *self = Output::failed(&path, &e);
        false
    }

    /// Completes the file (flushed and synced; MCAP: summary and footer). The error, if any,
    /// and the MCAP messages written.
    pub(super) fn close(self, origin_ns: u64, run: &RunInfo) -> (Option<String>, Option<u64>) {
        match self {
            Output::Csv(c) => (c.close(), None),
            Output::Mcap(m) => {
                let (error, messages) = m.close(origin_ns, run);
                (error, Some(messages))
            }
            Output::Failed { error } => (Some(error), None),
        }
    }
}
