#!/usr/bin/env python3
"""Recorder ingest rate: samples per second for all signals of one rig.

    .venv/bin/python benchmarks/recorder_ingest.py [--seconds 10] [--rate 20000] [--json]

One "sample" here is one servo period of the whole rig: the four streams
(plant 9 channels, plant timing 4, controller 8, controller timing 4: 25
channels).  A 20 kHz run needs 20 000 rig samples/s (500 000 channel-samples/s);
the target is 10x that, 200 000 rig samples/s.

* ``offline``: ``--seconds`` of 20 kHz blocks packed beforehand, fed straight into
  :meth:`telemetry.recorder.Recorder.feed` (decode, gap check, batching,
  ``rr.send_columns`` on both timelines, derived PES/runout/bands/histograms,
  mode and deadline-miss events) with a FileSink, through ``rec.flush()``: the
  recorder's own cost, no network.
* ``zenoh``: the recorder process (``python -m telemetry``) and the synthetic
  two-node publisher process at ``--speed`` x real time (default 10): the whole
  path; reports whether every sample arrived and the recorder's elapsed time.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

try:
    import telemetry  # noqa: F401
except ImportError:
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from telemetry import layout  # noqa: E402

GROUPS = (("plant", "plant"), ("plant", "timing"), ("controller", "controller"), ("controller", "timing"))
NCH = sum(len(layout.GROUPS[g][1]) for _, g in GROUPS)


def _messages(seconds: float, rate: float, block: int):
    rng = np.random.default_rng(0)
    n = int(seconds * rate)
    period = 1.0 / rate
    msgs = []
    for node, group in GROUPS:
        nch = len(layout.GROUPS[group][1])
        data = rng.normal(size=(n, nch)) * 1e-8
        if group == "controller":
            data[:, 7] = (np.arange(n) // 20000) % 4             # a mode switch per second
        if group == "timing":
            data[:, :3] = np.abs(data[:, :3]) * 1e3
            data[:, 3] = np.cumsum(rng.random(n) < 1e-4)
        gid = layout.GROUP_IDS[group]
        key = layout.key_expr("bench", node, group)
        start = json.dumps({"group": group, "channels": list(layout.channels_of(group)),
                            "units": list(layout.units_of(group)), "meta": {"track_pitch_m": 1e-6}}).encode()
        stream = [(key, layout.pack(layout.KIND_START, "bench", node, gid, nch, 0, 0, period, payload=start))]
        for seq, k0 in enumerate(range(0, n, block)):
            stream.append((key, layout.pack(layout.KIND_DATA, "bench", node, gid, nch, seq, k0, period,
                                            data[k0:k0 + block])))
        end = json.dumps({"samples": n, "blocks": seq + 1}).encode()
        stream.append((key, layout.pack(layout.KIND_END, "bench", node, gid, nch, seq + 1, n, period, payload=end)))
        msgs.append(stream)
    # interleave the four streams as they would arrive
    out = []
    for i in range(max(len(s) for s in msgs)):
        for s in msgs:
            if i < len(s):
                out.append(s[i])
    return out, n


def offline(seconds: float, rate: float, block: int) -> dict:
    from telemetry.recorder import Recorder

    msgs, n = _messages(seconds, rate, block)
    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(None, out=os.path.join(d, "bench.rrd"), log=lambda m: None)
        t0 = time.perf_counter()
        for key, m in msgs:
            rec.feed(key, m)
        report = rec.finish()
        rec.rec.flush()
        t1 = time.perf_counter()
        rec.close()
        size = os.path.getsize(os.path.join(d, "bench.rrd"))
    el = t1 - t0
    return {"rig_samples": n, "seconds_of_data": seconds, "elapsed_s": el, "rig_samples_per_s": n / el,
            "channel_samples_per_s": n * NCH / el, "x_realtime": (n / el) / rate, "complete": report["complete"],
            "rrd_bytes": size, "messages": len(msgs)}


def through_zenoh(speed: float, duration: float, rate: float) -> dict:
    from telemetry.recorder import RecorderProcess
    from telemetry.viewer import free_port

    port = free_port()
    with tempfile.TemporaryDirectory() as d:
        rp = RecorderProcess(os.path.join(d, "z.rrd"), expect_streams=4, timeout_s=30,
                             zenoh_args=["--zenoh-port", str(port)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        rp.wait_ready(60)
        procs = [subprocess.Popen([sys.executable, "-m", "telemetry.synthetic", "--node", node, "--scenario", "runout",
                                   "--duration", str(duration), "--rate", str(rate), "--speed", str(speed),
                                   "--zenoh-port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                  text=True) for node in ("plant", "controller")]
        outs = [json.loads(p.communicate(timeout=600)[0].strip().splitlines()[-1]) for p in procs]
        t_pub = max(o["publishers"][node]["publish_s"] for o, node in zip(outs, ("plant", "controller")))
        rep = rp.wait(300)
    n = outs[0]["n"]
    return {"speed": speed, "rig_samples": n, "publish_s": t_pub, "recorder_elapsed_s": rep["elapsed_s"],
            "complete": rep["complete"], "received": rep["received_samples"], "expected": rep["expected_samples"],
            "gaps": rep["gaps"], "rig_samples_per_s_offered": n / max(t_pub, 1e-9),
            "x_realtime_offered": n / max(t_pub, 1e-9) / rate}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds of 20 kHz data for the offline run")
    ap.add_argument("--rate", type=float, default=20000.0)
    ap.add_argument("--block", type=int, default=100)
    ap.add_argument("--speed", type=float, default=10.0, help="x real time of the zenoh run")
    ap.add_argument("--zenoh-duration", type=float, default=5.0, help="servo seconds of the zenoh run")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    res = {"offline": offline(a.seconds, a.rate, a.block),
           "zenoh": through_zenoh(a.speed, a.zenoh_duration, a.rate)}
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    o, z = res["offline"], res["zenoh"]
    print(f"recorder ingest, one rig ({NCH} channels), {a.rate:g} Hz blocks of {a.block}")
    print(f"  offline: {o['rig_samples']} rig samples ({o['seconds_of_data']:g} s of data) in {o['elapsed_s']:.2f} s "
          f"= {o['rig_samples_per_s']:,.0f} rig samples/s ({o['channel_samples_per_s'] / 1e6:.1f} M channel-samples/s)"
          f" = {o['x_realtime']:.1f}x real time; .rrd {o['rrd_bytes'] / 1e6:.1f} MB; complete {o['complete']}")
    print(f"  zenoh:   {z['rig_samples']} rig samples offered at {z['speed']:g}x real time "
          f"({z['rig_samples_per_s_offered']:,.0f}/s = {z['x_realtime_offered']:.1f}x over {z['publish_s']:.2f} s): received {z['received']} of "
          f"{z['expected']}, {z['gaps']} gaps, complete {z['complete']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
