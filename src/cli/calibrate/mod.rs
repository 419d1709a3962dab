//! `teleop calibrate --role slave|master`: the on-rig calibration of a stage (or of a master
//! device) through the node's own `udp` driver and packets. The experiment and its analysis
//! are `common::calibration`'s (`calibration::master` for the device); this runs the plan at
//! the role's control rate, watches every answer (missing replies, saturation, position or
//! angle limits, a hand on the handle: ramp down and exit 1), records everything to CSV and
//! writes the calibration file.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use clap::Args;
use teleop_common::calibration::master::{
    analyse_master, check_master_reply, check_still, MasterPhaseKind, MasterPlan, MasterReply,
    MasterRow,
};
use teleop_common::calibration::{
    analyse, check_reply, ramp_toward, AnalysisInputs, CalibrationFile, Plan, Reply, Row,
};
use teleop_common::exit::{CliError, CliResult};
use teleop_common::hysteresis::IdentifyOptions;
use teleop_link::node::load_config;
use teleop_link::rt::{monotonic_ns, LoopTimer, Overrun};
use teleop_link::udp_driver::{RigCounts, UdpMasterDriver, UdpSlaveDriver};

use super::io::{print_json, refuse_output_over_input, refuse_shared_outputs, write_atomic};

mod summary;
use summary::{master_summary, slave_summary};
/// Which rig `teleop calibrate` drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RoleArg {
    /// The slave's piezo stage (its amplifier, stage and position sensor).
    Slave,
    /// The master's haptic device, with nobody holding its handle (`teleop plant serve --role
    /// master --hand-off` serves the simulated one so).
    Master,
}

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Which rig: the slave's stage, or the master's device (nobody holding its handle).
    #[arg(long, value_enum)]
    pub role: RoleArg,
    /// The rig's UDP address, IP:PORT (the role's packets of PROTOCOL.md).
    #[arg(long, required_unless_present = "dry_run")]
    pub rig: Option<String>,
    /// The calibration file to write (JSON; `slave-node --calibration`, `master-node
    /// --calibration`).
    #[arg(long, value_name = "FILE", required_unless_present = "dry_run")]
    pub output: Option<PathBuf>,
    /// The record (CSV, one row per control period); default: beside --output, .csv.
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// Configuration file: [calibration] (the experiment), [slave.stage] (amplifier range),
    /// [slave.nominal] (k̂), [slave.control] (rate, gains), [slave.driver] (bind, budget); for
    /// the master [calibration.master], [master.device] torque_limit_n_m, [master.nominal]
    /// lever_arm_m, [master.control] rate_hz, [master.driver].
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Print the plan (phases, durations, voltage ranges) and exit without driving anything.
    #[arg(long)]
    pub dry_run: bool,
    /// Print the calibration (with --dry-run: the plan) as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

impl CalibrateArgs {
    /// `--rig`, `--output` and the record (`--record`, else beside the output as .csv): what
    /// a run on the rig needs, for either role.
    fn rig_output_record(&self) -> Result<(&str, &Path, PathBuf), CliError> {
        let (Some(rig), Some(output)) = (&self.rig, &self.output) else {
            return Err(CliError::bad_input("--rig and --output are needed"));
        };
        let record = self
            .record
            .clone()
            .unwrap_or_else(|| output.with_extension("csv"));
        // Before the rig is driven for the whole plan.
        teleop_link::node::check_output_path("--output", output)?;
        teleop_link::node::check_output_path("--record", &record)?;
        let inputs: Vec<(&str, &Path)> = self
            .config
            .iter()
            .map(|c| ("--config", c.as_path()))
            .collect();
        for out in [
            ("--output", output.as_path()),
            ("--record", record.as_path()),
        ] {
            refuse_output_over_input(out, &inputs)?;
        }
        // Without --record the record goes beside --output as .csv: a CSV --output is that.
        let record_flag = if self.record.is_some() {
            "--record"
        } else {
            "--record (default: --output as .csv)"
        };
        refuse_shared_outputs(&[("--output", output), (record_flag, &record)])?;
        Ok((rig, output, record))
    }
}

pub fn calibrate_cmd(a: &CalibrateArgs) -> CliResult {
    if a.role == RoleArg::Master {
        return calibrate_master(a);
    }
    let mut cfg = load_config(a.config.as_deref())?;
    if let Some(r) = &a.rig {
        cfg.slave.driver.peer = r.clone();
    }
    cfg.validate().map_err(CliError::bad_input)?;
    let st = &cfg.slave.stage;
    let range = (st.voltage_min_v, st.voltage_max_v);
    let rate = cfg.slave.control.rate_hz;
    let dt = 1.0 / rate;
    let p = &cfg.calibration;
    if a.dry_run {
        let plan = Plan::new(p, range, range.0, rate)
            .map_err(|e| CliError::bad_input(format!("[calibration]: {e}")))?;
        if a.json {
            let phases = (0..plan.phases.len()).map(|i| {
                let ph = &plan.phases[i];
                let (lo, hi) = ph.v_range();
                serde_json::json!({
                    "kind": kind_name(&plan, i),
                    "start_s": ph.start_s,
                    "duration_s": ph.duration_s,
                    "voltage_min_v": lo,
                    "voltage_max_v": hi,
                })
            });
            print_plan_json("slave", rate, plan.duration_s(), plan.ticks(), phases);
        } else {
            print!("{}", plan_text(&plan, rate));
        }
        return Ok(());
    }
    let (rig, output, record) = a.rig_output_record()?;
    let mut d = UdpSlaveDriver::open(&cfg.slave.driver, range, dt)
        .map_err(|e| CliError::bad_input(format!("udp driver: {e}")))?;
    let (first, v0) = d
        .probe(300)
        .map_err(|e| CliError::failure(format!("calibrate: {e}")))?;
    let plan = Plan::new(p, range, v0, rate)
        .map_err(|e| CliError::bad_input(format!("[calibration]: {e}")))?;
    eprintln!(
        "calibrate: the rig at {rig} answers (stage at {:.3} um, amplifier at {:.2} V); {} phases, {:.1} s",
        first.x_um,
        v0,
        plan.phases.len(),
        plan.duration_s()
    );
    // The same thread setup as the nodes' loops (timer slack, SCHED_FIFO if configured).
    teleop_link::rt::setup_thread(cfg.link.timer_slack_ns, cfg.link.rt_priority);
    let run = run_plan(&mut d, &plan, p, rate, cfg.link.shared_host_spin_cap_us);
    write_record(&record, &plan, &run.rows)?;
    eprintln!("calibrate: record {}", record.display());
    if let Some(reason) = run.abort {
        return Err(CliError::failure(format!(
            "calibrate: aborted at {:.2} s ({}): {reason}; voltage ramped down to {} V at {} V/s",
            run.rows.last().map_or(0.0, |r| r.node_time_s),
            run.rows
                .last()
                .map_or("start", |r| kind_name(&plan, r.phase)),
            range.0,
            p.ramp_slew_v_per_s
        )));
    }
    eprintln!("calibrate: identifying the hysteresis model and fitting the dynamics");
    let inputs = AnalysisInputs {
        params: p,
        identify: IdentifyOptions {
            n_play: cfg.identification.n_play,
            n_dead_zone: cfg.identification.n_dead_zone,
            ..IdentifyOptions::default()
        },
        nominal_stiffness_n_per_m: cfg.slave.nominal.stiffness_n_per_m,
        impedance: &cfg.slave.impedance,
        control: &cfg.slave.control,
        driver_sensor_age: 1,
    };
    let cal = analyse(&plan, &run.rows, &inputs, rig, range)
        .map_err(|e| CliError::failure(format!("calibrate: {e}")))?;
    let summary = slave_summary(&cal);
    let file = CalibrationFile::new(cal);
    write_and_report(a.json, output, &file, &summary, d.counts())
}

/// Writes the calibration `file` to `output`, then prints it (as JSON with `--json`, else
/// `summary` and the path) and the rig's packet counts: how both roles end.
fn write_and_report(
    json: bool,
    output: &Path,
    file: &CalibrationFile,
    summary: &str,
    c: RigCounts,
) -> CliResult {
    write_atomic(output, file.to_json().as_bytes())?;
    if json {
        print_json(&serde_json::to_value(file).unwrap_or_default());
    } else {
        print!("{summary}");
        outln!("wrote {}", output.display());
    }
    eprintln!(
        "calibrate: {} commands, {} replies, {} missing, {} late",
        c.commands, c.replies, c.missing, c.late
    );
    Ok(())
}

fn kind_name(plan: &Plan, phase: usize) -> &'static str {
    use teleop_common::calibration::PhaseKind::*;
    match plan.phases[phase].kind {
        Ramp => "ramp",
        Settle => "settle",
        Noise => "noise hold",
        Sawtooth => "sawtooth",
        SmallSignal => "small-signal PRBS",
    }
}

/// The plan as `--dry-run` prints it.
/// `--dry-run --json`: the plan as one JSON object.
fn print_plan_json(
    role: &str,
    rate_hz: f64,
    duration_s: f64,
    periods: usize,
    phases: impl Iterator<Item = serde_json::Value>,
) {
    print_json(&serde_json::json!({
        "role": role,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "control_periods": periods,
        "phases": phases.collect::<Vec<_>>(),
    }));
}

fn plan_text(plan: &Plan, rate: f64) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "calibration plan at {rate} Hz: {:.1} s, {} control periods",
        plan.duration_s(),
        plan.ticks()
    );
    for (i, ph) in plan.phases.iter().enumerate() {
        let (lo, hi) = ph.v_range();
        let _ = writeln!(
            s,
            "  {:>2}. {:<18} {:>7.2} s … {:>7.2} s ({:>5.2} s)  {:>6.1} … {:>6.1} V",
            i + 1,
            kind_name(plan, i),
            ph.start_s,
            ph.start_s + ph.duration_s,
            ph.duration_s,
            lo,
            hi
        );
    }
    let _ = writeln!(
        s,
        "(the first ramp starts from the voltage the rig reports; the last one ends at rest)"
    );
    s
}

struct RunOutcome {
    rows: Vec<Row>,
    abort: Option<String>,
}

/// Runs the plan at `rate`; on a reason to stop, ramps down at the safe slew and says why.
fn run_plan(
    d: &mut UdpSlaveDriver,
    plan: &Plan,
    p: &teleop_common::calibration::CalibrationParams,
    rate: f64,
    spin_us: u64,
) -> RunOutcome {
    let dt = 1.0 / rate;
    let ticks = plan.ticks();
    let mut rows = Vec::with_capacity(ticks);
    let mut timer = LoopTimer::with_overrun(dt, spin_us, Overrun::Skip);
    let start = monotonic_ns();
    let mut missed = 0u32;
    let mut abort = None;
    let mut last_v = plan.command(0).1;
    let mut phase_seen = usize::MAX;
    let mut next_progress = 0.0;
    for k in 0..ticks {
        timer.wait();
        let (phase, v) = plan.command(k);
        if phase != phase_seen {
            phase_seen = phase;
            let ph = &plan.phases[phase];
            let (lo, hi) = ph.v_range();
            eprintln!(
                "calibrate: {:>5.1} s  phase {}/{} {} ({:.1} s, {:.1} … {:.1} V)",
                ph.start_s,
                phase + 1,
                plan.phases.len(),
                kind_name(plan, phase),
                ph.duration_s,
                lo,
                hi
            );
        }
        let t = (monotonic_ns() - start) as f64 * 1e-9;
        if t >= next_progress {
            eprintln!(
                "calibrate: {:>3.0} % ({t:.0} s of {:.0} s)",
                100.0 * k as f64 / ticks as f64,
                plan.duration_s()
            );
            next_progress += 5.0;
        }
        let reply = d.command(v).map(|r| Reply {
            rig_time_s: (r.rig_time_ns > 0).then_some(r.rig_time_ns as f64 * 1e-9),
            x_um: r.x_um,
            f_e_n: r.f_e_n,
            applied_v: r.applied_v,
        });
        rows.push(Row {
            phase,
            node_time_s: t,
            command_v: v,
            reply,
        });
        last_v = reply.map_or(v, |r| r.applied_v);
        match reply {
            None => {
                missed += 1;
                if missed > p.max_missed_in_a_row {
                    abort = Some(format!("{missed} replies in a row missing from the rig"));
                    break;
                }
            }
            Some(r) => {
                missed = 0;
                if let Err(e) = check_reply(p, v, &r) {
                    abort = Some(e);
                    break;
                }
            }
        }
    }
    if abort.is_some() {
        // Ramp down from where the amplifier is, whatever the rig answers.
        let rest = plan.phases.last().map_or(0.0, |ph| ph.to_v);
        let mut v = last_v;
        while (v - rest).abs() > 1e-9 {
            timer.wait();
            v = ramp_toward(v, rest, p.ramp_slew_v_per_s, dt);
            let _ = d.command(v);
        }
    }
    RunOutcome { rows, abort }
}

fn write_record(path: &Path, plan: &Plan, rows: &[Row]) -> CliResult {
    let mut s = String::with_capacity(rows.len() * 80);
    s.push_str("phase,kind,node_time_s,command_v,replied,rig_time_s,x_um,f_e_n,applied_v\n");
    for r in rows {
        let (ok, rt, x, f, v) = match r.reply {
            Some(p) => (
                1,
                p.rig_time_s.unwrap_or(f64::NAN),
                p.x_um,
                p.f_e_n,
                p.applied_v,
            ),
            None => (0, f64::NAN, f64::NAN, f64::NAN, f64::NAN),
        };
        let _ = writeln!(
            s,
            "{},{},{:.7},{:.6},{ok},{:.9},{:.6},{:.6},{:.6}",
            r.phase,
            kind_name(plan, r.phase),
            r.node_time_s,
            r.command_v,
            rt,
            x,
            f,
            v
        );
    }
    write_atomic(path, s.as_bytes())
}

/// A calibration file of either role (`teleop sim --calibration`), or one line naming the file
/// and what is wrong.
pub fn load_calibration(p: &Path) -> CliResult<CalibrationFile> {
    let bad = |e: String| CliError::bad_input(format!("{}: {e}", p.display()));
    let text = std::fs::read_to_string(p).map_err(|e| bad(e.to_string()))?;
    CalibrationFile::from_json(&text).map_err(bad)
}

/// `teleop calibrate --role master`.
fn calibrate_master(a: &CalibrateArgs) -> CliResult {
    let mut cfg = load_config(a.config.as_deref())?;
    if let Some(r) = &a.rig {
        cfg.master.driver.peer = r.clone();
    }
    cfg.validate().map_err(CliError::bad_input)?;
    let rate = cfg.master.control.rate_hz;
    let dt = 1.0 / rate;
    let p = &cfg.calibration.master;
    let plan = MasterPlan::new(p, cfg.master.device.torque_limit_n_m, rate)
        .map_err(|e| CliError::bad_input(format!("[calibration.master]: {e}")))?;
    if a.dry_run {
        if a.json {
            let phases = plan.phases.iter().map(|ph| {
                serde_json::json!({
                    "kind": ph.kind.name(),
                    "start_s": ph.start_s,
                    "duration_s": ph.duration_s,
                    "torque_amplitude_n_m": ph.amplitude_n_m,
                })
            });
            print_plan_json("master", rate, plan.duration_s(), plan.ticks(), phases);
        } else {
            print!("{}", master_plan_text(&plan, rate));
        }
        return Ok(());
    }
    let (rig, output, record) = a.rig_output_record()?;
    let mut d = UdpMasterDriver::open(&cfg.master.driver, dt, cfg.teleop.kp_um_per_rad, 0.0)
        .map_err(|e| CliError::bad_input(format!("udp driver: {e}")))?;
    let first = d
        .probe(300)
        .map_err(|e| CliError::failure(format!("calibrate: {e}")))?;
    eprintln!(
        "calibrate: the master rig at {rig} answers (handle at {:.4} rad, load cell {:.4} N); {} phases, {:.1} s; keep your hands off the handle",
        first.theta_rad,
        first.f_h_n,
        plan.phases.len(),
        plan.duration_s()
    );
    teleop_link::rt::setup_thread(cfg.link.timer_slack_ns, cfg.link.rt_priority);
    let run = run_master_plan(&mut d, &plan, p, rate, cfg.link.shared_host_spin_cap_us);
    write_master_record(&record, &plan, &run.rows)?;
    eprintln!("calibrate: record {}", record.display());
    if let Some(reason) = run.abort {
        return Err(CliError::failure(format!(
            "calibrate: aborted at {:.2} s ({}): {reason}; torque ramped to 0 at {} N·m/s",
            run.rows.last().map_or(0.0, |r| r.node_time_s),
            run.rows
                .last()
                .map_or("start", |r| plan.phases[r.phase].kind.name()),
            p.ramp_n_m_per_s
        )));
    }
    eprintln!("calibrate: fitting the device's inertia, damping and stiffness");
    let cal = analyse_master(&plan, &run.rows, p, cfg.master.nominal.lever_arm_m, rig)
        .map_err(|e| CliError::failure(format!("calibrate: {e}")))?;
    let summary = master_summary(&cal);
    let file = CalibrationFile::new_master(cal);
    write_and_report(a.json, output, &file, &summary, d.counts())
}

/// The master plan as `--dry-run` prints it.
fn master_plan_text(plan: &MasterPlan, rate: f64) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "master calibration plan at {rate} Hz: {:.1} s, {} control periods, nobody holding the handle",
        plan.duration_s(),
        plan.ticks()
    );
    for (i, ph) in plan.phases.iter().enumerate() {
        let _ = writeln!(
            s,
            "  {:>2}. {:<20} {:>7.2} s … {:>7.2} s ({:>5.2} s)  torque ±{:.4} N·m",
            i + 1,
            ph.kind.name(),
            ph.start_s,
            ph.start_s + ph.duration_s,
            ph.duration_s,
            ph.amplitude_n_m
        );
    }
    let _ = writeln!(
        s,
        "(the handle must be still by the end of phase 1; it ends with no torque)"
    );
    s
}

struct MasterRunOutcome {
    rows: Vec<MasterRow>,
    abort: Option<String>,
}

/// Runs the master plan at `rate`; on a reason to stop, ramps the torque to 0 and says why.
fn run_master_plan(
    d: &mut UdpMasterDriver,
    plan: &MasterPlan,
    p: &teleop_common::calibration::MasterCalibrationParams,
    rate: f64,
    spin_us: u64,
) -> MasterRunOutcome {
    let dt = 1.0 / rate;
    let ticks = plan.ticks();
    let mut rows: Vec<MasterRow> = Vec::with_capacity(ticks);
    let mut timer = LoopTimer::with_overrun(dt, spin_us, Overrun::Skip);
    let start = monotonic_ns();
    let mut missed = 0u32;
    let mut abort = None;
    let mut last_u = 0.0;
    let mut phase_seen = usize::MAX;
    let mut next_progress = 0.0;
    for k in 0..ticks {
        timer.wait();
        let (phase, u) = plan.command(k);
        if phase != phase_seen {
            // The end of the still hold: nobody may be moving the handle.
            if phase_seen != usize::MAX && plan.phases[phase_seen].kind == MasterPhaseKind::Still {
                if let Err(e) = check_still(p, &rows) {
                    abort = Some(e);
                    break;
                }
            }
            phase_seen = phase;
            let ph = &plan.phases[phase];
            eprintln!(
                "calibrate: {:>5.1} s  phase {}/{} {} ({:.1} s, ±{:.4} N·m)",
                ph.start_s,
                phase + 1,
                plan.phases.len(),
                ph.kind.name(),
                ph.duration_s,
                ph.amplitude_n_m
            );
        }
        let t = (monotonic_ns() - start) as f64 * 1e-9;
        if t >= next_progress {
            eprintln!(
                "calibrate: {:>3.0} % ({t:.0} s of {:.0} s)",
                100.0 * k as f64 / ticks as f64,
                plan.duration_s()
            );
            next_progress += 5.0;
        }
        let reply = d.command(u).map(|(rig_ns, s)| MasterReply {
            rig_time_s: (rig_ns > 0).then_some(rig_ns as f64 * 1e-9),
            theta_rad: s.theta_rad,
            f_h_n: s.f_h_n,
        });
        rows.push(MasterRow {
            phase,
            node_time_s: t,
            command_n_m: u,
            reply,
        });
        last_u = u;
        match reply {
            None => {
                missed += 1;
                if missed > p.max_missed_in_a_row {
                    abort = Some(format!("{missed} replies in a row missing from the rig"));
                    break;
                }
            }
            Some(r) => {
                missed = 0;
                if let Err(e) = check_master_reply(p, &r) {
                    abort = Some(e);
                    break;
                }
            }
        }
    }
    if abort.is_some() {
        // Ramp the torque to 0 from the last command, whatever the rig answers; the last
        // command sent is exactly 0.
        let mut u = last_u;
        loop {
            timer.wait();
            u = ramp_toward(u, 0.0, p.ramp_n_m_per_s, dt);
            let _ = d.command(u);
            if u == 0.0 {
                break;
            }
        }
    }
    MasterRunOutcome { rows, abort }
}

fn write_master_record(path: &Path, plan: &MasterPlan, rows: &[MasterRow]) -> CliResult {
    let mut s = String::with_capacity(rows.len() * 80);
    s.push_str("phase,kind,node_time_s,command_n_m,replied,rig_time_s,theta_rad,f_h_n\n");
    for r in rows {
        let (ok, rt, th, f) = match r.reply {
            Some(p) => (1, p.rig_time_s.unwrap_or(f64::NAN), p.theta_rad, p.f_h_n),
            None => (0, f64::NAN, f64::NAN, f64::NAN),
        };
        let _ = writeln!(
            s,
            "{},{},{:.7},{:.7},{ok},{:.9},{:.9},{:.6}",
            r.phase,
            plan.phases[r.phase].kind.name(),
            r.node_time_s,
            r.command_n_m,
            rt,
            th,
            f
        );
    }
    write_atomic(path, s.as_bytes())
}
