//! The default simulation's real-time factor, and a checksum of what it recorded, so two
//! builds (compiler options, a change of the loop) can be compared for speed side by side and
//! for bit-identity in one go. Links `teleop_common` only: it builds in about a minute, without
//! the transport's crates.
//!
//! `cargo run --release -p teleop-common --example sim_speed -- [RUNS] [DURATION_S]`
//! (defaults 5 and 60: the default contact run of `teleop sim --duration 60`). The start-up
//! identification and the master's design run once, outside the timed loops, as in `teleop sim`.
//! Prints one line: `sim_speed runs=.. duration_s=.. realtime_factor median=.. min=.. max=..
//! checksum=..`, the checksum an FNV-1a hash of the bits of every recorded position, voltage,
//! force and master angle of the last run (identical builds print the same one).

use std::process::ExitCode;
use teleop_common::config::Config;
use teleop_common::controller::FeedforwardModel;
use teleop_common::sim::{self, SimOptions};
use teleop_common::stage_identification::startup_model;

fn arg<T: std::str::FromStr>(
    args: &[String],
    i: usize,
    name: &str,
    default: T,
) -> Result<T, String> {
    match args.get(i) {
        None => Ok(default),
        Some(s) => s.parse().map_err(|_| format!("{name} {s:?}: not a number")),
    }
}

fn fnv1a(hash: u64, x: f64) -> u64 {
    x.to_bits().to_le_bytes().iter().fold(hash, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sim_speed: {e}");
            ExitCode::from(2)
        }
    }
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let runs: usize = arg(&args, 0, "RUNS", 5)?;
    let duration_s: f64 = arg(&args, 1, "DURATION_S", 60.0)?;
    if !(1..=1000).contains(&runs) {
        return Err(format!("RUNS {runs}: must be 1 to 1000"));
    }
    if !(duration_s.is_finite() && duration_s > 0.0 && duration_s <= 1e4) {
        return Err(format!(
            "DURATION_S {duration_s}: must be a positive number of seconds up to 10000"
        ));
    }
    let cfg = Config::default();
    let (model, linear) = startup_model(&cfg.slave.stage, &cfg.identification)
        .map_err(|e| format!("start-up identification: {e}"))?;
    let master = cfg.master_side();
    let opts = SimOptions {
        duration_s,
        ..SimOptions::default()
    };
    let mut factors = Vec::with_capacity(runs);
    let mut checksum = 0xcbf2_9ce4_8422_2325_u64;
    for _ in 0..runs {
        let ff = FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear);
        let out = sim::run_with(&cfg, ff, &opts, &master)?;
        factors.push(out.realtime_factor);
        checksum = 0xcbf2_9ce4_8422_2325;
        for r in &out.slave {
            for x in [r.x_s_um, r.voltage_v, r.f_e_n] {
                checksum = fnv1a(checksum, x);
            }
        }
        for r in &out.master {
            checksum = fnv1a(checksum, r.theta_rad);
        }
    }
    factors.sort_by(f64::total_cmp);
    println!(
        "sim_speed runs={runs} duration_s={duration_s} realtime_factor median={:.0} min={:.0} max={:.0} checksum={checksum:016x}",
        factors[runs / 2],
        factors[0],
        factors[runs - 1],
    );
    Ok(())
}
