#!/usr/bin/env python3
"""The real-time controller's compute per sample, as the node measures it, in one process.

    python benchmarks/controller_compute.py [--n 40000] [--base DIR] [--json]

``compute_us`` of ``hdd-hil run --json`` is, per sample, the time from the return of the
bus's ``recv`` to the encoded command (rt_controller/node.py: the payload read, the law's
step, the clamp count, the encode). This replays that sequence over a ``timing`` scenario's
samples (IDCARC with its command filter, and MSC) without a bus, so that the law's share is
seen without the machine's scheduling: p50 and p90 over ``--n`` samples, and the pieces
(payload read + encode alone, the step alone). Two calls of the controller object:

* ``step``:    ``u = ctrl.step(y_m, k)``, then ``ctrl.clamps`` and ``ctrl.mode`` (what the
  node calls today);
* ``step_mc``: ``u, mode, clamps = ctrl.step_mc(y_m, k)`` (one compiled call, the frame's
  values returned; rt_controller/kernels.py CompiledLaw).

``--base DIR``: the same replay of the tree in DIR (e.g. ``git worktree add /tmp/wt-base
c23e4c8``; ``step`` only), in a subprocess, side by side. Target (issue 20): p50 <= 2 us.
This is not a real-time run: on a loaded machine every figure grows together.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

REPLAY = r'''
import json, sys
from bridge import codec
from hdd_core.rt import clock_ns
from rt_controller.gains import controller_setup
from rt_controller.scenario import load_scenario
from rt_controller.simulate import make_controller

name, n, how = sys.argv[1], int(sys.argv[2]), sys.argv[3]
scn = load_scenario("timing", rate_hz=19_900.0, duration_s=max(1.0, (n + 10) / 19_900.0))
ctrl = make_controller(name, scn, scn.trajectory(), setup=controller_setup(name, scn))
at = scn.trajectory().at
frames = [codec.ServoCodec(0x5A5A).encode_position_sample(k, at(k * scn.dt)[0] + 3e-9 * ((k * 7) % 11 - 5), 0)
          for k in range(n)]


def replay():
    ctrl.reset()
    cdc = codec.ServoCodec(0x5A5A)
    readp, enc, clock = cdc.read_position_sample_data, cdc.encode_current_command, clock_ns
    step = ctrl.step
    step_mc = getattr(ctrl, "step_mc", None)
    last, clamps, out = -1, 0, [0] * n
    for i in range(n):
        t_rx = clock()
        cause, k, ym, flags = readp(frames[i], last)
        if how == "step_mc":
            u, mode, cl = step_mc(ym, k)
            payload = enc(k, u, mode, 1 if cl != clamps else 0)
        elif how == "step":
            u = step(ym, k)
            cl = ctrl.clamps
            payload = enc(k, u, ctrl.mode, 1 if cl != clamps else 0)
        else:                                        # the codec alone: read and encode
            cl = 0
            payload = enc(k, 1e-3, 3, 0)
        t_c = clock()
        clamps, last = cl, k
        out[i] = t_c - t_rx
    return sorted(out)


def step_alone():
    ctrl.reset()
    step = ctrl.step
    t0 = clock_ns()
    for k in range(n):
        step(3e-9 * (k % 11), k)
    return (clock_ns() - t0) / n


replay()                                             # warm up (compiles or loads the cache)
runs = [replay() for _ in range(3)]
best = min(runs, key=lambda r: r[len(r) // 2])
print(json.dumps({"p50_us": best[len(best) // 2] / 1e3, "p90_us": best[int(0.9 * len(best))] / 1e3,
                  "step_alone_us": min(step_alone() for _ in range(3)) / 1e3}))
'''


def replay(tree: Path, name: str, n: int, how: str) -> dict:
    r = subprocess.run([sys.executable, "-c", REPLAY, name, str(n), how], capture_output=True, text=True,
                       cwd=str(tree), env={**os.environ, "PYTHONPATH": str(tree)})
    if r.returncode:
        raise RuntimeError(f"{tree}: {r.stderr.strip()[-500:]}")
    return json.loads(r.stdout)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40000)
    ap.add_argument("--base", type=Path)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    out = {}
    for name in ("idcarc", "msc"):
        out[name] = {"this tree": {how: replay(ROOT, name, a.n, how) for how in ("codec", "step", "step_mc")}}
        if a.base:
            out[name]["base"] = {how: replay(a.base, name, a.n, how) for how in ("codec", "step")}
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"controller compute per sample (recv -> encoded), {a.n} samples of `timing`, best of 3 replays "
          "[target p50 <= 2 us]")
    for name, trees in out.items():
        for tree, r in trees.items():
            c = r["codec"]
            print(f"  {name:6s} {tree:9s} payload read + encode alone: p50 {c['p50_us']:.2f} us")
            for how in ("step", "step_mc"):
                if how in r:
                    m = r[how]
                    print(f"  {name:6s} {tree:9s} {how:8s} p50 {m['p50_us']:5.2f} us  p90 {m['p90_us']:5.2f} us  "
                          f"(the step alone {m['step_alone_us']:.2f} us)"
                          + ("" if m["p50_us"] <= 2.0 else f"  MISSES by {m['p50_us'] - 2.0:.2f} us"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
