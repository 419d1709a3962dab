//! Step 2 and step 5 of the demo: the processes started in order (the plants with `--driver
//! udp`, the slave, netem between them, the master, the view), each waited for until it
//! announces READY; and stopped in order at the end, each printing its summary.

use std::process::ExitStatus;
use std::time::Duration;

use serde_json::{json, Value};
use teleop_common::exit::{CliError, CliResult};
use teleop_link::launch::{free_port, Process};

use super::plan::Plan;
use super::{DemoDriver, Transport};

/// The running processes, stopped (SIGTERM, then SIGKILL) however the demo ends.
pub struct System {
    /// In start order: the plants (udp driver), slave, netem, master.
    procs: Vec<Process>,
    netem_control: String,
    /// `--delay-step` was applied to netem.
    pub stepped: bool,
}

impl System {
    pub fn get(&mut self, name: &str) -> CliResult<&mut Process> {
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
            let p = plan.start(&format!("plant-{role}"), "plant", args)?;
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
    // A slave calibration's nominal plant is in the run's config already; its hysteresis model
    // comes with the file, as the simulator's comparison run takes it.
    if let Some((p, _)) = plan.args.run.calibrations()?.1 {
        args.extend(["--calibration".into(), p.display().to_string()]);
    }
    args.extend(rig("slave"));
    plan.progress("starting slave-node (it identifies its stage's hysteresis model first)");
    let slave = plan.start("slave", "slave-node", args)?;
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
    let netem = plan.start("netem", "netem", args)?;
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
        .push(plan.start("master", "master-node", args)?);
    if plan.args.view {
        let args = vec![
            "--config".into(),
            cfg_path.clone(),
            "--connect".into(),
            slave_ep.clone(),
            "--connect".into(),
            master_ep,
            "--ws".into(),
            plan.args.ws.clone(),
        ];
        let view = plan.start("view", "view", args)?;
        let ready = view.wait_line("VIEW READY ", Duration::from_secs(30))?;
        plan.progress(format_args!(
            "live in Foxglove at {} (Open connection → Foxglove WebSocket; layout config/foxglove-layout.json)",
            ready["ws"].as_str().unwrap_or_default()
        ));
        system.procs.push(view);
    }
    plan.progress(format_args!(
        "slave-node on {slave_ep}, netem {netem_ep} → {slave_ep} (T1 = {} s, T2 = {} s{}), master-node → {netem_ep}; run folder {}",
        t.t1_s,
        t.t2_s,
        plan.args.loss.map(|l| format!(", loss {:.1} %", l * 100.0)).unwrap_or_default(),
        plan.out.display()
    ));
    Ok(system)
}

/// What the processes reported on the way out.
pub struct Summaries {
    pub master: Value,
    pub slave: Value,
    pub netem: Value,
    /// `teleop view`'s summary (null without --view).
    pub view: Value,
    /// Each process's exit code (null: killed by a signal, or could not be reaped).
    pub exit_codes: Value,
}

/// Step 5: the master's summary, netem's statistics, then the others stopped in order (each
/// prints its summary on SIGTERM). A failed master is an error, after everything stopped.
pub fn stop(plan: &Plan, mut system: System, master_status: ExitStatus) -> CliResult<Summaries> {
    let line = |p: &Process, prefix: &str| {
        p.wait_line(prefix, Duration::from_secs(10))
            .unwrap_or(Value::Null)
    };
    let master = system
        .take("master")
        .ok_or_else(|| CliError::failure("no master"))?;
    let master_summary = line(&master, "MASTER SUMMARY ");
    plan.progress("task done: stopping slave-node (its voltage ramps down) and netem");
    let netem_stats = netem_stats(plan, &system);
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
pub fn step_delays(plan: &Plan, system: &System, t1_s: f64, t2_s: f64) -> CliResult {
    let args = [
        "ctl".to_string(),
        "--control".into(),
        system.netem_control.clone(),
        "set".into(),
        format!("up.delay_ms={}", t1_s * 1e3),
        format!("down.delay_ms={}", t2_s * 1e3),
    ];
    let out = plan.output("netem", &args)?;
    if !out.status.success() {
        return Err(CliError::failure(format!(
            "netem ctl set: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    plan.progress(format_args!(
        "delays stepped to T1 = {t1_s} s, T2 = {t2_s} s (netem)"
    ));
    Ok(())
}

/// netem's statistics through its control API (`netem ctl … stats`).
fn netem_stats(plan: &Plan, system: &System) -> Value {
    if system.netem_control.is_empty() {
        return Value::Null;
    }
    let args = [
        "ctl".to_string(),
        "--control".into(),
        system.netem_control.clone(),
        "stats".into(),
    ];
    plan.output("netem", &args)
        .ok()
        .and_then(|o| serde_json::from_slice(&o.stdout).ok())
        .unwrap_or(Value::Null)
}
