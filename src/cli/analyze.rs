//! `teleop analyze`: the yardstick (`metrics::yardstick`) over any recording this project
//! writes — a simulator's CSV or MCAP, a node's, a pair of them, the demo's joined file —
//! whoever made it, a real rig's included. It reads physical signals only, so the verdict is
//! the same as the run's own summary (`teleop sim --json`'s `metrics.yardstick`).

use std::path::PathBuf;

use clap::Args;
use teleop_common::exit::{CliError, CliResult};
use teleop_common::metrics::yardstick::{self, Yardstick, YardstickLimits};
use teleop_common::recording::{self, MasterRecord, SlaveRecord};

use super::io::print_json;

#[derive(Debug, Args)]
pub struct AnalyzeArgs {
    /// Recordings of one run: a `teleop sim --record` CSV or MCAP (both sides), a node's CSV or
    /// MCAP (one side; give the slave's and the master's together to judge both), or the demo's
    /// joined run.mcap.
    #[arg(required = true, value_name = "REC")]
    pub recordings: Vec<PathBuf>,
    /// The wall's stiffness (N/m): the contact-chatter limit grows with it (a stage vibrating
    /// by less than its position sensor's 2 nm noise). Default: the recording's own
    /// `wall_stiffness_n_per_m` (a simulator's MCAP holds it), else none (the limit's floor).
    #[arg(long, value_name = "N_PER_M", allow_negative_numbers = true)]
    pub wall_stiffness: Option<f64>,
    /// Print the figures as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// What the files held, side by side.
#[derive(Default)]
struct Run {
    slave: Vec<SlaveRecord>,
    master: Vec<MasterRecord>,
    wall_n_per_m: Option<f64>,
    sources: Vec<String>,
}

fn read(a: &AnalyzeArgs) -> CliResult<Run> {
    let mut run = Run::default();
    for p in &a.recordings {
        let name = p.display().to_string();
        let bytes = std::fs::read(p).map_err(|e| {
            CliError::bad_input(format!("{name}: {}", teleop_common::exit::io_message(&e)))
        })?;
        let (slave, master, what) = if bytes.starts_with(b"\x89MCAP") {
            let rows = teleop_link::mcap_record::read_states(&bytes)
                .map_err(|e| CliError::bad_input(format!("{name}: {e}")))?;
            if let Some(k) = rows
                .metadata
                .iter()
                .find(|(k, _)| k.ends_with("wall_stiffness_n_per_m"))
                .and_then(|(_, v)| v.parse::<f64>().ok())
            {
                run.wall_n_per_m = Some(k);
            }
            let what = match &rows.truncated {
                Some(why) => format!("MCAP, read up to a cut-off ({why})"),
                None => "MCAP".to_string(),
            };
            (rows.slave, rows.master, what)
        } else {
            let text = String::from_utf8(bytes)
                .map_err(|_| CliError::bad_input(format!("{name}: neither MCAP nor text (CSV)")))?;
            let (kind, s, m) = recording::parse_any(&text)
                .map_err(|e| CliError::bad_input(format!("{name}: {e}")))?;
            (s, m, format!("CSV, {}", kind.name()))
        };
        for (side, new, old) in [
            ("slave", !slave.is_empty(), !run.slave.is_empty()),
            ("master", !master.is_empty(), !run.master.is_empty()),
        ] {
            if new && old {
                return Err(CliError::bad_input(format!(
                    "{name}: a second {side} recording (give one run: at most one file per side)"
                )));
            }
        }
        run.sources.push(format!(
            "{name}: {what}: {} slave rows, {} master rows",
            slave.len(),
            master.len()
        ));
        if !slave.is_empty() {
            run.slave = slave;
        }
        if !master.is_empty() {
            run.master = master;
        }
    }
    if run.slave.is_empty() {
        return Err(CliError::bad_input(
            "no slave rows in the recordings: the yardstick judges the stage (give the slave's \
             recording or a simulator's)",
        ));
    }
    Ok(run)
}

pub fn analyze_cmd(a: &AnalyzeArgs) -> CliResult {
    if let Some(k) = a.wall_stiffness {
        if !(k.is_finite() && k >= 0.0) {
            return Err(CliError::bad_input(format!(
                "--wall-stiffness {k}: a stiffness in N/m, finite and not negative"
            )));
        }
    }
    let run = read(a)?;
    let wall = a.wall_stiffness.or(run.wall_n_per_m);
    let slave: Vec<_> = run.slave.iter().map(SlaveRecord::sample).collect();
    let master: Vec<_> = run.master.iter().map(|r| r.sample(None)).collect();
    let y = yardstick::measure(&slave, &master, wall, YardstickLimits::default());
    if a.json {
        print_json(&serde_json::json!({ "sources": run.sources, "yardstick": y }));
    } else {
        for s in &run.sources {
            outln!("{s}");
        }
        report(&y);
    }
    if y.stable {
        Ok(())
    } else {
        Err(CliError::failure(format!(
            "not stable: {} (exit status 1)",
            y.unstable_reason.as_deref().unwrap_or("")
        )))
    }
}

fn um(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.4} um"))
}

fn report(y: &Yardstick) {
    outln!(
        "stage against the master's command, free space: RMS {}, max {}",
        um(y.command_error_rms_free_um),
        um(y.command_error_max_free_um)
    );
    outln!(
        "stage against the master's command, in contact: RMS {}, max {} (a compliant slave held off by the wall lags by design)",
        um(y.command_error_rms_contact_um),
        um(y.command_error_max_contact_um)
    );
    outln!(
        "drift (command minus the slave's reference): RMS {}, max {}",
        um(y.drift_rms_um),
        um(y.drift_max_um)
    );
    outln!(
        "contact: {} made, {:.2} s; force chatter {} (limit {:.3} mN, load cell noise {:.3} mN), bounces {}",
        y.contacts,
        y.contact_s,
        y.contact_chatter_n
            .map_or("-".into(), |c| format!("{:.3} mN", c * 1e3)),
        y.contact_chatter_limit_n * 1e3,
        y.force_noise_n * 1e3,
        y.contact_bounces
    );
    outln!(
        "master oscillation: {} ({})",
        y.master_oscillation_rad
            .map_or("- (no master recording)".into(), |o| format!(
                "{:.2} mrad",
                o * 1e3
            )),
        y.master_oscillation_basis.unwrap_or("-")
    );
    let g = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}x"));
    outln!(
        "growth, last third over first: command error {}, chatter {}",
        g(y.growth_command_error),
        g(y.growth_chatter)
    );
    outln!(
        "disengaged partway: {}",
        y.disengaged_at_s.map_or("no".into(), |t| format!(
            "{} times, first at {t:.3} s",
            y.disengagements
        ))
    );
    match &y.unstable_reason {
        None => outln!("verdict: stable"),
        Some(r) => outln!("verdict: NOT stable: {r}"),
    }
}
