//! Fuzz targets for what netem takes from outside: the control API's settings patches (the
//! JSON body of PATCH /settings, through the same patch-and-validate path the server runs) and
//! `--set`/`netem ctl set` assignments. Structured inputs: valid patches with values mutated,
//! unknown keys, wrong types; plus random text; and settings built field by field (infinities
//! and NaN included, which JSON cannot carry). Nothing may panic; settings that validate are
//! finite and within every key's range, and a refusal is one line naming the key.
//!
//! Long run: `BOLERO_RANDOM_ITERATIONS=10000000 cargo test --release -p netem --test fuzz -- --nocapture`.

use std::io::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::LazyLock;

use netem::settings::{self, DirSettings, LinkKinds, Settings, SettingsError};
use serde_json::{json, Value};

fn report(target: &str, n: &AtomicU64) {
    let _ = writeln!(
        std::io::stderr().lock(),
        "fuzz {target}: {} inputs, 0 panics",
        n.load(Ordering::Relaxed)
    );
}

/// Every key the settings take, from netem's own list (so a new key is fuzzed too), plus an
/// unknown one and an empty one.
static KEYS: LazyLock<Vec<&'static str>> = LazyLock::new(|| {
    let mut k: Vec<&str> = settings::DIR_KEYS.to_vec();
    k.extend_from_slice(settings::TOP_KEYS);
    k.extend(["bogus", ""]);
    k
});

fn value(k: u8, x: f64, s: &str) -> Value {
    match k % 8 {
        0 => json!(x),
        1 => json!(-x),
        2 => json!(x * 1e300),
        3 => json!(s),
        4 => json!(k.is_multiple_of(2)),
        5 => json!(null),
        6 => json!([x]),
        _ => json!({"a": x}),
    }
}

/// Validates `s`: accepted settings are in range ([`assert_in_ranges`]), a refusal is one line
/// that starts with the key it names, a key the settings have.
fn check(s: &Settings, kinds: LinkKinds) {
    match s.validate(kinds) {
        Ok(_) => assert_in_ranges(s, kinds),
        Err(e) => assert_names_a_key(&e, s),
    }
}

/// The ranges of `--help` (`settings::KEYS_HELP`), the README and the errors' own text
/// (delay and jitter at most 60 000 ms), written out here rather than taken from `validate`.
fn assert_in_ranges(s: &Settings, kinds: LinkKinds) {
    for (dir, d) in [("up", &s.up), ("down", &s.down)] {
        let within = |k: &str, v: f64, lo: f64, hi: f64| {
            assert!(
                v.is_finite() && lo <= v && v <= hi,
                "{dir}.{k} = {v} accepted (range [{lo}, {hi}]): {s:?}"
            );
        };
        within("delay_ms", d.delay_ms, 0.0, 60_000.0);
        within("jitter_ms", d.jitter_ms, 0.0, 60_000.0);
        within("jitter_correlation", d.jitter_correlation, 0.0, 1.0);
        assert!(
            d.jitter_correlation < 1.0,
            "{dir}.jitter_correlation = 1 accepted"
        );
        for (k, v) in probabilities(d) {
            within(k, v, 0.0, 1.0);
        }
        if d.rate_kbit != 0.0 {
            within(
                "rate_kbit",
                d.rate_kbit,
                settings::MIN_RATE_KBIT,
                settings::MAX_RATE_KBIT,
            );
        }
        assert!(
            (1..=settings::MAX_QUEUE_BYTES).contains(&d.queue_bytes),
            "{dir}.queue_bytes = {} accepted",
            d.queue_bytes
        );
        assert!(
            !(d.ge_p > 0.0 && d.ge_r == 0.0),
            "{dir}: ge_p > 0 with ge_r = 0 accepted"
        );
        if kinds.tcp && !kinds.udp {
            // All links TCP: nothing that only a datagram can suffer.
            assert!(
                d.loss == 0.0 && !d.ge_active() && d.duplicate == 0.0 && d.reorder == 0.0,
                "{dir}: datagram-only impairments accepted on TCP links: {d:?}"
            );
        }
    }
    let t = s.udp_idle_timeout_s;
    assert!(
        t.is_finite() && t > 0.0 && t <= 86_400.0,
        "udp_idle_timeout_s = {t} accepted"
    );
}

fn probabilities(d: &DirSettings) -> [(&'static str, f64); 7] {
    [
        ("loss", d.loss),
        ("ge_p", d.ge_p),
        ("ge_r", d.ge_r),
        ("ge_loss_bad", d.ge_loss_bad),
        ("ge_loss_good", d.ge_loss_good),
        ("duplicate", d.duplicate),
        ("reorder", d.reorder),
    ]
}

fn assert_names_a_key(e: &SettingsError, s: &Settings) {
    let line = e.to_string();
    let known = match e.key.split_once('.') {
        Some((dir, k)) => matches!(dir, "up" | "down") && settings::DIR_KEYS.contains(&k),
        None => settings::TOP_KEYS.contains(&e.key.as_str()),
    };
    assert!(known, "the refusal names no key: {line:?} for {s:?}");
    assert!(
        line.starts_with(&format!("{}: ", e.key)) && !line.contains('\n') && !e.msg.is_empty(),
        "not one line naming the key: {line:?}"
    );
}

#[test]
fn fuzz_control_api_settings_patch() {
    static N: AtomicU64 = AtomicU64::new(0);
    bolero::check!()
        .with_type::<(Vec<(u8, u8, u8, f64)>, String, bool)>()
        .for_each(|(entries, text, raw)| {
            N.fetch_add(1, Ordering::Relaxed);
            let patch: Value = if *raw {
                match serde_json::from_str(text) {
                    Ok(v) => v,
                    Err(_) => return,
                }
            } else {
                let mut p = json!({});
                for &(dir, key, kind, x) in entries {
                    let k = KEYS[key as usize % KEYS.len()];
                    let v = value(kind, x, text);
                    let entry = match dir % 3 {
                        0 => json!({ k: v }),
                        1 => json!({"up": { k: v }}),
                        _ => json!({"down": { k: v }}),
                    };
                    settings::merge(&mut p, &entry);
                }
                p
            };
            for kinds in [
                LinkKinds {
                    tcp: true,
                    udp: false,
                },
                LinkKinds {
                    tcp: false,
                    udp: true,
                },
            ] {
                if let Ok(s) = Settings::default().patched(&patch) {
                    check(&s, kinds);
                }
            }
        });
    report("control API settings patch", &N);
}

#[test]
fn fuzz_assignments() {
    static N: AtomicU64 = AtomicU64::new(0);
    bolero::check!()
        .with_type::<(u8, String)>()
        .for_each(|(key, rest)| {
            N.fetch_add(1, Ordering::Relaxed);
            for s in [
                rest.clone(),
                format!("{}={rest}", KEYS[*key as usize % KEYS.len()]),
                format!("up.{}={rest}", KEYS[*key as usize % KEYS.len()]),
            ] {
                if let Ok(p) = settings::parse_assignment(&s) {
                    if let Ok(st) = Settings::default().patched(&p) {
                        check(
                            &st,
                            LinkKinds {
                                tcp: true,
                                udp: true,
                            },
                        );
                    }
                }
            }
        });
    report("assignments", &N);
}

/// Settings built field by field, so `validate` sees what JSON cannot carry (±inf, NaN) and
/// every range's edges.
#[test]
fn fuzz_validate() {
    static N: AtomicU64 = AtomicU64::new(0);
    fn pick(which: u8, x: f64) -> f64 {
        const EDGES: [f64; 14] = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            0.0,
            -0.0,
            1.0,
            0.5,
            -1e-300,
            1e-300,
            60_000.0,
            86_400.0,
            settings::MAX_RATE_KBIT,
            1e300,
            1.0 + f64::EPSILON,
        ];
        EDGES.get(which as usize).copied().unwrap_or(x)
    }
    fn field(d: &mut DirSettings, i: u8) -> &mut f64 {
        match i % 11 {
            0 => &mut d.delay_ms,
            1 => &mut d.jitter_ms,
            2 => &mut d.jitter_correlation,
            3 => &mut d.loss,
            4 => &mut d.ge_p,
            5 => &mut d.ge_r,
            6 => &mut d.ge_loss_bad,
            7 => &mut d.ge_loss_good,
            8 => &mut d.duplicate,
            9 => &mut d.reorder,
            _ => &mut d.rate_kbit,
        }
    }
    bolero::check!()
        .with_type::<(Vec<(u8, u8, f64)>, u64, u8, u8)>()
        .for_each(|(sets, queue, queue_pick, kinds)| {
            N.fetch_add(1, Ordering::Relaxed);
            let mut s = Settings::default();
            for &(at, which, x) in sets {
                let v = pick(which % 32, x);
                match at % 23 {
                    22 => s.udp_idle_timeout_s = v,
                    i if i < 11 => *field(&mut s.up, i) = v,
                    i => *field(&mut s.down, i - 11) = v,
                }
            }
            let q = [
                0,
                1,
                settings::MAX_QUEUE_BYTES,
                settings::MAX_QUEUE_BYTES + 1,
            ];
            let q = q.get(*queue_pick as usize % 8).copied().unwrap_or(*queue);
            (s.up.queue_bytes, s.down.queue_bytes) = if queue_pick & 8 == 0 {
                (q, 1_000_000)
            } else {
                (1_000_000, q)
            };
            let kinds = LinkKinds {
                tcp: kinds % 3 != 1,
                udp: kinds % 3 != 0,
            };
            check(&s, kinds);
        });
    report("validate", &N);
}
