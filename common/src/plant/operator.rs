//! Simulated human operator: a passive hand impedance (spring–damper at the handle) pulling the
//! master toward an intended trajectory, and the scenarios of the paper's experiments.

use std::f64::consts::TAU;

use serde::{Deserialize, Serialize};

use super::master_device::HandSpring;
use crate::checks;

/// The simulated operator: a passive hand impedance pulling the handle toward an intended
/// trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OperatorParams {
    /// Hand stiffness at the handle (N/m).
    pub stiffness_n_per_m: f64,
    /// Hand damping at the handle (N·s/m).
    pub damping_n_s_per_m: f64,
    /// Intended slave position at home (µm, through the scaling).
    pub home_um: f64,
    /// How far past the wall the operator intends to push in the contact task (µm).
    pub push_um: f64,
    /// Duration of one move of the contact task (s).
    pub move_s: f64,
    /// Hold time in contact (s).
    pub hold_s: f64,
    /// Rest time at home between repetitions (s).
    pub rest_s: f64,
    /// Amplitude of the free-motion reference (µm, peak, around home + amplitude).
    pub free_amplitude_um: f64,
    /// The operator holds home this long before starting the task (s), so the slave can align.
    pub start_delay_s: f64,
}

impl Default for OperatorParams {
    fn default() -> Self {
        OperatorParams {
            stiffness_n_per_m: 400.0,
            damping_n_s_per_m: 20.0,
            home_um: 20.0,
            push_um: 20.0,
            move_s: 4.0,
            hold_s: 3.0,
            rest_s: 1.0,
            free_amplitude_um: 20.0,
            start_delay_s: 3.0,
        }
    }
}

impl OperatorParams {
    pub fn validate(&self) -> Result<(), String> {
        checks::non_negative(&[
            ("stiffness_n_per_m", self.stiffness_n_per_m),
            ("damping_n_s_per_m", self.damping_n_s_per_m),
            ("push_um", self.push_um),
            ("hold_s", self.hold_s),
            ("rest_s", self.rest_s),
            ("free_amplitude_um", self.free_amplitude_um),
            ("start_delay_s", self.start_delay_s),
        ])?;
        checks::finite(&[("home_um", self.home_um)])?;
        checks::positive(&[("move_s", self.move_s)])
    }
}

/// Which task the operator performs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scenario {
    /// Multi-frequency motion around the middle of the range, no contact.
    FreeMotion,
    /// The paper's task: home → toward the wall until contact → push further → hold → home,
    /// repeated.
    Contact,
    /// The contact task against a stiff wall held with a light grip ([`StiffContactParams`]):
    /// passive terminations for which the delayed loop needs its damping.
    StiffContact,
}

impl Scenario {
    /// Whether the cantilever is there.
    pub fn has_contact(self) -> bool {
        matches!(self, Scenario::Contact | Scenario::StiffContact)
    }

    /// The name `--scenario` and the sweep files use.
    pub fn name(self) -> &'static str {
        match self {
            Scenario::FreeMotion => "free-motion",
            Scenario::Contact => "contact",
            Scenario::StiffContact => "stiff-contact",
        }
    }
}

/// The `stiff-contact` scenario: the contact task with a stiffer wall and a lighter grip than
/// `[environment]` and `[operator]` give. The desired impedances, gains and scaling stay the
/// configuration's, so the shipped Llewellyn design still covers it (the criterion holds for
/// every passive operator and environment), while a master damping well below that design
/// lets the delayed loop oscillate: the delayed contact stiffness reflected to the handle,
/// `k_f·k_p·k̄s/L` = 6.4 N/m, is close to this light grip's 8 N/m (the default grip's 400 N/m
/// makes the delayed loop's gain 0.016).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StiffContactParams {
    /// Wall stiffness (N/m).
    pub environment_stiffness_n_per_m: f64,
    /// Hand stiffness at the handle (N/m): a light grip.
    pub operator_stiffness_n_per_m: f64,
    /// Hand damping at the handle (N·s/m).
    pub operator_damping_n_s_per_m: f64,
    /// How long the operator holds against the wall (s): longer than the contact task's, so
    /// that an oscillation of the delayed loop (a period of about two round trips) shows
    /// within a hold at round trips up to 3 s.
    pub hold_s: f64,
}

impl Default for StiffContactParams {
    fn default() -> Self {
        StiffContactParams {
            environment_stiffness_n_per_m: 1.0e5,
            operator_stiffness_n_per_m: 8.0,
            operator_damping_n_s_per_m: 1.0,
            hold_s: 8.0,
        }
    }
}

impl StiffContactParams {
    pub fn validate(&self) -> Result<(), String> {
        checks::positive(&[
            (
                "environment_stiffness_n_per_m",
                self.environment_stiffness_n_per_m,
            ),
            ("hold_s", self.hold_s),
        ])?;
        checks::non_negative(&[
            (
                "operator_stiffness_n_per_m",
                self.operator_stiffness_n_per_m,
            ),
            (
                "operator_damping_n_s_per_m",
                self.operator_damping_n_s_per_m,
            ),
        ])
    }
}

impl std::str::FromStr for Scenario {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "free-motion" => Ok(Scenario::FreeMotion),
            "contact" => Ok(Scenario::Contact),
            "stiff-contact" => Ok(Scenario::StiffContact),
            other => Err(format!(
                "unknown scenario {other:?} (free-motion, contact or stiff-contact)"
            )),
        }
    }
}

/// Minimum-jerk blend from 0 to 1 over `s ∈ [0, 1]`, with its derivative (per unit `s`).
fn min_jerk(s: f64) -> (f64, f64) {
    let s = s.clamp(0.0, 1.0);
    let p = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s);
    let dp = 30.0 * s * s * (1.0 - s) * (1.0 - s);
    (p, dp)
}

/// The operator: intended slave-side position (µm) over time, and the hand force it produces.
#[derive(Debug, Clone)]
pub struct Operator {
    p: OperatorParams,
    scenario: Scenario,
    wall_um: f64,
}

impl Operator {
    pub fn new(p: OperatorParams, scenario: Scenario, wall_um: f64) -> Operator {
        Operator {
            p,
            scenario,
            wall_um,
        }
    }

    /// The intended position, in slave micrometres, and its rate (µm/s) at time `t_s`.
    pub fn intended_um(&self, t_s: f64) -> (f64, f64) {
        let p = &self.p;
        match self.scenario {
            Scenario::FreeMotion => {
                // Starts at home and eases into a two-tone motion around home + amplitude.
                let centre = p.home_um + p.free_amplitude_um;
                let (ease, dease) = min_jerk(t_s / p.move_s);
                let (f1, f2) = (0.1, 0.37);
                let wave = -0.6 * (TAU * f1 * t_s).cos() - 0.4 * (TAU * f2 * t_s).cos();
                let dwave = 0.6 * TAU * f1 * (TAU * f1 * t_s).sin()
                    + 0.4 * TAU * f2 * (TAU * f2 * t_s).sin();
                // At t = 0 the wave is −1: the motion starts at home, at rest.
                let x = centre + p.free_amplitude_um * wave;
                let dx = p.free_amplitude_um * dwave;
                // Blend from rest at home into the wave during the first move.
                (
                    p.home_um + ease * (x - p.home_um),
                    dease / p.move_s * (x - p.home_um) + ease * dx,
                )
            }
            Scenario::Contact | Scenario::StiffContact => {
                let target = self.wall_um + p.push_um;
                let cycle = 2.0 * p.move_s + p.hold_s + p.rest_s;
                let tc = t_s.rem_euclid(cycle);
                let span = target - p.home_um;
                if tc < p.move_s {
                    let (s, ds) = min_jerk(tc / p.move_s);
                    (p.home_um + span * s, span * ds / p.move_s)
                } else if tc < p.move_s + p.hold_s {
                    (target, 0.0)
                } else if tc < 2.0 * p.move_s + p.hold_s {
                    let (s, ds) = min_jerk((tc - p.move_s - p.hold_s) / p.move_s);
                    (target - span * s, -span * ds / p.move_s)
                } else {
                    (p.home_um, 0.0)
                }
            }
        }
    }

    /// The hand force on the handle (N) for the handle at angle `theta_rad` (velocity
    /// `omega_rad_s`), given the intended angle and rate.
    #[inline]
    pub fn hand_force_n(
        &self,
        lever_m: f64,
        intended: (f64, f64),
        theta_rad: f64,
        omega_rad_s: f64,
    ) -> f64 {
        let (th_i, om_i) = intended;
        self.p.stiffness_n_per_m * lever_m * (th_i - theta_rad)
            + self.p.damping_n_s_per_m * lever_m * (om_i - omega_rad_s)
    }

    /// The same hand as a [`HandSpring`] (N per rad of the handle's angle).
    pub fn hand_spring(&self, lever_m: f64, intended: (f64, f64)) -> HandSpring {
        HandSpring {
            stiffness_n_per_rad: self.p.stiffness_n_per_m * lever_m,
            damping_n_s_per_rad: self.p.damping_n_s_per_m * lever_m,
            intended_rad: intended.0,
            intended_rad_s: intended.1,
        }
    }

    pub fn scenario(&self) -> Scenario {
        self.scenario
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contact_task_goes_home_wall_hold_home() {
        let p = OperatorParams::default();
        let op = Operator::new(p.clone(), Scenario::Contact, 50.0);
        assert!((op.intended_um(0.0).0 - p.home_um).abs() < 1e-12);
        let hold = op.intended_um(p.move_s + 0.5 * p.hold_s);
        assert!((hold.0 - (50.0 + p.push_um)).abs() < 1e-12 && hold.1 == 0.0);
        let back = op.intended_um(2.0 * p.move_s + p.hold_s + 0.5 * p.rest_s);
        assert!((back.0 - p.home_um).abs() < 1e-12);
    }

    #[test]
    fn free_motion_starts_at_home_at_rest_and_stays_in_range() {
        let p = OperatorParams::default();
        let op = Operator::new(p.clone(), Scenario::FreeMotion, 50.0);
        let (x0, v0) = op.intended_um(0.0);
        assert!((x0 - p.home_um).abs() < 1e-12 && v0.abs() < 1e-12);
        for k in 0..60_000 {
            let (x, _) = op.intended_um(k as f64 * 1e-3);
            assert!(x >= p.home_um - 1e-9 && x <= p.home_um + 2.0 * p.free_amplitude_um + 1e-9);
        }
    }

    #[test]
    fn rates_are_derivatives_of_positions() {
        for sc in [Scenario::FreeMotion, Scenario::Contact] {
            let op = Operator::new(OperatorParams::default(), sc, 50.0);
            for k in 1..2000 {
                let t = k as f64 * 7e-3;
                let h = 1e-6;
                let num = (op.intended_um(t + h).0 - op.intended_um(t - h).0) / (2.0 * h);
                assert!(
                    (num - op.intended_um(t).1).abs() < 1e-3 * (1.0 + num.abs()),
                    "{sc:?} t {t}"
                );
            }
        }
    }
}
