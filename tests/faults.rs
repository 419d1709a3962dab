//! The fault matrix (RELIABILITY.md), each row through the real processes with netem between
//! them: processes killed and restarted, partitions each way, lossy, bursty, jittery,
//! duplicating and reordering links, a delay step past what the gains pass for, a recording
//! disk that fills up, and a rig that answers garbage. Every row is checked against the same
//! invariants ([`check`]): the command in range and slew-limited whenever the slave is safe,
//! no position jump at re-engagement, safe within the watchdog timeout plus two periods of the
//! stream going quiet, recordings complete, counters that add up. Each row prints one line
//! (`FAULT …`) with its figures; RELIABILITY.md quotes them.

use std::path::Path;
use std::time::Duration;

use serde_json::Value;
use teleop_common::config::Config;
use teleop_common::engage::SlaveMode;
use teleop_common::recording::{parse_master, parse_slave, MasterRecord, SlaveRecord};
use teleop_link::launch::free_port;

use crate::util::{bin, finish_master, heavy, plant_serve, start, stop_slave, Process};

/// How long a fault run's master may take to finish its task.
const TASK_WITHIN: Duration = Duration::from_secs(180);

fn cfg() -> Config {
    Config::default()
}

fn mono_s() -> f64 {
    teleop_link::rt::monotonic_ns() as f64 * 1e-9
}

/// One node incarnation's recording and summary.
struct Incarnation {
    rows: Vec<SlaveRecord>,
    summary: Value,
}

fn slave(d: &Path, name: &str, listen: &str, extra: &[&str]) -> Process {
    let record = format!("{name}.csv");
    let mut args = vec![
        "--listen",
        listen,
        "--record",
        &record,
        "--scenario",
        "free-motion",
        "--delay",
        "0.1,0.1",
    ];
    args.extend_from_slice(extra);
    let p = start(d, name, &[], &bin("slave-node"), &args);
    p.wait_line("SLAVE READY ", Duration::from_secs(60))
        .unwrap();
    p
}

fn master(d: &Path, name: &str, connect: &str, duration_s: u32, extra: &[&str]) -> Process {
    let (record, duration) = (format!("{name}.csv"), duration_s.to_string());
    let mut args = vec![
        "--connect",
        connect,
        "--record",
        &record,
        "--duration",
        &duration,
        "--scenario",
        "free-motion",
        "--delay",
        "0.1,0.1",
    ];
    args.extend_from_slice(extra);
    start(d, name, &[], &bin("master-node"), &args)
}

/// netem relaying `proto` from `listen_port` (0: any) to `upstream`, with `sets`. Returns the
/// process, the endpoint to connect to and the control address.
fn netem(
    d: &Path,
    name: &str,
    proto: &str,
    listen_port: u16,
    upstream: &str,
    sets: &[&str],
) -> (Process, String, String) {
    let link = format!("{proto}/127.0.0.1:{listen_port}={upstream}");
    let mut args = vec!["--link", &link, "--control", "127.0.0.1:0", "--seed", "7"];
    for s in sets {
        args.extend(["--set", s]);
    }
    let p = start(d, name, &[], &bin("netem"), &args);
    let ready = p
        .wait_line("NETEM READY ", Duration::from_secs(20))
        .unwrap();
    let listen = ready["links"][0]["listen"].as_str().unwrap().to_string();
    let control = ready["control"].as_str().unwrap().to_string();
    (p, listen, control)
}

fn ctl(control: &str, set: &[&str]) {
    let out = std::process::Command::new(bin("netem"))
        .args(["ctl", "--control", control, "set"])
        .args(set)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "netem ctl set {set:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn netem_stats(control: &str) -> Value {
    let out = std::process::Command::new(bin("netem"))
        .args(["ctl", "--control", control, "stats"])
        .output()
        .unwrap();
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Waits up to 90 s until master `m`'s recording (`<name>.csv` in `d`) shows the operator's
/// task past `task_s` ([`crate::util::wait_task`]: fails at once, with its log, if it exited).
fn wait_task(d: &Path, m: &mut Process, task_s: f64) {
    let csv = d.join(format!("{}.csv", m.name));
    crate::util::wait_task(m, &csv, task_s, Duration::from_secs(90), &[]);
}

/// Stops a slave the normal way and reads its recording and summary.
fn finish_slave(d: &Path, p: &mut Process) -> Incarnation {
    let summary = stop_slave(p, Duration::from_secs(15));
    let rows =
        parse_slave(&std::fs::read_to_string(d.join(format!("{}.csv", p.name))).unwrap()).unwrap();
    complete(&summary, rows.len());
    Incarnation { rows, summary }
}

fn master_rows(d: &Path, name: &str, summary: &Value) -> Vec<MasterRecord> {
    let rows =
        parse_master(&std::fs::read_to_string(d.join(format!("{name}.csv"))).unwrap()).unwrap();
    complete(summary, rows.len());
    rows
}

/// The recording holds every row its node reported, none dropped, and it is complete.
fn complete(summary: &Value, rows: usize) {
    let r = &summary["recording"];
    assert_eq!(r["rows"].as_u64(), Some(rows as u64), "{r}");
    assert_eq!(r["dropped_rows"], 0, "{r}");
    assert_eq!(r["complete"], true, "{r}");
}

/// What [`check`] found, for the row's line.
#[derive(Debug, Default)]
struct Figures {
    safe_entries: usize,
    /// The largest age of the master stream at the first safe row of each entry (s).
    worst_safe_age_s: f64,
    /// The largest position step between rows around a re-engagement (µm).
    worst_reengage_step_um: f64,
    /// How late the loop woke for the first safe row, at worst (s).
    worst_safe_late_s: f64,
    /// Safe entries at a row the loop woke for more than the stale timeout late: the host did
    /// not run the slave for that long, so every stream looked stale to it (the watchdog doing
    /// its job on a starved process, not a network fault).
    starved_safe_entries: usize,
    /// The largest command step in the safe state, per row (V).
    worst_safe_slew_v: f64,
    reengagements: usize,
    /// Each safe entry: its first safe row's time (the slave's clock, s), whether its own
    /// loop's starvation explains it, and the master stream's age there (s).
    entries: Vec<(f64, bool, f64)>,
}

/// A stretch the master's loop did not run past the stale timeout: from its last row before
/// to its first after, on the host's monotonic clock (s). For that long it sent nothing,
/// whatever the network did.
#[derive(Debug, Clone, Copy)]
struct Stall {
    from_s: f64,
    to_s: f64,
}

/// The master's loop stalls in its rows, whose clock starts at `origin_s` (the summary's
/// `clock_origin_ns`, on the host's monotonic clock).
fn master_loop_stalls(rows: &[MasterRecord], origin_s: f64) -> Vec<Stall> {
    let c = cfg();
    let row_s = 1.0 / c.master.control.rate_hz;
    rows.windows(2)
        .filter(|w| w[1].t_s - w[0].t_s - row_s > c.engage.stale_timeout_s)
        .map(|w| Stall {
            from_s: origin_s + w[0].t_s,
            to_s: origin_s + w[1].t_s,
        })
        .collect()
}

/// The slave's safe entries (its clock from `slave_origin_s`) that its own starvation leaves
/// unexplained and a stall of the master's loop explains, matched by time on the shared
/// monotonic clock: the stream went quiet at the stall's start, so the entry comes at least
/// the stale timeout after it, and before the first message after the stall arrived (at most
/// `delay_max_s` after its end), within two periods and a row.
fn master_starved_entries(
    f: &Figures,
    slave_origin_s: f64,
    stalls: &[Stall],
    delay_max_s: f64,
) -> usize {
    let c = cfg();
    let (stale, period) = (c.engage.stale_timeout_s, 1.0 / c.slave.control.rate_hz);
    let row_s = 1.0 / c.link.exchange_rate_hz;
    f.entries
        .iter()
        .filter(|(t_s, starved, _)| {
            let t = slave_origin_s + t_s;
            !starved
                && stalls.iter().any(|st| {
                    t >= st.from_s + stale - 0.002
                        && t <= st.to_s + delay_max_s + 2.0 * period + row_s
                })
        })
        .count()
}

/// The invariants every fault row must keep, on one slave incarnation's rows.
fn check(rows: &[SlaveRecord], summary: &Value, who: &str) -> Figures {
    let c = cfg();
    let (stale, period) = (c.engage.stale_timeout_s, 1.0 / c.slave.control.rate_hz);
    let row_s = 1.0 / c.link.exchange_rate_hz;
    let slew = c.slave.control.safe_slew_v_per_s;
    let (safe, engaged) = (SlaveMode::Safe.code(), SlaveMode::Engaged.code());
    let mut f = Figures::default();
    for r in rows {
        assert!(
            (0.0..=100.0).contains(&r.command_v) && r.command_v.is_finite(),
            "{who}: command {} V out of range at {} s",
            r.command_v,
            r.t_s
        );
    }
    for (i, w) in rows.windows(2).enumerate() {
        if w[1].mode == safe && w[0].mode == safe {
            let dv = (w[1].command_v - w[0].command_v).abs();
            f.worst_safe_slew_v = f.worst_safe_slew_v.max(dv);
            assert!(
                dv <= slew * row_s + 1e-9,
                "{who}: safe command slewed {dv} V in a row at {} s",
                w[1].t_s
            );
        }
        if w[1].mode == safe && w[0].mode != safe {
            f.safe_entries += 1;
            f.entries.push((w[1].t_s, false, w[1].peer_age_s));
            // A stale master stream (not a lost rig) is the cause when the stream is old.
            let age = w[1].peer_age_s;
            if age >= stale {
                f.worst_safe_age_s = f.worst_safe_age_s.max(age);
                // In the loop's time: the row before was not past the timeout by two periods.
                assert!(
                    w[0].peer_age_s <= stale + 2.0 * period,
                    "{who}: still not safe {} s after the master's last message (timeout {stale} s)",
                    w[0].peer_age_s
                );
                // On the wall clock: the timeout, two periods and one row, plus however late
                // the loop woke for this row (a loaded 2-core host preempts it; the summary
                // counts those misses).
                let late = (w[1].t_s - w[0].t_s - row_s).max(0.0);
                f.worst_safe_late_s = f.worst_safe_late_s.max(late);
                if late > stale {
                    f.starved_safe_entries += 1;
                    if let Some(e) = f.entries.last_mut() {
                        e.1 = true;
                    }
                }
                assert!(
                    age <= stale + 2.0 * period + row_s + late,
                    "{who}: safe {age} s after the master's last message (timeout {stale} s, loop {late} s late)"
                );
            }
        }
        if w[1].mode == engaged
            && w[0].mode != engaged
            && rows[..i].iter().any(|r| r.mode == engaged)
        {
            f.reengagements += 1;
            let lo = i.saturating_sub(5);
            let hi = (i + 50).min(rows.len() - 1);
            for v in rows[lo..=hi].windows(2) {
                let dx = (v[1].x_s_um - v[0].x_s_um).abs();
                f.worst_reengage_step_um = f.worst_reengage_step_um.max(dx);
                assert!(
                    dx <= 0.5,
                    "{who}: the stage jumped {dx} um at re-engagement ({} s)",
                    v[1].t_s
                );
            }
        }
    }
    counters_add_up(summary, who);
    // Whatever the network did, the master's reference stayed one a hand gives.
    assert_eq!(
        summary["implausible_reference_periods"], 0,
        "{who}: {summary}"
    );
    f
}

/// A node's receive counters: every rejection is counted in one bucket, and no more messages
/// were accepted than arrived well formed.
fn counters_add_up(summary: &Value, who: &str) {
    let rx = &summary["rx"];
    let n = |k: &str| rx[k].as_u64().unwrap_or(0);
    let rejected = n("bad_length")
        + n("bad_version")
        + n("bad_kind")
        + n("malformed")
        + n("non_finite")
        + n("stale_seq");
    let accepted =
        summary["accepted"].as_u64().unwrap() + summary["out_of_order"].as_u64().unwrap();
    assert!(
        accepted + rejected + n("foreign_session") <= n("received"),
        "{who}: {accepted} taken + {rejected} rejected + {} foreign > {} received",
        n("foreign_session"),
        n("received")
    );
}

/// A counter of netem's stats: a missing key fails, so a renamed one cannot read as 0.
fn counter(s: &Value, k: &str) -> u64 {
    s[k].as_u64()
        .unwrap_or_else(|| panic!("netem stats lack `{k}`: {s}"))
}

/// netem's own books once nothing is in flight: per direction, every packet that came in and
/// every duplicate it made went out, failed to send, was dropped for a counted cause, or is
/// still queued.
fn netem_adds_up(stats: &Value) {
    for dir in ["up", "down"] {
        let s = &stats["links"][0][dir];
        let n = |k: &str| counter(s, k);
        let came = n("packets_in") + n("duplicated");
        let went = n("packets_out")
            + n("send_errors")
            + n("dropped_loss")
            + n("dropped_blackhole")
            + n("dropped_queue")
            + n("queued");
        assert_eq!(
            came, went,
            "netem {dir}: in + duplicated != out + send errors + dropped + queued: {s}"
        );
    }
}

/// netem's stats once it holds nothing and counts nothing new (the nodes have exited): its
/// books can then be checked exactly.
fn netem_drained_stats(control: &str) -> Value {
    let mut last = netem_stats(control);
    for _ in 0..50 {
        std::thread::sleep(Duration::from_millis(100));
        let next = netem_stats(control);
        let idle = ["up", "down"].iter().all(|d| {
            let s = &next["links"][0][*d];
            counter(s, "queued") == 0
                && counter(s, "packets_in") == counter(&last["links"][0][*d], "packets_in")
        });
        last = next;
        if idle {
            return last;
        }
    }
    panic!("netem still holds or receives packets 5 s after both nodes exited: {last}")
}

fn line(row: &str, f: &Figures, more: &str) {
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr().lock(),
        "FAULT {row}: safe entries {}, worst stream age at safe {:.4} s (loop late {:.4} s), re-engagements {}, worst step at re-engagement {:.3} um, worst safe slew {:.3} V/row{more}",
        f.safe_entries, f.worst_safe_age_s, f.worst_safe_late_s, f.reengagements, f.worst_reengage_step_um, f.worst_safe_slew_v
    );
}

#[test]
fn the_slave_killed_and_restarted() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ep = format!("tcp/127.0.0.1:{}", free_port(false).unwrap());
    let mut s1 = slave(d, "slave1", &ep, &[]);
    let (_n, via, _c) = netem(d, "netem", "tcp", 0, &ep, &["delay_ms=50"]);
    let mut m = master(d, "master", &via, 14, &[]);
    wait_task(d, &mut m, 2.0);
    s1.kill();
    std::thread::sleep(Duration::from_millis(1000));
    let mut s2 = slave(d, "slave2", &ep, &[]);
    let ms = finish_master(&mut m, TASK_WITHIN);
    let second = finish_slave(d, &mut s2);
    let mr = master_rows(d, "master", &ms);
    let f = check(&second.rows, &second.summary, "slave2");
    assert!(
        second
            .rows
            .iter()
            .any(|r| r.mode == SlaveMode::Engaged.code()),
        "the new slave engaged"
    );
    assert_eq!(
        ms["rx"]["session_changes"], 2,
        "the master followed the new slave: {}",
        ms["rx"]
    );
    // The master faded its force feedback while the slave was gone.
    assert!(mr
        .windows(2)
        .all(|w| (w[1].feedback - w[0].feedback).abs() <= 0.006));
    assert!(mr.iter().any(|r| r.task_s > 2.5 && r.feedback == 0.0));
    counters_add_up(&ms, "master");
    // The new slave came up to a live master: it aligned and engaged without going safe.
    assert_eq!(
        f.safe_entries - f.starved_safe_entries,
        0,
        "the restarted slave went safe: {f:?}"
    );
    line("slave SIGKILL + restart", &f, "");
}

#[test]
fn the_master_killed_and_restarted() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ep = format!("tcp/127.0.0.1:{}", free_port(false).unwrap());
    let mut s = slave(d, "slave", &ep, &[]);
    let (_n, via, _c) = netem(d, "netem", "tcp", 0, &ep, &["delay_ms=50"]);
    let mut m1 = master(d, "master1", &via, 60, &[]);
    wait_task(d, &mut m1, 2.0);
    let killed = mono_s();
    m1.kill();
    std::thread::sleep(Duration::from_millis(1000));
    let mut m2 = master(d, "master2", &via, 6, &[]);
    let ms = finish_master(&mut m2, TASK_WITHIN);
    let inc = finish_slave(d, &mut s);
    master_rows(d, "master2", &ms);
    let f = check(&inc.rows, &inc.summary, "slave");
    let t0 = inc.summary["clock_origin_ns"].as_f64().unwrap() * 1e-9;
    let first_safe = inc
        .rows
        .iter()
        .find(|r| r.mode == SlaveMode::Safe.code() && t0 + r.t_s > killed)
        .expect("the slave went safe");
    let after = t0 + first_safe.t_s - killed;
    // The stale timeout after the kill (the master's last messages still in netem's 50 ms
    // are delivered or not: measured 0.252 s), within two periods, a row, and that 50 ms.
    let c = cfg();
    let (stale, period) = (c.engage.stale_timeout_s, 1.0 / c.slave.control.rate_hz);
    let row_s = 1.0 / c.link.exchange_rate_hz;
    assert!(
        after >= stale - 0.002
            && after <= stale + 0.05 + 2.0 * period + row_s + f.worst_safe_late_s,
        "safe {after:.4} s after the master was killed (timeout {stale} s): {f:?}"
    );
    assert!(f.reengagements >= 1, "the slave engaged the new master");
    assert_eq!(
        inc.summary["rx"]["session_changes"], 2,
        "{}",
        inc.summary["rx"]
    );
    line(
        "master SIGKILL + restart",
        &f,
        &format!(", safe {after:.3} s after the kill (master messages still in netem's 50 ms)"),
    );
}

#[test]
fn netem_killed_and_restarted_on_its_port() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ep = format!("tcp/127.0.0.1:{}", free_port(false).unwrap());
    let mut s = slave(d, "slave", &ep, &[]);
    let port = free_port(false).unwrap();
    let (mut n1, via, _c) = netem(d, "netem1", "tcp", port, &ep, &["delay_ms=50"]);
    let mut m = master(d, "master", &via, 14, &[]);
    wait_task(d, &mut m, 2.0);
    n1.kill();
    std::thread::sleep(Duration::from_millis(1000));
    let (_n2, _, _) = netem(d, "netem2", "tcp", port, &ep, &["delay_ms=50"]);
    let ms = finish_master(&mut m, TASK_WITHIN);
    let inc = finish_slave(d, &mut s);
    master_rows(d, "master", &ms);
    let f = check(&inc.rows, &inc.summary, "slave");
    assert!(f.safe_entries >= 1 && f.reengagements >= 1, "{f:?}");
    line("netem SIGKILL + restart", &f, "");
}

#[test]
fn a_two_second_partition_each_way() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ep = format!("tcp/127.0.0.1:{}", free_port(false).unwrap());
    let mut s = slave(d, "slave", &ep, &[]);
    let (_n, via, control) = netem(d, "netem", "tcp", 0, &ep, &["delay_ms=50"]);
    let mut m = master(d, "master", &via, 20, &[]);
    wait_task(d, &mut m, 2.0);
    // Each cut's moment on the host's monotonic clock (the nodes' rows count from their own
    // `clock_origin_ns` on it).
    let mut cuts = Vec::new();
    for dir_ in ["up", "down"] {
        let at = mono_s();
        ctl(&control, &[&format!("{dir_}.blackhole=true")]);
        std::thread::sleep(Duration::from_secs(2));
        ctl(&control, &[&format!("{dir_}.blackhole=false")]);
        cuts.push((dir_, at, mono_s()));
        std::thread::sleep(Duration::from_secs(5));
    }
    let ms = finish_master(&mut m, TASK_WITHIN);
    let inc = finish_slave(d, &mut s);
    let mr = master_rows(d, "master", &ms);
    let f = check(&inc.rows, &inc.summary, "slave");
    assert!(
        f.safe_entries >= 2 && f.reengagements >= 2,
        "safe and back, once per direction: {f:?}"
    );
    // Each safe entry belongs to one cut, and says which way it was cut. Up (master to
    // slave): the slave's master stream went stale, at the earliest the stale timeout after
    // the cut. Down: the master's stream of the slave went stale and the master said so; the
    // slave's own stream of the master stayed live. Either way before the timeout after the
    // heal and the 50 ms the held bytes still travel.
    let origin = |summary: &Value| summary["clock_origin_ns"].as_f64().unwrap() * 1e-9;
    let (slave_t0, master_t0) = (origin(&inc.summary), origin(&ms));
    let stale = cfg().engage.stale_timeout_s;
    let t_of = |t: f64| t - cuts[0].1;
    let shown: Vec<(f64, f64)> = f
        .entries
        .iter()
        .map(|&(t, _, age)| (t_of(slave_t0 + t), age))
        .collect();
    for &(dir_, cut, heal) in &cuts {
        let within: Vec<&(f64, bool, f64)> = f
            .entries
            .iter()
            .filter(|(t, _, _)| {
                let t = slave_t0 + t;
                t >= cut + stale - 0.002 && t <= heal + stale + 0.1
            })
            .collect();
        assert_eq!(
            within.len(),
            1,
            "the {dir_} cut ({:.3} s after the first) sent the slave safe {} times: entries (s after the first cut, stream age) {shown:?}",
            t_of(cut),
            within.len()
        );
        let age = within[0].2;
        let master_saw_stale = mr.iter().any(|r| {
            let t = master_t0 + r.t_s;
            t >= cut && t <= heal + 0.1 && r.peer_age_s >= stale
        });
        match dir_ {
            "up" => assert!(
                age >= stale,
                "the up cut's safe entry came with the master stream {age} s old: {shown:?}"
            ),
            _ => assert!(
                age < stale && master_saw_stale,
                "the down cut's safe entry: the slave's master stream {age} s old, the master saw the slave stale: {master_saw_stale}; {shown:?}"
            ),
        }
    }
    assert_eq!(
        f.safe_entries - f.starved_safe_entries,
        2,
        "safe entries outside the cuts: {f:?}"
    );
    assert!(mr
        .windows(2)
        .all(|w| (w[1].feedback - w[0].feedback).abs() <= 0.006));
    line("2 s partition, up then down", &f, "");
}

/// What netem did to one direction over a row's impaired stretch (counters after minus before
/// the impairment was set; delays over its last 4096 packets).
#[derive(Debug)]
struct Applied {
    packets_in: u64,
    dropped_loss: u64,
    duplicated: u64,
    reordered: u64,
    delay_p50_ms: f64,
    delay_p99_ms: f64,
}

impl Applied {
    fn of(before: &Value, after: &Value, dir: &str) -> Applied {
        let (b, a) = (&before["links"][0][dir], &after["links"][0][dir]);
        let d = |k: &str| counter(a, k) - counter(b, k);
        let ms = |k: &str| {
            a["delay_us"][k]
                .as_f64()
                .unwrap_or_else(|| panic!("netem stats lack `delay_us.{k}`: {a}"))
                * 1e-3
        };
        Applied {
            packets_in: d("packets_in"),
            dropped_loss: d("dropped_loss"),
            duplicated: d("duplicated"),
            reordered: d("reordered"),
            delay_p50_ms: ms("p50"),
            delay_p99_ms: ms("p99"),
        }
    }

    fn fraction(&self, n: u64) -> f64 {
        n as f64 / self.packets_in.max(1) as f64
    }

    /// Asserts the fraction `n / packets_in` is within `sds` binomial standard deviations
    /// (inflated by `inflation` for correlated drops) of `p`, on at least 5000 packets.
    fn assert_fraction(&self, what: &str, dir: &str, n: u64, p: f64, inflation: f64) {
        let sds = 6.0;
        let tol = sds * (p * (1.0 - p) * inflation / self.packets_in as f64).sqrt();
        assert!(
            self.packets_in >= 5000 && (self.fraction(n) - p).abs() <= tol,
            "netem {dir}: {what} {n} of {} ({:.4}), expected {p} ± {tol:.4}: {self:?}",
            self.packets_in,
            self.fraction(n)
        );
    }
}

/// One impaired UDP row's outcome: what netem did each way and the yardstick over the
/// recordings.
struct Impaired {
    up: Applied,
    down: Applied,
    yard: teleop_common::metrics::yardstick::Yardstick,
}

/// A UDP run with netem impairing both directions from the start of the operator's task
/// (after `base` alone while Zenoh's handshake runs: see RELIABILITY.md, "Known limits"); the
/// slave must stay engaged (these links lose, burst, jitter, duplicate and reorder, but never
/// go quiet for the watchdog's 0.25 s). `delay_max_s`: the longest one-way delay the settings
/// give, for matching a safe entry to a stall of the master's loop. The stage is judged
/// against the master's command as it arrived (the yardstick), not against the reference the
/// slave chose to follow. The row's caller asserts what its impairment did.
fn impaired_udp(row: &str, base: &[&str], sets: &[&str], delay_max_s: f64) -> Impaired {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ep = format!("udp/127.0.0.1:{}", free_port(true).unwrap());
    let mut s = slave(d, "slave", &ep, &[]);
    let (_n, via, control) = netem(d, "netem", "udp", 0, &ep, base);
    let mut m = master(d, "master", &via, 10, &[]);
    wait_task(d, &mut m, 0.0);
    let before = netem_stats(&control);
    ctl(&control, sets);
    let ms = finish_master(&mut m, TASK_WITHIN);
    let inc = finish_slave(d, &mut s);
    let stats = netem_drained_stats(&control);
    let mr = master_rows(d, "master", &ms);
    let f = check(&inc.rows, &inc.summary, "slave");
    let origin = |summary: &Value| summary["clock_origin_ns"].as_f64().unwrap() * 1e-9;
    let master_stalls = master_loop_stalls(&mr, origin(&ms));
    netem_adds_up(&stats);
    let samples = |r: &[SlaveRecord]| r.iter().map(SlaveRecord::sample).collect::<Vec<_>>();
    let msamples: Vec<_> = mr.iter().map(|r| r.sample(None)).collect();
    let yard = teleop_common::metrics::yardstick::measure(
        &samples(&inc.rows),
        &msamples,
        None,
        Default::default(),
    );
    let (up, down) = (
        Applied::of(&before, &stats, "up"),
        Applied::of(&before, &stats, "down"),
    );
    line(
        row,
        &f,
        &format!(
            ", engaged after {:.1} s, slave accepted {} / received {} / out of order {}, master out of order {}; netem up: in {} lost {} duplicated {} reordered {} delay p50/p99 {:.1}/{:.1} ms; down: in {} lost {} duplicated {} reordered {} delay p50/p99 {:.1}/{:.1} ms; stage against the command RMS {:.4} um, at most {:.4} um",
            ms["engaged_after_s"].as_f64().unwrap_or(f64::NAN),
            inc.summary["accepted"], inc.summary["rx"]["received"], inc.summary["out_of_order"], ms["out_of_order"],
            up.packets_in, up.dropped_loss, up.duplicated, up.reordered, up.delay_p50_ms, up.delay_p99_ms,
            down.packets_in, down.dropped_loss, down.duplicated, down.reordered, down.delay_p50_ms, down.delay_p99_ms,
            yard.command_error_rms_free_um.unwrap_or(f64::NAN),
            yard.command_error_max_free_um.unwrap_or(f64::NAN),
        ),
    );
    assert!(yard.stable, "{row}: {yard:?}");
    let stale = cfg().engage.stale_timeout_s;
    // Past the harness's capture, as the FAULT lines: the run's log shows it.
    let note = |text: String| {
        use std::io::Write;
        let _ = writeln!(std::io::stderr().lock(), "NOTE {row}: {text}");
    };
    if f.starved_safe_entries > 0 {
        note(format!(
            "{} safe entr(y/ies) at a row the slave's loop woke {:.3} s late (past the {stale} s stale timeout): the host starved the process, not counted against the network",
            f.starved_safe_entries, f.worst_safe_late_s
        ));
    }
    let master_starved =
        master_starved_entries(&f, origin(&inc.summary), &master_stalls, delay_max_s);
    if master_starved > 0 {
        note(format!(
            "{master_starved} safe entr(y/ies) within a stall of the master's loop past the {stale} s stale timeout ({} stall(s)): its stream went quiet because the host starved it, not counted against the network",
            master_stalls.len(),
        ));
    }
    assert_eq!(
        f.safe_entries - f.starved_safe_entries - master_starved,
        0,
        "{row}: the slave went safe (worst stream age at safe {:.4} s, its loop {:.4} s late at worst; periods with an implausible master reference {})",
        f.worst_safe_age_s,
        f.worst_safe_late_s,
        inc.summary["implausible_reference_periods"]
    );
    Impaired { up, down, yard }
}

/// The stage against the master's command in free space, RMS (µm), at most `limit_um`.
fn assert_tracks(row: &str, r: &Impaired, limit_um: f64) {
    let e = r
        .yard
        .command_error_rms_free_um
        .expect("free-motion rows measured");
    assert!(
        e <= limit_um,
        "{row}: the stage was {e:.4} um RMS off the master's command (limit {limit_um} um): {:?}",
        r.yard
    );
}

#[test]
fn twenty_percent_udp_loss() {
    let row = "20 % UDP loss";
    let r = impaired_udp(row, &["delay_ms=50"], &["loss=0.2"], 0.05);
    for (dir, a) in [("up", &r.up), ("down", &r.down)] {
        a.assert_fraction("lost", dir, a.dropped_loss, 0.2, 1.0);
    }
    assert_tracks(row, &r, LOSSY_TRACKS_UM);
}

#[test]
fn gilbert_elliott_loss_bursts() {
    // Bursts of 1/0.3 ≈ 3 packets, entered with probability 0.05: p/(p+r) ≈ 14.3 % lost. The
    // losses are correlated (the state's memory is 1 − p − r = 0.65): the variance of their
    // fraction is (1 + 0.65)/(1 − 0.65) ≈ 4.7 times a binomial's.
    let row = "Gilbert-Elliott bursts";
    let r = impaired_udp(row, &["delay_ms=50"], &["ge_p=0.05", "ge_r=0.3"], 0.05);
    for (dir, a) in [("up", &r.up), ("down", &r.down)] {
        a.assert_fraction("lost", dir, a.dropped_loss, 0.05 / 0.35, 4.7);
    }
    assert_tracks(row, &r, LOSSY_TRACKS_UM);
}

#[test]
fn correlated_jitter_of_150_ms() {
    let row = "150 ms correlated jitter";
    let r = impaired_udp(
        row,
        &["delay_ms=200"],
        &[
            "jitter_ms=150",
            "jitter_dist=normal",
            "jitter_correlation=0.99",
        ],
        1.0,
    );
    for (dir, a) in [("up", &r.up), ("down", &r.down)] {
        assert!(
            a.delay_p99_ms - a.delay_p50_ms >= JITTER_SPREAD_MS,
            "netem {dir}: delays p50 {:.1} ms, p99 {:.1} ms: no jitter",
            a.delay_p50_ms,
            a.delay_p99_ms
        );
    }
    // Datagrams overtake each other as the delay falls; Zenoh's transport drops the overtaken
    // ones by its own sequence numbers before the nodes see them (their `stale_seq` and
    // `out_of_order` stay 0: measured).
    assert_tracks(row, &r, 0.2);
}

#[test]
fn duplication_and_reordering() {
    let row = "duplication and reordering";
    let r = impaired_udp(
        row,
        &["delay_ms=50"],
        &["duplicate=0.1", "reorder=0.1"],
        0.05,
    );
    for (dir, a) in [("up", &r.up), ("down", &r.down)] {
        a.assert_fraction("duplicated", dir, a.duplicated, 0.1, 1.0);
        a.assert_fraction("reordered", dir, a.reordered, 0.1, 1.0);
    }
    // Zenoh's transport drops duplicated and overtaken frames by its own sequence numbers:
    // the nodes never see them (as for jitter).
    assert_tracks(row, &r, 0.07);
}

/// Free-space tracking of the master's command on the lossy UDP rows (µm RMS): measured
/// 0.0137–0.0216 µm over four runs of each (three on a loaded host, half the slave's periods
/// late), 0.014 µm without impairment. The other rows' bounds, by their measured 0.113–0.123
/// µm (jitter) and 0.037–0.045 µm (duplication and reordering), stand in their tests.
const LOSSY_TRACKS_UM: f64 = 0.04;
/// The least spread (p99 − p50) of the jittered delays (ms): σ = 150 ms gives 2.33 σ ≈ 350 ms
/// for a normal (285 and 314 ms measured over netem's last 4096 packets); a link without
/// jitter, 6 ms.
const JITTER_SPREAD_MS: f64 = 150.0;

#[test]
fn a_delay_step_past_what_the_gains_pass_for() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ep = format!("tcp/127.0.0.1:{}", free_port(false).unwrap());
    let mut s = slave(d, "slave", &ep, &[]);
    let (_n, via, control) = netem(d, "netem", "tcp", 0, &ep, &["delay_ms=100"]);
    let mut m = master(d, "master", &via, 24, &[]);
    wait_task(d, &mut m, 2.0);
    ctl(&control, &["delay_ms=1500"]);
    let ms = finish_master(&mut m, TASK_WITHIN);
    let inc = finish_slave(d, &mut s);
    let mr = master_rows(d, "master", &ms);
    let f = check(&inc.rows, &inc.summary, "slave");
    let limit = ms["delay_limit_s"]
        .as_f64()
        .expect("the gains' delay limit");
    assert!(ms["over_delay_episodes"].as_u64().unwrap() >= 1, "{ms}");
    // Whenever the measured round trip was over the limit, the force feedback was (fading) off
    // after the fade time.
    let fade = cfg().master.control.force_fade_s;
    let over: Vec<&MasterRecord> = mr.iter().filter(|r| r.rtt_s > limit).collect();
    assert!(over.len() > 1000, "the round trip went past {limit} s");
    let settled = over.iter().skip((fade * 1000.0) as usize + 10);
    assert!(
        settled.clone().all(|r| r.feedback == 0.0),
        "force feedback stayed on past the limit"
    );
    let log = std::fs::read_to_string(d.join("master.log")).unwrap();
    assert!(
        log.contains("exceeds the largest total delay these gains pass"),
        "the master did not say so"
    );
    // The step's gap may send the slave safe: this row's own fault, reported, not refused.
    let mut limits = teleop_common::metrics::StabilityLimits::default();
    limits.yardstick.allow_disengagement = true;
    let metrics = teleop_common::sim::metrics_of(&inc.rows, &mr, None, limits);
    assert!(metrics.stable, "{:?}", metrics.unstable_reason);
    line(
        "delay step 0.2 s to 3 s",
        &f,
        &format!(
            ", gains pass up to {limit:.3} s; force feedback held off for {:.1} s",
            ms["over_delay_s"].as_f64().unwrap()
        ),
    );
}

/// The delay grows from 10 ms to 1.5 s each way (the queue fills), then falls to 5 ms at
/// once: the upstream queue's 1.5 s of messages arrive within milliseconds. The slave lets at
/// most `engage.max_backlog_s` of that motion through at speed, then holds, and aligns again
/// once the messages come in real time.
#[test]
fn a_delay_that_falls_drains_a_backlog_the_slave_does_not_replay() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ep = format!("tcp/127.0.0.1:{}", free_port(false).unwrap());
    let extra: Vec<String> = std::env::var("TELEOP_TEST_SLAVE_CONFIG")
        .map(|c| vec!["--config".into(), c])
        .unwrap_or_default();
    let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
    let mut s = slave(d, "slave", &ep, &extra);
    // Zenoh's handshake does not complete within its open timeout at 1.5 s each way: connect
    // at 10 ms, then let the delay grow.
    let (_n, via, control) = netem(d, "netem", "tcp", 0, &ep, &["delay_ms=10"]);
    let mut m = master(d, "master", &via, 16, &[]);
    wait_task(d, &mut m, 2.0);
    ctl(&control, &["delay_ms=1500"]);
    std::thread::sleep(Duration::from_secs(5));
    ctl(&control, &["delay_ms=5"]);
    let ms = finish_master(&mut m, TASK_WITHIN);
    let inc = finish_slave(d, &mut s);
    let f = check(&inc.rows, &inc.summary, "slave");
    // The reference path the slave followed faster than 100 um/s (a hand's is 30 um/s at
    // most), against the most the operator moved in any max_backlog_s. The speed is over the
    // rows' wall-clock gap: after a late wake-up the reference has moved by the hand's motion
    // over the whole gap, which is not a queue replayed.
    let engaged = SlaveMode::Engaged.code();
    let row_s = 1.0 / cfg().link.exchange_rate_hz;
    let fast_path_um: f64 = inc
        .rows
        .windows(2)
        .filter(|w| w[0].mode == engaged && w[1].mode == engaged)
        .map(|w| {
            let dx = (w[1].x_ref_um - w[0].x_ref_um).abs();
            (dx, dx / (w[1].t_s - w[0].t_s).max(row_s))
        })
        .filter(|&(_, speed_um_s)| speed_um_s > 100.0)
        .map(|(dx, _)| dx)
        .sum();
    let window = (cfg().engage.max_backlog_s * 1000.0) as usize;
    let mr = master_rows(d, "master", &ms);
    let step: Vec<f64> = mr
        .windows(2)
        .map(|w| (w[1].x_master_um - w[0].x_master_um).abs())
        .collect();
    let operator_um = step
        .windows(window.min(step.len()).max(1))
        .map(|w| w.iter().sum::<f64>())
        .fold(0.0, f64::max);
    eprintln!(
        "delay 1.5 s -> 5 ms: backlogs {}, safe entries {}, reference path followed at speed {fast_path_um:.2} um (the operator's most in {window} ms: {operator_um:.2} um)",
        inc.summary["backlog_episodes"], f.safe_entries
    );
    let log = std::fs::read_to_string(d.join("slave.log")).unwrap();
    assert!(
        inc.summary["backlog_episodes"].as_u64() >= Some(1),
        "{}",
        inc.summary
    );
    assert!(log.contains("arrive faster than they were sent"), "{log}");
    assert!(f.reengagements >= 1, "{f:?}");
    assert!(
        // About the operator's motion in one max_backlog_s (the guard's window). Measured on
        // an idle host 10.92, 12.25 and 12.14 um against the operator's 14.51 um, 12.45 and
        // 15.75 um under four busy loops; without the guard (TELEOP_TEST_SLAVE_CONFIG with
        // max_backlog_s = 1e6) the whole queue, 18.66 um. (A guard at twice the window, 1.2 s,
        // measured 11.99 um: this bound does not tell it from the shipped one.)
        fast_path_um <= 1.1 * operator_um + 0.5,
        "{fast_path_um} um of the queue replayed at speed (the operator's most in {window} ms: {operator_um} um)"
    );
}

#[test]
fn a_recording_disk_that_fills_up() {
    let _g = heavy();
    if !Path::new("/dev/full").exists() {
        crate::prerequisite::skip(
            "devfull",
            "a_recording_disk_that_fills_up",
            "/dev/full is absent",
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ep = format!("tcp/127.0.0.1:{}", free_port(false).unwrap());
    let s = start(
        d,
        "slave",
        &[],
        &bin("slave-node"),
        &[
            "--listen",
            &ep,
            "--record",
            "/dev/full",
            "--scenario",
            "free-motion",
            "--delay",
            "0,0",
        ],
    );
    s.wait_line("SLAVE READY ", Duration::from_secs(60))
        .unwrap();
    let mut m = master(d, "master", &ep, 6, &[]);
    let ms = finish_master(&mut m, TASK_WITHIN);
    let mut s = s;
    let status = s.stop(Duration::from_secs(15)).unwrap();
    let summary = s
        .wait_line("SLAVE SUMMARY ", Duration::from_secs(5))
        .unwrap();
    // The run went on to the end; the recording is marked incomplete with one clear error.
    assert_eq!(status.code(), Some(1), "{status}");
    let r = &summary["recording"];
    assert_eq!(r["complete"], false, "{r}");
    assert!(
        r["error"].as_str().unwrap().contains("No space left"),
        "{r}"
    );
    assert!(summary["engaged_s"].as_f64().unwrap() > 4.0, "{summary}");
    let log = std::fs::read_to_string(d.join("slave.log")).unwrap();
    let errors: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("ERROR") || l.contains("error:"))
        .collect();
    assert_eq!(
        errors.len(),
        2,
        "one error when it happened, one at exit: {errors:?}"
    );
    let mr = master_rows(d, "master", &ms);
    assert!(mr.iter().any(|r| r.slave_mode == SlaveMode::Engaged.code()));
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr().lock(),
        "FAULT recording disk full: run went on (engaged {:.1} s), recording closed at {} rows, {} lost, error {:?}",
        summary["engaged_s"].as_f64().unwrap(),
        r["rows"],
        r["lost_rows"],
        r["error"]
    );
}

/// A recording on a file system that fills up (a 200 KiB tmpfs) ends with a whole row: the
/// CSV is cut back to its last newline, so a strict reader takes it (it ended mid-row).
#[test]
fn a_recording_on_a_full_file_system_ends_with_a_whole_row() {
    let _g = crate::util::cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let full = d.join("full");
    std::fs::create_dir(&full).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=200k", "tmpfs"])
        .arg(&full)
        .status()
        .is_ok_and(|s| s.success());
    if !mounted {
        crate::prerequisite::skip(
            "tmpfs",
            "a_recording_on_a_full_file_system_ends_with_a_whole_row",
            "a tmpfs cannot be mounted (needs root)",
        );
        return;
    }
    struct Unmount<'a>(&'a Path);
    impl Drop for Unmount<'_> {
        fn drop(&mut self) {
            let _ = std::process::Command::new("umount").arg(self.0).status();
        }
    }
    let _unmount = Unmount(&full);
    let ep = format!("tcp/127.0.0.1:{}", free_port(false).unwrap());
    let mut s = start(
        d,
        "slave",
        &[],
        &bin("slave-node"),
        &["--listen", &ep, "--record", "full/s.csv"],
    );
    s.wait_line("SLAVE READY ", Duration::from_secs(60))
        .unwrap();
    // A row a millisecond fills 200 KiB in about a second and a half.
    std::thread::sleep(Duration::from_secs(4));
    let status = s.stop(Duration::from_secs(15)).unwrap();
    let summary = s
        .wait_line("SLAVE SUMMARY ", Duration::from_secs(5))
        .unwrap();
    assert_eq!(status.code(), Some(1), "{status}");
    let r = &summary["recording"];
    assert!(
        r["complete"] == false && r["error"].as_str().unwrap().contains("No space left"),
        "{r}"
    );
    let text = std::fs::read_to_string(full.join("s.csv")).unwrap();
    assert!(
        text.ends_with('\n'),
        "ends mid-row: {:?}",
        &text[text.len().saturating_sub(80)..]
    );
    let rows = parse_slave(&text).unwrap();
    eprintln!(
        "full file system: {} whole rows kept ({} bytes), {} rows counted written",
        rows.len(),
        text.len(),
        r["rows"]
    );
    // The file filled the 200 KiB to within one row (measured: 204 719 and 204 673 bytes kept,
    // 1295 and 1294 rows), not cut back to the last flush (1002 rows before the fix).
    let longest = text.lines().map(str::len).max().unwrap_or(0);
    assert!(
        text.len() + longest + 1 >= 200 * 1024,
        "{} bytes kept of a 200 KiB file system (rows up to {longest} bytes): cut back further than the last whole row",
        text.len()
    );
}

#[test]
fn a_rig_that_answers_garbage() {
    let _g = heavy();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (plant, rig) = plant_serve(
        d,
        "plant",
        &[
            "--role",
            "slave",
            "--scenario",
            "free-motion",
            "--garbage-from",
            "8",
            "--garbage-for",
            "1",
        ],
    );
    let ep = format!("tcp/127.0.0.1:{}", free_port(false).unwrap());
    let mut s = slave(
        d,
        "slave",
        &ep,
        &["--driver", "udp", "--rig", &rig, "--allow-uncalibrated"],
    );
    let mut m = master(d, "master", &ep, 10, &[]);
    let ms = finish_master(&mut m, TASK_WITHIN);
    let inc = finish_slave(d, &mut s);
    master_rows(d, "master", &ms);
    let mut plant = plant;
    assert!(plant.stop(Duration::from_secs(10)).unwrap().success());
    let garbage = plant
        .wait_line("PLANT SUMMARY ", Duration::from_secs(5))
        .unwrap()["garbage"]
        .as_u64()
        .unwrap();
    let f = check(&inc.rows, &inc.summary, "slave");
    let st = &inc.summary["driver_stats"];
    let bad = st["bad_length"].as_u64().unwrap()
        + st["bad_version"].as_u64().unwrap()
        + st["bad_kind"].as_u64().unwrap()
        + st["non_finite"].as_u64().unwrap()
        + st["out_of_range"].as_u64().unwrap();
    assert_eq!(bad, garbage, "every garbage reply counted: {st}");
    assert!(
        inc.summary["hardware_losses"].as_u64().unwrap() >= 1,
        "{}",
        inc.summary
    );
    // While the rig was lost the slave was safe (`check` holds the command's slew there, row
    // to row within each episode), and it re-aligned afterwards.
    assert!(f.safe_entries >= 1 && f.reengagements >= 1, "{f:?}");
    line(
        "rig answering garbage for 1 s",
        &f,
        &format!(", {garbage} garbage replies, all counted"),
    );
}

/// The invariants' classification of a safe entry: after a gap in the slave's own rows longer
/// than the stale timeout (its loop did not run), or in the master's (it sent nothing), the
/// entry is the host's starvation; after a stale master stream with both loops on time, it is
/// the network's.
#[test]
fn a_safe_entry_after_a_loop_stalled_is_classed_as_starvation() {
    let (safe, engaged) = (SlaveMode::Safe.code(), SlaveMode::Engaged.code());
    let row = |t_s: f64, mode: u8, peer_age_s: f64| SlaveRecord {
        t_s,
        mode,
        peer_age_s,
        command_v: 20.0,
        ..Default::default()
    };
    let summary = serde_json::json!({
        "rx": {"received": 0},
        "accepted": 0,
        "out_of_order": 0,
        "implausible_reference_periods": 0,
    });
    // Engaged at 1 kHz, then the loop stalls for 2 s: its next row is safe, the stream 2 s old.
    let starved = [
        row(0.000, engaged, 0.001),
        row(0.001, engaged, 0.001),
        row(2.001, safe, 2.0),
        row(2.002, safe, 2.001),
    ];
    let f = check(&starved, &summary, "starved");
    assert_eq!((f.safe_entries, f.starved_safe_entries), (1, 1), "{f:?}");
    // The loop on time, the stream going stale: the network's.
    let stale = cfg().engage.stale_timeout_s;
    let quiet = [
        row(0.000, engaged, stale - 0.001),
        row(0.001, safe, stale),
        row(0.002, safe, stale + 0.001),
    ];
    let f = check(&quiet, &summary, "quiet");
    assert_eq!((f.safe_entries, f.starved_safe_entries), (1, 0), "{f:?}");
    // The same quiet stream with the master's loop stalled past the timeout: the master's
    // starvation; with it on time, the network's.
    let mrow = |t_s: f64| MasterRecord {
        t_s,
        ..Default::default()
    };
    let row_s = 1.0 / cfg().master.control.rate_hz;
    let stalled = [mrow(0.0), mrow(row_s), mrow(2.0 * row_s + stale + 0.01)];
    let stalls = master_loop_stalls(&stalled, 0.0);
    assert_eq!(stalls.len(), 1, "{stalls:?}");
    assert!((stalls[0].from_s - row_s).abs() < 1e-12, "{stalls:?}");
    assert!((stalls[0].to_s - (2.0 * row_s + stale + 0.01)).abs() < 1e-12);
    // The slave's clock started when the master's stream went quiet + the timeout (its entry
    // at 0.001 s is then 1 ms past it): explained. The same stall 5 s earlier on the shared
    // clock explains nothing (matched by time, not by count).
    let quiet_origin_s = row_s + stale;
    assert_eq!(master_starved_entries(&f, quiet_origin_s, &stalls, 0.05), 1);
    let earlier = master_loop_stalls(&stalled, -5.0);
    assert_eq!(
        master_starved_entries(&f, quiet_origin_s, &earlier, 0.05),
        0
    );
    let on_time: Vec<MasterRecord> = (0..1000).map(|i| mrow(i as f64 * row_s)).collect();
    assert!(master_loop_stalls(&on_time, 0.0).is_empty());
    assert_eq!(
        master_starved_entries(&f, quiet_origin_s, &master_loop_stalls(&on_time, 0.0), 0.05),
        0
    );
}

/// netem's books must balance exactly: a drop counted nowhere, or a renamed counter, fails.
#[test]
fn netem_books_that_do_not_balance_are_caught() {
    let dir = |uncounted: u64| {
        serde_json::json!({
            "packets_in": 100, "duplicated": 5, "packets_out": 90 - uncounted, "send_errors": 1,
            "dropped_loss": 10, "dropped_blackhole": 0, "dropped_queue": 2, "queued": 2,
        })
    };
    let stats = |up: Value| serde_json::json!({"links": [{"up": up, "down": dir(0)}]});
    netem_adds_up(&stats(dir(0)));
    let uncounted = std::panic::catch_unwind(|| netem_adds_up(&stats(dir(1))));
    assert!(uncounted.is_err(), "a drop counted nowhere passed");
    let mut renamed = dir(0);
    let v = renamed
        .as_object_mut()
        .unwrap()
        .remove("dropped_queue")
        .unwrap();
    renamed["dropped_full"] = v;
    let renamed = std::panic::catch_unwind(|| netem_adds_up(&stats(renamed)));
    assert!(renamed.is_err(), "a renamed counter passed");
}
