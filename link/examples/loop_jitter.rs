//! The nodes' loop timer alone, to compare with `../shared/tools/loopjit.c` in the same run:
//! same period, same amount of work per tick, lateness percentiles and misses.
//!
//! Run: `cargo run --release -p teleop-link --example loop_jitter -- PERIOD_US N [SPIN_US]`

use teleop_link::rt::{setup_thread, LoopTimer};

fn main() {
    let a: Vec<u64> = std::env::args()
        .skip(1)
        .map(|s| s.parse().expect("numbers"))
        .collect();
    let (period_us, n) = (
        a.first().copied().unwrap_or(100),
        a.get(1).copied().unwrap_or(100_000),
    );
    let spin_us = a.get(2).copied().unwrap_or(20);
    let setup = setup_thread(1, 0);
    let mut t = LoopTimer::new(period_us as f64 * 1e-6, spin_us);
    for _ in 0..n {
        t.wait();
        // The same little work per tick as loopjit.c.
        let mut x = 0.0f64;
        for k in 0..200 {
            x += std::hint::black_box(k as f64 * 0.5);
        }
        std::hint::black_box(x);
    }
    let s = t.summary();
    println!(
        "teleop LoopTimer period {period_us} us spin {spin_us} us (timer slack {:?} ns): lateness p50 {:.1} p99 {:.1} p99.9 {:.1} max {:.1} us, misses {}/{}",
        setup.timer_slack_ns, s.p50_us, s.p99_us, s.p999_us, s.max_us, s.deadline_misses, s.ticks
    );
}
