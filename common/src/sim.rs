//! The deterministic teleoperation simulator: operator, master device and controller at the
//! master rate, piezo stage, environment and slave controller at the slave rate, and the
//! delays of eq (22) between them. One process, seeded, faster than real time.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub mod sweep;

pub use sweep::{sweep, ModelSource, SweepResult, SweepRun};

use crate::config::Config;
use crate::controller::{Compensator, FeedforwardModel};
use crate::delay::{DelayLine, Jitter};
use crate::driver::{Hardware, MasterDriver, SimMaster, SimSlave, SlaveDriver, SlaveSensors};
use crate::metrics::{self, Metrics, StabilityLimits};
use crate::plant::Scenario;
use crate::protocol::{MasterToSlave, SlaveToMaster, Stamp};
use crate::recording::{self, MasterRecord, RowTiming, SlaveRecord};
use crate::side::{MasterSide, MasterSideParams, SlaveSide};

/// What to simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct SimOptions {
    pub scenario: Scenario,
    pub duration_s: f64,
    pub seed: u64,
    /// When the run counts as unstable.
    pub limits: StabilityLimits,
    /// Periods by which the slave controller's sensor reading lags the stage: 0 for the `sim`
    /// driver, 1 for what the `udp` driver adds (the rig's answer to period k is used in k + 1).
    pub sensor_age_periods: usize,
    /// A step of the delays mid-run: `(at_s, T1, T2)`, at simulated time `at_s`.
    pub delay_step: Option<(f64, f64, f64)>,
    /// Fraction of the state messages lost, each direction, independently (0: none).
    pub loss: f64,
    /// Correlated jitter of each direction's delay: `(std_s, correlation)` of an AR(1) normal
    /// sequence, one sample per message, in order (netem's `jitter_dist=normal` through its
    /// stream relay). `(0, 0)`: none.
    pub jitter: (f64, f64),
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            scenario: Scenario::Contact,
            duration_s: 60.0,
            seed: 1,
            limits: StabilityLimits::default(),
            sensor_age_periods: 0,
            delay_step: None,
            loss: 0.0,
            jitter: (0.0, 0.0),
        }
    }
}

/// The recording, the metrics computed from it, and the speed of the run.
#[derive(Debug, Clone)]
pub struct SimOutput {
    pub slave: Vec<SlaveRecord>,
    pub master: Vec<MasterRecord>,
    pub metrics: Metrics,
    pub wall_s: f64,
    /// Simulated time over wall time.
    pub realtime_factor: f64,
    /// Simulated time in all (alignment + task), s.
    pub simulated_s: f64,
    /// The delay guard's limit (s; `None`: none) and the time force feedback was held off
    /// past it (s), as the master node reports them.
    pub delay_limit_s: Option<f64>,
    pub over_delay_s: f64,
    /// Master periods whose torque command `[master.device] torque_limit_n_m` cut.
    pub torque_limited_periods: u64,
    /// Time the `tdpa` passivity controllers let energy leave unpaid (s): the master port's
    /// and the slave port's (`side::MasterSide::passivity_unenforced_s`).
    pub passivity_unenforced_s: (f64, f64),
    /// The energy that left each port unpaid (J): the master's, the slave's.
    pub passivity_unpaid_j: (f64, f64),
    /// Times the slave's own loop oscillated and it latched down (`engage.oscillation_*`).
    pub oscillation_trips: u64,
}

/// Checks what the simulator needs beyond `Config::validate`.
pub fn check(cfg: &Config, opts: &SimOptions) -> Result<(), String> {
    cfg.validate()?;
    let ratio = cfg.slave.control.rate_hz / cfg.master.control.rate_hz;
    if (ratio - ratio.round()).abs() > 1e-9 {
        return Err(format!(
            "slave.control.rate_hz / master.control.rate_hz = {ratio} must be an integer in the simulator"
        ));
    }
    if let Some((at, t1, t2)) = opts.delay_step {
        let ok = |v: f64| (0.0..=crate::checks::MAX_DELAY_S).contains(&v);
        if !(ok(t1) && ok(t2) && at.is_finite() && at >= 0.0) {
            return Err(format!(
                "delay step at {at} s to T1 = {t1} s, T2 = {t2} s: the time must be non-negative and the delays within 0…60 s"
            ));
        }
    }
    if !(0.0..1.0).contains(&opts.loss) {
        return Err(format!(
            "loss {}: must be a fraction in 0 … 1 (exclusive)",
            opts.loss
        ));
    }
    let (std_s, corr) = opts.jitter;
    if !(std_s.is_finite() && (0.0..=10.0).contains(&std_s) && (0.0..1.0).contains(&corr)) {
        return Err(format!(
            "jitter {std_s} s with correlation {corr}: the standard deviation must be within 0 … 10 s and the correlation within [0, 1)"
        ));
    }
    if !(opts.duration_s.is_finite() && opts.duration_s > 0.0 && opts.duration_s <= 1e5) {
        return Err(format!(
            "duration {} s: must be positive and at most 100000 s",
            opts.duration_s
        ));
    }
    Ok(())
}

/// Runs one simulation: the operator starts its task `operator.start_delay_s` after the master
/// first sees the slave engaged, and the run ends when the task has lasted `duration_s` (or,
/// if the slave never engages, after `duration_s` plus a minute).
pub fn run(cfg: &Config, ff: FeedforwardModel, opts: &SimOptions) -> Result<SimOutput, String> {
    check(cfg, opts)?;
    run_checked(cfg, ff, opts, &cfg.master_side())
}

/// [`run`] with the master side's parameters given: `master` must be `cfg.master_side()`
/// (Llewellyn's analysis and the adaptive table are the costly part of it, a few
/// milliseconds), so a caller that runs one configuration many times, as `sweep` does,
/// designs them once.
pub fn run_with(
    cfg: &Config,
    ff: FeedforwardModel,
    opts: &SimOptions,
    master: &MasterSideParams,
) -> Result<SimOutput, String> {
    check(cfg, opts)?;
    run_checked(cfg, ff, opts, master)
}

fn run_checked(
    cfg: &Config,
    ff: FeedforwardModel,
    opts: &SimOptions,
    master_params: &MasterSideParams,
) -> Result<SimOutput, String> {
    // `for_scenario` changes the simulated plants only, not what `master_side` reads.
    let cfg = &cfg.for_scenario(opts.scenario);
    let dt = 1.0 / cfg.slave.control.rate_hz;
    let ratio = (cfg.slave.control.rate_hz / cfg.master.control.rate_hz).round() as usize;
    let dt_m = dt * ratio as f64;
    let contact = opts.scenario.has_contact();
    let wall_um = contact.then_some(cfg.environment.contact_position_um);
    let mut rtt_s = cfg.teleop.t1_s + cfg.teleop.t2_s;
    let step = opts.delay_step;
    let (max_t1, max_t2) = step.map_or((0.0, 0.0), |(_, a, b)| (a, b));

    // Independent noise streams per sensor, all from the one seed.
    let seed = |k: u64| {
        opts.seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(k)
    };
    let mut master_hw = SimMaster::new(&cfg.sim_master(), opts.scenario, seed(1));
    let mut slave_hw = SimSlave::new(&cfg.sim_slave(), contact, seed(2));
    let st = &cfg.slave.stage;
    let compensator = Compensator::new(ff, st.voltage_min_v, st.voltage_max_v, st.voltage_min_v);
    let x0_um = slave_hw.stage().position_m() * 1e6;
    let mut slave = SlaveSide::new(&cfg.slave_side(), compensator, x0_um, dt_m);
    let mut master = MasterSide::new(master_params);
    let mut to_slave: DelayLine<MasterToSlave> =
        DelayLine::with_room(cfg.teleop.t1_s, max_t1, cfg.master.control.rate_hz);
    let mut to_master: DelayLine<SlaveToMaster> =
        DelayLine::with_room(cfg.teleop.t2_s, max_t2, cfg.master.control.rate_hz);
    let mut stepped = false;
    // Which messages the link loses: a stream of its own, drawn once per master period.
    let mut loss_rng = ChaCha8Rng::seed_from_u64(seed(3));
    let (mut send_down, mut send_up) = (true, true);
    // Each direction's jitter, its own stream; what the newest received message had of it
    // adds to the round trip the master measures.
    let (std_s, corr) = opts.jitter;
    let (mut jitter_down, mut jitter_up) = (
        Jitter::new(std_s, corr, seed(4)),
        Jitter::new(std_s, corr, seed(5)),
    );
    let (mut extra_down_s, mut extra_up_s) = (0.0, 0.0);

    let cap_ticks = ((opts.duration_s + 60.0 + rtt_s + max_t1 + max_t2) / dt).round() as usize;
    let expected_rows = ((opts.duration_s + 10.0) / dt_m) as usize;
    let mut slave_rec = prefaulted::<SlaveRecord>(expected_rows);
    let mut master_rec = prefaulted::<MasterRecord>(expected_rows);
    let mut slave_sensors = SlaveSensors {
        x_um: x0_um,
        f_e_n: 0.0,
    };
    let mut pending_master: Option<MasterRecord> = None;
    // Readings not yet seen by the controller (sensor age), oldest first.
    let mut aged: std::collections::VecDeque<SlaveSensors> =
        std::collections::VecDeque::with_capacity(opts.sensor_age_periods + 1);
    // When each side last received a message (s; NaN: not yet). A stream is live as in the
    // nodes: its newest message arrived less than the stale timeout ago; the slave also needs
    // the master to say it sees the slave's stream (the flag of its newest message).
    let (mut master_rx_t, mut slave_rx_t) = (f64::NAN, f64::NAN);
    let stale_s = cfg.engage.stale_timeout_s;
    let mut master_sees_slave = false;
    let mut k = 0usize;
    // Slave ticks until the next master tick (a counter: no integer division per tick).
    let mut to_master_tick = 0usize;
    // The wall clock of `realtime_factor` times the loop: the set-up above (the stage's
    // Everett table, the master's design) and the metrics below are outside it.
    let started = Instant::now();
    while k < cap_ticks {
        let t = k as f64 * dt;
        if let Some((at, t1, t2)) = step {
            if !stepped && t >= at {
                stepped = true;
                to_slave.set_delay(t1);
                to_master.set_delay(t2);
                rtt_s = t1 + t2;
            }
        }
        let master_tick = to_master_tick == 0;
        to_master_tick = if master_tick {
            ratio - 1
        } else {
            to_master_tick - 1
        };
        if master_tick && opts.loss > 0.0 {
            send_down = loss_rng.gen::<f64>() >= opts.loss;
            send_up = loss_rng.gen::<f64>() >= opts.loss;
        }
        let (j_down, j_up) = if master_tick {
            (jitter_down.sample(), jitter_up.sample())
        } else {
            (0.0, 0.0)
        };
        if master_tick {
            match master_period(
                t,
                dt_m,
                &mut master_hw,
                &mut master,
                &mut to_master,
                &mut to_slave,
                opts.duration_s,
                rtt_s + extra_down_s,
                stale_s,
                &mut master_rx_t,
                &mut extra_up_s,
                send_down.then_some(j_down),
            )? {
                Some(rec) => pending_master = Some(rec),
                None => break,
            }
        }

        if let Some((m, extra)) = to_slave.receive_with_extra(t) {
            slave.on_master(&m);
            master_sees_slave = m.slave_stream_live();
            slave_rx_t = t;
            extra_down_s = extra;
        }
        if k > 0 {
            let fresh = slave_hw.read(dt).map_err(|e| e.to_string())?;
            if opts.sensor_age_periods == 0 {
                slave_sensors = fresh;
            } else {
                aged.push_back(fresh);
                if aged.len() > opts.sensor_age_periods {
                    slave_sensors = aged.pop_front().unwrap_or(fresh);
                }
            }
        }
        let slave_live = master_sees_slave && t - slave_rx_t < stale_s;
        slave_period(
            t,
            dt,
            master_tick,
            slave_live,
            RowTiming {
                rtt_s,
                peer_age_s: t - slave_rx_t,
                misses: 0,
            },
            &mut slave,
            &mut slave_hw,
            &slave_sensors,
            &mut to_master,
            &mut slave_rec,
            send_up.then_some(j_up),
        )?;
        if master_tick {
            if let Some(m) = pending_master.take() {
                master_rec.push(m);
            }
        }
        k += 1;
    }
    let simulated_s = k as f64 * dt;
    let wall_s = started.elapsed().as_secs_f64();
    let metrics = metrics_of_config(cfg, &slave_rec, &master_rec, wall_um, opts.limits);
    Ok(SimOutput {
        slave: slave_rec,
        master: master_rec,
        metrics,
        wall_s,
        realtime_factor: simulated_s / wall_s.max(1e-9),
        simulated_s,
        delay_limit_s: master.guard().limit_s(),
        over_delay_s: master.guard().over_s(),
        torque_limited_periods: master.torque_limited_periods(),
        passivity_unenforced_s: (
            master.passivity_unenforced_s(),
            slave.passivity_unenforced_s(),
        ),
        passivity_unpaid_j: (master.passivity().unpaid_j(), slave.passivity().unpaid_j()),
        oscillation_trips: slave.oscillation_trips(),
    })
}

/// An empty recording with room for `rows` whose pages are already mapped: its first touch
/// (a page fault per 4 KiB, ≈ 5 500 for a 60 s run) is set-up, not the loop's time.
fn prefaulted<T: Copy + Default>(rows: usize) -> Vec<T> {
    let mut v = vec![T::default(); rows];
    v.clear();
    v
}

/// One master period: the newest slave message, the device, the law, the message to the slave.
/// `None` when the operator's task is over. Out of line: it runs once per `ratio` slave
/// periods, and kept apart it leaves the slave period's code its registers.
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn master_period(
    t: f64,
    dt_m: f64,
    master_hw: &mut SimMaster,
    master: &mut MasterSide,
    to_master: &mut DelayLine<SlaveToMaster>,
    to_slave: &mut DelayLine<MasterToSlave>,
    duration_s: f64,
    rtt_s: f64,
    stale_s: f64,
    rx_t: &mut f64,
    extra_up_s: &mut f64,
    send: Option<f64>,
) -> Result<Option<MasterRecord>, String> {
    if let Some((m, extra)) = to_master.receive_with_extra(t) {
        master.on_slave(&m);
        *rx_t = t;
        *extra_up_s = extra;
    }
    // The simulator's round trip is the configured one with the jitter the newest messages
    // had each way (NaN until the first echo, as a node measures it).
    let rtt_s = rtt_s + *extra_up_s;
    let measured_rtt_s = if rx_t.is_nan() { f64::NAN } else { rtt_s };
    master.observe_rtt(measured_rtt_s, dt_m);
    // NaN (nothing received yet) compares false: not live.
    let slave_live = t - *rx_t < stale_s;
    let sensors = master_hw.read(dt_m).map_err(|e| e.to_string())?;
    let tick = master.step(dt_m, &sensors, slave_live);
    master_hw.write(tick.out.u_n_m).map_err(|e| e.to_string())?;
    master_hw.set_engaged(tick.engaged);
    let mut msg = MasterToSlave::new(Stamp::default());
    master.fill(&sensors, slave_live, &mut msg);
    if let Some(extra_s) = send {
        to_slave.send_with(t, extra_s, msg);
    }
    let op = master_hw.operator().unwrap_or_default();
    if op.started && op.task_s >= duration_s {
        return Ok(None);
    }
    let timing = RowTiming {
        rtt_s,
        peer_age_s: t - *rx_t,
        misses: 0,
    };
    Ok(Some(tick.record(t, &sensors, &op, timing)))
}

/// The slave's law for one period, the voltage to the stage, and on master ticks the message
/// to the master and the recording's row. Out of line, so the law's working values get the
/// registers rather than everything else the loop keeps.
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn slave_period(
    t: f64,
    dt: f64,
    master_tick: bool,
    live: bool,
    timing: RowTiming,
    slave: &mut SlaveSide,
    slave_hw: &mut SimSlave,
    sensors: &SlaveSensors,
    to_master: &mut DelayLine<SlaveToMaster>,
    records: &mut Vec<SlaveRecord>,
    send: Option<f64>,
) -> Result<(), String> {
    let tick = slave.step(dt, sensors, live);
    let applied = slave_hw
        .write(tick.out.voltage_v)
        .map_err(|e| e.to_string())?;
    slave.applied(applied);
    if master_tick {
        let mut msg = SlaveToMaster::new(Stamp::default());
        slave.fill(sensors, &mut msg);
        if let Some(extra_s) = send {
            to_master.send_with(t, extra_s, msg);
        }
        records.push(tick.record(t, sensors, applied, slave.voltage_tv_v(), timing));
    }
    Ok(())
}

/// The metrics of a pair of recordings (the simulator's, or the nodes' read back from CSV).
pub fn metrics_of(
    slave: &[SlaveRecord],
    master: &[MasterRecord],
    wall_um: Option<f64>,
    limits: StabilityLimits,
) -> Metrics {
    let s: Vec<_> = slave.iter().map(SlaveRecord::sample).collect();
    let m: Vec<_> = master.iter().map(|r| r.sample(wall_um)).collect();
    metrics::compute(&s, &m, wall_um, limits)
}

/// The desired master impedance of `cfg` that `force_rendering_error_n` judges against:
/// `[master.impedance]`'s `J̄, k̄` and the controller's lever arm.
pub fn desired_rendering(cfg: &Config) -> metrics::DesiredRendering {
    metrics::DesiredRendering {
        inertia_kg_m2: cfg.master.impedance.inertia_kg_m2,
        stiffness_n_m_per_rad: cfg.master.impedance.stiffness_n_m_per_rad,
        lever_arm_m: cfg.master.nominal.lever_arm_m,
    }
}

/// [`metrics_of`] with the force rendering error against `cfg`'s desired master impedance.
pub fn metrics_of_config(
    cfg: &Config,
    slave: &[SlaveRecord],
    master: &[MasterRecord],
    wall_um: Option<f64>,
    limits: StabilityLimits,
) -> Metrics {
    let s: Vec<_> = slave.iter().map(SlaveRecord::sample).collect();
    let m: Vec<_> = master.iter().map(|r| r.sample(wall_um)).collect();
    let wall_n_per_m = wall_um.map(|_| cfg.environment.stiffness_n_per_m);
    let mut out = metrics::compute_with_wall(&s, &m, wall_um, wall_n_per_m, limits);
    (
        out.force_rendering_error_n,
        out.force_rendering_error_held_n,
    ) = metrics::force_rendering_error_n(&m, &desired_rendering(cfg));
    out
}

/// The combined CSV of a simulation: slave and master columns side by side, one row per
/// master period (`m_` marks the master's columns).
pub fn combined_csv(out: &SimOutput) -> String {
    let master_names: Vec<String> = recording::header::<MasterRecord>()
        .split(',')
        .map(|n| format!("m_{n}"))
        .collect();
    let mut text = format!(
        "{},{}\n",
        recording::header::<SlaveRecord>(),
        master_names.join(",")
    );
    let mut w = recording::row_writer(Vec::with_capacity(out.slave.len() * 300));
    for row in out.slave.iter().zip(&out.master) {
        // Rows of plain numbers always serialise.
        let _ = w.serialize(row);
    }
    text.push_str(&String::from_utf8_lossy(
        &w.into_inner().unwrap_or_default(),
    ));
    text
}
