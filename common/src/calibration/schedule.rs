//! A plan's phases in time, one rule for the slave's and the master's plans: where a plan ends,
//! how many control periods it takes, and which phase a control period falls in.

/// A phase's place in its plan's time (s): the slave's and the master's plans find their
/// phases and their length the same way through it.
pub(crate) trait Timed {
    fn start_and_duration_s(&self) -> (f64, f64);
}

/// Where a plan of `phases` (in order) ends (s).
pub(crate) fn plan_end_s<P: Timed>(phases: &[P]) -> f64 {
    phases.last().map_or(0.0, |p| {
        let (start, duration) = p.start_and_duration_s();
        start + duration
    })
}

/// Control periods at `rate_hz` of a plan `duration_s` long, its last command included.
pub(crate) fn plan_ticks(duration_s: f64, rate_hz: f64) -> usize {
    (duration_s * rate_hz).ceil() as usize + 1
}

/// The time (s) of control period `k` at `rate_hz` and the phase (index) it falls in: the
/// last one begun by then (1e-12 s of rounding allowed).
pub(crate) fn phase_at<P: Timed>(phases: &[P], rate_hz: f64, k: usize) -> (usize, f64) {
    let t = k as f64 / rate_hz;
    let i = phases
        .iter()
        .rposition(|p| p.start_and_duration_s().0 <= t + 1e-12)
        .unwrap_or(0);
    (i, t)
}
