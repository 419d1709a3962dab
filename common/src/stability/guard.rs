//! The delay guard: past the largest round trip the master's gains are proven stable for
//! (Llewellyn's criterion for the fixed design, the table's end for `adaptive`), force feedback
//! fades out, so the two ports decouple and stay stable whatever the delay; it comes back once
//! the measured round trip is under the limit again by a margin. Pure: the master side steps it
//! with the round trip the link measured, in the simulator as in the node, so both fade at the
//! same round trips.

/// Feedback comes back below this fraction of the limit (hysteresis against a round trip that
/// hovers at the limit).
pub const REARM_FRACTION: f64 = 0.95;

/// A change of the guard's verdict, for the node to log (the simulator ignores it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GuardChange {
    /// The round trip passed the limit: force feedback fades out.
    Tripped { rtt_s: f64, limit_s: f64 },
    /// Back under `REARM_FRACTION × limit`: force feedback fades in.
    Cleared { rtt_s: f64, limit_s: f64 },
}

/// Watches the measured round trip against the largest one the gains pass for.
#[derive(Debug, Clone, PartialEq)]
pub struct DelayGuard {
    /// `None`: no limit (the guard is off, or the stabiliser is passive for any delay).
    limit_s: Option<f64>,
    over: bool,
    over_s: f64,
    episodes: u64,
}

impl DelayGuard {
    pub fn new(limit_s: Option<f64>) -> DelayGuard {
        DelayGuard {
            limit_s,
            over: false,
            over_s: 0.0,
            episodes: 0,
        }
    }

    /// One period with the round trip just measured (NaN: none yet, which changes nothing).
    #[inline]
    pub fn observe(&mut self, rtt_s: f64, dt_s: f64) -> Option<GuardChange> {
        let limit_s = self.limit_s?;
        let mut change = None;
        if rtt_s.is_finite() {
            if !self.over && rtt_s > limit_s {
                self.over = true;
                self.episodes += 1;
                change = Some(GuardChange::Tripped { rtt_s, limit_s });
            } else if self.over && rtt_s < REARM_FRACTION * limit_s {
                self.over = false;
                change = Some(GuardChange::Cleared { rtt_s, limit_s });
            }
        }
        if self.over {
            self.over_s += dt_s;
        }
        change
    }

    /// Force feedback may be on.
    pub fn allows_feedback(&self) -> bool {
        !self.over
    }

    /// The largest round trip the gains pass for (s); `None`: no limit.
    pub fn limit_s(&self) -> Option<f64> {
        self.limit_s
    }

    /// Time spent over the limit (s).
    pub fn over_s(&self) -> f64 {
        self.over_s
    }

    /// How many times the round trip passed the limit.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trips_past_the_limit_and_clears_only_under_the_rearm_fraction() {
        let mut g = DelayGuard::new(Some(2.0));
        assert_eq!(g.observe(f64::NAN, 0.001), None);
        assert_eq!(g.observe(1.9, 0.001), None);
        assert!(g.allows_feedback());
        assert_eq!(
            g.observe(2.1, 0.001),
            Some(GuardChange::Tripped {
                rtt_s: 2.1,
                limit_s: 2.0
            })
        );
        assert!(!g.allows_feedback());
        // Between 0.95 × limit and the limit it stays tripped, and NaN changes nothing.
        assert_eq!(g.observe(1.95, 0.001), None);
        assert_eq!(g.observe(f64::NAN, 0.001), None);
        assert!(!g.allows_feedback());
        assert!(matches!(
            g.observe(1.89, 0.001),
            Some(GuardChange::Cleared { .. })
        ));
        assert!(g.allows_feedback());
        assert_eq!(g.episodes(), 1);
        // Over for the three periods from the trip to the one before it cleared.
        assert!((g.over_s() - 0.003).abs() < 1e-12, "{}", g.over_s());
    }

    #[test]
    fn without_a_limit_it_never_trips() {
        let mut g = DelayGuard::new(None);
        assert_eq!(g.observe(1e6, 0.001), None);
        assert!(g.allows_feedback());
        assert_eq!((g.episodes(), g.over_s()), (0, 0.0));
    }
}
