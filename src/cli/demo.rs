//! `teleop demo`: the whole system on one host as separate OS processes — slave-node, netem
//! and master-node over real loopback sockets (and, with `--driver udp`, the two plants as
//! their own processes) — with progress while it runs, a clean stop, and the same metrics as
//! `teleop sim` computed from the nodes' recordings, next to the simulator's figures for the
//! same scenario and delays, plus the measured round trip.
//!
//! The run is a sequence of named steps: [`Plan::new`] (check the flags, write the run
//! folder's config), [`launch`], [`wait_engaged`], [`run`], [`stop`], [`evaluate`],
//! [`compare`] and [`report`]. Processes are started and stopped by `teleop_link::launch`,
//! the launcher the integration tests use too.

use std::path::{Path, PathBuf};
use std::process::ExitStatus;
use std::time::{Duration, Instant};

use clap::{Args, ValueEnum};
use serde_json::{json, Value};
use teleop_common::config::Config;
use teleop_common::controller::FeedforwardModel;
use teleop_common::engage::SlaveMode;
use teleop_common::exit::{CliError, CliResult};
use teleop_common::histogram::median;
use teleop_common::metrics::{Metrics, StabilityLimits};
use teleop_common::recording::{last_complete_row, parse_master, parse_slave};
use teleop_common::recording::{MasterRecord, SlaveRecord};
use teleop_common::sim::{self, SimOptions, SimOutput};
use teleop_link::launch::{free_port, Launch, Process};

use super::io::{print_json, write_atomic};
use super::sim::{hysteresis_loops, merge, plot_run, print_metrics, RunArgs};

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
    /// Where `--view` serves Foxglove, HOST:PORT (port 0: a free one, printed).
    #[arg(long, default_value = "127.0.0.1:8765")]
    pub view_ws: String,
    /// Run folder for the recordings, logs and plots (default: runs/demo-<unix time>, new for
    /// each run). A folder that holds files already is refused, unless --force
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// With --out: replace a previous run's files there (its recordings, logs, figure,
    /// configuration and certificates) rather than refuse the folder
    #[arg(long, requires = "out")]
    pub force: bool,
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
    let mut system = launch(&plan)?;
    wait_engaged(&plan, &mut system)?;
    let status = run(&plan, &mut system)?;
    let summaries = stop(system, status)?;
    let mcap = join_mcap(&plan)?;
    let measured = evaluate(&plan)?;
    let simulated = compare(&plan)?;
    let mut j = report(&plan, &summaries, &measured, &simulated);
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

/// Step 5b: the nodes' MCAP recordings joined into run.mcap (both on the host's steady clock).
fn join_mcap(plan: &Plan) -> CliResult<(PathBuf, u64)> {
    let (m, s) = (plan.out.join("master.mcap"), plan.out.join("slave.mcap"));
    let out = plan.out.join("run.mcap");
    let n = teleop_link::mcap_record::merge(&[&m, &s], &out).map_err(CliError::failure)?;
    Ok((out, n))
}

/// Step 1: what will run, checked before anything starts.
pub struct Plan<'a> {
    args: &'a DemoArgs,
    cfg: Config,
    opts: SimOptions,
    out: PathBuf,
    cfg_path: PathBuf,
    transport: Transport,
    /// The pair's certificate folder (secure link), in the run folder.
    certs: Option<PathBuf>,
    proto: &'static str,
    scenario: &'static str,
    bins: Binaries,
    /// The master must have finished the task by then.
    deadline: Instant,
}

struct Binaries {
    teleop: PathBuf,
    slave: PathBuf,
    master: PathBuf,
    netem: PathBuf,
}

impl<'a> Plan<'a> {
    pub fn new(a: &'a DemoArgs) -> CliResult<Plan<'a>> {
        let mut cfg = a.run.config()?;
        let mut opts = a.run.options()?;
        // The simulator's comparison run steps at the same time of its clock.
        if let Some((at, _, _)) = a.delay_step.filter(|&(at, _, _)| at > opts.duration_s) {
            return Err(CliError::bad_input(format!(
                "--delay-step: the step at {} s comes after the run's end ({} s, --duration)",
                teleop_common::checks::shown(at),
                opts.duration_s
            )));
        }
        opts.delay_step = a.delay_step;
        let transport = a.transport.unwrap_or(if a.insecure {
            Transport::Tcp
        } else {
            Transport::Quic
        });
        match (transport, a.insecure) {
            (Transport::Quic, true) => {
                return Err(CliError::bad_input(
                    "--transport quic is the secure link: drop --insecure",
                ))
            }
            (Transport::Tcp | Transport::Udp, false) => {
                return Err(CliError::bad_input(
                    "--transport tcp and udp carry no encryption: add --insecure (or keep the default, quic)",
                ))
            }
            _ => {}
        }
        if let Some(l) = a.loss {
            if !(0.0..=1.0).contains(&l) {
                return Err(CliError::bad_input(format!(
                    "--loss {l}: a probability within [0, 1]"
                )));
            }
            if transport == Transport::Tcp {
                return Err(CliError::bad_input(
                    "--loss applies to datagram links only (TCP is a reliable byte stream); use quic or --insecure --transport udp",
                ));
            }
        }
        // What the children would refuse is refused here, before any of them starts.
        check_netem_settings(a, transport, &cfg)?;
        super::view::ws_address("--view-ws", &a.view_ws)?;
        let out = match &a.out {
            Some(out) => {
                std::fs::create_dir_all(out)
                    .map_err(|e| CliError::bad_input(format!("{}: {e}", out.display())))?;
                clear_run_folder(out, a.force)?;
                out.clone()
            }
            None => new_run_folder(Path::new("runs"))?,
        };
        // The secure link: this run's own CA and certificates, which the nodes load.
        let certs = (transport == Transport::Quic).then(|| out.join("certs"));
        if let Some(dir) = &certs {
            let pair = teleop_link::security::generate(
                &cfg.link.pair,
                &["localhost".to_string(), "127.0.0.1".to_string()],
                30,
            )
            .map_err(CliError::failure)?;
            teleop_link::security::write(dir, &pair, true)?;
            cfg.link.security.dir = dir.display().to_string();
        } else {
            cfg.link.security.dir.clear();
        }
        let cfg_path = out.join("config.toml");
        let cfg_text =
            toml::to_string(&cfg).map_err(|e| CliError::failure(format!("config: {e}")))?;
        write_atomic(&cfg_path, cfg_text.as_bytes())?;
        let bins = Binaries {
            teleop: std::env::current_exe().map_err(|e| CliError::failure(e.to_string()))?,
            slave: bin_path("slave-node")?,
            master: bin_path("master-node")?,
            netem: bin_path("netem")?,
        };
        let rtt = (cfg.teleop.t1_s + cfg.teleop.t2_s)
            .max(opts.delay_step.map_or(0.0, |(_, t1, t2)| t1 + t2));
        let deadline =
            Instant::now() + Duration::from_secs_f64(opts.duration_s + 120.0 + 4.0 * rtt);
        Ok(Plan {
            args: a,
            proto: match transport {
                Transport::Quic => "quic",
                Transport::Tcp => "tcp",
                Transport::Udp => "udp",
            },
            transport,
            certs,
            scenario: opts.scenario.name(),
            cfg,
            opts,
            out,
            cfg_path,
            bins,
            deadline,
        })
    }

    /// A progress line: on stdout, or on stderr when stdout carries the JSON.
    fn say(&self, m: String) {
        if self.args.json {
            eprintln!("{m}");
        } else {
            outln!("{m}");
        }
    }

    fn seed(&self) -> String {
        self.opts.seed.to_string()
    }

    fn start(&self, name: &str, program: &Path, args: Vec<String>) -> CliResult<Process> {
        Launch::new(program)
            .args(args)
            .start(name, self.out.join(format!("{name}.log")))
    }
}

/// The settings netem will be started with (`--loss`, `--netem-set`, then the configured
/// delays, in netem's order), checked by netem's own parser and range checks for the link
/// netem will relay.
fn check_netem_settings(a: &DemoArgs, transport: Transport, cfg: &Config) -> CliResult {
    let loss = a.loss.map(|l| (format!("loss={l}"), "--loss"));
    let sets: Vec<(String, &str)> = loss
        .into_iter()
        .chain(a.netem_set.iter().map(|s| (s.clone(), "--netem-set")))
        .collect();
    // Each assignment on its own first, so the error names the flag that gave it.
    for (s, flag) in &sets {
        netem::settings::parse_assignment(s)
            .map_err(|e| CliError::bad_input(format!("{flag} {s}: {}", e.msg)))?;
    }
    let t = &cfg.teleop;
    let delays = [None, Some(t.t1_s * 1e3), Some(t.t2_s * 1e3)];
    // QUIC's datagrams go over netem's UDP relay.
    let tcp = transport == Transport::Tcp;
    let kinds = netem::LinkKinds { tcp, udp: !tcp };
    let sets: Vec<String> = sets.into_iter().map(|(s, _)| s).collect();
    netem::cli::run_settings(None, &sets, delays, kinds)
        .map_err(|e| CliError::bad_input(format!("--netem-set: {e}")))?;
    Ok(())
}

/// Where the node binaries are: next to this executable (cargo puts them together), or
/// `TELEOP_BIN_DIR`.
fn bin_path(name: &str) -> CliResult<PathBuf> {
    let dir = match std::env::var_os("TELEOP_BIN_DIR") {
        Some(d) => PathBuf::from(d),
        None => std::env::current_exe()
            .ok()
            .and_then(|p| p.parent().map(Path::to_path_buf))
            .ok_or_else(|| CliError::failure("cannot locate the teleop executable"))?,
    };
    let p = dir.join(name);
    if p.is_file() {
        Ok(p)
    } else {
        Err(CliError::failure(format!(
            "{} not found (build the workspace: cargo build --release; or set TELEOP_BIN_DIR)",
            p.display()
        )))
    }
}

/// The running processes, stopped (SIGTERM, then SIGKILL) however the demo ends.
pub struct System {
    /// In start order: the plants (udp driver), slave, netem, master.
    procs: Vec<Process>,
    netem_control: String,
    /// `--delay-step` was applied to netem.
    stepped: bool,
}

impl System {
    fn get(&mut self, name: &str) -> CliResult<&mut Process> {
        self.procs
            .iter_mut()
            .find(|p| p.name == name)
            .ok_or_else(|| CliError::failure(format!("no process {name}")))
    }

    fn take(&mut self, name: &str) -> Option<Process> {
        let i = self.procs.iter().position(|p| p.name == name)?;
        Some(self.procs.remove(i))
    }
}

/// Step 2: the plants (with `--driver udp`), the slave, netem between them, and the master,
/// each waited for until it announces READY.
pub fn launch(plan: &Plan) -> CliResult<System> {
    let cfg_path = plan.cfg_path.display().to_string();
    let mut system = System {
        procs: vec![],
        netem_control: String::new(),
        stepped: false,
    };
    let mut rigs: Vec<(String, String)> = vec![];
    if plan.args.driver == DemoDriver::Udp {
        for role in ["slave", "master"] {
            let args = vec![
                "plant".into(),
                "serve".into(),
                "--role".into(),
                role.into(),
                "--listen".into(),
                "127.0.0.1:0".into(),
                "--config".into(),
                cfg_path.clone(),
                "--scenario".into(),
                plan.scenario.into(),
                "--seed".into(),
                plan.seed(),
            ];
            let p = plan.start(&format!("plant-{role}"), &plan.bins.teleop, args)?;
            let ready = p.wait_line("PLANT READY ", Duration::from_secs(20))?;
            rigs.push((
                role.to_string(),
                ready["listen"].as_str().unwrap_or_default().to_string(),
            ));
            system.procs.push(p);
        }
    }
    let rig = |role: &str| -> Vec<String> {
        rigs.iter()
            .find(|(r, _)| r == role)
            // The plant servers are the built-in plants: the simulated models are theirs.
            .map(|(_, a)| {
                vec![
                    "--driver".into(),
                    "udp".into(),
                    "--rig".into(),
                    a.clone(),
                    "--allow-uncalibrated".into(),
                ]
            })
            .unwrap_or_default()
    };
    // Each node records CSV (the metrics below) and MCAP (joined into run.mcap at the end).
    let common = |role: &str| -> Vec<String> {
        vec![
            "--config".into(),
            cfg_path.clone(),
            "--record".into(),
            plan.out.join(format!("{role}.csv")).display().to_string(),
            "--record".into(),
            plan.out.join(format!("{role}.mcap")).display().to_string(),
            "--scenario".into(),
            plan.scenario.into(),
            "--seed".into(),
            plan.seed(),
            // Every process of the demo is on this host: spins capped (BENCHMARKS.md,
            // "Control-loop timing").
            "--shared-host".into(),
        ]
    };

    // The slave listens on loopback.
    let slave_ep = format!(
        "{}/127.0.0.1:{}",
        plan.proto,
        free_port(plan.transport != Transport::Tcp)?
    );
    let mut args = common("slave");
    args.extend(["--listen".into(), slave_ep.clone()]);
    if let Some(m) = &plan.args.run.model {
        args.extend(["--model".into(), m.display().to_string()]);
    }
    args.extend(rig("slave"));
    let slave = plan.start("slave", &plan.bins.slave, args)?;
    slave.wait_line("SLAVE READY ", Duration::from_secs(60))?;
    system.procs.push(slave);

    // netem between them: up = master → slave (T1), down = slave → master (T2).
    let t = &plan.cfg.teleop;
    let mut args: Vec<String> = vec![
        "--link".into(),
        // netem relays bytes: QUIC's datagrams go over its UDP relay.
        match plan.transport {
            Transport::Quic => format!(
                "udp/127.0.0.1:0=udp/{}",
                slave_ep.trim_start_matches("quic/")
            ),
            _ => format!("{}/127.0.0.1:0={slave_ep}", plan.proto),
        },
        "--control".into(),
        "127.0.0.1:0".into(),
        "--up-delay-ms".into(),
        format!("{}", t.t1_s * 1e3),
        "--down-delay-ms".into(),
        format!("{}", t.t2_s * 1e3),
        "--seed".into(),
        plan.seed(),
    ];
    if let Some(l) = plan.args.loss {
        args.extend(["--set".into(), format!("loss={l}")]);
    }
    for s in &plan.args.netem_set {
        args.extend(["--set".into(), s.clone()]);
    }
    let netem = plan.start("netem", &plan.bins.netem, args)?;
    let ready = netem.wait_line("NETEM READY ", Duration::from_secs(20))?;
    system.procs.push(netem);
    let netem_listen = ready["links"][0]["listen"]
        .as_str()
        .ok_or_else(|| CliError::failure(format!("netem READY line without a link: {ready}")))?;
    // The master dials netem's relay with the link's own protocol.
    let netem_ep = match plan.transport {
        Transport::Quic => netem_listen.replacen("udp/", "quic/", 1),
        _ => netem_listen.to_string(),
    };
    system.netem_control = ready["control"].as_str().unwrap_or_default().to_string();

    // The master connects to netem only (and with --view listens for the viewer, which in
    // peer mode hears each node's stream from that node).
    let mut args = common("master");
    args.extend([
        "--connect".into(),
        netem_ep.clone(),
        "--duration".into(),
        format!("{}", plan.opts.duration_s),
    ]);
    let master_ep = format!(
        "{}/127.0.0.1:{}",
        plan.proto,
        free_port(plan.transport != Transport::Tcp)?
    );
    if plan.args.view {
        args.extend(["--listen".into(), master_ep.clone()]);
    }
    args.extend(rig("master"));
    system
        .procs
        .push(plan.start("master", &plan.bins.master, args)?);
    if plan.args.view {
        let args = vec![
            "view".into(),
            "--config".into(),
            cfg_path.clone(),
            "--connect".into(),
            slave_ep.clone(),
            "--connect".into(),
            master_ep,
            "--ws".into(),
            plan.args.view_ws.clone(),
        ];
        let view = plan.start("view", &plan.bins.teleop, args)?;
        let ready = view.wait_line("VIEW READY ", Duration::from_secs(30))?;
        plan.say(format!(
            "demo: live in Foxglove at {} (Open connection → Foxglove WebSocket; layout config/foxglove-layout.json)",
            ready["ws"].as_str().unwrap_or_default()
        ));
        system.procs.push(view);
    }
    plan.say(format!(
        "demo: slave-node on {slave_ep}, netem {netem_ep} → {slave_ep} (T1 = {} s, T2 = {} s{}), master-node → {netem_ep}; run folder {}",
        t.t1_s,
        t.t2_s,
        plan.args.loss.map(|l| format!(", loss {:.1} %", l * 100.0)).unwrap_or_default(),
        plan.out.display()
    ));
    Ok(system)
}

/// The master's newest complete recorded row.
fn master_row(plan: &Plan) -> Option<MasterRecord> {
    let text = std::fs::read_to_string(plan.out.join("master.csv")).ok()?;
    last_complete_row(&text)
}

fn rtt_text(r: &MasterRecord, none: &str) -> String {
    if r.rtt_s.is_finite() {
        format!("{:.3} s", r.rtt_s)
    } else {
        none.into()
    }
}

fn mode_name(code: u8) -> &'static str {
    SlaveMode::from_code(code).map_or("?", SlaveMode::name)
}

/// Polls the master every 100 ms, printing `progress` every 3 s, until `done` says so or the
/// master exits (`Some(status)`); past the plan's deadline the master is stopped and it is an
/// error.
fn watch(
    plan: &Plan,
    system: &mut System,
    done: impl Fn(Option<&MasterRecord>) -> bool,
    progress: impl Fn(Option<&MasterRecord>) -> String,
) -> CliResult<Option<ExitStatus>> {
    let started = Instant::now();
    let mut last_progress = Instant::now();
    loop {
        let master = system.get("master")?;
        if let Some(status) = master.try_wait() {
            return Ok(Some(status));
        }
        if Instant::now() > plan.deadline {
            master.stop(Duration::from_secs(3));
            return Err(CliError::failure(format!(
                "master-node did not finish in time (see {})",
                master.log().display()
            )));
        }
        let row = master_row(plan);
        if let (Some((at, t1, t2)), Some(r)) = (plan.args.delay_step, row.as_ref()) {
            if !system.stepped && r.t_s >= at {
                system.stepped = true;
                step_delays(plan, system, t1, t2)?;
            }
        }
        if done(row.as_ref()) {
            return Ok(None);
        }
        if last_progress.elapsed() > Duration::from_secs(3) {
            last_progress = Instant::now();
            plan.say(format!(
                "demo: {:5.1} s  {}",
                started.elapsed().as_secs_f64(),
                progress(row.as_ref())
            ));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Step 3: until the master sees the slave engaged (or exits early).
pub fn wait_engaged(plan: &Plan, system: &mut System) -> CliResult {
    let engaged = SlaveMode::Engaged.code();
    watch(
        plan,
        system,
        |r| r.is_some_and(|r| r.slave_mode == engaged),
        |r| match r {
            Some(r) => format!(
                "waiting for the slave to engage (slave {}, round trip {})",
                mode_name(r.slave_mode),
                rtt_text(r, "not measured yet")
            ),
            None => "connecting".into(),
        },
    )?;
    Ok(())
}

/// Step 4: progress until the master has run the task for the duration and exited.
pub fn run(plan: &Plan, system: &mut System) -> CliResult<ExitStatus> {
    let d = plan.opts.duration_s;
    let status = watch(
        plan,
        system,
        |_| false,
        |r| match r {
            Some(r) => format!(
                "task {:.0}/{d:.0} s, slave {}, round trip {}",
                r.task_s,
                mode_name(r.slave_mode),
                rtt_text(r, "-")
            ),
            None => "connecting".into(),
        },
    )?;
    // `watch` with a `done` that is never true returns only when the master exited.
    status.ok_or_else(|| CliError::failure("master-node still running"))
}

/// What the processes reported on the way out.
pub struct Summaries {
    master: Value,
    slave: Value,
    netem: Value,
    /// `teleop view`'s summary (null without --view).
    view: Value,
    /// Each process's exit code (null: killed by a signal, or could not be reaped).
    exit_codes: Value,
}

/// Step 5: the master's summary, netem's statistics, then the others stopped in order (each
/// prints its summary on SIGTERM). A failed master is an error, after everything stopped.
pub fn stop(mut system: System, master_status: ExitStatus) -> CliResult<Summaries> {
    let line = |p: &Process, prefix: &str| {
        p.wait_line(prefix, Duration::from_secs(10))
            .unwrap_or(Value::Null)
    };
    let master = system
        .take("master")
        .ok_or_else(|| CliError::failure("no master"))?;
    let master_summary = line(&master, "MASTER SUMMARY ");
    let netem_stats = netem_stats(&system);
    let mut exit_codes = json!({"master": master_status.code()});
    let mut slave = system.take("slave");
    if let Some(s) = slave.as_mut() {
        exit_codes["slave"] = json!(s.stop(Duration::from_secs(10)).and_then(|st| st.code()));
    }
    let slave_summary = slave.map_or(Value::Null, |s| line(&s, "SLAVE SUMMARY "));
    let mut view = system.take("view");
    if let Some(v) = view.as_mut() {
        exit_codes["view"] = json!(v.stop(Duration::from_secs(10)).and_then(|st| st.code()));
    }
    let view_summary = view.map_or(Value::Null, |v| line(&v, "VIEW SUMMARY "));
    for name in ["netem", "plant-slave", "plant-master"] {
        if let Some(mut p) = system.take(name) {
            exit_codes[name] = json!(p.stop(Duration::from_secs(5)).and_then(|st| st.code()));
        }
    }
    if !master_status.success() {
        return Err(CliError::failure(format!(
            "master-node failed ({master_status}); see {}",
            master.log().display()
        )));
    }
    Ok(Summaries {
        master: master_summary,
        slave: slave_summary,
        netem: netem_stats,
        view: view_summary,
        exit_codes,
    })
}

/// `--delay-step`: netem's delays become T1, T2 from now on (`netem ctl … set`).
fn step_delays(plan: &Plan, system: &System, t1_s: f64, t2_s: f64) -> CliResult {
    let bin = bin_path("netem")?;
    let out = std::process::Command::new(bin)
        .args(["ctl", "--control", &system.netem_control, "set"])
        .arg(format!("up.delay_ms={}", t1_s * 1e3))
        .arg(format!("down.delay_ms={}", t2_s * 1e3))
        .output()
        .map_err(|e| CliError::failure(format!("netem ctl: {e}")))?;
    if !out.status.success() {
        return Err(CliError::failure(format!(
            "netem ctl set: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    plan.say(format!(
        "demo: delays stepped to T1 = {t1_s} s, T2 = {t2_s} s (netem)"
    ));
    Ok(())
}

/// netem's statistics through its control API (`netem ctl … stats`).
fn netem_stats(system: &System) -> Value {
    if system.netem_control.is_empty() {
        return Value::Null;
    }
    let Ok(bin) = bin_path("netem") else {
        return Value::Null;
    };
    std::process::Command::new(bin)
        .args(["ctl", "--control", &system.netem_control, "stats"])
        .output()
        .ok()
        .and_then(|o| serde_json::from_slice(&o.stdout).ok())
        .unwrap_or(Value::Null)
}

/// The recordings and what they measure.
pub struct Measured {
    slave: Vec<SlaveRecord>,
    master: Vec<MasterRecord>,
    metrics: Metrics,
    rtt_median_s: Option<f64>,
}

/// Step 6: the metrics of the nodes' recordings, and the round trip the master measured while
/// force feedback was on.
pub fn evaluate(plan: &Plan) -> CliResult<Measured> {
    let read = |name: &str| {
        let p = plan.out.join(name);
        std::fs::read_to_string(&p).map_err(|e| CliError::failure(format!("{}: {e}", p.display())))
    };
    let slave = parse_slave(&read("slave.csv")?)
        .map_err(|e| CliError::failure(format!("slave.csv: {e}")))?;
    let master = parse_master(&read("master.csv")?)
        .map_err(|e| CliError::failure(format!("master.csv: {e}")))?;
    let wall = plan
        .opts
        .scenario
        .has_contact()
        .then_some(plan.cfg.environment.contact_position_um);
    let metrics =
        sim::metrics_of_config(&plan.cfg, &slave, &master, wall, StabilityLimits::default());
    let rtt_median_s = median(master.iter().filter(|r| r.feedback >= 1.0).map(|r| r.rtt_s));
    Ok(Measured {
        slave,
        master,
        metrics,
        rtt_median_s,
    })
}

/// The simulator's run on the same scenario and delays, and the hysteresis loops of the
/// model the slave used.
pub struct Simulated {
    out: SimOutput,
    loops: super::sim::Loops,
}

/// Step 7: `teleop sim` on the same configuration.
pub fn compare(plan: &Plan) -> CliResult<Simulated> {
    let cfg = &plan.cfg;
    let (model, linear) = plan.args.run.models(cfg)?;
    let ff = FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear);
    let out = sim::run(cfg, ff, &plan.opts).map_err(CliError::bad_input)?;
    let loops = hysteresis_loops(&cfg.slave.stage, &model, &linear, plan.opts.seed);
    Ok(Simulated { out, loops })
}

/// Step 8: the figure, the JSON report and (without `--json`) the printed comparison.
pub fn report(plan: &Plan, s: &Summaries, m: &Measured, sim: &Simulated) -> Value {
    let t = &plan.cfg.teleop;
    let title = format!(
        "demo over {} through netem{}, T1 = {} s, T2 = {} s, kf = {}",
        plan.proto,
        if plan.args.driver == DemoDriver::Udp {
            ", plants over UDP"
        } else {
            ""
        },
        t.t1_s,
        t.t2_s,
        t.kf
    );
    let figure = plan.out.join("demo.png");
    let plotted = plot_run(
        &figure,
        &m.slave,
        &m.master,
        &sim.loops,
        &title,
        plan.cfg.stabilizer.kind.name(),
        &m.metrics,
    );
    let mut j = json!({
        "run_folder": plan.out.display().to_string(), "transport": plan.proto,
        "secure": plan.certs.as_ref().map(|d| d.display().to_string()),
        "scenario": plan.scenario, "t1_s": t.t1_s, "t2_s": t.t2_s, "kf": t.kf,
        "duration_s": plan.opts.duration_s, "loss": plan.args.loss,
        "injected_round_trip_s": t.t1_s + t.t2_s,
        "driver": match plan.args.driver { DemoDriver::Sim => "sim", DemoDriver::Udp => "udp" },
        "measured_round_trip_s": m.rtt_median_s,
        "master": s.master, "slave": s.slave, "netem": s.netem, "view": s.view,
        "exit_codes": s.exit_codes,
    });
    merge(&mut j, &m.metrics);
    let mut sj = json!({});
    merge(&mut sj, &sim.out.metrics);
    j["sim"] = sj;
    if plan.args.json {
        return j;
    }
    outln!(
        "{title}, {} s task (from the recordings):",
        plan.opts.duration_s
    );
    print_metrics(&m.metrics);
    outln!(
        "  round trip measured by the master: {} (injected T1+T2 = {:.3} s)",
        m.rtt_median_s
            .map_or("-".into(), |r| format!("{r:.4} s median")),
        t.t1_s + t.t2_s
    );
    for (who, summary) in [("master", &s.master), ("slave", &s.slave)] {
        let l = &summary["loop_timing"];
        if l.is_object() {
            outln!(
                "  {who} loop: {} ticks, lateness p50 {} us, p99 {} us, deadline misses {}",
                l["ticks"],
                l["p50_us"],
                l["p99_us"],
                l["deadline_misses"]
            );
        }
    }
    outln!("the simulator on the same scenario and delays (teleop sim):");
    print_metrics(&sim.out.metrics);
    match &plotted {
        Ok(()) => outln!(
            "recordings, logs and figures: {} (demo.png)",
            plan.out.display()
        ),
        Err(e) => outln!(
            "recordings and logs: {} (no figure: {})",
            plan.out.display(),
            e.message
        ),
    }
    j
}

/// What a demo writes into its folder, by name: what `--force` removes first, so a folder never
/// holds two runs' files (a failed run left its new log beside the old recordings).
fn is_run_file(name: &str) -> bool {
    const NAMES: [&str; 15] = [
        "master.csv",
        "slave.csv",
        "master.mcap",
        "slave.mcap",
        "run.mcap",
        "demo.png",
        "config.toml",
        "certs",
        "master.log",
        "slave.log",
        "netem.log",
        "plant-slave.log",
        "plant-master.log",
        "view.log",
        "view-client.log",
    ];
    NAMES.contains(&name)
}

/// Refuses an `--out` folder that holds files, or with `force` removes a previous run's.
fn clear_run_folder(out: &Path, force: bool) -> CliResult {
    let fail = |e: std::io::Error| CliError::bad_input(format!("--out {}: {e}", out.display()));
    let entries: Vec<_> = std::fs::read_dir(out)
        .map_err(fail)?
        .collect::<Result<_, _>>()
        .map_err(fail)?;
    if entries.is_empty() {
        return Ok(());
    }
    if !force {
        return Err(CliError::bad_input(format!(
            "--out {}: the folder holds files already (a previous run's?); give a new folder, or --force to replace a run's files there",
            out.display()
        )));
    }
    for e in entries {
        let name = e.file_name().to_string_lossy().into_owned();
        if !is_run_file(&name) {
            continue;
        }
        let path = e.path();
        let removed = if e.file_type().is_ok_and(|t| t.is_dir()) {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        removed.map_err(|e| CliError::bad_input(format!("{}: {e}", path.display())))?;
    }
    Ok(())
}

/// A run folder of its own under `parent`: `demo-<unix time>`, or `demo-<unix time>-N` when a
/// demo started in the same second has that one (`create_dir` decides, so two demos never
/// share a folder and overwrite each other's logs).
fn new_run_folder(parent: &Path) -> CliResult<PathBuf> {
    std::fs::create_dir_all(parent)
        .map_err(|e| CliError::bad_input(format!("{}: {e}", parent.display())))?;
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    for n in 1..=1000 {
        let name = match n {
            1 => format!("demo-{secs}"),
            _ => format!("demo-{secs}-{n}"),
        };
        let dir = parent.join(name);
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(CliError::bad_input(format!("{}: {e}", dir.display()))),
        }
    }
    Err(CliError::failure(format!(
        "{}: no free demo-{secs}-N folder in 1000 tries",
        parent.display()
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_out_folder_with_files_is_refused_or_with_force_cleared_of_a_runs_files() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path();
        clear_run_folder(out, false).unwrap(); // empty: fine
        std::fs::write(out.join("slave.csv"), "old").unwrap();
        std::fs::write(out.join("notes.txt"), "mine").unwrap();
        std::fs::write(out.join("mine.csv"), "mine").unwrap();
        std::fs::create_dir(out.join("certs")).unwrap();
        std::fs::write(out.join("certs").join("ca.pem"), "x").unwrap();
        let e = clear_run_folder(out, false).unwrap_err().to_string();
        assert!(
            e.contains("holds files already") && e.contains("--force"),
            "{e}"
        );
        assert!(
            out.join("slave.csv").exists(),
            "refused, and nothing removed"
        );
        clear_run_folder(out, true).unwrap();
        assert!(!out.join("slave.csv").exists() && !out.join("certs").exists());
        assert_eq!(
            std::fs::read_to_string(out.join("notes.txt")).unwrap(),
            "mine"
        );
        assert!(
            out.join("mine.csv").exists(),
            "only the names a demo writes go"
        );
    }

    #[test]
    fn demos_started_in_one_second_get_folders_of_their_own() {
        let d = tempfile::tempdir().unwrap();
        let parent = d.path().join("runs");
        let folders: Vec<PathBuf> = (0..3).map(|_| new_run_folder(&parent).unwrap()).collect();
        for (i, f) in folders.iter().enumerate() {
            assert!(f.is_dir(), "{f:?}");
            assert!(!folders[..i].contains(f), "{folders:?}");
        }
    }
}
