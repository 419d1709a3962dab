//! The newest accepted message from the peer, handed from Zenoh's receive thread to the
//! control loop through a wait-free triple buffer (the loop never blocks or locks), with
//! counters of everything received and rejected.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use serde::Serialize;
use teleop_common::protocol::{DecodeError, Message};

/// A decoded message and when it arrived (receiver's clock, ns).
#[derive(Debug, Clone, Copy, Default)]
pub struct Received<M> {
    pub msg: M,
    pub rx_ns: u64,
}

/// Counts of received messages by outcome.
#[derive(Debug, Default)]
pub struct RxCounters {
    pub received: AtomicU64,
    pub bad_length: AtomicU64,
    pub bad_version: AtomicU64,
    pub bad_kind: AtomicU64,
    pub malformed: AtomicU64,
    pub non_finite: AtomicU64,
}

#[derive(Debug, Clone, Copy, Serialize, Default)]
pub struct RxCounts {
    pub received: u64,
    pub bad_length: u64,
    pub bad_version: u64,
    pub bad_kind: u64,
    pub malformed: u64,
    pub non_finite: u64,
}

impl RxCounters {
    pub fn snapshot(&self) -> RxCounts {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        RxCounts {
            received: g(&self.received),
            bad_length: g(&self.bad_length),
            bad_version: g(&self.bad_version),
            bad_kind: g(&self.bad_kind),
            malformed: g(&self.malformed),
            non_finite: g(&self.non_finite),
        }
    }
}

impl RxCounts {
    pub fn rejected(&self) -> u64 {
        self.bad_length + self.bad_version + self.bad_kind + self.malformed + self.non_finite
    }
}

/// The receive side (used from Zenoh's callback thread only, so its lock is never contended).
pub struct InboxWriter<M: Copy + Send> {
    input: Mutex<triple_buffer::Input<Received<M>>>,
    counters: Arc<RxCounters>,
}

/// The control-loop side.
pub struct InboxReader<M: Copy + Send> {
    output: triple_buffer::Output<Received<M>>,
    counters: Arc<RxCounters>,
}

pub fn inbox<M: Copy + Send + Default>() -> (InboxWriter<M>, InboxReader<M>) {
    let (input, output) = triple_buffer::triple_buffer(&Received::default());
    let counters = Arc::new(RxCounters::default());
    (
        InboxWriter {
            input: Mutex::new(input),
            counters: Arc::clone(&counters),
        },
        InboxReader { output, counters },
    )
}

impl<M: Message + Copy + Send> InboxWriter<M> {
    /// Decodes a payload; a valid message replaces the previous one, a bad one is counted.
    pub fn deliver(&self, bytes: &[u8], rx_ns: u64) -> Result<(), DecodeError> {
        let c = &self.counters;
        c.received.fetch_add(1, Ordering::Relaxed);
        match M::decode(bytes) {
            Ok(msg) => {
                if let Ok(mut input) = self.input.lock() {
                    input.write(Received { msg, rx_ns });
                }
                Ok(())
            }
            Err(e) => {
                let counter = match e {
                    DecodeError::Length { .. } => &c.bad_length,
                    DecodeError::Version(_) => &c.bad_version,
                    DecodeError::Kind { .. } => &c.bad_kind,
                    DecodeError::Malformed => &c.malformed,
                    DecodeError::NonFinite => &c.non_finite,
                };
                counter.fetch_add(1, Ordering::Relaxed);
                Err(e)
            }
        }
    }
}

impl<M: Copy + Send> InboxReader<M> {
    /// The newest message if one arrived since the last call. Wait-free, no allocation.
    #[inline]
    pub fn take(&mut self) -> Option<Received<M>> {
        self.output.update().then(|| *self.output.output_buffer())
    }

    pub fn counts(&self) -> RxCounts {
        self.counters.snapshot()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_common::protocol::{MasterToSlave, Stamp};

    #[test]
    fn newest_wins_and_bad_payloads_are_counted() {
        let (w, mut r) = inbox::<MasterToSlave>();
        assert!(r.take().is_none());
        for seq in 1..=3 {
            let m = MasterToSlave::new(Stamp {
                seq,
                ..Default::default()
            });
            w.deliver(&m.encode(), seq * 10).unwrap();
        }
        let got = r.take().unwrap();
        assert_eq!((got.msg.stamp.seq, got.rx_ns), (3, 30));
        assert!(r.take().is_none());
        assert!(w.deliver(&[1, 2, 3], 0).is_err());
        let mut b = MasterToSlave::new(Stamp::default()).encode();
        b[0] = 9;
        assert!(w.deliver(&b, 0).is_err());
        let c = r.counts();
        assert_eq!(
            (c.received, c.bad_length, c.bad_version, c.rejected()),
            (5, 1, 1, 2)
        );
        assert!(r.take().is_none(), "rejected payloads never reach the loop");
    }
}
