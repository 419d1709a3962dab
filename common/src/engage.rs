//! Engage/disengage of the slave as an explicit state machine (waiting → aligning → engaged →
//! safe), and the master's smooth fade of force feedback. Pure: time and stream freshness are
//! inputs, so the simulator and the nodes run the same logic.

use serde::{Deserialize, Serialize};

/// The slave's teleoperation state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SlaveMode {
    /// No master stream yet: hold the stage where it is.
    Waiting,
    /// Streams live: the setpoint moves at a limited speed toward the master's mapped position.
    Aligning,
    /// The slave follows the master.
    Engaged,
    /// A stream went stale: hold position with a slew-limited voltage until it comes back.
    Safe,
    /// Emergency stop: the voltage ramps down at the safe slew limit and stays down until the
    /// E-stop is released (then Safe, and aligning again before engaging).
    EStop,
    /// The node is stopping (a signal, or its `--duration` is over): the voltage ramps down at
    /// the safe slew limit as for an E-stop, and the node exits once it is down. No way back.
    Stopping,
}

impl SlaveMode {
    /// The mode's name in JSON, recordings and the live view (the serde name).
    pub fn name(self) -> &'static str {
        match self {
            SlaveMode::Waiting => "waiting",
            SlaveMode::Aligning => "aligning",
            SlaveMode::Engaged => "engaged",
            SlaveMode::Safe => "safe",
            SlaveMode::EStop => "e-stop",
            SlaveMode::Stopping => "stopping",
        }
    }

    pub fn code(self) -> u8 {
        match self {
            SlaveMode::Waiting => 0,
            SlaveMode::Aligning => 1,
            SlaveMode::Engaged => 2,
            SlaveMode::Safe => 3,
            SlaveMode::EStop => 4,
            SlaveMode::Stopping => 5,
        }
    }
    /// The modes in which the voltage ramps down at the safe slew limit, whatever the streams
    /// and the sensors say.
    pub fn ramps_down(self) -> bool {
        matches!(self, SlaveMode::EStop | SlaveMode::Stopping)
    }

    pub fn from_code(c: u8) -> Option<SlaveMode> {
        Some(match c {
            0 => SlaveMode::Waiting,
            1 => SlaveMode::Aligning,
            2 => SlaveMode::Engaged,
            3 => SlaveMode::Safe,
            4 => SlaveMode::EStop,
            5 => SlaveMode::Stopping,
            _ => return None,
        })
    }
}

/// Parameters of alignment and of the watchdog.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EngageParams {
    /// Engage when setpoint and stage are within this of the master's mapped position (µm).
    pub align_tolerance_um: f64,
    /// Speed of the setpoint while aligning (µm/s).
    pub align_speed_um_s: f64,
    /// Stage range the master position must map into (µm).
    pub range_min_um: f64,
    pub range_max_um: f64,
    /// A stream with no message for this long is stale (s, on the receiver's steady clock).
    pub stale_timeout_s: f64,
    /// Both streams must have been live this long before the slave starts aligning (s). After a
    /// partition heals, a TCP link first delivers the messages it held: this lets that burst
    /// of old positions pass before the slave picks its target.
    pub settle_s: f64,
    /// A master reference faster than this (µm/s at the stage) is not followed, as a target out
    /// of range is not: no hand moves the master so fast.
    pub max_reference_speed_um_s: f64,
    /// Nor one accelerating faster than this (µm/s²; the slave rebuilds it from the message's
    /// velocity, forces and damping, eq. 46).
    pub max_reference_accel_um_s2: f64,
    /// A slave force beyond ± this (N) is no measurement of a micro-stage's contact: the master
    /// does not render it (feedback fades out until a plausible force comes; counted).
    pub max_slave_force_n: f64,
    /// The master's stream may run ahead of a 2× playback by at most this much of its own
    /// time (s; [`BacklogGuard`]): past it the slave is catching up on a queue that drains (a
    /// delay that fell, a rate limit lifted), and would replay the operator's motion at speed.
    pub max_backlog_s: f64,
    /// The slave's own loop oscillating (`OscillationWatch`): this many swings of the stage
    /// against its reference, each past `oscillation_swing_um`, within `oscillation_window_s`,
    /// latch the slave down as an E-stop does. 0 swings: not watched.
    pub oscillation_swings: u32,
    pub oscillation_swing_um: f64,
    pub oscillation_window_s: f64,
}

impl Default for EngageParams {
    fn default() -> Self {
        EngageParams {
            align_tolerance_um: 0.05,
            align_speed_um_s: 20.0,
            range_min_um: 2.0,
            range_max_um: 98.0,
            stale_timeout_s: 0.25,
            settle_s: 0.5,
            max_reference_speed_um_s: 10_000.0,
            max_reference_accel_um_s2: 1.0e6,
            max_slave_force_n: 100.0,
            max_backlog_s: 0.6,
            oscillation_swings: 20,
            oscillation_swing_um: 0.5,
            oscillation_window_s: 0.1,
        }
    }
}

impl EngageParams {
    pub fn validate(&self) -> Result<(), String> {
        for (k, v) in [
            ("align_tolerance_um", self.align_tolerance_um),
            ("align_speed_um_s", self.align_speed_um_s),
            ("stale_timeout_s", self.stale_timeout_s),
            ("max_reference_speed_um_s", self.max_reference_speed_um_s),
            ("max_reference_accel_um_s2", self.max_reference_accel_um_s2),
            ("max_slave_force_n", self.max_slave_force_n),
            ("max_backlog_s", self.max_backlog_s),
            ("oscillation_swing_um", self.oscillation_swing_um),
            ("oscillation_window_s", self.oscillation_window_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{k} = {v}: must be a positive number"));
            }
        }
        if self.oscillation_swings != 0
            && !(3..=MAX_OSCILLATION_SWINGS as u32).contains(&self.oscillation_swings)
        {
            return Err(format!(
                "oscillation_swings = {}: 0 (not watched) or 3 … {MAX_OSCILLATION_SWINGS} (fewer would take a reference jump for an oscillation)",
                self.oscillation_swings
            ));
        }
        if !(self.settle_s.is_finite() && self.settle_s >= 0.0) {
            return Err(format!(
                "settle_s = {}: must be a non-negative number",
                self.settle_s
            ));
        }
        if !(self.range_min_um.is_finite()
            && self.range_max_um.is_finite()
            && self.range_min_um < self.range_max_um)
        {
            return Err(format!(
                "range_min_um = {} must be below range_max_um = {}",
                self.range_min_um, self.range_max_um
            ));
        }
        Ok(())
    }
}

/// How much faster than real time a stream may play back its send times without counting as
/// a backlog: 2×, so jitter and a small queue drain pass.
pub const BACKLOG_PLAYBACK_EXCESS: f64 = 1.0;

/// Most swings [`OscillationWatch`] keeps (its `oscillation_swings` is at most this).
pub const MAX_OSCILLATION_SWINGS: usize = 64;

/// The slave's loop oscillating on its own: swings of the stage against the reference it is
/// given (a stiffer or higher-gain stage than the controller's model, a starved host), counted
/// at the control rate. A reference's jump or a contact's make and break is one or two swings; a
/// limit cycle is many, fast. Pure and allocation-free: one call per control period.
#[derive(Debug, Clone)]
pub struct OscillationWatch {
    swings: usize,
    swing_um: f64,
    window_s: f64,
    t_s: f64,
    start_um: f64,
    ext_um: f64,
    dir: f64,
    started: bool,
    /// End times of the latest swings past `swing_um`, a ring.
    ends_s: [f64; MAX_OSCILLATION_SWINGS],
    n: usize,
}

impl OscillationWatch {
    pub fn new(p: &EngageParams) -> OscillationWatch {
        OscillationWatch {
            // `validate` keeps it within the ring.
            swings: (p.oscillation_swings as usize).min(MAX_OSCILLATION_SWINGS),
            swing_um: p.oscillation_swing_um,
            window_s: p.oscillation_window_s,
            t_s: 0.0,
            start_um: 0.0,
            ext_um: 0.0,
            dir: 0.0,
            started: false,
            ends_s: [f64::NEG_INFINITY; MAX_OSCILLATION_SWINGS],
            n: 0,
        }
    }

    /// Forgets what it saw (the loop restarted: a new engagement, the estimators reset).
    pub fn reset(&mut self) {
        self.started = false;
        self.dir = 0.0;
        self.ends_s = [f64::NEG_INFINITY; MAX_OSCILLATION_SWINGS];
        self.n = 0;
    }

    /// One period of `dt_s` with the stage `error_um` off its reference; true when the
    /// swings within the window reach the limit.
    #[inline]
    pub fn step(&mut self, dt_s: f64, error_um: f64) -> bool {
        self.t_s += dt_s;
        if self.swings == 0 || !error_um.is_finite() {
            return false;
        }
        if !self.started {
            (self.started, self.start_um, self.ext_um) = (true, error_um, error_um);
            return false;
        }
        // Reversals past half a swing: a swing is measured from extreme to extreme.
        let eps = 0.5 * self.swing_um;
        if self.dir == 0.0 {
            if (error_um - self.start_um).abs() >= eps {
                self.dir = (error_um - self.start_um).signum();
                self.ext_um = error_um;
            }
            return false;
        }
        if (error_um - self.ext_um) * self.dir > 0.0 {
            self.ext_um = error_um;
            return false;
        }
        if (self.ext_um - error_um) * self.dir < eps {
            return false;
        }
        let size = (self.ext_um - self.start_um).abs();
        (self.start_um, self.ext_um, self.dir) = (self.ext_um, error_um, -self.dir);
        if size < self.swing_um {
            return false;
        }
        self.ends_s[self.n % MAX_OSCILLATION_SWINGS] = self.t_s;
        self.n += 1;
        // The oldest of the last `swings` swings still within the window.
        self.n >= self.swings
            && self.t_s - self.ends_s[(self.n - self.swings) % MAX_OSCILLATION_SWINGS]
                <= self.window_s
    }
}

/// Watches the master's stream for a backlog being drained: its messages' send times (the
/// master's clock) advancing faster than they arrive (the slave's). `arrival − sent` is the
/// one-way delay plus the clocks' offset; it drops by the backlog as the queue empties. The
/// guard keeps a baseline that follows the delay up at once and down at most at
/// [`BACKLOG_PLAYBACK_EXCESS`]; a delay more than `max_backlog_s` under it is a backlog (the
/// slave holds, and aligns again once the stream plays back in real time). Pure and
/// allocation-free: one call per accepted message.
#[derive(Debug, Clone)]
pub struct BacklogGuard {
    limit_ns: f64,
    /// Baseline of `arrival − sent` (ns), and the arrival it was last moved at.
    base: Option<(f64, u64)>,
    over: bool,
    episodes: u64,
}

impl BacklogGuard {
    pub fn new(max_backlog_s: f64) -> BacklogGuard {
        BacklogGuard {
            limit_ns: max_backlog_s * 1e9,
            base: None,
            over: false,
            episodes: 0,
        }
    }

    /// One accepted message: its arrival on this clock and its send time on the sender's
    /// (ns). Returns `Some(true)` when a backlog starts, `Some(false)` when it is over.
    #[inline]
    pub fn observe(&mut self, arrival_ns: u64, sent_ns: u64) -> Option<bool> {
        // The clocks' offset is arbitrary: the difference as a signed number.
        let delay = arrival_ns.wrapping_sub(sent_ns) as i64 as f64;
        let (base, excess) = match self.base {
            None => (delay, 0.0),
            Some((b, at)) => {
                let decay = BACKLOG_PLAYBACK_EXCESS * arrival_ns.saturating_sub(at) as f64;
                let raw = (b - decay).max(delay);
                // Pinned at most one limit above the delay: once a backlog is seen, the wait
                // for it to clear is bounded, however long the queue was. (The verdict takes
                // the excess before the pin: after it, rounding could leave it under the
                // limit at large clock offsets.)
                (raw.min(delay + self.limit_ns), raw - delay)
            }
        };
        self.base = Some((base, arrival_ns));
        if !self.over && excess >= self.limit_ns {
            self.over = true;
            self.episodes += 1;
            return Some(true);
        }
        if self.over && excess <= 0.5 * self.limit_ns {
            self.over = false;
            return Some(false);
        }
        None
    }

    /// Forgets the baseline (a new sender's clock), keeping the limit.
    pub fn reset(&mut self) {
        self.base = None;
        self.over = false;
    }

    /// The stream is draining a backlog now.
    pub fn draining(&self) -> bool {
        self.over
    }

    /// Backlogs seen.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }
}

/// What the slave's state machine decided for this step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveDecision {
    pub mode: SlaveMode,
    /// The position to follow when not engaged (µm); the master's when engaged.
    pub setpoint_um: f64,
    /// The mode changed on this step (the controller re-aligns its sliding surface).
    pub changed: bool,
}

#[derive(Debug, Clone)]
pub struct SlaveEngage {
    p: EngageParams,
    mode: SlaveMode,
    setpoint_um: f64,
    /// How long both streams have been live without a break (s).
    live_s: f64,
}

impl SlaveEngage {
    /// Starts waiting, holding the stage at `x_um`.
    pub fn new(p: EngageParams, x_um: f64) -> SlaveEngage {
        SlaveEngage {
            p,
            mode: SlaveMode::Waiting,
            setpoint_um: x_um,
            live_s: 0.0,
        }
    }

    pub fn mode(&self) -> SlaveMode {
        self.mode
    }

    /// The hardware stopped answering: safe state, holding `x_um`; leaving it goes through
    /// aligning as after a stale stream. An E-stop stays latched, a stop goes on.
    pub fn force_safe(&mut self, x_um: f64) {
        if !self.mode.ramps_down() {
            self.mode = SlaveMode::Safe;
        }
        self.setpoint_um = x_um;
    }

    /// Latches the emergency stop (from any mode but stopping, which ramps down the same way
    /// and never ends).
    pub fn latch_estop(&mut self) {
        if self.mode != SlaveMode::Stopping {
            self.mode = SlaveMode::EStop;
        }
    }

    /// The node is stopping: from any mode, for good.
    pub fn begin_stop(&mut self) {
        self.mode = SlaveMode::Stopping;
    }

    /// Releases a latched E-stop: safe, holding `x_um`, aligning again once the streams are
    /// live and settled.
    pub fn release_estop(&mut self, x_um: f64) {
        if self.mode == SlaveMode::EStop {
            self.mode = SlaveMode::Safe;
            self.setpoint_um = x_um;
            self.live_s = 0.0;
        }
    }

    /// One step. `streams_live`: both directions fresh; `target_um`: the master's position
    /// mapped into the slave (if a master message was ever received); `x_um`: the stage.
    pub fn step(
        &mut self,
        dt_s: f64,
        streams_live: bool,
        target_um: Option<f64>,
        x_um: f64,
    ) -> SlaveDecision {
        let before = self.mode;
        self.live_s = if streams_live {
            self.live_s + dt_s
        } else {
            0.0
        };
        let settled = self.live_s >= self.p.settle_s;
        let p = &self.p;
        match (self.mode, streams_live, target_um) {
            (SlaveMode::EStop | SlaveMode::Stopping, _, _) => self.setpoint_um = x_um,
            // Within the range it engaged in: followed. Outside it (the master past the
            // stage's travel, or one message with an absurd angle) the law would wind up on
            // an error it cannot close: safe, as for a lost stream; aligning again once the
            // master maps back into the range.
            (SlaveMode::Engaged, true, Some(t))
                if (p.range_min_um..=p.range_max_um).contains(&t) =>
            {
                self.setpoint_um = t
            }
            (SlaveMode::Engaged, _, _) => {
                // Stream lost (or the target out of range): freeze where the stage is.
                self.mode = SlaveMode::Safe;
                self.setpoint_um = x_um;
            }
            (SlaveMode::Waiting | SlaveMode::Safe, true, Some(_)) if !settled => {}
            (SlaveMode::Waiting | SlaveMode::Safe | SlaveMode::Aligning, true, Some(t)) => {
                self.mode = SlaveMode::Aligning;
                let goal = t.clamp(p.range_min_um, p.range_max_um);
                let step = p.align_speed_um_s * dt_s;
                self.setpoint_um += (goal - self.setpoint_um).clamp(-step, step);
                let in_range = (p.range_min_um..=p.range_max_um).contains(&t);
                if in_range
                    && (self.setpoint_um - t).abs() <= p.align_tolerance_um
                    && (x_um - t).abs() <= p.align_tolerance_um
                {
                    self.mode = SlaveMode::Engaged;
                    self.setpoint_um = t;
                }
            }
            (SlaveMode::Aligning, _, _) => {
                self.mode = SlaveMode::Safe;
                self.setpoint_um = x_um;
            }
            (SlaveMode::Waiting | SlaveMode::Safe, _, _) => {}
        }
        SlaveDecision {
            mode: self.mode,
            setpoint_um: self.setpoint_um,
            changed: self.mode != before,
        }
    }
}

/// Senders whose first command time is remembered (the newest ones).
const ESTOP_SENDERS: usize = 8;

/// Which emergency-stop commands act. Any sender may stop or release (`teleop estop`, each run
/// its own session), and a sender repeats its command until the slave confirms it. A stop always
/// latches. A release lifts the latch only if its sender was first heard after the newest stop
/// sender was (or after a stop the master's button asserted): so a release already under way
/// when someone else stops, or one the network delayed past a newer stop, cannot lift that
/// stop; releasing it takes a release started after it. The newest eight senders are
/// remembered: past that many at once, a forgotten one counts as new. Pure; no allocation.
#[derive(Debug, Clone, Default)]
pub struct EstopArbiter {
    /// `(session, first heard ns)` of the newest senders.
    first_heard: [(u64, u64); ESTOP_SENDERS],
    next: usize,
    /// When the newest stop's sender was first heard (or the button asserted a stop), ns.
    newest_stop_ns: Option<u64>,
}

/// What to do with one E-stop command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstopVerdict {
    Latch,
    Release,
    /// A release from a sender first heard before the newest stop: not acted on.
    StaleRelease,
}

impl EstopArbiter {
    /// `stop`: the command's action; `session` its sender; `rx_ns` when it arrived.
    pub fn decide(&mut self, stop: bool, session: u64, rx_ns: u64) -> EstopVerdict {
        let first = self.first_heard(session, rx_ns);
        if stop {
            self.newest_stop_ns = Some(self.newest_stop_ns.map_or(first, |t| t.max(first)));
            EstopVerdict::Latch
        } else if self.newest_stop_ns.is_some_and(|t| first <= t) {
            EstopVerdict::StaleRelease
        } else {
            EstopVerdict::Release
        }
    }

    /// A stop not from a command (the master's button) was asserted at `now_ns`.
    pub fn stop_asserted(&mut self, now_ns: u64) {
        self.newest_stop_ns = Some(self.newest_stop_ns.map_or(now_ns, |t| t.max(now_ns)));
    }

    fn first_heard(&mut self, session: u64, rx_ns: u64) -> u64 {
        // Empty slots read as session 0 heard at 0: a sender without a session (no honest one)
        // is as old as can be, so its releases never lift a stop.
        if let Some(&(_, t)) = self.first_heard.iter().find(|(s, _)| *s == session) {
            return t;
        }
        self.first_heard[self.next] = (session, rx_ns);
        self.next = (self.next + 1) % ESTOP_SENDERS;
        rx_ns
    }
}

/// The master's force-feedback gain: ramps to 1 while the slave stream is fresh and the slave
/// is engaged, back to 0 otherwise, over `fade_s` (no step in the reflected force).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForceFade {
    fade_s: f64,
    gain: f64,
}

impl ForceFade {
    pub fn new(fade_s: f64) -> ForceFade {
        ForceFade { fade_s, gain: 0.0 }
    }

    #[inline]
    pub fn step(&mut self, dt_s: f64, on: bool) -> f64 {
        let rate = if self.fade_s > 0.0 {
            dt_s / self.fade_s
        } else {
            1.0
        };
        let target = if on { 1.0 } else { 0.0 };
        self.gain += (target - self.gain).clamp(-rate, rate);
        self.gain
    }

    pub fn gain(&self) -> f64 {
        self.gain
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Messages every 1 ms from `from_ns` on the sender's clock, arriving `delay_ns` later
    /// (plus a clock offset), through `g`: the verdicts.
    fn feed(
        g: &mut BacklogGuard,
        sent: std::ops::Range<u64>,
        arrival: impl Fn(u64) -> u64,
    ) -> Vec<bool> {
        sent.step_by(1_000_000)
            .filter_map(|s| g.observe(arrival(s), s))
            .collect()
    }

    #[test]
    fn a_limit_cycle_trips_the_watch_a_step_and_noise_do_not() {
        let p = EngageParams::default();
        let dt = 1e-4;
        let run = |signal: &dyn Fn(f64) -> f64, seconds: f64| -> Option<f64> {
            let mut w = OscillationWatch::new(&p);
            (0..(seconds / dt) as usize).find_map(|k| {
                let t = k as f64 * dt;
                w.step(dt, signal(t)).then_some(t)
            })
        };
        // 2 nm of noise, a 10 um reference jump ringing at ζ 0.125, slow tracking error.
        let noise = |t: f64| 0.002 * (t * 7919.0).sin();
        assert_eq!(run(&noise, 2.0), None);
        let jump = |t: f64| {
            if t < 0.5 {
                0.0
            } else {
                10.0 * (-(t - 0.5) * 300.0).exp() * ((t - 0.5) * 2400.0).cos()
            }
        };
        assert_eq!(run(&jump, 2.0), None);
        let slow = |t: f64| 3.0 * (t * 6.0).sin();
        assert_eq!(run(&slow, 2.0), None);
        // A 380 Hz limit cycle of 1 um starting at 1 s: tripped within its first 30 ms.
        let cycle = |t: f64| {
            if t < 1.0 {
                0.0
            } else {
                (t * std::f64::consts::TAU * 380.0).sin()
            }
        };
        let at = run(&cycle, 2.0).expect("the limit cycle trips the watch");
        assert!(at > 1.0 && at < 1.03, "{at}");
        // Off: never.
        let off = EngageParams {
            oscillation_swings: 0,
            ..Default::default()
        };
        let mut w = OscillationWatch::new(&off);
        assert!((0..20_000).all(|k| !w.step(dt, cycle(k as f64 * dt))));
    }

    #[test]
    fn a_draining_queue_is_a_backlog_and_jitter_is_not() {
        const MS: u64 = 1_000_000;
        let offset = 5_000_000_000_000u64; // the clocks are unrelated
                                           // 1.4 s of delay, steady with ±40 ms of jitter: nothing.
        let mut g = BacklogGuard::new(0.6);
        let jitter = |s: u64| ((s / MS * 7919) % 81) * MS; // 0 … 80 ms
        assert!(feed(&mut g, 0..2000 * MS, |s| s + offset + 1400 * MS + jitter(s)).is_empty());
        // The delay falls to 10 ms at once: the queued 1.4 s arrive within 60 ms.
        let t_drop = 2000 * MS + 1400 * MS + offset; // when the step happens, receiver's clock
        let verdicts = feed(&mut g, 2000 * MS..3400 * MS, |s| {
            (s + offset + 10 * MS).max(t_drop + (s - 2000 * MS) / 23)
        });
        assert_eq!(verdicts.first(), Some(&true), "{verdicts:?}");
        assert!(g.draining());
        // Then real time again: over within half a second.
        let after = feed(&mut g, 3400 * MS..3900 * MS, |s| s + offset + 10 * MS);
        assert_eq!(after, vec![false]);
        assert_eq!(g.episodes(), 1);
        // A delay that grows (a queue filling) is no backlog; nor a playback at 1.9× speed.
        let mut g = BacklogGuard::new(0.6);
        assert!(feed(&mut g, 0..3000 * MS, |s| s + offset + s / 2).is_empty());
        let mut g = BacklogGuard::new(0.6);
        assert!(
            feed(&mut g, 0..3000 * MS, |s| offset + 3000 * MS + s * 10 / 14
                - s / 100)
            .is_empty()
        );
    }

    /// A stop then a release started after it: released. A release under way before a newer
    /// stop (or delayed past it) does not lift it; a release started afterwards does.
    #[test]
    fn a_release_lifts_only_stops_older_than_its_sender() {
        use EstopVerdict::*;
        let mut a = EstopArbiter::default();
        assert_eq!(a.decide(false, 5, 10), Release, "nothing latched yet");
        assert_eq!(a.decide(true, 1, 100), Latch);
        assert_eq!(a.decide(true, 1, 120), Latch, "the stop's repeats");
        assert_eq!(a.decide(false, 2, 200), Release);
        // Release 3 starts, then operator 4 stops: 3's repeats (and a late one) stay stale.
        assert_eq!(a.decide(false, 3, 300), Release);
        assert_eq!(a.decide(true, 4, 310), Latch);
        for t in [320, 340, 5_000] {
            assert_eq!(a.decide(false, 3, t), StaleRelease);
        }
        assert_eq!(
            a.decide(false, 6, 6_000),
            Release,
            "a release started after the stop"
        );
        // The stop's own late repeats latch again (stop wins); a new release lifts them.
        assert_eq!(a.decide(true, 4, 6_010), Latch);
        assert_eq!(
            a.decide(false, 6, 6_020),
            Release,
            "6 was first heard after 4"
        );
        // The master's button.
        a.stop_asserted(7_000);
        assert_eq!(a.decide(false, 6, 7_010), StaleRelease);
        assert_eq!(a.decide(false, 7, 7_020), Release);
    }

    /// Many senders: the table keeps the newest, and a forgotten one counts as new (its
    /// release acts), never a newer stop as old.
    #[test]
    fn the_arbiter_remembers_the_newest_senders() {
        let mut a = EstopArbiter::default();
        assert_eq!(a.decide(true, 100, 1), EstopVerdict::Latch);
        for s in 0..20u64 {
            assert_eq!(a.decide(false, 200 + s, 10 + s), EstopVerdict::Release);
        }
        assert_eq!(a.decide(true, 300, 50), EstopVerdict::Latch);
        assert_eq!(a.decide(false, 219, 60), EstopVerdict::StaleRelease);
    }

    /// Stopping is for good: no E-stop, release, lost rig or live stream leaves it, and the
    /// setpoint follows the stage (nothing to track while the voltage ramps down).
    #[test]
    fn stopping_is_never_left() {
        let mut e = SlaveEngage::new(EngageParams::default(), 10.0);
        let engaged =
            (0..40_000).any(|_| e.step(1e-4, true, Some(10.0), 10.0).mode == SlaveMode::Engaged);
        assert!(engaged);
        e.begin_stop();
        e.latch_estop();
        e.release_estop(12.0);
        e.force_safe(12.0);
        for _ in 0..20_000 {
            let d = e.step(1e-4, true, Some(10.0), 12.0);
            assert_eq!(d.mode, SlaveMode::Stopping);
            assert_eq!(d.setpoint_um, 12.0);
        }
        assert!(SlaveMode::Stopping.ramps_down() && SlaveMode::EStop.ramps_down());
        assert_eq!(
            SlaveMode::from_code(SlaveMode::Stopping.code()),
            Some(SlaveMode::Stopping)
        );
        assert_eq!(SlaveMode::Stopping.name(), "stopping");
    }

    #[test]
    fn aligns_without_a_jump_then_engages() {
        let mut e = SlaveEngage::new(EngageParams::default(), 0.0);
        assert_eq!(e.step(1e-4, false, None, 0.0).mode, SlaveMode::Waiting);
        let mut x = 0.0;
        let mut prev = 0.0;
        let mut engaged_at = None;
        for k in 0..40_000 {
            let d = e.step(1e-4, true, Some(20.0), x);
            // Moves at the align speed; the engaging step closes at most the tolerance.
            let limit = if d.mode == SlaveMode::Engaged {
                0.05
            } else {
                20.0 * 1e-4
            };
            assert!(
                (d.setpoint_um - prev).abs() <= limit + 1e-12,
                "setpoint jumped"
            );
            prev = d.setpoint_um;
            x = d.setpoint_um; // an ideal stage
            if d.mode == SlaveMode::Engaged {
                engaged_at = Some(k);
                break;
            }
            assert!(matches!(d.mode, SlaveMode::Aligning | SlaveMode::Waiting));
        }
        let k = engaged_at.expect("engages");
        // 0.5 s of settling, then 20 µm at 20 µm/s.
        assert!((14_700..=15_100).contains(&k), "engaged after {k} steps");
    }

    #[test]
    fn never_engages_on_a_target_outside_the_range() {
        let mut e = SlaveEngage::new(EngageParams::default(), 50.0);
        for _ in 0..100_000 {
            let d = e.step(1e-4, true, Some(150.0), 50.0);
            assert_ne!(d.mode, SlaveMode::Engaged);
            assert!(d.setpoint_um <= 98.0);
        }
    }

    /// Engaged at 20 µm, with no settling time.
    fn engaged_at_20_um() -> SlaveEngage {
        let mut e = SlaveEngage::new(
            EngageParams {
                settle_s: 0.0,
                ..EngageParams::default()
            },
            20.0,
        );
        e.step(1e-4, true, Some(20.0), 20.0);
        assert_eq!(e.mode(), SlaveMode::Engaged);
        e
    }

    /// One message with an absurd angle (a master far past the stage's travel) does not move
    /// the setpoint: the slave goes safe where the stage is, and comes back through aligning.
    #[test]
    fn an_engaged_target_out_of_range_goes_safe_where_the_stage_is() {
        let mut e = engaged_at_20_um();
        for t in [1e10, 98.5, 1.0, f64::INFINITY] {
            let d = e.step(1e-4, true, Some(t), 20.0);
            assert_eq!(
                (d.mode, d.setpoint_um),
                (SlaveMode::Safe, 20.0),
                "target {t}"
            );
            // Back in range where the stage is: aligned at once (nothing to travel).
            let d = e.step(1e-4, true, Some(20.0), 20.0);
            assert_eq!(
                (d.mode, d.setpoint_um),
                (SlaveMode::Engaged, 20.0),
                "target {t}"
            );
        }
    }

    #[test]
    fn stale_stream_goes_safe_and_comes_back_through_aligning() {
        let mut e = engaged_at_20_um();
        let d = e.step(1e-4, false, Some(30.0), 21.0);
        assert_eq!((d.mode, d.setpoint_um), (SlaveMode::Safe, 21.0));
        assert_eq!(e.step(1e-4, false, Some(30.0), 21.0).mode, SlaveMode::Safe);
        let d = e.step(1e-4, true, Some(30.0), 21.0);
        assert_eq!(d.mode, SlaveMode::Aligning);
        assert!(
            (d.setpoint_um - 21.0).abs() < 0.01,
            "no jump toward the new target"
        );
    }

    #[test]
    fn leaves_safe_only_after_the_streams_settle() {
        let mut e = SlaveEngage::new(EngageParams::default(), 20.0);
        e.force_safe(20.0);
        // A burst of live ticks shorter than settle_s, then a gap: still safe.
        for _ in 0..1000 {
            assert_eq!(e.step(1e-4, true, Some(20.0), 20.0).mode, SlaveMode::Safe);
        }
        e.step(1e-4, false, Some(20.0), 20.0);
        for _ in 0..4990 {
            assert_eq!(e.step(1e-4, true, Some(20.0), 20.0).mode, SlaveMode::Safe);
        }
        // 0.5 s after the gap (give or take the sum's rounding) it aligns.
        assert!((0..20).any(|_| e.step(1e-4, true, Some(20.0), 20.0).mode != SlaveMode::Safe));
    }

    #[test]
    fn force_fade_is_smooth() {
        let mut f = ForceFade::new(0.2);
        let mut prev = 0.0;
        for _ in 0..300 {
            let g = f.step(1e-3, true);
            assert!(g - prev <= 1e-3 / 0.2 + 1e-12);
            prev = g;
        }
        assert_eq!(prev, 1.0);
        for _ in 0..100 {
            f.step(1e-3, false);
        }
        assert!((f.gain() - 0.5).abs() < 1e-9);
    }
}
