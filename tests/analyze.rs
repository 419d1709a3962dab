//! `teleop analyze`: the yardstick over recordings, from outside the run. It gives the same
//! figures on a run's CSV and MCAP as the run's own summary, judges a real rig's recording
//! (the nodes over `teleop plant serve`), and refuses what is not a recording with one line.

use std::path::Path;
use std::time::Duration;

use serde_json::Value;

use crate::util::{bad_input, cpu_bound, free_tcp_port, heavy, json, plant_serve, teleop};

/// `teleop analyze ARGS… --json`: its exit status and the yardstick it printed.
fn analyze(dir: &Path, args: &[&str]) -> (Option<i32>, Value) {
    let out = teleop(dir, &[&["analyze", "--json"], args].concat());
    let code = out.status.code();
    assert!(
        matches!(code, Some(0 | 1)),
        "analyze {args:?}: exit {code:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    (code, v["yardstick"].clone())
}

#[test]
fn analyze_gives_the_runs_own_figures_on_its_csv_and_its_mcap() {
    let _g = cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let wall = teleop_common::config::Config::default()
        .stiff_contact
        .environment_stiffness_n_per_m
        .to_string();
    for (scenario, wall) in [("contact", "300"), ("stiff-contact", wall.as_str())] {
        let csv = format!("{scenario}.csv");
        let mcap = format!("{scenario}.mcap");
        let sim = json(&teleop(
            d,
            &[
                "sim",
                "--scenario",
                scenario,
                "--duration",
                "12",
                "--json",
                "--record",
                &csv,
                "--record",
                &mcap,
            ],
        ));
        let own = &sim["yardstick"];
        let (code, from_csv) = analyze(d, &[&csv, "--wall-stiffness", wall]);
        assert_eq!(&from_csv, own, "{scenario}: CSV");
        assert_eq!(
            code == Some(0),
            own["stable"] == true,
            "{scenario}: exit {code:?}"
        );
        // The simulator's MCAP holds the wall's stiffness itself.
        let (_, from_mcap) = analyze(d, &[&mcap]);
        assert_eq!(&from_mcap, own, "{scenario}: MCAP");
        // The paper's task is stable, and so is the stiff wall now that the slave renders a
        // contact impedance there (before: 2.7 mN of chatter at 1e5 N/m).
        assert_eq!(own["stable"], true, "{scenario}: {own}");
        assert_eq!(sim["stable"], true, "{scenario}");
    }
}

#[test]
fn analyze_refuses_what_is_not_one_runs_recording() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("notes.csv"), "a,b\n1,2\n").unwrap();
    std::fs::write(d.join("blob.bin"), [0xffu8, 0xfe, 0x00]).unwrap();
    bad_input(
        &teleop(d, &["analyze", "notes.csv"]),
        "notes.csv: not a recording",
    );
    bad_input(
        &teleop(d, &["analyze", "blob.bin"]),
        "blob.bin: neither MCAP nor text",
    );
    bad_input(&teleop(d, &["analyze", "absent.csv"]), "absent.csv");
    let header = teleop_common::recording::header::<teleop_common::recording::SlaveRecord>();
    std::fs::write(d.join("s.csv"), format!("{header}\n")).unwrap();
    bad_input(&teleop(d, &["analyze", "s.csv"]), "no slave rows");
    let out = teleop(d, &["analyze", "notes.csv", "--wall-stiffness", "-5"]);
    bad_input(&out, "--wall-stiffness -5");
}

/// The nodes over `teleop plant serve`: a stage at the configured gain is judged stable, one at
/// 10× the gain its controller assumes (past the loop's 3.8× gain margin with the udp driver's
/// period of sensor age) limit-cycles until the slave latches itself down, and the yardstick
/// says the run is not stable from the recordings alone, CSV or MCAP.
#[test]
#[ignore = "flaky on a loaded 2-core host: whether the over-gained stage limit-cycles depends on the host's timing (it held once with --shared-host, and failed once in a fresh-clone CI run); run it alone with --ignored"]
fn analyze_calls_an_oscillating_rig_unstable_and_a_nominal_one_stable() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let run = |gain: &str| -> [(Option<i32>, Value); 2] {
        let (_plant, rig) = plant_serve(
            d,
            &format!("plant-{gain}"),
            &[
                "--role",
                "slave",
                "--scenario",
                "free-motion",
                "--gain",
                gain,
            ],
        );
        let ep = format!("tcp/127.0.0.1:{}", free_tcp_port());
        let (s_csv, s_mcap, m_csv) = (
            format!("s-{gain}.csv"),
            format!("s-{gain}.mcap"),
            format!("m-{gain}.csv"),
        );
        // The slave as `teleop slave-node`, without the tests' --shared-host: with it the loop
        // yields on a shared host and the over-gained stage happens to hold (measured: 10x
        // the gain trips the watch without the flag, holds with it).
        let slave_args = [
            "slave-node",
            "--driver",
            "udp",
            "--rig",
            &rig,
            "--allow-uncalibrated",
            "--listen",
            &ep,
            "--record",
            &s_csv,
            "--record",
            &s_mcap,
            "--scenario",
            "free-motion",
            "--delay",
            "0,0",
            "--insecure",
        ];
        let mut slave =
            crate::util::start(d, "slave", &[], &crate::util::bin("teleop"), &slave_args);
        slave
            .wait_line("SLAVE READY ", Duration::from_secs(60))
            .unwrap_or_else(|e| panic!("{e}"));
        let mut master = crate::util::start(
            d,
            "master",
            &[],
            &crate::util::bin("master-node"),
            &[
                "--connect",
                &ep,
                "--duration",
                "8",
                "--scenario",
                "free-motion",
                "--delay",
                "0,0",
                "--record",
                &m_csv,
                "--insecure",
            ],
        );
        let (_, summary) = crate::util::finish_pair(
            &mut master,
            &mut slave,
            [Duration::from_secs(90), Duration::from_secs(15)],
        );
        eprintln!(
            "rig at gain {gain}: oscillation trips {}, engaged {} s; slave log ends:\n{}",
            summary["oscillation_trips"],
            summary["engaged_s"],
            crate::util::log_tail(slave.log(), 6)
        );
        [
            analyze(d, &[&s_csv, &m_csv]),
            analyze(d, &[&s_mcap, &m_csv]),
        ]
    };
    let [(code, y), (code_mcap, y_mcap)] = run("1.0");
    eprintln!("nominal rig: {y}");
    assert_eq!(code, Some(0), "{y}");
    assert_eq!(code_mcap, Some(0), "{y_mcap}");
    let [(code, y), (code_mcap, y_mcap)] = run("10.0");
    eprintln!("rig at 10x the gain: {y}");
    assert_eq!((code, code_mcap), (Some(1), Some(1)), "{y}");
    // The stage's limit cycle: the slave latches itself down within a few tens of ms
    // (`engage.oscillation_*`), and the yardstick calls the run unstable either way, by the
    // stage against the command or by that disengagement.
    let reason = y["unstable_reason"].as_str().unwrap();
    assert!(
        reason.contains("off the master's command") || reason.contains("(e-stop)"),
        "{y}"
    );
    assert_eq!(
        y["command_error_max_free_um"],
        y_mcap["command_error_max_free_um"]
    );
}
