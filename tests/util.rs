//! Helpers for spawning the project's binaries in tests.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Mutex, MutexGuard};

/// Serialises the tests that run the real-time nodes: on a 2-core machine two 10 kHz loops
/// side by side would measure each other, not the system.
pub fn heavy() -> MutexGuard<'static, ()> {
    static HEAVY: Mutex<()> = Mutex::new(());
    HEAVY.lock().unwrap_or_else(|e| e.into_inner())
}

/// Path of the `teleop` binary built for this test run.
pub fn teleop_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_teleop"))
}

/// Runs `teleop` with `args` in `dir` and returns its output.
pub fn teleop(dir: &Path, args: &[&str]) -> Output {
    Command::new(teleop_bin())
        .args(args)
        .current_dir(dir)
        .output()
        .expect("the teleop binary runs")
}

/// Asserts a successful run and returns its stdout.
pub fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "exit {:?}\nstdout: {}\nstderr: {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Asserts exit code 2 with a one-line error containing `needle`; returns stderr.
pub fn bad_input(out: &Output, needle: &str) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(2), "stderr: {err}");
    assert_eq!(
        err.trim().lines().count(),
        1,
        "error is not one line: {err}"
    );
    assert!(
        err.contains(needle),
        "error {err:?} does not mention {needle:?}"
    );
    assert!(!err.contains("panicked"), "{err}");
    err
}

/// Parses the single JSON object a `--json` run prints.
pub fn json(out: &Output) -> serde_json::Value {
    let s = ok(out);
    serde_json::from_str(s.trim()).unwrap_or_else(|e| panic!("not one JSON object ({e}): {s}"))
}

/// Path of one of the project's binaries.
pub fn bin(name: &str) -> PathBuf {
    match name {
        "teleop" => PathBuf::from(env!("CARGO_BIN_EXE_teleop")),
        "master-node" => PathBuf::from(env!("CARGO_BIN_EXE_master-node")),
        "slave-node" => PathBuf::from(env!("CARGO_BIN_EXE_slave-node")),
        "netem" => PathBuf::from(env!("CARGO_BIN_EXE_netem")),
        other => panic!("no binary {other}"),
    }
}

/// A process started by a test: stdout lines on a channel, stderr to a log file, SIGTERM
/// (then SIGKILL) when dropped.
pub struct Proc {
    pub name: String,
    pub child: std::process::Child,
    pub lines: std::sync::mpsc::Receiver<String>,
}

impl Proc {
    /// Starts `program args…` (optionally wrapped, e.g. `ip netns exec NS`), logging stderr to
    /// `dir/<name>.log`.
    pub fn start(
        dir: &Path,
        name: &str,
        wrapper: &[&str],
        program: &Path,
        args: &[String],
    ) -> Proc {
        use std::io::BufRead;
        let log = std::fs::File::create(dir.join(format!("{name}.log"))).unwrap();
        let mut cmd = if wrapper.is_empty() {
            Command::new(program)
        } else {
            let mut c = Command::new(wrapper[0]);
            c.args(&wrapper[1..]).arg(program);
            c
        };
        let mut child = cmd
            .args(args)
            .current_dir(dir)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::from(log))
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
            {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Proc {
            name: name.into(),
            child,
            lines: rx,
        }
    }

    /// The JSON after the first stdout line starting with `prefix`.
    pub fn wait_line(&self, prefix: &str, timeout: std::time::Duration) -> serde_json::Value {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            let line = self
                .lines
                .recv_timeout(left)
                .unwrap_or_else(|_| panic!("{} printed no {prefix:?} line", self.name));
            if let Some(rest) = line.strip_prefix(prefix) {
                return serde_json::from_str(rest.trim()).unwrap();
            }
        }
    }

    /// Waits for exit (panics after `timeout`).
    pub fn wait(&mut self, timeout: std::time::Duration) -> std::process::ExitStatus {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "{} did not exit",
                self.name
            );
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }

    /// SIGTERM, then waits.
    pub fn stop(&mut self) -> std::process::ExitStatus {
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(self.child.id().to_string())
            .status();
        self.wait(std::time::Duration::from_secs(15))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// A free loopback TCP port.
pub fn free_tcp_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Asserts that each counter in `keys` of the JSON object `counts` is zero: `what` names
/// whose counters these are in the failure message.
pub fn assert_none_rejected(counts: &serde_json::Value, keys: &[&str], what: &str) {
    for k in keys {
        assert_eq!(counts[*k], 0, "{what} rejected {k}: {counts}");
    }
}
