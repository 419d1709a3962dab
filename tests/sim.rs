//! `teleop stability` and `teleop sim` as a user runs them: the shipped defaults pass the
//! analyzer at the paper's delay for kf = 1 and 100, flags override the config, the simulator is
//! deterministic and writes its recording and figures, and bad values are refused.

use std::fs;

use crate::util::{bad_input, cpu_bound, json, ok, teleop};

#[test]
fn shipped_gains_pass_llewellyn_at_the_papers_delay_for_kf_1_and_100() {
    let _g = cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    for kf in ["1", "100"] {
        let j = json(&teleop(
            dir.path(),
            &[
                "stability",
                "--delay",
                "0.8,0.7",
                "--kf",
                kf,
                "--json",
                "--design",
            ],
        ));
        assert_eq!(j["absolutely_stable"], true, "kf {kf}: {j}");
        assert!(j["eta_min"].as_f64().unwrap() >= 1.0);
        assert!(j["max_total_delay_s"].as_f64().unwrap() > 1.5, "{j}");
        let need = j["min_master_damping_n_m_s_per_rad"].as_f64().unwrap();
        assert!(need < j["params"]["bm"].as_f64().unwrap());
        // The band checked reaches the slave loop's Nyquist frequency.
        assert!((j["omega_max_rad_s"].as_f64().unwrap() - std::f64::consts::PI * 1e4).abs() < 1e-6);
        assert!(j["quartic"]["passes"].is_boolean());
    }
    // NOTES §1.7 reference set: 0.36 fails, and the text says where. A verdict that is not
    // stable is exit status 1, after the whole report (2 stays bad input).
    let out = teleop(
        dir.path(),
        &[
            "stability",
            "--ms",
            "0.05",
            "--bs",
            "500",
            "--ks",
            "1000",
            "--bm",
            "0.36",
            "--omega-max",
            "2e4",
            "--json",
        ],
    );
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["absolutely_stable"], false);
    let out = teleop(dir.path(), &["stability", "--bm", "0.2"]);
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("POTENTIALLY UNSTABLE") && text.contains("largest total delay"),
        "{text}"
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("not proven absolutely stable") && err.contains("exit status 1"),
        "{err}"
    );
    // The slave loop's analysis: an unstable nominal has no margins to print.
    fs::write(
        dir.path().join("heavy.toml"),
        "[slave.nominal]\nmass_kg = 0.5\n",
    )
    .unwrap();
    let out = teleop(
        dir.path(),
        &["stability", "--slave", "--config", "heavy.toml"],
    );
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("UNSTABLE") && text.contains("no margins") && !text.contains("gain margin"),
        "{text}"
    );
    ok(&teleop(
        dir.path(),
        &["stability", "--slave", "--sensor-age-periods", "1"],
    ));
    // One value for both delays was once taken silently; both are named now.
    bad_input(
        &teleop(dir.path(), &["stability", "--delay", "0.8"]),
        "give both delays, T1,T2",
    );
    bad_input(&teleop(dir.path(), &["stability", "--lm", "0"]), "--lm");
    bad_input(
        &teleop(
            dir.path(),
            &["stability", "--omega-min", "10", "--omega-max", "1"],
        ),
        "omega",
    );
    fs::write(dir.path().join("bad.toml"), "[teleop]\nkf = \"a lot\"\n").unwrap();
    bad_input(
        &teleop(dir.path(), &["stability", "--config", "bad.toml"]),
        "bad.toml",
    );
    // The flags get the checks the config's impedances get, and errors name what was typed
    // and where it came from.
    for (flag, needle) in [
        ("--jm=-1", "--jm -1: must be positive"),
        ("--ms=0", "--ms 0: must be positive"),
        ("--bs=-1", "--bs -1: must not be negative"),
        ("--kp=-1", "--kp -1: must be a positive number of µm/rad"),
        // The config's bounds on the same values: these ran to degenerate results.
        ("--ks=1e300", "--ks 1e300: beyond ±1e12"),
        ("--kf=1e300", "--kf 1e300: beyond ±1e12"),
        ("--bm=1e300", "--bm 1e300: beyond ±1e12"),
        ("--t1=1e300", "--t1 1e300: beyond ±1e12"),
        ("--t2=100", "--t2 100: delays must be within 0 … 60 s"),
    ] {
        bad_input(&teleop(dir.path(), &["stability", flag]), needle);
    }
    for (name, text, needle) in [
        (
            "band.toml",
            "[analysis]\nomega_min_rad_s = 10\nomega_max_rad_s = 1\n",
            "from [analysis] omega_min_rad_s",
        ),
        (
            "dense.toml",
            "[analysis]\npoints_per_decade = 100000000000\n",
            "points_per_decade = 100000000000: must be within 10 … 100000",
        ),
        (
            "stiff.toml",
            "[slave.nominal]\nstiffness_n_per_m = 1e300\n",
            "slave.nominal.stiffness_n_per_m = 1e300: beyond",
        ),
        (
            "long.toml",
            "[identification]\nrecord_s = 1e9\n",
            "identification.record_s = 1000000000: at most 1000 s",
        ),
    ] {
        fs::write(dir.path().join(name), text).unwrap();
        bad_input(
            &teleop(dir.path(), &["stability", "--config", name]),
            needle,
        );
    }
}

#[test]
fn sim_is_deterministic_and_writes_recording_and_figures() {
    let _g = cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let args = [
        "sim",
        "--scenario",
        "free-motion",
        "--delay",
        "0,0",
        "--duration",
        "8",
        "--json",
        "--record",
        "rec.csv",
    ];
    let a = json(&teleop(d, &args));
    let b = json(&teleop(d, &args));
    for k in [
        "position_rmse_um",
        "force_rmse_n",
        "chattering_v_per_s",
        "max_voltage_v",
    ] {
        assert_eq!(a[k], b[k], "{k} differs between identical runs");
    }
    assert_eq!(a["stable"], true);
    // Measured 0.0131 µm (8 s of free motion, no delay).
    assert!(a["position_rmse_um"].as_f64().unwrap() < 0.05, "{a}");
    assert!(a["realtime_factor"].as_f64().unwrap() > 1.0);
    let rec = fs::read_to_string(d.join("rec.csv")).unwrap();
    assert!(rec.starts_with("t_s,mode,x_ref_um,x_s_um"));
    assert!(rec.lines().count() > 8000);
    let out = teleop(d, &["sim", "--duration", "4", "--plot", "fig.png"]);
    let err = String::from_utf8_lossy(&out.stderr);
    if err.contains("no TrueType font") {
        crate::prerequisite::skip(
            "fonts",
            "sim_is_deterministic_and_writes_recording_and_figures (figure check)",
            err.trim(),
        );
    } else {
        ok(&out);
        let png = fs::read(d.join("fig.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        assert!(png.len() > 20_000);
    }
    bad_input(&teleop(d, &["sim", "--duration", "0"]), "--duration");
    bad_input(&teleop(d, &["sim", "--delay", "1,2,3"]), "--delay");
    bad_input(&teleop(d, &["sim", "--model", "nope.json"]), "nope.json");
    // An output that cannot be written is refused before the run: the recording from before
    // is still there.
    bad_input(
        &teleop(
            d,
            &[
                "sim",
                "--duration",
                "1",
                "--record",
                "rec.csv",
                "--plot",
                "no-such-folder/fig.png",
            ],
        ),
        "--plot no-such-folder/fig.png: folder no-such-folder: No such file",
    );
    assert_eq!(fs::read_to_string(d.join("rec.csv")).unwrap(), rec);
}

#[test]
fn a_sweep_file_gives_the_runs_of_sim_one_by_one_and_names_bad_keys() {
    let _g = cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    fs::write(
        d.join("sweep.toml"),
        "[defaults]\nduration_s = 3\n\n[[runs]]\nname = \"base\"\n\n\
         [[runs]]\nscenario = \"free-motion\"\nseed = 4\nset = { \"teleop.kf\" = 1 }\n",
    )
    .unwrap();
    let out = ok(&teleop(d, &["sim", "--sweep", "sweep.toml"]));
    let lines: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2, "one JSON line per run");
    let alone = [
        json(&teleop(d, &["sim", "--duration", "3", "--json"])),
        json(&teleop(
            d,
            &[
                "sim",
                "--duration",
                "3",
                "--scenario",
                "free-motion",
                "--seed",
                "4",
                "--kf",
                "1",
                "--json",
            ],
        )),
    ];
    for (swept, one) in lines.iter().zip(&alone) {
        for k in [
            "position_rmse_um",
            "force_rmse_n",
            "chattering_v_per_s",
            "kf",
        ] {
            assert_eq!(
                swept[k], one[k],
                "{k}: the sweep's run differs from sim alone"
            );
        }
        assert!(swept["realtime_factor"].as_f64().unwrap() > 1.0);
    }
    assert_eq!(lines[0]["name"], "base");
    assert_eq!(lines[1]["name"], "run 2");
    let array = json(&teleop(d, &["sim", "--sweep", "sweep.toml", "--json"]));
    assert_eq!(array.as_array().map(Vec::len), Some(2));
    fs::write(
        d.join("bad.toml"),
        "[[runs]]\nname = \"typo\"\nset = { \"slave.stage.stifness_n_per_m\" = 1 }\n",
    )
    .unwrap();
    let e = bad_input(
        &teleop(d, &["sim", "--sweep", "bad.toml"]),
        "stifness_n_per_m",
    );
    assert!(e.contains("typo"), "{e}");
    bad_input(&teleop(d, &["sim", "--sweep", "nope.toml"]), "nope.toml");
}

/// `teleop sim --stabilizer` and `--delay-step` as a user runs them: the JSON names the
/// stabiliser and carries the transparency figures and the b̄m trace, the adaptive design rises
/// with the delay step, and bad values are refused.
#[test]
fn sim_runs_each_stabilizer_and_a_delay_step() {
    let _g = cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let base = [
        "sim",
        "--scenario",
        "stiff-contact",
        "--delay",
        "0.1,0.1",
        // More than 10 s of force feedback before the step (b̄m is traced once a second with
        // feedback on; the fixed design's guard holds it off at 3 s), and the re-engagement
        // after the step's 1.5 s gap inside the run.
        "--delay-step",
        "16,1.6,1.4",
        "--duration",
        "24",
        "--json",
    ];
    let fixed = json(&teleop(
        d,
        &[&base[..], &["--stabilizer", "llewellyn"]].concat(),
    ));
    let adaptive = json(&teleop(
        d,
        &[&base[..], &["--stabilizer", "adaptive"]].concat(),
    ));
    assert_eq!(fixed["stabilizer"], "llewellyn");
    assert_eq!(adaptive["stabilizer"], "adaptive");
    for j in [&fixed, &adaptive] {
        // The step's gap sends the slave safe: the step's own fault, every other check passed.
        assert!(crate::util::stable_but_for_its_own_safe_entry(j), "{j}");
        for k in ["drag_n", "oscillation_um", "stabilizer_energy_j"] {
            assert!(j[k].as_f64().is_some(), "{k}: {j}");
        }
        assert!(j["bm_trace"].as_array().is_some_and(|t| t.len() > 10));
    }
    assert_eq!(fixed["bm_max_n_m_s_per_rad"], 0.7);
    // Llewellyn's design at 3 s (1.91) × 1.325, from the first echo after the step.
    let top = adaptive["bm_max_n_m_s_per_rad"].as_f64().unwrap();
    assert!((2.5..2.6).contains(&top), "{adaptive}");
    bad_input(&teleop(d, &["sim", "--delay-step", "5"]), "--delay-step");
    bad_input(&teleop(d, &["sim", "--delay-step=-1,1,1"]), "--delay-step");
    // Two numbers were taken as AT and T1 = T2; a step after the end never happened.
    bad_input(
        &teleop(d, &["sim", "--delay-step", "1,2"]),
        "three numbers of seconds (e.g. 20,1.6,1.4), not 2",
    );
    bad_input(
        &teleop(
            d,
            &["sim", "--delay-step", "1e308,0.1,0.1", "--duration", "5"],
        ),
        "--delay-step: the step at 1e308 s comes after the run's end (5 s",
    );
    bad_input(
        &teleop(d, &["sim", "--stabilizer", "magic"]),
        "--stabilizer",
    );
}

/// `--jitter-ms` with `--jitter-correlation`: the master measures a round trip that varies
/// with the jitter (netem's 150 ms correlated jitter row), the run is as deterministic as
/// without it, and bad values are refused.
#[test]
fn sim_jitter_varies_the_measured_round_trip_deterministically() {
    let _g = cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let run = |out: &str| {
        let csv = d.join(out);
        let j = json(&teleop(
            d,
            &[
                "sim",
                "--delay",
                "0.8,0.7",
                "--jitter-ms",
                "150",
                "--jitter-correlation",
                "0.99",
                "--duration",
                "20",
                "--json",
                "--record",
                csv.to_str().unwrap(),
            ],
        ));
        (j, std::fs::read_to_string(csv).unwrap())
    };
    let (a, csv_a) = run("a.csv");
    let (b, csv_b) = run("b.csv");
    assert_eq!(csv_a, csv_b, "the same seed gives the same run");
    assert_eq!(a["drag_n"], b["drag_n"]);
    assert_eq!(a["jitter_ms"], 150.0);
    let mut lines = csv_a.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "m_rtt_s").unwrap();
    let rtt: Vec<f64> = lines
        .filter_map(|l| l.split(',').nth(col)?.parse().ok())
        .filter(|v: &f64| v.is_finite())
        .collect();
    let (lo, hi) = rtt
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(l, h), &v| (l.min(v), h.max(v)));
    // Two directions of σ = 150 ms: the round trip spreads by several hundred ms, never
    // below zero.
    assert!(hi - lo > 0.2 && lo > 0.0, "round trip {lo} … {hi} s");
    bad_input(&teleop(d, &["sim", "--jitter-ms", "20000"]), "jitter");
    bad_input(&teleop(d, &["sim", "--jitter-correlation", "1"]), "jitter");
}

/// Values that panicked, exhausted the memory, ran without end or failed only once a run used
/// them: refused at load, naming the file and the key (or the sweep's run and key), exit 2.
#[test]
fn config_and_sweep_values_that_ran_away_are_refused_at_load() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    for (text, needle) in [
        (
            "[identification]\nn_play = 9223372036854775807\n",
            "identification.n_play = 9223372036854775807",
        ),
        ("[teleop]\nt1_s = 1e6\n", "teleop.t1_s = 1000000: delays"),
        (
            "[master.control]\nrate_hz = 1e-300\n",
            "master.control.rate_hz",
        ),
        (
            "[slave.stage]\nsubstep_s = 1e-300\n",
            "slave.stage.substep_s",
        ),
        (
            "[slave.stage]\nvoltage_min_v = -inf\n",
            "slave.stage.voltage_min_v",
        ),
        (
            "[slave.stage]\nvoltage_max_v = inf\n",
            "slave.stage.voltage_max_v",
        ),
        (
            "[slave.stage]\nvoltage_max_v = 1e-300\n",
            "slave.stage.voltage_min_v",
        ),
        (
            "[slave.stage]\ndamping_n_s_per_m = 1e300\n",
            "slave.stage.damping_n_s_per_m",
        ),
        (
            "[slave.stage]\nsensor_noise_um = 1e300\n",
            "slave.stage.sensor_noise_um",
        ),
        (
            "[slave.stage.preisach]\ntravel_um = 1e300\n",
            "slave.stage.preisach.travel_um",
        ),
        (
            "[identification]\nrecord_s = 1e-300\n",
            "identification.record_s",
        ),
        (
            "[calibration]\nrequired_gain_high = nan\n",
            "calibration.required_gain_high",
        ),
    ] {
        fs::write(d.join("c.toml"), text).unwrap();
        let e = bad_input(
            &teleop(d, &["sim", "--config", "c.toml", "--duration", "1"]),
            needle,
        );
        assert!(e.contains("c.toml"), "{e}");
    }
    fs::write(d.join("c.toml"), "[slave.stage]\nsubstep_s = 1e-300\n").unwrap();
    bad_input(
        &teleop(
            d,
            &[
                "generate",
                "sawtooth",
                "--config",
                "c.toml",
                "--output",
                "s.csv",
                "--duration",
                "1",
            ],
        ),
        "slave.stage.substep_s",
    );
    assert!(!d.join("s.csv").exists());
    for (text, needle) in [
        ("[[runs]]\ndelay_s = [1e6, 0.1]\n", "delay_s[0] = 1000000"),
        (
            "[[runs]]\nset = { \"identification.n_play\" = 9223372036854775807 }\n",
            "identification.n_play",
        ),
    ] {
        fs::write(d.join("sw.toml"), text).unwrap();
        bad_input(&teleop(d, &["sim", "--sweep", "sw.toml"]), needle);
    }
}

/// A reader that stops early (`teleop stability | head -1`) is no panic: the command finishes
/// with its own exit code.
#[test]
fn a_closed_stdout_is_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    for args in [&["stability"][..], &["stability", "--json"]] {
        let mut child = std::process::Command::new(crate::util::teleop_bin())
            .args(args)
            .current_dir(dir.path())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        // Closed before the analysis (milliseconds) has printed anything.
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{err}");
        assert_eq!(out.status.code(), Some(0), "{err}");
    }
}
