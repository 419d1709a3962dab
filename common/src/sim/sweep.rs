//! Sweeps: many independent simulator runs, each a set of configuration overrides (dotted keys
//! such as `teleop.kf` or `slave.stage.stiffness_n_per_m`) plus scenario, duration, seed and
//! delay, run in parallel with rayon. Each run is the same deterministic, seeded `sim::run` as
//! one alone, so a sweep's metrics equal the runs' one by one, bit for bit.
//!
//! The file (TOML, or JSON with the same shape):
//!
//! ```toml
//! [defaults]                 # optional: what every run starts from
//! scenario = "contact"       # or "free-motion"
//! duration_s = 20.0
//! seed = 1
//! delay_s = [0.8, 0.7]       # T1, T2 (default: the configuration's)
//! sensor_age_periods = 0
//! set = { "teleop.kf" = 100.0 }
//!
//! [[runs]]
//! name = "soft stage"        # optional: "run N" (1-based) otherwise
//! set = { "slave.stage.stiffness_n_per_m" = 2.0e5, "teleop.kf" = 10.0 }
//!
//! [[runs]]
//! seed = 2
//! scenario = "free-motion"
//! ```
//!
//! A run's `set` is applied over the defaults' `set`, key by key. Every key must name an existing
//! configuration entry (a whole table may be given as a table), and each run's configuration must
//! pass `Config::validate`; errors name the run and the key.

use std::collections::BTreeMap;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{run_with, SimOptions};
use crate::config::Config;
use crate::controller::FeedforwardModel;
use crate::hysteresis::{LinearModel, ModifiedPi};
use crate::metrics::Metrics;
use crate::plant::Scenario;
use crate::side::MasterSideParams;
use crate::stage_identification::startup_model;

/// A run's fields as the file gives them (all optional: the defaults fill them in).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRun {
    name: Option<String>,
    scenario: Option<String>,
    duration_s: Option<f64>,
    seed: Option<u64>,
    #[serde(default, deserialize_with = "t1_t2")]
    delay_s: Option<[f64; 2]>,
    sensor_age_periods: Option<usize>,
    #[serde(default)]
    set: BTreeMap<String, toml::Value>,
}

/// `[T1, T2]`, exactly two numbers: serde's `[f64; 2]` took the first two of a longer TOML
/// array and dropped the rest without a word (and JSON called the third "trailing characters").
fn t1_t2<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<[f64; 2]>, D::Error> {
    let v: Vec<f64> = Deserialize::deserialize(d)?;
    match v[..] {
        [t1, t2] => Ok(Some([t1, t2])),
        _ => Err(serde::de::Error::custom(format!(
            "delay_s: expected [T1, T2] (two numbers of seconds), found {} numbers",
            v.len()
        ))),
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSweep {
    #[serde(default)]
    defaults: RawRun,
    runs: Vec<RawRun>,
}

/// One run of a sweep, complete.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SweepRun {
    pub name: String,
    #[serde(serialize_with = "scenario_name")]
    pub scenario: Scenario,
    pub duration_s: f64,
    pub seed: u64,
    /// `(T1, T2)`, or the configuration's when `None`.
    pub delay_s: Option<(f64, f64)>,
    pub sensor_age_periods: usize,
    /// Dotted configuration keys and their values, applied in key order.
    pub set: BTreeMap<String, toml::Value>,
}

fn scenario_name<S: serde::Serializer>(s: &Scenario, ser: S) -> Result<S::Ok, S::Error> {
    ser.serialize_str(s.name())
}

impl SweepRun {
    /// A run of the default scenario (contact, 60 s, seed 1) with no overrides.
    pub fn new(name: impl Into<String>) -> SweepRun {
        let d = SimOptions::default();
        SweepRun {
            name: name.into(),
            scenario: d.scenario,
            duration_s: d.duration_s,
            seed: d.seed,
            delay_s: None,
            sensor_age_periods: d.sensor_age_periods,
            set: BTreeMap::new(),
        }
    }

    /// The run with `key` set to `value` (a dotted configuration key).
    pub fn with(mut self, key: &str, value: impl Into<toml::Value>) -> SweepRun {
        self.set.insert(key.to_string(), value.into());
        self
    }

    /// The base configuration with this run's delay and overrides applied, validated, and the
    /// run's simulator options. Errors name the run and the key.
    pub fn resolve(&self, base: &Config) -> Result<(Config, SimOptions), String> {
        let fail = |e: String| format!("run {:?}: {e}", self.name);
        let mut cfg = override_config(base, &self.set).map_err(fail)?;
        if let Some((t1, t2)) = self.delay_s {
            crate::checks::delays(&[("delay_s[0]", t1), ("delay_s[1]", t2)]).map_err(fail)?;
            cfg.teleop.t1_s = t1;
            cfg.teleop.t2_s = t2;
        }
        let opts = SimOptions {
            scenario: self.scenario,
            duration_s: self.duration_s,
            seed: self.seed,
            sensor_age_periods: self.sensor_age_periods,
            ..SimOptions::default()
        };
        if self.sensor_age_periods > 100 {
            return Err(fail(format!(
                "sensor_age_periods = {}: at most 100",
                self.sensor_age_periods
            )));
        }
        super::check(&cfg, &opts).map_err(fail)?;
        Ok((cfg, opts))
    }
}

/// Applies dotted-key overrides to a configuration: each key must name an existing entry, and
/// the value must have that entry's type (checked key by key, so the error names the key). The
/// configuration goes through a TOML tree, whose numbers round-trip exactly: the entries no key
/// names stay bit for bit what they were.
pub fn override_config(
    base: &Config,
    set: &BTreeMap<String, toml::Value>,
) -> Result<Config, String> {
    let mut tree = toml::Value::try_from(base).map_err(|e| e.to_string())?;
    let mut cfg = base.clone();
    for (key, value) in set {
        let mut node = &mut tree;
        let mut path = String::new();
        for part in key.split('.') {
            let here = if path.is_empty() {
                "the configuration".to_string()
            } else {
                path.clone()
            };
            node = match node {
                toml::Value::Table(map) => map
                    .get_mut(part)
                    .ok_or_else(|| format!("unknown key {key} ({here} has no {part:?})"))?,
                _ => return Err(format!("unknown key {key} ({here} is not a table)")),
            };
            if !path.is_empty() {
                path.push('.');
            }
            path.push_str(part);
        }
        *node = value.clone();
        cfg = tree
            .clone()
            .try_into()
            .map_err(|e: toml::de::Error| format!("key {key}: {}", e.message()))?;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// Parses a sweep file: JSON when `path_hint` ends in `.json` or the text starts with `{`,
/// TOML otherwise. Errors are one line.
pub fn parse(text: &str, path_hint: &str) -> Result<Vec<SweepRun>, String> {
    let json = path_hint.ends_with(".json") || text.trim_start().starts_with('{');
    let raw: RawSweep = if json {
        serde_json::from_str(text).map_err(|e| e.to_string())?
    } else {
        toml::from_str(text).map_err(|e| e.to_string().replace('\n', " "))?
    };
    if raw.runs.is_empty() {
        return Err("no [[runs]]: a sweep needs at least one run".into());
    }
    let d = &raw.defaults;
    if d.name.is_some() {
        return Err("defaults: a name belongs to a run".into());
    }
    raw.runs
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let name = r.name.clone().unwrap_or_else(|| format!("run {}", i + 1));
            let scenario = match r.scenario.as_ref().or(d.scenario.as_ref()) {
                Some(s) => s
                    .parse()
                    .map_err(|e: String| format!("run {name:?}: scenario: {e}"))?,
                None => SimOptions::default().scenario,
            };
            let mut set = d.set.clone();
            set.extend(r.set.clone());
            Ok(SweepRun {
                scenario,
                duration_s: r
                    .duration_s
                    .or(d.duration_s)
                    .unwrap_or(SimOptions::default().duration_s),
                seed: r.seed.or(d.seed).unwrap_or(SimOptions::default().seed),
                delay_s: r.delay_s.or(d.delay_s).map(|[a, b]| (a, b)),
                sensor_age_periods: r.sensor_age_periods.or(d.sensor_age_periods).unwrap_or(0),
                set,
                name,
            })
        })
        .collect()
}

/// Where the slave's feedforward model comes from.
#[derive(Debug, Clone)]
pub enum ModelSource {
    /// Identified at start-up on each run's simulated stage, as `teleop sim` does (runs with the
    /// same stage and identification settings share one identification).
    StartUp,
    /// One model for every run (its linear model for the no-feedforward ablation too).
    Fixed(Box<ModifiedPi>, LinearModel),
    /// One model per run, in the runs' order (each stage's own calibration).
    PerRun(Vec<(ModifiedPi, LinearModel)>),
}

/// One finished run: its parameters, the configuration's delays and force scale, metrics and
/// speed.
#[derive(Debug, Clone, Serialize)]
pub struct SweepResult {
    #[serde(flatten)]
    pub run: SweepRun,
    pub t1_s: f64,
    pub t2_s: f64,
    pub kf: f64,
    #[serde(flatten)]
    pub metrics: Metrics,
    pub simulated_s: f64,
    pub wall_s: f64,
    pub realtime_factor: f64,
}

/// The key of a configuration's master-side design: all of it (`Debug` prints every field,
/// and every `f64` so that it reads back exactly).
fn design_key(cfg: &Config) -> String {
    format!("{cfg:?}")
}

/// Runs every run of a sweep in parallel (rayon's pool: `RAYON_NUM_THREADS` or one thread per
/// core), results in the runs' order. Every run is resolved first, so a bad key fails before
/// any simulation starts. `done` is called as each run finishes (for a progress display).
pub fn sweep(
    base: &Config,
    runs: &[SweepRun],
    models: &ModelSource,
    done: &(dyn Fn(&SweepResult) + Sync),
) -> Result<Vec<SweepResult>, String> {
    let resolved = runs
        .iter()
        .map(|r| r.resolve(base))
        .collect::<Result<Vec<_>, _>>()?;
    // One identification per distinct stage and identification settings, in parallel.
    let key = |cfg: &Config| {
        serde_json::to_string(&(&cfg.slave.stage, &cfg.identification)).unwrap_or_default()
    };
    let identified: BTreeMap<String, (ModifiedPi, LinearModel)> = match models {
        ModelSource::Fixed(..) | ModelSource::PerRun(_) => BTreeMap::new(),
        ModelSource::StartUp => {
            let mut distinct: BTreeMap<String, &Config> = BTreeMap::new();
            for (cfg, _) in &resolved {
                distinct.entry(key(cfg)).or_insert(cfg);
            }
            distinct
                .into_par_iter()
                .map(|(k, cfg)| {
                    startup_model(&cfg.slave.stage, &cfg.identification)
                        .map(|m| (k, m))
                        .map_err(|e| format!("start-up identification: {e}"))
                })
                .collect::<Result<_, _>>()?
        }
    };
    if let ModelSource::PerRun(m) = models {
        if m.len() != runs.len() {
            return Err(format!("{} models for {} runs", m.len(), runs.len()));
        }
    }
    // The master side's design (Llewellyn's analysis, the adaptive table) once per distinct
    // configuration, not once per run. The whole configuration is the key: runs that differ
    // only in seed, scenario or duration share it. Distinct designs in parallel, as the
    // identifications above.
    let mut distinct: BTreeMap<String, &Config> = BTreeMap::new();
    for (cfg, _) in &resolved {
        distinct.entry(design_key(cfg)).or_insert(cfg);
    }
    let designs: BTreeMap<String, MasterSideParams> = distinct
        .into_par_iter()
        .map(|(k, cfg)| (k, cfg.master_side()))
        .collect();
    runs.par_iter()
        .zip(resolved.par_iter())
        .enumerate()
        .map(|(i, (r, (cfg, opts)))| {
            let (model, linear) = match models {
                ModelSource::Fixed(m, l) => (m.as_ref(), l),
                ModelSource::PerRun(m) => (&m[i].0, &m[i].1),
                ModelSource::StartUp => {
                    let (m, l) = &identified[&key(cfg)];
                    (m, l)
                }
            };
            let ff = FeedforwardModel::select(cfg.slave.control.feedforward, model, linear);
            let out = run_with(cfg, ff, opts, &designs[&design_key(cfg)])
                .map_err(|e| format!("run {:?}: {e}", r.name))?;
            let result = SweepResult {
                run: r.clone(),
                t1_s: cfg.teleop.t1_s,
                t2_s: cfg.teleop.t2_s,
                kf: cfg.teleop.kf,
                metrics: out.metrics,
                simulated_s: out.simulated_s,
                wall_s: out.wall_s,
                realtime_factor: out.realtime_factor,
            };
            done(&result);
            Ok(result)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_parse_with_defaults_and_per_run_overrides() {
        let text = r#"
            [defaults]
            duration_s = 5
            set = { "teleop.kf" = 10 }
            [[runs]]
            name = "a"
            [[runs]]
            seed = 3
            scenario = "free-motion"
            delay_s = [0.1, 0.2]
            set = { "teleop.kf" = 1, "slave.stage.stiffness_n_per_m" = 2e5 }
        "#;
        let runs = parse(text, "s.toml").unwrap();
        assert_eq!(runs.len(), 2);
        assert_eq!((runs[0].name.as_str(), runs[0].duration_s), ("a", 5.0));
        assert_eq!(runs[0].set["teleop.kf"], toml::Value::Integer(10));
        assert_eq!(runs[1].name, "run 2");
        assert_eq!(runs[1].scenario, Scenario::FreeMotion);
        assert_eq!((runs[1].seed, runs[1].delay_s), (3, Some((0.1, 0.2))));
        assert_eq!(runs[1].set["teleop.kf"], toml::Value::Integer(1));
        let (cfg, opts) = runs[1].resolve(&Config::default()).unwrap();
        assert_eq!(cfg.teleop.kf, 1.0);
        assert_eq!(cfg.slave.stage.stiffness_n_per_m, 2e5);
        assert_eq!((cfg.teleop.t1_s, cfg.teleop.t2_s), (0.1, 0.2));
        assert_eq!((opts.seed, opts.duration_s), (3, 5.0));
        let json = r#"{"runs": [{"name": "j", "set": {"slave.control.switching": "sgn"}}]}"#;
        let (cfg, _) = parse(json, "s.json").unwrap()[0]
            .resolve(&Config::default())
            .unwrap();
        assert_eq!(
            cfg.slave.control.switching,
            crate::controller::Switching::Sgn
        );
    }

    #[test]
    fn entries_no_key_names_stay_bit_for_bit() {
        let base = Config::default();
        let set = BTreeMap::from([("teleop.kf".to_string(), toml::Value::Float(3.0))]);
        let cfg = override_config(&base, &set).unwrap();
        assert_eq!(cfg.teleop.kf, 3.0);
        let back = Config {
            teleop: crate::config::TeleopParams {
                kf: base.teleop.kf,
                ..cfg.teleop.clone()
            },
            ..cfg
        };
        assert_eq!(back, base);
        assert_eq!(
            cfg.teleop.kp_um_per_rad.to_bits(),
            base.teleop.kp_um_per_rad.to_bits()
        );
    }

    #[test]
    fn bad_keys_values_and_fields_are_named() {
        let base = Config::default();
        let err = |text: &str| match parse(text, "s.toml") {
            Err(e) => e,
            Ok(runs) => runs
                .iter()
                .map(|r| r.resolve(&base).err().unwrap_or_default())
                .collect::<Vec<_>>()
                .join("|"),
        };
        let e = err("[[runs]]\nname = \"x\"\nset = { \"slave.stage.stifness_n_per_m\" = 1 }");
        assert!(
            e.contains("run \"x\"") && e.contains("slave.stage.stifness_n_per_m"),
            "{e}"
        );
        let e = err("[[runs]]\nset = { \"teleop.kf.x\" = 1 }");
        assert!(
            e.contains("run \"run 1\"") && e.contains("teleop.kf.x"),
            "{e}"
        );
        let e = err("[[runs]]\nset = { \"teleop.kf\" = \"high\" }");
        assert!(e.contains("key teleop.kf"), "{e}");
        let e = err("[[runs]]\nset = { \"teleop.kf\" = -1 }");
        assert!(e.contains("run \"run 1\"") && e.contains("kf"), "{e}");
        // Two delays, not the first two of more.
        for file in [
            "[[runs]]\ndelay_s = [0.8, 0.7, 0.1]",
            "[[runs]]\ndelay_s = [0.8]",
        ] {
            let e = err(file);
            assert!(e.contains("delay_s: expected [T1, T2]"), "{file}: {e}");
        }
        let json = r#"{"defaults": {"delay_s": [0.1, 0.2, 0.3]}, "runs": [{}]}"#;
        let e = parse(json, "s.json").unwrap_err();
        assert!(e.contains("delay_s: expected [T1, T2]"), "{e}");
        // The delay lines hold what is in flight: 1e6 s exhausted the memory.
        let e = err("[[runs]]\ndelay_s = [1e6, 0.1]");
        assert!(
            e.contains("delay_s[0] = 1000000: delays must be within 0 … 60 s"),
            "{e}"
        );
        let e = err("[[runs]]\nset = { \"identification.n_play\" = 9223372036854775807 }");
        assert!(
            e.contains("identification.n_play = 9223372036854775807"),
            "{e}"
        );
        let e = err("[[runs]]\nduration_s = -3");
        assert!(e.contains("run \"run 1\"") && e.contains("duration"), "{e}");
        let e = err("[[runs]]\nscenario = \"walk\"");
        assert!(e.contains("scenario") && e.contains("walk"), "{e}");
        let e = err("[[runs]]\ndurration_s = 3");
        assert!(e.contains("durration_s") && !e.contains('\n'), "{e}");
        assert!(err("[defaults]\nseed = 1").contains("runs"));
    }
}
