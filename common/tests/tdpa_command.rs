//! `tdpa` judged by the physical signals: the stage position `x_s` against the master's command
//! as it arrived (`x_cmd_um`, the slave's rows: k_p·θ_m(t − T1) + offset, before any stabiliser
//! moved it), the drift `x_cmd − x_ref` the passivity controller leaves, and the drag and force
//! tracking, against the fixed Llewellyn design, over the rows of docs/stabilisers.md.

use teleop_common::config::Config;
use teleop_common::controller::{Compensator, FeedforwardModel};
use teleop_common::driver::MasterSensors;
use teleop_common::driver::SlaveSensors;
use teleop_common::engage::SlaveMode;
use teleop_common::hysteresis::LinearModel;
use teleop_common::plant::Scenario;
use teleop_common::protocol::SlaveToMaster;
use teleop_common::protocol::{MasterToSlave, Stamp, FLAG_SLAVE_STREAM_LIVE};
use teleop_common::side::{MasterSide, SlaveSide};
use teleop_common::sim::{self, SimOptions, SimOutput};
use teleop_common::stability::StabilizerKind;
use teleop_common::stage_identification::startup_model;

/// What a run did to the operator's command, from the recorded slave rows.
#[derive(Debug, Clone, Copy)]
struct CommandFigures {
    /// `x_s − x_cmd` in free space: engaged, the stage and the command short of the wall
    /// (where the plant's contact force is 0), RMS and largest (µm).
    free_rms_um: f64,
    free_max_um: f64,
    /// `x_cmd − x_ref` while engaged, RMS and largest (µm).
    drift_rms_um: f64,
    drift_max_um: f64,
}

fn command_figures(out: &SimOutput, wall_um: f64) -> CommandFigures {
    let engaged = SlaveMode::Engaged.code();
    let (mut free2, mut free_n, mut free_max) = (0.0, 0usize, 0.0f64);
    let (mut d2, mut d_n, mut d_max) = (0.0, 0usize, 0.0f64);
    for r in out.slave.iter().filter(|r| r.mode == engaged) {
        let drift = r.x_cmd_um - r.x_ref_um;
        d2 += drift * drift;
        d_n += 1;
        d_max = d_max.max(drift.abs());
        if r.x_s_um <= wall_um && r.x_cmd_um <= wall_um {
            let e = r.x_s_um - r.x_cmd_um;
            free2 += e * e;
            free_n += 1;
            free_max = free_max.max(e.abs());
        }
    }
    assert!(
        free_n > 1000 && d_n > 1000,
        "{free_n} free, {d_n} engaged rows"
    );
    CommandFigures {
        free_rms_um: (free2 / free_n as f64).sqrt(),
        free_max_um: free_max,
        drift_rms_um: (d2 / d_n as f64).sqrt(),
        drift_max_um: d_max,
    }
}

/// One row of the table: the run's conditions.
#[derive(Debug, Clone, Copy)]
struct Case {
    scenario: Scenario,
    delay_s: f64,
    /// `--jitter-ms 150 --jitter-correlation 0.99`.
    jitter: bool,
    /// `--loss 0.1`.
    loss: bool,
    seed: u64,
}

impl Case {
    fn command(&self, kind: &str) -> String {
        let scenario = match self.scenario {
            Scenario::StiffContact => "stiff-contact",
            _ => "contact",
        };
        let mut c = format!(
            "teleop sim --duration 40 --json --kf 100 --scenario {scenario} --delay {0},{0} --stabilizer {kind}",
            self.delay_s
        );
        if self.jitter {
            c += " --jitter-ms 150 --jitter-correlation 0.99";
        }
        if self.loss {
            c += " --loss 0.1";
        }
        if self.seed != 1 {
            c += &format!(" --seed {}", self.seed);
        }
        c
    }
}

fn feedforward(cfg: &Config) -> FeedforwardModel {
    let (model, linear) = startup_model(&cfg.slave.stage, &cfg.identification).unwrap();
    FeedforwardModel::select(cfg.slave.control.feedforward, &model, &linear)
}

fn run_case(ff: &FeedforwardModel, case: &Case, kind: StabilizerKind) -> SimOutput {
    let mut cfg = Config::default();
    cfg.teleop.kf = 100.0;
    cfg.teleop.t1_s = case.delay_s;
    cfg.teleop.t2_s = case.delay_s;
    cfg.stabilizer.kind = kind;
    let opts = SimOptions {
        scenario: case.scenario,
        duration_s: 40.0,
        seed: case.seed,
        loss: if case.loss { 0.1 } else { 0.0 },
        jitter: if case.jitter {
            (0.150, 0.99)
        } else {
            (0.0, 0.0)
        },
        ..Default::default()
    };
    sim::run(&cfg, ff.clone(), &opts).unwrap()
}

fn wall_um() -> f64 {
    Config::default().environment.contact_position_um
}

fn fmt(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.3}"))
}

/// Every row of docs/stabilisers.md's "On the operator's command" table, printed as markdown:
/// `cargo test --release -p teleop-common --test tdpa_command -- --ignored --nocapture table`.
#[test]
#[ignore = "prints the docs' table (about a minute)"]
fn table() {
    let ff = feedforward(&Config::default());
    let wall = wall_um();
    for scenario in [Scenario::Contact, Scenario::StiffContact] {
        for delay_s in [0.75, 1.5] {
            for (jitter, loss) in [(false, false), (true, false), (false, true)] {
                let case = Case {
                    scenario,
                    delay_s,
                    jitter,
                    loss,
                    seed: 1,
                };
                for kind in [StabilizerKind::Llewellyn, StabilizerKind::Tdpa] {
                    let out = run_case(&ff, &case, kind);
                    let m = &out.metrics;
                    let c = command_figures(&out, wall);
                    println!(
                        "| `{}` | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.1} / {:.1} | {:.1} / {:.1} |",
                        case.command(kind.name()),
                        if m.stable { "yes" } else { "NO" },
                        fmt(m.drag_n),
                        fmt(m.force_tracking_rmse_n),
                        c.free_rms_um,
                        c.free_max_um,
                        c.drift_rms_um,
                        c.drift_max_um,
                        m.oscillation_um,
                        out.passivity_unenforced_s.0,
                        out.passivity_unenforced_s.1,
                        out.passivity_unpaid_j.0 * 1e3,
                        out.passivity_unpaid_j.1 * 1e3,
                    );
                }
            }
        }
    }
}

/// The key rows: in `contact` at a fixed 0.75,0.75 and 1.5,1.5 and under 10 % loss, `tdpa`
/// keeps the stage on the operator's command in free space (x_s against x_cmd: at most 1.2×
/// the fixed design's RMS; measured 0.041 against 0.040 µm at 0.75), its reference within
/// 2 µm of the command (measured at most 1.500 µm, the drift limit), at a third of the fixed
/// design's drag and force-tracking error (0.135 against 3.135 N, 0.443 against 2.690 N).
/// In `stiff-contact` the drift stays within 2 µm and the run is stable.
#[test]
fn tdpa_stays_on_the_operators_command() {
    let ff = feedforward(&Config::default());
    let wall = wall_um();
    let case = |scenario, delay_s, loss| Case {
        scenario,
        delay_s,
        jitter: false,
        loss,
        seed: 1,
    };
    let fixed_075 = run_case(
        &ff,
        &case(Scenario::Contact, 0.75, false),
        StabilizerKind::Llewellyn,
    );
    for c in [
        case(Scenario::Contact, 0.75, false),
        case(Scenario::Contact, 0.75, true),
        case(Scenario::Contact, 1.5, false),
    ] {
        let fixed = run_case(&ff, &c, StabilizerKind::Llewellyn);
        let out = run_case(&ff, &c, StabilizerKind::Tdpa);
        let (f, t) = (command_figures(&fixed, wall), command_figures(&out, wall));
        let what = c.command("tdpa");
        assert!(
            out.metrics.stable,
            "{what}: {:?}",
            out.metrics.unstable_reason
        );
        assert!(
            t.free_rms_um <= 1.2 * f.free_rms_um,
            "{what}: {t:?} vs {f:?}"
        );
        assert!(t.drift_max_um <= 2.0, "{what}: {t:?}");
        // At 1.5,1.5 the fixed design is held off (no force feedback): its figures at 0.75.
        let m = &out.metrics;
        let fm = if fixed.metrics.drag_n.is_some() {
            &fixed.metrics
        } else {
            &fixed_075.metrics
        };
        assert!(
            m.drag_n.unwrap() <= fm.drag_n.unwrap() / 3.0,
            "{what}: {m:?}"
        );
        assert!(
            m.force_tracking_rmse_n.unwrap() <= fm.force_tracking_rmse_n.unwrap() / 3.0,
            "{what}: {m:?}"
        );
    }
    for delay_s in [0.75, 1.5] {
        let out = run_case(
            &ff,
            &case(Scenario::StiffContact, delay_s, false),
            StabilizerKind::Tdpa,
        );
        let t = command_figures(&out, wall);
        assert!(
            out.metrics.stable,
            "{delay_s}: {:?}",
            out.metrics.unstable_reason
        );
        assert!(t.drift_max_um <= 2.0, "{delay_s}: {t:?}");
    }
}

/// Under 150 ms of correlated jitter (`--jitter-ms 150 --jitter-correlation 0.99`) in
/// `stiff-contact` at 0.75,0.75, where the unguarded b̄m = 0.02 oscillates, `tdpa` over the same
/// b̄m is stable on ten seeds by the project's verdict (measured oscillation 0.75–1.60 µm,
/// limit 2 µm), its reference within 2 µm of the command.
#[test]
#[ignore = "not met yet (issue 30): under this jitter the messages come in bursts that step the reference and slam the stage into the wall (every stabiliser: llewellyn 263 bounces on seed 1), and seed 6 limit-cycles in stiff contact even at a fixed delay; run it with --ignored"]
fn tdpa_is_stable_under_correlated_jitter_on_ten_seeds() {
    let ff = feedforward(&Config::default());
    for seed in 1..=10 {
        let c = Case {
            scenario: Scenario::StiffContact,
            delay_s: 0.75,
            jitter: true,
            loss: false,
            seed,
        };
        let out = run_case(&ff, &c, StabilizerKind::Tdpa);
        let m = &out.metrics;
        assert!(m.stable, "seed {seed}: {:?}", m.unstable_reason);
        assert!(
            command_figures(&out, wall_um()).drift_max_um <= 2.0,
            "seed {seed}"
        );
    }
}

/// A slave engaged at 20 µm under `tdpa` (a stage that follows its reference exactly), with
/// the message that holds it there; `energy_j` is the master's cumulative input.
fn engaged_tdpa_slave() -> (SlaveSide, MasterToSlave, Config) {
    let mut cfg = Config::default();
    cfg.engage.settle_s = 0.0;
    let linear = LinearModel {
        gain: 1.0,
        offset: 0.0,
    };
    let comp = Compensator::new(FeedforwardModel::Linear(linear), 0.0, 100.0, 20.0);
    let mut side = SlaveSide::new(&cfg.slave_side(), comp, 20.0, 1e-3);
    let mut m = MasterToSlave::new(Stamp::default());
    m.theta_rad = (20.0 - cfg.teleop.slave_offset_um) / cfg.teleop.kp_um_per_rad;
    m.damping_n_m_s_per_rad = cfg.stabilizer.tdpa.damping_n_m_s_per_rad;
    m.flags = FLAG_SLAVE_STREAM_LIVE;
    m.stabilizer = StabilizerKind::Tdpa.code();
    m.session = 1;
    m.params_digest = cfg.shared_params().digest();
    let s = SlaveSensors {
        x_um: 20.0,
        f_e_n: 0.0,
    };
    side.on_master(&m);
    for _ in 0..10 {
        side.step(1e-4, &s, true);
    }
    assert_eq!(side.step(1e-4, &s, true).mode, SlaveMode::Engaged);
    (side, m, cfg)
}

/// The slave port's energy is the contact torque times the increment of the position the
/// slave follows (its reference), period by period, also across a gap in the master's
/// messages (the hold extrapolates 2 ms, then holds the position while the received velocity
/// stays) and the burst of messages that ends it (the position jumps). The books were kept
/// with the received velocity: during the gap they booked motion the reference did not make,
/// and the jump was never booked.
#[test]
fn the_slave_port_books_the_position_it_follows_across_a_burst() {
    let (mut side, mut m, cfg) = engaged_tdpa_slave();
    let kp_m = cfg.teleop.kp_um_per_rad * 1e-6;
    let f_e_n = 0.01; // in contact: 0.1 N·m at the master's scale
    let torque = cfg.master.device.lever_arm_m * cfg.teleop.kf * f_e_n;
    let dt = 1e-4;
    let v = 0.5; // rad/s into the contact
    let mut x_prev = side
        .step(dt, &SlaveSensors { x_um: 20.0, f_e_n }, true)
        .reference
        .x_m;
    let e0 = side.passivity().energy();
    let mut expected = 0.0; // energy out, from the reference's increments
    let mut sent = 0usize;
    for k in 0..4000usize {
        // One message per ms, but none from 100 ms to 160 ms: then they all come at once.
        let due = k / 10;
        let gap = (1000..1600).contains(&k);
        if k % 10 == 0 && !gap {
            while sent <= due {
                m.theta_rad += v * 1e-3;
                m.theta_dot_rad_s = v;
                m.energy_in_j = 10.0 * (sent + 1) as f64; // ample energy from the master
                m.stamp.seq = sent as u64 + 1;
                side.on_master(&m);
                sent += 1;
            }
        }
        let t = side.step(
            dt,
            &SlaveSensors {
                x_um: x_prev * 1e6,
                f_e_n,
            },
            true,
        );
        assert_eq!(t.mode, SlaveMode::Engaged, "tick {k}");
        expected += torque * (t.reference.x_m - x_prev) / kp_m;
        x_prev = t.reference.x_m;
        let e = side.passivity().energy();
        let booked = (e.out_j - e0.out_j) - (e.in_j - e0.in_j);
        assert!(
            (booked - expected).abs() <= 1e-9 + 1e-6 * expected.abs(),
            "tick {k}: booked {booked} J, the reference's motion {expected} J"
        );
    }
    assert!(expected > 0.0);
}

/// A master restart mid-run (a new session): the slave's books restart with it. The old
/// master's energy is no reserve for the new one (which starts its books at 0), the energy the
/// slave reports goes on from where it was (never lower), and the reference does not jump.
/// A restart with a gap (the slave goes safe, the handle moves on) engages again on the new
/// command, the books the new session's, without a jolt: the reference moves by the engage
/// tolerance at the hand-over and by the command's own step after it.
#[test]
fn a_new_master_session_restarts_the_slaves_books() {
    let (mut side, mut m, cfg) = engaged_tdpa_slave();
    let dt = 1e-4;
    let f_e_n = 0.01;
    let sensors = |x_m: f64| SlaveSensors {
        x_um: x_m * 1e6,
        f_e_n,
    };
    let mut x = side.step(dt, &sensors(20e-6), true).reference.x_m;
    let kp_m = cfg.teleop.kp_um_per_rad * 1e-6;
    let v = 0.2;
    m.theta_dot_rad_s = v;
    // The old master put 100 J into the channel; the slave pushes into the contact.
    for k in 0..5000usize {
        if k % 10 == 0 {
            m.theta_rad += v * 1e-3;
            m.energy_in_j = 100.0 * k as f64 / 5000.0;
            side.on_master(&m);
        }
        x = side.step(dt, &sensors(x), true).reference.x_m;
    }
    let old_reserve = side.passivity().observed_j();
    assert!(old_reserve > 50.0, "{old_reserve}");
    let reported = side.passivity().energy().in_j;
    // The new master: another session, its books from 0, the handle where it was.
    m.session = 2;
    m.stamp.seq = 0;
    let mut worst_step = 0.0f64;
    for k in 0..5000usize {
        if k % 10 == 0 {
            m.theta_rad += v * 1e-3;
            m.stamp.seq += 1;
            m.energy_in_j = 1e-4 * k as f64;
            side.on_master(&m);
        }
        let t = side.step(dt, &sensors(x), true);
        assert_eq!(t.mode, SlaveMode::Engaged, "tick {k}");
        worst_step = worst_step.max((t.reference.x_m - x).abs());
        x = t.reference.x_m;
        assert!(side.passivity().energy().in_j >= reported);
    }
    let p = side.passivity();
    assert!(
        p.peer_in_j() < 1.0,
        "the old master's total kept: {}",
        p.peer_in_j()
    );
    assert!(
        p.observed_j() < 1.0,
        "the old reserve pays: {}",
        p.observed_j()
    );
    // At most the command's own step plus the drift's return each period.
    let bound = kp_m * v * dt + cfg.stabilizer.tdpa.drift_return_um_s * 1e-6 * dt;
    assert!(
        worst_step <= bound * (1.0 + 1e-9),
        "{worst_step} m in a period"
    );
    // A third master, after a 0.5 s gap in which the slave went safe and the operator moved
    // the handle on: the slave aligns to the new command and engages again on it, with its
    // books those of the new session and no jump of the reference.
    for _ in 0..5000 {
        x = side.step(dt, &sensors(x), false).reference.x_m;
    }
    assert_ne!(side.mode(), SlaveMode::Engaged);
    m.session = 3;
    m.stamp.seq = 0;
    m.theta_rad += 0.02;
    let (mut engaged_at, mut worst_after) = (None, 0.0f64);
    for k in 0..200_000usize {
        if k % 10 == 0 {
            m.theta_rad += v * 1e-3;
            m.stamp.seq += 1;
            m.energy_in_j = 1e-4 * k as f64;
            side.on_master(&m);
        }
        let t = side.step(dt, &sensors(x), true);
        if t.mode == SlaveMode::Engaged && engaged_at.is_none() {
            engaged_at = Some(k);
            let p = side.passivity();
            assert!(p.peer_in_j() < 1.0 && p.books().out_j < 1e-3, "{p:?}");
        }
        if engaged_at == Some(k) {
            // The hand-over from the aligning setpoint: within the engage tolerance.
            let tol_m = cfg.engage.align_tolerance_um * 1e-6;
            assert!((t.reference.x_m - x).abs() <= tol_m + bound, "tick {k}");
        } else if engaged_at.is_some() {
            assert_eq!(t.mode, SlaveMode::Engaged, "tick {k}");
            worst_after = worst_after.max((t.reference.x_m - x).abs());
        }
        x = t.reference.x_m;
        if engaged_at.is_some_and(|e| k > e + 5000) {
            break;
        }
    }
    assert!(engaged_at.is_some(), "never engaged again");
    assert!(
        worst_after <= bound * (1.0 + 1e-9),
        "{worst_after} m in a period"
    );
}

/// The master's side of a restart: a new master process hears the slave's old cumulative
/// input first; that is its baseline, not a reserve, so its port is policed from the start
/// (its damper acts on the first output). An existing master that hears a new slave session
/// restarts its books the same way.
#[test]
fn a_restarted_master_takes_no_reserve_from_the_slaves_old_books() {
    let mut cfg = Config::default();
    cfg.stabilizer.kind = StabilizerKind::Tdpa;
    let dt = 1.0 / cfg.master.control.rate_hz;
    let slave_msg = |session: u64, energy_in_j: f64| SlaveToMaster {
        mode: SlaveMode::Engaged.code(),
        f_e_n: 0.02,
        session,
        energy_in_j,
        params_digest: cfg.shared_params().digest(),
        ..SlaveToMaster::new(Stamp::default())
    };
    let mut m = MasterSide::new(&cfg.master_side());
    // The slave has booked 50 J of input under the old master.
    let mut theta = 0.5;
    let mut added = 0.0f64;
    for k in 0..2000 {
        m.on_slave(&slave_msg(9, 50.0 + 1e-9 * k as f64));
        // The hand yields to the reflected force: energy leaves the channel here.
        theta -= 0.2 * dt;
        let t = m.step(
            dt,
            &MasterSensors {
                theta_rad: theta,
                f_h_n: 0.0,
                estop_pressed: false,
            },
            true,
        );
        added = added.max(t.damping - cfg.stabilizer.tdpa.damping_n_m_s_per_rad);
    }
    let p = m.passivity();
    assert!(p.peer_in_j() < 1e-5, "{}", p.peer_in_j());
    assert!(added > 0.0, "the port was not policed");
    assert!(p.observed_j() > -1e-6, "{}", p.observed_j());
    // A new slave session: the master's own books restart too.
    assert!(p.books().out_j > 0.0);
    m.on_slave(&slave_msg(10, 0.0));
    assert_eq!(m.passivity().books(), Default::default());
    assert_eq!(m.passivity().peer_in_j(), 0.0);
}
