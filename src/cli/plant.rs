//! `teleop plant serve`: the built-in plant models as an external UDP rig for the nodes' `udp`
//! driver — the reference end of the hardware-in-the-loop protocol, and the template for a
//! bridge to a real rig (see also `examples/rig_toy.py`).

use std::net::UdpSocket;
use std::path::PathBuf;

use clap::{Args, Subcommand, ValueEnum};
use serde_json::json;
use teleop_common::plant::{Scenario, StageVariant, VariantHysteresis};
use teleop_link::plant_server::PlantRole;
use teleop_link::shutdown::Shutdown;

use teleop_common::exit::{CliError, CliResult};
use teleop_link::node::{announce, load_config, ScenarioArg};

#[derive(Debug, Subcommand)]
pub enum PlantCmd {
    /// Serve a simulated plant over UDP until SIGINT/SIGTERM.
    Serve(ServeArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RoleArg {
    /// The piezo stage (and the cantilever, in the contact scenario).
    Slave,
    /// The master device with the simulated operator's hand.
    Master,
}

#[derive(Debug, Args)]
pub struct ServeArgs {
    #[arg(long, value_enum)]
    pub role: RoleArg,
    /// UDP address to listen on, IP:PORT (port 0: any free port; the READY line says which).
    #[arg(long, value_name = "IP:PORT")]
    pub listen: String,
    /// Configuration file whose plant parameters to use.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The scenario (slave: whether the cantilever is there; master: the operator's task).
    #[arg(long, value_enum, default_value_t = ScenarioArg::Contact)]
    pub scenario: ScenarioArg,
    /// Seed of the sensor noise.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub seed: u64,
    /// Fault injection: answer garbage (short, wrong version, wrong kind, NaN, 1e308) from this many
    /// seconds after the first command on, for --garbage-for seconds.
    #[arg(long, value_name = "S")]
    pub garbage_from: Option<f64>,
    #[arg(long, value_name = "S", default_value_t = 1.0)]
    pub garbage_for: f64,
    /// Slave: the stage's mean gain (µm/V; the configured stage: 1.0), so the rig can be any
    /// stage of the family a controller should hold.
    #[arg(long, value_name = "UM_PER_V")]
    pub gain: Option<f64>,
    /// Slave: the stage's resonance (Hz; the stiffness moves, the mass stays; configured: 325).
    #[arg(long, value_name = "HZ")]
    pub resonance: Option<f64>,
    /// Slave: the stage's damping ratio ζ (configured: 0.151).
    #[arg(long)]
    pub zeta: Option<f64>,
    /// Slave: the stage's hysteresis (bouc-wen: the configured asymmetric loop; none: linear).
    #[arg(long, value_enum)]
    pub hysteresis: Option<HysteresisArg>,
    /// Slave: strain-gauge noise, standard deviation (µm; configured: 0.002).
    #[arg(long, value_name = "UM")]
    pub sensor_noise: Option<f64>,
    /// Slave: report the position measured this many commands ago (a sensor chain's own
    /// latency, on top of the one period every udp rig has; default 0).
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub sensor_age_periods: usize,
    /// Master: nobody holds the handle (no simulated operator; the device starts at rest at
    /// θ = 0): the rig `teleop calibrate --role master` drives. The device is `[master.device]`
    /// of --config (the default is off `[master.nominal]` by documented amounts).
    #[arg(long)]
    pub hand_off: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum HysteresisArg {
    Preisach,
    BoucWen,
    None,
}

pub fn plant_cmd(cmd: &PlantCmd) -> CliResult {
    let PlantCmd::Serve(a) = cmd;
    let cfg = load_config(a.config.as_deref())?;
    let scenario: Scenario = a.scenario.into();
    let variant = StageVariant {
        gain_um_per_v: a.gain,
        resonance_hz: a.resonance,
        zeta: a.zeta,
        hysteresis: a.hysteresis.map(|h| match h {
            HysteresisArg::Preisach => VariantHysteresis::Preisach,
            HysteresisArg::BoucWen => VariantHysteresis::BoucWen,
            HysteresisArg::None => VariantHysteresis::None,
        }),
        sensor_noise_um: a.sensor_noise,
    };
    for (flag, v) in [
        ("--garbage-from", a.garbage_from.unwrap_or(0.0)),
        ("--garbage-for", a.garbage_for),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(CliError::bad_input(format!(
                "{flag} {v}: a number of seconds, 0 or more"
            )));
        }
    }
    if a.sensor_age_periods > 100 {
        return Err(CliError::bad_input(format!(
            "--sensor-age-periods {}: at most 100",
            a.sensor_age_periods
        )));
    }
    if (variant != StageVariant::default() || a.sensor_age_periods > 0) && a.role == RoleArg::Master
    {
        return Err(CliError::bad_input(
            "--gain, --resonance, --zeta, --hysteresis, --sensor-noise and --sensor-age-periods describe the slave's stage: use them with --role slave",
        ));
    }
    if a.hand_off && a.role == RoleArg::Slave {
        return Err(CliError::bad_input(
            "--hand-off takes the operator's hand off the master's handle: use it with --role master",
        ));
    }
    let mut slave = cfg.for_scenario(scenario).sim_slave();
    slave.stage = slave
        .stage
        .with_variant(&variant)
        .map_err(|e| CliError::bad_input(format!("stage flags: {e}")))?;
    let role = match a.role {
        RoleArg::Slave => PlantRole::Slave {
            params: slave,
            contact: scenario.has_contact(),
            sensor_age_periods: a.sensor_age_periods,
        },
        RoleArg::Master => PlantRole::Master {
            params: cfg.for_scenario(scenario).sim_master(),
            scenario,
            hand_off: a.hand_off,
        },
    };
    // Every flag is checked: only now is anything bound or announced.
    let socket = UdpSocket::bind(&a.listen)
        .map_err(|e| CliError::bad_input(format!("--listen {}: {e}", a.listen)))?;
    let addr = socket
        .local_addr()
        .map_err(|e| CliError::failure(e.to_string()))?;
    // The plant answers within the node's budget only if it is scheduled promptly: same
    // thread setup as the nodes' loops (timer slack, and SCHED_FIFO if the config asks).
    let setup = teleop_link::rt::setup_thread(cfg.link.timer_slack_ns, cfg.link.rt_priority);
    if cfg.link.rt_priority > 0 && setup.sched_fifo_priority.is_none() {
        eprintln!(
            "teleop plant serve: SCHED_FIFO priority {} refused; running unprivileged",
            cfg.link.rt_priority
        );
    }
    let shutdown =
        Shutdown::install().map_err(|e| CliError::failure(format!("signal handlers: {e}")))?;
    let name = match a.role {
        RoleArg::Slave => "slave",
        RoleArg::Master => "master",
    };
    announce(
        "plant",
        "READY",
        &json!({"role": name, "listen": addr.to_string()}),
    );
    let faults = teleop_link::plant_server::Faults {
        garbage_from_s: a.garbage_from,
        garbage_for_s: a.garbage_for,
    };
    let counts = teleop_link::plant_server::serve_with(&socket, &role, a.seed, faults, &shutdown)
        .map_err(|e| CliError::failure(format!("plant server: {e}")))?;
    announce("plant", "SUMMARY", &counts);
    Ok(())
}
