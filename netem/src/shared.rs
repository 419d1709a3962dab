//! What the threads of one proxy share: its state (settings, clock, counters, the links as
//! bound), the connections a link serves at once, and the spawning of its named threads.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, RwLock};
use std::thread::JoinHandle;
use std::time::Instant;

use crate::endpoint::{Endpoint, LinkSpec};
use crate::release;
use crate::settings::{DirSettings, LinkKinds, Settings, SettingsError};
use crate::stats::{self, LinkCounters, LinkStats, Stats};
use crate::timing::Clock;

/// TCP connections, or UDP client mappings, a link keeps open at once. A pair of nodes needs
/// one or two; each costs threads (four a TCP connection, one a UDP mapping), so past this a
/// new client is refused (a TCP connection closed, a new UDP source's datagrams dropped) and
/// counted (`connections_rejected`) rather than served.
pub const MAX_CONNECTIONS: usize = 64;

/// State shared by all threads of one proxy.
pub(crate) struct Inner {
    pub stop: AtomicBool,
    pub settings: RwLock<Settings>,
    pub kinds: LinkKinds,
    pub clock: Clock,
    pub seed: u64,
    pub release: release::ReleaseTiming,
    pub started: Instant,
    pub links: Vec<LinkInfo>,
    pub control: stats::ControlCounters,
}

pub(crate) struct LinkInfo {
    pub spec: LinkSpec,
    pub bound: SocketAddr,
    pub counters: Arc<LinkCounters>,
}

impl Inner {
    pub fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    /// Current settings of one direction.
    pub fn dir(&self, up: bool) -> DirSettings {
        match self.settings.read() {
            Ok(s) if up => s.up,
            Ok(s) => s.down,
            Err(p) if up => p.into_inner().up,
            Err(p) => p.into_inner().down,
        }
    }

    pub fn settings(&self) -> Settings {
        match self.settings.read() {
            Ok(s) => *s,
            Err(p) => *p.into_inner(),
        }
    }

    /// Applies a JSON merge patch (validated); returns warnings.
    pub fn update(&self, patch: &serde_json::Value) -> Result<Vec<String>, SettingsError> {
        let mut g = match self.settings.write() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        let new = g.patched(patch)?;
        let warnings = new.validate(self.kinds)?;
        // Log only warnings this change introduced (replies carry them all).
        let old = g.validate(self.kinds).unwrap_or_default();
        for w in warnings.iter().filter(|w| !old.contains(w)) {
            tracing::warn!("{w}");
        }
        if *g != new {
            tracing::info!(
                "settings changed: {}",
                serde_json::to_string(&new).unwrap_or_default()
            );
        }
        *g = new;
        Ok(warnings)
    }

    pub fn stats(&self) -> Stats {
        Stats {
            uptime_s: self.started.elapsed().as_secs_f64(),
            seed: self.seed,
            links: self
                .links
                .iter()
                .map(|l| LinkStats {
                    name: l.spec.name.clone(),
                    proto: l.spec.proto().to_string(),
                    listen: Endpoint {
                        proto: l.spec.proto(),
                        addr: l.bound,
                    }
                    .to_string(),
                    upstream: l.spec.upstream.to_string(),
                    connections_total: l.counters.connections_total.load(Ordering::Relaxed),
                    connections_active: l.counters.connections_active.load(Ordering::Relaxed).max(0)
                        as u64,
                    connections_rejected: l.counters.connections_rejected.load(Ordering::Relaxed),
                    up: l.counters.up.snapshot(),
                    down: l.counters.down.snapshot(),
                })
                .collect(),
            control: self.control.snapshot(),
        }
    }

    pub fn reset_stats(&self) {
        self.control.reset();
        for l in &self.links {
            l.counters.up.reset();
            l.counters.down.reset();
        }
    }
}

/// Spawns a named thread.
pub(crate) fn spawn_named(
    name: String,
    f: impl FnOnce() + Send + 'static,
) -> std::io::Result<JoinHandle<()>> {
    std::thread::Builder::new().name(name).spawn(f)
}
