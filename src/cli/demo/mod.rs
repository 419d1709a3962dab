//! `teleop demo`: the whole system on one host as separate OS processes — slave-node, netem
//! and master-node over real loopback sockets (and, with `--driver udp`, the two plants as
//! their own processes) — with progress while it runs, a clean stop, and the same metrics as
//! `teleop sim` computed from the nodes' recordings, next to the simulator's figures for the
//! same scenario and delays, plus the measured round trip.
//!
//! The run is a sequence of named steps, one module each: [`plan`] (check the flags, write the
//! run folder's config, in a [`folder`] of its own), [`launch`] (start the processes, and stop
//! them), [`progress`] (wait for engagement, then for the task), [`report`] (the recordings'
//! metrics, the simulator's, the figure). Every process is this executable itself (`teleop
//! slave-node …`, `teleop netem …`), so the demo needs nothing else built; processes are
//! started and stopped by `teleop_link::launch`, the launcher the integration tests use too.

mod folder;
mod launch;
mod plan;
mod progress;
mod report;

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use serde_json::{json, Value};
use teleop_common::exit::CliResult;

use super::io::print_json;
use super::sim::RunArgs;
use plan::Plan;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Transport {
    /// QUIC: TLS 1.3 with the pair's certificates (the secure default; netem relays its UDP).
    Quic,
    /// Plain TCP (with --insecure).
    Tcp,
    /// Plain UDP (with --insecure).
    Udp,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DemoDriver {
    /// Each node drives its built-in simulated plant in lockstep.
    Sim,
    /// Each node drives an external plant process over UDP (`teleop plant serve`): five
    /// processes in all.
    Udp,
}

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// The nodes' hardware driver.
    #[arg(long, value_enum, default_value_t = DemoDriver::Sim)]
    pub driver: DemoDriver,
    #[command(flatten)]
    pub run: RunArgs,
    /// Zenoh link between the nodes, through netem (default: quic, or tcp with --insecure).
    #[arg(long, value_enum)]
    pub transport: Option<Transport>,
    /// A plain link: no certificates, no access control (the default is secure: the demo makes
    /// the pair's certificates in the run folder and runs QUIC with mutual authentication).
    #[arg(long)]
    pub insecure: bool,
    /// Random packet loss injected by netem in both directions (UDP only), e.g. 0.05.
    #[arg(long)]
    pub loss: Option<f64>,
    /// Further netem settings KEY=VALUE (see `netem --help`), repeatable.
    #[arg(long = "netem-set")]
    pub netem_set: Vec<String>,
    /// Step netem's delays mid-run: AT,T1,T2 in seconds, AT on the master's clock (alignment
    /// included, as `teleop sim --delay-step`), e.g. 20,1.6,1.4 steps a 0.2 s round trip to 3 s.
    #[arg(long, value_name = "AT,T1,T2", value_parser = super::sim::parse_delay_step)]
    pub delay_step: Option<(f64, f64, f64)>,
    /// Also serve the run live to Foxglove: `teleop view` joins the pair as an observer (the
    /// master then listens too) on --view-ws; in Foxglove, open a Foxglove WebSocket
    /// connection there and import config/foxglove-layout.json.
    #[arg(long)]
    pub view: bool,
    /// Where `--view` serves Foxglove, HOST:PORT (port 0: a free one, printed), as `teleop view
    /// --ws`.
    #[arg(
        long,
        value_name = "HOST:PORT",
        default_value = "127.0.0.1:8765",
        alias = "view-ws"
    )]
    pub ws: String,
    /// Run folder for the recordings, logs and plots (default: runs/demo-<unix time>, new for
    /// each run). A folder that holds files already is refused, unless --force
    #[arg(long, value_name = "DIR", alias = "out")]
    pub output: Option<PathBuf>,
    /// With --output: replace a previous run's files there (its recordings, logs, figure,
    /// configuration and certificates) rather than refuse the folder
    #[arg(long, requires = "output")]
    pub force: bool,
    /// Print the result as one JSON object on stdout (progress, if any, goes to stderr).
    #[arg(long)]
    pub json: bool,
}

pub fn demo_cmd(a: &DemoArgs) -> CliResult {
    let j = run_demo(a)?;
    if a.json {
        print_json(&j);
    }
    Ok(())
}

/// Runs the demo; returns the JSON report (metrics of the recordings, the simulator's, the
/// measured round trip, the nodes' and netem's summaries).
pub fn run_demo(a: &DemoArgs) -> CliResult<Value> {
    let plan = Plan::new(a)?;
    let mut system = launch::launch(&plan)?;
    progress::wait_engaged(&plan, &mut system)?;
    let status = progress::run(&plan, &mut system)?;
    let summaries = launch::stop(&plan, system, status)?;
    let mcap = report::join_mcap(&plan)?;
    let measured = report::evaluate(&plan)?;
    let simulated = report::compare(&plan)?;
    let mut j = report::report(&plan, &summaries, &measured, &simulated);
    j["mcap"] = json!({"path": mcap.0.display().to_string(), "messages": mcap.1});
    if !a.json {
        outln!(
            "MCAP recording of both nodes: {} ({} messages; open it in Foxglove or PlotJuggler)",
            mcap.0.display(),
            mcap.1
        );
    }
    Ok(j)
}
