#!/usr/bin/env python3
"""A minimal Foxglove WebSocket client for `teleop view` (the Foxglove WebSocket protocol v1:
subprotocol foxglove.sdk.v1, formerly foxglove.websocket.v1, same messages).

Connects, lists the advertised channels, subscribes to the topics asked for, and prints each
received message as one JSON line: {"topic", "log_time_ns", "message"}. What Foxglove does
when it plots a pair live, without the app.

    pip install websockets
    python3 examples/foxglove_client.py ws://127.0.0.1:8765 --topic /teleop/pair1/slave --count 100

Exits 0 after --count messages per topic (or --duration seconds), 1 when the server advertises none of
the topics or sends something the protocol does not allow, 2 on bad arguments.
"""

import argparse
import json
import struct
import sys
import time

try:
    from websockets.sync.client import connect
except ImportError:  # pragma: no cover - reported to the user
    print("foxglove_client.py: needs the websockets package (pip install websockets)", file=sys.stderr)
    sys.exit(2)

# The same protocol under its current and its former name; the server picks one.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("url", help="the view's address, e.g. ws://127.0.0.1:8765")
    ap.add_argument("--topic", action="append", required=True, help="a channel to subscribe to (repeatable)")
    ap.add_argument("--count", type=int, default=100, help="stop after this many messages per topic")
    ap.add_argument("--duration", type=float, default=30.0, help="give up after this long")
    ap.add_argument("--seconds", type=float, dest="duration", default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # the old name
    a = ap.parse_args()
    if a.count <= 0 or a.duration <= 0:
        print("foxglove_client.py: --count and --duration must be positive", file=sys.stderr)
        return 2

    deadline = time.monotonic() + a.duration
    with connect(a.url, subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
        if ws.subprotocol not in SUBPROTOCOLS:
            print(f"server speaks {ws.subprotocol!r}, not one of {SUBPROTOCOLS}", file=sys.stderr)
            return 1
        by_sub = {}  # subscription id -> topic
        got = {t: 0 for t in a.topic}
        channels = {}
        while time.monotonic() < deadline and (not by_sub or min(got.values()) < a.count):
            try:
                frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                if op.get("op") == "advertise":
                    for ch in op["channels"]:
                        channels[ch["topic"]] = ch
                    subs = []
                    for t in a.topic:
                        if t in channels and t not in by_sub.values():
                            sid = len(by_sub) + 1
                            by_sub[sid] = t
                            subs.append({"id": sid, "channelId": channels[t]["id"]})
                    if subs:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            if len(frame) < 13 or frame[0] != OP_MESSAGE_DATA:
                continue  # other binary ops (time, service responses) are not ours
            sid, log_time = struct.unpack_from("<IQ", frame, 1)
            topic = by_sub.get(sid)
            if topic is None:
                print(f"message for unknown subscription {sid}", file=sys.stderr)
                return 1
            if got[topic] >= a.count:
                continue
            got[topic] += 1
            enc = channels[topic].get("encoding")
            body = frame[13:]
            msg = json.loads(body) if enc == "json" else body.hex()
            print(json.dumps({"topic": topic, "log_time_ns": log_time, "message": msg}), flush=True)
        # Stop the streams and read what is in flight before closing: with the client's
        # queue of unread messages full it stops reading, misses the server's answer to its
        # close, and waits out the close timeout (10 s).
        if by_sub:
            ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": list(by_sub)}))
            quiet_by = time.monotonic() + 2.0
            try:
                while time.monotonic() < quiet_by:
                    ws.recv(timeout=0.1)
            except TimeoutError:
                pass
        missing = [t for t in a.topic if t not in channels]
        if missing:
            print(f"not advertised: {missing}; the server has {sorted(channels)}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
