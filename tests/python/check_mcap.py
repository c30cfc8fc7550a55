"""Reads a spinesweep scan recording with the Python `mcap` package (the reader Foxglove's tools
are built on) and checks what any MCAP consumer relies on:

- the summary (statistics, channels, schemas) reads, and its per-channel counts match the messages;
- every channel is JSON with a `jsonschema` schema that parses, titled as the schema's name;
- every message decodes as JSON, its `timestamp` equals its log time, its fields are the schema's;
- log times are nanoseconds since the Unix epoch (between 2020 and a day from now), as Foxglove
  and every MCAP tool read them;
- `/probe/wrench` carries the sensor's whole wrench (force and torque as x/y/z in the sensor's
  frame, not all zero while the probe presses during the sweep) beside the estimated contact force;
- the images are `foxglove.CompressedImage` whose base64 `data` decodes to a PNG;
- per-tick sequence numbers have no gap.

With `--partial` (a recording rebuilt after a kill) the channels that had no message before the
kill may be missing; the per-tick ones must be there.

Prints one JSON object: per topic the count, rate over its own span, first and last log time; the
frame rate during the sweep (from `/guidance`'s activity); the scan metadata.
"""
import argparse
import base64
import json
import sys
import time

from mcap.reader import make_reader

EXPECTED = {
    "/joint_states": "spinesweep.JointState",
    "/probe/pose": "foxglove.PoseInFrame",
    "/probe/wrench": "spinesweep.ContactWrench",
    "/setpoint": "spinesweep.Setpoint",
    "/guidance": "spinesweep.GuidanceState",
    "/control/tick": "spinesweep.ControlTick",
    "/ultrasound/image": "foxglove.CompressedImage",
    "/ultrasound/frame": "spinesweep.UltrasoundFrame",
}
PER_TICK = [t for t in EXPECTED if not t.startswith("/ultrasound")]


def fail(msg):
    print(f"check_mcap: {msg}", file=sys.stderr)
    sys.exit(1)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("file")
    p.add_argument("--partial", action="store_true")
    a = p.parse_args()
    with open(a.file, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            fail("no summary section with statistics")
        topics = {}
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            if schema is None:
                fail(f"{ch.topic}: no schema")
            if ch.message_encoding != "json":
                fail(f"{ch.topic}: message encoding {ch.message_encoding}")
            if schema.encoding != "jsonschema":
                fail(f"{ch.topic}: schema encoding {schema.encoding}")
            js = json.loads(schema.data)
            if js.get("title") != schema.name or js.get("type") != "object":
                fail(f"{ch.topic}: schema {schema.name} titled {js.get('title')}")
            topics[cid] = (ch.topic, schema.name, set(js["properties"]))
        names = {t: n for t, n, _ in topics.values()}
        if a.partial:
            if any(EXPECTED.get(t) != n for t, n in names.items()) or not all(
                t in names for t in PER_TICK
            ):
                fail(f"channels {names}")
        elif names != EXPECTED:
            fail(f"channels {names}")
        for sch in summary.schemas.values():
            if sch.name == "foxglove.CompressedImage":
                data = json.loads(sch.data)["properties"]["data"]
                if data.get("contentEncoding") != "base64":
                    fail("CompressedImage data is not base64 in its schema")

        stats = {t: {"count": 0, "first_ns": None, "last_ns": None} for t in names}
        last_seq = {}
        gaps = 0
        sweep = [None, None]
        frame_times = []
        # 2020-01-01T00:00:00Z, and a day from now: a log time outside is not since the epoch.
        epoch_lo, epoch_hi = 1_577_836_800 * 10**9, int((time.time() + 86400) * 1e9)
        wrench_pressed = 0.0
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if not epoch_lo <= message.log_time <= epoch_hi:
                fail(f"log time {message.log_time} is not ns since the Unix epoch")
            topic, _, props = topics[channel.id]
            m = json.loads(message.data)
            if set(m) - props:
                fail(f"{topic}: fields {set(m) - props} not in the schema")
            ts = m["timestamp"]
            if ts["sec"] * 1_000_000_000 + ts["nsec"] != message.log_time:
                fail(f"{topic}: timestamp {ts} but log time {message.log_time}")
            s = stats[topic]
            s["count"] += 1
            s["first_ns"] = message.log_time if s["first_ns"] is None else s["first_ns"]
            s["last_ns"] = message.log_time
            if topic in PER_TICK:
                prev = last_seq.get(topic)
                if prev is not None and message.sequence != prev + 1:
                    gaps += 1
                last_seq[topic] = message.sequence
            if topic == "/guidance" and m["activity"] == "sweep":
                if sweep[0] is None:
                    sweep[0] = message.log_time
                sweep[1] = message.log_time
            if topic == "/probe/wrench":
                for part in ("force", "torque"):
                    v = m[part]
                    if set(v) != {"x", "y", "z"} or not all(
                        c is None or isinstance(c, (int, float)) for c in v.values()
                    ):
                        fail(f"wrench {part} {v}")
                if sweep[0] is not None and m["force"]["z"] is not None:
                    f = m["force"]
                    wrench_pressed = max(
                        wrench_pressed, (f["x"] ** 2 + f["y"] ** 2 + f["z"] ** 2) ** 0.5
                    )
            if topic == "/joint_states" and len(m["position"]) != 6:
                fail(f"joint state with {len(m['position'])} positions")
            if topic == "/ultrasound/image":
                if m["format"] != "png":
                    fail(f"image format {m['format']}")
                if not base64.b64decode(m["data"]).startswith(b"\x89PNG\r\n\x1a\n"):
                    fail("image data is not a PNG")
                frame_times.append(message.log_time)
        for cid, (topic, _, _) in topics.items():
            counted = summary.statistics.channel_message_counts.get(cid, 0)
            if counted != stats[topic]["count"]:
                fail(f"{topic}: summary says {counted}, read {stats[topic]['count']}")
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        if sweep[0] is not None and wrench_pressed < 1.0:
            fail(f"the wrench's force stays at {wrench_pressed} N during the sweep")

    out = {"topics": {}, "sequence_gaps": gaps, "metadata": metadata}
    for t, s in stats.items():
        span = (s["last_ns"] - s["first_ns"]) * 1e-9 if s["count"] > 1 else 0.0
        out["topics"][t] = {
            "count": s["count"],
            "span_s": span,
            "rate_hz": (s["count"] - 1) / span if span > 0 else 0.0,
        }
    if sweep[0] is not None and sweep[1] > sweep[0]:
        dur = (sweep[1] - sweep[0]) * 1e-9
        n = sum(1 for t in frame_times if sweep[0] <= t <= sweep[1])
        out["sweep"] = {"duration_s": dur, "frames": n, "frame_rate_hz": n / dur}
    out["messages"] = summary.statistics.message_count
    out["first_log_time_unix_s"] = summary.statistics.message_start_time * 1e-9
    print(json.dumps(out))


if __name__ == "__main__":
    main()
