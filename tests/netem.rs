//! The `netem` command line as a process: the READY line, relaying, `netem ctl`, exit codes,
//! one-line errors and a clean SIGTERM shutdown.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::time::{Duration, Instant};

use netem::Ready;

use crate::util::{bin, start};

fn tcp_echo() -> SocketAddr {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let a = l.local_addr().unwrap();
    std::thread::spawn(move || {
        for s in l.incoming().flatten() {
            std::thread::spawn(move || {
                let mut s = s;
                let mut buf = [0u8; 4096];
                while let Ok(n @ 1..) = s.read(&mut buf) {
                    if s.write_all(&buf[..n]).is_err() {
                        break;
                    }
                }
            });
        }
    });
    a
}

/// `netem args…` started in `dir`, and its READY line.
fn start_netem(dir: &std::path::Path, args: &[&str]) -> (crate::util::Process, Ready) {
    let p = start(dir, "netem", &[], &bin("netem"), args);
    let line = p
        .wait_line("NETEM READY ", Duration::from_secs(10))
        .unwrap();
    (p, serde_json::from_value(line).expect("a READY line"))
}

/// `netem args…` to completion: (exit code, stdout, stderr).
fn netem(args: &[&str]) -> (i32, String, String) {
    let o = std::process::Command::new(bin("netem"))
        .args(args)
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn ready_line_relay_ctl_and_sigterm() {
    let _g = crate::util::cpu_bound(); // short, but it starts processes
    let dir = tempfile::tempdir().unwrap();
    let echo = tcp_echo();
    let link = format!("t1@tcp/127.0.0.1:0=tcp/{echo}");
    let args = [
        "--link",
        &link,
        "--control",
        "127.0.0.1:0",
        "--up-delay-ms",
        "3",
        "--seed",
        "7",
    ];
    let (mut p, ready) = start_netem(dir.path(), &args);
    assert_eq!(ready.seed, 7);
    assert_eq!(ready.links.len(), 1);
    assert_eq!(ready.links[0].name, "t1");
    assert_eq!(ready.links[0].upstream, format!("tcp/{echo}"));
    let listen = ready.links[0]
        .listen
        .strip_prefix("tcp/")
        .unwrap()
        .to_string();
    let control = ready.control.clone().unwrap();
    assert!(!listen.ends_with(":0") && !control.ends_with(":0"));

    let mut c = TcpStream::connect(&listen).unwrap();
    let t = Instant::now();
    c.write_all(b"hello").unwrap();
    let mut b = [0u8; 5];
    c.read_exact(&mut b).unwrap();
    assert_eq!(&b, b"hello");
    assert!(t.elapsed() >= Duration::from_millis(3));

    let (code, out, err) = netem(&["ctl", "--control", &control, "set", "down.delay_ms=4.5"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("4.5"), "{out}");
    let (code, out, _) = netem(&["ctl", "--control", &control, "get"]);
    assert_eq!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["down"]["delay_ms"], 4.5);
    assert_eq!(v["up"]["delay_ms"], 3.0);
    let (code, _, err) = netem(&["ctl", "--control", &control, "set", "up.delay_ms=-2"]);
    assert_eq!(code, 2);
    assert!(err.contains("up.delay_ms") && err.contains("-2"), "{err}");
    let (code, out, _) = netem(&["ctl", "--control", &control, "stats"]);
    assert_eq!(code, 0);
    assert!(out.contains("\"packets_in\": 1"), "{out}");

    drop(c);
    let status = p.stop(Duration::from_secs(5)).expect("exits after SIGTERM");
    assert_eq!(status.code(), Some(0));
    let err = std::fs::read_to_string(p.log()).unwrap();
    assert!(err.contains("final stats"), "{err}");
    assert!(p.lines().is_empty(), "stdout after READY");
}

#[test]
fn bad_arguments_give_one_line_and_exit_2() {
    let _g = crate::util::cpu_bound(); // short, but it starts processes
    for (args, needle) in [
        (vec!["--link", "tcp/127.0.0.1=tcp/127.0.0.1:9"], "--link"),
        (
            vec![
                "--link",
                "udp/127.0.0.1:0=udp/127.0.0.1:9",
                "--set",
                "up.loss=1.5",
            ],
            "up.loss",
        ),
        (
            vec![
                "--link",
                "tcp/127.0.0.1:0=tcp/127.0.0.1:9",
                "--delay-ms",
                "-5",
            ],
            "--delay-ms",
        ),
        (
            vec![
                "--link",
                "tcp/127.0.0.1:0=tcp/127.0.0.1:9",
                "--set",
                "dleay_ms=1",
            ],
            "dleay_ms",
        ),
        (vec!["--seed", "abc"], "--seed"),
        (vec![], "--link"),
        (vec!["ctl", "set", "nope=1"], "nope"),
    ] {
        let (code, out, err) = netem(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(lines.len(), 1, "{args:?}: {err}");
        assert!(lines[0].starts_with("netem: error: "), "{args:?}: {err}");
        assert!(lines[0].contains(needle), "{args:?}: {err}");
        assert!(!err.contains("panicked"));
        assert!(!out.contains("NETEM READY"));
    }
    let (code, out, _) = netem(&["--help"]);
    assert_eq!(code, 0);
    for s in ["--link", "delay_ms", "ms", "UDP only", "up"] {
        assert!(out.contains(s), "--help lacks {s:?}");
    }
}

#[test]
fn port_in_use_is_a_clear_runtime_error() {
    let _g = crate::util::cpu_bound(); // short, but it starts processes
    let taken = TcpListener::bind("127.0.0.1:0").unwrap();
    let a = taken.local_addr().unwrap();
    let link = format!("tcp/{a}=tcp/127.0.0.1:9");
    let (code, _, err) = netem(&["--link", &link, "--control", "off"]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("cannot bind") && err.contains(&a.to_string()),
        "{err}"
    );
}

/// A control client that announces a 60 000-byte body, sends one byte and holds: `netem ctl
/// stats` from another client still answers at once, and SIGTERM ends netem promptly while
/// that client is still connected.
#[test]
fn a_stuck_control_client_blocks_neither_the_api_nor_sigterm() {
    let _g = crate::util::cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let echo = tcp_echo();
    let link = format!("t1@tcp/127.0.0.1:0=tcp/{echo}");
    let args = ["--link", &link, "--control", "127.0.0.1:0", "--seed", "7"];
    let (mut p, ready) = start_netem(dir.path(), &args);
    let control = ready.control.clone().unwrap();
    let mut stuck = TcpStream::connect(&control).unwrap();
    stuck
        .write_all(b"PATCH /settings HTTP/1.1\r\nHost: x\r\nContent-Length: 60000\r\n\r\n{")
        .unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let t = Instant::now();
    let (code, out, err) = netem(&["ctl", "--control", &control, "stats"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("\"links\""), "{out}");
    assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    let t = Instant::now();
    let status = p
        .stop(Duration::from_secs(10))
        .expect("exits after SIGTERM");
    assert_eq!(status.code(), Some(0));
    assert!(
        t.elapsed() < Duration::from_secs(2),
        "SIGTERM took {:?} with a stuck client",
        t.elapsed()
    );
    drop(stuck);
}

/// A UDP flood into a 20 s delay with no rate limit: what netem holds stays within
/// `queue_bytes` (each datagram costing its size + 64 bytes), the rest is dropped and counted
/// in `dropped_queue`.
#[test]
fn a_udp_flood_into_a_long_delay_is_bounded_by_queue_bytes() {
    let _g = crate::util::cpu_bound();
    let dir = tempfile::tempdir().unwrap();
    let sink = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let link = format!("u@udp/127.0.0.1:0=udp/{}", sink.local_addr().unwrap());
    let args = [
        "--link",
        &link,
        "--control",
        "127.0.0.1:0",
        "--set",
        "delay_ms=20000",
        "--set",
        "queue_bytes=200000",
    ];
    let (mut p, ready) = start_netem(dir.path(), &args);
    let control = ready.control.clone().unwrap();
    let listen = ready.links[0]
        .listen
        .strip_prefix("udp/")
        .unwrap()
        .to_string();
    let flood = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    // In bursts of 50 with a pause between: a flood sent in one go overflows the kernel's
    // receive buffer (about 90 such datagrams at 212 kB) whenever netem is not scheduled, and
    // what the kernel drops never reaches the queue under test.
    for _ in 0..100 {
        for _ in 0..50 {
            flood.send_to(&[7u8; 1000], &listen).unwrap();
        }
        std::thread::sleep(Duration::from_millis(3));
    }
    let stats = || {
        let (code, out, err) = netem(&["ctl", "--control", &control, "stats"]);
        assert_eq!(code, 0, "{err}");
        serde_json::from_str::<serde_json::Value>(&out).unwrap()["links"][0]["up"].clone()
    };
    // Until netem has read all that reached it (the kernel may drop some of a flood).
    let t = Instant::now();
    let mut up = stats();
    loop {
        std::thread::sleep(Duration::from_millis(200));
        let next = stats();
        let done = next["packets_in"] == up["packets_in"];
        up = next;
        if done || t.elapsed() > Duration::from_secs(10) {
            break;
        }
    }
    let (arrived, queued, dropped) = (
        up["packets_in"].as_u64().unwrap(),
        up["queued"].as_u64().unwrap(),
        up["dropped_queue"].as_u64().unwrap(),
    );
    // The queue holds at most 187 of these: more than twice that must have arrived for the
    // bound to have been tested.
    let capacity = 200_000 / 1064;
    assert!(arrived > 2 * capacity, "{up}");
    assert!(queued <= capacity, "{up}");
    assert_eq!(queued + dropped, arrived, "{up}");
    assert!(dropped >= arrived - capacity, "{up}");
    let status = p
        .stop(Duration::from_secs(10))
        .expect("exits after SIGTERM");
    assert_eq!(status.code(), Some(0));
}
