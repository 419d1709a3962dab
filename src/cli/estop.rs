//! `teleop estop`: latch (or release) the slave's emergency stop over the pair's link, and wait
//! until the slave's own stream says it did. With the secure link it speaks with the master's
//! certificate, the only one access control lets put on `…/estop`, and only the slave's may
//! put on the stream it reads the confirmation from. The stream is read as the master reads
//! it (`teleop_link::inbox`): one publisher session followed, its stale numbers dropped, and
//! any other session on the key counted and said (on an insecure link anyone may publish
//! there).

use std::time::{Duration, Instant};

use clap::Args;
use serde_json::json;
use teleop_common::engage::SlaveMode;
use teleop_common::exit::{CliError, CliResult};
use teleop_common::protocol::{
    EstopCommand, Message, SlaveToMaster, Stamp, ESTOP_RELEASE, ESTOP_STOP,
};
use teleop_link::node::PairArgs;
use teleop_link::rt::monotonic_ns;
use teleop_link::zenoh_link::{zenoh_config_as, LinkSpec, Role};
use zenoh::Wait;

use super::io::print_json;

#[derive(Debug, Args)]
#[command(mut_arg("connect", |a| a.help("Zenoh endpoint of the slave node or of a router the slave uses, e.g. quic/10.0.0.2:7447 (repeatable; default: the configuration's [link] master_connect). A master's endpoint does not forward the E-stop to the slave.")))]
pub struct EstopArgs {
    /// Release a latched E-stop (the slave then aligns again before it engages).
    #[arg(long)]
    pub release: bool,
    /// Which pair and where (`--connect` the slave's endpoint or a router's); with `--secure`,
    /// it speaks with the master's certificate.
    #[command(flatten)]
    pub to: PairArgs,
    /// How long to wait for the slave to confirm (s).
    #[arg(long, default_value_t = 5.0)]
    pub timeout: f64,
    /// Print the result as one JSON object on stdout (progress, if any, goes to stderr).
    #[arg(long)]
    pub json: bool,
}

pub fn estop_cmd(a: &EstopArgs) -> CliResult {
    let timeout = super::io::seconds("--timeout", a.timeout, super::io::SERVICE_MAX_S)?;
    let (cfg, connect) = a.to.config()?;
    let spec = LinkSpec {
        role: Role::Master,
        params: cfg.link(),
        listen: vec![],
        connect: connect.clone(),
        peer_timeout_s: cfg.engage.stale_timeout_s,
    };
    let zc = zenoh_config_as(&spec, "master").map_err(CliError::bad_input)?;
    let session = zenoh::open(zc)
        .wait()
        .map_err(|e| CliError::failure(format!("zenoh: {e}")))?;

    // The slave's newest mode, from its own stream.
    let timeout_ns = (cfg.engage.stale_timeout_s * 1e9) as u64;
    let (writer, mut reader) = teleop_link::inbox::inbox::<SlaveToMaster>(timeout_ns);
    let _sub = session
        .declare_subscriber(cfg.link.key("slave_to_master"))
        .callback(move |s| {
            let _ = writer.deliver(&s.payload().to_bytes(), monotonic_ns());
        })
        .wait()
        .map_err(|e| CliError::failure(format!("zenoh: {e}")))?;
    // The master's stream, only to tell a user who dialled the master (which forwards nothing).
    let heard_master = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let heard = heard_master.clone();
    let _master_sub = session
        .declare_subscriber(cfg.link.key("master_to_slave"))
        .callback(move |_| heard.store(true, std::sync::atomic::Ordering::Relaxed))
        .wait();
    let mut mode: Option<u8> = None;
    let publisher = session
        .declare_publisher(cfg.link.key("estop"))
        .priority(zenoh::qos::Priority::RealTime)
        .express(true)
        .wait()
        .map_err(|e| CliError::failure(format!("zenoh: {e}")))?;

    let action = if a.release { ESTOP_RELEASE } else { ESTOP_STOP };
    let done = |m: u8| (m == SlaveMode::EStop.code()) != a.release;
    let session_id = teleop_link::stamp::Stamper::new_session().session();
    let started = Instant::now();
    let deadline = started + timeout;
    let mut sent = 0u64;
    let confirmed = loop {
        // Repeated until confirmed: a command lost on the way is sent again 20 ms later.
        sent += 1;
        let mut cmd = EstopCommand::stamped(
            Stamp {
                seq: sent,
                sent_ns: monotonic_ns(),
                ..Stamp::default()
            },
            session_id,
        );
        cmd.action = action;
        publisher
            .put(cmd.encode())
            .wait()
            .map_err(|e| CliError::failure(format!("zenoh put: {e}")))?;
        std::thread::sleep(Duration::from_millis(20));
        if let Some(r) = reader.take() {
            mode = Some(r.msg.mode);
        }
        if mode.is_some_and(done) {
            break Some(started.elapsed());
        }
        if Instant::now() >= deadline {
            break None;
        }
    };
    let what = if a.release { "release" } else { "E-stop" };
    // Other sessions publishing as the slave: with access control only the slave's certificate
    // may, so on a secure link this stays 0.
    let others = reader.counts().foreign_session;
    let secure = cfg.link.security.enabled();
    match confirmed {
        Some(after) => {
            if a.json {
                print_json(&json!({"action": what, "confirmed": true,
                    "confirmed_after_s": after.as_secs_f64(), "commands_sent": sent,
                    "pair": cfg.link.pair, "connect": connect, "secure": secure,
                    "other_publishers_messages": others}));
            } else {
                outln!(
                    "teleop estop: {what} confirmed by the slave of pair {:?} after {:.1} ms ({sent} command(s) sent)",
                    cfg.link.pair,
                    after.as_secs_f64() * 1e3
                );
            }
            if others > 0 {
                eprintln!(
                    "teleop estop: warning: {others} message(s) on the slave's key came from another session than the one that confirmed{}",
                    if secure { "" } else { " (an insecure link: anyone on the network may publish there; --secure lets only the slave's certificate)" }
                );
            }
            Ok(())
        }
        None => Err(CliError::failure(format!(
            "no slave of pair {:?} confirmed the {what} within {} s ({sent} commands sent to {}); {}{}",
            cfg.link.pair,
            a.timeout,
            connect.join(", "),
            if heard_master.load(std::sync::atomic::Ordering::Relaxed) {
                "that is the master's endpoint (its stream arrives), and a master does not forward the E-stop: connect to the slave's endpoint or to the router's"
            } else {
                "is the slave (or the router it uses) reachable there, with this pair's certificates?"
            },
            if a.release {
                " (a stop latched after this release started is not lifted by it: release again)"
            } else {
                ""
            }
        ))),
    }
}
