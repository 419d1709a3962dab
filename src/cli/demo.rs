//! `teleop demo`: the whole system on one host as separate OS processes — slave-node, netem
//! and master-node over real loopback sockets — with progress while it runs, a clean stop, and
//! the same metrics as `teleop sim` computed from the nodes' recordings (next to the simulator's
//! figures for the same scenario and delays), plus the measured round trip.

use std::io::{BufRead, BufReader};
use std::net::{TcpListener, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use clap::{Args, ValueEnum};
use serde_json::{json, Value};
use teleop_common::metrics::StabilityLimits;
use teleop_common::plant::Scenario;
use teleop_common::recording::{parse_master, parse_slave, MasterRecord, SlaveRecord};
use teleop_common::sim;

use super::io::{print_json, write_atomic, CliError, CliResult};
use super::sim::{hysteresis_loops, merge, plot_run, print_metrics, RunArgs};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Transport {
    Tcp,
    Udp,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DriverArg {
    /// Each node drives its built-in simulated plant in lockstep.
    Sim,
    /// Each node drives an external plant process over UDP (`teleop plant serve`): five
    /// processes in all.
    Udp,
}

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// The nodes' hardware driver.
    #[arg(long, value_enum, default_value_t = DriverArg::Sim)]
    pub driver: DriverArg,
    #[command(flatten)]
    pub run: RunArgs,
    /// Zenoh link between the nodes (both through netem).
    #[arg(long, value_enum, default_value_t = Transport::Tcp)]
    pub transport: Transport,
    /// Random packet loss injected by netem in both directions (UDP only), e.g. 0.05.
    #[arg(long)]
    pub loss: Option<f64>,
    /// Further netem settings KEY=VALUE (see `netem --help`), repeatable.
    #[arg(long = "netem-set")]
    pub netem_set: Vec<String>,
    /// Run folder for the recordings, logs and plots (default: runs/demo-<unix time>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

/// Child processes that are stopped (SIGTERM, then SIGKILL) however the demo ends.
struct Children(Vec<(String, Child)>);

impl Children {
    fn stop(&mut self, name: &str, grace: Duration) -> Option<std::process::ExitStatus> {
        let i = self.0.iter().position(|(n, _)| n == name)?;
        let (_, mut child) = self.0.remove(i);
        terminate(&mut child, grace)
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        for (_, child) in &mut self.0 {
            terminate(child, Duration::from_secs(3));
        }
    }
}

fn terminate(child: &mut Child, grace: Duration) -> Option<std::process::ExitStatus> {
    if let Ok(Some(s)) = child.try_wait() {
        return Some(s);
    }
    send_sigterm(child.id());
    let t0 = Instant::now();
    while t0.elapsed() < grace {
        if let Ok(Some(s)) = child.try_wait() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    child.wait().ok()
}

fn send_sigterm(pid: u32) {
    #[allow(unsafe_code)]
    // SAFETY: kill(2) with a pid of our own child and a valid signal number has no memory effects.
    unsafe {
        libc::kill(pid as libc::pid_t, libc::SIGTERM);
    }
}

/// Where the node binaries are: next to this executable (cargo puts them together), or
/// `TELEOP_BIN_DIR`.
pub fn bin_path(name: &str) -> CliResult<PathBuf> {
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

/// A free loopback port for `transport` (bound, read back, released).
pub fn free_port(transport: Transport) -> CliResult<u16> {
    let port = match transport {
        Transport::Tcp => TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()),
        Transport::Udp => UdpSocket::bind("127.0.0.1:0").and_then(|s| s.local_addr()),
    }
    .map_err(|e| CliError::failure(format!("no free port: {e}")))?
    .port();
    Ok(port)
}

/// Lines of a child's stdout, read on a thread so waiting never blocks on the pipe.
fn line_reader(stdout: ChildStdout) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

/// Waits for a line starting with `prefix` and returns the JSON after it.
fn wait_for(
    rx: &mpsc::Receiver<String>,
    prefix: &str,
    timeout: Duration,
    who: &str,
    log: &Path,
) -> CliResult<Value> {
    let deadline = Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) => {
                if let Some(rest) = line.strip_prefix(prefix) {
                    return serde_json::from_str(rest.trim()).map_err(|e| {
                        CliError::failure(format!("{who}: bad {prefix:?} line ({e}): {line}"))
                    });
                }
            }
            Err(_) => {
                return Err(CliError::failure(format!(
                    "{who} did not report {:?} within {:.0} s (see {})",
                    prefix.trim(),
                    timeout.as_secs_f64(),
                    log.display()
                )))
            }
        }
    }
}

fn spawn(bin: &Path, args: &[String], log: &Path) -> CliResult<Child> {
    let err = std::fs::File::create(log)
        .map_err(|e| CliError::failure(format!("{}: {e}", log.display())))?;
    Command::new(bin)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::from(err))
        .spawn()
        .map_err(|e| CliError::failure(format!("cannot start {}: {e}", bin.display())))
}

/// The last complete line of a CSV that is being written.
fn last_row(path: &Path) -> Option<MasterRecord> {
    let text = std::fs::read_to_string(path).ok()?;
    let mut lines = text.lines();
    let header = lines.next()?;
    let body: Vec<&str> = text.lines().skip(1).collect();
    let last = body.iter().rev().nth(1).or(body.last())?;
    parse_master(&format!("{header}\n{last}\n"))
        .ok()?
        .into_iter()
        .next()
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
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
    let cfg = a.run.config()?;
    let opts = a.run.options()?;
    if let Some(l) = a.loss {
        if !(0.0..=1.0).contains(&l) {
            return Err(CliError::bad_input(format!(
                "--loss {l}: a probability within [0, 1]"
            )));
        }
        if a.transport == Transport::Tcp {
            return Err(CliError::bad_input(
                "--loss applies to UDP only (TCP is a reliable byte stream); add --transport udp",
            ));
        }
    }
    let out = a.out.clone().unwrap_or_else(|| {
        let secs = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        PathBuf::from(format!("runs/demo-{secs}"))
    });
    std::fs::create_dir_all(&out)
        .map_err(|e| CliError::bad_input(format!("{}: {e}", out.display())))?;
    let cfg_path = out.join("config.toml");
    let cfg_text = toml::to_string(&cfg).map_err(|e| CliError::failure(format!("config: {e}")))?;
    write_atomic(&cfg_path, cfg_text.as_bytes())?;
    let say = |m: String| {
        if !a.json {
            println!("{m}");
        } else {
            eprintln!("{m}");
        }
    };
    let (slave_bin, master_bin, netem_bin) = (
        bin_path("slave-node")?,
        bin_path("master-node")?,
        bin_path("netem")?,
    );
    let proto = match a.transport {
        Transport::Tcp => "tcp",
        Transport::Udp => "udp",
    };
    let scenario = match opts.scenario {
        Scenario::FreeMotion => "free-motion",
        Scenario::Contact => "contact",
    };
    let seed = opts.seed.to_string();
    let mut children = Children(vec![]);

    // 0. With the udp driver, the two plants run as their own processes first.
    let mut rigs: Vec<(String, String)> = vec![];
    if a.driver == DriverArg::Udp {
        let teleop_bin = std::env::current_exe().map_err(|e| CliError::failure(e.to_string()))?;
        for role in ["slave", "master"] {
            let args: Vec<String> = vec![
                "plant".into(),
                "serve".into(),
                "--role".into(),
                role.into(),
                "--listen".into(),
                "127.0.0.1:0".into(),
                "--config".into(),
                cfg_path.display().to_string(),
                "--scenario".into(),
                scenario.into(),
                "--seed".into(),
                seed.clone(),
            ];
            let log = out.join(format!("plant-{role}.log"));
            let mut p = spawn(&teleop_bin, &args, &log)?;
            let lines = line_reader(
                p.stdout
                    .take()
                    .ok_or_else(|| CliError::failure("plant stdout"))?,
            );
            children.0.push((format!("plant-{role}"), p));
            let ready = wait_for(
                &lines,
                "PLANT READY ",
                Duration::from_secs(20),
                "teleop plant serve",
                &log,
            )?;
            let addr = ready["listen"].as_str().unwrap_or_default().to_string();
            rigs.push((role.to_string(), addr));
        }
    }
    let rig_args = |role: &str| -> Vec<String> {
        rigs.iter()
            .find(|(r, _)| r == role)
            .map(|(_, a)| {
                vec![
                    "--driver".to_string(),
                    "udp".to_string(),
                    "--rig".to_string(),
                    a.clone(),
                ]
            })
            .unwrap_or_default()
    };

    // 1. The slave listens on loopback.
    let slave_port = free_port(a.transport)?;
    let slave_ep = format!("{proto}/127.0.0.1:{slave_port}");
    let mut slave_args: Vec<String> = vec![
        "--config".into(),
        cfg_path.display().to_string(),
        "--listen".into(),
        slave_ep.clone(),
        "--record".into(),
        out.join("slave.csv").display().to_string(),
        "--scenario".into(),
        scenario.into(),
        "--seed".into(),
        seed.clone(),
    ];
    if let Some(m) = &a.run.model {
        slave_args.extend(["--model".into(), m.display().to_string()]);
    }
    slave_args.extend(rig_args("slave"));
    let slave_log = out.join("slave.log");
    let mut slave = spawn(&slave_bin, &slave_args, &slave_log)?;
    let slave_lines = line_reader(
        slave
            .stdout
            .take()
            .ok_or_else(|| CliError::failure("slave stdout"))?,
    );
    children.0.push(("slave".into(), slave));
    wait_for(
        &slave_lines,
        "SLAVE READY ",
        Duration::from_secs(60),
        "slave-node",
        &slave_log,
    )?;

    // 2. netem between them: up = master → slave (T1), down = slave → master (T2).
    let mut netem_args: Vec<String> = vec![
        "--link".into(),
        format!("{proto}/127.0.0.1:0={slave_ep}"),
        "--control".into(),
        "127.0.0.1:0".into(),
        "--up-delay-ms".into(),
        format!("{}", cfg.teleop.t1_s * 1e3),
        "--down-delay-ms".into(),
        format!("{}", cfg.teleop.t2_s * 1e3),
        "--seed".into(),
        seed.clone(),
    ];
    if let Some(l) = a.loss {
        netem_args.extend(["--set".into(), format!("loss={l}")]);
    }
    for s in &a.netem_set {
        netem_args.extend(["--set".into(), s.clone()]);
    }
    let netem_log = out.join("netem.log");
    let mut netem = spawn(&netem_bin, &netem_args, &netem_log)?;
    let netem_lines = line_reader(
        netem
            .stdout
            .take()
            .ok_or_else(|| CliError::failure("netem stdout"))?,
    );
    children.0.push(("netem".into(), netem));
    let ready = wait_for(
        &netem_lines,
        "NETEM READY ",
        Duration::from_secs(20),
        "netem",
        &netem_log,
    )?;
    let netem_ep = ready["links"][0]["listen"]
        .as_str()
        .ok_or_else(|| CliError::failure(format!("netem READY line without a link: {ready}")))?
        .to_string();
    let control = ready["control"].as_str().unwrap_or_default().to_string();

    // 3. The master connects to netem only.
    let mut master_args: Vec<String> = vec![
        "--config".into(),
        cfg_path.display().to_string(),
        "--connect".into(),
        netem_ep.clone(),
        "--record".into(),
        out.join("master.csv").display().to_string(),
        "--duration".into(),
        format!("{}", opts.duration_s),
        "--scenario".into(),
        scenario.into(),
        "--seed".into(),
        seed.clone(),
    ];
    master_args.extend(rig_args("master"));
    let master_log = out.join("master.log");
    let mut master = spawn(&master_bin, &master_args, &master_log)?;
    let master_lines = line_reader(
        master
            .stdout
            .take()
            .ok_or_else(|| CliError::failure("master stdout"))?,
    );
    say(format!(
        "demo: slave-node on {slave_ep}, netem {netem_ep} → {slave_ep} (T1 = {} s, T2 = {} s{}), master-node → {netem_ep}; run folder {}",
        cfg.teleop.t1_s,
        cfg.teleop.t2_s,
        a.loss.map(|l| format!(", loss {:.1} %", l * 100.0)).unwrap_or_default(),
        out.display()
    ));

    // 4. Progress until the master has run the task for the duration.
    let limit = Duration::from_secs_f64(
        opts.duration_s + 120.0 + 4.0 * (cfg.teleop.t1_s + cfg.teleop.t2_s),
    );
    let started = Instant::now();
    let mut last_progress = Instant::now();
    let master_status = loop {
        if let Ok(Some(status)) = master.try_wait() {
            break status;
        }
        if started.elapsed() > limit {
            let _ = terminate(&mut master, Duration::from_secs(3));
            return Err(CliError::failure(format!(
                "master-node did not finish within {:.0} s (see {})",
                limit.as_secs_f64(),
                master_log.display()
            )));
        }
        if last_progress.elapsed() > Duration::from_secs(3) {
            last_progress = Instant::now();
            let status = match last_row(&out.join("master.csv")) {
                Some(r) if r.task_s > 0.0 => format!(
                    "task {:.0}/{:.0} s, slave {}, round trip {}",
                    r.task_s,
                    opts.duration_s,
                    mode_name(r.slave_mode),
                    if r.rtt_s.is_finite() {
                        format!("{:.3} s", r.rtt_s)
                    } else {
                        "-".into()
                    }
                ),
                Some(r) => format!(
                    "waiting for the slave to engage (slave {}, round trip {})",
                    mode_name(r.slave_mode),
                    if r.rtt_s.is_finite() {
                        format!("{:.3} s", r.rtt_s)
                    } else {
                        "not measured yet".into()
                    }
                ),
                None => "connecting".into(),
            };
            say(format!(
                "demo: {:5.1} s  {status}",
                started.elapsed().as_secs_f64()
            ));
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let master_summary = drain_summary(&master_lines, "MASTER SUMMARY ");
    let netem_stats = netem_stats(&netem_bin, &control);
    children.stop("slave", Duration::from_secs(10));
    let slave_summary = drain_summary(&slave_lines, "SLAVE SUMMARY ");
    children.stop("netem", Duration::from_secs(5));
    children.stop("plant-slave", Duration::from_secs(5));
    children.stop("plant-master", Duration::from_secs(5));
    if !master_status.success() {
        return Err(CliError::failure(format!(
            "master-node failed ({master_status}); see {}",
            master_log.display()
        )));
    }

    // 5. Metrics from the recordings, and the simulator on the same scenario and delays.
    let read = |p: PathBuf| {
        std::fs::read_to_string(&p).map_err(|e| CliError::failure(format!("{}: {e}", p.display())))
    };
    let slave_rec: Vec<SlaveRecord> = parse_slave(&read(out.join("slave.csv"))?)
        .map_err(|e| CliError::failure(format!("slave.csv: {e}")))?;
    let master_rec: Vec<MasterRecord> = parse_master(&read(out.join("master.csv"))?)
        .map_err(|e| CliError::failure(format!("master.csv: {e}")))?;
    let wall = (opts.scenario == Scenario::Contact).then_some(cfg.environment.contact_position_um);
    let metrics = sim::metrics_of(&slave_rec, &master_rec, wall, StabilityLimits::default());
    let engaged_rtt: Vec<f64> = master_rec
        .iter()
        .filter(|r| r.feedback >= 1.0)
        .map(|r| r.rtt_s)
        .collect();
    let rtt_median_s = median(engaged_rtt);
    let (model, linear) = a.run.models(&cfg)?;
    let sim_out = sim::run(&cfg, sim::feedforward_for(&cfg, &model, &linear), &opts)
        .map_err(CliError::bad_input)?;
    let loops = hysteresis_loops(&cfg.slave.stage, &model, &linear, opts.seed);
    let title = format!(
        "demo over {proto} through netem{}, T1 = {} s, T2 = {} s, kf = {}",
        if a.driver == DriverArg::Udp {
            ", plants over UDP"
        } else {
            ""
        },
        cfg.teleop.t1_s,
        cfg.teleop.t2_s,
        cfg.teleop.kf
    );
    let plot = out.join("demo.png");
    let plot_result = plot_run(&plot, &slave_rec, &master_rec, &loops, &title);

    let mut j = json!({
        "run_folder": out.display().to_string(), "transport": proto, "scenario": scenario,
        "t1_s": cfg.teleop.t1_s, "t2_s": cfg.teleop.t2_s, "kf": cfg.teleop.kf, "duration_s": opts.duration_s,
        "loss": a.loss, "injected_round_trip_s": cfg.teleop.t1_s + cfg.teleop.t2_s,
        "driver": match a.driver { DriverArg::Sim => "sim", DriverArg::Udp => "udp" },
        "measured_round_trip_s": rtt_median_s,
        "master": master_summary, "slave": slave_summary, "netem": netem_stats,
    });
    merge(&mut j, &metrics);
    let mut sj = json!({});
    merge(&mut sj, &sim_out.metrics);
    j["sim"] = sj;
    if !a.json {
        println!("{title}, {} s task (from the recordings):", opts.duration_s);
        print_metrics(&metrics);
        println!(
            "  round trip measured by the master: {} (injected T1+T2 = {:.3} s)",
            rtt_median_s.map_or("-".into(), |r| format!("{r:.4} s median")),
            cfg.teleop.t1_s + cfg.teleop.t2_s
        );
        let lat = |s: &Value, who: &str| {
            let t = &s["loop_timing"];
            if t.is_object() {
                println!(
                    "  {who} loop: {} ticks, lateness p50 {} us, p99 {} us, deadline misses {}",
                    t["ticks"], t["p50_us"], t["p99_us"], t["deadline_misses"]
                );
            }
        };
        lat(&j["master"], "master");
        lat(&j["slave"], "slave");
        println!("the simulator on the same scenario and delays (teleop sim):");
        print_metrics(&sim_out.metrics);
        match &plot_result {
            Ok(()) => println!("recordings, logs and figures: {} (demo.png)", out.display()),
            Err(e) => println!(
                "recordings and logs: {} (no figure: {})",
                out.display(),
                e.message
            ),
        }
    }
    Ok(j)
}

fn mode_name(code: u8) -> &'static str {
    match code {
        0 => "waiting",
        1 => "aligning",
        2 => "engaged",
        3 => "safe",
        _ => "?",
    }
}

/// The summary line a node prints at exit (waits briefly for it).
fn drain_summary(rx: &mpsc::Receiver<String>, prefix: &str) -> Value {
    let deadline = Instant::now() + Duration::from_secs(10);
    while let Ok(line) = rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
        if let Some(rest) = line.strip_prefix(prefix) {
            return serde_json::from_str(rest.trim()).unwrap_or(Value::Null);
        }
    }
    Value::Null
}

/// netem's statistics through its control API (`netem ctl … stats`).
fn netem_stats(bin: &Path, control: &str) -> Value {
    if control.is_empty() {
        return Value::Null;
    }
    Command::new(bin)
        .args(["ctl", "--control", control, "stats"])
        .output()
        .ok()
        .and_then(|o| serde_json::from_slice(&o.stdout).ok())
        .unwrap_or(Value::Null)
}
