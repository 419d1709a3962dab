//! Performance metrics of a teleoperation run, computed from recorded samples, so that the
//! simulator and the distributed demo (which records in two processes) report the same figures.
//!
//! Definitions (docs/metrics.md):
//! - `position_*`: `x_s` (strain gauge) against the slave's reference `k_p θ_m^d` (+ offset),
//!   over engaged samples; split into free and contact samples (in contact when `x_s` is past
//!   the wall).
//! - `force_rmse_n`: the handle force `F_h` against the reflected `k_f F_e^d`, over samples
//!   where force feedback is on; `force_rmse_contact_n` the same restricted to contact, where
//!   force tracking is what the operator feels.
//! - `max_voltage_v`, and `chattering_v_per_s`: the total variation of the slave's drive
//!   voltage at its control rate per second of engaged time.
//! - `hold_excursion_um`: while the operator holds still (intended position constant for at
//!   least a second), the peak-to-peak motion of the master (in slave µm) over the second half
//!   of each hold (informative: a heavily damped master still creeping toward its rest counts).
//! - `oscillation_um`: the largest master motion that was undone against the operator's
//!   intent and then redone. The run is cut into strokes where the operator's intended position
//!   moves one way (a move and the hold or rest after it); in each, the master's motion is cut
//!   into swings between reversals (counted past a 0.1 µm hysteresis), and every three
//!   consecutive swings score the smallest of the three: out, back and out again. A master that
//!   lags into the stroke (its first swing, against the stroke's direction) or creeps monotonically toward its rest, however slowly, scores 0; so
//!   does one pushed back once by a reflected force it then rests against (a delayed force
//!   arrives after the hand got there: an overshoot that settles); one that goes back and forth
//!   scores its swing. A stable teleoperator settles; an unstable one keeps oscillating (a limit
//!   cycle stays bounded, the contact being unilateral, so bounds alone would not see it). The
//!   holds must be longer than the delayed loop's period, about two round trips, for it to show
//!   (`[stiff_contact] hold_s`).
//! - `pushback_um` (informative): the largest motion undone once, out and back: an overshoot
//!   or a push-back by the reflected force, which a light grip on a transparent master feels by
//!   design. A stroke's first swing against its direction is the previous stroke's lag and
//!   counts in neither.
//! - `drag_n`: RMS hand force while the operator moves (intended position changing) in free
//!   space (not in contact), with force feedback on: what the operator pushes through.
//! - `force_tracking_rmse_n`: `force_rmse_contact_n` under the name of the stabiliser tables.
//! - `force_rendering_error_n` ([`force_rendering_error_n`]): how far the handle force is from
//!   what the desired master impedance (24) driven by `k_f F_e^d` requires, at the motion the
//!   device really made: the RMS over contact samples with force feedback on of
//!   `F_h − F_h^d`, `F_h^d = (J̄ θ̈ + b̄m θ̇ + k̄ θ)/L + k_f F_e^d`, with `θ̇, θ̈` central
//!   differences of the recorded encoder angle over ±[`RENDERING_HALF_WINDOW`] samples. The
//!   controller's model error is what makes it non-zero: with `ĵ, b̂, k̂` for a device
//!   `j, b, k` the law gives exactly `F_h − F_h^d = (J̄/ĵ)·((j−ĵ) θ̈ + (b−b̂) θ̇ + (k−k̂) θ)/L`
//!   (`controller::master`), so a held handle at θ shows `(J̄/ĵ)(k−k̂) θ/L`; with the exact
//!   model only the load-cell noise and the loop's discretisation remain (in motion the 1 kHz
//!   loop's torque, held over the period, renders `J̄ = 10 ĵ` with an error of its own).
//!   `force_rendering_error_held_n` is the same over the samples where the handle is held
//!   (|θ̇| below [`HELD_RAD_S`]): the static error, where the discretisation has no part.
//! - `stable`: every signal finite; in free space (slave and its reference both short of the
//!   wall) the position error below `divergence_um`; anywhere the error below `runaway_um`; and
//!   the oscillation below `settle_um`. In contact the position error is not judged: a
//!   compliant slave held off by a wall lags its reference by `F_e / k̄s` by design.

use serde::Serialize;

pub mod thresholds;
pub mod yardstick;

/// One slave-side sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveSample {
    pub t_s: f64,
    pub engaged: bool,
    /// The slave's mode by name, and whether it is a stop's ramp-down (the run's end).
    pub mode_name: &'static str,
    pub stopping: bool,
    /// The master's command as it arrived (µm; NaN when not recorded).
    pub x_cmd_um: f64,
    pub x_ref_um: f64,
    pub x_s_um: f64,
    pub f_e_n: f64,
    pub voltage_v: f64,
    /// Cumulative total variation of the voltage at the control rate (V).
    pub voltage_tv_v: f64,
}

impl Default for SlaveSample {
    fn default() -> Self {
        SlaveSample {
            t_s: 0.0,
            engaged: false,
            mode_name: "",
            stopping: false,
            x_cmd_um: f64::NAN,
            x_ref_um: 0.0,
            x_s_um: 0.0,
            f_e_n: 0.0,
            voltage_v: 0.0,
            voltage_tv_v: 0.0,
        }
    }
}

/// One master-side sample.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MasterSample {
    pub t_s: f64,
    /// Force feedback fully on (fade gain 1).
    pub feedback_on: bool,
    pub f_h_n: f64,
    /// `k_f F_e^d` reflected to the handle (N).
    pub reflected_n: f64,
    /// Whether the slave position in the message this force came from was past the wall.
    pub in_contact: bool,
    /// The master's position and the operator's intended position, in slave micrometres.
    pub x_master_um: f64,
    pub x_intended_um: f64,
    /// `b̄m` the master rendered (N·m·s/rad).
    pub bm_n_m_s_per_rad: f64,
    /// The encoder angle (rad).
    pub theta_rad: f64,
    /// Energy the master's desired damping dissipated so far (J).
    pub damper_energy_j: f64,
}

/// The figures of a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Metrics {
    pub position_rmse_um: f64,
    pub position_max_error_um: f64,
    pub position_rmse_free_um: Option<f64>,
    pub position_max_error_free_um: Option<f64>,
    pub position_rmse_contact_um: Option<f64>,
    pub position_max_error_contact_um: Option<f64>,
    pub force_rmse_n: f64,
    pub force_rmse_contact_n: Option<f64>,
    /// RMS of `k_f F_e^d` in contact, the scale `force_rmse_contact_n` compares with.
    pub reflected_force_rms_contact_n: Option<f64>,
    pub max_voltage_v: f64,
    pub chattering_v_per_s: f64,
    pub hold_excursion_um: f64,
    pub oscillation_um: f64,
    /// Master motion undone once against the operator's intent (µm, slave units; informative).
    pub pushback_um: f64,
    /// RMS hand force while moving in free space (N); `None` without such samples.
    pub drag_n: Option<f64>,
    /// RMS of `F_h − k_f F_e^d` in contact (N): `force_rmse_contact_n`.
    pub force_tracking_rmse_n: Option<f64>,
    /// RMS of `F_h − F_h^d` in contact (N): the force rendering error of the master's model
    /// mismatch ([`force_rendering_error_n`]); `None` without contact or without the desired
    /// impedance (set by the caller that knows it: `sim::metrics_of_config`).
    pub force_rendering_error_n: Option<f64>,
    /// The same over the contact samples with the handle held (|θ̇| < [`HELD_RAD_S`]).
    pub force_rendering_error_held_n: Option<f64>,
    /// Energy the master's damping (the stabiliser) dissipated while engaged (J).
    pub stabilizer_energy_j: f64,
    /// Smallest and largest `b̄m` rendered with force feedback on (N·m·s/rad).
    pub bm_min_n_m_s_per_rad: Option<f64>,
    pub bm_max_n_m_s_per_rad: Option<f64>,
    /// `[t_s, b̄m]` once a second with force feedback on: the adaptive design's trace.
    pub bm_trace: Vec<[f64; 2]>,
    /// The run judged from outside the controller (physical signals only): [`yardstick`].
    pub yardstick: yardstick::Yardstick,
    /// Every check holds: the yardstick's and those above (docs/metrics.md).
    pub stable: bool,
    pub unstable_reason: Option<String>,
    pub engaged_s: f64,
    pub slave_samples: usize,
    pub master_samples: usize,
}

#[derive(Debug, Clone, Default)]
struct Acc {
    n: usize,
    sum2: f64,
    max: f64,
}

impl Acc {
    fn add(&mut self, e: f64) {
        self.n += 1;
        self.sum2 += e * e;
        self.max = self.max.max(e.abs());
    }
    fn rms(&self) -> Option<f64> {
        (self.n > 0).then(|| (self.sum2 / self.n as f64).sqrt())
    }
    fn max(&self) -> Option<f64> {
        (self.n > 0).then_some(self.max)
    }
}

/// Limits beyond which a run counts as unstable.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StabilityLimits {
    /// Position error in free space, away from the wall (µm).
    pub divergence_um: f64,
    /// Position error anywhere, contact included: more than the stage's travel (µm).
    pub runaway_um: f64,
    /// Master motion undone against the operator's intent and redone (µm, slave units).
    pub settle_um: f64,
    /// The yardstick's limits.
    pub yardstick: yardstick::YardstickLimits,
}

impl Default for StabilityLimits {
    fn default() -> Self {
        StabilityLimits {
            divergence_um: 20.0,
            runaway_um: 100.0,
            settle_um: 2.0,
            yardstick: yardstick::YardstickLimits::default(),
        }
    }
}

/// Hysteresis of the reversal detector of [`oscillation`] (µm).
const REVERSAL_UM: f64 = 0.1;

/// The holds of at least `min_s`: index ranges of constant intended position.
fn holds(master: &[MasterSample], min_s: f64) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut start = 0;
    for i in 1..=master.len() {
        let ends = i == master.len() || master[i].x_intended_um != master[start].x_intended_um;
        if ends {
            if i - start >= 2 && master[i - 1].t_s - master[start].t_s >= min_s {
                out.push(start..i);
            }
            start = i;
        }
    }
    out
}

/// The signal's monotone swings between reversals (a reversal counts once the signal has come
/// back by `eps` from its extreme): signed sizes, in order.
fn swings(x: impl Iterator<Item = f64>, eps: f64) -> Vec<f64> {
    let mut out = Vec::new();
    let mut x = x.peekable();
    let Some(&first) = x.peek() else {
        return out;
    };
    let (mut start, mut ext, mut dir) = (first, first, 0.0_f64);
    for v in x {
        if dir == 0.0 {
            if (v - start).abs() >= eps {
                dir = (v - start).signum();
                ext = v;
            }
        } else if (v - ext) * dir > 0.0 {
            ext = v;
        } else if (ext - v) * dir >= eps {
            out.push(ext - start);
            start = ext;
            ext = v;
            dir = -dir;
        }
    }
    if dir != 0.0 {
        out.push(ext - start);
    }
    out
}

/// The strokes of the operator: index ranges over which the intended position moves one way
/// (steps of no motion belong to the stroke they follow).
fn strokes(master: &[MasterSample]) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let (mut start, mut dir) = (0, 0.0_f64);
    for i in 1..master.len() {
        let d = master[i].x_intended_um - master[i - 1].x_intended_um;
        if d == 0.0 {
            continue;
        }
        if dir != 0.0 && d.signum() != dir {
            out.push(start..i);
            start = i;
        }
        dir = d.signum();
    }
    if master.len() > start {
        out.push(start..master.len());
    }
    out
}

/// The largest master motion undone against the operator's intent and redone (see the
/// module's notes).
fn oscillation(master: &[MasterSample]) -> f64 {
    largest_swing_run(master, 3)
}

/// The largest master motion undone once (out and back).
fn pushback(master: &[MasterSample]) -> f64 {
    largest_swing_run(master, 2)
}

/// Over every stroke, the largest of the smallest swing of `n` consecutive ones. A stroke's
/// first swing against its direction is the previous stroke's lag (the master still going
/// where the operator came from) and does not count.
fn largest_swing_run(master: &[MasterSample], n: usize) -> f64 {
    strokes(master)
        .into_iter()
        .map(|r| {
            let dir = master[r.end - 1].x_intended_um - master[r.start].x_intended_um;
            let sw = swings(master[r].iter().map(|m| m.x_master_um), REVERSAL_UM);
            let lag = sw.first().is_some_and(|s| s * dir < 0.0);
            sw[usize::from(lag)..]
                .windows(n)
                .map(|w| w.iter().fold(f64::INFINITY, |a, v| a.min(v.abs())))
                .fold(0.0, f64::max)
        })
        .fold(0.0, f64::max)
}

/// Peak-to-peak master motion over the second half of every hold of at least `min_s`.
fn hold_excursion(master: &[MasterSample], min_s: f64) -> f64 {
    holds(master, min_s)
        .into_iter()
        .map(|r| {
            let seg = &master[r];
            let tail = &seg[seg.len() / 2..];
            let (lo, hi) = tail
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), m| {
                    (l.min(m.x_master_um), h.max(m.x_master_um))
                });
            hi - lo
        })
        .fold(0.0, f64::max)
}

/// Computes the metrics. `wall_um`: contact position (`None` for a scenario without contact).
pub fn compute(
    slave: &[SlaveSample],
    master: &[MasterSample],
    wall_um: Option<f64>,
    limits: StabilityLimits,
) -> Metrics {
    compute_with_wall(slave, master, wall_um, None, limits)
}

/// [`compute`], with the wall's stiffness when known (N/m): the yardstick's chatter limit
/// scales with it.
pub fn compute_with_wall(
    slave: &[SlaveSample],
    master: &[MasterSample],
    wall_um: Option<f64>,
    wall_n_per_m: Option<f64>,
    limits: StabilityLimits,
) -> Metrics {
    let yardstick = yardstick::measure(slave, master, wall_n_per_m, limits.yardstick);
    let divergence_um = limits.divergence_um;
    let (mut all, mut free, mut contact) = (Acc::default(), Acc::default(), Acc::default());
    // Free space: neither the slave nor its reference past the wall.
    let mut away = Acc::default();
    let mut max_v: f64 = 0.0;
    let mut finite = true;
    let mut engaged_s = 0.0;
    let mut tv = 0.0;
    for (i, s) in slave.iter().enumerate() {
        finite &= [s.x_ref_um, s.x_s_um, s.f_e_n, s.voltage_v, s.voltage_tv_v]
            .iter()
            .all(|v| v.is_finite());
        if !s.engaged {
            continue;
        }
        let e = s.x_s_um - s.x_ref_um;
        all.add(e);
        match wall_um {
            Some(w) if s.x_s_um > w => contact.add(e),
            _ => free.add(e),
        }
        if wall_um.is_none_or(|w| s.x_ref_um <= w && s.x_s_um <= w) {
            away.add(e);
        }
        max_v = max_v.max(s.voltage_v.abs());
        // Engaged time and voltage variation only between consecutive engaged samples.
        if let Some(prev) = i.checked_sub(1).map(|j| &slave[j]).filter(|p| p.engaged) {
            engaged_s += s.t_s - prev.t_s;
            tv += (s.voltage_tv_v - prev.voltage_tv_v).max(0.0);
        }
    }
    let (mut force, mut force_c, mut refl_c) = (Acc::default(), Acc::default(), Acc::default());
    let mut drag = Acc::default();
    let (mut bm_lo, mut bm_hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut bm_trace: Vec<[f64; 2]> = Vec::new();
    let mut energy: f64 = 0.0;
    for (i, m) in master.iter().enumerate() {
        finite &= m.f_h_n.is_finite() && m.reflected_n.is_finite();
        energy = energy.max(m.damper_energy_j);
        if !m.feedback_on {
            continue;
        }
        bm_lo = bm_lo.min(m.bm_n_m_s_per_rad);
        bm_hi = bm_hi.max(m.bm_n_m_s_per_rad);
        if bm_trace.last().is_none_or(|l| m.t_s - l[0] >= 1.0) {
            bm_trace.push([m.t_s, m.bm_n_m_s_per_rad]);
        }
        let moving = i
            .checked_sub(1)
            .is_some_and(|j| master[j].x_intended_um != m.x_intended_um);
        if moving && !m.in_contact {
            drag.add(m.f_h_n);
        }
        force.add(m.f_h_n - m.reflected_n);
        if m.in_contact {
            force_c.add(m.f_h_n - m.reflected_n);
            refl_c.add(m.reflected_n);
        }
    }
    let max_err = all.max().unwrap_or(0.0);
    let hold = hold_excursion(master, 1.0);
    let oscillation = oscillation(master);
    let away_err = away.max().unwrap_or(0.0);
    let unstable_reason = if !finite {
        Some("a signal became NaN or infinite".to_string())
    } else if all.n == 0 {
        Some("the slave never engaged".to_string())
    } else if oscillation > limits.settle_um {
        Some(format!(
            "the master oscillated by {oscillation:.2} um (slave units) against the operator's intent (limit {} um)",
            limits.settle_um
        ))
    } else if away_err > divergence_um {
        Some(format!(
            "position error in free space reached {away_err:.1} um (limit {divergence_um} um)"
        ))
    } else if max_err > limits.runaway_um {
        Some(format!(
            "position error reached {max_err:.1} um (limit {} um)",
            limits.runaway_um
        ))
    } else {
        yardstick.unstable_reason.clone()
    };
    Metrics {
        position_rmse_um: all.rms().unwrap_or(0.0),
        position_max_error_um: max_err,
        position_rmse_free_um: free.rms(),
        position_max_error_free_um: free.max(),
        position_rmse_contact_um: contact.rms(),
        position_max_error_contact_um: contact.max(),
        force_rmse_n: force.rms().unwrap_or(0.0),
        force_rmse_contact_n: force_c.rms(),
        reflected_force_rms_contact_n: refl_c.rms(),
        max_voltage_v: max_v,
        chattering_v_per_s: if engaged_s > 0.0 { tv / engaged_s } else { 0.0 },
        hold_excursion_um: hold,
        oscillation_um: oscillation,
        pushback_um: pushback(master),
        drag_n: drag.rms(),
        force_tracking_rmse_n: force_c.rms(),
        force_rendering_error_n: None,
        force_rendering_error_held_n: None,
        stabilizer_energy_j: energy,
        bm_min_n_m_s_per_rad: bm_lo.is_finite().then_some(bm_lo),
        bm_max_n_m_s_per_rad: bm_hi.is_finite().then_some(bm_hi),
        bm_trace,
        yardstick,
        stable: unstable_reason.is_none(),
        unstable_reason,
        engaged_s,
        slave_samples: slave.len(),
        master_samples: master.len(),
    }
}

/// The desired master impedance (24) a rendering is judged against: `J̄, k̄` and the lever
/// arm (`b̄m` is each sample's own, the stabiliser's choice).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DesiredRendering {
    pub inertia_kg_m2: f64,
    pub stiffness_n_m_per_rad: f64,
    pub lever_arm_m: f64,
}

/// Half-width (samples) of the central differences that give `θ̇, θ̈` from the recorded angle
/// (10 ms at the master's 1 kHz: the encoder's count is then 0.03 rad/s² of θ̈).
pub const RENDERING_HALF_WINDOW: usize = 10;

/// Below this speed (rad/s) the handle counts as held (`force_rendering_error_held_n`).
pub const HELD_RAD_S: f64 = 0.05;

/// `force_rendering_error_n` and `force_rendering_error_held_n` (module docs): RMS over the
/// samples in contact with force feedback on, whose ±[`RENDERING_HALF_WINDOW`] neighbours are
/// evenly spaced (no gap in the record), of `F_h − (J̄ θ̈ + b̄m θ̇ + k̄ θ)/L − k_f F_e^d`; and
/// over those of them with |θ̇| < [`HELD_RAD_S`]. `None` without such samples.
pub fn force_rendering_error_n(
    master: &[MasterSample],
    d: &DesiredRendering,
) -> (Option<f64>, Option<f64>) {
    let h = RENDERING_HALF_WINDOW;
    if master.len() < 2 * h + 2 {
        return (None, None);
    }
    let span = master[master.len() - 1].t_s - master[0].t_s;
    let dt = span / (master.len() - 1) as f64;
    let (mut acc, mut held) = (Acc::default(), Acc::default());
    for i in h..master.len() - h {
        let m = &master[i];
        if !(m.in_contact && m.feedback_on) {
            continue;
        }
        let (a, b) = (&master[i - h], &master[i + h]);
        let (ta, tb) = (m.t_s - a.t_s, b.t_s - m.t_s);
        if !(ta > 0.0 && tb > 0.0 && ta < 1.5 * h as f64 * dt && tb < 1.5 * h as f64 * dt) {
            continue;
        }
        let (va, vb) = (
            (m.theta_rad - a.theta_rad) / ta,
            (b.theta_rad - m.theta_rad) / tb,
        );
        let theta_dot = (b.theta_rad - a.theta_rad) / (ta + tb);
        let theta_ddot = (vb - va) / (0.5 * (ta + tb));
        let desired = (d.inertia_kg_m2 * theta_ddot
            + m.bm_n_m_s_per_rad * theta_dot
            + d.stiffness_n_m_per_rad * m.theta_rad)
            / d.lever_arm_m
            + m.reflected_n;
        let e = m.f_h_n - desired;
        if e.is_finite() {
            acc.add(e);
            if theta_dot.abs() < HELD_RAD_S {
                held.add(e);
            }
        }
    }
    (acc.rms(), held.rms())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_split_by_contact_and_variation_per_second() {
        let slave: Vec<SlaveSample> = (0..100)
            .map(|k| SlaveSample {
                t_s: k as f64 * 0.01,
                engaged: k >= 10,
                x_ref_um: 40.0 + k as f64 * 0.2,
                x_s_um: 40.0 + k as f64 * 0.2 + if k % 2 == 0 { 0.1 } else { -0.1 },
                voltage_tv_v: k as f64 * 0.5,
                ..Default::default()
            })
            .collect();
        let lim = StabilityLimits::default();
        let m = compute(&slave, &[], Some(50.0), lim);
        assert!((m.position_rmse_um - 0.1).abs() < 1e-12);
        assert!(m.position_rmse_contact_um.is_some() && m.position_rmse_free_um.is_some());
        assert!(
            (m.chattering_v_per_s - 50.0).abs() < 1e-9,
            "{}",
            m.chattering_v_per_s
        );
        assert!((m.engaged_s - 0.89).abs() < 1e-9);
        assert!(m.stable);
        let mut bad = slave.clone();
        bad[50].x_s_um = 200.0;
        assert!(!compute(&bad, &[], None, lim).stable);
        bad[50].x_s_um = f64::NAN;
        assert!(compute(&bad, &[], None, lim)
            .unstable_reason
            .unwrap()
            .contains("NaN"));
    }
}

#[cfg(test)]
mod hold_tests {
    use super::*;

    #[test]
    fn a_master_that_keeps_moving_in_a_hold_is_unstable() {
        let mk = |wobble: f64| -> Vec<MasterSample> {
            (0..3000)
                .map(|k| MasterSample {
                    t_s: k as f64 * 1e-3,
                    x_intended_um: if k < 1000 { k as f64 * 0.01 } else { 10.0 },
                    x_master_um: 10.0 + wobble * (k as f64 * 0.01).sin(),
                    ..Default::default()
                })
                .collect()
        };
        assert!(hold_excursion(&mk(0.1), 1.0) < 0.25);
        let slave = [SlaveSample {
            engaged: true,
            ..Default::default()
        }];
        let m = compute(&slave, &mk(5.0), None, StabilityLimits::default());
        assert!(!m.stable && m.unstable_reason.unwrap().contains("oscillated"));
    }

    /// A heavily damped master still creeping toward its rest during a hold is not unstable,
    /// however far it creeps: it does not come back.
    #[test]
    fn a_master_creeping_to_rest_in_a_hold_is_stable() {
        let master: Vec<MasterSample> = (0..4000)
            .map(|k| {
                let t = k as f64 * 1e-3;
                MasterSample {
                    t_s: t,
                    x_intended_um: 70.0,
                    // 20 µm short of the target, closing with a 2 s time constant.
                    x_master_um: 70.0 - 20.0 * (-t / 2.0).exp(),
                    ..Default::default()
                }
            })
            .collect();
        let slave = [SlaveSample {
            engaged: true,
            ..Default::default()
        }];
        let m = compute(&slave, &master, None, StabilityLimits::default());
        assert!(m.hold_excursion_um > 4.0, "{}", m.hold_excursion_um);
        assert_eq!(m.oscillation_um, 0.0);
        assert!(m.stable, "{:?}", m.unstable_reason);
    }

    /// A compliant slave held 20 µm off its reference by a wall is not diverging; the same
    /// error away from the wall is.
    #[test]
    fn the_position_error_of_a_slave_held_off_by_a_wall_is_not_judged() {
        let held: Vec<SlaveSample> = (0..100)
            .map(|k| SlaveSample {
                t_s: k as f64 * 0.01,
                engaged: true,
                x_ref_um: 70.5,
                // Bouncing on the wall at 50 µm: both sides of it.
                x_s_um: 50.0 + if k % 2 == 0 { 0.2 } else { -0.2 },
                ..Default::default()
            })
            .collect();
        let lim = StabilityLimits::default();
        let m = compute(&held, &[], Some(50.0), lim);
        assert!(m.position_max_error_um > 20.0);
        assert!(m.stable, "{:?}", m.unstable_reason);
        let m = compute(&held, &[], Some(80.0), lim);
        assert!(!m.stable && m.unstable_reason.unwrap().contains("free space"));
    }

    /// A master lagging half a second behind a triangle stroke keeps going after the operator
    /// turns: that is lag, not oscillation. Ringing on top of it is.
    #[test]
    fn a_lagging_master_does_not_oscillate_a_ringing_one_does() {
        let tri = |t: f64| if t < 2.0 { 10.0 * t } else { 40.0 - 10.0 * t };
        let mk = |ring: f64| -> Vec<MasterSample> {
            (0..4000)
                .map(|k| {
                    let t = k as f64 * 1e-3;
                    MasterSample {
                        t_s: t,
                        x_intended_um: tri(t),
                        x_master_um: tri((t - 0.5).max(0.0)) + ring * (12.0 * t).sin(),
                        ..Default::default()
                    }
                })
                .collect()
        };
        assert_eq!(strokes(&mk(0.0)).len(), 2);
        assert_eq!(oscillation(&mk(0.0)), 0.0);
        assert!(oscillation(&mk(3.0)) > 2.0);
    }

    /// A master that reaches its target and is then pushed back 3 µm by a delayed reflected
    /// force, and rests there, overshot once: a push-back, not an oscillation. The same push-back
    /// followed by a return and another push-back is one.
    #[test]
    fn a_single_pushback_is_not_an_oscillation_a_repeated_one_is() {
        let mk = |rebound: bool| -> Vec<MasterSample> {
            (0..8000)
                .map(|k| {
                    let t = k as f64 * 1e-3;
                    // The previous stroke's lag first (1 µm on down), then the approach.
                    let x = if t < 0.2 {
                        -5.0 * t
                    } else if t < 2.0 {
                        -1.0 + 51.0 * (t - 0.2) / 1.8
                    } else if t < 3.0 || !rebound {
                        50.0 - 3.0 * (1.0 - (-(t - 2.0) / 0.3).exp())
                    } else {
                        // Back out toward the target and pushed back again, a 2 s period.
                        47.0 + 3.0 * (0.5 - 0.5 * (std::f64::consts::PI * (t - 3.0)).cos())
                    };
                    MasterSample {
                        t_s: t,
                        x_intended_um: 50.0 * (t / 2.0).min(1.0),
                        x_master_um: x,
                        ..Default::default()
                    }
                })
                .collect()
        };
        let once = mk(false);
        assert_eq!(oscillation(&once), 0.0);
        assert!((pushback(&once) - 3.0).abs() < 0.1, "{}", pushback(&once));
        let repeated = mk(true);
        assert!(oscillation(&repeated) > 2.5, "{}", oscillation(&repeated));
    }

    #[test]
    fn swings_count_reversals_past_the_hysteresis() {
        let x = [0.0, 1.0, 2.0, 1.95, 2.5, 1.0, 1.5, 1.45];
        assert_eq!(swings(x.into_iter(), 0.1), vec![2.5, -1.5, 0.5]);
        assert!(swings(std::iter::empty(), 0.1).is_empty());
        assert!(swings([1.0, 1.05].into_iter(), 0.1).is_empty());
    }

    #[test]
    fn drag_is_the_hand_force_while_moving_in_free_space() {
        let master: Vec<MasterSample> = (0..1000)
            .map(|k| MasterSample {
                t_s: k as f64 * 1e-3,
                feedback_on: true,
                // Moving for the first half (3 N), held in contact for the second (9 N).
                x_intended_um: if k < 500 { k as f64 * 0.01 } else { 5.0 },
                in_contact: k >= 500,
                f_h_n: if k < 500 { 3.0 } else { 9.0 },
                ..Default::default()
            })
            .collect();
        let slave = [SlaveSample {
            engaged: true,
            ..Default::default()
        }];
        let m = compute(&slave, &master, None, StabilityLimits::default());
        assert!((m.drag_n.unwrap() - 3.0).abs() < 1e-12);
        assert!((m.force_tracking_rmse_n.unwrap() - 9.0).abs() < 1e-12);
    }
}
