//! Slave node: the piezo stage's driver and the sliding-mode impedance controller from
//! `teleop-common` on a fixed-rate real-time loop (10 kHz by default), exchanging state with
//! the master over Zenoh at the link's rate, with the engage state machine and the watchdog,
//! in the frame every node shares (`teleop_link::harness`).
//!
//! Each tick: take the master's newest message, read the hardware, run `SlaveSide`, write the
//! voltage, and every `rate / exchange_rate` ticks publish the slave's state and record a row.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use serde::Serialize;
use teleop_common::calibration::CalibrationFile;
use teleop_common::config::Config;
use teleop_common::controller::{Compensator, FeedforwardModel};
use teleop_common::driver::{
    DriverKind, DriverTiming, Hardware, SimSlave, SlaveDriver, SlaveSensors,
};
use teleop_common::engage::{BacklogGuard, EstopArbiter, EstopVerdict, SlaveMode};
use teleop_common::exit::{CliError, CliResult};
use teleop_common::hysteresis::ModifiedPi;
use teleop_common::metrics::yardstick::{SlaveMeter, Yardstick, YardstickLimits};
use teleop_common::plant::Scenario;
use teleop_common::protocol::{MasterToSlave, SlaveToMaster, ESTOP_STOP};
use teleop_common::recording::SlaveRecord;
use teleop_common::side::SlaveSide;
use teleop_common::stage_identification::startup_model;
use teleop_link::harness::{self, Flow, Frame, LoopReport, NodeBody, Tick};
use teleop_link::mcap_record::Attachment;
use teleop_link::node::{node_main, run_info, HardwareArgs, NodeArgs};
use teleop_link::reading_guard::{GuardedDriver, HardwareReport, Reading};
use teleop_link::shutdown::Shutdown;
use teleop_link::udp_driver::UdpSlaveDriver;
use teleop_link::zenoh_link::{LinkSpec, Role};

/// Slave node of the piezo micro-teleoperation system.
#[derive(Debug, Parser)]
#[command(name = "slave-node", version, about)]
pub struct SlaveArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    #[command(flatten)]
    pub hardware: HardwareArgs,
    /// Hysteresis model for the feedforward (default with the sim driver, or with the udp
    /// driver and --allow-uncalibrated: identified at start-up from the simulated stage's
    /// sawtooth record).
    #[arg(long, conflicts_with = "calibration")]
    pub model: Option<PathBuf>,
    /// Calibration file from `teleop calibrate --role slave` (the rig's hysteresis model, the
    /// nominal plant m̂, b̂, k̂ and the gains derived from them); the model and [slave.nominal]
    /// and the perturbation filter of the configuration give way to it.
    #[arg(long, value_name = "CAL.json")]
    pub calibration: Option<PathBuf>,
}

/// What a run did, printed as `SLAVE SUMMARY {json}` at exit.
#[derive(Debug, Clone, Serialize)]
pub struct SlaveSummary {
    #[serde(flatten)]
    pub report: LoopReport,
    pub engaged_s: f64,
    pub safe_entries: u64,
    /// Times the engaged slave held because the master's stream caught up on a backlog
    /// faster than `engage.max_backlog_s` allows (then aligned again).
    pub backlog_episodes: u64,
    /// E-stops latched, and the longest time from a stop command's arrival to the control
    /// period that latched it (s).
    pub estops: u64,
    pub estop_reaction_max_s: Option<f64>,
    /// How late against the loop's schedule the period behind `estop_reaction_max_s` started
    /// (s): the host's share of that reaction, the rest is the wait for the next period.
    pub estop_reaction_late_s: Option<f64>,
    /// E-stop releases not acted on: their sender was first heard before the newest stop.
    pub stale_releases: u64,
    /// Control periods whose master reference was past `engage.max_reference_speed_um_s` or
    /// `max_reference_accel_um_s2` (not followed: safe, as a target out of range).
    pub implausible_reference_periods: u64,
    /// Times the stage's own loop oscillated (`engage.oscillation_*`) and the slave latched
    /// its voltage down as for an E-stop.
    pub oscillation_trips: u64,
    /// Time the `tdpa` slave port let energy leave unpaid (its reference at the drift limit):
    /// passivity not enforced there (s), and that energy (J).
    pub passivity_unenforced_s: f64,
    pub passivity_unpaid_j: f64,
    /// Master parameter sets (a session with its digest) whose shared parameters
    /// (`pair::SHARED_PARAM_NAMES`) differed from this node's: not engaged with, logged.
    pub pair_mismatches: u64,
    /// The run judged from the node's own rows by physical signals only (the slave's part of
    /// `metrics::yardstick`; `teleop analyze` with the master's recording adds the master's).
    pub yardstick: Yardstick,
    /// How the node stopped: its voltage ramped down to the amplifier's low end first, or not.
    pub stop: StopReport,
}

/// The slave's stop: on a signal (or at the end of `--duration`) the voltage ramps down at the
/// safe slew limit as for an E-stop, then the node exits; a second SIGINT cuts that short.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct StopReport {
    /// The voltage reached the amplifier's low end before the loop stopped.
    pub ramped_down: bool,
    /// A second SIGINT cut the ramp short (the voltage was held where it was).
    pub cut_short: bool,
    /// From the stop request to the loop's end (s; 0 if the loop stopped on its own).
    pub ramp_s: f64,
    /// The voltage the node left applied (V).
    pub final_voltage_v: f64,
}

/// Extra time a stop's ramp may take beyond the voltage range over the slew limit, for the
/// periods a loaded host skips: past it the node stops with the voltage where it is.
const STOP_RAMP_MARGIN_S: f64 = 1.0;

pub fn main() -> ExitCode {
    main_with_args(std::env::args_os())
}

/// Like [`main`] on the command line `args` (the first is the program's name): `teleop
/// slave-node …` runs the node this way.
pub fn main_with_args<I, A>(args: I) -> ExitCode
where
    I: IntoIterator<Item = A>,
    A: Into<std::ffi::OsString> + Clone,
{
    node_main("slave", args, run_cli)
}

fn run_cli(args: &SlaveArgs) -> CliResult {
    let mut cfg = args.node.config()?;
    // The node's own inputs, beside the shared ones `config` checks.
    let inputs: Vec<_> = [
        ("--model", &args.model),
        ("--calibration", &args.calibration),
    ]
    .into_iter()
    .filter_map(|(f, p)| Some((f, p.as_deref()?)))
    .collect();
    for r in &args.node.record {
        teleop_link::node::refuse_output_over_input(("--record", r), &inputs)?;
    }
    args.hardware.apply(&mut cfg.slave.driver);
    cfg.validate().map_err(CliError::bad_input)?;
    if cfg.slave.driver.kind == DriverKind::Udp
        && args.model.is_none()
        && args.calibration.is_none()
        && !args.hardware.allow_uncalibrated
    {
        return Err(CliError::bad_input(
            "the udp driver needs a calibration of the rig's own stage: run `teleop calibrate --role slave --rig IP:PORT --output CAL.json` and pass --calibration CAL.json (or a hysteresis model with --model MODEL.json; --allow-uncalibrated uses the simulated stage's)",
        ));
    }
    let read = |p: &PathBuf| {
        std::fs::read_to_string(p).map_err(|e| CliError::bad_input(format!("{}: {e}", p.display())))
    };
    let model = match (&args.model, &args.calibration) {
        (_, Some(p)) => {
            let bad = |e: String| CliError::bad_input(format!("{}: {e}", p.display()));
            let file = CalibrationFile::from_json(&read(p)?).map_err(bad)?;
            let cal = file.slave().map_err(bad)?;
            cal.apply(&mut cfg.slave.nominal, &mut cfg.slave.control);
            cfg.validate().map_err(bad)?;
            tracing::info!(
                "calibration {}: m̂ {:.5} kg, b̂ {:.2} N·s/m, k̂ {} N/m, P_est filter {} Hz",
                p.display(),
                cfg.slave.nominal.mass_kg,
                cfg.slave.nominal.damping_n_s_per_m,
                cfg.slave.nominal.stiffness_n_per_m,
                cfg.slave.control.perturbation_filter_hz
            );
            cal.model().map_err(bad)?
        }
        (Some(p), None) => ModifiedPi::stage_model_from_json(&read(p)?)
            .map_err(|e| CliError::bad_input(format!("{}: {e}", p.display())))?,
        (None, None) => {
            tracing::info!(
                "identifying the hysteresis model from the simulated stage's sawtooth record"
            );
            startup_model(&cfg.slave.stage, &cfg.identification)
                .map_err(|e| CliError::failure(format!("start-up identification: {e}")))?
                .0
        }
    };
    let shutdown =
        Shutdown::install().map_err(|e| CliError::failure(format!("signal handlers: {e}")))?;
    let dt = 1.0 / cfg.slave.control.rate_hz;
    let st = &cfg.slave.stage;
    let hw = match cfg.slave.driver.kind {
        DriverKind::Sim => {
            let scenario = Scenario::from(args.hardware.scenario);
            let seed = args.node.seed.wrapping_mul(7919).wrapping_add(2);
            let mut d = SimSlave::new(
                &cfg.for_scenario(scenario).sim_slave(),
                scenario.has_contact(),
                seed,
            );
            let first = d
                .read(dt)
                .map_err(|e| CliError::failure(format!("driver: {e}")))?;
            OpenedStage {
                driver: Box::new(d),
                first,
                v0: st.voltage_min_v,
            }
        }
        DriverKind::Udp => {
            let range = (st.voltage_min_v, st.voltage_max_v);
            let mut d = UdpSlaveDriver::open(&cfg.slave.driver, range, dt)
                .map_err(|e| CliError::bad_input(format!("udp driver: {e}")))?;
            tracing::info!("waiting for the rig at {}", cfg.slave.driver.peer);
            let (first, v0) = d
                .probe_while(1000, || !shutdown.requested())
                .map_err(|e| CliError::failure(format!("udp driver: {e}")))?;
            tracing::info!(
                "rig answers: stage at {:.3} um, amplifier at {:.2} V",
                first.x_um,
                v0
            );
            OpenedStage {
                driver: Box::new(d),
                first,
                v0,
            }
        }
    };
    let spec = LinkSpec {
        role: Role::Slave,
        params: cfg.link(),
        listen: NodeArgs::endpoints(&args.node.listen, &cfg.link.slave_listen),
        connect: NodeArgs::endpoints(&args.node.connect, &cfg.link.slave_connect),
        peer_timeout_s: cfg.engage.stale_timeout_s,
    };
    let ff = FeedforwardModel::Pi(model);
    run(
        &cfg,
        spec,
        ff,
        hw,
        &args.node.record,
        args.node.duration,
        &shutdown,
    )
    .map(|_| ())
}

/// The stage's hardware, opened, with its first reading and the voltage it rests at.
pub struct OpenedStage {
    pub driver: Box<dyn SlaveDriver>,
    pub first: SlaveSensors,
    pub v0: f64,
}

/// Runs the slave until `shutdown`, or until `duration_s` of wall time after it first engaged
/// (the master's `--duration` counts the operator's task from the same moment).
pub fn run(
    cfg: &Config,
    link: LinkSpec,
    ff: FeedforwardModel,
    hw: OpenedStage,
    record: &[PathBuf],
    duration_s: Option<f64>,
    shutdown: &Shutdown,
) -> CliResult<SlaveSummary> {
    let rate = cfg.slave.control.rate_hz;
    let dt = 1.0 / rate;
    let div = (rate / cfg.link.exchange_rate_hz).round().max(1.0) as u64;
    let st = &cfg.slave.stage;
    let calibration = match &ff {
        FeedforwardModel::Pi(m) => vec![Attachment::text(
            "calibration/hysteresis-model.json",
            "application/json",
            m.to_json(None),
        )],
        FeedforwardModel::Linear(_) => Vec::new(),
    };
    let compensator = Compensator::new(ff, st.voltage_min_v, st.voltage_max_v, hw.v0);
    let side = SlaveSide::new(
        &cfg.slave_side(),
        compensator,
        hw.first.x_um,
        div as f64 * dt,
    );
    let frame = Frame {
        link,
        rate_hz: rate,
        stale_timeout_s: cfg.engage.stale_timeout_s,
        two_port: cfg.two_port(),
        band: cfg.analysis_band(),
        record,
        run_info: run_info(cfg, calibration),
        duration_s,
        waiting: "no master node on the link yet".into(),
    };
    let body = SlaveBody {
        side,
        hw: GuardedDriver::new(hw.driver, hw.first, cfg.slave.driver.max_missed_periods),
        publish_every: div,
        dt_s: dt,
        master_sees_us: false,
        backlog: BacklogGuard::new(cfg.engage.max_backlog_s),
        backlog_session: 0,
        backlog_holds: 0,
        backlog_held: false,
        safe_entries: 0,
        engaged_ticks: 0,
        estop_rx_ns: None,
        estops: 0,
        estop_reaction_max_s: None,
        estop_reaction_late_s: None,
        estop_arbiter: EstopArbiter::default(),
        stale_releases: 0,
        stop_ramp_limit_s: (st.voltage_max_v - st.voltage_min_v)
            / cfg.slave.control.safe_slew_v_per_s
            + STOP_RAMP_MARGIN_S,
        stop: StopReport::default(),
        meter: SlaveMeter::new(YardstickLimits::default(), None),
        watch_limits: (
            cfg.engage.oscillation_swings,
            cfg.engage.oscillation_swing_um,
            cfg.engage.oscillation_window_s,
        ),
    };
    harness::run(&frame, body, shutdown)
}

/// The slave's tick and what it keeps between ticks.
struct SlaveBody {
    side: SlaveSide,
    hw: GuardedDriver<dyn SlaveDriver>,
    /// Publish and record every this many ticks (control rate / exchange rate).
    publish_every: u64,
    dt_s: f64,
    /// The master's newest message says it receives our stream.
    master_sees_us: bool,
    /// Whether the master's stream drains a backlog, per master session.
    backlog: BacklogGuard,
    backlog_session: u64,
    /// Times an engaged slave held for a backlog, and whether it holds for one now.
    backlog_holds: u64,
    backlog_held: bool,
    safe_entries: u64,
    engaged_ticks: u64,
    /// When the stop command now being latched arrived (steady clock, ns).
    estop_rx_ns: Option<u64>,
    estops: u64,
    estop_reaction_max_s: Option<f64>,
    estop_reaction_late_s: Option<f64>,
    estop_arbiter: EstopArbiter,
    stale_releases: u64,
    /// The longest a stop's ramp may take (s).
    stop_ramp_limit_s: f64,
    /// How the stop went so far (`ramp_s` counts once the side is stopping).
    stop: StopReport,
    /// `engage.oscillation_swings`, `_swing_um`, `_window_s`, for the log line.
    watch_limits: (u32, f64, f64),
    /// The yardstick over the recorded rows (the slave's part: the SUMMARY's `yardstick`).
    meter: SlaveMeter,
}

impl NodeBody for SlaveBody {
    type Out = SlaveToMaster;
    type In = MasterToSlave;
    type Row = SlaveRecord;
    type Summary = SlaveSummary;

    fn driver(&self) -> (&'static str, DriverTiming) {
        self.hw.identity()
    }

    /// `--duration` counts from the first engagement, as the master's counts the task.
    fn started(&self) -> bool {
        self.engaged_ticks > 0
    }

    fn tick(
        &mut self,
        t: &mut Tick<'_, SlaveToMaster, MasterToSlave, SlaveRecord>,
    ) -> Result<Flow, String> {
        if let Some(m) = &t.peer {
            self.side.on_master(m);
            if let Some(fields) = self.side.pair_mut().take_report() {
                tracing::error!(
                    "the master's shared parameters differ from this node's ({fields}): not engaging; give both nodes the same values"
                );
            }
            self.master_sees_us = m.slave_stream_live();
            if m.session != self.backlog_session {
                // Another process's clock: its send times start a new baseline.
                self.backlog.reset();
                self.backlog_session = m.session;
            }
            if self.backlog.observe(t.now_ns, m.stamp.sent_ns) == Some(false) && self.backlog_held {
                self.backlog_held = false;
                tracing::info!("the master's messages come in real time again");
            }
        }
        // A backlog stops the following only: aligning is slow anyway (align_speed_um_s), and
        // settling goes on through it (a healed partition's burst is what settle_s waits out).
        let replaying = self.backlog.draining() && self.side.mode() == SlaveMode::Engaged;
        let live = t.peer_fresh && self.master_sees_us && !replaying;
        if let Some(e) = t.estop {
            let stop = e.msg.action == ESTOP_STOP;
            match self.estop_arbiter.decide(stop, e.msg.session, e.rx_ns) {
                EstopVerdict::Latch => {
                    if self.side.mode() != SlaveMode::EStop {
                        self.side.estop();
                        self.estop_rx_ns = Some(e.rx_ns);
                    }
                }
                EstopVerdict::Release => {
                    if self.side.mode() == SlaveMode::EStop {
                        self.side.release_estop(self.hw.last().x_um);
                        tracing::info!(
                            "E-stop released: safe, aligning again once the streams are live"
                        );
                    }
                }
                EstopVerdict::StaleRelease => {
                    self.stale_releases += 1;
                    if self.stale_releases == 1 {
                        tracing::warn!(
                            "an E-stop release from a sender heard before the newest stop is not acted on: release again to lift that stop"
                        );
                    }
                }
            }
        }
        let stopping = self.side.mode() == SlaveMode::Stopping;
        let tick = match self.hw.read(t.dt_s, t.periods)? {
            // Stopping, the voltage ramps down open loop, with or without a reading.
            Reading::Lost { now: first_period } if !stopping => {
                if first_period {
                    self.safe_entries += 1;
                    tracing::warn!(
                        "the rig has not answered for {} periods ({:.1} ms): safe state, voltage held",
                        self.hw.missed(),
                        self.hw.missed() as f64 * self.dt_s * 1e3
                    );
                }
                // No reading to control with: hold the voltage, keep asking the rig.
                self.side.hold_for_hardware_loss(self.hw.last().x_um)
            }
            reading => {
                if let Reading::Fresh {
                    after_gap: true,
                    recovered,
                } = reading
                {
                    // Differentiating across a gap would invent a velocity spike (and P_est
                    // would chase it): restart the estimators at the new reading.
                    self.side.resume_after_hardware_loss(&self.hw.last());
                    if recovered {
                        tracing::info!("the rig answers again; re-aligning");
                    }
                }
                let implausible = self.side.implausible_reference_periods();
                let trips = self.side.oscillation_trips();
                let tick = self.side.step(t.control_dt_s(), &self.hw.last(), live);
                if self.side.oscillation_trips() > trips {
                    let e = self.watch_limits;
                    tracing::error!(
                        "the stage oscillates against its reference ({} swings past {} um within {} s: engage.oscillation_*): the voltage ramps down as for an E-stop; calibrate the stage (teleop calibrate) and release with teleop estop --release",
                        e.0, e.1, e.2
                    );
                }
                if tick.changed && tick.mode == SlaveMode::Safe {
                    self.safe_entries += 1;
                    if self.side.implausible_reference_periods() > implausible {
                        tracing::warn!(
                            "the master's reference is faster than engage.max_reference_speed_um_s or accelerates past max_reference_accel_um_s2: safe where the stage is"
                        );
                    } else if !t.peer_fresh {
                        tracing::warn!(
                            "no message from the master for {:.3} s (engage.stale_timeout_s): safe where the stage is",
                            t.timing().peer_age_s
                        );
                    } else if !self.master_sees_us {
                        tracing::warn!(
                            "the master no longer receives this node's stream: safe where the stage is"
                        );
                    } else if replaying {
                        self.backlog_holds += 1;
                        self.backlog_held = true;
                        tracing::warn!(
                            "the master's messages arrive faster than they were sent (a queue draining, more than engage.max_backlog_s ahead of real time): not followed, safe where the stage is; aligning again once they come in real time"
                        );
                    } else {
                        // What is left: the master's position maps outside the stage's range.
                        tracing::warn!(
                            "the master's position maps outside engage.range_min_um … range_max_um: safe where the stage is"
                        );
                    }
                }
                if tick.changed && tick.mode == SlaveMode::Engaged {
                    if self.engaged_ticks > 0 {
                        tracing::info!("engaged again: following the master");
                    } else {
                        tracing::info!("engaged: following the master");
                    }
                }
                if tick.changed && tick.mode == SlaveMode::EStop {
                    if self.estop_rx_ns.is_none() {
                        // Latched by the master's button, not a command.
                        self.estop_arbiter.stop_asserted(t.now_ns);
                    }
                    self.estops += 1;
                    let reaction = self
                        .estop_rx_ns
                        .take()
                        .map(|rx| t.now_ns.saturating_sub(rx) as f64 * 1e-9);
                    if let Some(r) = reaction {
                        if self.estop_reaction_max_s.is_none_or(|m| r > m) {
                            self.estop_reaction_max_s = Some(r);
                            self.estop_reaction_late_s = Some(t.late_ns as f64 * 1e-9);
                        }
                    }
                    tracing::warn!(
                        "E-stop latched{}: the voltage ramps down at the safe slew limit",
                        reaction.map_or(String::new(), |r| format!(
                            " {:.1} us after the command arrived",
                            r * 1e6
                        ))
                    );
                }
                if tick.mode == SlaveMode::Engaged {
                    self.engaged_ticks += 1;
                }
                tick
            }
        };
        let applied = self
            .hw
            .driver
            .write(tick.out.voltage_v)
            .map_err(|e| e.to_string())?;
        self.side.applied(applied);
        self.stop.final_voltage_v = applied;
        let done = stopping && {
            // The ramp's own time: after a stall one tick covers the gap, the ramp 10 periods.
            self.stop.ramp_s += t.control_dt_s();
            self.stop.ramped_down = self.side.ramped_down();
            self.stop.ramped_down || self.stop.ramp_s >= self.stop_ramp_limit_s
        };
        if done || t.index.is_multiple_of(self.publish_every) {
            let (side, sensors) = (&self.side, self.hw.last());
            t.publish(|msg| side.fill(&sensors, msg));
            let tv = side.voltage_tv_v();
            let row = tick.record(t.t_s, &sensors, applied, tv, t.timing());
            // The yardstick over the node's own rows: O(1), no allocation.
            self.meter.push(&row.sample());
            t.record(row);
        }
        if done {
            if !self.stop.ramped_down {
                tracing::warn!(
                    "stopping: the voltage is still {applied:.2} V after {:.2} s of ramp; stopped with it held",
                    self.stop.ramp_s
                );
            }
            return Ok(Flow::Stop);
        }
        Ok(Flow::Continue)
    }

    fn begin_stop(&mut self) -> bool {
        self.side.begin_stop();
        tracing::info!(
            "stopping: the voltage ramps down from {:.2} V at the safe slew limit, then the node exits (Ctrl-C again to stop at once, the voltage held)",
            self.stop.final_voltage_v
        );
        true
    }

    fn stop_cut_short(&mut self) {
        self.stop.cut_short = true;
        tracing::warn!(
            "stopping cut short by a second SIGINT: the voltage is held at {:.2} V",
            self.stop.final_voltage_v
        );
    }

    fn hardware(&self) -> HardwareReport {
        self.hw.report()
    }

    fn finish(self, report: LoopReport) -> SlaveSummary {
        SlaveSummary {
            report,
            engaged_s: self.engaged_ticks as f64 * self.dt_s,
            safe_entries: self.safe_entries,
            backlog_episodes: self.backlog_holds,
            estops: self.estops,
            estop_reaction_max_s: self.estop_reaction_max_s,
            estop_reaction_late_s: self.estop_reaction_late_s,
            implausible_reference_periods: self.side.implausible_reference_periods(),
            oscillation_trips: self.side.oscillation_trips(),
            yardstick: self.meter.finish(None),
            passivity_unenforced_s: self.side.passivity_unenforced_s(),
            passivity_unpaid_j: self.side.passivity().unpaid_j(),
            pair_mismatches: self.side.pair().mismatches(),
            stale_releases: self.stale_releases,
            stop: self.stop,
        }
    }
}
