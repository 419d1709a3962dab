//! Round trip of the `udp` hardware driver per control tick at the slave's default rate
//! (10 kHz), against `plant_server` (the reference rig behind `teleop plant serve`), next to
//! the raw loopback UDP round trip of a bare echo, in the same run, alternating blocks.
//!
//! Run: `cargo run --release -p teleop-link --example rig_rtt -- [TICKS_PER_BLOCK] [BLOCKS]`

use std::net::UdpSocket;
use std::time::Duration;

use teleop_common::config::Config;
use teleop_common::driver::{DriverParams, Hardware, SlaveDriver};
use teleop_common::histogram::Histogram;
use teleop_link::plant_server::{serve, PlantRole};
use teleop_link::rt::{monotonic_ns, setup_thread, LoopTimer};
use teleop_link::shutdown::Shutdown;
use teleop_link::udp_driver::UdpSlaveDriver;

fn main() {
    let a: Vec<u64> = std::env::args()
        .skip(1)
        .map(|s| s.parse().expect("numbers"))
        .collect();
    let (ticks, blocks) = (
        a.first().copied().unwrap_or(50_000),
        a.get(1).copied().unwrap_or(3),
    );
    let stop = Shutdown::manual();

    // A bare echo: the floor of any request/response over loopback UDP.
    let echo = UdpSocket::bind("127.0.0.1:0").unwrap();
    let echo_addr = echo.local_addr().unwrap();
    let stop_echo = stop.clone();
    std::thread::spawn(move || {
        setup_thread(1, 0);
        echo.set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let mut b = [0u8; 64];
        while !stop_echo.requested() {
            if let Ok((n, from)) = echo.recv_from(&mut b) {
                let _ = echo.send_to(&b[..n], from);
            }
        }
    });
    // The reference rig.
    let rig = UdpSocket::bind("127.0.0.1:0").unwrap();
    let rig_addr = rig.local_addr().unwrap();
    let stop_rig = stop.clone();
    std::thread::spawn(move || {
        setup_thread(1, 0);
        let role = PlantRole::Slave {
            params: Config::default().sim_slave(),
            contact: true,
            sensor_age_periods: 0,
        };
        let _ = serve(&rig, &role, 1, &stop_rig);
    });

    setup_thread(1, 0);
    let raw = UdpSocket::bind("127.0.0.1:0").unwrap();
    raw.set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let params = DriverParams {
        peer: rig_addr.to_string(),
        bind: "127.0.0.1:0".into(),
        reply_budget_us: 90,
        ..DriverParams::default()
    };
    let mut driver = UdpSlaveDriver::open(&params, (0.0, 100.0), 1e-4).unwrap();
    driver.probe(100).unwrap();
    let mut raw_rtt = Histogram::new(20_000);
    let (mut raw_lost, mut raw_sent) = (0u64, 0u64);
    for b in 0..2 * blocks {
        let mut t = LoopTimer::new(1e-4, 20);
        for k in 0..ticks {
            t.wait();
            if b % 2 == 0 {
                let sent = monotonic_ns();
                raw_sent += 1;
                let _ = raw.send_to(&sent.to_le_bytes(), echo_addr);
                let mut buf = [0u8; 64];
                match raw.recv_from(&mut buf) {
                    Ok((8, _)) if u64::from_le_bytes(buf[..8].try_into().unwrap()) == sent => {
                        raw_rtt.add_ns(monotonic_ns() - sent)
                    }
                    _ => raw_lost += 1,
                }
            } else {
                let _ = driver.write(40.0 + (k % 100) as f64 * 0.01);
                let _ = driver.read(1e-4);
            }
        }
    }
    stop.request();
    let c = driver.counts();
    println!(
        "loopback UDP round trip per 10 kHz tick, {blocks} alternating blocks of {ticks} ticks:"
    );
    println!(
        "  raw echo (bare request/response):            n {}  p50 {:.0} us  p99 {:.0} us  (lost {raw_lost} of {raw_sent})",
        raw_rtt.count(),
        raw_rtt.quantile_us(0.5),
        raw_rtt.quantile_us(0.99)
    );
    println!(
        "  udp driver against the reference rig:         n {}  p50 {:.0} us  p99 {:.0} us  (missing {} of {} within the 90 us budget)",
        c.replies, c.rtt_p50_us, c.rtt_p99_us, c.missing, c.commands
    );
}
