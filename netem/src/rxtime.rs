//! Receive with kernel arrival timestamps (`SO_TIMESTAMPNS`).
//!
//! Delays are scheduled from the moment the kernel received a packet, not
//! from when a (possibly late-woken) proxy thread read it, so reader
//! wake-up latency does not add to the configured delay. (Right after the
//! first socket in the system enables stamping, the kernel may stamp a few
//! packets at read time instead; that only loses the correction.)

use std::io;
use std::net::SocketAddr;
use std::time::{SystemTime, UNIX_EPOCH};

use crate::timing::{Clock, Nanos};

/// One received packet/chunk.
pub(crate) struct Rx {
    pub len: usize,
    /// Sender address (unconnected sockets).
    pub from: Option<SocketAddr>,
    /// Arrival time on our clock (kernel timestamp if available, else now).
    pub arrival: Nanos,
}

/// Per-thread receive state (control-message buffer).
pub(crate) struct Receiver {
    #[cfg(target_os = "linux")]
    cmsg: Vec<u8>,
}

impl Receiver {
    /// Enables kernel timestamps on `sock`; timestamps are simply absent if
    /// that fails.
    pub fn new<S: std::os::fd::AsFd>(sock: &S) -> Self {
        #[cfg(target_os = "linux")]
        {
            use nix::sys::socket::{setsockopt, sockopt};
            if let Err(e) = setsockopt(sock, sockopt::ReceiveTimestampns, &true) {
                tracing::debug!("SO_TIMESTAMPNS unavailable: {e}");
            }
            Self {
                cmsg: nix::cmsg_space!(nix::sys::time::TimeSpec),
            }
        }
        #[cfg(not(target_os = "linux"))]
        {
            let _ = sock;
            Self {}
        }
    }

    /// Like `recv`/`recv_from`. Read timeouts set with std show up as
    /// `WouldBlock`; `Ok` with `len == 0` on a stream means EOF.
    #[cfg(target_os = "linux")]
    pub fn recv<S: std::os::fd::AsRawFd>(
        &mut self,
        sock: &S,
        buf: &mut [u8],
        clock: &Clock,
    ) -> io::Result<Rx> {
        use nix::sys::socket::{recvmsg, ControlMessageOwned, MsgFlags, SockaddrStorage};
        let mut iov = [io::IoSliceMut::new(buf)];
        let msg = recvmsg::<SockaddrStorage>(
            sock.as_raw_fd(),
            &mut iov,
            Some(&mut self.cmsg),
            MsgFlags::empty(),
        )
        .map_err(io::Error::from)?;
        let mut kernel_ns = None;
        if let Ok(cmsgs) = msg.cmsgs() {
            for c in cmsgs {
                if let ControlMessageOwned::ScmTimestampns(t) = c {
                    kernel_ns =
                        Some(i128::from(t.tv_sec()) * 1_000_000_000 + i128::from(t.tv_nsec()));
                }
            }
        }
        let from = msg.address.and_then(|a| {
            if let Some(v4) = a.as_sockaddr_in() {
                Some(SocketAddr::V4((*v4).into()))
            } else {
                a.as_sockaddr_in6().map(|v6| SocketAddr::V6((*v6).into()))
            }
        });
        Ok(Rx {
            len: msg.bytes,
            from,
            arrival: arrival(clock, kernel_ns),
        })
    }

    #[cfg(not(target_os = "linux"))]
    pub fn recv<S: std::os::fd::AsRawFd>(
        &mut self,
        sock: &S,
        buf: &mut [u8],
        clock: &Clock,
    ) -> io::Result<Rx> {
        // Portable fallback: no kernel timestamps.
        let _ = (sock, buf, clock);
        Err(io::Error::other("kernel receive timestamps need Linux"))
    }
}

/// Maps a kernel CLOCK_REALTIME stamp to our monotonic clock via the current
/// lag (realtime now − stamp); the lag is µs–ms, so clock slewing is
/// irrelevant. Implausible lags (clock steps) fall back to "now".
///
/// The realtime clock is read *before* the monotonic one, so a preemption
/// between the two reads can only make the lag look shorter and the arrival
/// later: a packet may leave late, never before its configured delay. (Read
/// the other way round, a 230 µs preemption on a loaded 2-core machine once
/// released a 5 ms-delayed packet 230 µs early.) The pair is re-read when a
/// preemption shows up as a gap between two realtime reads.
fn arrival(clock: &Clock, kernel_ns: Option<i128>) -> Nanos {
    let Some(k) = kernel_ns else {
        return clock.now();
    };
    let mut best: Option<(i128, Nanos)> = None;
    for _ in 0..3 {
        let (Some(r1), now, Some(r2)) = (realtime_ns(), clock.now(), realtime_ns()) else {
            return clock.now();
        };
        best = Some((r1, now));
        if r2 - r1 <= MAX_READ_GAP_NS {
            break;
        }
    }
    let Some((real, now)) = best else {
        return clock.now();
    };
    let lag = real - k;
    if (0..1_000_000_000).contains(&lag) {
        now.saturating_sub(lag as Nanos)
    } else {
        now
    }
}

/// Two back-to-back clock reads further apart than this were preempted.
const MAX_READ_GAP_NS: i128 = 20_000;

fn realtime_ns() -> Option<i128> {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .ok()
        .map(|d| d.as_nanos() as i128)
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;
    use std::net::UdpSocket;

    #[test]
    fn udp_arrival_is_kernel_time_not_read_time() {
        let clock = Clock::new();
        let a = UdpSocket::bind("127.0.0.1:0").unwrap();
        let b = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut rx = Receiver::new(&a);
        // The kernel turns receive stamping on via deferred work; until then
        // it stamps at read time (harmless for a long-lived proxy socket).
        std::thread::sleep(std::time::Duration::from_millis(50));
        b.send_to(b"hi", a.local_addr().unwrap()).unwrap();
        let sent = clock.now();
        std::thread::sleep(std::time::Duration::from_millis(30));
        let mut buf = [0u8; 16];
        let r = rx.recv(&a, &mut buf, &clock).unwrap();
        assert_eq!(&buf[..r.len], b"hi");
        assert_eq!(r.from, Some(b.local_addr().unwrap()));
        // Stamped at arrival (~send time), not 30 ms later at read time.
        assert!(r.arrival < sent + 10_000_000, "arrival not from the kernel");
    }

    #[test]
    fn mapped_arrival_is_never_before_the_stamp() {
        // A stamp taken "now" on the realtime clock maps to no earlier than the monotonic
        // time read just before it, however the reads inside are scheduled.
        let clock = Clock::new();
        for _ in 0..10_000 {
            let before = clock.now();
            let k = realtime_ns().unwrap();
            let a = arrival(&clock, Some(k));
            assert!(a >= before, "mapped {} ns before the stamp", before - a);
        }
    }
}
