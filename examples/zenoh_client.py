#!/usr/bin/env python3
"""Watch a teleop master/slave pair from Python: subscribe to the pair's two state streams
over Zenoh, decode both messages from PROTOCOL.md's byte offsets, print each stream's rate and
newest values every second, and check every message's size, version and kind.

Needs the `eclipse-zenoh` package (pip install eclipse-zenoh; pick the version of the Rust
zenoh in Cargo.lock, 1.10.x). Join the pair as a peer on the nodes' listen endpoints (a peer
receives what the peers it connects to publish: give the slave's and the master's endpoints
to see both streams), or connect to a `teleop router` that both nodes use:

    python3 examples/zenoh_client.py --connect tcp/127.0.0.1:7447 --pair pair1 --duration 10

Exit status: 0 when both streams' messages arrived and all were well-formed, 1 when any
message had the wrong size, version or kind, or a stream sent nothing in --duration seconds, 2
for bad arguments. The last line is
`CLIENT SUMMARY {json}` with the counts, rates and newest values.
"""

import argparse
import json
import struct
import sys
import threading
import time

PROTOCOL_VERSION = 4

# Little-endian, fixed-size (PROTOCOL.md): the common header is version u16, kind u8, seq u64,
# sent_ns u64, echo_ns u64, echo_hold_ns u64 (35 bytes).
HEADER = "<HBQQQQ"
HEADER_FIELDS = ("version", "kind", "seq", "sent_ns", "echo_ns", "echo_hold_ns")
MESSAGES = {
    # key suffix: (kind, struct format, body field names)
    "master_to_slave": (
        1,
        HEADER + "ddddBQdddBQBd",
        (
            "theta_rad",
            "theta_dot_rad_s",
            "f_h_n",
            "f_e_d_echo_n",
            "flags",
            "session",
            "damping_n_m_s_per_rad",
            "energy_in_j",
            "energy_out_j",
            "stabilizer",
            "params_digest",
            "param_index",
            "param_value",
        ),
    ),
    "slave_to_master": (
        2,
        HEADER + "dddBQddQBd",
        (
            "x_s_um",
            "xdot_s_um_s",
            "f_e_n",
            "mode",
            "session",
            "energy_in_j",
            "energy_out_j",
            "params_digest",
            "param_index",
            "param_value",
        ),
    ),
}
# SlaveMode::name of common/src/engage.rs, by code.
MODES = {0: "waiting", 1: "aligning", 2: "engaged", 3: "safe", 4: "e-stop", 5: "stopping"}
STABILIZERS = {0: "llewellyn", 1: "adaptive", 2: "tdpa"}


class Stream:
    """One key's messages: counts, the newest decoded message, and the rejects."""

    def __init__(self, name):
        kind, fmt, fields = MESSAGES[name]
        self.name, self.kind, self.fmt = name, kind, fmt
        self.size = struct.calcsize(fmt)
        self.fields = HEADER_FIELDS + fields
        self.lock = threading.Lock()
        self.count = 0
        self.window = 0
        self.bad = {"size": 0, "version": 0, "kind": 0}
        self.first_bad = None
        self.last = None

    def on_sample(self, sample):
        data = sample.payload.to_bytes()
        with self.lock:
            # The version first: another version's messages have other sizes.
            if len(data) >= 2 and struct.unpack_from("<H", data)[0] != PROTOCOL_VERSION:
                version = struct.unpack_from("<H", data)[0]
                self.reject("version", f"version {version}, expected {PROTOCOL_VERSION}")
                return
            if len(data) != self.size:
                self.reject("size", f"{len(data)} bytes, expected {self.size}")
                return
            msg = dict(zip(self.fields, struct.unpack(self.fmt, data)))
            if msg["kind"] != self.kind:
                self.reject("kind", f"kind {msg['kind']}, expected {self.kind}")
                return
            self.count += 1
            self.window += 1
            self.last = msg

    def reject(self, what, detail):
        self.bad[what] += 1
        if self.first_bad is None:
            self.first_bad = f"{self.name}: {detail}"

    def take_window(self):
        with self.lock:
            n, self.window = self.window, 0
            return n, self.last


def describe(name, msg):
    if msg is None:
        return "nothing yet"
    if name == "slave_to_master":
        return (
            f"x_s {msg['x_s_um']:8.3f} um  f_e {msg['f_e_n']:7.4f} N  "
            f"mode {MODES.get(msg['mode'], msg['mode'])}"
        )
    return (
        f"theta {msg['theta_rad']:8.5f} rad  f_h {msg['f_h_n']:7.4f} N  "
        f"feedback {'on' if msg['flags'] & 1 else 'off'}  "
        f"b_m {msg['damping_n_m_s_per_rad']:.3f} N*m*s/rad "
        f"({STABILIZERS.get(msg['stabilizer'], msg['stabilizer'])})"
    )


def main():
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="See PROTOCOL.md for the messages and docs/recordings-and-live-view.md for the layouts.",
    )
    ap.add_argument(
        "--connect",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    ap.add_argument("--pair", default="pair1", help="the pair's name (default: pair1)")
    ap.add_argument("--namespace", default="teleop", help="key namespace (default: teleop)")
    ap.add_argument(
        "--mode",
        choices=("peer", "client"),
        default="peer",
        help="Zenoh mode: peer (to the nodes) or client (to a router); default peer",
    )
    ap.add_argument(
        "--duration",
        type=float,
        default=10.0,
        help="seconds to watch (default 10)",
    )
    a = ap.parse_args()
    if not a.duration > 0:
        ap.error(f"--duration {a.duration}: must be a positive number of seconds")

    try:
        import zenoh
    except ImportError:
        print("zenoh_client.py: the eclipse-zenoh package is not installed (pip install eclipse-zenoh)", file=sys.stderr)
        return 2

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(a.mode))
    conf.insert_json5("connect/endpoints", json.dumps(a.connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    try:
        session = zenoh.open(conf)
    except Exception as e:  # zenoh raises its own ZError
        print(f"zenoh_client.py: cannot open a session to {a.connect}: {e}", file=sys.stderr)
        return 2

    streams = {name: Stream(name) for name in MESSAGES}
    subs = [
        session.declare_subscriber(f"{a.namespace}/{a.pair}/{name}", s.on_sample)
        for name, s in streams.items()
    ]
    start = time.monotonic()
    rates = {name: [] for name in streams}
    last_tick = start
    while time.monotonic() - start < a.duration:
        time.sleep(max(0.0, min(1.0, a.duration - (time.monotonic() - start))))
        now = time.monotonic()
        span = now - last_tick
        last_tick = now
        for name, s in streams.items():
            n, msg = s.take_window()
            rate = n / span if span > 0 else 0.0
            rates[name].append(rate)
            print(f"{now - start:6.1f} s  {name:15} {rate:7.1f} Hz  {describe(name, msg)}", flush=True)
    for sub in subs:
        sub.undeclare()
    session.close()

    elapsed = time.monotonic() - start
    summary = {"pair": a.pair, "seconds": round(elapsed, 3), "streams": {}}
    failed = None
    for name, s in streams.items():
        # The rate over the whole windows after the first (which includes connecting).
        steady = rates[name][1:] or rates[name]
        summary["streams"][name] = {
            "messages": s.count,
            "bytes": s.size,
            "rate_hz": round(sorted(steady)[len(steady) // 2], 1) if steady else 0.0,
            "rejected": s.bad,
            "last": s.last,
        }
        if s.first_bad and not failed:
            failed = f"malformed message on {s.first_bad}"
    if not failed and not any(s.count for s in streams.values()):
        failed = f"no message arrived on {a.namespace}/{a.pair}/* in {a.duration} s (is --pair right, and are the nodes' endpoints given?)"
    if not failed:
        # Half the pair is not the pair: a peer hears only the peers it connects to.
        missing = [name for name, s in streams.items() if not s.count]
        if missing:
            failed = (
                f"no message on {a.namespace}/{a.pair}/{missing[0]} in {a.duration} s: in peer mode give "
                "both nodes' endpoints (the master must --listen too), or a router's with --mode client"
            )
    print("CLIENT SUMMARY " + json.dumps(summary), flush=True)
    if failed:
        print(f"zenoh_client.py: {failed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
