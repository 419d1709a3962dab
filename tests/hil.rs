//! Hardware in the loop over UDP: the nodes' `udp` drivers against `teleop plant serve` (the
//! reference external plant) and against the dependency-free Python rig of `examples/`, a rig
//! that stops answering mid-run, and the five-process demo against the `sim` driver.
//!
//! Tolerance of udp against sim (stated once): position RMSE in contact within 2 % + 0.01 µm,
//! force RMSE within 4 % + 0.01 N, position RMSE in free motion within 50 % + 0.1 µm, both
//! stable. The overall position RMSE is not compared: it mixes the two phases by how many rows
//! each got, and that moves with the start-up and with the periods a loaded host skips (run
//! beside a second demo: −4 % overall; a udp demo under that load skipped 22 % of the slave's
//! periods, the sim driver's none). The
//! free-motion RMSE (0.02–0.08 µm) is set by a few dozen rows: the release from the wall (the
//! error decays from about 1 µm as the stage crosses the wall's position) and, over udp, the
//! replies that miss their budget, so it moves both ways with the host's timing: udp against
//! sim 0.060/0.057, 0.061/0.058, 0.078/0.058 µm here (2026-12-18), 0.017/0.058 µm in one CI run.
//! A broken path (units, stale or lost readings) is off by micrometres. Measured in contact and
//! for the force: within 0.2 % and 0.4 % in the first three of those runs. The udp path adds one period of sensor
//! age and the plant's own clock, so its figures differ more than the sim driver's do.

use std::path::Path;
use std::time::Duration;

use serde_json::Value;
use teleop_common::engage::SlaveMode;
use teleop_common::metrics::Metrics;
use teleop_common::recording::{parse_slave, MasterRecord, SlaveRecord};

use crate::util::{
    assert_none_rejected, bin, free_tcp_port, heavy, json, ok, plant_serve, start,
    start_named_pair, start_pair, teleop, Process,
};

fn s(v: &str) -> String {
    v.to_string()
}

/// slave-node's arguments to drive the rig at `rig` through its udp driver, listening on zenoh
/// endpoint `ep`.
fn udp_slave_args(rig: String, ep: &str, extra: &[&str]) -> Vec<String> {
    let mut args = vec![
        s("--driver"),
        s("udp"),
        s("--rig"),
        rig,
        s("--listen"),
        s(ep),
        // The plant servers here are the built-in stage: its start-up model is the right one.
        s("--allow-uncalibrated"),
    ];
    args.extend(extra.iter().map(|a| s(a)));
    args
}

/// Waits (up to a minute) until the slave's recording holds more than `rows` engaged rows.
fn wait_engaged_rows(csv: &Path, rows: usize) {
    let engaged = (0..600).any(|_| {
        std::thread::sleep(Duration::from_millis(100));
        std::fs::read_to_string(csv)
            .ok()
            .and_then(|t| parse_slave(&t).ok())
            .is_some_and(|r| {
                r.iter()
                    .filter(|r| r.mode == SlaveMode::Engaged.code())
                    .count()
                    > rows
            })
    });
    assert!(engaged, "the slave never engaged");
}

fn close(got: f64, want: f64, rel: f64, abs: f64) -> bool {
    (got - want).abs() <= rel * want.abs() + abs
}

fn demo(dir: &Path, name: &str, driver: &str) -> Value {
    let out = std::env::var("TELEOP_KEEP_RUNS")
        .map(|d| format!("{d}/{name}"))
        .unwrap_or_else(|_| dir.join(name).display().to_string());
    json(&teleop(
        dir,
        &[
            "demo",
            "--json",
            "--driver",
            driver,
            "--delay",
            "0.1,0.1",
            "--duration",
            "15",
            "--output",
            &out,
        ],
    ))
}

#[test]
fn udp_driver_against_plant_servers_matches_the_sim_driver() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let sim = demo(dir.path(), "sim", "sim");
    let udp = demo(dir.path(), "udp", "udp");
    assert_eq!(
        sim["stable"], true,
        "sim driver: {}",
        sim["unstable_reason"]
    );
    // On a loaded CI host the rig's reply can miss its budget long enough to send the slave
    // safe once (it aligns again; seen once in a fresh-clone run at 10.3 s of 15): the
    // yardstick then refuses the run by name, and every other check must still hold.
    assert!(
        crate::util::stable_but_for_its_own_safe_entry(&udp),
        "udp driver: {}",
        udp["unstable_reason"]
    );
    let f = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    let mut off = Vec::new();
    for (k, rel, abs) in [
        ("position_rmse_contact_um", 0.02, 0.01),
        ("position_rmse_free_um", 0.50, 0.1),
        ("force_rmse_n", 0.04, 0.01),
    ] {
        eprintln!(
            "{k}: udp {} vs sim {} ({:+.2} %)",
            udp[k],
            sim[k],
            100.0 * (f(&udp, k) / f(&sim, k) - 1.0)
        );
        if !close(f(&udp, k), f(&sim, k), rel, abs) {
            off.push(format!("{k}: udp {} vs sim {}", udp[k], sim[k]));
        }
    }
    let skipped = |v: &Value| v["slave"]["skipped_periods"].clone();
    assert!(
        off.is_empty(),
        "{} (slave periods skipped: udp {}, sim {})",
        off.join("; "),
        skipped(&udp),
        skipped(&sim)
    );
    // Both plants really ran as separate processes behind the drivers. (On a busy 2-core
    // machine a tenth of the slave's replies miss their 60 µs budget; the node reuses the
    // previous reading then, which is what the tolerance above absorbs.)
    for side in ["master", "slave"] {
        let d = &udp[side]["driver_stats"];
        let (cmds, replies) = (
            d["commands"].as_f64().unwrap(),
            d["replies"].as_f64().unwrap(),
        );
        assert!(
            replies > 0.5 * cmds,
            "{side}: {replies} replies to {cmds} commands"
        );
        let keys = [
            "bad_length",
            "bad_version",
            "bad_kind",
            "non_finite",
            "out_of_range",
            "wrong_sender",
        ];
        assert_none_rejected(d, &keys, &format!("{side}'s driver"));
    }
}

/// The slave node itself is frozen (SIGSTOP) for 2 s while engaged on the udp driver, whose
/// loop then runs one tick covering the gap: the stage must not move on resume. That tick once
/// stepped the controller over 2 s, and the voltage jumped 3 V in one command and the stage ran
/// 12 µm from where it was held, in the safe state.
#[test]
fn a_frozen_slave_on_the_udp_driver_resumes_without_a_jump() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (_slave_plant, slave_rig) = plant_serve(
        d,
        "plant-slave",
        &["--role", "slave", "--scenario", "free-motion"],
    );
    let ep = format!("tcp/127.0.0.1:{}", free_tcp_port());
    let slave_args = udp_slave_args(
        slave_rig,
        &ep,
        &[
            "--record",
            "slave.csv",
            "--delay",
            "0,0",
            "--scenario",
            "free-motion",
        ],
    );
    let (mut slave, mut master) = start_pair(
        d,
        &slave_args,
        &[
            s("--connect"),
            ep,
            s("--duration"),
            s("10"),
            s("--delay"),
            s("0,0"),
            s("--scenario"),
            s("free-motion"),
        ],
    );
    wait_engaged_rows(&d.join("slave.csv"), 2000);
    slave.signal(libc::SIGSTOP);
    std::thread::sleep(Duration::from_secs(2));
    slave.signal(libc::SIGCONT);
    assert!(master
        .wait(Duration::from_secs(120))
        .expect("exits in time")
        .success());
    let status = slave.stop(Duration::from_secs(15)).expect("slave exits");
    assert!(status.success(), "slave-node after SIGTERM: {status}");

    let rows = parse_slave(&std::fs::read_to_string(d.join("slave.csv")).unwrap()).unwrap();
    // The freeze: the longest step of the recording's clock.
    let gap = (1..rows.len())
        .max_by(|&a, &b| {
            let step = |i: usize| rows[i].t_s - rows[i - 1].t_s;
            step(a).total_cmp(&step(b))
        })
        .unwrap();
    let (before, after) = (&rows[gap - 1], &rows[gap]);
    assert!(
        after.t_s - before.t_s > 1.5,
        "no 2 s gap in the recording ({} s)",
        after.t_s - before.t_s
    );
    // Until it engages again: each row within the safe slew (0.2 V a 1 ms row), the stage
    // where it was (the master's stream went stale during the freeze: safe, held).
    let back = rows[gap..]
        .iter()
        .position(|r| r.mode == SlaveMode::Engaged.code())
        .map_or(rows.len(), |i| gap + i);
    let mut worst = (0.0_f64, 0.0_f64);
    let mut prev = before;
    for r in &rows[gap..back] {
        worst.0 = worst.0.max((r.voltage_v - prev.voltage_v).abs());
        if r.mode == SlaveMode::Safe.code() {
            worst.1 = worst.1.max((r.x_s_um - before.x_s_um).abs());
        }
        prev = r;
    }
    eprintln!(
        "after the freeze: largest voltage step {:.3} V a row, stage moved up to {:.3} µm while safe, {} rows to re-engage",
        worst.0,
        worst.1,
        back - gap
    );
    assert!(
        worst.0 <= 0.2 + 1e-9,
        "voltage stepped {} V in a row",
        worst.0
    );
    assert!(worst.1 <= 1.0, "the stage ran {} µm while held", worst.1);
    assert!(back < rows.len(), "never re-engaged");
}

/// The slave's plant process is frozen (SIGSTOP) for half a second mid-run: the node reuses
/// the last reading for `max_missed_periods`, then holds its voltage in the safe state; when
/// the plant answers again (SIGCONT) it re-aligns and engages without a jump.
#[test]
fn a_rig_that_stops_answering_sends_the_slave_safe_and_it_realigns() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let plant = |role: &str| {
        plant_serve(
            d,
            &format!("plant-{role}"),
            &["--role", role, "--scenario", "free-motion"],
        )
    };
    let (slave_plant, slave_rig) = plant("slave");
    let (mut master_plant, master_rig) = plant("master");
    let port = free_tcp_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let slave_args = udp_slave_args(
        slave_rig,
        &ep,
        &[
            "--record",
            "slave.csv",
            "--delay",
            "0,0",
            "--scenario",
            "free-motion",
        ],
    );
    let (mut slave, mut master) = start_pair(
        d,
        &slave_args,
        &[
            s("--driver"),
            s("udp"),
            s("--rig"),
            master_rig,
            s("--allow-uncalibrated"),
            s("--connect"),
            ep,
            s("--duration"),
            s("10"),
            s("--delay"),
            s("0,0"),
            s("--scenario"),
            s("free-motion"),
        ],
    );
    // Freeze the stage's rig once the slave has been engaged for a while.
    wait_engaged_rows(&d.join("slave.csv"), 3000);
    let pid = slave_plant.id().to_string();
    assert!(std::process::Command::new("kill")
        .args(["-STOP", &pid])
        .status()
        .unwrap()
        .success());
    std::thread::sleep(Duration::from_millis(500));
    assert!(std::process::Command::new("kill")
        .args(["-CONT", &pid])
        .status()
        .unwrap()
        .success());
    assert!(master
        .wait(Duration::from_secs(120))
        .expect("exits in time")
        .success());
    // The device holds a command's torque until the next: the master's last is none.
    master_plant.stop(Duration::from_secs(10));
    let device = master_plant
        .wait_line("PLANT SUMMARY ", Duration::from_secs(5))
        .unwrap();
    assert_eq!(
        (
            device["last_torque_n_m"].as_f64(),
            device["last_engaged"].as_bool()
        ),
        (Some(0.0), Some(false)),
        "the handle was left with {device}"
    );
    let status = slave.stop(Duration::from_secs(15)).expect("slave exits");
    assert!(status.success(), "slave-node after SIGTERM: {status}");
    let summary = slave
        .wait_line("SLAVE SUMMARY ", Duration::from_secs(5))
        .unwrap();
    assert!(
        summary["hardware_losses"].as_u64().unwrap() >= 1,
        "{summary}"
    );
    // A period without an answer is not an allocation either (its error was a formatted
    // string once: one allocation per missed period).
    let missed = summary["missed_readings"].as_u64().unwrap_or(0);
    let allocating = summary["allocations"]["ticks"].as_u64().unwrap_or(u64::MAX);
    assert!(
        missed >= 100 && allocating <= 20,
        "{allocating} allocating ticks, {missed} missed readings: {summary}"
    );

    // The node went safe after exactly `max_missed_periods` (100) periods without an answer.
    let log = std::fs::read_to_string(d.join("slave.log")).unwrap();
    assert!(log.contains("has not answered for 101 periods"), "{log}");
    assert!(log.contains("answers again"), "{log}");

    let rows = parse_slave(&std::fs::read_to_string(d.join("slave.csv")).unwrap()).unwrap();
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
    // The outage is the longest stretch of safe rows (a busy machine may add short ones).
    let mut best = (0, 0);
    let mut i = 0;
    while i < rows.len() {
        if rows[i].mode == safe {
            let j = (i..rows.len())
                .find(|&j| rows[j].mode != safe)
                .unwrap_or(rows.len());
            if j - i > best.1 - best.0 {
                best = (i, j);
            }
            i = j;
        } else {
            i += 1;
        }
    }
    let first_safe = best.0;
    assert!(first_safe > 0, "never safe");
    let back = rows[first_safe..]
        .iter()
        .position(|r| r.mode == engaged)
        .expect("never re-engaged")
        + first_safe;
    assert!(
        rows[first_safe..back].iter().any(|r| r.mode == aligning),
        "re-engaged without aligning"
    );
    let held: Vec<_> = rows[first_safe..back]
        .iter()
        .take_while(|r| r.mode == safe)
        .collect();
    assert!(
        held.len() >= 300,
        "safe for only {} rows of a 500 ms outage",
        held.len()
    );
    for w in held.windows(2) {
        assert!(
            (w[1].voltage_v - w[0].voltage_v).abs() <= 0.2 + 1e-9,
            "voltage not slew-limited while safe"
        );
        assert!((0.0..=100.0).contains(&w[1].voltage_v));
    }
    for w in rows[back.saturating_sub(20)..(back + 50).min(rows.len())].windows(2) {
        assert!(
            (w[1].voltage_v - w[0].voltage_v).abs() < 1.0,
            "voltage jumped at re-engagement"
        );
    }
}

#[test]
fn python_rig_example_drives_the_slave_node() {
    let _g = heavy();
    if std::process::Command::new("python3")
        .arg("--version")
        .output()
        .map(|o| !o.status.success())
        .unwrap_or(true)
    {
        crate::prerequisite::skip(
            "python",
            "python_rig_example_drives_the_slave_node",
            "python3 is not installed",
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/rig_toy.py");
    let mut rig = start(
        d,
        "rig",
        &[],
        Path::new("python3"),
        &[
            script.display().to_string(),
            s("--listen"),
            s("127.0.0.1:0"),
        ],
    );
    let addr = rig
        .wait_line("RIG READY ", Duration::from_secs(20))
        .unwrap()["listen"]
        .as_str()
        .unwrap()
        .to_string();
    let ep = format!("tcp/127.0.0.1:{}", free_tcp_port());
    let mut slave = start(
        d,
        "slave",
        &[],
        &bin("slave-node"),
        &udp_slave_args(addr, &ep, &[]),
    );
    // No master: the slave's --duration would count from an engagement that never comes, so
    // 3 s of its loop against the rig, then the normal stop.
    slave
        .wait_line("SLAVE READY ", Duration::from_secs(60))
        .unwrap_or_else(|e| panic!("{e}"));
    std::thread::sleep(Duration::from_secs(3));
    let status = slave.stop(Duration::from_secs(60)).expect("exits in time");
    assert!(
        status.success(),
        "slave-node failed with the Python rig ({status}); its log:\n{}",
        crate::util::log_tail(slave.log(), 40)
    );
    let summary = slave
        .wait_line("SLAVE SUMMARY ", Duration::from_secs(5))
        .unwrap();
    let status = rig.stop(Duration::from_secs(15)).expect("the rig exits");
    assert!(status.success(), "rig_toy.py after SIGTERM: {status}");
    let rig_summary = rig
        .wait_line("RIG SUMMARY ", Duration::from_secs(5))
        .unwrap();
    let d = &summary["driver_stats"];
    let count = |k: &str| d[k].as_u64().unwrap_or_else(|| panic!("no {k}: {d}"));
    let (cmds, replies, missing) = (count("commands"), count("replies"), count("missing"));
    // The share answered within the 60 us budget is how fast Python runs on the host (from
    // 40 % in a CI run on a slow host to all of them): the example's part is that its answers
    // drive the loop, every command accounted for, none of its packets refused.
    assert!(cmds > 10_000 && replies >= 2_000, "{d}");
    assert_eq!(
        replies + missing,
        cmds,
        "every command answered in time or missing: {d}"
    );
    assert_eq!(rig_summary["rejected"], 0, "{rig_summary}");
    assert!(
        rig_summary["probes"].as_u64().unwrap() >= 1,
        "the node probes before driving"
    );
}

#[test]
fn plant_serve_rejects_bad_flags() {
    let _g = crate::util::cpu_bound(); // short, but it starts processes
    let dir = tempfile::tempdir().unwrap();
    crate::util::bad_input(
        &teleop(
            dir.path(),
            &["plant", "serve", "--role", "slave", "--listen", "nonsense"],
        ),
        "--listen",
    );
    crate::util::bad_input(
        &teleop(
            dir.path(),
            &[
                "plant",
                "serve",
                "--role",
                "cook",
                "--listen",
                "127.0.0.1:0",
            ],
        ),
        "--role",
    );
    // The stage flags describe the slave's stage, and must describe a valid one.
    crate::util::bad_input(
        &teleop(
            dir.path(),
            &[
                "plant",
                "serve",
                "--role",
                "master",
                "--listen",
                "127.0.0.1:0",
                "--gain",
                "1.2",
            ],
        ),
        "--role slave",
    );
    // Every flag is checked before the READY line: a supervisor waiting for it is never told
    // the plant is up when it is about to exit.
    for flag in ["--resonance=0", "--garbage-from=-1", "--garbage-for=nan"] {
        let out = teleop(
            dir.path(),
            &[
                "plant",
                "serve",
                "--role",
                "slave",
                "--listen",
                "127.0.0.1:0",
                flag,
            ],
        );
        crate::util::bad_input(&out, &flag[2..flag.find('=').unwrap()]);
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(!stdout.contains("READY"), "{flag}: {stdout}");
    }
    // --hand-off takes the operator's hand off the master's handle.
    crate::util::bad_input(
        &teleop(
            dir.path(),
            &[
                "plant",
                "serve",
                "--role",
                "slave",
                "--listen",
                "127.0.0.1:0",
                "--hand-off",
            ],
        ),
        "--role master",
    );
}

/// A node on the udp driver with no model of the rig's own plant refuses to start (exit 2, one
/// line naming what to do) before it opens a socket; `--allow-uncalibrated` is the escape
/// (used by the tests above, whose rigs are the built-in plants).
#[test]
fn a_node_on_the_udp_driver_without_a_model_refuses_to_start() {
    let _g = crate::util::cpu_bound(); // short, but it starts processes
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, args: &[&str]| {
        std::process::Command::new(bin(name))
            .args(args)
            .current_dir(dir.path())
            .output()
            .unwrap()
    };
    // A rig address nobody serves: the refusal comes before any packet is sent.
    let rig = ["--driver", "udp", "--rig", "127.0.0.1:9", "--duration", "1"];
    let err = crate::util::bad_input(&run("slave-node", &rig), "--calibration CAL.json");
    assert!(
        err.contains("--allow-uncalibrated")
            && err.contains("teleop calibrate")
            && err.contains("--model MODEL.json"),
        "{err}"
    );
    // A calibration file that is not one: one line naming the file and the field.
    std::fs::write(
        dir.path().join("bad.json"),
        r#"{"format":"teleop-calibration","version":1,"slave":{"rig":"x"}}"#,
    )
    .unwrap();
    let mut with = rig.to_vec();
    with.extend(["--calibration", "bad.json"]);
    let err = crate::util::bad_input(&run("slave-node", &with), "bad.json");
    assert!(err.contains("amplifier_range_v"), "{err}");
    let err = crate::util::bad_input(&run("master-node", &rig), "--allow-uncalibrated");
    assert!(
        err.contains("teleop calibrate --role master") && err.contains("--calibration CAL.json"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    let mut with = rig.to_vec();
    with.extend(["--calibration", "bad.json"]);
    let err = crate::util::bad_input(&run("master-node", &with), "bad.json");
    assert!(err.contains("amplifier_range_v"), "{err}");
    // The same refusal when the configuration file selects the driver.
    std::fs::write(
        dir.path().join("udp.toml"),
        "[slave.driver]\nkind = \"udp\"\npeer = \"127.0.0.1:9\"\n",
    )
    .unwrap();
    crate::util::bad_input(
        &run("slave-node", &["--config", "udp.toml", "--duration", "1"]),
        "teleop calibrate",
    );
}

/// An off-nominal stage nobody tuned for (gain 1.3 µm/V, 400 Hz, ζ 0.1, asymmetric
/// Bouc–Wen) served by `teleop plant serve`: `teleop calibrate` over UDP finds its gain,
/// resonance and damping (tolerances: mean gain ±5 %, resonance ±3 %, ζ ±20 %, noise within
/// 1–4 nm of the served 2 nm) and writes a calibration whose margins cover 0.5×–2× of the gain;
/// `teleop stability --slave --calibration` reports the same margins; then slave-node on the
/// udp driver with `--calibration` and master-node (sim driver), without delay, track free
/// motion and stay stable in contact.
#[test]
fn calibrate_an_off_nominal_stage_over_udp_then_run_the_nodes_with_it() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let plant = |scenario: &str| {
        plant_serve(
            d,
            &format!("plant-{scenario}"),
            &[
                "--role",
                "slave",
                "--scenario",
                scenario,
                "--gain",
                "1.3",
                "--resonance",
                "400",
                "--zeta",
                "0.1",
                "--hysteresis",
                "bouc-wen",
            ],
        )
    };
    let (free_plant, rig) = plant("free-motion");
    let cal = json(&teleop(
        d,
        &[
            "calibrate",
            "--role",
            "slave",
            "--rig",
            &rig,
            "--output",
            "cal.json",
            "--json",
        ],
    ));
    let st = &cal["slave"]["stage"];
    let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    eprintln!(
        "calibrated: gain {} um/V, resonance {} Hz, zeta {}, noise {} um, fit {} %, confidence {}",
        st["gain_um_per_v"],
        st["resonance_hz"],
        st["damping_ratio"],
        st["sensor_noise_um"],
        st["fit_pct"],
        st["confidence"]
    );
    assert!(close(f(&st["gain_um_per_v"]), 1.3, 0.05, 0.0), "{st}");
    assert!(close(f(&st["resonance_hz"]), 400.0, 0.03, 0.0), "{st}");
    assert!(close(f(&st["damping_ratio"]), 0.1, 0.2, 0.0), "{st}");
    assert!((0.001..=0.004).contains(&f(&st["sensor_noise_um"])), "{st}");
    let m = &cal["slave"]["margins"];
    assert!(
        f(&m["gain_margin_low"]) <= 0.5 && f(&m["gain_margin_high"]) >= 2.0,
        "{m}"
    );
    let rows = std::fs::read_to_string(d.join("cal.csv")).unwrap();
    assert!(
        rows.lines().count() > 100_000,
        "the record has every period"
    );
    let stab = json(&teleop(
        d,
        &[
            "stability",
            "--slave",
            "--calibration",
            "cal.json",
            "--json",
        ],
    ));
    // The same analysis (JSON's last-digit rounding moves the bisected edge a little).
    assert!(
        close(
            f(&stab["gain_margin_high"]),
            f(&m["gain_margin_high"]),
            1e-3,
            0.0
        ),
        "{stab}"
    );
    // `teleop demo --calibration` hands a slave calibration to its slave-node (the model comes
    // with the file), as the simulator's comparison run takes it.
    ok(&teleop(
        d,
        &[
            "demo",
            "--insecure",
            "--delay",
            "0,0",
            "--duration",
            "2",
            "--scenario",
            "free-motion",
            "--calibration",
            "cal.json",
            "--output",
            "demo-cal",
        ],
    ));
    let log = std::fs::read_to_string(d.join("demo-cal/slave.log")).unwrap();
    assert!(log.contains("calibration cal.json: m̂"), "{log}");

    let run = |rig: &str, scenario: &str| {
        let port = free_tcp_port();
        let ep = format!("tcp/127.0.0.1:{port}");
        let slave_csv = format!("slave-{scenario}.csv");
        let master_csv = format!("master-{scenario}.csv");
        let (slave, master) = start_named_pair(
            d,
            [&format!("slave-{scenario}"), &format!("master-{scenario}")],
            &[
                "--driver",
                "udp",
                "--rig",
                rig,
                "--calibration",
                "cal.json",
                "--listen",
                &ep,
                "--record",
                &slave_csv,
                "--delay",
                "0,0",
                "--scenario",
                scenario,
            ],
            &[
                "--connect",
                &ep,
                "--duration",
                "20",
                "--delay",
                "0,0",
                "--scenario",
                scenario,
                "--record",
                &master_csv,
            ],
        );
        let (s, mm) = finish_and_read(d, (slave, &slave_csv), (master, &master_csv));
        // Shown only if the test fails: why the slave left engagement, if it did.
        let log =
            std::fs::read_to_string(d.join(format!("slave-{scenario}.log"))).unwrap_or_default();
        let said: Vec<&str> = log
            .lines()
            .filter(|l| l.contains("WARN") || l.contains("ERROR"))
            .collect();
        eprintln!("slave-{scenario}.log warns:\n{}", said.join("\n"));
        let wall = (scenario == "contact").then_some(
            teleop_common::config::Config::default()
                .environment
                .contact_position_um,
        );
        teleop_common::sim::metrics_of(
            &s,
            &mm,
            wall,
            teleop_common::metrics::StabilityLimits::default(),
        )
    };
    let free = run(&rig, "free-motion");
    drop(free_plant);
    eprintln!(
        "free motion: RMSE {:.4} um, max {:.3} um, chattering {:.1} V/s, stable {}",
        free.position_rmse_um, free.position_max_error_um, free.chattering_v_per_s, free.stable
    );
    let (_contact_plant, rig_contact) = plant("contact");
    let contact = run(&rig_contact, "contact");
    eprintln!(
        "contact: RMSE {:.4} um (free part {:?}, contact part {:?}), stable {} {:?}",
        contact.position_rmse_um,
        contact.position_rmse_free_um,
        contact.position_rmse_contact_um,
        contact.stable,
        contact.unstable_reason
    );
    assert!(free.stable, "{:?}", free.unstable_reason);
    assert!(contact.stable, "{:?}", contact.unstable_reason);
    assert!(free.engaged_s > 10.0, "engaged {} s", free.engaged_s);
    assert!(
        free.position_rmse_um <= 0.05,
        "free-motion RMSE {} um",
        free.position_rmse_um
    );
    // The in-process result for the same stage and calibration: the simulator on the stage
    // `plant serve` served (its `StageVariant`), with the calibration applied as slave-node
    // applies it and the udp driver's period of sensor age, free motion without delay. The
    // processes agree with it within 2× + 0.01 µm of RMSE (their loop misses deadlines on a
    // shared host; the simulator's does not) and both are stable.
    let inproc = {
        use teleop_common::calibration::CalibrationFile;
        use teleop_common::controller::FeedforwardModel;
        use teleop_common::plant::{Scenario, StageVariant, VariantHysteresis};
        use teleop_common::sim::{self, SimOptions};
        let mut cfg = teleop_common::config::Config::default();
        cfg.slave.stage = cfg
            .slave
            .stage
            .with_variant(&StageVariant {
                gain_um_per_v: Some(1.3),
                resonance_hz: Some(400.0),
                zeta: Some(0.1),
                hysteresis: Some(VariantHysteresis::BoucWen),
                sensor_noise_um: None,
            })
            .unwrap();
        let file =
            CalibrationFile::from_json(&std::fs::read_to_string(d.join("cal.json")).unwrap())
                .unwrap();
        let c = file.slave().unwrap();
        c.apply(&mut cfg.slave.nominal, &mut cfg.slave.control);
        cfg.teleop.t1_s = 0.0;
        cfg.teleop.t2_s = 0.0;
        let opts = SimOptions {
            scenario: Scenario::FreeMotion,
            duration_s: 20.0,
            sensor_age_periods: 1,
            ..Default::default()
        };
        sim::run(&cfg, FeedforwardModel::Pi(c.model().unwrap()), &opts)
            .unwrap()
            .metrics
    };
    eprintln!(
        "in-process, same stage and calibration: free-motion RMSE {:.4} um, max {:.3} um, chattering {:.1} V/s, stable {}",
        inproc.position_rmse_um, inproc.position_max_error_um, inproc.chattering_v_per_s, inproc.stable
    );
    assert!(inproc.stable, "{:?}", inproc.unstable_reason);
    assert!(
        free.position_rmse_um <= 2.0 * inproc.position_rmse_um + 0.01,
        "processes {} um against in-process {} um",
        free.position_rmse_um,
        inproc.position_rmse_um
    );
}

/// Asserts that `teleop calibrate` (its output `out`) aborted: exit 1, its last stderr line
/// says `aborted` and each of `says`, and of `stem`.json and `stem`.csv in `d` only the
/// record was written.
fn assert_calibration_aborted(d: &Path, out: &std::process::Output, stem: &str, says: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    let last = err.trim().lines().last().unwrap_or_default().to_string();
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        last.contains("aborted") && says.iter().all(|s| last.contains(s)),
        "{last}"
    );
    assert!(
        !d.join(format!("{stem}.json")).exists(),
        "no calibration from an aborted run"
    );
    assert!(d.join(format!("{stem}.csv")).exists(), "the record is kept");
}

/// The udp driver's parameters for probing the rig at `rig` after an abort: 20 ms of reply
/// budget (not the control loop's 60 µs), so that a slow answer on a loaded host still counts.
fn probe_params(rig: &str) -> teleop_common::driver::DriverParams {
    teleop_common::driver::DriverParams {
        peer: rig.to_string(),
        bind: "127.0.0.1:0".into(),
        reply_budget_us: 20_000,
        ..Default::default()
    }
}

/// `teleop calibrate` stops safely: a stage that reads outside the configured position limits
/// aborts the experiment (exit 1, one line saying why), the voltage is ramped down to rest
/// (a probe afterwards finds the amplifier at 0 V), and the record is kept; `--dry-run` prints
/// the plan without a rig, for either role.
#[test]
fn calibrate_aborts_outside_the_limits_and_ramps_the_voltage_down() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (_plant, rig) = plant_serve(
        d,
        "plant",
        &["--role", "slave", "--scenario", "free-motion"],
    );
    std::fs::write(
        d.join("limits.toml"),
        "[calibration]\nposition_max_um = 20.0\n",
    )
    .unwrap();
    let out = teleop(
        d,
        &[
            "calibrate",
            "--role",
            "slave",
            "--rig",
            &rig,
            "--output",
            "cal.json",
            "--config",
            "limits.toml",
        ],
    );
    assert_calibration_aborted(d, &out, "cal", &["position_max_um", "ramped down"]);
    // The amplifier is back at rest.
    let mut probe =
        teleop_link::udp_driver::UdpSlaveDriver::open(&probe_params(&rig), (0.0, 100.0), 1e-4)
            .unwrap();
    let (_, v) = probe.probe(100).unwrap();
    assert!(v.abs() < 1e-9, "amplifier at {v} V after the abort");

    let plan = crate::util::ok(&teleop(d, &["calibrate", "--role", "slave", "--dry-run"]));
    assert!(
        plan.contains("sawtooth") && plan.contains("small-signal PRBS"),
        "{plan}"
    );
    let plan = crate::util::ok(&teleop(d, &["calibrate", "--role", "master", "--dry-run"]));
    assert!(
        plan.contains("torque PRBS") && plan.contains("26.0 s"),
        "{plan}"
    );
    // With --json, the same plans as one object each.
    for (role, kind, duration_s) in [
        ("slave", "small-signal PRBS", None),
        ("master", "torque PRBS", Some(26.0)),
    ] {
        let out = crate::util::ok(&teleop(
            d,
            &["calibrate", "--role", role, "--dry-run", "--json"],
        ));
        let v: serde_json::Value =
            serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"));
        let phases = v["phases"].as_array().unwrap();
        assert!(phases.iter().any(|p| p["kind"] == kind), "{v}");
        let total = v["duration_s"].as_f64().unwrap();
        let last = phases.last().unwrap();
        let end = last["start_s"].as_f64().unwrap() + last["duration_s"].as_f64().unwrap();
        assert!((end - total).abs() < 1e-6, "{v}");
        if let Some(want) = duration_s {
            assert!((total - want).abs() < 0.05, "{v}");
        }
        assert_eq!(v["role"], role);
    }
}

/// Waits up to 120 s for the master's task to end, stops the slave (15 s), then reads both
/// recordings (`slave_csv`, `master_csv` in `d`): how the runs on a calibrated rig end.
fn finish_and_read(
    d: &Path,
    (mut slave, slave_csv): (Process, &str),
    (mut master, master_csv): (Process, &str),
) -> (Vec<SlaveRecord>, Vec<MasterRecord>) {
    assert!(master
        .wait(Duration::from_secs(120))
        .expect("exits in time")
        .success());
    assert!(slave.stop(Duration::from_secs(15)).unwrap().success());
    let s = parse_slave(&std::fs::read_to_string(d.join(slave_csv)).unwrap()).unwrap();
    let m = teleop_common::recording::parse_master(
        &std::fs::read_to_string(d.join(master_csv)).unwrap(),
    )
    .unwrap();
    (s, m)
}

/// Runs master-node on the udp driver against a fresh master rig (`teleop plant serve --role
/// master`, `device.toml`'s device with the simulated operator in the contact task) and
/// slave-node on the sim driver, no delay, 20 s of task; `extra` is `--calibration CAL` or `--allow-uncalibrated`. The metrics of the
/// recordings, with the force rendering error against the configured desired impedance.
fn master_on_a_rig(d: &Path, name: &str, extra: &[&str]) -> Metrics {
    // A rig of its own: the operator's task runs once per rig.
    let (_rig, rig) = plant_serve(
        d,
        &format!("device-{name}"),
        &[
            "--role",
            "master",
            "--scenario",
            "contact",
            "--config",
            "device.toml",
        ],
    );
    let rig = rig.as_str();
    let port = free_tcp_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let slave_csv = format!("slave-{name}.csv");
    let master_csv = format!("master-{name}.csv");
    let mut args = vec![
        "--driver",
        "udp",
        "--rig",
        rig,
        "--connect",
        &ep,
        "--duration",
        "20",
        "--delay",
        "0,0",
        "--record",
        &master_csv,
    ];
    args.extend_from_slice(extra);
    let (slave, master) = start_named_pair(
        d,
        [&format!("slave-{name}"), &format!("master-{name}")],
        &[
            "--listen",
            &ep,
            "--record",
            &slave_csv,
            "--delay",
            "0,0",
            "--scenario",
            "contact",
        ],
        &args,
    );
    let (s, m) = finish_and_read(d, (slave, &slave_csv), (master, &master_csv));
    let cfg = teleop_common::config::Config::default();
    teleop_common::sim::metrics_of_config(
        &cfg,
        &s,
        &m,
        Some(cfg.environment.contact_position_um),
        teleop_common::metrics::StabilityLimits::default(),
    )
}

/// A master device nobody tuned for (inertia +25 %, friction +50 %, spring −20 % of
/// `[master.nominal]`) served by `teleop plant serve --role master --hand-off`: `teleop
/// calibrate --role master` over UDP finds Ĵ, b̂, k̂ within 5 % each and writes a master
/// calibration (slave-node refuses it); then master-node on the udp driver against that
/// device (with the operator's hand, contact task) and a slave node: with the calibration the
/// force it renders with the handle held in contact is within a quarter of the error it
/// renders with `--allow-uncalibrated` (the nominal model), both stable.
#[test]
fn calibrate_an_off_nominal_master_over_udp_then_render_force_with_it() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(
        d.join("device.toml"),
        "[master.device]\ninertia_kg_m2 = 0.00025\ndamping_n_m_s_per_rad = 0.0015\nstiffness_n_m_per_rad = 0.008\n",
    )
    .unwrap();
    let (bench, rig) = plant_serve(
        d,
        "bench",
        &["--role", "master", "--hand-off", "--config", "device.toml"],
    );
    let started = std::time::Instant::now();
    let out = teleop(
        d,
        &[
            "calibrate",
            "--role",
            "master",
            "--rig",
            &rig,
            "--output",
            "mcal.json",
            "--json",
        ],
    );
    let took_s = started.elapsed().as_secs_f64();
    let cal = json(&out);
    drop(bench);
    let dev = &cal["master"]["device"];
    let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    eprintln!(
        "calibrated in {took_s:.1} s: J {} kg m2, b {} N m s/rad, k {} N m/rad, fit {} %, VAF {} %, confidence {}, spreads {} {} {} %, load cell noise {} N",
        dev["inertia_kg_m2"],
        dev["damping_n_m_s_per_rad"],
        dev["stiffness_n_m_per_rad"],
        dev["fit_pct"],
        dev["vaf_pct"],
        dev["confidence"],
        dev["inertia_spread_pct"],
        dev["damping_spread_pct"],
        dev["stiffness_spread_pct"],
        dev["force_noise_n"]
    );
    let n = &cal["master"]["nominal"];
    assert!(close(f(&n["inertia_kg_m2"]), 2.5e-4, 0.05, 0.0), "{dev}");
    assert!(
        close(f(&n["damping_n_m_s_per_rad"]), 1.5e-3, 0.05, 0.0),
        "{dev}"
    );
    assert!(
        close(f(&n["stiffness_n_m_per_rad"]), 8e-3, 0.05, 0.0),
        "{dev}"
    );
    assert_eq!(f(&n["lever_arm_m"]), 0.1);
    assert!((0.001..=0.004).contains(&f(&dev["force_noise_n"])), "{dev}");
    assert!(took_s < 60.0, "{took_s} s");
    let rows = std::fs::read_to_string(d.join("mcal.csv")).unwrap();
    assert!(rows.lines().count() > 25_000, "the record has every period");
    // The wrong role's file is refused by the slave, naming it.
    let err = crate::util::bad_input(
        &std::process::Command::new(bin("slave-node"))
            .args(["--calibration", "mcal.json", "--duration", "1"])
            .current_dir(d)
            .output()
            .unwrap(),
        "mcal.json",
    );
    assert!(err.contains("master calibration"), "{err}");

    // The same device with the operator's hand on it, in the contact task.
    let calibrated = master_on_a_rig(d, "calibrated", &["--calibration", "mcal.json"]);
    let nominal = master_on_a_rig(d, "nominal", &["--allow-uncalibrated"]);
    let held = |m: &Metrics| m.force_rendering_error_held_n.unwrap_or(f64::NAN);
    eprintln!(
        "force rendering error, handle held in contact: calibrated {:.4} N, uncalibrated {:.4} N; in contact: {:?} N, {:?} N; reflected force RMS {:?} N",
        held(&calibrated),
        held(&nominal),
        calibrated.force_rendering_error_n,
        nominal.force_rendering_error_n,
        nominal.reflected_force_rms_contact_n
    );
    assert!(calibrated.stable, "{:?}", calibrated.unstable_reason);
    assert!(nominal.stable, "{:?}", nominal.unstable_reason);
    assert!(held(&nominal) > 0.3, "{nominal:?}");
    assert!(held(&calibrated) < 0.25 * held(&nominal), "{calibrated:?}");
}

/// `teleop calibrate --role master` stops safely: a handle that turns past the configured
/// angle limit aborts the experiment (exit 1, one line saying why and that the torque was
/// ramped to 0), nothing is written but the record, and the device is back at rest on its
/// spring (a probe 3 s later finds it at θ ≈ 0, where a held torque would keep it off); a rig
/// that does not answer fails the same way before any torque.
#[test]
fn calibrate_master_aborts_past_the_angle_limit_and_ramps_the_torque_to_zero() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (_bench, rig) = plant_serve(d, "bench", &["--role", "master", "--hand-off"]);
    std::fs::write(
        d.join("limits.toml"),
        "[calibration.master]\nangle_limit_rad = 0.05\n",
    )
    .unwrap();
    let args = |rig: &str| {
        vec![
            "calibrate".to_string(),
            "--role".into(),
            "master".into(),
            "--rig".into(),
            rig.to_string(),
            "--output".into(),
            "mcal.json".into(),
            "--config".into(),
            "limits.toml".into(),
        ]
    };
    let a = args(&rig);
    let out = teleop(d, &a.iter().map(String::as_str).collect::<Vec<_>>());
    assert_calibration_aborted(d, &out, "mcal", &["angle_limit_rad", "torque ramped to 0"]);
    std::thread::sleep(Duration::from_secs(3));
    let mut probe =
        teleop_link::udp_driver::UdpMasterDriver::open(&probe_params(&rig), 1e-3, 1.0, 0.0)
            .unwrap();
    let s = probe.probe(100).unwrap();
    // A torque of 0.002 N·m left on would hold the handle at 0.002/0.009 = 0.22 rad.
    assert!(
        s.theta_rad.abs() < 0.01,
        "handle at {} rad after the abort",
        s.theta_rad
    );

    let a = args("127.0.0.1:9");
    let out = teleop(d, &a.iter().map(String::as_str).collect::<Vec<_>>());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("does not answer"), "{err}");
    assert!(!d.join("mcal.json").exists());
}

/// A node asked to stop while it waits for a silent rig stops then, not after its thousand
/// probes (ten seconds): SIGTERM ends the wait with a line saying so.
#[test]
fn a_node_waiting_for_its_rig_stops_when_told() {
    let _g = crate::util::cpu_bound(); // short, but it starts processes
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    for node in ["master-node", "slave-node"] {
        let args = [
            "--driver",
            "udp",
            "--rig",
            "127.0.0.1:9",
            "--allow-uncalibrated",
            "--duration",
            "30",
        ];
        let mut p = crate::util::start(d, node, &[], &bin(node), &args);
        // Until it is probing (its log says so), then the signal.
        let log = p.log().to_path_buf();
        let t0 = std::time::Instant::now();
        while !std::fs::read_to_string(&log)
            .unwrap_or_default()
            .contains("waiting for the rig")
        {
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "{node} never probed"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        let asked = std::time::Instant::now();
        let status = p.stop(Duration::from_secs(8)).expect("exits");
        let took = asked.elapsed();
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        assert!(
            took < Duration::from_secs(3),
            "{node} took {took:?} to stop ({status}): {text}"
        );
        assert!(
            text.contains("stopped while waiting for the rig at 127.0.0.1:9"),
            "{node}: {text}"
        );
    }
}

/// `teleop plant serve` serves one node: a valid command from a second address is dropped
/// unanswered and counted (`rejected_sender`), so is a replayed older sequence number
/// (`rejected_stale`), neither reaches the plant; once the first node has been silent for the
/// plant's `PEER_IDLE`, another (a restarted node, counting from 1 again) is served.
#[test]
fn plant_serve_serves_one_peer_and_drops_other_senders_and_stale_commands() {
    use std::net::UdpSocket;
    use teleop_common::hil_packet::{
        SlaveCommandPacket, SlaveSensorPacket, FLAG_PROBE, SLAVE_COMMAND_LEN,
    };
    let _g = crate::util::cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (mut plant, rig) = plant_serve(
        d,
        "plant",
        &["--role", "slave", "--scenario", "free-motion"],
    );
    let node = |wait_ms: u64| {
        let s = UdpSocket::bind("127.0.0.1:0").unwrap();
        s.set_read_timeout(Some(Duration::from_millis(wait_ms)))
            .unwrap();
        s
    };
    // The answer to one command, or None when none comes within the socket's timeout.
    let send = |s: &UdpSocket, seq: u64, voltage_v: f64, flags: u8| {
        let mut b = [0u8; SLAVE_COMMAND_LEN];
        SlaveCommandPacket {
            flags,
            seq,
            node_time_ns: 0,
            voltage_v,
            period_s: 1e-4,
        }
        .encode(&mut b);
        s.send_to(&b, &rig).unwrap();
        let mut r = [0u8; 128];
        let (n, _) = s.recv_from(&mut r).ok()?;
        Some(SlaveSensorPacket::decode(&r[..n]).unwrap())
    };
    let a = node(2000);
    let b = node(300);
    assert_eq!(send(&a, 1, 60.0, 0).unwrap().applied_v, 60.0);
    assert!(
        send(&b, 1, 5.0, 0).is_none(),
        "a second sender is not answered"
    );
    let p = send(&a, 2, 0.0, FLAG_PROBE).unwrap();
    assert_eq!(p.applied_v, 60.0, "the second sender's 5 V was not applied");
    assert_eq!(send(&a, 3, 10.0, 0).unwrap().applied_v, 10.0);
    // A replay of an older sequence number (from the peer's own address) is not answered...
    let mut old = [0u8; SLAVE_COMMAND_LEN];
    SlaveCommandPacket {
        flags: 0,
        seq: 2,
        node_time_ns: 0,
        voltage_v: 90.0,
        period_s: 1e-4,
    }
    .encode(&mut old);
    a.send_to(&old, &rig).unwrap();
    // ...and not applied: the next probe finds 10 V held.
    let p = send(&a, 4, 0.0, FLAG_PROBE).unwrap();
    assert_eq!(
        (p.seq, p.applied_v),
        (4, 10.0),
        "the replayed 90 V was not applied"
    );
    // The first node goes silent: past the idle time a new node (seq from 1) is served.
    std::thread::sleep(teleop_link::plant_server::PEER_IDLE + Duration::from_millis(200));
    let p = send(&b, 1, 0.0, FLAG_PROBE).expect("a new node after the silence is served");
    assert_eq!((p.seq, p.applied_v), (1, 10.0));
    assert_eq!(send(&b, 2, 20.0, 0).unwrap().applied_v, 20.0);
    assert!(
        send(&node(300), 1, 0.0, FLAG_PROBE).is_none(),
        "now the new node is the peer"
    );
    assert!(plant.stop(Duration::from_secs(10)).unwrap().success());
    let c = plant
        .wait_line("PLANT SUMMARY ", Duration::from_secs(5))
        .unwrap();
    assert_eq!(c["rejected_sender"], 2, "{c}");
    assert_eq!(c["rejected_stale"], 1, "{c}");
    assert_eq!(c["peers"], 2, "{c}");
    assert_eq!(c["commands"], 6, "{c}");
    assert_eq!(c["replies"], 6, "{c}");
}

/// A foreign stage 35 % above the gain the shipped controller assumes (380 Hz, ζ 0.10), served
/// by `teleop plant serve`, run uncalibrated while two busy loops starve this 2-core host: the
/// slave either tracks (free-motion error RMS ≤ 0.5 µm against the command) or latches itself
/// down within 0.5 s of the stage first straying 5 µm from the command; it never tracks with a
/// limit cycle of 50 µm (before the watch: 4.5–7.8 µm RMS, 53–102 µm at most, engaged
/// throughout).
#[test]
fn an_uncalibrated_stage_under_cpu_load_tracks_or_goes_safe_never_limit_cycles() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let busy: Vec<std::process::Child> = (0..2)
        .map(|_| {
            std::process::Command::new("sh")
                .args(["-c", "while :; do :; done"])
                .spawn()
                .unwrap()
        })
        .collect();
    struct Kill(Vec<std::process::Child>);
    impl Drop for Kill {
        fn drop(&mut self) {
            for c in &mut self.0 {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
    let busy = Kill(busy);
    let (_plant, rig) = plant_serve(
        d,
        "plant",
        &[
            "--role",
            "slave",
            "--scenario",
            "free-motion",
            "--gain",
            "1.35",
            "--resonance",
            "380",
            "--zeta",
            "0.10",
        ],
    );
    let ep = format!("tcp/127.0.0.1:{}", free_tcp_port());
    let (mut slave, mut master) = start_pair(
        d,
        &udp_slave_args(
            rig,
            &ep,
            &[
                "--record",
                "s.csv",
                "--scenario",
                "free-motion",
                "--delay",
                "0,0",
                "--insecure",
            ],
        ),
        &[
            "--connect",
            &ep,
            "--duration",
            "10",
            "--scenario",
            "free-motion",
            "--delay",
            "0,0",
            "--insecure",
        ],
    );
    let (_, summary) = crate::util::finish_pair(
        &mut master,
        &mut slave,
        [Duration::from_secs(120), Duration::from_secs(15)],
    );
    drop(busy);
    let rows = parse_slave(&std::fs::read_to_string(d.join("s.csv")).unwrap()).unwrap();
    let engaged = SlaveMode::Engaged.code();
    let err = |r: &SlaveRecord| (r.x_s_um - r.x_cmd_um).abs();
    let worst = rows
        .iter()
        .filter(|r| r.mode == engaged && r.x_cmd_um.is_finite())
        .map(err)
        .fold(0.0, f64::max);
    let trips = summary["oscillation_trips"].as_u64().unwrap();
    eprintln!("under load: oscillation trips {trips}, worst engaged error {worst:.3} um");
    if trips == 0 {
        assert!(worst < 50.0, "tracked with a limit cycle: {worst} um");
        let e: Vec<f64> = rows
            .iter()
            .filter(|r| r.mode == engaged && r.x_cmd_um.is_finite())
            .map(err)
            .collect();
        let rms = (e.iter().map(|v| v * v).sum::<f64>() / e.len() as f64).sqrt();
        eprintln!("tracked: RMS {rms:.4} um over {} rows", e.len());
        assert!(
            e.len() > 5000 && rms <= 0.5,
            "RMS {rms} um over {} rows",
            e.len()
        );
    } else {
        let strayed = rows
            .iter()
            .find(|r| r.mode == engaged && r.x_cmd_um.is_finite() && err(r) > 5.0)
            .map(|r| r.t_s);
        let latched = rows
            .iter()
            .find(|r| r.mode == SlaveMode::EStop.code())
            .map(|r| r.t_s)
            .expect("a trip latches the e-stop");
        eprintln!("strayed at {strayed:?} s, latched at {latched} s");
        if let Some(t) = strayed {
            assert!(
                latched - t <= 0.5,
                "latched {} s after straying",
                latched - t
            );
        }
    }
}
