//! The band of the analysis: where the loops that realise the two-port stop (the lowest of the
//! slave's, the master's and the exchange's Nyquist frequencies), or a configured top. Not the
//! master's velocity filter cut-off: above it the handle gets less damping than the model, so
//! stopping there would drop exactly the frequencies where the real two-port is less passive.

use serde::{Deserialize, Serialize};

/// Frequency band and grid of the analysis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnalysisParams {
    /// Lower end of the band (rad/s).
    pub omega_min_rad_s: f64,
    /// Upper end (rad/s); 0 means where the loops that realise the two-port stop
    /// ([`LoopRates::band_top`]).
    pub omega_max_rad_s: f64,
    /// Grid points per decade.
    pub points_per_decade: usize,
    /// `teleop stability --design` returns a `b̄m` that passes for every total delay within
    /// this of the configured one (s).
    pub design_delay_tolerance_s: f64,
}

impl Default for AnalysisParams {
    fn default() -> Self {
        AnalysisParams {
            omega_min_rad_s: 1e-3,
            omega_max_rad_s: 0.0,
            points_per_decade: 2000,
            design_delay_tolerance_s: 0.01,
        }
    }
}

/// The loops that realise the two-port, whose rates end the band.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopRates {
    pub slave_rate_hz: f64,
    pub master_rate_hz: f64,
    /// Messages per second and direction: the delayed signals are sampled at this rate.
    pub exchange_rate_hz: f64,
}

/// What ends the band.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BandLimit {
    /// `[analysis] omega_max_rad_s` or `--omega-max`.
    Configured,
    SlaveNyquist,
    MasterNyquist,
    ExchangeNyquist,
}

impl BandLimit {
    /// Why the band ends there, for the report.
    pub fn reason(self) -> &'static str {
        match self {
            BandLimit::Configured => "configured ([analysis] omega_max_rad_s or --omega-max)",
            BandLimit::SlaveNyquist => "the slave loop's Nyquist frequency: its sampled loop cannot be excited above it",
            BandLimit::MasterNyquist => "the master loop's Nyquist frequency: it renders nothing above it",
            BandLimit::ExchangeNyquist => "the exchange's Nyquist frequency: the delayed signals are sampled at the message rate",
        }
    }
}

impl LoopRates {
    /// The highest frequency at which the loops realise the two-port (rad/s), and which loop
    /// ends it: the lowest of the slave's, the master's and the exchange's Nyquist frequencies
    /// (π·rate); above it no loop of the pair has a sample.
    pub fn band_top(&self) -> (f64, BandLimit) {
        use std::f64::consts::PI;
        [
            (PI * self.slave_rate_hz, BandLimit::SlaveNyquist),
            (PI * self.master_rate_hz, BandLimit::MasterNyquist),
            (PI * self.exchange_rate_hz, BandLimit::ExchangeNyquist),
        ]
        .into_iter()
        .fold((f64::INFINITY, BandLimit::SlaveNyquist), |a, b| {
            if b.0 < a.0 {
                b
            } else {
                a
            }
        })
    }
}

/// The band of an analysis and what ends it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Band {
    pub omega_min_rad_s: f64,
    pub omega_max_rad_s: f64,
    pub limit: BandLimit,
}

impl AnalysisParams {
    pub fn validate(&self) -> Result<(), String> {
        crate::checks::positive(&[("omega_min_rad_s", self.omega_min_rad_s)])?;
        crate::checks::non_negative(&[
            ("omega_max_rad_s", self.omega_max_rad_s),
            ("design_delay_tolerance_s", self.design_delay_tolerance_s),
        ])?;
        if self.design_delay_tolerance_s > crate::checks::MAX_DELAY_S {
            return Err(format!(
                "design_delay_tolerance_s = {}: must be within 0 … {} s",
                self.design_delay_tolerance_s,
                crate::checks::MAX_DELAY_S
            ));
        }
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

    /// The band: its top is configured, or where the loops that realise the two-port stop.
    pub fn band(&self, loops: &LoopRates) -> Band {
        let (hi, limit) = if self.omega_max_rad_s > 0.0 {
            (self.omega_max_rad_s, BandLimit::Configured)
        } else {
            loops.band_top()
        };
        Band {
            omega_min_rad_s: self.omega_min_rad_s,
            omega_max_rad_s: hi,
            limit,
        }
    }
}
