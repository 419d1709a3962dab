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
use teleop_common::hysteresis::{DeadZoneSuperposition, ModifiedPi, PlaySuperposition, Units};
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
/// number, drop the line, duplicate it, replace it with fuzzer text).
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
                if let Some((k, _)) = lines[i].split_once('=') {
                    lines[i] = format!("{k}= {}", NUMBERS[op as usize / 4 % NUMBERS.len()]);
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

#[test]
fn fuzz_model_file() {
    static N: AtomicU64 = AtomicU64::new(0);
    let play = PlaySuperposition::new(vec![0.0, 10.0, 20.0], vec![0.6, 0.2, 0.1]).unwrap();
    let dz = DeadZoneSuperposition::new(vec![0.0, 30.0], vec![1.0, -0.2]).unwrap();
    let model = ModifiedPi::new(play, dz, 0.0, 0.0, 0.0, Units::default()).unwrap();
    let valid = model.to_json(None);
    bolero::check!()
        .with_type::<(Vec<(u16, u8)>, String, bool)>()
        .for_each(|(ops, junk, raw)| {
            N.fetch_add(1, Ordering::Relaxed);
            let text = if *raw {
                junk.clone()
            } else {
                mutate_lines(&valid, ops, junk)
            };
            if let Ok(m) = ModifiedPi::from_json(&text) {
                // An accepted model is invertible: the inverse of its own output is finite.
                let inverse = m.inverse();
                let mut state = vec![0.0; inverse.n_play()];
                inverse.state_from_forward(&m.rest_state(m.input_offset()), &mut state);
                let v = inverse.invert(&[1.0, 5.0, 2.0], &mut state);
                assert!(v.iter().all(|x| x.is_finite()), "{v:?}");
            }
        });
    report("model file", &N);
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
