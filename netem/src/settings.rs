//! Impairment settings: schema (shared by the JSON API, TOML files and
//! `KEY=VALUE` flags), partial updates and validation.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

/// Distribution of the jitter added to the delay.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum JitterDist {
    /// Uniform in `[-jitter, +jitter]` (Linux netem's table-less default).
    #[default]
    Uniform,
    /// Normal with standard deviation `jitter`.
    Normal,
    /// Pareto (shape 3), shifted to mean 0, standard deviation `jitter`; long right tail.
    Pareto,
    /// 1/4 normal + 3/4 pareto (like Linux netem's table), mean 0, std `jitter`.
    Paretonormal,
}

/// Impairments applied to one direction of every link.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DirSettings {
    /// Constant one-way delay, ms (fractional allowed).
    pub delay_ms: f64,
    /// Jitter, ms: half-width for `uniform`, standard deviation otherwise.
    pub jitter_ms: f64,
    pub jitter_dist: JitterDist,
    /// AR(1) correlation of successive jitter samples, in [0, 1).
    pub jitter_correlation: f64,
    /// UDP only: independent loss probability per datagram, [0, 1].
    pub loss: f64,
    /// UDP only: Gilbert–Elliott P(good→bad) per datagram (netem `gemodel p`). 0 = off.
    pub ge_p: f64,
    /// UDP only: Gilbert–Elliott P(bad→good) per datagram (netem `r`).
    pub ge_r: f64,
    /// UDP only: loss probability in the bad state (netem `1-h`).
    pub ge_loss_bad: f64,
    /// UDP only: loss probability in the good state (netem `1-k`).
    pub ge_loss_good: f64,
    /// UDP only: probability that a datagram is sent twice.
    pub duplicate: f64,
    /// UDP only: probability that a datagram skips the delay (sent at once, so it
    /// overtakes those still delayed), like Linux netem `reorder`.
    pub reorder: f64,
    /// Bottleneck rate, kbit/s (1 kbit = 1000 bit): 0 = unlimited, else in
    /// [1, 1e8].
    pub rate_kbit: f64,
    /// Queue size, bytes, in [1, 64 MiB]. UDP: bound on everything held for one
    /// direction of a link (rate queue and delay line, each datagram counting its
    /// size + 64 bytes), rate limit or not; datagrams beyond it are dropped
    /// (`dropped_queue`). TCP: the rate queue; reading pauses (back-pressure).
    pub queue_bytes: u64,
    /// Partition: UDP datagrams are dropped; TCP data is held (not read, not
    /// sent) until healed.
    pub blackhole: bool,
}

impl Default for DirSettings {
    fn default() -> Self {
        Self {
            delay_ms: 0.0,
            jitter_ms: 0.0,
            jitter_dist: JitterDist::Uniform,
            jitter_correlation: 0.0,
            loss: 0.0,
            ge_p: 0.0,
            ge_r: 1.0,
            ge_loss_bad: 1.0,
            ge_loss_good: 0.0,
            duplicate: 0.0,
            reorder: 0.0,
            rate_kbit: 0.0,
            queue_bytes: 1_000_000,
            blackhole: false,
        }
    }
}

impl DirSettings {
    /// True if Gilbert–Elliott loss can drop anything.
    pub fn ge_active(&self) -> bool {
        (self.ge_p > 0.0 && self.ge_loss_bad > 0.0) || self.ge_loss_good > 0.0
    }

    /// Datagram-only impairments that are set, as (key, value).
    fn datagram_only(&self) -> Vec<(&'static str, f64)> {
        let mut v = Vec::new();
        if self.loss > 0.0 {
            v.push(("loss", self.loss));
        }
        if self.ge_active() {
            v.push(("ge_p", self.ge_p));
        }
        if self.duplicate > 0.0 {
            v.push(("duplicate", self.duplicate));
        }
        if self.reorder > 0.0 {
            v.push(("reorder", self.reorder));
        }
        v
    }
}

/// All runtime-changeable settings of a netem process (applied to all links).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Settings {
    /// Client → upstream.
    pub up: DirSettings,
    /// Upstream → client.
    pub down: DirSettings,
    /// UDP: a client mapping with no traffic for this long is removed, s.
    pub udp_idle_timeout_s: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            up: DirSettings::default(),
            down: DirSettings::default(),
            udp_idle_timeout_s: 60.0,
        }
    }
}

/// One-line description of the settings keys, units and ranges (for --help).
pub const KEYS_HELP: &str = "\
Keys (prefix `up.` or `down.`; no prefix = both directions):
  delay_ms=F            one-way delay, ms (>= 0, fractional ok)
  jitter_ms=F           jitter, ms: half-width for uniform, std dev otherwise
  jitter_dist=NAME      uniform | normal | pareto | paretonormal
  jitter_correlation=F  AR(1) correlation of successive jitter samples, [0, 1)
  loss=P                UDP only: random loss probability, [0, 1]
  ge_p=P ge_r=P         UDP only: Gilbert-Elliott P(good->bad), P(bad->good)
  ge_loss_bad=P         UDP only: loss prob. in bad state (netem 1-h, default 1)
  ge_loss_good=P        UDP only: loss prob. in good state (netem 1-k, default 0)
  duplicate=P           UDP only: duplication probability, [0, 1]
  reorder=P             UDP only: probability a datagram skips the delay, [0, 1]
  rate_kbit=F           bottleneck rate, kbit/s (0 = unlimited, else [1, 1e8])
  queue_bytes=N         queue size, bytes, [1, 67108864] (default 1000000): UDP
                        drops what would exceed it (delay line included, +64 B
                        per datagram); TCP rate queue back-pressure
  blackhole=BOOL        partition: UDP dropped, TCP stalled until false
  udp_idle_timeout_s=F  (no prefix) idle UDP client mapping expiry, s
TCP is a byte stream: loss, ge_*, duplicate and reorder never apply to it.";

/// Slowest rate limit, kbit/s (a 64 KiB datagram then takes ~9 min to pass;
/// anything slower is a partition: use `blackhole`).
pub const MIN_RATE_KBIT: f64 = 1.0;
/// Fastest rate limit, kbit/s (100 Gbit/s).
pub const MAX_RATE_KBIT: f64 = 100_000_000.0;
/// Largest `queue_bytes`: what one direction of a link may hold (64 MiB).
pub const MAX_QUEUE_BYTES: u64 = 64 << 20;

/// A settings error that names the offending key and value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key}: {msg}")]
pub struct SettingsError {
    /// Dotted key, e.g. `up.delay_ms`, or the flag/file that was wrong.
    pub key: String,
    pub msg: String,
}

impl SettingsError {
    pub fn new(key: impl Into<String>, msg: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            msg: msg.into(),
        }
    }
}

/// Which transports the running links use (for applicability checks).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkKinds {
    pub tcp: bool,
    pub udp: bool,
}

/// The keys a direction's settings take (`up.KEY`, `down.KEY`, or bare for both).
pub const DIR_KEYS: &[&str] = &[
    "delay_ms",
    "jitter_ms",
    "jitter_dist",
    "jitter_correlation",
    "loss",
    "ge_p",
    "ge_r",
    "ge_loss_bad",
    "ge_loss_good",
    "duplicate",
    "reorder",
    "rate_kbit",
    "queue_bytes",
    "blackhole",
];
/// The keys of the settings as a whole.
pub const TOP_KEYS: &[&str] = &["udp_idle_timeout_s"];

impl Settings {
    /// Returns these settings with a JSON merge patch applied (RFC 7386:
    /// objects merge, `null` resets a key to its default). A top-level `both`
    /// object is applied to `up` and `down` before their own keys.
    /// The result is type-checked but not range-checked: see [`Settings::validate`].
    pub fn patched(&self, patch: &Value) -> Result<Settings, SettingsError> {
        let Value::Object(patch) = patch else {
            return Err(SettingsError::new("settings", "expected a JSON object"));
        };
        let mut patch = patch.clone();
        let mut cur = serde_json::to_value(self)
            .map_err(|e| SettingsError::new("settings", e.to_string()))?;
        if let Some(both) = patch.remove("both") {
            if !both.is_object() {
                return Err(SettingsError::new("both", "expected an object"));
            }
            merge(&mut cur["up"], &both);
            merge(&mut cur["down"], &both);
        }
        merge(&mut cur, &Value::Object(patch));
        let mut track = serde_path_to_error::Track::new();
        let de = serde_path_to_error::Deserializer::new(&cur, &mut track);
        Settings::deserialize(de).map_err(|e| {
            let path = track.path().to_string();
            let key = if path == "?" || path.is_empty() {
                "settings".to_string()
            } else {
                path
            };
            // serde_json's Value error display is already short and clear.
            SettingsError::new(key, e.to_string())
        })
    }

    /// Each value's own range, without the rules between keys: what a single `--set` or the
    /// settings file must pass even where a later flag replaces the value.
    pub fn validate_ranges(&self) -> Result<(), SettingsError> {
        for (dir, d) in [("up", &self.up), ("down", &self.down)] {
            validate_dir(dir, d)?;
        }
        let t = self.udp_idle_timeout_s;
        if !(t.is_finite() && t > 0.0 && t <= 86_400.0) {
            return Err(SettingsError::new(
                "udp_idle_timeout_s",
                format!("must be in (0, 86400] s, got {t}"),
            ));
        }
        Ok(())
    }

    /// Range checks; returns warnings (set but not applicable to some links).
    pub fn validate(&self, kinds: LinkKinds) -> Result<Vec<String>, SettingsError> {
        self.validate_ranges()?;
        for (dir, d) in [("up", &self.up), ("down", &self.down)] {
            if d.ge_p > 0.0 && d.ge_r == 0.0 {
                return Err(SettingsError::new(
                    format!("{dir}.ge_r"),
                    "must be > 0 when ge_p > 0 (the bad state would never end)",
                ));
            }
        }
        let mut warnings = Vec::new();
        for (dir, d) in [("up", &self.up), ("down", &self.down)] {
            for (k, v) in d.datagram_only() {
                if kinds.tcp && !kinds.udp {
                    return Err(SettingsError::new(
                        format!("{dir}.{k}"),
                        format!(
                            "{v} rejected: applies to UDP datagrams only and all links are TCP \
                             (a byte stream cannot lose, duplicate or reorder data)"
                        ),
                    ));
                }
                if kinds.tcp {
                    warnings.push(format!(
                        "{dir}.{k}={v} applies to UDP links only; TCP links ignore it"
                    ));
                }
            }
        }
        Ok(warnings)
    }

    /// Known keys in `KEY=VALUE` form (for error messages).
    pub fn known_keys() -> String {
        let mut v: Vec<String> = DIR_KEYS.iter().map(|k| format!("[up.|down.]{k}")).collect();
        v.extend(TOP_KEYS.iter().map(|k| k.to_string()));
        v.join(", ")
    }
}

fn validate_dir(dir: &str, d: &DirSettings) -> Result<(), SettingsError> {
    let key = |k: &str| format!("{dir}.{k}");
    let nonneg = |k: &str, v: f64, max: f64, unit: &str| {
        if v.is_finite() && (0.0..=max).contains(&v) {
            Ok(())
        } else {
            Err(SettingsError::new(
                key(k),
                format!(
                    "must be a number in [0, {max}] {unit}, got {}",
                    teleop_common::checks::shown(v)
                ),
            ))
        }
    };
    nonneg("delay_ms", d.delay_ms, 60_000.0, "ms")?;
    nonneg("jitter_ms", d.jitter_ms, 60_000.0, "ms")?;
    nonneg("rate_kbit", d.rate_kbit, MAX_RATE_KBIT, "kbit/s")?;
    if d.rate_kbit > 0.0 && d.rate_kbit < MIN_RATE_KBIT {
        return Err(SettingsError::new(
            key("rate_kbit"),
            format!(
                "must be 0 (unlimited) or in [{MIN_RATE_KBIT}, {MAX_RATE_KBIT}] kbit/s, got {:?}",
                d.rate_kbit
            ),
        ));
    }
    if !(d.jitter_correlation.is_finite() && (0.0..1.0).contains(&d.jitter_correlation)) {
        return Err(SettingsError::new(
            key("jitter_correlation"),
            format!("must be in [0, 1), got {}", d.jitter_correlation),
        ));
    }
    for (k, v) in [
        ("loss", d.loss),
        ("ge_p", d.ge_p),
        ("ge_r", d.ge_r),
        ("ge_loss_bad", d.ge_loss_bad),
        ("ge_loss_good", d.ge_loss_good),
        ("duplicate", d.duplicate),
        ("reorder", d.reorder),
    ] {
        if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
            return Err(SettingsError::new(
                key(k),
                format!("probability must be in [0, 1], got {v}"),
            ));
        }
    }
    if !(1..=MAX_QUEUE_BYTES).contains(&d.queue_bytes) {
        return Err(SettingsError::new(
            key("queue_bytes"),
            format!(
                "must be in [1, {MAX_QUEUE_BYTES}] bytes, got {}",
                d.queue_bytes
            ),
        ));
    }
    Ok(())
}

/// RFC 7386 JSON merge patch of `patch` into `target`.
pub fn merge(target: &mut Value, patch: &Value) {
    match patch {
        Value::Object(p) => {
            if !target.is_object() {
                *target = Value::Object(Map::new());
            }
            if let Value::Object(t) = target {
                for (k, v) in p {
                    if v.is_null() {
                        t.remove(k);
                    } else {
                        merge(t.entry(k.clone()).or_insert(Value::Null), v);
                    }
                }
            }
        }
        other => *target = other.clone(),
    }
}

/// Parses `KEY=VALUE` (e.g. `up.delay_ms=5`, `jitter_dist=normal`,
/// `blackhole=true`) into a JSON merge patch for [`Settings::patched`].
pub fn parse_assignment(s: &str) -> Result<Value, SettingsError> {
    let Some((key, raw)) = s.split_once('=') else {
        return Err(SettingsError::new(s, "expected KEY=VALUE"));
    };
    let key = key.trim();
    let raw = raw.trim();
    let unknown = || {
        SettingsError::new(
            key,
            format!("unknown key (known: {})", Settings::known_keys()),
        )
    };
    let parts: Vec<&str> = key.split('.').collect();
    // JSON has no NaN or infinity: "nan" would otherwise become a string (or, from TOML,
    // null, which resets the key to its default).
    if raw.parse::<f64>().is_ok_and(|v| !v.is_finite()) {
        return Err(SettingsError::new(
            key,
            format!("{raw} is not a finite number"),
        ));
    }
    // Bare numbers/bools become JSON numbers/bools; anything else a string.
    let value = match serde_json::from_str::<Value>(raw) {
        Ok(v @ (Value::Number(_) | Value::Bool(_) | Value::String(_))) => v,
        _ => Value::String(raw.to_string()),
    };
    let mut obj = Map::new();
    let field_in = |obj: &mut Map<String, Value>, dir: &str, field: &str| {
        let mut inner = Map::new();
        inner.insert(field.to_string(), value.clone());
        obj.insert(dir.to_string(), Value::Object(inner));
    };
    // Bare and `both.` keys expand to up and down, so that merging several
    // assignments in order gives "last one wins".
    match parts.as_slice() {
        [dir @ ("up" | "down"), field] if DIR_KEYS.contains(field) => {
            field_in(&mut obj, dir, field)
        }
        [field] | ["both", field] if DIR_KEYS.contains(field) => {
            field_in(&mut obj, "up", field);
            field_in(&mut obj, "down", field);
        }
        [field] if TOP_KEYS.contains(field) => {
            obj.insert(field.to_string(), value);
        }
        _ => return Err(unknown()),
    }
    Ok(Value::Object(obj))
}

/// Reads a TOML settings file (same schema as the JSON API) as a merge patch.
pub fn load_toml_patch(path: &std::path::Path) -> Result<Value, SettingsError> {
    let key = format!("--settings {}", path.display());
    let text =
        std::fs::read_to_string(path).map_err(|e| SettingsError::new(&key, e.to_string()))?;
    let v: toml::Value = toml::from_str(&text).map_err(|e| {
        SettingsError::new(&key, e.to_string().replace('\n', " ").trim().to_string())
    })?;
    refuse_non_finite(&v, "")?;
    serde_json::to_value(v).map_err(|e| SettingsError::new(&key, e.to_string()))
}

/// A NaN or infinity anywhere in a TOML tree, named by its dotted key: JSON has neither, and
/// the conversion would make it null, which resets the key to its default.
fn refuse_non_finite(v: &toml::Value, path: &str) -> Result<(), SettingsError> {
    match v {
        toml::Value::Float(f) if !f.is_finite() => Err(SettingsError::new(
            path,
            format!("{f} is not a finite number"),
        )),
        toml::Value::Table(t) => t.iter().try_for_each(|(k, v)| {
            let p = if path.is_empty() {
                k.clone()
            } else {
                format!("{path}.{k}")
            };
            refuse_non_finite(v, &p)
        }),
        toml::Value::Array(a) => a
            .iter()
            .enumerate()
            .try_for_each(|(i, v)| refuse_non_finite(v, &format!("{path}[{i}]"))),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    const UDP: LinkKinds = LinkKinds {
        tcp: false,
        udp: true,
    };

    #[test]
    fn partial_patch_keeps_other_fields() {
        let s = Settings::default()
            .patched(&json!({"up": {"delay_ms": 5.5}}))
            .unwrap();
        assert_eq!(s.up.delay_ms, 5.5);
        assert_eq!(s.down, DirSettings::default());
        let s2 = s.patched(&json!({"up": {"jitter_ms": 1}})).unwrap();
        assert_eq!(s2.up.delay_ms, 5.5);
        assert_eq!(s2.up.jitter_ms, 1.0);
        let s3 = s2.patched(&json!({"up": {"delay_ms": null}})).unwrap();
        assert_eq!(s3.up.delay_ms, 0.0);
    }

    #[test]
    fn both_applies_to_each_direction_then_specific_wins() {
        let s = Settings::default()
            .patched(&json!({"both": {"delay_ms": 3}, "down": {"delay_ms": 7}}))
            .unwrap();
        assert_eq!(s.up.delay_ms, 3.0);
        assert_eq!(s.down.delay_ms, 7.0);
    }

    #[test]
    fn unknown_and_mistyped_keys_are_named() {
        let e = Settings::default()
            .patched(&json!({"up": {"dlay_ms": 5}}))
            .unwrap_err();
        assert!(e.to_string().contains("dlay_ms"), "{e}");
        let e = Settings::default()
            .patched(&json!({"down": {"delay_ms": "x"}}))
            .unwrap_err();
        assert_eq!(e.key, "down.delay_ms");
        let e = Settings::default()
            .patched(&json!({"up": {"jitter_dist": "gauss"}}))
            .unwrap_err();
        assert_eq!(e.key, "up.jitter_dist");
        assert!(Settings::default().patched(&json!([1])).is_err());
    }

    #[test]
    fn ranges_are_validated() {
        let bad = [
            json!({"up": {"delay_ms": -1}}),
            json!({"down": {"loss": 1.5}}),
            json!({"up": {"jitter_correlation": 1.0}}),
            json!({"up": {"ge_p": 0.1, "ge_r": 0}}),
            json!({"up": {"queue_bytes": 0}}),
            json!({"udp_idle_timeout_s": 0}),
        ];
        for p in bad {
            let s = Settings::default().patched(&p).unwrap();
            assert!(s.validate(UDP).is_err(), "{p} accepted");
        }
        let e = Settings::default()
            .patched(&json!({"down": {"loss": 1.5}}))
            .unwrap()
            .validate(UDP)
            .unwrap_err();
        assert_eq!(e.key, "down.loss");
        assert!(e.msg.contains("1.5"));
    }

    #[test]
    fn rate_and_queue_bounds_are_validated_with_clear_messages() {
        for (rate, ok) in [
            (0.0, true),
            (1.0, true),
            (1e8, true),
            (1e-300, false),
            (0.5, false),
            (1.0e8 + 1.0, false),
            (-1.0, false),
        ] {
            let s = Settings::default()
                .patched(&json!({"up": {"rate_kbit": rate}}))
                .unwrap();
            assert_eq!(s.validate(UDP).is_ok(), ok, "rate_kbit {rate}");
        }
        let e = Settings::default()
            .patched(&json!({"down": {"rate_kbit": 1e-300}}))
            .unwrap()
            .validate(UDP)
            .unwrap_err();
        assert_eq!(e.key, "down.rate_kbit");
        assert!(
            e.msg.contains("0 (unlimited) or in [1, 100000000] kbit/s") && e.msg.contains("1e-300"),
            "{e}"
        );
        for (q, ok) in [
            (1u64, true),
            (MAX_QUEUE_BYTES, true),
            (0, false),
            (MAX_QUEUE_BYTES + 1, false),
            (u64::MAX, false),
        ] {
            let s = Settings::default()
                .patched(&json!({"up": {"queue_bytes": q}}))
                .unwrap();
            assert_eq!(s.validate(UDP).is_ok(), ok, "queue_bytes {q}");
        }
        let e = Settings::default()
            .patched(&json!({"up": {"queue_bytes": u64::MAX}}))
            .unwrap()
            .validate(UDP)
            .unwrap_err();
        assert_eq!(e.key, "up.queue_bytes");
        assert!(e.msg.contains("[1, 67108864] bytes"), "{e}");
        assert!(
            Settings::default().validate(UDP).is_ok(),
            "the defaults are valid"
        );
    }

    #[test]
    fn datagram_only_keys_rejected_for_tcp_only_and_warned_for_mixed() {
        let s = Settings::default()
            .patched(&json!({"up": {"loss": 0.1}}))
            .unwrap();
        let tcp = LinkKinds {
            tcp: true,
            udp: false,
        };
        let e = s.validate(tcp).unwrap_err();
        assert_eq!(e.key, "up.loss");
        let both = LinkKinds {
            tcp: true,
            udp: true,
        };
        assert_eq!(s.validate(both).unwrap().len(), 1);
        assert!(s.validate(UDP).unwrap().is_empty());
    }

    #[test]
    fn assignments_parse() {
        let p = parse_assignment("up.delay_ms=5").unwrap();
        assert_eq!(p, json!({"up": {"delay_ms": 5}}));
        let p = parse_assignment("jitter_dist=normal").unwrap();
        assert_eq!(
            p,
            json!({"up": {"jitter_dist": "normal"}, "down": {"jitter_dist": "normal"}})
        );
        // Merged in order, the last assignment wins.
        let mut m = parse_assignment("up.delay_ms=3").unwrap();
        merge(&mut m, &parse_assignment("delay_ms=5").unwrap());
        let s = Settings::default().patched(&m).unwrap();
        assert_eq!((s.up.delay_ms, s.down.delay_ms), (5.0, 5.0));
        let p = parse_assignment("blackhole=true").unwrap();
        let s = Settings::default().patched(&p).unwrap();
        assert!(s.up.blackhole && s.down.blackhole);
        let p = parse_assignment("udp_idle_timeout_s=2").unwrap();
        assert_eq!(
            Settings::default().patched(&p).unwrap().udp_idle_timeout_s,
            2.0
        );
        assert_eq!(parse_assignment("up.nope=1").unwrap_err().key, "up.nope");
        assert!(parse_assignment("delay_ms").is_err());
        let p = parse_assignment("up.delay_ms=abc").unwrap();
        assert_eq!(
            Settings::default().patched(&p).unwrap_err().key,
            "up.delay_ms"
        );
    }

    #[test]
    fn toml_file_uses_same_schema() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("s.toml");
        std::fs::write(
            &f,
            "udp_idle_timeout_s = 5.0\n[up]\ndelay_ms = 2.5\njitter_dist = \"normal\"\n[down]\nloss = 0.1\n",
        )
        .unwrap();
        let s = Settings::default()
            .patched(&load_toml_patch(&f).unwrap())
            .unwrap();
        assert_eq!(s.up.delay_ms, 2.5);
        assert_eq!(s.up.jitter_dist, JitterDist::Normal);
        assert_eq!(s.down.loss, 0.1);
        assert_eq!(s.udp_idle_timeout_s, 5.0);
        std::fs::write(&f, "[up]\nbogus = 1\n").unwrap();
        let e = Settings::default()
            .patched(&load_toml_patch(&f).unwrap())
            .unwrap_err();
        assert!(e.to_string().contains("bogus"), "{e}");
    }

    #[test]
    fn settings_roundtrip_json() {
        let s = Settings::default();
        let v = serde_json::to_value(s).unwrap();
        assert_eq!(Settings::default().patched(&v).unwrap(), s);
    }
}
