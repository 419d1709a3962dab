//! Steps 3 and 4 of the demo: the master's recording polled until the slave engages, then
//! until the master has run the task and exited, with a progress line every 3 s on one clock
//! that says what the demo waits for.

use std::process::ExitStatus;
use std::time::{Duration, Instant};

use teleop_common::engage::SlaveMode;
use teleop_common::exit::{CliError, CliResult};
use teleop_common::recording::{last_complete_row, MasterRecord};

use super::launch::{step_delays, System};
use super::plan::Plan;

/// The master's newest complete recorded row.
fn master_row(plan: &Plan) -> Option<MasterRecord> {
    let text = std::fs::read_to_string(plan.out.join("master.csv")).ok()?;
    last_complete_row(&text)
}

fn rtt_text(r: &MasterRecord, none: &str) -> String {
    if r.rtt_s.is_finite() {
        format!("{:.3} s", r.rtt_s)
    } else {
        none.into()
    }
}

fn mode_name(code: u8) -> &'static str {
    SlaveMode::from_code(code).map_or("?", SlaveMode::name)
}

/// Polls the master every 100 ms, printing `progress` every 3 s, until `done` says so or the
/// master exits (`Some(status)`); past the plan's deadline the master is stopped and it is an
/// error.
fn watch(
    plan: &Plan,
    system: &mut System,
    done: impl Fn(Option<&MasterRecord>) -> bool,
    progress: impl Fn(Option<&MasterRecord>) -> String,
) -> CliResult<Option<ExitStatus>> {
    let mut last_progress = Instant::now();
    loop {
        let master = system.get("master")?;
        if let Some(status) = master.try_wait() {
            return Ok(Some(status));
        }
        if Instant::now() > plan.deadline {
            master.stop(Duration::from_secs(3));
            return Err(CliError::failure(format!(
                "master-node did not finish in time (see {})",
                master.log().display()
            )));
        }
        let row = master_row(plan);
        if let (Some((at, t1, t2)), Some(r)) = (plan.args.delay_step, row.as_ref()) {
            if !system.stepped && r.t_s >= at {
                system.stepped = true;
                step_delays(plan, system, t1, t2)?;
            }
        }
        if done(row.as_ref()) {
            return Ok(None);
        }
        if last_progress.elapsed() > Duration::from_secs(3) {
            last_progress = Instant::now();
            plan.progress(progress(row.as_ref()));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Step 3: until the master sees the slave engaged (or exits early).
pub fn wait_engaged(plan: &Plan, system: &mut System) -> CliResult {
    let engaged = SlaveMode::Engaged.code();
    watch(
        plan,
        system,
        |r| r.is_some_and(|r| r.slave_mode == engaged),
        |r| {
            match r {
            Some(r) if r.rtt_s.is_finite() => format!(
                "waiting for the slave to engage: slave {}, round trip {}",
                mode_name(r.slave_mode),
                rtt_text(r, "-")
            ),
            Some(_) => "waiting for the first round trip (a slave message echoing the master's, through netem's delays)".into(),
            None => "waiting for master-node to open the link and its recording".into(),
        }
        },
    )?;
    plan.progress(format_args!(
        "engaged: the operator's {} s task starts (--duration)",
        plan.opts.duration_s
    ));
    Ok(())
}

/// Step 4: progress until the master has run the task for the duration and exited.
pub fn run(plan: &Plan, system: &mut System) -> CliResult<ExitStatus> {
    let d = plan.opts.duration_s;
    let status = watch(
        plan,
        system,
        |_| false,
        |r| match r {
            Some(r) if r.task_s >= d => "task done: waiting for master-node to stop".into(),
            Some(r) => format!(
                "task {:.0}/{d:.0} s, slave {}, round trip {}",
                r.task_s,
                mode_name(r.slave_mode),
                rtt_text(r, "-")
            ),
            None => "waiting for master-node's recording".into(),
        },
    )?;
    // `watch` with a `done` that is never true returns only when the master exited.
    status.ok_or_else(|| CliError::failure("master-node still running"))
}
