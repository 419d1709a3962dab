//! `teleop view` against running nodes: a Foxglove WebSocket client (`examples/foxglove_client.py`,
//! the protocol spoken by Python's `websockets`, not by the server's own library) subscribes to
//! two channels and receives the values the nodes recorded.

use std::path::Path;
use std::time::Duration;

use teleop_common::recording::{parse_master, parse_slave};

use crate::util::{bin, finish_pair, free_tcp_port, heavy, start, start_pair, wait_task};

/// Whether `python3` can import `module`.
fn python_has(module: &str) -> bool {
    std::process::Command::new("python3")
        .args(["-c", &format!("import {module}")])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

#[test]
fn foxglove_client_receives_the_recorded_values_from_teleop_view() {
    let test = "foxglove_client_receives_the_recorded_values_from_teleop_view";
    if !python_has("websockets") {
        crate::prerequisite::skip(
            "python-websockets",
            test,
            "python3 with the websockets package is not installed (pip install websockets)",
        );
        return;
    }
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let slave_ep = format!("tcp/127.0.0.1:{}", free_tcp_port());
    let master_ep = format!("tcp/127.0.0.1:{}", free_tcp_port());
    // In peer mode each node serves what it publishes: the view connects to both.
    let (mut slave, mut master) = start_pair(
        d,
        &[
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
            "--connect",
            &slave_ep,
            "--listen",
            &master_ep,
            "--record",
            "master.csv",
            "--duration",
            "12",
            "--scenario",
            "free-motion",
            "--delay",
            "0,0",
            // The adaptive design's b̄m moves (0.7 falling to its design), so the view's
            // b̄m values can be matched against the recording's.
            "--stabilizer",
            "adaptive",
        ],
    );
    let mut view = start(
        d,
        "view",
        &[],
        &bin("teleop"),
        &[
            "view",
            "--connect",
            &slave_ep,
            "--connect",
            &master_ep,
            "--ws",
            "127.0.0.1:0",
        ],
    );
    let ready = view
        .wait_line("VIEW READY ", Duration::from_secs(30))
        .unwrap();
    let ws = ready["ws"].as_str().unwrap().to_string();
    wait_task(
        &mut master,
        &d.join("master.csv"),
        1.0,
        Duration::from_secs(60),
        &[slave.log(), view.log()],
    );

    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/foxglove_client.py");
    let mut client = std::process::Command::new("python3")
        .arg(&script)
        .arg(&ws)
        .args([
            "--topic",
            "/teleop/pair1/slave",
            "--topic",
            "/teleop/pair1/master",
        ])
        .args(["--count", "2000", "--duration", "20"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Line by line: how long after its last message the client took to exit (its stdout
    // closes then) is the close handshake, which waited out a 10 s timeout once.
    let mut stdout = std::io::BufReader::new(client.stdout.take().unwrap());
    let (mut text, mut last_line_at) = (String::new(), std::time::Instant::now());
    loop {
        let n = std::io::BufRead::read_line(&mut stdout, &mut text).unwrap();
        if n == 0 {
            break;
        }
        last_line_at = std::time::Instant::now();
    }
    let closing = last_line_at.elapsed();
    eprintln!("foxglove_client.py exited {closing:?} after its last message");
    let out = client.wait_with_output().unwrap();
    assert!(
        closing < Duration::from_secs(5),
        "foxglove_client.py took {closing:?} to exit after its last message"
    );
    assert!(
        out.status.success(),
        "foxglove_client.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // The link channel, at its slower rate: the round trip and its Llewellyn verdict.
    let out = std::process::Command::new("python3")
        .arg(&script)
        .arg(&ws)
        .args([
            "--topic",
            "/teleop/pair1/link",
            "--count",
            "3",
            "--duration",
            "20",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "foxglove_client.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let link: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["message"].clone())
        .collect();
    assert_eq!(link.len(), 3, "{link:?}");
    for l in &link {
        let rtt = l["rtt_s"].as_f64().unwrap_or(f64::NAN);
        assert!(rtt > 0.0 && rtt < 0.05, "loopback round trip {rtt} s: {l}");
        assert_eq!(l["llewellyn_stable"], true, "{l}");
        assert!(l["slave_msgs_per_s"].as_f64().unwrap() > 500.0, "{l}");
    }

    // SIGTERM ends the slave: it completes its recording, the view prints its summary.
    let (ms, ss) = finish_pair(
        &mut master,
        &mut slave,
        [Duration::from_secs(60), Duration::from_secs(20)],
    );
    assert_eq!(ms["recording"]["dropped_rows"], 0, "{}", ms["recording"]);
    assert_eq!(ss["recording"]["dropped_rows"], 0, "{}", ss["recording"]);
    view.stop(Duration::from_secs(20)).unwrap();
    let summary = view
        .wait_line("VIEW SUMMARY ", Duration::from_secs(5))
        .unwrap();
    assert_eq!(summary["rejected"], 0, "{summary}");
    // Another test's process may reach these ports (a stale peer reconnecting to a reused
    // port): the view shows only the pair's sessions and counts the others.
    eprintln!("view: {summary}");

    let slave_rows = parse_slave(&std::fs::read_to_string(d.join("slave.csv")).unwrap()).unwrap();
    let master_rows =
        parse_master(&std::fs::read_to_string(d.join("master.csv")).unwrap()).unwrap();
    let of = |topic: &str| -> Vec<&serde_json::Value> {
        lines
            .iter()
            .filter(|l| l["topic"] == topic)
            .map(|l| &l["message"])
            .collect()
    };
    let (slave_msgs, master_msgs) = (of("/teleop/pair1/slave"), of("/teleop/pair1/master"));
    assert!(
        slave_msgs.len() >= 2000 && master_msgs.len() >= 2000,
        "received {} slave and {} master messages",
        slave_msgs.len(),
        master_msgs.len()
    );
    // The values are the recorded ones, bit for bit (the CSV keeps shortest round-trip floats),
    // row by row: a node publishes once per recorded row, in the same tick, so message `seq`
    // is row `seq - 1`, and its `sent_s` on the node's clock is that row's `t_s` after the
    // node's `clock_origin_ns`. The round trip the view derives from the stamps is the one the
    // slave measured and recorded in that row.
    let origin_s = |summary: &serde_json::Value| {
        summary["clock_origin_ns"]
            .as_u64()
            .unwrap_or_else(|| panic!("no clock_origin_ns in {summary}")) as f64
            * 1e-9
    };
    let (slave_origin_s, master_origin_s) = (origin_s(&ss), origin_s(&ms));
    // The row index of each message, checked against its time stamp.
    let rows_of = |who: &str, msgs: &[&serde_json::Value], t: &[f64], origin: f64| -> Vec<usize> {
        msgs.iter()
            .map(|m| {
                let seq = m["seq"]
                    .as_u64()
                    .unwrap_or_else(|| panic!("{who}: no seq: {m}"));
                let k = usize::try_from(seq).unwrap().wrapping_sub(1);
                let row_t = *t.get(k).unwrap_or_else(|| {
                    panic!(
                        "{who}: message seq {seq} past the {} recorded rows",
                        t.len()
                    )
                });
                let sent = m["sent_s"].as_f64().unwrap_or(f64::NAN) - origin;
                // Both are the tick's steady-clock ns in f64 seconds: within 1 us (rows are
                // 1 ms apart at the 1 kHz exchange rate).
                assert!(
                    (sent - row_t).abs() <= 1e-6,
                    "{who}: message seq {seq} sent at {sent} s, its row {k} at {row_t} s"
                );
                k
            })
            .collect()
    };
    let slave_t: Vec<f64> = slave_rows.iter().map(|r| r.t_s).collect();
    let master_t: Vec<f64> = master_rows.iter().map(|r| r.t_s).collect();
    let slave_at = rows_of("slave", &slave_msgs, &slave_t, slave_origin_s);
    let master_at = rows_of("master", &master_msgs, &master_t, master_origin_s);
    let found = |msgs: &[&serde_json::Value], at: &[usize], key: &str, column: &[f64]| {
        let (mut hits, mut n, mut first_miss) = (0, 0, None);
        for (m, &k) in msgs.iter().zip(at) {
            let Some(v) = m[key].as_f64() else { continue };
            n += 1;
            let want = column[k];
            // The JSON parser may round the last bit differently from the CSV's: 1e-12 relative.
            if (want - v).abs() <= 1e-12 * v.abs().max(1e-9) {
                hits += 1;
            } else if first_miss.is_none() {
                first_miss = Some(format!("row {k}: recorded {want}, received {v}"));
            }
        }
        (hits, n, first_miss)
    };
    let x: Vec<f64> = slave_rows.iter().map(|r| r.x_s_um).collect();
    let rtt: Vec<f64> = slave_rows.iter().map(|r| r.rtt_s).collect();
    let theta: Vec<f64> = master_rows.iter().map(|r| r.theta_rad).collect();
    let bm: Vec<f64> = master_rows.iter().map(|r| r.bm_n_m_s_per_rad).collect();
    for (what, (hits, n, miss), need) in [
        (
            "slave x_s_um",
            found(&slave_msgs, &slave_at, "x_s_um", &x),
            1.0,
        ),
        (
            "slave rtt_s",
            found(&slave_msgs, &slave_at, "rtt_s", &rtt),
            1.0,
        ),
        (
            "master theta_rad",
            found(&master_msgs, &master_at, "theta_rad", &theta),
            0.95,
        ),
        (
            "master b̄m",
            found(&master_msgs, &master_at, "damping_n_m_s_per_rad", &bm),
            0.95,
        ),
    ] {
        eprintln!("{what}: {hits} of {n} received values are their rows' (first other: {miss:?})");
        assert!(
            n > 1000 && hits as f64 >= need * n as f64,
            "{what}: only {hits} of {n} received values are their rows' (first other: {miss:?})"
        );
    }
    // The shipped Foxglove layout plots only what the view serves.
    let layout: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("config/foxglove-layout.json"),
        )
        .unwrap(),
    )
    .expect("config/foxglove-layout.json is JSON");
    let channels: Vec<&str> = ready["channels"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|c| c.as_str())
        .collect();
    let mut paths = 0;
    for panel in layout["configById"].as_object().unwrap().values() {
        for p in panel["paths"].as_array().unwrap() {
            let path = p["value"].as_str().unwrap();
            let (topic, field) = path.rsplit_once('.').unwrap();
            assert!(
                channels.contains(&topic),
                "layout plots {path}: no such channel"
            );
            let sample = match topic.rsplit('/').next() {
                Some("slave") => slave_msgs[0],
                Some("master") => master_msgs[0],
                _ => &link[0],
            };
            assert!(
                !sample[field].is_null(),
                "layout plots {path}: no such field"
            );
            paths += 1;
        }
    }
    assert!(paths >= 6, "the layout plots {paths} paths");
    // The master's stabiliser state: its name, and energies that never decrease.
    assert!(master_msgs.iter().all(|m| m["stabilizer"] == "adaptive"));
    for (who, msgs, at) in [
        ("master", &master_msgs, &master_at),
        ("slave", &slave_msgs, &slave_at),
    ] {
        // In the order sent (by seq, each message once).
        let mut order: Vec<usize> = (0..msgs.len()).collect();
        order.sort_by_key(|&i| at[i]);
        assert!(
            order.windows(2).all(|w| at[w[0]] < at[w[1]]),
            "{who}: a message received twice"
        );
        for key in ["energy_in_j", "energy_out_j"] {
            let e: Vec<f64> = order
                .iter()
                .filter_map(|&i| msgs[i][key].as_f64())
                .collect();
            assert_eq!(e.len(), msgs.len(), "{who} {key}");
            assert!(e.iter().all(|v| *v >= 0.0), "{who} {key}");
            // Running sums of non-negative terms: only their rounding (a few ulps) may show.
            let drop = e
                .windows(2)
                .position(|w| w[1] < w[0] - 4.0 * f64::EPSILON * w[0].abs());
            if let Some(i) = drop {
                let seq = |i: usize| msgs[order[i]]["seq"].clone();
                panic!(
                    "{who} {key} decreased: {} J at seq {}, then {} J at seq {}",
                    e[i],
                    seq(i),
                    e[i + 1],
                    seq(i + 1)
                );
            }
            eprintln!(
                "{who} {key}: non-decreasing over {} messages, {} to {} J",
                e.len(),
                e[0],
                e[e.len() - 1]
            );
        }
    }
    // Modes are names, and the stage moved.
    assert!(slave_msgs.iter().any(|m| m["mode"] == "engaged"));
    let xs: Vec<f64> = slave_msgs
        .iter()
        .filter_map(|m| m["x_s_um"].as_f64())
        .collect();
    let span =
        xs.iter().cloned().fold(f64::MIN, f64::max) - xs.iter().cloned().fold(f64::MAX, f64::min);
    assert!(span > 1.0, "the stage moved only {span} um while viewed");
}

/// The services' durations are bounded, so no clock arithmetic on them can overflow: a
/// value past the bound is a one-line error before anything starts, not a panic after READY.
#[test]
fn services_refuse_durations_past_their_bound_before_starting() {
    let _g = crate::util::cpu_bound(); // short, but it starts processes
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let conn = ["--insecure", "--connect", "tcp/127.0.0.1:9"];
    for (args, needle) in [
        (
            vec!["estop", "--timeout", "1e20"],
            "--timeout 1e20: must be a positive",
        ),
        (
            vec!["view", "--ws", "127.0.0.1:0", "--duration", "1e300"],
            "--duration 1e300: must be a positive number of seconds up to 1000000000",
        ),
        (
            vec!["view", "--ws", "127.0.0.1:0", "--link-period", "1e300"],
            "--link-period 1e300",
        ),
        // A message a period: this busy-looped publishing millions of them.
        (
            vec![
                "view",
                "--ws",
                "127.0.0.1:0",
                "--link-period",
                "1e-300",
                "--duration",
                "1",
            ],
            "--link-period 1e-300: at least 0.01 s",
        ),
    ] {
        let mut all = args.clone();
        all.extend(conn);
        let out = crate::util::teleop(d, &all);
        assert!(!String::from_utf8_lossy(&out.stdout).contains("READY"));
        crate::util::bad_input(&out, needle);
    }
    let out = crate::util::teleop(
        d,
        &[
            "router",
            "--listen",
            "tcp/127.0.0.1:0",
            "--duration",
            "1e300",
        ],
    );
    assert!(!String::from_utf8_lossy(&out.stdout).contains("READY"));
    crate::util::bad_input(&out, "--duration 1e300");
}

/// A view that receives nothing (here: no pair at all, as with a wrong `--pair`) says so after
/// its `--wait` and exits 1, instead of serving an empty pair and exiting 0.
#[test]
fn a_view_that_receives_nothing_says_so_and_fails() {
    let _g = crate::util::cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let port = free_tcp_port();
    let out = std::process::Command::new(bin("teleop"))
        .args([
            "view",
            "--insecure",
            "--pair",
            "nobody",
            "--wait",
            "1",
            "--ws",
            "127.0.0.1:0",
        ])
        .args(["--connect", &format!("tcp/127.0.0.1:{port}")])
        .current_dir(dir.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("no message of pair \"nobody\" within 1 s") && err.contains("--pair"),
        "{err}"
    );
}
