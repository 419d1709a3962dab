//! The secure link through real processes: `teleop certs` makes a pair's CA and certificates,
//! the nodes run QUIC with mutual authentication and access control by role, and third parties
//! try their luck: an observer (read-only certificate), a peer with a certificate from another
//! CA, a peer without a certificate, and a plain TCP peer. The E-stop goes through the same
//! authenticated link.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use serde_json::Value;
use teleop_common::config::LinkParams;
use teleop_common::engage::SlaveMode;
use teleop_common::protocol::{
    EstopCommand, MasterToSlave, Message, SlaveToMaster, Stamp, FLAG_SLAVE_STREAM_LIVE,
};
use teleop_common::recording::{parse_master, parse_slave};
use teleop_link::launch::free_port;
use teleop_link::zenoh_link::{zenoh_config, zenoh_config_as, LinkSpec, Role};
use zenoh::Wait;

use crate::util::{bin, finish_pair, heavy, json, ok, start_pair, teleop, wait_task};

const PAIR: &str = "sec";

/// A session as a third party: `identity`'s certificate from `certs` (None: plain TCP/UDP),
/// connected to `connect`.
fn third_party(certs: Option<&Path>, identity: &str, connect: &[String]) -> zenoh::Session {
    let mut params = LinkParams {
        pair: PAIR.into(),
        ..LinkParams::default()
    };
    if let Some(d) = certs {
        params.security.dir = d.display().to_string();
    }
    let spec = LinkSpec {
        role: Role::Master,
        params,
        listen: vec![],
        connect: connect.to_vec(),
        peer_timeout_s: 0.25,
    };
    let cfg = zenoh_config_as(&spec, identity).unwrap();
    zenoh::open(cfg).wait().unwrap()
}

/// A QUIC peer that trusts the pair's CA but shows no certificate of its own.
fn no_certificate(certs: &Path, connect: &str) -> zenoh::Session {
    let spec = LinkSpec {
        role: Role::Master,
        params: LinkParams {
            pair: PAIR.into(),
            ..LinkParams::default()
        },
        listen: vec![],
        connect: vec![],
        peer_timeout_s: 0.25,
    };
    let mut cfg = zenoh_config(&spec).unwrap();
    let set = |c: &mut zenoh::Config, k: &str, v: String| c.insert_json5(k, &v).unwrap();
    set(&mut cfg, "connect/endpoints", format!("[\"{connect}\"]"));
    set(&mut cfg, "transport/link/protocols", "[\"quic\"]".into());
    set(
        &mut cfg,
        "transport/link/tls/root_ca_certificate",
        format!("\"{}\"", certs.join("ca.pem").display()),
    );
    zenoh::open(cfg).wait().unwrap()
}

/// Counts the messages of the nodes `session` receives on the pair's `leaf` (not the rogue
/// ones it publishes itself: a session hears its own puts).
fn count(session: &zenoh::Session, leaf: &str) -> (Arc<AtomicU64>, zenoh::pubsub::Subscriber<()>) {
    let n = Arc::new(AtomicU64::new(0));
    let n2 = Arc::clone(&n);
    let state = leaf.ends_with("to_slave");
    let key = LinkParams {
        pair: PAIR.into(),
        ..LinkParams::default()
    }
    .key(leaf);
    let sub = session
        .declare_subscriber(key)
        .callback(move |s| {
            let b = s.payload().to_bytes();
            let session = if state {
                MasterToSlave::decode(&b).map(|m| m.session)
            } else {
                SlaveToMaster::decode(&b).map(|m| m.session)
            };
            if session.is_ok_and(|s| s != 0xBAD) {
                n2.fetch_add(1, Ordering::Relaxed);
            }
        })
        .wait()
        .unwrap();
    (n, sub)
}

/// Puts `n` messages that would move the stage (θ = 2.5 rad → 80 µm; and a slave stream that
/// claims a 1 N contact), and `n` E-stops, from `session`.
fn rogue(session: &zenoh::Session, n: u64) {
    let key = |leaf: &str| {
        LinkParams {
            pair: PAIR.into(),
            ..LinkParams::default()
        }
        .key(leaf)
    };
    for k in 0..n {
        let stamp = Stamp {
            seq: 1_000_000 + k,
            ..Stamp::default()
        };
        let mut m = MasterToSlave::stamped(stamp, 0xBAD);
        m.theta_rad = 2.5;
        m.flags = FLAG_SLAVE_STREAM_LIVE;
        let mut s = SlaveToMaster::stamped(stamp, 0xBAD);
        s.f_e_n = 1.0;
        s.mode = SlaveMode::Engaged.code();
        let e = EstopCommand::stamped(stamp, 0xBAD);
        session
            .put(key("master_to_slave"), m.encode())
            .wait()
            .unwrap();
        session
            .put(key("slave_to_master"), s.encode())
            .wait()
            .unwrap();
        session.put(key("estop"), e.encode()).wait().unwrap();
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn the_secure_link_admits_only_the_pair_and_each_role_does_only_its_part() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The pair's folder, and a look-alike one from another CA.
    let certs = d.join("certs");
    let other = d.join("other-ca");
    for f in [&certs, &other] {
        let made = json(&teleop(
            d,
            &[
                "certs",
                "--pair",
                PAIR,
                "--output",
                &f.display().to_string(),
                "--json",
            ],
        ));
        assert_eq!(made["files"].as_array().unwrap().len(), 9, "{made}");
    }
    // A folder is never overwritten by accident.
    crate::util::bad_input(
        &teleop(
            d,
            &[
                "certs",
                "--pair",
                PAIR,
                "--output",
                &certs.display().to_string(),
            ],
        ),
        "exists",
    );
    let c = certs.display().to_string();
    let (slave_ep, master_ep) = (
        format!("quic/127.0.0.1:{}", free_port(true).unwrap()),
        format!("quic/127.0.0.1:{}", free_port(true).unwrap()),
    );
    let (slave, mut master) = start_pair(
        d,
        &[
            "--secure",
            &c,
            "--pair",
            PAIR,
            "--listen",
            &slave_ep,
            "--record",
            "slave.csv",
            "--scenario",
            "free-motion",
            "--delay",
            "0,0",
        ],
        &[
            "--secure",
            &c,
            "--pair",
            PAIR,
            "--connect",
            &slave_ep,
            "--listen",
            &master_ep,
            "--record",
            "master.csv",
            "--duration",
            "16",
            "--scenario",
            "free-motion",
            "--delay",
            "0,0",
        ],
    );
    wait_task(
        &mut master,
        &d.join("master.csv"),
        1.0,
        Duration::from_secs(60),
        &[slave.log()],
    );

    let both = [slave_ep.clone(), master_ep.clone()];
    // The observer: receives both streams, may put nothing.
    let observer = third_party(Some(&certs), "observer", &both);
    let (seen_m2s, _a) = count(&observer, "master_to_slave");
    let (seen_s2m, _b) = count(&observer, "slave_to_master");
    // Another CA's master certificate, no certificate, and plain TCP: nothing gets through.
    let stranger = third_party(Some(&other), "master", &both);
    let (stranger_s2m, _c) = count(&stranger, "slave_to_master");
    let anonymous = no_certificate(&certs, &slave_ep);
    let (anonymous_s2m, _d) = count(&anonymous, "slave_to_master");
    let plain = third_party(None, "master", &[slave_ep.replace("quic/", "tcp/")]);
    let (plain_s2m, _e) = count(&plain, "slave_to_master");
    std::thread::sleep(Duration::from_millis(1500));
    for s in [&observer, &stranger, &anonymous, &plain] {
        rogue(s, 30);
    }
    // The E-stop, with another CA's master certificate: refused, never confirmed.
    let refused = teleop(
        d,
        &[
            "estop",
            "--pair",
            PAIR,
            "--secure",
            &other.display().to_string(),
            "--connect",
            &slave_ep,
            "--timeout",
            "2",
        ],
    );
    assert_eq!(refused.status.code(), Some(1), "{refused:?}");
    // ... and with the pair's own: latched, then released.
    let stop = ok(&teleop(
        d,
        &[
            "estop",
            "--pair",
            PAIR,
            "--secure",
            &c,
            "--connect",
            &slave_ep,
            "--json",
        ],
    ));
    let stop: Value = serde_json::from_str(stop.trim()).unwrap();
    assert_eq!(stop["confirmed"], true, "{stop}");
    std::thread::sleep(Duration::from_millis(500));
    ok(&teleop(
        d,
        &[
            "estop",
            "--release",
            "--pair",
            PAIR,
            "--secure",
            &c,
            "--connect",
            &slave_ep,
        ],
    ));

    let mut slave = slave;
    let (master_summary, slave_summary) = finish_pair(
        &mut master,
        &mut slave,
        [Duration::from_secs(120), Duration::from_secs(15)],
    );
    drop((observer, stranger, anonymous, plain));

    let (m2s, s2m) = (
        seen_m2s.load(Ordering::Relaxed),
        seen_s2m.load(Ordering::Relaxed),
    );
    eprintln!(
        "observer saw {m2s} master and {s2m} slave messages; the stranger {}, the anonymous peer {}, the plain one {}",
        stranger_s2m.load(Ordering::Relaxed),
        anonymous_s2m.load(Ordering::Relaxed),
        plain_s2m.load(Ordering::Relaxed)
    );
    assert!(
        m2s > 1000 && s2m > 1000,
        "the observer receives both streams"
    );
    for (who, n) in [
        ("another CA's certificate", &stranger_s2m),
        ("no certificate", &anonymous_s2m),
        ("plain TCP", &plain_s2m),
    ] {
        assert_eq!(
            n.load(Ordering::Relaxed),
            0,
            "a peer with {who} received data"
        );
    }
    // Access control stopped every rogue put before the nodes' own session filter saw it,
    // and only the pair's E-stop latched, within two control periods of arriving (besides
    // what the host made the latching period late: under the whole suite on two cores that
    // has been 0.1 ms, a period).
    for (who, s) in [("slave", &slave_summary), ("master", &master_summary)] {
        let rx = &s["rx"];
        assert_eq!(rx["foreign_session"], 0, "{who}: {rx}");
        assert_eq!(rx["session_changes"], 1, "{who}: {rx}");
    }
    assert_eq!(slave_summary["estops"], 1, "{slave_summary}");
    let reaction = slave_summary["estop_reaction_max_s"].as_f64().unwrap();
    let late = slave_summary["estop_reaction_late_s"].as_f64().unwrap();
    eprintln!(
        "E-stop: confirmed after {:.1} ms at the tool, latched {:.0} us after arriving at the slave (the period {:.0} us late)",
        stop["confirmed_after_s"].as_f64().unwrap_or(f64::NAN) * 1e3,
        reaction * 1e6,
        late * 1e6
    );
    assert!(
        reaction - late <= 2e-4,
        "E-stop latched {reaction} s after arriving, in a period {late} s late"
    );
    // Only the pair's own E-stop commands reached the slave (a handful, resent every 20 ms
    // until confirmed), none of the 90 rogue ones.
    let estop = &slave_summary["estop_rx"];
    let received = estop["received"].as_u64().unwrap();
    assert!((2..=10).contains(&received), "{estop}");
    assert_eq!(estop["non_finite"], 0, "{estop}");
    let rows = parse_slave(&std::fs::read_to_string(d.join("slave.csv")).unwrap()).unwrap();
    let top = rows.iter().map(|r| r.x_ref_um).fold(f64::MIN, f64::max);
    assert!(top < 62.0, "the reference reached {top} um");
    let m = parse_master(&std::fs::read_to_string(d.join("master.csv")).unwrap()).unwrap();
    assert!(
        m.iter().all(|r| r.f_e_d_n.abs() < 0.05),
        "the master took a rogue force"
    );
    // The E-stop: latched, the voltage ramped down at the safe slew limit and stayed down
    // until the release; then the slave aligned and engaged again.
    let estop_rows: Vec<_> = rows
        .iter()
        .filter(|r| r.mode == SlaveMode::EStop.code())
        .collect();
    assert!(estop_rows.len() > 100, "{} E-stop rows", estop_rows.len());
    let slew = teleop_common::config::Config::default()
        .slave
        .control
        .safe_slew_v_per_s;
    for w in estop_rows.windows(2) {
        let dv = w[1].command_v - w[0].command_v;
        assert!(dv <= 1e-12, "the voltage rose during the E-stop");
        assert!(-dv <= slew * 1e-3 + 1e-9, "the voltage fell {dv} V in 1 ms");
    }
    assert_eq!(
        estop_rows.last().unwrap().command_v,
        0.0,
        "ramped all the way down"
    );
    let last_estop = rows
        .iter()
        .rposition(|r| r.mode == SlaveMode::EStop.code())
        .unwrap();
    assert!(
        rows[last_estop..]
            .iter()
            .any(|r| r.mode == SlaveMode::Engaged.code()),
        "the slave never engaged again after the release"
    );
}

#[test]
fn a_secure_node_refuses_plain_endpoints_and_a_missing_folder() {
    let _g = crate::util::cpu_bound(); // short, but it starts processes
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let certs = d.join("certs").display().to_string();
    ok(&teleop(d, &["certs", "--pair", PAIR, "--output", &certs]));
    for (args, needle) in [
        (
            vec!["--secure", &certs, "--listen", "tcp/127.0.0.1:7999"],
            "quic/HOST:PORT",
        ),
        (vec!["--secure", "/nonexistent/certs"], "teleop certs"),
        (vec!["--listen", "tls/127.0.0.1:7999"], "quic"),
        (vec!["--listen", "quic/127.0.0.1:7999"], "--secure"),
    ] {
        let out = std::process::Command::new(bin("slave-node"))
            .args(&args)
            .current_dir(d)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_ne!(out.status.code(), Some(0), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// `teleop estop` pointed at the master's endpoint (which does not forward the E-stop to the
/// slave) says that this is what it reached, and fails.
#[test]
fn an_estop_sent_to_the_masters_endpoint_says_it_reached_the_master() {
    let _h = heavy();
    let dir = tempfile::tempdir().unwrap();
    let ep = format!("tcp/127.0.0.1:{}", free_port(false).unwrap());
    let master = crate::util::start(
        dir.path(),
        "master",
        &[],
        &bin("master-node"),
        &[
            "--insecure",
            "--listen",
            &ep,
            "--connect",
            "tcp/127.0.0.1:9",
        ],
    );
    master
        .wait_line("MASTER READY ", Duration::from_secs(60))
        .unwrap();
    let out = teleop(
        dir.path(),
        &["estop", "--insecure", "--connect", &ep, "--timeout", "3"],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("that is the master's endpoint")
            && err.contains("the slave's endpoint or to the router's"),
        "{err}"
    );
}
