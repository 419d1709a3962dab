//! The `netem` command line: run the proxy, or `netem ctl` a running one.

use std::ffi::OsString;
use std::io::Write;
use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use serde_json::{json, Value};
use teleop_common::exit::{self, CliError, CliResult};

use crate::control::{Client, ClientError};
use crate::endpoint::{LinkSpec, Proto};
use crate::settings::{self, LinkKinds, Settings, SettingsError, KEYS_HELP};
use crate::{Config, StartError};

/// Default control API address (same port as toxiproxy's API).
pub const DEFAULT_CONTROL: &str = "127.0.0.1:8474";

const ABOUT: &str = "User-space network impairment proxy for TCP and UDP links";

const LONG_ABOUT: &str = "\
User-space network impairment proxy for TCP and UDP links.

Each --link listens on LISTEN and forwards every client to UPSTREAM.
Directions: `up` = client -> upstream, `down` = upstream -> client.
(In the teleop demo the master connects to netem and netem forwards to the
slave's listener, so up = master->slave (T1) and down = slave->master (T2).)

Once all listeners are bound, one line `NETEM READY {json}` with the actual
addresses is printed on stdout; logs go to stderr (RUST_LOG respected).
Settings start from --settings FILE (TOML, same schema as the JSON API), then
--set KEY=VALUE in order, then the --*delay-ms shortcuts, and can be changed
at runtime over HTTP (GET/PATCH /settings, GET /stats) or with `netem ctl`.

UDP: per datagram delay, jitter, loss, Gilbert-Elliott loss, duplication,
reordering, rate limit (queue overflow drops) and partition (drops).
TCP: a byte stream, so only delay, order-preserving jitter, rate limit
(back-pressure) and partition (data held until healed) apply; loss,
duplicate, reorder and ge_* are rejected when all links are TCP.";

#[derive(Parser, Debug)]
#[command(
    name = "netem",
    version,
    about = ABOUT,
    long_about = LONG_ABOUT,
    after_help = KEYS_HELP,
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Query or change a running netem through its HTTP control API.
    #[command(after_help = KEYS_HELP)]
    Ctl(CtlArgs),
}

#[derive(Args, Debug)]
struct RunArgs {
    /// Proxied link `[NAME@]LISTEN=UPSTREAM`, both `tcp/HOST:PORT` or both
    /// `udp/HOST:PORT`, e.g. `t1@tcp/127.0.0.1:7000=tcp/127.0.0.1:7447`
    /// (LISTEN port 0 = any free port). Repeatable. Default names link0, link1, …
    #[arg(long = "link", value_name = "SPEC")]
    links: Vec<String>,

    /// HTTP control API address HOST:PORT (port 0 = any free port; `off` = none).
    #[arg(long, value_name = "ADDR", default_value = DEFAULT_CONTROL)]
    control: String,

    /// TOML settings file (same schema as GET /settings).
    #[arg(long, value_name = "FILE")]
    settings: Option<PathBuf>,

    /// Set a setting, e.g. `--set up.delay_ms=5 --set jitter_ms=0.5` (see keys below). Repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE", allow_hyphen_values = true)]
    sets: Vec<String>,

    /// Shortcut for --set delay_ms=MS: one-way delay of both directions, ms.
    #[arg(long, value_name = "MS", allow_negative_numbers = true)]
    delay_ms: Option<f64>,

    /// Shortcut for --set up.delay_ms=MS: client->upstream delay, ms.
    #[arg(long, value_name = "MS", allow_negative_numbers = true)]
    up_delay_ms: Option<f64>,

    /// Shortcut for --set down.delay_ms=MS: upstream->client delay, ms.
    #[arg(long, value_name = "MS", allow_negative_numbers = true)]
    down_delay_ms: Option<f64>,

    /// Seed of the impairment RNGs (reproducible decisions); random if omitted.
    #[arg(long, value_name = "N")]
    seed: Option<u64>,

    /// Busy-wait the last US microseconds before each release (0..=1000, µs).
    #[arg(long, value_name = "US", default_value_t = 50)]
    spin_us: u64,

    /// Run the release threads with SCHED_FIFO priority P (1..=99) so that a
    /// busy CPU does not delay releases (needs root/CAP_SYS_NICE; warns if denied).
    #[arg(long, value_name = "P", value_parser = clap::value_parser!(i32).range(1..=99))]
    rt_priority: Option<i32>,
}

#[derive(Args, Debug)]
struct CtlArgs {
    /// Control API address HOST:PORT of the running netem.
    #[arg(long, value_name = "ADDR", env = "NETEM_CONTROL", default_value = DEFAULT_CONTROL)]
    control: String,
    #[command(subcommand)]
    action: CtlAction,
}

#[derive(Subcommand, Debug)]
enum CtlAction {
    /// Print the current settings (JSON).
    Get,
    /// Change settings atomically, e.g. `set up.delay_ms=5 down.delay_ms=20 jitter_ms=1`.
    Set {
        #[arg(value_name = "KEY=VALUE", required = true, allow_hyphen_values = true)]
        assignments: Vec<String>,
    },
    /// Print per-link, per-direction statistics (JSON; delays in µs).
    Stats,
    /// Reset all settings to defaults (no impairment).
    Reset,
    /// Reset the statistics counters.
    ResetStats,
}

/// Entry point of the `netem` binary.
pub fn main() -> ExitCode {
    main_with_args(std::env::args_os())
}

/// Like [`main`] with explicit arguments (the first is the program name).
pub fn main_with_args<I, T>(args: I) -> ExitCode
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    ExitCode::from(exit_code_with_args(args))
}

/// Like [`main_with_args`], returning the numeric exit status
/// (0 ok, 1 runtime failure, 2 bad arguments or values).
pub fn exit_code_with_args<I, T>(args: I) -> u8
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let cli: Cli = match exit::parse_args("netem", args) {
        Ok(c) => c,
        Err(code) => return code,
    };
    let result = match cli.cmd {
        Some(Cmd::Ctl(c)) => ctl(c),
        None => run(cli.run),
    };
    exit::report("netem", result)
}

/// Builds the proxy config from the run flags (errors name the flag/key).
fn build_config(a: &RunArgs) -> Result<Config, SettingsError> {
    if a.links.is_empty() {
        return Err(SettingsError::new(
            "--link",
            "at least one --link LISTEN=UPSTREAM is required (see --help)",
        ));
    }
    let mut links = Vec::new();
    for (i, s) in a.links.iter().enumerate() {
        let l = LinkSpec::parse(s, &format!("link{i}"))
            .map_err(|e| SettingsError::new("--link", e.0))?;
        if links.iter().any(|o: &LinkSpec| o.name == l.name) {
            return Err(SettingsError::new(
                "--link",
                format!("duplicate link name {:?}", l.name),
            ));
        }
        links.push(l);
    }
    let control = if a.control == "off" {
        None
    } else {
        let addr: Option<SocketAddr> = a
            .control
            .to_socket_addrs()
            .ok()
            .and_then(|mut it| it.next());
        Some(addr.ok_or_else(|| {
            SettingsError::new(
                "--control",
                format!("{:?} is not HOST:PORT (or `off`)", a.control),
            )
        })?)
    };
    if a.spin_us > 1000 {
        return Err(SettingsError::new(
            "--spin-us",
            format!("{} out of range 0..=1000 µs", a.spin_us),
        ));
    }
    let kinds = LinkKinds {
        tcp: links.iter().any(|l| l.proto() == Proto::Tcp),
        udp: links.iter().any(|l| l.proto() == Proto::Udp),
    };
    let delays = [a.delay_ms, a.up_delay_ms, a.down_delay_ms];
    let settings = run_settings(a.settings.as_deref(), &a.sets, delays, kinds)?;
    Ok(Config {
        links,
        control,
        settings,
        seed: a.seed,
        spin: Duration::from_micros(a.spin_us),
        rt_priority: a.rt_priority,
    })
}

/// The settings a run starts with, checked for the kinds of link it relays: `--settings FILE`,
/// then each `--set` in order, then `--delay-ms`, `--up-delay-ms`, `--down-delay-ms`. `teleop
/// demo` checks the flags it will start netem with through this, before starting anything.
pub fn run_settings(
    settings_file: Option<&std::path::Path>,
    sets: &[String],
    [delay_ms, up_delay_ms, down_delay_ms]: [Option<f64>; 3],
    kinds: LinkKinds,
) -> Result<Settings, SettingsError> {
    let mut patch = match settings_file {
        Some(f) => settings::load_toml_patch(f)?,
        None => json!({}),
    };
    // Each source's values checked on their own, so one a later flag replaces is still named.
    Settings::default().patched(&patch)?.validate_ranges()?;
    for s in sets {
        let assignment = settings::parse_assignment(s)?;
        Settings::default()
            .patched(&assignment)?
            .validate_ranges()?;
        settings::merge(&mut patch, &assignment);
    }
    for (flag, dirs, v) in [
        ("--delay-ms", &["up", "down"][..], delay_ms),
        ("--up-delay-ms", &["up"][..], up_delay_ms),
        ("--down-delay-ms", &["down"][..], down_delay_ms),
    ] {
        let Some(v) = v else { continue };
        if !(v.is_finite() && (0.0..=60_000.0).contains(&v)) {
            return Err(SettingsError::new(
                format!("{flag} {v}"),
                "delay must be in [0, 60000] ms",
            ));
        }
        for d in dirs {
            settings::merge(&mut patch, &json!({ *d: { "delay_ms": v } }));
        }
    }
    let settings = Settings::default().patched(&patch)?;
    settings.validate(kinds)?;
    Ok(settings)
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}

fn run(a: RunArgs) -> CliResult {
    init_logging();
    let config = build_config(&a).map_err(CliError::bad_input)?;
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // A second signal while shutting down exits at once.
        let r = signal_hook::flag::register_conditional_shutdown(sig, 130, stop.clone())
            .and_then(|_| signal_hook::flag::register(sig, stop.clone()));
        r.map_err(|e| CliError::failure(format!("cannot install signal handler: {e}")))?;
    }
    let r = crate::run(config, &stop, |ready| {
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{}", ready.line());
        let _ = out.flush();
    });
    match r {
        Ok(stats) => {
            tracing::info!("shutting down");
            eprintln!(
                "netem: final stats {}",
                serde_json::to_string(&stats).unwrap_or_default()
            );
            Ok(())
        }
        Err(StartError::Settings(e)) => Err(CliError::bad_input(e)),
        Err(StartError::Io(e)) => Err(CliError::failure(e)),
    }
}

fn print_json(v: &Value) {
    teleop_common::exit::print_line(format_args!(
        "{}",
        serde_json::to_string_pretty(v).unwrap_or_default()
    ));
}

fn ctl(c: CtlArgs) -> CliResult {
    let client = Client::new(&c.control);
    let r = match c.action {
        CtlAction::Get => client.request("GET", "/settings", None),
        CtlAction::Stats => client.request("GET", "/stats", None),
        CtlAction::Reset => client.request("DELETE", "/settings", None),
        CtlAction::ResetStats => client.request("DELETE", "/stats", None),
        CtlAction::Set { assignments } => {
            let mut patch = json!({});
            for s in &assignments {
                let p = settings::parse_assignment(s).map_err(CliError::bad_input)?;
                settings::merge(&mut patch, &p);
            }
            client.request("PATCH", "/settings", Some(&patch))
        }
    };
    match r {
        Ok(v) => {
            if let Some(w) = v.get("warnings").and_then(Value::as_array) {
                for w in w.iter().filter_map(Value::as_str) {
                    eprintln!("netem: warning: {w}");
                }
            }
            print_json(v.get("settings").unwrap_or(&v));
            Ok(())
        }
        Err(ClientError::Rejected { msg, .. }) => Err(CliError::bad_input(msg)),
        Err(e) => Err(CliError::failure(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(args: &[&str]) -> Result<Config, SettingsError> {
        let mut v = vec!["netem"];
        v.extend_from_slice(args);
        let cli = Cli::try_parse_from(v).expect("clap parse");
        build_config(&cli.run)
    }

    const L: &str = "--link=tcp/127.0.0.1:0=tcp/127.0.0.1:9";

    #[test]
    fn flags_build_settings_in_order() {
        let c = cfg(&[
            L,
            "--set",
            "delay_ms=3",
            "--down-delay-ms",
            "7",
            "--seed",
            "5",
        ])
        .unwrap();
        assert_eq!(c.settings.up.delay_ms, 3.0);
        assert_eq!(c.settings.down.delay_ms, 7.0);
        assert_eq!(c.seed, Some(5));
        assert_eq!(c.control, Some(DEFAULT_CONTROL.parse().unwrap()));
        let c = cfg(&[L, "--control", "off"]).unwrap();
        assert!(c.control.is_none());
    }

    #[test]
    fn bad_values_name_the_flag_or_key() {
        let e = cfg(&[L, "--delay-ms", "-5"]).unwrap_err();
        assert!(e.to_string().contains("--delay-ms -5"), "{e}");
        let e = cfg(&[L, "--set", "up.loss=2"]).unwrap_err();
        assert!(e.to_string().starts_with("up.loss"), "{e}");
        let e = cfg(&[L, "--set", "bogus=1"]).unwrap_err();
        assert!(e.to_string().starts_with("bogus"), "{e}");
        // A bad value is named even where a later shortcut replaces it, and JSON's missing
        // NaN does not turn it into the default.
        for v in ["nan", "inf", "1e300"] {
            let set = format!("up.delay_ms={v}");
            let e = cfg(&[L, "--up-delay-ms", "800", "--set", &set]).unwrap_err();
            assert!(e.to_string().starts_with("up.delay_ms"), "{v}: {e}");
        }
        let dir = tempfile::tempdir().unwrap();
        for (text, key) in [
            ("[up]\ndelay_ms = nan\n", "up.delay_ms"),
            ("[both]\njitter_ms = inf\n", "both.jitter_ms"),
            ("[down]\ndelay_ms = 1e300\n", "down.delay_ms"),
        ] {
            let f = dir.path().join("s.toml");
            std::fs::write(&f, text).unwrap();
            let path = f.display().to_string();
            let e = cfg(&[L, "--settings", &path, "--delay-ms", "5"]).unwrap_err();
            assert!(e.to_string().starts_with(key), "{text}: {e}");
        }
        let e = cfg(&["--link", "tcp/127.0.0.1=tcp/127.0.0.1:1"]).unwrap_err();
        assert!(e.to_string().starts_with("--link"), "{e}");
        let e = cfg(&[]).unwrap_err();
        assert_eq!(e.key, "--link");
        // Loss on a TCP-only proxy is rejected, not silently ignored.
        let e = cfg(&[L, "--set", "loss=0.1"]).unwrap_err();
        assert!(e.msg.contains("UDP"), "{e}");
        let e = cfg(&[L, "--control", "nonsense"]).unwrap_err();
        assert_eq!(e.key, "--control");
    }

    #[test]
    fn usage_errors_exit_2() {
        assert_eq!(exit_code_with_args(["netem", "--seed", "x"]), 2);
        assert_eq!(exit_code_with_args(["netem", "--delay-ms", "-1", L]), 2);
        assert_eq!(exit_code_with_args(["netem", "ctl", "set", "nope=1"]), 2);
        assert_eq!(
            main_with_args(["netem", "--spin-us", "5000", L]),
            ExitCode::from(2)
        );
    }
}
