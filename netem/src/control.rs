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

use std::io::Read;
use std::net::{SocketAddr, TcpListener};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use serde_json::{json, Value};
use tiny_http::{Header, Method, Response, Server};

use crate::settings::Settings;
use crate::stats::Stats;
use crate::{spawn_named, Inner, Ready};

/// Request bodies above this are refused (settings are tiny).
const MAX_BODY: u64 = 64 * 1024;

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

pub(crate) fn spawn(inner: Arc<Inner>, b: Bound, ready: Ready) -> std::io::Result<JoinHandle<()>> {
    let server = Server::from_listener(b.listener, None).map_err(std::io::Error::other)?;
    spawn_named("netem-control".into(), move || {
        while !inner.stopped() {
            match server.recv_timeout(Duration::from_millis(100)) {
                Ok(Some(req)) => handle(&inner, &ready, req),
                Ok(None) => {}
                Err(e) => {
                    tracing::warn!("control API: {e}");
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
        }
    })
}

fn respond(req: tiny_http::Request, code: u16, body: &Value) {
    let text = serde_json::to_string_pretty(body).unwrap_or_else(|_| "{}".into()) + "\n";
    let mut resp = Response::from_string(text).with_status_code(code);
    if let Ok(h) = Header::from_bytes("Content-Type", "application/json") {
        resp.add_header(h);
    }
    if let Err(e) = req.respond(resp) {
        tracing::debug!("control API: response not sent: {e}");
    }
}

fn error(key: &str, msg: &str) -> Value {
    json!({ "error": if key.is_empty() { msg.to_string() } else { format!("{key}: {msg}") }, "key": key })
}

fn handle(inner: &Inner, ready: &Ready, mut req: tiny_http::Request) {
    let path = req
        .url()
        .split('?')
        .next()
        .unwrap_or("")
        .trim_end_matches('/');
    let path = if path.is_empty() { "/" } else { path }.to_string();
    let method = req.method().clone();
    tracing::debug!("control API: {method} {path}");
    match (&method, path.as_str()) {
        (Method::Get, "/") => respond(req, 200, &serde_json::to_value(ready).unwrap_or_default()),
        (Method::Get, "/settings") => respond(
            req,
            200,
            &serde_json::to_value(inner.settings()).unwrap_or_default(),
        ),
        (Method::Patch | Method::Put | Method::Post, "/settings") => {
            let mut body = String::new();
            if let Err(e) = req.as_reader().take(MAX_BODY).read_to_string(&mut body) {
                return respond(req, 400, &error("", &format!("cannot read body: {e}")));
            }
            let patch: Value = match serde_json::from_str(&body) {
                Ok(v) => v,
                Err(e) => return respond(req, 400, &error("", &format!("invalid JSON: {e}"))),
            };
            match inner.update(&patch) {
                Ok(warnings) => respond(
                    req,
                    200,
                    &json!({ "settings": inner.settings(), "warnings": warnings }),
                ),
                Err(e) => respond(req, 400, &error(&e.key, &e.msg)),
            }
        }
        (Method::Delete, "/settings") => {
            let v = serde_json::to_value(Settings::default()).unwrap_or_default();
            match inner.update(&v) {
                Ok(w) => respond(
                    req,
                    200,
                    &json!({ "settings": inner.settings(), "warnings": w }),
                ),
                Err(e) => respond(req, 400, &error(&e.key, &e.msg)),
            }
        }
        (Method::Get, "/stats") => respond(
            req,
            200,
            &serde_json::to_value(inner.stats()).unwrap_or_default(),
        ),
        (Method::Delete, "/stats") => {
            inner.reset_stats();
            respond(req, 200, &json!({ "reset": true }))
        }
        (_, "/" | "/settings" | "/stats") => respond(req, 405, &error("", "method not allowed")),
        _ => respond(
            req,
            404,
            &error(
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
