//! The hardware-in-the-loop packets between a node's `udp` driver and a rig (a real-time box
//! next to the amplifier and load cells, a plant model in another program, or `teleop plant
//! serve`): one command per control period from the node, one sensor reply from the rig that
//! echoes the command's sequence number. Fixed-size, little-endian, versioned; `PROTOCOL.md`
//! lists every byte, so LabVIEW, Simulink or C can implement the rig side.

/// Version of the rig packets.
pub const HIL_VERSION: u16 = 1;
pub const KIND_SLAVE_COMMAND: u8 = 0x11;
pub const KIND_SLAVE_SENSORS: u8 = 0x12;
pub const KIND_MASTER_COMMAND: u8 = 0x21;
pub const KIND_MASTER_SENSORS: u8 = 0x22;

pub const SLAVE_COMMAND_LEN: usize = 36;
pub const SLAVE_SENSORS_LEN: usize = 44;
pub const MASTER_COMMAND_LEN: usize = 36;
pub const MASTER_SENSORS_LEN: usize = 60;

/// Command flag: teleoperation is engaged (a simulated operator starts its task then).
pub const FLAG_ENGAGED: u8 = 1;
/// Command flag: a probe — answer with the sensors, do not apply the command. The node's first
/// packet is a probe, so it learns the rig's state (and voltage) before it drives anything.
pub const FLAG_PROBE: u8 = 2;
/// Master sensor flags: the rig measures the velocity / reports a simulated operator.
pub const FLAG_HAS_VELOCITY: u8 = 1;
pub const FLAG_HAS_OPERATOR: u8 = 2;
/// Master sensor flag: the operator's E-stop button is pressed (the slave latches its
/// emergency stop; a release needs `teleop estop --release`).
pub const FLAG_ESTOP_BUTTON: u8 = 4;

/// Why a packet was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PacketError {
    #[error("packet is {got} bytes, expected {expected}")]
    Length { got: usize, expected: usize },
    #[error("packet version {0}, this build speaks {HIL_VERSION}")]
    Version(u16),
    #[error("packet kind {got:#04x}, expected {expected:#04x}")]
    Kind { got: u8, expected: u8 },
    #[error("a field is not a finite number")]
    NonFinite,
}

/// Node → rig, slave: the drive voltage for the coming period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlaveCommandPacket {
    pub flags: u8,
    pub seq: u64,
    pub node_time_ns: u64,
    pub voltage_v: f64,
    pub period_s: f64,
}

/// Rig → node, slave: stage position and contact force when the command arrived.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlaveSensorPacket {
    pub flags: u8,
    /// The sequence number of the command this answers.
    pub seq: u64,
    pub rig_time_ns: u64,
    pub x_um: f64,
    pub f_e_n: f64,
    /// The voltage the amplifier applies now (after its clamp).
    pub applied_v: f64,
}

/// Node → rig, master: the motor torque for the coming period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MasterCommandPacket {
    pub flags: u8,
    pub seq: u64,
    pub node_time_ns: u64,
    pub u_n_m: f64,
    pub period_s: f64,
}

/// Rig → node, master: angle, (velocity), handle force, and a simulated operator's state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MasterSensorPacket {
    pub flags: u8,
    pub seq: u64,
    pub rig_time_ns: u64,
    pub theta_rad: f64,
    pub theta_dot_rad_s: f64,
    pub f_h_n: f64,
    pub intended_um: f64,
    pub task_s: f64,
}

struct W<'a> {
    b: &'a mut [u8],
    at: usize,
}
impl W<'_> {
    fn u8(&mut self, v: u8) {
        self.b[self.at] = v;
        self.at += 1;
    }
    fn u16(&mut self, v: u16) {
        self.b[self.at..self.at + 2].copy_from_slice(&v.to_le_bytes());
        self.at += 2;
    }
    fn u64(&mut self, v: u64) {
        self.b[self.at..self.at + 8].copy_from_slice(&v.to_le_bytes());
        self.at += 8;
    }
    fn f64(&mut self, v: f64) {
        self.b[self.at..self.at + 8].copy_from_slice(&v.to_le_bytes());
        self.at += 8;
    }
}

struct R<'a> {
    b: &'a [u8],
    at: usize,
}
impl R<'_> {
    fn u64(&mut self) -> u64 {
        self.at += 8;
        u64::from_le_bytes(self.b[self.at - 8..self.at].try_into().unwrap_or([0; 8]))
    }
    fn f64(&mut self) -> f64 {
        self.at += 8;
        f64::from_le_bytes(self.b[self.at - 8..self.at].try_into().unwrap_or([0; 8]))
    }
}

/// Checks length, version and kind; returns a reader positioned after the 4-byte header.
fn open(bytes: &[u8], len: usize, kind: u8) -> Result<(R<'_>, u8), PacketError> {
    if bytes.len() != len {
        return Err(PacketError::Length {
            got: bytes.len(),
            expected: len,
        });
    }
    let version = u16::from_le_bytes([bytes[0], bytes[1]]);
    if version != HIL_VERSION {
        return Err(PacketError::Version(version));
    }
    if bytes[2] != kind {
        return Err(PacketError::Kind {
            got: bytes[2],
            expected: kind,
        });
    }
    Ok((R { b: bytes, at: 4 }, bytes[3]))
}

fn header(buf: &mut [u8], kind: u8, flags: u8) -> W<'_> {
    let mut w = W { b: buf, at: 0 };
    w.u16(HIL_VERSION);
    w.u8(kind);
    w.u8(flags);
    w
}

impl SlaveCommandPacket {
    pub fn encode(&self, buf: &mut [u8; SLAVE_COMMAND_LEN]) {
        let mut w = header(buf, KIND_SLAVE_COMMAND, self.flags);
        w.u64(self.seq);
        w.u64(self.node_time_ns);
        w.f64(self.voltage_v);
        w.f64(self.period_s);
    }
    pub fn decode(b: &[u8]) -> Result<SlaveCommandPacket, PacketError> {
        let (mut r, flags) = open(b, SLAVE_COMMAND_LEN, KIND_SLAVE_COMMAND)?;
        let c = SlaveCommandPacket {
            flags,
            seq: r.u64(),
            node_time_ns: r.u64(),
            voltage_v: r.f64(),
            period_s: r.f64(),
        };
        if !(c.voltage_v.is_finite() && c.period_s.is_finite()) {
            return Err(PacketError::NonFinite);
        }
        Ok(c)
    }
}

impl SlaveSensorPacket {
    pub fn encode(&self, buf: &mut [u8; SLAVE_SENSORS_LEN]) {
        let mut w = header(buf, KIND_SLAVE_SENSORS, self.flags);
        w.u64(self.seq);
        w.u64(self.rig_time_ns);
        w.f64(self.x_um);
        w.f64(self.f_e_n);
        w.f64(self.applied_v);
    }
    pub fn decode(b: &[u8]) -> Result<SlaveSensorPacket, PacketError> {
        let (mut r, flags) = open(b, SLAVE_SENSORS_LEN, KIND_SLAVE_SENSORS)?;
        let s = SlaveSensorPacket {
            flags,
            seq: r.u64(),
            rig_time_ns: r.u64(),
            x_um: r.f64(),
            f_e_n: r.f64(),
            applied_v: r.f64(),
        };
        if ![s.x_um, s.f_e_n, s.applied_v].iter().all(|v| v.is_finite()) {
            return Err(PacketError::NonFinite);
        }
        Ok(s)
    }
}

impl MasterCommandPacket {
    pub fn encode(&self, buf: &mut [u8; MASTER_COMMAND_LEN]) {
        let mut w = header(buf, KIND_MASTER_COMMAND, self.flags);
        w.u64(self.seq);
        w.u64(self.node_time_ns);
        w.f64(self.u_n_m);
        w.f64(self.period_s);
    }
    pub fn decode(b: &[u8]) -> Result<MasterCommandPacket, PacketError> {
        let (mut r, flags) = open(b, MASTER_COMMAND_LEN, KIND_MASTER_COMMAND)?;
        let c = MasterCommandPacket {
            flags,
            seq: r.u64(),
            node_time_ns: r.u64(),
            u_n_m: r.f64(),
            period_s: r.f64(),
        };
        if !(c.u_n_m.is_finite() && c.period_s.is_finite()) {
            return Err(PacketError::NonFinite);
        }
        Ok(c)
    }
}

impl MasterSensorPacket {
    pub fn encode(&self, buf: &mut [u8; MASTER_SENSORS_LEN]) {
        let mut w = header(buf, KIND_MASTER_SENSORS, self.flags);
        w.u64(self.seq);
        w.u64(self.rig_time_ns);
        w.f64(self.theta_rad);
        w.f64(self.theta_dot_rad_s);
        w.f64(self.f_h_n);
        w.f64(self.intended_um);
        w.f64(self.task_s);
    }
    pub fn decode(b: &[u8]) -> Result<MasterSensorPacket, PacketError> {
        let (mut r, flags) = open(b, MASTER_SENSORS_LEN, KIND_MASTER_SENSORS)?;
        let s = MasterSensorPacket {
            flags,
            seq: r.u64(),
            rig_time_ns: r.u64(),
            theta_rad: r.f64(),
            theta_dot_rad_s: r.f64(),
            f_h_n: r.f64(),
            intended_um: r.f64(),
            task_s: r.f64(),
        };
        // Optional fields may be NaN when their flag is clear; the required ones may not.
        let velocity_ok = s.flags & FLAG_HAS_VELOCITY == 0 || s.theta_dot_rad_s.is_finite();
        let operator_ok =
            s.flags & FLAG_HAS_OPERATOR == 0 || (s.intended_um.is_finite() && s.task_s.is_finite());
        if !(s.theta_rad.is_finite() && s.f_h_n.is_finite() && velocity_ok && operator_ok) {
            return Err(PacketError::NonFinite);
        }
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn layouts_match_the_documented_offsets() {
        let mut b = [0u8; SLAVE_COMMAND_LEN];
        SlaveCommandPacket {
            flags: 1,
            seq: 5,
            node_time_ns: 7,
            voltage_v: 42.5,
            period_s: 1e-4,
        }
        .encode(&mut b);
        assert_eq!(&b[0..4], &[1, 0, KIND_SLAVE_COMMAND, 1]);
        assert_eq!(&b[4..12], &5u64.to_le_bytes());
        assert_eq!(&b[12..20], &7u64.to_le_bytes());
        assert_eq!(&b[20..28], &42.5f64.to_le_bytes());
        assert_eq!(&b[28..36], &1e-4f64.to_le_bytes());
        let mut s = [0u8; MASTER_SENSORS_LEN];
        MasterSensorPacket {
            seq: 9,
            theta_rad: 0.5,
            task_s: 3.0,
            ..Default::default()
        }
        .encode(&mut s);
        assert_eq!(&s[4..12], &9u64.to_le_bytes());
        assert_eq!(&s[20..28], &0.5f64.to_le_bytes());
        assert_eq!(&s[52..60], &3.0f64.to_le_bytes());
    }

    #[test]
    fn bad_packets_are_rejected() {
        let mut b = [0u8; SLAVE_SENSORS_LEN];
        SlaveSensorPacket {
            seq: 1,
            x_um: 1.0,
            ..Default::default()
        }
        .encode(&mut b);
        assert!(SlaveSensorPacket::decode(&b).is_ok());
        assert!(matches!(
            SlaveSensorPacket::decode(&b[..40]),
            Err(PacketError::Length { .. })
        ));
        let mut v = b;
        v[0] = 7;
        assert_eq!(SlaveSensorPacket::decode(&v), Err(PacketError::Version(7)));
        let mut k = b;
        k[2] = KIND_MASTER_SENSORS;
        assert!(matches!(
            SlaveSensorPacket::decode(&k),
            Err(PacketError::Kind { .. })
        ));
        let mut n = b;
        n[20..28].copy_from_slice(&f64::NAN.to_le_bytes());
        assert_eq!(SlaveSensorPacket::decode(&n), Err(PacketError::NonFinite));
        // A master reply without velocity may leave it NaN.
        let mut m = [0u8; MASTER_SENSORS_LEN];
        MasterSensorPacket {
            theta_dot_rad_s: f64::NAN,
            intended_um: f64::NAN,
            task_s: f64::NAN,
            ..Default::default()
        }
        .encode(&mut m);
        assert!(MasterSensorPacket::decode(&m).is_ok());
        m[3] = FLAG_HAS_VELOCITY;
        assert_eq!(MasterSensorPacket::decode(&m), Err(PacketError::NonFinite));
    }

    /// The command packets: finite values decode; a non-finite one in either field is refused.
    #[test]
    fn command_packets_refuse_each_non_finite_field() {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            for field in 0..2 {
                let v = |i: usize| if i == field { bad } else { 1.5 };
                let mut b = [0u8; SLAVE_COMMAND_LEN];
                let ok = SlaveCommandPacket {
                    seq: 1,
                    voltage_v: 1.5,
                    period_s: 1e-4,
                    ..Default::default()
                };
                ok.encode(&mut b);
                assert_eq!(SlaveCommandPacket::decode(&b), Ok(ok));
                SlaveCommandPacket {
                    voltage_v: v(0),
                    period_s: v(1),
                    ..ok
                }
                .encode(&mut b);
                assert_eq!(SlaveCommandPacket::decode(&b), Err(PacketError::NonFinite));
                let mut m = [0u8; MASTER_COMMAND_LEN];
                let ok = MasterCommandPacket {
                    seq: 1,
                    u_n_m: 1.5,
                    period_s: 1e-3,
                    ..Default::default()
                };
                ok.encode(&mut m);
                assert_eq!(MasterCommandPacket::decode(&m), Ok(ok));
                MasterCommandPacket {
                    u_n_m: v(0),
                    period_s: v(1),
                    ..ok
                }
                .encode(&mut m);
                assert_eq!(MasterCommandPacket::decode(&m), Err(PacketError::NonFinite));
            }
        }
    }

    /// A master reply with the operator's fields flagged needs both finite; unflagged, either
    /// may be NaN.
    #[test]
    fn operator_fields_are_required_together_when_flagged() {
        let mut m = [0u8; MASTER_SENSORS_LEN];
        for (intended_um, task_s) in [(f64::NAN, 1.0), (1.0, f64::NAN), (f64::NAN, f64::NAN)] {
            let p = MasterSensorPacket {
                intended_um,
                task_s,
                ..Default::default()
            };
            p.encode(&mut m);
            assert!(MasterSensorPacket::decode(&m).is_ok());
            MasterSensorPacket {
                flags: FLAG_HAS_OPERATOR,
                ..p
            }
            .encode(&mut m);
            assert_eq!(MasterSensorPacket::decode(&m), Err(PacketError::NonFinite));
        }
        MasterSensorPacket {
            flags: FLAG_HAS_OPERATOR,
            intended_um: 2.0,
            task_s: 1.0,
            ..Default::default()
        }
        .encode(&mut m);
        assert!(MasterSensorPacket::decode(&m).is_ok());
    }

    proptest! {
        #[test]
        fn round_trips(seq in any::<u64>(), t in any::<u64>(), a in -1e6f64..1e6, b in -1e6f64..1e6, c in -1e6f64..1e6) {
            let mut buf = [0u8; SLAVE_SENSORS_LEN];
            let s = SlaveSensorPacket { flags: 0, seq, rig_time_ns: t, x_um: a, f_e_n: b, applied_v: c };
            s.encode(&mut buf);
            prop_assert_eq!(SlaveSensorPacket::decode(&buf).unwrap(), s);
            let mut buf = [0u8; MASTER_COMMAND_LEN];
            let m = MasterCommandPacket { flags: 1, seq, node_time_ns: t, u_n_m: a, period_s: b };
            m.encode(&mut buf);
            prop_assert_eq!(MasterCommandPacket::decode(&buf).unwrap(), m);
        }

        #[test]
        fn junk_never_panics(bytes in prop::collection::vec(any::<u8>(), 0..80)) {
            let _ = SlaveCommandPacket::decode(&bytes);
            let _ = SlaveSensorPacket::decode(&bytes);
            let _ = MasterCommandPacket::decode(&bytes);
            let _ = MasterSensorPacket::decode(&bytes);
        }

        /// Exact-length packets of each kind with a valid header and a random body: accepted
        /// only as exactly the bytes that re-encode to them, else rejected as non-finite.
        #[test]
        fn valid_headers_with_random_bodies_decode_exactly_or_are_rejected(
            flags in any::<u8>(),
            body in prop::collection::vec(any::<u8>(), MASTER_SENSORS_LEN - 4),
        ) {
            let packet = |kind: u8, len: usize| {
                let mut b = HIL_VERSION.to_le_bytes().to_vec();
                b.push(kind);
                b.push(flags);
                b.extend_from_slice(&body[..len - 4]);
                b
            };
            macro_rules! check {
                ($ty:ty, $kind:expr, $len:expr) => {{
                    let b = packet($kind, $len);
                    match <$ty>::decode(&b) {
                        Ok(p) => {
                            let mut out = [0u8; $len];
                            p.encode(&mut out);
                            prop_assert_eq!(out.to_vec(), b);
                        }
                        Err(e) => prop_assert_eq!(e, PacketError::NonFinite),
                    }
                }};
            }
            check!(SlaveCommandPacket, KIND_SLAVE_COMMAND, SLAVE_COMMAND_LEN);
            check!(SlaveSensorPacket, KIND_SLAVE_SENSORS, SLAVE_SENSORS_LEN);
            check!(MasterCommandPacket, KIND_MASTER_COMMAND, MASTER_COMMAND_LEN);
            check!(MasterSensorPacket, KIND_MASTER_SENSORS, MASTER_SENSORS_LEN);
        }
    }
}
