//! An MCAP recording being written by the recorder: the side's channels and attachments at
//! open, the `run` metadata with the first row, a chunk closed at every flush.

use std::fs::File;
use std::io::BufWriter;

use crate::mcap_record::{Clock, McapError, McapRecording, McapRow, Side};

use super::run_info::RunInfo;

/// One MCAP file being written.
pub(super) struct McapFile<R: McapRow> {
    /// The recording and the channels of its side (boxed: an `Output` stays small).
    w: Box<(McapRecording<BufWriter<File>>, Side<R>)>,
    pub(super) path: String,
    /// The `run` metadata (which needs the clock origin) is written with the first row.
    started: bool,
}

impl<R: McapRow + Copy> McapFile<R> {
    /// Writes the header, the side's channels and the run's attachments.
    pub(super) fn open(
        out: BufWriter<File>,
        run: &RunInfo,
        path: &str,
    ) -> Result<McapFile<R>, McapError> {
        let mut m = McapRecording::create(out)?;
        let side = m.side::<R>()?;
        for a in &run.attachments {
            m.attach(a)?;
        }
        Ok(McapFile {
            w: Box::new((m, side)),
            path: path.into(),
            started: false,
        })
    }

    /// Writes one row's messages (the first row: the `run` metadata before them).
    pub(super) fn write(&mut self, row: &R, origin_ns: u64, run: &RunInfo) -> Result<(), String> {
        let (m, side) = &mut *self.w;
        let begun = if self.started {
            Ok(())
        } else {
            self.started = true;
            m.run_info(Clock::steady(origin_ns), &run.info)
        };
        begun
            .and_then(|()| m.row(side, row))
            .map_err(|e| e.to_string())
    }

    /// Closes the chunk, so a crash keeps everything so far.
    pub(super) fn end_chunk(&mut self) -> Result<(), String> {
        self.w.0.end_chunk().map_err(|e| e.to_string())
    }

    /// Completes the file (summary and footer, flushed and synced): the error, if any, and
    /// the messages written.
    pub(super) fn close(self, origin_ns: u64, run: &RunInfo) -> (Option<String>, u64) {
        let sync = |path: &str, b: BufWriter<File>| -> Option<String> {
            b.into_inner()
                .map_err(|e| e.error().to_string())
                .and_then(|f| f.sync_all().map_err(|e| e.to_string()))
                .err()
                .map(|e| format!("{path}: {e}"))
        };
        let (mut m, _) = *self.w;
        let begun = if self.started {
            Ok(())
        } else {
            m.run_info(Clock::steady(origin_ns), &run.info)
        };
        let messages = m.messages();
        let closed = begun.and_then(|()| m.finish());
        let path = self.path;
        (
            match closed {
                Ok(b) => sync(&path, b),
                Err(e) => Some(format!("{path}: {e}")),
            },
            messages,
        )
    }
}
