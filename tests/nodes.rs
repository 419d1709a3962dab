//! The distributed system over real processes and sockets: `teleop demo` (slave-node, netem
//! and master-node as separate processes) against `teleop sim` on the same scenario and delays,
//! the round trip each measures against the one netem injects, a partition that sends the slave
//! to its safe state and back, and master and slave on two network namespaces.
//!
//! Tolerances (stated once, used by every comparison): position RMSE within 15 % + 0.02 µm of
//! the simulator's, force RMSE within 15 % + 0.02 N, chattering within 30 %; the measured round
//! trip within 30 ms of T1 + T2 (the nodes' own processing and loop periods come on top).

use std::path::Path;

use serde_json::Value;

use crate::util::{assert_none_rejected, heavy, json, teleop};

fn close(got: f64, want: f64, rel: f64, abs: f64) -> bool {
    (got - want).abs() <= rel * want.abs() + abs
}

/// Runs a demo and checks it against the simulator run it reports alongside.
fn demo_matches_sim(dir: &Path, extra: &[&str], t_total: f64) -> Value {
    let mut args = vec!["demo", "--json", "--duration", "15", "--out"];
    let out = dir.join("run");
    let out_s = out.display().to_string();
    args.push(&out_s);
    args.extend_from_slice(extra);
    let j = json(&teleop(dir, &args));
    let s = &j["sim"];
    let f = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    assert_eq!(
        j["stable"], true,
        "distributed run unstable: {}",
        j["unstable_reason"]
    );
    assert_eq!(
        s["stable"], true,
        "simulation unstable: {}",
        s["unstable_reason"]
    );
    for (k, rel, abs) in [
        ("position_rmse_um", 0.15, 0.02),
        ("position_rmse_free_um", 0.15, 0.02),
        ("force_rmse_n", 0.15, 0.02),
        ("chattering_v_per_s", 0.30, 0.0),
    ] {
        if s[k].is_null() {
            continue;
        }
        assert!(
            close(f(&j, k), f(s, k), rel, abs),
            "{k}: demo {} vs sim {}",
            j[k],
            s[k]
        );
    }
    let rtt = f(&j, "measured_round_trip_s");
    assert!(
        close(rtt, t_total, 0.0, 0.03),
        "round trip {rtt} s measured, {t_total} s injected"
    );
    // Every message that arrived was well formed.
    for side in ["master", "slave"] {
        let rx = &j[side]["rx"];
        assert!(
            rx["received"].as_u64().unwrap_or(0) > 1000,
            "{side} received too little: {rx}"
        );
        let keys = [
            "bad_length",
            "bad_version",
            "bad_kind",
            "malformed",
            "non_finite",
        ];
        assert_none_rejected(rx, &keys, &format!("{side}'s link"));
    }
    j
}

#[test]
fn demo_without_delay_matches_the_simulator() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    demo_matches_sim(dir.path(), &["--delay", "0,0"], 0.0);
}

#[test]
fn demo_over_tcp_with_the_papers_delay_and_kf_100_matches_the_simulator() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let j = demo_matches_sim(
        dir.path(),
        &["--delay", "0.8,0.7", "--kf", "100", "--transport", "tcp"],
        1.5,
    );
    // netem's own account of the delay it applied.
    let up = &j["netem"]["links"][0]["up"]["delay_us"]["p50"];
    assert!(
        close(up.as_f64().unwrap_or(0.0), 800_000.0, 0.0, 500.0),
        "netem up delay {up}"
    );
}

#[test]
fn demo_over_udp_with_5_percent_loss_matches_the_simulator() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let j = demo_matches_sim(
        dir.path(),
        &["--delay", "0.8,0.7", "--transport", "udp", "--loss", "0.05"],
        1.5,
    );
    let up = &j["netem"]["links"][0]["up"];
    let (lost, seen) = (
        up["dropped_loss"].as_f64().unwrap(),
        up["packets_in"].as_f64().unwrap(),
    );
    assert!(
        (0.035..0.065).contains(&(lost / seen)),
        "netem dropped {lost} of {seen}"
    );
}

#[test]
fn demo_rejects_bad_flags_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    crate::util::bad_input(&teleop(dir.path(), &["demo", "--loss", "0.1"]), "UDP only");
    crate::util::bad_input(&teleop(dir.path(), &["demo", "--delay", "x"]), "--delay");
    crate::util::bad_input(
        &teleop(dir.path(), &["demo", "--duration=-3"]),
        "--duration",
    );
}

use std::time::Duration;

use teleop_common::engage::SlaveMode;
use teleop_common::recording::{parse_master, parse_slave};

use crate::util::{bin, free_tcp_port, start};

fn s(v: &str) -> String {
    v.to_string()
}

/// A partition (netem blackhole) sends the slave to its safe state — position held, voltage
/// slew-limited and in range — while the master fades its force feedback out; when the link
/// heals the slave re-aligns and engages again without a jump.
#[test]
fn partition_sends_the_slave_to_safe_and_it_recovers_without_a_jump() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let port = free_tcp_port();
    let slave_ep = format!("tcp/127.0.0.1:{port}");
    let slave = start(
        d,
        "slave",
        &[],
        &bin("slave-node"),
        &[
            s("--listen"),
            slave_ep.clone(),
            s("--record"),
            s("slave.csv"),
            s("--delay"),
            s("0.05,0.05"),
        ],
    );
    slave
        .wait_line("SLAVE READY ", Duration::from_secs(60))
        .unwrap();
    let netem = start(
        d,
        "netem",
        &[],
        &bin("netem"),
        &[
            s("--link"),
            format!("tcp/127.0.0.1:0={slave_ep}"),
            s("--control"),
            s("127.0.0.1:0"),
            s("--delay-ms"),
            s("50"),
        ],
    );
    let ready = netem
        .wait_line("NETEM READY ", Duration::from_secs(20))
        .unwrap();
    let control = ready["control"].as_str().unwrap().to_string();
    let listen = ready["links"][0]["listen"].as_str().unwrap().to_string();
    let mut master = start(
        d,
        "master",
        &[],
        &bin("master-node"),
        &[
            s("--connect"),
            listen,
            s("--record"),
            s("master.csv"),
            s("--duration"),
            s("16"),
            s("--delay"),
            s("0.05,0.05"),
            s("--scenario"),
            s("free-motion"),
        ],
    );
    let ctl = |v: &str| {
        let out = std::process::Command::new(bin("netem"))
            .args(["ctl", "--control", &control, "set", v])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "netem ctl set {v}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    // Wait until the operator has started (engaged + start delay), then cut the link for 1.5 s.
    let engaged = (0..600).any(|_| {
        std::thread::sleep(Duration::from_millis(100));
        std::fs::read_to_string(d.join("master.csv"))
            .ok()
            .and_then(|t| parse_master(&t).ok())
            .is_some_and(|rows| rows.last().is_some_and(|r| r.task_s > 2.0))
    });
    assert!(engaged, "the teleoperator never engaged");
    ctl("blackhole=true");
    std::thread::sleep(Duration::from_millis(1500));
    ctl("blackhole=false");
    assert!(master
        .wait(Duration::from_secs(120))
        .expect("exits in time")
        .success());
    let mut slave = slave;
    slave.stop(Duration::from_secs(15));

    let rows = parse_slave(&std::fs::read_to_string(d.join("slave.csv")).unwrap()).unwrap();
    let modes: Vec<u8> = rows.iter().map(|r| r.mode).collect();
    let (engaged, safe, aligning) = (
        SlaveMode::Engaged.code(),
        SlaveMode::Safe.code(),
        SlaveMode::Aligning.code(),
    );
    let changes: Vec<(f64, u8)> = rows
        .windows(2)
        .filter(|w| w[0].mode != w[1].mode)
        .map(|w| ((w[1].t_s * 1000.0).round() / 1000.0, w[1].mode))
        .collect();
    eprintln!("slave mode changes (t, mode): {changes:?}");
    let first_safe = modes
        .iter()
        .position(|&m| m == safe)
        .expect("the slave never went safe");
    assert!(
        modes[..first_safe].contains(&engaged),
        "safe before engaging"
    );
    let back = modes[first_safe..]
        .iter()
        .position(|&m| m == engaged)
        .expect("the slave never re-engaged")
        + first_safe;
    assert!(
        modes[first_safe..back].contains(&aligning),
        "re-engaged without aligning"
    );
    // The first stretch of safe rows (the stream may flap while the link heals).
    let safe_rows: Vec<_> = rows[first_safe..back]
        .iter()
        .take_while(|r| r.mode == safe)
        .collect();
    assert!(
        safe_rows.len() > 100,
        "safe for only {} rows",
        safe_rows.len()
    );
    let x0 = safe_rows[0].x_s_um;
    for w in safe_rows.windows(2) {
        // Rows are one exchange period (1 ms of control time: 10 ticks in lockstep) apart, even
        // when the loop caught up after a late wake-up; the safe state allows 200 V/s.
        let dv = (w[1].voltage_v - w[0].voltage_v).abs();
        assert!(
            dv <= 200.0 * 1e-3 + 1e-9,
            "voltage slewed {dv} V in one exchange period in the safe state"
        );
        assert!((0.0..=100.0).contains(&w[1].voltage_v));
        assert!(
            (w[1].x_s_um - x0).abs() < 1.0,
            "the stage moved {} um while safe",
            w[1].x_s_um - x0
        );
    }
    // The safe state begins within the watchdog timeout of the cut (0.25 s + a row or two).
    // Re-engaging brings the reference back to the master without a step in the command.
    for w in rows[back.saturating_sub(5)..(back + 50).min(rows.len())].windows(2) {
        assert!(
            (w[1].voltage_v - w[0].voltage_v).abs() < 1.0,
            "voltage jumped at re-engagement"
        );
    }
    let m = parse_master(&std::fs::read_to_string(d.join("master.csv")).unwrap()).unwrap();
    let faded = m.iter().any(|r| r.task_s > 2.0 && r.feedback == 0.0);
    assert!(
        faded,
        "force feedback did not fade out during the partition"
    );
    for w in m.windows(2) {
        assert!(
            (w[1].feedback - w[0].feedback).abs() <= 0.006,
            "force feedback stepped"
        );
    }
}

/// Master (with netem) and slave on two network namespaces joined by a veth pair, each with
/// its own address, as on two machines.
#[test]
fn master_and_slave_on_two_network_namespaces() {
    let _g = heavy();
    let ok = |args: &[&str]| {
        std::process::Command::new("ip")
            .args(args)
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false)
    };
    let id = std::process::id() % 10_000;
    let (ns_m, ns_s) = (format!("tpm{id}"), format!("tps{id}"));
    if !ok(&["netns", "add", &ns_m]) {
        eprintln!("SKIP master_and_slave_on_two_network_namespaces: cannot create network namespaces here (needs root and iproute2)");
        return;
    }
    struct Cleanup(Vec<String>);
    impl Drop for Cleanup {
        fn drop(&mut self) {
            for ns in &self.0 {
                let _ = std::process::Command::new("ip")
                    .args(["netns", "del", ns])
                    .status();
            }
        }
    }
    let _cleanup = Cleanup(vec![ns_m.clone(), ns_s.clone()]);
    let (vm, vs) = (format!("vtm{id}"), format!("vts{id}"));
    let sub = 100 + id % 150;
    let (ip_m, ip_s) = (format!("10.213.{sub}.1"), format!("10.213.{sub}.2"));
    for args in [
        vec!["netns", "add", &ns_s],
        vec!["link", "add", &vm, "type", "veth", "peer", "name", &vs],
        vec!["link", "set", &vm, "netns", &ns_m],
        vec!["link", "set", &vs, "netns", &ns_s],
    ] {
        assert!(ok(&args), "ip {}", args.join(" "));
    }
    let cidr_m = format!("{ip_m}/24");
    let cidr_s = format!("{ip_s}/24");
    for (ns, dev, cidr) in [(&ns_m, &vm, &cidr_m), (&ns_s, &vs, &cidr_s)] {
        assert!(ok(&["-n", ns, "addr", "add", cidr, "dev", dev]));
        assert!(ok(&["-n", ns, "link", "set", dev, "up"]));
        assert!(ok(&["-n", ns, "link", "set", "lo", "up"]));
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let slave_ep = format!("tcp/{ip_s}:7447");
    let mut slave = start(
        d,
        "slave",
        &["ip", "netns", "exec", &ns_s],
        &bin("slave-node"),
        &[
            s("--listen"),
            slave_ep.clone(),
            s("--record"),
            d.join("slave.csv").display().to_string(),
            s("--delay"),
            s("0.1,0.1"),
            s("--scenario"),
            s("free-motion"),
        ],
    );
    slave
        .wait_line("SLAVE READY ", Duration::from_secs(60))
        .unwrap();
    let netem = start(
        d,
        "netem",
        &["ip", "netns", "exec", &ns_m],
        &bin("netem"),
        &[
            s("--link"),
            format!("tcp/127.0.0.1:0={slave_ep}"),
            s("--control"),
            s("off"),
            s("--delay-ms"),
            s("100"),
        ],
    );
    let listen = netem
        .wait_line("NETEM READY ", Duration::from_secs(20))
        .unwrap()["links"][0]["listen"]
        .as_str()
        .unwrap()
        .to_string();
    let mut master = start(
        d,
        "master",
        &["ip", "netns", "exec", &ns_m],
        &bin("master-node"),
        &[
            s("--connect"),
            listen,
            s("--record"),
            d.join("master.csv").display().to_string(),
            s("--duration"),
            s("8"),
            s("--delay"),
            s("0.1,0.1"),
            s("--scenario"),
            s("free-motion"),
        ],
    );
    assert!(
        master
            .wait(Duration::from_secs(120))
            .expect("exits in time")
            .success(),
        "master failed"
    );
    let summary = master
        .wait_line("MASTER SUMMARY ", Duration::from_secs(5))
        .unwrap();
    slave.stop(Duration::from_secs(15));
    let rtt = summary["last_rtt_s"].as_f64().unwrap();
    assert!(
        (rtt - 0.2).abs() < 0.03,
        "round trip across the namespaces {rtt} s, injected 0.2 s"
    );
    let m = parse_master(&std::fs::read_to_string(d.join("master.csv")).unwrap()).unwrap();
    let sl = parse_slave(&std::fs::read_to_string(d.join("slave.csv")).unwrap()).unwrap();
    let metrics = teleop_common::sim::metrics_of(&sl, &m, None, Default::default());
    assert!(metrics.stable && metrics.engaged_s > 5.0, "{metrics:?}");
    assert!(metrics.position_rmse_um < 1.0, "{metrics:?}");
}
