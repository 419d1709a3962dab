//! Steps 6 to 8 of the demo: the nodes' recordings joined and measured, the simulator on the
//! same scenario and delays, the figure and the report.

use std::path::PathBuf;

use serde_json::{json, Value};
use teleop_common::controller::FeedforwardModel;
use teleop_common::exit::{CliError, CliResult};
use teleop_common::histogram::median;
use teleop_common::metrics::{Metrics, StabilityLimits};
use teleop_common::recording::{parse_master, parse_slave, MasterRecord, SlaveRecord};
use teleop_common::sim::{self, SimOutput};

use super::super::sim::{hysteresis_loops, merge, plot_run, print_metrics};
use super::launch::Summaries;
use super::plan::Plan;
use super::DemoDriver;

/// Step 5b: the nodes' MCAP recordings joined into run.mcap (both on the host's steady clock).
pub fn join_mcap(plan: &Plan) -> CliResult<(PathBuf, u64)> {
    let (m, s) = (plan.out.join("master.mcap"), plan.out.join("slave.mcap"));
    let out = plan.out.join("run.mcap");
    let n = teleop_link::mcap_record::merge(&[&m, &s], &out).map_err(CliError::failure)?;
    Ok((out, n))
}

/// The recordings and what they measure.
pub struct Measured {
    slave: Vec<SlaveRecord>,
    master: Vec<MasterRecord>,
    metrics: Metrics,
    rtt_median_s: Option<f64>,
}

/// Step 6: the metrics of the nodes' recordings, and the round trip the master measured while
/// force feedback was on.
pub fn evaluate(plan: &Plan) -> CliResult<Measured> {
    let read = |name: &str| {
        let p = plan.out.join(name);
        std::fs::read_to_string(&p).map_err(|e| CliError::failure(format!("{}: {e}", p.display())))
    };
    let slave = parse_slave(&read("slave.csv")?)
        .map_err(|e| CliError::failure(format!("slave.csv: {e}")))?;
    let master = parse_master(&read("master.csv")?)
        .map_err(|e| CliError::failure(format!("master.csv: {e}")))?;
    let wall = plan
        .opts
        .scenario
        .has_contact()
        .then_some(plan.cfg.environment.contact_position_um);
    // The scenario's plants (stiff-contact's wall): the yardstick's chatter limit uses its stiffness.
    let metrics = sim::metrics_of_config(
        &plan.cfg.for_scenario(plan.opts.scenario),
        &slave,
        &master,
        wall,
        StabilityLimits::default(),
    );
    let rtt_median_s = median(master.iter().filter(|r| r.feedback >= 1.0).map(|r| r.rtt_s));
    Ok(Measured {
        slave,
        master,
        metrics,
        rtt_median_s,
    })
}

/// The simulator's run on the same scenario and delays, and the hysteresis loops of the
/// model the slave used.
pub struct Simulated {
    out: SimOutput,
    loops: super::super::sim::Loops,
}

/// Step 7: `teleop sim` on the same configuration.
pub fn compare(plan: &Plan) -> CliResult<Simulated> {
    plan.progress("the simulator on the same scenario and delays, for comparison");
    let cfg = &plan.cfg;
    let (model, linear) = plan.args.run.models(cfg)?;
    let ff = FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear);
    let out = sim::run(cfg, ff, &plan.opts).map_err(CliError::bad_input)?;
    let loops = hysteresis_loops(&cfg.slave.stage, &model, &linear, plan.opts.seed);
    Ok(Simulated { out, loops })
}

/// Step 8: the figure, the JSON report and (without `--json`) the printed comparison.
pub fn report(plan: &Plan, s: &Summaries, m: &Measured, sim: &Simulated) -> Value {
    let t = &plan.cfg.teleop;
    let title = format!(
        "demo over {} through netem{}, T1 = {} s, T2 = {} s, kf = {}",
        plan.proto,
        if plan.args.driver == DemoDriver::Udp {
            ", plants over UDP"
        } else {
            ""
        },
        t.t1_s,
        t.t2_s,
        t.kf
    );
    let figure = plan.out.join("demo.png");
    let plotted = plot_run(
        &figure,
        &m.slave,
        &m.master,
        &sim.loops,
        &title,
        plan.cfg.stabilizer.kind.name(),
        &m.metrics,
    );
    let mut j = json!({
        "run_folder": plan.out.display().to_string(), "transport": plan.proto,
        "secure": plan.certs.as_ref().map(|d| d.display().to_string()),
        "scenario": plan.scenario, "t1_s": t.t1_s, "t2_s": t.t2_s, "kf": t.kf,
        "duration_s": plan.opts.duration_s, "loss": plan.args.loss,
        "injected_round_trip_s": t.t1_s + t.t2_s,
        "driver": match plan.args.driver { DemoDriver::Sim => "sim", DemoDriver::Udp => "udp" },
        "measured_round_trip_s": m.rtt_median_s,
        "master": s.master, "slave": s.slave, "netem": s.netem, "view": s.view,
        "exit_codes": s.exit_codes,
    });
    merge(&mut j, &m.metrics);
    let mut sj = json!({});
    merge(&mut sj, &sim.out.metrics);
    j["sim"] = sj;
    if plan.args.json {
        return j;
    }
    outln!(
        "{title}, {} s task (from the recordings):",
        plan.opts.duration_s
    );
    print_metrics(&m.metrics);
    outln!(
        "  round trip measured by the master: {} (injected T1+T2 = {:.3} s)",
        m.rtt_median_s
            .map_or("-".into(), |r| format!("{r:.4} s median")),
        t.t1_s + t.t2_s
    );
    for (who, summary) in [("master", &s.master), ("slave", &s.slave)] {
        let l = &summary["loop_timing"];
        if l.is_object() {
            outln!(
                "  {who} loop: {} ticks, lateness p50 {} us, p99 {} us, deadline misses {}",
                l["ticks"],
                l["p50_us"],
                l["p99_us"],
                l["deadline_misses"]
            );
        }
    }
    outln!("the simulator on the same scenario and delays (teleop sim):");
    print_metrics(&sim.out.metrics);
    match &plotted {
        Ok(()) => outln!(
            "recordings, logs and figures: {} (demo.png)",
            plan.out.display()
        ),
        Err(e) => outln!(
            "recordings and logs: {} (no figure: {})",
            plan.out.display(),
            e.message
        ),
    }
    j
}
