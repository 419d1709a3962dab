//! The modified PI model (13) with input/output offsets, its analytical inverse (14)–(21),
//! streaming (one sample, no allocation) and batch evaluation, and the JSON model file.
//!
//! Forward: `u = v − v_off`, `p = Σ w_h H_r[u]`, `q = p + b`, `z = Σ w_s S_d[q]`, `x = z + x_off`.
//! Inverse: `z = x − x_off`, `q = Σ w'_s S_d'[z]`, `p = q − b`, `u = Σ w'_h H_r'[p]`, `v = u + v_off`.
//! The play-output offset `b` places the dead-zone thresholds over the range of the play
//! output (the one-sided dead-zones need `0 = d_0 < d_1 < …`).
//!
//! The extended class adds Duhem operators to the play output, `p = Σ w_h H_r[u] + Σ ω D[u]`.
//! Its inverse solves the (strictly monotone, by the checked slope condition) one-step equation
//! `p(u) = q − b` with a bracketed Newton iteration to rounding, instead of Kuhnen's formulas.

use serde::{Deserialize, Serialize};

use super::duhem::DuhemSuperposition;
use super::error::ModelError;
use super::operators::{play_finite, DeadZoneSuperposition, PlaySuperposition, RawWeighted};

/// The `format` key of a model file.
pub const MODEL_FORMAT: &str = "teleop/modified-pi";
/// The newest `version` of a model file this code reads: 1 without Duhem operators (what it
/// writes for those, so older builds read them), 2 with them.
pub const MODEL_VERSION: u32 = 2;

/// The largest sample magnitude identification takes: squares of a million samples of it
/// stay far from overflow (a stage's record is in volts and µm, at most thousands). A model's
/// offsets are held to it too.
pub const MAX_MAGNITUDE: f64 = 1e9;

/// Physical units of the model's input and output, carried in the file. The tools that only
/// evaluate a model (`teleop hysteresis predict|invert`) take them as they are; a model that
/// drives a stage must be [`Units::check_stage`]'s volts to micrometres
/// ([`ModifiedPi::stage_model_from_json`] loads it so).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Units {
    pub input: String,
    pub output: String,
}

impl Units {
    /// Volts to micrometres (`"V"` to `"um"` or `"µm"`), what a stage's feedforward computes
    /// with; otherwise why not, in one line.
    pub fn check_stage(&self) -> Result<(), String> {
        if self.input == "V" && matches!(self.output.as_str(), "um" | "µm") {
            return Ok(());
        }
        Err(format!(
            "units {:?} -> {:?}: a stage's feedforward needs a model from volts to micrometres (\"V\" -> \"um\"); identify it from a record in those units",
            self.input, self.output
        ))
    }
}

impl Default for Units {
    fn default() -> Self {
        Units {
            input: "V".into(),
            output: "um".into(),
        }
    }
}

/// A validated modified Prandtl–Ishlinskii model, optionally with Duhem operators (the
/// extended class). Construction checks invertibility.
#[derive(Debug, Clone, PartialEq)]
pub struct ModifiedPi {
    play: PlaySuperposition,
    dead_zone: DeadZoneSuperposition,
    /// Boxed: the modified PI model of the paper stays as small as it was.
    duhem: Option<Box<DuhemSuperposition>>,
    input_offset: f64,
    play_offset: f64,
    output_offset: f64,
    units: Units,
}

/// The exact inverse of a [`ModifiedPi`]: desired output in, input out.
#[derive(Debug, Clone, PartialEq)]
pub struct InverseModel {
    forward_play: PlaySuperposition,
    play: PlaySuperposition,
    dead_zone: DeadZoneSuperposition,
    input_offset: f64,
    play_offset: f64,
    output_offset: f64,
    extended: Option<Box<ExtendedInverse>>,
}

/// What the inverse of the extended class needs: the forward play and Duhem parts and the
/// smallest slope of `p(u)` along a monotone move. Its state is the forward state.
#[derive(Debug, Clone, PartialEq)]
struct ExtendedInverse {
    play: PlaySuperposition,
    duhem: DuhemSuperposition,
    slope_min: f64,
}

impl ModifiedPi {
    pub fn new(
        play: PlaySuperposition,
        dead_zone: DeadZoneSuperposition,
        input_offset: f64,
        play_offset: f64,
        output_offset: f64,
        units: Units,
    ) -> Result<Self, ModelError> {
        for (key, value) in [
            ("input_offset", input_offset),
            ("play_offset", play_offset),
            ("output_offset", output_offset),
        ] {
            // As identification's samples: beyond it a model's sums overflow.
            if !(value.is_finite() && value.abs() <= MAX_MAGNITUDE) {
                return Err(ModelError::BadOffset { key, value });
            }
        }
        Ok(ModifiedPi {
            play,
            dead_zone,
            duhem: None,
            input_offset,
            play_offset,
            output_offset,
            units,
        })
    }

    /// The extended class: adds Duhem operators to the play output, checking that the output
    /// stays strictly increasing along every monotone move (so the inverse exists).
    pub fn with_duhem(mut self, duhem: DuhemSuperposition) -> Result<Self, ModelError> {
        let min_prefix = min_prefix_sum(self.play.weights());
        let negative = duhem.negative_slope_bound();
        if min_prefix - negative <= 0.0 {
            return Err(ModelError::NotMonotone {
                min_prefix,
                negative,
            });
        }
        self.duhem = Some(Box::new(duhem));
        Ok(self)
    }

    pub fn play(&self) -> &PlaySuperposition {
        &self.play
    }
    pub fn dead_zone(&self) -> &DeadZoneSuperposition {
        &self.dead_zone
    }
    pub fn input_offset(&self) -> f64 {
        self.input_offset
    }
    pub fn play_offset(&self) -> f64 {
        self.play_offset
    }
    pub fn output_offset(&self) -> f64 {
        self.output_offset
    }
    pub fn units(&self) -> &Units {
        &self.units
    }
    /// The Duhem operators of the extended class, if the model has them.
    pub fn duhem(&self) -> Option<&DuhemSuperposition> {
        self.duhem.as_deref()
    }
    /// For the extended class, the least slope of the play output along a monotone move (the
    /// play weights' smallest prefix sum less what the negative Duhem weights can take off):
    /// positive, as `with_duhem` checked.
    pub fn extended_slope_min(&self) -> Option<f64> {
        let d = self.duhem.as_deref()?;
        Some(min_prefix_sum(self.play.weights()) - d.negative_slope_bound())
    }

    /// Length of a state vector: the play operators' states, and with Duhem operators also
    /// the last input and their states.
    pub fn n_play(&self) -> usize {
        state_len(&self.play, self.duhem.as_deref())
    }

    /// The state at rest at input `v` (eq 8 with every `y0` centred on the input; Duhem
    /// operators demagnetised).
    pub fn rest_state(&self, v: f64) -> Vec<f64> {
        let u = v - self.input_offset;
        let mut s = self.play.rest_state(u);
        if let Some(d) = &self.duhem {
            s.push(u);
            s.extend(std::iter::repeat_n(0.0, d.len()));
        }
        s
    }

    /// One streaming step: advances `state` with input `v` and returns the output. No allocation.
    #[inline]
    pub fn step(&self, state: &mut [f64], v: f64) -> f64 {
        let u = v - self.input_offset;
        let n = self.play.len();
        let mut p = self.play.step(&mut state[..n], u);
        if let Some(d) = &self.duhem {
            let du = u - state[n];
            state[n] = u;
            p += d.step(&mut state[n + 1..], du);
        }
        self.dead_zone.eval(p + self.play_offset) + self.output_offset
    }

    /// The output for the current `state`, without advancing it.
    pub fn output(&self, state: &[f64]) -> f64 {
        let n = self.play.len();
        let mut p = self.play.output(&state[..n]);
        if let Some(d) = &self.duhem {
            p += d.output(&state[n + 1..]);
        }
        self.dead_zone.eval(p + self.play_offset) + self.output_offset
    }

    /// Batch form: the output for every input sample, advancing `state` through them.
    pub fn predict(&self, inputs: &[f64], state: &mut [f64]) -> Vec<f64> {
        inputs.iter().map(|&v| self.step(state, v)).collect()
    }

    /// The exact inverse: Kuhnen's formulas (eqs 16–20), and for the extended class the
    /// dead-zone inverse followed by a one-step monotone solve.
    pub fn inverse(&self) -> InverseModel {
        let extended = self
            .duhem
            .as_ref()
            .zip(self.extended_slope_min())
            .map(|(d, slope_min)| {
                Box::new(ExtendedInverse {
                    play: self.play.clone(),
                    duhem: (**d).clone(),
                    slope_min,
                })
            });
        InverseModel {
            forward_play: self.play.clone(),
            play: self.play.inverse(),
            dead_zone: self.dead_zone.inverse(),
            input_offset: self.input_offset,
            play_offset: self.play_offset,
            output_offset: self.output_offset,
            extended,
        }
    }

    /// Serializes the model, with the inverse's parameters and optional identification metadata.
    pub fn to_json(&self, identification: Option<serde_json::Value>) -> String {
        let inv = self.inverse();
        let file = ModelFile {
            format: MODEL_FORMAT.into(),
            version: if self.duhem.is_some() { 2 } else { 1 },
            units: self.units.clone(),
            input_offset: self.input_offset,
            play_offset: self.play_offset,
            output_offset: self.output_offset,
            play: self.play.clone(),
            dead_zone: self.dead_zone.clone(),
            duhem: self.duhem.as_deref().cloned(),
            inverse: Some(InverseFile {
                play: inv.play.clone().into(),
                dead_zone: inv.dead_zone.clone().into(),
            }),
            identification,
        };
        // Serializing plain numbers and strings into JSON cannot fail.
        serde_json::to_string_pretty(&file).unwrap_or_default()
    }

    /// A model file that drives a stage (a node's or the simulator's feedforward, a
    /// calibration's model): [`Self::from_json`], and its units must be volts to micrometres
    /// ([`Units::check_stage`]). The one loader for that use, so no caller forgets the check.
    pub fn stage_model_from_json(text: &str) -> Result<Self, String> {
        let m = Self::from_json(text).map_err(|e| e.to_string())?;
        m.units().check_stage()?;
        Ok(m)
    }

    /// Parses and validates a model file. Errors name the key (and line) that is wrong.
    pub fn from_json(text: &str) -> Result<Self, ModelFileError> {
        let file: ModelFile = serde_json::from_str(text).map_err(ModelFileError::Json)?;
        if file.format != MODEL_FORMAT {
            return Err(ModelError::Format {
                found: file.format,
                expected: MODEL_FORMAT,
            }
            .into());
        }
        let needed = if file.duhem.is_some() { 2 } else { 1 };
        if !(needed..=MODEL_VERSION).contains(&file.version) {
            return Err(ModelFileError::Version(file.version));
        }
        let mut model = ModifiedPi::new(
            file.play,
            file.dead_zone,
            file.input_offset,
            file.play_offset,
            file.output_offset,
            file.units,
        )?;
        if let Some(d) = file.duhem {
            model = model.with_duhem(d)?;
        }
        // Finite weights can still give an inverse that overflows (a play weight of 1e308):
        // saved, it would hold nulls and not read back.
        let computed = model.inverse();
        for (key, values) in [
            ("play.thresholds", computed.play.thresholds()),
            ("play.weights", computed.play.weights()),
            ("dead_zone.thresholds", computed.dead_zone.thresholds()),
            ("dead_zone.weights", computed.dead_zone.weights()),
        ] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(ModelError::NonFinite {
                    key: format!("inverse.{key}[{i}] (computed from the model)"),
                }
                .into());
            }
        }
        if let Some(inv) = file.inverse {
            check_same(
                "play",
                &inv.play,
                computed.play.thresholds(),
                computed.play.weights(),
            )?;
            check_same(
                "dead_zone",
                &inv.dead_zone,
                computed.dead_zone.thresholds(),
                computed.dead_zone.weights(),
            )?;
        }
        Ok(model)
    }
}

/// The smallest prefix sum of the weights: the least slope of the play superposition along a
/// monotone move (the operators that move form a prefix, from r = 0 up).
fn min_prefix_sum(w: &[f64]) -> f64 {
    let mut acc = 0.0;
    let mut min = f64::INFINITY;
    for &wi in w {
        acc += wi;
        min = min.min(acc);
    }
    min
}

fn state_len(play: &PlaySuperposition, duhem: Option<&DuhemSuperposition>) -> usize {
    play.len() + duhem.map_or(0, |d| 1 + d.len())
}

fn check_same(
    what: &str,
    file: &RawWeighted,
    thresholds: &[f64],
    weights: &[f64],
) -> Result<(), ModelError> {
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + a.abs().max(b.abs()));
    for (name, got, want) in [
        ("thresholds", &file.thresholds, thresholds),
        ("weights", &file.weights, weights),
    ] {
        if got.len() != want.len() {
            return Err(ModelError::InverseMismatch {
                key: format!("{what}.{name} (length)"),
                file: got.len() as f64,
                computed: want.len() as f64,
            });
        }
        for (i, (&a, &b)) in got.iter().zip(want).enumerate() {
            if !close(a, b) {
                return Err(ModelError::InverseMismatch {
                    key: format!("{what}.{name}[{i}]"),
                    file: a,
                    computed: b,
                });
            }
        }
    }
    Ok(())
}

impl InverseModel {
    pub fn play(&self) -> &PlaySuperposition {
        &self.play
    }
    pub fn dead_zone(&self) -> &DeadZoneSuperposition {
        &self.dead_zone
    }
    /// Length of an inverse state vector (the forward state's length for the extended class).
    pub fn n_play(&self) -> usize {
        match &self.extended {
            Some(e) => state_len(&e.play, Some(&e.duhem)),
            None => self.play.len(),
        }
    }

    /// Eq (21): inverse play states matching the forward model's play states `forward` (for
    /// the extended class, whose inverse works on the forward state, a copy).
    pub fn state_from_forward(&self, forward: &[f64], out: &mut [f64]) {
        match &self.extended {
            Some(_) => out.copy_from_slice(forward),
            None => self.forward_play.inverse_state(forward, out),
        }
    }

    /// The reverse of [`Self::state_from_forward`]: forward states from inverse states.
    pub fn forward_state_from_inverse(&self, inverse: &[f64], out: &mut [f64]) {
        match &self.extended {
            Some(_) => out.copy_from_slice(inverse),
            None => self.play.inverse_state(inverse, out),
        }
    }

    /// One streaming step: desired output in, model input out. No allocation.
    #[inline]
    pub fn step(&self, state: &mut [f64], x_desired: f64) -> f64 {
        let p = self.dead_zone.eval(x_desired - self.output_offset) - self.play_offset;
        match &self.extended {
            Some(e) => e.solve(state, p) + self.input_offset,
            None => self.play.step(state, p) + self.input_offset,
        }
    }

    /// Batch form over a slice of desired outputs.
    pub fn invert(&self, desired: &[f64], state: &mut [f64]) -> Vec<f64> {
        desired.iter().map(|&x| self.step(state, x)).collect()
    }
}

impl ExtendedInverse {
    /// The play output and its slope after moving from `state` to input `u` (no change).
    #[inline]
    fn trial(&self, state: &[f64], u: f64) -> (f64, f64) {
        let n = self.play.len();
        let du = u - state[n];
        let (mut p, mut slope) = self.duhem.trial(&state[n + 1..], du);
        let s = if du >= 0.0 { 1.0 } else { -1.0 };
        for ((&y, &r), &w) in state[..n]
            .iter()
            .zip(self.play.thresholds())
            .zip(self.play.weights())
        {
            p += w * play_finite(u, r, y);
            // An operator pushed by the input follows it with slope 1 (a 0/1 factor rather
            // than a branch: which operators ride changes from one solve to the next).
            slope += w * f64::from(u8::from(du != 0.0 && s * (u - y) >= r));
        }
        (p, slope)
    }

    /// The slope of the play output at `state` for a move in direction `s` (±1), the limit of
    /// [`Self::trial`]'s as the move shrinks: the operators the move pushes, and each Duhem
    /// operator's at its state. No exponential: the first Newton step needs only this.
    fn slope_at(&self, state: &[f64], s: f64) -> f64 {
        let n = self.play.len();
        let u = state[n];
        let mut slope = self.duhem.slope_at(&state[n + 1..], s);
        for ((&y, &r), &w) in state[..n]
            .iter()
            .zip(self.play.thresholds())
            .zip(self.play.weights())
        {
            slope += w * f64::from(u8::from(s * (u - y) >= r));
        }
        slope
    }

    /// Finds the input whose step from `state` gives play output `p_target`, advances the
    /// state to it and returns it ([`solve_monotone`] on [`Self::trial`]).
    fn solve(&self, state: &mut [f64], p_target: f64) -> f64 {
        let n = self.play.len();
        let u0 = state[n];
        let p0 = self.play.output(&state[..n]) + self.duhem.output(&state[n + 1..]);
        let gap = p_target - p0;
        if !gap.is_finite() || gap == 0.0 {
            return u0;
        }
        let s = gap.signum();
        let t = solve_monotone(
            gap.abs(),
            self.slope_at(state, s),
            self.slope_min,
            u0.abs(),
            |t| {
                let (p, slope) = self.trial(state, u0 + s * t);
                (s * (p - p_target), slope)
            },
        );
        let u = u0 + s * t;
        let du = u - u0;
        self.play.step(&mut state[..n], u);
        state[n] = u;
        self.duhem.step(&mut state[n + 1..], du);
        u
    }
}

/// The move `t ≥ 0` that closes `gap` (> 0) of a one-step map rising at least `slope_min`
/// along the move: `f(t)`, from `trial(t) = (f, slope)`, is the output past its target, in the
/// move's direction. `f` has its root within `[0, gap/slope_min]`, which brackets it; Newton
/// from the slope at the start (`slope_start`), bisection where a step leaves the bracket.
/// Once a step would move the input (of magnitude `u_abs`) by no more than its rounding, that
/// is the root. The extended class's inverse, whatever form its model is kept in.
pub(crate) fn solve_monotone(
    gap: f64,
    slope_start: f64,
    slope_min: f64,
    u_abs: f64,
    mut trial: impl FnMut(f64) -> (f64, f64),
) -> f64 {
    let (mut lo, mut hi) = (0.0, gap / slope_min);
    let mut t = hi.min(gap / slope_start.max(slope_min));
    let mut best = (f64::INFINITY, hi);
    for _ in 0..200 {
        let (f, slope) = trial(t);
        if f.abs() < best.0 {
            best = (f.abs(), t);
        }
        if f == 0.0 {
            break;
        }
        if f < 0.0 {
            lo = t;
        } else {
            hi = t;
        }
        let resolution = 4.0 * f64::EPSILON * (u_abs + hi);
        if hi - lo <= resolution {
            break;
        }
        let newton = t - f / slope.max(slope_min);
        if (newton - t).abs() <= resolution && newton >= lo && newton <= hi {
            // The next step is below the input's rounding: `t` is the root.
            break;
        }
        t = if newton > lo && newton < hi {
            newton
        } else {
            0.5 * (lo + hi)
        };
    }
    best.1
}

/// Why a model file could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ModelFileError {
    #[error("{0}")]
    Json(serde_json::Error),
    #[error("{0}")]
    Model(#[from] ModelError),
    #[error(
        "version is {0}, this build reads version 1 (modified PI) and 2 (with duhem operators)"
    )]
    Version(u32),
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelFile {
    format: String,
    version: u32,
    units: Units,
    input_offset: f64,
    play_offset: f64,
    output_offset: f64,
    play: PlaySuperposition,
    dead_zone: DeadZoneSuperposition,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    duhem: Option<DuhemSuperposition>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    inverse: Option<InverseFile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    identification: Option<serde_json::Value>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct InverseFile {
    play: RawWeighted,
    dead_zone: RawWeighted,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> ModifiedPi {
        let play = PlaySuperposition::new(vec![0.0, 10.0, 20.0], vec![0.6, 0.3, 0.1]).unwrap();
        let dz = DeadZoneSuperposition::new(vec![0.0, 30.0], vec![1.0, -0.4]).unwrap();
        ModifiedPi::new(play, dz, 1.0, 2.0, 3.0, Units::default()).unwrap()
    }

    fn edit(f: impl Fn(&mut serde_json::Value)) -> String {
        let mut v: serde_json::Value = serde_json::from_str(&model().to_json(None)).unwrap();
        f(&mut v);
        v.to_string()
    }

    fn load_err(text: &str) -> String {
        ModifiedPi::from_json(text).unwrap_err().to_string()
    }

    fn extended() -> ModifiedPi {
        let d = DuhemSuperposition::new(
            vec![0.01, 0.03, 0.03],
            vec![-0.5, 0.0, 0.5],
            vec![0.2, -0.2, 0.06],
        )
        .unwrap();
        model().with_duhem(d).unwrap()
    }

    /// The first Newton step takes the slope at the state (no trial move): it is the limit of
    /// a trial's slope as the move shrinks, rising and falling, along a history with reversals.
    #[test]
    fn the_slope_at_a_state_is_the_limit_of_a_trial_move() {
        let m = extended();
        let inv = m.inverse();
        let e = inv.extended.as_deref().unwrap();
        let mut state = m.rest_state(0.0);
        for (k, v) in [0.0, 40.0, 25.0, 70.0, 55.0, 60.0, 10.0]
            .into_iter()
            .enumerate()
        {
            m.step(&mut state, v);
            let u = state[m.play().len()];
            for s in [1.0, -1.0] {
                let (_, trial) = e.trial(&state, u + s * 1e-9);
                let at = e.slope_at(&state, s);
                assert!((trial - at).abs() < 1e-6, "step {k} s {s}: {trial} vs {at}");
            }
        }
    }

    /// The extended inverse stops at the root to rounding: forward of inverse within a few
    /// ulps of the target, across moves of every size.
    #[test]
    fn the_extended_inverse_lands_on_the_target_to_rounding() {
        let m = extended();
        let inv = m.inverse();
        let mut fwd = m.rest_state(0.0);
        m.step(&mut fwd, 0.0);
        let mut inv_state = vec![0.0; inv.n_play()];
        inv.state_from_forward(&fwd, &mut inv_state);
        for (k, x_d) in [5.0, 5.000001, 30.0, 12.0, 12.5, 80.0, 79.99, 2.0]
            .into_iter()
            .enumerate()
        {
            let v = inv.step(&mut inv_state, x_d);
            let x = m.step(&mut fwd, v);
            assert!(
                (x - x_d).abs() <= 1e-12 * (1.0 + x_d.abs()),
                "{k}: {x} vs {x_d}"
            );
        }
    }

    #[test]
    fn a_stage_model_maps_volts_to_micrometres() {
        let u = |i: &str, o: &str| Units {
            input: i.into(),
            output: o.into(),
        };
        assert!(Units::default().check_stage().is_ok());
        assert!(u("V", "µm").check_stage().is_ok());
        for (i, o) in [("V", "mm"), ("kV", "um"), ("", "")] {
            let e = u(i, o).check_stage().unwrap_err();
            assert!(
                e.contains(&format!("{i:?} -> {o:?}")) && !e.contains('\n'),
                "{e}"
            );
        }
        // The stage loader applies the check; the plain loader evaluates the file as given.
        assert!(ModifiedPi::stage_model_from_json(&model().to_json(None)).is_ok());
        let mm = edit(|v| v["units"]["output"] = "mm".into());
        assert!(ModifiedPi::from_json(&mm).is_ok());
        let e = ModifiedPi::stage_model_from_json(&mm).unwrap_err();
        assert!(e.contains("\"V\" -> \"mm\""), "{e}");
    }

    #[test]
    fn json_round_trip_keeps_the_model() {
        let m = model();
        let back = ModifiedPi::from_json(&m.to_json(Some(serde_json::json!({"n": 3})))).unwrap();
        assert_eq!(m, back);
    }

    #[test]
    fn invertibility_violations_are_rejected_with_the_failing_condition() {
        let e = load_err(&edit(|v| {
            v["play"]["weights"] = serde_json::json!([0.6, -0.7, 0.1])
        }));
        assert!(
            e.contains("play.weights: prefix sum of weights 0..=1"),
            "{e}"
        );
        let e = load_err(&edit(|v| {
            v["dead_zone"]["thresholds"] = serde_json::json!([0.0, -1.0])
        }));
        assert!(
            e.contains("dead_zone.thresholds[1]") && e.contains("strictly increasing"),
            "{e}"
        );
        let e = load_err(&edit(|v| {
            v["play"]["thresholds"] = serde_json::json!([0.0, 10.0])
        }));
        assert!(e.contains("2 thresholds but 3 weights"), "{e}");
        let e = load_err(&edit(|v| {
            v["play"]["thresholds"] = serde_json::json!([1.0, 10.0, 20.0])
        }));
        assert!(e.contains("play.thresholds[0] is 1"), "{e}");
        let e = load_err(&edit(|v| v["play"]["weights"] = serde_json::json!([])));
        assert!(
            e.contains("play: no operators") || e.contains("thresholds but"),
            "{e}"
        );
        // Non-finite numbers: JSON has no NaN, and out-of-range literals are refused.
        let text =
            model()
                .to_json(None)
                .replacen("\"input_offset\": 1.0", "\"input_offset\": 1e999", 1);
        assert!(ModifiedPi::from_json(&text).is_err());
        let e = load_err(&edit(|v| {
            v["inverse"]["play"]["weights"][1] = serde_json::json!(5.0)
        }));
        assert!(e.contains("inverse.play.weights[1]"), "{e}");
        let e = load_err(&edit(|v| v["format"] = serde_json::json!("other")));
        assert!(e.contains("format"), "{e}");
        let e = load_err(&edit(|v| v["extra"] = serde_json::json!(1)));
        assert!(e.contains("unknown field"), "{e}");
    }

    #[test]
    fn json_errors_carry_the_line() {
        let e = load_err("{\n  \"format\": \"teleop/modified-pi\",\n  \"version\": 1,\n  oops\n}");
        assert!(e.contains("line 4"), "{e}");
    }
}
