#!/usr/bin/env python3
"""A toy rig for slave-node's `udp` driver, in plain Python (stdlib socket and struct only).

It is the template for a bridge to a real rig: receive one command packet per control period,
answer with one sensor packet that echoes the command's sequence number. The "stage" here is a
toy: a first-order lag from voltage to position (1 um/V, 1 ms time constant), no hysteresis,
no environment. Packet layouts: PROTOCOL.md, "Hardware-in-the-loop".

Run:  python3 examples/rig_toy.py --listen 127.0.0.1:9100
Then: target/release/slave-node --driver udp --rig 127.0.0.1:9100 --listen tcp/127.0.0.1:7447 --allow-uncalibrated
"""
import argparse
import json
import math
import signal
import socket
import struct
import sys
import time

VERSION = 1
SLAVE_COMMAND = struct.Struct("<HBBQQdd")      # version, kind 0x11, flags, seq, node time ns, voltage V, period s
SLAVE_SENSORS = struct.Struct("<HBBQQddd")     # version, kind 0x12, flags, seq, rig time ns, x um, Fe N, applied V
KIND_COMMAND, KIND_SENSORS = 0x11, 0x12
FLAG_PROBE = 2
V_MIN, V_MAX = 0.0, 100.0
GAIN_UM_PER_V, TAU_S = 1.0, 1e-3


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--listen", default="127.0.0.1:9100", help="UDP address HOST:PORT (port 0: any)")
    ap.add_argument("--duration", type=float, default=0.0, help="stop after this long (0: until SIGINT/SIGTERM)")
    ap.add_argument("--seconds", type=float, dest="duration", default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # the old name
    args = ap.parse_args()
    host, port = args.listen.rsplit(":", 1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((host, int(port)))
    sock.settimeout(0.1)
    print("RIG READY " + json.dumps({"listen": "%s:%d" % sock.getsockname()}), flush=True)

    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    x_um, applied_v, last = 0.0, 0.0, None
    counts = {"commands": 0, "probes": 0, "rejected": 0}
    t_end = time.monotonic() + args.duration if args.duration > 0 else math.inf
    while not stop and time.monotonic() < t_end:
        try:
            data, peer = sock.recvfrom(256)
        except socket.timeout:
            continue
        except InterruptedError:
            continue
        if len(data) != SLAVE_COMMAND.size:
            counts["rejected"] += 1
            continue
        version, kind, flags, seq, _node_ns, voltage, _period = SLAVE_COMMAND.unpack(data)
        if version != VERSION or kind != KIND_COMMAND or not math.isfinite(voltage):
            counts["rejected"] += 1
            continue
        # PROTOCOL.md: measure on arrival (the result of the previous command, held since it
        # arrived), answer with that and the voltage held from now on, then apply.
        now_ns = time.monotonic_ns()
        now = now_ns * 1e-9
        # The toy stage moves toward GAIN * applied voltage since the previous command.
        if last is not None:
            dt = min(now - last, 1.0)
            x_um += (GAIN_UM_PER_V * applied_v - x_um) * (1.0 - math.exp(-dt / TAU_S))
        last = now
        counts["commands"] += 1
        if flags & FLAG_PROBE:
            counts["probes"] += 1
        else:
            applied_v = min(max(voltage, V_MIN), V_MAX)
        reply = SLAVE_SENSORS.pack(VERSION, KIND_SENSORS, 0, seq, now_ns, x_um, 0.0, applied_v)
        sock.sendto(reply, peer)
    print("RIG SUMMARY " + json.dumps(counts), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
