//! TCP proxy: per accepted client one upstream connection, two reader
//! threads (impairment decisions) and two release threads (writes), with
//! half-close propagated in order after the data.

use std::io::{self, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use crate::endpoint::LinkSpec;
use crate::pipeline::{stream_id, Decision, Mode, Pipeline};
use crate::release::{Job, Releaser, Sink};
use crate::rxtime::{Receiver, Rx};
use crate::shared::{spawn_named, Inner};

/// Read timeout: how often readers look at `stop` and the partition switch.
const POLL: Duration = Duration::from_millis(100);
/// Readers pause while this much is waiting for release in one direction.
const MAX_INFLIGHT: usize = 16 << 20;
const MAX_CHUNK: usize = 64 << 10;
const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

pub(crate) fn bind(spec: &LinkSpec) -> io::Result<TcpListener> {
    TcpListener::bind(spec.listen.addr)
}

#[derive(Clone, Copy)]
enum Op {
    Data,
    /// The source half-closed: shut down the destination's write side.
    Eof,
}

struct TcpSink {
    dst: TcpStream,
    /// The opposite socket, shut down too if writing fails.
    src: TcpStream,
    inner: Arc<Inner>,
    up: bool,
    failed: bool,
}

impl Sink for TcpSink {
    type Route = Op;
    fn deliver(&mut self, op: &Op, data: &[u8]) -> io::Result<bool> {
        if self.failed {
            return Err(io::Error::new(
                io::ErrorKind::BrokenPipe,
                "connection failed",
            ));
        }
        let r = match op {
            Op::Data => write_all(&mut self.dst, data, &self.inner).map(|_| true),
            Op::Eof => self.dst.shutdown(Shutdown::Write).map(|_| false),
        };
        if r.is_err() {
            // Peer gone: tear the whole connection down, like a real reset.
            self.failed = true;
            let _ = self.dst.shutdown(Shutdown::Both);
            let _ = self.src.shutdown(Shutdown::Both);
        }
        r
    }

    fn hold(&self) -> bool {
        self.inner.dir(self.up).blackhole
    }
}

/// `write_all` that keeps waiting for a slow peer (TCP back-pressure) but
/// gives up once the proxy stops, so shutdown never hangs on a full socket.
fn write_all(dst: &mut TcpStream, mut data: &[u8], inner: &Inner) -> io::Result<()> {
    while !data.is_empty() {
        match dst.write(data) {
            Ok(0) => return Err(io::ErrorKind::WriteZero.into()),
            Ok(n) => data = &data[n..],
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock
                        | io::ErrorKind::TimedOut
                        | io::ErrorKind::Interrupted
                ) =>
            {
                if inner.stopped() {
                    return Err(io::Error::other("proxy stopping"));
                }
            }
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

pub(crate) fn spawn(
    inner: Arc<Inner>,
    idx: usize,
    listener: TcpListener,
) -> io::Result<JoinHandle<()>> {
    let name = inner.links[idx].spec.name.clone();
    spawn_named(format!("netem-{name}-accept"), move || {
        let mut conns: Vec<JoinHandle<()>> = Vec::new();
        let mut n: u64 = 0;
        for s in listener.incoming() {
            if inner.stopped() {
                break;
            }
            conns.retain(|h| !h.is_finished());
            let client = match s {
                Ok(c) => c,
                Err(e) => {
                    tracing::warn!("link {}: accept: {e}", inner.links[idx].spec.name);
                    std::thread::sleep(Duration::from_millis(10));
                    continue;
                }
            };
            if conns.len() >= crate::shared::MAX_CONNECTIONS {
                let rejected = &inner.links[idx].counters.connections_rejected;
                if rejected.fetch_add(1, Ordering::Relaxed) == 0 {
                    tracing::warn!(
                        "link {name}: {} connections open, refusing more (counted in connections_rejected)",
                        crate::shared::MAX_CONNECTIONS
                    );
                }
                let _ = client.shutdown(Shutdown::Both);
                continue;
            }
            let (inner2, conn) = (inner.clone(), n);
            n += 1;
            match spawn_named(format!("netem-{name}-c{conn}"), move || {
                connection(&inner2, idx, conn, client)
            }) {
                Ok(h) => conns.push(h),
                Err(e) => tracing::warn!("link {name}: cannot spawn connection thread: {e}"),
            }
        }
        for h in conns {
            let _ = h.join();
        }
    })
}

/// Runs one client connection to completion (this thread reads `up`).
fn connection(inner: &Arc<Inner>, idx: usize, conn: u64, client: TcpStream) {
    let link = &inner.links[idx];
    let name = &link.spec.name;
    let peer = client.peer_addr().ok();
    let upstream = match TcpStream::connect_timeout(&link.spec.upstream.addr, CONNECT_TIMEOUT) {
        Ok(u) => u,
        Err(e) => {
            tracing::warn!(
                "link {name}: upstream {} unreachable: {e}",
                link.spec.upstream
            );
            let _ = client.shutdown(Shutdown::Both);
            return;
        }
    };
    link.counters
        .connections_total
        .fetch_add(1, Ordering::Relaxed);
    link.counters
        .connections_active
        .fetch_add(1, Ordering::Relaxed);
    tracing::debug!("link {name}: connection {conn} from {peer:?}");
    if let Err(e) = relay(inner, idx, conn, &client, &upstream) {
        tracing::warn!("link {name}: connection {conn}: {e}");
    }
    let _ = client.shutdown(Shutdown::Both);
    let _ = upstream.shutdown(Shutdown::Both);
    link.counters
        .connections_active
        .fetch_sub(1, Ordering::Relaxed);
    tracing::debug!("link {name}: connection {conn} closed");
}

fn relay(
    inner: &Arc<Inner>,
    idx: usize,
    conn: u64,
    client: &TcpStream,
    upstream: &TcpStream,
) -> io::Result<()> {
    let name = &inner.links[idx].spec.name;
    for s in [client, upstream] {
        s.set_nodelay(true)?;
        s.set_read_timeout(Some(POLL))?;
        s.set_write_timeout(Some(POLL))?;
    }
    let stop = Arc::new(AtomicBool::new(false));
    let mk = |up: bool, dst: &TcpStream, src: &TcpStream| -> io::Result<_> {
        Releaser::spawn(
            format!("netem-{name}-c{conn}-{}", if up { "up" } else { "down" }),
            TcpSink {
                dst: dst.try_clone()?,
                src: src.try_clone()?,
                inner: inner.clone(),
                up,
                failed: false,
            },
            inner.links[idx].counters.clone(),
            up,
            inner.release,
            stop.clone(),
        )
    };
    let (up_rel, up_h) = mk(true, upstream, client)?;
    let (down_rel, down_h) = mk(false, client, upstream)?;
    let (inner2, up_src, down_src) = (inner.clone(), client.try_clone()?, upstream.try_clone()?);
    let down = spawn_named(format!("netem-{name}-c{conn}-rd"), move || {
        inner2.release.tune_thread();
        read_loop(&inner2, idx, conn, false, down_src, down_rel)
    })?;
    inner.release.tune_thread();
    read_loop(inner, idx, conn, true, up_src, up_rel);
    let _ = down.join();
    // Both readers dropped their releasers: the release threads flush and end.
    if inner.stopped() {
        stop.store(true, Ordering::Relaxed);
    }
    let _ = up_h.join();
    let _ = down_h.join();
    Ok(())
}

/// Reads one direction, decides each chunk's release time and queues it.
fn read_loop(
    inner: &Inner,
    idx: usize,
    conn: u64,
    up: bool,
    src: TcpStream,
    rel: Releaser<TcpSink>,
) {
    let counters = inner.links[idx].counters.dir(up);
    let mut pipe = Pipeline::new(Mode::Stream, inner.seed, stream_id(idx, conn + 1, up));
    let mut buf = vec![0u8; MAX_CHUNK];
    let mut rx = Receiver::new(&src);
    let mut last_at = 0;
    while !inner.stopped() {
        let s = inner.dir(up);
        if s.blackhole {
            // Partition: leave the bytes in the kernel so the sender stalls.
            std::thread::sleep(Duration::from_millis(2));
            continue;
        }
        let wait = pipe.backpressure_wait(&s, inner.clock.now());
        if wait > 0 {
            std::thread::sleep(Duration::from_nanos(wait).min(Duration::from_millis(10)));
            continue;
        }
        if rel.pending_bytes() > MAX_INFLIGHT {
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        // Rate-limited: read ~1 ms worth at a time so release stays smooth.
        let cap = if s.rate_kbit > 0.0 {
            ((s.rate_kbit * 1000.0 / 8.0 / 1000.0) as usize).clamp(256, MAX_CHUNK)
        } else {
            MAX_CHUNK
        };
        match rx.recv(&src, &mut buf[..cap], &inner.clock) {
            Ok(Rx { len: 0, .. }) => {
                let now = inner.clock.now();
                rel.submit(Job {
                    at: last_at.max(now),
                    arrival: now,
                    data: Vec::new(),
                    route: Op::Eof,
                });
                return;
            }
            Ok(Rx {
                len: n,
                arrival: now,
                ..
            }) => {
                counters.arrived(n);
                // Re-read: the settings may have changed while read() blocked.
                let s = inner.dir(up);
                match pipe.decide(&s, now, n) {
                    Decision::Deliver { at, .. } | Decision::Duplicate { at, .. } => {
                        last_at = at;
                        rel.submit(Job {
                            at,
                            arrival: now,
                            data: buf[..n].to_vec(),
                            route: Op::Data,
                        });
                    }
                    // Stream mode never drops; keep the bytes flowing regardless.
                    Decision::Drop(_) => rel.submit(Job {
                        at: last_at.max(now),
                        arrival: now,
                        data: buf[..n].to_vec(),
                        route: Op::Data,
                    }),
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) => {}
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => {
                tracing::debug!("read: {e}");
                // Reset: propagate as a close of the other side.
                let now = inner.clock.now();
                rel.submit(Job {
                    at: last_at.max(now),
                    arrival: now,
                    data: Vec::new(),
                    route: Op::Eof,
                });
                return;
            }
        }
    }
}
