//! Master node: the haptic device's driver and the impedance controller from `teleop-common`
//! on a fixed-rate real-time loop (1 kHz by default), exchanging state with the slave over
//! Zenoh, in the frame every node shares (`teleop_link::harness`). With the `sim` driver the
//! device is the simulated DC motor with the simulated operator's hand on it, who starts the
//! task once the teleoperator is engaged.
//!
//! Each tick: take the slave's newest message, read the device, run `MasterSide` (force
//! feedback fades out while the slave stream is stale), write the torque, publish the
//! master's state and record a row.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use serde::Serialize;
use teleop_common::calibration::CalibrationFile;
use teleop_common::config::Config;
use teleop_common::driver::{
    DriverKind, DriverTiming, Hardware, MasterDriver, MasterSensors, OperatorState, SimMaster,
};
use teleop_common::exit::{CliError, CliResult};
use teleop_common::plant::Scenario;
use teleop_common::protocol::{MasterToSlave, SlaveToMaster};
use teleop_common::recording::MasterRecord;
use teleop_common::side::MasterSide;
use teleop_common::stability::guard::{GuardChange, REARM_FRACTION};
use teleop_link::harness::{self, Flow, Frame, LoopReport, NodeBody, Tick};
use teleop_link::node::{node_main, run_info, HardwareArgs, NodeArgs};
use teleop_link::reading_guard::{GuardedDriver, HardwareReport, Reading};
use teleop_link::shutdown::Shutdown;
use teleop_link::udp_driver::UdpMasterDriver;
use teleop_link::zenoh_link::{LinkSpec, Role};

/// Master node of the piezo micro-teleoperation system.
#[derive(Debug, Parser)]
#[command(name = "master-node", version, about)]
pub struct MasterArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    #[command(flatten)]
    pub hardware: HardwareArgs,
    /// Calibration file from `teleop calibrate --role master` (the rig's device Ĵ, b̂, k̂):
    /// `[master.nominal]` of the configuration gives way to it; the desired impedance, the
    /// gains and the stabiliser stay the configured design.
    #[arg(long, value_name = "CAL.json")]
    pub calibration: Option<PathBuf>,
}

/// What a run did, printed as `MASTER SUMMARY {json}` at exit.
#[derive(Debug, Clone, Serialize)]
pub struct MasterSummary {
    #[serde(flatten)]
    pub report: LoopReport,
    /// Time from start until the slave reported engaged (s).
    pub engaged_after_s: Option<f64>,
    pub task_s: f64,
    /// The largest total delay the gains pass Llewellyn's criterion for (s; None: any), and
    /// the time force feedback was held off because the measured round trip exceeded it.
    pub delay_limit_s: Option<f64>,
    pub over_delay_s: f64,
    pub over_delay_episodes: u64,
    /// Slave messages whose force was past `engage.max_slave_force_n` (not rendered).
    pub implausible_force_messages: u64,
    /// Periods whose torque command `[master.device] torque_limit_n_m` cut.
    pub torque_limited_periods: u64,
    /// Time the `tdpa` master port let energy leave unpaid (its damper capped, or the handle
    /// below the velocity floor): passivity not enforced there (s), and that energy (J).
    pub passivity_unenforced_s: f64,
    pub passivity_unpaid_j: f64,
    /// Slave parameter sets (a session with its digest) whose shared parameters
    /// (`pair::SHARED_PARAM_NAMES`) differed from this node's: not engaged with, logged.
    pub pair_mismatches: u64,
}

pub fn main() -> ExitCode {
    main_with_args(std::env::args_os())
}

/// Like [`main`] on the command line `args` (the first is the program's name): `teleop
/// master-node …` runs the node this way.
pub fn main_with_args<I, A>(args: I) -> ExitCode
where
    I: IntoIterator<Item = A>,
    A: Into<std::ffi::OsString> + Clone,
{
    node_main("master", args, run_cli)
}

fn run_cli(args: &MasterArgs) -> CliResult {
    let mut cfg = args.node.config()?;
    if let Some(c) = &args.calibration {
        for r in &args.node.record {
            teleop_link::node::refuse_output_over_input(("--record", r), &[("--calibration", c)])?;
        }
    }
    args.hardware.apply(&mut cfg.master.driver);
    cfg.validate().map_err(CliError::bad_input)?;
    if cfg.master.driver.kind == DriverKind::Udp
        && args.calibration.is_none()
        && !args.hardware.allow_uncalibrated
    {
        return Err(CliError::bad_input(
            "the udp driver needs a calibration of the rig's own device: run `teleop calibrate --role master --rig IP:PORT --output CAL.json` and pass --calibration CAL.json (--allow-uncalibrated uses [master.nominal] of the configuration)",
        ));
    }
    if let Some(p) = &args.calibration {
        let bad = |e: String| CliError::bad_input(format!("{}: {e}", p.display()));
        let text = std::fs::read_to_string(p).map_err(|e| bad(e.to_string()))?;
        let file = CalibrationFile::from_json(&text).map_err(bad)?;
        file.master().map_err(bad)?.apply(&mut cfg.master.nominal);
        cfg.validate().map_err(bad)?;
        let n = &cfg.master.nominal;
        tracing::info!(
            "calibration {}: Ĵ {:.4e} kg·m², b̂ {:.4e} N·m·s/rad, k̂ {:.4e} N·m/rad, lever arm {} m",
            p.display(),
            n.inertia_kg_m2,
            n.damping_n_m_s_per_rad,
            n.stiffness_n_m_per_rad,
            n.lever_arm_m
        );
    }
    let shutdown =
        Shutdown::install().map_err(|e| CliError::failure(format!("signal handlers: {e}")))?;
    let dt = 1.0 / cfg.master.control.rate_hz;
    let (driver, first): (Box<dyn MasterDriver>, MasterSensors) = match cfg.master.driver.kind {
        DriverKind::Sim => {
            let seed = args.node.seed.wrapping_mul(7919).wrapping_add(1);
            let scenario = Scenario::from(args.hardware.scenario);
            let mut d = SimMaster::new(&cfg.for_scenario(scenario).sim_master(), scenario, seed);
            let first = d
                .read(dt)
                .map_err(|e| CliError::failure(format!("driver: {e}")))?;
            (Box::new(d), first)
        }
        DriverKind::Udp => {
            let mut d = UdpMasterDriver::open(
                &cfg.master.driver,
                dt,
                cfg.teleop.kp_um_per_rad,
                cfg.teleop.slave_offset_um,
            )
            .map_err(|e| CliError::bad_input(format!("udp driver: {e}")))?;
            tracing::info!("waiting for the rig at {}", cfg.master.driver.peer);
            let first = d
                .probe_while(1000, || !shutdown.requested())
                .map_err(|e| CliError::failure(format!("udp driver: {e}")))?;
            (Box::new(d), first)
        }
    };
    let spec = LinkSpec {
        role: Role::Master,
        params: cfg.link(),
        listen: NodeArgs::endpoints(&args.node.listen, &cfg.link.master_listen),
        connect: NodeArgs::endpoints(&args.node.connect, &cfg.link.master_connect),
        peer_timeout_s: cfg.engage.stale_timeout_s,
    };
    run(
        &cfg,
        spec,
        driver,
        first,
        &args.node.record,
        args.node.duration,
        &shutdown,
    )
    .map(|_| ())
}

/// Runs the master until `shutdown`, or until the operator's task has lasted `duration_s`
/// (simulated operator), or `duration_s` of wall time since the slave first engaged (a driver
/// without an operator).
pub fn run(
    cfg: &Config,
    link: LinkSpec,
    driver: Box<dyn MasterDriver>,
    first: MasterSensors,
    record: &[PathBuf],
    duration_s: Option<f64>,
    shutdown: &Shutdown,
) -> CliResult<MasterSummary> {
    let frame = Frame {
        link,
        rate_hz: cfg.master.control.rate_hz,
        stale_timeout_s: cfg.engage.stale_timeout_s,
        two_port: cfg.two_port(),
        band: cfg.analysis_band(),
        record,
        run_info: run_info(cfg, Vec::new()),
        // The body ends the run itself: on the operator's task time when there is one.
        duration_s: None,
        waiting: match duration_s {
            Some(d) => format!(
                "no slave node on the link yet (the operator's task starts once it engages, and --duration {d} s counts from there)"
            ),
            None => "no slave node on the link yet".into(),
        },
    };
    // Its delay guard has the fixed design's Llewellyn limit, or the adaptive table's end.
    let mut side = MasterSide::new(&cfg.master_side());
    // Start from the first real reading, with the velocity estimate at rest there.
    side.resume_after_hardware_loss(&first);
    let body = MasterBody {
        side,
        hw: GuardedDriver::new(driver, first, cfg.master.driver.max_missed_periods),
        duration_s,
        engaged_after_s: None,
        task_s: 0.0,
    };
    harness::run(&frame, body, shutdown)
}

/// The master's tick and what it keeps between ticks.
struct MasterBody {
    side: MasterSide,
    hw: GuardedDriver<dyn MasterDriver>,
    duration_s: Option<f64>,
    engaged_after_s: Option<f64>,
    task_s: f64,
}

impl MasterBody {
    /// Reads, controls, writes, publishes and records one period.
    fn control(
        &mut self,
        t: &mut Tick<'_, MasterToSlave, SlaveToMaster, MasterRecord>,
    ) -> Result<(), String> {
        if let Some(m) = &t.peer {
            let implausible = self.side.implausible_force_messages();
            self.side.on_slave(m);
            if let Some(fields) = self.side.pair_mut().take_report() {
                tracing::error!(
                    "the slave's shared parameters differ from this node's ({fields}): not engaging; give both nodes the same values"
                );
            }
            if implausible == 0 && self.side.implausible_force_messages() == 1 {
                tracing::warn!(
                    "the slave reports a force of {} N, past engage.max_slave_force_n: not rendered (force feedback fades out until a plausible one comes; counted in implausible_force_messages)",
                    m.f_e_n
                );
            }
        }
        let slave_live = t.peer_fresh;
        match self.side.observe_rtt(t.timing().rtt_s, t.dt_s) {
            Some(GuardChange::Tripped { rtt_s, limit_s }) => tracing::warn!(
                "measured round trip {rtt_s:.3} s exceeds the largest total delay these gains pass Llewellyn's criterion for ({limit_s:.3} s): force feedback fades out until it is back under {:.3} s",
                REARM_FRACTION * limit_s
            ),
            Some(GuardChange::Cleared { rtt_s, .. }) => tracing::info!(
                "round trip {rtt_s:.3} s: back under the limit, force feedback fades in"
            ),
            None => {}
        }
        match self.hw.read(t.dt_s, t.periods)? {
            Reading::Lost { now: first_period } => {
                if first_period {
                    tracing::warn!(
                        "the device has not answered for {} periods: safe state (no torque, nothing published)",
                        self.hw.missed()
                    );
                }
                // No reading: no torque, and no state for the slave (its watchdog sees a stale
                // stream and goes safe); keep asking the device.
                return self.hw.driver.write(0.0).map_err(|e| e.to_string());
            }
            Reading::Fresh {
                after_gap: true,
                recovered,
            } => {
                // Restart the velocity estimate at the new reading.
                self.side.resume_after_hardware_loss(&self.hw.last());
                if recovered {
                    tracing::info!("the device answers again");
                }
            }
            _ => {}
        }
        let sensors = self.hw.last();
        let tick = self.side.step(t.control_dt_s(), &sensors, slave_live);
        let driver = &mut self.hw.driver;
        driver.write(tick.out.u_n_m).map_err(|e| e.to_string())?;
        driver.set_engaged(tick.engaged);
        if tick.engaged && self.engaged_after_s.is_none() {
            self.engaged_after_s = Some(t.t_s);
            tracing::info!(
                "slave engaged after {:.2} s; operator starts the task",
                t.t_s
            );
        }
        let side = &self.side;
        t.publish(|msg| side.fill(&sensors, slave_live, msg));
        // Without a simulated operator (a real hand) the intent is not known: NaN in the row,
        // and the yardstick judges the handle's angle by its fast part alone.
        let op = driver.operator().unwrap_or(OperatorState {
            intended_um: f64::NAN,
            master_um: f64::NAN,
            ..OperatorState::default()
        });
        t.record(tick.record(t.t_s, &sensors, &op, t.timing()));
        Ok(())
    }
}

impl NodeBody for MasterBody {
    type Out = MasterToSlave;
    type In = SlaveToMaster;
    type Row = MasterRecord;
    type Summary = MasterSummary;

    fn driver(&self) -> (&'static str, DriverTiming) {
        self.hw.identity()
    }

    fn tick(
        &mut self,
        t: &mut Tick<'_, MasterToSlave, SlaveToMaster, MasterRecord>,
    ) -> Result<Flow, String> {
        self.control(t)?;
        // The task's time with a simulated operator; without one (a real device's hand), the
        // time since the slave first engaged, as the slave counts its own --duration.
        let (started, task_s) = match self.hw.driver.operator() {
            Some(o) => (o.started, o.task_s),
            None => match self.engaged_after_s {
                Some(e) => (true, t.t_s - e),
                None => (false, 0.0),
            },
        };
        self.task_s = task_s;
        let done = self.duration_s.is_some_and(|d| started && self.task_s >= d);
        Ok(if done { Flow::Stop } else { Flow::Continue })
    }

    /// The device keeps a command's torque until the next one (PROTOCOL.md): the last one is
    /// none, not engaged, so a handle is not left pushing after the node is gone.
    fn release(&mut self) {
        self.hw.driver.set_engaged(false);
        let _ = self.hw.driver.write(0.0);
    }

    fn hardware(&self) -> HardwareReport {
        self.hw.report()
    }

    fn finish(self, report: LoopReport) -> MasterSummary {
        MasterSummary {
            report,
            engaged_after_s: self.engaged_after_s,
            task_s: self.task_s,
            delay_limit_s: self.side.guard().limit_s(),
            over_delay_s: self.side.guard().over_s(),
            over_delay_episodes: self.side.guard().episodes(),
            implausible_force_messages: self.side.implausible_force_messages(),
            torque_limited_periods: self.side.torque_limited_periods(),
            passivity_unenforced_s: self.side.passivity_unenforced_s(),
            passivity_unpaid_j: self.side.passivity().unpaid_j(),
            pair_mismatches: self.side.pair().mismatches(),
        }
    }
}
