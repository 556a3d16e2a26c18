#!/usr/bin/env python3
"""Telemetry cost per sample inside a servo-style loop.

    .venv/bin/python benchmarks/telemetry_cost.py [--rate 20000] [--duration 2] [--block 100] [--json]

Three measurements, one after another, each with the groups of one node of each
kind (plant: ``plant`` 9 channels + ``timing`` 4; controller: ``controller`` 8 +
``timing`` 4), so "per sample" below means per loop iteration of one node (two
``record`` calls):

* ``null``: ``Publisher(None, ...)``, packing only (no zenoh), free-running loop;
* ``null_paced``: the same, paced at ``--rate``: the machine's floor for the
  distribution below (a descheduled VM shows up here too);
* ``zenoh``: a real loopback session with a subscriber in another process
  (draining a FIFO, as the recorder does), loop paced at ``--rate`` by spinning
  on the clock, the put of every full block included;
* ``hook(k)``: the runner hooks of :mod:`telemetry.hooks` (O(1) per call, one
  vectorised block build every ``--block`` calls), no network;
* the distribution of the per-iteration telemetry cost in the paced loop (the
  clock read around the two calls), p50 / p99 / p99.9 / max.

Figures: ``internal`` = ``Publisher.cost_ns / iterations`` (what the run summary
shows), ``wall`` = measured around the calls from outside (adds the Python call
overhead).  Target: <= 2 us amortised per iteration at 20 kHz.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

try:
    import telemetry  # noqa: F401
except ImportError:
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from telemetry import Publisher, open_session  # noqa: E402
from telemetry.viewer import free_port  # noqa: E402

SINK = r"""
import sys, time, zenoh
sys.path.insert(0, sys.argv[2])
from telemetry import open_session
s = open_session(role="hub", port=int(sys.argv[1]))
sub = s.declare_subscriber("hdd/**", zenoh.handlers.FifoChannel(1 << 16))
print("ready", flush=True)
n = 0
last = time.monotonic()
while time.monotonic() - last < 3.0:
    x = sub.try_recv()
    if x is None:
        time.sleep(0.002)
        continue
    n += 1
    last = time.monotonic()
print(n, flush=True)
"""


def _loop(node, session, rate, duration, block, paced):
    groups = {"plant": None, "timing": None} if node == "plant" else {"controller": None, "timing": None}
    pub = Publisher(session, "bench", node, groups, block=block, period=1.0 / rate, wait_s=5.0 if session else 0)
    g1, g2 = list(groups)
    r1, r2 = pub.writer(g1).record, pub.writer(g2).record
    n = int(rate * duration)
    per = np.zeros(n, dtype=np.int64)
    clock = time.monotonic_ns
    period_ns = int(1e9 / rate)
    t_next = clock()
    v = 1.234e-9
    row = (v,) * pub.writer(g1).n_channels
    for k in range(n):
        if paced:
            t_next += period_ns
            while clock() < t_next:
                pass
        t0 = clock()
        r1(k, *row)
        r2(k, 1e-6, 2e-5, 3e-6, 0.0)
        per[k] = clock() - t0
    pub.close()
    st = pub.stats()
    return {"node": node, "iterations": n, "internal_ns_per_iteration": st["cost_ns"] / n,
            "wall_ns_per_iteration": float(per.mean()), "p50_ns": float(np.percentile(per, 50)),
            "p99_ns": float(np.percentile(per, 99)), "p999_ns": float(np.percentile(per, 99.9)),
            "max_ns": int(per.max()), "blocks": st["blocks"], "put_errors": st["put_errors"],
            "matched": pub.matched}


def hooks_cost(rate: float, duration: float, block: int) -> list:
    """The runner hooks (telemetry.hooks): ``hook(k)`` per period, vectorised block build."""
    try:
        from rt_controller.node import ControllerRecords
        from rt_plant.emulator import PlantRecords
    except ImportError:
        return []
    from hdd_scenario.scenario import load_scenario
    from telemetry.hooks import controller_hook_factory, plant_hook_factory

    scn = load_scenario("runout", rate_hz=rate, duration_s=duration)
    n = scn.n_steps
    out = []
    for name, rec, fac in (("plant", PlantRecords(n), plant_hook_factory),
                           ("controller", ControllerRecords(n), controller_hook_factory)):
        if name == "plant":
            for c in ("y", "y_m_raw", "rro", "nrro", "f_d", "y_d", "target", "u"):
                getattr(rec, c)[:] = 1e-8
            rec.grid_ns[:] = np.arange(n) * 50_000
            rec.tick_ns[:] = rec.grid_ns + 2_000
        h = fac(rig="bench", scenario=scn, session=_NullSession(), block=block, wait_s=0)(rec, {})
        clock = time.monotonic_ns
        per = np.zeros(n, dtype=np.int64)
        for k in range(n):
            t0 = clock()
            h(k)
            per[k] = clock() - t0
        h.close()
        out.append({"node": name, "calls": n, "mean_ns": float(per.mean()), "p50_ns": float(np.percentile(per, 50)),
                    "p99_ns": float(np.percentile(per, 99)), "max_ns": int(per.max())})
    return out


class _NullSession:
    """Declares publishers whose put does nothing (the packing and the hook cost only)."""

    class _P:
        class _M:
            matching = True
        matching_status = _M()

        def put(self, *_a, **_k):
            pass

        def undeclare(self):
            pass

    def declare_publisher(self, *_a, **_k):
        return self._P()

    def put(self, *_a, **_k):
        pass


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=20000.0)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--block", type=int, default=100)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    res = {"rate_hz": a.rate, "block": a.block, "null": [], "null_paced": [], "zenoh": []}
    for node in ("plant", "controller"):
        res["null"].append(_loop(node, None, a.rate, a.duration, a.block, paced=False))
    for node in ("plant", "controller"):
        res["null_paced"].append(_loop(node, None, a.rate, a.duration, a.block, paced=True))
    res["hooks_null"] = hooks_cost(a.rate, a.duration, a.block)
    port = free_port()
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    sink = subprocess.Popen([sys.executable, "-c", SINK, str(port), root], stdout=subprocess.PIPE, text=True)
    assert sink.stdout.readline().strip() == "ready"
    session = open_session(port=port)
    try:
        for node in ("plant", "controller"):
            res["zenoh"].append(_loop(node, session, a.rate, a.duration, a.block, paced=True))
    finally:
        time.sleep(0.3)
        session.close()
    res["sink_received_messages"] = int(sink.communicate(timeout=30)[0].strip() or 0)
    res["sent_messages"] = sum(r["blocks"] for r in res["zenoh"]) + 4 * len(res["zenoh"])
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"telemetry cost per loop iteration (2 record calls: 8 or 9 + 4 channels), block {a.block}")
    for kind in ("null", "null_paced", "zenoh"):
        for r in res[kind]:
            print(f"  {kind:10} {r['node']:10} internal {r['internal_ns_per_iteration'] / 1000:6.2f} us  "
                  f"wall {r['wall_ns_per_iteration'] / 1000:6.2f} us  p50 {r['p50_ns'] / 1000:6.2f}  "
                  f"p99 {r['p99_ns'] / 1000:6.2f}  p99.9 {r['p999_ns'] / 1000:7.2f}  max {r['max_ns'] / 1000:8.1f} us"
                  + (f"  ({r['blocks']} blocks, {r['put_errors']} put errors)" if kind == "zenoh" else ""))
    for r in res["hooks_null"]:
        print(f"  hook(k)    {r['node']:10} mean {r['mean_ns'] / 1000:6.2f} us  p50 {r['p50_ns'] / 1000:6.2f}  "
              f"p99 {r['p99_ns'] / 1000:6.2f}  max {r['max_ns'] / 1000:8.1f} us  (telemetry.hooks, no network)")
    print(f"  zenoh loop paced at {a.rate:g} Hz for {a.duration:g} s per node; subscriber got "
          f"{res['sink_received_messages']} of {res['sent_messages']} messages")
    return 0


if __name__ == "__main__":
    sys.exit(main())
