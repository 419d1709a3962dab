#!/usr/bin/env python3
"""Reads a teleop MCAP recording with the independent `mcap` package (PyPI) and prints one JSON
object describing it: per topic its schema (name, encoding), message encoding, message count
and whether its log times never go back; the metadata records; the attachments; and, for each
`--csv FILE=TOPIC`, whether the topic's messages match the CSV's rows value for value (every
field of a message must be a CSV column, and at least one row must be compared).

`--stream` reads with the non-seeking stream reader, record by record, and stops at the first
record it cannot read (a file cut by a crash): `complete` then says whether the footer was
reached. Used by tests/recording.rs.
"""

import argparse
import csv
import json
import math
import sys

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("file")
    ap.add_argument("--stream", action="store_true", help="tolerate a truncated file")
    ap.add_argument("--csv", action="append", default=[], metavar="FILE=TOPIC")
    a = ap.parse_args()

    schemas, channels, topics = {}, {}, {}
    metadata, attachments = [], []
    messages = {}  # topic -> list of decoded messages (only for the compared topics)
    compared = {spec.split("=", 1)[1] for spec in a.csv}
    complete, error, last_log = False, None, 0
    monotone_all = True
    with open(a.file, "rb") as f:
        reader = StreamReader(f, skip_magic=False)
        try:
            for r in reader.records:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                    s = schemas.get(r.schema_id)
                    topics.setdefault(
                        r.topic,
                        {
                            "schema_name": s.name if s else None,
                            "schema_encoding": s.encoding if s else None,
                            "schema": json.loads(s.data) if s and s.encoding == "jsonschema" else None,
                            "message_encoding": r.message_encoding,
                            "count": 0,
                            "monotone": True,
                            "last_log_time": 0,
                        },
                    )
                elif isinstance(r, Message):
                    t = topics[channels[r.channel_id].topic]
                    t["count"] += 1
                    if r.log_time < t["last_log_time"]:
                        t["monotone"] = False
                    if r.log_time < last_log:
                        monotone_all = False
                    t["last_log_time"] = last_log = r.log_time
                    topic = channels[r.channel_id].topic
                    if topic in compared:
                        messages.setdefault(topic, []).append(json.loads(r.data))
                elif isinstance(r, Metadata):
                    metadata.append({"name": r.name, "metadata": dict(r.metadata)})
                elif isinstance(r, Attachment):
                    attachments.append({"name": r.name, "media_type": r.media_type, "bytes": len(r.data)})
                elif isinstance(r, Footer):
                    complete = True
        except (McapError, EOFError, ValueError, KeyError) as e:
            if not a.stream:
                raise
            error = f"{type(e).__name__}: {e}"
        except Exception as e:  # a cut inside a compressed chunk surfaces as the codec's error
            if not a.stream:
                raise
            error = f"{type(e).__name__}: {e}"

    comparisons = {}
    for spec in a.csv:
        path, topic = spec.split("=", 1)
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        got = messages.get(topic, [])
        mismatch = None
        rows_compared = 0
        for k, (row, msg) in enumerate(zip(rows, got)):
            rows_compared += 1
            for key, value in msg.items():
                # No state field is optional: a field the CSV lacks is a renamed or new one,
                # which compared nothing when skipped.
                if key not in row:
                    mismatch = f"{topic} row {k}: MCAP field {key!r} has no CSV column"
                    break
                want = float(row[key])
                if value is None:
                    same = math.isnan(want)
                else:
                    same = float(value) == want
                if not same:
                    mismatch = f"{topic} row {k} {key}: csv {row[key]} mcap {value}"
                    break
            if mismatch:
                break
        if rows_compared == 0 and mismatch is None:
            mismatch = f"{topic}: no rows compared ({len(rows)} CSV rows, {len(got)} messages)"
        comparisons[topic] = {
            "csv_rows": len(rows),
            "messages": len(got),
            "rows_compared": rows_compared,
            "mismatch": mismatch,
        }

    json.dump(
        {
            "topics": topics,
            "monotone": monotone_all,
            "metadata": metadata,
            "attachments": attachments,
            "complete": complete,
            "error": error,
            "csv": comparisons,
        },
        sys.stdout,
    )
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
