//! Llewellyn's absolute-stability criterion for the delayed teleoperator two-port (paper §6),
//! decided on the whole band, not at grid points: η(ω) of (49) with the exact delay terms is
//! bounded over every cell between grid points (module `bound`), so the troughs of the delay
//! term cannot fall between them; next to the paper's quartic test (57)–(62) and where they
//! disagree.
//!
//! Convention (SI; NOTES §1.5): port 1 is the handle, force `F_h` (N) and angular velocity
//! `θ̇_m` (rad/s); port 2 the stage, velocity `ẋ_s` (m/s) and force `−F_e` (N). From (24) and
//! (26) with delays (22)–(23):
//! `h11 = (J̄ s + b̄_m + k̄_m/s)/L_m`, `h12 = −k_f e^{−sT2}`, `h21 = k_p e^{−sT1}`,
//! `h22 = s/(m̄ s² + b̄_s s + k̄_s)`, and
//! `η = 2 Re h11 Re h22/|h12 h21| − Re(h12 h21)/|h12 h21|` (the standard form (49); (50) has a
//! sign error, NOTES §1.4). With these, `η = g(ω) + cos ω(T1+T2)`, `g = 2 Re h11 Re h22/(k_f k_p)`.

pub mod adaptive;
mod bound;
pub mod guard;
pub mod tdpa;

use nalgebra::Complex;
use serde::{Deserialize, Serialize};

pub use adaptive::{AdaptiveDamping, DampingTable, StabilizerKind, StabilizerParams};
pub use guard::{DelayGuard, GuardChange};
pub use tdpa::{PassivityController, PortEnergy, TdpaParams};

use bound::{minimise, Coupling, DelayRatio, EtaExcess, FirstFailingDelay, SlaveReal, Tolerance};

/// Frequency band and grid of the analysis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnalysisParams {
    /// Lower end of the band (rad/s).
    pub omega_min_rad_s: f64,
    /// Upper end (rad/s); 0 means the Nyquist frequency of the slave loop, π·rate.
    pub omega_max_rad_s: f64,
    /// Grid points per decade.
    pub points_per_decade: usize,
}

impl Default for AnalysisParams {
    fn default() -> Self {
        AnalysisParams {
            omega_min_rad_s: 1e-3,
            omega_max_rad_s: 0.0,
            points_per_decade: 2000,
        }
    }
}

impl AnalysisParams {
    pub fn validate(&self) -> Result<(), String> {
        crate::checks::positive(&[("omega_min_rad_s", self.omega_min_rad_s)])?;
        crate::checks::non_negative(&[("omega_max_rad_s", self.omega_max_rad_s)])?;
        // Bounded above too: the sweep holds every point (10⁵ a decade is already ~10 MB).
        if !(10..=100_000).contains(&self.points_per_decade) {
            return Err(format!(
                "points_per_decade = {}: must be within 10 … 100000",
                self.points_per_decade
            ));
        }
        if self.omega_min_rad_s < 1e-6 || self.omega_max_rad_s > 1e9 {
            return Err(format!(
                "omega_min_rad_s = {}, omega_max_rad_s = {}: the band must lie within 1e-6 … 1e9 rad/s",
                self.omega_min_rad_s, self.omega_max_rad_s
            ));
        }
        Ok(())
    }

    /// The band `(ω_min, ω_max)` in rad/s: the top is configured, or the Nyquist frequency of
    /// a loop at `loop_rate_hz` (the slave's: a sampled loop cannot be excited above it).
    pub fn band(&self, loop_rate_hz: f64) -> (f64, f64) {
        let hi = if self.omega_max_rad_s > 0.0 {
            self.omega_max_rad_s
        } else {
            std::f64::consts::PI * loop_rate_hz
        };
        (self.omega_min_rad_s, hi)
    }
}

/// The two-port's parameters (desired impedances, scaling, delays), SI.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TwoPort {
    /// Desired master inertia `J̄_m` (kg·m²), damping `b̄_m` (N·m·s/rad), stiffness `k̄_m` (N·m/rad).
    pub jm: f64,
    pub bm: f64,
    pub km: f64,
    /// Master lever arm `L_m` (m).
    pub lm: f64,
    /// Desired slave mass `m̄_s` (kg), damping `b̄_s` (N·s/m), stiffness `k̄_s` (N/m).
    pub ms: f64,
    pub bs: f64,
    pub ks: f64,
    /// Position scale `k_p` (m/rad) and force scale `k_f`.
    pub kp: f64,
    pub kf: f64,
    /// Delays master → slave `T1` and slave → master `T2` (s).
    pub t1: f64,
    pub t2: f64,
}

impl TwoPort {
    pub fn validate(&self) -> Result<(), String> {
        let all = [
            ("jm", self.jm),
            ("bm", self.bm),
            ("km", self.km),
            ("lm", self.lm),
            ("ms", self.ms),
            ("bs", self.bs),
            ("ks", self.ks),
            ("kp", self.kp),
            ("kf", self.kf),
            ("t1", self.t1),
            ("t2", self.t2),
        ];
        for (k, v) in all {
            if !v.is_finite() {
                return Err(format!("--{k} {v}: not a finite number"));
            }
            // The configuration's bounds on the same values (checks::MAX_MAGNITUDE, MAX_DELAY_S).
            if v.abs() > crate::checks::MAX_MAGNITUDE {
                return Err(format!(
                    "--{k} {v:e}: beyond ±{:e}, not a physical value in its unit",
                    crate::checks::MAX_MAGNITUDE
                ));
            }
        }
        for (k, v) in [("t1", self.t1), ("t2", self.t2)] {
            if v > crate::checks::MAX_DELAY_S {
                return Err(format!(
                    "--{k} {}: delays must be within 0 … {} s",
                    crate::checks::shown(v),
                    crate::checks::MAX_DELAY_S
                ));
            }
        }
        // As `[master.impedance]` and `[slave.impedance]` require of the same values.
        for (k, v) in [
            ("jm", self.jm),
            ("ms", self.ms),
            ("lm", self.lm),
            ("kp", self.kp),
        ] {
            if v <= 0.0 {
                return Err(format!("--{k} {v}: must be positive"));
            }
        }
        for (k, v) in [
            ("bm", self.bm),
            ("km", self.km),
            ("bs", self.bs),
            ("ks", self.ks),
            ("t1", self.t1),
            ("t2", self.t2),
            ("kf", self.kf),
        ] {
            if v < 0.0 {
                return Err(format!("--{k} {v}: must not be negative"));
            }
        }
        Ok(())
    }

    /// The h-parameters at `s = jω`.
    pub fn h(&self, omega: f64) -> [Complex<f64>; 4] {
        let s = Complex::new(0.0, omega);
        let h11 = (s * self.jm + self.bm + self.km / s) / self.lm;
        let h12 = -self.kf * (-s * self.t2).exp();
        let h21 = self.kp * (-s * self.t1).exp();
        let h22 = s / (s * s * self.ms + s * self.bs + self.ks);
        [h11, h12, h21, h22]
    }

    /// η(ω) of (49); `+∞` when the ports are decoupled (`k_f = 0`).
    pub fn eta(&self, omega: f64) -> f64 {
        let [h11, h12, h21, h22] = self.h(omega);
        let p = h12 * h21;
        let mag = p.norm();
        if mag == 0.0 {
            return f64::INFINITY;
        }
        2.0 * h11.re * h22.re / mag - p.re / mag
    }

    /// The slave impedance's part of `Re h22`, in the closed form the bounds use.
    fn slave_real(&self) -> SlaveReal {
        SlaveReal {
            ms: self.ms,
            bs: self.bs,
            ks: self.ks,
        }
    }

    /// `2 Re h11 Re h22 / |h12 h21|` in complex arithmetic: η without the delay term, so
    /// `η = g(ω) + cos(ω(T1+T2))` (the tests hold the closed form of `bound` against it).
    #[cfg(test)]
    fn coupling_margin(&self, omega: f64) -> f64 {
        let [h11, _, _, h22] = self.h(omega);
        let mag = self.kf * self.kp;
        if mag == 0.0 {
            return f64::INFINITY;
        }
        2.0 * h11.re * h22.re / mag
    }
}

/// Conditions 1–2 of §6.1: poles of h11 and h22.
#[derive(Debug, Clone, Serialize)]
pub struct PoleConditions {
    /// No poles of h11, h22 in the open right half-plane.
    pub no_rhp_poles: bool,
    /// Poles on the imaginary axis are simple with real positive residues.
    pub imaginary_poles_ok: bool,
    pub notes: Vec<String>,
}

/// The paper's quartic test (57)–(62), evaluated as written.
#[derive(Debug, Clone, Serialize)]
pub struct QuarticTest {
    pub a: f64,
    pub b: f64,
    pub c: f64,
    /// (61): B < 0.
    pub b_negative: bool,
    /// (62): B² − 4AC > 0.
    pub discriminant_positive: bool,
    /// Both hold: the paper would call the gains stable.
    pub passes: bool,
    /// The band (rad/s) where (57) `Aω⁴ + Bω² + C ≤ 0` actually holds, if any.
    pub band_rad_s: Option<(f64, f64)>,
}

/// η's lower bound on the band is reported within this of the true minimum (absolute).
pub const ETA_TOLERANCE: f64 = 1e-6;
/// The margin, the smallest passing `b̄_m` and the largest passing delay are reported within
/// this fraction of their true values.
pub const RELATIVE_TOLERANCE: f64 = 1e-6;

/// What the analysis proved about η(ω) ≥ 1 on the band.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EtaCondition {
    /// Proven at every frequency of the band, not only at grid points.
    Holds,
    /// η < 1 at `omega_at_eta_min`.
    Fails,
    /// Neither within the tolerances (the true margin is within `RELATIVE_TOLERANCE` of 1):
    /// not called stable.
    Unresolved,
}

/// The result of an analysis.
#[derive(Debug, Clone, Serialize)]
pub struct Analysis {
    pub params: TwoPort,
    pub omega_min_rad_s: f64,
    pub omega_max_rad_s: f64,
    pub grid_points: usize,
    pub poles: PoleConditions,
    /// min over the band of Re h11 and Re h22 (condition 3, first part; exact, closed form).
    pub min_re_h11: f64,
    pub min_re_h22: f64,
    /// The smallest η found on the band (a value of η at `omega_at_eta_min`, which is often a
    /// trough of the delay term, cos ω(T1+T2) = −1); the true minimum is in
    /// `[eta_min_lower_bound, eta_min]`.
    pub eta_min: f64,
    pub omega_at_eta_min: f64,
    /// Proven: η ≥ this at every frequency of the band (within `ETA_TOLERANCE` of `eta_min`).
    pub eta_min_lower_bound: f64,
    pub eta_condition: EtaCondition,
    /// Every condition holds on the whole band checked (proven, not sampled).
    pub absolutely_stable: bool,
    /// Sub-bands (rad/s) where η ≥ 1 is proven (runs of grid cells whose bound is ≥ 1).
    pub eta_bands_rad_s: Vec<(f64, f64)>,
    /// The largest total delay T such that η ≥ 1 holds on the band for every delay in [0, T]
    /// (a proven lower bound; `None`: any delay). 0 when only zero delay passes, or none
    /// (`b̄_m b̄_s < 0`). A delay above it can still pass: the passing delays need not be an
    /// interval.
    pub max_total_delay_s: Option<f64>,
    /// Where a delay just above `max_total_delay_s` first fails.
    pub omega_at_max_delay_rad_s: Option<f64>,
    /// `min_ω g(ω)/(1 − cos ω(T1+T2))` with `g = 2 Re h11 Re h22/|h12 h21|`: how many times the
    /// coupling terms exceed what η ≥ 1 needs at this delay (≥ 1 passes; it is also `b̄_m` over
    /// the smallest passing `b̄_m`). A proven lower bound; 0 when `g ≤ 0` (`b̄_m b̄_s ≤ 0`).
    /// `None` when nothing limits it (no delay or no coupling).
    pub margin: Option<f64>,
    /// Where the margin is smallest.
    pub omega_at_margin_rad_s: Option<f64>,
    /// Frequencies at which the analysis evaluated η or its ratios (grid, troughs, refinement).
    pub evaluations: usize,
    /// Every bound met its tolerance (false only if the refinement budget ran out; the bounds
    /// reported still hold, only less tightly).
    pub converged: bool,
    pub quartic: QuarticTest,
    /// A plain statement of where the quartic verdict and the numerical one disagree.
    pub disagreement: Option<String>,
}

/// A log-spaced grid from `lo` to `hi` with `per_decade` points per decade (both ends included).
pub fn log_grid(lo: f64, hi: f64, per_decade: usize) -> Vec<f64> {
    let decades = (hi / lo).log10().max(0.0);
    let n = ((decades * per_decade as f64).ceil() as usize).max(1) + 1;
    (0..n)
        .map(|i| lo * 10f64.powf(decades * i as f64 / (n - 1) as f64))
        .collect()
}

fn pole_conditions(p: &TwoPort) -> PoleConditions {
    let mut notes = vec![];
    let mut rhp = true;
    let mut imag_ok = true;
    // h11 = (J̄ s + b̄ + k̄/s)/L: a pole at s = 0 when k̄ ≠ 0, residue k̄/L.
    if p.km != 0.0 && p.km / p.lm <= 0.0 {
        imag_ok = false;
        notes.push(format!(
            "h11 has a pole at s = 0 with residue k̄m/Lm = {} ≤ 0",
            p.km / p.lm
        ));
    }
    // h22 = s/(m̄ s² + b̄ s + k̄).
    let (a, b, c) = (p.ms, p.bs, p.ks);
    if a == 0.0 {
        if b == 0.0 {
            notes.push("h22 is s/k̄s: no poles".into());
        } else if -c / b > 0.0 {
            rhp = false;
            notes.push(format!("h22 has a right half-plane pole at s = {}", -c / b));
        } else if c == 0.0 {
            // h22 = 1/b̄: no pole.
        }
    } else {
        let disc = b * b - 4.0 * a * c;
        let roots = if disc >= 0.0 {
            let r = disc.sqrt();
            [
                Complex::new((-b + r) / (2.0 * a), 0.0),
                Complex::new((-b - r) / (2.0 * a), 0.0),
            ]
        } else {
            let r = (-disc).sqrt();
            [
                Complex::new(-b / (2.0 * a), r / (2.0 * a)),
                Complex::new(-b / (2.0 * a), -r / (2.0 * a)),
            ]
        };
        for z in roots {
            if z.re > 1e-12 * (1.0 + z.norm()) {
                rhp = false;
                notes.push(format!(
                    "h22 has a right half-plane pole at s = {:.4} {:+.4}j",
                    z.re, z.im
                ));
            } else if z.re.abs() <= 1e-12 * (1.0 + z.norm()) {
                // On the axis: simple (distinct roots) with residue z/(a (z − z_other)).
                if disc == 0.0 {
                    imag_ok = false;
                    notes.push("h22 has a double pole on the imaginary axis".into());
                } else if a <= 0.0 {
                    imag_ok = false;
                    notes.push("h22 has an imaginary-axis pole with a non-positive residue".into());
                }
            }
        }
    }
    PoleConditions {
        no_rhp_poles: rhp,
        imaginary_poles_ok: imag_ok,
        notes,
    }
}

/// The paper's quartic (58)–(60) as printed (it drops `L_m`, and its `C` lacks the factor
/// `k_p k_f` that multiplying out (56) gives; it is reported as the paper states it).
pub fn quartic(p: &TwoPort) -> QuarticTest {
    let a = p.kp * p.kf * p.ms * p.ms;
    let b = p.kp * p.kf * (p.bs * p.bs - 2.0 * p.ks * p.ms) - 2.0 * p.bm * p.bs;
    let c = p.ks * p.ks;
    let disc = b * b - 4.0 * a * c;
    let band = if a > 0.0 && disc > 0.0 {
        let r = disc.sqrt();
        let (lo, hi) = ((-b - r) / (2.0 * a), (-b + r) / (2.0 * a));
        (hi > 0.0).then(|| (lo.max(0.0).sqrt(), hi.sqrt()))
    } else {
        None
    };
    QuarticTest {
        a,
        b,
        c,
        b_negative: b < 0.0,
        discriminant_positive: disc > 0.0,
        passes: b < 0.0 && disc > 0.0,
        band_rad_s: band,
    }
}

/// What the three minimisations found about η on the band.
struct EtaFindings {
    condition: EtaCondition,
    eta_min: f64,
    omega_at_eta_min: f64,
    eta_lower: f64,
    bands: Vec<(f64, f64)>,
    margin: Option<(f64, Option<f64>)>,
    max_delay: Option<(f64, Option<f64>)>,
    evaluations: usize,
    converged: bool,
}

/// η ≥ 1 on the band: `g(ω) ≥ 1 − cos ωT` at every ω of it, decided by bounds over cells
/// refined where they matter (`bound`), so the troughs of the delay term cannot be missed.
fn eta_findings(g: Coupling, t: f64, grid: &[f64]) -> EtaFindings {
    let (lo, hi) = (grid[0], grid[grid.len() - 1]);
    let eta = minimise(
        &EtaExcess { g, t },
        grid,
        Tolerance::Absolute(ETA_TOLERANCE),
    );
    let mut evaluations = eta.evaluations;
    let mut converged = eta.converged;
    let rel = Tolerance::Relative(RELATIVE_TOLERANCE);
    let margin = (t > 0.0).then(|| {
        if g.k() > 0.0 {
            let m = minimise(&DelayRatio { g, t }, grid, rel);
            evaluations += m.evaluations;
            converged &= m.converged;
            (m.lower, Some(m.at))
        } else {
            (0.0, None)
        }
    });
    let max_delay = if g.k() > 0.0 {
        let d = minimise(&FirstFailingDelay { g }, grid, rel);
        evaluations += d.evaluations;
        converged &= d.converged;
        d.lower.is_finite().then_some((d.lower, Some(d.at)))
    } else {
        Some((0.0, None))
    };
    // Three independent proofs; a point with η < 1 overrides them (they can only agree up to
    // rounding).
    let proven = eta.lower >= 0.0
        || margin.is_some_and(|(m, _)| m >= 1.0)
        || (g.k() > 0.0 && max_delay.is_none_or(|(tm, _)| t <= tm));
    let condition = if eta.value < 0.0 {
        EtaCondition::Fails
    } else if proven {
        EtaCondition::Holds
    } else {
        EtaCondition::Unresolved
    };
    let eta_lower = if condition == EtaCondition::Holds {
        (1.0 + eta.lower).max(1.0)
    } else {
        1.0 + eta.lower
    };
    let bands = if condition == EtaCondition::Holds {
        vec![(lo, hi)]
    } else {
        proven_bands(grid, &eta.cell_lower)
    };
    EtaFindings {
        condition,
        eta_min: 1.0 + eta.value,
        omega_at_eta_min: eta.at,
        eta_lower,
        bands,
        margin,
        max_delay,
        evaluations,
        converged,
    }
}

/// Maximal runs of grid cells whose lower bound of η − 1 is ≥ 0.
fn proven_bands(grid: &[f64], cell_lower: &[f64]) -> Vec<(f64, f64)> {
    let mut bands = vec![];
    let mut open: Option<f64> = None;
    for (i, &l) in cell_lower.iter().enumerate() {
        match (l >= 0.0, open) {
            (true, None) => open = Some(grid[i]),
            (false, Some(start)) => {
                bands.push((start, grid[i]));
                open = None;
            }
            _ => {}
        }
    }
    if let Some(start) = open {
        bands.push((start, grid[grid.len() - 1]));
    }
    bands
}

/// Llewellyn's conditions on `[omega_min, omega_max]`. `per_decade` sets the grid the bounds
/// start from, and so the cost, not what is proven: η ≥ 1 is decided at every frequency of the
/// band (module `bound`).
pub fn analyze(p: &TwoPort, omega_min: f64, omega_max: f64, per_decade: usize) -> Analysis {
    let grid = log_grid(omega_min, omega_max, per_decade);
    let (lo, hi) = (grid[0], grid[grid.len() - 1]);
    let poles = pole_conditions(p);
    let h22 = p.slave_real();
    // Re h11 = b̄m/Lm at every frequency (J̄m s and k̄m/s are imaginary at s = jω).
    let min_re11 = p.bm / p.lm;
    let min_re22 = h22.re_min(lo, hi);
    let t = p.t1 + p.t2;
    let e = match Coupling::new(p.bm, p.lm, p.kf * p.kp, h22) {
        Some(g) => eta_findings(g, t, &grid),
        // Decoupled ports: η is infinite.
        None => EtaFindings {
            condition: EtaCondition::Holds,
            eta_min: f64::INFINITY,
            omega_at_eta_min: lo,
            eta_lower: f64::INFINITY,
            bands: vec![(lo, hi)],
            margin: None,
            max_delay: None,
            evaluations: 0,
            converged: true,
        },
    };
    let cond3a = min_re11 >= 0.0 && min_re22 >= 0.0;
    let absolutely_stable = poles.no_rhp_poles
        && poles.imaginary_poles_ok
        && cond3a
        && e.condition == EtaCondition::Holds;
    let q = quartic(p);
    let failing = if e.condition == EtaCondition::Holds {
        "conditions 1–2 or Re h ≥ 0 fail".to_string()
    } else {
        format!(
            "η(ω) ≥ 1 {} on the band checked (η_min = {:.4} at {:.4e} rad/s)",
            if e.condition == EtaCondition::Fails {
                "fails"
            } else {
                "is not proven"
            },
            e.eta_min,
            e.omega_at_eta_min
        )
    };
    let disagreement = match (q.passes, absolutely_stable) {
        (true, false) => Some(format!(
            "the paper's quartic test passes, but {failing}{}",
            q.band_rad_s
                .map(|(a, b)| format!("; the quartic inequality itself only holds for ω in [{a:.4e}, {b:.4e}] rad/s"))
                .unwrap_or_default()
        )),
        (false, true) => Some("the paper's quartic test fails, but η(ω) ≥ 1 holds on the whole band checked: the quartic is neither necessary nor sufficient".into()),
        (true, true) => q.band_rad_s.map(|(a, b)| {
            format!("both pass, but the quartic inequality only holds for ω in [{a:.4e}, {b:.4e}] rad/s; the numerical check covers the whole band")
        }),
        (false, false) => None,
    };
    Analysis {
        params: *p,
        omega_min_rad_s: omega_min,
        omega_max_rad_s: omega_max,
        grid_points: grid.len(),
        poles,
        min_re_h11: min_re11,
        min_re_h22: min_re22,
        eta_min: e.eta_min,
        omega_at_eta_min: e.omega_at_eta_min,
        eta_min_lower_bound: e.eta_lower,
        eta_condition: e.condition,
        absolutely_stable,
        eta_bands_rad_s: e.bands,
        max_total_delay_s: e.max_delay.map(|d| d.0),
        omega_at_max_delay_rad_s: e.max_delay.and_then(|d| d.1),
        margin: e.margin.map(|m| m.0),
        omega_at_margin_rad_s: e.margin.and_then(|m| m.1),
        evaluations: e.evaluations,
        converged: e.converged,
        quartic: q,
        disagreement,
    }
}

/// Design helper: the smallest master damping `b̄_m` for which η ≥ 1 on the band, all other
/// parameters as given. η − 1 = b̄m g₁(ω) − (1 − cos ωT) with g₁ = g at b̄m = 1, so the answer is
/// 1 / min g₁/(1 − cos ωT), from the same proven bound as the margin; rounded up by twice the
/// tolerance so that `analyze` proves the value it returns. 0 when nothing limits it (no delay,
/// no coupling); ∞ when no b̄m passes (b̄s ≤ 0: Re h22 ≤ 0).
pub fn min_master_damping(p: &TwoPort, omega_min: f64, omega_max: f64, per_decade: usize) -> f64 {
    let t = p.t1 + p.t2;
    let h22 = p.slave_real();
    let Some(g1) = Coupling::new(1.0, p.lm, p.kf * p.kp, h22) else {
        return 0.0;
    };
    if t == 0.0 {
        return 0.0;
    }
    if g1.k() <= 0.0 {
        return f64::INFINITY;
    }
    let grid = log_grid(omega_min, omega_max, per_decade);
    let m = minimise(
        &DelayRatio { g: g1, t },
        &grid,
        Tolerance::Relative(RELATIVE_TOLERANCE),
    );
    if m.lower > 0.0 {
        (1.0 + 2.0 * RELATIVE_TOLERANCE) / m.lower
    } else {
        f64::INFINITY
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// NOTES §1.7's sanity reference: L = 0.1, k_p = 100 µm/180°, m̄ = 0.05, b̄ = 500, k̄ = 1000,
    /// k_f = 100, T = 1.5 s: η ≥ 1 on 1e-3…2e4 rad/s needs b̄m ≈ 1; 0.36 fails at low frequency.
    fn reference(bm: f64) -> TwoPort {
        TwoPort {
            jm: 0.01,
            bm,
            km: 0.0,
            lm: 0.1,
            ms: 0.05,
            bs: 500.0,
            ks: 1000.0,
            kp: 100e-6 / std::f64::consts::PI,
            kf: 100.0,
            t1: 0.8,
            t2: 0.7,
        }
    }

    #[test]
    fn matches_the_notes_reference_figures() {
        let need = min_master_damping(&reference(1.0), 1e-3, 2e4, 2000);
        assert!((0.7..1.1).contains(&need), "needs b̄m = {need}");
        assert!(analyze(&reference(1.1), 1e-3, 2e4, 2000).absolutely_stable);
        let a = analyze(&reference(0.36), 1e-3, 2e4, 2000);
        assert!(!a.absolutely_stable);
        let fails_low = log_grid(1e-3, 10.0, 200)
            .iter()
            .any(|&w| reference(0.36).eta(w) < 1.0);
        assert!(fails_low, "0.36 must fail at low frequency");
    }

    #[test]
    fn eta_is_the_closed_form() {
        // With a pure delay, η = g(ω) + cos(ω T).
        let p = reference(0.5);
        for w in [1e-2, 1.0, 2.1, 100.0, 1e4] {
            let g = p.coupling_margin(w);
            assert!((p.eta(w) - (g + (w * 1.5).cos())).abs() < 1e-9);
        }
    }

    #[test]
    fn max_delay_is_where_eta_first_fails() {
        let mut p = reference(0.8);
        let a = analyze(&p, 1e-3, 2e4, 4000);
        let t = a.max_total_delay_s.unwrap();
        let scale = |p: &mut TwoPort, t: f64| {
            p.t1 = t * 0.5;
            p.t2 = t * 0.5;
        };
        scale(&mut p, t * 0.99);
        assert!(analyze(&p, 1e-3, 2e4, 4000).absolutely_stable);
        scale(&mut p, t * 1.01);
        assert!(!analyze(&p, 1e-3, 2e4, 4000).absolutely_stable);
    }

    #[test]
    fn no_delay_no_coupling_limits() {
        let mut p = reference(0.01);
        p.t1 = 0.0;
        p.t2 = 0.0;
        let a = analyze(&p, 1e-3, 2e4, 1000);
        assert!(a.absolutely_stable && a.max_total_delay_s.is_some());
        p.kf = 0.0;
        let a = analyze(&p, 1e-3, 2e4, 1000);
        assert!(a.absolutely_stable && a.max_total_delay_s.is_none());
    }

    /// The closed form the bounds use (`g = K/Q(ω²)`, `Re h22 = b̄s/Q`) is the complex-arithmetic
    /// one for every sign of every parameter, with J̄m and k̄m ≠ 0 (they do not enter Re h11).
    #[test]
    fn closed_form_matches_complex_arithmetic() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..5000 {
            let mut v = |lo: f64, hi: f64| {
                let x = 10f64.powf(rng.gen_range(lo..hi));
                if rng.gen_bool(0.25) {
                    -x
                } else {
                    x
                }
            };
            let p = TwoPort {
                jm: v(-4.0, 0.0),
                bm: v(-3.0, 1.0),
                km: v(-2.0, 2.0),
                lm: v(-2.0, 0.0).abs(),
                ms: v(-4.0, 0.0),
                bs: v(-1.0, 3.0),
                ks: v(0.0, 4.0),
                kp: v(-6.0, -4.0).abs(),
                kf: v(-1.0, 4.0).abs(),
                t1: 0.4,
                t2: 0.3,
            };
            let g = Coupling::new(p.bm, p.lm, p.kf * p.kp, p.slave_real()).unwrap();
            for w in [1e-3, 0.7, 31.0, 4e2, 3e4] {
                let [h11, _, _, h22] = p.h(w);
                assert!((h11.re - p.bm / p.lm).abs() <= 1e-12 * h11.re.abs());
                let re22 = p.slave_real().re(w);
                assert!(
                    (h22.re - re22).abs() <= 1e-9 * re22.abs() + 1e-300,
                    "{p:?} at {w}"
                );
                let want = p.coupling_margin(w);
                assert!((g.g(w) - want).abs() <= 1e-9 * want.abs(), "{p:?} at {w}");
            }
        }
    }

    /// The regression of issue 11: at b̄m = 0.52 (the shipped impedances, kf = 100,
    /// T1 + T2 = 1.5 s, up to the 10 kHz loop's Nyquist frequency) η dips to 0.969 at the last
    /// trough of the delay term below π·10⁴ rad/s, which a 2000-per-decade grid stepped over.
    #[test]
    fn a_trough_between_grid_points_is_found() {
        let p = TwoPort {
            jm: 0.002,
            bm: 0.52,
            km: 0.0,
            lm: 0.1,
            ms: 0.005,
            bs: 15.0,
            ks: 200.0,
            kp: 100e-6 / std::f64::consts::PI,
            kf: 100.0,
            t1: 0.8,
            t2: 0.7,
        };
        let top = std::f64::consts::PI * 1e4;
        for per_decade in [200, 2000] {
            let a = analyze(&p, 1e-3, top, per_decade);
            assert!(!a.absolutely_stable && a.eta_condition == EtaCondition::Fails);
            assert!((a.eta_min - 0.9687).abs() < 1e-3, "η_min {}", a.eta_min);
            let trough = 14999.0 * std::f64::consts::PI / 1.5;
            assert!((a.omega_at_eta_min - trough).abs() < 1e-6 * trough);
            assert!((a.eta_min - p.eta(a.omega_at_eta_min)).abs() < 1e-9);
            assert!(a.eta_min_lower_bound <= a.eta_min);
            assert!(a.eta_min - a.eta_min_lower_bound <= ETA_TOLERANCE);
            // The delay this run reports passes; the configured one is above it.
            assert!(a.max_total_delay_s.unwrap() < 1.5);
        }
    }

    /// What `--design` returns is what the analyzer then proves stable, and 0.1 % less is not.
    #[test]
    fn the_design_value_is_proven_and_tight() {
        let top = std::f64::consts::PI * 1e4;
        for kf in [1.0, 100.0] {
            let mut p = reference(1.0);
            p.kf = kf;
            let bm = min_master_damping(&p, 1e-3, top, 500);
            p.bm = bm;
            let a = analyze(&p, 1e-3, top, 500);
            assert!(a.absolutely_stable, "kf {kf}: b̄m {bm} not proven");
            let m = a.margin.unwrap();
            assert!(
                (1.0..=1.0 + 3.0 * RELATIVE_TOLERANCE).contains(&m),
                "margin {m}"
            );
            p.bm = bm * 0.999;
            assert!(!analyze(&p, 1e-3, top, 500).absolutely_stable);
        }
    }

    #[test]
    fn quartic_holds_only_on_a_finite_band() {
        let q = quartic(&reference(1.0));
        assert!(q.passes);
        let (lo, hi) = q.band_rad_s.unwrap();
        assert!(lo > 0.0 && hi.is_finite() && hi > lo);
    }

    #[test]
    fn right_half_plane_poles_are_caught() {
        let mut p = reference(1.0);
        p.bs = -10.0;
        let a = analyze(&p, 1e-3, 1e3, 200);
        assert!(!a.poles.no_rhp_poles && !a.absolutely_stable);
    }
}
