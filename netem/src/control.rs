//! HTTP/JSON control API (server on `--control ADDR`) and a small client.
//!
//! | Method | Path | Body / result |
//! |---|---|---|
//! | GET | `/` | the READY info (bound addresses, seed) |
//! | GET | `/settings` | current settings |
//! | PATCH, PUT, POST | `/settings` | partial JSON merge patch → `{"settings":…, "warnings":[…]}`; 400 `{"error":…, "key":…}` on bad values |
//! | DELETE | `/settings` | reset to defaults |
//! | GET | `/stats` | per link and direction counters and delay percentiles |
//! | DELETE | `/stats` | reset counters and delay windows |

//!
//! The server is a small HTTP/1.1 one (one request per connection, answered
//! with `Connection: close`) built so that no client can stall it: each
//! connection is handled on its own short-lived thread, at most
//! [`MAX_HANDLERS`] at a time (beyond that: 503 at once); a request's head and
//! body must arrive within [`REQUEST_DEADLINE`] (else 408 and the connection
//! is closed); heads over [`MAX_HEAD`] get 431, bodies over [`MAX_BODY`] 413,
//! chunked bodies 411. Each refusal is counted in `GET /stats` → `control`.
//! After an answer the server closes its side and reads away what the client still
//! sends (for at most a second; a busy refusal only what has already arrived), so the
//! connection ends with a FIN, not a reset that could lose the answer.
//! Shutdown never waits for a handler: the accept loop polls the stop flag,
//! and a handler ends by its deadline at the latest.

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::ready::Ready;
use crate::settings::Settings;
use crate::shared::{spawn_named, Inner};
use crate::stats::{ControlReject, Stats};

/// Request bodies above this are refused (settings are tiny).
pub const MAX_BODY: u64 = 64 * 1024;
/// Request line + headers above this are refused.
pub const MAX_HEAD: usize = 16 * 1024;
/// The whole request (head and body) must arrive within this.
pub const REQUEST_DEADLINE: Duration = Duration::from_secs(3);
/// Connections handled at once; more are answered 503 right away.
pub const MAX_HANDLERS: usize = 16;
/// How often the accept loop looks at the stop flag.
const ACCEPT_POLL: Duration = Duration::from_millis(10);
/// After its answer a handler reads what the client still sends for at most this long and
/// this much (a refused body, say) before closing: closing with unread data makes the kernel
/// reset the connection, and a reset can discard the answer on its way.
const LINGER: Duration = Duration::from_secs(1);
const LINGER_BYTES: usize = 1 << 20;

pub(crate) struct Bound {
    pub addr: SocketAddr,
    listener: TcpListener,
}

pub(crate) fn bind(addr: SocketAddr) -> std::io::Result<Bound> {
    let listener = TcpListener::bind(addr)?;
    Ok(Bound {
        addr: listener.local_addr()?,
        listener,
    })
}

/// Decrements the handler count when a handler ends (or fails to start).
struct Slot(Arc<AtomicUsize>);
impl Drop for Slot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

pub(crate) fn spawn(inner: Arc<Inner>, b: Bound, ready: Ready) -> std::io::Result<JoinHandle<()>> {
    b.listener.set_nonblocking(true)?;
    let listener = b.listener;
    let ready = Arc::new(ready);
    spawn_named("netem-control".into(), move || {
        let active = Arc::new(AtomicUsize::new(0));
        while !inner.stopped() {
            let (stream, peer) = match listener.accept() {
                Ok(c) => c,
                Err(e) if e.kind() == ErrorKind::WouldBlock => {
                    std::thread::sleep(ACCEPT_POLL);
                    continue;
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) => {
                    // E.g. out of file descriptors: back off, keep serving.
                    tracing::warn!("control API: accept: {e}");
                    std::thread::sleep(Duration::from_millis(50));
                    continue;
                }
            };
            let _ = stream.set_nonblocking(false);
            let _ = stream.set_nodelay(true);
            let _ = stream.set_write_timeout(Some(REQUEST_DEADLINE));
            if active.fetch_add(1, Ordering::AcqRel) >= MAX_HANDLERS {
                let _slot = Slot(active.clone());
                inner.control.rejected(ControlReject::Busy);
                tracing::debug!("control API: busy, refusing {peer}");
                let _ = stream.set_write_timeout(Some(Duration::from_millis(100)));
                write_response(
                    &stream,
                    503,
                    &error("", "busy: too many control connections, retry"),
                );
                // The accept thread does not wait for the client: only what has arrived
                // is read away (a request sent before the answer, the usual case).
                let _ = stream.shutdown(std::net::Shutdown::Write);
                let _ = stream.set_nonblocking(true);
                drain(&stream, None, MAX_HEAD + MAX_BODY as usize);
                continue;
            }
            let slot = Slot(active.clone());
            let (inner2, ready2) = (inner.clone(), ready.clone());
            let r = spawn_named("netem-control-conn".into(), move || {
                let _slot = slot;
                serve_connection(&inner2, &ready2, stream, peer);
            });
            if let Err(e) = r {
                // The closure (stream and slot) was dropped: the client sees a close.
                tracing::warn!("control API: cannot start a handler: {e}");
                inner.control.rejected(ControlReject::Busy);
            }
        }
    })
}

/// A request as read off the wire.
#[derive(Debug)]
struct Request {
    method: String,
    path: String,
    body: Vec<u8>,
}

/// Why a request could not be read: the status to answer (None: just close).
#[derive(Debug)]
struct ReadError {
    why: Option<ControlReject>,
    status: Option<u16>,
    msg: String,
}

impl ReadError {
    fn new(why: ControlReject, status: u16, msg: impl Into<String>) -> Self {
        Self {
            why: Some(why),
            status: Some(status),
            msg: msg.into(),
        }
    }
    /// The client went away before sending a whole request (not counted).
    fn closed() -> Self {
        Self {
            why: None,
            status: None,
            msg: String::new(),
        }
    }
}

/// Reads into `buf` (appending up to `max` more bytes) before `deadline`; 0 = EOF.
fn read_some(
    s: &mut TcpStream,
    buf: &mut Vec<u8>,
    max: usize,
    deadline: Instant,
) -> Result<usize, ReadError> {
    let timeout = || ReadError::new(ControlReject::Timeout, 408, "request not complete in time");
    let mut chunk = [0u8; 4096];
    let want = max.min(chunk.len());
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(timeout());
        }
        if s.set_read_timeout(Some(left)).is_err() {
            return Err(ReadError::closed());
        }
        match s.read(&mut chunk[..want]) {
            Ok(n) => {
                buf.extend_from_slice(&chunk[..n]);
                return Ok(n);
            }
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                return Err(timeout())
            }
            Err(_) => return Err(ReadError::closed()),
        }
    }
}

/// Reads one request (head and `Content-Length` body) before `deadline`.
fn read_request(s: &mut TcpStream, deadline: Instant) -> Result<Request, ReadError> {
    let mut buf = Vec::with_capacity(1024);
    let head_end = loop {
        if let Some(i) = find(&buf, b"\r\n\r\n") {
            break i;
        }
        if buf.len() > MAX_HEAD {
            return Err(ReadError::new(
                ControlReject::TooLarge,
                431,
                format!("request head over {MAX_HEAD} bytes"),
            ));
        }
        let room = MAX_HEAD + 4 - buf.len();
        if read_some(s, &mut buf, room, deadline)? == 0 {
            return Err(if buf.is_empty() {
                ReadError::closed()
            } else {
                ReadError::new(
                    ControlReject::Malformed,
                    400,
                    "connection closed mid-request",
                )
            });
        }
    };
    let bad = |m: &str| ReadError::new(ControlReject::Malformed, 400, m);
    let head =
        std::str::from_utf8(&buf[..head_end]).map_err(|_| bad("request head is not UTF-8"))?;
    let mut lines = head.split("\r\n");
    let mut first = lines.next().unwrap_or("").split(' ');
    let (Some(method), Some(target), Some(version), None) =
        (first.next(), first.next(), first.next(), first.next())
    else {
        return Err(bad("malformed request line"));
    };
    if method.is_empty() || !version.starts_with("HTTP/1.") || !target.starts_with('/') {
        return Err(bad("malformed request line"));
    }
    let (method, path) = (method.to_string(), target.to_string());
    let mut length: Option<u64> = None;
    let mut expect_continue = false;
    for line in lines {
        let Some((name, value)) = line.split_once(':') else {
            return Err(bad("malformed header line"));
        };
        let value = value.trim();
        if name.eq_ignore_ascii_case("content-length") {
            let n: u64 = value.parse().map_err(|_| bad("bad Content-Length"))?;
            if length.is_some_and(|l| l != n) {
                return Err(bad("conflicting Content-Length headers"));
            }
            length = Some(n);
        } else if name.eq_ignore_ascii_case("transfer-encoding")
            && !value.eq_ignore_ascii_case("identity")
        {
            return Err(ReadError::new(
                ControlReject::Malformed,
                411,
                "chunked bodies are not supported: send Content-Length",
            ));
        } else if name.eq_ignore_ascii_case("expect") && value.eq_ignore_ascii_case("100-continue")
        {
            expect_continue = true;
        }
    }
    let length = length.unwrap_or(0);
    if length > MAX_BODY {
        return Err(ReadError::new(
            ControlReject::TooLarge,
            413,
            format!("body of {length} bytes, at most {MAX_BODY}"),
        ));
    }
    if expect_continue && length > 0 {
        let _ = s.write_all(b"HTTP/1.1 100 Continue\r\n\r\n");
    }
    let length = length as usize;
    let mut body = buf.split_off(head_end + 4);
    body.truncate(length);
    while body.len() < length {
        let room = length - body.len();
        if read_some(s, &mut body, room, deadline)? == 0 {
            return Err(bad("connection closed before the whole body"));
        }
    }
    Ok(Request { method, path, body })
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

fn serve_connection(inner: &Inner, ready: &Ready, mut s: TcpStream, peer: SocketAddr) {
    let deadline = Instant::now() + REQUEST_DEADLINE;
    // A client that ran out of time is not waited for again.
    let mut linger = true;
    match read_request(&mut s, deadline) {
        Ok(req) => {
            inner.control.request();
            let (code, body) = handle(inner, ready, &req);
            write_response(&s, code, &body);
        }
        Err(e) => {
            if let Some(why) = e.why {
                inner.control.rejected(why);
                tracing::debug!("control API: {peer}: {}", e.msg);
                linger = why != ControlReject::Timeout;
            }
            if let Some(code) = e.status {
                let _ = s.set_write_timeout(Some(Duration::from_millis(200)));
                write_response(&s, code, &error("", &e.msg));
            }
        }
    }
    let _ = s.shutdown(std::net::Shutdown::Write);
    if linger {
        drain(&s, Some(Instant::now() + LINGER), LINGER_BYTES);
    }
}

/// Reads and drops what the client sends until it closes, an error, `max` bytes, or
/// `deadline` (`None`: a non-blocking stream, read until nothing more has arrived).
fn drain(mut s: &TcpStream, deadline: Option<Instant>, max: usize) {
    let mut chunk = [0u8; 4096];
    let mut read = 0;
    while read < max {
        if let Some(d) = deadline {
            let left = d.saturating_duration_since(Instant::now());
            if left.is_zero() || s.set_read_timeout(Some(left)).is_err() {
                return;
            }
        }
        match s.read(&mut chunk) {
            Ok(0) => return,
            Ok(n) => read += n,
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(_) => return,
        }
    }
}

fn reason(code: u16) -> &'static str {
    match code {
        200 => "OK",
        400 => "Bad Request",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        411 => "Length Required",
        413 => "Payload Too Large",
        431 => "Request Header Fields Too Large",
        503 => "Service Unavailable",
        _ => "",
    }
}

fn write_response(mut s: &TcpStream, code: u16, body: &Value) {
    let text = serde_json::to_string_pretty(body).unwrap_or_else(|_| "{}".into()) + "\n";
    let head = format!(
        "HTTP/1.1 {code} {}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        reason(code),
        text.len()
    );
    if let Err(e) = s
        .write_all(head.as_bytes())
        .and_then(|_| s.write_all(text.as_bytes()))
        .and_then(|_| s.flush())
    {
        tracing::debug!("control API: response not sent: {e}");
    }
}

fn error(key: &str, msg: &str) -> Value {
    json!({ "error": if key.is_empty() { msg.to_string() } else { format!("{key}: {msg}") }, "key": key })
}

fn handle(inner: &Inner, ready: &Ready, req: &Request) -> (u16, Value) {
    let path = req
        .path
        .split('?')
        .next()
        .unwrap_or("")
        .trim_end_matches('/');
    let path = if path.is_empty() { "/" } else { path };
    let method = req.method.as_str();
    tracing::debug!("control API: {method} {path}");
    match (method, path) {
        ("GET", "/") => (200, serde_json::to_value(ready).unwrap_or_default()),
        ("GET", "/settings") => (
            200,
            serde_json::to_value(inner.settings()).unwrap_or_default(),
        ),
        ("PATCH" | "PUT" | "POST", "/settings") => {
            let patch: Value = match serde_json::from_slice(&req.body) {
                Ok(v) => v,
                Err(e) => return (400, error("", &format!("invalid JSON: {e}"))),
            };
            match inner.update(&patch) {
                Ok(warnings) => (
                    200,
                    json!({ "settings": inner.settings(), "warnings": warnings }),
                ),
                Err(e) => (400, error(&e.key, &e.msg)),
            }
        }
        ("DELETE", "/settings") => {
            let v = serde_json::to_value(Settings::default()).unwrap_or_default();
            match inner.update(&v) {
                Ok(w) => (200, json!({ "settings": inner.settings(), "warnings": w })),
                Err(e) => (400, error(&e.key, &e.msg)),
            }
        }
        ("GET", "/stats") => (200, serde_json::to_value(inner.stats()).unwrap_or_default()),
        ("DELETE", "/stats") => {
            inner.reset_stats();
            (200, json!({ "reset": true }))
        }
        (_, "/" | "/settings" | "/stats") => (405, error("", "method not allowed")),
        _ => (
            404,
            error(
                "",
                "not found (try GET /settings, PATCH /settings, GET /stats)",
            ),
        ),
    }
}

/// Client error: transport failure or an error reply from the server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("cannot reach netem control API at {addr}: {msg}")]
    Transport { addr: String, msg: String },
    /// The server refused the request (HTTP 4xx/5xx); `msg` is its `error`.
    #[error("{msg}")]
    Rejected { status: i32, msg: String },
    #[error("unexpected reply: {0}")]
    Decode(String),
}

/// Blocking client for the control API (used by `netem ctl` and tests).
#[derive(Debug, Clone)]
pub struct Client {
    addr: String,
}

impl Client {
    /// `addr` is `HOST:PORT` (an `http://` prefix is accepted).
    pub fn new(addr: impl Into<String>) -> Self {
        let a: String = addr.into();
        let a = a
            .trim_start_matches("http://")
            .trim_end_matches('/')
            .to_string();
        Self { addr: a }
    }

    /// Sends a request and returns the JSON reply of a 2xx answer.
    pub fn request(
        &self,
        method: &str,
        path: &str,
        body: Option<&Value>,
    ) -> Result<Value, ClientError> {
        let m = match method {
            "GET" => minreq::Method::Get,
            "PUT" => minreq::Method::Put,
            "PATCH" => minreq::Method::Patch,
            "POST" => minreq::Method::Post,
            "DELETE" => minreq::Method::Delete,
            other => minreq::Method::Custom(other.to_string()),
        };
        let mut r =
            minreq::Request::new(m, format!("http://{}{}", self.addr, path)).with_timeout(5);
        if let Some(b) = body {
            r = r
                .with_header("Content-Type", "application/json")
                .with_body(b.to_string());
        }
        let resp = r.send().map_err(|e| ClientError::Transport {
            addr: self.addr.clone(),
            msg: e.to_string(),
        })?;
        let text = resp
            .as_str()
            .map_err(|e| ClientError::Decode(e.to_string()))?;
        let v: Value =
            serde_json::from_str(text).map_err(|e| ClientError::Decode(e.to_string()))?;
        if (200..300).contains(&resp.status_code) {
            Ok(v)
        } else {
            Err(ClientError::Rejected {
                status: resp.status_code,
                msg: v["error"].as_str().unwrap_or(text).to_string(),
            })
        }
    }

    pub fn settings(&self) -> Result<Settings, ClientError> {
        let v = self.request("GET", "/settings", None)?;
        serde_json::from_value(v).map_err(|e| ClientError::Decode(e.to_string()))
    }

    /// `PATCH /settings`; returns the server's warnings.
    pub fn patch(&self, patch: &Value) -> Result<Vec<String>, ClientError> {
        let v = self.request("PATCH", "/settings", Some(patch))?;
        Ok(v["warnings"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|w| w.as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default())
    }

    pub fn stats(&self) -> Result<Stats, ClientError> {
        let v = self.request("GET", "/stats", None)?;
        serde_json::from_value(v).map_err(|e| ClientError::Decode(e.to_string()))
    }
}
