//! The ring between the control loop and the writer thread: the rows it carries, the loop's
//! end (never blocks, counts what it drops), and the ring's pages mapped before the loop runs.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use serde::Serialize;

use crate::mcap_record::McapRow;

/// A row a recorder can write: plain numbers, serialised by field name (CSV) and split into
/// the side's channels (MCAP).
pub trait Row: Copy + Send + Serialize + Default + McapRow + 'static {}

impl<R: Copy + Send + Serialize + Default + McapRow + 'static> Row for R {}

/// The loop's end: pushing never blocks; a full ring drops the row and counts it.
pub struct RecordSink<R: Row> {
    pub(super) producer: Option<rtrb::Producer<R>>,
    pub(super) dropped: Arc<AtomicU64>,
    pub(super) origin_ns: Arc<AtomicU64>,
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
