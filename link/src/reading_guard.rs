//! What a node does with a period's hardware reading: a fresh one is used (and, after a gap,
//! the estimators restart there); a missing one is replaced by the last good reading for at
//! most `max_missed_periods`; past that the hardware counts as lost and the node goes safe
//! until readings resume. One policy, shared by both nodes through [`GuardedDriver`].

use teleop_common::driver::{DriverError, DriverTiming, Hardware};

/// The verdict on one period's reading.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reading {
    /// A new reading. `after_gap`: readings were missing, or periods were skipped, just before
    /// (restart the estimators). `recovered`: the hardware had been lost.
    Fresh { after_gap: bool, recovered: bool },
    /// No reading: the last good one stands in.
    Reused,
    /// No reading for too long: safe state. `now`: this is the period it happened.
    Lost { now: bool },
}

#[derive(Debug, Clone, Default)]
pub struct ReadingGuard {
    max_missed: u64,
    missed: u64,
    lost: bool,
    /// Periods without a reading, and times the hardware was lost.
    pub missed_total: u64,
    pub losses: u64,
}

impl ReadingGuard {
    pub fn new(max_missed_periods: u32) -> ReadingGuard {
        ReadingGuard {
            max_missed: max_missed_periods as u64,
            ..Default::default()
        }
    }

    /// Judges `read`; `periods` is how many control periods this tick covers. A failed driver
    /// is an error (the node stops).
    pub fn judge<T>(
        &mut self,
        read: Result<T, DriverError>,
        periods: u64,
        last: &mut T,
    ) -> Result<Reading, String> {
        match read {
            Ok(v) => {
                *last = v;
                let verdict = Reading::Fresh {
                    after_gap: self.missed > 0 || periods > 1,
                    recovered: self.lost,
                };
                self.missed = 0;
                self.lost = false;
                Ok(verdict)
            }
            Err(DriverError::Missed(_)) => {
                self.missed += 1;
                self.missed_total += 1;
                if self.lost {
                    Ok(Reading::Lost { now: false })
                } else if self.missed > self.max_missed {
                    self.lost = true;
                    self.losses += 1;
                    Ok(Reading::Lost { now: true })
                } else {
                    Ok(Reading::Reused)
                }
            }
            Err(DriverError::Failed(e)) => Err(e),
        }
    }

    /// Consecutive periods without a reading so far.
    pub fn missed(&self) -> u64 {
        self.missed
    }
}

/// A node's driver with the missing-reading policy around it: the last good reading, the
/// verdict on each period's, and the hardware's part of the node's report.
pub struct GuardedDriver<D: ?Sized + Hardware> {
    pub driver: Box<D>,
    guard: ReadingGuard,
    last: D::Sensors,
}

impl<D: ?Sized + Hardware> GuardedDriver<D> {
    /// `first`: the reading the driver gave when it was opened.
    pub fn new(driver: Box<D>, first: D::Sensors, max_missed_periods: u32) -> GuardedDriver<D> {
        GuardedDriver {
            driver,
            guard: ReadingGuard::new(max_missed_periods),
            last: first,
        }
    }

    /// Reads the period (`periods` control periods of `dt_s` in all) and judges it; [`last`]
    /// then holds the reading to control with. A failed driver is an error (the node stops).
    ///
    /// [`last`]: GuardedDriver::last
    #[inline]
    pub fn read(&mut self, dt_s: f64, periods: u64) -> Result<Reading, String> {
        let r = self.driver.read(dt_s);
        self.guard.judge(r, periods, &mut self.last)
    }

    /// The reading to control with: this period's, or the last good one.
    #[inline]
    pub fn last(&self) -> D::Sensors {
        self.last
    }

    /// Consecutive periods without a reading so far.
    pub fn missed(&self) -> u64 {
        self.guard.missed()
    }

    pub fn identity(&self) -> (&'static str, DriverTiming) {
        (self.driver.name(), self.driver.timing())
    }

    pub fn report(&self) -> HardwareReport {
        HardwareReport {
            driver: self.driver.name(),
            stats: self.driver.stats(),
            losses: self.guard.losses,
            missed_readings: self.guard.missed_total,
        }
    }
}

/// The hardware's side of a finished run.
pub struct HardwareReport {
    pub driver: &'static str,
    pub stats: Option<serde_json::Value>,
    /// Times the hardware stopped answering past `max_missed_periods`, and periods without a
    /// reading in all.
    pub losses: u64,
    pub missed_readings: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reuse_then_lose_then_recover() {
        let mut g = ReadingGuard::new(2);
        let mut last = 0;
        let miss = || Err(DriverError::Missed("x"));
        assert_eq!(
            g.judge(Ok(1), 1, &mut last),
            Ok(Reading::Fresh {
                after_gap: false,
                recovered: false
            })
        );
        assert_eq!(g.judge(miss(), 1, &mut last), Ok(Reading::Reused));
        assert_eq!(g.judge(miss(), 1, &mut last), Ok(Reading::Reused));
        assert_eq!(
            g.judge(miss(), 1, &mut last),
            Ok(Reading::Lost { now: true })
        );
        assert_eq!(
            g.judge(miss(), 1, &mut last),
            Ok(Reading::Lost { now: false })
        );
        assert_eq!(last, 1, "the last good reading stands");
        assert_eq!(
            g.judge(Ok(2), 1, &mut last),
            Ok(Reading::Fresh {
                after_gap: true,
                recovered: true
            })
        );
        assert_eq!(
            g.judge(Ok(3), 3, &mut last),
            Ok(Reading::Fresh {
                after_gap: true,
                recovered: false
            })
        );
        assert_eq!((g.missed_total, g.losses, last), (4, 1, 3));
        assert!(g
            .judge(
                Err::<i32, _>(DriverError::Failed("gone".into())),
                1,
                &mut last
            )
            .is_err());
    }
}
