//! `teleop generate | identify | hysteresis`: the documented pipeline, the CSV contract, and
//! bad input (exit code 2, one line, nothing half-written).

use std::fs;

use crate::util::{bad_input, bin, cpu_bound, json, ok, teleop};

/// `teleop generate sawtooth` of `seconds` into `d/saw.csv`.
fn sawtooth(d: &std::path::Path, seconds: &str) {
    ok(&teleop(
        d,
        &[
            "generate",
            "sawtooth",
            "--output",
            "saw.csv",
            "--duration",
            seconds,
        ],
    ));
}

#[test]
fn generate_identify_predict_invert_drive_pipeline() {
    // `teleop identify` takes every core: never beside the real-time (heavy) tests' loops.
    let _g = cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    sawtooth(d, "6");
    let csv = fs::read_to_string(d.join("saw.csv")).unwrap();
    assert!(csv.starts_with("t,voltage,displacement\n"));
    assert_eq!(csv.lines().count(), 6002);
    ok(&teleop(
        d,
        &[
            "generate",
            "multisine",
            "--output",
            "ms.csv",
            "--duration",
            "10",
            "--seed",
            "5",
        ],
    ));

    let id = json(&teleop(
        d,
        &[
            "identify",
            "--input",
            "saw.csv",
            "--output",
            "model.json",
            "--json",
        ],
    ));
    assert_eq!(id["samples"], 6001);
    assert!(id["rms_pct"].as_f64().unwrap() < 1.0, "{id}");
    assert!(id["linear"]["max_pct"].as_f64().unwrap() > 10.0, "{id}");
    // The validation figures next to the fit: 5 held-out segments, and what was chosen.
    assert_eq!(id["validation"]["folds"], 5, "{id}");
    assert_eq!(
        id["validation"]["fold_rms_pct"].as_array().unwrap().len(),
        5
    );
    assert!(id["validation"]["rms_pct"].as_f64().unwrap() < 1.0, "{id}");
    assert_eq!(id["choice"]["class"], "pi", "{id}");
    assert_eq!(id["alternative"]["choice"]["class"], "pi-duhem", "{id}");
    assert_eq!(id["start_level_v"], 0.0, "{id}");
    let model: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(d.join("model.json")).unwrap()).unwrap();
    assert_eq!(model["play"]["weights"].as_array().unwrap().len(), 25);
    assert_eq!(model["dead_zone"]["weights"].as_array().unwrap().len(), 15);
    assert!(model["inverse"]["play"]["weights"].is_array());

    let p = json(&teleop(
        d,
        &[
            "hysteresis",
            "predict",
            "--model",
            "model.json",
            "--input",
            "ms.csv",
            "--output",
            "pred.csv",
            "--json",
        ],
    ));
    assert_eq!(p["samples"], 10001);
    assert!(p["max_pct"].as_f64().unwrap() < 5.0, "{p}");
    assert!(fs::read_to_string(d.join("pred.csv"))
        .unwrap()
        .starts_with("t,voltage,displacement,predicted\n"));

    let inv = json(&teleop(
        d,
        &[
            "hysteresis",
            "invert",
            "--model",
            "model.json",
            "--input",
            "ms.csv",
            "--output",
            "inv.csv",
            "--json",
        ],
    ));
    assert_eq!(inv["samples"], 10001);
    ok(&teleop(
        d,
        &[
            "generate",
            "drive",
            "--input",
            "inv.csv",
            "--output",
            "drive.csv",
        ],
    ));
    // Desired displacement (ms.csv) against what the stage did under the inverted voltage.
    let desired =
        teleop_common::table::Table::parse(&fs::read_to_string(d.join("ms.csv")).unwrap()).unwrap();
    let got = teleop_common::table::Table::parse(&fs::read_to_string(d.join("drive.csv")).unwrap())
        .unwrap();
    let col = "displacement".parse().unwrap();
    let (a, b) = (desired.column(&col).unwrap(), got.column(&col).unwrap());
    // zip stops at the shorter side: a truncated drive would pass unseen.
    assert!(
        !a.is_empty() && a.len() == b.len(),
        "{} desired, {} driven",
        a.len(),
        b.len()
    );
    let worst = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(worst < 5.0, "feedforward worst error {worst} um");
}

/// The Bouc–Wen stage: the report shows both classes and that validation selects the Duhem
/// extension; its model file (version 2) loads, predicts and inverts, and the inverted drive
/// puts the stage on the desired path.
#[test]
fn bouc_wen_stage_gets_the_extended_class_end_to_end() {
    let _g = cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let rep = json(&teleop(
        d,
        &["hysteresis", "report", "--family", "bouc-wen", "--json"],
    ));
    assert_eq!(rep["selected"], "pi-duhem", "{rep}");
    let (pi, ext) = (
        rep["feedforward_pi"]["rms_pct"].as_f64().unwrap(),
        rep["extended"]["feedforward_pi"]["rms_pct"]
            .as_f64()
            .unwrap(),
    );
    assert!(ext < 0.3 * pi, "feedforward {ext} % extended vs {pi} %");
    assert!(rep["extended"]["validation"]["rms_pct"].as_f64().unwrap() > 0.0);
    let text = ok(&teleop(
        d,
        &["hysteresis", "report", "--family", "bouc-wen"],
    ));
    assert!(
        text.contains("with Duhem operators") && text.contains("selected by validation"),
        "{text}"
    );

    for (kind, file, seconds) in [("sawtooth", "saw.csv", "10"), ("multisine", "ms.csv", "10")] {
        ok(&teleop(
            d,
            &[
                "generate",
                kind,
                "--family",
                "bouc-wen",
                "--output",
                file,
                "--duration",
                seconds,
            ],
        ));
    }
    let id = json(&teleop(
        d,
        &[
            "identify", "--input", "saw.csv", "--output", "bw.json", "--json",
        ],
    ));
    assert_eq!(id["choice"]["class"], "pi-duhem", "{id}");
    let model: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(d.join("bw.json")).unwrap()).unwrap();
    assert_eq!(model["version"], 2);
    assert_eq!(model["duhem"]["weights"].as_array().unwrap().len(), 6);
    let p = json(&teleop(
        d,
        &[
            "hysteresis",
            "predict",
            "--model",
            "bw.json",
            "--input",
            "ms.csv",
            "--output",
            "pred.csv",
            "--json",
        ],
    ));
    assert!(p["rms_pct"].as_f64().unwrap() < 1.0, "{p}");
    ok(&teleop(
        d,
        &[
            "hysteresis",
            "invert",
            "--model",
            "bw.json",
            "--input",
            "ms.csv",
            "--output",
            "inv.csv",
        ],
    ));
    ok(&teleop(
        d,
        &[
            "generate",
            "drive",
            "--family",
            "bouc-wen",
            "--input",
            "inv.csv",
            "--output",
            "drive.csv",
        ],
    ));
    let read = |f: &str| {
        teleop_common::table::Table::parse(&fs::read_to_string(d.join(f)).unwrap()).unwrap()
    };
    let col = "displacement".parse().unwrap();
    let (want, got) = (read("ms.csv"), read("drive.csv"));
    let (want, got) = (want.column(&col).unwrap(), got.column(&col).unwrap());
    // zip stops at the shorter side: a truncated drive would pass unseen.
    assert!(
        !want.is_empty() && want.len() == got.len(),
        "{} desired, {} driven",
        want.len(),
        got.len()
    );
    let worst = want
        .iter()
        .zip(got)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1.5, "feedforward worst error {worst} um");

    // A model file whose negative Duhem weights leave the output decreasing somewhere is
    // refused on load, naming the key.
    let mut bad = model.clone();
    bad["duhem"]["weights"][0] = serde_json::json!(-100.0);
    fs::write(d.join("bad.json"), bad.to_string()).unwrap();
    bad_input(
        &teleop(
            d,
            &[
                "hysteresis",
                "predict",
                "--model",
                "bad.json",
                "--input",
                "ms.csv",
                "--output",
                "p2.csv",
            ],
        ),
        "duhem.weights",
    );
}

#[test]
fn whitespace_files_use_one_based_column_indices() {
    let _g = cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    sawtooth(d, "4");
    let csv = fs::read_to_string(d.join("saw.csv")).unwrap();
    let dat: String = csv
        .lines()
        .skip(1)
        .map(|l| {
            format!(
                "{}\t0\t{}\n",
                l.split(',').nth(1).unwrap(),
                l.split(',').nth(2).unwrap()
            )
        })
        .collect();
    fs::write(d.join("rec.dat"), dat).unwrap();
    let id = json(&teleop(
        d,
        &[
            "identify",
            "--input",
            "rec.dat",
            "--input-col",
            "1",
            "--output-col",
            "3",
            "--output",
            "m.json",
            "--json",
            "--n",
            "10",
            "--m",
            "5",
        ],
    ));
    assert_eq!(id["n"], 10);
    assert!(id["rms_pct"].as_f64().unwrap() < 2.0);
}

#[test]
fn bad_input_is_one_line_exit_2_and_writes_nothing() {
    let _g = cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    fs::write(
        d.join("good.csv"),
        "t,voltage,displacement\n0,0,0\n0.1,1,1\n",
    )
    .unwrap();
    fs::write(
        d.join("nan.csv"),
        "t,voltage,displacement\n0,0,0\n0.1,NaN,1\n",
    )
    .unwrap();
    fs::write(
        d.join("text.csv"),
        "t,voltage,displacement\n0,0,0\n0.1,abc,1\n",
    )
    .unwrap();
    let out = |args: &[&str]| teleop(d, args);
    bad_input(
        &out(&["identify", "--input", "missing.csv", "--output", "m.json"]),
        "missing.csv",
    );
    bad_input(
        &out(&[
            "identify",
            "--input",
            "good.csv",
            "--output",
            "m.json",
            "--output-col",
            "x",
        ]),
        "no column named \"x\"",
    );
    bad_input(
        &out(&["identify", "--input", "text.csv", "--output", "m.json"]),
        "line 3, column 2 (voltage)",
    );
    bad_input(
        &out(&["identify", "--input", "nan.csv", "--output", "m.json"]),
        "not finite",
    );
    bad_input(
        &out(&["identify", "--input", "good.csv", "--output", "m.json"]),
        "too few to fit 40 weights",
    );
    assert!(!d.join("m.json").exists());

    // A model that violates the invertibility condition is refused on load.
    sawtooth(d, "3");
    ok(&out(&[
        "identify", "--input", "saw.csv", "--output", "m.json",
    ]));
    let mut model: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(d.join("m.json")).unwrap()).unwrap();
    // Millimetres: evaluated as given by predict, refused where it would drive a stage.
    let mut mm = model.clone();
    mm["units"]["output"] = serde_json::json!("mm");
    fs::write(d.join("mm.json"), mm.to_string()).unwrap();
    ok(&out(&[
        "hysteresis",
        "predict",
        "--model",
        "mm.json",
        "--input",
        "saw.csv",
        "--output",
        "mm-pred.csv",
    ]));
    let e = bad_input(
        &out(&["sim", "--model", "mm.json", "--duration", "1"]),
        "mm.json",
    );
    assert!(e.contains("\"V\" -> \"mm\""), "{e}");
    let slave = std::process::Command::new(bin("slave-node"))
        .args(["--model", "mm.json", "--duration", "1"])
        .current_dir(d)
        .output()
        .unwrap();
    let e = bad_input(&slave, "mm.json");
    assert!(e.contains("volts to micrometres"), "{e}");
    model["play"]["weights"][0] = serde_json::json!(-1.0);
    fs::write(d.join("bad.json"), model.to_string()).unwrap();
    fs::write(d.join("pred.csv"), "keep me").unwrap();
    bad_input(
        &out(&[
            "hysteresis",
            "predict",
            "--model",
            "bad.json",
            "--input",
            "saw.csv",
            "--output",
            "pred.csv",
        ]),
        "prefix sum",
    );
    assert_eq!(
        fs::read_to_string(d.join("pred.csv")).unwrap(),
        "keep me",
        "an existing output must survive a failed run"
    );
    bad_input(
        &out(&[
            "hysteresis",
            "invert",
            "--model",
            "saw.csv",
            "--input",
            "saw.csv",
            "--output",
            "v.csv",
        ]),
        "saw.csv",
    );
    bad_input(
        &out(&["generate", "sawtooth", "--output", "x.csv", "--seconds=-1"]),
        "--duration",
    );
    bad_input(
        &out(&[
            "generate",
            "sawtooth",
            "--output",
            "x.csv",
            "--duration",
            "abc",
        ]),
        "--duration",
    );
    bad_input(&out(&["identify", "--input", "saw.csv"]), "--output");
    // `4 * (n + m)` overflowed (a panic), and 100000 operators exhausted the memory.
    for (flag, v) in [
        ("--n", "9223372036854775807"),
        ("--n", "100000"),
        ("--m", "501"),
    ] {
        bad_input(
            &out(&[
                "identify", "--input", "saw.csv", "--output", "big.json", flag, v, "--folds", "0",
            ]),
            &format!("{flag} {v}: must be within 1 … 500"),
        );
    }
    assert!(!d.join("big.json").exists());
    bad_input(
        &out(&[
            "hysteresis",
            "report",
            "--train-duration",
            "1e-3",
            "--test-duration",
            "1",
        ]),
        "--train-duration 0.001: at least 0.16 s",
    );
    // Replayed at uniform instants, so a column that is not would come back resampled.
    fs::write(
        d.join("nonuni.csv"),
        "t,voltage\n0,0\n0.001,10\n0.002,20\n0.010,100\n",
    )
    .unwrap();
    bad_input(
        &out(&[
            "generate",
            "drive",
            "--input",
            "nonuni.csv",
            "--output",
            "d.csv",
        ]),
        "nonuni.csv: the time column is not uniformly sampled (data row 2 is 0.001 s",
    );
    assert!(!d.join("d.csv").exists());
    // The user's path, not the temporary file's beside it.
    let e = bad_input(
        &out(&["generate", "sawtooth", "--output", "/nonexistent-dir/x.csv"]),
        "/nonexistent-dir/x.csv: No such file or directory",
    );
    assert!(!e.contains("at path"), "{e}");
    for flag in ["--record", "--plot"] {
        let e = bad_input(
            &out(&["sim", "--duration", "1", flag, "/proc/self/x.png"]),
            "/proc/self/x.png: No such file or directory",
        );
        assert!(!e.contains("at path"), "{e}");
    }
    // Figures are PNG: another name, or a target that is not a regular file, is refused before
    // the run (these wrote PNG bytes into run.svg, or failed after it in the plotting backend).
    for (path, needle) in [
        ("run.svg", "--plot run.svg: figures are PNG only"),
        ("run.jpg", "--plot run.jpg: figures are PNG only"),
        ("run", "--plot run: figures are PNG only"),
        ("/dev/null", "--plot /dev/null: figures are PNG only"),
    ] {
        bad_input(&out(&["sim", "--duration", "1", "--plot", path]), needle);
        assert!(!d.join(path).exists() || path.starts_with('/'), "{path}");
    }
    std::os::unix::fs::symlink("/dev/null", d.join("null.png")).unwrap();
    bad_input(
        &out(&["sim", "--duration", "1", "--plot", "null.png"]),
        "--plot null.png: not a regular file",
    );
}

/// An output that is one of the inputs is refused before any work, by any name; outputs keep
/// an existing file's permissions and write through a symbolic link; values no stage has are
/// refused rather than fitted to infinities.
#[test]
fn outputs_never_replace_inputs_and_keep_what_the_file_was() {
    use std::os::unix::fs::PermissionsExt;
    let _g = cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = |args: &[&str]| teleop(d, args);
    sawtooth(d, "3");
    let saw = fs::read_to_string(d.join("saw.csv")).unwrap();
    ok(&out(&[
        "identify", "--input", "saw.csv", "--output", "m.json",
    ]));
    let model = fs::read_to_string(d.join("m.json")).unwrap();
    std::os::unix::fs::symlink("saw.csv", d.join("alias.csv")).unwrap();
    for (args, needle) in [
        (
            vec!["identify", "--input", "saw.csv", "--output", "alias.csv"],
            "--output alias.csv: the same file as --input saw.csv",
        ),
        (
            vec![
                "hysteresis",
                "predict",
                "--model",
                "m.json",
                "--input",
                "saw.csv",
                "--output",
                "m.json",
            ],
            "the same file as --model m.json",
        ),
        (
            vec![
                "hysteresis",
                "invert",
                "--model",
                "m.json",
                "--input",
                "saw.csv",
                "--output",
                "saw.csv",
            ],
            "the same file as --input saw.csv",
        ),
        (
            vec![
                "generate", "drive", "--input", "saw.csv", "--output", "saw.csv",
            ],
            "the same file as --input saw.csv",
        ),
    ] {
        bad_input(&out(&args), needle);
    }
    assert_eq!(fs::read_to_string(d.join("saw.csv")).unwrap(), saw);
    assert_eq!(fs::read_to_string(d.join("m.json")).unwrap(), model);

    // Every command's outputs against its inputs, and two outputs on one path (existing or
    // not yet), by any name.
    fs::write(d.join("c.toml"), "").unwrap();
    for (bin_name, args, needle) in [
        (
            "teleop",
            vec![
                "sim",
                "--duration",
                "1",
                "--model",
                "m.json",
                "--record",
                "./m.json",
            ],
            "--record ./m.json: the same file as --model m.json",
        ),
        (
            "teleop",
            vec![
                "sim",
                "--duration",
                "1",
                "--config",
                "c.toml",
                "--plot",
                "c.toml",
            ],
            "--plot c.toml: the same file as --config c.toml",
        ),
        (
            "teleop",
            vec![
                "generate", "sawtooth", "--config", "c.toml", "--output", "c.toml",
            ],
            "--output c.toml: the same file as --config c.toml",
        ),
        (
            "teleop",
            vec![
                "sim",
                "--duration",
                "1",
                "--record",
                "same.out",
                "--plot",
                "same.out",
            ],
            "--plot same.out: the same file as --record same.out",
        ),
        (
            "teleop",
            vec![
                "calibrate",
                "--role",
                "slave",
                "--rig",
                "127.0.0.1:9",
                "--output",
                "same.json",
                "--record",
                "same.json",
            ],
            "--record same.json: the same file as --output same.json",
        ),
        (
            "teleop",
            vec![
                "calibrate",
                "--role",
                "slave",
                "--rig",
                "127.0.0.1:9",
                "--output",
                "cal.csv",
            ],
            "the same file as --output cal.csv",
        ),
        (
            "slave-node",
            vec!["--config", "c.toml", "--record", "c.toml"],
            "--record c.toml: the same file as --config c.toml",
        ),
        (
            "slave-node",
            vec!["--record", "r.csv", "--record", "./r.csv"],
            "--record ./r.csv: the same file as --record r.csv",
        ),
        (
            "slave-node",
            vec!["--model", "m.json", "--record", "m.json"],
            "--record m.json: the same file as --model m.json",
        ),
        (
            "slave-node",
            vec!["--calibration", "m.json", "--record", "./m.json"],
            "--record ./m.json: the same file as --calibration m.json",
        ),
        (
            "master-node",
            vec!["--calibration", "m.json", "--record", "m.json"],
            "--record m.json: the same file as --calibration m.json",
        ),
    ] {
        let o = std::process::Command::new(bin(bin_name))
            .args(&args)
            .current_dir(d)
            .output()
            .unwrap();
        bad_input(&o, needle);
    }
    assert_eq!(fs::read_to_string(d.join("m.json")).unwrap(), model);
    assert_eq!(fs::read_to_string(d.join("c.toml")).unwrap(), "");
    for f in ["same.out", "same.json", "cal.csv", "r.csv"] {
        assert!(!d.join(f).exists(), "{f} was written");
    }

    // Rewritten in place: the permissions stay, a link stays a link to the new contents.
    fs::write(d.join("m.json"), "old").unwrap();
    fs::set_permissions(d.join("m.json"), fs::Permissions::from_mode(0o640)).unwrap();
    std::os::unix::fs::symlink("m.json", d.join("current.json")).unwrap();
    ok(&out(&[
        "identify",
        "--input",
        "saw.csv",
        "--output",
        "current.json",
    ]));
    let meta = fs::symlink_metadata(d.join("current.json")).unwrap();
    assert!(meta.file_type().is_symlink(), "the link was replaced");
    let mode = fs::metadata(d.join("m.json")).unwrap().permissions().mode();
    assert_eq!(mode & 0o777, 0o640);
    // A dangling link names the file to create.
    std::os::unix::fs::symlink("fresh.json", d.join("next.json")).unwrap();
    ok(&out(&[
        "identify",
        "--input",
        "saw.csv",
        "--output",
        "next.json",
    ]));
    assert_eq!(fs::read_to_string(d.join("fresh.json")).unwrap(), model);
    let next = fs::symlink_metadata(d.join("next.json")).unwrap();
    assert!(next.file_type().is_symlink());
    assert_eq!(fs::read_to_string(d.join("m.json")).unwrap(), model);
    // A FIFO (or a device: `/dev/null`) is written into, not replaced by a regular file. The
    // test holds it open for reading and writing, so neither side blocks; the model fits the
    // pipe's buffer.
    let status = std::process::Command::new("mkfifo")
        .arg(d.join("pipe"))
        .status()
        .unwrap();
    assert!(status.success(), "mkfifo failed");
    use std::io::Read;
    use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
    let mut pipe = fs::OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(d.join("pipe"))
        .unwrap();
    ok(&out(&[
        "identify", "--input", "saw.csv", "--output", "pipe",
    ]));
    let kind = fs::symlink_metadata(d.join("pipe")).unwrap().file_type();
    assert!(kind.is_fifo(), "the FIFO was replaced ({kind:?})");
    let mut through = Vec::new();
    let _ = pipe.read_to_end(&mut through); // stops at EAGAIN, once the pipe is empty
    assert_eq!(String::from_utf8_lossy(&through), model);

    // A byte-order mark (a spreadsheet's export) does not rename the first column.
    fs::write(d.join("bom.csv"), format!("\u{feff}{saw}")).unwrap();
    ok(&out(&[
        "generate",
        "drive",
        "--input",
        "bom.csv",
        "--output",
        "drive.csv",
    ]));
    // Values no stage has, and a time span no run needs, are refused with what is wrong.
    let huge: String = saw
        .lines()
        .enumerate()
        .map(|(i, l)| match i {
            0 => format!("{l}\n"),
            _ => {
                let c: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
                format!("{},{},{}\n", c[0], c[1] * 1e300, c[2])
            }
        })
        .collect();
    fs::write(d.join("huge.csv"), huge).unwrap();
    bad_input(
        &out(&["identify", "--input", "huge.csv", "--output", "h.json"]),
        "beyond ±1e9, where the fit",
    );
    // Nor do predict and invert take them (they wrote a 4.7e302 V column).
    fs::write(
        d.join("far.csv"),
        "t,voltage,displacement\n0,1,1\n1,1e300,-1e300\n",
    )
    .unwrap();
    for (verb, col, shown) in [
        ("predict", "voltage", "1e300"),
        ("invert", "displacement", "-1e300"),
    ] {
        let e = bad_input(
            &out(&[
                "hysteresis",
                verb,
                "--model",
                "m.json",
                "--input",
                "far.csv",
                "--input-col",
                col,
                "--output",
                "h.csv",
            ]),
            &format!(
                "far.csv: column \"{col}\", data row 2: {shown} is not a finite number within ±1e9"
            ),
        );
        assert!(!d.join("h.csv").exists(), "{verb}: {e}");
    }
    fs::write(d.join("gap.csv"), "t,voltage\n0,1\n1e9,2\n").unwrap();
    bad_input(
        &out(&[
            "generate", "drive", "--input", "gap.csv", "--output", "g.csv",
        ]),
        "spans 1000000000 s; at most 100000 s",
    );
    bad_input(
        &out(&["hysteresis", "report", "--train-duration", "0"]),
        "--train-duration 0",
    );
    assert!(!d.join("h.json").exists() && !d.join("g.csv").exists());
    bad_input(
        &out(&[
            "identify",
            "--input",
            "saw.csv",
            "--output",
            "h.json",
            "--input-col",
            "3",
        ]),
        "--input-col 3 and --output-col \"displacement\" are the same column",
    );
    let mut m: serde_json::Value = serde_json::from_str(&model).unwrap();
    m["input_offset"] = serde_json::json!(1e308);
    fs::write(d.join("far.json"), m.to_string()).unwrap();
    bad_input(
        &out(&[
            "hysteresis",
            "predict",
            "--model",
            "far.json",
            "--input",
            "saw.csv",
            "--output",
            "p.csv",
        ]),
        "input_offset = 1e308: must be a finite number within ±1e9",
    );
    // Folds the record cannot hold are said to be dropped, not dropped silently.
    let text = ok(&out(&[
        "identify", "--input", "saw.csv", "--output", "f.json", "--folds", "100000",
    ]));
    assert!(
        text.contains("no validation: 100000 folds of 320 rows each")
            && text.contains("however long the record (--folds 18 or fewer would validate)"),
        "{text}"
    );
    // n + m = 200 needs 8 000 rows for 5 folds, more than the search keeps of any record
    // (it said a 100 s record was too short).
    let text = ok(&out(&[
        "identify", "--input", "saw.csv", "--output", "f.json", "--n", "100", "--m", "100",
    ]));
    assert!(
        text.contains("5 folds of 1600 rows each")
            && text.contains("(--folds 3 or fewer would validate)")
            && text.contains("the defaults: first step"),
        "{text}"
    );
    let text = ok(&out(&[
        "identify", "--input", "saw.csv", "--output", "f.json", "--n", "100", "--m", "100",
        "--folds", "3",
    ]));
    // Three folds would fit the search, not this 3 s record.
    assert!(
        text.contains("the record is too short for 3 folds of 1600 samples each"),
        "{text}"
    );
}
