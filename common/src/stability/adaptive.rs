//! The stabilisers' parameters, and the `adaptive` one: the master re-designs its damping
//! `b̄m` online from the measured round trip. The design is Llewellyn's (the smallest `b̄m`
//! passing at a total delay, [`min_master_damping`]), tabulated once at start-up over a grid of
//! round trips, so the loop only looks it up.
//!
//! Each period: the largest round trip over the last `window_s` (a ring of sub-window maxima,
//! no allocation) gives the target `margin × b̄m_min(RTT_max)`, with `b̄m_min` taken at the grid
//! point at or above the round trip (conservative). The damping rises to the target at once and
//! falls toward it at most `max_decrease_per_s`; it is never below `margin × b̄m_min` of the
//! round trip just measured. Past the table's largest round trip nothing passes by design: the
//! damping stays at the table's top and [`AdaptiveDamping::beyond_table`] says so (the master
//! node then fades force feedback out, which decouples the ports).

use serde::{Deserialize, Serialize};

use super::{min_master_damping, TdpaParams, TwoPort};
use crate::checks;

/// Which stabiliser the master runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum StabilizerKind {
    /// The paper's fixed design: `[master.impedance]` as configured.
    #[default]
    Llewellyn,
    /// `b̄m` re-designed online from the measured round trip.
    Adaptive,
    /// Time-domain passivity of the delayed channel (`stability::tdpa`) over a low fixed `b̄m`.
    Tdpa,
}

impl StabilizerKind {
    pub fn name(self) -> &'static str {
        match self {
            StabilizerKind::Llewellyn => "llewellyn",
            StabilizerKind::Adaptive => "adaptive",
            StabilizerKind::Tdpa => "tdpa",
        }
    }

    /// The code on the wire (`MasterToSlave::stabilizer`).
    pub fn code(self) -> u8 {
        match self {
            StabilizerKind::Llewellyn => 0,
            StabilizerKind::Adaptive => 1,
            StabilizerKind::Tdpa => 2,
        }
    }

    pub fn from_code(code: u8) -> Option<StabilizerKind> {
        match code {
            0 => Some(StabilizerKind::Llewellyn),
            1 => Some(StabilizerKind::Adaptive),
            2 => Some(StabilizerKind::Tdpa),
            _ => None,
        }
    }
}

impl std::str::FromStr for StabilizerKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "llewellyn" => Ok(StabilizerKind::Llewellyn),
            "adaptive" => Ok(StabilizerKind::Adaptive),
            "tdpa" => Ok(StabilizerKind::Tdpa),
            other => Err(format!(
                "unknown stabilizer {other:?} (llewellyn, adaptive or tdpa)"
            )),
        }
    }
}

/// `[stabilizer]`: the kind, and the adaptive design's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StabilizerParams {
    pub kind: StabilizerKind,
    /// Round trips are remembered this long: the design follows the largest (s).
    pub window_s: f64,
    /// The design's factor over Llewellyn's smallest `b̄m` (the shipped 0.7 is 1.325 × 0.528).
    pub margin: f64,
    /// How fast the damping may fall (N·m·s/rad per s); it rises at once.
    pub max_decrease_per_s: f64,
    /// The table covers round trips up to this (s).
    pub rtt_max_s: f64,
    /// The table's round-trip step (s).
    pub rtt_step_s: f64,
    /// Past the largest round trip the design is proven for, force feedback fades out
    /// (`stability::guard`). `false` renders the design at any round trip: only to show what
    /// an unguarded design does (docs/stabilisers.md), never for a real operator.
    pub delay_guard: bool,
    /// `[stabilizer.tdpa]`: the passivity controllers' settings.
    pub tdpa: TdpaParams,
}

impl Default for StabilizerParams {
    fn default() -> Self {
        StabilizerParams {
            kind: StabilizerKind::Llewellyn,
            window_s: 10.0,
            margin: 1.325,
            max_decrease_per_s: 0.1,
            rtt_max_s: 4.0,
            rtt_step_s: 0.02,
            delay_guard: true,
            tdpa: TdpaParams::default(),
        }
    }
}

impl StabilizerParams {
    pub fn validate(&self) -> Result<(), String> {
        checks::positive(&[
            ("window_s", self.window_s),
            ("max_decrease_per_s", self.max_decrease_per_s),
            ("rtt_max_s", self.rtt_max_s),
            ("rtt_step_s", self.rtt_step_s),
        ])?;
        if !(self.margin.is_finite() && self.margin >= 1.0) {
            return Err(format!(
                "margin = {}: must be at least 1 (below Llewellyn's design nothing is proven)",
                self.margin
            ));
        }
        let n = self.rtt_max_s / self.rtt_step_s;
        if n > 10_000.0 {
            return Err(format!(
                "rtt_max_s / rtt_step_s = {n:.0}: at most 10000 table entries"
            ));
        }
        self.tdpa.validate().map_err(|e| format!("tdpa.{e}"))
    }
}

/// Llewellyn's smallest `b̄m` over a grid of round trips `0, step, 2·step, … ≥ rtt_max`.
#[derive(Debug, Clone, PartialEq)]
pub struct DampingTable {
    step_s: f64,
    /// Non-decreasing (a running maximum of the designs, so a larger round trip never needs less).
    values: Vec<f64>,
}

impl DampingTable {
    /// Designs every grid point for the two-port `p` (its `t1`, `t2` are replaced by the grid's
    /// round trip, split as `p`'s are).
    pub fn new(
        p: &TwoPort,
        band: (f64, f64),
        per_decade: usize,
        rtt_max_s: f64,
        step_s: f64,
    ) -> Self {
        let n = (rtt_max_s / step_s).ceil() as usize + 1;
        let total = p.t1 + p.t2;
        let share = if total > 0.0 { p.t1 / total } else { 0.5 };
        let mut values = Vec::with_capacity(n);
        let mut top: f64 = 0.0;
        for i in 0..n {
            let rtt = i as f64 * step_s;
            let q = TwoPort {
                t1: share * rtt,
                t2: (1.0 - share) * rtt,
                ..*p
            };
            top = top.max(min_master_damping(&q, band.0, band.1, per_decade));
            values.push(top);
        }
        DampingTable { step_s, values }
    }

    /// The largest round trip tabulated (s).
    pub fn rtt_max_s(&self) -> f64 {
        (self.values.len() - 1) as f64 * self.step_s
    }

    /// Llewellyn's smallest `b̄m` at the grid point at or above `rtt_s`; `None` past the table.
    #[inline]
    pub fn required(&self, rtt_s: f64) -> Option<f64> {
        let i = (rtt_s.max(0.0) / self.step_s - 1e-9).ceil() as usize;
        self.values.get(i).copied()
    }

    /// The table's top value.
    pub fn top(&self) -> f64 {
        self.values.last().copied().unwrap_or(f64::INFINITY)
    }
}

/// Sub-windows of the round-trip memory.
const BUCKETS: usize = 16;

/// The online design: see the module's notes.
#[derive(Debug, Clone, PartialEq)]
pub struct AdaptiveDamping {
    table: DampingTable,
    margin: f64,
    max_decrease_per_s: f64,
    bucket_s: f64,
    buckets: [f64; BUCKETS],
    bucket: usize,
    bucket_age_s: f64,
    damping: f64,
    beyond: bool,
}

impl AdaptiveDamping {
    /// Starts at `initial` (the configured fixed design) until a round trip is measured.
    pub fn new(p: &StabilizerParams, table: DampingTable, initial: f64) -> Self {
        AdaptiveDamping {
            table,
            margin: p.margin,
            max_decrease_per_s: p.max_decrease_per_s,
            bucket_s: p.window_s / BUCKETS as f64,
            buckets: [f64::NAN; BUCKETS],
            bucket: 0,
            bucket_age_s: 0.0,
            damping: initial,
            beyond: false,
        }
    }

    /// The largest round trip remembered (s), NaN before any.
    pub fn rtt_window_max_s(&self) -> f64 {
        self.buckets
            .iter()
            .copied()
            .filter(|v| !v.is_nan())
            .fold(f64::NAN, f64::max)
    }

    /// One period: `rtt_s` as just measured (NaN: none yet). Returns the damping to render.
    #[inline]
    pub fn step(&mut self, rtt_s: f64, dt_s: f64) -> f64 {
        self.bucket_age_s += dt_s;
        if self.bucket_age_s >= self.bucket_s {
            self.bucket_age_s = 0.0;
            self.bucket = (self.bucket + 1) % BUCKETS;
            self.buckets[self.bucket] = f64::NAN;
        }
        if !rtt_s.is_finite() {
            return self.damping;
        }
        let b = &mut self.buckets[self.bucket];
        *b = if b.is_nan() { rtt_s } else { b.max(rtt_s) };
        let worst = self.rtt_window_max_s();
        let (need_now, target) = match (self.table.required(rtt_s), self.table.required(worst)) {
            (Some(now), Some(w)) => (now * self.margin, w * self.margin),
            _ => {
                let top = self.table.top() * self.margin;
                (top, top)
            }
        };
        self.beyond = self.table.required(rtt_s).is_none();
        self.damping = if target >= self.damping {
            target
        } else {
            (self.damping - self.max_decrease_per_s * dt_s).max(target)
        }
        .max(need_now);
        self.damping
    }

    pub fn damping(&self) -> f64 {
        self.damping
    }

    /// Llewellyn's smallest `b̄m` for a round trip (the table's, at or above it).
    pub fn required(&self, rtt_s: f64) -> Option<f64> {
        self.table.required(rtt_s)
    }

    /// The last round trip measured is past the table: no damping passes by design.
    pub fn beyond_table(&self) -> bool {
        self.beyond
    }

    pub fn rtt_max_s(&self) -> f64 {
        self.table.rtt_max_s()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> TwoPort {
        TwoPort {
            jm: 0.002,
            bm: 0.7,
            km: 0.0,
            lm: 0.1,
            ms: 0.005,
            bs: 15.0,
            ks: 200.0,
            kp: 100e-6 / std::f64::consts::PI,
            kf: 100.0,
            t1: 0.8,
            t2: 0.7,
        }
    }

    fn band() -> (f64, f64) {
        (1e-3, std::f64::consts::PI * 1e4)
    }

    #[test]
    fn the_table_is_llewellyns_design_at_or_above_each_round_trip() {
        let t = DampingTable::new(&shipped(), band(), 500, 3.0, 0.1);
        assert_eq!(t.rtt_max_s(), 3.0);
        let at_1_5 = min_master_damping(&shipped(), band().0, band().1, 500);
        assert!((t.required(1.5).unwrap() - at_1_5).abs() < 1e-12);
        // Between grid points: the larger neighbour's design.
        assert!(t.required(1.45).unwrap() >= t.required(1.4).unwrap());
        assert_eq!(t.required(1.45), t.required(1.5));
        assert!(t.required(3.01).is_none());
        assert_eq!(t.required(0.0), Some(0.0));
    }

    /// The damping never falls below `margin × b̄m_min` of the round trip it measured, falls
    /// at a bounded rate when the link speeds up, and rises at once when it slows down.
    #[test]
    fn adaptive_follows_the_round_trip_and_never_under_designs() {
        let p = StabilizerParams {
            kind: StabilizerKind::Adaptive,
            window_s: 2.0,
            ..StabilizerParams::default()
        };
        let table = DampingTable::new(&shipped(), band(), 500, 4.0, 0.05);
        let mut a = AdaptiveDamping::new(&p, table, 0.7);
        let dt = 1e-3;
        let rtt = |t: f64| if (5.0..10.0).contains(&t) { 3.0 } else { 0.1 };
        let mut prev = a.damping();
        for k in 0..40_000 {
            let t = k as f64 * dt;
            let r = rtt(t);
            let d = a.step(r, dt);
            let need = a.required(r).unwrap() * p.margin;
            assert!(d >= need - 1e-12, "t {t}: {d} under {need}");
            assert!(
                prev - d <= p.max_decrease_per_s * dt + 1e-12,
                "t {t}: fell too fast"
            );
            prev = d;
        }
        // Long after the slow spell, back down to the fast link's design, far below the slow
        // link's (Llewellyn's design at 3 s is 1.91, at 0.1 s 0.527: below about 1.8 s the
        // criterion's need hardly depends on the delay, docs/stabilisers.md).
        let fast = a.required(0.1).unwrap() * p.margin;
        let slow = a.required(3.0).unwrap() * p.margin;
        assert!((a.damping() - fast).abs() < 1e-12, "{}", a.damping());
        assert!(slow > 3.0 * fast, "{slow} vs {fast}");
        assert!(!a.beyond_table());
        a.step(5.0, dt);
        assert!(a.beyond_table());
        assert_eq!(a.damping(), a.table.top() * p.margin);
    }
}
