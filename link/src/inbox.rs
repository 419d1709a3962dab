//! The newest accepted message from the peer, handed from Zenoh's receive thread to the
//! control loop through a wait-free triple buffer (the loop never blocks or locks), with
//! counters of everything received and rejected.
//!
//! The inbox follows one peer session (the `session` every message ends with): the first it
//! hears, until that one has been silent for the session timeout, after which the next
//! session heard takes over (a peer that restarted). Messages of any other session are counted
//! and dropped here, on the receive thread, so another publisher on the key can neither steer
//! the loop nor crowd the followed peer's messages out of the one-slot buffer. So are the
//! followed session's messages numbered no higher than the newest written (duplicates, late
//! reordered ones, replays): they would overwrite a newer message before the loop saw it, and
//! they do not count as the session being heard (a dead session's replays keep no restarted
//! peer out).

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
    pub foreign_session: AtomicU64,
    pub stale_seq: AtomicU64,
    pub session_changes: AtomicU64,
}

#[derive(Debug, Clone, Copy, Serialize, Default)]
pub struct RxCounts {
    pub received: u64,
    pub bad_length: u64,
    pub bad_version: u64,
    pub bad_kind: u64,
    pub malformed: u64,
    pub non_finite: u64,
    /// Well-formed messages from a session other than the one followed (dropped).
    pub foreign_session: u64,
    /// Messages of the followed session numbered no higher than the newest one written
    /// (duplicated, reordered or replayed; dropped).
    pub stale_seq: u64,
    /// Times the followed session was taken over by a new one after going silent (the first
    /// session heard counts as one).
    pub session_changes: u64,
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
            foreign_session: g(&self.foreign_session),
            stale_seq: g(&self.stale_seq),
            session_changes: g(&self.session_changes),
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
    input: Mutex<Followed<M>>,
    counters: Arc<RxCounters>,
    session_timeout_ns: u64,
}

/// The receive side's state: the buffer and the session it follows.
struct Followed<M: Copy + Send> {
    input: triple_buffer::Input<Received<M>>,
    session: Option<u64>,
    last_rx_ns: u64,
    /// The newest sequence number written for that session.
    last_seq: u64,
    /// The last foreign session logged, and how many were (a few: a flood of made-up sessions
    /// is counted, not logged).
    warned_foreign: Option<u64>,
    foreign_logged: u8,
}

/// The control-loop side.
pub struct InboxReader<M: Copy + Send> {
    output: triple_buffer::Output<Received<M>>,
    counters: Arc<RxCounters>,
}

/// An inbox whose followed session may be replaced once silent for `session_timeout_ns`.
pub fn inbox<M: Copy + Send + Default>(
    session_timeout_ns: u64,
) -> (InboxWriter<M>, InboxReader<M>) {
    let (input, output) = triple_buffer::triple_buffer(&Received::default());
    let counters = Arc::new(RxCounters::default());
    (
        InboxWriter {
            input: Mutex::new(Followed {
                input,
                session: None,
                last_rx_ns: 0,
                last_seq: 0,
                warned_foreign: None,
                foreign_logged: 0,
            }),
            counters: Arc::clone(&counters),
            session_timeout_ns,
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
                if let Ok(mut f) = self.input.lock() {
                    let session = msg.session();
                    if f.session != Some(session) {
                        let silent = rx_ns.saturating_sub(f.last_rx_ns) >= self.session_timeout_ns;
                        if let (Some(followed), false) = (f.session, silent) {
                            c.foreign_session.fetch_add(1, Ordering::Relaxed);
                            if f.warned_foreign != Some(session) && f.foreign_logged < 3 {
                                f.warned_foreign = Some(session);
                                f.foreign_logged += 1;
                                warn_foreign::<M>(session, followed);
                            }
                            return Ok(());
                        }
                        f.session = Some(session);
                        f.last_seq = 0;
                        c.session_changes.fetch_add(1, Ordering::Relaxed);
                    }
                    let seq = msg.stamp().seq;
                    if seq <= f.last_seq {
                        c.stale_seq.fetch_add(1, Ordering::Relaxed);
                        return Ok(());
                    }
                    f.last_seq = seq;
                    f.last_rx_ns = rx_ns;
                    f.input.write(Received { msg, rx_ns });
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

/// Says (for the first few foreign sessions) that a second node of the peer's role publishes on the pair (two
/// masters, or two slaves, with the same pair name): this node keeps following the first.
fn warn_foreign<M: Message>(session: u64, followed: u64) {
    use teleop_common::protocol::{KIND_MASTER_TO_SLAVE, KIND_SLAVE_TO_MASTER};
    let role = match M::KIND {
        KIND_MASTER_TO_SLAVE => "master",
        KIND_SLAVE_TO_MASTER => "slave",
        _ => return,
    };
    tracing::warn!(
        "a second {role} node (session {session:016x}) publishes on this pair: its messages are dropped (rx.foreign_session) while this node follows session {followed:016x}; give each pair its own --pair"
    );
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
        let (w, mut r) = inbox::<MasterToSlave>(1_000_000);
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
        // Short, with this version: a length error (another version is a version error).
        let v = teleop_common::protocol::PROTOCOL_VERSION.to_le_bytes();
        assert!(w.deliver(&[v[0], v[1], 1], 0).is_err());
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

    /// Message `seq` of `session`, encoded.
    fn msg(session: u64, seq: u64) -> Vec<u8> {
        use teleop_common::protocol::Message;
        MasterToSlave::stamped(
            Stamp {
                seq,
                ..Default::default()
            },
            session,
        )
        .encode()
    }

    /// One session is followed; another one's messages are counted and dropped until the
    /// followed one has been silent for the timeout, then the new one takes over.
    #[test]
    fn one_session_is_followed_until_it_goes_silent() {
        let (w, mut r) = inbox::<MasterToSlave>(1_000);
        w.deliver(&msg(7, 1), 100).unwrap();
        w.deliver(&msg(8, 50), 200).unwrap(); // another publisher, while 7 is live
        w.deliver(&msg(8, 51), 1_000).unwrap(); // 7 silent for 900 ns: still followed
        let got = r.take().unwrap();
        assert_eq!((got.msg.session, got.msg.stamp.seq), (7, 1));
        w.deliver(&msg(8, 52), 1_100).unwrap(); // 7 silent for 1000 ns: 8 takes over
        let got = r.take().unwrap();
        assert_eq!((got.msg.session, got.msg.stamp.seq), (8, 52));
        w.deliver(&msg(7, 2), 1_200).unwrap(); // the old one is now the foreign one
        assert!(r.take().is_none());
        let c = r.counts();
        assert_eq!((c.foreign_session, c.session_changes), (3, 2));
        assert_eq!(
            c.rejected(),
            0,
            "foreign messages are well formed, not rejected"
        );
    }

    /// The followed session's stale numbers (a duplicate, a late reordered message, a replay)
    /// are dropped before the buffer: the newest message survives them, and they do not keep
    /// a silent session followed against a restarted peer.
    #[test]
    fn stale_numbers_neither_evict_the_newest_nor_keep_a_dead_session() {
        let (w, mut r) = inbox::<MasterToSlave>(1_000);
        w.deliver(&msg(7, 5), 100).unwrap();
        w.deliver(&msg(7, 6), 110).unwrap();
        // Replays of 5, and a duplicate of 6, right behind the genuine 6.
        for t in [111, 112, 113] {
            w.deliver(&msg(7, 5), t).unwrap();
        }
        w.deliver(&msg(7, 6), 114).unwrap();
        let got = r.take().unwrap();
        assert_eq!(got.msg.stamp.seq, 6, "the newest survived");
        assert!(r.take().is_none());
        // 7 stops at 110; its replays go on past the timeout; 8 (restarted) takes over.
        for t in (200..2_000).step_by(100) {
            w.deliver(&msg(7, 5), t).unwrap();
        }
        w.deliver(&msg(8, 1), 2_000).unwrap();
        let got = r.take().unwrap();
        assert_eq!((got.msg.session, got.msg.stamp.seq), (8, 1));
        let c = r.counts();
        assert_eq!((c.stale_seq, c.session_changes, c.rejected()), (22, 2, 0));
    }
}
