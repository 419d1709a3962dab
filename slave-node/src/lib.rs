//! Slave node: the piezo stage's driver and the sliding-mode impedance controller from
//! `teleop-common` on a fixed-rate real-time loop (10 kHz by default), exchanging state with
//! the master over Zenoh at the link's rate, with the engage state machine and the watchdog.
//!
//! Each tick: take the newest master message (stale or out-of-order ones are dropped), judge
//! stream freshness on the steady clock, read the hardware, run `SlaveSide`, write the voltage,
//! and every `rate / exchange_rate` ticks publish the slave's state and record a row.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, ValueEnum};
use serde::Serialize;
use teleop_common::config::Config;
use teleop_common::controller::{Compensator, FeedforwardModel};
use teleop_common::driver::{DriverError, SimSlave, SlaveDriver, SlaveSensors};
use teleop_common::engage::SlaveMode;
use teleop_common::hysteresis::ModifiedPi;
use teleop_common::protocol::{MasterToSlave, Sequencer, SlaveToMaster};
use teleop_common::recording::SlaveRecord;
use teleop_common::sim;
use teleop_common::stability::TwoPort;
use teleop_common::teleop::SlaveSide;
use teleop_link::inbox::RxCounts;
use teleop_link::monitor::{Monitor, RttCell};
use teleop_link::node::{announce, exit_with, parse_args, NodeArgs, NodeError};
use teleop_link::recorder::{self, RecordSink, RecordingSummary};
use teleop_link::rt::{monotonic_ns, setup_thread, LatenessSummary, LoopTimer, ThreadSetup};
use teleop_link::shutdown::Shutdown;
use teleop_link::stamp::Stamper;
use teleop_link::zenoh_link::{Link, LinkSpec, Role, TxCounts};

/// Slave node of the piezo micro-teleoperation system.
#[derive(Debug, Parser)]
#[command(name = "slave-node", version, about)]
pub struct SlaveArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Hardware driver.
    #[arg(long, value_enum, default_value_t = DriverKind::Sim)]
    pub driver: DriverKind,
    /// The simulated environment (sim driver): the cantilever of the contact task, or none.
    #[arg(long, value_enum, default_value_t = ScenarioArg::Contact)]
    pub scenario: ScenarioArg,
    /// Hysteresis model for the feedforward (default: identified at start-up from the
    /// simulated stage's sawtooth record).
    #[arg(long)]
    pub model: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DriverKind {
    /// The built-in simulated stage and environment, in lockstep with the loop.
    Sim,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ScenarioArg {
    FreeMotion,
    Contact,
}

/// What a run did, printed as `SLAVE SUMMARY {json}` at exit.
#[derive(Debug, Clone, Serialize)]
pub struct SlaveSummary {
    pub driver: &'static str,
    pub rate_hz: f64,
    pub thread: ThreadSetup,
    pub loop_timing: LatenessSummary,
    pub rx: RxCounts,
    pub tx: TxCounts,
    /// Accepted master messages, and those dropped as stale or out of order.
    pub accepted: u64,
    pub out_of_order: u64,
    pub engaged_s: f64,
    pub safe_entries: u64,
    pub last_rtt_s: Option<f64>,
    pub recording: Option<RecordingSummary>,
}

pub fn main() -> ExitCode {
    let args: SlaveArgs = match parse_args("slave") {
        Ok(a) => a,
        Err(code) => return code,
    };
    teleop_link::logging::init();
    exit_with("slave", run_cli(&args))
}

fn run_cli(args: &SlaveArgs) -> Result<(), NodeError> {
    let cfg = args.node.config()?;
    let model = match &args.model {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| NodeError::bad_input(format!("{}: {e}", p.display())))?;
            ModifiedPi::from_json(&text)
                .map_err(|e| NodeError::bad_input(format!("{}: {e}", p.display())))?
        }
        None => {
            tracing::info!(
                "identifying the hysteresis model from the simulated stage's sawtooth record"
            );
            sim::startup_model(&cfg)
                .map_err(|e| NodeError::failure(format!("start-up identification: {e}")))?
                .0
        }
    };
    let shutdown =
        Shutdown::install().map_err(|e| NodeError::failure(format!("signal handlers: {e}")))?;
    let driver: Box<dyn SlaveDriver> = match args.driver {
        DriverKind::Sim => Box::new(SimSlave::new(
            &cfg,
            args.scenario == ScenarioArg::Contact,
            args.node.seed.wrapping_mul(7919).wrapping_add(2),
        )),
    };
    let spec = LinkSpec {
        role: Role::Slave,
        params: cfg.link.clone(),
        listen: NodeArgs::endpoints(&args.node.listen, &cfg.link.slave_listen),
        connect: NodeArgs::endpoints(&args.node.connect, &cfg.link.slave_connect),
    };
    let summary = run(
        &cfg,
        &spec,
        FeedforwardModel::Pi(model),
        driver,
        args.node.record.as_deref(),
        args.node.duration,
        &shutdown,
    )?;
    announce("slave", "SUMMARY", &summary);
    Ok(())
}

/// Runs the slave until `shutdown` (or `duration_s` of wall time).
pub fn run(
    cfg: &Config,
    spec: &LinkSpec,
    ff: FeedforwardModel,
    mut driver: Box<dyn SlaveDriver>,
    record: Option<&std::path::Path>,
    duration_s: Option<f64>,
    shutdown: &Shutdown,
) -> Result<SlaveSummary, NodeError> {
    let mut link: Link<SlaveToMaster, MasterToSlave> =
        Link::open(spec).map_err(|e| NodeError::failure(format!("zenoh link: {e}")))?;
    announce(
        "slave",
        "READY",
        &serde_json::json!({"listen": spec.listen, "connect": spec.connect, "pair": cfg.link.pair, "driver": driver.name()}),
    );
    let (mut sink, recorder) = match record {
        Some(p) => {
            let (s, r) = recorder::start::<SlaveRecord>(p, 1 << 16)
                .map_err(|e| NodeError::bad_input(format!("{}: {e}", p.display())))?;
            (s, Some(r))
        }
        None => (RecordSink::none(), None),
    };
    let rtt = RttCell::default();
    let band = (cfg.analysis.omega_min_rad_s, cfg.omega_max_rad_s());
    let monitor = Monitor::start(
        "slave",
        TwoPort::from_config(cfg),
        band,
        rtt.clone(),
        Duration::from_secs(2),
    );

    let rate = cfg.slave.control.rate_hz;
    let dt = 1.0 / rate;
    let div = (rate / cfg.link.exchange_rate_hz).round().max(1.0) as u64;
    let st = &cfg.slave.stage;
    let compensator = Compensator::new(ff, st.voltage_min_v, st.voltage_max_v, st.voltage_min_v);
    let first = driver
        .read(dt)
        .map_err(|e| NodeError::failure(format!("driver: {e}")))?;
    let mut side = SlaveSide::new(cfg, compensator, first.x_um, div as f64 * dt);
    let timeout_ns = (cfg.engage.stale_timeout_s * 1e9) as u64;
    let end_ns = duration_s.map(|d| monotonic_ns() + (d * 1e9) as u64);

    // The loop runs on its own thread with the timer slack lowered (and SCHED_FIFO if asked).
    let link_params = cfg.link.clone();
    let shutdown2 = shutdown.clone();
    let result = std::thread::scope(|scope| {
        let h = std::thread::Builder::new()
            .name("slave-control".into())
            .spawn_scoped(scope, move || {
                let thread = setup_thread(link_params.timer_slack_ns, link_params.rt_priority);
                let mut timer = LoopTimer::new(dt, link_params.spin_us);
                let mut seq = Sequencer::default();
                let mut stamper = Stamper::default();
                let (mut accepted, mut out_of_order, mut safe_entries) = (0u64, 0u64, 0u64);
                let mut last_rx_ns: Option<u64> = None;
                let mut master_sees_us = false;
                let mut engaged_ticks = 0u64;
                let mut sensors: SlaveSensors = first;
                let t0 = monotonic_ns();
                let mut failure: Option<String> = None;
                loop {
                    if shutdown2.requested() || end_ns.is_some_and(|e| monotonic_ns() >= e) {
                        break;
                    }
                    let tick = timer.wait();
                    let now = monotonic_ns();
                    if let Some(r) = link.receive() {
                        if seq.accept(r.msg.stamp.seq) {
                            accepted += 1;
                            side.on_master(&r.msg);
                            stamper.received(&r.msg.stamp, r.rx_ns);
                            last_rx_ns = Some(r.rx_ns);
                            master_sees_us = r.msg.slave_stream_live();
                            if let Some(ns) = stamper.rtt_ns() {
                                rtt.set(ns);
                            }
                        } else {
                            out_of_order += 1;
                        }
                    }
                    let master_fresh =
                        last_rx_ns.is_some_and(|t| now.saturating_sub(t) < timeout_ns);
                    let live = master_fresh && master_sees_us;
                    match driver.read(dt) {
                        Ok(s) => sensors = s,
                        Err(DriverError::Missed(_)) => {}
                        Err(DriverError::Failed(e)) => {
                            failure = Some(e);
                            break;
                        }
                    }
                    let t = side.step(dt, &sensors, live);
                    if t.changed && t.mode == SlaveMode::Safe {
                        safe_entries += 1;
                    }
                    if t.mode == SlaveMode::Engaged {
                        engaged_ticks += 1;
                    }
                    let applied = match driver.write(t.out.voltage_v) {
                        Ok(v) => v,
                        Err(e) => {
                            failure = Some(e.to_string());
                            break;
                        }
                    };
                    side.applied(applied);
                    if tick.index.is_multiple_of(div) {
                        let mut msg = SlaveToMaster::new(stamper.next(now));
                        side.fill(&sensors, &mut msg);
                        link.send(msg);
                        sink.push(SlaveRecord {
                            t_s: (now - t0) as f64 * 1e-9,
                            mode: t.mode.code(),
                            x_ref_um: t.reference.x_m * 1e6,
                            x_s_um: sensors.x_um,
                            f_e_n: sensors.f_e_n,
                            voltage_v: applied,
                            voltage_tv_v: side.voltage_tv_v(),
                            s_m_s: t.out.s_m_s,
                            p_est_n: t.out.p_est_n,
                            rtt_s: stamper.rtt_ns().map_or(f64::NAN, |n| n as f64 * 1e-9),
                            misses: timer.lateness.misses,
                        });
                    }
                }
                let (rx, tx) = link.close();
                let summary = SlaveSummary {
                    driver: driver.name(),
                    rate_hz: rate,
                    thread,
                    loop_timing: timer.lateness.summary(),
                    rx,
                    tx,
                    accepted,
                    out_of_order,
                    engaged_s: engaged_ticks as f64 * dt,
                    safe_entries,
                    last_rtt_s: stamper.rtt_ns().map(|n| n as f64 * 1e-9),
                    recording: None,
                };
                (summary, failure, sink)
            })
            .map_err(|e| NodeError::failure(format!("control thread: {e}")))?;
        h.join()
            .map_err(|_| NodeError::failure("the control thread panicked"))
    });
    monitor.stop();
    let (mut summary, failure, sink) = result?;
    drop(sink);
    if let Some(r) = recorder {
        summary.recording = Some(
            r.finish()
                .map_err(|e| NodeError::failure(format!("recording: {e}")))?,
        );
    }
    if let Some(f) = failure {
        announce("slave", "SUMMARY", &summary);
        return Err(NodeError::failure(format!("hardware: {f}")));
    }
    Ok(summary)
}
