//! `teleop sim`: the deterministic one-process teleoperation simulation, its flags (shared with
//! `teleop demo`), the recording and sweeps; the printed metrics in [`report`], the paper's
//! figures in [`figure`].

mod figure;
mod report;

pub use figure::{hysteresis_loops, plot_run, Loops};
pub use report::{merge, print_metrics, title};

use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use teleop_common::calibration::{MasterCalibration, SlaveCalibration};
use teleop_common::config::Config;
use teleop_common::controller::{FeedforwardModel, Switching};
use teleop_common::exit::{CliError, CliResult};
use teleop_common::hysteresis::{LinearModel, ModifiedPi};
use teleop_common::sim::{self, ModelSource, SimOptions};
use teleop_common::stage_identification::startup_model;
use teleop_link::mcap_record::{self, Attachment};

use teleop_link::node::{load_config, parse_delay};

use super::hysteresis::load_stage_model;
use super::io::{print_json, refuse_output_over_input, refuse_shared_outputs, write_atomic};

pub use teleop_link::node::{ScenarioArg, StabilizerArg};

/// Flags shared by `sim` and `demo`: what to run and which parameters to override.
#[derive(Debug, Args, Clone)]
pub struct RunArgs {
    /// Configuration file (TOML); flags override its values.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = ScenarioArg::Contact)]
    pub scenario: ScenarioArg,
    /// Delays T1,T2 in seconds (master → slave, slave → master); default from the config.
    #[arg(long, value_name = "T1,T2", value_parser = parse_delay)]
    pub delay: Option<(f64, f64)>,
    /// Force scale kf; default from the config.
    #[arg(long)]
    pub kf: Option<f64>,
    /// The operator's task (s), counted from engagement, as the master node's --duration; the
    /// alignment before it adds a few seconds (`simulated_s` in the JSON).
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// Seed of every noise source.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub seed: u64,
    /// Hysteresis model file for the slave's feedforward (default: identified at start-up
    /// from the simulated stage's sawtooth record, as in the paper).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Ablation: a linear inverse instead of the inverse PI feedforward.
    #[arg(long)]
    pub no_feedforward: bool,
    /// Ablation: no perturbation estimation.
    #[arg(long)]
    pub no_perturbation_estimation: bool,
    /// Switching function of the sliding-mode term (sgn is the chattering ablation).
    #[arg(long, value_enum)]
    pub switching: Option<SwitchingArg>,
    /// Stabiliser of the master (default: the config's `[stabilizer] kind`, itself llewellyn):
    /// llewellyn is the paper's fixed b̄m; adaptive re-designs b̄m online from the measured
    /// round trip (Llewellyn's smallest passing value × margin); tdpa renders [stabilizer.tdpa]
    /// damping_n_m_s_per_rad with time-domain passivity control (docs/stabilisers.md).
    #[arg(long, value_enum)]
    pub stabilizer: Option<StabilizerArg>,
    /// A calibration file from `teleop calibrate`, applied by the role it states, as the nodes'
    /// --calibration (repeatable: a master's and a slave's): a master's replaces
    /// `[master.nominal]`; a slave's gives the slave's hysteresis model, `[slave.nominal]` and
    /// its perturbation filter.
    #[arg(long, value_name = "CAL.json", alias = "master-calibration")]
    pub calibration: Vec<PathBuf>,
    /// `[master.nominal]` set to the simulated device's own figures (`[master.device]`): the
    /// controller that knows its device exactly, the reference of `force_rendering_error_n`.
    #[arg(long)]
    pub exact_master_model: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SwitchingArg {
    Sat,
    Sgn,
}

#[derive(Debug, Args)]
pub struct SimArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Write the recording to FILE: MCAP if it ends in .mcap (both sides' channels on the
    /// simulated clock, the config and the model attached), else CSV (one row per master tick).
    /// Repeatable (e.g. run.csv and run.mcap), as the nodes' --record.
    #[arg(long, value_name = "FILE")]
    pub record: Vec<PathBuf>,
    /// Write the figures (positions, forces, control signal, hysteresis) to this PNG file.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Periods by which the slave controller's sensor reading lags the stage (0…100): 1 models
    /// what a node's `udp` hardware driver adds.
    #[arg(long, value_name = "N", default_value_t = 0, value_parser = clap::value_parser!(u16).range(0..=100))]
    pub sensor_age_periods: u16,
    /// Step the delays mid-run: AT,T1,T2 in seconds of simulated time (alignment included),
    /// e.g. 20,1.6,1.4 steps a 0.2 s round trip to 3 s at t = 20 s. Messages in flight then
    /// arrive T1 (T2) after they were sent.
    #[arg(long, value_name = "AT,T1,T2", value_parser = parse_delay_step)]
    pub delay_step: Option<(f64, f64, f64)>,
    /// Fraction of the state messages the link loses, each direction, independently
    /// (0 … 1, e.g. 0.1 for 10 %; seeded by --seed).
    #[arg(long, default_value_t = 0.0)]
    pub loss: f64,
    /// Jitter of each direction's delay, standard deviation in ms: a normal AR(1) sequence, one
    /// sample per message, delivered in order (netem's jitter_dist=normal through its stream
    /// relay; seeded by --seed).
    #[arg(long, default_value_t = 0.0)]
    pub jitter_ms: f64,
    /// Correlation of successive jitter samples, [0, 1) (netem's jitter_correlation).
    #[arg(long, default_value_t = 0.0)]
    pub jitter_correlation: f64,
    /// Run a sweep: many independent simulations from FILE, in parallel on every core
    /// (RAYON_NUM_THREADS to limit), one JSON line per run on stdout in the file's order (a JSON
    /// array with --json), a progress bar on stderr when long.
    ///
    /// FILE is TOML (or JSON of the same shape, for a name ending in .json):
    ///
    ///   [defaults]                  # optional, for every run
    ///   duration_s = 20             # the run flags' names: scenario ("contact",
    ///   seed = 1                    # "free-motion"), duration_s, seed,
    ///   delay_s = [0.8, 0.7]        # delay_s = [T1, T2], sensor_age_periods
    ///   set = { "teleop.kf" = 100 } # configuration overrides, dotted keys
    ///
    ///   [[runs]]
    ///   name = "soft stage"         # optional ("run N" otherwise)
    ///   set = { "slave.stage.stiffness_n_per_m" = 2.0e5, "slave.control.switching" = "sgn" }
    ///
    ///   [[runs]]
    ///   scenario = "free-motion"
    ///   seed = 2
    ///
    /// Overrides apply over --config, --delay, --kf and the ablation flags (the base for every
    /// run); a run's set over the defaults'. Each line carries the run's parameters, t1_s, t2_s,
    /// kf, the metrics, simulated_s, wall_s and realtime_factor. The feedforward model is
    /// identified at start-up on each run's stage (once per distinct stage), or --model. A bad
    /// file, key or value fails before any run, naming the run and the key (exit code 2).
    #[arg(long, value_name = "FILE", conflicts_with_all = ["scenario", "duration", "seed", "record", "plot", "sensor_age_periods", "delay_step", "loss", "jitter_ms", "jitter_correlation"], verbatim_doc_comment)]
    pub sweep: Option<PathBuf>,
    /// Print the result as one JSON object on stdout (progress, if any, goes to stderr).
    #[arg(long)]
    pub json: bool,
}

impl RunArgs {
    /// The configuration with this run's overrides applied and validated.
    pub fn config(&self) -> CliResult<Config> {
        let mut cfg = load_config(self.config.as_deref())?;
        if let Some((t1, t2)) = self.delay {
            cfg.teleop.t1_s = t1;
            cfg.teleop.t2_s = t2;
        }
        if let Some(kf) = self.kf {
            cfg.teleop.kf = kf;
        }
        if let Some(s) = self.stabilizer {
            cfg.stabilizer.kind = s.into();
        }
        if self.no_feedforward {
            cfg.slave.control.feedforward = false;
        }
        if self.no_perturbation_estimation {
            cfg.slave.control.perturbation_estimation = false;
        }
        if let Some(s) = self.switching {
            cfg.slave.control.switching = match s {
                SwitchingArg::Sat => Switching::Sat,
                SwitchingArg::Sgn => Switching::Sgn,
            };
        }
        if self.exact_master_model {
            cfg = cfg.with_exact_master_model();
        }
        let (master, slave) = self.calibrations()?;
        if let Some((p, cal)) = &master {
            if self.exact_master_model {
                return Err(CliError::bad_input(format!(
                    "--calibration {}: a master calibration and --exact-master-model both set [master.nominal]; give one",
                    p.display()
                )));
            }
            cal.apply(&mut cfg.master.nominal);
        }
        if let Some((_, cal)) = &slave {
            cal.apply(&mut cfg.slave.nominal, &mut cfg.slave.control);
        }
        cfg.validate().map_err(CliError::bad_input)?;
        Ok(cfg)
    }

    /// The `--calibration` files by role: at most one master's and one slave's.
    #[allow(clippy::type_complexity)]
    pub fn calibrations(
        &self,
    ) -> CliResult<(
        Option<(&Path, MasterCalibration)>,
        Option<(&Path, SlaveCalibration)>,
    )> {
        let (mut master, mut slave) = (None, None);
        for p in &self.calibration {
            let file = super::calibrate::load_calibration(p)?;
            let twice = |role: &str| {
                CliError::bad_input(format!(
                    "--calibration {}: a second {role} calibration (give one master's and one slave's at most)",
                    p.display()
                ))
            };
            if let Some(m) = file.master {
                if master.replace((p.as_path(), m)).is_some() {
                    return Err(twice("master"));
                }
            } else if let Some(s) = file.slave {
                if self.model.is_some() {
                    return Err(CliError::bad_input(format!(
                        "--calibration {}: a slave calibration holds the hysteresis model, so --model goes without it",
                        p.display()
                    )));
                }
                if slave.replace((p.as_path(), s)).is_some() {
                    return Err(twice("slave"));
                }
            }
        }
        Ok((master, slave))
    }

    /// The slave's hysteresis model (file or start-up identification) and the linear model
    /// of the same identification record (used by the no-feedforward ablation).
    pub fn models(&self, cfg: &Config) -> CliResult<(ModifiedPi, LinearModel)> {
        let (identified, linear) = startup_model(&cfg.slave.stage, &cfg.identification)
            .map_err(|e| CliError::failure(format!("start-up identification: {e}")))?;
        let (_, slave) = self.calibrations()?;
        let model = match (&self.model, slave) {
            (_, Some((p, cal))) => cal
                .model()
                .map_err(|e| CliError::bad_input(format!("{}: {e}", p.display())))?,
            (Some(p), None) => load_stage_model(p)?,
            (None, None) => identified,
        };
        Ok((model, linear))
    }

    pub fn options(&self) -> CliResult<SimOptions> {
        if !(self.duration.is_finite() && self.duration > 0.0 && self.duration <= 1e5) {
            return Err(CliError::bad_input(format!(
                "--duration {}: must be a positive number of seconds up to 100000",
                self.duration
            )));
        }
        Ok(SimOptions {
            scenario: self.scenario.into(),
            duration_s: self.duration,
            seed: self.seed,
            ..SimOptions::default()
        })
    }
}

pub fn sim_cmd(a: &SimArgs) -> CliResult {
    if let Some(path) = &a.sweep {
        return sweep_cmd(a, path);
    }
    let outputs: Vec<(&str, &Path)> = a
        .record
        .iter()
        .map(|p| ("--record", p.as_path()))
        .chain(a.plot.as_deref().map(|p| ("--plot", p)))
        .collect();
    let r = &a.run;
    let inputs: Vec<(&str, &Path)> = [("--config", &r.config), ("--model", &r.model)]
        .into_iter()
        .filter_map(|(f, p)| Some((f, p.as_deref()?)))
        .chain(r.calibration.iter().map(|p| ("--calibration", p.as_path())))
        .collect();
    for &(flag, p) in &outputs {
        teleop_link::node::check_output_path(flag, p)?;
        refuse_output_over_input((flag, p), &inputs)?;
    }
    refuse_shared_outputs(&outputs)?;
    if let Some(p) = &a.plot {
        crate::plot::check_png_path("--plot", p)?;
    }
    let cfg = a.run.config()?;
    let mut opts = a.run.options()?;
    opts.sensor_age_periods = usize::from(a.sensor_age_periods);
    opts.delay_step = delay_step_within(a.delay_step, opts.duration_s)?;
    opts.loss = a.loss;
    opts.jitter = (a.jitter_ms * 1e-3, a.jitter_correlation);
    let (model, linear) = a.run.models(&cfg)?;
    let ff = FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear);
    let out = sim::run(&cfg, ff, &opts).map_err(CliError::bad_input)?;
    for path in &a.record {
        if teleop_link::recorder::is_mcap(path) {
            let attachments = vec![
                Attachment::text(
                    "config.toml",
                    "application/toml",
                    cfg.to_toml().map_err(CliError::failure)?,
                ),
                Attachment::text(
                    "calibration/hysteresis-model.json",
                    "application/json",
                    model.to_json(None),
                ),
            ];
            // What a node's `run` record holds, and the run's own parameters.
            let wall_start_unix_ns = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos());
            let info = [
                ("role", "sim".to_string()),
                ("pair", cfg.link.pair.clone()),
                ("scenario", format!("{:?}", opts.scenario)),
                ("seed", opts.seed.to_string()),
                ("slave_rate_hz", cfg.slave.control.rate_hz.to_string()),
                ("master_rate_hz", cfg.master.control.rate_hz.to_string()),
                ("t1_s", cfg.teleop.t1_s.to_string()),
                ("t2_s", cfg.teleop.t2_s.to_string()),
                ("kf", cfg.teleop.kf.to_string()),
                (
                    "wall_stiffness_n_per_m",
                    if opts.scenario.has_contact() {
                        cfg.for_scenario(opts.scenario)
                            .environment
                            .stiffness_n_per_m
                            .to_string()
                    } else {
                        "none".to_string()
                    },
                ),
                ("wall_start_unix_ns", wall_start_unix_ns.to_string()),
                ("version", env!("CARGO_PKG_VERSION").to_string()),
            ];
            let bytes = mcap_record::write_sim(
                std::io::Cursor::new(Vec::new()),
                &out.slave,
                &out.master,
                &info,
                &attachments,
            )
            .map_err(|e| CliError::failure(format!("{}: {e}", path.display())))?
            .into_inner();
            write_atomic(path, &bytes)?;
        } else {
            write_atomic(path, sim::combined_csv(&out).as_bytes())?;
        }
    }
    if let Some(path) = &a.plot {
        let loops = hysteresis_loops(&cfg.slave.stage, &model, &linear, a.run.seed);
        plot_run(
            path,
            &out.slave,
            &out.master,
            &loops,
            &title(&cfg, &opts),
            cfg.stabilizer.kind.name(),
            &out.metrics,
        )?;
    }
    if a.json {
        let mut j = json!({
            "scenario": format!("{:?}", opts.scenario), "duration_s": opts.duration_s,
            "seed": opts.seed, "t1_s": cfg.teleop.t1_s, "t2_s": cfg.teleop.t2_s, "kf": cfg.teleop.kf,
            "realtime_factor": out.realtime_factor, "wall_s": out.wall_s, "simulated_s": out.simulated_s,
            "sensor_age_periods": opts.sensor_age_periods,
            "stabilizer": cfg.stabilizer.kind.name(),
            "delay_step": opts.delay_step.map(|(at, t1, t2)| json!({"at_s": at, "t1_s": t1, "t2_s": t2})),
            "delay_limit_s": out.delay_limit_s, "over_delay_s": out.over_delay_s,
            "torque_limited_periods": out.torque_limited_periods,
            "passivity_unenforced_s": {"master": out.passivity_unenforced_s.0, "slave": out.passivity_unenforced_s.1},
            "passivity_unpaid_j": {"master": out.passivity_unpaid_j.0, "slave": out.passivity_unpaid_j.1},
            "oscillation_trips": out.oscillation_trips,
            "loss": opts.loss, "jitter_ms": a.jitter_ms, "jitter_correlation": a.jitter_correlation,
        });
        merge(&mut j, &out.metrics);
        print_json(&j);
    } else {
        outln!("{}", title(&cfg, &opts));
        print_metrics(&out.metrics);
        if out.over_delay_s > 0.0 {
            outln!(
                "  force feedback held off {:.1} s: the round trip exceeded the {:.3} s the stabiliser is proven for ([stabilizer] delay_guard)",
                out.over_delay_s,
                out.delay_limit_s.unwrap_or(f64::NAN)
            );
        }
        outln!(
            "  realtime factor: {:.0}x ({:.1} s simulated in {:.2} s)",
            out.realtime_factor,
            out.simulated_s,
            out.wall_s
        );
        for p in &a.record {
            outln!("  recording: {}", p.display());
        }
        if let Some(p) = &a.plot {
            outln!("  figures: {}", p.display());
        }
    }
    Ok(())
}

/// `teleop sim --sweep FILE`.
fn sweep_cmd(a: &SimArgs, path: &Path) -> CliResult {
    let cfg = a.run.config()?;
    let text = std::fs::read_to_string(path)
        .map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())))?;
    let runs = sim::sweep::parse(&text, &path.to_string_lossy())
        .map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())))?;
    // Resolve every run before identifying anything: a typo fails at once.
    for r in &runs {
        r.resolve(&cfg)
            .map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())))?;
    }
    // A model given by file (--model, or a slave calibration's) is every run's; otherwise each
    // run's stage is identified.
    let given = a.run.model.is_some() || a.run.calibrations()?.1.is_some();
    let models = if given {
        let (model, linear) = a.run.models(&cfg)?;
        ModelSource::Fixed(Box::new(model), linear)
    } else {
        ModelSource::StartUp
    };
    // A bar only for sweeps long enough to watch (indicatif draws nothing off a terminal).
    let simulated: f64 = runs.iter().map(|r| r.duration_s).sum();
    let bar = if runs.len() > 1 && simulated >= 600.0 {
        ProgressBar::new(runs.len() as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{prefix} {bar:30} {pos}/{len} runs, {elapsed} (eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix("sweep");
    let results = sim::sweep(&cfg, &runs, &models, &|_| bar.inc(1))
        .map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())))?;
    bar.finish_and_clear();
    let lines: Vec<serde_json::Value> = results
        .iter()
        .map(|r| serde_json::to_value(r).unwrap_or_default())
        .collect();
    if a.json {
        print_json(&serde_json::Value::Array(lines));
    } else {
        for l in &lines {
            print_json(l);
        }
    }
    Ok(())
}

/// `--delay-step AT,T1,T2`.
/// `--delay-step` checked against the run's `--duration`: a step after the end is refused (the
/// simulator and the demo's netem step on the same clock).
pub(crate) fn delay_step_within(
    step: Option<(f64, f64, f64)>,
    duration_s: f64,
) -> CliResult<Option<(f64, f64, f64)>> {
    if let Some((at, _, _)) = step.filter(|&(at, _, _)| at > duration_s) {
        return Err(CliError::bad_input(format!(
            "--delay-step: the step at {} s comes after the run's end ({duration_s} s, --duration)",
            teleop_common::checks::shown(at),
        )));
    }
    Ok(step)
}

pub(crate) fn parse_delay_step(s: &str) -> Result<(f64, f64, f64), String> {
    let parts = s.split(',').count();
    if parts != 3 {
        return Err(format!(
            "expected AT,T1,T2, three numbers of seconds (e.g. 20,1.6,1.4), not {parts}"
        ));
    }
    let (at, rest) = s
        .split_once(',')
        .ok_or("expected AT,T1,T2 in seconds, e.g. 20,1.6,1.4")?;
    let at: f64 = at
        .trim()
        .parse()
        .map_err(|_| format!("{at:?} is not a number of seconds"))?;
    if !(at.is_finite() && at >= 0.0) {
        return Err(format!("{at}: the step's time must be non-negative"));
    }
    let (t1, t2) = parse_delay(rest)?;
    Ok((at, t1, t2))
}
