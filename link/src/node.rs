//! What every node binary does around its loop: the shared command-line flags, loading and
//! overriding the configuration, the machine-readable start-up and summary lines, and the
//! mapping of failures to exit codes (2: bad input, 1: a run that failed).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, ValueEnum};
use serde::Serialize;
use teleop_common::config::{Config, DriverKind, DriverParams};
use teleop_common::plant::Scenario;

/// Flags both nodes take.
#[derive(Debug, Clone, Args)]
pub struct NodeArgs {
    /// Configuration file (TOML, the same as the simulator's); flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; replaces the config's list).
    #[arg(long)]
    pub listen: Vec<String>,
    /// Zenoh endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable; replaces the config's list).
    #[arg(long)]
    pub connect: Vec<String>,
    /// Name of the master–slave pair (key expressions teleop/<pair>/…).
    #[arg(long)]
    pub pair: Option<String>,
    /// Zenoh JSON5 configuration file passed through (mode, TLS, authentication, …).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Record this node's signals to a CSV file (flushed every second, completed on exit).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Stop after this many seconds (the master: of the operator's task; default: until
    /// SIGINT/SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Force scale kf (overrides the config).
    #[arg(long)]
    pub kf: Option<f64>,
    /// Expected delays T1,T2 in seconds, for the Llewellyn check of the running gains.
    #[arg(long)]
    pub delay: Option<String>,
    /// Seed of the simulated hardware's noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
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

/// `--scenario` values (the simulator, the nodes and the plant server share them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ScenarioArg {
    /// Multi-frequency motion, no contact.
    FreeMotion,
    /// The paper's task: home → wall → push → hold → home, repeated.
    Contact,
}

impl From<ScenarioArg> for Scenario {
    fn from(s: ScenarioArg) -> Scenario {
        match s {
            ScenarioArg::FreeMotion => Scenario::FreeMotion,
            ScenarioArg::Contact => Scenario::Contact,
        }
    }
}

/// A node failure with its exit code.
#[derive(Debug)]
pub struct NodeError {
    pub message: String,
    pub code: u8,
}

impl NodeError {
    pub fn bad_input(m: impl std::fmt::Display) -> NodeError {
        NodeError {
            message: m.to_string(),
            code: 2,
        }
    }
    pub fn failure(m: impl std::fmt::Display) -> NodeError {
        NodeError {
            message: m.to_string(),
            code: 1,
        }
    }
}

impl NodeArgs {
    /// The configuration with these flags applied, validated.
    pub fn config(&self) -> Result<Config, NodeError> {
        let mut cfg = match &self.config {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .map_err(|e| NodeError::bad_input(format!("{}: {e}", p.display())))?;
                Config::from_toml(&text)
                    .map_err(|e| NodeError::bad_input(format!("{}: {e}", p.display())))?
            }
            None => Config::default(),
        };
        if let Some(pair) = &self.pair {
            cfg.link.pair = pair.clone();
        }
        if let Some(z) = &self.zenoh_config {
            if !z.is_file() {
                return Err(NodeError::bad_input(format!(
                    "--zenoh-config {}: no such file",
                    z.display()
                )));
            }
            cfg.link.zenoh_config = z.display().to_string();
        }
        if let Some(kf) = self.kf {
            cfg.teleop.kf = kf;
        }
        if let Some(d) = &self.delay {
            let (t1, t2) =
                parse_delay(d).map_err(|e| NodeError::bad_input(format!("--delay {d}: {e}")))?;
            cfg.teleop.t1_s = t1;
            cfg.teleop.t2_s = t2;
        }
        if let Some(d) = self.duration {
            if !(d.is_finite() && d > 0.0) {
                return Err(NodeError::bad_input(format!(
                    "--duration {d}: must be a positive number of seconds"
                )));
            }
        }
        for e in self.listen.iter().chain(&self.connect) {
            teleop_common::config::check_endpoint(e)
                .map_err(|m| NodeError::bad_input(format!("endpoint {m}")))?;
        }
        cfg.validate().map_err(NodeError::bad_input)?;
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

/// `T1,T2` or one value for both (seconds).
pub fn parse_delay(s: &str) -> Result<(f64, f64), String> {
    let vals: Result<Vec<f64>, _> = s.split(',').map(|p| p.trim().parse::<f64>()).collect();
    let vals = vals.map_err(|_| "expected T1,T2 in seconds".to_string())?;
    let ok = |v: f64| v.is_finite() && (0.0..=60.0).contains(&v);
    match vals.as_slice() {
        [a, b] if ok(*a) && ok(*b) => Ok((*a, *b)),
        [a] if ok(*a) => Ok((*a, *a)),
        _ => Err("expected T1,T2 in seconds, each within 0…60".into()),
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

/// A node binary's `main`: parse the flags (help, version and errors as `teleop` does), set up
/// logging, run `body`, and map its result to the exit code.
pub fn node_main<T: clap::Parser>(role: &str, body: fn(&T) -> Result<(), NodeError>) -> ExitCode {
    let args: T = match parse_args(role) {
        Ok(a) => a,
        Err(code) => return code,
    };
    crate::logging::init();
    exit_with(role, body(&args))
}

/// Runs a node's body and turns its error into a one-line message and an exit code.
pub fn exit_with(role: &str, result: Result<(), NodeError>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{role}-node: error: {}", e.message);
            ExitCode::from(e.code)
        }
    }
}

/// Parses the command line like `teleop` does: `--help`/`--version` printed, any other
/// argument error reported as one line with exit code 2.
pub fn parse_args<T: clap::Parser>(role: &str) -> Result<T, ExitCode> {
    use clap::error::ErrorKind;
    T::try_parse().map_err(|e| match e.kind() {
        ErrorKind::DisplayHelp | ErrorKind::DisplayVersion => {
            let _ = e.print();
            ExitCode::SUCCESS
        }
        _ => {
            let text = e.render().to_string();
            let msg: Vec<&str> = text
                .lines()
                .take_while(|l| !l.starts_with("Usage:"))
                .map(str::trim)
                .filter(|l| !l.is_empty() && !l.starts_with("tip:") && !l.starts_with("For more"))
                .collect();
            let msg = msg.join(" ");
            eprintln!("{role}-node: {msg} (see --help)");
            ExitCode::from(2)
        }
    })
}

/// What both nodes report about their loop, link and hardware (flattened into the summaries).
#[derive(Debug, Clone, Serialize)]
pub struct LoopReport {
    pub driver: &'static str,
    pub rate_hz: f64,
    pub thread: crate::rt::ThreadSetup,
    pub loop_timing: crate::rt::LatenessSummary,
    /// Deadlines passed over after late wake-ups (`udp` drivers; `sim` drivers catch up).
    pub skipped_periods: u64,
    pub rx: crate::inbox::RxCounts,
    pub tx: crate::zenoh_link::TxCounts,
    /// Accepted peer messages, and those dropped as stale or out of order.
    pub accepted: u64,
    pub out_of_order: u64,
    /// Times the hardware stopped answering past `max_missed_periods`, and periods without a
    /// reading in all.
    pub hardware_losses: u64,
    pub missed_readings: u64,
    pub driver_stats: Option<serde_json::Value>,
    pub last_rtt_s: Option<f64>,
    pub recording: Option<crate::recorder::RecordingSummary>,
}

/// The hardware side of a finished loop, for [`LoopReport::gather`].
pub struct DriverReport {
    pub name: &'static str,
    pub stats: Option<serde_json::Value>,
}

impl LoopReport {
    /// Collects the report from the loop's parts once it has stopped.
    pub fn gather(
        driver: DriverReport,
        rate_hz: f64,
        thread: crate::rt::ThreadSetup,
        timer: &crate::rt::LoopTimer,
        (rx, tx): (crate::inbox::RxCounts, crate::zenoh_link::TxCounts),
        peer: &crate::peer::PeerStream,
        guard: &crate::hardware::ReadingGuard,
    ) -> LoopReport {
        LoopReport {
            driver: driver.name,
            rate_hz,
            thread,
            loop_timing: timer.lateness.summary(),
            skipped_periods: timer.skipped,
            rx,
            tx,
            accepted: peer.accepted,
            out_of_order: peer.out_of_order,
            hardware_losses: guard.losses,
            missed_readings: guard.missed_total,
            driver_stats: driver.stats,
            last_rtt_s: Some(peer.rtt_s()).filter(|r| r.is_finite()),
            recording: None,
        }
    }
}

/// A recorder for `path`, or a sink that records nothing.
pub fn open_recorder<R: crate::recorder::Row>(
    path: Option<&std::path::Path>,
) -> Result<
    (
        crate::recorder::RecordSink<R>,
        Option<crate::recorder::Recorder>,
    ),
    NodeError,
> {
    match path {
        Some(p) => {
            let (s, r) = crate::recorder::start::<R>(p, 1 << 16)
                .map_err(|e| NodeError::bad_input(format!("{}: {e}", p.display())))?;
            Ok((s, Some(r)))
        }
        None => Ok((crate::recorder::RecordSink::none(), None)),
    }
}
