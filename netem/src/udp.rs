//! UDP proxy: one listening socket per link, one connected upstream socket
//! per client source address (so replies map back), idle mappings expire.

use std::collections::HashMap;
use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use crate::endpoint::LinkSpec;
use crate::pipeline::{stream_id, Decision, DropCause, Mode, Pipeline, DATAGRAM_OVERHEAD};
use crate::release::{Job, Releaser, Sink};
use crate::rxtime::{Receiver, Rx};
use crate::shared::{spawn_named, Inner};
use crate::stats::DirCounters;
use crate::timing::Nanos;

/// Largest UDP payload.
const MAX_DATAGRAM: usize = 65_536;
/// Socket read timeout: how often threads look at `stop` / idle expiry.
const POLL: Duration = Duration::from_millis(100);
/// Cap on simultaneous client mappings per link.
const MAX_SESSIONS: usize = crate::shared::MAX_CONNECTIONS;

pub(crate) fn bind(spec: &LinkSpec) -> io::Result<UdpSocket> {
    let s = UdpSocket::bind(spec.listen.addr)?;
    s.set_read_timeout(Some(POLL))?;
    Ok(s)
}

/// Client → upstream: sends on the client's connected upstream socket.
struct UpSink;
impl Sink for UpSink {
    type Route = Arc<UdpSocket>;
    fn deliver(&mut self, sock: &Arc<UdpSocket>, data: &[u8]) -> io::Result<bool> {
        sock.send(data).map(|_| true)
    }
}

/// Upstream → client: sends from the listening socket to the client address.
struct DownSink(Arc<UdpSocket>);
impl Sink for DownSink {
    type Route = SocketAddr;
    fn deliver(&mut self, to: &SocketAddr, data: &[u8]) -> io::Result<bool> {
        self.0.send_to(data, to).map(|_| true)
    }
}

/// One client mapping.
struct Session {
    sock: Arc<UdpSocket>,
    last_active: AtomicU64,
    closed: AtomicBool,
}

impl Session {
    fn touch(&self, now: Nanos) {
        self.last_active.fetch_max(now, Ordering::Relaxed);
    }
}

/// Floor of the release-queue backstop, bytes (see [`release_queue_full`]).
const BACKSTOP_MIN: u64 = 1 << 20;

/// Whether the release queue of `rel` would pass twice `queue_bytes` (at
/// least [`BACKSTOP_MIN`]; the same cost as the pipeline's: size +
/// [`DATAGRAM_OVERHEAD`] per datagram). The pipeline keeps what it schedules
/// within `queue_bytes`; this backstop only bites when the release thread
/// falls behind (an overloaded host), so the queue stays bounded even then.
fn release_queue_full<S: Sink>(rel: &Releaser<S>, queue_bytes: u64, len: usize) -> bool {
    let held = rel.pending_bytes() as u64 + rel.pending() as u64 * DATAGRAM_OVERHEAD;
    let limit = queue_bytes.saturating_mul(2).max(BACKSTOP_MIN);
    held + len as u64 + DATAGRAM_OVERHEAD > limit
}

/// Applies a decision: counts drops/duplicates and submits the send job(s).
pub(crate) fn dispatch<S: Sink>(
    d: Decision,
    c: &DirCounters,
    rel: &Releaser<S>,
    queue_bytes: u64,
    arrival: Nanos,
    data: &[u8],
    route: S::Route,
) where
    S::Route: Clone,
{
    let job = |at, route| Job {
        at,
        arrival,
        data: data.to_vec(),
        route,
    };
    if !matches!(d, Decision::Drop(_)) && release_queue_full(rel, queue_bytes, data.len()) {
        c.dropped(DropCause::Queue);
        return;
    }
    match d {
        Decision::Drop(cause) => c.dropped(cause),
        Decision::Deliver { at, reordered } => {
            if reordered {
                c.reordered();
            }
            rel.submit(job(at, route));
        }
        Decision::Duplicate {
            at,
            dup_at,
            reordered,
        } => {
            if reordered {
                c.reordered();
            }
            rel.submit(job(at, route.clone()));
            if !release_queue_full(rel, queue_bytes, data.len()) {
                c.duplicated();
                rel.submit(job(dup_at, route));
            }
        }
    }
}

pub(crate) fn spawn(
    inner: Arc<Inner>,
    idx: usize,
    listen: UdpSocket,
) -> io::Result<JoinHandle<()>> {
    let name = inner.links[idx].spec.name.clone();
    let listen = Arc::new(listen);
    let counters = inner.links[idx].counters.clone();
    let stop = Arc::new(AtomicBool::new(false));
    let (up_rel, up_h) = Releaser::spawn(
        format!("netem-{name}-up"),
        UpSink,
        counters.clone(),
        true,
        inner.release,
        stop.clone(),
    )?;
    let (down_rel, down_h) = Releaser::spawn(
        format!("netem-{name}-down"),
        DownSink(listen.clone()),
        counters.clone(),
        false,
        inner.release,
        stop.clone(),
    )?;
    spawn_named(format!("netem-{name}-udp"), move || {
        inner.release.tune_thread();
        let sessions = listen_loop(&inner, idx, &listen, &up_rel, &down_rel);
        for h in sessions {
            let _ = h.join();
        }
        stop.store(true, Ordering::Relaxed);
        drop((up_rel, down_rel));
        let _ = up_h.join();
        let _ = down_h.join();
    })
}

/// Receives from clients until stop; returns the session threads to join.
fn listen_loop(
    inner: &Arc<Inner>,
    idx: usize,
    listen: &UdpSocket,
    up_rel: &Releaser<UpSink>,
    down_rel: &Releaser<DownSink>,
) -> Vec<JoinHandle<()>> {
    let link = &inner.links[idx];
    let counters = &link.counters;
    let mut up_pipe = Pipeline::new(Mode::Datagram, inner.seed, stream_id(idx, 0, true));
    let down_pipe = Arc::new(Mutex::new(Pipeline::new(
        Mode::Datagram,
        inner.seed,
        stream_id(idx, 0, false),
    )));
    let mut sessions: HashMap<SocketAddr, Arc<Session>> = HashMap::new();
    let mut threads: Vec<JoinHandle<()>> = Vec::new();
    let mut buf = vec![0u8; MAX_DATAGRAM];
    let mut rx = Receiver::new(listen);
    while !inner.stopped() {
        let (n, src, now) = match rx.recv(listen, &mut buf, &inner.clock) {
            Ok(Rx {
                len,
                from: Some(from),
                arrival,
            }) => (len, from, arrival),
            Ok(_) => continue,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                sessions.retain(|_, s| !s.closed.load(Ordering::Relaxed));
                threads.retain(|h| !h.is_finished());
                continue;
            }
            Err(e) => {
                tracing::debug!("link {}: recv: {e}", link.spec.name);
                continue;
            }
        };
        counters.up.arrived(n);
        let live = sessions
            .get(&src)
            .filter(|s| !s.closed.load(Ordering::Relaxed))
            .cloned();
        let sess = match live {
            Some(s) => s,
            None => {
                if sessions.len() >= MAX_SESSIONS {
                    sessions.retain(|_, s| !s.closed.load(Ordering::Relaxed));
                }
                if sessions.len() >= MAX_SESSIONS {
                    counters
                        .connections_rejected
                        .fetch_add(1, Ordering::Relaxed);
                    continue;
                }
                match new_session(inner, idx, src, now, &down_pipe, down_rel) {
                    Ok((s, h)) => {
                        sessions.insert(src, s.clone());
                        threads.push(h);
                        s
                    }
                    Err(e) => {
                        tracing::warn!("link {}: cannot open upstream socket: {e}", link.spec.name);
                        counters.up.send_error();
                        continue;
                    }
                }
            }
        };
        sess.touch(now);
        let s = inner.dir(true);
        let d = up_pipe.decide(&s, now, n);
        dispatch(
            d,
            &counters.up,
            up_rel,
            s.queue_bytes,
            now,
            &buf[..n],
            sess.sock.clone(),
        );
    }
    threads
}

fn new_session(
    inner: &Arc<Inner>,
    idx: usize,
    client: SocketAddr,
    now: Nanos,
    down_pipe: &Arc<Mutex<Pipeline>>,
    down_rel: &Releaser<DownSink>,
) -> io::Result<(Arc<Session>, JoinHandle<()>)> {
    let link = &inner.links[idx];
    let upstream = link.spec.upstream.addr;
    let local: SocketAddr = if upstream.is_ipv4() {
        ([0, 0, 0, 0], 0).into()
    } else {
        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
    };
    let sock = UdpSocket::bind(local)?;
    sock.connect(upstream)?;
    sock.set_read_timeout(Some(POLL))?;
    let sess = Arc::new(Session {
        sock: Arc::new(sock),
        last_active: AtomicU64::new(now),
        closed: AtomicBool::new(false),
    });
    link.counters
        .connections_total
        .fetch_add(1, Ordering::Relaxed);
    link.counters
        .connections_active
        .fetch_add(1, Ordering::Relaxed);
    tracing::debug!("link {}: new UDP mapping for {client}", link.spec.name);
    let (inner2, s2, pipe, rel) = (
        inner.clone(),
        sess.clone(),
        down_pipe.clone(),
        down_rel.clone(),
    );
    let h = spawn_named(format!("netem-{}-udp-s", link.spec.name), move || {
        inner2.release.tune_thread();
        session_loop(&inner2, idx, client, &s2, &pipe, &rel);
        s2.closed.store(true, Ordering::Relaxed);
        inner2.links[idx]
            .counters
            .connections_active
            .fetch_sub(1, Ordering::Relaxed);
    });
    match h {
        Ok(h) => Ok((sess, h)),
        Err(e) => {
            link.counters
                .connections_active
                .fetch_sub(1, Ordering::Relaxed);
            Err(e)
        }
    }
}

/// Relays upstream replies back to `client` until idle or stop.
fn session_loop(
    inner: &Inner,
    idx: usize,
    client: SocketAddr,
    sess: &Session,
    pipe: &Mutex<Pipeline>,
    rel: &Releaser<DownSink>,
) {
    let link = &inner.links[idx];
    let mut buf = vec![0u8; MAX_DATAGRAM];
    let mut rx = Receiver::new(&*sess.sock);
    while !inner.stopped() {
        match rx.recv(&*sess.sock, &mut buf, &inner.clock) {
            Ok(Rx {
                len: n,
                arrival: now,
                ..
            }) => {
                link.counters.down.arrived(n);
                sess.touch(now);
                let s = inner.dir(false);
                let d = match pipe.lock() {
                    Ok(mut p) => p.decide(&s, now, n),
                    Err(p) => p.into_inner().decide(&s, now, n),
                };
                dispatch(
                    d,
                    &link.counters.down,
                    rel,
                    s.queue_bytes,
                    now,
                    &buf[..n],
                    client,
                );
            }
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                let idle = inner.settings().udp_idle_timeout_s;
                let quiet = inner
                    .clock
                    .now()
                    .saturating_sub(sess.last_active.load(Ordering::Relaxed));
                if quiet as f64 > idle * 1e9 {
                    tracing::debug!("link {}: UDP mapping for {client} expired", link.spec.name);
                    return;
                }
            }
            // ICMP port unreachable from an absent upstream, reported on the
            // connected socket: not fatal, the upstream may come up later.
            Err(e) => tracing::debug!("link {}: upstream recv: {e}", link.spec.name),
        }
    }
}
