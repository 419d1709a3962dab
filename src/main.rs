//! `teleop`: the umbrella command line of the piezo micro-teleoperation stack.

/// `println!` without its panic on a closed stdout (`teleop_common::exit::print_line`).
macro_rules! outln {
    ($($arg:tt)*) => {
        teleop_common::exit::print_line(format_args!($($arg)*))
    };
}

mod cli;
mod plot;

use std::ffi::OsString;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

use cli::hysteresis::{GenerateCmd, HysteresisCmd, IdentifyArgs};

/// Delayed bilateral micro-teleoperation of a piezo nano-stage: hysteresis identification,
/// control, stability analysis, simulation and the distributed master/slave system.
#[derive(Debug, Parser)]
#[command(name = "teleop", version, about, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Generate open-loop records of the simulated piezo stage (CSV: t, voltage, displacement).
    #[command(subcommand)]
    Generate(GenerateCmd),
    /// Identify a modified Prandtl–Ishlinskii model from a voltage/displacement record.
    Identify(IdentifyArgs),
    /// Use an identified model: predict, invert, or evaluate on the simulated stage.
    #[command(subcommand)]
    Hysteresis(HysteresisCmd),
    /// Calibrate a rig's stage over the udp driver: the paper's sawtooth, a small-signal PRBS,
    /// the hysteresis model, gain, resonance, damping, noise, and the controller's nominal plant
    /// (a calibration file for `slave-node --calibration`).
    Calibrate(cli::calibrate::CalibrateArgs),
    /// Llewellyn absolute-stability analysis of the delayed two-port (and the design helper), or
    /// with --slave the sampled slave loop's margins. Exit status 0 when the verdict is stable,
    /// 1 when it is not (after the report), 2 on bad input.
    Stability(cli::stability::StabilityArgs),
    /// Deterministic one-process simulation of the delayed teleoperator, with metrics and plots.
    Sim(cli::sim::SimArgs),
    /// Judge any recording (a simulator's, a node's, a real rig's) by its physical signals only:
    /// the stage against the master's command, contact-force chatter, the master's oscillation,
    /// growth, disengagement. Exit status 0 when stable, 1 when not (after the report), 2 on
    /// bad input.
    Analyze(cli::analyze::AnalyzeArgs),
    /// The loopback demo: slave-node, netem and master-node as separate processes over real
    /// sockets, with the delays injected by netem; metrics from the recordings.
    Demo(cli::demo::DemoArgs),
    /// External plants for the nodes' `udp` driver (hardware-in-the-loop reference rig).
    #[command(subcommand)]
    Plant(cli::plant::PlantCmd),
    /// A pair's certificates for the secure link: a CA and one certificate per role.
    Certs(cli::certs::CertsArgs),
    /// Latch (or release) the slave's emergency stop, and wait for the slave to confirm.
    Estop(cli::estop::EstopArgs),
    /// Serve a running pair's streams live to Foxglove (WebSocket protocol), as an observer.
    View(cli::view::ViewArgs),
    /// A Zenoh router for many pairs: nodes reach it with --router ENDPOINT (Zenoh clients).
    Router(cli::router::RouterArgs),
    /// The slave node, the same program as the `slave-node` binary (`teleop slave-node --help`).
    #[command(
        name = "slave-node",
        disable_help_flag = true,
        disable_version_flag = true
    )]
    SlaveNode(PassThrough),
    /// The master node, the same program as the `master-node` binary.
    #[command(
        name = "master-node",
        disable_help_flag = true,
        disable_version_flag = true
    )]
    MasterNode(PassThrough),
    /// The netem impairment proxy, the same program as the `netem` binary.
    #[command(disable_help_flag = true, disable_version_flag = true)]
    Netem(PassThrough),
}

/// The arguments of a program `teleop` also is (a node, netem), passed on untouched: one
/// binary runs the whole demo, so `cargo run --release -- demo` needs nothing else built.
#[derive(Debug, Args)]
struct PassThrough {
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, num_args = 0..)]
    args: Vec<OsString>,
}

// Counts the control thread's allocations for the nodes' SUMMARY line (`loop.allocations`),
// as the thin node binaries do; other threads pay one thread-local read per allocation.
#[global_allocator]
static ALLOCATOR: teleop_link::alloc_count::CountingAllocator =
    teleop_link::alloc_count::CountingAllocator;

fn main() -> ExitCode {
    let cli: Cli = match teleop_common::exit::parse_args("teleop", std::env::args_os()) {
        Ok(cli) => cli,
        Err(code) => return ExitCode::from(code),
    };
    // The programs `teleop` also is run exactly as their own binaries do (no heap tuning).
    let with_name =
        |name: &str, p: &PassThrough| std::iter::once(OsString::from(name)).chain(p.args.clone());
    let result = match &cli.command {
        Command::SlaveNode(p) => return slave_node::main_with_args(with_name("slave-node", p)),
        Command::MasterNode(p) => return master_node::main_with_args(with_name("master-node", p)),
        Command::Netem(p) => return netem::cli::main_with_args(with_name("netem", p)),
        Command::Generate(c) => own(|| cli::hysteresis::generate(c)),
        Command::Identify(a) => own(|| cli::hysteresis::identify_cmd(a)),
        Command::Hysteresis(c) => own(|| cli::hysteresis::hysteresis(c)),
        Command::Calibrate(a) => own(|| cli::calibrate::calibrate_cmd(a)),
        Command::Stability(a) => own(|| cli::stability::stability(a)),
        Command::Sim(a) => own(|| cli::sim::sim_cmd(a)),
        Command::Analyze(a) => own(|| cli::analyze::analyze_cmd(a)),
        Command::Demo(a) => own(|| cli::demo::demo_cmd(a)),
        Command::Plant(c) => own(|| cli::plant::plant_cmd(c)),
        Command::Certs(a) => own(|| cli::certs::certs_cmd(a)),
        Command::Estop(a) => own(|| cli::estop::estop_cmd(a)),
        Command::View(a) => own(|| cli::view::view_cmd(a)),
        Command::Router(a) => own(|| cli::router::router_cmd(a)),
    };
    ExitCode::from(teleop_common::exit::report("teleop", result))
}

/// One of `teleop`'s own commands, with the heap tuned for them first.
fn own(command: impl FnOnce() -> teleop_common::exit::CliResult) -> teleop_common::exit::CliResult {
    tune_heap();
    command()
}

/// The batch commands allocate and drop buffers of megabytes (a record's text, its columns, the
/// design's Grams). glibc maps each such buffer fresh and unmaps it when dropped, so every one
/// of its pages is faulted in anew (several µs each in a VM). A 16 MiB top pad serves them from
/// the heap instead, where a dropped buffer's pages are reused by the next. The pad is address
/// space until touched, and the heap keeps at most the pad of freed pages at its top (a
/// long-running command may hold up to 16 MiB more). `teleop identify` on a 100 000-sample
/// record: 0.92× the time (BENCHMARKS.md, "The heap's top pad").
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn tune_heap() {
    // SAFETY: `mallopt` only sets a parameter of glibc's allocator (under its own lock), here
    // before any other thread exists; an unknown parameter would return 0 and change nothing.
    #[allow(unsafe_code)]
    unsafe {
        libc::mallopt(libc::M_TOP_PAD, 16 << 20);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn tune_heap() {}
