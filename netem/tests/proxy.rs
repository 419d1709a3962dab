//! In-process integration tests: real TCP/UDP sockets on loopback (port 0),
//! the proxy started through the library API, the HTTP control API.

use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use netem::control::Client;
use netem::{Config, LinkSpec, Netem, Settings};
use serde_json::{json, Value};

// ---------- helpers ----------

/// TCP echo server; each connection echoes until EOF, then half-closes.
fn tcp_echo() -> SocketAddr {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let a = l.local_addr().unwrap();
    thread::spawn(move || {
        for s in l.incoming().flatten() {
            thread::spawn(move || {
                let mut s = s;
                s.set_nodelay(true).unwrap();
                let mut buf = [0u8; 16384];
                loop {
                    match s.read(&mut buf) {
                        Ok(0) | Err(_) => break,
                        Ok(n) => {
                            if s.write_all(&buf[..n]).is_err() {
                                return;
                            }
                        }
                    }
                }
                let _ = s.shutdown(Shutdown::Write);
            });
        }
    });
    a
}

/// TCP server that only counts and stores what it receives.
fn tcp_sink() -> (SocketAddr, Arc<Mutex<Vec<u8>>>) {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let a = l.local_addr().unwrap();
    let got = Arc::new(Mutex::new(Vec::new()));
    let g = got.clone();
    thread::spawn(move || {
        for s in l.incoming().flatten() {
            let g = g.clone();
            thread::spawn(move || {
                let mut s = s;
                let mut buf = [0u8; 16384];
                while let Ok(n @ 1..) = s.read(&mut buf) {
                    g.lock().unwrap().extend_from_slice(&buf[..n]);
                }
            });
        }
    });
    (a, got)
}

fn udp_echo() -> SocketAddr {
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    let a = s.local_addr().unwrap();
    thread::spawn(move || {
        let mut buf = [0u8; 2048];
        while let Ok((n, from)) = s.recv_from(&mut buf) {
            let _ = s.send_to(&buf[..n], from);
        }
    });
    a
}

fn udp_sink() -> (SocketAddr, Arc<Mutex<Vec<Vec<u8>>>>) {
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    let a = s.local_addr().unwrap();
    let got = Arc::new(Mutex::new(Vec::new()));
    let g = got.clone();
    thread::spawn(move || {
        let mut buf = [0u8; 2048];
        while let Ok(n) = s.recv(&mut buf) {
            g.lock().unwrap().push(buf[..n].to_vec());
        }
    });
    (a, got)
}

fn proxy(proto: &str, upstream: SocketAddr, settings: Value, control: bool) -> Netem {
    let spec = LinkSpec::parse(&format!("{proto}/127.0.0.1:0={proto}/{upstream}"), "t").unwrap();
    let mut cfg = Config::new(vec![spec]);
    cfg.settings = Settings::default().patched(&settings).unwrap();
    cfg.seed = Some(1);
    if control {
        cfg.control = Some("127.0.0.1:0".parse().unwrap());
    }
    netem::start(cfg).unwrap()
}

/// The tests measure delays and rates: run one at a time, so on a 2-core machine they measure
/// netem and not each other. The upper bounds on medians hold for a test alone; the lower
/// ("never early") bounds hold always.
fn serial() -> std::sync::MutexGuard<'static, ()> {
    static ONE: Mutex<()> = Mutex::new(());
    ONE.lock().unwrap_or_else(|e| e.into_inner())
}

fn median(v: Vec<f64>) -> f64 {
    teleop_common::histogram::median(v).expect("samples")
}

/// Round trips of a 16-byte message over an open TCP connection, ms.
fn tcp_rtts(c: &mut TcpStream, n: usize) -> Vec<f64> {
    let mut buf = [0u8; 16];
    (0..n)
        .map(|i| {
            let t = Instant::now();
            c.write_all(&[i as u8; 16]).unwrap();
            c.read_exact(&mut buf).unwrap();
            assert_eq!(buf, [i as u8; 16]);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect()
}

/// Deterministic pseudo-random bytes.
fn bytes(n: usize, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect()
}

fn wait_for(mut cond: impl FnMut() -> bool, timeout: Duration) -> bool {
    let t = Instant::now();
    while t.elapsed() < timeout {
        if cond() {
            return true;
        }
        thread::sleep(Duration::from_millis(5));
    }
    cond()
}

// ---------- TCP ----------

#[test]
fn tcp_round_trip_is_up_plus_down_delay() {
    let _serial = serial();
    let p = proxy(
        "tcp",
        tcp_echo(),
        json!({"up": {"delay_ms": 5}, "down": {"delay_ms": 3}}),
        false,
    );
    let mut c = TcpStream::connect(p.listen_addr(0)).unwrap();
    c.set_nodelay(true).unwrap();
    let rtts = tcp_rtts(&mut c, 25);
    // Never early; median within 2 ms of 8 ms (loaded 2-core CI box).
    assert!(rtts.iter().all(|&r| r >= 8.0), "{rtts:?}");
    let m = median(rtts);
    assert!(m < 10.0, "median RTT {m} ms");
    let st = p.stats();
    let up = &st.links[0].up;
    assert_eq!(up.packets_out, 25);
    assert!(
        up.delay_us.p50 >= 5000.0 && up.delay_us.p50 < 6500.0,
        "{up:?}"
    );
    assert_eq!(st.links[0].connections_active, 1);
}

#[test]
fn tcp_bytes_identical_and_in_order_under_jitter_then_half_close() {
    let _serial = serial();
    let s = json!({"both": {"delay_ms": 2, "jitter_ms": 2, "jitter_dist": "normal"}});
    let p = proxy("tcp", tcp_echo(), s, false);
    let c = TcpStream::connect(p.listen_addr(0)).unwrap();
    let data = bytes(1 << 20, 3);
    let mut w = c.try_clone().unwrap();
    let d2 = data.clone();
    let writer = thread::spawn(move || {
        // Uneven write sizes so chunk boundaries vary.
        let mut off = 0;
        let mut k = 1usize;
        while off < d2.len() {
            let n = (k * 7919 % 30_000 + 1).min(d2.len() - off);
            w.write_all(&d2[off..off + n]).unwrap();
            off += n;
            k += 1;
        }
        // Half-close: the echo server sees EOF only after all bytes.
        w.shutdown(Shutdown::Write).unwrap();
    });
    let mut got = Vec::new();
    let mut r = c;
    r.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    r.read_to_end(&mut got).unwrap(); // returns once the echo's FIN came through
    writer.join().unwrap();
    assert_eq!(got.len(), data.len());
    assert!(got == data, "bytes differ or are out of order");
    let st = p.stats();
    assert!(st.links[0].up.delay_us.max >= 2000.0);
    assert!(wait_for(
        || p.stats().links[0].connections_active == 0,
        Duration::from_secs(2)
    ));
}

#[test]
fn tcp_partition_stalls_then_heals_with_all_bytes() {
    let _serial = serial();
    let p = proxy("tcp", tcp_echo(), json!({}), false);
    let mut c = TcpStream::connect(p.listen_addr(0)).unwrap();
    tcp_rtts(&mut c, 3);
    p.update(&json!({"both": {"blackhole": true}})).unwrap();
    let data = bytes(200_000, 9);
    let mut w = c.try_clone().unwrap();
    let d2 = data.clone();
    // Writing may block once the kernel buffers fill: that is the stall.
    let writer = thread::spawn(move || w.write_all(&d2).unwrap());
    c.set_read_timeout(Some(Duration::from_millis(300)))
        .unwrap();
    let mut buf = vec![0u8; 65536];
    let e = c.read(&mut buf).unwrap_err();
    assert!(matches!(
        e.kind(),
        ErrorKind::WouldBlock | ErrorKind::TimedOut
    ));
    let st = p.stats().links[0].clone();
    assert_eq!(st.up.bytes_out, 48, "data crossed a partition");
    p.update(&json!({"both": {"blackhole": false}})).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut got = vec![0u8; data.len()];
    c.read_exact(&mut got).unwrap();
    writer.join().unwrap();
    assert!(got == data);
}

#[test]
fn tcp_delay_changes_at_runtime_over_http() {
    let _serial = serial();
    let p = proxy("tcp", tcp_echo(), json!({}), true);
    let api = Client::new(p.control_addr().unwrap().to_string());
    let mut c = TcpStream::connect(p.listen_addr(0)).unwrap();
    c.set_nodelay(true).unwrap();
    let before = median(tcp_rtts(&mut c, 10));
    assert!(before < 2.0, "zero-delay RTT {before} ms");
    api.patch(&json!({"up": {"delay_ms": 15}})).unwrap();
    assert_eq!(api.settings().unwrap().up.delay_ms, 15.0);
    // Same connection, no restart.
    let after = tcp_rtts(&mut c, 10);
    assert!(after.iter().all(|&r| r >= 15.0), "{after:?}");
    assert!(median(after) < 18.0);
}

#[test]
fn tcp_rate_limit_sets_throughput() {
    let _serial = serial();
    let (up, got) = tcp_sink();
    // 1600 kbit/s = 200 kB/s: 100 kB should take ~0.5 s.
    let p = proxy(
        "tcp",
        up,
        json!({"up": {"rate_kbit": 1600, "queue_bytes": 10000}}),
        false,
    );
    let mut c = TcpStream::connect(p.listen_addr(0)).unwrap();
    let data = bytes(100_000, 1);
    let t = Instant::now();
    c.write_all(&data).unwrap();
    assert!(wait_for(
        || got.lock().unwrap().len() == data.len(),
        Duration::from_secs(5)
    ));
    let secs = t.elapsed().as_secs_f64();
    assert!(
        (0.45..0.65).contains(&secs),
        "100 kB took {secs} s at 200 kB/s"
    );
    assert!(*got.lock().unwrap() == data);
}

#[test]
fn tcp_upstream_down_closes_client() {
    let _serial = serial();
    let dead = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap(); // closed now
    let p = proxy("tcp", dead, json!({}), false);
    let mut c = TcpStream::connect(p.listen_addr(0)).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
    let mut b = [0u8; 1];
    match c.read(&mut b) {
        Ok(0) => {}
        Err(e) => assert_ne!(e.kind(), ErrorKind::WouldBlock),
        Ok(n) => panic!("read {n} bytes from nowhere"),
    }
}

#[test]
fn shutdown_does_not_hang_on_a_peer_that_never_reads() {
    let _serial = serial();
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let up = l.local_addr().unwrap();
    // Accepts and holds the connection without reading.
    let holder = thread::spawn(move || l.accept().map(|c| c.0));
    let p = proxy("tcp", up, json!({}), false);
    let c = TcpStream::connect(p.listen_addr(0)).unwrap();
    c.set_write_timeout(Some(Duration::from_millis(500)))
        .unwrap();
    let mut w = c.try_clone().unwrap();
    let writer = thread::spawn(move || {
        let chunk = vec![7u8; 1 << 16];
        // Fills the kernel buffers on both sides of the proxy, then times out.
        while w.write_all(&chunk).is_ok() {}
    });
    thread::sleep(Duration::from_millis(300));
    assert!(p.stats().links[0].up.bytes_in > 0);
    let t = Instant::now();
    p.shutdown();
    assert!(
        t.elapsed() < Duration::from_secs(2),
        "shutdown took {:?}",
        t.elapsed()
    );
    writer.join().unwrap();
    drop(holder);
}

// ---------- UDP ----------

#[test]
fn udp_loss_rate_matches_configured() {
    let _serial = serial();
    let (up, got) = udp_sink();
    let p = proxy("udp", up, json!({"up": {"loss": 0.2}}), false);
    let c = UdpSocket::bind("127.0.0.1:0").unwrap();
    let n = 2000usize;
    for i in 0..n {
        c.send_to(&(i as u32).to_le_bytes(), p.listen_addr(0))
            .unwrap();
        if i % 50 == 49 {
            thread::sleep(Duration::from_millis(1)); // stay under socket buffers
        }
    }
    let st = || p.stats().links[0].up.clone();
    assert!(wait_for(
        || st().packets_in == n as u64,
        Duration::from_secs(3)
    ));
    let lost = st().dropped_loss as f64;
    let sigma = (n as f64 * 0.2 * 0.8).sqrt();
    assert!((lost - 400.0).abs() < 4.5 * sigma, "lost {lost} of {n}");
    let expect = n - lost as usize;
    assert!(wait_for(
        || got.lock().unwrap().len() == expect,
        Duration::from_secs(3)
    ));
    assert_eq!(st().packets_out as usize, expect);
}

#[test]
fn udp_round_trip_delay_and_per_client_mapping() {
    let _serial = serial();
    let p = proxy("udp", udp_echo(), json!({"both": {"delay_ms": 5}}), false);
    let mut rtts = Vec::new();
    for k in 0..2u8 {
        let c = UdpSocket::bind("127.0.0.1:0").unwrap();
        c.connect(p.listen_addr(0)).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        for i in 0..10u8 {
            let t = Instant::now();
            c.send(&[k, i]).unwrap();
            let mut b = [0u8; 8];
            let n = c.recv(&mut b).unwrap();
            assert_eq!(&b[..n], &[k, i], "reply went to the wrong client");
            rtts.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    assert!(rtts.iter().all(|&r| r >= 10.0), "{rtts:?}");
    assert!(median(rtts) < 12.0);
    let st = &p.stats().links[0];
    assert_eq!((st.connections_total, st.connections_active), (2, 2));
}

/// Past `MAX_CONNECTIONS` open at once, a new TCP client is closed at once and a new UDP
/// source's datagrams are dropped, each counted; the clients already served go on.
#[test]
fn clients_past_the_connection_cap_are_refused_and_counted() {
    let _serial = serial();
    const EXTRA: usize = 5;
    let n = netem::MAX_CONNECTIONS;
    let p = proxy("tcp", tcp_echo(), json!({}), false);
    let mut held: Vec<TcpStream> = (0..n)
        .map(|_| {
            let mut c = TcpStream::connect(p.listen_addr(0)).unwrap();
            c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            tcp_rtts(&mut c, 1);
            c
        })
        .collect();
    for _ in 0..EXTRA {
        let mut c = TcpStream::connect(p.listen_addr(0)).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let _ = c.write_all(b"x");
        let mut b = [0u8; 1];
        assert!(
            matches!(c.read(&mut b), Ok(0) | Err(_)),
            "a client past the cap was served"
        );
    }
    let st = &p.stats().links[0];
    assert_eq!(
        (st.connections_active, st.connections_rejected),
        (n as u64, EXTRA as u64)
    );
    assert!(
        tcp_rtts(&mut held[0], 3).len() == 3,
        "a held client was cut off"
    );
    // Once one closes, the next client is served.
    drop(held.pop());
    assert!(wait_for(
        || p.stats().links[0].connections_active < n as u64,
        Duration::from_secs(3)
    ));
    let mut c = TcpStream::connect(p.listen_addr(0)).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    tcp_rtts(&mut c, 1);
    drop(p);

    let p = proxy("udp", udp_echo(), json!({}), false);
    let sockets: Vec<UdpSocket> = (0..n + EXTRA)
        .map(|_| {
            let c = UdpSocket::bind("127.0.0.1:0").unwrap();
            c.connect(p.listen_addr(0)).unwrap();
            c.set_read_timeout(Some(Duration::from_millis(500)))
                .unwrap();
            c
        })
        .collect();
    let answered = sockets
        .iter()
        .filter(|c| {
            c.send(b"ping").unwrap();
            let mut b = [0u8; 8];
            c.recv(&mut b).is_ok()
        })
        .count();
    let st = &p.stats().links[0];
    assert_eq!(answered, n, "{st:?}");
    assert_eq!(
        (st.connections_active, st.connections_rejected),
        (n as u64, EXTRA as u64)
    );
}

#[test]
fn udp_idle_mapping_expires() {
    let _serial = serial();
    let p = proxy("udp", udp_echo(), json!({"udp_idle_timeout_s": 0.3}), false);
    let c = UdpSocket::bind("127.0.0.1:0").unwrap();
    c.send_to(b"x", p.listen_addr(0)).unwrap();
    let active = || p.stats().links[0].connections_active;
    assert!(wait_for(|| active() == 1, Duration::from_secs(1)));
    assert!(
        wait_for(|| active() == 0, Duration::from_secs(2)),
        "mapping never expired"
    );
    c.send_to(b"y", p.listen_addr(0)).unwrap();
    assert!(wait_for(
        || p.stats().links[0].connections_total == 2,
        Duration::from_secs(1)
    ));
}

#[test]
fn udp_duplicate_reorder_and_blackhole() {
    let _serial = serial();
    let (up, got) = udp_sink();
    let p = proxy("udp", up, json!({"up": {"duplicate": 1.0}}), false);
    let c = UdpSocket::bind("127.0.0.1:0").unwrap();
    for i in 0..20u8 {
        c.send_to(&[i], p.listen_addr(0)).unwrap();
    }
    assert!(wait_for(
        || got.lock().unwrap().len() == 40,
        Duration::from_secs(2)
    ));
    assert_eq!(p.stats().links[0].up.duplicated, 20);

    // Half the datagrams skip a 30 ms delay: they arrive before the others.
    got.lock().unwrap().clear();
    p.update(&json!({"up": {"duplicate": 0, "delay_ms": 30, "reorder": 0.5}}))
        .unwrap();
    for i in 0..40u8 {
        c.send_to(&[i], p.listen_addr(0)).unwrap();
    }
    assert!(wait_for(
        || got.lock().unwrap().len() == 40,
        Duration::from_secs(2)
    ));
    let order: Vec<u8> = got.lock().unwrap().iter().map(|d| d[0]).collect();
    assert!(
        order.windows(2).any(|w| w[0] > w[1]),
        "no reordering: {order:?}"
    );
    let reo = p.stats().links[0].up.reordered;
    assert!((5..=35).contains(&reo), "reordered {reo}");

    got.lock().unwrap().clear();
    p.update(&json!({"up": {"delay_ms": 0, "reorder": 0, "blackhole": true}}))
        .unwrap();
    for i in 0..10u8 {
        c.send_to(&[i], p.listen_addr(0)).unwrap();
    }
    assert!(wait_for(
        || p.stats().links[0].up.dropped_blackhole == 10,
        Duration::from_secs(2)
    ));
    thread::sleep(Duration::from_millis(50));
    assert!(got.lock().unwrap().is_empty());
}

// ---------- control API ----------

#[test]
fn http_api_rejects_bad_settings_with_400() {
    let _serial = serial();
    let p = proxy("tcp", tcp_echo(), json!({}), true);
    let url = format!("http://{}", p.control_addr().unwrap());
    let send = |method: minreq::Method, path: &str, body: &str| {
        let r = minreq::Request::new(method, format!("{url}{path}"))
            .with_body(body.to_string())
            .send()
            .unwrap();
        let v: Value = serde_json::from_str(r.as_str().unwrap()).unwrap();
        (r.status_code, v)
    };
    for (body, key) in [
        (r#"{"up": {"delay_ms": -1}}"#, "up.delay_ms"),
        (r#"{"down": {"jitter_dist": "gauss"}}"#, "down.jitter_dist"),
        (r#"{"up": {"dlay_ms": 1}}"#, "dlay_ms"),
        (r#"{"up": {"loss": 0.1}}"#, "up.loss"), // TCP-only proxy
        (r#"{"up": "#, ""),
    ] {
        let (code, v) = send(minreq::Method::Patch, "/settings", body);
        assert_eq!(code, 400, "{body} -> {v}");
        let err = v["error"].as_str().unwrap();
        assert!(err.contains(key), "{body}: {err}");
    }
    assert_eq!(
        p.settings(),
        Settings::default(),
        "a rejected patch changed settings"
    );

    let (code, v) = send(
        minreq::Method::Put,
        "/settings",
        r#"{"down": {"delay_ms": 2.5}}"#,
    );
    assert_eq!(code, 200);
    assert_eq!(v["settings"]["down"]["delay_ms"], 2.5);
    let (code, v) = send(minreq::Method::Get, "/", "");
    assert_eq!(code, 200);
    assert_eq!(v["links"][0]["listen"], format!("tcp/{}", p.listen_addr(0)));
    let (code, _) = send(minreq::Method::Get, "/nope", "");
    assert_eq!(code, 404);
    let (code, v) = send(minreq::Method::Delete, "/settings", "");
    assert_eq!(
        (code, v["settings"]["down"]["delay_ms"].as_f64()),
        (200, Some(0.0))
    );
    let (code, v) = send(minreq::Method::Get, "/stats", "");
    assert_eq!(code, 200);
    assert_eq!(v["links"][0]["up"]["dropped_loss"], 0);
    assert!(v["links"][0]["down"]["delay_us"]["p99"].is_number());
}

#[test]
fn mixed_links_warn_about_udp_only_keys() {
    let _serial = serial();
    let (a, b) = (tcp_echo(), udp_echo());
    let cfg = Config {
        control: Some("127.0.0.1:0".parse().unwrap()),
        ..Config::new(vec![
            LinkSpec::parse(&format!("tcp/127.0.0.1:0=tcp/{a}"), "a").unwrap(),
            LinkSpec::parse(&format!("udp/127.0.0.1:0=udp/{b}"), "b").unwrap(),
        ])
    };
    let p = netem::start(cfg).unwrap();
    let api = Client::new(p.control_addr().unwrap().to_string());
    let w = api.patch(&json!({"down": {"loss": 0.5}})).unwrap();
    assert_eq!(w.len(), 1, "{w:?}");
    assert!(w[0].contains("TCP"));
    let st = api.stats().unwrap();
    assert_eq!(st.links.len(), 2);
    assert_eq!(st.links[1].proto, "udp");
    assert_eq!(p.ready().links[1].name, "b");
    p.shutdown();
}

/// Raw HTTP: sends `req`, returns the status code of the answer (None: closed without one).
fn raw_status(addr: SocketAddr, req: &[u8]) -> Option<u16> {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let _ = s.write_all(req);
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    let text = String::from_utf8_lossy(&out);
    text.strip_prefix("HTTP/1.1 ")?.get(..3)?.parse().ok()
}

/// A client that sends a head announcing a 60 000-byte body, one byte of it, and holds: it
/// does not stall other clients, it is cut off (408, counted) at the deadline, and shutdown
/// does not wait for it. Malformed, oversized and chunked requests are refused and counted;
/// past `MAX_HANDLERS` stuck connections the next one is told 503 at once.
#[test]
fn control_api_is_not_stalled_by_slow_or_hostile_clients() {
    let _serial = serial();
    let p = proxy("tcp", tcp_echo(), json!({}), true);
    let addr = p.control_addr().unwrap();
    let api = Client::new(addr.to_string());
    let stuck = |body: &[u8]| {
        let mut s = TcpStream::connect(addr).unwrap();
        s.write_all(b"PATCH /settings HTTP/1.1\r\nHost: x\r\nContent-Length: 60000\r\n\r\n")
            .unwrap();
        s.write_all(body).unwrap();
        s
    };
    let mut slow = stuck(b"{");
    thread::sleep(Duration::from_millis(100));
    let t = Instant::now();
    api.stats().expect("GET /stats while a client is stuck");
    api.patch(&json!({"up": {"delay_ms": 1}})).unwrap();
    assert!(t.elapsed() < Duration::from_secs(1), "{:?}", t.elapsed());

    assert_eq!(raw_status(addr, b"NONSENSE\r\n\r\n"), Some(400));
    assert_eq!(
        raw_status(addr, b"GET /stats HTTP/1.1\r\nbroken header\r\n\r\n"),
        Some(400)
    );
    assert_eq!(
        raw_status(
            addr,
            b"PATCH /settings HTTP/1.1\r\nContent-Length: 99999999999\r\n\r\n"
        ),
        Some(413)
    );
    assert_eq!(
        raw_status(
            addr,
            b"PATCH /settings HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n"
        ),
        Some(411)
    );
    let mut big = b"GET /stats HTTP/1.1\r\nX: ".to_vec();
    big.extend(std::iter::repeat_n(b'a', netem::control::MAX_HEAD + 10));
    assert_eq!(raw_status(addr, &big), Some(431));
    // Expect: 100-continue is honoured (curl sends it for larger bodies).
    {
        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let body = br#"{"down": {"delay_ms": 2}}"#;
        write!(
            s,
            "PATCH /settings HTTP/1.1\r\nExpect: 100-continue\r\nContent-Length: {}\r\n\r\n",
            body.len()
        )
        .unwrap();
        let mut b = [0u8; 25];
        s.read_exact(&mut b).unwrap();
        assert_eq!(&b, b"HTTP/1.1 100 Continue\r\n\r\n");
        s.write_all(body).unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        assert!(out.starts_with("HTTP/1.1 200"), "{out}");
        assert_eq!(p.settings().down.delay_ms, 2.0);
    }

    // The stuck client is cut off at the deadline with a 408.
    slow.set_read_timeout(Some(netem::control::REQUEST_DEADLINE * 2))
        .unwrap();
    let mut out = Vec::new();
    let _ = slow.read_to_end(&mut out);
    assert!(
        String::from_utf8_lossy(&out).starts_with("HTTP/1.1 408"),
        "{}",
        String::from_utf8_lossy(&out)
    );

    // Fill every handler slot: the next connection is refused at once, not queued.
    let hogs: Vec<TcpStream> = (0..netem::control::MAX_HANDLERS)
        .map(|_| stuck(b""))
        .collect();
    thread::sleep(Duration::from_millis(200));
    let t = Instant::now();
    assert_eq!(raw_status(addr, b"GET /stats HTTP/1.1\r\n\r\n"), Some(503));
    assert!(t.elapsed() < Duration::from_secs(1));

    let c = p.stats().control;
    assert_eq!(c.rejected_malformed, 3, "{c:?}");
    assert_eq!(c.rejected_too_large, 2, "{c:?}");
    assert_eq!(c.rejected_timeout, 1, "{c:?}");
    assert_eq!(c.rejected_busy, 1, "{c:?}");
    assert!(c.requests >= 3, "{c:?}");
    // Shutdown does not wait for the stuck clients.
    let t = Instant::now();
    p.shutdown();
    assert!(t.elapsed() < Duration::from_secs(1), "{:?}", t.elapsed());
    drop(hogs);
}

/// A request refused while its body is still arriving (over the size limit) is answered and
/// not reset: the server closes its side after the answer and reads the rest away, since
/// closing with unread data makes the kernel reset the connection, and a reset can discard
/// the answer on its way (the client then sees ECONNRESET, not the 413).
#[test]
fn a_refused_request_still_gets_its_answer() {
    let _serial = serial();
    let p = proxy("tcp", tcp_echo(), json!({}), true);
    let addr = p.control_addr().unwrap();
    let refused = |head: &[u8]| {
        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        s.write_all(head).unwrap();
        // The body goes on arriving after the answer: 256 KiB in pieces.
        let piece = vec![b'x'; 16 * 1024];
        let mut sent = 0;
        for _ in 0..16 {
            if s.write_all(&piece).is_err() {
                break;
            }
            sent += 1;
            thread::sleep(Duration::from_millis(2));
        }
        // The reset, if any, has arrived by now.
        thread::sleep(Duration::from_millis(100));
        let mut out = Vec::new();
        let r = s.read_to_end(&mut out);
        let err = r.err().map(|e| e.kind());
        (String::from_utf8_lossy(&out).into_owned(), err, sent)
    };
    for round in 0..5 {
        let (out, err, sent) =
            refused(b"PATCH /settings HTTP/1.1\r\nContent-Length: 99999999999\r\n\r\n");
        assert!(
            out.starts_with("HTTP/1.1 413") && err.is_none(),
            "round {round}: {out:?} {err:?}"
        );
        // No reset: the rest of the request could be sent (and was read away).
        assert_eq!(sent, 16, "round {round}: the server reset the connection");
    }
    p.shutdown();
}
