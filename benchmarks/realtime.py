#!/usr/bin/env python3
"""Realtime two-process runs next to the machine's own floor, measured in the same run.

    .venv/bin/python benchmarks/realtime.py [--rates 10000,20000,26400] [--duration 5]
                                            [--controller idcarc] [--scenario runout] [--rt] [--json]

For each rate, one after another:
  1. the floor: hdd_core.floor.measure_busy_loop (period_us = one servo period) in two
     processes at once, pinned to cores 0 and 1 - the load pattern of a run, where the
     plant and the controller each spin on one core - for half the duration;
  2. cyclictest (Debian rt-tests) at the same interval, when installed;
  3. the run: ``hdd-hil run --mode realtime`` of the scenario at that rate on the
     host-local bus (udp_multicast, TTL 0, its own port);
  4. the floor again for the other half (the floor brackets the run: this VM's stalls
     come and go by the minute); gaps longer than one period per second, per core, and
     the periods they cover, also only the part while the other core ran.

Reported: round-trip percentiles, compute time, deadline misses per period and per
second, miss bursts (runs of consecutive misses) per second, the plant's own slips, and
the ratio of misses per second to the floor's gaps per second (the same ratio as miss
rate per period to the floor's gap rate per period).  Targets at 20 kHz (issue 4):
median round trip <= 30 us; miss rate <= 1.5 x the floor's gap rate.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import socket
import subprocess
import sys
import time

import numpy as np

try:
    import hdd_hil  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hdd_core import floor  # noqa: E402
from hdd_core.output import jsonable  # noqa: E402
from hdd_core.errors import UserError  # noqa: E402
from hdd_hil.launcher import RunFailed, RunRequest, run  # noqa: E402

GROUP = "239.74.163.2"

_FLOOR_CHILD = r"""
import json, sys
from hdd_core import floor
from hdd_core.rt import pin_to_core
core, dur, period = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
pin_to_core(core)
r = floor.measure_busy_loop(dur, thresholds_us=[period], period_us=period, keep_gaps=True)
print(json.dumps({"core": core, "gaps_per_s_over_period": r["gaps_per_s_over_period"],
                  "gaps_over_period": r["gaps_over_period"], "duration_s": r["duration_s"],
                  "max_gap_us": r["max_gap_us"], "worst_gaps_us": r["worst_gaps_us"],
                  "dropped": r["dropped"], "gap_list_ns": r["gap_list_ns"]}))
"""




def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cpu_ticks() -> dict[int, tuple[str, int]]:
    """utime + stime (clock ticks) of every process, by pid."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                text = f.read()
        except OSError:
            continue
        comm = text[text.find("(") + 1:text.rfind(")")]
        fields = text[text.rfind(")") + 2:].split()
        out[int(d)] = (comm, int(fields[11]) + int(fields[12]))
    return out


def _ours(pid: int, me: int) -> bool:
    """pid is this benchmark or one of its descendants (the nodes, the floor children)."""
    while pid > 1:
        if pid == me:
            return True
        try:
            with open(f"/proc/{pid}/stat") as f:
                text = f.read()
        except OSError:
            return False
        pid = int(text[text.rfind(")") + 2:].split()[1])
    return False


class ForeignLoad:
    """CPU used by processes that are not this benchmark's, between start() and stop()."""

    def __init__(self):
        self.hz = os.sysconf("SC_CLK_TCK")

    def start(self):
        self.t0, self.before = time.monotonic(), _cpu_ticks()
        me = os.getpid()
        self.mine = {p for p in self.before if _ours(p, me)}
        return self

    def stop(self) -> dict:
        after, wall = _cpu_ticks(), time.monotonic() - self.t0
        me = os.getpid()
        used = []
        for pid, (comm, ticks) in after.items():
            if pid in self.mine or _ours(pid, me):
                continue
            d = ticks - self.before.get(pid, (comm, 0))[1] if pid in self.before else 0
            if d > 0:
                used.append((d / self.hz, comm, pid))
        used.sort(reverse=True)
        total = sum(u for u, _, _ in used)
        return {"wall_s": wall, "cpu_s": total, "cores": total / wall if wall else 0.0,
                "top": [{"comm": c, "pid": p, "cpu_s": u} for u, c, p in used[:3]]}


def floor_windows(duration_s: float, period_us: float) -> list[dict]:
    """One window of the busy-loop floor on both cores at once (cores 0 and 1 when there
    are two): the children's documents, gap lists included, plant core first."""
    cores = [0, 1] if (os.cpu_count() or 1) >= 2 else [0]
    procs = [subprocess.Popen([sys.executable, "-c", _FLOOR_CHILD, str(c), repr(duration_s), repr(period_us)],
                              stdout=subprocess.PIPE, text=True) for c in cores]
    per_core = []
    for p in procs:
        out, _ = p.communicate(timeout=duration_s + 60)
        if p.returncode != 0:
            raise RuntimeError(f"floor child failed (exit {p.returncode})")
        per_core.append(json.loads(out))
    return per_core


def floor_stats(windows: list[list[dict]], period_us: float) -> dict:
    """The floor over several windows (before and after the run): per-core gap rates, and
    the periods the controller's core lost, all of it and the part while the plant's
    core ran."""
    T_ns = period_us * 1000
    n_cores = len(windows[0])
    per_core = []
    for c in range(n_cores):
        docs = [w[c] for w in windows]
        dur = sum(d["duration_s"] for d in docs)
        n_gaps = sum(d["gaps_over_period"] for d in docs)
        per_core.append({"core": docs[0]["core"], "duration_s": dur, "gaps_over_period": n_gaps,
                         "gaps_per_s_over_period": n_gaps / dur,
                         "max_gap_us": max(d["max_gap_us"] for d in docs),
                         "worst_gaps_us": sorted((g for d in docs for g in d["worst_gaps_us"]), reverse=True)[:5],
                         "dropped": sum(d["dropped"] for d in docs)})
    lengths, alone = [], []
    for w in windows:
        ctrl, plant = w[-1], w[0]
        g = np.array([x for _, x in ctrl["gap_list_ns"]], dtype=float)
        lengths.append(g)
        # the part of each controller-core gap during which the plant's core was running: a gap
        # on both cores at once is the whole VM stopped, which the plant's clock slip absorbs
        alone.append(floor.alone_ns(ctrl["gap_list_ns"], plant["gap_list_ns"]).astype(float)
                     if n_cores > 1 else g)
    lengths, alone = np.concatenate(lengths), np.concatenate(alone)
    ctrl = per_core[-1]
    dur = ctrl["duration_s"]
    rates = [c["gaps_per_s_over_period"] for c in per_core]
    return {"period_us": period_us, "windows": len(windows), "per_core": per_core,
            "gaps_per_s_over_period_max": max(rates), "gaps_per_s_over_period_mean": sum(rates) / len(rates),
            "controller_core_gaps_per_s": ctrl["gaps_per_s_over_period"],
            # periods covered by the controller core's gaps longer than one period (a gap g covers g/T)
            "controller_core_periods_lost_per_s": float(lengths.sum() / T_ns / dur),
            # the same, counting only the time the plant's core was running meanwhile
            "controller_alone_periods_lost_per_s": float(alone.sum() / T_ns / dur),
            "controller_alone_gaps_per_s": float(np.count_nonzero(alone > T_ns) / dur),
            "dropped": sum(c["dropped"] for c in per_core)}


def one_rate(rate: float, args) -> dict:
    """Floor, cyclictest and run at ``rate``; repeated (up to --retries) while another
    process took more than --busy-cores of CPU during the floor or the run."""
    for attempt in range(args.retries + 1):
        row = _one_rate(rate, args)
        busy = max(row["foreign_floor"]["cores"], row["foreign_run"]["cores"])
        row["attempt"] = attempt + 1
        if busy <= args.busy_cores:
            return row
        top = (row["foreign_run"]["top"] or row["foreign_floor"]["top"] or [{"comm": "?"}])[0]["comm"]
        print(f"    another process ({top}) used {busy:.2f} cores meanwhile"
              + ("; again" if attempt < args.retries else "; keeping this one"), file=sys.stderr, flush=True)
        if attempt < args.retries:
            time.sleep(args.retry_wait)
    return row


def _one_rate(rate: float, args) -> dict:
    period_us = 1e6 / rate
    load = ForeignLoad().start()
    before = floor_windows(args.duration / 2, period_us)
    foreign_floor = load.stop()
    ct = floor.run_cyclictest(args.duration, max(1, int(round(period_us))), core=1 if (os.cpu_count() or 1) > 1 else 0)
    req = RunRequest(controller=args.controller, scenario=args.scenario, mode="realtime", rate_hz=rate,
                     duration_s=args.duration, bus=f"udp_multicast:{GROUP}:{_port()}", rt=args.rt,
                     timeout_s=args.timeout, wall_clock=args.wall_clock)
    failure = None
    load = ForeignLoad().start()
    try:
        s = run(req).summary
    except RunFailed as exc:
        failure, s = exc.reason, exc.summary
    foreign_run = load.stop()
    load = ForeignLoad().start()
    after = floor_windows(args.duration / 2, period_us)
    f2 = load.stop()
    foreign_floor = {**foreign_floor, "cores": max(foreign_floor["cores"], f2["cores"]),
                     "top": foreign_floor["top"] or f2["top"]}
    fl = floor_stats([before, after], period_us)
    row = {"rate_hz": rate, "period_us": period_us, "floor": fl, "cyclictest": ct, "failure": failure,
           "foreign_floor": foreign_floor, "foreign_run": foreign_run}
    if s is None:
        return row
    t, d = s["timing"], s["details"]
    dur = t["samples"] / rate if t["samples"] else math.nan
    floor_rate = fl["controller_core_gaps_per_s"]
    misses_per_s = t["deadline_misses"] / dur if dur else math.nan
    bursts_per_s = d["miss_bursts"] / dur if dur else math.nan
    row.update({
        "samples": t["samples"], "planned": d["n_steps"], "stable": s["stable"], "diverged": d["diverged"],
        "round_trip_us": t["round_trip_us"], "compute_us": t["compute_us"], "tick_lateness_us": t["tick_lateness_us"],
        "deadline_misses": t["deadline_misses"], "miss_rate": t["miss_rate"], "misses_per_s": misses_per_s,
        "miss_bursts": d["miss_bursts"], "miss_bursts_per_s": bursts_per_s,
        "late_applied": d["late_applied"], "longest_hold_periods": d["longest_hold_periods"],
        "plant_slips": s.get("details", {}).get("plant_slips"),
        "floor_gaps_per_s": floor_rate,
        "floor_gap_rate_per_period": floor_rate / rate,
        "miss_ratio_to_floor": misses_per_s / floor_rate if floor_rate else math.inf,
        "burst_ratio_to_floor": bursts_per_s / floor_rate if floor_rate else math.inf,
        "floor_periods_lost_per_s": fl["controller_core_periods_lost_per_s"],
        "floor_lost_fraction": fl["controller_core_periods_lost_per_s"] / rate,
        "controller_stalls": d.get("controller_stalls"),
        "loop_wall_s": d.get("loop_wall_s"),
        "controller_stalled_fraction": (d.get("controller_stalled_ms", 0.0) / 1000 / d["loop_wall_s"])
        if d.get("loop_wall_s") else math.nan,
        "plant_slipped_fraction": (d.get("plant_slipped_ms", 0.0) / 1000 / d["loop_wall_s"])
        if d.get("loop_wall_s") else math.nan,
        "miss_ratio_to_floor_periods": (misses_per_s / fl["controller_core_periods_lost_per_s"]
                                        if fl["controller_core_periods_lost_per_s"] else math.inf),
        "floor_alone_fraction": fl["controller_alone_periods_lost_per_s"] / rate,
        "miss_ratio_to_floor_alone": (misses_per_s / fl["controller_alone_periods_lost_per_s"]
                                      if fl["controller_alone_periods_lost_per_s"] else math.inf),
        "commands_skipped": d.get("commands_skipped"),
        "frames": s["frames"],
    })
    row["miss_ratio_to_controller_stalls"] = (row["miss_rate"] / row["controller_stalled_fraction"]
                                              if row["controller_stalled_fraction"] else math.inf)
    return row


def _f(x, fmt="{:.1f}"):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def table(rows: list[dict]) -> str:
    head = (f"{'rate':>6} {'samples':>13} {'rtt p50':>7} {'p99':>7} {'p99.9':>8} {'max':>7} {'comp':>5} "
            f"{'miss%':>6} {'burst/s':>7} | {'gap/s':>5} {'gap%':>5} {'ratio':>6} {'b.rat':>5} {'lost%':>6} "
            f"{'p.rat':>5} {'alone%':>6} {'a.rat':>5} | {'c.stall%':>8} {'s.rat':>5} {'slip%':>6} | {'cyc50':>5} {'cyc99':>5} {'cyc999':>6} | other")
    lines = [head, "-" * len(head)]
    for r in rows:
        ct = r.get("cyclictest") or {}
        ok = ct.get("ok")
        if "samples" not in r:
            lines.append(f"{r['rate_hz']:6.0f}  run failed without records: {r['failure']}")
            continue
        rt = r["round_trip_us"]
        pct = lambda x: _f(100 * x if x is not None else None, "{:.2f}")  # noqa: E731
        lines.append(
            f"{r['rate_hz']:6.0f} {r['samples']:>6}/{r['planned']:<6} {_f(rt['p50']):>7} {_f(rt['p99']):>7} "
            f"{_f(rt['p999']):>8} {_f(rt['max'] / 1000, '{:.1f}ms'):>7} {_f(r['compute_us']['p50']):>5} "
            f"{pct(r['miss_rate']):>6} {_f(r['miss_bursts_per_s'], '{:.0f}'):>7} | "
            f"{_f(r['floor_gaps_per_s'], '{:.0f}'):>5} {pct(r['floor_gap_rate_per_period']):>5} "
            f"{_f(r['miss_ratio_to_floor'], '{:.2f}'):>6} {_f(r['burst_ratio_to_floor'], '{:.2f}'):>5} "
            f"{pct(r['floor_lost_fraction']):>6} {_f(r['miss_ratio_to_floor_periods'], '{:.2f}'):>5} "
            f"{pct(r['floor_alone_fraction']):>6} {_f(r['miss_ratio_to_floor_alone'], '{:.2f}'):>5} | "
            f"{pct(r['controller_stalled_fraction']):>8} {_f(r['miss_ratio_to_controller_stalls'], '{:.2f}'):>5} "
            f"{pct(r['plant_slipped_fraction']):>6} | "
            f"{_f(ct.get('p50_us') if ok else None, '{:.0f}'):>5} {_f(ct.get('p99_us') if ok else None, '{:.0f}'):>5} "
            f"{_f(ct.get('p999_us') if ok else None, '{:.0f}'):>6} | "
            f"{max(r['foreign_floor']['cores'], r['foreign_run']['cores']):.2f} cores"
            + (f"   FAILED: {r['failure']}" if r.get("failure") else "")
            + ("   (diverged)" if r.get("diverged") else ""))
    lines += [
        "",
        "rtt: round trip at the plant (sample send -> command received), us; comp: controller decode + step + "
        "encode, us (p50);",
        "miss%: deadline misses per period; burst/s: runs of consecutive misses per second;",
        "floor (busy loop on the controller's core, both cores spinning, half before and half after the run): gap/s = gaps longer "
        "than one period per second,",
        "  gap% = the same per period, ratio = miss% / gap% (= misses/s / gaps/s), b.rat = bursts/s / gaps/s,",
        "  lost% = periods covered by the floor's gaps (a gap g covers g/T), p.rat = miss% / lost%;",
        "  alone% = the same, only while the plant's core ran (a stall of both cores is the VM stopped: the "
        "plant's clock slips, no miss), a.rat = miss% / alone%;",
        "in the run itself (share of the loop's wall time): c.stall% = the controller process lost the CPU while "
        "waiting (gaps > T/2),",
        "  s.rat = miss% / c.stall%; slip% = the plant process lost the CPU (its clock paused meanwhile);",
        "cyc: cyclictest latency at the period (SCHED_FIFO, sleeping), us; other: CPU used by processes outside "
        "this benchmark (cores).",
    ]
    for r in rows:
        if r["rate_hz"] == 20000 and "samples" in r:
            ok_rtt = r["round_trip_us"]["p50"] <= 30
            ok_miss = r["miss_ratio_to_floor"] <= 1.5
            lines.append(f"targets at 20 kHz: median round trip {_f(r['round_trip_us']['p50'])} us <= 30: "
                         f"{'met' if ok_rtt else 'NOT met'}; miss rate / floor gap rate "
                         f"{_f(r['miss_ratio_to_floor'], '{:.2f}')} <= 1.5: {'met' if ok_miss else 'NOT met'} "
                         f"(a loop missing exactly the periods the floor lost would score "
                         f"{_f(r['floor_lost_fraction'] / r['floor_gap_rate_per_period'] if r['floor_gap_rate_per_period'] else None, '{:.1f}')})"
                         f"; "
                         f"(bursts / gaps {_f(r['burst_ratio_to_floor'], '{:.2f}')}; misses / periods the floor "
                         f"lost {_f(r['miss_ratio_to_floor_periods'], '{:.2f}')}; misses / periods the floor's "
                         f"controller core lost alone {_f(r['miss_ratio_to_floor_alone'], '{:.2f}')}; "
                         f"misses / the controller's own "
                         f"stalls in the run {_f(r['miss_ratio_to_controller_stalls'], '{:.2f}')})")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="10000,20000,26400", help="comma-separated servo rates in Hz")
    ap.add_argument("--duration", type=float, default=5.0, help="seconds per measurement (default 5)")
    ap.add_argument("--controller", default="idcarc")
    ap.add_argument("--scenario", default="timing",
                    help="scenario (default timing: a hold that cannot run away during a machine stall)")
    ap.add_argument("--timeout", type=float, default=5.0, help="node silence timeout (default 5 s)")
    ap.add_argument("--rt", action="store_true", help="--rt for both nodes")
    ap.add_argument("--wall-clock", action="store_true", help="the plant's own stalls count as misses too")
    ap.add_argument("--retries", type=int, default=2,
                    help="repeat a rate this often while other processes load the machine (default 2)")
    ap.add_argument("--busy-cores", type=float, default=0.15,
                    help="'loaded': other processes used more than this many cores (default 0.15)")
    ap.add_argument("--retry-wait", type=float, default=20.0, help="seconds to wait before a repeat (default 20)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        rates = [float(r) for r in args.rates.split(",") if r.strip()]
    except ValueError:
        print(f"realtime.py: error: --rates {args.rates!r}: expected numbers", file=sys.stderr)
        return 2
    rows = []
    try:
        for rate in rates:
            print(f"... {rate:g} Hz: floor, cyclictest, run, floor ({args.duration:g} s, floor half before and half after)", file=sys.stderr, flush=True)
            rows.append(one_rate(rate, args))
    except UserError as exc:
        print(f"realtime.py: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(jsonable(rows), indent=2))
    else:
        print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
