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

use clap::Parser;
use serde::Serialize;
use teleop_common::config::Config;
use teleop_common::controller::{Compensator, FeedforwardModel};
use teleop_common::driver::{SimSlave, SlaveDriver, SlaveSensors};
use teleop_common::engage::SlaveMode;
use teleop_common::hysteresis::ModifiedPi;
use teleop_common::protocol::{MasterToSlave, SlaveToMaster};
use teleop_common::recording::SlaveRecord;
use teleop_common::sim;
use teleop_common::stability::TwoPort;
use teleop_common::teleop::SlaveSide;
use teleop_link::hardware::{Reading, ReadingGuard};
use teleop_link::monitor::{Monitor, RttCell};
use teleop_link::node::{
    announce, node_main, open_recorder, DriverReport, HardwareArgs, LoopReport, NodeArgs,
    NodeError, ScenarioArg,
};
use teleop_link::peer::PeerStream;
use teleop_link::rig::UdpSlaveDriver;
use teleop_link::rt::{monotonic_ns, setup_thread, LoopTimer, Overrun};
use teleop_link::shutdown::Shutdown;
use teleop_link::zenoh_link::{Link, LinkSpec, Role};

/// Slave node of the piezo micro-teleoperation system.
#[derive(Debug, Parser)]
#[command(name = "slave-node", version, about)]
pub struct SlaveArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    #[command(flatten)]
    pub hardware: HardwareArgs,
    /// Hysteresis model for the feedforward (default: identified at start-up from the
    /// simulated stage's sawtooth record).
    #[arg(long)]
    pub model: Option<PathBuf>,
}

/// What a run did, printed as `SLAVE SUMMARY {json}` at exit.
#[derive(Debug, Clone, Serialize)]
pub struct SlaveSummary {
    #[serde(flatten)]
    pub report: LoopReport,
    pub engaged_s: f64,
    pub safe_entries: u64,
}

pub fn main() -> ExitCode {
    node_main("slave", run_cli)
}

fn run_cli(args: &SlaveArgs) -> Result<(), NodeError> {
    let mut cfg = args.node.config()?;
    args.hardware.apply(&mut cfg.slave.driver);
    cfg.validate().map_err(NodeError::bad_input)?;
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
    let dt = 1.0 / cfg.slave.control.rate_hz;
    let st = &cfg.slave.stage;
    let (driver, first, v0): (Box<dyn SlaveDriver>, SlaveSensors, f64) = match cfg.slave.driver.kind
    {
        teleop_common::config::DriverKind::Sim => {
            let mut d = SimSlave::new(
                &cfg,
                args.hardware.scenario == ScenarioArg::Contact,
                args.node.seed.wrapping_mul(7919).wrapping_add(2),
            );
            let first = d
                .read(dt)
                .map_err(|e| NodeError::failure(format!("driver: {e}")))?;
            (Box::new(d), first, st.voltage_min_v)
        }
        teleop_common::config::DriverKind::Udp => {
            let mut d =
                UdpSlaveDriver::open(&cfg.slave.driver, (st.voltage_min_v, st.voltage_max_v), dt)
                    .map_err(|e| NodeError::bad_input(format!("udp driver: {e}")))?;
            tracing::info!("waiting for the rig at {}", cfg.slave.driver.peer);
            let (first, v0) = d
                .probe(1000)
                .map_err(|e| NodeError::failure(format!("udp driver: {e}")))?;
            tracing::info!(
                "rig answers: stage at {:.3} um, amplifier at {:.2} V",
                first.x_um,
                v0
            );
            (Box::new(d), first, v0)
        }
    };
    let spec = LinkSpec {
        role: Role::Slave,
        params: cfg.link.clone(),
        listen: NodeArgs::endpoints(&args.node.listen, &cfg.link.slave_listen),
        connect: NodeArgs::endpoints(&args.node.connect, &cfg.link.slave_connect),
    };
    let hw = Hardware { driver, first, v0 };
    let summary = run(
        &cfg,
        &spec,
        FeedforwardModel::Pi(model),
        hw,
        args.node.record.as_deref(),
        args.node.duration,
        &shutdown,
    )?;
    announce("slave", "SUMMARY", &summary);
    Ok(())
}

/// Lockstep plants catch up after a late tick; hardware on its own clock skips (see `Overrun`).
fn overrun_for(driver: &str) -> Overrun {
    if driver == "sim" {
        Overrun::CatchUp
    } else {
        Overrun::Skip
    }
}

/// The stage's hardware, opened, with its first reading and the voltage it rests at.
pub struct Hardware {
    pub driver: Box<dyn SlaveDriver>,
    pub first: SlaveSensors,
    pub v0: f64,
}

/// Runs the slave until `shutdown` (or `duration_s` of wall time).
pub fn run(
    cfg: &Config,
    spec: &LinkSpec,
    ff: FeedforwardModel,
    hw: Hardware,
    record: Option<&std::path::Path>,
    duration_s: Option<f64>,
    shutdown: &Shutdown,
) -> Result<SlaveSummary, NodeError> {
    let mut link: Link<SlaveToMaster, MasterToSlave> =
        Link::open(spec).map_err(|e| NodeError::failure(format!("zenoh link: {e}")))?;
    announce(
        "slave",
        "READY",
        &serde_json::json!({"listen": spec.listen, "connect": spec.connect, "pair": cfg.link.pair, "driver": hw.driver.name()}),
    );
    let (mut sink, recorder) = open_recorder::<SlaveRecord>(record)?;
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
    let Hardware {
        mut driver,
        first,
        v0,
    } = hw;
    let overrun = overrun_for(driver.name());
    let compensator = Compensator::new(ff, st.voltage_min_v, st.voltage_max_v, v0);
    let mut side = SlaveSide::new(cfg, compensator, first.x_um, div as f64 * dt);
    let mut guard = ReadingGuard::new(cfg.slave.driver.max_missed_periods);
    let timeout_ns = (cfg.engage.stale_timeout_s * 1e9) as u64;
    let end_ns = duration_s.map(|d| monotonic_ns() + (d * 1e9) as u64);

    // The loop runs on its own thread with the timer slack lowered (and SCHED_FIFO if asked).
    let link_params = cfg.link.clone();
    let shutdown2 = shutdown.clone();
    let handle = std::thread::Builder::new()
        .name("slave-control".into())
        .spawn(move || {
            let thread = setup_thread(link_params.timer_slack_ns, link_params.rt_priority);
            let mut timer = LoopTimer::with_overrun(dt, link_params.spin_us, overrun);
            let mut peer = PeerStream::new(rtt);
            let mut master_sees_us = false;
            let (mut safe_entries, mut engaged_ticks) = (0u64, 0u64);
            let mut sensors: SlaveSensors = first;
            let t0 = monotonic_ns();
            let mut failure: Option<String> = None;
            while !(shutdown2.requested() || end_ns.is_some_and(|e| monotonic_ns() >= e)) {
                let tick = timer.wait();
                // After a skip (hardware on its own clock) this tick covers several periods.
                let step_dt = dt * tick.periods as f64;
                let now = monotonic_ns();
                if let Some(m) = peer.poll(&mut link) {
                    side.on_master(&m);
                    master_sees_us = m.slave_stream_live();
                }
                let live = peer.fresh(now, timeout_ns) && master_sees_us;
                let reading = match guard.judge(driver.read(step_dt), tick.periods, &mut sensors) {
                    Ok(r) => r,
                    Err(e) => {
                        failure = Some(e);
                        break;
                    }
                };
                // What to apply this period, and the row to record.
                let (voltage, mode, x_ref_um, s_m_s, p_est_n) = match reading {
                    Reading::Lost { now: first_period } => {
                        if first_period {
                            safe_entries += 1;
                            tracing::warn!(
                                "the rig has not answered for {} periods ({:.1} ms): safe state, voltage held",
                                guard.missed(),
                                guard.missed() as f64 * dt * 1e3
                            );
                        }
                        // No reading to control with: hold the voltage, keep asking the rig.
                        (side.hold_for_hardware_loss(sensors.x_um), SlaveMode::Safe, sensors.x_um, 0.0, 0.0)
                    }
                    other => {
                        if let Reading::Fresh { after_gap: true, recovered } = other {
                            // Differentiating across a gap would invent a velocity spike (and
                            // P_est would chase it): restart the estimators at the new reading.
                            side.resume_after_hardware_loss(&sensors);
                            if recovered {
                                tracing::info!("the rig answers again; re-aligning");
                            }
                        }
                        let t = side.step(step_dt, &sensors, live);
                        if t.changed && t.mode == SlaveMode::Safe {
                            safe_entries += 1;
                        }
                        if t.mode == SlaveMode::Engaged {
                            engaged_ticks += 1;
                        }
                        (t.out.voltage_v, t.mode, t.reference.x_m * 1e6, t.out.s_m_s, t.out.p_est_n)
                    }
                };
                let applied = match driver.write(voltage) {
                    Ok(v) => v,
                    Err(e) => {
                        failure = Some(e.to_string());
                        break;
                    }
                };
                side.applied(applied);
                if tick.index.is_multiple_of(div) {
                    let mut msg = SlaveToMaster::new(peer.stamp(now));
                    side.fill(&sensors, &mut msg);
                    link.send(msg);
                    sink.push(SlaveRecord {
                        t_s: (now - t0) as f64 * 1e-9,
                        mode: mode.code(),
                        x_ref_um,
                        x_s_um: sensors.x_um,
                        f_e_n: sensors.f_e_n,
                        voltage_v: applied,
                        voltage_tv_v: side.voltage_tv_v(),
                        s_m_s,
                        p_est_n,
                        rtt_s: peer.rtt_s(),
                        misses: timer.lateness.misses,
                    });
                }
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
            let summary = SlaveSummary {
                report,
                engaged_s: engaged_ticks as f64 * dt,
                safe_entries,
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
        summary.report.recording = Some(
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
