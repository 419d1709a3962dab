//! The peer's state stream as a control loop sees it: the newest accepted message (stale,
//! duplicated and reordered ones are dropped, never replayed), round-trip stamps for the
//! messages sent back, and freshness judged on the receiver's steady clock.

use teleop_common::protocol::{round_trip_ns, Message, Sequencer, Stamp};

use crate::monitor::RttCell;
use crate::stamp::Stamper;
use crate::zenoh_link::Link;

pub struct PeerStream {
    seq: Sequencer,
    stamper: Stamper,
    /// The peer session of the last accepted message.
    session: Option<u64>,
    last_rx_ns: Option<u64>,
    rtt: RttCell,
    pub accepted: u64,
    pub out_of_order: u64,
    /// Messages dropped for an echo no honest peer sends (a send time of ours still to come,
    /// or a hold longer than the round trip): they would have measured a round trip of 0.
    pub bad_echo: u64,
}

impl PeerStream {
    /// `rtt`: where the measured round trip is published for the monitor.
    pub fn new(rtt: RttCell) -> PeerStream {
        PeerStream {
            seq: Sequencer::default(),
            stamper: Stamper::new_session(),
            session: None,
            last_rx_ns: None,
            rtt,
            accepted: 0,
            out_of_order: 0,
            bad_echo: 0,
        }
    }

    /// The newest message from the peer, if one newer than the last accepted arrived.
    #[inline]
    pub fn poll<Out, In>(&mut self, link: &mut Link<Out, In>) -> Option<In>
    where
        Out: Message + Copy + Send + 'static,
        In: Message + Copy + Send + Default + 'static,
    {
        let r = link.receive()?;
        let stamp = r.msg.stamp();
        // A new peer session (the inbox follows one at a time) numbers from 1 again.
        if self.session != Some(r.msg.session()) {
            self.session = Some(r.msg.session());
            self.seq.reset();
        }
        if let Some(Err(_)) = round_trip_ns(r.rx_ns, &stamp) {
            self.bad_echo += 1;
            return None;
        }
        if !self.seq.accept(stamp.seq) {
            self.out_of_order += 1;
            return None;
        }
        self.accepted += 1;
        self.stamper.received(&stamp, r.rx_ns);
        self.last_rx_ns = Some(r.rx_ns);
        if let Some(ns) = self.stamper.rtt_ns() {
            self.rtt.set(ns, r.rx_ns);
        }
        Some(r.msg)
    }

    /// An accepted message arrived less than `timeout_ns` ago.
    #[inline]
    pub fn fresh(&self, now_ns: u64, timeout_ns: u64) -> bool {
        self.last_rx_ns
            .is_some_and(|t| now_ns.saturating_sub(t) < timeout_ns)
    }

    /// The stamp of a message sent now.
    #[inline]
    pub fn stamp(&mut self, now_ns: u64) -> Stamp {
        self.stamper.next(now_ns)
    }

    /// This node's session, which its messages carry.
    pub fn session(&self) -> u64 {
        self.stamper.session()
    }

    /// Time since the last accepted message (s), NaN before the first.
    #[inline]
    pub fn age_s(&self, now_ns: u64) -> f64 {
        self.last_rx_ns
            .map_or(f64::NAN, |t| now_ns.saturating_sub(t) as f64 * 1e-9)
    }

    /// The newest round trip (s), NaN before the first echo.
    pub fn rtt_s(&self) -> f64 {
        self.stamper.rtt_ns().map_or(f64::NAN, |n| n as f64 * 1e-9)
    }
}
