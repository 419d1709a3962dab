//! `teleop router`: a Zenoh router (the zenoh crate in router mode) that master and slave nodes
//! reach as Zenoh clients (`--router ENDPOINT` or `[link] router`), for many pairs at once,
//! between sites or where the nodes cannot reach each other directly. Each pair stays in its
//! own key space (`<namespace>/<pair>/…`): the router forwards a key only to the sessions that
//! subscribed to it.
//!
//! Prints `ROUTER READY {json}` once it listens, runs until SIGINT/SIGTERM (or `--duration`),
//! then prints `ROUTER SUMMARY {json}`.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Args;
use serde_json::json;
use teleop_common::exit::{CliError, CliResult};
use teleop_link::node::{announce, certs_folder, load_config};
use teleop_link::shutdown::Shutdown;
use zenoh::Wait;

#[derive(Debug, Args)]
pub struct RouterArgs {
    /// Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    #[arg(long, value_name = "ENDPOINT", required = true)]
    pub listen: Vec<String>,
    /// Configuration file (TOML): the link's handshake timeout.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Zenoh JSON5 configuration file passed through (ACL, TLS, …); --listen and the
    /// router mode are applied on top.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Secure the router with the pair's certificates from `teleop certs` (its `router`
    /// certificate): QUIC with mutual TLS on quic/HOST:PORT endpoints, and the pair's access
    /// control on every node it serves. One folder is one CA: a secure router serves the pairs
    /// whose nodes trust that CA.
    #[arg(long, value_name = "DIR")]
    pub secure: Option<PathBuf>,
    /// The pair whose access rules a secure router applies (default: the config's
    /// `[link] pair`).
    #[arg(long)]
    pub pair: Option<String>,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
}

/// The router's Zenoh configuration: router mode, these endpoints, scouting off.
fn router_config(a: &RouterArgs) -> CliResult<zenoh::Config> {
    let mut c = match &a.zenoh_config {
        Some(p) => teleop_link::zenoh_link::load_config_file(p)
            .map_err(|e| CliError::bad_input(format!("--zenoh-config {e}")))?,
        None => zenoh::Config::default(),
    };
    let mut cfg = load_config(a.config.as_deref())?;
    if let Some(p) = &a.pair {
        cfg.link.pair = p.clone();
    }
    cfg.link.validate().map_err(CliError::bad_input)?;
    if let Some(d) = &a.secure {
        cfg.link.security.dir = certs_folder(d, &cfg.link.pair)?;
    }
    let secure = a.secure.is_some();
    for e in &a.listen {
        if secure != e.starts_with("quic/") {
            return Err(CliError::bad_input(if secure {
                format!("--listen {e}: the secure router takes quic/HOST:PORT endpoints")
            } else {
                format!(
                    "--listen {e}: a quic/ endpoint needs the pair's certificates (--secure DIR)"
                )
            }));
        }
    }
    let set = |c: &mut zenoh::Config, key: &str, value: String| {
        c.insert_json5(key, &value)
            .map_err(|e| CliError::bad_input(format!("zenoh {key} = {value}: {e}")))
    };
    set(&mut c, "mode", "\"router\"".into())?;
    set(
        &mut c,
        "listen/endpoints",
        serde_json::to_string(&a.listen).unwrap_or_default(),
    )?;
    for key in ["scouting/multicast/enabled", "scouting/gossip/enabled"] {
        set(&mut c, key, "false".into())?;
    }
    let timeout_ms = cfg.link().open_timeout_ms;
    if timeout_ms > 0 {
        for key in [
            "transport/unicast/open_timeout",
            "transport/unicast/accept_timeout",
        ] {
            set(&mut c, key, timeout_ms.to_string())?;
        }
    }
    if secure {
        let link = cfg.link();
        let settings = teleop_link::security::zenoh_settings(&link.security, &link, "router")
            .map_err(CliError::bad_input)?;
        for (key, value) in settings {
            set(&mut c, &key, value)?;
        }
    }
    Ok(c)
}

pub fn router_cmd(a: &RouterArgs) -> CliResult {
    let end = a
        .duration
        .map(|d| super::io::seconds("--duration", d, super::io::SERVICE_MAX_S))
        .transpose()?;
    for e in &a.listen {
        teleop_common::config::check_endpoint(e)
            .map_err(|m| CliError::bad_input(format!("--listen {m}")))?;
    }
    let config = router_config(a)?;
    let shutdown =
        Shutdown::install().map_err(|e| CliError::failure(format!("signal handlers: {e}")))?;
    let session = zenoh::open(config)
        .wait()
        .map_err(|e| CliError::failure(format!("zenoh router on {:?}: {e}", a.listen)))?;
    let zid = session.zid().to_string();
    announce("router", "READY", &json!({"listen": a.listen, "zid": zid}));
    let started = Instant::now();
    while !shutdown.requested() && end.is_none_or(|d| started.elapsed() < d) {
        std::thread::sleep(Duration::from_millis(50));
    }
    session
        .close()
        .wait()
        .map_err(|e| CliError::failure(format!("zenoh router: {e}")))?;
    announce(
        "router",
        "SUMMARY",
        &json!({"zid": zid, "ran_s": started.elapsed().as_secs_f64()}),
    );
    Ok(())
}
