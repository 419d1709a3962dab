//! Watching a pair from outside the project's code: `examples/zenoh_client.py` (the Python
//! `eclipse-zenoh` package from PyPI) against the real nodes, peer to peer and through
//! `teleop router`. Skipped with a printed reason where python3 or the package is missing
//! (prerequisite `zenoh-python`; `.ci/run` installs it and requires it).

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use serde_json::Value;

use crate::util::{bin, free_tcp_port, heavy, start, start_pair};

fn have_zenoh_python(test: &str) -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import zenoh"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        crate::prerequisite::skip(
            "zenoh-python",
            test,
            "python3 with the `eclipse-zenoh` package is not installed (pip install eclipse-zenoh)",
        );
    }
    ok
}

/// Runs the example with `args`.
pub fn client(args: &[&str]) -> Output {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/zenoh_client.py");
    Command::new("python3")
        .arg(script)
        .args(args)
        .output()
        .expect("python3 runs")
}

/// The `CLIENT SUMMARY {json}` line of a successful run.
pub fn client_summary(out: &Output) -> Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "zenoh_client.py exit {:?}\nstdout: {stdout}\nstderr: {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stderr)
    );
    let line = stdout
        .lines()
        .find_map(|l| l.strip_prefix("CLIENT SUMMARY "))
        .unwrap_or_else(|| panic!("no summary line: {stdout}"));
    serde_json::from_str(line).unwrap()
}

/// Both streams near the exchange rate (1000 Hz), every message well formed, protocol
/// version 4 and the documented sizes, and values a running pair has (the master's b̄m and
/// stabiliser, the ports' energies, the shared parameters' digest and slot).
pub fn assert_pair_seen(s: &Value) {
    for (key, bytes) in [("master_to_slave", 118), ("slave_to_master", 101)] {
        let st = &s["streams"][key];
        let rate = st["rate_hz"].as_f64().unwrap();
        assert!((900.0..=1100.0).contains(&rate), "{key}: {rate} Hz: {st}");
        assert_eq!(st["bytes"], bytes, "{key}");
        for (what, n) in st["rejected"].as_object().unwrap() {
            assert_eq!(n, 0, "{key}: {what} rejected");
        }
        let last = &st["last"];
        assert_eq!(last["version"], 4, "{key}");
        // The shipped config's digest at both sides (the pair engaged), a slot within range.
        let digest = teleop_common::config::Config::default()
            .shared_params()
            .digest();
        assert_eq!(last["params_digest"], digest, "{key}: {last}");
        assert!(last["param_index"].as_u64().unwrap() < 7, "{key}: {last}");
        for e in ["energy_in_j", "energy_out_j"] {
            let v = last[e].as_f64().unwrap();
            assert!(v.is_finite() && v >= 0.0, "{key} {e}: {last}");
        }
        assert!(last["seq"].as_u64().unwrap() > 1000, "{key}: {last}");
        assert_ne!(last["session"], 0, "{key}");
    }
    let s2m = &s["streams"]["slave_to_master"]["last"];
    let x = s2m["x_s_um"].as_f64().unwrap();
    assert!((0.0..=100.0).contains(&x), "stage position {x} um");
    assert_eq!(s2m["mode"], 2, "the slave is engaged: {s2m}");
    let m2s = &s["streams"]["master_to_slave"]["last"];
    assert_eq!(
        m2s["flags"].as_u64().unwrap() & 1,
        1,
        "the master hears the slave"
    );
    let theta = m2s["theta_rad"].as_f64().unwrap();
    assert!(theta.is_finite() && theta.abs() < 10.0, "theta {theta}");
    // The shipped llewellyn design: b̄m = 0.7 N·m·s/rad, stabiliser code 0.
    assert_eq!(m2s["damping_n_m_s_per_rad"], 0.7, "{m2s}");
    assert_eq!(m2s["stabilizer"], 0, "{m2s}");
}

#[test]
fn the_python_client_decodes_both_streams_of_running_nodes() {
    let test = "the_python_client_decodes_both_streams_of_running_nodes";
    if !have_zenoh_python(test) {
        return;
    }
    // --help and a bad flag, as any command-line tool.
    let help = client(&["--help"]);
    assert!(help.status.success());
    assert!(String::from_utf8_lossy(&help.stdout).contains("--connect"));
    assert_eq!(
        client(&["--connect", "tcp/127.0.0.1:1", "--duration", "-1"])
            .status
            .code(),
        Some(2)
    );

    let _h = heavy();
    let dir = tempfile::tempdir().unwrap();
    let (s_ep, m_ep) = (
        format!("tcp/127.0.0.1:{}", free_tcp_port()),
        format!("tcp/127.0.0.1:{}", free_tcp_port()),
    );
    let (slave, master) = start_pair(
        dir.path(),
        &["--listen", &s_ep],
        &["--listen", &m_ep, "--connect", &s_ep, "--duration", "30"],
    );
    master
        .wait_line("MASTER READY ", Duration::from_secs(60))
        .unwrap();
    // A peer of both nodes: a peer receives what the peers it connects to publish.
    let s = client_summary(&client(&[
        "--connect",
        &s_ep,
        "--connect",
        &m_ep,
        "--duration",
        "5",
    ]));
    assert_pair_seen(&s);
    // The nodes saw no stranger: the client only subscribes.
    drop(master);
    drop(slave);

    // Nothing on the wrong pair: exit 1 and the reason.
    let slave = start(
        dir.path(),
        "slave2",
        &[],
        &bin("slave-node"),
        &["--listen", &s_ep],
    );
    slave
        .wait_line("SLAVE READY ", Duration::from_secs(60))
        .unwrap();
    let out = client(&["--connect", &s_ep, "--pair", "nobody", "--duration", "2"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no message arrived on teleop/nobody/*"));
}
