//! User-space network impairment proxy (TCP and UDP) for delay-injection tests.
//!
//! A netem process listens on one address per link and forwards to an
//! upstream address, delaying, jittering, rate-limiting, dropping,
//! duplicating or reordering traffic per direction:
//! `up` = from the connecting client toward the upstream, `down` = back.
//!
//! - [`pipeline`]: the pure, seeded impairment decisions (unit-tested).
//! - `release` / `rxtime` (private): precise release threads, kernel arrival stamps.
//! - `udp` / `tcp` (private): the socket proxies, sharing `shared` (private): the proxy's
//!   state and limits.
//! - [`control`]: the HTTP/JSON control API; [`cli`]: the `netem` command.
//!
//! In-process use (tests, launchers):
//! ```no_run
//! let cfg = netem::Config::new(vec![
//!     netem::LinkSpec::parse("tcp/127.0.0.1:0=tcp/127.0.0.1:7447", "link0").unwrap(),
//! ]);
//! let proxy = netem::start(cfg).unwrap();
//! let listen = proxy.listen_addr(0); // connect clients here
//! proxy.update(&serde_json::json!({"up": {"delay_ms": 5}})).unwrap();
//! let final_stats = proxy.shutdown();
//! ```

pub mod cli;
pub mod control;
pub mod endpoint;
pub mod pipeline;
mod ready;
mod release;
mod rxtime;
pub mod settings;
mod shared;
pub mod stats;
mod tcp;
pub mod timing;
mod udp;

use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub use endpoint::{Endpoint, LinkSpec, Proto};
pub use ready::{Ready, ReadyLink, READY_PREFIX};
pub use settings::{DirSettings, JitterDist, LinkKinds, Settings, SettingsError};
pub use shared::MAX_CONNECTIONS;
pub use stats::Stats;

use shared::{Inner, LinkInfo};
use stats::LinkCounters;
use timing::Clock;

/// Everything needed to start a proxy.
#[derive(Debug, Clone)]
pub struct Config {
    pub links: Vec<LinkSpec>,
    /// HTTP control API address (port 0 = any free port); `None` = no API.
    pub control: Option<SocketAddr>,
    /// Initial settings (validated at start).
    pub settings: Settings,
    /// RNG seed for the impairment decisions; `None` = random (reported).
    pub seed: Option<u64>,
    /// Busy-wait this long before each release instead of sleeping.
    pub spin: Duration,
    /// Run release threads with SCHED_FIFO at this priority (1..=99) so a
    /// busy machine does not delay releases; `None` = normal scheduling.
    pub rt_priority: Option<i32>,
}

impl Config {
    /// Default settings, no control API, random seed, 50 µs spin.
    pub fn new(links: Vec<LinkSpec>) -> Self {
        Self {
            links,
            control: None,
            settings: Settings::default(),
            seed: None,
            spin: Duration::from_micros(50),
            rt_priority: None,
        }
    }
}

/// Start-up failure (message names the link or setting).
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error(transparent)]
    Settings(#[from] SettingsError),
    #[error("{0}")]
    Io(String),
}

/// A running proxy. Dropping it stops it (like [`Netem::shutdown`]).
pub struct Netem {
    inner: Arc<Inner>,
    ready: Ready,
    threads: Vec<JoinHandle<()>>,
}

/// Starts a proxy: binds every link (and the control API), spawns its
/// threads and returns once everything is listening.
pub fn start(config: Config) -> Result<Netem, StartError> {
    Netem::start(config)
}

/// Runs a proxy until `shutdown` becomes true; `on_ready` is called once all
/// listeners are bound. Returns the final stats.
pub fn run(
    config: Config,
    shutdown: &AtomicBool,
    on_ready: impl FnOnce(&Ready),
) -> Result<Stats, StartError> {
    let n = Netem::start(config)?;
    on_ready(n.ready());
    while !shutdown.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(n.shutdown())
}

impl Netem {
    pub fn start(config: Config) -> Result<Netem, StartError> {
        if config.links.is_empty() {
            return Err(StartError::Io("no links given (use --link)".into()));
        }
        let kinds = LinkKinds {
            tcp: config.links.iter().any(|l| l.proto() == Proto::Tcp),
            udp: config.links.iter().any(|l| l.proto() == Proto::Udp),
        };
        for w in config.settings.validate(kinds)? {
            tracing::warn!("{w}");
        }
        let seed = config.seed.unwrap_or_else(rand::random);
        // Bind everything first so a failure leaves nothing running.
        let mut bound = Vec::new();
        for spec in &config.links {
            let b = match spec.proto() {
                Proto::Tcp => tcp::bind(spec).map(Bound::Tcp),
                Proto::Udp => udp::bind(spec).map(Bound::Udp),
            }
            .map_err(|e| {
                StartError::Io(format!(
                    "link {}: cannot bind {}: {e}",
                    spec.name, spec.listen
                ))
            })?;
            bound.push(b);
        }
        let control = match config.control {
            Some(a) => Some(
                control::bind(a)
                    .map_err(|e| StartError::Io(format!("--control {a}: cannot bind: {e}")))?,
            ),
            None => None,
        };
        let links: Vec<LinkInfo> = config
            .links
            .iter()
            .zip(&bound)
            .map(|(spec, b)| LinkInfo {
                spec: spec.clone(),
                bound: b.local_addr(),
                counters: Arc::new(LinkCounters::default()),
            })
            .collect();
        let clock = Clock::new();
        let inner = Arc::new(Inner {
            stop: AtomicBool::new(false),
            settings: RwLock::new(config.settings),
            kinds,
            clock,
            seed,
            release: release::ReleaseTiming {
                clock,
                spin: config.spin,
                rt_priority: config.rt_priority,
            },
            started: Instant::now(),
            links,
            control: Default::default(),
        });
        let control_addr = control.as_ref().map(|c| c.addr);
        let ready = Ready {
            pid: std::process::id(),
            seed,
            control: control_addr.map(|a| a.to_string()),
            links: inner
                .links
                .iter()
                .map(|l| ReadyLink {
                    name: l.spec.name.clone(),
                    proto: l.spec.proto().to_string(),
                    listen: Endpoint {
                        proto: l.spec.proto(),
                        addr: l.bound,
                    }
                    .to_string(),
                    upstream: l.spec.upstream.to_string(),
                })
                .collect(),
        };
        let mut netem = Netem {
            inner: inner.clone(),
            ready,
            threads: Vec::new(),
        };
        for (i, b) in bound.into_iter().enumerate() {
            let r = match b {
                Bound::Tcp(l) => tcp::spawn(inner.clone(), i, l),
                Bound::Udp(s) => udp::spawn(inner.clone(), i, s),
            };
            match r {
                Ok(h) => netem.threads.push(h),
                Err(e) => {
                    return Err(StartError::Io(format!(
                        "link {}: cannot start: {e}",
                        inner.links[i].spec.name
                    )))
                }
            }
        }
        if let Some(c) = control {
            let h = control::spawn(inner.clone(), c, netem.ready.clone())
                .map_err(|e| StartError::Io(format!("control: cannot start: {e}")))?;
            netem.threads.push(h);
        }
        for l in &netem.ready.links {
            tracing::info!(
                "link {}: {} -> {} (up = client->upstream, down = upstream->client)",
                l.name,
                l.listen,
                l.upstream
            );
        }
        if let Some(c) = &netem.ready.control {
            tracing::info!("control API on http://{c}/settings (seed {seed})");
        }
        Ok(netem)
    }

    /// Bound addresses and seed.
    pub fn ready(&self) -> &Ready {
        &self.ready
    }

    /// Actual listen address of link `i` (in `Config::links` order).
    /// Panics if `i` is not a link index.
    pub fn listen_addr(&self, i: usize) -> SocketAddr {
        self.inner.links[i].bound
    }

    /// Actual control API address, if enabled.
    pub fn control_addr(&self) -> Option<SocketAddr> {
        self.ready.control.as_ref().and_then(|c| c.parse().ok())
    }

    pub fn settings(&self) -> Settings {
        self.inner.settings()
    }

    /// Applies a JSON merge patch (same as `PATCH /settings`); returns warnings.
    pub fn update(&self, patch: &serde_json::Value) -> Result<Vec<String>, SettingsError> {
        self.inner.update(patch)
    }

    /// Replaces all settings (validated).
    pub fn set(&self, settings: Settings) -> Result<Vec<String>, SettingsError> {
        let v = serde_json::to_value(settings)
            .map_err(|e| SettingsError::new("settings", e.to_string()))?;
        self.inner.update(&v)
    }

    pub fn stats(&self) -> Stats {
        self.inner.stats()
    }

    pub fn reset_stats(&self) {
        self.inner.reset_stats()
    }

    /// Stops all threads, closes all sockets, returns the final stats.
    pub fn shutdown(mut self) -> Stats {
        self.stop_and_join();
        self.inner.stats()
    }

    fn stop_and_join(&mut self) {
        self.inner.stop.store(true, Ordering::Relaxed);
        for l in &self.inner.links {
            if l.spec.proto() == Proto::Tcp {
                // Wake the blocking accept().
                let mut a = l.bound;
                if a.ip().is_unspecified() {
                    a.set_ip(match a {
                        SocketAddr::V4(_) => std::net::Ipv4Addr::LOCALHOST.into(),
                        SocketAddr::V6(_) => std::net::Ipv6Addr::LOCALHOST.into(),
                    });
                }
                let _ = TcpStream::connect_timeout(&a, Duration::from_millis(200));
            }
        }
        for h in self.threads.drain(..) {
            let _ = h.join();
        }
    }
}

impl Drop for Netem {
    fn drop(&mut self) {
        if !self.threads.is_empty() {
            self.stop_and_join();
        }
    }
}

enum Bound {
    Tcp(std::net::TcpListener),
    Udp(std::net::UdpSocket),
}

impl Bound {
    fn local_addr(&self) -> SocketAddr {
        let r = match self {
            Bound::Tcp(l) => l.local_addr(),
            Bound::Udp(s) => s.local_addr(),
        };
        r.unwrap_or_else(|_| SocketAddr::from(([0, 0, 0, 0], 0)))
    }
}
