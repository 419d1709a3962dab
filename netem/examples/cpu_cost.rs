//! Measures netem's CPU cost: a UDP echo through the proxy at 1000 messages/s
//! each way, at 0 and 5 ms delay per direction, with the default and a zero spin.
//!
//! `cargo run --release -p netem --example cpu_cost -- [SECS]`
//!
//! CPU time is summed over this process's threads named `netem-*` (the proxy's
//! UDP threads live as long as the link), from /proc/self/task/*/stat.

use std::net::UdpSocket;
use std::thread;
use std::time::{Duration, Instant};

use netem::timing::{self, Clock};
use netem::{Config, LinkSpec};
use serde_json::json;

/// utime + stime of the proxy's threads, in clock ticks.
fn netem_ticks() -> u64 {
    let mut sum = 0;
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else {
        return 0;
    };
    for e in dir.flatten() {
        let p = e.path();
        let comm = std::fs::read_to_string(p.join("comm")).unwrap_or_default();
        if !comm.starts_with("netem-") {
            continue;
        }
        let stat = std::fs::read_to_string(p.join("stat")).unwrap_or_default();
        // Fields after "(comm) ": state is index 0, utime 11, stime 12.
        if let Some(rest) = stat.rsplit_once(") ").map(|x| x.1) {
            let f: Vec<&str> = rest.split_whitespace().collect();
            let get = |i: usize| f.get(i).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
            sum += get(11) + get(12);
        }
    }
    sum
}

fn main() {
    let secs: f64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5.0);
    // SAFETY: sysconf only reads a system constant.
    #[allow(unsafe_code)]
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    println!("| delay each way ms | spin µs | netem CPU % of one core | replies |");
    println!("|---|---|---|---|");
    for (delay, spin) in [(0.0, 50), (5.0, 50), (5.0, 0)] {
        let echo = UdpSocket::bind("127.0.0.1:0").unwrap();
        let ea = echo.local_addr().unwrap();
        thread::spawn(move || {
            let mut b = [0u8; 2048];
            while let Ok((n, from)) = echo.recv_from(&mut b) {
                let _ = echo.send_to(&b[..n], from);
            }
        });
        let mut cfg = Config::new(vec![LinkSpec::parse(
            &format!("udp/127.0.0.1:0=udp/{ea}"),
            "u",
        )
        .unwrap()]);
        cfg.spin = Duration::from_micros(spin);
        let proxy = netem::start(cfg).unwrap();
        proxy.update(&json!({"both": {"delay_ms": delay}})).unwrap();
        let c = UdpSocket::bind("127.0.0.1:0").unwrap();
        c.connect(proxy.listen_addr(0)).unwrap();
        c.set_read_timeout(Some(Duration::from_millis(300)))
            .unwrap();
        let rc = c.try_clone().unwrap();
        let counter = thread::spawn(move || {
            let mut b = [0u8; 64];
            let mut n = 0u64;
            while rc.recv(&mut b).is_ok() {
                n += 1;
            }
            n
        });
        // Prime the UDP mapping so its session thread exists when we sample.
        c.send(&[0u8; 64]).unwrap();
        thread::sleep(Duration::from_millis(50));
        let clock = Clock::new();
        let n = (secs * 1000.0) as u64;
        let t0 = netem_ticks();
        let start = Instant::now();
        let base = clock.now();
        for i in 0..n {
            timing::sleep_until(&clock, base + i * 1_000_000, Duration::ZERO);
            let _ = c.send(&[0u8; 64]);
        }
        thread::sleep(Duration::from_millis(20 + 2 * delay as u64));
        let used = (netem_ticks() - t0) as f64 / hz;
        let el = start.elapsed().as_secs_f64();
        let replies = counter.join().unwrap();
        println!(
            "| {delay} | {spin} | {:.1} | {replies} |",
            100.0 * used / el
        );
        proxy.shutdown();
    }
}
