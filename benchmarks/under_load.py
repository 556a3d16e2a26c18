#!/usr/bin/env python3
"""Real-time runs as a test engineer makes them: quiet, with a recording, under CPU hogs.

    .venv/bin/python benchmarks/under_load.py [--runs 10] [--scenarios set2,runout]
        [--conditions quiet,record,hogs] [--modes sleep,spin] [--rate HZ] [--duration S] [--json]

For each condition, in turn:
  quiet    nothing else on the machine (the benchmark checks what else ran: ``other``);
  record   every run with ``--out FILE.rrd`` (the recorder and both telemetry sidecars on the
           same two cores as the loops);
  hogs     two CPU hogs at nice 0, one pinned to each core (``yes > /dev/null``), the whole time;
and for each wait mode (``--modes``; the nodes' ``--wait``: ``sleep`` is the default since
issue 19, SCHED_FIFO where permitted; ``spin`` the old busy-polling loops) and scenario,
``--runs`` runs of ``hdd-hil run --mode realtime --controller idcarc --json``.  Per cell: the
runs that passed their verdict, the exit statuses (0 pass, 4 verdict failed, 5 the rig could
not hold real time, 3 a node failed), the miss rate (median and worst), the longest hold
and what the rig says caused the misses (hdd_hil/misses.py).  Beside them, under the same
condition, the C pair (benchmarks/c_ref, both modes) for the same duration, and the busy-loop
floor (share of the periods a spinning loop lost) measured in the same condition.

A figure here is read against the floor and the C pair of the same condition: this machine
is a shared VM (docs/platform-facts.md).
"""
from __future__ import annotations

import argparse
import collections
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
try:
    import hdd_hil  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

import c_vs_python as cvp  # noqa: E402
import realtime as rtbench  # noqa: E402

from hdd_core.floor import measure_busy_loop  # noqa: E402
from hdd_core.output import jsonable  # noqa: E402

CONDITIONS = ("quiet", "record", "hogs")


class Hogs:
    """Two CPU hogs at nice 0, one pinned to each core (``yes`` to /dev/null)."""

    def __init__(self, n: int | None = None):
        self.n = n or min(2, os.cpu_count() or 1)
        self.procs: list[subprocess.Popen] = []

    def __enter__(self):
        for core in range(self.n):
            self.procs.append(subprocess.Popen(["yes"], stdout=subprocess.DEVNULL,
                                               preexec_fn=lambda c=core: os.sched_setaffinity(0, {c})))
        time.sleep(0.2)
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
            p.wait()


def run_one(scenario: str, mode: str, args, workdir: Path, record: bool) -> dict:
    cmd = [sys.executable, "-m", "hdd_hil", "run", "--mode", "realtime", "--controller", "idcarc",
           "--scenario", scenario, "--wait", mode, "--json", "--bus",
           f"udp_multicast:{cvp.GROUP}:{rtbench._port()}"]
    if args.rate:
        cmd += ["--rate", repr(args.rate)]
    if args.duration:
        cmd += ["--duration", repr(args.duration)]
    rrd = workdir / f"run-{os.getpid()}-{time.monotonic_ns()}.rrd"
    if record:
        cmd += ["--out", str(rrd)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    rrd.unlink(missing_ok=True)
    out = {"exit": r.returncode}
    try:
        s = json.loads(r.stdout)
    except ValueError:
        out["failure"] = (r.stderr.strip().splitlines() or [""])[-1]
        return out
    t, d = s.get("timing", {}), s.get("details", {})
    out.update(verdict=s.get("verdict"), reason=s.get("reason"), miss_rate=t.get("miss_rate"),
               samples=t.get("samples"), longest_hold=d.get("longest_hold_periods"),
               causes=(d.get("misses") or {}).get("counts"), duty=d.get("cpu_duty"),
               recording_complete=(s.get("telemetry") or {}).get("complete"),
               rtt_p50=(t.get("round_trip_us") or {}).get("p50"))
    return out


def c_pair(binary, rate: float, duration: float, workdir: Path, mode: str) -> dict:
    r = cvp.run_c(binary, rate, duration, workdir, mode)
    if "samples" not in r:
        return r
    return {"miss_rate": r["miss_rate"], "longest_hold": r["longest_hold_periods"],
            "rtt_p50": r["round_trip_us"]["p50"], "duty": r["cpu_duty"]}


def cell_summary(runs: list[dict]) -> dict:
    ok = [r for r in runs if "miss_rate" in r and r["miss_rate"] is not None]
    causes = collections.Counter()
    for r in ok:
        causes.update(r.get("causes") or {})
    misses = [r["miss_rate"] for r in ok]
    return {"runs": len(runs), "passed": sum(1 for r in runs if r.get("verdict") == "pass" and r["exit"] == 0),
            "exits": dict(collections.Counter(r["exit"] for r in runs)),
            "miss_median": statistics.median(misses) if misses else math.nan,
            "miss_max": max(misses) if misses else math.nan,
            "longest_hold": max((r.get("longest_hold") or 0 for r in ok), default=0),
            "causes": dict(causes),
            "recordings_complete": (sum(1 for r in ok if r.get("recording_complete")) if any(
                r.get("recording_complete") is not None for r in ok) else None),
            "reasons": sorted({r.get("reason") or r.get("failure") or "" for r in runs if r.get("verdict") != "pass"})[:3]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10, help="runs per scenario, mode and condition (default 10)")
    ap.add_argument("--scenarios", default="set2,runout")
    ap.add_argument("--conditions", default=",".join(CONDITIONS))
    ap.add_argument("--modes", default="sleep,spin", help="the nodes' --wait modes (default sleep,spin)")
    ap.add_argument("--rate", type=float, help="servo rate (default: the scenario's)")
    ap.add_argument("--duration", type=float, help="run length (default: the scenario's)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    scenarios = [s for s in args.scenarios.split(",") if s]
    conditions = [c for c in args.conditions.split(",") if c]
    modes = [m for m in args.modes.split(",") if m]
    bad = [c for c in conditions if c not in CONDITIONS] + [m for m in modes if m not in ("sleep", "spin")]
    if bad or args.runs < 1 or not scenarios:
        print(f"under_load.py: error: unknown condition or mode {bad} (conditions {', '.join(CONDITIONS)}; modes "
              "sleep, spin), --runs >= 1, at least one scenario", file=sys.stderr)
        return 2
    from hdd_scenario.scenario import load_scenario

    workdir = Path(tempfile.mkdtemp(prefix="hdd-hil-under-load-"))
    doc = {"time": time.strftime("%Y-%m-%d %H:%M"), "cpus": os.cpu_count(), "cells": [], "c_pair": [], "floor": {}}
    try:
        binary, built = cvp.build_c(workdir)
        doc["built"] = built
        print(built, file=sys.stderr, flush=True)
        for cond in conditions:
            hogs = Hogs() if cond == "hogs" else None
            if hogs:
                hogs.__enter__()
            try:
                load = rtbench.ForeignLoad().start()
                for scn_name in scenarios:
                    scn = load_scenario(scn_name, rate_hz=args.rate, duration_s=args.duration)
                    fl = measure_busy_loop(0.5, thresholds_us=(1e6 / scn.rate_hz,), keep_gaps=True)
                    lost = sum(g[1] for g in fl.get("gap_list_ns", ()) if g[1] > 1e9 / scn.rate_hz)
                    doc["floor"][f"{cond}/{scn_name}"] = lost / (fl["duration_s"] * 1e9)
                    for mode in modes:
                        runs = []
                        for i in range(args.runs):
                            print(f"... {cond}: {scn_name} --wait {mode}, run {i + 1}/{args.runs}", file=sys.stderr,
                                  flush=True)
                            runs.append(run_one(scn_name, mode, args, workdir, record=cond == "record"))
                        doc["cells"].append({"condition": cond, "scenario": scn_name, "mode": mode,
                                             **cell_summary(runs), "each": runs})
                        if binary:
                            doc["c_pair"].append({"condition": cond, "scenario": scn_name, "mode": mode,
                                                  **c_pair(binary, scn.rate_hz, max(scn.duration_s, 1.0), workdir,
                                                           mode)})
                doc.setdefault("other_cores", {})[cond] = load.stop()["cores"] - (2 if hogs else 0)
            finally:
                if hogs:
                    hogs.__exit__()
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    if args.json:
        print(json.dumps(jsonable(doc), indent=2))
        return 0
    print(f"{doc['time']}, {doc['cpus']} cpus; {doc.get('built', '')}")
    head = (f"{'condition':>9} {'scenario':>8} {'wait':>5} | {'pass':>6} {'exits':>14} {'miss% p50':>9} {'max':>6} "
            f"{'hold':>5} | {'causes':>34} | {'C miss%':>7} {'C hold':>6} | floor lost%")
    print(head)
    print("-" * len(head))
    cmap = {(c["condition"], c["scenario"], c["mode"]): c for c in doc["c_pair"]}
    for c in doc["cells"]:
        cp = cmap.get((c["condition"], c["scenario"], c["mode"]), {})
        exits = " ".join(f"{k}:{v}" for k, v in sorted(c["exits"].items()))
        causes = ", ".join(f"{v} {k}" for k, v in c["causes"].items() if v) or "-"
        print(f"{c['condition']:>9} {c['scenario']:>8} {c['mode']:>5} | {c['passed']:>2}/{c['runs']:<3} {exits:>14} "
              f"{100 * c['miss_median']:>9.2f} {100 * c['miss_max']:>6.2f} {c['longest_hold']:>5} | {causes[:34]:>34} | "
              f"{100 * cp.get('miss_rate', math.nan):>7.2f} {cp.get('longest_hold', '-'):>6} | "
              f"{100 * doc['floor'][c['condition'] + '/' + c['scenario']]:.2f}")
        for reason in c["reasons"]:
            if reason:
                print(f"{'':>26}   failed: {reason[:150]}")
    print("\npass: runs that passed their verdict (exit 0); exits: how the runs ended (0 pass, 4 verdict failed, "
          "5 the rig could not hold real time, 3 a node failed); miss%: periods without their command by the next "
          "tick (median, worst run); hold: the longest run of misses; causes: missed periods by the part of the "
          "exchange that lost the time; C: the C pair in the same mode and condition; floor: share of the periods "
          "a busy loop lost in the same condition; other cores used meanwhile: "
          + ", ".join(f"{k} {v:.2f}" for k, v in doc.get("other_cores", {}).items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
