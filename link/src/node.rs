//! What every node binary does around its loop: the shared command-line flags, loading and
//! overriding the configuration, the machine-readable `<ROLE> READY|SUMMARY {json}` lines, and
//! `main` (exit codes through `teleop_common::exit`: 2 bad input, 1 a run that failed).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, ValueEnum};
use serde::Serialize;
use teleop_common::config::{check_endpoint, Config};
use teleop_common::driver::{DriverKind, DriverParams};
use teleop_common::exit::{self, CliError, CliResult};
use teleop_common::plant::Scenario;
use teleop_common::stability::StabilizerKind;

use crate::mcap_record::Attachment;

use crate::recorder::RunInfo;

/// The longest `--duration` of a node or service (s): about 31 years; without the flag it
/// runs until stopped. `teleop router`, `view` and `estop` take the same bound.
pub const DURATION_MAX_S: f64 = 1e9;

/// Flags both nodes take.
#[derive(Debug, Clone, Args)]
pub struct NodeArgs {
    /// Configuration file (TOML, the same as the simulator's); flags override it.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; replaces the config's list).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Zenoh endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable; replaces the config's list).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Go through this Zenoh router (`teleop router`, `zenohd`), e.g. tcp/10.0.0.1:7447, as a
    /// Zenoh client (repeatable; replaces the config's `[link] router`; --listen and --connect
    /// are then not used).
    #[arg(long, value_name = "ENDPOINT", conflicts_with_all = ["listen", "connect"])]
    pub router: Vec<String>,
    /// Name of the master–slave pair (key expressions teleop/<pair>/…).
    #[arg(long)]
    pub pair: Option<String>,
    /// Zenoh JSON5 configuration file passed through (mode, TLS, authentication, …).
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Secure the link with the pair's certificates from `teleop certs`: QUIC (TLS 1.3) with
    /// mutual authentication, quic/HOST:PORT endpoints, access control by role.
    #[arg(long, value_name = "DIR", conflicts_with = "insecure")]
    pub secure: Option<PathBuf>,
    /// Plain TCP/UDP even if the configuration names a certificate folder.
    #[arg(long)]
    pub insecure: bool,
    /// Record this node's signals to FILE: MCAP if it ends in .mcap (Foxglove, PlotJuggler;
    /// a chunk every second), CSV otherwise. Repeatable (e.g. run.csv and run.mcap); each file
    /// is flushed every second and completed on exit.
    #[arg(long, value_name = "FILE")]
    pub record: Vec<PathBuf>,
    /// Stop this many seconds after the pair first engaged (default: run until SIGINT or
    /// SIGTERM). The master counts the operator's task (with its simulated operator), the slave
    /// the time since it first engaged: started together, both end together; a node that
    /// never engages runs until stopped.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Force scale kf (overrides the config).
    #[arg(long)]
    pub kf: Option<f64>,
    /// Expected delays T1,T2 in seconds, for the Llewellyn check of the running gains.
    #[arg(long, value_name = "T1,T2", value_parser = parse_delay)]
    pub delay: Option<(f64, f64)>,
    /// Seed of the simulated hardware's noise.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub seed: u64,
    /// This node shares its host's cores with the rest of the pair (the loopback demo, tests
    /// on one machine): cap the loop's and the publisher's spin at
    /// `link.shared_host_spin_cap_us`, so the spinning threads leave the others a core.
    #[arg(long)]
    pub shared_host: bool,
    /// Stabiliser of the master (default: the config's `[stabilizer] kind`, itself llewellyn).
    #[arg(long, value_enum)]
    pub stabilizer: Option<StabilizerArg>,
}

/// Which hardware a node drives: the flags both nodes take after [`NodeArgs`].
#[derive(Debug, Clone, Args)]
pub struct HardwareArgs {
    /// Hardware driver (default: the config's `<role>.driver.kind`, itself `sim` by default).
    #[arg(long, value_enum)]
    pub driver: Option<DriverArg>,
    /// The rig's UDP address IP:PORT (`udp` driver; default: the config's `<role>.driver.peer`).
    #[arg(long)]
    pub rig: Option<String>,
    /// The simulated task (sim driver): the operator's motion on the master, the cantilever
    /// or its absence on the slave.
    #[arg(long, value_enum, default_value_t = ScenarioArg::Contact)]
    pub scenario: ScenarioArg,
    /// With the `udp` driver, run without a model of the rig's own plant: the controller then
    /// uses the simulated plant's (the slave's hysteresis model identified on the simulated
    /// stage; the master's [master.nominal], not fitted to the rig). Without this flag the node
    /// refuses to start.
    #[arg(long)]
    pub allow_uncalibrated: bool,
}

impl HardwareArgs {
    /// Applies `--driver` and `--rig` to this node's driver section of the config.
    pub fn apply(&self, driver: &mut DriverParams) {
        if let Some(r) = &self.rig {
            driver.peer = r.clone();
        }
        if let Some(d) = self.driver {
            driver.kind = d.into();
        }
    }
}

/// `--driver` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DriverArg {
    /// The built-in simulated plant, in lockstep with the loop.
    Sim,
    /// An external rig or plant process over UDP (`teleop plant serve`).
    Udp,
}

impl From<DriverArg> for DriverKind {
    fn from(d: DriverArg) -> DriverKind {
        match d {
            DriverArg::Sim => DriverKind::Sim,
            DriverArg::Udp => DriverKind::Udp,
        }
    }
}

/// `--stabilizer` values (the simulator, the demo and the nodes share them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum StabilizerArg {
    /// The paper's fixed design: `[master.impedance]` as configured.
    Llewellyn,
    /// b̄m re-designed online from the measured round trip (`[stabilizer]`).
    Adaptive,
    /// Time-domain passivity of the delayed channel over a low fixed b̄m
    /// (`[stabilizer.tdpa]`).
    Tdpa,
}

impl From<StabilizerArg> for StabilizerKind {
    fn from(s: StabilizerArg) -> StabilizerKind {
        match s {
            StabilizerArg::Llewellyn => StabilizerKind::Llewellyn,
            StabilizerArg::Adaptive => StabilizerKind::Adaptive,
            StabilizerArg::Tdpa => StabilizerKind::Tdpa,
        }
    }
}

/// `--scenario` values (the simulator, the nodes and the plant server share them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ScenarioArg {
    /// Multi-frequency motion, no contact.
    FreeMotion,
    /// The paper's task: home → wall → push → hold → home, repeated.
    Contact,
    /// The contact task against a stiff wall with a light grip (`[stiff_contact]`).
    StiffContact,
}

impl From<ScenarioArg> for Scenario {
    fn from(s: ScenarioArg) -> Scenario {
        match s {
            ScenarioArg::FreeMotion => Scenario::FreeMotion,
            ScenarioArg::Contact => Scenario::Contact,
            ScenarioArg::StiffContact => Scenario::StiffContact,
        }
    }
}

impl NodeArgs {
    /// The configuration with these flags applied, validated.
    pub fn config(&self) -> CliResult<Config> {
        let mut cfg = load_config(self.config.as_deref())?;
        if self.shared_host {
            cfg.link.cap_spins_for_a_shared_host();
        }
        if let Some(pair) = &self.pair {
            cfg.link.pair = pair.clone();
        }
        if let Some(z) = &self.zenoh_config {
            // Read here, so a file that is not one is refused before anything starts.
            crate::zenoh_link::load_config_file(z)
                .map_err(|e| CliError::bad_input(format!("--zenoh-config {e}")))?;
            cfg.link.zenoh_config = z.display().to_string();
        }
        for r in &self.record {
            check_record_path(r)?;
            let inputs = [self.config.as_deref(), self.zenoh_config.as_deref()];
            let inputs: Vec<_> = ["--config", "--zenoh-config"]
                .into_iter()
                .zip(inputs)
                .filter_map(|(f, p)| Some((f, p?)))
                .collect();
            refuse_output_over_input(("--record", r), &inputs)?;
        }
        let records: Vec<_> = self
            .record
            .iter()
            .map(|r| ("--record", r.as_path()))
            .collect();
        refuse_shared_outputs(&records)?;
        if let Some(d) = &self.secure {
            cfg.link.security.dir = certs_folder(d, &cfg.link.pair)?;
        }
        if self.insecure {
            cfg.link.security.dir.clear();
        }
        if let Some(kf) = self.kf {
            cfg.teleop.kf = kf;
        }
        if let Some(s) = self.stabilizer {
            cfg.stabilizer.kind = s.into();
        }
        if let Some((t1, t2)) = self.delay {
            cfg.teleop.t1_s = t1;
            cfg.teleop.t2_s = t2;
        }
        if let Some(d) = self.duration {
            // The bound the other long-running commands have (`teleop router`, `view`).
            if !(d.is_finite() && d > 0.0 && d <= DURATION_MAX_S) {
                return Err(CliError::bad_input(format!(
                    "--duration {d}: must be a positive number of seconds, at most {DURATION_MAX_S:e}"
                )));
            }
        }
        if !self.router.is_empty() {
            cfg.link.router = self.router.clone();
        }
        for e in self.listen.iter().chain(&self.connect).chain(&self.router) {
            check_endpoint(e).map_err(|m| CliError::bad_input(format!("endpoint {m}")))?;
        }
        cfg.validate().map_err(CliError::bad_input)?;
        Ok(cfg)
    }

    /// The flag's list if given, else the config's.
    pub fn endpoints(flag: &[String], config: &[String]) -> Vec<String> {
        if flag.is_empty() {
            config.to_vec()
        } else {
            flag.to_vec()
        }
    }
}

/// What a node's MCAP recording attaches: the configuration it runs with (every section, as
/// TOML, so `--config` repeats the run), and `extra` (calibration).
pub fn run_info(cfg: &Config, extra: Vec<Attachment>) -> RunInfo {
    let mut attachments = Vec::new();
    match cfg.to_toml() {
        Ok(t) => attachments.push(Attachment::text("config.toml", "application/toml", t)),
        Err(e) => tracing::warn!("the recording goes without its configuration: {e}"),
    }
    attachments.extend(extra);
    RunInfo {
        info: vec![("version", env!("CARGO_PKG_VERSION").to_string())],
        attachments,
    }
}

/// How a tool joins a running pair (`teleop estop`, `teleop view`): which pair, where, and
/// how secured. The tool speaks with its own role's certificate from the pair's folder.
#[derive(Debug, Clone, Args)]
pub struct PairArgs {
    /// The pair (default: the configuration's `[link] pair`).
    #[arg(long)]
    pub pair: Option<String>,
    /// Zenoh endpoint of a node of the pair, e.g. quic/10.0.0.2:7447 (repeatable; default:
    /// the configuration's `[link] master_connect`).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Configuration file (TOML): the link's namespace, pair and security.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The pair's certificate folder (`teleop certs`).
    #[arg(long, value_name = "DIR", conflicts_with = "insecure")]
    pub secure: Option<PathBuf>,
    /// Plain TCP/UDP even if the configuration names a certificate folder.
    #[arg(long)]
    pub insecure: bool,
}

impl PairArgs {
    /// The configuration with these flags applied (its link section validated), and the
    /// endpoints to dial.
    pub fn config(&self) -> CliResult<(Config, Vec<String>)> {
        let mut cfg = load_config(self.config.as_deref())?;
        if let Some(p) = &self.pair {
            cfg.link.pair = p.clone();
        }
        if let Some(d) = &self.secure {
            cfg.link.security.dir = certs_folder(d, &cfg.link.pair)?;
        }
        if self.insecure {
            cfg.link.security.dir.clear();
        }
        cfg.link.validate().map_err(CliError::bad_input)?;
        for e in &self.connect {
            check_endpoint(e).map_err(|m| CliError::bad_input(format!("--connect {m}")))?;
        }
        let connect = if self.connect.is_empty() {
            cfg.link.master_connect.clone()
        } else {
            self.connect.clone()
        };
        Ok((cfg, connect))
    }
}

/// `--record FILE`: a file the node can create, checked before it starts (the recorder opens
/// it only once the link is up).
pub fn check_record_path(path: &Path) -> CliResult {
    check_output_path("--record", path)
}

/// An output file given by `flag`, checked before any work: its folder exists, and it is not
/// a folder itself (a run that fails at its last file would have replaced the others).
pub fn check_output_path(flag: &str, path: &Path) -> CliResult {
    let bad = |why: String| CliError::bad_input(format!("{flag} {}: {why}", path.display()));
    if path.is_dir() {
        return Err(bad("is a folder, not a file".into()));
    }
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    match std::fs::metadata(dir) {
        Ok(m) if m.is_dir() => Ok(()),
        Ok(_) => Err(bad(format!("{} is not a folder", dir.display()))),
        Err(e) => Err(bad(format!("folder {}: {e}", dir.display()))),
    }
}

/// Whether two paths name the same file: by device and inode where both exist, else (outputs
/// not written yet) by their folders' canonical paths and their names.
pub fn same_file(a: &Path, b: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(x), Ok(y)) => (x.dev(), x.ino()) == (y.dev(), y.ino()),
        (Err(_), Err(_)) => {
            let canonical = |p: &Path| {
                let dir = match p.parent() {
                    Some(d) if !d.as_os_str().is_empty() => d,
                    _ => Path::new("."),
                };
                Some(std::fs::canonicalize(dir).ok()?.join(p.file_name()?))
            };
            canonical(a).is_some_and(|x| Some(x) == canonical(b))
        }
        _ => false,
    }
}

/// Refuses an output that is one of the inputs (the same file by any name), before any work:
/// writing it would replace what is being read.
pub fn refuse_output_over_input(output: (&str, &Path), inputs: &[(&str, &Path)]) -> CliResult {
    if std::fs::metadata(output.1).is_err() {
        return Ok(()); // not there yet: it cannot be an input
    }
    for (flag, path) in inputs {
        if same_file(output.1, path) {
            return Err(CliError::bad_input(format!(
                "{} {}: the same file as {flag} {}; writing it would replace the input",
                output.0,
                output.1.display(),
                path.display()
            )));
        }
    }
    Ok(())
}

/// Refuses two outputs on one file (by any name), before any work: one would replace the other.
pub fn refuse_shared_outputs(outputs: &[(&str, &Path)]) -> CliResult {
    for (i, (flag_a, a)) in outputs.iter().enumerate() {
        if let Some((flag_b, b)) = outputs[i + 1..].iter().find(|(_, b)| same_file(a, b)) {
            return Err(CliError::bad_input(format!(
                "{flag_b} {}: the same file as {flag_a} {}; one output would replace the other",
                b.display(),
                a.display()
            )));
        }
    }
    Ok(())
}

/// `--secure DIR`: the pair's certificate folder, which must exist.
pub fn certs_folder(dir: &Path, pair: &str) -> CliResult<String> {
    if !dir.is_dir() {
        return Err(CliError::bad_input(format!(
            "--secure {}: no such folder (make it with teleop certs --pair {pair} --output {})",
            dir.display(),
            dir.display()
        )));
    }
    Ok(dir.display().to_string())
}

/// Loads and validates a configuration file (the error names the file and the key), or the
/// built-in defaults without one.
pub fn load_config(path: Option<&Path>) -> CliResult<Config> {
    let Some(p) = path else {
        return Ok(Config::default());
    };
    let text = std::fs::read_to_string(p)
        .map_err(|e| CliError::bad_input(format!("{}: {e}", p.display())))?;
    Config::from_toml(&text).map_err(|e| CliError::bad_input(format!("{}: {e}", p.display())))
}

/// `--delay T1,T2`, seconds, each within 0…60. Both are always given: a single value was once
/// taken for both, which read as T1 alone to a user who meant one way.
pub fn parse_delay(s: &str) -> Result<(f64, f64), String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let parse = |p: &str| -> Result<f64, String> {
        let v: f64 = p
            .parse()
            .map_err(|_| format!("{p:?} is not a number of seconds"))?;
        if v.is_finite() && (0.0..=teleop_common::checks::MAX_DELAY_S).contains(&v) {
            Ok(v)
        } else {
            Err(format!("{p}: delays must be within 0…60 s"))
        }
    };
    match parts.as_slice() {
        [a, b] => Ok((parse(a)?, parse(b)?)),
        [a] => Err(format!(
            "give both delays, T1,T2 in seconds (master → slave, slave → master), e.g. {a},{a}"
        )),
        _ => Err("expected T1,T2 in seconds, e.g. 0.8,0.7".into()),
    }
}

/// Prints `<ROLE> <WORD> <json>` on stdout and flushes: the lines launchers parse.
pub fn announce(role: &str, word: &str, value: &impl Serialize) {
    use std::io::Write;
    let json = serde_json::to_string(value).unwrap_or_default();
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{} {word} {json}", role.to_uppercase());
    let _ = out.flush();
}

/// A node's `main` on its command line `args` (the first is the program's name): parse the
/// flags (help, version and errors as every binary of the project does), set up logging, run
/// `body`, and map its result to the exit code.
pub fn node_main<T, I, A>(role: &str, args: I, body: fn(&T) -> CliResult) -> ExitCode
where
    T: clap::Parser,
    I: IntoIterator<Item = A>,
    A: Into<std::ffi::OsString> + Clone,
{
    let program = format!("{role}-node");
    let args: T = match exit::parse_args(&program, args) {
        Ok(a) => a,
        Err(code) => return ExitCode::from(code),
    };
    crate::logging::init();
    ExitCode::from(exit::report(&program, body(&args)))
}
