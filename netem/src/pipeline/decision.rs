//! What the pipeline decides for one packet (deliver, duplicate or drop, and why), and the kind
//! of traffic it decides for.

use crate::timing::Nanos;

/// Byte stream (TCP chunks) or datagrams (UDP).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Stream,
    Datagram,
}

/// Why a datagram was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropCause {
    /// Random or Gilbert–Elliott loss.
    Loss,
    /// Partition switch.
    Blackhole,
    /// Queue full: the rate limiter's FIFO, or all datagrams held (delay line
    /// included) would exceed `queue_bytes`.
    Queue,
}

/// What to do with one packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    Drop(DropCause),
    /// Send once at `at`; `reordered` = it skipped a non-zero delay.
    Deliver {
        at: Nanos,
        reordered: bool,
    },
    /// Send at `at` and a copy at `dup_at`.
    Duplicate {
        at: Nanos,
        dup_at: Nanos,
        reordered: bool,
    },
}
