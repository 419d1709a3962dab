//! The wire protocol between master and slave (eq 22): one message per direction, serde +
//! bincode 2 (pinned; 3.0.0 is a non-compiling tombstone) behind this one codec, in a fixed-size
//! little-endian layout that `PROTOCOL.md` documents byte by byte for non-Rust peers.
//!
//! Every message carries the protocol version, its kind, a sequence number, the sender's
//! steady-clock timestamp, and the echo of the last timestamp it received from the peer with
//! the time it held it, so each side measures the round trip without synchronised clocks:
//! `rtt = now − echo_ns − echo_hold_ns` on the receiver's own clock. It ends with the sender's
//! session: a random number drawn when the sending process starts, so a receiver can follow
//! one peer and count (and ignore) messages from any other publisher on its key.

use bincode::config::{Configuration, Fixint, LittleEndian, NoLimit};
use serde::{Deserialize, Serialize};

use crate::pair::SHARED_PARAMS;

/// The protocol version this build speaks (2 added the `session` field; 3 the passivity
/// observers' port energies and the master's stabiliser state; 4 the pair's shared parameters,
/// `crate::pair`).
pub const PROTOCOL_VERSION: u16 = 4;
/// `kind` of a master → slave message.
pub const KIND_MASTER_TO_SLAVE: u8 = 1;
/// `kind` of a slave → master message.
pub const KIND_SLAVE_TO_MASTER: u8 = 2;

/// Encoded size of a [`MasterToSlave`] (bytes).
pub const MASTER_TO_SLAVE_LEN: usize = 2 + 1 + 4 * 8 + 4 * 8 + 1 + 8 + 3 * 8 + 1 + PARAMS_LEN;
/// Encoded size of a [`SlaveToMaster`] (bytes).
pub const SLAVE_TO_MASTER_LEN: usize = 2 + 1 + 4 * 8 + 3 * 8 + 1 + 8 + 2 * 8 + PARAMS_LEN;
/// The shared-parameter fields both state messages end with: digest, slot, value.
const PARAMS_LEN: usize = 8 + 1 + 8;

const CONFIG: Configuration<LittleEndian, Fixint, NoLimit> = bincode::config::standard()
    .with_little_endian()
    .with_fixed_int_encoding();

/// Timing fields every message starts with (after version and kind).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Stamp {
    /// Per-sender sequence number, starting at 1.
    pub seq: u64,
    /// Sender's steady clock when sending (ns since the sender started).
    pub sent_ns: u64,
    /// The `sent_ns` of the newest message received from the peer (0: none yet).
    pub echo_ns: u64,
    /// How long the sender held that message before this send (ns).
    pub echo_hold_ns: u64,
}

/// Bit 0 of [`MasterToSlave::flags`]: the master is receiving the slave's stream.
pub const FLAG_SLAVE_STREAM_LIVE: u8 = 1;
/// Bit 1 of [`MasterToSlave::flags`]: the operator's E-stop button is pressed (the slave
/// latches its emergency stop; only an [`EstopCommand`] release lifts it).
pub const FLAG_ESTOP: u8 = 2;
/// `kind` of an E-stop command.
pub const KIND_ESTOP: u8 = 3;
/// Encoded size of an [`EstopCommand`] (bytes).
pub const ESTOP_LEN: usize = 2 + 1 + 4 * 8 + 1 + 8;
/// [`EstopCommand::action`]: latch the emergency stop.
pub const ESTOP_STOP: u8 = 1;
/// [`EstopCommand::action`]: release it.
pub const ESTOP_RELEASE: u8 = 0;

/// Master → slave: `θ_m, θ̇_m, F_h` and the echoed `F_e^d` (so the slave has `F_e^dd`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct MasterToSlave {
    pub version: u16,
    pub kind: u8,
    pub stamp: Stamp,
    pub theta_rad: f64,
    pub theta_dot_rad_s: f64,
    pub f_h_n: f64,
    pub f_e_d_echo_n: f64,
    pub flags: u8,
    /// The sending process's session.
    pub session: u64,
    /// The desired damping `b̄m` the master renders now, its stabiliser's included
    /// (N·m·s/rad): the slave rebuilds `θ̈_m^d` with it (eq 46).
    pub damping_n_m_s_per_rad: f64,
    /// Energy that entered the communication channel at the master port so far (J,
    /// cumulative, never decreasing; `stability::tdpa`).
    pub energy_in_j: f64,
    /// Energy that left the channel at the master port so far (J, cumulative).
    pub energy_out_j: f64,
    /// The master's stabiliser (`StabilizerKind::code`: 0 llewellyn, 1 adaptive, 2 tdpa).
    pub stabilizer: u8,
    /// Digest of the sender's shared parameters (`pair::SharedParams::digest`).
    pub params_digest: u64,
    /// Which shared parameter `param_value` is (`stamp.seq` mod `pair::SHARED_PARAMS`).
    pub param_index: u8,
    pub param_value: f64,
}

/// Slave → master: `x_s, ẋ_s, F_e` and the slave's mode (`engage::SlaveMode` code).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct SlaveToMaster {
    pub version: u16,
    pub kind: u8,
    pub stamp: Stamp,
    pub x_s_um: f64,
    pub xdot_s_um_s: f64,
    pub f_e_n: f64,
    pub mode: u8,
    /// The sending process's session.
    pub session: u64,
    /// Energy that entered the channel at the slave port so far (J, cumulative).
    pub energy_in_j: f64,
    /// Energy that left the channel at the slave port so far (J, cumulative).
    pub energy_out_j: f64,
    /// Digest of the sender's shared parameters (`pair::SharedParams::digest`).
    pub params_digest: u64,
    /// Which shared parameter `param_value` is (`stamp.seq` mod `pair::SHARED_PARAMS`).
    pub param_index: u8,
    pub param_value: f64,
}

/// An emergency stop, or its release, on `<namespace>/<pair>/estop` (`teleop estop`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct EstopCommand {
    pub version: u16,
    pub kind: u8,
    pub stamp: Stamp,
    /// [`ESTOP_STOP`] or [`ESTOP_RELEASE`]; any other value is rejected as malformed.
    pub action: u8,
    pub session: u64,
}

/// Why a received message was rejected (each is counted by the receiver, never acted on).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("message is {got} bytes, expected {expected}")]
    Length { got: usize, expected: usize },
    #[error("protocol version {0}, this build speaks {PROTOCOL_VERSION}")]
    Version(u16),
    #[error("message kind {got}, expected {expected}")]
    Kind { got: u8, expected: u8 },
    #[error("malformed message")]
    Malformed,
    /// A float that is not finite, or a value out of its range (a negative damping or
    /// cumulative energy, an E-stop's action code).
    #[error("a field is not a finite number, or is out of its range")]
    NonFinite,
}

impl MasterToSlave {
    pub fn new(stamp: Stamp) -> MasterToSlave {
        MasterToSlave {
            version: PROTOCOL_VERSION,
            kind: KIND_MASTER_TO_SLAVE,
            stamp,
            ..Default::default()
        }
    }
    pub fn slave_stream_live(&self) -> bool {
        self.flags & FLAG_SLAVE_STREAM_LIVE != 0
    }
}

impl SlaveToMaster {
    pub fn new(stamp: Stamp) -> SlaveToMaster {
        SlaveToMaster {
            version: PROTOCOL_VERSION,
            kind: KIND_SLAVE_TO_MASTER,
            stamp,
            ..Default::default()
        }
    }
}

/// A message of this protocol: one encode/decode entry point, versioned, size-checked.
pub trait Message: Sized + Serialize + for<'de> Deserialize<'de> {
    const LEN: usize;
    const KIND: u8;
    /// A message of this kind, at this version, with `stamp` and `session` and every other
    /// field zero.
    fn stamped(stamp: Stamp, session: u64) -> Self;
    fn stamp(&self) -> Stamp;
    fn session(&self) -> u64;
    fn header(&self) -> (u16, u8);
    fn finite(&self) -> bool;

    /// Encodes into `buf` (exactly `LEN` bytes are written). No allocation.
    fn encode_into(&self, buf: &mut [u8]) -> usize {
        // A fixed-layout struct of plain numbers always fits in `LEN` bytes.
        bincode::serde::encode_into_slice(self, buf, CONFIG).unwrap_or(0)
    }

    fn encode(&self) -> Vec<u8> {
        let mut v = vec![0u8; Self::LEN];
        let n = self.encode_into(&mut v);
        v.truncate(n);
        v
    }

    /// Decodes one message, rejecting wrong version, length (including trailing bytes), kind
    /// and non-finite numbers.
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        // The version first: another version's messages have other sizes, and a peer of
        // another version must be told so, not that its length is wrong.
        if let [a, b, ..] = *bytes {
            let version = u16::from_le_bytes([a, b]);
            if version != PROTOCOL_VERSION {
                return Err(DecodeError::Version(version));
            }
        }
        if bytes.len() != Self::LEN {
            return Err(DecodeError::Length {
                got: bytes.len(),
                expected: Self::LEN,
            });
        }
        if bytes[2] != Self::KIND {
            return Err(DecodeError::Kind {
                got: bytes[2],
                expected: Self::KIND,
            });
        }
        let (msg, used): (Self, usize) =
            bincode::serde::decode_from_slice(bytes, CONFIG).map_err(|_| DecodeError::Malformed)?;
        if used != bytes.len() {
            return Err(DecodeError::Malformed);
        }
        if !msg.finite() {
            return Err(DecodeError::NonFinite);
        }
        Ok(msg)
    }
}

impl Message for MasterToSlave {
    const LEN: usize = MASTER_TO_SLAVE_LEN;
    const KIND: u8 = KIND_MASTER_TO_SLAVE;
    fn stamped(stamp: Stamp, session: u64) -> Self {
        MasterToSlave {
            session,
            ..MasterToSlave::new(stamp)
        }
    }
    fn stamp(&self) -> Stamp {
        self.stamp
    }
    fn session(&self) -> u64 {
        self.session
    }
    fn header(&self) -> (u16, u8) {
        (self.version, self.kind)
    }
    fn finite(&self) -> bool {
        [
            self.theta_rad,
            self.theta_dot_rad_s,
            self.f_h_n,
            self.f_e_d_echo_n,
            self.damping_n_m_s_per_rad,
            self.energy_in_j,
            self.energy_out_j,
            self.param_value,
        ]
        .iter()
        .all(|v| v.is_finite())
            && usize::from(self.param_index) < SHARED_PARAMS
            // A damping, and energies summed from zero, are never negative.
            && [self.damping_n_m_s_per_rad, self.energy_in_j, self.energy_out_j]
                .iter()
                .all(|v| *v >= 0.0)
    }
}

impl Message for SlaveToMaster {
    const LEN: usize = SLAVE_TO_MASTER_LEN;
    const KIND: u8 = KIND_SLAVE_TO_MASTER;
    fn stamped(stamp: Stamp, session: u64) -> Self {
        SlaveToMaster {
            session,
            ..SlaveToMaster::new(stamp)
        }
    }
    fn stamp(&self) -> Stamp {
        self.stamp
    }
    fn session(&self) -> u64 {
        self.session
    }
    fn header(&self) -> (u16, u8) {
        (self.version, self.kind)
    }
    fn finite(&self) -> bool {
        [
            self.x_s_um,
            self.xdot_s_um_s,
            self.f_e_n,
            self.energy_in_j,
            self.energy_out_j,
            self.param_value,
        ]
        .iter()
        .all(|v| v.is_finite())
            && usize::from(self.param_index) < SHARED_PARAMS
            && self.energy_in_j >= 0.0
            && self.energy_out_j >= 0.0
    }
}

impl Message for EstopCommand {
    const LEN: usize = ESTOP_LEN;
    const KIND: u8 = KIND_ESTOP;
    fn stamped(stamp: Stamp, session: u64) -> Self {
        EstopCommand {
            version: PROTOCOL_VERSION,
            kind: KIND_ESTOP,
            stamp,
            action: ESTOP_STOP,
            session,
        }
    }
    fn stamp(&self) -> Stamp {
        self.stamp
    }
    fn session(&self) -> u64 {
        self.session
    }
    fn header(&self) -> (u16, u8) {
        (self.version, self.kind)
    }
    /// No floats here: what must be in range is the action code.
    fn finite(&self) -> bool {
        matches!(self.action, ESTOP_STOP | ESTOP_RELEASE)
    }
}

/// Receiver-side sequencing: accepts only messages newer than the last accepted one, so a
/// stale, duplicated or reordered message is dropped, never replayed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Sequencer {
    last: u64,
}

impl Sequencer {
    /// Within one peer session numbers only rise: a restarted peer is a new session, and the
    /// receiver resets for it ([`Sequencer::reset`]). So an older number is never taken for a
    /// restart (that would replay a stale message).
    pub fn accept(&mut self, seq: u64) -> bool {
        if seq > self.last {
            self.last = seq;
            true
        } else {
            false
        }
    }
    /// A peer that restarted begins again at 1: allow it after a reset.
    pub fn reset(&mut self) {
        self.last = 0;
    }
}

/// Round trip from an echoed stamp, on the receiver's clock: `None` before the first echo;
/// `Some(Err(ImplausibleEcho))` for an echo no honest peer sends: a send time of ours that is
/// still to come, or a hold longer than the time since it (the round trip would come out 0).
pub fn round_trip_ns(now_ns: u64, stamp: &Stamp) -> Option<Result<u64, ImplausibleEcho>> {
    (stamp.echo_ns != 0).then(|| {
        let since = now_ns.checked_sub(stamp.echo_ns).ok_or(ImplausibleEcho)?;
        since.checked_sub(stamp.echo_hold_ns).ok_or(ImplausibleEcho)
    })
}

/// An echoed stamp that cannot be an honest echo of one of our messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImplausibleEcho;

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// What the link reads of any message (its stamp, session, version and kind) is what
    /// `stamped` put there, for every kind.
    #[test]
    fn each_kind_reports_its_stamp_session_and_header() {
        fn check<M: Message>() {
            let stamp = Stamp {
                seq: 7,
                sent_ns: 11,
                echo_ns: 13,
                echo_hold_ns: 17,
            };
            let m = M::stamped(stamp, 0xABCD_0123);
            assert_eq!(m.stamp(), stamp);
            assert_eq!(m.session(), 0xABCD_0123);
            assert_eq!(m.header(), (PROTOCOL_VERSION, M::KIND));
        }
        check::<MasterToSlave>();
        check::<SlaveToMaster>();
        check::<EstopCommand>();
    }

    /// A parameter slot past the last is refused from either side; an E-stop's action is stop
    /// or release, nothing else.
    #[test]
    fn range_checks_of_each_kind() {
        for index in [SHARED_PARAMS - 1, SHARED_PARAMS] {
            let ok = index < SHARED_PARAMS;
            let mut m = m2s();
            m.param_index = index as u8;
            assert_eq!(
                MasterToSlave::decode(&m.encode()).is_ok(),
                ok,
                "slot {index}"
            );
            let s = SlaveToMaster {
                param_index: index as u8,
                ..SlaveToMaster::new(Stamp::default())
            };
            assert_eq!(
                SlaveToMaster::decode(&s.encode()).is_ok(),
                ok,
                "slot {index}"
            );
        }
        for (action, ok) in [(ESTOP_STOP, true), (ESTOP_RELEASE, true), (9, false)] {
            let e = EstopCommand {
                action,
                ..EstopCommand::stamped(Stamp::default(), 1)
            };
            let got = EstopCommand::decode(&e.encode());
            assert_eq!(got.is_ok(), ok, "action {action}: {got:?}");
        }
    }

    /// The master's "I hear the slave" bit, whatever else is flagged (the E-stop bit beside it).
    #[test]
    fn slave_stream_live_reads_its_own_bit_only() {
        let with = |flags: u8| MasterToSlave {
            flags,
            ..MasterToSlave::new(Stamp::default())
        };
        assert!(!with(0).slave_stream_live());
        assert!(with(FLAG_SLAVE_STREAM_LIVE).slave_stream_live());
        assert!(!with(FLAG_ESTOP).slave_stream_live());
        assert!(with(FLAG_ESTOP | FLAG_SLAVE_STREAM_LIVE).slave_stream_live());
        assert!(!with(!FLAG_SLAVE_STREAM_LIVE).slave_stream_live());
    }

    fn m2s() -> MasterToSlave {
        MasterToSlave {
            theta_rad: 0.625,
            theta_dot_rad_s: -1.5,
            f_h_n: 0.25,
            f_e_d_echo_n: 0.002,
            flags: FLAG_SLAVE_STREAM_LIVE,
            ..MasterToSlave::new(Stamp {
                seq: 7,
                sent_ns: 1_000,
                echo_ns: 900,
                echo_hold_ns: 50,
            })
        }
    }

    #[test]
    fn layout_is_fixed_little_endian_as_documented() {
        let m = m2s();
        let b = m.encode();
        assert_eq!(b.len(), MASTER_TO_SLAVE_LEN);
        assert_eq!(MASTER_TO_SLAVE_LEN, 118);
        assert_eq!(&b[0..2], &4u16.to_le_bytes());
        assert_eq!(b[2], KIND_MASTER_TO_SLAVE);
        assert_eq!(&b[3..11], &7u64.to_le_bytes());
        assert_eq!(&b[11..19], &1000u64.to_le_bytes());
        assert_eq!(&b[19..27], &900u64.to_le_bytes());
        assert_eq!(&b[27..35], &50u64.to_le_bytes());
        assert_eq!(&b[35..43], &0.625f64.to_le_bytes());
        assert_eq!(&b[59..67], &0.002f64.to_le_bytes());
        assert_eq!(b[67], FLAG_SLAVE_STREAM_LIVE);
        let with_session = MasterToSlave {
            damping_n_m_s_per_rad: 0.02,
            energy_in_j: 1.25,
            energy_out_j: 0.5,
            stabilizer: 2,
            params_digest: 0x1112_1314_1516_1718,
            param_index: 3,
            param_value: 0.1,
            ..MasterToSlave::stamped(m.stamp, 0x0102_0304_0506_0708)
        }
        .encode();
        assert_eq!(
            &with_session[68..76],
            &0x0102_0304_0506_0708u64.to_le_bytes()
        );
        assert_eq!(&with_session[76..84], &0.02f64.to_le_bytes());
        assert_eq!(&with_session[84..92], &1.25f64.to_le_bytes());
        assert_eq!(&with_session[92..100], &0.5f64.to_le_bytes());
        assert_eq!(with_session[100], 2);
        assert_eq!(
            &with_session[101..109],
            &0x1112_1314_1516_1718u64.to_le_bytes()
        );
        assert_eq!(with_session[109], 3);
        assert_eq!(&with_session[110..118], &0.1f64.to_le_bytes());
        let s = SlaveToMaster {
            x_s_um: 12.5,
            mode: 2,
            energy_in_j: 0.75,
            energy_out_j: 2.5,
            params_digest: 0x2122_2324_2526_2728,
            param_index: 6,
            param_value: -3.5,
            ..SlaveToMaster::new(Stamp::default())
        };
        let b = s.encode();
        assert_eq!(b.len(), SLAVE_TO_MASTER_LEN);
        assert_eq!(SLAVE_TO_MASTER_LEN, 101);
        assert_eq!(&b[35..43], &12.5f64.to_le_bytes());
        assert_eq!(b[59], 2);
        assert_eq!(&b[68..76], &0.75f64.to_le_bytes());
        assert_eq!(&b[76..84], &2.5f64.to_le_bytes());
        assert_eq!(&b[84..92], &0x2122_2324_2526_2728u64.to_le_bytes());
        assert_eq!(b[92], 6);
        assert_eq!(&b[93..101], &(-3.5f64).to_le_bytes());
        let with_session = SlaveToMaster::stamped(Stamp::default(), 9).encode();
        assert_eq!(&with_session[60..68], &9u64.to_le_bytes());
        let mut e = EstopCommand::stamped(Stamp::default(), 11);
        e.action = ESTOP_STOP;
        let b = e.encode();
        assert_eq!(b.len(), ESTOP_LEN);
        assert_eq!(ESTOP_LEN, 44);
        assert_eq!(b[2], KIND_ESTOP);
        assert_eq!(b[35], ESTOP_STOP);
        assert_eq!(&b[36..44], &11u64.to_le_bytes());
    }

    #[test]
    fn malformed_input_is_rejected() {
        let b = m2s().encode();
        assert!(matches!(
            MasterToSlave::decode(&b[..10]),
            Err(DecodeError::Length { .. })
        ));
        let mut long = b.clone();
        long.push(0);
        assert!(matches!(
            MasterToSlave::decode(&long),
            Err(DecodeError::Length { .. })
        ));
        let mut v = b.clone();
        v[0] = 1;
        assert_eq!(MasterToSlave::decode(&v), Err(DecodeError::Version(1)));
        assert!(matches!(
            SlaveToMaster::decode(&b),
            Err(DecodeError::Length { .. })
        ));
        let mut k = b.clone();
        k[2] = 9;
        assert!(matches!(
            MasterToSlave::decode(&k),
            Err(DecodeError::Kind { .. })
        ));
        let mut nan = b.clone();
        nan[35..43].copy_from_slice(&f64::NAN.to_le_bytes());
        assert_eq!(MasterToSlave::decode(&nan), Err(DecodeError::NonFinite));
        // A negative damping or cumulative energy (offsets 76, 84, 92): no master sends one.
        for at in [76, 84, 92] {
            let mut neg = b.clone();
            neg[at..at + 8].copy_from_slice(&(-0.5f64).to_le_bytes());
            assert_eq!(
                MasterToSlave::decode(&neg),
                Err(DecodeError::NonFinite),
                "{at}"
            );
        }
        // A shared-parameter slot past the last (offset 109): no peer of this version sends one.
        let mut slot = b.clone();
        slot[109] = SHARED_PARAMS as u8;
        assert_eq!(MasterToSlave::decode(&slot), Err(DecodeError::NonFinite));
        let s = SlaveToMaster {
            energy_in_j: 1.0,
            ..SlaveToMaster::new(Stamp::default())
        };
        let mut slot = s.encode();
        slot[92] = 200;
        assert_eq!(SlaveToMaster::decode(&slot), Err(DecodeError::NonFinite));
        for at in [68, 76] {
            let mut neg = s.encode();
            neg[at..at + 8].copy_from_slice(&(-0.5f64).to_le_bytes());
            assert_eq!(
                SlaveToMaster::decode(&neg),
                Err(DecodeError::NonFinite),
                "{at}"
            );
        }
    }

    /// An older peer's messages (version 2: 76 and 68 bytes; version 3: 101 and 84) are
    /// refused for their version, not their length, so the receiver counts them as
    /// `bad_version`.
    #[test]
    fn an_older_versions_message_is_refused_for_its_version() {
        let old = |version: u16, len: usize, kind: u8| {
            let mut b = vec![0u8; len];
            b[..2].copy_from_slice(&version.to_le_bytes());
            b[2] = kind;
            b
        };
        for (v, m2s_len, s2m_len) in [(2, 76, 68), (3, 101, 84)] {
            assert_eq!(
                MasterToSlave::decode(&old(v, m2s_len, KIND_MASTER_TO_SLAVE)),
                Err(DecodeError::Version(v))
            );
            assert_eq!(
                SlaveToMaster::decode(&old(v, s2m_len, KIND_SLAVE_TO_MASTER)),
                Err(DecodeError::Version(v))
            );
            assert_eq!(
                EstopCommand::decode(&old(v, 44, KIND_ESTOP)),
                Err(DecodeError::Version(v))
            );
        }
        assert!(matches!(
            MasterToSlave::decode(&[3]),
            Err(DecodeError::Length { .. })
        ));
    }

    #[test]
    fn sequencer_drops_stale_and_duplicates() {
        let mut s = Sequencer::default();
        assert!(s.accept(1) && s.accept(3));
        assert!(!s.accept(3) && !s.accept(2));
        assert!(s.accept(4));
        assert!(s.accept(200_000));
        assert!(!s.accept(1), "an old number is stale, not a restart");
        assert!(
            s.accept(u64::MAX) && !s.accept(u64::MAX),
            "no overflow at the top"
        );
        s.reset();
        assert!(
            s.accept(1),
            "a peer that restarted (a new session) is followed again"
        );
    }

    #[test]
    fn round_trip_subtracts_the_hold() {
        let st = Stamp {
            seq: 1,
            sent_ns: 5,
            echo_ns: 1_000,
            echo_hold_ns: 200,
        };
        assert_eq!(round_trip_ns(2_000, &st), Some(Ok(800)));
        assert_eq!(round_trip_ns(2_000, &Stamp::default()), None);
        // Forged: our send time in the future, or a hold that would make the trip 0.
        assert_eq!(round_trip_ns(900, &st), Some(Err(ImplausibleEcho)));
        let held = Stamp {
            echo_hold_ns: 1e18 as u64,
            ..st
        };
        assert_eq!(round_trip_ns(2_000, &held), Some(Err(ImplausibleEcho)));
    }

    proptest! {
        #[test]
        fn round_trip_codec(seq in 1u64.., t in any::<u64>(), e in any::<u64>(), h in any::<u64>(),
                            a in -1e9f64..1e9, b in -1e9f64..1e9, c in -1e3f64..1e3, flags in any::<u8>()) {
            let m = MasterToSlave {
                theta_rad: a, theta_dot_rad_s: b, f_h_n: c, f_e_d_echo_n: -c, flags,
                damping_n_m_s_per_rad: c.abs(), energy_in_j: a.abs(), energy_out_j: b.abs(), stabilizer: flags,
                params_digest: t ^ e, param_index: flags % SHARED_PARAMS as u8, param_value: -b,
                ..MasterToSlave::new(Stamp { seq, sent_ns: t, echo_ns: e, echo_hold_ns: h })
            };
            prop_assert_eq!(MasterToSlave::decode(&m.encode()).unwrap(), m);
            let s = SlaveToMaster { x_s_um: a, xdot_s_um_s: b, f_e_n: c, mode: flags, energy_in_j: b.abs(), energy_out_j: a.abs(),
                params_digest: h, param_index: (flags / 7) % SHARED_PARAMS as u8, param_value: c, ..SlaveToMaster::new(m.stamp) };
            prop_assert_eq!(SlaveToMaster::decode(&s.encode()).unwrap(), s);
        }

        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..120)) {
            let _ = MasterToSlave::decode(&bytes);
            let _ = SlaveToMaster::decode(&bytes);
        }

        /// Exact-length messages with a valid header and a random body: most reach the body
        /// decoder, and what it accepts is exactly what re-encodes to the same bytes (nothing
        /// is misread), with every number finite.
        #[test]
        fn valid_headers_with_random_bodies_decode_exactly_or_are_rejected(
            body in prop::collection::vec(any::<u8>(), MASTER_TO_SLAVE_LEN - 3),
        ) {
            let mut b = PROTOCOL_VERSION.to_le_bytes().to_vec();
            b.push(KIND_MASTER_TO_SLAVE);
            b.extend_from_slice(&body);
            match MasterToSlave::decode(&b) {
                Ok(m) => {
                    prop_assert!(m.finite());
                    prop_assert_eq!(m.encode(), b);
                }
                Err(e) => prop_assert_eq!(e, DecodeError::NonFinite),
            }
            let mut s = PROTOCOL_VERSION.to_le_bytes().to_vec();
            s.push(KIND_SLAVE_TO_MASTER);
            s.extend_from_slice(&body[..SLAVE_TO_MASTER_LEN - 3]);
            match SlaveToMaster::decode(&s) {
                Ok(m) => prop_assert_eq!(m.encode(), s),
                Err(e) => prop_assert_eq!(e, DecodeError::NonFinite),
            }
        }

        /// One flipped bit in a valid message: rejected with the error its position implies,
        /// or accepted as exactly the flipped bytes.
        #[test]
        fn a_flipped_bit_is_rejected_or_read_exactly(bit in 0usize..MASTER_TO_SLAVE_LEN * 8) {
            let mut b = m2s().encode();
            b[bit / 8] ^= 1 << (bit % 8);
            match MasterToSlave::decode(&b) {
                Ok(m) => prop_assert_eq!(m.encode(), b),
                Err(DecodeError::Version(v)) => prop_assert!(bit < 16 && v != PROTOCOL_VERSION),
                Err(DecodeError::Kind { .. }) => prop_assert!((16..24).contains(&bit)),
                Err(e) => prop_assert_eq!(e, DecodeError::NonFinite),
            }
        }
    }
}
