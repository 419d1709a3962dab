//! Fuzz targets for every decoder that takes bytes from outside: the master ↔ slave messages
//! and the E-stop command (Zenoh), the four hardware-in-the-loop packets (UDP), the
//! configuration file, the hysteresis model file and the calibration file. Inputs are structured: exact-length
//! buffers with valid headers and random bodies, valid messages with bits flipped, truncated
//! and extended ones, and valid files with their numbers, keys and lines mutated; plus plain
//! random bytes. A decoder may refuse anything, but must never panic, and what it accepts must
//! be exactly what it would encode (nothing is misread).
//!
//! Under `cargo test` each target runs random inputs for one second. For a long run:
//! `BOLERO_RANDOM_ITERATIONS=10000000 cargo test --release -p teleop-common --test fuzz -- --nocapture`
//! (each target prints how many inputs it ran); under a fuzzing engine: `cargo bolero test`.

use std::io::Write;
use std::sync::atomic::{AtomicU64, Ordering};

use teleop_common::calibration::CalibrationFile;
use teleop_common::config::Config;
use teleop_common::hil_packet::{
    self, MasterCommandPacket, MasterSensorPacket, SlaveCommandPacket, SlaveSensorPacket,
};
use teleop_common::hysteresis::ModifiedPi;
use teleop_common::protocol::{
    EstopCommand, MasterToSlave, Message, SlaveToMaster, Stamp, KIND_ESTOP, KIND_MASTER_TO_SLAVE,
    KIND_SLAVE_TO_MASTER, PROTOCOL_VERSION,
};

/// Prints a target's input count where `cargo test` shows it.
fn report(target: &str, n: &AtomicU64) {
    let _ = writeln!(
        std::io::stderr().lock(),
        "fuzz {target}: {} inputs, 0 panics",
        n.load(Ordering::Relaxed)
    );
}

/// Shapes fuzzer bytes into a message-like buffer of `len` bytes starting with `header`:
/// `mode` picks raw bytes, an exact-length body, bit flips of `valid`, or a length change.
fn shape(mode: u8, data: &[u8], header: &[u8], valid: &[u8]) -> Vec<u8> {
    let len = valid.len();
    match mode % 5 {
        0 => data.to_vec(),
        1 => {
            let mut b = header.to_vec();
            b.extend(data.iter().copied().cycle().take(len - header.len()));
            b.resize(len, 0);
            b
        }
        2 | 3 => {
            let mut b = valid.to_vec();
            for pair in data.chunks(2).take(1 + mode as usize % 3) {
                let bit = u16::from_le_bytes([pair[0], *pair.get(1).unwrap_or(&0)]) as usize;
                b[(bit / 8) % len] ^= 1 << (bit % 8);
            }
            b
        }
        _ => {
            let mut b = valid.to_vec();
            match data.first() {
                Some(&k) if k % 2 == 0 => b.truncate((k as usize / 2) % len),
                Some(&k) => b.extend(std::iter::repeat_n(k, 1 + k as usize % 8)),
                None => b.clear(),
            }
            b
        }
    }
}

/// Decodes `b` as `M`; an accepted message must re-encode to exactly `b`.
fn exact<M: Message + PartialEq + std::fmt::Debug>(b: &[u8]) {
    if let Ok(m) = M::decode(b) {
        assert_eq!(m.encode(), b, "{m:?} was read from other bytes");
    }
}

#[test]
fn fuzz_link_messages() {
    static N: AtomicU64 = AtomicU64::new(0);
    let stamp = Stamp {
        seq: 7,
        sent_ns: 11,
        echo_ns: 5,
        echo_hold_ns: 2,
    };
    let valid = [
        (
            KIND_MASTER_TO_SLAVE,
            MasterToSlave::stamped(stamp, 3).encode(),
        ),
        (
            KIND_SLAVE_TO_MASTER,
            SlaveToMaster::stamped(stamp, 3).encode(),
        ),
        (KIND_ESTOP, EstopCommand::stamped(stamp, 3).encode()),
    ];
    bolero::check!()
        .with_type::<(u8, u8, Vec<u8>)>()
        .for_each(|(mode, which, data)| {
            N.fetch_add(1, Ordering::Relaxed);
            let (kind, v) = &valid[*which as usize % valid.len()];
            let mut header = PROTOCOL_VERSION.to_le_bytes().to_vec();
            header.push(*kind);
            let b = shape(*mode, data, &header, v);
            exact::<MasterToSlave>(&b);
            exact::<SlaveToMaster>(&b);
            exact::<EstopCommand>(&b);
        });
    report("link messages", &N);
}

#[test]
fn fuzz_hil_packets() {
    static N: AtomicU64 = AtomicU64::new(0);
    fn enc<const L: usize>(f: impl Fn(&mut [u8; L])) -> Vec<u8> {
        let mut b = [0u8; L];
        f(&mut b);
        b.to_vec()
    }
    let valid = [
        (
            hil_packet::KIND_SLAVE_COMMAND,
            enc::<{ hil_packet::SLAVE_COMMAND_LEN }>(|b| {
                SlaveCommandPacket {
                    seq: 3,
                    voltage_v: 40.0,
                    period_s: 1e-4,
                    ..Default::default()
                }
                .encode(b)
            }),
        ),
        (
            hil_packet::KIND_SLAVE_SENSORS,
            enc::<{ hil_packet::SLAVE_SENSORS_LEN }>(|b| {
                SlaveSensorPacket {
                    seq: 3,
                    x_um: 20.0,
                    ..Default::default()
                }
                .encode(b)
            }),
        ),
        (
            hil_packet::KIND_MASTER_COMMAND,
            enc::<{ hil_packet::MASTER_COMMAND_LEN }>(|b| {
                MasterCommandPacket {
                    seq: 3,
                    u_n_m: 0.1,
                    period_s: 1e-3,
                    ..Default::default()
                }
                .encode(b)
            }),
        ),
        (
            hil_packet::KIND_MASTER_SENSORS,
            enc::<{ hil_packet::MASTER_SENSORS_LEN }>(|b| {
                MasterSensorPacket {
                    seq: 3,
                    theta_rad: 0.5,
                    ..Default::default()
                }
                .encode(b)
            }),
        ),
    ];
    macro_rules! exact_packet {
        ($ty:ty, $len:expr, $b:expr) => {
            if let Ok(p) = <$ty>::decode($b) {
                let mut out = [0u8; $len];
                p.encode(&mut out);
                assert_eq!(&out[..], &$b[..], "{p:?} was read from other bytes");
            }
        };
    }
    bolero::check!()
        .with_type::<(u8, u8, Vec<u8>)>()
        .for_each(|(mode, which, data)| {
            N.fetch_add(1, Ordering::Relaxed);
            let (kind, v) = &valid[*which as usize % valid.len()];
            let mut header = hil_packet::HIL_VERSION.to_le_bytes().to_vec();
            header.push(*kind);
            header.push(*which);
            let b = shape(*mode, data, &header, v);
            exact_packet!(SlaveCommandPacket, hil_packet::SLAVE_COMMAND_LEN, &b);
            exact_packet!(SlaveSensorPacket, hil_packet::SLAVE_SENSORS_LEN, &b);
            exact_packet!(MasterCommandPacket, hil_packet::MASTER_COMMAND_LEN, &b);
            exact_packet!(MasterSensorPacket, hil_packet::MASTER_SENSORS_LEN, &b);
        });
    report("hil packets", &N);
}

/// Mutates a text file line by line: `ops` picks lines and what to do with them (replace a
/// value after `=` or a JSON `:`, drop the line, duplicate it, replace it with fuzzer text).
fn mutate_lines(text: &str, ops: &[(u16, u8)], junk: &str) -> String {
    const NUMBERS: [&str; 10] = [
        "0", "-1", "1e308", "-1e-320", "nan", "inf", "\"x\"", "[]", "1e9", "0.5",
    ];
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    for &(at, op) in ops {
        if lines.is_empty() {
            break;
        }
        let i = at as usize % lines.len();
        match op % 4 {
            0 => {
                let n = NUMBERS[op as usize / 4 % NUMBERS.len()];
                if let Some((k, _)) = lines[i].split_once('=') {
                    lines[i] = format!("{k}= {n}");
                } else if let Some((k, v)) = lines[i].split_once(": ") {
                    // JSON (`"key": value,`): the comma stays, so the file still parses.
                    let comma = if v.trim_end().ends_with(',') { "," } else { "" };
                    lines[i] = format!("{k}: {n}{comma}");
                }
            }
            1 => {
                lines.remove(i);
            }
            2 => lines.insert(i, lines[i].clone()),
            _ => lines[i] = junk.to_string(),
        }
    }
    lines.join("\n")
}

#[test]
fn fuzz_config_file() {
    static N: AtomicU64 = AtomicU64::new(0);
    let shipped = include_str!("../../config/teleop.toml");
    bolero::check!()
        .with_type::<(Vec<(u16, u8)>, String, bool)>()
        .for_each(|(ops, junk, raw)| {
            N.fetch_add(1, Ordering::Relaxed);
            let text = if *raw {
                junk.clone()
            } else {
                mutate_lines(shipped, ops, junk)
            };
            if let Ok(cfg) = Config::from_toml(&text) {
                // What is accepted is valid, and it round-trips through the file format.
                assert!(cfg.validate().is_ok());
                let back = toml::to_string(&cfg).expect("a valid configuration serialises");
                assert_eq!(Config::from_toml(&back).as_ref(), Ok(&cfg));
            }
        });
    report("config file", &N);
}

/// The model files of both versions, version 1 (modified PI) and version 2 (with Duhem
/// operators), with non-zero offsets, each with and without the optional `inverse` section (with
/// it, any change to the play or dead-zone values is refused as a mismatch). Files, not
/// `to_json`'s output, so a fault on the save path cannot change the seeds.
fn model_seeds() -> Vec<String> {
    let mut seeds = Vec::new();
    for text in [
        include_str!("data/model-v1.json"),
        include_str!("data/model-v2.json"),
    ] {
        let mut bare: serde_json::Value = serde_json::from_str(text).unwrap();
        bare.as_object_mut().unwrap().remove("inverse");
        seeds.push(text.to_string());
        seeds.push(serde_json::to_string_pretty(&bare).unwrap());
    }
    seeds
}

/// Nudges numbers of a JSON file: `ops` pick numeric leaves and add or take 1 (the version),
/// scale them by 1.001, 0.5 or −1, or move them to the next float.
fn perturb_numbers(text: &str, ops: &[(u16, u8)]) -> String {
    use serde_json::Value;
    fn numbers(v: &Value, at: String, out: &mut Vec<String>) {
        match v {
            Value::Object(m) => m
                .iter()
                .for_each(|(k, x)| numbers(x, format!("{at}/{k}"), out)),
            Value::Array(a) => a
                .iter()
                .enumerate()
                .for_each(|(i, x)| numbers(x, format!("{at}/{i}"), out)),
            Value::Number(_) => out.push(at),
            _ => {}
        }
    }
    let mut v: Value = serde_json::from_str(text).expect("a seed is JSON");
    let mut paths = Vec::new();
    numbers(&v, String::new(), &mut paths);
    for &(at, op) in ops {
        let Some(Value::Number(n)) = v.pointer_mut(&paths[at as usize % paths.len()]) else {
            continue;
        };
        let x = n.as_f64().unwrap_or(0.0);
        let y = match op % 6 {
            0 => x + 1.0,
            1 => x - 1.0,
            2 => x * 1.001,
            3 => x * 0.5,
            4 => -x,
            _ => f64::from_bits(x.to_bits() + 1),
        };
        // An integer (the version) stays one, so the loader reads it as one.
        *n = match n.as_u64() {
            Some(_) if y >= 0.0 && y.fract() == 0.0 => serde_json::Number::from(y as u64),
            _ => serde_json::Number::from_f64(y).unwrap_or_else(|| n.clone()),
        };
    }
    v.to_string()
}

#[test]
fn fuzz_model_file() {
    use serde_json::Value;
    static N: AtomicU64 = AtomicU64::new(0);
    static ACCEPTED: [AtomicU64; 2] = [AtomicU64::new(0), AtomicU64::new(0)];
    let seeds = model_seeds();
    for (i, s) in seeds.iter().enumerate() {
        let m = ModifiedPi::from_json(s).unwrap_or_else(|e| panic!("a seed is refused: {e}"));
        assert_eq!(m.duhem().is_some(), i >= 2, "version {}: {s}", 1 + i / 2);
    }
    bolero::check!()
        .with_type::<(u8, u8, Vec<(u16, u8)>, Vec<(u16, u8)>, String)>()
        .for_each(|(mode, which, nudges, ops, junk)| {
            N.fetch_add(1, Ordering::Relaxed);
            let seed = &seeds[*which as usize % seeds.len()];
            // A few changes at a time (0 to 3 of each), so that some files are still accepted.
            let few = |v: &[(u16, u8)]| v[..v.len().min(usize::from(*mode / 3 % 4))].to_vec();
            let (nudges, ops) = (few(nudges), few(ops));
            let text = match mode % 3 {
                0 => junk.clone(),
                1 => mutate_lines(seed, &ops, junk),
                _ => mutate_json(&perturb_numbers(seed, &nudges), &ops, junk),
            };
            let m = match ModifiedPi::from_json(&text) {
                Ok(m) => m,
                Err(e) => {
                    assert!(!e.to_string().is_empty(), "a refusal without a reason");
                    return;
                }
            };
            ACCEPTED[usize::from(m.duhem().is_some())].fetch_add(1, Ordering::Relaxed);
            // An accepted model is invertible: the inverse of its own output is finite.
            let inverse = m.inverse();
            let mut state = vec![0.0; inverse.n_play()];
            inverse.state_from_forward(&m.rest_state(m.input_offset()), &mut state);
            let v = inverse.invert(&[1.0, 5.0, 2.0], &mut state);
            assert!(v.iter().all(|x| x.is_finite()), "{v:?}");
            // Saved and loaded again it reads back equal ...
            let saved = m.to_json(None);
            let back = ModifiedPi::from_json(&saved)
                .unwrap_or_else(|e| panic!("a saved model is refused: {e}\n{saved}"));
            assert_eq!(back, m, "the model read back otherwise from\n{saved}");
            // ... and holds what the file said, value for value (nothing dropped or misread).
            let (file, out): (Value, Value) = (
                serde_json::from_str(&text).unwrap(),
                serde_json::from_str(&saved).unwrap(),
            );
            let version = if m.duhem().is_some() { 2 } else { 1 };
            assert_eq!(out["version"], version, "{saved}");
            for key in [
                "/format",
                "/units/input",
                "/units/output",
                "/input_offset",
                "/play_offset",
                "/output_offset",
                "/play/thresholds",
                "/play/weights",
                "/dead_zone/thresholds",
                "/dead_zone/weights",
                "/duhem/rates_per_v",
                "/duhem/asymmetry",
                "/duhem/weights",
            ] {
                let (a, b) = (file.pointer(key), out.pointer(key));
                assert!(
                    same_values(a, b),
                    "{key}: the file has {a:?}, the model saves {b:?}"
                );
            }
        });
    report("model file", &N);
    let [v1, v2] = ACCEPTED.each_ref().map(|n| n.load(Ordering::Relaxed));
    eprintln!("fuzz model file: {v1} version-1 and {v2} version-2 models accepted");
    // Both loaders are reached past their checks.
    assert!(v1 > 0 && v2 > 0, "accepted: {v1} version 1, {v2} version 2");
}

/// JSON values equal with numbers compared as f64 (`0` and `0.0` are the same number).
fn same_values(a: Option<&serde_json::Value>, b: Option<&serde_json::Value>) -> bool {
    use serde_json::Value;
    match (a, b) {
        (Some(Value::Number(x)), Some(Value::Number(y))) => x.as_f64() == y.as_f64(),
        (Some(Value::Array(x)), Some(Value::Array(y))) => {
            x.len() == y.len() && x.iter().zip(y).all(|(p, q)| same_values(Some(p), Some(q)))
        }
        (a, b) => a == b,
    }
}

/// The calibration files a node reads (`slave-node --calibration`, `master-node
/// --calibration`): what is accepted applies to the configuration without a panic, and what
/// the configuration then accepts is valid; an accepted file writes back as itself. The two
/// seeds were written by `teleop calibrate --role slave|master` against `teleop plant serve`.
#[test]
fn fuzz_calibration_file() {
    static N: AtomicU64 = AtomicU64::new(0);
    static ACCEPTED: AtomicU64 = AtomicU64::new(0);
    let seeds = [
        include_str!("data/calibration-slave.json"),
        include_str!("data/calibration-master.json"),
    ];
    for s in seeds {
        assert!(CalibrationFile::from_json(s).is_ok(), "a seed is refused");
    }
    bolero::check!()
        .with_type::<(Vec<(u16, u8)>, String, bool, bool)>()
        .for_each(|(ops, junk, raw, master)| {
            N.fetch_add(1, Ordering::Relaxed);
            let text = if *raw {
                junk.clone()
            } else {
                mutate_json(seeds[usize::from(*master)], ops, junk)
            };
            let Ok(file) = CalibrationFile::from_json(&text) else {
                return;
            };
            ACCEPTED.fetch_add(1, Ordering::Relaxed);
            assert_eq!(
                CalibrationFile::from_json(&file.to_json()).as_ref(),
                Ok(&file)
            );
            let mut cfg = Config::default();
            if let Ok(s) = file.slave() {
                s.apply(&mut cfg.slave.nominal, &mut cfg.slave.control);
            }
            if let Ok(m) = file.master() {
                m.apply(&mut cfg.master.nominal);
            }
            if cfg.validate().is_ok() {
                // What a node would then run with: its sides build.
                let _ = cfg.slave_side();
                let _ = cfg.sim_slave();
            }
        });
    report("calibration file", &N);
    // Mutated files past the parser and the checks, so the target reaches `apply`.
    eprintln!(
        "fuzz calibration file: {} accepted",
        ACCEPTED.load(Ordering::Relaxed)
    );
}

/// Mutates a JSON file's values: `ops` pick leaves (numbers, strings, booleans, nulls) and
/// replace them (0, −1, 1e308, a subnormal, 1e9, 0.5, a string, an array, null, fuzzer text)
/// or drop them from their object.
fn mutate_json(text: &str, ops: &[(u16, u8)], junk: &str) -> String {
    use serde_json::{json, Value};
    fn leaves(v: &Value, at: String, out: &mut Vec<String>) {
        match v {
            Value::Object(m) => m
                .iter()
                .for_each(|(k, x)| leaves(x, format!("{at}/{k}"), out)),
            Value::Array(a) => a
                .iter()
                .enumerate()
                .for_each(|(i, x)| leaves(x, format!("{at}/{i}"), out)),
            _ => out.push(at),
        }
    }
    let mut v: Value = serde_json::from_str(text).expect("a seed is JSON");
    for &(at, op) in ops {
        let mut paths = Vec::new();
        leaves(&v, String::new(), &mut paths);
        if paths.is_empty() {
            break;
        }
        let path = &paths[at as usize % paths.len()];
        let values = [
            json!(0),
            json!(-1),
            json!(1e308),
            json!(-1e-320),
            json!(1e9),
            json!(0.5),
            json!("x"),
            json!([]),
            Value::Null,
            json!(junk),
        ];
        if op as usize >= values.len() * 20 {
            let (parent, key) = path.rsplit_once('/').unwrap_or(("", path));
            if let Some(Value::Object(m)) = v.pointer_mut(parent) {
                m.remove(key);
            }
        } else if let Some(x) = v.pointer_mut(path) {
            *x = values[op as usize % values.len()].clone();
        }
    }
    v.to_string()
}
