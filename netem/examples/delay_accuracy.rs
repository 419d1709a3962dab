//! Measures netem's delay accuracy: 1000 small messages/s one way over UDP
//! and TCP, directly and through the proxy at 0, 5 and 100 ms delay.
//!
//! `cargo run --release -p netem --example delay_accuracy -- [SECS] [RATE_HZ] [--rt] [--spin-us=N]`
//!
//! `--rt` runs netem's release threads (and this program's sender and
//! receiver threads) with SCHED_FIFO priority, as `netem --rt-priority` does.
//!
//! Sender, proxy and receiver share one process and one monotonic clock, so
//! one-way latency is measured exactly (no RTT/2). "err" = |one-way − configured
//! delay|; it includes the loopback transport time (see the direct rows).

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::thread;
use std::time::Duration;

use netem::timing::{self, Clock, Nanos};
use netem::{Config, LinkSpec};
use serde_json::json;
use teleop_common::histogram::quantile;

const MSG: usize = 64;

fn pct(v: &[f64], p: f64) -> f64 {
    quantile(v.iter().copied(), p).unwrap_or(f64::NAN)
}

fn encode(seq: u64, t: Nanos) -> [u8; MSG] {
    let mut m = [0u8; MSG];
    m[..8].copy_from_slice(&seq.to_le_bytes());
    m[8..16].copy_from_slice(&t.to_le_bytes());
    m
}

fn sent_at(m: &[u8]) -> Nanos {
    let mut b = [0u8; 8];
    b.copy_from_slice(&m[8..16]);
    Nanos::from_le_bytes(b)
}

/// Real-time priority for measurement threads, if `--rt` was given.
static RT: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

fn maybe_rt() {
    if RT.load(std::sync::atomic::Ordering::Relaxed) {
        if let Err(e) = timing::set_thread_realtime(10) {
            eprintln!("warning: no real-time priority: {e}");
        }
    }
}

/// Paces `n` sends at `hz` with precise sleeps; `send` gets (seq, now).
fn pace(clock: &Clock, n: u64, hz: f64, mut send: impl FnMut(u64, Nanos)) {
    timing::set_thread_timer_slack_min();
    maybe_rt();
    let period = (1e9 / hz) as Nanos;
    let start = clock.now() + 1_000_000;
    for i in 0..n {
        // No spin: the send timestamp is taken after waking, so pacing
        // jitter does not bias the result, and the rig leaves the CPU to netem.
        timing::sleep_until(clock, start + i * period, Duration::ZERO);
        send(i, clock.now());
    }
}

/// One-way latencies (µs) of UDP messages sent to `target`, received by `sink`.
fn run_udp(clock: Clock, sink: &UdpSocket, target: SocketAddr, n: u64, hz: f64) -> Vec<f64> {
    let rx = sink.try_clone().unwrap();
    rx.set_read_timeout(Some(Duration::from_millis(500)))
        .unwrap();
    let recv = thread::spawn(move || {
        maybe_rt();
        let mut out = Vec::new();
        let mut buf = [0u8; 2048];
        while let Ok(k) = rx.recv(&mut buf) {
            let t = clock.now();
            if k == MSG {
                out.push((t - sent_at(&buf)) as f64 / 1e3);
            }
            if out.len() as u64 == n {
                break;
            }
        }
        out
    });
    let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
    pace(&clock, n, hz, |i, t| {
        let _ = tx.send_to(&encode(i, t), target);
    });
    recv.join().unwrap()
}

/// One-way latencies (µs) of TCP messages sent to `target`, accepted on `sink`.
fn run_tcp(clock: Clock, sink: &TcpListener, target: SocketAddr, n: u64, hz: f64) -> Vec<f64> {
    let l = sink.try_clone().unwrap();
    let recv = thread::spawn(move || {
        maybe_rt();
        let (mut s, _) = l.accept().unwrap();
        s.set_nodelay(true).unwrap();
        let mut out = Vec::new();
        let mut buf = [0u8; MSG];
        for _ in 0..n {
            if s.read_exact(&mut buf).is_err() {
                break;
            }
            out.push((clock.now() - sent_at(&buf)) as f64 / 1e3);
        }
        out
    });
    let mut tx = TcpStream::connect(target).unwrap();
    tx.set_nodelay(true).unwrap();
    pace(&clock, n, hz, |i, t| {
        let _ = tx.write_all(&encode(i, t));
    });
    let out = recv.join().unwrap();
    drop(tx);
    out
}

fn main() {
    let mut args: Vec<String> = std::env::args().collect();
    let rt = args.iter().any(|a| a == "--rt");
    let spin_us: Option<u64> = args
        .iter()
        .find_map(|a| a.strip_prefix("--spin-us=").and_then(|v| v.parse().ok()));
    args.retain(|a| a != "--rt" && !a.starts_with("--spin-us="));
    RT.store(rt, std::sync::atomic::Ordering::Relaxed);
    let secs: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(5.0);
    let hz: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1000.0);
    let n = (secs * hz) as u64;
    let warmup = (hz * 0.2) as usize; // drop the first 200 ms

    let udp_sink = UdpSocket::bind("127.0.0.1:0").unwrap();
    let tcp_sink = TcpListener::bind("127.0.0.1:0").unwrap();
    let links = vec![
        LinkSpec::parse(
            &format!("u@udp/127.0.0.1:0=udp/{}", udp_sink.local_addr().unwrap()),
            "u",
        )
        .unwrap(),
        LinkSpec::parse(
            &format!("t@tcp/127.0.0.1:0=tcp/{}", tcp_sink.local_addr().unwrap()),
            "t",
        )
        .unwrap(),
    ];
    let mut cfg = Config::new(links);
    cfg.seed = Some(1);
    cfg.rt_priority = rt.then_some(20);
    if let Some(us) = spin_us {
        cfg.spin = Duration::from_micros(us);
    }
    let cfg_spin_us = cfg.spin.as_micros();
    let proxy = netem::start(cfg).unwrap();
    // The example's clock and the proxy's differ in origin only; both monotonic.
    let clock = Clock::new();

    println!(
        "# netem delay accuracy: {n} messages of {MSG} B at {hz} Hz per row, one way, spin {} µs{}",
        cfg_spin_us,
        if rt { ", real-time priority" } else { "" }
    );
    println!(
        "| proto | path | delay ms | one-way p50 µs | one-way p99 µs | err p50 µs | err p99 µs | netem achieved p50/p99 µs | netem sched-err p99 µs | lost |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for proto in ["udp", "tcp"] {
        for (path, delay) in [
            ("direct", 0.0),
            ("netem", 0.0),
            ("netem", 5.0),
            ("netem", 100.0),
        ] {
            let (link, sink_addr) = if proto == "udp" {
                (0, udp_sink.local_addr().unwrap())
            } else {
                (1, tcp_sink.local_addr().unwrap())
            };
            let target = if path == "direct" {
                sink_addr
            } else {
                proxy.listen_addr(link)
            };
            proxy.update(&json!({"up": {"delay_ms": delay}})).unwrap();
            proxy.reset_stats();
            let mut lat = if proto == "udp" {
                run_udp(clock, &udp_sink, target, n, hz)
            } else {
                run_tcp(clock, &tcp_sink, target, n, hz)
            };
            let lost = n as usize - lat.len();
            let lat_w: Vec<f64> = lat.drain(warmup.min(lat.len())..).collect();
            let l = lat_w.clone();
            let err: Vec<f64> = lat_w.iter().map(|x| (x - delay * 1e3).abs()).collect();
            let st = &proxy.stats().links[link].up;
            let netem_cols = if path == "direct" {
                ("-".to_string(), "-".to_string())
            } else {
                (
                    format!("{:.0} / {:.0}", st.delay_us.p50, st.delay_us.p99),
                    format!("{:.0}", st.sched_error_us.p99),
                )
            };
            println!(
                "| {proto} | {path} | {delay} | {:.0} | {:.0} | {:.0} | {:.0} | {} | {} | {lost} |",
                pct(&l, 0.5),
                pct(&l, 0.99),
                pct(&err, 0.5),
                pct(&err, 0.99),
                netem_cols.0,
                netem_cols.1,
            );
        }
    }
    proxy.shutdown();
}
