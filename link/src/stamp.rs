//! Round-trip bookkeeping: each outgoing message echoes the newest peer timestamp with how
//! long it was held, so each side measures the round trip on its own steady clock.

use teleop_common::protocol::{round_trip_ns, Stamp};

#[derive(Debug, Clone, Copy, Default)]
pub struct Stamper {
    /// This process's session, sent with every message.
    session: u64,
    seq: u64,
    peer_sent_ns: u64,
    peer_rx_ns: u64,
    last_rtt_ns: Option<u64>,
}

impl Stamper {
    /// A stamper for a new session (a random non-zero number).
    pub fn new_session() -> Stamper {
        Stamper {
            session: rand::random::<u64>().max(1),
            ..Stamper::default()
        }
    }

    pub fn session(&self) -> u64 {
        self.session
    }

    /// A message from the peer was accepted; `rx_ns` is when it arrived (our clock).
    pub fn received(&mut self, stamp: &Stamp, rx_ns: u64) {
        self.peer_sent_ns = stamp.sent_ns;
        self.peer_rx_ns = rx_ns;
        // An implausible echo is counted and dropped by the stream before this; here it
        // would only leave the last round trip as it was.
        if let Some(Ok(rtt)) = round_trip_ns(rx_ns, stamp) {
            self.last_rtt_ns = Some(rtt);
        }
    }

    /// The stamp for a message sent now.
    pub fn next(&mut self, now_ns: u64) -> Stamp {
        self.seq += 1;
        Stamp {
            seq: self.seq,
            sent_ns: now_ns.max(1),
            echo_ns: self.peer_sent_ns,
            echo_hold_ns: if self.peer_sent_ns == 0 {
                0
            } else {
                now_ns.saturating_sub(self.peer_rx_ns)
            },
        }
    }

    /// The newest measured round trip (ns).
    pub fn rtt_ns(&self) -> Option<u64> {
        self.last_rtt_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_stampers_measure_the_path_delay() {
        // Master and slave clocks are offset by 10 s; the path takes 3 ms each way.
        let (mut m, mut s) = (Stamper::default(), Stamper::default());
        let offset = 10_000_000_000u64;
        let mut t = 1_000_000u64; // master clock
        for _ in 0..5 {
            let out = m.next(t);
            let arrive_s = t + 3_000_000 + offset;
            s.received(&out, arrive_s);
            let back = s.next(arrive_s + 500_000); // held 0.5 ms
            m.received(&back, arrive_s + 500_000 + 3_000_000 - offset);
            t += 1_000_000;
        }
        assert_eq!(m.rtt_ns(), Some(6_000_000));
    }
}
