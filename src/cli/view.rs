//! `teleop view`: join a pair as a read-only observer and serve its streams live over the
//! Foxglove WebSocket protocol (the `foxglove` crate), so Foxglove (or any client of the
//! published `foxglove.websocket.v1` protocol) plots positions, forces, the round trip, the
//! Llewellyn margin at that round trip and the slave's mode while the pair runs. With the
//! secure link it joins with the observer certificate, which access control lets subscribe
//! and nothing else. `config/foxglove-layout.json` is a ready layout of these channels.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use clap::Args;
use serde::Serialize;
use serde_json::json;
use teleop_common::engage::SlaveMode;
use teleop_common::exit::{CliError, CliResult};
use teleop_common::protocol::{round_trip_ns, MasterToSlave, Message, SlaveToMaster};
use teleop_common::stability::StabilizerKind;
use teleop_link::monitor::margin_at;
use teleop_link::node::{announce, PairArgs};
use teleop_link::shutdown::Shutdown;
use teleop_link::zenoh_link::{zenoh_config_as, LinkSpec, Role};
use zenoh::Wait;

#[derive(Debug, Args)]
pub struct ViewArgs {
    /// Which pair and where (`--connect` both nodes' endpoints: in peer mode each serves what
    /// it publishes); with `--secure`, it joins with the observer certificate. The
    /// configuration also gives the gains the Llewellyn margin is computed for.
    #[command(flatten)]
    pub from: PairArgs,
    /// Where Foxglove connects, HOST:PORT (port 0: a free one; the READY line says which).
    #[arg(long, value_name = "HOST:PORT", default_value = "127.0.0.1:8765")]
    pub ws: String,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Give up, exit status 1, when no message of the pair has come after this many seconds
    /// (a wrong --pair or endpoint). A node's stream that never came is said when the wait is
    /// over and makes the exit status 1 too.
    #[arg(long, value_name = "S", default_value_t = 15.0)]
    pub wait: f64,
    /// How often the link channel (round trip, Llewellyn margin) is published (s, 0.01 … 3600).
    #[arg(long, default_value_t = 0.5)]
    pub link_period: f64,
}

/// The shortest `--link-period` (s): each message redoes the round trip's books, and a
/// viewer reads at most a screen's refresh rate.
const MIN_LINK_PERIOD_S: f64 = 0.01;

/// `/teleop/<pair>/master`: the master's message, as it left the master.
#[derive(Debug, Clone, Copy, Serialize)]
struct MasterView {
    /// The master's steady clock when it sent this (s).
    sent_s: f64,
    seq: u64,
    theta_rad: f64,
    theta_dot_rad_s: f64,
    f_h_n: f64,
    f_e_d_echo_n: f64,
    /// Where the slave is told to go: kp·θ + offset (µm).
    x_ref_um: f64,
    slave_stream_live: bool,
    estop_pressed: bool,
    /// The damping the master renders, its stabiliser's included (N·m·s/rad).
    damping_n_m_s_per_rad: f64,
    stabilizer: &'static str,
    stabilizer_code: u8,
    /// The master port's cumulative channel energies (J, `tdpa`'s observer).
    energy_in_j: f64,
    energy_out_j: f64,
}

/// `/teleop/<pair>/slave`: the slave's message, and the round trip it measured with the
/// master message it echoes.
#[derive(Debug, Clone, Copy, Serialize)]
struct SlaveView {
    sent_s: f64,
    seq: u64,
    x_s_um: f64,
    xdot_s_um_s: f64,
    f_e_n: f64,
    mode: &'static str,
    mode_code: u8,
    /// The slave port's cumulative channel energies (J).
    energy_in_j: f64,
    energy_out_j: f64,
    /// The round trip the slave measured on receiving the master message this one echoes
    /// (s; absent until both echoes are seen).
    rtt_s: Option<f64>,
}

/// `/teleop/<pair>/link`: the newest round trip and the running gains' Llewellyn margin at it.
#[derive(Debug, Clone, Copy, Serialize)]
struct LinkView {
    rtt_s: Option<f64>,
    llewellyn_stable: Option<bool>,
    llewellyn_margin: Option<f64>,
    master_msgs_per_s: f64,
    slave_msgs_per_s: f64,
    rejected: u64,
    /// Messages on the pair's keys from sessions other than the pair's (not shown).
    foreign_session: u64,
}

/// The JSON schema of one channel (Foxglove's and PlotJuggler's convention: `jsonschema`).
fn schema(title: &str, fields: &[(&str, &str)]) -> foxglove::Schema {
    let props: serde_json::Map<String, serde_json::Value> = fields
        .iter()
        .map(|(k, t)| {
            let ty = match *t {
                "number?" => json!(["number", "null"]),
                "boolean?" => json!(["boolean", "null"]),
                t => json!(t),
            };
            (k.to_string(), json!({ "type": ty }))
        })
        .collect();
    let s = json!({ "title": title, "type": "object", "properties": props });
    foxglove::Schema::new(title, "jsonschema", s.to_string().into_bytes())
}

fn channel(
    ctx: &Arc<foxglove::Context>,
    topic: String,
    schema: foxglove::Schema,
) -> CliResult<Arc<foxglove::RawChannel>> {
    foxglove::ChannelBuilder::new(topic)
        .context(ctx)
        .message_encoding("json")
        .schema(schema)
        .build_raw()
        .map_err(|e| CliError::failure(format!("foxglove channel: {e}")))
}

/// The messages seen lately, by their send time: each side echoes the other's. The echoes
/// also say which sessions form the pair: the master the slave follows, and the slave that
/// master hears. Messages of other sessions on the same keys (a stale process reconnecting,
/// a second pair of the same name) are counted and not shown.
#[derive(Default)]
struct Echoes {
    /// (sent_ns, echo_ns, echo_hold_ns, session) of master messages.
    master: VecDeque<(u64, u64, u64, u64)>,
    /// (sent_ns, session) of slave messages.
    slave: VecDeque<(u64, u64)>,
    master_session: Option<u64>,
    slave_session: Option<u64>,
    rtt_ns: Option<u64>,
}

fn remember<T>(book: &mut VecDeque<T>, item: T) {
    if book.len() == ECHO_BOOK {
        book.pop_front();
    }
    book.push_back(item);
}

impl Echoes {
    /// A master message: whether it is the pair's (shown).
    fn on_master(&mut self, m: &MasterToSlave) -> bool {
        let st = m.stamp;
        remember(
            &mut self.master,
            (st.sent_ns, st.echo_ns, st.echo_hold_ns, m.session),
        );
        if self.master_session.is_some_and(|f| f != m.session) {
            return false;
        }
        // The slave this master hears: the one whose message it echoes.
        if st.echo_ns != 0 {
            if let Some(&(_, s)) = self.slave.iter().rev().find(|(t, _)| *t == st.echo_ns) {
                self.slave_session = Some(s);
            }
        }
        true
    }

    /// A slave message: `None` when it is not the pair's, else the round trip the slave
    /// measured on receiving the master message it echoes (at `sent − hold` on its clock).
    fn on_slave(&mut self, m: &SlaveToMaster) -> Option<Option<u64>> {
        let st = m.stamp;
        remember(&mut self.slave, (st.sent_ns, m.session));
        if self.slave_session.is_some_and(|f| f != m.session) {
            return None;
        }
        let echoed = (st.echo_ns != 0)
            .then(|| self.master.iter().rev().find(|(t, ..)| *t == st.echo_ns))
            .flatten()
            .copied();
        let rtt = echoed.and_then(|(_, echo_ns, echo_hold_ns, session)| {
            self.master_session = Some(session);
            let rx = st.sent_ns.checked_sub(st.echo_hold_ns)?;
            let stamp = teleop_common::protocol::Stamp {
                seq: 0,
                sent_ns: 0,
                echo_ns,
                echo_hold_ns,
            };
            round_trip_ns(rx, &stamp).and_then(Result::ok)
        });
        if rtt.is_some() {
            self.rtt_ns = rtt;
        }
        Some(rtt)
    }
}

const ECHO_BOOK: usize = 8192;

#[derive(Debug, Default, Serialize)]
struct Counts {
    master: AtomicU64,
    slave: AtomicU64,
    rejected: AtomicU64,
    foreign_session: AtomicU64,
    link: AtomicU64,
}

fn check_args(a: &ViewArgs) -> CliResult<(String, u16)> {
    // Bounded, so the `Duration`s made of them later cannot overflow.
    if let Some(d) = a.duration {
        super::io::seconds("--duration", d, super::io::SERVICE_MAX_S)?;
    }
    super::io::seconds("--link-period", a.link_period, 3600.0)?;
    super::io::seconds("--wait", a.wait, super::io::SERVICE_MAX_S)?;
    // A message a period: 1e-300 s busy-looped publishing millions a second.
    if a.link_period < MIN_LINK_PERIOD_S {
        return Err(CliError::bad_input(format!(
            "--link-period {}: at least {MIN_LINK_PERIOD_S} s",
            teleop_common::checks::shown(a.link_period)
        )));
    }
    ws_address("--ws", &a.ws)
}

/// A WebSocket address `HOST:PORT` given by `flag` (also `teleop demo --ws`): the host
/// (brackets of an IPv6 address taken off) and the port.
pub fn ws_address(flag: &str, ws: &str) -> CliResult<(String, u16)> {
    let bad = || CliError::bad_input(format!("{flag} {ws}: HOST:PORT, e.g. 127.0.0.1:8765"));
    let (host, port) = ws.rsplit_once(':').ok_or_else(bad)?;
    let port: u16 = port.parse().map_err(|_| bad())?;
    if host.is_empty() {
        return Err(bad());
    }
    Ok((host.trim_matches(['[', ']']).to_string(), port))
}

pub fn view_cmd(a: &ViewArgs) -> CliResult {
    let (host, port) = check_args(a)?;
    let (cfg, connect) = a.from.config()?;
    let spec = LinkSpec {
        role: Role::Master,
        params: cfg.link(),
        listen: vec![],
        connect: connect.clone(),
        peer_timeout_s: cfg.engage.stale_timeout_s,
    };
    let zc = zenoh_config_as(&spec, "observer").map_err(CliError::bad_input)?;
    let shutdown =
        Shutdown::install().map_err(|e| CliError::failure(format!("signal handlers: {e}")))?;

    // The channels live in their own context, served by this one server.
    let ctx = foxglove::Context::new();
    let pair = cfg.link.pair.clone();
    let topic = |leaf: &str| format!("/teleop/{pair}/{leaf}");
    let master_ch = channel(
        &ctx,
        topic("master"),
        schema(
            "teleop.MasterView",
            &[
                ("sent_s", "number"),
                ("seq", "integer"),
                ("theta_rad", "number"),
                ("theta_dot_rad_s", "number"),
                ("f_h_n", "number"),
                ("f_e_d_echo_n", "number"),
                ("x_ref_um", "number"),
                ("slave_stream_live", "boolean"),
                ("estop_pressed", "boolean"),
                ("damping_n_m_s_per_rad", "number"),
                ("stabilizer", "string"),
                ("stabilizer_code", "integer"),
                ("energy_in_j", "number"),
                ("energy_out_j", "number"),
            ],
        ),
    )?;
    let slave_ch = channel(
        &ctx,
        topic("slave"),
        schema(
            "teleop.SlaveView",
            &[
                ("sent_s", "number"),
                ("seq", "integer"),
                ("x_s_um", "number"),
                ("xdot_s_um_s", "number"),
                ("f_e_n", "number"),
                ("mode", "string"),
                ("mode_code", "integer"),
                ("energy_in_j", "number"),
                ("energy_out_j", "number"),
                ("rtt_s", "number?"),
            ],
        ),
    )?;
    let link_ch = channel(
        &ctx,
        topic("link"),
        schema(
            "teleop.LinkView",
            &[
                ("rtt_s", "number?"),
                ("llewellyn_stable", "boolean?"),
                ("llewellyn_margin", "number?"),
                ("master_msgs_per_s", "number"),
                ("slave_msgs_per_s", "number"),
                ("rejected", "integer"),
                ("foreign_session", "integer"),
            ],
        ),
    )?;
    let server = foxglove::WebSocketServer::new()
        .name(format!("teleop view {pair}"))
        .context(&ctx)
        .bind(host.clone(), port)
        .start_blocking()
        .map_err(|e| CliError::bad_input(format!("--ws {}: {e}", a.ws)))?;
    let ws = format!("ws://{host}:{}", server.port());

    let session = zenoh::open(zc)
        .wait()
        .map_err(|e| CliError::failure(format!("zenoh: {e}")))?;
    let counts = Arc::new(Counts::default());
    let echoes = Arc::new(Mutex::new(Echoes::default()));
    let (kp, offset) = (cfg.teleop.kp_um_per_rad, cfg.teleop.slave_offset_um);
    let (c, e) = (Arc::clone(&counts), Arc::clone(&echoes));
    let _master_sub = session
        .declare_subscriber(cfg.link.key("master_to_slave"))
        .callback(move |s| {
            let Ok(m) = MasterToSlave::decode(&s.payload().to_bytes()) else {
                c.rejected.fetch_add(1, Ordering::Relaxed);
                return;
            };
            if !e.lock().is_ok_and(|mut book| book.on_master(&m)) {
                c.foreign_session.fetch_add(1, Ordering::Relaxed);
                return;
            }
            c.master.fetch_add(1, Ordering::Relaxed);
            let v = MasterView {
                sent_s: m.stamp.sent_ns as f64 * 1e-9,
                seq: m.stamp.seq,
                theta_rad: m.theta_rad,
                theta_dot_rad_s: m.theta_dot_rad_s,
                f_h_n: m.f_h_n,
                f_e_d_echo_n: m.f_e_d_echo_n,
                x_ref_um: kp * m.theta_rad + offset,
                slave_stream_live: m.slave_stream_live(),
                estop_pressed: m.flags & teleop_common::protocol::FLAG_ESTOP != 0,
                damping_n_m_s_per_rad: m.damping_n_m_s_per_rad,
                stabilizer: StabilizerKind::from_code(m.stabilizer)
                    .map_or("unknown", StabilizerKind::name),
                stabilizer_code: m.stabilizer,
                energy_in_j: m.energy_in_j,
                energy_out_j: m.energy_out_j,
            };
            if let Ok(b) = serde_json::to_vec(&v) {
                master_ch.log(&b);
            }
        })
        .wait()
        .map_err(|e| CliError::failure(format!("zenoh: {e}")))?;
    let (c, e) = (Arc::clone(&counts), Arc::clone(&echoes));
    let _slave_sub = session
        .declare_subscriber(cfg.link.key("slave_to_master"))
        .callback(move |s| {
            let Ok(m) = SlaveToMaster::decode(&s.payload().to_bytes()) else {
                c.rejected.fetch_add(1, Ordering::Relaxed);
                return;
            };
            let Some(rtt_ns) = e.lock().ok().and_then(|mut book| book.on_slave(&m)) else {
                c.foreign_session.fetch_add(1, Ordering::Relaxed);
                return;
            };
            c.slave.fetch_add(1, Ordering::Relaxed);
            let v = SlaveView {
                sent_s: m.stamp.sent_ns as f64 * 1e-9,
                seq: m.stamp.seq,
                x_s_um: m.x_s_um,
                xdot_s_um_s: m.xdot_s_um_s,
                f_e_n: m.f_e_n,
                mode: SlaveMode::from_code(m.mode).map_or("unknown", SlaveMode::name),
                mode_code: m.mode,
                energy_in_j: m.energy_in_j,
                energy_out_j: m.energy_out_j,
                rtt_s: rtt_ns.map(|n| n as f64 * 1e-9),
            };
            if let Ok(b) = serde_json::to_vec(&v) {
                slave_ch.log(&b);
            }
        })
        .wait()
        .map_err(|e| CliError::failure(format!("zenoh: {e}")))?;

    announce(
        "view",
        "READY",
        &json!({
            "ws": ws,
            "pair": pair,
            "connect": connect,
            "channels": [topic("master"), topic("slave"), topic("link")],
        }),
    );
    tracing::info!(
        "serving pair {pair} to Foxglove at {ws} (open connection → Foxglove WebSocket)"
    );

    // The link channel, and a progress line every 5 s, until stopped.
    let started = Instant::now();
    let end = a.duration.map(|d| started + Duration::from_secs_f64(d));
    let period = Duration::from_secs_f64(a.link_period);
    let (two_port, band) = (cfg.two_port(), cfg.analysis_band());
    let per_decade = cfg.analysis.points_per_decade;
    let (mut last_m, mut last_s, mut last_t) = (0u64, 0u64, Instant::now());
    let mut last_log = Instant::now();
    let mut margin_cache: Option<(u64, (bool, Option<f64>))> = None;
    let wait = Duration::from_secs_f64(a.wait);
    let mut waited = false;
    let mut nothing = None;
    while !shutdown.requested() && end.is_none_or(|e| Instant::now() < e) {
        std::thread::sleep(period);
        if !waited && started.elapsed() >= wait {
            waited = true;
            let missing = missing_streams(&counts);
            if missing.len() == 2 {
                nothing = Some(format!(
                    "no message of pair {pair:?} within {} s from {} (the view listens on teleop/{pair}/…: is --pair right, and are the nodes' endpoints given?)",
                    a.wait,
                    connect.join(", ")
                ));
                break;
            }
            for m in missing {
                tracing::warn!("{m}");
            }
        }
        let rtt_ns = echoes.lock().ok().and_then(|b| b.rtt_ns);
        // The analysis takes milliseconds: redo it when the round trip moved by ≥ 1 ms.
        let verdict = rtt_ns.map(|r| match margin_cache {
            Some((at, v)) if at.abs_diff(r) < 1_000_000 => v,
            _ => {
                let v = margin_at(&two_port, r as f64 * 1e-9, band, per_decade);
                margin_cache = Some((r, v));
                v
            }
        });
        let (m, s) = (
            counts.master.load(Ordering::Relaxed),
            counts.slave.load(Ordering::Relaxed),
        );
        let dt = last_t.elapsed().as_secs_f64().max(1e-9);
        let v = LinkView {
            rtt_s: rtt_ns.map(|n| n as f64 * 1e-9),
            llewellyn_stable: verdict.map(|v| v.0),
            llewellyn_margin: verdict.and_then(|v| v.1),
            master_msgs_per_s: (m - last_m) as f64 / dt,
            slave_msgs_per_s: (s - last_s) as f64 / dt,
            rejected: counts.rejected.load(Ordering::Relaxed),
            foreign_session: counts.foreign_session.load(Ordering::Relaxed),
        };
        (last_m, last_s, last_t) = (m, s, Instant::now());
        if let Ok(b) = serde_json::to_vec(&v) {
            link_ch.log(&b);
            counts.link.fetch_add(1, Ordering::Relaxed);
        }
        if last_log.elapsed() >= Duration::from_secs(5) {
            last_log = Instant::now();
            tracing::info!(
                "view: {:.0} master and {:.0} slave messages/s, {} rejected, round trip {}",
                v.master_msgs_per_s,
                v.slave_msgs_per_s,
                v.rejected,
                v.rtt_s.map_or("unknown".into(), |r| format!("{r:.4} s"))
            );
        }
    }
    let _ = session.close().wait();
    server.stop().wait_blocking();
    announce(
        "view",
        "SUMMARY",
        &json!({
            "ws": ws,
            "master_messages": counts.master.load(Ordering::Relaxed),
            "slave_messages": counts.slave.load(Ordering::Relaxed),
            "rejected": counts.rejected.load(Ordering::Relaxed),
            "foreign_session": counts.foreign_session.load(Ordering::Relaxed),
            "link_messages": counts.link.load(Ordering::Relaxed),
            "seconds": started.elapsed().as_secs_f64(),
        }),
    );
    if let Some(why) = nothing {
        return Err(CliError::failure(why));
    }
    // A stream that never came is a view that showed half the pair: said, and not a success.
    let missing = missing_streams(&counts);
    if !missing.is_empty() {
        return Err(CliError::failure(format!(
            "pair {pair:?} from {}: {}",
            connect.join(", "),
            missing.join("; ")
        )));
    }
    Ok(())
}

/// What a view that has not heard from a node so far says about it.
fn missing_streams(counts: &Counts) -> Vec<&'static str> {
    let none = |c: &AtomicU64| c.load(Ordering::Relaxed) == 0;
    let mut m = vec![];
    if none(&counts.master) {
        m.push("the master's stream never came (in peer mode each node serves what it publishes: the master must --listen, and its endpoint be given to --connect)");
    }
    if none(&counts.slave) {
        m.push("the slave's stream never came (give the slave's endpoint to --connect)");
    }
    m
}
