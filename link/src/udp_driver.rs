//! The `udp` hardware drivers: each control period the node sends one command packet to the
//! rig and waits, up to a budget inside the period, for the sensor reply that echoes its
//! sequence number. Late, missing, malformed, wrong-version, duplicated and stale replies are
//! counted and never used; the node decides what a missing reading means (reuse the last one
//! for a few periods, then the safe state).

use std::net::{SocketAddr, UdpSocket};
use std::time::Duration;

use serde::Serialize;
use teleop_common::driver::{
    DriverError, DriverParams, DriverTiming, Hardware, MasterDriver, MasterSensors, OperatorState,
    SlaveDriver, SlaveSensors,
};
use teleop_common::hil_packet::{
    self, MasterCommandPacket, PacketError, SlaveCommandPacket, FLAG_ENGAGED, FLAG_ESTOP_BUTTON,
    FLAG_HAS_OPERATOR, FLAG_PROBE,
};
use teleop_common::histogram::Histogram;

use crate::rt::monotonic_ns;

/// Counts of the exchange with the rig, and the round-trip histogram.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RigCounts {
    pub commands: u64,
    pub replies: u64,
    /// No answer within the budget.
    pub missing: u64,
    /// Answers that came after their budget (they carry an older sequence number).
    pub late: u64,
    pub duplicates: u64,
    pub bad_length: u64,
    pub bad_version: u64,
    pub bad_kind: u64,
    pub non_finite: u64,
    /// Answers with a value no rig has (`max_position_um`, `max_force_n`, the amplifier's range).
    pub out_of_range: u64,
    pub wrong_sender: u64,
    pub send_errors: u64,
    pub rtt_p50_us: f64,
    pub rtt_p99_us: f64,
}

/// How long a probe waits for its answer. A probe comes before the loop, to a rig that has been
/// idle: waking it (and its vCPU, in a VM) takes far longer than a control period's reply
/// budget, so every probe was late for that budget on a slow host, and the node or calibration
/// gave up on a rig that was there. The attempts of a rig that is absent take as long as
/// before, when each waited one budget and then slept 10 ms.
pub const PROBE_WAIT: Duration = Duration::from_millis(10);

struct Exchange {
    socket: UdpSocket,
    max_position_um: f64,
    max_force_n: f64,
    peer: SocketAddr,
    budget: Duration,
    seq: u64,
    last_seq_answered: u64,
    counts: RigCounts,
    rtt: Histogram,
    buf: [u8; 128],
}

impl Exchange {
    fn open(p: &DriverParams) -> Result<Exchange, DriverError> {
        let peer: SocketAddr = p
            .peer
            .parse()
            .map_err(|_| DriverError::Failed(format!("rig address {:?} is not IP:PORT", p.peer)))?;
        let socket = UdpSocket::bind(&p.bind)
            .map_err(|e| DriverError::Failed(format!("cannot bind {}: {e}", p.bind)))?;
        socket
            .set_nonblocking(true)
            .map_err(|e| DriverError::Failed(format!("socket: {e}")))?;
        Ok(Exchange {
            socket,
            max_position_um: p.max_position_um,
            max_force_n: p.max_force_n,
            peer,
            budget: Duration::from_micros(p.reply_budget_us),
            seq: 0,
            last_seq_answered: 0,
            counts: RigCounts::default(),
            rtt: Histogram::new(20_000),
            buf: [0; 128],
        })
    }

    /// Sends one command (its `flags` as in the packet) and waits for its answer until the
    /// budget is used up: the loop's reply budget, or [`PROBE_WAIT`] for a probe. An answer
    /// that is not `plausible` is counted and not used.
    fn round_trip<T>(
        &mut self,
        packet: &[u8],
        flags: u8,
        decode: impl Fn(&[u8]) -> Result<(u64, T), PacketError>,
        plausible: impl Fn(&T) -> bool,
    ) -> Option<T> {
        let budget = if flags & FLAG_PROBE != 0 {
            PROBE_WAIT
        } else {
            self.budget
        };
        let sent = monotonic_ns();
        self.counts.commands += 1;
        if self.socket.send_to(packet, self.peer).is_err() {
            self.counts.send_errors += 1;
        }
        let deadline = sent + budget.as_nanos() as u64;
        loop {
            let now = monotonic_ns();
            if now >= deadline {
                self.counts.missing += 1;
                return None;
            }
            // A socket read timeout has jiffy (ms) resolution: wait with ppoll instead.
            if !wait_readable(&self.socket, deadline - now) {
                continue;
            }
            let (n, from) = match self.socket.recv_from(&mut self.buf) {
                Ok(r) => r,
                Err(_) => continue, // spurious wake-up, or ICMP refusal from an absent rig
            };
            if from != self.peer {
                self.counts.wrong_sender += 1;
                continue;
            }
            match decode(&self.buf[..n]) {
                // Judged before its sequence number, as a malformed reply is: late or not.
                Ok((_, value)) if !plausible(&value) => self.counts.out_of_range += 1,
                Ok((seq, value)) if seq == self.seq => {
                    if seq == self.last_seq_answered {
                        self.counts.duplicates += 1;
                        continue;
                    }
                    self.last_seq_answered = seq;
                    self.counts.replies += 1;
                    self.rtt.add_ns(monotonic_ns() - sent);
                    return Some(value);
                }
                Ok((seq, _)) if seq < self.seq && seq == self.last_seq_answered => {
                    self.counts.duplicates += 1
                }
                Ok((seq, _)) if seq < self.seq => self.counts.late += 1,
                Ok(_) => self.counts.late += 1, // a sequence number from the future: not ours
                Err(PacketError::Length { .. }) => self.counts.bad_length += 1,
                Err(PacketError::Version(_)) => self.counts.bad_version += 1,
                Err(PacketError::Kind { .. }) => self.counts.bad_kind += 1,
                Err(PacketError::NonFinite) => self.counts.non_finite += 1,
            }
        }
    }

    /// The error of a rig that answered no probe, or of probes stopped (`going` false).
    fn silent_or_stopped(&self, going: bool) -> DriverError {
        let c = &self.counts;
        let malformed = c.bad_length + c.bad_version + c.bad_kind + c.non_finite;
        if going && c.out_of_range + malformed > 0 {
            DriverError::Failed(format!(
                "the rig at {} answers, but no reply was usable: {} out of range (max_position_um, max_force_n, the amplifier's range), {malformed} malformed",
                self.peer, c.out_of_range
            ))
        } else if going {
            DriverError::Failed(format!("the rig at {} does not answer", self.peer))
        } else {
            DriverError::Failed(format!(
                "stopped while waiting for the rig at {}",
                self.peer
            ))
        }
    }

    /// The reading the last command's reply carried, once.
    fn reply<T>(&self, pending: &mut Option<T>) -> Result<T, DriverError> {
        pending.take().ok_or(DriverError::Missed(
            "no answer to the command within the budget",
        ))
    }

    fn counts(&self) -> RigCounts {
        RigCounts {
            rtt_p50_us: self.rtt.quantile_us(0.5),
            rtt_p99_us: self.rtt.quantile_us(0.99),
            ..self.counts.clone()
        }
    }
}

/// Waits until `socket` is readable or `timeout_ns` has passed (nanosecond resolution).
fn wait_readable(socket: &UdpSocket, timeout_ns: u64) -> bool {
    use std::os::fd::AsRawFd;
    let mut fd = libc::pollfd {
        fd: socket.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: (timeout_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (timeout_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: one valid pollfd and a valid timespec; a null signal mask means "unchanged".
    #[allow(unsafe_code)]
    let r = unsafe { libc::ppoll(&mut fd, 1, &ts, std::ptr::null()) };
    r > 0 && fd.revents & libc::POLLIN != 0
}

/// The slave's `udp` driver.
pub struct UdpSlaveDriver {
    x: Exchange,
    pending: Option<SlaveSensors>,
    v_range: (f64, f64),
    period_s: f64,
}

impl UdpSlaveDriver {
    /// `v_range`: the amplifier range the node assumes when the rig does not report a voltage.
    pub fn open(
        p: &DriverParams,
        v_range: (f64, f64),
        period_s: f64,
    ) -> Result<UdpSlaveDriver, DriverError> {
        Ok(UdpSlaveDriver {
            x: Exchange::open(p)?,
            pending: None,
            v_range,
            period_s,
        })
    }

    /// Asks the rig for its state without driving it; returns the sensors and the voltage the
    /// amplifier applies now. Each of the `attempts` waits up to [`PROBE_WAIT`] for its answer.
    pub fn probe(&mut self, attempts: u32) -> Result<(SlaveSensors, f64), DriverError> {
        self.probe_while(attempts, || true)
    }

    /// [`Self::probe`], giving up as soon as `go_on` says so (a node asked to stop while it
    /// waits: up to 1000 probes are ten seconds).
    pub fn probe_while(
        &mut self,
        attempts: u32,
        go_on: impl Fn() -> bool,
    ) -> Result<(SlaveSensors, f64), DriverError> {
        let r = (0..attempts)
            .take_while(|_| go_on())
            .find_map(|_| self.exchange(0.0, FLAG_PROBE))
            .ok_or_else(|| self.x.silent_or_stopped(go_on()))?;
        Ok((
            SlaveSensors {
                x_um: r.x_um,
                f_e_n: r.f_e_n,
            },
            r.applied_v,
        ))
    }

    fn exchange(&mut self, voltage_v: f64, flags: u8) -> Option<hil_packet::SlaveSensorPacket> {
        self.x.seq += 1;
        let cmd = SlaveCommandPacket {
            flags,
            seq: self.x.seq,
            node_time_ns: monotonic_ns(),
            voltage_v,
            period_s: self.period_s,
        };
        let mut b = [0u8; hil_packet::SLAVE_COMMAND_LEN];
        cmd.encode(&mut b);
        let (x_max, f_max) = (self.x.max_position_um, self.x.max_force_n);
        let (v0, v1) = self.v_range;
        let span = v1 - v0;
        self.x.round_trip(
            &b,
            flags,
            |bytes| hil_packet::SlaveSensorPacket::decode(bytes).map(|s| (s.seq, s)),
            |s| {
                s.x_um.abs() <= x_max
                    && s.f_e_n.abs() <= f_max
                    && (v0 - span..=v1 + span).contains(&s.applied_v)
            },
        )
    }

    /// One command, clamped to the amplifier range, and the rig's whole answer (with its
    /// clock and the voltage it applies), or `None` when none came within the budget: what
    /// `teleop calibrate` records.
    pub fn command(&mut self, voltage_v: f64) -> Option<hil_packet::SlaveSensorPacket> {
        self.exchange(voltage_v.clamp(self.v_range.0, self.v_range.1), 0)
    }

    pub fn counts(&self) -> RigCounts {
        self.x.counts()
    }
}

impl Hardware for UdpSlaveDriver {
    type Sensors = SlaveSensors;

    fn read(&mut self, _period_s: f64) -> Result<SlaveSensors, DriverError> {
        self.x.reply(&mut self.pending)
    }

    fn name(&self) -> &'static str {
        "udp"
    }

    fn timing(&self) -> DriverTiming {
        DriverTiming::OwnClock
    }

    fn stats(&self) -> Option<serde_json::Value> {
        serde_json::to_value(self.counts()).ok()
    }
}

impl SlaveDriver for UdpSlaveDriver {
    fn write(&mut self, voltage_v: f64) -> Result<f64, DriverError> {
        let v = voltage_v.clamp(self.v_range.0, self.v_range.1);
        let reply = self.exchange(v, 0);
        self.pending = reply.map(|r| SlaveSensors {
            x_um: r.x_um,
            f_e_n: r.f_e_n,
        });
        Ok(reply.map_or(v, |r| r.applied_v))
    }
}

/// The master's `udp` driver.
pub struct UdpMasterDriver {
    x: Exchange,
    pending: Option<MasterSensors>,
    engaged: bool,
    period_s: f64,
    operator: Option<OperatorState>,
    kp_um: f64,
    offset_um: f64,
    last_rig_time_ns: u64,
}

impl UdpMasterDriver {
    pub fn open(
        p: &DriverParams,
        period_s: f64,
        kp_um: f64,
        offset_um: f64,
    ) -> Result<UdpMasterDriver, DriverError> {
        Ok(UdpMasterDriver {
            x: Exchange::open(p)?,
            pending: None,
            engaged: false,
            period_s,
            operator: None,
            kp_um,
            offset_um,
            last_rig_time_ns: 0,
        })
    }

    /// Waits until the rig answers a probe: each of the `attempts` waits up to [`PROBE_WAIT`].
    pub fn probe(&mut self, attempts: u32) -> Result<MasterSensors, DriverError> {
        self.probe_while(attempts, || true)
    }

    /// [`Self::probe`], giving up as soon as `go_on` says so.
    pub fn probe_while(
        &mut self,
        attempts: u32,
        go_on: impl Fn() -> bool,
    ) -> Result<MasterSensors, DriverError> {
        (0..attempts)
            .take_while(|_| go_on())
            .find_map(|_| self.exchange(0.0, FLAG_PROBE))
            .ok_or_else(|| self.x.silent_or_stopped(go_on()))
    }

    /// One command outside a node's loop (`teleop calibrate --role master`): sends the torque
    /// and returns the rig's answer, its clock (ns; 0: none) and the readings measured on the
    /// command's arrival, before the rig applies it.
    pub fn command(&mut self, u_n_m: f64) -> Option<(u64, MasterSensors)> {
        let s = self.exchange(u_n_m, 0)?;
        Some((self.last_rig_time_ns, s))
    }

    fn exchange(&mut self, u_n_m: f64, extra: u8) -> Option<MasterSensors> {
        self.x.seq += 1;
        let flags = extra | if self.engaged { FLAG_ENGAGED } else { 0 };
        let cmd = MasterCommandPacket {
            flags,
            seq: self.x.seq,
            node_time_ns: monotonic_ns(),
            u_n_m,
            period_s: self.period_s,
        };
        let mut b = [0u8; hil_packet::MASTER_COMMAND_LEN];
        cmd.encode(&mut b);
        let (x_max, f_max) = (self.x.max_position_um, self.x.max_force_n);
        let (kp_um, offset_um) = (self.kp_um, self.offset_um);
        let reply = self.x.round_trip(
            &b,
            flags,
            |bytes| hil_packet::MasterSensorPacket::decode(bytes).map(|s| (s.seq, s)),
            |s| {
                let operator_ok = s.flags & FLAG_HAS_OPERATOR == 0
                    || (s.intended_um.abs() <= x_max
                        && s.task_s.abs() <= crate::node::DURATION_MAX_S);
                (kp_um * s.theta_rad + offset_um).abs() <= x_max
                    && s.f_h_n.abs() <= f_max
                    && operator_ok
            },
        )?;
        self.last_rig_time_ns = reply.rig_time_ns;
        self.operator = (reply.flags & FLAG_HAS_OPERATOR != 0).then(|| OperatorState {
            intended_um: reply.intended_um,
            master_um: self.kp_um * reply.theta_rad + self.offset_um,
            task_s: reply.task_s.max(0.0),
            started: reply.task_s > 0.0,
        });
        Some(MasterSensors {
            theta_rad: reply.theta_rad,
            f_h_n: reply.f_h_n,
            estop_pressed: reply.flags & FLAG_ESTOP_BUTTON != 0,
        })
    }

    pub fn counts(&self) -> RigCounts {
        self.x.counts()
    }
}

impl Hardware for UdpMasterDriver {
    type Sensors = MasterSensors;

    fn read(&mut self, _period_s: f64) -> Result<MasterSensors, DriverError> {
        self.x.reply(&mut self.pending)
    }

    fn name(&self) -> &'static str {
        "udp"
    }

    fn timing(&self) -> DriverTiming {
        DriverTiming::OwnClock
    }

    fn stats(&self) -> Option<serde_json::Value> {
        serde_json::to_value(self.counts()).ok()
    }
}

impl MasterDriver for UdpMasterDriver {
    fn write(&mut self, u_n_m: f64) -> Result<(), DriverError> {
        self.pending = self.exchange(u_n_m, 0);
        Ok(())
    }

    fn set_engaged(&mut self, engaged: bool) {
        self.engaged = engaged;
    }

    fn operator(&self) -> Option<OperatorState> {
        self.operator
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fake rig that answers command `k` according to `script(k)`.
    fn fake_rig(
        script: fn(u64, &hil_packet::SlaveSensorPacket) -> Vec<Vec<u8>>,
    ) -> (String, std::thread::JoinHandle<()>) {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = sock.local_addr().unwrap().to_string();
        let h = std::thread::spawn(move || {
            sock.set_read_timeout(Some(Duration::from_millis(500)))
                .unwrap();
            let mut buf = [0u8; 128];
            while let Ok((n, from)) = sock.recv_from(&mut buf) {
                let Ok(cmd) = SlaveCommandPacket::decode(&buf[..n]) else {
                    continue;
                };
                let good = hil_packet::SlaveSensorPacket {
                    seq: cmd.seq,
                    x_um: cmd.seq as f64,
                    applied_v: cmd.voltage_v,
                    ..Default::default()
                };
                for p in script(cmd.seq, &good) {
                    let _ = sock.send_to(&p, from);
                }
            }
        });
        (addr, h)
    }

    /// A slave driver of the rig at `addr`, 0–100 V at 10 kHz, with a reply budget of `budget_us`.
    fn driver_of(addr: String, budget_us: u64) -> UdpSlaveDriver {
        let params = DriverParams {
            peer: addr,
            bind: "127.0.0.1:0".into(),
            reply_budget_us: budget_us,
            ..DriverParams::default()
        };
        UdpSlaveDriver::open(&params, (0.0, 100.0), 1e-4).unwrap()
    }

    fn enc(s: &hil_packet::SlaveSensorPacket) -> Vec<u8> {
        let mut b = [0u8; hil_packet::SLAVE_SENSORS_LEN];
        s.encode(&mut b);
        b.to_vec()
    }

    #[test]
    fn a_probe_waits_for_a_rig_slower_than_the_budget_and_the_loop_does_not() {
        // Every answer 2 ms late: an idle rig's wake-up, many times the 60 µs budget.
        let (addr, h) = fake_rig(|_, good| {
            std::thread::sleep(Duration::from_millis(2));
            vec![enc(good)]
        });
        let mut d = driver_of(addr, 60);
        let (first, _) = d.probe(3).expect("the probe waits out the rig");
        assert_eq!(first.x_um, 1.0, "the first probe's own answer");
        // The loop's exchanges keep the budget: the same rig is missing there.
        d.write(10.0).unwrap();
        assert!(matches!(d.read(1e-4), Err(DriverError::Missed(_))));
        let c = d.counts();
        assert_eq!((c.commands, c.replies, c.missing), (2, 1, 1), "{c:?}");
        drop(d);
        h.join().unwrap();
    }

    #[test]
    fn bad_late_and_duplicate_replies_are_counted_and_never_used() {
        let (addr, h) = fake_rig(|seq, good| match seq {
            // 1: a good answer, then the same answer again (a duplicate).
            1 => vec![enc(good), enc(good)],
            // 2: wrong version, wrong length, NaN, then nothing: missing.
            2 => {
                let mut v = enc(good);
                v[0] = 9;
                let mut nan = enc(good);
                nan[20..28].copy_from_slice(&f64::NAN.to_le_bytes());
                vec![v, enc(good)[..30].to_vec(), nan]
            }
            // 3: the answer to an older command, then the right one.
            3 => vec![
                enc(&hil_packet::SlaveSensorPacket { seq: 1, ..*good }),
                enc(good),
            ],
            _ => vec![enc(good)],
        });
        let mut d = driver_of(addr, 20_000);
        assert_eq!(d.write(10.0).unwrap(), 10.0);
        assert_eq!(d.read(1e-4).unwrap().x_um, 1.0);
        d.write(20.0).unwrap();
        assert!(
            matches!(d.read(1e-4), Err(DriverError::Missed(_))),
            "no valid answer to command 2"
        );
        d.write(30.0).unwrap();
        assert_eq!(d.read(1e-4).unwrap().x_um, 3.0);
        let c = d.counts();
        assert_eq!((c.commands, c.replies, c.missing), (3, 2, 1));
        assert_eq!((c.bad_version, c.bad_length, c.non_finite), (1, 1, 1));
        assert_eq!(c.out_of_range, 0);
        // The duplicate of 1 arrived while waiting for 2, the stale 1 while waiting for 3.
        assert_eq!(c.duplicates + c.late, 2, "{c:?}");
        // Out of range commands are clamped before they leave.
        assert_eq!(d.write(500.0).unwrap(), 100.0);
        drop(d);
        h.join().unwrap();
    }

    #[test]
    fn replies_no_rig_has_are_counted_and_never_used() {
        // Finite, but 1e308 µm, 5 mm past the default bound, a 2 kN load cell, 1e308 V and
        // 201 V (more than the 0–100 V amplifier's span past its range).
        let (addr, h) = fake_rig(|seq, good| {
            let bad = match seq {
                1 => hil_packet::SlaveSensorPacket {
                    x_um: 1e308,
                    ..*good
                },
                2 => hil_packet::SlaveSensorPacket {
                    x_um: -15_000.0,
                    ..*good
                },
                3 => hil_packet::SlaveSensorPacket {
                    f_e_n: 2_000.0,
                    ..*good
                },
                4 => hil_packet::SlaveSensorPacket {
                    applied_v: 1e308,
                    ..*good
                },
                5 => hil_packet::SlaveSensorPacket {
                    applied_v: 201.0,
                    ..*good
                },
                // Exactly the span past the range: a reading, if a strange one.
                6 => hil_packet::SlaveSensorPacket {
                    applied_v: 200.0,
                    ..*good
                },
                _ => return vec![enc(good)],
            };
            vec![enc(&bad)]
        });
        let mut d = driver_of(addr, 20_000);
        for _ in 1..=5 {
            d.write(10.0).unwrap();
            assert!(matches!(d.read(1e-4), Err(DriverError::Missed(_))));
        }
        assert_eq!(d.write(10.0).unwrap(), 200.0);
        assert_eq!(d.read(1e-4).unwrap().x_um, 6.0);
        let c = d.counts();
        assert_eq!((c.out_of_range, c.missing, c.replies), (5, 5, 1), "{c:?}");
        drop(d);
        h.join().unwrap();

        // The master: a handle angle whose position (kp · θ) is past the bound, a handle
        // force, and an operator's task time no run has.
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = sock.local_addr().unwrap().to_string();
        let h = std::thread::spawn(move || {
            sock.set_read_timeout(Some(Duration::from_millis(500)))
                .unwrap();
            let mut buf = [0u8; 128];
            while let Ok((n, from)) = sock.recv_from(&mut buf) {
                let Ok(cmd) = MasterCommandPacket::decode(&buf[..n]) else {
                    continue;
                };
                let good = hil_packet::MasterSensorPacket {
                    seq: cmd.seq,
                    flags: FLAG_HAS_OPERATOR,
                    theta_rad: 0.1,
                    task_s: 1.0,
                    ..Default::default()
                };
                let reply = match cmd.seq {
                    1 => hil_packet::MasterSensorPacket {
                        theta_rad: 1e308,
                        ..good
                    },
                    2 => hil_packet::MasterSensorPacket {
                        f_h_n: -1e308,
                        ..good
                    },
                    3 => hil_packet::MasterSensorPacket {
                        task_s: 1e308,
                        ..good
                    },
                    4 => hil_packet::MasterSensorPacket {
                        intended_um: 1e6,
                        ..good
                    },
                    _ => good,
                };
                let mut b = [0u8; hil_packet::MASTER_SENSORS_LEN];
                reply.encode(&mut b);
                let _ = sock.send_to(&b, from);
            }
        });
        let params = DriverParams {
            peer: addr,
            bind: "127.0.0.1:0".into(),
            reply_budget_us: 20_000,
            ..DriverParams::default()
        };
        // 100 µm per 180°: θ = 1e308 is far past 10 mm, θ = 0.1 rad is 3.2 µm.
        let mut m =
            UdpMasterDriver::open(&params, 1e-3, 100.0 / std::f64::consts::PI, 0.0).unwrap();
        for _ in 1..=4 {
            m.write(0.0).unwrap();
            assert!(matches!(m.read(1e-3), Err(DriverError::Missed(_))));
        }
        m.write(0.0).unwrap();
        assert_eq!(m.read(1e-3).unwrap().theta_rad, 0.1);
        let c = m.counts();
        assert_eq!((c.out_of_range, c.replies), (4, 1), "{c:?}");
        drop(m);
        h.join().unwrap();
    }
}
