//! Helpers for spawning the project's binaries in tests.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{RwLock, RwLockReadGuard, RwLockWriteGuard};

/// Who may run beside whom on a 2-core machine: a test of the real-time nodes or rigs runs
/// alone (two 10 kHz loops side by side would measure each other, not the system), and the
/// CPU-bound tests (`teleop sim`, sweeps, identification) run among themselves, never beside
/// one. Tests that take neither are short and light (flag checks, source scans).
static CORES: RwLock<()> = RwLock::new(());

/// For a test of the real-time nodes, rigs or netem: nothing else that needs a core runs.
pub fn heavy() -> RwLockWriteGuard<'static, ()> {
    CORES.write().unwrap_or_else(|e| e.into_inner())
}

/// For a CPU-bound test without real-time loops: it runs beside other such tests only.
pub fn cpu_bound() -> RwLockReadGuard<'static, ()> {
    CORES.read().unwrap_or_else(|e| e.into_inner())
}

/// The last `n` lines of a process's log, for a failure message.
pub fn log_tail(path: &Path, n: usize) -> String {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| format!("({}: {e})", path.display()));
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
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

pub use teleop_link::launch::Process;

/// Starts `program args…` in `dir` (optionally under `wrapper`, e.g. `ip netns exec NS`),
/// through the launcher `teleop demo` uses: stdout lines read on a thread, stderr to
/// `dir/<name>.log`, SIGTERM then SIGKILL when dropped. The nodes get `--shared-host`, as
/// the demo gives them: every process of a test shares this machine's two cores.
pub fn start<S: AsRef<str>>(
    dir: &Path,
    name: &str,
    wrapper: &[&str],
    program: &Path,
    args: &[S],
) -> Process {
    let node = program
        .file_name()
        .is_some_and(|n| n == "master-node" || n == "slave-node");
    teleop_link::launch::Launch::new(program)
        .args(args.iter().map(|a| a.as_ref()))
        .args(node.then_some("--shared-host"))
        .wrapper(wrapper.iter().copied())
        .dir(dir)
        .start(name, dir.join(format!("{name}.log")))
        .unwrap_or_else(|e| panic!("{e}"))
}

/// `teleop plant serve --listen 127.0.0.1:0 ARGS…` (a rig on a free loopback port), started as
/// `name` and waited for: the process and the address it listens on.
pub fn plant_serve(dir: &Path, name: &str, args: &[&str]) -> (Process, String) {
    let all = [&["plant", "serve", "--listen", "127.0.0.1:0"][..], args].concat();
    let p = start(dir, name, &[], &bin("teleop"), &all);
    let addr = p
        .wait_line("PLANT READY ", std::time::Duration::from_secs(20))
        .unwrap_or_else(|e| panic!("{name}: {e}"))["listen"]
        .as_str()
        .unwrap_or_else(|| panic!("{name}: READY without listen"))
        .to_string();
    (p, addr)
}

/// A free loopback TCP port.
pub fn free_tcp_port() -> u16 {
    teleop_link::launch::free_port(false).unwrap()
}

/// Asserts that each counter in `keys` of the JSON object `counts` is zero: `what` names
/// whose counters these are in the failure message.
pub fn assert_none_rejected(counts: &serde_json::Value, keys: &[&str], what: &str) {
    for k in keys {
        assert_eq!(counts[*k], 0, "{what} rejected {k}: {counts}");
    }
}

/// Starts slave-node (`slave` args) as `names[0]`, waits up to 60 s for its `SLAVE READY `
/// line, then starts master-node (`master` args) as `names[1]`: the start-up every two-node
/// test shares. The master is not waited for.
pub fn start_named_pair<S: AsRef<str>, M: AsRef<str>>(
    dir: &Path,
    names: [&str; 2],
    slave: &[S],
    master: &[M],
) -> (Process, Process) {
    let s = start(dir, names[0], &[], &bin("slave-node"), slave);
    s.wait_line("SLAVE READY ", std::time::Duration::from_secs(60))
        .unwrap_or_else(|e| panic!("{e}"));
    let m = start(dir, names[1], &[], &bin("master-node"), master);
    (s, m)
}

/// Waits up to `within` for a master node to finish its task (it exits on its own,
/// successfully) and returns its `MASTER SUMMARY`; past it, fails with the end of its log.
pub fn finish_master(p: &mut Process, within: std::time::Duration) -> serde_json::Value {
    let Some(status) = p.wait(within) else {
        panic!(
            "{} did not finish in {within:?}; its log ends:\n{}",
            p.name,
            log_tail(p.log(), 15)
        );
    };
    assert!(status.success(), "{}: {status}", p.name);
    p.wait_line("MASTER SUMMARY ", std::time::Duration::from_secs(5))
        .unwrap_or_else(|e| panic!("{}: {e}", p.name))
}

/// Stops a slave node the normal way (SIGTERM; it must exit successfully `within`) and
/// returns its `SLAVE SUMMARY`.
pub fn stop_slave(p: &mut Process, within: std::time::Duration) -> serde_json::Value {
    let status = p
        .stop(within)
        .unwrap_or_else(|| panic!("{} did not exit within {within:?} of SIGTERM", p.name));
    assert!(status.success(), "{} after SIGTERM: {status}", p.name);
    p.wait_line("SLAVE SUMMARY ", std::time::Duration::from_secs(5))
        .unwrap_or_else(|e| panic!("{}: {e}", p.name))
}

/// The usual end of a pair's test: the master finishes its task within `within[0]`, then the
/// slave is stopped within `within[1]`; their summaries, master's first.
pub fn finish_pair(
    master: &mut Process,
    slave: &mut Process,
    within: [std::time::Duration; 2],
) -> (serde_json::Value, serde_json::Value) {
    let ms = finish_master(master, within[0]);
    (ms, stop_slave(slave, within[1]))
}

/// [`start_named_pair`] with the processes named `slave` and `master` (logs `slave.log`,
/// `master.log`).
pub fn start_pair<S: AsRef<str>, M: AsRef<str>>(
    dir: &Path,
    slave: &[S],
    master: &[M],
) -> (Process, Process) {
    start_named_pair(dir, ["slave", "master"], slave, master)
}

/// A run's JSON (`teleop sim`, `teleop demo`) is stable, or refused only because the slave left
/// engagement, which the yardstick checks last (so every other check passed): how a test whose
/// own fault (a delay step's gap) sends the slave safe judges its run.
pub fn stable_but_for_its_own_safe_entry(j: &serde_json::Value) -> bool {
    j["stable"] == true
        || j["unstable_reason"]
            .as_str()
            .is_some_and(|r| r.starts_with("the slave left engagement"))
}

/// Waits up to `within` until the master's recording `csv` shows the operator's task past
/// `task_s` (the pair engaged and the operator moving), reading the file's whole rows only
/// (the recorder writes mid-row between its flushes). Fails at once if the master exited, and
/// past `within`, with the end of every log in `logs` (the master's first).
pub fn wait_task(
    master: &mut Process,
    csv: &Path,
    task_s: f64,
    within: std::time::Duration,
    logs: &[&Path],
) {
    let master_log = master.log().to_path_buf();
    let tails = |why: String| -> String {
        std::iter::once(why)
            .chain(std::iter::once(log_tail(&master_log, 15)))
            .chain(
                logs.iter()
                    .map(|p| format!("{}:\n{}", p.display(), log_tail(p, 15))),
            )
            .collect::<Vec<_>>()
            .join("\n")
    };
    let start = std::time::Instant::now();
    loop {
        let last = recorded_task_s(csv);
        if last.is_some_and(|t| t > task_s) {
            return;
        }
        if let Some(status) = master.try_wait() {
            let why = format!(
                "{} exited ({status}) before its task reached {task_s} s (last row: {last:?}); its log ends:",
                master.name
            );
            panic!("{}", tails(why));
        }
        if start.elapsed() > within {
            let why = format!(
                "the task never reached {task_s} s within {within:?} (last row: {last:?}); {}'s log ends:",
                master.name
            );
            panic!("{}", tails(why));
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}

/// The operator's task time in the last whole row of a master's recording being written (the
/// recorder writes mid-row between its flushes); None before the first row.
pub fn recorded_task_s(csv: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(csv).ok()?;
    let whole = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
    let rows = teleop_common::recording::parse_master(whole).ok()?;
    rows.last().map(|r| r.task_s)
}
