//! MCAP recordings read by an independent reader: the Python `mcap` package (PyPI), through
//! `tests/mcap_check.py`. Skipped with a printed reason where python3 or the package is
//! missing (prerequisite `mcap`; `.ci/run` installs it and requires it).

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use serde_json::Value;

use crate::util::{bin, cpu_bound, free_tcp_port, heavy, json, start};

/// Whether python3 with the `mcap` package is here; prints the skip otherwise.
fn have_mcap(test: &str) -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import mcap.stream_reader"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        crate::prerequisite::skip(
            "mcap",
            test,
            "python3 with the `mcap` package is not installed (pip install mcap)",
        );
    }
    ok
}

/// `tests/mcap_check.py FILE ARGS…`: its JSON description of the file.
fn check(file: &Path, args: &[String]) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/mcap_check.py");
    let out = Command::new("python3")
        .arg(script)
        .arg(file)
        .args(args)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "mcap_check.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "mcap_check.py printed no JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn csv_rows(path: &Path) -> usize {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .count()
}

/// The demo's run.mcap: both nodes' four channels with JSON schemas, every state, link and
/// loop message one CSV row (value for value on the state channels), log times that never go
/// back, the steady clock and the wall-clock start in the metadata, the configuration and the
/// slave's calibration attached.
#[test]
fn the_demos_run_mcap_opens_in_an_independent_reader_and_matches_the_csv() {
    let test = "the_demos_run_mcap_opens_in_an_independent_reader_and_matches_the_csv";
    if !have_mcap(test) {
        return;
    }
    let _h = heavy();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let o = out.display().to_string();
    let j = json(&crate::util::teleop(
        dir.path(),
        &[
            "demo",
            "--json",
            "--insecure",
            "--duration",
            "6",
            "--output",
            &o,
        ],
    ));
    assert!(
        j["mcap"]["messages"].as_u64().unwrap() > 20_000,
        "{}",
        j["mcap"]
    );
    let (slave_csv, master_csv) = (out.join("slave.csv"), out.join("master.csv"));
    let r = check(
        &out.join("run.mcap"),
        &[
            format!("--csv={}=/slave/state", slave_csv.display()),
            format!("--csv={}=/master/state", master_csv.display()),
        ],
    );
    assert_eq!(r["complete"], true, "{}", r["error"]);
    assert_eq!(r["monotone"], true, "log times go back across the file");
    let topics = r["topics"].as_object().unwrap();
    let mut names: Vec<&str> = topics.keys().map(String::as_str).collect();
    names.sort_unstable();
    assert_eq!(
        names,
        [
            "/master/events",
            "/master/link",
            "/master/loop",
            "/master/state",
            "/slave/events",
            "/slave/link",
            "/slave/loop",
            "/slave/state"
        ]
    );
    let rows = [
        ("slave", csv_rows(&slave_csv)),
        ("master", csv_rows(&master_csv)),
    ];
    for (side, n) in rows {
        assert!(n > 4000, "{side}: {n} rows in 6 s");
        for group in ["state", "link", "loop"] {
            let t = &topics[&format!("/{side}/{group}")];
            assert_eq!(t["count"].as_u64(), Some(n as u64), "/{side}/{group}");
        }
        let events = topics[&format!("/{side}/events")]["count"]
            .as_u64()
            .unwrap();
        assert!(
            events >= 2,
            "{side}: the first mode and the engage at least"
        );
        let cmp = &r["csv"][&format!("/{side}/state")];
        assert_eq!(cmp["messages"].as_u64(), Some(n as u64), "{cmp}");
        assert_eq!(cmp["mismatch"], Value::Null, "{side}: {cmp}");
        assert_eq!(cmp["rows_compared"].as_u64(), Some(n as u64), "{cmp}");
    }
    for (topic, t) in topics {
        assert_eq!(t["schema_encoding"], "jsonschema", "{topic}");
        assert_eq!(t["message_encoding"], "json", "{topic}");
        assert_eq!(t["monotone"], true, "{topic}");
        assert!(
            t["schema"]["properties"]["t_s"].is_object(),
            "{topic}: {}",
            t["schema"]
        );
    }
    assert_eq!(
        topics["/slave/state"]["schema"]["properties"]["x_s_um"]["type"],
        "number"
    );
    let meta = r["metadata"].as_array().unwrap();
    for side in ["slave", "master"] {
        let m = meta
            .iter()
            .find(|m| m["name"] == format!("{side}/run"))
            .unwrap_or_else(|| panic!("no {side}/run metadata: {meta:?}"));
        assert_eq!(m["metadata"]["clock"], "CLOCK_MONOTONIC", "{m}");
        assert_eq!(m["metadata"]["role"], side, "{m}");
        let wall: u64 = m["metadata"]["wall_start_unix_ns"]
            .as_str()
            .unwrap()
            .parse()
            .unwrap();
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos() as u64;
        assert!(
            now - wall < 300_000_000_000,
            "wall-clock start within the last 5 minutes: {m}"
        );
        // The node's own clock origin, as its summary reports it.
        assert_eq!(
            m["metadata"]["clock_origin_ns"].as_str().unwrap(),
            j[side]["clock_origin_ns"].to_string(),
            "{m}"
        );
    }
    let names: Vec<&str> = r["attachments"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["name"].as_str().unwrap())
        .collect();
    for want in [
        "slave/config.toml",
        "slave/calibration/hysteresis-model.json",
        "master/config.toml",
    ] {
        assert!(names.contains(&want), "{want} not attached: {names:?}");
    }
}

/// SIGKILL mid-run: no summary, no footer, but a streaming reader still gets every chunk
/// closed before the kill (one a second): at least all but the last ~2 s of the rows.
#[test]
fn a_killed_nodes_mcap_reads_up_to_its_last_chunk() {
    let test = "a_killed_nodes_mcap_reads_up_to_its_last_chunk";
    if !have_mcap(test) {
        return;
    }
    let _h = heavy();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("slave.mcap");
    let ep = format!("tcp/127.0.0.1:{}", free_tcp_port());
    let f = file.display().to_string();
    let mut slave = start(
        dir.path(),
        "slave",
        &[],
        &bin("slave-node"),
        &["--listen", &ep, "--record", &f],
    );
    slave
        .wait_line("SLAVE READY ", Duration::from_secs(60))
        .unwrap();
    let run_s = 5.0;
    std::thread::sleep(Duration::from_secs_f64(run_s));
    slave.kill();
    let r = check(&file, &["--stream".into()]);
    assert_eq!(r["complete"], false, "a killed node wrote no footer");
    let states = r["topics"]["/slave/state"]["count"].as_u64().unwrap();
    // 1 kHz rows; the open chunk (up to 1 s) and the loop's start-up are lost at most.
    assert!(
        states as f64 >= (run_s - 2.0) * 1000.0,
        "only {states} state messages recovered of ~{} (reader stopped at: {})",
        run_s * 1000.0,
        r["error"]
    );
    assert_eq!(r["monotone"], true);
    for g in ["link", "loop"] {
        let n = r["topics"][&format!("/slave/{g}")]["count"]
            .as_u64()
            .unwrap();
        assert!(n.abs_diff(states) <= 1, "/slave/{g}: {n} vs {states}");
    }
    assert!(
        r["metadata"][0]["metadata"]["clock_origin_ns"].is_string(),
        "{}",
        r["metadata"]
    );
}

/// `teleop sim --record FILE.mcap`: both sides' channels on the simulated clock, one state
/// message per exchange period, the configuration and the model attached.
#[test]
fn the_simulators_mcap_has_both_sides_on_the_simulated_clock() {
    let test = "the_simulators_mcap_has_both_sides_on_the_simulated_clock";
    if !have_mcap(test) {
        return;
    }
    let _g = cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("sim.mcap");
    let f = file.display().to_string();
    let j = json(&crate::util::teleop(
        dir.path(),
        &[
            "sim",
            "--json",
            "--duration",
            "3",
            "--record",
            &f,
            "--record",
            "sim.csv",
        ],
    ));
    // The task's 3 s and the simulator's approach and engage before it.
    let simulated_s = j["simulated_s"].as_f64().unwrap();
    let r = check(&file, &[]);
    assert_eq!(r["complete"], true);
    assert_eq!(r["monotone"], true);
    assert_eq!(r["topics"].as_object().unwrap().len(), 8);
    for side in ["slave", "master"] {
        let t = &r["topics"][&format!("/{side}/state")];
        let n = t["count"].as_u64().unwrap() as f64;
        assert!(
            (n - simulated_s * 1000.0).abs() <= 2.0,
            "/{side}/state: {n} messages in {simulated_s} s simulated"
        );
        // The last message at the end of the run on the simulated clock (ns).
        let last = t["last_log_time"].as_f64().unwrap() * 1e-9;
        assert!(
            (last - simulated_s).abs() < 2e-3,
            "{last} s vs {simulated_s} s"
        );
    }
    let meta = &r["metadata"][0]["metadata"];
    assert_eq!(meta["clock"], "simulated");
    // What a node's `run` record holds (docs/recordings-and-live-view.md), and the run's own.
    for key in [
        "role",
        "pair",
        "version",
        "wall_start_unix_ns",
        "clock_origin_ns",
        "seed",
        "t1_s",
        "t2_s",
        "kf",
    ] {
        assert!(
            meta[key].is_string(),
            "no {key} in the run metadata: {meta}"
        );
    }
    assert_eq!(meta["role"], "sim");
    let names: Vec<&str> = r["attachments"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["config.toml", "calibration/hysteresis-model.json"]);
    // The CSV of the same run beside it (--record is repeatable, as the nodes').
    let rows = csv_rows(&dir.path().join("sim.csv"));
    assert!(
        (rows as f64 - simulated_s * 1000.0).abs() <= 2.0,
        "{rows} rows"
    );
}
