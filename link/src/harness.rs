//! The one frame both nodes run in: open the Zenoh link, print the READY line, start the
//! recorder and the live monitor, run the control loop on its own real-time thread, and on the
//! way out close the link, complete the recording and print the SUMMARY line. A node supplies
//! only what differs, its [`NodeBody`]: what one control period does, and its summary.
//!
//! Each period the frame waits for the deadline, takes the peer's newest accepted message
//! (stale, duplicated and reordered ones are dropped) and judges the stream's freshness on the
//! steady clock, then calls the body's `tick` with a [`Tick`] to publish and record through.
//! What a late wake-up does is a property of the body's driver ([`DriverTiming`]).

use std::path::PathBuf;
use std::time::Duration;

use serde::Serialize;
use teleop_common::driver::DriverTiming;
use teleop_common::exit::{CliError, CliResult};
use teleop_common::protocol::{EstopCommand, Message};
use teleop_common::recording::RowTiming;
use teleop_common::stability::TwoPort;

use crate::inbox::{Received, RxCounts};
use crate::monitor::{Monitor, RttCell};
use crate::node::announce;
use crate::peer::PeerStream;
use crate::reading_guard::HardwareReport;
use crate::recorder::{self, RecordSink, RecordingSummary, Row, RunInfo};
use crate::rt::{
    monotonic_ns, setup_thread, LatenessSummary, LoopTimer, Overrun, PageFaults, ThreadSetup,
};
use crate::shutdown::Shutdown;
use crate::zenoh_link::{Link, LinkError, LinkSpec, TxCounts};

/// What a node does each control period, between its hardware and the link.
pub trait NodeBody: Send + 'static {
    /// The message this node publishes.
    type Out: Message + Copy + Send + 'static;
    /// The message it receives from its peer.
    type In: Message + Copy + Send + Default + 'static;
    /// One row of its recording.
    type Row: Row;
    /// Its summary, made from the loop's report by [`NodeBody::finish`].
    type Summary: Serialize + Send + 'static;

    /// The hardware driver's name (for the READY line) and how it keeps time.
    fn driver(&self) -> (&'static str, DriverTiming);
    /// One control period. `Ok(Flow::Stop)` ends the run normally, `Err` as a hardware failure.
    fn tick(&mut self, t: &mut Tick<'_, Self::Out, Self::In, Self::Row>) -> Result<Flow, String>;
    /// Whether the work `--duration` counts has begun (the frame's duration runs from the first
    /// tick this says so; by default from the first tick).
    fn started(&self) -> bool {
        true
    }
    /// The run is to stop (a signal, or its duration is over). `true`: the body winds down
    /// first, ticking on until it returns `Flow::Stop`; `false` (the default): stop now.
    fn begin_stop(&mut self) -> bool {
        false
    }
    /// A second SIGINT cut the wind-down short: the loop stops after this call.
    fn stop_cut_short(&mut self) {}
    /// The loop has stopped, however it stopped (a signal, the duration, the body, a failure):
    /// leave the hardware in its resting state. Called once, on the control thread.
    fn release(&mut self) {}
    /// The hardware's part of the report, once the loop has stopped.
    fn hardware(&self) -> HardwareReport;
    fn finish(self, report: LoopReport) -> Self::Summary;
}

/// Whether the loop goes on after a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    Stop,
}

/// One control period as the body sees it.
pub struct Tick<'a, Out, In, R>
where
    Out: Message + Copy + Send + 'static,
    In: Message + Copy + Send + Default + 'static,
    R: Row,
{
    /// Control periods this tick covers: 1, or more after a skip (hardware on its own clock).
    pub periods: u64,
    /// Their length in all (s).
    pub dt_s: f64,
    /// Ticks before this one.
    pub index: u64,
    pub now_ns: u64,
    /// How late this tick started against the loop's schedule (ns): the host's share of a
    /// reaction time measured from `now_ns`.
    pub late_ns: u64,
    /// Time since the loop started (s).
    pub t_s: f64,
    /// The peer's newest message, when one newer than the last accepted arrived.
    pub peer: Option<In>,
    /// An accepted message from the peer arrived less than the stale timeout ago.
    pub peer_fresh: bool,
    /// An emergency-stop command that arrived since the last tick (slave), with its arrival
    /// time on the steady clock.
    pub estop: Option<Received<EstopCommand>>,
    stream: &'a mut PeerStream,
    link: &'a mut Link<Out, In>,
    sink: &'a mut RecordSink<R>,
    misses: u64,
}

/// The most control periods one step of a controller covers ([`Tick::control_dt_s`]).
pub const MAX_STEP_PERIODS: u64 = 10;

impl<Out, In, R> Tick<'_, Out, In, R>
where
    Out: Message + Copy + Send + 'static,
    In: Message + Copy + Send + Default + 'static,
    R: Row,
{
    /// The time step to control with: [`Self::dt_s`], but at most [`MAX_STEP_PERIODS`]
    /// periods. After a stall (the process descheduled, or stopped and continued, on hardware
    /// with its own clock) one tick covers the whole gap, and a slew limit or an integrator
    /// stepped over seconds moved the stage by volts in one command. The estimators restart
    /// after such a gap anyway (`Reading::Fresh { after_gap }`).
    #[inline]
    pub fn control_dt_s(&self) -> f64 {
        let period_s = self.dt_s / self.periods.max(1) as f64;
        period_s * self.periods.clamp(1, MAX_STEP_PERIODS) as f64
    }

    /// Publishes this node's state: a message stamped now, filled by `fill`.
    #[inline]
    pub fn publish(&mut self, fill: impl FnOnce(&mut Out)) {
        let mut msg = Out::stamped(self.stream.stamp(self.now_ns), self.stream.session());
        fill(&mut msg);
        self.link.send(msg);
    }

    /// Records one row (dropped and counted if the recorder falls behind; never blocks).
    #[inline]
    pub fn record(&mut self, row: R) {
        self.sink.push(row);
    }

    /// The link and loop figures for this period's recorded row.
    pub fn timing(&self) -> RowTiming {
        RowTiming {
            rtt_s: self.stream.rtt_s(),
            peer_age_s: self.stream.age_s(self.now_ns),
            misses: self.misses,
        }
    }
}

/// What both nodes report about their loop, link and hardware (flattened into the summaries).
#[derive(Debug, Clone, Serialize)]
pub struct LoopReport {
    pub driver: &'static str,
    pub rate_hz: f64,
    /// CLOCK_MONOTONIC (ns) at the loop's start: the recording's `t_s` counts from here, so
    /// another process on the host can place its own events on the recording's time axis.
    pub clock_origin_ns: u64,
    pub thread: ThreadSetup,
    pub loop_timing: LatenessSummary,
    /// Deadlines passed over after late wake-ups (`udp` drivers; `sim` drivers catch up).
    pub skipped_periods: u64,
    pub rx: RxCounts,
    pub tx: TxCounts,
    /// E-stop commands received and rejected (slave).
    pub estop_rx: Option<RxCounts>,
    /// Accepted peer messages, and those dropped as stale or out of order.
    pub accepted: u64,
    pub out_of_order: u64,
    /// Peer messages dropped for an implausible echo (`PeerStream::bad_echo`).
    pub bad_echo: u64,
    pub hardware_losses: u64,
    pub missed_readings: u64,
    pub driver_stats: Option<serde_json::Value>,
    pub last_rtt_s: Option<f64>,
    pub recording: Option<RecordingSummary>,
    /// Allocations on the control thread (where the binary counts them: `alloc_count`).
    pub allocations: Option<LoopAllocations>,
    /// Page faults the control thread took from its first tick to its last.
    pub page_faults: PageFaults,
}

/// The control thread's allocations: ticks whose body allocated, and all calls (start-up and
/// shutdown included). Only ticks that log an event may allocate.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct LoopAllocations {
    pub ticks: u64,
    pub calls: u64,
}

/// Where a node runs and what its frame needs besides the body.
pub struct Frame<'a> {
    pub link: LinkSpec,
    pub rate_hz: f64,
    /// A peer stream with no accepted message for this long is stale (s).
    pub stale_timeout_s: f64,
    /// The running gains, for the live Llewellyn monitor, and its band (rad/s).
    pub two_port: TwoPort,
    pub band: (f64, f64),
    /// Files to record to (`.mcap` as MCAP, others as CSV), and what an MCAP file carries
    /// besides the rows (the configuration and calibration as attachments).
    pub record: &'a [PathBuf],
    pub run_info: RunInfo,
    /// Stop after this much wall time (s) from the body's start of work ([`NodeBody::started`]).
    pub duration_s: Option<f64>,
    /// What the monitor logs while the peer has not appeared on the link.
    pub waiting: String,
}

/// Runs `body` in the frame until `shutdown`, the body stops, or the duration ends, and prints
/// the READY and SUMMARY lines. Returns the summary; a hardware failure is an error (after the
/// recording is completed and the summary printed).
pub fn run<B: NodeBody>(frame: &Frame, body: B, shutdown: &Shutdown) -> CliResult<B::Summary> {
    let role = frame.link.role.name();
    let mut link: Link<B::Out, B::In> = Link::open(&frame.link).map_err(|e| match e {
        // A setting the user can fix (endpoint, file, key): bad input.
        LinkError::Config { .. } | LinkError::ConfigFile { .. } => CliError::bad_input(e),
        _ => CliError::failure(format!("zenoh link: {e}")),
    })?;
    let (driver, timing) = body.driver();
    let (mut sink, recorder) = if frame.record.is_empty() {
        (RecordSink::none(), None)
    } else {
        let mut run = frame.run_info.clone();
        run.info.push(("role", role.to_string()));
        run.info.push(("pair", frame.link.params.pair.clone()));
        run.info.push(("rate_hz", frame.rate_hz.to_string()));
        let (s, r) =
            recorder::start::<B::Row>(frame.record, 1 << 16, run).map_err(CliError::bad_input)?;
        (s, Some(r))
    };
    // READY once the recording files are open too: a bad --record path never follows it.
    let (listen, connect) = frame.link.endpoints_used();
    announce(
        role,
        "READY",
        &serde_json::json!({"listen": listen, "connect": connect,
            "router": frame.link.params.router,
            "pair": frame.link.params.pair, "driver": driver}),
    );
    let rtt = RttCell::default();
    let monitor = Monitor::start(
        role,
        frame.two_port,
        frame.band,
        rtt.clone(),
        (link.peer_presence(), frame.waiting.clone()),
        Duration::from_secs(2),
    );

    let rate = frame.rate_hz;
    let dt = 1.0 / rate;
    let timeout_ns = (frame.stale_timeout_s * 1e9) as u64;
    // `--duration` counts from the body's start of work (the slave: its first engagement).
    let duration_ns = frame.duration_s.map(|d| (d * 1e9) as u64);
    let mut end_ns: Option<u64> = None;
    let lp = frame.link.params.clone();
    let spin_us = match frame.link.role {
        crate::zenoh_link::Role::Master => lp.master_spin_us,
        crate::zenoh_link::Role::Slave => lp.slave_spin_us,
    };
    let stop = shutdown.clone();
    let handle = std::thread::Builder::new()
        .name(format!("{role}-control"))
        .spawn(move || {
            let mut body = body;
            let mut thread = setup_thread(lp.timer_slack_ns, lp.rt_priority);
            if lp.lock_memory {
                // Before the first tick; MCL_FUTURE covers what is mapped later.
                match crate::rt::lock_memory() {
                    Ok(()) => thread.memory_locked = true,
                    Err(e) => {
                        tracing::warn!("link.lock_memory: mlockall refused ({e}); running unlocked")
                    }
                }
            }
            let mut timer = LoopTimer::with_overrun(dt, spin_us, Overrun::for_driver(timing));
            let mut stream = PeerStream::new(rtt);
            let mut failure = None;
            let counting = crate::alloc_count::counting_installed();
            crate::alloc_count::count_this_thread();
            let mut alloc_ticks = 0u64;
            let t0 = monotonic_ns();
            sink.set_origin(t0);
            let faults_before = PageFaults::of_this_thread();
            let mut winding_down = false;
            loop {
                if !winding_down
                    && (stop.requested() || end_ns.is_some_and(|e| monotonic_ns() >= e))
                {
                    if !body.begin_stop() {
                        break;
                    }
                    winding_down = true;
                    stop.winding_down(true);
                }
                if winding_down && stop.forced() {
                    body.stop_cut_short();
                    break;
                }
                let tick = timer.wait();
                let allocs_before = crate::alloc_count::this_thread_allocations();
                let now_ns = monotonic_ns();
                let peer = stream.poll(&mut link);
                let estop = link.receive_estop();
                let mut t = Tick {
                    periods: tick.periods,
                    dt_s: dt * tick.periods as f64,
                    index: tick.index,
                    now_ns,
                    late_ns: now_ns.saturating_sub(tick.deadline_ns),
                    t_s: (now_ns - t0) as f64 * 1e-9,
                    peer,
                    peer_fresh: stream.fresh(now_ns, timeout_ns),
                    estop,
                    stream: &mut stream,
                    link: &mut link,
                    sink: &mut sink,
                    misses: timer.misses,
                };
                let flow = body.tick(&mut t);
                if let (Some(d), None) = (duration_ns, end_ns) {
                    if body.started() {
                        end_ns = Some(now_ns.saturating_add(d));
                    }
                }
                if crate::alloc_count::this_thread_allocations() != allocs_before {
                    alloc_ticks += 1;
                }
                match flow {
                    Ok(Flow::Continue) => {}
                    Ok(Flow::Stop) => break,
                    Err(e) => {
                        failure = Some(e);
                        break;
                    }
                }
            }
            body.release();
            // From here a second SIGINT exits at once (a close that hangs).
            stop.winding_down(false);
            let page_faults = PageFaults::of_this_thread().since(faults_before);
            // The loop's end of the ring goes, so the writer drains what is queued and stops.
            drop(sink);
            let hw = body.hardware();
            let estop_rx = link.estop_counts();
            let (rx, tx) = link.close();
            let report = LoopReport {
                driver: hw.driver,
                rate_hz: rate,
                clock_origin_ns: t0,
                thread,
                loop_timing: timer.summary(),
                skipped_periods: timer.skipped,
                rx,
                tx,
                estop_rx,
                accepted: stream.accepted,
                out_of_order: stream.out_of_order,
                bad_echo: stream.bad_echo,
                hardware_losses: hw.losses,
                missed_readings: hw.missed_readings,
                driver_stats: hw.stats,
                last_rtt_s: Some(stream.rtt_s()).filter(|r| r.is_finite()),
                recording: None,
                allocations: counting.then(|| LoopAllocations {
                    ticks: alloc_ticks,
                    calls: crate::alloc_count::this_thread_allocations(),
                }),
                page_faults,
            };
            (report, body, failure)
        })
        .map_err(|e| CliError::failure(format!("control thread: {e}")))?;
    let joined = handle
        .join()
        .map_err(|_| CliError::failure("the control thread panicked"));
    monitor.stop();
    let (mut report, body, failure) = joined?;
    let mut finished = Ok(());
    if let Some(r) = recorder {
        let rec = r.finish();
        if let Some(e) = &rec.error {
            finished = Err(CliError::failure(format!("recording incomplete: {e}")));
        }
        report.recording = Some(rec);
    }
    let summary = body.finish(report);
    announce(role, "SUMMARY", &summary);
    finished?;
    match failure {
        Some(f) => Err(CliError::failure(format!("hardware: {f}"))),
        None => Ok(summary),
    }
}
