//! Every command block of README.md and docs/*.md, run as a user copies it, on loopback: the
//! commands a user copies are the commands that are tested.
//!
//! A ```sh block is a list of commands. The rules that turn a page written for a lab into a run
//! on this one machine:
//! - `10.0.0.N` becomes `127.0.0.N` (each host its own loopback address);
//! - `--duration X` becomes at most [`SHORT_S`] s, and a `demo` without one gets it;
//! - `teleop`, `slave-node`, `master-node`, `netem`, `target/release/NAME` and `cargo run
//!   --release -- ARGS` are the binaries of this build; `cargo build`, `cargo test` (this very
//!   test's command) and `pip install` lines are skipped;
//! - the nodes get `--shared-host`, as `teleop demo` gives them: one machine for every host;
//! - a line ending in `&`, a node, `teleop router`, `teleop plant serve`, `teleop view`, `netem`
//!   (not `netem ctl`) and `examples/rig_toy.py` are services: started in the background and
//!   waited for until they announce READY; the other commands run in the foreground and must
//!   exit 0;
//! - services run until the end of their `##` section (so a layout's hosts can be shown in
//!   blocks of their own); a service with `--duration` must then have exited 0 by itself, one
//!   without it is stopped with SIGTERM and must exit 0;
//! - the blocks of one file share a working folder, in which `config/`, `examples/`, `tests/`
//!   and `target/release/` are the repository's.

use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::util::{bin, heavy, log_tail, Process};

/// The longest `--duration` a documented command runs for here (s).
const SHORT_S: f64 = 4.0;

/// How long a foreground command may take (a calibration takes about 30 s on a loaded host).
const FOREGROUND_LIMIT: Duration = Duration::from_secs(240);

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The pages whose blocks are run: README.md and docs/*.md.
fn pages() -> Vec<PathBuf> {
    let mut pages = vec![root().join("README.md")];
    if let Ok(dir) = std::fs::read_dir(root().join("docs")) {
        let mut docs: Vec<PathBuf> = dir
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "md"))
            .collect();
        docs.sort();
        pages.extend(docs);
    }
    pages
}

/// One command of a block, as written (after joining continued lines), and where.
#[derive(Debug, Clone)]
struct Written {
    line: usize,
    text: String,
}

/// A ```sh block: the `##` section it is in and its commands.
#[derive(Debug)]
struct Block {
    section: String,
    commands: Vec<Written>,
}

/// The ```sh blocks of a page, in order.
fn blocks(text: &str) -> Vec<Block> {
    let mut out = vec![];
    let mut section = String::new();
    let mut current: Option<Block> = None;
    let mut pending: Option<Written> = None;
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        if let Some(b) = current.as_mut() {
            if line.trim_start().starts_with("```") {
                out.push(current.take().unwrap());
                continue;
            }
            let joined = match pending.take() {
                Some(mut p) => {
                    p.text.push(' ');
                    p.text.push_str(line.trim());
                    p
                }
                None => Written {
                    line: n,
                    text: line.trim().to_string(),
                },
            };
            if let Some(stripped) = joined.text.strip_suffix('\\') {
                pending = Some(Written {
                    line: joined.line,
                    text: stripped.trim_end().to_string(),
                });
            } else if !strip_comment(&joined.text).trim().is_empty() {
                b.commands.push(joined);
            }
            continue;
        }
        if let Some(h) = line.strip_prefix("## ") {
            section = h.trim().to_string();
        } else if line.trim_start().starts_with("```sh") {
            current = Some(Block {
                section: section.clone(),
                commands: vec![],
            });
        }
    }
    assert!(current.is_none(), "a ```sh block is not closed");
    out
}

/// The command without a trailing `# comment` (a `#` that starts a word, outside quotes).
fn strip_comment(s: &str) -> &str {
    let mut quote = None;
    let mut prev_space = true;
    for (i, c) in s.char_indices() {
        match (quote, c) {
            (None, '\'' | '"') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            (None, '#') if prev_space => return &s[..i],
            _ => {}
        }
        prev_space = c.is_whitespace();
    }
    s
}

/// Shell words, with single and double quotes (no expansions: the pages use none).
fn words(s: &str) -> Vec<String> {
    let mut out = vec![];
    let mut word = String::new();
    let mut quote = None;
    let mut in_word = false;
    for c in s.chars() {
        match (quote, c) {
            (None, '\'' | '"') => {
                quote = Some(c);
                in_word = true;
            }
            (Some(q), c) if c == q => quote = None,
            (None, c) if c.is_whitespace() => {
                if in_word {
                    out.push(std::mem::take(&mut word));
                    in_word = false;
                }
            }
            (_, c) => {
                word.push(c);
                in_word = true;
            }
        }
    }
    if in_word {
        out.push(word);
    }
    out
}

/// What one documented command becomes here.
#[derive(Debug, PartialEq)]
enum Plan {
    /// Not run here, with the reason.
    Skip(&'static str),
    /// `program args…`; a service runs in the background and announces `ready` (a READY line's
    /// prefix; `None`: nothing to wait for).
    Run {
        program: PathBuf,
        args: Vec<String>,
        service: bool,
        ready: Option<String>,
        has_duration: bool,
    },
}

/// The loopback form of a documented command (the rules of this file's head).
fn plan(text: &str) -> Result<Plan, String> {
    let mut w = words(strip_comment(text));
    let background = w.last().is_some_and(|l| l == "&");
    if background {
        w.pop();
    }
    let Some(first) = w.first().cloned() else {
        return Err("an empty command".into());
    };
    let mut args: Vec<String> = w[1..].iter().map(|a| loopback_addresses(a)).collect();
    let program_name = first.rsplit('/').next().unwrap_or(&first).to_string();
    let (program, mut args) = match program_name.as_str() {
        "cargo" => match args.first().map(String::as_str) {
            Some("build") => return Ok(Plan::Skip("built already")),
            Some("test") => return Ok(Plan::Skip("the test command itself")),
            Some("run") => {
                let sep = args
                    .iter()
                    .position(|a| a == "--")
                    .ok_or("cargo run without `--`")?;
                (bin("teleop"), args.split_off(sep + 1))
            }
            _ => return Err(format!("cargo {args:?}: not a command the pages may show")),
        },
        "pip" | "pip3" => return Ok(Plan::Skip("the Python packages .ci/run installs")),
        "python3" if args.first().is_some_and(|a| a == "-m") => {
            return Ok(Plan::Skip("the Python packages .ci/run installs"))
        }
        "teleop" | "slave-node" | "master-node" | "netem" => (bin(&program_name), args),
        "python3" => (PathBuf::from("python3"), args),
        other => return Err(format!("{other}: not a program of this project")),
    };
    // The role a `teleop` command runs as, for the rules below.
    let sub: Vec<&str> = if program == bin("teleop") {
        args.iter().take(2).map(String::as_str).collect()
    } else {
        vec![program_name.as_str()]
    };
    let role = match sub.as_slice() {
        ["slave-node", ..] => "slave-node",
        ["master-node", ..] => "master-node",
        ["netem", "ctl", ..] => "netem ctl",
        ["netem", ..] => "netem",
        ["plant", "serve", ..] => "plant serve",
        ["router", ..] => "router",
        ["view", ..] => "view",
        ["demo", ..] => "demo",
        _ if program_name == "python3" => {
            if args.first().is_some_and(|a| a.ends_with("rig_toy.py")) {
                "rig"
            } else {
                "python"
            }
        }
        _ => "command",
    };
    shorten_durations(&mut args);
    let has_duration = args.iter().any(|a| a == "--duration");
    if role == "demo" && !has_duration {
        args.extend(["--duration".into(), format!("{SHORT_S}")]);
    }
    if matches!(role, "slave-node" | "master-node") {
        args.push("--shared-host".into());
    }
    let ready = match role {
        "slave-node" => Some("SLAVE READY "),
        "master-node" => Some("MASTER READY "),
        "netem" => Some("NETEM READY "),
        "plant serve" => Some("PLANT READY "),
        "router" => Some("ROUTER READY "),
        "view" => Some("VIEW READY "),
        "rig" => Some("RIG READY "),
        _ => None,
    };
    let service = background
        || matches!(
            role,
            "slave-node" | "netem" | "plant serve" | "router" | "rig"
        )
        || (matches!(role, "master-node" | "view") && !has_duration);
    Ok(Plan::Run {
        program,
        args,
        service,
        ready: ready.map(str::to_string),
        has_duration: has_duration || role == "demo",
    })
}

/// `10.0.0.N` → `127.0.0.N`: each documented host its own loopback address.
fn loopback_addresses(arg: &str) -> String {
    arg.replace("10.0.0.", "127.0.0.")
}

/// `--duration X` at most [`SHORT_S`].
fn shorten_durations(args: &mut [String]) {
    for i in 1..args.len() {
        if args[i - 1] == "--duration" {
            if let Ok(d) = args[i].parse::<f64>() {
                args[i] = format!("{}", d.min(SHORT_S));
            }
        }
    }
}

/// The working folder of one page: `config/`, `examples/`, `tests/` and `target/release/` are
/// the repository's, as in a checkout.
fn working_folder() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    for name in ["config", "examples", "tests"] {
        std::os::unix::fs::symlink(root().join(name), d.path().join(name)).unwrap();
    }
    let release = d.path().join("target/release");
    std::fs::create_dir_all(&release).unwrap();
    for name in ["teleop", "slave-node", "master-node", "netem"] {
        std::os::unix::fs::symlink(bin(name), release.join(name)).unwrap();
    }
    d
}

/// A service of the section being run, and the command it came from.
struct Service {
    process: Process,
    has_duration: bool,
    from: String,
}

/// Ends a section: the services with a duration must have exited 0, the others stop on SIGTERM
/// with 0.
fn end_section(services: &mut Vec<Service>, failures: &mut Vec<String>) {
    for mut s in services.drain(..).rev() {
        let status = if s.has_duration {
            s.process.wait(Duration::from_secs(120))
        } else {
            s.process.stop(Duration::from_secs(30))
        };
        match status {
            Some(st) if st.success() => {}
            other => failures.push(format!(
                "{}: ended with {other:?}; its log ends:\n{}",
                s.from,
                log_tail(s.process.log(), 12)
            )),
        }
    }
}

/// Runs one page's blocks; the failures, each naming the page, the line and the command.
fn run_page(page: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(page).unwrap();
    let name = page
        .strip_prefix(root())
        .unwrap_or(page)
        .display()
        .to_string();
    let dir = working_folder();
    let mut failures = vec![];
    let mut services: Vec<Service> = vec![];
    let mut section = None;
    let mut n = 0;
    for block in blocks(&text) {
        if section.as_ref() != Some(&block.section) {
            end_section(&mut services, &mut failures);
            section = Some(block.section.clone());
        }
        for cmd in &block.commands {
            let from = format!("{name}:{} `{}`", cmd.line, cmd.text);
            let (program, args, service, ready, has_duration) = match plan(&cmd.text) {
                Ok(Plan::Skip(why)) => {
                    eprintln!("doc command {from}: not run here ({why})");
                    continue;
                }
                Ok(Plan::Run {
                    program,
                    args,
                    service,
                    ready,
                    has_duration,
                }) => (program, args, service, ready, has_duration),
                Err(e) => {
                    failures.push(format!("{from}: {e}"));
                    continue;
                }
            };
            n += 1;
            eprintln!(
                "doc command {from}: {} {}",
                program.display(),
                args.join(" ")
            );
            let started = teleop_link::launch::Launch::new(&program)
                .args(&args)
                .dir(dir.path())
                .start(&format!("cmd{n}"), dir.path().join(format!("cmd{n}.log")));
            let mut p = match started {
                Ok(p) => p,
                Err(e) => {
                    failures.push(format!("{from}: {e}"));
                    continue;
                }
            };
            if service {
                if let Some(prefix) = &ready {
                    if let Err(e) = p.wait_line(prefix, Duration::from_secs(90)) {
                        failures.push(format!("{from}: {e}"));
                    }
                }
                services.push(Service {
                    process: p,
                    has_duration,
                    from,
                });
                continue;
            }
            match p.wait(FOREGROUND_LIMIT) {
                Some(st) if st.success() => {}
                other => failures.push(format!(
                    "{from}: ended with {other:?}; its log ends:\n{}",
                    log_tail(p.log(), 12)
                )),
            }
        }
    }
    end_section(&mut services, &mut failures);
    failures
}

#[test]
fn every_command_block_of_the_readme_and_docs_runs_on_loopback() {
    let _g = heavy();
    let mut failures = vec![];
    for page in pages() {
        failures.extend(run_page(&page));
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}

#[test]
fn the_rules_turn_a_lab_page_into_a_loopback_run() {
    let b = blocks("## A\n```sh\nteleop sim \\\n  --duration 60   # one minute\n```\n## B\n```sh\nslave-node --listen tcp/10.0.0.2:7447 &\n```\n");
    assert_eq!(b.len(), 2);
    assert_eq!(b[0].section, "A");
    assert_eq!(
        b[0].commands[0].text,
        "teleop sim --duration 60   # one minute"
    );
    let Plan::Run { args, service, .. } = plan(&b[0].commands[0].text).unwrap() else {
        panic!()
    };
    assert_eq!(args, ["sim", "--duration", "4"]);
    assert!(!service);
    let Plan::Run {
        args,
        service,
        ready,
        ..
    } = plan(&b[1].commands[0].text).unwrap()
    else {
        panic!()
    };
    assert_eq!(args, ["--listen", "tcp/127.0.0.2:7447", "--shared-host"]);
    assert!(service);
    assert_eq!(ready.as_deref(), Some("SLAVE READY "));
    assert_eq!(
        plan("cargo build --release").unwrap(),
        Plan::Skip("built already")
    );
    let Plan::Run { args, .. } = plan("cargo run --release -- demo").unwrap() else {
        panic!()
    };
    assert_eq!(args, ["demo", "--duration", "4"]);
    assert!(plan("rm -rf /").is_err());
    assert_eq!(words(r#"a "b c" 'd'"#), ["a", "b c", "d"]);
}
