//! Step 1 of the demo: what will run, checked before anything starts (what a child would
//! refuse is refused here), with the run folder and its configuration written.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use teleop_common::config::Config;
use teleop_common::exit::{CliError, CliResult};
use teleop_common::sim::SimOptions;
use teleop_link::launch::{Launch, Process};

use super::super::io::write_atomic;
use super::folder::{clear_run_folder, new_run_folder};
use super::{DemoArgs, Transport};

/// Step 1: what will run, checked before anything starts.
pub struct Plan<'a> {
    pub args: &'a DemoArgs,
    pub cfg: Config,
    pub opts: SimOptions,
    pub out: PathBuf,
    pub cfg_path: PathBuf,
    pub transport: Transport,
    /// The pair's certificate folder (secure link), in the run folder.
    pub certs: Option<PathBuf>,
    pub proto: &'static str,
    pub scenario: &'static str,
    /// This executable: every process of the demo is it (`teleop slave-node …`).
    exe: PathBuf,
    /// When the demo started: the one clock of its progress lines.
    pub started: Instant,
    /// The master must have finished the task by then.
    pub deadline: Instant,
}

impl<'a> Plan<'a> {
    pub fn new(a: &'a DemoArgs) -> CliResult<Plan<'a>> {
        let mut cfg = a.run.config()?;
        let mut opts = a.run.options()?;
        // The simulator's comparison run steps at the same time of its clock.
        opts.delay_step = super::super::sim::delay_step_within(a.delay_step, opts.duration_s)?;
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
        super::super::view::ws_address("--ws", &a.ws)?;
        let out = match &a.output {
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
        let exe = std::env::current_exe()
            .map_err(|e| CliError::failure(format!("cannot locate the teleop executable: {e}")))?;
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
            exe,
            started: Instant::now(),
            deadline,
        })
    }

    /// A progress line: on stdout, or on stderr when stdout carries the JSON.
    pub fn say(&self, m: String) {
        if self.args.json {
            eprintln!("{m}");
        } else {
            outln!("{m}");
        }
    }

    /// A progress line on the demo's one clock: `demo:  12.3 s  what`.
    pub fn progress(&self, what: impl std::fmt::Display) {
        self.say(format!(
            "demo: {:5.1} s  {what}",
            self.started.elapsed().as_secs_f64()
        ));
    }

    pub fn seed(&self) -> String {
        self.opts.seed.to_string()
    }

    /// Starts `teleop COMMAND ARGS…` as `name`, its stderr in the run folder's `name.log`.
    pub fn start(&self, name: &str, command: &str, args: Vec<String>) -> CliResult<Process> {
        Launch::new(&self.exe)
            .args(std::iter::once(command.to_string()).chain(args))
            .start(name, self.out.join(format!("{name}.log")))
    }

    /// Runs `teleop COMMAND ARGS…` to its end (`netem ctl`), for its output.
    pub fn output(&self, command: &str, args: &[String]) -> CliResult<std::process::Output> {
        std::process::Command::new(&self.exe)
            .arg(command)
            .args(args)
            .output()
            .map_err(|e| CliError::failure(format!("teleop {command}: {e}")))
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
