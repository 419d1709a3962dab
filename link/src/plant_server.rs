//! The reference external plant behind `teleop plant serve`: the built-in plant models as a
//! UDP rig. Each command packet first advances the plant over the wall-clock time since the
//! previous one (under the previous command: the amplifier holds its output), then measures,
//! answers, and applies the new command. The plant thus evolves on this process's own clock,
//! as a real rig does, whatever the node's timing.
//!
//! The rig serves one node at a time, its *peer*: the sender of the first valid command, and
//! then of every command it accepts. A valid command from another address is dropped unanswered
//! and counted (`rejected_sender`), and so is one of the peer's whose sequence number is not
//! newer than the last one applied (`rejected_stale`: a replay, a network duplicate, a command
//! overtaken by a newer one). Once the peer has sent no accepted command for [`PEER_IDLE`], the
//! next valid command, from any address and with any sequence number, starts a new peer: a node
//! that restarts (on the same port or another, its sequence numbers from 1 again) is served after
//! at most that long, well within its probes' patience (each node probes for up to 10 s,
//! `teleop calibrate` for 3 s). `peers` counts the peers served.

use std::net::{SocketAddr, UdpSocket};
use std::time::Duration;

use serde::Serialize;
use teleop_common::driver::{
    Hardware, MasterDriver, SimMaster, SimMasterParams, SimSlave, SimSlaveParams, SlaveDriver,
};
use teleop_common::hil_packet::{
    self, MasterCommandPacket, PacketError, SlaveCommandPacket, FLAG_ENGAGED, FLAG_HAS_OPERATOR,
    FLAG_PROBE,
};
use teleop_common::plant::Scenario;

use crate::rt::monotonic_ns;
use crate::shutdown::Shutdown;

/// Which plant to serve, and what it is made of.
#[derive(Debug, Clone, PartialEq)]
pub enum PlantRole {
    /// The piezo stage, with the cantilever when `contact`.
    Slave {
        params: SimSlaveParams,
        contact: bool,
        /// The rig reports the position (and force) measured this many commands ago: a
        /// sensor chain with its own latency (`--sensor-age-periods`).
        sensor_age_periods: usize,
    },
    /// The master device with the simulated operator performing `scenario`; with `hand_off`,
    /// nobody holds the handle (the rig a calibration drives: it starts at rest at θ = 0).
    Master {
        params: SimMasterParams,
        scenario: Scenario,
        hand_off: bool,
    },
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct PlantCounts {
    pub commands: u64,
    pub probes: u64,
    pub replies: u64,
    pub rejected_length: u64,
    pub rejected_version: u64,
    pub rejected_kind: u64,
    pub rejected_non_finite: u64,
    /// Longest gap between two commands (s): how long the plant ran on a held command.
    pub longest_gap_s: f64,
    /// Replies turned into garbage on purpose (`Faults`).
    pub garbage: u64,
    /// Valid commands from an address other than the peer's, dropped unanswered.
    pub rejected_sender: u64,
    /// The peer's commands whose sequence number was not newer than the last accepted one,
    /// dropped unanswered.
    pub rejected_stale: u64,
    /// Peers served: 1 for one node's run, one more per restart or takeover.
    pub peers: u64,
    /// The master device's last applied command, and whether it said "engaged": what the
    /// handle is left with when the node stops.
    pub last_torque_n_m: Option<f64>,
    pub last_engaged: Option<bool>,
}

/// How long the peer must have been silent (no accepted command) before another sender, or the
/// same one starting its sequence numbers over, becomes the peer.
pub const PEER_IDLE: Duration = Duration::from_millis(500);

/// The node the rig serves.
#[derive(Debug, Clone, Copy)]
struct Peer {
    addr: SocketAddr,
    last_seq: u64,
    last_ns: u64,
}

/// What to do with a valid command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Admission {
    /// The first command of a new peer.
    NewPeer,
    Accept,
    OtherSender,
    Stale,
}

/// Decides on a valid command `seq` from `from` at `now_ns`, updating the peer when accepted.
fn admit(peer: &mut Option<Peer>, from: SocketAddr, seq: u64, now_ns: u64) -> Admission {
    if let Some(p) = peer.as_mut() {
        let live = now_ns.saturating_sub(p.last_ns) < PEER_IDLE.as_nanos() as u64;
        if live {
            if from != p.addr {
                return Admission::OtherSender;
            }
            if seq <= p.last_seq {
                return Admission::Stale;
            }
            p.last_seq = seq;
            p.last_ns = now_ns;
            return Admission::Accept;
        }
    }
    *peer = Some(Peer {
        addr: from,
        last_seq: seq,
        last_ns: now_ns,
    });
    Admission::NewPeer
}

impl PlantCounts {
    fn reject(&mut self, e: PacketError) {
        match e {
            PacketError::Length { .. } => self.rejected_length += 1,
            PacketError::Version(_) => self.rejected_version += 1,
            PacketError::Kind { .. } => self.rejected_kind += 1,
            PacketError::NonFinite => self.rejected_non_finite += 1,
        }
    }

    /// [`admit`], counting a refusal or a new peer; true when the command is to be served.
    fn admitted(&mut self, peer: &mut Option<Peer>, from: SocketAddr, seq: u64, now: u64) -> bool {
        match admit(peer, from, seq, now) {
            Admission::NewPeer => {
                self.peers += 1;
                true
            }
            Admission::Accept => true,
            Admission::OtherSender => {
                self.rejected_sender += 1;
                false
            }
            Admission::Stale => {
                self.rejected_stale += 1;
                false
            }
        }
    }
}

enum Plant {
    Slave(Box<SimSlave>),
    Master(Box<SimMaster>),
}

/// Serves until `shutdown`; the plant's integration step is its parameters'.
/// A fault the server injects, for testing what a node does with a rig that misbehaves.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Faults {
    /// Answer garbage (short, wrong version, wrong kind, NaN, out of range, in turn) from this many seconds
    /// after the first command, for `garbage_for_s`.
    pub garbage_from_s: Option<f64>,
    pub garbage_for_s: f64,
}

/// Serves until `shutdown`; the plant's integration step is its parameters'.
pub fn serve(
    socket: &UdpSocket,
    role: &PlantRole,
    seed: u64,
    shutdown: &Shutdown,
) -> std::io::Result<PlantCounts> {
    serve_with(socket, role, seed, Faults::default(), shutdown)
}

/// [`serve`], injecting `faults`.
pub fn serve_with(
    socket: &UdpSocket,
    role: &PlantRole,
    seed: u64,
    faults: Faults,
    shutdown: &Shutdown,
) -> std::io::Result<PlantCounts> {
    let mut first_ns: Option<u64> = None;
    let mut plant = match role {
        PlantRole::Slave {
            params, contact, ..
        } => Plant::Slave(Box::new(SimSlave::new(params, *contact, seed))),
        PlantRole::Master {
            params,
            scenario,
            hand_off,
        } => Plant::Master(Box::new(if *hand_off {
            SimMaster::without_operator(&params.device, seed)
        } else {
            SimMaster::new(params, *scenario, seed)
        })),
    };
    socket.set_read_timeout(Some(Duration::from_millis(100)))?;
    let mut counts = PlantCounts::default();
    let mut buf = [0u8; 256];
    let mut last_ns: Option<u64> = None;
    let age = match role {
        PlantRole::Slave {
            sensor_age_periods, ..
        } => *sensor_age_periods,
        PlantRole::Master { .. } => 0,
    };
    // The last `age + 1` measurements, oldest first.
    let mut aged: std::collections::VecDeque<teleop_common::driver::SlaveSensors> =
        std::collections::VecDeque::with_capacity(age + 1);
    let mut peer: Option<Peer> = None;
    while !shutdown.requested() {
        let (n, from): (usize, SocketAddr) = match socket.recv_from(&mut buf) {
            Ok(r) => r,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                ) =>
            {
                continue
            }
            Err(e) => return Err(e),
        };
        let now = monotonic_ns();
        // The plant ran on the held command since the last packet; at most 10 s is integrated.
        let elapsed = last_ns.map_or(0.0, |t| (now - t) as f64 * 1e-9).min(10.0);
        let bytes = &buf[..n];
        let reply: Option<Vec<u8>> = match &mut plant {
            Plant::Slave(p) => match SlaveCommandPacket::decode(bytes) {
                Ok(cmd) if !counts.admitted(&mut peer, from, cmd.seq, now) => None,
                Ok(cmd) => {
                    counts.commands += 1;
                    last_ns = Some(now);
                    let fresh = p.read(elapsed).unwrap_or_default();
                    if aged.len() > age {
                        aged.pop_front();
                    }
                    aged.push_back(fresh);
                    let s = aged.front().copied().unwrap_or(fresh);
                    let applied = if cmd.flags & FLAG_PROBE != 0 {
                        counts.probes += 1;
                        p.stage().voltage_v()
                    } else {
                        p.write(cmd.voltage_v).unwrap_or(cmd.voltage_v)
                    };
                    let mut out = [0u8; hil_packet::SLAVE_SENSORS_LEN];
                    hil_packet::SlaveSensorPacket {
                        flags: 0,
                        seq: cmd.seq,
                        rig_time_ns: now,
                        x_um: s.x_um,
                        f_e_n: s.f_e_n,
                        applied_v: applied,
                    }
                    .encode(&mut out);
                    Some(out.to_vec())
                }
                Err(e) => {
                    counts.reject(e);
                    None
                }
            },
            Plant::Master(p) => match MasterCommandPacket::decode(bytes) {
                Ok(cmd) if !counts.admitted(&mut peer, from, cmd.seq, now) => None,
                Ok(cmd) => {
                    counts.commands += 1;
                    last_ns = Some(now);
                    let s = p.read(elapsed).unwrap_or_default();
                    if cmd.flags & FLAG_PROBE != 0 {
                        counts.probes += 1;
                    } else {
                        let _ = p.write(cmd.u_n_m);
                        p.set_engaged(cmd.flags & FLAG_ENGAGED != 0);
                        counts.last_torque_n_m = Some(cmd.u_n_m);
                        counts.last_engaged = Some(cmd.flags & FLAG_ENGAGED != 0);
                    }
                    let operator = p.operator();
                    let op = operator.unwrap_or_default();
                    let mut out = [0u8; hil_packet::MASTER_SENSORS_LEN];
                    hil_packet::MasterSensorPacket {
                        flags: if operator.is_some() {
                            FLAG_HAS_OPERATOR
                        } else {
                            0
                        },
                        seq: cmd.seq,
                        rig_time_ns: now,
                        theta_rad: s.theta_rad,
                        theta_dot_rad_s: f64::NAN,
                        f_h_n: s.f_h_n,
                        intended_um: op.intended_um,
                        task_s: if op.started { op.task_s } else { 0.0 },
                    }
                    .encode(&mut out);
                    Some(out.to_vec())
                }
                Err(e) => {
                    counts.reject(e);
                    None
                }
            },
        };
        if let Some(mut r) = reply {
            counts.longest_gap_s = counts.longest_gap_s.max(elapsed);
            let since_s = (now - *first_ns.get_or_insert(now)) as f64 * 1e-9;
            if faults
                .garbage_from_s
                .is_some_and(|t| since_s >= t && since_s < t + faults.garbage_for_s)
            {
                counts.garbage += 1;
                match counts.garbage % 5 {
                    0 => r[0] = 9,
                    1 => r[2] = 0x33,
                    2 => r[20..28].copy_from_slice(&f64::NAN.to_le_bytes()),
                    // Finite, but no stage's position or device's angle.
                    3 => r[20..28].copy_from_slice(&1e308_f64.to_le_bytes()),
                    _ => r.truncate(20),
                }
            }
            if socket.send_to(&r, from).is_ok() {
                counts.replies += 1;
            }
        }
    }
    Ok(counts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shutdown::Shutdown;
    use teleop_common::config::Config;

    /// A slave rig served on a loopback port, and the node's side of it.
    struct Rig {
        addr: std::net::SocketAddr,
        node: UdpSocket,
        seq: u64,
        shutdown: Shutdown,
        server: std::thread::JoinHandle<PlantCounts>,
    }

    impl Rig {
        fn start(sensor_age_periods: usize) -> Rig {
            let server = UdpSocket::bind("127.0.0.1:0").unwrap();
            let addr = server.local_addr().unwrap();
            let shutdown = Shutdown::manual();
            let stop = shutdown.clone();
            let role = PlantRole::Slave {
                params: Config::default().sim_slave(),
                contact: false,
                sensor_age_periods,
            };
            let server = std::thread::spawn(move || serve(&server, &role, 1, &stop).unwrap());
            let node = UdpSocket::bind("127.0.0.1:0").unwrap();
            node.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
            Rig {
                addr,
                node,
                seq: 0,
                shutdown,
                server,
            }
        }

        /// One command and the rig's answer to it.
        fn send(&mut self, voltage_v: f64, flags: u8) -> hil_packet::SlaveSensorPacket {
            self.seq += 1;
            let mut b = [0u8; hil_packet::SLAVE_COMMAND_LEN];
            SlaveCommandPacket {
                flags,
                seq: self.seq,
                node_time_ns: 0,
                voltage_v,
                period_s: 1e-4,
            }
            .encode(&mut b);
            self.node.send_to(&b, self.addr).unwrap();
            let mut r = [0u8; 64];
            let (n, _) = self.node.recv_from(&mut r).unwrap();
            hil_packet::SlaveSensorPacket::decode(&r[..n]).unwrap()
        }

        fn stop(self) {
            self.shutdown.request();
            self.server.join().unwrap();
        }
    }

    /// PROTOCOL.md's order: each answer carries the measurement taken on the command's arrival
    /// (the previous command's result) and the voltage held from now on for this command (the
    /// command clamped to the amplifier range); a probe changes nothing.
    #[test]
    fn answers_measure_before_applying_and_report_the_clamped_new_command() {
        let mut rig = Rig::start(0);
        let first = rig.send(60.0, 0);
        assert_eq!(first.applied_v, 60.0);
        assert!(first.x_um.abs() < 1.0, "measured before 60 V was applied");
        std::thread::sleep(Duration::from_millis(50));
        let second = rig.send(150.0, 0);
        assert!(
            second.x_um > 30.0,
            "60 V held for 50 ms: {} um",
            second.x_um
        );
        assert_eq!(second.applied_v, 100.0, "the new command, clamped");
        assert!(second.rig_time_ns > first.rig_time_ns);
        std::thread::sleep(Duration::from_millis(5));
        let probe = rig.send(0.0, FLAG_PROBE);
        assert_eq!(probe.applied_v, 100.0, "a probe reports the held voltage");
        assert!(
            probe.x_um > second.x_um,
            "100 V held since the second command"
        );
        rig.stop();
    }

    /// `--sensor-age-periods 1`: each answer carries the measurement the previous command's
    /// arrival took, so the 60 V step shows one answer later than on a rig without that age.
    #[test]
    fn a_sensor_age_delays_the_reported_position_by_that_many_commands() {
        let mut rig = Rig::start(1);
        let mut send = |voltage_v: f64| {
            let x_um = rig.send(voltage_v, 0).x_um;
            std::thread::sleep(Duration::from_millis(50));
            x_um
        };
        let (a, b, c) = (send(60.0), send(60.0), send(60.0));
        assert!(a.abs() < 1.0 && b.abs() < 1.0, "{a} {b}: one command old");
        assert!(c > 30.0, "60 V held since the first command: {c} um");
        rig.stop();
    }

    /// One peer at a time: another sender is refused while the peer is live, a sequence number
    /// that is not newer is refused, and after [`PEER_IDLE`] of silence anyone (a restarted node
    /// counting from 1 again) becomes the peer.
    #[test]
    fn admission_serves_one_peer_newer_commands_and_a_restart_after_silence() {
        let a: SocketAddr = "127.0.0.1:1000".parse().unwrap();
        let b: SocketAddr = "127.0.0.1:2000".parse().unwrap();
        let idle = PEER_IDLE.as_nanos() as u64;
        let mut peer = None;
        let t0 = 1_000_000;
        assert_eq!(admit(&mut peer, a, 1, t0), Admission::NewPeer);
        assert_eq!(admit(&mut peer, b, 1, t0 + 1), Admission::OtherSender);
        assert_eq!(admit(&mut peer, a, 3, t0 + 2), Admission::Accept);
        assert_eq!(admit(&mut peer, a, 2, t0 + 3), Admission::Stale);
        assert_eq!(admit(&mut peer, a, 3, t0 + 4), Admission::Stale);
        // Refused packets do not keep the peer alive; accepted ones do.
        assert_eq!(admit(&mut peer, a, 4, t0 + idle - 1), Admission::Accept);
        assert_eq!(
            admit(&mut peer, b, 9, t0 + 2 * idle - 2),
            Admission::OtherSender
        );
        // Silent for PEER_IDLE: the same address starting over is a new peer...
        let t1 = t0 + 2 * idle;
        assert_eq!(admit(&mut peer, a, 1, t1), Admission::NewPeer);
        assert_eq!(admit(&mut peer, a, 2, t1 + 1), Admission::Accept);
        // ...and so is another address.
        let t2 = t1 + 1 + idle;
        assert_eq!(admit(&mut peer, b, 7, t2), Admission::NewPeer);
        assert_eq!(admit(&mut peer, a, 8, t2 + 1), Admission::OtherSender);
    }
}
