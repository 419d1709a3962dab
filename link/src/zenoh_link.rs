//! The Zenoh link of one node: a peer session whose only path is the configured endpoints
//! (no multicast scouting, no gossip), a publisher for this node's state stream (RealTime
//! priority, express, congestion control Drop) fed from the control loop through a lock-free
//! ring, a subscriber that decodes the peer's stream into an inbox, and liveliness tokens for
//! presence. The control loop never calls Zenoh itself.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use serde::Serialize;
use teleop_common::config::LinkParams;
use teleop_common::histogram::{Histogram, Quantiles};
use teleop_common::protocol::{EstopCommand, Message};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;
use zenoh::{Config, Wait};

use crate::inbox::{inbox, InboxReader, Received, RxCounts};
use crate::rt::monotonic_ns;

/// Which end of the pair a node is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Master,
    Slave,
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Role::Master => "master",
            Role::Slave => "slave",
        }
    }
    pub fn peer(self) -> Role {
        match self {
            Role::Master => Role::Slave,
            Role::Slave => Role::Master,
        }
    }
    /// The key this role publishes its state on.
    pub fn stream_leaf(self) -> &'static str {
        match self {
            Role::Master => "master_to_slave",
            Role::Slave => "slave_to_master",
        }
    }
}

/// Where and how a node connects.
#[derive(Debug, Clone)]
pub struct LinkSpec {
    pub role: Role,
    pub params: LinkParams,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    /// A followed peer session silent this long may be taken over by another (s): the
    /// watchdog's stale timeout, so a restarted peer is followed once the old one is stale.
    pub peer_timeout_s: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("zenoh configuration key {key}: {reason}")]
    Config { key: String, reason: String },
    /// A Zenoh configuration file that cannot be read or is not one (one line).
    #[error("{path}: {reason}")]
    ConfigFile { path: String, reason: String },
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("could not start the publisher thread: {0}")]
    Thread(std::io::Error),
}

/// Room for the first bytes of a payload: one more than the longest message, so a payload
/// longer than its kind still decodes as too long.
const PAYLOAD_HEAD: usize = 128;
const _: () = assert!(
    teleop_common::protocol::MASTER_TO_SLAVE_LEN < PAYLOAD_HEAD
        && teleop_common::protocol::SLAVE_TO_MASTER_LEN < PAYLOAD_HEAD
        && teleop_common::protocol::ESTOP_LEN < PAYLOAD_HEAD
);

/// The first `M::LEN + 1` bytes (at most) of a payload, read into `buf` on the receive thread:
/// no allocation, however long or fragmented the payload (a whole one is never copied out).
fn payload_head<'b, M: Message>(
    payload: &zenoh::bytes::ZBytes,
    buf: &'b mut [u8; PAYLOAD_HEAD],
) -> &'b [u8] {
    use std::io::Read;
    let want = (M::LEN + 1).min(PAYLOAD_HEAD);
    let mut reader = payload.reader();
    let mut n = 0;
    while n < want {
        match reader.read(&mut buf[n..want]) {
            Ok(0) | Err(_) => break,
            Ok(k) => n += k,
        }
    }
    &buf[..n]
}

fn json_list(v: &[String]) -> String {
    serde_json::to_string(v).unwrap_or_else(|_| "[]".into())
}

/// The Zenoh configuration of a node: the JSON5 file if any, then this node's endpoints, and
/// scouting off unless the file turned it on, so the configured path is the only path; with
/// `[link.security]`, QUIC (TLS 1.3) with the role's certificate and access control.
pub fn zenoh_config(spec: &LinkSpec) -> Result<Config, LinkError> {
    zenoh_config_as(spec, spec.role.name())
}

impl LinkSpec {
    /// The endpoints the link listens on and dials: through a router, a Zenoh client of the
    /// routers, listening on nothing (the READY line lists these, not the flags' lists).
    pub fn endpoints_used(&self) -> (&[String], &[String]) {
        if self.params.router.is_empty() {
            (&self.listen, &self.connect)
        } else {
            (&[], &self.params.router)
        }
    }
}

/// [`zenoh_config`] with the certificate of `identity` (`master`, `slave` or `observer`):
/// for tools that join a pair in a role other than a node's (`teleop estop`, observers).
pub fn zenoh_config_as(spec: &LinkSpec, identity: &str) -> Result<Config, LinkError> {
    let p = &spec.params;
    let secure = p.security.enabled();
    let routed = !p.router.is_empty();
    let (listen, connect) = spec.endpoints_used();
    for e in listen.iter().chain(connect) {
        let quic = e.starts_with("quic/");
        if secure != quic {
            return Err(LinkError::Config {
                key: "endpoints".into(),
                reason: if secure {
                    format!("{e}: the secure link takes quic/HOST:PORT endpoints (or --insecure)")
                } else {
                    format!("{e}: a quic/ endpoint needs the pair's certificates (--secure DIR)")
                },
            });
        }
    }
    let mut c = if p.zenoh_config.is_empty() {
        Config::default()
    } else {
        load_config_file(std::path::Path::new(&p.zenoh_config))?
    };
    let unset = |c: &Config, key: &str| c.get_json(key).map(|v| v == "null").unwrap_or(true);
    let set = |c: &mut Config, key: &str, value: String| {
        c.insert_json5(key, &value).map_err(|e| LinkError::Config {
            key: key.to_string(),
            reason: e.to_string(),
        })
    };
    if routed {
        set(&mut c, "mode", "\"client\"".into())?;
    } else if unset(&c, "mode") {
        set(&mut c, "mode", "\"peer\"".into())?;
    }
    set(&mut c, "listen/endpoints", json_list(listen))?;
    set(&mut c, "connect/endpoints", json_list(connect))?;
    for key in ["scouting/multicast/enabled", "scouting/gossip/enabled"] {
        if unset(&c, key) {
            set(&mut c, key, "false".into())?;
        }
    }
    for key in [
        "transport/unicast/open_timeout",
        "transport/unicast/accept_timeout",
    ] {
        // Zenoh has a default here, so "unset" means "as Zenoh's default" (a file that sets
        // another value keeps it); 0 (unresolved, see `Config::link`) keeps Zenoh's.
        let default = Config::default().get_json(key).ok();
        if c.get_json(key).ok() == default && p.open_timeout_ms > 0 {
            set(&mut c, key, p.open_timeout_ms.to_string())?;
        }
    }
    if unset(&c, "connect/retry") {
        set(
            &mut c,
            "connect/retry",
            "{ period_init_ms: 200, period_max_ms: 1000, period_increase_factor: 2 }".into(),
        )?;
    }
    if secure {
        let settings = crate::security::zenoh_settings(&p.security, p, identity).map_err(|e| {
            LinkError::Config {
                key: "link.security.dir".into(),
                reason: e,
            }
        })?;
        for (key, value) in settings {
            set(&mut c, &key, value)?;
        }
    }
    Ok(c)
}

/// Reads a Zenoh configuration file (JSON5, JSON or YAML, by its extension, as
/// `zenoh::Config::from_file`). The error ([`LinkError::ConfigFile`]) is one line naming the
/// file: what reading it said, or `not a Zenoh configuration:` and the parser's message
/// (where in the file, what is wrong), without Zenoh's own source location.
pub fn load_config_file(path: &std::path::Path) -> Result<Config, LinkError> {
    let fail = |reason: String| LinkError::ConfigFile {
        path: path.display().to_string(),
        reason,
    };
    std::fs::read(path).map_err(|e| fail(e.to_string()))?;
    // Zenoh's loader panics on an extension that is not UTF-8.
    if path.extension().is_some_and(|e| e.to_str().is_none()) {
        return Err(fail(
            "not a Zenoh configuration: the name must end in .json5, .json or .yaml".into(),
        ));
    }
    Config::from_file(path).map_err(|e| {
        fail(format!(
            "not a Zenoh configuration: {}",
            parser_message(&e.to_string())
        ))
    })
}

/// The longest parser message [`load_config_file`] quotes (characters).
const PARSER_MESSAGE_MAX: usize = 300;

/// Zenoh's message about a configuration file in one line: its source locations
/// (` at …/lib.rs:1486.`) dropped, a JSON5 parser diagram (` --> 1:3`, `= expected …`) or a
/// debug-printed serde error (`Message { msg: "…", location: Some(Location { line: 1,
/// column: 9 }) }`) as `line L, column C: what`, anything else with its lines joined.
fn parser_message(raw: &str) -> String {
    let text = strip_source_locations(raw);
    let lines: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    let at = |line: &str, column: &str, what: &str| format!("line {line}, column {column}: {what}");
    // The JSON5 parser's diagram.
    let arrow = lines.iter().find_map(|l| l.strip_prefix("-->"));
    let what = lines.iter().rev().find_map(|l| l.strip_prefix("= "));
    let msg = match (arrow.and_then(|a| a.trim().split_once(':')), what) {
        (Some((line, column)), Some(what)) => at(line, column, what.trim()),
        _ => match debug_message(&text) {
            Some((what, Some((line, column)))) => at(&line, &column, &what),
            Some((what, None)) => what,
            None => lines.join(" "),
        },
    };
    let msg = msg.split_whitespace().collect::<Vec<_>>().join(" ");
    if msg.chars().count() > PARSER_MESSAGE_MAX {
        let cut: String = msg.chars().take(PARSER_MESSAGE_MAX).collect();
        format!("{cut}…")
    } else {
        msg
    }
}

/// `text` without the ` at FILE.rs:LINE.` source locations Zenoh's errors append.
fn strip_source_locations(text: &str) -> String {
    let is_location = |tok: &str| {
        let t = tok.strip_suffix('.').unwrap_or(tok);
        t.rsplit_once(':').is_some_and(|(file, line)| {
            file.ends_with(".rs") && !line.is_empty() && line.bytes().all(|b| b.is_ascii_digit())
        })
    };
    let mut out = String::new();
    let mut rest = text;
    while let Some(i) = rest.find(" at ") {
        let after = &rest[i + 4..];
        let end = after.find(char::is_whitespace).unwrap_or(after.len());
        if is_location(&after[..end]) {
            out.push_str(&rest[..i]);
            rest = &after[end..];
        } else {
            out.push_str(&rest[..i + 4]);
            rest = after;
        }
    }
    out.push_str(rest);
    out
}

/// The message and location of a debug-printed serde error: `msg: "…"` (JSON5) or
/// `Error("…"` (YAML), a Rust string literal, and `line: L, column: C`, if `text` has them.
fn debug_message(text: &str) -> Option<(String, Option<(String, String)>)> {
    let start = ["msg: \"", "Error(\""]
        .iter()
        .find_map(|open| Some(text.find(open)? + open.len()))?;
    let mut what = String::new();
    let mut chars = text[start..].chars();
    loop {
        match chars.next()? {
            '"' => break,
            '\\' => match chars.next()? {
                'n' => what.push(' '),
                't' => what.push(' '),
                c => what.push(c),
            },
            c => what.push(c),
        }
    }
    let number_after = |key: &str| -> Option<String> {
        let i = text.find(key)? + key.len();
        let digits: String = text[i..].chars().take_while(char::is_ascii_digit).collect();
        (!digits.is_empty()).then_some(digits)
    };
    let location = number_after("line: ").zip(number_after("column: "));
    Some((what, location))
}

/// How the publisher thread waits for the control loop's next message.
#[derive(Debug, Clone, Copy)]
struct PublishWait {
    period_ns: u64,
    spin_ns: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Idle {
    Spin,
    Park(u64),
}

/// Longest hand-off or put the publisher's histograms resolve (µs).
const TIMING_CEILING_US: usize = 20_000;

/// Longest park without a message: it only bounds a lost unpark.
const PARK_NS: u64 = 2_000_000;

impl PublishWait {
    /// What to do at `now_ns` when the last message was queued at `last_ns` (0: none yet): park
    /// until `spin` before the next is due, spin from then until `spin` after it, park (to be
    /// unparked) when it is late or spinning is off.
    fn next(&self, last_ns: u64, now_ns: u64) -> Idle {
        if self.spin_ns == 0 || last_ns == 0 {
            return Idle::Park(PARK_NS);
        }
        let due = last_ns + self.period_ns;
        if now_ns + self.spin_ns < due {
            Idle::Park(due - self.spin_ns - now_ns)
        } else if now_ns <= due + self.spin_ns {
            Idle::Spin
        } else {
            Idle::Park(PARK_NS)
        }
    }
}

/// Publisher-side counts.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct TxCounts {
    pub sent: u64,
    pub put_errors: u64,
    /// Messages the control loop could not queue (ring full: the publisher fell behind).
    pub queue_full: u64,
    /// From the loop's `send` to the publisher thread taking the message (µs), and the time
    /// Zenoh's `put` took there: where the link's publish path spends its time (after close).
    pub handoff: Option<Quantiles>,
    pub put: Option<Quantiles>,
}

/// What the publisher thread measured.
struct PublishTiming {
    handoff: Histogram,
    put: Histogram,
}

/// An open link: send this node's messages, receive the peer's.
pub struct Link<Out: Message + Copy + Send + 'static, In: Message + Copy + Send + Default + 'static>
{
    session: zenoh::Session,
    outbox: rtrb::Producer<(Out, u64)>,
    publisher: Option<JoinHandle<PublishTiming>>,
    publisher_thread: std::thread::Thread,
    inbox: InboxReader<In>,
    estop: Option<InboxReader<EstopCommand>>,
    _estop_subscriber: Option<zenoh::pubsub::Subscriber<()>>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
    _token: zenoh::liveliness::LivelinessToken,
    _presence: zenoh::pubsub::Subscriber<()>,
    peer_alive: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    sent: Arc<AtomicU64>,
    put_errors: Arc<AtomicU64>,
    queue_full: u64,
}

impl<Out, In> Link<Out, In>
where
    Out: Message + Copy + Send + 'static,
    In: Message + Copy + Send + Default + 'static,
{
    /// Opens the session and declares everything. Connection attempts continue in the
    /// background (the peer may start later); messages flow once the link is up.
    pub fn open(spec: &LinkSpec) -> Result<Link<Out, In>, LinkError> {
        let config = zenoh_config(spec)?;
        let z = |e: zenoh::Error| LinkError::Zenoh(e.to_string());
        let session = zenoh::open(config).wait().map_err(z)?;
        let p = &spec.params;
        let role = spec.role;

        let (writer, reader) = inbox::<In>((spec.peer_timeout_s * 1e9) as u64);
        let subscriber = session
            .declare_subscriber(p.key(role.peer().stream_leaf()))
            .callback(move |sample| {
                let rx = monotonic_ns();
                // Rejections are counted in the inbox; the loop never sees them.
                let mut buf = [0u8; PAYLOAD_HEAD];
                let _ = writer.deliver(payload_head::<In>(sample.payload(), &mut buf), rx);
            })
            .wait()
            .map_err(z)?;

        // The slave listens for emergency stops (`teleop estop`, or any holder of the master's
        // certificate): any session, newest command wins.
        let (estop, estop_subscriber) = if role == Role::Slave {
            let (writer, reader) = inbox::<EstopCommand>(0);
            let sub = session
                .declare_subscriber(p.key("estop"))
                .callback(move |sample| {
                    let mut buf = [0u8; PAYLOAD_HEAD];
                    let head = payload_head::<EstopCommand>(sample.payload(), &mut buf);
                    let _ = writer.deliver(head, monotonic_ns());
                })
                .wait()
                .map_err(z)?;
            (Some(reader), Some(sub))
        } else {
            (None, None)
        };

        let token = session
            .liveliness()
            .declare_token(p.key(&format!("alive/{}", role.name())))
            .wait()
            .map_err(z)?;
        let peer_alive = Arc::new(AtomicBool::new(false));
        let alive = Arc::clone(&peer_alive);
        let peer_name = role.peer().name();
        let presence = session
            .liveliness()
            .declare_subscriber(p.key(&format!("alive/{}", peer_name)))
            .history(true)
            .callback(move |sample| {
                let up = sample.kind() == SampleKind::Put;
                if alive.swap(up, Ordering::Relaxed) != up {
                    if up {
                        tracing::info!("{peer_name} node is present");
                    } else {
                        tracing::warn!("{peer_name} node is gone (liveliness token withdrawn)");
                    }
                }
            })
            .wait()
            .map_err(z)?;

        let publisher = session
            .declare_publisher(p.key(role.stream_leaf()))
            .priority(Priority::RealTime)
            .express(true)
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(z)?;
        let (mut outbox, mut queue) = rtrb::RingBuffer::<(Out, u64)>::new(4096);
        // Mapped now, not by the loop's first lap of pushes (128 page faults in a master's
        // first 4 s, seen once the messages grew to 118 bytes).
        crate::rt::prefault_ring(&mut outbox, &mut queue, || {
            (Out::stamped(Default::default(), 0), 0)
        });
        let stop = Arc::new(AtomicBool::new(false));
        let sent = Arc::new(AtomicU64::new(0));
        let put_errors = Arc::new(AtomicU64::new(0));
        let (stop2, sent2, errors2) = (
            Arc::clone(&stop),
            Arc::clone(&sent),
            Arc::clone(&put_errors),
        );
        // The loop publishes at the exchange rate; the publisher thread sleeps until shortly
        // before the next message is due and spins across it, so the hand-off costs no
        // wake-up of a parked thread (measured: BENCHMARKS.md, "Link latency").
        let wait = PublishWait {
            period_ns: (1e9 / p.exchange_rate_hz).round() as u64,
            spin_ns: p.publisher_spin_us * 1000,
        };
        let handle = std::thread::Builder::new()
            .name(format!("{}-publisher", role.name()))
            .spawn(move || {
                crate::rt::setup_thread(1, 0);
                let mut timing = PublishTiming {
                    handoff: Histogram::new(TIMING_CEILING_US),
                    put: Histogram::new(TIMING_CEILING_US),
                };
                // When the newest message was queued: the loop's next one follows a period later.
                let mut last_ns = 0;
                loop {
                    let mut any = false;
                    while let Ok((msg, pushed_ns)) = queue.pop() {
                        any = true;
                        last_ns = pushed_ns;
                        let taken_ns = monotonic_ns();
                        timing.handoff.add_ns(taken_ns.saturating_sub(pushed_ns));
                        match publisher.put(msg.encode()).wait() {
                            Ok(()) => sent2.fetch_add(1, Ordering::Relaxed),
                            Err(_) => errors2.fetch_add(1, Ordering::Relaxed),
                        };
                        timing.put.add_ns(monotonic_ns().saturating_sub(taken_ns));
                    }
                    if stop2.load(Ordering::Acquire) && queue.is_empty() {
                        let _ = publisher.undeclare().wait();
                        break timing;
                    }
                    if any {
                        continue;
                    }
                    match wait.next(last_ns, monotonic_ns()) {
                        Idle::Spin => std::hint::spin_loop(),
                        // Woken by the control loop's unpark; a timeout only bounds a lost one.
                        Idle::Park(ns) => std::thread::park_timeout(Duration::from_nanos(ns)),
                    }
                }
            })
            .map_err(LinkError::Thread)?;
        let publisher_thread = handle.thread().clone();
        Ok(Link {
            session,
            outbox,
            publisher: Some(handle),
            publisher_thread,
            inbox: reader,
            estop,
            _estop_subscriber: estop_subscriber,
            _subscriber: subscriber,
            _token: token,
            _presence: presence,
            peer_alive,
            stop,
            sent,
            put_errors,
            queue_full: 0,
        })
    }

    /// Queues a message for the publisher thread. Never blocks, never allocates.
    #[inline]
    pub fn send(&mut self, msg: Out) {
        if self.outbox.push((msg, monotonic_ns())).is_err() {
            self.queue_full += 1;
        }
        self.publisher_thread.unpark();
    }

    /// The newest message from the peer since the last call.
    #[inline]
    pub fn receive(&mut self) -> Option<Received<In>> {
        self.inbox.take()
    }

    /// The newest E-stop command since the last call (slave only).
    #[inline]
    pub fn receive_estop(&mut self) -> Option<Received<EstopCommand>> {
        self.estop.as_mut()?.take()
    }

    /// Counts of the E-stop commands received and rejected (slave only).
    pub fn estop_counts(&self) -> Option<RxCounts> {
        self.estop.as_ref().map(|e| e.counts())
    }

    /// Whether the peer's liveliness token is present.
    pub fn peer_alive(&self) -> bool {
        self.peer_alive.load(Ordering::Relaxed)
    }

    /// The flag behind [`Self::peer_alive`], for a thread that reports on the link.
    pub fn peer_presence(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.peer_alive)
    }

    pub fn rx_counts(&self) -> RxCounts {
        self.inbox.counts()
    }

    pub fn tx_counts(&self) -> TxCounts {
        TxCounts {
            sent: self.sent.load(Ordering::Relaxed),
            put_errors: self.put_errors.load(Ordering::Relaxed),
            queue_full: self.queue_full,
            handoff: None,
            put: None,
        }
    }

    /// Sends what is queued, undeclares and closes the session.
    pub fn close(mut self) -> (RxCounts, TxCounts) {
        self.stop.store(true, Ordering::Release);
        self.publisher_thread.unpark();
        let timing = self.publisher.take().and_then(|h| h.join().ok());
        let mut tx = self.tx_counts();
        if let Some(t) = timing {
            tx.handoff = Some(t.handoff.quantiles());
            tx.put = Some(t.put.quantiles());
        }
        let counts = (self.rx_counts(), tx);
        crate::logging::session_closing();
        let _ = self.session.close().wait();
        counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_common::protocol::{MasterToSlave, Stamp};
    use zenoh::bytes::ZBytes;

    /// What the receive callback hands the inbox: the message itself, or a prefix that is
    /// still the wrong length, whatever the payload's size or number of slices.
    #[test]
    fn a_payload_head_is_the_message_or_a_wrong_length_prefix() {
        let msg = MasterToSlave::new(Stamp::default()).encode();
        let mut buf = [0u8; PAYLOAD_HEAD];
        let head = |z: &ZBytes, buf: &mut [u8; PAYLOAD_HEAD]| {
            payload_head::<MasterToSlave>(z, buf).to_vec()
        };
        assert_eq!(head(&ZBytes::from(msg.clone()), &mut buf), msg);
        // In three slices (as a fragmented payload arrives).
        let mut w = ZBytes::writer();
        for part in [&msg[..10], &msg[10..50], &msg[50..]] {
            w.append(ZBytes::from(part.to_vec()));
        }
        let z = w.finish();
        assert!(z.slices().count() > 1);
        assert_eq!(head(&z, &mut buf), msg);
        // 1 MiB: read no further than one byte past the message's length.
        let big = ZBytes::from(vec![3u8; 1 << 20]);
        assert_eq!(head(&big, &mut buf).len(), MasterToSlave::LEN + 1);
        assert!(MasterToSlave::decode(&head(&big, &mut buf)).is_err());
        assert_eq!(head(&ZBytes::from(vec![3u8, 0]), &mut buf), vec![3, 0]);
        assert!(head(&ZBytes::new(), &mut buf).is_empty());
    }

    fn spec(params: LinkParams) -> LinkSpec {
        LinkSpec {
            role: Role::Master,
            params,
            listen: vec![],
            connect: vec!["tcp/127.0.0.1:7447".into()],
            peer_timeout_s: 0.25,
        }
    }

    /// The publisher spins only across the window around the next message, and parks (to be
    /// woken) before it, after it, and when spinning is off.
    #[test]
    fn the_publisher_spins_only_around_the_next_message() {
        let w = PublishWait {
            period_ns: 1_000_000,
            spin_ns: 20_000,
        };
        let last = 5_000_000;
        assert_eq!(w.next(last, last + 100_000), Idle::Park(880_000));
        assert_eq!(w.next(last, last + 980_000), Idle::Spin);
        assert_eq!(w.next(last, last + 1_020_000), Idle::Spin);
        assert_eq!(w.next(last, last + 1_020_001), Idle::Park(PARK_NS));
        assert_eq!(w.next(0, 100), Idle::Park(PARK_NS));
        let off = PublishWait { spin_ns: 0, ..w };
        assert_eq!(off.next(last, last + 990_000), Idle::Park(PARK_NS));
    }

    #[test]
    fn the_configured_handshake_timeout_and_retry_reach_zenoh() {
        let params = LinkParams {
            open_timeout_ms: 2200,
            ..Default::default()
        };
        let c = zenoh_config(&spec(params)).unwrap();
        for key in [
            "transport/unicast/open_timeout",
            "transport/unicast/accept_timeout",
        ] {
            assert_eq!(c.get_json(key).unwrap(), "2200", "{key}");
        }
        let retry = c.get_json("connect/retry").unwrap();
        assert!(retry.contains("\"period_init_ms\":200"), "{retry}");
        // 0: Zenoh's own default stays.
        let c = zenoh_config(&spec(LinkParams::default())).unwrap();
        assert_eq!(
            c.get_json("transport/unicast/open_timeout").unwrap(),
            Config::default()
                .get_json("transport/unicast/open_timeout")
                .unwrap()
        );
    }

    /// A Zenoh configuration file that is not one is refused in one line naming the file and
    /// where the parser stopped, without Zenoh's source location.
    #[test]
    fn a_bad_zenoh_configuration_file_is_one_line() {
        let dir = tempfile::tempdir().unwrap();
        for (name, text, wanted) in [
            ("garbage.json5", "{ garbage", "line 1, column "),
            ("type.json5", "{ mode: 5 }", "line 1, column "),
            ("empty.json5", "", "Empty config file"),
            ("type.yaml", "mode: 5", "line 1, column 7: mode: "),
            ("conf.toml", "mode = 1", ".toml"),
        ] {
            let path = dir.path().join(name);
            std::fs::write(&path, text).unwrap();
            let e = load_config_file(&path).unwrap_err().to_string();
            let head = format!("{}: not a Zenoh configuration: ", path.display());
            assert!(e.starts_with(&head), "{e}");
            assert!(e.contains(wanted), "{e}");
            assert!(!e.contains('\n') && !e.contains(".rs:"), "{e}");
            assert!(!e.contains("Message {") && !e.contains("-->"), "{e}");
        }
        let missing = dir.path().join("missing.json5");
        let e = load_config_file(&missing).unwrap_err().to_string();
        assert!(e.starts_with(&format!("{}: ", missing.display())), "{e}");
        assert!(!e.contains("not a Zenoh configuration"), "{e}");
        let good = dir.path().join("good.json5");
        std::fs::write(&good, "{ mode: \"peer\" }").unwrap();
        load_config_file(&good).unwrap();
    }

    #[test]
    fn parser_messages_become_one_line() {
        let diagram = " --> 1:3\n  |\n1 | { garbage\n  |   ^---\n  |\n  = expected identifier or string at /root/.cargo/registry/src/x/zenoh-config-1.10.2/src/lib.rs:1486.";
        assert_eq!(
            parser_message(diagram),
            "line 1, column 3: expected identifier or string"
        );
        let debug = "JSON error: Message { msg: \"invalid type: integer `5`, expected a \\\"string\\\"\", location: Some(Location { line: 1, column: 9 }) } at /root/.cargo/registry/src/x/zenoh-config-1.10.2/src/lib.rs:1484.";
        assert_eq!(
            parser_message(debug),
            "line 1, column 9: invalid type: integer `5`, expected a \"string\""
        );
        assert_eq!(
            parser_message("Unsupported file type '.toml' at src/lib.rs:1503. - Caused by x"),
            "Unsupported file type '.toml' - Caused by x"
        );
        let yaml = "YAML error: Error(\"mode: unknown variant `5`\", line: 1, column: 7) at src/lib.rs:1490.";
        assert_eq!(
            parser_message(yaml),
            "line 1, column 7: mode: unknown variant `5`"
        );
        assert_eq!(parser_message("looked at it\ntwice"), "looked at it twice");
    }
}
