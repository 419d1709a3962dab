//! Performance metrics of a teleoperation run, computed from recorded samples, so that the
//! simulator and the distributed demo (which records in two processes) report the same figures.
//!
//! Definitions (README "Metrics"):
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
//!   of each hold; a stable teleoperator settles, an unstable one keeps moving (a limit cycle
//!   stays bounded — the contact is unilateral — so bounds alone would not see it).
//! - `stable`: every signal finite, the position error below `divergence_um` throughout, and
//!   the hold excursion below `settle_um`.

use serde::Serialize;

/// One slave-side sample.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlaveSample {
    pub t_s: f64,
    pub engaged: bool,
    pub x_ref_um: f64,
    pub x_s_um: f64,
    pub f_e_n: f64,
    pub voltage_v: f64,
    /// Cumulative total variation of the voltage at the control rate (V).
    pub voltage_tv_v: f64,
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
    pub stable: bool,
    pub unstable_reason: Option<String>,
    pub engaged_s: f64,
    pub slave_samples: usize,
    pub master_samples: usize,
}

#[derive(Default)]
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
    /// Position error (µm).
    pub divergence_um: f64,
    /// Master peak-to-peak motion while the operator holds still (µm, slave units).
    pub settle_um: f64,
}

impl Default for StabilityLimits {
    fn default() -> Self {
        StabilityLimits {
            divergence_um: 20.0,
            settle_um: 2.0,
        }
    }
}

/// Peak-to-peak master motion over the second half of every hold of at least `min_s`.
fn hold_excursion(master: &[MasterSample], min_s: f64) -> f64 {
    let mut worst: f64 = 0.0;
    let mut start = 0;
    for i in 1..=master.len() {
        let ends = i == master.len() || master[i].x_intended_um != master[start].x_intended_um;
        if ends {
            let seg = &master[start..i];
            if seg.len() >= 2 && seg[seg.len() - 1].t_s - seg[0].t_s >= min_s {
                let tail = &seg[seg.len() / 2..];
                let (lo, hi) = tail
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), m| {
                        (l.min(m.x_master_um), h.max(m.x_master_um))
                    });
                worst = worst.max(hi - lo);
            }
            start = i;
        }
    }
    worst
}

/// Computes the metrics. `wall_um`: contact position (`None` for a scenario without contact).
pub fn compute(
    slave: &[SlaveSample],
    master: &[MasterSample],
    wall_um: Option<f64>,
    limits: StabilityLimits,
) -> Metrics {
    let divergence_um = limits.divergence_um;
    let (mut all, mut free, mut contact) = (Acc::default(), Acc::default(), Acc::default());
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
        max_v = max_v.max(s.voltage_v.abs());
        // Engaged time and voltage variation only between consecutive engaged samples.
        if let Some(prev) = i.checked_sub(1).map(|j| &slave[j]).filter(|p| p.engaged) {
            engaged_s += s.t_s - prev.t_s;
            tv += (s.voltage_tv_v - prev.voltage_tv_v).max(0.0);
        }
    }
    let (mut force, mut force_c, mut refl_c) = (Acc::default(), Acc::default(), Acc::default());
    for m in master {
        finite &= m.f_h_n.is_finite() && m.reflected_n.is_finite();
        if !m.feedback_on {
            continue;
        }
        force.add(m.f_h_n - m.reflected_n);
        if m.in_contact {
            force_c.add(m.f_h_n - m.reflected_n);
            refl_c.add(m.reflected_n);
        }
    }
    let max_err = all.max().unwrap_or(0.0);
    let hold = hold_excursion(master, 1.0);
    let unstable_reason = if !finite {
        Some("a signal became NaN or infinite".to_string())
    } else if all.n == 0 {
        Some("the slave never engaged".to_string())
    } else if max_err > divergence_um {
        Some(format!(
            "position error reached {max_err:.1} um (limit {divergence_um} um)"
        ))
    } else if hold > limits.settle_um {
        Some(format!(
            "the master kept moving by {hold:.2} um (slave units) while the operator held still (limit {} um)",
            limits.settle_um
        ))
    } else {
        None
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
        stable: unstable_reason.is_none(),
        unstable_reason,
        engaged_s,
        slave_samples: slave.len(),
        master_samples: master.len(),
    }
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
        assert!(!m.stable && m.unstable_reason.unwrap().contains("kept moving"));
    }
}
