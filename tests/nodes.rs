//! The distributed system over real processes and sockets: `teleop demo` (slave-node, netem
//! and master-node as separate processes) against `teleop sim` on the same scenario and delays,
//! the round trip each measures against the one netem injects, a partition that sends the slave
//! to its safe state and back, and master and slave on two network namespaces.
//!
//! Tolerances (stated once, used by every comparison): position RMSE within 3 % + 0.01 µm of
//! the simulator's (15 % + 0.01 µm in free motion alone), force RMSE within 3 % + 0.01 N,
//! chattering within 10 %; the measured round trip within 30 ms of T1 + T2 (the nodes' own
//! processing and loop periods come on top). Measured in the three demos below (2026-12-15):
//! position within 0.2 %, free motion within 2.3 %, force within 0.01 %, chattering within
//! 0.8 % (the 60 s demo: free motion +2 %).

use std::path::Path;

use serde_json::Value;

use crate::util::{assert_none_rejected, heavy, json, teleop};

fn close(got: f64, want: f64, rel: f64, abs: f64) -> bool {
    (got - want).abs() <= rel * want.abs() + abs
}

/// Runs a demo and checks it against the simulator run it reports alongside.
fn demo_matches_sim(dir: &Path, extra: &[&str], t_total: f64) -> Value {
    let mut args = vec!["demo", "--json", "--duration", "15", "--output"];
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
        ("position_rmse_um", 0.03, 0.01),
        ("position_rmse_free_um", 0.15, 0.01),
        ("force_rmse_n", 0.03, 0.01),
        ("chattering_v_per_s", 0.10, 0.0),
        // The master's model error, held in contact: the law's static term, the same in both.
        ("force_rendering_error_held_n", 0.05, 0.01),
    ] {
        // Every demo here has free motion, contact and a held handle: a metric the
        // simulator's JSON lacks (renamed, dropped) would compare nothing.
        assert!(
            s[k].is_number(),
            "the simulator's JSON has no number for {k}: {}",
            s[k]
        );
        eprintln!(
            "{k}: demo {} vs sim {} ({:+.2} %)",
            j[k],
            s[k],
            100.0 * (f(&j, k) / f(s, k) - 1.0)
        );
        assert!(
            close(f(&j, k), f(s, k), rel, abs),
            "{k}: demo {} vs sim {}",
            j[k],
            s[k]
        );
    }
    // No honest master's reference is past the slave's plausibility bounds.
    assert_eq!(
        j["slave"]["implausible_reference_periods"], 0,
        "{}",
        j["slave"]
    );
    // Every process stopped through its normal path, and the recordings are whole.
    for (who, code) in j["exit_codes"].as_object().expect("exit codes") {
        assert_eq!(code, 0, "{who} exited with {code}");
    }
    for (side, file) in [("master", "master.csv"), ("slave", "slave.csv")] {
        let text = std::fs::read_to_string(out.join(file)).unwrap();
        assert_recording_complete(&j[side], text.lines().count() - 1);
    }
    let rtt = f(&j, "measured_round_trip_s");
    assert!(
        close(rtt, t_total, 0.0, 0.03),
        "round trip {rtt} s measured, {t_total} s injected"
    );
    // The control loops do not allocate: only a tick that logs an event may (`alloc_count`).
    for side in ["master", "slave"] {
        let a = &j[side]["allocations"];
        let ticks = a["ticks"]
            .as_u64()
            .expect("the node counts its loop's allocations");
        let all = j[side]["loop_timing"]["ticks"].as_u64().unwrap_or(0);
        eprintln!("{side}: {ticks} of {all} control ticks allocated");
        assert!(
            ticks <= 10,
            "{side}: {ticks} of {all} control ticks allocated ({a})"
        );
    }
    // Nor do they touch fresh memory once running: the recorder's ring is written through
    // before the first tick (without that, a 20 s demo's loops took 834 and 948 faults).
    for side in ["master", "slave"] {
        let faults = j[side]["page_faults"]["minor"]
            .as_u64()
            .expect("the node counts its loop's page faults");
        let ticks = j[side]["loop_timing"]["ticks"].as_u64().unwrap_or(0);
        eprintln!("{side}: {faults} page faults in {ticks} control ticks");
        assert!(
            faults <= ticks / 1000 + 50,
            "{side}: {faults} page faults in {ticks} control ticks"
        );
    }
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
    let j = demo_matches_sim(
        dir.path(),
        &["--delay", "0,0", "--view", "--ws", "127.0.0.1:0"],
        0.0,
    );
    // The default demo runs the secure link: QUIC with its own certificates.
    assert_eq!(j["transport"], "quic", "{}", j["transport"]);
    let certs = std::path::PathBuf::from(j["secure"].as_str().expect("a certificate folder"));
    assert!(certs.join("slave-key.pem").is_file());
    // --view: `teleop view` joined the secure pair with the observer certificate and heard
    // both streams whole (tests/view.rs checks what it serves).
    let v = &j["view"];
    for k in ["master_messages", "slave_messages"] {
        assert!(
            v[k].as_u64().unwrap_or(0) > 10_000,
            "view heard too little: {v}"
        );
    }
    assert_eq!(v["rejected"], 0, "{v}");
    assert_eq!(v["foreign_session"], 0, "{v}");
    assert_eq!(j["exit_codes"]["view"], 0, "{}", j["exit_codes"]);
}

#[test]
fn demo_over_tcp_with_the_papers_delay_and_kf_100_matches_the_simulator() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let j = demo_matches_sim(
        dir.path(),
        &[
            "--delay",
            "0.8,0.7",
            "--kf",
            "100",
            "--insecure",
            "--transport",
            "tcp",
        ],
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
    // With the nodes' memory locked (`link.lock_memory`), as a deployment would run them.
    std::fs::write(
        dir.path().join("locked.toml"),
        "[link]\nlock_memory = true\n",
    )
    .unwrap();
    let j = demo_matches_sim(
        dir.path(),
        &[
            "--config",
            "locked.toml",
            "--delay",
            "0.8,0.7",
            "--insecure",
            "--transport",
            "udp",
            "--loss",
            "0.05",
        ],
        1.5,
    );
    // Granted to root (CI); otherwise refused, said in the log, and the run goes on unlocked.
    let root = std::fs::read_to_string("/proc/self/status")
        .unwrap_or_default()
        .lines()
        .any(|l| l.starts_with("Uid:") && l.split_whitespace().nth(1) == Some("0"));
    for side in ["master", "slave"] {
        assert_eq!(
            j[side]["thread"]["memory_locked"], root,
            "{side}: {}",
            j[side]["thread"]
        );
    }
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

/// `teleop demo --delay-step`: netem's delays step from 0.1 s to 3 s of round trip mid-run; the
/// master measures both, `adaptive` raises b̄m to what the simulator's same step gives, and
/// the run stays stable.
#[test]
fn demo_steps_netems_delays_mid_run_and_adaptive_follows() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = d.join("run");
    let o = teleop(
        d,
        &[
            "demo",
            "--json",
            // The step's 1.5 s gap sends the slave to safe; it aligns and engages again a few
            // seconds later, and the run must last well past that for b̄m to show with force
            // feedback on, however loaded the host.
            "--duration",
            "25",
            "--output",
            out.to_str().unwrap(),
            "--insecure",
            "--transport",
            "udp",
            "--scenario",
            "stiff-contact",
            "--stabilizer",
            "adaptive",
            "--delay",
            "0.05,0.05",
            "--delay-step",
            "10,1.6,1.4",
        ],
    );
    let stderr = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(
        stderr.contains("delays stepped to T1 = 1.6 s, T2 = 1.4 s"),
        "{stderr}"
    );
    let j = json(&o);
    // The step's 1.5 s gap may send the slave safe (it aligns again): the step's own fault.
    assert!(
        crate::util::stable_but_for_its_own_safe_entry(&j),
        "{}",
        j["unstable_reason"]
    );
    let rows = parse_master(&std::fs::read_to_string(out.join("master.csv")).unwrap()).unwrap();
    let rtt: Vec<f64> = rows
        .iter()
        .map(|r| r.rtt_s)
        .filter(|v| v.is_finite())
        .collect();
    let (first, last) = (rtt[0], rtt[rtt.len() - 1]);
    assert!(
        (first - 0.1).abs() < 0.03 && (last - 3.0).abs() < 0.05,
        "round trip {first} s at first, {last} s at the end"
    );
    let f = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    let (demo_bm, sim_bm) = (
        f(&j, "bm_max_n_m_s_per_rad"),
        f(&j["sim"], "bm_max_n_m_s_per_rad"),
    );
    assert!(
        sim_bm > 2.0 && close(demo_bm, sim_bm, 0.05, 0.0),
        "b̄m after the step: demo {demo_bm}, sim {sim_bm}"
    );
    crate::util::bad_input(&teleop(d, &["demo", "--delay-step", "5"]), "--delay-step");
}

#[test]
fn demo_rejects_bad_flags_with_one_line() {
    let _g = crate::util::cpu_bound(); // short, but it starts processes
    let dir = tempfile::tempdir().unwrap();
    crate::util::bad_input(
        &teleop(dir.path(), &["demo", "--insecure", "--loss", "0.1"]),
        "datagram links only",
    );
    crate::util::bad_input(
        &teleop(dir.path(), &["demo", "--transport", "tcp"]),
        "--insecure",
    );
    crate::util::bad_input(
        &teleop(dir.path(), &["demo", "--insecure", "--transport", "quic"]),
        "secure",
    );
    crate::util::bad_input(&teleop(dir.path(), &["demo", "--delay", "x"]), "--delay");
    crate::util::bad_input(
        &teleop(dir.path(), &["demo", "--duration=-3"]),
        "--duration",
    );
    // netem's settings and the viewer's address are checked before any process starts (no
    // timeout waiting for a READY line, no run folder with logs).
    for (args, needle) in [
        (
            &["--netem-set", "nosuch=1"][..],
            "--netem-set nosuch=1: unknown key",
        ),
        (&["--netem-set", "loss=2"][..], "up.loss: probability"),
        (&["--netem-set", "jitter_dist=weird"][..], "jitter_dist"),
        (&["--netem-set", "duplicate=0.1"][..], "UDP datagrams only"),
        (&["--view", "--ws", "foo"][..], "--ws foo: HOST:PORT"),
        (&["--ws", "foo:99999"][..], "--ws foo:99999"),
    ] {
        let run = dir.path().join("run");
        let run_s = run.display().to_string();
        let mut all = vec!["demo", "--insecure", "--duration", "1", "--output", &run_s];
        all.extend(args);
        let started = std::time::Instant::now();
        let out = teleop(dir.path(), &all);
        crate::util::bad_input(&out, needle);
        assert!(
            started.elapsed() < std::time::Duration::from_secs(10),
            "{args:?}: took {:?}",
            started.elapsed()
        );
        assert!(
            !run.join("slave.log").exists(),
            "{args:?}: slave-node started"
        );
        assert!(
            String::from_utf8_lossy(&out.stdout).trim().is_empty(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stdout)
        );
    }
}

/// A node whose recording cannot be created refuses to start: exit 2, one line naming the
/// file, and no READY line before it (a supervisor waiting for READY is never misled).
#[test]
fn a_node_with_a_bad_record_path_refuses_before_ready() {
    let _g = crate::util::cpu_bound(); // short, but it starts processes
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::create_dir(d.join("folder")).unwrap();
    std::fs::write(d.join("file"), "").unwrap();
    for node in ["master-node", "slave-node"] {
        for (record, needle) in [
            (
                "/nonexistent/r.csv",
                "--record /nonexistent/r.csv: folder /nonexistent",
            ),
            ("folder", "--record folder: is a folder"),
            ("file/r.mcap", "--record file/r.mcap: file is not a folder"),
        ] {
            let out = std::process::Command::new(bin(node))
                .args([
                    "--record",
                    "ok.csv",
                    "--record",
                    record,
                    "--duration",
                    "0.5",
                    "--listen",
                    "tcp/127.0.0.1:0",
                ])
                .current_dir(d)
                .output()
                .unwrap();
            crate::util::bad_input(&out, needle);
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(!stdout.contains("READY"), "{node} {record}: {stdout}");
            assert!(
                !d.join("ok.csv").exists(),
                "{node} {record}: recorded anyway"
            );
        }
        // A duration the steady clock cannot add (it once wrapped and stopped at once).
        let out = std::process::Command::new(bin(node))
            .args(["--duration", "2e10", "--listen", "tcp/127.0.0.1:0"])
            .current_dir(d)
            .output()
            .unwrap();
        crate::util::bad_input(&out, "--duration 20000000000: must be a positive number");
    }
}

/// A master with no slave says so while it waits, and that its --duration has not begun (it
/// counts the operator's task, which starts at engagement): it once said only that no round
/// trip was measured, and a `--duration 1` run seemed to hang.
#[test]
fn a_master_without_a_slave_says_what_it_waits_for() {
    let _g = crate::util::cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let port = free_tcp_port().to_string();
    let connect = format!("tcp/127.0.0.1:{port}");
    let mut master = start(
        d,
        "master",
        &[],
        &bin("master-node"),
        &["--connect", &connect, "--duration", "1"],
    );
    let log = master.log().to_path_buf();
    let said = (0..100).any(|_| {
        std::thread::sleep(Duration::from_millis(100));
        std::fs::read_to_string(&log).is_ok_and(|t| {
            t.contains("master: no slave node on the link yet")
                && t.contains("--duration 1 s counts from there")
        })
    });
    assert!(said, "{}", crate::util::log_tail(&log, 10));
    assert!(master.try_wait().is_none(), "the master gave up on its own");
    master.stop(Duration::from_secs(10));
}

use std::time::Duration;

use teleop_common::engage::SlaveMode;
use teleop_common::recording::{parse_master, parse_slave};

use crate::util::{bin, finish_pair, free_tcp_port, start, start_pair, wait_task, Process};

fn s(v: &str) -> String {
    v.to_string()
}

/// A slave listening on `slave_ep` and a master connecting to it, both in free motion with no
/// delay, the slave recording `slave.csv`; `master_extra` adds the master's own flags.
fn free_motion_pair(d: &Path, slave_ep: &str, master_extra: &[&str]) -> (Process, Process) {
    let same = ["--scenario", "free-motion", "--delay", "0,0"];
    let mut slave = vec!["--listen", slave_ep, "--record", "slave.csv"];
    slave.extend(same);
    let mut master = vec!["--connect", slave_ep];
    master.extend_from_slice(master_extra);
    master.extend(same);
    start_pair(d, &slave, &master)
}

/// A third Zenoh session on `endpoints`, as anyone on the network could open, and the pair's
/// default key parameters.
fn third_party(endpoints: &[&str]) -> (zenoh::Session, teleop_common::config::LinkParams) {
    use teleop_link::zenoh_link::{zenoh_config, LinkSpec, Role};
    use zenoh::Wait;
    let spec = LinkSpec {
        role: Role::Master,
        params: teleop_common::config::LinkParams::default(),
        listen: vec![],
        connect: endpoints.iter().map(|e| e.to_string()).collect(),
        peer_timeout_s: 0.25,
    };
    let session = zenoh::open(zenoh_config(&spec).unwrap()).wait().unwrap();
    (session, spec.params)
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
    // Wait until the operator has started (engaged + start delay), then cut the link for 1.5 s,
    // noting the host's monotonic clock around each change (the nodes' recordings count from
    // their own `clock_origin_ns` on the same clock).
    wait_task(
        &mut master,
        &d.join("master.csv"),
        2.0,
        Duration::from_secs(60),
        &[slave.log(), netem.log()],
    );
    let mono_s = || teleop_link::rt::monotonic_ns() as f64 * 1e-9;
    let cut = (mono_s(), {
        ctl("blackhole=true");
        mono_s()
    });
    std::thread::sleep(Duration::from_millis(1500));
    let heal = (mono_s(), {
        ctl("blackhole=false");
        mono_s()
    });
    let mut slave = slave;
    let (master_summary, slave_summary) = finish_pair(
        &mut master,
        &mut slave,
        [Duration::from_secs(120), Duration::from_secs(15)],
    );

    let rows = parse_slave(&std::fs::read_to_string(d.join("slave.csv")).unwrap()).unwrap();
    let m = parse_master(&std::fs::read_to_string(d.join("master.csv")).unwrap()).unwrap();
    assert_recording_complete(&slave_summary, rows.len());
    assert_recording_complete(&master_summary, m.len());
    let origin = |summary: &Value| summary["clock_origin_ns"].as_f64().unwrap() * 1e-9;
    let (slave_t0, master_t0) = (origin(&slave_summary), origin(&master_summary));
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

    // The watchdog: safe once no master message has arrived for stale_timeout_s, within two
    // control periods of it. Rows are recorded every exchange period (10 slave periods), so
    // the first safe row is at most that late; netem stops delivering within its 2 ms poll
    // of the cut.
    let cfg = teleop_common::config::Config::default();
    let (stale_s, period_s) = (cfg.engage.stale_timeout_s, 1.0 / cfg.slave.control.rate_hz);
    let row_s = 1.0 / cfg.link.exchange_rate_hz;
    let safe_at = slave_t0 + rows[first_safe].t_s;
    let age = rows[first_safe].peer_age_s;
    // Judged in the loop's own time: the row before was not yet two periods past the timeout.
    // On the wall clock, the first safe row may come as late as the loop woke for it (a loaded
    // 2-core host preempts it: 0.2528 s was seen in CI against 0.2512 s).
    let before = rows[first_safe - 1].peer_age_s;
    let late = (rows[first_safe].t_s - rows[first_safe - 1].t_s - row_s).max(0.0);
    assert!(
        age >= stale_s && before <= stale_s + 2.0 * period_s,
        "safe with the master stream {age} s old, the row before at {before} s (timeout {stale_s} s)"
    );
    assert!(
        age <= stale_s + 2.0 * period_s + row_s + late,
        "safe with the master stream {age} s old (timeout {stale_s} s, the loop woke {late} s late)"
    );
    assert!(
        safe_at >= cut.0 + stale_s - 0.002
            && safe_at <= cut.1 + 0.002 + stale_s + 2.0 * period_s + row_s + late,
        "safe {:.4} s after the cut (ctl took {:.4} s, the loop woke {late:.4} s late), timeout {stale_s} s",
        safe_at - cut.0,
        cut.1 - cut.0
    );
    // The first stretch of safe rows (the stream may flap while the link heals) lasts from
    // there until the streams have been live again for settle_s after the heal (plus the
    // 50 ms each way the held bytes still travel).
    let safe_rows: Vec<_> = rows[first_safe..back]
        .iter()
        .take_while(|r| r.mode == safe)
        .collect();
    let safe_end = slave_t0 + safe_rows.last().unwrap().t_s;
    let settle = cfg.engage.settle_s;
    assert!(
        safe_end >= heal.0 + settle && safe_end <= heal.1 + settle + 0.3,
        "safe until {:.3} s after the heal (settle {settle} s)",
        safe_end - heal.0
    );
    eprintln!(
        "safe {:.4} s after the cut (master stream {age:.4} s old), until {:.3} s after the heal",
        safe_at - cut.0,
        safe_end - heal.0
    );
    let x0 = safe_rows[0].x_s_um;
    for w in safe_rows.windows(2) {
        // Rows are one exchange period (1 ms of control time: 10 ticks in lockstep) apart, even
        // when the loop caught up after a late wake-up; the safe state allows 200 V/s, checked
        // on the controller's own command (the applied voltage is clamped by the driver).
        let dv = (w[1].command_v - w[0].command_v).abs();
        assert!(
            dv <= cfg.slave.control.safe_slew_v_per_s * row_s + 1e-9,
            "the command slewed {dv} V in one exchange period in the safe state"
        );
        assert!((0.0..=100.0).contains(&w[1].command_v));
        assert_eq!(
            w[1].voltage_v, w[1].command_v,
            "the sim driver applies the command"
        );
        assert!(
            (w[1].x_s_um - x0).abs() < 1.0,
            "the stage moved {} um while safe",
            w[1].x_s_um - x0
        );
    }
    // Re-engaging brings the reference back to the master without a step in the command.
    for w in rows[back.saturating_sub(5)..(back + 50).min(rows.len())].windows(2) {
        assert!(
            (w[1].voltage_v - w[0].voltage_v).abs() < 1.0,
            "voltage jumped at re-engagement"
        );
    }
    // The master: force feedback fades out during the partition, never steps, and is fully
    // back after the heal.
    let during = |r: &&teleop_common::recording::MasterRecord| {
        let t = master_t0 + r.t_s;
        t > cut.1 + stale_s + 0.25 && t < heal.0
    };
    assert!(
        m.iter().filter(during).all(|r| r.feedback == 0.0),
        "force feedback did not fade out during the partition"
    );
    assert!(
        m.iter()
            .any(|r| master_t0 + r.t_s > heal.1 && r.feedback == 1.0),
        "force feedback did not come back after the partition"
    );
    for w in m.windows(2) {
        assert!(
            (w[1].feedback - w[0].feedback).abs() <= 0.006,
            "force feedback stepped"
        );
    }
}

/// A node's summary accounts for every row of its recording, and none was dropped.
fn assert_recording_complete(summary: &Value, csv_rows: usize) {
    let r = &summary["recording"];
    assert_eq!(r["rows"].as_u64(), Some(csv_rows as u64), "{r}");
    assert_eq!(r["dropped_rows"].as_u64(), Some(0), "{r}");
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
        crate::prerequisite::skip(
            "netns",
            "master_and_slave_on_two_network_namespaces",
            "cannot create network namespaces here (needs root and iproute2)",
        );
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
    let (summary, slave_summary) = finish_pair(
        &mut master,
        &mut slave,
        [Duration::from_secs(120), Duration::from_secs(15)],
    );
    let rtt = summary["last_rtt_s"].as_f64().unwrap();
    assert!(
        (rtt - 0.2).abs() < 0.03,
        "round trip across the namespaces {rtt} s, injected 0.2 s"
    );
    let m = parse_master(&std::fs::read_to_string(d.join("master.csv")).unwrap()).unwrap();
    let sl = parse_slave(&std::fs::read_to_string(d.join("slave.csv")).unwrap()).unwrap();
    assert_recording_complete(&summary, m.len());
    assert_recording_complete(&slave_summary, sl.len());
    let metrics = teleop_common::sim::metrics_of(&sl, &m, None, Default::default());
    assert!(metrics.stable && metrics.engaged_s > 5.0, "{metrics:?}");
    assert!(metrics.position_rmse_um < 1.0, "{metrics:?}");
}

/// Malformed and wrong-version messages (half of them as a protocol-2 peer sends them)
/// published on both nodes' keys mid-run by a third Zenoh session, and well-formed ones from another session that would drive the stage to 80 µm
/// (θ = 2.5 rad, sequence numbers far ahead): every one is counted by the node it reaches as
/// rejected or foreign, and nothing else moves (the slave stays engaged, no safe entry, no
/// jump in the reference or the stage).
#[test]
fn malformed_messages_through_zenoh_are_counted_and_change_nothing() {
    use teleop_common::protocol::{MasterToSlave, Message, SlaveToMaster, Stamp};
    use zenoh::Wait;

    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (slave_ep, master_ep) = (
        format!("tcp/127.0.0.1:{}", free_tcp_port()),
        format!("tcp/127.0.0.1:{}", free_tcp_port()),
    );
    let (slave, mut master) = free_motion_pair(
        d,
        &slave_ep,
        &[
            "--listen",
            &master_ep,
            "--record",
            "master.csv",
            "--duration",
            "8",
        ],
    );
    wait_task(
        &mut master,
        &d.join("master.csv"),
        1.0,
        Duration::from_secs(60),
        &[slave.log()],
    );

    // A third party on both nodes' endpoints, publishing bad bytes on their keys.
    let (session, params) = third_party(&[&slave_ep, &master_ep]);
    let keys = [params.key("master_to_slave"), params.key("slave_to_master")];
    let good = [
        MasterToSlave::new(Stamp::default()).encode(),
        SlaveToMaster::new(Stamp::default()).encode(),
    ];
    const EACH: u64 = 40;
    for k in 0..EACH {
        for (key, good) in keys.iter().zip(&good) {
            let short = good[..good.len() - 1 - (k as usize % 5)].to_vec();
            // Half of them as a version-2 peer sends them (its sizes, 76 and 68 bytes), the
            // others from a future version: never this build's PROTOCOL_VERSION.
            let version = if k % 2 == 0 {
                let v2_len = if key.ends_with("master_to_slave") {
                    76
                } else {
                    68
                };
                let mut v = good[..v2_len].to_vec();
                v[..2].copy_from_slice(&2u16.to_le_bytes());
                v
            } else {
                let mut v = good.clone();
                v[0] = teleop_common::protocol::PROTOCOL_VERSION as u8 + 1 + k as u8 % 7;
                v
            };
            let mut kind = good.clone();
            kind[2] = 7;
            // A NaN, or (every other one) a negative cumulative energy: out of its range.
            let mut nan = good.clone();
            let (at, bad) = match (k % 2, key.ends_with("master_to_slave")) {
                (0, _) => (35, f64::NAN),
                (_, true) => (84, -1.0),
                (_, false) => (68, -1.0),
            };
            nan[at..at + 8].copy_from_slice(&bad.to_le_bytes());
            let stamp = Stamp {
                seq: 1_000_000 + k,
                ..Stamp::default()
            };
            let rogue = if key.ends_with("master_to_slave") {
                let mut m = MasterToSlave::stamped(stamp, 0xBAD);
                m.theta_rad = 2.5;
                m.flags = teleop_common::protocol::FLAG_SLAVE_STREAM_LIVE;
                m.encode()
            } else {
                let mut m = SlaveToMaster::stamped(stamp, 0xBAD);
                m.f_e_n = 1.0;
                m.mode = SlaveMode::Engaged.code();
                m.encode()
            };
            for payload in [short, version, kind, nan, rogue] {
                session.put(key, payload).wait().unwrap();
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let injected_until = std::time::Instant::now();
    let mut slave = slave;
    let (master_summary, slave_summary) = finish_pair(
        &mut master,
        &mut slave,
        [Duration::from_secs(120), Duration::from_secs(15)],
    );
    drop(session);
    assert!(
        injected_until.elapsed() > Duration::from_millis(500),
        "injected mid-run"
    );

    for (who, summary) in [("slave", &slave_summary), ("master", &master_summary)] {
        let rx = &summary["rx"];
        for k in [
            "bad_length",
            "bad_version",
            "bad_kind",
            "non_finite",
            "foreign_session",
        ] {
            assert_eq!(rx[k].as_u64(), Some(EACH), "{who} {k}: {rx}");
        }
        assert_eq!(rx["malformed"], 0, "{who}: {rx}");
        assert_eq!(rx["session_changes"], 1, "{who} followed one peer: {rx}");
    }
    assert_eq!(slave_summary["safe_entries"], 0, "{slave_summary}");
    let rows = parse_slave(&std::fs::read_to_string(d.join("slave.csv")).unwrap()).unwrap();
    let first = rows
        .iter()
        .position(|r| r.mode == SlaveMode::Engaged.code())
        .expect("engaged");
    // Engaged until the node's stop (its voltage ramp-down, if it was still engaged then).
    let stop = rows
        .iter()
        .position(|r| r.mode == SlaveMode::Stopping.code())
        .unwrap_or(rows.len());
    assert!(
        rows[first..stop]
            .iter()
            .all(|r| r.mode == SlaveMode::Engaged.code()),
        "the slave left the engaged mode"
    );
    assert!(rows[stop..]
        .iter()
        .all(|r| r.mode == SlaveMode::Stopping.code()));
    let m = parse_master(&std::fs::read_to_string(d.join("master.csv")).unwrap()).unwrap();
    let metrics = teleop_common::sim::metrics_of(&rows, &m, None, Default::default());
    assert!(metrics.stable, "{metrics:?}");
    // Tracking as in a run without rogue messages (RMSE 0.013–0.025 µm measured; the maximum
    // reached 1.9 µm once on a loaded CI host, when a loop stall stepped the reference).
    assert!(metrics.position_rmse_um < 0.1, "{metrics:?}");
    assert!(metrics.position_max_error_um < 5.0, "{metrics:?}");
    // The reference never went near the rogue's 80 µm, and the master never rendered its 1 N.
    let top = rows.iter().map(|r| r.x_ref_um).fold(f64::MIN, f64::max);
    assert!(top < 62.0, "the reference reached {top} um");
    assert!(
        m.iter().all(|r| r.f_e_d_n.abs() < 0.05),
        "the master took a rogue force"
    );
}

/// E-stop commands from three senders on the slave's key: a release sender heard before a
/// stop does not lift it, however long it repeats; a release started after the stop does.
#[test]
fn a_release_heard_before_a_stop_does_not_lift_it() {
    use teleop_common::protocol::{EstopCommand, Message, Stamp, ESTOP_RELEASE, ESTOP_STOP};
    use zenoh::Wait;

    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let slave_ep = format!("tcp/127.0.0.1:{}", free_tcp_port());
    let (slave, mut master) = free_motion_pair(d, &slave_ep, &["--duration", "6"]);
    let mode = || {
        std::fs::read_to_string(d.join("slave.csv"))
            .ok()
            .and_then(|t| parse_slave(&t).ok())
            .and_then(|rows| rows.last().map(|r| r.mode))
    };
    let is = |m: SlaveMode| {
        (0..300).any(|_| {
            std::thread::sleep(Duration::from_millis(20));
            mode() == Some(m.code())
        })
    };
    assert!(is(SlaveMode::Engaged), "the slave never engaged");
    let (session, params) = third_party(&[&slave_ep]);
    let key = params.key("estop");
    let send = |action: u8, sender: u64, n: u64| {
        for seq in 0..n {
            let mut e = EstopCommand::stamped(
                Stamp {
                    seq,
                    ..Stamp::default()
                },
                sender,
            );
            e.action = action;
            session.put(&key, e.encode()).wait().unwrap();
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    // Sender 11 releases (nothing latched), then 22 stops: 11's repeats stay without effect.
    send(ESTOP_RELEASE, 11, 3);
    send(ESTOP_STOP, 22, 3);
    assert!(is(SlaveMode::EStop), "the stop did not latch");
    let stale_from_ns = teleop_link::rt::monotonic_ns();
    send(ESTOP_RELEASE, 11, 25);
    // A release sender first heard now lifts it.
    let fresh_at_ns = teleop_link::rt::monotonic_ns();
    send(ESTOP_RELEASE, 33, 3);
    let lifted = (0..300).any(|_| {
        std::thread::sleep(Duration::from_millis(20));
        mode().is_some_and(|m| m != SlaveMode::EStop.code())
    });
    assert!(lifted, "the new release did not lift the stop");
    drop(session);
    let mut slave = slave;
    let (_, summary) = finish_pair(
        &mut master,
        &mut slave,
        [Duration::from_secs(60), Duration::from_secs(15)],
    );
    assert_eq!(summary["estops"], 1, "{summary}");
    // On the slave's own clock (the same monotonic clock, from `clock_origin_ns`): latched
    // through all of sender 11's releases, lifted after sender 33's.
    let origin_ns = summary["clock_origin_ns"].as_u64().unwrap();
    let rows = parse_slave(&std::fs::read_to_string(d.join("slave.csv")).unwrap()).unwrap();
    let at_ns = |r: &teleop_common::recording::SlaveRecord| origin_ns + (r.t_s * 1e9) as u64;
    let during: Vec<_> = rows
        .iter()
        .filter(|r| (stale_from_ns..fresh_at_ns).contains(&at_ns(r)))
        .collect();
    assert!(
        during.len() > 300,
        "{} rows while 11 released",
        during.len()
    );
    assert!(
        during.iter().all(|r| r.mode == SlaveMode::EStop.code()),
        "a release heard before the stop lifted it"
    );
    assert!(rows
        .iter()
        .any(|r| at_ns(r) > fresh_at_ns && r.mode != SlaveMode::EStop.code()));
    // Each of the 25 counted (two within one control period would reach the loop as one).
    let stale = summary["stale_releases"].as_u64().unwrap_or(0);
    assert!((20..=25).contains(&stale), "{summary}");
}

/// A slave stopped while engaged ramps its voltage down at the safe slew limit (mode
/// `stopping`, recorded) and exits once it is at the amplifier's low end; a second signal
/// during the ramp cuts it short with the voltage held.
#[test]
fn a_stopped_slave_ramps_its_voltage_down_and_a_second_signal_cuts_it_short() {
    let _g = heavy();
    let cfg = teleop_common::config::Config::default();
    // A slow slew, so that the ramp lasts seconds and a second signal surely falls within it.
    let slew = 20.0;
    let v_min = cfg.slave.stage.voltage_min_v;
    let row_s = 1.0 / cfg.link.exchange_rate_hz;
    let stopping = SlaveMode::Stopping.code();
    for cut_short in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::write(
            d.join("slow.toml"),
            format!("[slave.control]\nsafe_slew_v_per_s = {slew}\n"),
        )
        .unwrap();
        let slave_ep = format!("tcp/127.0.0.1:{}", free_tcp_port());
        let same = ["--scenario", "free-motion", "--delay", "0,0"];
        let mut slave_args = vec!["--listen", &slave_ep, "--record", "slave.csv"];
        slave_args.extend(["--config", "slow.toml"]);
        slave_args.extend(same);
        let mut master_args = vec!["--connect", &slave_ep, "--duration", "30"];
        master_args.extend(same);
        let (mut slave, mut master) = start_pair(d, &slave_args, &master_args);
        let last = || {
            std::fs::read_to_string(d.join("slave.csv"))
                .ok()
                .and_then(|t| parse_slave(&t).ok())
                .and_then(|rows| rows.last().copied())
        };
        // Engaged, at a voltage the ramp takes a second or more to bring down.
        let ready = (0..1500).any(|_| {
            std::thread::sleep(Duration::from_millis(20));
            last()
                .is_some_and(|r| r.mode == SlaveMode::Engaged.code() && r.command_v > v_min + slew)
        });
        assert!(ready, "the slave never engaged at a voltage worth ramping");
        // Ctrl-C, then a supervisor's SIGTERM (the demo's, after the terminal's SIGINT reached
        // its group), which forces nothing; a second Ctrl-C is what cuts the ramp short.
        slave.signal(libc::SIGINT);
        std::thread::sleep(Duration::from_millis(50));
        slave.signal(libc::SIGTERM);
        if cut_short {
            let ramping = (0..500).any(|_| {
                std::thread::sleep(Duration::from_millis(10));
                std::fs::read_to_string(slave.log())
                    .is_ok_and(|l| l.contains("stopping: the voltage ramps down"))
            });
            assert!(ramping, "no stop logged");
            std::thread::sleep(Duration::from_millis(200));
            slave.signal(libc::SIGINT);
        }
        let status = slave
            .wait(Duration::from_secs(15))
            .expect("the slave exits");
        assert!(status.success(), "{status}");
        let summary = slave
            .wait_line("SLAVE SUMMARY ", Duration::from_secs(5))
            .unwrap();
        let _ = master.stop(Duration::from_secs(10));
        let stop = &summary["stop"];
        let rows = parse_slave(&std::fs::read_to_string(d.join("slave.csv")).unwrap()).unwrap();
        let first = rows
            .iter()
            .position(|r| r.mode == stopping)
            .unwrap_or_else(|| panic!("no stopping row: {stop}"));
        let ramp = &rows[first..];
        assert!(ramp.iter().all(|r| r.mode == stopping), "{stop}");
        // From the first stopping row: the row before is up to a row's worth of engaged ticks
        // earlier, in which the voltage may still rise.
        for w in ramp.windows(2) {
            let dv = w[1].command_v - w[0].command_v;
            assert!(dv <= 1e-12, "the voltage rose while stopping");
            // A row is `row_s` apart, the last one a period or more after the one before.
            let dt = (w[1].t_s - w[0].t_s).max(row_s);
            assert!(-dv <= slew * dt + 1e-9, "the voltage fell {dv} V in {dt} s");
        }
        // The last row, or (cut short between two rows) up to a row's ramp after it.
        let end_v = ramp.last().unwrap().voltage_v;
        let final_v = stop["final_voltage_v"].as_f64().unwrap();
        assert!(
            final_v <= end_v && end_v - final_v <= slew * row_s + 1e-9,
            "{stop}: last row {end_v} V"
        );
        assert_eq!(stop["cut_short"], cut_short, "{stop}");
        if cut_short {
            assert_eq!(stop["ramped_down"], false, "{stop}");
            assert!(final_v > v_min, "{stop}");
        } else {
            assert_eq!(stop["ramped_down"], true, "{stop}");
            assert_eq!(end_v, v_min, "{stop}");
            let start_v = ramp[0].command_v;
            let ramp_s = stop["ramp_s"].as_f64().unwrap();
            assert!(
                ramp_s >= (start_v - v_min) / slew - 2.0 * row_s,
                "{start_v} V down in {ramp_s} s"
            );
        }
        assert_eq!(summary["estops"], 0, "a stop is not an E-stop: {summary}");
    }
}

/// Two nodes whose configs disagree on a shared parameter (kf 50 at the slave, 100 at the
/// master) never engage, and each says once which field differs, with both values.
#[test]
fn nodes_with_different_kf_refuse_to_engage_and_name_it() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let slave_ep = format!("tcp/127.0.0.1:{}", free_tcp_port());
    let same = ["--scenario", "free-motion", "--delay", "0,0"];
    let mut slave_args = vec!["--listen", &slave_ep, "--record", "slave.csv", "--kf", "50"];
    slave_args.extend(same);
    let mut master_args = vec![
        "--connect",
        &slave_ep,
        "--record",
        "master.csv",
        "--kf",
        "100",
        "--duration",
        "5",
    ];
    master_args.extend(same);
    let (mut slave, mut master) = start_pair(d, &slave_args, &master_args);
    let says =
        |log: &Path, needle: &str| std::fs::read_to_string(log).is_ok_and(|t| t.contains(needle));
    let (slave_line, master_line) = (
        "teleop.kf: here 50, the peer 100",
        "teleop.kf: here 100, the peer 50",
    );
    let both = (0..300).any(|_| {
        std::thread::sleep(Duration::from_millis(100));
        says(slave.log(), slave_line) && says(master.log(), master_line)
    });
    assert!(
        both,
        "the nodes did not name kf; slave log:\n{}\nmaster log:\n{}",
        crate::util::log_tail(slave.log(), 10),
        crate::util::log_tail(master.log(), 10)
    );
    // Past the time the pair engages in (a second or two), still not engaged.
    std::thread::sleep(Duration::from_secs(3));
    assert!(
        master.try_wait().is_none(),
        "the master ended a task it never began"
    );
    master
        .stop(Duration::from_secs(15))
        .expect("the master stops on SIGTERM");
    let ms = master
        .wait_line("MASTER SUMMARY ", Duration::from_secs(5))
        .unwrap();
    let ss = crate::util::stop_slave(&mut slave, Duration::from_secs(15));
    assert_eq!(ms["pair_mismatches"], 1, "{ms}");
    assert_eq!(ss["pair_mismatches"], 1, "{ss}");
    assert_eq!(ms["engaged_after_s"], Value::Null, "{ms}");
    let rows = parse_slave(&std::fs::read_to_string(d.join("slave.csv")).unwrap()).unwrap();
    assert!(rows.len() > 1000, "the slave ran: {} rows", rows.len());
    assert!(
        rows.iter().all(|r| r.mode != SlaveMode::Engaged.code()),
        "the slave engaged with a master of another kf"
    );
    // One line each, not one per message.
    for (log, line) in [(slave.log(), slave_line), (master.log(), master_line)] {
        let text = std::fs::read_to_string(log).unwrap();
        assert_eq!(text.matches(line).count(), 1, "{}", log.display());
    }
}
