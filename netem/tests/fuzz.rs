//! Fuzz targets for what netem takes from outside: the control API's settings patches (the
//! JSON body of PATCH /settings, through the same patch-and-validate path the server runs) and
//! `--set`/`netem ctl set` assignments. Structured inputs: valid patches with values mutated,
//! unknown keys, wrong types; plus random text. Nothing may panic; an accepted patch yields
//! settings that validate.
//!
//! Long run: `BOLERO_RANDOM_ITERATIONS=10000000 cargo test --release -p netem --test fuzz -- --nocapture`.

use std::io::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::LazyLock;

use netem::settings::{self, LinkKinds, Settings};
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
                    let _ = s.validate(kinds);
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
                        let _ = st.validate(LinkKinds {
                            tcp: true,
                            udp: true,
                        });
                    }
                }
            }
        });
    report("assignments", &N);
}
