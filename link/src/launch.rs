//! Starting the system's processes and reading the lines they announce: every node, netem and
//! the plant server print one `<WHO> READY {json}` line when they are up and one
//! `<WHO> SUMMARY {json}` line on the way out (see [`crate::node::announce`]). `teleop demo`
//! and the integration tests launch them through this one launcher: stdout lines read on a
//! thread (waiting never blocks on the pipe), stderr to a log file, and SIGTERM — the normal
//! way out, which completes recordings — then SIGKILL after a grace period, also on drop.

use std::io::{BufRead, BufReader};
use std::net::{TcpListener, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use teleop_common::exit::{CliError, CliResult};

/// How long a dropped process gets to stop after SIGTERM before it is killed.
const DROP_GRACE: Duration = Duration::from_secs(3);

/// A started process.
pub struct Process {
    pub name: String,
    child: Child,
    lines: mpsc::Receiver<String>,
    log: PathBuf,
}

/// What to start: a program, its arguments, an optional wrapper (`ip netns exec NS`), the
/// working directory, and the file its stderr goes to.
pub struct Launch {
    program: PathBuf,
    args: Vec<String>,
    wrapper: Vec<String>,
    dir: Option<PathBuf>,
}

impl Launch {
    pub fn new(program: impl AsRef<Path>) -> Launch {
        Launch {
            program: program.as_ref().to_path_buf(),
            args: vec![],
            wrapper: vec![],
            dir: None,
        }
    }

    pub fn args<S: AsRef<str>>(mut self, args: impl IntoIterator<Item = S>) -> Launch {
        self.args
            .extend(args.into_iter().map(|a| a.as_ref().to_string()));
        self
    }

    /// Runs the program under `wrapper…` (for example `ip netns exec NS`).
    pub fn wrapper<S: AsRef<str>>(mut self, wrapper: impl IntoIterator<Item = S>) -> Launch {
        self.wrapper = wrapper
            .into_iter()
            .map(|a| a.as_ref().to_string())
            .collect();
        self
    }

    pub fn dir(mut self, dir: impl AsRef<Path>) -> Launch {
        self.dir = Some(dir.as_ref().to_path_buf());
        self
    }

    /// Starts it as `name`, with stderr written to `log`.
    pub fn start(self, name: &str, log: impl AsRef<Path>) -> CliResult<Process> {
        let log = log.as_ref().to_path_buf();
        let err = std::fs::File::create(&log)
            .map_err(|e| CliError::failure(format!("{}: {e}", log.display())))?;
        let mut cmd = match self.wrapper.split_first() {
            Some((w, rest)) => {
                let mut c = Command::new(w);
                c.args(rest).arg(&self.program);
                c
            }
            None => Command::new(&self.program),
        };
        if let Some(d) = &self.dir {
            cmd.current_dir(d);
        }
        let mut child = cmd
            .args(&self.args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::from(err))
            .spawn()
            .map_err(|e| {
                CliError::failure(format!("cannot start {}: {e}", self.program.display()))
            })?;
        let (tx, lines) = mpsc::channel();
        if let Some(stdout) = child.stdout.take() {
            std::thread::spawn(move || {
                for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                    if tx.send(line).is_err() {
                        break;
                    }
                }
            });
        }
        Ok(Process {
            name: name.to_string(),
            child,
            lines,
            log,
        })
    }
}

impl Process {
    pub fn log(&self) -> &Path {
        &self.log
    }

    pub fn id(&self) -> u32 {
        self.child.id()
    }

    /// The JSON after the first stdout line that starts with `prefix` (e.g. `"SLAVE READY "`),
    /// waiting at most `timeout`; the error names the process and its log, and, when the
    /// process exited (closed its stdout) without the line, the last line of its log (its
    /// error) at once rather than after the timeout.
    pub fn wait_line(&self, prefix: &str, timeout: Duration) -> CliResult<serde_json::Value> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = match self.lines.recv_timeout(left) {
                Ok(line) => line,
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    return Err(CliError::failure(format!(
                        "{} did not report {:?} within {:.0} s (see {})",
                        self.name,
                        prefix.trim(),
                        timeout.as_secs_f64(),
                        self.log.display()
                    )))
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    return Err(CliError::failure(format!(
                        "{} did not report {:?}: it exited{} (see {})",
                        self.name,
                        prefix.trim(),
                        last_log_line(&self.log).map_or(String::new(), |l| format!(": {l}")),
                        self.log.display()
                    )))
                }
            };
            if let Some(rest) = line.strip_prefix(prefix) {
                return serde_json::from_str(rest.trim()).map_err(|e| {
                    CliError::failure(format!("{}: bad {prefix:?} line ({e}): {line}", self.name))
                });
            }
        }
    }

    /// The stdout lines printed since the last `wait_line` or `lines`, without waiting.
    pub fn lines(&self) -> Vec<String> {
        self.lines.try_iter().collect()
    }

    /// The exit status, if it has exited.
    pub fn try_wait(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    /// Waits up to `timeout` for it to exit.
    pub fn wait(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.try_wait() {
                return Some(s);
            }
            if Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Stops it the normal way (SIGTERM: recordings completed, summary printed), then SIGKILL
    /// after `grace`. Returns the exit status (`None` if it could not be reaped).
    pub fn stop(&mut self, grace: Duration) -> Option<ExitStatus> {
        if let Some(s) = self.try_wait() {
            return Some(s);
        }
        self.signal(libc::SIGTERM);
        if let Some(s) = self.wait(grace) {
            return Some(s);
        }
        let _ = self.child.kill();
        self.child.wait().ok()
    }

    /// Kills it outright (SIGKILL: no clean-up, as a crash would) and reaps it.
    pub fn kill(&mut self) -> Option<ExitStatus> {
        let _ = self.child.kill();
        self.child.wait().ok()
    }

    /// Sends `signal` (SIGSTOP, SIGCONT, SIGKILL, …) to the process.
    pub fn signal(&self, signal: i32) {
        #[allow(unsafe_code)]
        // SAFETY: kill(2) on our own child's pid with a valid signal number touches no memory.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, signal);
        }
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        self.stop(DROP_GRACE);
    }
}

/// The longest log line [`Process::wait_line`] quotes (characters).
const LOG_LINE_MAX: usize = 400;

/// The last non-empty line of a log, trimmed and shortened to [`LOG_LINE_MAX`] characters.
fn last_log_line(log: &Path) -> Option<String> {
    let text = std::fs::read(log).ok()?;
    let text = String::from_utf8_lossy(&text);
    let line = text.lines().map(str::trim).rfind(|l| !l.is_empty())?;
    Some(if line.chars().count() > LOG_LINE_MAX {
        format!("{}…", line.chars().take(LOG_LINE_MAX).collect::<String>())
    } else {
        line.to_string()
    })
}

/// A loopback port that was free a moment ago (bound, read back, released), for TCP or UDP.
pub fn free_port(udp: bool) -> CliResult<u16> {
    let port = if udp {
        UdpSocket::bind("127.0.0.1:0").and_then(|s| s.local_addr())
    } else {
        TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr())
    }
    .map_err(|e| CliError::failure(format!("no free port: {e}")))?
    .port();
    Ok(port)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_announced_lines_and_stops_with_sigterm() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = Launch::new("sh")
            .args([
                "-c",
                // The trap is set and stderr written before READY, so a SIGTERM after READY
                // always finds the trap and the log (a loaded host may run the stop first).
                "trap 'exit 3' TERM; echo noise; echo oops >&2; echo 'X READY {\"port\": 7}'; while :; do sleep 0.05; done",
            ])
            .start("x", dir.path().join("x.log"))
            .unwrap();
        let ready = p.wait_line("X READY ", Duration::from_secs(10)).unwrap();
        assert_eq!(ready["port"], 7);
        let status = p.stop(Duration::from_secs(10)).unwrap();
        assert_eq!(
            status.code(),
            Some(3),
            "stopped through its SIGTERM handler"
        );
        let log = std::fs::read_to_string(dir.path().join("x.log")).unwrap();
        assert_eq!(log.trim(), "oops");
        let e = p
            .wait_line("X SUMMARY ", Duration::from_millis(50))
            .unwrap_err();
        assert!(e.message.contains("x did not report"), "{}", e.message);
    }

    /// A process that exits before its READY line is reported at once, with its last words,
    /// not after the whole timeout.
    #[test]
    fn a_process_that_exits_before_ready_is_reported_at_once_with_its_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = Launch::new("sh")
            .args([
                "-c",
                "echo noise; echo starting >&2; echo 'x: error: --bad 1: no good' >&2; exit 2",
            ])
            .start("x", dir.path().join("x.log"))
            .unwrap();
        let started = Instant::now();
        let e = p
            .wait_line("X READY ", Duration::from_secs(60))
            .unwrap_err();
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "waited for the timeout"
        );
        assert!(
            e.message.starts_with(
                "x did not report \"X READY\": it exited: x: error: --bad 1: no good (see "
            ),
            "{}",
            e.message
        );
        assert!(!e.message.contains('\n'), "{}", e.message);
    }
}
