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

Both loops run in each wait mode of ``--modes`` (default ``spin,sleep``; docs/realtime.md,
"Waiting"): ``spin`` busy-polls the whole period at normal priority (the C pair's original
form), ``sleep`` holds SCHED_FIFO where permitted and sleeps a share of every period (the
nodes' default since issue 19; ``c_ref ... sleep``).  Like with like: each mode's C pair and
Python loop, and every loop against the busy-polling C pair (the issue's reference).

Targets at 19.9 kHz (issues 14, 19): Python miss rate <= 1.5 x the busy-polling C pair's,
round-trip median <= 3 x, in the same run.  A C binary is never kept: it is built in a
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


def run_c(binary: Path, rate: float, duration: float, workdir: Path, mode: str = "spin") -> dict:
    rec = workdir / f"c_ref_{int(rate)}.rec"
    cores = _cores() or (0, 0)
    cmd = [str(binary), GROUP, str(rtbench._port()), repr(rate), repr(duration), str(rec),
           str(cores[0]), str(cores[1]), mode]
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
            "cpu_duty": {"plant": doc.get("plant_cpu_duty"), "controller": (doc.get("controller") or {}).get("cpu_duty")},
            "longest_hold_periods": _longest_run(miss.astype(bool)), "counts": doc}


def _longest_run(mask: np.ndarray) -> int:
    if not mask.any():
        return 0
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return int((np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).max())


def run_python(rate: float, duration: float, args, tree: str | None = None, mode: str = "sleep") -> dict:
    cmd = [sys.executable, "-m", "hdd_hil", "run", "--mode", "realtime", "--controller", args.controller,
           "--scenario", args.scenario, "--rate", repr(rate), "--duration", repr(duration),
           "--bus", f"udp_multicast:{GROUP}:{rtbench._port()}", "--timeout", "5", "--json",
           # the timing is measured, not the loop: the designed loop at 50.4 kHz misses |S|max 6 dB by
           # 0.004 dB, and the timing scenario's hold keeps the command at 0 A
           "--allow-low-margin"]
    if not tree:                        # a baseline tree from before issue 19 knows no --wait
        cmd += ["--wait", mode]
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
           "commands_skipped": d.get("commands_skipped"), "frames": s["frames"],
           "cpu_duty": d.get("cpu_duty"), "longest_hold_periods": d.get("longest_hold_periods"),
           "miss_causes": (d.get("misses") or {}).get("counts")}
    if r.returncode:
        out["failure"] = f"hdd-hil run exit {r.returncode}: {(r.stderr.strip().splitlines() or [''])[-1]}"
    return out


def one(rate: float, args, binary: Path | None, workdir: Path, c_first: bool) -> dict:
    """One pass at ``rate``: the floor, every (loop, mode) of ``args.modes`` (C and Python alternate
    in order between passes), the floor again; the ratios against the busy-polling C pair."""
    period_us = 1e6 / rate
    load = rtbench.ForeignLoad().start()
    before = rtbench.floor_windows(args.duration / 2, period_us)
    runs: dict = {}
    order = [("c", m) for m in args.modes] + [("python", m) for m in args.modes]
    if not c_first:
        order = order[len(args.modes):] + order[:len(args.modes)]
    if args.baseline:
        order.insert(len(order) // 2, ("baseline", "spin"))
    for side, mode in order:
        key = f"{side}_{mode}" if side != "baseline" else "baseline"
        if side == "c":
            runs[key] = run_c(binary, rate, args.duration, workdir, mode) if binary else None
        elif side == "baseline":
            runs[key] = run_python(rate, args.duration, args, args.baseline)
        else:
            runs[key] = run_python(rate, args.duration, args, mode=mode)
    after = rtbench.floor_windows(args.duration / 2, period_us)
    other = load.stop()
    fl = rtbench.floor_stats([before, after], period_us)
    row = {"rate_hz": rate, "period_us": period_us, "order": "C first" if c_first else "Python first",
           "floor": {"controller_core_gaps_per_s": fl["controller_core_gaps_per_s"],
                     "lost_fraction": fl["controller_core_periods_lost_per_s"] / rate,
                     "alone_lost_fraction": fl["controller_alone_periods_lost_per_s"] / rate,
                     "max_gap_us": max(c["max_gap_us"] for c in fl["per_core"])},
           "other_cores": other["cores"], "other_top": other["top"], "runs": runs}
    ref = runs.get("c_spin")                 # the busy-polling C pair: the reference
    row["ratios"] = {}
    for key, r in runs.items():
        if not r or "samples" not in r or key == "c_spin":
            continue
        out = {}
        for name, c in (("vs_c_spin", ref), ("vs_c_same_mode", runs.get("c_" + key.split("_", 1)[-1]))):
            if c and "samples" in c and c is not r:
                out[name] = {"miss": r["miss_rate"] / c["miss_rate"] if c["miss_rate"] else math.inf,
                             "p50": r["round_trip_us"]["p50"] / c["round_trip_us"]["p50"]}
        row["ratios"][key] = out
    return row


def _f(x, fmt="{:.1f}"):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def _side(s: dict | None) -> str:
    if s is None:
        return f"{'(no C)':>44}"
    if "samples" not in s:
        return f"{'FAILED: ' + s.get('failure', '')[:36]:>44}"
    rt = s["round_trip_us"]
    duty = s.get("cpu_duty") or {}
    dd = "/".join(_f(100 * v, "{:.0f}") if v is not None else "-" for v in (duty.get("plant"), duty.get("controller")))
    return (f"{100 * s['miss_rate']:>6.2f} {s.get('longest_hold_periods', 0) or 0:>5} {_f(rt['p50']):>6} "
            f"{_f(rt['p99']):>7} {_f(100 * s['plant_slipped_fraction'], '{:.2f}'):>5} {dd:>7}")


def table(rows: list[dict], built: str) -> str:
    head = (f"{'rate':>6} {'order':>12} | {'gap/s':>5} {'lost%':>6} | {'loop':>13} | {'miss%':>6} {'hold':>5} "
            f"{'p50':>6} {'p99':>7} {'slip%':>5} {'duty%':>7} | {'miss/Cspin':>10} {'p50/Cspin':>9} "
            f"{'miss/C':>7} {'p50/C':>6} | other")
    lines = [built, "", head, "-" * len(head)]
    for r in rows:
        first = True
        for key, run in r["runs"].items():
            rat = r["ratios"].get(key, {})
            a, b = rat.get("vs_c_spin", {}), rat.get("vs_c_same_mode", {})
            lead = (f"{r['rate_hz']:6.0f} {r['order']:>12} | {r['floor']['controller_core_gaps_per_s']:>5.0f} "
                    f"{100 * r['floor']['lost_fraction']:>6.2f}") if first else f"{'':6} {'':>12} | {'':>5} {'':>6}"
            lines.append(f"{lead} | {key.replace('_', ' '):>13} | {_side(run)} | {_f(a.get('miss'), '{:.2f}'):>10} "
                         f"{_f(a.get('p50'), '{:.2f}'):>9} {_f(b.get('miss'), '{:.2f}'):>7} {_f(b.get('p50'), '{:.2f}'):>6}"
                         + (f" | {r['other_cores']:.2f} cores" if first else ""))
            first = False
    lines += [
        "",
        "loop: which pair and how it waits (spin: busy-polling at normal priority; sleep: SCHED_FIFO, a share of every "
        "period asleep); miss%: periods without their command by the next tick; hold: the longest run of them; "
        "p50/p99: round trip (command arrival - tick), us; slip%: share of the run the plant lost the CPU itself (its "
        "clock paused); duty%: each process's CPU time over the loop's wall time (plant/controller); miss/Cspin, "
        "p50/Cspin: against the busy-polling C pair; miss/C, p50/C: against the C pair in the same mode; floor: busy "
        "loop on both cores at once, half before and half after the runs: gap/s = gaps longer than one period per "
        "second on the controller's core, lost% = periods they cover; other: CPU used by processes outside this "
        "benchmark (cores).",
    ]
    for r in rows:
        if abs(r["rate_hz"] - TARGET_RATE) >= 1:
            continue
        for key in [k for k in r["ratios"] if k.startswith("python")]:
            a = r["ratios"][key].get("vs_c_spin")
            if not a:
                continue
            ok_m, ok_p = a["miss"] <= TARGET_MISS_RATIO, a["p50"] <= TARGET_P50_RATIO
            py, c = r["runs"][key], r["runs"]["c_spin"]
            lines.append(f"targets at 19.9 kHz ({r['order']}, {key.replace('_', ' ')}): miss rate "
                         f"{100 * py['miss_rate']:.2f} % / busy-polling C {100 * c['miss_rate']:.2f} % = {a['miss']:.2f} "
                         f"<= {TARGET_MISS_RATIO}: {'met' if ok_m else 'NOT met'}; round-trip p50 "
                         f"{py['round_trip_us']['p50']:.1f} / {c['round_trip_us']['p50']:.1f} us = {a['p50']:.2f} <= "
                         f"{TARGET_P50_RATIO}: {'met' if ok_p else 'NOT met'}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="10000,19900,26400,50400", help="comma-separated servo rates in Hz")
    ap.add_argument("--duration", type=float, default=5.0, help="seconds per loop run (default 5)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per rate, alternating which loop goes first")
    ap.add_argument("--controller", default="idcarc")
    ap.add_argument("--scenario", default="timing")
    ap.add_argument("--baseline", metavar="DIR", help="also run the Python loop of the source tree DIR (side by side)")
    ap.add_argument("--modes", default="spin,sleep", help="wait modes to run both loops in (default spin,sleep)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        rates = [float(r) for r in args.rates.split(",") if r.strip()]
    except ValueError:
        print(f"c_vs_python.py: error: --rates {args.rates!r}: expected numbers", file=sys.stderr)
        return 2
    args.modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not args.modes or any(m not in ("spin", "sleep") for m in args.modes):
        print(f"c_vs_python.py: error: --modes: spin and/or sleep", file=sys.stderr)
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
                print(f"... {rate:g} Hz (repeat {rep + 1}): floor, {'C, Python' if rep % 2 == 0 else 'Python, C'} "
                      f"({'/'.join(args.modes)}), floor ({args.duration:g} s each)", file=sys.stderr, flush=True)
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
