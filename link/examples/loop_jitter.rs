//! The nodes' loop timer alone, to compare with `../shared/tools/loopjit.c` in the same run:
//! same period, same amount of work per tick, lateness percentiles and misses, and the CPU the
//! loop thread used (the price of spinning).
//!
//! Run: `cargo run --release -p teleop-link --example loop_jitter -- PERIOD_US N [SPIN_US] [RT_PRIORITY]`
//! (RT_PRIORITY > 0 asks for SCHED_FIFO, like `chrt -f` for loopjit; the line says if granted.)

use teleop_link::rt::{setup_thread, thread_cpu_ns, LoopTimer};

fn main() {
    let a: Vec<u64> = match std::env::args()
        .skip(1)
        .map(|s| s.parse::<u64>())
        .collect::<Result<_, _>>()
    {
        Ok(a) => a,
        Err(e) => {
            eprintln!("loop_jitter: arguments are PERIOD_US N [SPIN_US] [RT_PRIORITY], whole numbers: {e}");
            std::process::exit(2);
        }
    };
    let (period_us, n) = (
        a.first().copied().unwrap_or(100).max(1),
        a.get(1).copied().unwrap_or(100_000).max(1),
    );
    let spin_us = a.get(2).copied().unwrap_or(20);
    let rt_priority = a.get(3).copied().unwrap_or(0).min(99) as i32;
    let setup = setup_thread(1, rt_priority);
    let mut t = LoopTimer::new(period_us as f64 * 1e-6, spin_us);
    let (cpu0, wall0) = (thread_cpu_ns(), teleop_link::rt::monotonic_ns());
    for _ in 0..n {
        t.wait();
        // The same little work per tick as loopjit.c.
        let mut x = 0.0f64;
        for k in 0..200 {
            x += std::hint::black_box(k as f64 * 0.5);
        }
        std::hint::black_box(x);
    }
    let cpu_pct = 100.0 * (thread_cpu_ns() - cpu0) as f64
        / (teleop_link::rt::monotonic_ns() - wall0).max(1) as f64;
    let s = t.summary();
    println!(
        "teleop LoopTimer period {period_us} us spin {spin_us} us (timer slack {:?} ns): lateness p50 {:.1} p99 {:.1} p99.9 {:.1} max {:.1} us, misses {}/{}",
        setup.timer_slack_ns, s.p50_us, s.p99_us, s.p999_us, s.max_us, s.deadline_misses, s.ticks
    );
    println!(
        "  loop thread CPU {cpu_pct:.1} % of one core; SCHED_FIFO {}",
        match setup.sched_fifo_priority {
            Some(p) => format!("priority {p}"),
            None if rt_priority > 0 => "refused".to_string(),
            None => "off".to_string(),
        }
    );
}
