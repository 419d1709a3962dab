//! Llewellyn's absolute-stability criterion for the delayed teleoperator two-port (paper §6),
//! evaluated honestly: η(ω) of (49) with the exact delay terms on a dense log grid up to the
//! band that matters, next to the paper's quartic test (57)–(62) and where they disagree.
//!
//! Convention (SI; NOTES §1.5): port 1 is the handle, force `F_h` (N) and angular velocity
//! `θ̇_m` (rad/s); port 2 the stage, velocity `ẋ_s` (m/s) and force `−F_e` (N). From (24) and
//! (26) with delays (22)–(23):
//! `h11 = (J̄ s + b̄_m + k̄_m/s)/L_m`, `h12 = −k_f e^{−sT2}`, `h21 = k_p e^{−sT1}`,
//! `h22 = s/(m̄ s² + b̄_s s + k̄_s)`, and
//! `η = 2 Re h11 Re h22/|h12 h21| − Re(h12 h21)/|h12 h21|` (the standard form (49); (50) has a
//! sign error, NOTES §1.4).

use nalgebra::Complex;
use serde::{Deserialize, Serialize};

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
        if self.points_per_decade < 10 {
            return Err(format!(
                "points_per_decade = {}: must be at least 10",
                self.points_per_decade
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
        }
        for (k, v) in [("lm", self.lm), ("kp", self.kp)] {
            if v <= 0.0 {
                return Err(format!("--{k} {v}: must be positive"));
            }
        }
        for (k, v) in [("t1", self.t1), ("t2", self.t2), ("kf", self.kf)] {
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

    /// `2 Re h11 Re h22 / |h12 h21|`: η without the delay term, so `η = g(ω) + cos(ω(T1+T2))`.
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

/// The result of an analysis.
#[derive(Debug, Clone, Serialize)]
pub struct Analysis {
    pub params: TwoPort,
    pub omega_min_rad_s: f64,
    pub omega_max_rad_s: f64,
    pub grid_points: usize,
    pub poles: PoleConditions,
    /// min over the band of Re h11 and Re h22 (condition 3, first part).
    pub min_re_h11: f64,
    pub min_re_h22: f64,
    pub eta_min: f64,
    pub omega_at_eta_min: f64,
    /// Every condition holds on the whole band checked.
    pub absolutely_stable: bool,
    /// Sub-bands (rad/s) of the grid where η ≥ 1.
    pub eta_bands_rad_s: Vec<(f64, f64)>,
    /// Largest total delay T1 + T2 for which the gains pass on the band (`None`: any delay).
    pub max_total_delay_s: Option<f64>,
    /// `min_ω g(ω)/(1 − cos ω(T1+T2))` with `g = 2 Re h11 Re h22/|h12 h21|`: how many times the
    /// coupling terms exceed what η ≥ 1 needs at this delay (≥ 1 passes; it is also `b̄_m` over
    /// the smallest passing `b̄_m`). `None` when nothing limits it (no delay or no coupling).
    pub margin: Option<f64>,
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

/// Llewellyn's conditions on `[omega_min, omega_max]` with `per_decade` grid points per decade.
pub fn analyze(p: &TwoPort, omega_min: f64, omega_max: f64, per_decade: usize) -> Analysis {
    let grid = log_grid(omega_min, omega_max, per_decade);
    let poles = pole_conditions(p);
    let mut min_re11 = f64::INFINITY;
    let mut min_re22 = f64::INFINITY;
    let mut eta_min = f64::INFINITY;
    let mut w_min = omega_min;
    let mut bands = vec![];
    let mut open: Option<f64> = None;
    let mut prev_w = omega_min;
    let total_delay = p.t1 + p.t2;
    let mut t_max = f64::INFINITY;
    let mut margin = f64::INFINITY;
    for &w in &grid {
        let [h11, _, _, h22] = p.h(w);
        min_re11 = min_re11.min(h11.re);
        min_re22 = min_re22.min(h22.re);
        let eta = p.eta(w);
        if eta < eta_min {
            eta_min = eta;
            w_min = w;
        }
        let ok = eta >= 1.0;
        match (ok, open) {
            (true, None) => open = Some(w),
            (false, Some(start)) => {
                bands.push((start, prev_w));
                open = None;
            }
            _ => {}
        }
        prev_w = w;
        // First delay at which this frequency fails: cos(ωT) < 1 − g(ω).
        let g = p.coupling_margin(w);
        let need = 1.0 - (w * total_delay).cos();
        if need > 1e-300 {
            margin = margin.min(g / need);
        }
        if g < 2.0 {
            let t_fail = if g <= 0.0 { 0.0 } else { (1.0 - g).acos() / w };
            t_max = t_max.min(t_fail);
        }
    }
    if let Some(start) = open {
        bands.push((start, prev_w));
    }
    let cond3a = min_re11 >= 0.0 && min_re22 >= 0.0;
    let absolutely_stable =
        poles.no_rhp_poles && poles.imaginary_poles_ok && cond3a && eta_min >= 1.0;
    let q = quartic(p);
    let disagreement = match (q.passes, absolutely_stable) {
        (true, false) => Some(format!(
            "the paper's quartic test passes, but η(ω) ≥ 1 fails on the band checked (η_min = {:.4} at {:.4e} rad/s){}",
            eta_min,
            w_min,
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
        eta_min,
        omega_at_eta_min: w_min,
        absolutely_stable,
        eta_bands_rad_s: bands,
        max_total_delay_s: t_max.is_finite().then_some(t_max),
        margin: margin.is_finite().then_some(margin),
        quartic: q,
        disagreement,
    }
}

/// Design helper: the smallest master damping `b̄_m` for which η ≥ 1 on the band, all other
/// parameters as given (η grows linearly with `b̄_m`, so this is exact on the grid).
pub fn min_master_damping(p: &TwoPort, omega_min: f64, omega_max: f64, per_decade: usize) -> f64 {
    let t = p.t1 + p.t2;
    log_grid(omega_min, omega_max, per_decade)
        .into_iter()
        .map(|w| {
            let re22 = p.h(w)[3].re;
            let need = 1.0 - (w * t).cos(); // 2 Re h11 Re h22/|h12 h21| ≥ 1 − cos ωT
            if need <= 0.0 {
                0.0
            } else if re22 <= 0.0 {
                f64::INFINITY
            } else {
                need * p.lm * p.kp * p.kf / (2.0 * re22)
            }
        })
        .fold(0.0, f64::max)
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
