//! Master node: the haptic device's driver and the impedance controller from `teleop-common`
//! on a fixed-rate real-time loop (1 kHz by default), exchanging state with the slave over
//! Zenoh. With the `sim` driver the device is the simulated DC motor with the simulated
//! operator's hand on it, who starts the task once the teleoperator is engaged.
//!
//! Each tick: take the newest slave message (stale or out-of-order ones are dropped), judge the
//! slave stream's freshness on the steady clock (stale: force feedback fades out), read the
//! device, run `MasterSide`, write the torque, publish the master's state and record a row.

use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, ValueEnum};
use serde::Serialize;
use teleop_common::config::Config;
use teleop_common::driver::{DriverError, MasterDriver, MasterSensors, SimMaster};
use teleop_common::plant::Scenario;
use teleop_common::protocol::{MasterToSlave, Sequencer, SlaveToMaster};
use teleop_common::recording::MasterRecord;
use teleop_common::stability::TwoPort;
use teleop_common::teleop::MasterSide;
use teleop_link::inbox::RxCounts;
use teleop_link::monitor::{Monitor, RttCell};
use teleop_link::node::{announce, exit_with, parse_args, NodeArgs, NodeError};
use teleop_link::recorder::{self, RecordSink, RecordingSummary};
use teleop_link::rt::{monotonic_ns, setup_thread, LatenessSummary, LoopTimer, ThreadSetup};
use teleop_link::shutdown::Shutdown;
use teleop_link::stamp::Stamper;
use teleop_link::zenoh_link::{Link, LinkSpec, Role, TxCounts};

/// Master node of the piezo micro-teleoperation system.
#[derive(Debug, Parser)]
#[command(name = "master-node", version, about)]
pub struct MasterArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Hardware driver.
    #[arg(long, value_enum, default_value_t = DriverKind::Sim)]
    pub driver: DriverKind,
    /// The simulated operator's task (sim driver).
    #[arg(long, value_enum, default_value_t = ScenarioArg::Contact)]
    pub scenario: ScenarioArg,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DriverKind {
    /// The built-in simulated device and operator, in lockstep with the loop.
    Sim,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ScenarioArg {
    FreeMotion,
    Contact,
}

/// What a run did, printed as `MASTER SUMMARY {json}` at exit.
#[derive(Debug, Clone, Serialize)]
pub struct MasterSummary {
    pub driver: &'static str,
    pub rate_hz: f64,
    pub thread: ThreadSetup,
    pub loop_timing: LatenessSummary,
    pub rx: RxCounts,
    pub tx: TxCounts,
    pub accepted: u64,
    pub out_of_order: u64,
    /// Time from start until the slave reported engaged (s).
    pub engaged_after_s: Option<f64>,
    pub task_s: f64,
    pub last_rtt_s: Option<f64>,
    pub recording: Option<RecordingSummary>,
}

pub fn main() -> ExitCode {
    let args: MasterArgs = match parse_args("master") {
        Ok(a) => a,
        Err(code) => return code,
    };
    teleop_link::logging::init();
    exit_with("master", run_cli(&args))
}

fn run_cli(args: &MasterArgs) -> Result<(), NodeError> {
    let cfg = args.node.config()?;
    let shutdown =
        Shutdown::install().map_err(|e| NodeError::failure(format!("signal handlers: {e}")))?;
    let scenario = match args.scenario {
        ScenarioArg::FreeMotion => Scenario::FreeMotion,
        ScenarioArg::Contact => Scenario::Contact,
    };
    let driver: Box<dyn MasterDriver> = match args.driver {
        DriverKind::Sim => Box::new(SimMaster::new(
            &cfg,
            scenario,
            args.node.seed.wrapping_mul(7919).wrapping_add(1),
        )),
    };
    let spec = LinkSpec {
        role: Role::Master,
        params: cfg.link.clone(),
        listen: NodeArgs::endpoints(&args.node.listen, &cfg.link.master_listen),
        connect: NodeArgs::endpoints(&args.node.connect, &cfg.link.master_connect),
    };
    let summary = run(
        &cfg,
        &spec,
        driver,
        args.node.record.as_deref(),
        args.node.duration,
        &shutdown,
    )?;
    announce("master", "SUMMARY", &summary);
    Ok(())
}

/// Runs the master until `shutdown`, or until the operator's task has lasted `duration_s`
/// (simulated operator), or `duration_s` of wall time (a driver without an operator).
pub fn run(
    cfg: &Config,
    spec: &LinkSpec,
    mut driver: Box<dyn MasterDriver>,
    record: Option<&std::path::Path>,
    duration_s: Option<f64>,
    shutdown: &Shutdown,
) -> Result<MasterSummary, NodeError> {
    let mut link: Link<MasterToSlave, SlaveToMaster> =
        Link::open(spec).map_err(|e| NodeError::failure(format!("zenoh link: {e}")))?;
    announce(
        "master",
        "READY",
        &serde_json::json!({"listen": spec.listen, "connect": spec.connect, "pair": cfg.link.pair, "driver": driver.name()}),
    );
    let (mut sink, recorder) = match record {
        Some(p) => {
            let (s, r) = recorder::start::<MasterRecord>(p, 1 << 16)
                .map_err(|e| NodeError::bad_input(format!("{}: {e}", p.display())))?;
            (s, Some(r))
        }
        None => (RecordSink::none(), None),
    };
    let rtt = RttCell::default();
    let band = (cfg.analysis.omega_min_rad_s, cfg.omega_max_rad_s());
    let monitor = Monitor::start(
        "master",
        TwoPort::from_config(cfg),
        band,
        rtt.clone(),
        Duration::from_secs(2),
    );

    let rate = cfg.master.control.rate_hz;
    let dt = 1.0 / rate;
    let timeout_ns = (cfg.engage.stale_timeout_s * 1e9) as u64;
    let mut side = MasterSide::new(cfg);
    let link_params = cfg.link.clone();
    let shutdown2 = shutdown.clone();
    let start_ns = monotonic_ns();
    let handle = std::thread::Builder::new()
        .name("master-control".into())
        .spawn(move || {
            let thread = setup_thread(link_params.timer_slack_ns, link_params.rt_priority);
            let mut timer = LoopTimer::new(dt, link_params.spin_us);
            let mut seq = Sequencer::default();
            let mut stamper = Stamper::default();
            let (mut accepted, mut out_of_order) = (0u64, 0u64);
            let mut last_rx_ns: Option<u64> = None;
            let mut engaged_after_s = None;
            let mut sensors = MasterSensors::default();
            let mut failure: Option<String> = None;
            let mut task_s = 0.0;
            loop {
                if shutdown2.requested() {
                    break;
                }
                let op = driver.operator();
                task_s = op.map_or((monotonic_ns() - start_ns) as f64 * 1e-9, |o| o.task_s);
                let started = op.is_none_or(|o| o.started);
                if duration_s.is_some_and(|d| started && task_s >= d) {
                    break;
                }
                let _tick = timer.wait();
                let now = monotonic_ns();
                if let Some(r) = link.receive() {
                    if seq.accept(r.msg.stamp.seq) {
                        accepted += 1;
                        side.on_slave(&r.msg);
                        stamper.received(&r.msg.stamp, r.rx_ns);
                        last_rx_ns = Some(r.rx_ns);
                        if let Some(ns) = stamper.rtt_ns() {
                            rtt.set(ns);
                        }
                    } else {
                        out_of_order += 1;
                    }
                }
                let slave_live = last_rx_ns.is_some_and(|t| now.saturating_sub(t) < timeout_ns);
                match driver.read(dt) {
                    Ok(s) => sensors = s,
                    Err(DriverError::Missed(_)) => {}
                    Err(DriverError::Failed(e)) => {
                        failure = Some(e);
                        break;
                    }
                }
                let t = side.step(dt, &sensors, slave_live);
                if let Err(e) = driver.write(t.out.u_n_m) {
                    failure = Some(e.to_string());
                    break;
                }
                driver.set_engaged(t.engaged);
                if t.engaged && engaged_after_s.is_none() {
                    engaged_after_s = Some((now - start_ns) as f64 * 1e-9);
                    tracing::info!(
                        "slave engaged after {:.2} s; operator starts the task",
                        (now - start_ns) as f64 * 1e-9
                    );
                }
                let mut msg = MasterToSlave::new(stamper.next(now));
                side.fill(&sensors, slave_live, &mut msg);
                link.send(msg);
                let op = driver.operator().unwrap_or_default();
                sink.push(MasterRecord {
                    t_s: (now - start_ns) as f64 * 1e-9,
                    feedback: t.feedback,
                    f_h_n: sensors.f_h_n,
                    reflected_n: t.out.reflected_force_n,
                    f_e_d_n: t.f_e_d_n,
                    x_s_d_um: t.x_s_d_um,
                    slave_mode: t.slave_mode.code(),
                    theta_rad: sensors.theta_rad,
                    x_master_um: op.master_um,
                    x_intended_um: op.intended_um,
                    task_s: op.task_s,
                    u_n_m: t.out.u_n_m,
                    rtt_s: stamper.rtt_ns().map_or(f64::NAN, |n| n as f64 * 1e-9),
                    misses: timer.lateness.misses,
                });
            }
            let (rx, tx) = link.close();
            let summary = MasterSummary {
                driver: driver.name(),
                rate_hz: rate,
                thread,
                loop_timing: timer.lateness.summary(),
                rx,
                tx,
                accepted,
                out_of_order,
                engaged_after_s,
                task_s,
                last_rtt_s: stamper.rtt_ns().map(|n| n as f64 * 1e-9),
                recording: None,
            };
            (summary, failure, sink)
        })
        .map_err(|e| NodeError::failure(format!("control thread: {e}")))?;
    let joined = handle
        .join()
        .map_err(|_| NodeError::failure("the control thread panicked"));
    monitor.stop();
    let (mut summary, failure, sink) = joined?;
    drop(sink);
    if let Some(r) = recorder {
        summary.recording = Some(
            r.finish()
                .map_err(|e| NodeError::failure(format!("recording: {e}")))?,
        );
    }
    if let Some(f) = failure {
        announce("master", "SUMMARY", &summary);
        return Err(NodeError::failure(format!("hardware: {f}")));
    }
    Ok(summary)
}
