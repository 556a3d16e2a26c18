#!/usr/bin/env python3
"""The Python loop held to a C reference: both side by side in one run, with the floor.

    .venv/bin/python benchmarks/c_vs_python.py [--rates 10000,19900,26400,50400] [--duration 5]
                                               [--repeat 1] [--baseline DIR] [--json]

For each rate (and each repeat), one after another, on the same two cores:
  1. the floor: hdd_core.floor.measure_busy_loop on both cores at once (the load pattern of
     either loop: two processes spinning), half the duration (benchmarks/realtime.py's
     floor_windows, the busy loop of benchmarks/floor.py);
  2. the C pair (benchmarks/c_ref/c_ref.c, compiled now with the system compiler ``cc``;
     without one the C side is skipped and the table says so): plant and controller forked,
     pinned to cores 0 and 1, busy-polling, 8-byte datagrams over host-local IPv4 multicast
     (TTL 0, loopback, the group and port scheme of bridge.bus.HostLocalMulticastBus), the
     emulator's timing rules;
  3. the Python loop: ``hdd-hil run --mode realtime --controller idcarc --scenario timing``
     on ``udp_multicast`` (its own port);
  3b. with ``--baseline DIR``: the same Python loop from another source tree (``DIR`` first on
     ``PYTHONPATH``, e.g. ``git archive main | tar -x -C DIR``), so that a change is measured
     side by side with what it changes, in the same pass and against the same floor;
  4. the floor again for the other half.
The order of 2 and 3 alternates between repeats.  Both loops' figures come from their own
per-sample records through the same statistics (hdd_core.rt.summarize_us; miss = no command
k by tick k+1; round trip = command arrival - tick).  Also recorded: the CPU other
processes used meanwhile (another job on the machine makes every figure worse).

Targets at 19.9 kHz (issue 14): Python miss rate <= 1.5 x the C pair's, round-trip median
<= 3 x the C pair's, in the same run.  A C binary is never kept: it is built in a
temporary directory for this run.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
try:
    import hdd_hil  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

import realtime as rtbench  # noqa: E402  (benchmarks/realtime.py: floor windows, foreign load)

from hdd_core.output import jsonable  # noqa: E402
from hdd_core.rt import summarize_us  # noqa: E402

GROUP = "239.74.163.2"
C_SOURCE = HERE / "c_ref" / "c_ref.c"
TARGET_RATE = 19_900.0
TARGET_MISS_RATIO = 1.5
TARGET_P50_RATIO = 3.0


def build_c(workdir: Path) -> tuple[Path | None, str]:
    """Compile c_ref.c with ``cc`` into ``workdir``: (binary or None, what happened)."""
    cc = shutil.which("cc")
    if cc is None:
        return None, "no C compiler (cc) on this machine: the C pair is skipped"
    out = workdir / "c_ref"
    r = subprocess.run([cc, "-O2", "-Wall", "-o", str(out), str(C_SOURCE)], capture_output=True, text=True)
    if r.returncode:
        last = (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1]
        return None, f"cc failed on {C_SOURCE.name}: {last}: the C pair is skipped"
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[:1]
    return out, f"C pair built with {cc} ({version[0] if version else '?'}) -O2"


def _cores() -> tuple[int, int] | None:
    return (0, 1) if (os.cpu_count() or 1) >= 2 else None


def run_c(binary: Path, rate: float, duration: float, workdir: Path) -> dict:
    rec = workdir / f"c_ref_{int(rate)}.rec"
    cores = _cores()
    cmd = [str(binary), GROUP, str(rtbench._port()), repr(rate), repr(duration), str(rec)]
    if cores:
        cmd += [str(cores[0]), str(cores[1])]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=duration + 60)
    if r.returncode:
        return {"failure": f"c_ref exit {r.returncode}: {(r.stderr.strip().splitlines() or [''])[-1]}"}
    doc = json.loads(r.stdout)
    raw = np.fromfile(rec, dtype="<i8")
    rec.unlink()
    n = int(raw[0])
    grid, tick, arr, slip, miss = raw[1:].reshape(5, n)
    ok = arr >= 0
    wall = (tick[-1] - tick[0]) / 1e9 if n > 1 else math.nan
    return {"samples": n, "deadline_misses": int(miss.sum()), "miss_rate": float(miss.sum()) / n,
            "round_trip_us": summarize_us((arr - tick)[ok].astype(float)),
            "tick_lateness_us": summarize_us((tick - grid).astype(float)),
            "plant_slipped_fraction": float(slip.sum()) / 1e9 / wall if wall else math.nan,
            "counts": doc}


def run_python(rate: float, duration: float, args, tree: str | None = None) -> dict:
    cmd = [sys.executable, "-m", "hdd_hil", "run", "--mode", "realtime", "--controller", args.controller,
           "--scenario", args.scenario, "--rate", repr(rate), "--duration", repr(duration),
           "--bus", f"udp_multicast:{GROUP}:{rtbench._port()}", "--timeout", "5", "--json",
           # the timing is measured, not the loop: the designed loop at 50.4 kHz misses |S|max 6 dB by
           # 0.004 dB, and the timing scenario's hold keeps the command at 0 A
           "--allow-low-margin"]
    env = None
    if tree:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([tree] + [p for p in os.environ.get("PYTHONPATH", "").split(
            os.pathsep) if p])}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=duration + 120, env=env, cwd=tree or None)
    try:
        s = json.loads(r.stdout)
    except ValueError:
        return {"failure": f"hdd-hil run exit {r.returncode}: {(r.stderr.strip().splitlines() or [''])[-1]}"}
    t, d = s["timing"], s["details"]
    out = {"samples": t["samples"], "deadline_misses": t["deadline_misses"], "miss_rate": t["miss_rate"],
           "round_trip_us": t["round_trip_us"], "tick_lateness_us": t["tick_lateness_us"],
           "compute_us": t["compute_us"],
           "plant_slipped_fraction": (d.get("plant_slipped_ms", 0.0) / 1000 / d["loop_wall_s"])
           if d.get("loop_wall_s") else math.nan,
           "controller_stalled_fraction": (d.get("controller_stalled_ms", 0.0) / 1000 / d["loop_wall_s"])
           if d.get("loop_wall_s") else math.nan,
           "commands_skipped": d.get("commands_skipped"), "frames": s["frames"]}
    if r.returncode:
        out["failure"] = f"hdd-hil run exit {r.returncode}: {(r.stderr.strip().splitlines() or [''])[-1]}"
    return out


def one(rate: float, args, binary: Path | None, workdir: Path, c_first: bool) -> dict:
    period_us = 1e6 / rate
    load = rtbench.ForeignLoad().start()
    before = rtbench.floor_windows(args.duration / 2, period_us)
    runs: dict = {}
    sides = ("c", "python") if c_first else ("python", "c")
    if args.baseline:
        sides = ("c", "baseline", "python") if c_first else ("python", "baseline", "c")
    for side in sides:
        if side == "c":
            runs["c"] = run_c(binary, rate, args.duration, workdir) if binary else None
        elif side == "baseline":
            runs["baseline"] = run_python(rate, args.duration, args, args.baseline)
        else:
            runs["python"] = run_python(rate, args.duration, args)
    after = rtbench.floor_windows(args.duration / 2, period_us)
    other = load.stop()
    fl = rtbench.floor_stats([before, after], period_us)
    row = {"rate_hz": rate, "period_us": period_us, "order": "C first" if c_first else "Python first",
           "floor": {"controller_core_gaps_per_s": fl["controller_core_gaps_per_s"],
                     "lost_fraction": fl["controller_core_periods_lost_per_s"] / rate,
                     "alone_lost_fraction": fl["controller_alone_periods_lost_per_s"] / rate,
                     "max_gap_us": max(c["max_gap_us"] for c in fl["per_core"])},
           "other_cores": other["cores"], "other_top": other["top"], **runs}
    c, p = runs.get("c"), runs["python"]
    if c and "samples" in c and "samples" in p:
        row["miss_ratio"] = p["miss_rate"] / c["miss_rate"] if c["miss_rate"] else math.inf
        row["p50_ratio"] = p["round_trip_us"]["p50"] / c["round_trip_us"]["p50"]
        row["p99_ratio"] = p["round_trip_us"]["p99"] / c["round_trip_us"]["p99"]
    b = runs.get("baseline")
    if c and b and "samples" in c and "samples" in b:
        row["baseline_miss_ratio"] = b["miss_rate"] / c["miss_rate"] if c["miss_rate"] else math.inf
        row["baseline_p50_ratio"] = b["round_trip_us"]["p50"] / c["round_trip_us"]["p50"]
    return row


def _f(x, fmt="{:.1f}"):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def _side(s: dict | None) -> str:
    if s is None:
        return f"{'(no C)':>30}"
    if "samples" not in s:
        return f"{'FAILED':>30}"
    rt = s["round_trip_us"]
    return (f"{100 * s['miss_rate']:>6.2f} {_f(rt['p50']):>6} {_f(rt['p99']):>7} {_f(rt['p999']):>8} "
            f"{_f(100 * s['plant_slipped_fraction'], '{:.2f}'):>5}")


def table(rows: list[dict], built: str) -> str:
    head = (f"{'rate':>6} {'order':>12} | {'gap/s':>5} {'lost%':>6} | {'C miss%':>6} {'p50':>6} {'p99':>7} "
            f"{'p99.9':>8} {'slip%':>5} | {'Py miss%':>6} {'p50':>6} {'p99':>7} {'p99.9':>8} {'slip%':>5} | "
            f"{'miss Py/C':>9} {'p50 Py/C':>8} {'p99 Py/C':>8} | other")
    lines = [built, "", head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['rate_hz']:6.0f} {r['order']:>12} | {r['floor']['controller_core_gaps_per_s']:>5.0f} "
                     f"{100 * r['floor']['lost_fraction']:>6.2f} | {_side(r.get('c'))} | {_side(r['python'])} | "
                     f"{_f(r.get('miss_ratio'), '{:.2f}'):>9} {_f(r.get('p50_ratio'), '{:.2f}'):>8} "
                     f"{_f(r.get('p99_ratio'), '{:.2f}'):>8} | {r['other_cores']:.2f} cores"
                     + "".join(f"   {k}: {r[k]['failure']}" for k in ("c", "python")
                               if r.get(k) and "failure" in r[k]))
        if "baseline" in r:
            lines.append(f"{'':6} {'baseline':>12} | {'':>5} {'':>6} | {'':>30} | {_side(r['baseline'])} | "
                         f"{_f(r.get('baseline_miss_ratio'), '{:.2f}'):>9} {_f(r.get('baseline_p50_ratio'), '{:.2f}'):>8}")
    lines += [
        "",
        "miss%: periods without their command by the next tick; p50/p99/p99.9: round trip (command arrival - tick), us;",
        "slip%: share of the run the plant lost the CPU itself (its clock paused); floor: busy loop on both cores at "
        "once, half before and half after the runs: gap/s = gaps longer than one period per second on the controller's "
        "core, lost% = periods they cover; other: CPU used by processes outside this benchmark (cores).",
    ]
    for r in rows:
        if abs(r["rate_hz"] - TARGET_RATE) < 1 and "miss_ratio" in r:
            ok_m = r["miss_ratio"] <= TARGET_MISS_RATIO
            ok_p = r["p50_ratio"] <= TARGET_P50_RATIO
            lines.append(f"targets at 19.9 kHz ({r['order']}): Python miss rate {100 * r['python']['miss_rate']:.2f} % "
                         f"/ C {100 * r['c']['miss_rate']:.2f} % = {r['miss_ratio']:.2f} <= {TARGET_MISS_RATIO}: "
                         f"{'met' if ok_m else 'NOT met'}; round-trip p50 {r['python']['round_trip_us']['p50']:.1f} / "
                         f"{r['c']['round_trip_us']['p50']:.1f} us = {r['p50_ratio']:.2f} <= {TARGET_P50_RATIO}: "
                         f"{'met' if ok_p else 'NOT met'}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="10000,19900,26400,50400", help="comma-separated servo rates in Hz")
    ap.add_argument("--duration", type=float, default=5.0, help="seconds per loop run (default 5)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per rate, alternating which loop goes first")
    ap.add_argument("--controller", default="idcarc")
    ap.add_argument("--scenario", default="timing")
    ap.add_argument("--baseline", metavar="DIR", help="also run the Python loop of the source tree DIR (side by side)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        rates = [float(r) for r in args.rates.split(",") if r.strip()]
    except ValueError:
        print(f"c_vs_python.py: error: --rates {args.rates!r}: expected numbers", file=sys.stderr)
        return 2
    if args.duration <= 0 or args.repeat < 1 or not rates:
        print("c_vs_python.py: error: --duration > 0, --repeat >= 1 and at least one rate", file=sys.stderr)
        return 2
    workdir = Path(tempfile.mkdtemp(prefix="hdd-hil-c-ref-"))
    rows = []
    try:
        binary, built = build_c(workdir)
        print(built, file=sys.stderr, flush=True)
        for rep in range(args.repeat):
            for rate in rates:
                print(f"... {rate:g} Hz (repeat {rep + 1}): floor, {'C, Python' if rep % 2 == 0 else 'Python, C'}, "
                      f"floor ({args.duration:g} s each)", file=sys.stderr, flush=True)
                rows.append(one(rate, args, binary, workdir, c_first=rep % 2 == 0))
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    stamp = time.strftime("%Y-%m-%d %H:%M")
    if args.json:
        print(json.dumps(jsonable({"built": built, "time": stamp, "rows": rows}), indent=2))
    else:
        print(f"{stamp}, {os.cpu_count()} cpus; " + table(rows, built))
    return 0


if __name__ == "__main__":
    sys.exit(main())
