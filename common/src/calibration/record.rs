//! The calibration's record: one row per control period with the rig's answer, the check that
//! stops the experiment on an answer, the record's clock, and the record the simulated stage
//! gives in-process.

use super::fit::median;
use super::plan::{CalibrationParams, Plan};

/// One control period of the record: the command sent, and the rig's answer if it came.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    pub phase: usize,
    /// When the command was sent (node's clock, s from the start).
    pub node_time_s: f64,
    pub command_v: f64,
    /// The answer: when the rig measured (its clock, s; `None` when it reports none), the
    /// position measured on the command's arrival (the previous command's result), the force,
    /// and the voltage the rig applies for this command.
    pub reply: Option<Reply>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reply {
    pub rig_time_s: Option<f64>,
    pub x_um: f64,
    pub f_e_n: f64,
    pub applied_v: f64,
}

/// Why the experiment must stop, checked on every answer.
pub fn check_reply(p: &CalibrationParams, command_v: f64, r: &Reply) -> Result<(), String> {
    if (r.applied_v - command_v).abs() > p.saturation_tolerance_v {
        return Err(format!(
            "the rig applies {:.3} V for a command of {:.3} V: the amplifier saturates",
            r.applied_v, command_v
        ));
    }
    if !(p.position_min_um..=p.position_max_um).contains(&r.x_um) {
        return Err(format!(
            "the stage reads {:.3} um, outside position_min_um … position_max_um = {} … {} um",
            r.x_um, p.position_min_um, p.position_max_um
        ));
    }
    Ok(())
}

/// The record's times on one clock: the rig's where it answered with a time, elsewhere the
/// node's plus the median offset between the two.
pub(super) fn times(rows: &[Row]) -> Vec<f64> {
    let offset = median(
        rows.iter()
            .filter_map(|r| {
                r.reply
                    .and_then(|p| p.rig_time_s)
                    .map(|t| t - r.node_time_s)
            })
            .collect(),
    );
    let offset = if offset.is_finite() { offset } else { 0.0 };
    let mut out: Vec<f64> = rows
        .iter()
        .map(|r| {
            r.reply
                .and_then(|p| p.rig_time_s)
                .unwrap_or(r.node_time_s + offset)
        })
        .collect();
    // A rig clock that steps back is not usable: fall back to the node's.
    if out.windows(2).any(|w| w[1] <= w[0]) {
        out = rows.iter().map(|r| r.node_time_s).collect();
    }
    out
}

/// The plan run in-process against the simulated stage, answering as a udp rig does
/// (PROTOCOL.md: measure on the command's arrival, answer, then apply), with `rig_age` commands
/// of the rig's own sensor age: the record `teleop calibrate` would take of that stage, on a
/// perfect clock (the plant-family test calibrates each stage with it).
pub fn record_on_simulated_stage(
    plan: &Plan,
    params: &crate::driver::SimSlaveParams,
    seed: u64,
    rig_age: usize,
) -> Vec<Row> {
    use crate::driver::{Hardware, SimSlave, SlaveDriver};
    let dt = 1.0 / plan.rate_hz;
    let mut rig = SimSlave::new(params, false, seed);
    let mut aged = std::collections::VecDeque::with_capacity(rig_age + 1);
    (0..plan.ticks())
        .map(|k| {
            let (phase, v) = plan.command(k);
            let s = rig.read(dt).unwrap_or_default();
            if aged.len() > rig_age {
                aged.pop_front();
            }
            aged.push_back(s);
            let m = aged.front().copied().unwrap_or(s);
            let applied = rig.write(v).unwrap_or(v);
            let t = k as f64 * dt;
            Row {
                phase,
                node_time_s: t,
                command_v: v,
                reply: Some(Reply {
                    rig_time_s: Some(t),
                    x_um: m.x_um,
                    f_e_n: m.f_e_n,
                    applied_v: applied,
                }),
            }
        })
        .collect()
}
