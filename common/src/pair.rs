//! The parameters both sides of a pair must share: the scales, the mapping's origin, the
//! master's desired impedance the slave rebuilds θ̈m^d with (eq. 46) and the passivity
//! observers' window. Each node reads them from its own config; two configs that disagree would
//! silently make the slave's reference and the energy books of the two ports inconsistent.
//!
//! Every state message carries a digest of the sender's values and, in rotation (slot
//! `seq mod SHARED_PARAMS`), one value: a receiver refuses to engage while the peer's digest
//! differs from its own, and names the differing fields once it has seen every value. Pure and
//! allocation-free, except for the one report of a mismatch.

/// How many parameters the pair shares (the slots of [`SHARED_PARAM_NAMES`]).
pub const SHARED_PARAMS: usize = 7;

/// The config keys of the shared parameters, in slot order (PROTOCOL.md lists them).
/// `master.impedance.damping_n_m_s_per_rad` is not among them: every master message carries
/// the damping it renders now, which the slave uses.
pub const SHARED_PARAM_NAMES: [&str; SHARED_PARAMS] = [
    "teleop.kf",
    "teleop.kp_um_per_rad",
    "teleop.slave_offset_um",
    "master.nominal.lever_arm_m",
    "master.impedance.inertia_kg_m2",
    "master.impedance.stiffness_n_m_per_rad",
    "stabilizer.tdpa.window_s",
];

/// One side's values of the shared parameters, in slot order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SharedParams {
    pub values: [f64; SHARED_PARAMS],
}

impl SharedParams {
    /// FNV-1a (64 bit) over the values' little-endian bytes in slot order: stable across
    /// builds and platforms (std's hasher is not), so a non-Rust peer computes it too.
    pub fn digest(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in self.values.iter().flat_map(|v| v.to_le_bytes()) {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        h
    }

    /// The value sent in the message numbered `seq`, and its slot.
    pub fn slot(&self, seq: u64) -> (u8, f64) {
        let i = (seq % SHARED_PARAMS as u64) as usize;
        (i as u8, self.values[i])
    }
}

/// What one side knows of the peer's parameters against its own.
#[derive(Debug, Clone)]
pub struct PairCheck {
    own: SharedParams,
    own_digest: u64,
    /// The peer session and digest the values below belong to.
    peer: Option<(u64, u64)>,
    peer_values: [f64; SHARED_PARAMS],
    seen: u16,
    reported: bool,
    mismatches: u64,
}

impl PairCheck {
    pub fn new(own: SharedParams) -> PairCheck {
        PairCheck {
            own_digest: own.digest(),
            own,
            peer: None,
            peer_values: [f64::NAN; SHARED_PARAMS],
            seen: 0,
            reported: false,
            mismatches: 0,
        }
    }

    pub fn own(&self) -> &SharedParams {
        &self.own
    }

    pub fn own_digest(&self) -> u64 {
        self.own_digest
    }

    /// What the message numbered `seq` ends with: this side's digest, and the slot and value
    /// it carries in rotation.
    #[inline]
    pub fn outgoing(&self, seq: u64) -> (u64, u8, f64) {
        let (i, v) = self.own.slot(seq);
        (self.own_digest, i, v)
    }

    /// An accepted message of the peer: its session, digest and rotating slot.
    #[inline]
    pub fn on_peer(&mut self, session: u64, digest: u64, index: u8, value: f64) {
        if self.peer != Some((session, digest)) {
            // Another peer, or the same one with other parameters: what it sent before is not
            // its parameters now.
            self.peer = Some((session, digest));
            self.seen = 0;
            self.reported = false;
            self.peer_values = [f64::NAN; SHARED_PARAMS];
        }
        // `protocol` rejects a slot out of range; a peer of this version never sends one.
        if let Some(v) = self.peer_values.get_mut(index as usize) {
            *v = value;
            self.seen |= 1 << index;
        }
    }

    /// The peer's digest equals this side's: the pair may engage. False before any message.
    #[inline]
    pub fn agrees(&self) -> bool {
        self.peer.is_some_and(|(_, d)| d == self.own_digest)
    }

    /// How many peer parameter sets (a session with its digest) differed from this side's.
    pub fn mismatches(&self) -> u64 {
        self.mismatches
    }

    /// Once per differing peer parameter set, when every slot has arrived: the fields that
    /// differ with both values (`teleop.kf: here 100, the peer 50`). For a node's log, not for
    /// the control step (it allocates once).
    pub fn take_report(&mut self) -> Option<String> {
        let all = (1u16 << SHARED_PARAMS) - 1;
        if self.agrees() || self.reported || self.peer.is_none() || self.seen != all {
            return None;
        }
        self.reported = true;
        self.mismatches += 1;
        let fields: Vec<String> = (0..SHARED_PARAMS)
            .filter(|&i| self.own.values[i].to_bits() != self.peer_values[i].to_bits())
            .map(|i| {
                format!(
                    "{}: here {}, the peer {}",
                    SHARED_PARAM_NAMES[i], self.own.values[i], self.peer_values[i]
                )
            })
            .collect();
        Some(if fields.is_empty() {
            // Same values, another digest: a peer that computes it otherwise (another build).
            format!(
                "the peer's parameter digest {:#018x} differs from this node's {:#018x} though every value agrees",
                self.peer.map_or(0, |(_, d)| d),
                self.own_digest
            )
        } else {
            fields.join("; ")
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(kf: f64) -> SharedParams {
        SharedParams {
            values: [kf, 31.83, 0.0, 0.1, 0.002, 0.0, 0.1],
        }
    }

    fn feed(check: &mut PairCheck, session: u64, peer: &SharedParams, messages: u64) {
        for seq in 1..=messages {
            let (i, v) = peer.slot(seq);
            check.on_peer(session, peer.digest(), i, v);
        }
    }

    #[test]
    fn equal_parameters_agree_at_the_first_message() {
        let mut c = PairCheck::new(params(100.0));
        assert!(!c.agrees(), "no peer yet");
        feed(&mut c, 7, &params(100.0), 1);
        assert!(c.agrees());
        feed(&mut c, 7, &params(100.0), 20);
        assert_eq!(c.take_report(), None);
        assert_eq!(c.mismatches(), 0);
    }

    #[test]
    fn a_differing_field_is_named_once_with_both_values_after_every_slot() {
        let mut c = PairCheck::new(params(100.0));
        feed(&mut c, 7, &params(50.0), SHARED_PARAMS as u64 - 1);
        assert!(!c.agrees());
        assert_eq!(c.take_report(), None, "not every slot seen yet");
        feed(&mut c, 7, &params(50.0), SHARED_PARAMS as u64);
        assert_eq!(
            c.take_report().as_deref(),
            Some("teleop.kf: here 100, the peer 50")
        );
        assert_eq!(c.take_report(), None, "reported once");
        assert_eq!(c.mismatches(), 1);
        // The peer restarts with the right parameters: agreed at once.
        feed(&mut c, 8, &params(100.0), 1);
        assert!(c.agrees());
    }

    #[test]
    fn every_value_changes_the_digest() {
        let base = params(100.0);
        for i in 0..SHARED_PARAMS {
            let mut p = base;
            p.values[i] = f64::from_bits(p.values[i].to_bits() ^ 1);
            assert_ne!(p.digest(), base.digest(), "slot {i}");
        }
    }

    #[test]
    fn an_out_of_range_slot_is_ignored() {
        let mut c = PairCheck::new(params(100.0));
        c.on_peer(7, 1, SHARED_PARAMS as u8, 3.0);
        assert!(!c.agrees());
        assert_eq!(c.take_report(), None);
    }
}
