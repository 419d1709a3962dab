//! One-way latency of a state message between two processes on loopback, without netem: the
//! teleop link (control loop → ring → publisher thread → Zenoh → subscriber → inbox → loop;
//! the echoing side is a 10 kHz loop publishing every tenth tick, as the slave node does)
//! next to a plain Zenoh publisher/subscriber pair (put from the timer loop, echo from the
//! callback), in the same run, alternating blocks. One-way = round trip / 2, with the echoing
//! side's hold time subtracted (the link's stamps do that; the plain pair echoes at once).
//!
//! With `--secure`, a third arm in the same run: the teleop link over QUIC with the pair's
//! certificates (the secure link), next to the same link over TCP — the cost of TLS.
//!
//! Another arm is plain Zenoh echoed the way the link echoes (from a 10 kHz loop every tenth
//! tick, the hold subtracted, put from the loop thread): the fair reference for the link.
//!
//! `--publisher-spin-us N` sets both link ends' `link.publisher_spin_us` (default: the
//! config's; 0 = the publisher thread parks and the loop wakes it).
//!
//! With `--router`, another arm in the same run: the teleop link through a Zenoh router (a third
//! process, as `teleop router`), both ends Zenoh clients of it — the cost of the router hop.
//!
//! Run: `cargo run --release -p teleop-link --example latency -- [SECONDS_PER_BLOCK] [BLOCKS] [--secure] [--router] [--publisher-spin-us N]`

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use teleop_common::config::LinkParams;
use teleop_common::histogram::quantile;
use teleop_common::protocol::{MasterToSlave, SlaveToMaster};
use teleop_link::rt::{monotonic_ns, setup_thread, LoopTimer};
use teleop_link::stamp::Stamper;
use teleop_link::zenoh_link::{zenoh_config, Link, LinkSpec, Role};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

/// `--publisher-spin-us N` from the command line (the child gets it through the environment).
fn publisher_spin_us() -> u64 {
    let args: Vec<String> = std::env::args().collect();
    let from_args = args
        .iter()
        .position(|a| a == "--publisher-spin-us")
        .and_then(|i| args.get(i + 1))
        .cloned();
    match from_args.or_else(|| std::env::var("LATENCY_PUBLISHER_SPIN_US").ok()) {
        Some(v) => v.parse().unwrap_or_else(|_| {
            eprintln!("latency: --publisher-spin-us {v}: a whole number of µs");
            std::process::exit(2)
        }),
        None => LinkParams::default().publisher_spin_us,
    }
}

fn spec(role: Role, port: u16) -> LinkSpec {
    spec_over(role, &format!("tcp/127.0.0.1:{port}"), "latency", "")
}

/// A link spec on endpoint `ep` (the slave listens, the master connects), pair `pair`, with
/// the certificate folder `certs` ("" for none).
fn spec_over(role: Role, ep: &str, pair: &str, certs: &str) -> LinkSpec {
    let ep = ep.to_string();
    let mut params = LinkParams {
        pair: pair.into(),
        publisher_spin_us: publisher_spin_us(),
        ..LinkParams::default()
    };
    params.security.dir = certs.into();
    match role {
        Role::Slave => LinkSpec {
            role,
            params,
            listen: vec![ep],
            connect: vec![],
            peer_timeout_s: 0.25,
        },
        Role::Master => LinkSpec {
            role,
            params,
            listen: vec![],
            connect: vec![ep],
            peer_timeout_s: 0.25,
        },
    }
}

/// A link spec through the router on `port` (both ends Zenoh clients of it).
fn routed_spec(role: Role, port: u16) -> LinkSpec {
    let mut s = spec_over(role, "tcp/127.0.0.1:1", "latency-routed", "");
    s.params.router = vec![format!("tcp/127.0.0.1:{port}")];
    s
}

/// The router process: a Zenoh router on `port` until killed.
fn router(port: u16) {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"router\"").unwrap();
    c.insert_json5("listen/endpoints", &format!("[\"tcp/127.0.0.1:{port}\"]"))
        .unwrap();
    for key in ["scouting/multicast/enabled", "scouting/gossip/enabled"] {
        c.insert_json5(key, "false").unwrap();
    }
    let _session = zenoh::open(c).wait().expect("router");
    println!("CHILD READY");
    std::thread::sleep(Duration::from_secs(3600));
}

fn percentile(v: &[f64], q: f64) -> f64 {
    quantile(v.iter().copied(), q).unwrap_or(f64::NAN)
}

/// The echoing process: a link slave (and one over QUIC when `secure` names the certificate
/// folder and port, and one through the router on `routed`) and a plain Zenoh echo.
fn child(port: u16, secure: Option<(String, u16)>, routed: Option<u16>) {
    setup_thread(1, 0);
    let mut link: Link<SlaveToMaster, MasterToSlave> =
        Link::open(&spec(Role::Slave, port)).expect("link");
    let mut quic: Option<Link<SlaveToMaster, MasterToSlave>> = secure.map(|(dir, qport)| {
        let ep = format!("quic/127.0.0.1:{qport}");
        Link::open(&spec_over(Role::Slave, &ep, "latency-quic", &dir)).expect("quic link")
    });
    let mut via_router: Option<Link<SlaveToMaster, MasterToSlave>> =
        routed.map(|rport| Link::open(&routed_spec(Role::Slave, rport)).expect("routed link"));
    // The plain pair shares the session configuration but uses its own keys.
    let session = zenoh::open(zenoh_config(&spec(Role::Slave, port + 1)).unwrap())
        .wait()
        .unwrap();
    let pong = session
        .declare_publisher("bench/pong")
        .priority(Priority::RealTime)
        .express(true)
        .congestion_control(CongestionControl::Drop)
        .wait()
        .unwrap();
    let _sub = session
        .declare_subscriber("bench/ping")
        .callback(move |s| {
            let _ = pong.put(s.payload().to_bytes().to_vec()).wait();
        })
        .wait()
        .unwrap();
    // The plain pair again, echoed the way the link is: from the 10 kHz loop every tenth tick,
    // put from the loop thread, with the hold subtracted (payload: sent ns, hold ns).
    let pong2 = session
        .declare_publisher("bench/pong2")
        .priority(Priority::RealTime)
        .express(true)
        .congestion_control(CongestionControl::Drop)
        .wait()
        .unwrap();
    let slot: Arc<Mutex<Option<(u64, u64)>>> = Arc::new(Mutex::new(None));
    let slot2 = Arc::clone(&slot);
    let _sub2 = session
        .declare_subscriber("bench/ping2")
        .callback(move |s| {
            let b = s.payload().to_bytes();
            if b.len() == 8 {
                let sent = u64::from_le_bytes(b[..8].try_into().unwrap());
                *slot2.lock().unwrap() = Some((sent, monotonic_ns()));
            }
        })
        .wait()
        .unwrap();
    println!("CHILD READY");
    let mut timer = LoopTimer::new(1e-4, 20);
    let (mut stamper, mut quic_stamper) = (Stamper::default(), Stamper::default());
    let mut routed_stamper = Stamper::default();
    let start = Instant::now();
    // As the slave node does: a 10 kHz loop publishing every tenth tick (1 kHz), each message
    // echoing the newest one received; the stamps subtract how long it was held.
    let (mut heard, mut heard_quic) = (false, false);
    for tick in 0u64.. {
        if start.elapsed() > Duration::from_secs(3600) {
            break;
        }
        timer.wait();
        if let Some(r) = link.receive() {
            stamper.received(&r.msg.stamp, r.rx_ns);
            if r.msg.theta_rad < 0.0 {
                break;
            }
            heard = true;
        }
        if let Some(q) = quic.as_mut() {
            if let Some(r) = q.receive() {
                quic_stamper.received(&r.msg.stamp, r.rx_ns);
                heard_quic = true;
            }
        }
        if tick % 10 == 0 {
            if let Some((sent, rx)) = slot.lock().unwrap().take() {
                let mut b = sent.to_le_bytes().to_vec();
                b.extend_from_slice(&(monotonic_ns() - rx).to_le_bytes());
                let _ = pong2.put(b).wait();
            }
            if heard {
                link.send(SlaveToMaster::new(stamper.next(monotonic_ns())));
            }
            if let (Some(q), true) = (quic.as_mut(), heard_quic) {
                q.send(SlaveToMaster::new(quic_stamper.next(monotonic_ns())));
            }
        }
        if let Some(q) = via_router.as_mut() {
            if let Some(r) = q.receive() {
                routed_stamper.received(&r.msg.stamp, r.rx_ns);
                q.send(SlaveToMaster::new(routed_stamper.next(monotonic_ns())));
            }
        }
    }
    link.close();
    for q in [quic, via_router].into_iter().flatten() {
        q.close();
    }
}

/// The arms of a run, alternating block by block.
#[derive(Clone, Copy, PartialEq)]
enum Arm {
    Plain,
    Link,
    /// Plain Zenoh echoed from the child's loop, as the link echoes.
    PlainFromLoop,
    Quic,
    Routed,
}

/// `--name VALUE…` in `args`: the `n` values after the flag.
fn flag_values(args: &[String], name: &str, n: usize) -> Option<Vec<String>> {
    let i = args.iter().position(|a| a == name)?;
    Some(args[i + 1..i + 1 + n].to_vec())
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("child") {
        let secure =
            flag_values(&args, "--secure", 2).map(|v| (v[0].clone(), v[1].parse().unwrap()));
        let routed = flag_values(&args, "--router", 1).map(|v| v[0].parse().unwrap());
        child(args[2].parse().unwrap(), secure, routed);
        return;
    }
    if args.get(1).map(String::as_str) == Some("router") {
        router(args[2].parse().unwrap());
        return;
    }
    let secure = args.iter().any(|a| a == "--secure");
    let spin = publisher_spin_us();
    let routed = args.iter().any(|a| a == "--router");
    let numbers: Vec<&String> = args[1..]
        .iter()
        .enumerate()
        .filter(|(i, a)| !a.starts_with("--") && args[*i] != "--publisher-spin-us")
        .map(|(_, a)| a)
        .collect();
    let secs: f64 = numbers.first().and_then(|s| s.parse().ok()).unwrap_or(5.0);
    let blocks: usize = numbers.get(1).and_then(|s| s.parse().ok()).unwrap_or(3);
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    // The secure arm: a pair's certificates in a temporary folder, and a UDP port for QUIC.
    let certs = tempfile::tempdir().unwrap();
    let qport = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let certs_dir = certs.path().display().to_string();
    let mut child_args = vec!["child".to_string(), port.to_string()];
    if secure {
        let pair = teleop_link::security::generate("latency-quic", &[], 1).unwrap();
        teleop_link::security::write(certs.path(), &pair, true).unwrap();
        child_args.extend(["--secure".into(), certs_dir.clone(), qport.to_string()]);
    }
    let spawn = |args: &[String]| {
        let mut kid = std::process::Command::new(std::env::current_exe().unwrap())
            .args(args)
            .env("LATENCY_PUBLISHER_SPIN_US", spin.to_string())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        use std::io::BufRead;
        let out = kid.stdout.take().unwrap();
        let mut lines = std::io::BufReader::new(out).lines();
        while let Some(Ok(l)) = lines.next() {
            if l == "CHILD READY" {
                break;
            }
        }
        kid
    };
    // The router hop's arm: a router process both ends reach as Zenoh clients.
    let rport = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut router_kid = routed.then(|| spawn(&["router".to_string(), rport.to_string()]));
    if routed {
        child_args.extend(["--router".into(), rport.to_string()]);
    }
    let mut kid = spawn(&child_args);
    setup_thread(1, 0);
    let mut link: Link<MasterToSlave, SlaveToMaster> =
        Link::open(&spec(Role::Master, port)).expect("link");
    let mut quic: Option<Link<MasterToSlave, SlaveToMaster>> = secure.then(|| {
        let ep = format!("quic/127.0.0.1:{qport}");
        Link::open(&spec_over(Role::Master, &ep, "latency-quic", &certs_dir)).expect("quic link")
    });
    let mut via_router: Option<Link<MasterToSlave, SlaveToMaster>> =
        routed.then(|| Link::open(&routed_spec(Role::Master, rport)).expect("routed link"));
    let session = zenoh::open(zenoh_config(&spec(Role::Master, port + 1)).unwrap())
        .wait()
        .unwrap();
    let ping = session
        .declare_publisher("bench/ping")
        .priority(Priority::RealTime)
        .express(true)
        .congestion_control(CongestionControl::Drop)
        .wait()
        .unwrap();
    let plain: Arc<Mutex<Vec<f64>>> = Arc::new(Mutex::new(vec![]));
    let plain2 = Arc::clone(&plain);
    let _sub = session
        .declare_subscriber("bench/pong")
        .callback(move |s| {
            let b = s.payload().to_bytes();
            if b.len() == 8 {
                let sent = u64::from_le_bytes(b[..8].try_into().unwrap());
                plain2
                    .lock()
                    .unwrap()
                    .push((monotonic_ns() - sent) as f64 / 2e3);
            }
        })
        .wait()
        .unwrap();
    let ping2 = session
        .declare_publisher("bench/ping2")
        .priority(Priority::RealTime)
        .express(true)
        .congestion_control(CongestionControl::Drop)
        .wait()
        .unwrap();
    let looped: Arc<Mutex<Vec<f64>>> = Arc::new(Mutex::new(vec![]));
    let looped2 = Arc::clone(&looped);
    let _sub2 = session
        .declare_subscriber("bench/pong2")
        .callback(move |s| {
            let b = s.payload().to_bytes();
            if b.len() == 16 {
                let sent = u64::from_le_bytes(b[..8].try_into().unwrap());
                let hold = u64::from_le_bytes(b[8..].try_into().unwrap());
                let rtt = monotonic_ns().saturating_sub(sent).saturating_sub(hold);
                looped2.lock().unwrap().push(rtt as f64 / 2e3);
            }
        })
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_secs(2));
    let (mut ours, mut ours_quic, mut ours_routed) = (vec![], vec![], vec![]);
    let (mut stamper, mut quic_stamper) = (Stamper::default(), Stamper::default());
    let mut routed_stamper = Stamper::default();
    let ticks = (secs * 1000.0) as usize;
    let mut arms = vec![Arm::Plain, Arm::Link, Arm::PlainFromLoop];
    if secure {
        arms.push(Arm::Quic);
    }
    if routed {
        arms.push(Arm::Routed);
    }
    for b in 0..arms.len() * blocks {
        let mut timer = LoopTimer::new(1e-3, 20);
        for k in 0..ticks + 200 {
            timer.wait();
            let now = monotonic_ns();
            let (l, st, out) = match arms[b % arms.len()] {
                Arm::Plain => {
                    if k > 200 {
                        let _ = ping.put(now.to_le_bytes().to_vec()).wait();
                    }
                    continue;
                }
                Arm::Link => (&mut link, &mut stamper, &mut ours),
                Arm::PlainFromLoop => {
                    if k > 200 {
                        let _ = ping2.put(now.to_le_bytes().to_vec()).wait();
                    }
                    continue;
                }
                Arm::Quic => match quic.as_mut() {
                    Some(q) => (q, &mut quic_stamper, &mut ours_quic),
                    None => continue,
                },
                Arm::Routed => match via_router.as_mut() {
                    Some(q) => (q, &mut routed_stamper, &mut ours_routed),
                    None => continue,
                },
            };
            if let Some(r) = l.receive() {
                st.received(&r.msg.stamp, r.rx_ns);
                if k > 200 {
                    if let Some(rtt) = st.rtt_ns() {
                        out.push(rtt as f64 / 2e3);
                    }
                }
            }
            let mut m = MasterToSlave::new(st.next(now));
            m.theta_rad = 1.0;
            l.send(m);
        }
        std::thread::sleep(Duration::from_millis(300));
    }
    let mut stop = MasterToSlave::new(stamper.next(monotonic_ns()));
    stop.theta_rad = -1.0;
    link.send(stop);
    std::thread::sleep(Duration::from_millis(200));
    let (_, tx) = link.close();
    for q in [quic, via_router].into_iter().flatten() {
        q.close();
    }
    let _ = kid.wait();
    if let Some(r) = router_kid.as_mut() {
        let _ = r.kill();
        let _ = r.wait();
    }
    let plain = plain.lock().unwrap().clone();
    println!(
        "one-way latency on loopback, two processes, TCP, 1 kHz, {blocks} alternating blocks of {secs} s each:"
    );
    println!(
        "  plain zenoh pub/sub (put from the loop, echo in the callback): n {}  p50 {:.1} us  p99 {:.1} us",
        plain.len(),
        percentile(&plain, 0.5),
        percentile(&plain, 0.99)
    );
    println!(
        "  teleop link (loop → ring → publisher thread → zenoh → inbox → loop): n {}  p50 {:.1} us  p99 {:.1} us  (publisher spin {spin} us)",
        ours.len(),
        percentile(&ours, 0.5),
        percentile(&ours, 0.99)
    );
    let looped = looped.lock().unwrap().clone();
    println!(
        "  plain zenoh, echoed as the link is (from a 10 kHz loop every tenth tick, hold subtracted): n {}  p50 {:.1} us  p99 {:.1} us",
        looped.len(),
        percentile(&looped, 0.5),
        percentile(&looped, 0.99)
    );
    if let (Some(h), Some(p)) = (tx.handoff, tx.put) {
        println!(
            "  of which the sending side's loop → publisher thread hand-off p50 {:.0} p99 {:.0} us, zenoh put p50 {:.0} p99 {:.0} us (1 us bins)",
            h.p50_us, h.p99_us, p.p50_us, p.p99_us
        );
    }
    if secure {
        println!(
            "  teleop link over QUIC with mTLS (the secure link, same path): n {}  p50 {:.1} us  p99 {:.1} us",
            ours_quic.len(),
            percentile(&ours_quic, 0.5),
            percentile(&ours_quic, 0.99)
        );
    }
    if routed {
        println!(
            "  teleop link through a zenoh router (both ends its clients, same path + one hop): n {}  p50 {:.1} us  p99 {:.1} us",
            ours_routed.len(),
            percentile(&ours_routed, 0.5),
            percentile(&ours_routed, 0.99)
        );
    }
}
