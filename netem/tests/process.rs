//! Cross-process tests of the `netem` command line: READY line, relaying,
//! `netem ctl`, exit codes and clean SIGTERM shutdown.
//!
//! The `netem` binary belongs to the root package, so `CARGO_BIN_EXE_netem`
//! does not exist here. These tests run the CLI code in a child process by
//! re-executing this test binary (see `child_entry`), and additionally run
//! the real binary when it has been built next to this test binary
//! (`target/<profile>/netem`, e.g. after `cargo build --release`).

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

use netem::Ready;

const CHILD_ENV: &str = "NETEM_TEST_CHILD_ARGS";

/// In a child spawned by [`Exe::command`], runs the CLI and exits with its
/// status; in a normal test run, does nothing.
#[test]
fn child_entry() {
    let Ok(args) = std::env::var(CHILD_ENV) else {
        return;
    };
    let args: Vec<String> = serde_json::from_str(&args).expect("child args");
    let code = netem::cli::exit_code_with_args(args);
    std::process::exit(i32::from(code));
}

/// How to start the CLI: this test binary in child mode, or the real binary.
#[derive(Clone)]
enum Exe {
    Child,
    Real(PathBuf),
}

impl Exe {
    fn command(&self, args: &[&str]) -> Command {
        match self {
            Exe::Child => {
                let mut c = Command::new(std::env::current_exe().unwrap());
                c.args([
                    "child_entry",
                    "--exact",
                    "--nocapture",
                    "--test-threads=1",
                    "-q",
                ]);
                let mut all = vec!["netem"];
                all.extend_from_slice(args);
                c.env(CHILD_ENV, serde_json::to_string(&all).unwrap());
                c
            }
            Exe::Real(p) => {
                let mut c = Command::new(p);
                c.args(args);
                c
            }
        }
    }

    /// Runs to completion: (exit code, stdout, stderr).
    fn output(&self, args: &[&str]) -> (i32, String, String) {
        let o = self.command(args).stdin(Stdio::null()).output().unwrap();
        (
            o.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    }
}

/// The root package's binary next to this test binary, if built after the
/// last change to this crate's sources (a stale one would test old code).
fn real_binary() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let profile_dir = exe.parent()?.parent()?; // target/<profile>/deps/this → target/<profile>
    let p = profile_dir.join(format!("netem{}", std::env::consts::EXE_SUFFIX));
    let built = std::fs::metadata(&p).and_then(|m| m.modified()).ok()?;
    let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let newest_src = std::fs::read_dir(src)
        .ok()?
        .filter_map(|e| e.ok()?.metadata().ok()?.modified().ok())
        .max()?;
    if built < newest_src {
        eprintln!(
            "note: {} is older than netem/src; not using it",
            p.display()
        );
        return None;
    }
    Some(p)
}

fn exes() -> Vec<Exe> {
    let mut v = vec![Exe::Child];
    match real_binary() {
        Some(p) => v.push(Exe::Real(p)),
        None => {
            eprintln!("note: root `netem` binary not built; testing the CLI via child mode only")
        }
    }
    v
}

fn tcp_echo() -> SocketAddr {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let a = l.local_addr().unwrap();
    thread::spawn(move || {
        for s in l.incoming().flatten() {
            thread::spawn(move || {
                let mut s = s;
                let mut buf = [0u8; 4096];
                while let Ok(n @ 1..) = s.read(&mut buf) {
                    if s.write_all(&buf[..n]).is_err() {
                        break;
                    }
                }
            });
        }
    });
    a
}

/// A running netem process with its parsed READY line.
struct Proc {
    child: Child,
    ready: Ready,
    stdout_rest: mpsc::Receiver<String>,
}

impl Proc {
    fn spawn(exe: &Exe, args: &[&str]) -> Proc {
        let mut child = exe
            .command(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let (tx, rx) = mpsc::channel();
        let out = child.stdout.take().unwrap();
        thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let deadline = Instant::now() + Duration::from_secs(10);
        let ready = loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = rx.recv_timeout(left).expect("no READY line within 10 s");
            if let Some(r) = Ready::parse_line(&line) {
                break r;
            }
            // Only the test harness banner may precede READY in child mode.
            assert!(
                matches!(exe, Exe::Child) && !line.starts_with("NETEM"),
                "unexpected stdout line before READY: {line:?}"
            );
        };
        Proc {
            child,
            ready,
            stdout_rest: rx,
        }
    }

    fn sigterm_and_wait(mut self) -> (i32, String, Vec<String>) {
        // SAFETY: kill(2) on our own child's pid.
        let rc = unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        assert_eq!(rc, 0);
        let t = Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            assert!(
                t.elapsed() < Duration::from_secs(5),
                "no exit 5 s after SIGTERM"
            );
            thread::sleep(Duration::from_millis(20));
        };
        let mut err = String::new();
        self.child
            .stderr
            .take()
            .unwrap()
            .read_to_string(&mut err)
            .unwrap();
        let rest: Vec<String> = self.stdout_rest.try_iter().collect();
        (status.code().unwrap_or(-1), err, rest)
    }
}

#[test]
fn ready_line_relay_ctl_and_sigterm() {
    for exe in exes() {
        let echo = tcp_echo();
        let link = format!("t1@tcp/127.0.0.1:0=tcp/{echo}");
        let p = Proc::spawn(
            &exe,
            &[
                "--link",
                &link,
                "--control",
                "127.0.0.1:0",
                "--up-delay-ms",
                "3",
                "--seed",
                "7",
            ],
        );
        assert_eq!(p.ready.seed, 7);
        assert_eq!(p.ready.links.len(), 1);
        assert_eq!(p.ready.links[0].name, "t1");
        assert_eq!(p.ready.links[0].upstream, format!("tcp/{echo}"));
        let listen = p.ready.links[0]
            .listen
            .strip_prefix("tcp/")
            .unwrap()
            .to_string();
        let control = p.ready.control.clone().unwrap();
        assert!(!listen.ends_with(":0") && !control.ends_with(":0"));

        let mut c = TcpStream::connect(&listen).unwrap();
        let t = Instant::now();
        c.write_all(b"hello").unwrap();
        let mut b = [0u8; 5];
        c.read_exact(&mut b).unwrap();
        assert_eq!(&b, b"hello");
        assert!(t.elapsed() >= Duration::from_millis(3));

        let (code, out, err) =
            exe.output(&["ctl", "--control", &control, "set", "down.delay_ms=4.5"]);
        assert_eq!(code, 0, "{err}");
        assert!(out.contains("4.5"), "{out}");
        let (code, out, _) = exe.output(&["ctl", "--control", &control, "get"]);
        assert_eq!(code, 0);
        let json = &out[out.find('{').unwrap()..out.rfind('}').unwrap() + 1];
        let v: serde_json::Value = serde_json::from_str(json).unwrap();
        assert_eq!(v["down"]["delay_ms"], 4.5);
        assert_eq!(v["up"]["delay_ms"], 3.0);
        let (code, _, err) = exe.output(&["ctl", "--control", &control, "set", "up.delay_ms=-2"]);
        assert_eq!(code, 2);
        assert!(err.contains("up.delay_ms") && err.contains("-2"), "{err}");
        let (code, out, _) = exe.output(&["ctl", "--control", &control, "stats"]);
        assert_eq!(code, 0);
        assert!(out.contains("\"packets_in\": 1"), "{out}");

        drop(c);
        let (code, err, rest) = p.sigterm_and_wait();
        assert_eq!(code, 0, "{err}");
        assert!(err.contains("final stats"), "{err}");
        if matches!(exe, Exe::Real(_)) {
            assert!(rest.is_empty(), "extra stdout: {rest:?}");
        }
    }
}

#[test]
fn bad_arguments_give_one_line_and_exit_2() {
    for exe in exes() {
        for (args, needle) in [
            (vec!["--link", "tcp/127.0.0.1=tcp/127.0.0.1:9"], "--link"),
            (
                vec![
                    "--link",
                    "udp/127.0.0.1:0=udp/127.0.0.1:9",
                    "--set",
                    "up.loss=1.5",
                ],
                "up.loss",
            ),
            (
                vec![
                    "--link",
                    "tcp/127.0.0.1:0=tcp/127.0.0.1:9",
                    "--delay-ms",
                    "-5",
                ],
                "--delay-ms",
            ),
            (
                vec![
                    "--link",
                    "tcp/127.0.0.1:0=tcp/127.0.0.1:9",
                    "--set",
                    "dleay_ms=1",
                ],
                "dleay_ms",
            ),
            (vec!["--seed", "abc"], "--seed"),
            (vec![], "--link"),
        ] {
            let (code, out, err) = exe.output(&args);
            assert_eq!(code, 2, "{args:?}: {err}");
            let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
            assert_eq!(lines.len(), 1, "{args:?}: {err}");
            assert!(lines[0].contains(needle), "{args:?}: {err}");
            assert!(!err.contains("panicked"));
            assert!(!out.contains("NETEM READY"));
        }
        let (code, out, _) = exe.output(&["--help"]);
        assert_eq!(code, 0);
        for s in ["--link", "delay_ms", "ms", "UDP only", "up"] {
            assert!(out.contains(s), "--help lacks {s:?}");
        }
    }
}

#[test]
fn port_in_use_is_a_clear_runtime_error() {
    let taken = TcpListener::bind("127.0.0.1:0").unwrap();
    let a = taken.local_addr().unwrap();
    let link = format!("tcp/{a}=tcp/127.0.0.1:9");
    let (code, _, err) = Exe::Child.output(&["--link", &link, "--control", "off"]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("cannot bind") && err.contains(&a.to_string()),
        "{err}"
    );
}
