//! Simulated piezo nano-stage (a P-611.1S-like flexure stage on an E-500-like amplifier):
//! the second-order dynamics of eq (6) driven by a hysteresis that is deliberately *not* a
//! Prandtl–Ishlinskii model (NOTES §2: a Preisach model with a non-PI density by default, or an
//! asymmetric Bouc–Wen loop), a strain-gauge sensor with noise and quantisation, and the
//! amplifier's voltage clamp.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::environment::ContactLaw;
use super::linear_step::{rk4, Rk4Map};
use super::preisach::{Preisach, PreisachParams};
use crate::checks::clamp_ordered;

/// Which family the stage's true hysteresis comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HysteresisFamily {
    Preisach,
    BoucWen,
}

/// The largest Bouc–Wen gain (µm/V): 100 µm of travel over 1 V, far beyond any stage.
pub const MAX_GAIN_UM_PER_V: f64 = 100.0;

/// Asymmetric Bouc–Wen parameters: `x = g·v − h`, `dh = α g dv − β |dv| h − γ dv |h|`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoucWenParams {
    /// Linear gain of the static voltage-to-displacement map.
    pub gain_um_per_v: f64,
    /// `α`: fraction of the gain that goes into the hysteretic state.
    pub alpha: f64,
    /// `β` (1/V): loop width.
    pub beta_per_v: f64,
    /// `γ` (1/V): loop asymmetry (γ ≠ 0 makes the branches unlike each other); |γ| < β.
    pub gamma_per_v: f64,
}

impl Default for BoucWenParams {
    fn default() -> Self {
        BoucWenParams {
            gain_um_per_v: 1.22,
            alpha: 0.3,
            beta_per_v: 0.02,
            gamma_per_v: 0.01,
        }
    }
}

impl BoucWenParams {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.gain_um_per_v.is_finite() && self.gain_um_per_v > 0.0) {
            return Err(format!(
                "gain_um_per_v = {} must be positive",
                self.gain_um_per_v
            ));
        }
        if self.gain_um_per_v > MAX_GAIN_UM_PER_V {
            return Err(format!(
                "gain_um_per_v = {:e}: at most {MAX_GAIN_UM_PER_V} µm/V",
                self.gain_um_per_v
            ));
        }
        if !(self.alpha.is_finite() && self.alpha >= 0.0) {
            return Err(format!("alpha = {} must be non-negative", self.alpha));
        }
        if !(self.beta_per_v.is_finite() && self.beta_per_v > 0.0) {
            return Err(format!("beta_per_v = {} must be positive", self.beta_per_v));
        }
        if !(self.gamma_per_v.is_finite() && self.gamma_per_v.abs() < self.beta_per_v) {
            return Err(format!(
                "gamma_per_v = {} must satisfy |γ| < β = {} for a bounded loop",
                self.gamma_per_v, self.beta_per_v
            ));
        }
        Ok(())
    }
}

/// The largest amplifier voltage (V) a stage may have: piezo amplifiers give at most about
/// a kilovolt.
pub const MAX_VOLTAGE_V: f64 = 1e4;
/// The narrowest amplifier range (V).
pub const MIN_VOLTAGE_SPAN_V: f64 = 1.0;
/// The largest sensor noise and quantisation step (µm).
pub const MAX_SENSOR_UM: f64 = 1e3;
/// The finest integration sub-step (s).
pub const MIN_SUBSTEP_S: f64 = 1e-6;

/// Physical parameters of the stage. SI units unless the name says otherwise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PiezoStageParams {
    /// Moving mass (stage platform + end effector).
    pub mass_kg: f64,
    /// Viscous damping of the flexure.
    pub damping_n_s_per_m: f64,
    /// Flexure stiffness (public figures: 0.2–0.3 N/µm).
    pub stiffness_n_per_m: f64,
    /// Family of the true hysteresis.
    pub hysteresis: HysteresisFamily,
    pub preisach: PreisachParams,
    pub bouc_wen: BoucWenParams,
    /// Amplifier output range; commands outside are clamped.
    pub voltage_min_v: f64,
    pub voltage_max_v: f64,
    /// Strain-gauge noise (standard deviation).
    pub sensor_noise_um: f64,
    /// Strain-gauge quantisation step.
    pub sensor_resolution_um: f64,
    /// Integration sub-step of the dynamics (well below the resonance period).
    pub substep_s: f64,
}

impl Default for PiezoStageParams {
    fn default() -> Self {
        PiezoStageParams {
            mass_kg: 0.06,
            damping_n_s_per_m: 37.0,
            stiffness_n_per_m: 2.5e5,
            hysteresis: HysteresisFamily::Preisach,
            preisach: PreisachParams::default(),
            bouc_wen: BoucWenParams::default(),
            voltage_min_v: 0.0,
            voltage_max_v: 100.0,
            sensor_noise_um: 0.002,
            sensor_resolution_um: 0.002,
            substep_s: 2.5e-5,
        }
    }
}

impl PiezoStageParams {
    /// Undamped natural frequency (Hz).
    pub fn resonance_hz(&self) -> f64 {
        (self.stiffness_n_per_m / self.mass_kg).sqrt() / std::f64::consts::TAU
    }

    /// Checks that the parameters describe a physical, integrable stage.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("mass_kg", self.mass_kg),
            ("stiffness_n_per_m", self.stiffness_n_per_m),
            ("substep_s", self.substep_s),
        ];
        crate::checks::positive(&positive)?;
        let non_negative = [
            ("damping_n_s_per_m", self.damping_n_s_per_m),
            ("sensor_noise_um", self.sensor_noise_um),
            ("sensor_resolution_um", self.sensor_resolution_um),
        ];
        crate::checks::non_negative(&non_negative)?;
        // Both families are checked whichever is selected: a value in the unused section is
        // still read from the file, and must not wait for the day it is switched on.
        self.preisach
            .validate()
            .map_err(|e| format!("preisach.{e}"))?;
        self.bouc_wen
            .validate()
            .map_err(|e| format!("bouc_wen.{e}"))?;
        for (k, v) in [
            ("voltage_min_v", self.voltage_min_v),
            ("voltage_max_v", self.voltage_max_v),
        ] {
            if !(v.is_finite() && v.abs() <= MAX_VOLTAGE_V) {
                return Err(format!(
                    "{k} = {v}: must be a finite voltage within ±{MAX_VOLTAGE_V} V"
                ));
            }
        }
        // A range narrower than this drives no measurable displacement (1e-300 V: "the input
        // is constant" only once identification ran).
        if self.voltage_max_v - self.voltage_min_v < MIN_VOLTAGE_SPAN_V {
            return Err(format!(
                "voltage_min_v = {}, voltage_max_v = {}: the range must span at least {MIN_VOLTAGE_SPAN_V} V",
                crate::checks::shown(self.voltage_min_v),
                crate::checks::shown(self.voltage_max_v)
            ));
        }
        for (k, v) in [
            ("sensor_noise_um", self.sensor_noise_um),
            ("sensor_resolution_um", self.sensor_resolution_um),
        ] {
            if v > MAX_SENSOR_UM {
                return Err(format!(
                    "{k} = {v:e}: at most {MAX_SENSOR_UM} µm (the stage travels about 100 µm)"
                ));
            }
        }
        if self.substep_s < MIN_SUBSTEP_S {
            return Err(format!(
                "substep_s = {:e}: at least {MIN_SUBSTEP_S:e} s (finer only costs time: a 10 kHz period in 100 sub-steps)",
                self.substep_s
            ));
        }
        // RK4 on the damping's time constant m/b: beyond this the integration diverges (and
        // the record is NaN long after the file was read).
        if self.damping_n_s_per_m * self.substep_s / self.mass_kg > 1.0 {
            return Err(format!(
                "damping_n_s_per_m = {:e}: with mass_kg = {} and substep_s = {:e} the integration diverges (need damping·substep_s/mass ≤ 1)",
                self.damping_n_s_per_m, self.mass_kg, self.substep_s
            ));
        }
        let period = 1.0 / self.resonance_hz();
        if self.substep_s > period / 20.0 {
            return Err(format!(
                "substep_s = {} is too coarse for a resonance period of {:.2e} s (use ≤ period/20)",
                self.substep_s, period
            ));
        }
        Ok(())
    }
}

/// The hysteresis of a stage variant: the two families, or none (a linear stage).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VariantHysteresis {
    Preisach,
    /// The configured asymmetric Bouc–Wen loop.
    BoucWen,
    /// Hysteresis-free: `x = g·v` (Bouc–Wen with α = γ = 0).
    None,
}

/// A stage of the family around the configured one: each field given replaces what the
/// configuration says (`teleop plant serve`'s stage flags).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StageVariant {
    /// Mean gain (µm/V): the Preisach travel over 100 V, the Bouc–Wen gain over 1.22 (its
    /// loop's mean slope is about g/1.22), or the linear gain.
    pub gain_um_per_v: Option<f64>,
    /// Undamped resonance (Hz): the stiffness moves, the mass stays.
    pub resonance_hz: Option<f64>,
    /// Damping ratio ζ.
    pub zeta: Option<f64>,
    pub hysteresis: Option<VariantHysteresis>,
    pub sensor_noise_um: Option<f64>,
}

impl PiezoStageParams {
    /// This stage with `v` applied, validated.
    pub fn with_variant(&self, v: &StageVariant) -> Result<PiezoStageParams, String> {
        let mut p = self.clone();
        if let Some(f) = v.resonance_hz {
            if !(f.is_finite() && f > 0.0) {
                return Err(format!("resonance {f} Hz: must be positive"));
            }
            let w = std::f64::consts::TAU * f;
            let zeta = p.damping_n_s_per_m / (2.0 * (p.stiffness_n_per_m * p.mass_kg).sqrt());
            p.stiffness_n_per_m = p.mass_kg * w * w;
            p.damping_n_s_per_m = 2.0 * zeta * p.mass_kg * w;
        }
        if let Some(z) = v.zeta {
            if !(z.is_finite() && z >= 0.0) {
                return Err(format!("zeta {z}: must be 0 or more"));
            }
            p.damping_n_s_per_m = 2.0 * z * (p.stiffness_n_per_m * p.mass_kg).sqrt();
        }
        if let Some(n) = v.sensor_noise_um {
            p.sensor_noise_um = n;
        }
        match v.hysteresis {
            Some(VariantHysteresis::Preisach) => p.hysteresis = HysteresisFamily::Preisach,
            Some(VariantHysteresis::BoucWen) => p.hysteresis = HysteresisFamily::BoucWen,
            Some(VariantHysteresis::None) => {
                p.hysteresis = HysteresisFamily::BoucWen;
                p.bouc_wen.alpha = 0.0;
                p.bouc_wen.gamma_per_v = 0.0;
                p.bouc_wen.gain_um_per_v = 1.0;
            }
            None => {}
        }
        if let Some(g) = v.gain_um_per_v {
            if !(g.is_finite() && g > 0.0) {
                return Err(format!("gain {g} um/V: must be positive"));
            }
            let linear = v.hysteresis == Some(VariantHysteresis::None);
            p.preisach.travel_um = 100.0 * g;
            p.bouc_wen.gain_um_per_v = if linear { g } else { 1.22 * g };
        }
        p.validate()?;
        Ok(p)
    }
}

/// The rate-independent hysteresis of the stage: `x = g·v − h` with the Bouc–Wen state
/// `dh = α g dv − β |dv| h − γ dv |h|`, integrated along the voltage path.
#[derive(Debug, Clone)]
pub struct BoucWen {
    gain: f64,
    alpha: f64,
    beta: f64,
    gamma: f64,
    v: f64,
    h: f64,
}

impl BoucWen {
    pub fn new(p: &BoucWenParams, v0: f64) -> BoucWen {
        BoucWen {
            gain: p.gain_um_per_v,
            alpha: p.alpha,
            beta: p.beta_per_v,
            gamma: p.gamma_per_v,
            v: v0,
            h: 0.0,
        }
    }

    /// Moves the voltage to `v` and returns the static displacement (µm).
    pub fn update(&mut self, v: f64) -> f64 {
        let dv_total = v - self.v;
        if dv_total != 0.0 {
            // Sub-steps of ≤ 0.25 V with RK2 keep the integration error far below the noise.
            let steps = (dv_total.abs() / 0.25).ceil().max(1.0) as usize;
            let dv = dv_total / steps as f64;
            for _ in 0..steps {
                let k1 = self.slope(self.h, dv);
                let k2 = self.slope(self.h + 0.5 * dv * k1, dv);
                self.h += dv * k2;
            }
            self.v = v;
        }
        self.displacement_um()
    }

    fn slope(&self, h: f64, dv: f64) -> f64 {
        self.alpha * self.gain - self.beta * dv.signum() * h - self.gamma * h.abs()
    }

    pub fn displacement_um(&self) -> f64 {
        self.gain * self.v - self.h
    }
}

/// The stage's true hysteresis, of either family.
#[derive(Debug, Clone)]
pub enum StageHysteresis {
    Preisach(Box<Preisach>),
    BoucWen(BoucWen),
}

impl StageHysteresis {
    /// A demagnetised hysteresis at rest at `v0` (the bottom of the range).
    pub fn new(p: &PiezoStageParams, v0: f64) -> StageHysteresis {
        match p.hysteresis {
            HysteresisFamily::Preisach => StageHysteresis::Preisach(Box::new(Preisach::new(
                &p.preisach,
                p.voltage_min_v,
                p.voltage_max_v,
            ))),
            HysteresisFamily::BoucWen => StageHysteresis::BoucWen(BoucWen::new(&p.bouc_wen, v0)),
        }
    }

    /// Moves the voltage to `v` and returns the static displacement (µm).
    pub fn update(&mut self, v: f64) -> f64 {
        match self {
            StageHysteresis::Preisach(p) => p.update(v),
            StageHysteresis::BoucWen(b) => b.update(v),
        }
    }
}

/// The full stage: amplifier clamp → hysteresis → second-order dynamics → strain gauge.
#[derive(Debug, Clone)]
pub struct PiezoStage {
    p: PiezoStageParams,
    hysteresis: StageHysteresis,
    /// Static hysteretic displacement for the current voltage (m).
    x_static_m: f64,
    x_m: f64,
    v_m_s: f64,
    voltage_v: f64,
    rng: ChaCha8Rng,
    /// The RK4 maps of the last period and contact law (`advance_against`).
    maps: Option<StageMaps>,
}

/// One period of the stage's RK4 as affine maps: free, and pressed against the environment.
#[derive(Debug, Clone, Copy, PartialEq)]
struct StageMaps {
    dt_s: f64,
    law: ContactLaw,
    free: Rk4Map,
    touching: Rk4Map,
    /// `k/m`: the held input's acceleration per metre of static displacement.
    drive_per_m: f64,
    /// `k_e·c/m`: the wall's share of the held input in contact.
    contact_accel_m_s2: f64,
}

/// Sub-steps of a period of `dt_s`: the period split evenly, none longer than `substep_s`.
fn substeps(p: &PiezoStageParams, dt_s: f64) -> usize {
    (dt_s / p.substep_s).ceil().max(1.0) as usize
}

impl StageMaps {
    fn new(p: &PiezoStageParams, dt_s: f64, law: &ContactLaw) -> StageMaps {
        let n = substeps(p, dt_s);
        let h = dt_s / n as f64;
        let (m, b, k) = (p.mass_kg, p.damping_n_s_per_m, p.stiffness_n_per_m);
        let (ke, be) = (law.stiffness_n_per_m, law.damping_n_s_per_m);
        StageMaps {
            dt_s,
            law: *law,
            free: Rk4Map::new(-k / m, -b / m, h, n),
            touching: Rk4Map::new(-(k + ke) / m, -(b + be) / m, h, n),
            drive_per_m: k / m,
            contact_accel_m_s2: ke * law.contact_m / m,
        }
    }
}

impl PiezoStage {
    /// A stage at rest at the bottom of its range, with a seeded sensor noise stream.
    pub fn new(p: PiezoStageParams, seed: u64) -> PiezoStage {
        let v0 = p.voltage_min_v;
        let mut hysteresis = StageHysteresis::new(&p, v0);
        let x0 = hysteresis.update(v0) * 1e-6;
        PiezoStage {
            p,
            hysteresis,
            x_static_m: x0,
            x_m: x0,
            v_m_s: 0.0,
            voltage_v: v0,
            rng: ChaCha8Rng::seed_from_u64(seed),
            maps: None,
        }
    }

    pub fn params(&self) -> &PiezoStageParams {
        &self.p
    }

    /// Applies a drive voltage (clamped to the amplifier range); returns the applied voltage.
    pub fn set_voltage(&mut self, v: f64) -> f64 {
        let v = if v.is_nan() { self.voltage_v } else { v };
        // The range is validated ordered.
        let v = clamp_ordered(v, self.p.voltage_min_v, self.p.voltage_max_v);
        self.voltage_v = v;
        self.x_static_m = self.hysteresis.update(v) * 1e-6;
        v
    }

    fn substeps(&self, dt_s: f64) -> usize {
        substeps(&self.p, dt_s)
    }

    /// Integrates the dynamics over `dt_s` with the voltage held, under an external force
    /// `force_n(x_m, v_m_s)` pushing against the stage (the environment's reaction, `F_e`).
    pub fn advance(&mut self, dt_s: f64, force_n: impl Fn(f64, f64) -> f64) {
        let steps = self.substeps(dt_s);
        let (m, b, k) = (
            self.p.mass_kg,
            self.p.damping_n_s_per_m,
            self.p.stiffness_n_per_m,
        );
        let drive = k * self.x_static_m;
        let acc = |x: f64, v: f64| (drive - b * v - k * x - force_n(x, v)) / m;
        rk4(&mut self.x_m, &mut self.v_m_s, dt_s, steps, acc);
    }

    /// [`Self::advance`] against the environment's contact law, the same RK4 computed as the
    /// affine map it is while the stage stays on one side of the contact for the whole period
    /// (free, or pressed in): six products instead of sixteen force evaluations. Periods that
    /// may touch the contact's edge take the explicit sub-steps.
    pub fn advance_against(&mut self, dt_s: f64, law: &ContactLaw) {
        if self
            .maps
            .as_ref()
            .is_some_and(|m| m.dt_s.to_bits() != dt_s.to_bits() || !m.law.same_as(law))
        {
            self.maps = None;
        }
        let p = &self.p;
        let maps = self
            .maps
            .get_or_insert_with(|| StageMaps::new(p, dt_s, law));
        let (x0, v0) = (self.x_m, self.v_m_s);
        let drive = maps.drive_per_m * self.x_static_m;
        let c = law.contact_m;
        let (map, a0, pressed) = if x0 < c || !law.pushes() {
            (&maps.free, drive, false)
        } else {
            (&maps.touching, drive + maps.contact_accel_m_s2, true)
        };
        let (x1, v1) = map.apply(x0, v0, a0);
        // How far any RK4 stage point of the period can lie beyond the ends: the period is a
        // small fraction of the resonance period, so twice the first- and second-order terms
        // bound it with room to spare.
        let speed = v0.abs() + v1.abs();
        let accel = map.acceleration(x0, v0, a0).abs() + map.acceleration(x1, v1, a0).abs();
        let reach = 2.0 * dt_s * (speed + dt_s * accel);
        let one_side = if pressed {
            let pen_lo = x0.min(x1) - reach - c;
            // The cantilever pushes (it cannot pull) at every stage point.
            pen_lo > 0.0
                && law.stiffness_n_per_m * pen_lo
                    > law.damping_n_s_per_m * (speed + dt_s * accel) * 2.0
        } else {
            x0.max(x1) + reach < c
        };
        if one_side {
            self.x_m = x1;
            self.v_m_s = v1;
        } else {
            self.advance(dt_s, |x, v| law.force_n(x, v));
        }
    }

    /// [`Self::advance`] with nothing touching the stage.
    pub fn advance_free(&mut self, dt_s: f64) {
        self.advance_against(dt_s, &ContactLaw::NONE);
    }

    /// True position (m) and velocity (m/s).
    pub fn position_m(&self) -> f64 {
        self.x_m
    }
    pub fn velocity_m_s(&self) -> f64 {
        self.v_m_s
    }
    pub fn voltage_v(&self) -> f64 {
        self.voltage_v
    }
    /// The static (quasi-steady) displacement for the present voltage, µm.
    pub fn static_displacement_um(&self) -> f64 {
        self.x_static_m * 1e6
    }

    /// A strain-gauge reading (µm): true position plus noise, quantised.
    pub fn measure_um(&mut self) -> f64 {
        let noise: f64 = StandardNormal.sample(&mut self.rng);
        let x = self.x_m * 1e6 + self.p.sensor_noise_um * noise;
        quantise(x, self.p.sensor_resolution_um)
    }
}

/// Rounds to the nearest multiple of `step` (no-op for `step = 0`).
#[inline]
pub fn quantise(x: f64, step: f64) -> f64 {
    // `+ 0.0` turns a negative zero into a positive one, so records never print "-0". The
    // reciprocal does not depend on `x`, so only a product is on the sensor's critical path.
    if step > 0.0 {
        round_half_away(x * (1.0 / step)) * step + 0.0
    } else {
        x + 0.0
    }
}

/// `f64::round` (half away from zero) inline, without the library call the baseline x86-64
/// target makes of it: `trunc(x ± (½ − 2⁻⁵⁴))`. The sum rounds to the next integer exactly when
/// `|x|`'s fraction is at least ½ (the constant is ½ less half an ulp of ½, so `x` just below
/// a half stays below it). The sign of a zero result may differ, which `quantise` erases.
#[inline]
fn round_half_away(x: f64) -> f64 {
    // 2^52: from there on every f64 is an integer (and NaN is returned as it is).
    if x.is_nan() || x.abs() >= 4_503_599_627_370_496.0 {
        return x;
    }
    (x + 0.499_999_999_999_999_94_f64.copysign(x)) as i64 as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::signals::sawtooth;

    #[test]
    fn default_stage_is_valid_and_resonates_at_a_few_hundred_hz() {
        let p = PiezoStageParams::default();
        p.validate().unwrap();
        let f = p.resonance_hz();
        assert!((200.0..500.0).contains(&f), "{f}");
    }

    #[test]
    fn travel_is_about_100_um_and_the_loop_is_10_to_15_percent_wide() {
        let p = PiezoStageParams::default();
        let mut bw = StageHysteresis::new(&p, 0.0);
        // Two periods of the identification sawtooth, sampled finely; compare the branches of
        // the second period at equal voltages.
        let (mut up, mut down) = (vec![], vec![]);
        for k in 0..4000 {
            let t = k as f64 * 1e-3;
            let v = sawtooth(t, 0.5, 0.0, 100.0);
            let x = bw.update(v);
            if t >= 2.0 {
                if t < 3.0 {
                    up.push((v, x))
                } else {
                    down.push((v, x))
                }
            }
        }
        let travel = up.last().unwrap().1 - up[0].1;
        assert!((90.0..115.0).contains(&travel), "travel {travel}");
        let at = |branch: &[(f64, f64)], v: f64| {
            branch
                .iter()
                .min_by(|a, b| (a.0 - v).abs().total_cmp(&(b.0 - v).abs()))
                .unwrap()
                .1
        };
        let width = (5..95)
            .map(|v| (at(&down, v as f64) - at(&up, v as f64)).abs())
            .fold(0.0, f64::max);
        let pct = 100.0 * width / travel;
        eprintln!("loop width {pct:.2} % of travel {travel:.1} um");
        assert!((10.0..=15.0).contains(&pct), "loop width {pct} %");
    }

    #[test]
    fn quantise_rounds_half_away_from_zero_as_f64_round_does() {
        let step = 0.002;
        let same = |x: f64| round_half_away(x) == x.round();
        // Half-integers and their neighbours one ulp away, at every magnitude up to 2^53.
        for e in -60..54 {
            let mag = 2f64.powi(e);
            for base in [mag, mag + 0.5, mag - 0.5, (mag * 0.7).floor() + 0.5] {
                if base <= 0.0 {
                    continue;
                }
                // One ulp either side (positive values: the bit patterns are ordered).
                let (up, down) = (
                    f64::from_bits(base.to_bits() + 1),
                    f64::from_bits(base.to_bits() - 1),
                );
                for x in [base, up, down] {
                    assert!(same(x) && same(-x), "{x}");
                }
            }
        }
        let mut bits = 0x9E37_79B9_7F4A_7C15u64;
        for _ in 0..200_000 {
            bits ^= bits << 13;
            bits ^= bits >> 7;
            bits ^= bits << 17;
            let x = f64::from_bits(bits);
            let scaled = (bits >> 11) as f64 / (1u64 << 20) as f64 - 4e6;
            assert!(same(x) || x.is_nan(), "{x}");
            assert!(same(scaled), "{scaled}");
        }
        assert!(round_half_away(f64::NAN).is_nan());
        assert_eq!(round_half_away(f64::INFINITY), f64::INFINITY);
        let q = quantise(-0.0004, step);
        assert_eq!(q.to_bits(), 0.0f64.to_bits(), "no negative zero");
        assert_eq!(quantise(0.0031, step), 2.0 * step);
    }

    /// A variant moves what it names and nothing else: resonance through the stiffness (ζ
    /// kept), ζ through the damping, the gain into the selected family's parameter.
    #[test]
    fn a_stage_variant_sets_gain_resonance_damping_and_family() {
        let base = PiezoStageParams::default();
        let zeta0 = base.damping_n_s_per_m / (2.0 * (base.stiffness_n_per_m * base.mass_kg).sqrt());
        let v = StageVariant {
            resonance_hz: Some(450.0),
            ..StageVariant::default()
        };
        let p = base.with_variant(&v).unwrap();
        assert!((p.resonance_hz() - 450.0).abs() < 1e-9);
        assert_eq!(p.mass_kg, base.mass_kg);
        let zeta = p.damping_n_s_per_m / (2.0 * (p.stiffness_n_per_m * p.mass_kg).sqrt());
        assert!((zeta - zeta0).abs() < 1e-12);
        let p = base
            .with_variant(&StageVariant {
                zeta: Some(0.05),
                gain_um_per_v: Some(1.22),
                hysteresis: Some(VariantHysteresis::None),
                ..StageVariant::default()
            })
            .unwrap();
        let zeta = p.damping_n_s_per_m / (2.0 * (p.stiffness_n_per_m * p.mass_kg).sqrt());
        assert!((zeta - 0.05).abs() < 1e-12);
        let mut h = StageHysteresis::new(&p, 0.0);
        assert!((h.update(50.0) - 61.0).abs() < 1e-9, "linear at 1.22 um/V");
        let p = base
            .with_variant(&StageVariant {
                gain_um_per_v: Some(1.5),
                ..StageVariant::default()
            })
            .unwrap();
        assert_eq!(p.preisach.travel_um, 150.0);
        assert!(base
            .with_variant(&StageVariant {
                gain_um_per_v: Some(-1.0),
                ..StageVariant::default()
            })
            .is_err());
    }

    #[test]
    fn clamps_voltage_to_the_amplifier_range() {
        let mut s = PiezoStage::new(PiezoStageParams::default(), 1);
        assert_eq!(s.set_voltage(150.0), 100.0);
        assert_eq!(s.set_voltage(-5.0), 0.0);
        assert_eq!(s.set_voltage(f64::NAN), 0.0);
    }

    #[test]
    fn the_affine_maps_follow_the_explicit_sub_steps_across_the_contact() {
        use crate::plant::ContactLaw;
        let law = ContactLaw {
            contact_m: 50e-6,
            stiffness_n_per_m: 300.0,
            damping_n_s_per_m: 0.05,
        };
        let (mut fast, mut slow) = (
            PiezoStage::new(PiezoStageParams::default(), 3),
            PiezoStage::new(PiezoStageParams::default(), 3),
        );
        // Into the wall and back out, with steps that ring the resonance.
        for k in 0..40_000 {
            let v = 50.0 + 30.0 * (k as f64 * 2e-4).sin() + if k % 997 < 3 { 5.0 } else { 0.0 };
            fast.set_voltage(v);
            slow.set_voltage(v);
            fast.advance_against(1e-4, &law);
            slow.advance(1e-4, |x, v| law.force_n(x, v));
            let (a, b) = (fast.position_m(), slow.position_m());
            assert!(
                (a - b).abs() <= 1e-12 * b.abs(),
                "tick {k}: {a} against {b}"
            );
            let (a, b) = (fast.velocity_m_s(), slow.velocity_m_s());
            assert!(
                (a - b).abs() <= 1e-9 * (1e-3 + b.abs()),
                "tick {k}: {a} against {b}"
            );
        }
    }

    #[test]
    fn settles_to_the_static_displacement() {
        let mut s = PiezoStage::new(PiezoStageParams::default(), 1);
        s.set_voltage(50.0);
        // 0.1 s is ~30 decay time constants of the lightly damped resonance.
        for _ in 0..1000 {
            s.advance(1e-4, |_, _| 0.0);
        }
        let err = (s.position_m() * 1e6 - s.static_displacement_um()).abs();
        assert!(err < 1e-3, "{err}");
    }
}
