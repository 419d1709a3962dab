//! Many pairs through one Zenoh router (`teleop router`): three master/slave pairs on
//! loopback at once, every node a Zenoh client of the router (`--router`), each pair kept
//! apart by its key space. Each pair tracks as one pair alone does (the simulator's figures
//! within the tolerances of tests/nodes.rs at zero delay), and no node sees another pair's
//! messages (`rx.foreign_session` stays 0). A Python client of the router sees one pair's two
//! streams (where `eclipse-zenoh` is installed).

use std::time::Duration;

use serde_json::Value;
use teleop_common::metrics::StabilityLimits;
use teleop_common::recording::{parse_master, parse_slave};
use teleop_common::sim::metrics_of;

use crate::util::{assert_none_rejected, bin, free_tcp_port, heavy, json, start, teleop};

fn close(got: f64, want: f64, rel: f64, abs: f64) -> bool {
    (got - want).abs() <= rel * want.abs() + abs
}

#[test]
fn three_pairs_through_one_router_each_track_and_stay_apart() {
    let _h = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let router_ep = format!("tcp/127.0.0.1:{}", free_tcp_port());
    let router = start(
        d,
        "router",
        &[],
        &bin("teleop"),
        &["router", "--listen", &router_ep],
    );
    router
        .wait_line("ROUTER READY ", Duration::from_secs(30))
        .unwrap();
    let task_s = "10";
    let pairs = ["p1", "p2", "p3"];
    let mut slaves = Vec::new();
    for p in pairs {
        let rec = d.join(format!("{p}-slave.csv")).display().to_string();
        let s = start(
            d,
            &format!("{p}-slave"),
            &[],
            &bin("slave-node"),
            &[
                "--router", &router_ep, "--pair", p, "--record", &rec, "--delay", "0,0",
            ],
        );
        slaves.push(s);
    }
    for s in &slaves {
        let ready = s
            .wait_line("SLAVE READY ", Duration::from_secs(90))
            .unwrap();
        // Through a router a node listens on nothing and dials the router only: its READY
        // line lists what it uses, not the configuration's peer endpoints.
        assert_eq!(ready["listen"], serde_json::json!([]), "{ready}");
        assert_eq!(ready["connect"], serde_json::json!([router_ep]), "{ready}");
    }
    let mut masters = Vec::new();
    for p in pairs {
        let rec = d.join(format!("{p}-master.csv")).display().to_string();
        masters.push(start(
            d,
            &format!("{p}-master"),
            &[],
            &bin("master-node"),
            &[
                "--router",
                &router_ep,
                "--pair",
                p,
                "--record",
                &rec,
                "--duration",
                task_s,
                "--delay",
                "0,0",
            ],
        ));
    }
    // While they run: a Python client of the router watches pair p2's streams.
    let watched = if std::process::Command::new("python3")
        .args(["-c", "import zenoh"])
        .output()
        .is_ok_and(|o| o.status.success())
    {
        std::thread::sleep(Duration::from_secs(3));
        let out = crate::observe::client(&[
            "--mode",
            "client",
            "--connect",
            &router_ep,
            "--pair",
            "p2",
            "--duration",
            "4",
        ]);
        Some(crate::observe::client_summary(&out))
    } else {
        crate::prerequisite::skip(
            "zenoh-python",
            "three_pairs_through_one_router (its Python client part)",
            "python3 with the `eclipse-zenoh` package is not installed",
        );
        None
    };
    let mut summaries: Vec<(Value, Value)> = Vec::new();
    for (k, m) in masters.iter_mut().enumerate() {
        let ms = m
            .wait_line("MASTER SUMMARY ", Duration::from_secs(120))
            .unwrap();
        assert_eq!(
            m.wait(Duration::from_secs(10)).and_then(|s| s.code()),
            Some(0)
        );
        let s = &mut slaves[k];
        let ss = {
            s.stop(Duration::from_secs(10));
            s.wait_line("SLAVE SUMMARY ", Duration::from_secs(5))
                .unwrap()
        };
        summaries.push((ms, ss));
    }
    if let Some(s) = watched {
        crate::observe::assert_pair_seen(&s);
    }

    // The simulator on the same task at zero delay: what one pair alone matches.
    let sim = json(&teleop(
        d,
        &["sim", "--json", "--delay", "0,0", "--duration", task_s],
    ));
    let rk = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    let mut sessions = Vec::new();
    for (k, p) in pairs.iter().enumerate() {
        let (ms, ss) = &summaries[k];
        for (side, s) in [("master", ms), ("slave", ss)] {
            let rx = &s["rx"];
            assert!(
                rx["received"].as_u64().unwrap_or(0) > 5000,
                "{p} {side} received too little: {rx}"
            );
            assert_eq!(
                rx["foreign_session"], 0,
                "{p} {side} heard another pair: {rx}"
            );
            assert_eq!(
                rx["session_changes"], 1,
                "{p} {side} followed one session: {rx}"
            );
            assert_none_rejected(
                rx,
                &[
                    "bad_length",
                    "bad_version",
                    "bad_kind",
                    "malformed",
                    "non_finite",
                ],
                &format!("{p} {side}"),
            );
        }
        sessions.push(ss["rx"].clone());
        let slave =
            parse_slave(&std::fs::read_to_string(d.join(format!("{p}-slave.csv"))).unwrap())
                .unwrap();
        let master =
            parse_master(&std::fs::read_to_string(d.join(format!("{p}-master.csv"))).unwrap())
                .unwrap();
        let cfg = teleop_common::config::Config::default();
        let m = serde_json::to_value(metrics_of(
            &slave,
            &master,
            Some(cfg.environment.contact_position_um),
            StabilityLimits::default(),
        ))
        .unwrap();
        assert_eq!(m["stable"], true, "{p}: {}", m["unstable_reason"]);
        for (key, rel, abs) in [
            ("position_rmse_um", 0.03, 0.01),
            ("position_rmse_free_um", 0.15, 0.01),
            ("force_rmse_n", 0.03, 0.01),
            ("chattering_v_per_s", 0.10, 0.0),
        ] {
            // The zero-delay task has free motion and contact: a metric the simulator's JSON
            // lacks (renamed, dropped) would compare nothing.
            assert!(
                sim[key].is_number(),
                "the simulator's JSON has no number for {key}: {}",
                sim[key]
            );
            eprintln!(
                "{p} {key}: routed {} vs sim {} ({:+.2} %)",
                m[key],
                sim[key],
                100.0 * (rk(&m, key) / rk(&sim, key) - 1.0)
            );
            assert!(
                close(rk(&m, key), rk(&sim, key), rel, abs),
                "{p} {key}: routed {} vs sim {}",
                m[key],
                sim[key]
            );
        }
    }
}

/// The secure router: QUIC with the pair's `router` certificate and the pair's access rules;
/// both nodes reach it with their own certificates and the pair engages through it.
#[test]
fn a_pair_through_a_secure_router_engages() {
    let _h = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let certs = d.join("certs").display().to_string();
    crate::util::ok(&teleop(d, &["certs", "--pair", "sp", "--output", &certs]));
    let ep = format!(
        "quic/127.0.0.1:{}",
        teleop_link::launch::free_port(true).unwrap()
    );
    // A plain endpoint with --secure is refused in one line.
    crate::util::bad_input(
        &teleop(
            d,
            &[
                "router",
                "--listen",
                "tcp/127.0.0.1:1",
                "--secure",
                &certs,
                "--pair",
                "sp",
            ],
        ),
        "quic/HOST:PORT",
    );
    let router = start(
        d,
        "router",
        &[],
        &bin("teleop"),
        &[
            "router", "--listen", &ep, "--secure", &certs, "--pair", "sp",
        ],
    );
    router
        .wait_line("ROUTER READY ", Duration::from_secs(30))
        .unwrap();
    let node = |role: &str| -> Vec<String> {
        ["--router", &ep, "--secure", &certs, "--pair", "sp"]
            .iter()
            .map(|s| s.to_string())
            .chain(
                (role == "master")
                    .then(|| ["--duration".to_string(), "6".to_string()])
                    .into_iter()
                    .flatten(),
            )
            .collect()
    };
    let mut slave = start(d, "slave", &[], &bin("slave-node"), &node("slave"));
    slave
        .wait_line("SLAVE READY ", Duration::from_secs(90))
        .unwrap();
    let master = start(d, "master", &[], &bin("master-node"), &node("master"));
    let ms = master
        .wait_line("MASTER SUMMARY ", Duration::from_secs(120))
        .unwrap();
    slave.stop(Duration::from_secs(10));
    let ss = slave
        .wait_line("SLAVE SUMMARY ", Duration::from_secs(5))
        .unwrap();
    assert!(
        ss["engaged_s"].as_f64().unwrap() > 3.0,
        "the slave engaged through the secure router: {ss}"
    );
    for (side, s) in [("master", &ms), ("slave", &ss)] {
        assert!(
            s["rx"]["received"].as_u64().unwrap_or(0) > 3000,
            "{side}: {}",
            s["rx"]
        );
    }
}

/// A `--zenoh-config` file that is not a Zenoh configuration is refused in one line naming
/// the file and what the parser said (where, and what is wrong), without the parser's
/// diagram or Zenoh's source location, by the router and both nodes, before any READY line.
#[test]
fn a_bad_zenoh_config_file_is_refused_in_one_line() {
    let _g = crate::util::cpu_bound(); // short, but it starts processes
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("garbage.json5"), "{ garbage").unwrap();
    std::fs::write(d.join("type.json5"), "{ mode: 5 }").unwrap();
    for (file, needle) in [
        ("garbage.json5", "line 1, column "),
        ("type.json5", "line 1, column 9: invalid type: integer `5`"),
    ] {
        let head = format!("--zenoh-config {file}: not a Zenoh configuration: ");
        for (program, args) in [
            ("teleop", &["router", "--listen", "tcp/127.0.0.1:0"][..]),
            ("master-node", &["--listen", "tcp/127.0.0.1:0"][..]),
            ("slave-node", &["--listen", "tcp/127.0.0.1:0"][..]),
        ] {
            let out = std::process::Command::new(bin(program))
                .args(args)
                .args(["--zenoh-config", file, "--duration", "0.5"])
                .current_dir(d)
                .output()
                .unwrap();
            let err = crate::util::bad_input(&out, &head);
            assert!(err.contains(needle), "{program} {file}: {err}");
            assert!(
                !err.contains(".rs:") && !err.contains("-->") && !err.contains("Message {"),
                "{program} {file}: {err}"
            );
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(!stdout.contains("READY"), "{program} {file}: {stdout}");
        }
    }
}
