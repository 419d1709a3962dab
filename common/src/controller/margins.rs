//! Robust stability of the sampled slave loop: SMBIC + `P_est` with the filters exactly as the
//! controller implements them (backward differences through first-order low-passes, the
//! low-pass on `P_est`), the one-step input delay (the voltage computed at tick k acts over
//! the next period, held), `a` periods of sensor age, on a linear stage
//! `m ẍ + b ẋ + k x = k g v` whose gain `g` (µm/V) is the inverse's small-signal slope times a
//! multiplicative error `r`. Inside the boundary layer and the amplifier range the loop is
//! linear and time-invariant: it is stable exactly when its one-period transition matrix has
//! spectral radius below one. The margins are how far `r`, the resonance and the damping can
//! move before that fails.
//!
//! Against an environment spring (`LinearStage::environment_n_per_m` > 0) the law is the one
//! the controller runs in contact, the load cell reading the wall's force `k_e x` with the
//! position's age: it renders `[slave.impedance] contact_mass_kg` and
//! `contact_damping_n_s_per_m` in place of `m̄, b̄` (`SlaveImpedance::rendered`) from the
//! contact on, and the free `m̄, b̄` again once its detector judged the wall soft, which it
//! can for walls up to `SlaveControlParams::soft_wall_bound_n_per_m`. Against those walls
//! both laws must be stable, and the spectral radius is the larger of the two.
//!
//! The amplifier clamp and the inverse's changing slope along a hysteresis loop are gain
//! changes inside the loop: the clamp lowers the incremental gain (toward 0), the loop's
//! branches move it between the inverse's slopes, so the gain interval is what covers them.

use nalgebra::DMatrix;
use serde::Serialize;

use super::slave::{SlaveControlParams, SlaveImpedance, SlaveNominal};

/// The true stage the loop meets, linearised: dynamics, and the gain error against the inverse.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LinearStage {
    pub mass_kg: f64,
    pub damping_n_s_per_m: f64,
    pub stiffness_n_per_m: f64,
    /// True small-signal gain over the model's mean slope, the slope the command's fast part
    /// goes through (`slave.control.inverse_bandwidth_hz`).
    pub gain_ratio: f64,
    /// True small-signal gain over the inverse's local slope, which its slow part goes
    /// through: `gain_ratio` on a model with no hysteresis, up to 4.3× that just after a
    /// reversal of the start-up model (0.23 against 1.0 µm/V).
    pub inverse_gain_ratio: f64,
    /// Periods by which the controller's reading lags the stage.
    pub sensor_age_periods: usize,
    /// Stiffness of an environment the stage presses on (N/m; 0: free motion). The controller
    /// measures its force with the same age as the position.
    pub environment_n_per_m: f64,
}

impl LinearStage {
    pub fn resonance_hz(&self) -> f64 {
        (self.stiffness_n_per_m / self.mass_kg).sqrt() / std::f64::consts::TAU
    }

    pub fn damping_ratio(&self) -> f64 {
        self.damping_n_s_per_m / (2.0 * (self.stiffness_n_per_m * self.mass_kg).sqrt())
    }

    /// The same stage with its resonance scaled by `f` (the mass moves: the static gain stays).
    pub fn with_resonance_scaled(&self, f: f64) -> LinearStage {
        let zeta = self.damping_ratio();
        let mass = self.mass_kg / (f * f);
        LinearStage {
            mass_kg: mass,
            damping_n_s_per_m: 2.0 * zeta * (self.stiffness_n_per_m * mass).sqrt(),
            ..*self
        }
    }

    /// The same stage with its damping ratio scaled by `f`.
    pub fn with_damping_scaled(&self, f: f64) -> LinearStage {
        LinearStage {
            damping_n_s_per_m: self.damping_n_s_per_m * f,
            ..*self
        }
    }
}

/// The slave law as the analysis sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct SlaveLaw<'a> {
    pub nominal: &'a SlaveNominal,
    pub impedance: &'a SlaveImpedance,
    pub control: &'a SlaveControlParams,
}

/// Spectral radius of the closed loop's one-period transition matrix (< 1: stable).
/// Against a wall, the larger of the two impedances' when the controller may render either.
pub fn spectral_radius(law: &SlaveLaw, stage: &LinearStage) -> f64 {
    let ke = stage.environment_n_per_m;
    let mut rho: f64 = 0.0;
    if ke > 0.0 {
        rho = rho.max(spectral_radius_rendering(law, stage, true));
    }
    if ke <= law.control.soft_wall_bound_n_per_m() {
        rho = rho.max(spectral_radius_rendering(law, stage, false));
    }
    rho
}

/// Spectral radius with the contact impedance rendered (`contact`) or the free one.
pub fn spectral_radius_rendering(law: &SlaveLaw, stage: &LinearStage, contact: bool) -> f64 {
    let a = transition(law, stage, contact);
    a.complex_eigenvalues()
        .iter()
        .map(|z| z.norm())
        .fold(0.0, f64::max)
}

/// Builds the transition matrix by stepping the linear loop from each unit state.
fn transition(law: &SlaveLaw, stage: &LinearStage, contact: bool) -> DMatrix<f64> {
    let n = STATES + stage.sensor_age_periods;
    let mut a = DMatrix::zeros(n, n);
    let step = Step::new(law, stage, contact);
    let mut x = vec![0.0; n];
    let mut y = vec![0.0; n];
    for j in 0..n {
        x.iter_mut().for_each(|v| *v = 0.0);
        x[j] = 1.0;
        step.apply(&x, &mut y);
        for i in 0..n {
            a[(i, j)] = y[i];
        }
    }
    a
}

/// Plant position and velocity, the velocity estimator's previous sample and output, the
/// acceleration estimate, `P_est`, the integral, the last force command, its low-passed part
/// (the inverse's share); then the aged readings.
const STATES: usize = 9;

struct Step {
    dt: f64,
    // Plant over one period with the force input held: (x, v) ← Φ (x, v) + Γ f.
    phi: [[f64; 2]; 2],
    gam: [f64; 2],
    /// Force on the stage per newton of commanded force: its fast part, and the slow part
    /// through the inverse.
    force_ratio: f64,
    inverse_force_ratio: f64,
    /// `e^(−dt/τ)` of the split (0: no split, the whole command through the inverse).
    keep_split: f64,
    split: bool,
    age: usize,
    ke: f64,
    m: f64,
    b: f64,
    k: f64,
    mbar: f64,
    bbar: f64,
    kbar: f64,
    lambda_plus: f64,
    p_est_on: bool,
    kv: f64,
    ka: f64,
    kp: f64,
}

fn keep(cutoff_hz: f64, dt: f64) -> f64 {
    (-std::f64::consts::TAU * cutoff_hz * dt).exp()
}

impl Step {
    fn new(law: &SlaveLaw, st: &LinearStage, contact: bool) -> Step {
        let c = law.control;
        let dt = 1.0 / c.rate_hz;
        let (phi, gam) = plant_map(st, dt);
        let (mbar, bbar) = law.impedance.rendered(contact);
        Step {
            dt,
            phi,
            gam,
            force_ratio: st.gain_ratio * st.stiffness_n_per_m / law.nominal.stiffness_n_per_m,
            inverse_force_ratio: st.inverse_gain_ratio * st.stiffness_n_per_m
                / law.nominal.stiffness_n_per_m,
            keep_split: keep(c.inverse_bandwidth_hz, dt),
            split: c.inverse_bandwidth_hz > 0.0 && c.feedforward,
            age: st.sensor_age_periods,
            ke: st.environment_n_per_m,
            m: law.nominal.mass_kg,
            b: law.nominal.damping_n_s_per_m,
            k: law.nominal.stiffness_n_per_m,
            mbar,
            bbar,
            kbar: law.impedance.stiffness_n_per_m,
            lambda_plus: c.lambda_n_s_per_m + c.gamma_n / c.boundary_layer_m_s,
            p_est_on: c.perturbation_estimation,
            kv: keep(c.velocity_filter_hz, dt),
            ka: keep(c.acceleration_filter_hz, dt),
            kp: keep(c.perturbation_filter_hz, dt),
        }
    }

    /// One period of the loop as `SlaveController::step` and the simulator run it: the plant
    /// integrates the last command over the period, the reading (aged) comes in, the law
    /// computes the next command.
    fn apply(&self, s: &[f64], out: &mut [f64]) {
        let (xp, vp, prev_x, vel, acc, p, integral, f_prev, lp_prev) =
            (s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8]);
        let f_stage = if self.split {
            self.inverse_force_ratio * lp_prev + self.force_ratio * (f_prev - lp_prev)
        } else {
            self.inverse_force_ratio * f_prev
        };
        let x1 = self.phi[0][0] * xp + self.phi[0][1] * vp + self.gam[0] * f_stage;
        let v1 = self.phi[1][0] * xp + self.phi[1][1] * vp + self.gam[1] * f_stage;
        // The aged readings: s[STATES] is the oldest; the reading used is the one `age` periods old.
        let y = if self.age == 0 { x1 } else { s[STATES] };
        for i in 0..self.age {
            out[STATES + i] = if i + 1 < self.age {
                s[STATES + i + 1]
            } else {
                x1
            };
        }
        let fe = self.ke * y;
        let dt = self.dt;
        let xdot = self.kv * vel + (1.0 - self.kv) * (y - prev_x) / dt;
        let xddot = self.ka * acc + (1.0 - self.ka) * (xdot - vel) / dt;
        let p_raw = self.k * y - f_prev + fe + self.b * xdot + self.m * xddot;
        let p_new = if self.p_est_on {
            self.kp * p + (1.0 - self.kp) * p_raw
        } else {
            0.0
        };
        let integral_new = integral + (self.kbar * y + fe) * dt;
        let sv = xdot + (self.bbar * y + integral_new) / self.mbar;
        let xddot_des = -(self.kbar * y + fe + self.bbar * xdot) / self.mbar;
        let force =
            self.k * y + fe + self.b * xdot + self.m * xddot_des - self.lambda_plus * sv - p_new;
        out[0] = x1;
        out[1] = v1;
        out[2] = y;
        out[3] = xdot;
        out[4] = xddot;
        out[5] = p_new;
        out[6] = integral_new;
        out[7] = force;
        out[8] = self.keep_split * lp_prev + (1.0 - self.keep_split) * force;
    }
}

/// Exact zero-order-hold discretisation of `m ẍ + (b ẋ + k x + k_e x) = f` over `dt`.
fn plant_map(st: &LinearStage, dt: f64) -> ([[f64; 2]; 2], [f64; 2]) {
    let m = st.mass_kg;
    let a = nalgebra::Matrix3::new(
        0.0,
        1.0,
        0.0,
        -(st.stiffness_n_per_m + st.environment_n_per_m) / m,
        -st.damping_n_s_per_m / m,
        1.0 / m,
        0.0,
        0.0,
        0.0,
    );
    let e = (a * dt).exp();
    (
        [[e[(0, 0)], e[(0, 1)]], [e[(1, 0)], e[(1, 1)]]],
        [e[(0, 2)], e[(1, 2)]],
    )
}

/// The walls [`stable_wall_limit`] checks: 1e3 N/m up to its limit, eight a decade.
pub fn wall_grid(up_to_n_per_m: f64) -> impl Iterator<Item = f64> {
    (0..)
        .map(|i| 1e3 * 10f64.powf(i as f64 / 8.0))
        .take_while(move |k| *k <= up_to_n_per_m * (1.0 + 1e-9))
}

/// The stiffest wall of [`wall_grid`]`(up_to_n_per_m)` up to which every wall of the grid
/// (and free motion) leaves the loop at `stage` (its sensor age, gain ratios as given) stable;
/// 0 when even free motion or the softest wall does not.
pub fn stable_wall_limit(law: &SlaveLaw, stage: &LinearStage, up_to_n_per_m: f64) -> f64 {
    let at = |k: f64| {
        spectral_radius(
            law,
            &LinearStage {
                environment_n_per_m: k,
                ..*stage
            },
        ) < 1.0
    };
    if !at(0.0) {
        return 0.0;
    }
    let mut good = 0.0;
    for k in wall_grid(up_to_n_per_m) {
        if !at(k) {
            break;
        }
        good = k;
    }
    good
}

/// The loop's robustness figures at a nominal stage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SlaveMargins {
    /// The stage the margins are about (its `gain_ratio` is the nominal one, 1).
    pub stage: LinearStage,
    pub spectral_radius: f64,
    pub stable: bool,
    /// The loop stays stable for true gains in `[low, high] ×` the nominal one.
    pub gain_margin_low: f64,
    pub gain_margin_high: f64,
    /// The smallest change of the resonance (%, either way) that destabilises it (capped at 90).
    pub resonance_margin_pct: f64,
    /// The same for the damping ratio (%, capped at 90 downward and 900 upward: reported as the
    /// smallest of the two directions, capped at 90).
    pub damping_margin_pct: f64,
    /// Stable at the nominal stage with one more period of sensor age.
    pub stable_with_sensor_age: bool,
    /// Gain margins with that extra period of sensor age.
    pub gain_margin_low_with_age: f64,
    pub gain_margin_high_with_age: f64,
}

/// The interval of gain ratios around `r = 1` (the same error on both paths) for which the
/// loop is stable (`(1, 1)` when it is
/// not stable at 1), searched over `[1/100, 100]`.
pub fn gain_interval(law: &SlaveLaw, stage: &LinearStage) -> (f64, f64) {
    let at = |r: f64| {
        spectral_radius(
            law,
            &LinearStage {
                gain_ratio: r,
                inverse_gain_ratio: r,
                ..*stage
            },
        ) < 1.0
    };
    if !at(1.0) {
        return (1.0, 1.0);
    }
    (edge(&at, 1.0, 0.01), edge(&at, 1.0, 100.0))
}

/// The last stable value from `inside` toward `outside` (geometric steps, then bisection).
fn edge(stable: &dyn Fn(f64) -> bool, inside: f64, outside: f64) -> f64 {
    let steps = 40;
    let ratio = (outside / inside).powf(1.0 / steps as f64);
    let mut good = inside;
    let mut bad = None;
    for i in 1..=steps {
        let r = inside * ratio.powi(i);
        if stable(r) {
            good = r;
        } else {
            bad = Some(r);
            break;
        }
    }
    let Some(mut bad) = bad else {
        return outside;
    };
    for _ in 0..40 {
        let mid = (good * bad).sqrt();
        if stable(mid) {
            good = mid;
        } else {
            bad = mid;
        }
    }
    good
}

/// All the margins at `stage` (gain ratio 1).
pub fn margins(law: &SlaveLaw, stage: &LinearStage) -> SlaveMargins {
    let stage = LinearStage {
        gain_ratio: 1.0,
        inverse_gain_ratio: 1.0,
        ..*stage
    };
    let rho = spectral_radius(law, &stage);
    let (lo, hi) = gain_interval(law, &stage);
    let pct = |scale: &dyn Fn(f64) -> LinearStage, cap_up: f64| -> f64 {
        if rho >= 1.0 {
            return 0.0;
        }
        let stable = |f: f64| spectral_radius(law, &scale(f)) < 1.0;
        let down = 100.0 * (1.0 - edge(&stable, 1.0, 0.1));
        let up = 100.0 * (edge(&stable, 1.0, 1.0 + cap_up / 100.0) - 1.0);
        down.min(up).min(90.0)
    };
    let resonance = pct(&|f| stage.with_resonance_scaled(f), 90.0);
    let damping = pct(&|f| stage.with_damping_scaled(f), 900.0);
    let aged = LinearStage {
        sensor_age_periods: stage.sensor_age_periods + 1,
        ..stage
    };
    let (alo, ahi) = gain_interval(law, &aged);
    SlaveMargins {
        stage,
        spectral_radius: rho,
        stable: rho < 1.0,
        gain_margin_low: lo,
        gain_margin_high: hi,
        resonance_margin_pct: resonance,
        damping_margin_pct: damping,
        stable_with_sensor_age: spectral_radius(law, &aged) < 1.0,
        gain_margin_low_with_age: alo,
        gain_margin_high_with_age: ahi,
    }
}
