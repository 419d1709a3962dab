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

use clap::Parser;
use serde::Serialize;
use teleop_common::config::Config;
use teleop_common::driver::{MasterDriver, MasterSensors, SimMaster};
use teleop_common::plant::Scenario;
use teleop_common::protocol::{MasterToSlave, SlaveToMaster};
use teleop_common::recording::MasterRecord;
use teleop_common::stability::TwoPort;
use teleop_common::teleop::MasterSide;
use teleop_link::hardware::{Reading, ReadingGuard};
use teleop_link::monitor::{Monitor, RttCell};
use teleop_link::node::{
    announce, node_main, open_recorder, DriverReport, HardwareArgs, LoopReport, NodeArgs, NodeError,
};
use teleop_link::peer::PeerStream;
use teleop_link::rig::UdpMasterDriver;
use teleop_link::rt::{monotonic_ns, setup_thread, LoopTimer, Overrun};
use teleop_link::shutdown::Shutdown;
use teleop_link::zenoh_link::{Link, LinkSpec, Role};

/// Master node of the piezo micro-teleoperation system.
#[derive(Debug, Parser)]
#[command(name = "master-node", version, about)]
pub struct MasterArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    #[command(flatten)]
    pub hardware: HardwareArgs,
}

/// What a run did, printed as `MASTER SUMMARY {json}` at exit.
#[derive(Debug, Clone, Serialize)]
pub struct MasterSummary {
    #[serde(flatten)]
    pub report: LoopReport,
    /// Time from start until the slave reported engaged (s).
    pub engaged_after_s: Option<f64>,
    pub task_s: f64,
}

pub fn main() -> ExitCode {
    node_main("master", run_cli)
}

fn run_cli(args: &MasterArgs) -> Result<(), NodeError> {
    let mut cfg = args.node.config()?;
    args.hardware.apply(&mut cfg.master.driver);
    cfg.validate().map_err(NodeError::bad_input)?;
    let shutdown =
        Shutdown::install().map_err(|e| NodeError::failure(format!("signal handlers: {e}")))?;
    let scenario = Scenario::from(args.hardware.scenario);
    let dt = 1.0 / cfg.master.control.rate_hz;
    let (driver, first): (Box<dyn MasterDriver>, MasterSensors) = match cfg.master.driver.kind {
        teleop_common::config::DriverKind::Sim => {
            let mut d = SimMaster::new(
                &cfg,
                scenario,
                args.node.seed.wrapping_mul(7919).wrapping_add(1),
            );
            let first = d
                .read(dt)
                .map_err(|e| NodeError::failure(format!("driver: {e}")))?;
            (Box::new(d), first)
        }
        teleop_common::config::DriverKind::Udp => {
            let mut d = UdpMasterDriver::open(
                &cfg.master.driver,
                dt,
                cfg.teleop.kp_um_per_rad,
                cfg.teleop.slave_offset_um,
            )
            .map_err(|e| NodeError::bad_input(format!("udp driver: {e}")))?;
            tracing::info!("waiting for the rig at {}", cfg.master.driver.peer);
            let first = d
                .probe(1000)
                .map_err(|e| NodeError::failure(format!("udp driver: {e}")))?;
            (Box::new(d), first)
        }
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
        first,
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
    first: MasterSensors,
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
    let (mut sink, recorder) = open_recorder::<MasterRecord>(record)?;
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
    let mut guard = ReadingGuard::new(cfg.master.driver.max_missed_periods);
    let link_params = cfg.link.clone();
    let shutdown2 = shutdown.clone();
    let start_ns = monotonic_ns();
    let handle = std::thread::Builder::new()
        .name("master-control".into())
        .spawn(move || {
            let thread = setup_thread(link_params.timer_slack_ns, link_params.rt_priority);
            // Lockstep plants catch up after a late tick; hardware on its own clock skips.
            let overrun = if driver.name() == "sim" { Overrun::CatchUp } else { Overrun::Skip };
            let mut timer = LoopTimer::with_overrun(dt, link_params.spin_us, overrun);
            let mut peer = PeerStream::new(rtt);
            let mut engaged_after_s = None;
            // Start from the first real reading, with the velocity estimate at rest there.
            let mut sensors = first;
            side.resume_after_hardware_loss(&first);
            let mut failure: Option<String> = None;
            let mut task_s = 0.0;
            while !shutdown2.requested() {
                let op = driver.operator();
                task_s = op.map_or((monotonic_ns() - start_ns) as f64 * 1e-9, |o| o.task_s);
                let started = op.is_none_or(|o| o.started);
                if duration_s.is_some_and(|d| started && task_s >= d) {
                    break;
                }
                let tick = timer.wait();
                let step_dt = dt * tick.periods as f64;
                let now = monotonic_ns();
                if let Some(m) = peer.poll(&mut link) {
                    side.on_slave(&m);
                }
                let slave_live = peer.fresh(now, timeout_ns);
                match guard.judge(driver.read(step_dt), tick.periods, &mut sensors) {
                    Ok(Reading::Lost { now: first_period }) => {
                        if first_period {
                            tracing::warn!(
                                "the device has not answered for {} periods: safe state (no torque, nothing published)",
                                guard.missed()
                            );
                        }
                        // No reading: no torque, and no state for the slave (its watchdog sees
                        // a stale stream and goes safe); keep asking the device.
                        if let Err(e) = driver.write(0.0) {
                            failure = Some(e.to_string());
                            break;
                        }
                        continue;
                    }
                    Ok(Reading::Fresh { after_gap: true, recovered }) => {
                        // Restart the velocity estimate at the new reading.
                        side.resume_after_hardware_loss(&sensors);
                        if recovered {
                            tracing::info!("the device answers again");
                        }
                    }
                    Ok(_) => {}
                    Err(e) => {
                        failure = Some(e);
                        break;
                    }
                }
                let t = side.step(step_dt, &sensors, slave_live);
                if let Err(e) = driver.write(t.out.u_n_m) {
                    failure = Some(e.to_string());
                    break;
                }
                driver.set_engaged(t.engaged);
                if t.engaged && engaged_after_s.is_none() {
                    let after = (now - start_ns) as f64 * 1e-9;
                    engaged_after_s = Some(after);
                    tracing::info!("slave engaged after {after:.2} s; operator starts the task");
                }
                let mut msg = MasterToSlave::new(peer.stamp(now));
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
                    rtt_s: peer.rtt_s(),
                    misses: timer.lateness.misses,
                });
            }
            let driver_report = DriverReport {
                name: driver.name(),
                stats: driver.stats(),
            };
            let report = LoopReport::gather(
                driver_report,
                rate,
                thread,
                &timer,
                link.close(),
                &peer,
                &guard,
            );
            (MasterSummary { report, engaged_after_s, task_s }, failure, sink)
        })
        .map_err(|e| NodeError::failure(format!("control thread: {e}")))?;
    let joined = handle
        .join()
        .map_err(|_| NodeError::failure("the control thread panicked"));
    monitor.stop();
    let (mut summary, failure, sink) = joined?;
    drop(sink);
    if let Some(r) = recorder {
        summary.report.recording = Some(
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
