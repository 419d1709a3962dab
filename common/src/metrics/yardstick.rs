//! The yardstick: a run judged from outside the controller, by the physical signals a script
//! that knows nothing of the control law could read off the recording: the stage's position
//! against the master's command as it arrived (`x_cmd_um`), the contact force, and the master's
//! encoder angle. The controller's own reference, sliding variable or estimates are not used
//! (the reference only for `drift_*`: how far a stabiliser moved it off the command).
//!
//! It is streaming, O(1) and allocation-free per row ([`SlaveMeter::push`], [`MasterMeter::push`]),
//! so the nodes run it over their own rows and the simulator, `teleop demo` and `teleop analyze`
//! over recordings, all with the same code. The thresholds and their reasons: docs/metrics.md,
//! "The yardstick".

use serde::Serialize;

pub use super::thresholds::YardstickLimits;
use super::{Acc, MasterSample, SlaveSample};

/// A bounce is a solid contact (force past `solid_n`) lost (below the break level) within this
/// many rows, then made again: faster than a hand lifts off, slower than noise can fake.
const FALL_ROWS: usize = 5;
/// Rows after a contact is made whose force differences are not counted (the impact).
const SETTLE_ROWS: usize = 20;
/// Rows below the break level that end a contact episode (debounce).
const BREAK_ROWS: usize = 20;
/// Differences held back in an episode, so that its last ones (the release) can be dropped.
const TAIL_ROWS: usize = SETTLE_ROWS + BREAK_ROWS;
/// After a contact ends, free space is judged again only after this long (s): the stage
/// leaving a wall it pressed on springs back by `F_e / k̄s` by design.
const FREE_AFTER_CONTACT_S: f64 = 0.3;
/// A disengagement is the run going on without the slave once the command moves this much
/// after it (µm).
const PENDING_COMMAND_UM: f64 = 1.0;
/// Blocks of the growth test (a fixed array: merged in pairs when full).
const BLOCKS: usize = 96;
/// The load cell's noise (N, standard deviation) assumed when the recording holds fewer than
/// [`MIN_NOISE_ROWS`] rows before the slave engaged.
const DEFAULT_FORCE_NOISE_N: f64 = 1e-4;
const MIN_NOISE_ROWS: usize = 100;
/// Cut-off of the two-pole high-pass that removes a hand's voluntary motion from the master's
/// angle when the recording does not hold the operator's intent (Hz): a 0.3 rad wave at 0.3 Hz
/// comes through as 3 mrad, a 10 Hz ring nearly whole.
const HIGH_PASS_HZ: f64 = 3.0;

/// The yardstick's figures of a run (the fields of the JSON; `None`: no such samples).
#[derive(Debug, Clone, PartialEq, Serialize, Default)]
pub struct Yardstick {
    /// Stage position against the master's command as it arrived (µm), in free space (engaged,
    /// no contact, not within 0.3 s of one) and in contact.
    pub command_error_rms_free_um: Option<f64>,
    pub command_error_max_free_um: Option<f64>,
    pub command_error_rms_contact_um: Option<f64>,
    pub command_error_max_contact_um: Option<f64>,
    /// The command minus the slave's own reference (µm): what a stabiliser moved it by.
    pub drift_rms_um: Option<f64>,
    pub drift_max_um: Option<f64>,
    /// The load cell's noise at rest before engagement (N, standard deviation; the default
    /// 0.1 mN when the recording holds too little of it).
    pub force_noise_n: f64,
    /// Time in contact (s) and contacts made.
    pub contact_s: f64,
    pub contacts: u64,
    /// Contact force's sample-to-sample RMS in contact (N), and its limit for this run.
    pub contact_chatter_n: Option<f64>,
    pub contact_chatter_limit_n: f64,
    /// The wall stiffness the limit used (N/m): given, or `None`.
    pub wall_stiffness_n_per_m: Option<f64>,
    /// A solid contact (past 10× the load cell's noise, at least 1 mN) lost within 5 ms and made
    /// again within the episode: make/break chatter.
    pub contact_bounces: u64,
    /// The master's oscillation (rad of handle), and what it was judged against: the operator's
    /// recorded intent (`intent`) or, without one, the angle's part above 3 Hz (`high-pass`).
    pub master_oscillation_rad: Option<f64>,
    pub master_oscillation_basis: Option<&'static str>,
    /// Last third over first third of the run: free-space command error and contact chatter.
    pub growth_command_error: Option<f64>,
    pub growth_chatter: Option<f64>,
    /// Times the slave left engagement before the run's end (a stop's ramp-down aside), and
    /// when it first did.
    pub disengagements: u64,
    pub disengaged_at_s: Option<f64>,
    pub stable: bool,
    pub unstable_reason: Option<String>,
}

/// Sum of squares and count: one growth block.
#[derive(Debug, Clone, Copy, Default)]
struct Block {
    err2: f64,
    err_n: u32,
    chat2: f64,
    chat_n: u32,
}

/// The slave's rows, one at a time.
#[derive(Debug, Clone)]
pub struct SlaveMeter {
    limits: YardstickLimits,
    wall_n_per_m: Option<f64>,
    prev: Option<SlaveSample>,
    ever_engaged: bool,
    was_engaged: bool,
    // Load-cell noise from the rows before engagement.
    rest2: f64,
    rest_n: usize,
    /// The load cell's mean at rest (its offset), taken off every reading.
    rest_sum_n: f64,
    rest_rows: usize,
    tare_n: f64,
    make_n: f64,
    break_n: f64,
    // Contact episode.
    in_contact: bool,
    contact_rows: usize,
    below_rows: usize,
    was_below: bool,
    /// A solid contact was lost within [`FALL_ROWS`] rows; a bounce once it is made again.
    fell: bool,
    /// The force of the last [`FALL_ROWS`] rows.
    recent_n: [f64; FALL_ROWS],
    recent_at: usize,
    solid_n: f64,
    tail: [f64; TAIL_ROWS],
    tail_len: usize,
    tail_at: usize,
    free_after_s: f64,
    contacts: u64,
    contact_s: f64,
    bounces: u64,
    chatter: Acc,
    err_free: Acc,
    err_contact: Acc,
    drift: Acc,
    disengagements: u64,
    disengaged_at_s: Option<f64>,
    disengaged_mode: &'static str,
    /// A disengagement not yet confirmed: when, into which mode, the command then.
    pending: Option<(f64, &'static str, f64)>,
    finite: bool,
    // Growth blocks: `block_s` long from the first engaged row.
    blocks: [Block; BLOCKS],
    block_s: f64,
    t0_s: Option<f64>,
}

impl SlaveMeter {
    /// `wall_n_per_m`: the environment's stiffness when known (the simulator's configuration,
    /// or `teleop analyze --wall-stiffness`); without it the chatter limit has no wall term.
    pub fn new(limits: YardstickLimits, wall_n_per_m: Option<f64>) -> SlaveMeter {
        SlaveMeter {
            limits,
            wall_n_per_m,
            prev: None,
            ever_engaged: false,
            was_engaged: false,
            rest2: 0.0,
            rest_n: 0,
            rest_sum_n: 0.0,
            rest_rows: 0,
            tare_n: 0.0,
            make_n: 5.0 * DEFAULT_FORCE_NOISE_N,
            break_n: 2.0 * DEFAULT_FORCE_NOISE_N,
            in_contact: false,
            contact_rows: 0,
            below_rows: 0,
            was_below: false,
            fell: false,
            recent_n: [0.0; FALL_ROWS],
            recent_at: 0,
            solid_n: 10.0 * DEFAULT_FORCE_NOISE_N,
            tail: [0.0; TAIL_ROWS],
            tail_len: 0,
            tail_at: 0,
            free_after_s: f64::NEG_INFINITY,
            contacts: 0,
            contact_s: 0.0,
            bounces: 0,
            chatter: Acc::default(),
            err_free: Acc::default(),
            err_contact: Acc::default(),
            drift: Acc::default(),
            disengagements: 0,
            disengaged_at_s: None,
            disengaged_mode: "",
            pending: None,
            finite: true,
            blocks: [Block::default(); BLOCKS],
            block_s: 1.0,
            t0_s: None,
        }
    }

    fn force_noise_n(&self) -> f64 {
        if self.rest_n >= MIN_NOISE_ROWS {
            // Sample-to-sample differences of white noise have √2 its deviation.
            (self.rest2 / self.rest_n as f64 / 2.0).sqrt()
        } else {
            DEFAULT_FORCE_NOISE_N
        }
    }

    fn block(&mut self, t_s: f64) -> &mut Block {
        let t0 = *self.t0_s.get_or_insert(t_s);
        let mut k = ((t_s - t0) / self.block_s).max(0.0) as usize;
        while k >= BLOCKS {
            // Full: merge pairs, each block twice as long.
            for i in 0..BLOCKS / 2 {
                let (a, b) = (self.blocks[2 * i], self.blocks[2 * i + 1]);
                self.blocks[i] = Block {
                    err2: a.err2 + b.err2,
                    err_n: a.err_n + b.err_n,
                    chat2: a.chat2 + b.chat2,
                    chat_n: a.chat_n + b.chat_n,
                };
            }
            for b in &mut self.blocks[BLOCKS / 2..] {
                *b = Block::default();
            }
            self.block_s *= 2.0;
            k = ((t_s - t0) / self.block_s).max(0.0) as usize;
        }
        &mut self.blocks[k]
    }

    fn end_episode(&mut self) {
        // The held-back differences are the release and the debounce: dropped, as is the last
        // break, which ended the episode and is no bounce.
        self.in_contact = false;
        self.tail_len = 0;
        self.fell = false;
    }

    /// One row (the rows' period is the exchange period: 1 ms in the nodes and the simulator).
    pub fn push(&mut self, s: &SlaveSample) {
        self.finite &= [s.x_s_um, s.f_e_n].iter().all(|v| v.is_finite());
        let prev = self.prev.replace(*s);
        let dt = prev.map_or(0.0, |p| s.t_s - p.t_s);
        let df = prev.map(|p| s.f_e_n - p.f_e_n).filter(|d| d.is_finite());
        if !self.ever_engaged && !s.engaged {
            if let Some(d) = df {
                self.rest2 += d * d;
                self.rest_n += 1;
            }
            if s.f_e_n.is_finite() {
                self.rest_sum_n += s.f_e_n;
                self.rest_rows += 1;
            }
        }
        if s.engaged && !self.ever_engaged {
            self.ever_engaged = true;
            let sigma = self.force_noise_n();
            if self.rest_rows >= MIN_NOISE_ROWS {
                self.tare_n = self.rest_sum_n / self.rest_rows as f64;
            }
            self.make_n = (5.0 * sigma).max(2e-4);
            self.break_n = (2.0 * sigma).max(0.4 * self.make_n);
            self.solid_n = (10.0 * sigma).max(1e-3);
        }
        if self.was_engaged && !s.engaged && !s.stopping {
            // Pending: a run's end (the master done, its stream going stale before the slave
            // is stopped) is no disengagement; confirmed by an E-stop, by engaging again, or by
            // the command moving on without the slave.
            self.pending = Some((s.t_s, s.mode_name, s.x_cmd_um));
        }
        if let Some((t, mode, cmd)) = self.pending {
            let moved = (s.x_cmd_um - cmd).abs() > PENDING_COMMAND_UM;
            if mode == "e-stop" || s.engaged || moved {
                self.pending = None;
                self.disengagements += 1;
                if self.disengaged_at_s.is_none() {
                    self.disengaged_at_s = Some(t);
                    self.disengaged_mode = mode;
                }
            } else if s.stopping {
                self.pending = None;
            }
        }
        self.was_engaged = s.engaged;
        if !s.engaged {
            if self.in_contact {
                self.end_episode();
            }
            return;
        }
        // Contact: made above `make_n`, ended after BREAK_ROWS rows below `break_n`.
        let f_n = s.f_e_n - self.tare_n;
        let below = f_n < self.break_n;
        let recent_peak_n = self
            .recent_n
            .iter()
            .fold(f64::NEG_INFINITY, |a, &f| a.max(f));
        self.recent_n[self.recent_at] = f_n;
        self.recent_at = (self.recent_at + 1) % FALL_ROWS;
        if !self.in_contact {
            if f_n > self.make_n {
                self.in_contact = true;
                self.contacts += 1;
                self.contact_rows = 0;
                self.below_rows = 0;
                self.was_below = false;
                self.fell = false;
            }
        } else {
            self.contact_rows += 1;
            self.contact_s += dt.max(0.0);
            if below && !self.was_below && recent_peak_n >= self.solid_n {
                self.fell = true;
            }
            if self.fell && f_n > self.make_n {
                self.bounces += 1;
                self.fell = false;
            }
            self.below_rows = if below { self.below_rows + 1 } else { 0 };
            if let Some(d) = df.filter(|_| self.contact_rows > SETTLE_ROWS) {
                if self.tail_len == TAIL_ROWS {
                    let old = self.tail[self.tail_at];
                    self.chatter.add(old);
                    let b = self.block(s.t_s);
                    b.chat2 += old * old;
                    b.chat_n += 1;
                } else {
                    self.tail_len += 1;
                }
                self.tail[self.tail_at] = d;
                self.tail_at = (self.tail_at + 1) % TAIL_ROWS;
            }
            self.was_below = below;
            if self.below_rows >= BREAK_ROWS {
                self.end_episode();
                self.free_after_s = s.t_s + FREE_AFTER_CONTACT_S;
            }
        }
        if s.x_cmd_um.is_finite() {
            let e = s.x_s_um - s.x_cmd_um;
            if self.in_contact {
                self.err_contact.add(e);
            } else if s.t_s >= self.free_after_s {
                self.err_free.add(e);
                let b = self.block(s.t_s);
                b.err2 += e * e;
                b.err_n += 1;
            }
            let d = s.x_cmd_um - s.x_ref_um;
            if d.is_finite() {
                self.drift.add(d);
            }
        }
    }

    /// The figures so far, judged against the limits (the master's part from `master`, when
    /// this run has one).
    pub fn finish(&self, master: Option<&MasterMeter>) -> Yardstick {
        let lim = &self.limits;
        let noise = self.force_noise_n();
        let chatter_limit = lim
            .chatter_floor_n
            .max(lim.chatter_noise_factor * noise * std::f64::consts::SQRT_2)
            .max(self.wall_n_per_m.unwrap_or(0.0) * lim.position_noise_m);
        // Growth: the RMS over the first third of the blocks holding data, and over the last.
        let thirds = |sum: fn(&Block) -> (f64, u32)| -> Option<(f64, f64)> {
            let used: Vec<(f64, u32)> = self
                .blocks
                .iter()
                .map(sum)
                .filter(|&(_, n)| n > 0)
                .collect();
            if used.len() < 3 {
                return None;
            }
            let third = used.len() / 3;
            let rms = |p: &[(f64, u32)]| {
                let (s, n) = p.iter().fold((0.0, 0u32), |(s, n), b| (s + b.0, n + b.1));
                (s / n as f64).sqrt()
            };
            Some((rms(&used[..third]), rms(&used[used.len() - third..])))
        };
        let ratio = |(first, last): (f64, f64)| {
            if first > 0.0 {
                last / first
            } else if last > 0.0 {
                f64::INFINITY
            } else {
                1.0
            }
        };
        let err_thirds = thirds(|b| (b.err2, b.err_n));
        let chat_thirds = thirds(|b| (b.chat2, b.chat_n));
        let (growth_err, growth_chat) = (err_thirds.map(ratio), chat_thirds.map(ratio));
        let mut y = Yardstick {
            command_error_rms_free_um: self.err_free.rms(),
            command_error_max_free_um: self.err_free.max(),
            command_error_rms_contact_um: self.err_contact.rms(),
            command_error_max_contact_um: self.err_contact.max(),
            drift_rms_um: self.drift.rms(),
            drift_max_um: self.drift.max(),
            force_noise_n: noise,
            contact_s: self.contact_s,
            contacts: self.contacts,
            contact_chatter_n: self.chatter.rms(),
            contact_chatter_limit_n: chatter_limit,
            wall_stiffness_n_per_m: self.wall_n_per_m,
            contact_bounces: self.bounces,
            master_oscillation_rad: master.map(MasterMeter::oscillation_rad),
            master_oscillation_basis: master.map(MasterMeter::basis),
            growth_command_error: growth_err,
            growth_chatter: growth_chat,
            disengagements: self.disengagements,
            disengaged_at_s: self.disengaged_at_s,
            stable: false,
            unstable_reason: None,
        };
        let reason = if !self.finite || master.is_some_and(|m| !m.finite) {
            Some("a physical signal became NaN or infinite".to_string())
        } else if !self.ever_engaged {
            Some("the slave never engaged".to_string())
        } else if let Some(e) = y
            .command_error_max_free_um
            .filter(|&e| e > lim.command_error_free_um)
        {
            Some(format!(
                "the stage was {e:.2} um off the master's command in free space (limit {} um)",
                lim.command_error_free_um
            ))
        } else if let Some(c) = y.contact_chatter_n.filter(|&c| c > chatter_limit) {
            Some(format!(
                "the contact force chattered: {:.3} mN sample-to-sample RMS in contact (limit {:.3} mN)",
                c * 1e3,
                chatter_limit * 1e3
            ))
        } else if y.contact_s > 0.0
            && y.contact_bounces as f64 > lim.bounces_per_contact_s * y.contact_s.max(1.0)
        {
            Some(format!(
                "the contact was broken and re-made {} times in {:.1} s of contact (limit {} per s)",
                y.contact_bounces, y.contact_s, lim.bounces_per_contact_s
            ))
        } else if let Some(o) = y
            .master_oscillation_rad
            .filter(|&o| o > lim.master_oscillation_rad)
        {
            Some(format!(
                "the master oscillated by {:.1} mrad of handle against the operator's intent \
                 (limit {} mrad, {})",
                o * 1e3,
                lim.master_oscillation_rad * 1e3,
                y.master_oscillation_basis.unwrap_or("intent")
            ))
        } else if let Some(d) = y.drift_max_um.filter(|&d| d > lim.drift_um) {
            Some(format!(
                "the slave's reference drifted {d:.2} um off the master's command (limit {} um)",
                lim.drift_um
            ))
        } else if let (Some(g), Some((_, last))) = (growth_err, err_thirds) {
            (g > lim.growth_ratio && last > lim.growth_floor * lim.command_error_free_um).then(
                || {
                    format!(
                    "the free-space command error grew {g:.1}x from the first third of the run \
                     to the last (limit {}x)",
                    lim.growth_ratio
                )
                },
            )
        } else {
            None
        };
        let reason = reason.or_else(|| {
            let g = growth_chat?;
            let (_, last) = chat_thirds?;
            (g > lim.growth_ratio && last > lim.growth_floor.max(0.5) * chatter_limit).then(|| {
                format!(
                    "the contact chatter grew {g:.1}x from the first third of the run to the \
                     last (limit {}x)",
                    lim.growth_ratio
                )
            })
        });
        // Last, so that a run refused for it passed every other check.
        let reason = reason.or_else(|| {
            let t = self.disengaged_at_s.filter(|_| !lim.allow_disengagement)?;
            Some(format!(
                "the slave left engagement at {t:.3} s ({}) and the run went on: a run that \
                 disengages partway is not judged stable",
                self.disengaged_mode
            ))
        });
        y.stable = reason.is_none();
        y.unstable_reason = reason;
        y
    }
}

/// The master's rows, one at a time: its oscillation from the encoder angle.
#[derive(Debug, Clone)]
pub struct MasterMeter {
    eps_rad: f64,
    has_intent: Option<bool>,
    // Stroke (from the operator's intent).
    prev_intent: f64,
    dir: f64,
    // High-pass state, when there is no intent.
    hp_prev_in: [f64; 2],
    hp_out: [f64; 2],
    prev_t_s: Option<f64>,
    // Swings of the angle (signal `x`): start, extreme, direction.
    sw_start: f64,
    sw_ext: f64,
    sw_dir: f64,
    started: bool,
    // Swings of the stroke so far (the last three) and whether the first is the lag.
    /// The stroke's last swings: size and the time of its extreme, newest at `count - 1`.
    ring: [(f64, f64); SWING_RING],
    count: usize,
    skip_first: bool,
    sw_ext_t_s: f64,
    score: f64,
    finite: bool,
}

impl MasterMeter {
    /// `eps_rad`: the reversal hysteresis of the swing detector (the encoder's noise and
    /// resolution are far below it).
    pub fn new(eps_rad: f64) -> MasterMeter {
        MasterMeter {
            eps_rad,
            has_intent: None,
            prev_intent: f64::NAN,
            dir: 0.0,
            hp_prev_in: [0.0; 2],
            hp_out: [0.0; 2],
            prev_t_s: None,
            sw_start: 0.0,
            sw_ext: 0.0,
            sw_dir: 0.0,
            started: false,
            ring: [(0.0, 0.0); SWING_RING],
            count: 0,
            skip_first: false,
            sw_ext_t_s: 0.0,
            score: 0.0,
            finite: true,
        }
    }

    fn basis(&self) -> &'static str {
        if self.has_intent == Some(false) {
            "high-pass"
        } else {
            "intent"
        }
    }

    /// The largest motion undone against the operator's intent and redone (rad).
    pub fn oscillation_rad(&self) -> f64 {
        let mut m = self.clone();
        m.close_swing();
        m.score
    }

    fn record_swing(&mut self, s: f64, t_s: f64) {
        if self.count == 0 && self.skip_first && s * self.dir < 0.0 {
            // The stroke's first swing against its direction: the previous stroke's lag.
            self.skip_first = false;
            return;
        }
        self.skip_first = false;
        self.ring[self.count % SWING_RING] = (s.abs(), t_s);
        self.count += 1;
        // Sustained: the smallest of the newest swings back to at least three of them spanning
        // at least SUSTAINED_S (a ring that dies out within it scores what outlasted it).
        let mut m = f64::INFINITY;
        let kept = self.count.min(SWING_RING);
        for back in 0..kept {
            let (size, t) = self.ring[(self.count - 1 - back) % SWING_RING];
            m = m.min(size);
            // A full ring of swings is sustained too, however fast (128 swings).
            if back >= 2 && (t_s - t >= SUSTAINED_S || back + 1 == SWING_RING) {
                self.score = self.score.max(m);
                break;
            }
        }
    }

    fn close_swing(&mut self) {
        if self.sw_dir != 0.0 {
            self.record_swing(self.sw_ext - self.sw_start, self.sw_ext_t_s);
        }
    }

    fn new_stroke(&mut self, x: f64, dir: f64) {
        self.close_swing();
        self.sw_start = x;
        self.sw_ext = x;
        self.sw_dir = 0.0;
        self.count = 0;
        self.dir = dir;
        self.skip_first = true;
    }

    pub fn push(&mut self, m: &MasterSample) {
        self.finite &= m.theta_rad.is_finite();
        if !m.theta_rad.is_finite() {
            return;
        }
        let intent = *self.has_intent.get_or_insert(m.x_intended_um.is_finite());
        let x = if intent {
            let d = m.x_intended_um - self.prev_intent;
            if self.prev_intent.is_finite() && d != 0.0 && d.is_finite() {
                if self.dir != 0.0 && d.signum() != self.dir {
                    self.new_stroke(m.theta_rad, d.signum());
                } else {
                    self.dir = d.signum();
                }
            }
            self.prev_intent = m.x_intended_um;
            m.theta_rad
        } else {
            let dt = self.prev_t_s.map_or(0.0, |p| (m.t_s - p).max(0.0));
            let a = 1.0 / (1.0 + std::f64::consts::TAU * HIGH_PASS_HZ * dt);
            let mut input = m.theta_rad;
            for k in 0..2 {
                self.hp_out[k] = if self.prev_t_s.is_some() {
                    a * (self.hp_out[k] + input - self.hp_prev_in[k])
                } else {
                    0.0
                };
                self.hp_prev_in[k] = input;
                input = self.hp_out[k];
            }
            input
        };
        self.prev_t_s = Some(m.t_s);
        if !self.started {
            self.started = true;
            self.sw_start = x;
            self.sw_ext = x;
            self.sw_ext_t_s = m.t_s;
            return;
        }
        if self.sw_dir == 0.0 {
            if (x - self.sw_start).abs() >= self.eps_rad {
                self.sw_dir = (x - self.sw_start).signum();
                self.sw_ext = x;
                self.sw_ext_t_s = m.t_s;
            }
        } else if (x - self.sw_ext) * self.sw_dir > 0.0 {
            self.sw_ext = x;
            self.sw_ext_t_s = m.t_s;
        } else if (self.sw_ext - x) * self.sw_dir >= self.eps_rad {
            let s = self.sw_ext - self.sw_start;
            self.record_swing(s, self.sw_ext_t_s);
            self.sw_start = self.sw_ext;
            self.sw_ext = x;
            self.sw_ext_t_s = m.t_s;
            self.sw_dir = -self.sw_dir;
        }
    }
}

/// The yardstick over recorded samples: `wall_n_per_m` as for [`SlaveMeter::new`].
pub fn measure(
    slave: &[SlaveSample],
    master: &[MasterSample],
    wall_n_per_m: Option<f64>,
    limits: YardstickLimits,
) -> Yardstick {
    let mut s = SlaveMeter::new(limits, wall_n_per_m);
    slave.iter().for_each(|r| s.push(r));
    let m = (!master.is_empty()).then(|| {
        let mut m = MasterMeter::new(MASTER_REVERSAL_RAD);
        master.iter().for_each(|r| m.push(r));
        m
    });
    s.finish(m.as_ref())
}

/// Swings the master's oscillation looks back over, and how long an oscillation must last to
/// count (s): a lightly damped ring after an impact dies out within it, a limit cycle does not.
const SWING_RING: usize = 128;
const SUSTAINED_S: f64 = 1.0;

/// Reversal hysteresis of the master's swing detector (rad): 0.1 mm at a 0.1 m handle.
pub const MASTER_REVERSAL_RAD: f64 = 1e-3;

#[cfg(test)]
mod tests {
    use super::*;

    fn row(t_s: f64, x_s_um: f64, x_cmd_um: f64, f_e_n: f64) -> SlaveSample {
        SlaveSample {
            t_s,
            mode_name: "engaged",
            engaged: true,
            x_ref_um: x_cmd_um,
            x_cmd_um,
            x_s_um,
            f_e_n,
            ..Default::default()
        }
    }

    fn noise(k: usize) -> f64 {
        // A deterministic ±1 pattern with no period shorter than 7.
        [1.0, -1.0, -1.0, 1.0, -1.0, 1.0, 1.0][k % 7]
    }

    /// Rest, then a contact held at 2 mN: quiet (load-cell noise) or alternating 0 / 2.5 mN.
    fn contact_run(chatter: bool) -> Vec<SlaveSample> {
        let mut v = Vec::new();
        for k in 0..500 {
            let mut r = row(k as f64 * 1e-3, 0.0, f64::NAN, 1e-4 * noise(k));
            r.engaged = false;
            r.mode_name = "waiting";
            v.push(r);
        }
        for k in 500..5000 {
            let t = k as f64 * 1e-3;
            let f = if !(1000..4000).contains(&k) {
                1e-4 * noise(k)
            } else if chatter {
                if k % 2 == 0 {
                    2.5e-3
                } else {
                    0.0
                }
            } else {
                2e-3 + 1e-4 * noise(k)
            };
            v.push(row(t, 50.0, 50.0, f));
        }
        v
    }

    #[test]
    fn a_quiet_contact_passes_a_chattering_one_fails_by_name() {
        let lim = YardstickLimits::default();
        let quiet = measure(&contact_run(false), &[], Some(1e5), lim);
        assert!(quiet.stable, "{:?}", quiet.unstable_reason);
        assert_eq!(quiet.contacts, 1);
        assert!((quiet.contact_s - 3.0).abs() < 0.05, "{}", quiet.contact_s);
        let c = quiet.contact_chatter_n.unwrap();
        assert!(c < 2e-4, "noise only: {c}");
        assert!(
            (quiet.force_noise_n - 1e-4).abs() < 2e-5,
            "{}",
            quiet.force_noise_n
        );
        let bad = measure(&contact_run(true), &[], Some(1e5), lim);
        assert!(!bad.stable);
        assert!(bad.contact_chatter_n.unwrap() > 2e-3);
        assert!(
            bad.unstable_reason
                .as_deref()
                .unwrap()
                .contains("chattered"),
            "{:?}",
            bad.unstable_reason
        );
        // One episode (the debounce holds it), many bounces in it.
        assert_eq!(bad.contacts, 1);
        assert!(bad.contact_bounces > 1000, "{}", bad.contact_bounces);
    }

    #[test]
    fn the_wall_term_scales_the_chatter_limit() {
        let lim = YardstickLimits::default();
        let y = measure(&contact_run(false), &[], Some(1e6), lim);
        assert!((y.contact_chatter_limit_n - 2e-3).abs() < 1e-12);
        let y = measure(&contact_run(false), &[], None, lim);
        let floor = (3e-4_f64).max(2.0 * std::f64::consts::SQRT_2 * y.force_noise_n);
        assert!((y.contact_chatter_limit_n - floor).abs() < 1e-12);
    }

    #[test]
    fn the_command_not_the_reference_is_what_the_stage_is_held_against() {
        let lim = YardstickLimits::default();
        // The reference drifted 25 um off the command and the stage followed the reference.
        let rows: Vec<SlaveSample> = (0..3000)
            .map(|k| {
                let t = k as f64 * 1e-3;
                let mut r = row(t, 30.0 + 25.0 * t / 3.0, 30.0, 0.0);
                r.x_ref_um = r.x_s_um;
                r
            })
            .collect();
        let y = measure(&rows, &[], None, lim);
        assert!((y.command_error_max_free_um.unwrap() - 25.0).abs() < 0.1);
        assert!((y.drift_max_um.unwrap() - 25.0).abs() < 0.1);
        assert!(y
            .unstable_reason
            .unwrap()
            .contains("off the master's command"));
    }

    #[test]
    fn a_run_that_disengages_partway_is_not_judged_stable_a_stop_is_fine() {
        let lim = YardstickLimits::default();
        let mut rows: Vec<SlaveSample> = (0..2000)
            .map(|k| row(k as f64 * 1e-3, 10.0, 10.0, 0.0))
            .collect();
        for (k, r) in rows.iter_mut().enumerate().skip(1500) {
            r.engaged = k >= 1800;
            r.mode_name = if r.engaged { "engaged" } else { "safe" };
        }
        let y = measure(&rows, &[], None, lim);
        assert_eq!((y.disengagements, y.disengaged_at_s), (1, Some(1.5)));
        assert!(y
            .unstable_reason
            .unwrap()
            .contains("left engagement at 1.500 s (safe)"));
        for r in rows.iter_mut().skip(1500) {
            (r.engaged, r.stopping, r.mode_name) = (false, true, "stopping");
        }
        let y = measure(&rows, &[], None, lim);
        assert!(y.stable, "{:?}", y.unstable_reason);
    }

    #[test]
    fn growth_is_caught_before_the_bound_is() {
        let lim = YardstickLimits::default();
        // An error growing from 1 to 15 um: never past the 20 um bound.
        let rows: Vec<SlaveSample> = (0..30_000)
            .map(|k| {
                let t = k as f64 * 1e-3;
                let a = 1.0 + 14.0 * t / 30.0;
                row(t, 40.0 + a * (t * 40.0).sin(), 40.0, 0.0)
            })
            .collect();
        let y = measure(&rows, &[], None, lim);
        assert!(y.command_error_max_free_um.unwrap() < 20.0);
        assert!(y.growth_command_error.unwrap() > 2.0);
        assert!(y.unstable_reason.unwrap().contains("grew"));
        // The same error at a constant 1 um: no growth.
        let flat: Vec<SlaveSample> = (0..30_000)
            .map(|k| {
                let t = k as f64 * 1e-3;
                row(t, 40.0 + (t * 40.0).sin(), 40.0, 0.0)
            })
            .collect();
        let y = measure(&flat, &[], None, lim);
        assert!(y.stable && (y.growth_command_error.unwrap() - 1.0).abs() < 0.1);
    }

    fn master(intent: impl Fn(f64) -> f64, theta: impl Fn(f64) -> f64) -> Vec<MasterSample> {
        (0..20_000)
            .map(|k| {
                let t = k as f64 * 1e-3;
                MasterSample {
                    t_s: t,
                    theta_rad: theta(t),
                    x_intended_um: intent(t),
                    ..Default::default()
                }
            })
            .collect()
    }

    #[test]
    fn the_master_oscillation_is_read_off_the_encoder_angle() {
        let lim = YardstickLimits::default();
        let slave: Vec<SlaveSample> = (0..20_000)
            .map(|k| row(k as f64 * 1e-3, 10.0, 10.0, 0.0))
            .collect();
        // The operator moves to 1 rad and holds; the handle rings around the hold by 20 mrad.
        let intent = |t: f64| 31.8 * t.min(2.0) / 2.0;
        let ring = master(intent, |t| {
            t.min(2.0) / 2.0 + if t > 2.0 { 0.02 * (t * 3.0).sin() } else { 0.0 }
        });
        let y = measure(&slave, &ring, None, lim);
        let o = y.master_oscillation_rad.unwrap();
        assert!((o - 0.04).abs() < 0.005, "peak to peak of 20 mrad: {o}");
        assert_eq!(y.master_oscillation_basis, Some("intent"));
        assert!(y.unstable_reason.unwrap().contains("mrad"));
        // Settling into the hold without ringing.
        let calm = master(intent, |t| t.min(2.0) / 2.0);
        assert_eq!(
            measure(&slave, &calm, None, lim).master_oscillation_rad,
            Some(0.0)
        );
        // Without the intent (a real hand): a slow voluntary wave passes, a 10 Hz ring fails.
        let wave = master(|_| f64::NAN, |t| 0.3 * (t * 2.0).sin());
        let y = measure(&slave, &wave, None, lim);
        assert_eq!(y.master_oscillation_basis, Some("high-pass"));
        assert!(
            y.stable,
            "{:?} {:?}",
            y.unstable_reason, y.master_oscillation_rad
        );
        let fast = master(
            |_| f64::NAN,
            |t| 0.3 * (t * 2.0).sin() + 0.02 * (t * 63.0).sin(),
        );
        assert!(!measure(&slave, &fast, None, lim).stable);
    }
}
