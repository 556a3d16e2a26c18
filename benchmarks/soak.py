#!/usr/bin/env python3
"""Soak: a long realtime run with recording, next to the machine's floor (not in CI).

    .venv/bin/python benchmarks/soak.py [--minutes 10] [--scenario workload] [--controller idcarc]
                                        [--floor-s 30] [--out out/soak] [--keep-rrd] [--json]

1. the busy-loop floor on both cores (``benchmarks/realtime.py``'s windows) for half of
   ``--floor-s``;
2. ``hdd-hil run --mode realtime --out out/soak/soak.rrd`` of the scenario for
   ``--minutes`` in real time (the ``workload`` scenario: its seeks, then track following
   under runout for the rest), while a thread samples every 5 s the resident memory (RSS)
   of every process of the run: the two nodes, their telemetry sidecars and the recorder;
3. the floor again for the other half.

Reported: whether the recording is complete (every sample of every stream received, no
gap), the RSS of each process at the start and the end and its slope (least squares over
the samples after the first minute, MB per minute: flat means no leak), the run's
deadline-miss rate and bursts next to the floor's gaps (per second and in periods lost,
the same readings as ``benchmarks/realtime.py``), the in-run stall and slip figures, the
safe-state episodes and the rejected frames.  The machine is shared: the script also
reports the CPU other processes used during the run.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from hdd_core.output import jsonable  # noqa: E402
from hdd_hil.launcher import RunFailed, RunRequest, TelemetryOptions, run  # noqa: E402

import realtime as rtbench  # noqa: E402  (benchmarks/realtime.py: the floor windows)


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    return kids


def _rss_mb(pid: int) -> tuple[float, float] | None:
    """(VmRSS, RssAnon) in MB: RssAnon is the process's private memory, the part a leak grows;
    VmRSS also counts shared pages it touched (a sidecar's view of its node's records)."""
    got = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(("VmRSS:", "RssAnon:")):
                got[line.split(":")[0]] = int(line.split()[1]) / 1024
    except OSError:
        return None
    return (got["VmRSS"], got.get("RssAnon", got["VmRSS"])) if "VmRSS" in got else None


def _name(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    args = [c.decode(errors="replace") for c in cmd if c]
    for mod in ("rt_plant", "rt_controller", "telemetry.sidecar", "telemetry"):
        if mod in args:
            if mod == "telemetry.sidecar":
                return "sidecar"
            return {"rt_plant": "plant", "rt_controller": "controller", "telemetry": "recorder"}[mod]
    return args[0].rsplit("/", 1)[-1] if args else "?"


class RssSampler(threading.Thread):
    """Every ``every_s``: RSS of the given roots and all their descendants."""

    def __init__(self, every_s: float = 5.0):
        super().__init__(daemon=True)
        self.every_s, self.roots = every_s, set()
        self.samples: dict[str, list[tuple[float, float]]] = {}
        self.stop_ev = threading.Event()
        self.t0 = time.monotonic()

    def add(self, pid: int) -> None:
        self.roots.add(pid)

    def run(self) -> None:
        while not self.stop_ev.wait(self.every_s):
            kids = _children()
            todo, seen = list(self.roots), set()
            while todo:
                p = todo.pop()
                if p in seen:
                    continue
                seen.add(p)
                todo += kids.get(p, [])
            t = (time.monotonic() - self.t0) / 60
            for p in seen:
                mb = _rss_mb(p)
                if mb is not None:
                    self.samples.setdefault(f"{_name(p)}:{p}", []).append((t, *mb))

    def report(self, skip_min: float = 1.0) -> dict:
        out = {}
        for key, pts in sorted(self.samples.items()):
            a = np.array(pts)
            late = a[a[:, 0] >= skip_min] if np.count_nonzero(a[:, 0] >= skip_min) >= 3 else a
            fit = len(late) >= 3
            out[key] = {"first_mb": float(a[0, 1]), "last_mb": float(a[-1, 1]), "max_mb": float(a[:, 1].max()),
                        "anon_first_mb": float(a[0, 2]), "anon_last_mb": float(a[-1, 2]), "samples": len(a),
                        "slope_mb_per_min": float(np.polyfit(late[:, 0], late[:, 1], 1)[0]) if fit else None,
                        "anon_slope_mb_per_min": float(np.polyfit(late[:, 0], late[:, 2], 1)[0]) if fit else None}
        return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--scenario", default="workload")
    ap.add_argument("--controller", default="idcarc")
    ap.add_argument("--rate", type=float, default=None)
    ap.add_argument("--floor-s", type=float, default=30.0, help="floor measured before + after (half each)")
    ap.add_argument("--out", default="out/soak")
    ap.add_argument("--keep-rrd", action="store_true", help="keep the recording (about 10 MB per second)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rrd = out / "soak.rrd"
    duration = a.minutes * 60
    from hdd_scenario.scenario import load_scenario

    scn = load_scenario(a.scenario, rate_hz=a.rate, duration_s=duration)
    period_us = 1e6 / scn.rate_hz
    print(f"soak: {a.controller} on {scn.name}, {duration:g} s at {scn.rate_hz:g} Hz ({scn.n_steps} samples), "
          f"recording {rrd}", file=sys.stderr, flush=True)
    windows = []
    print(f"  floor {a.floor_s / 2:g} s ...", file=sys.stderr, flush=True)
    windows.append(rtbench.floor_windows(a.floor_s / 2, period_us))
    sampler = RssSampler()          # the run's processes (this one is the launcher: it loads the records at the end)

    def on_recorder(ready):
        if ready.get("pid"):
            sampler.add(int(ready["pid"]))

    def on_start(nodes, choice):
        for n in nodes.values():
            sampler.add(n.proc.pid)
        sampler.start()

    foreign = rtbench.ForeignLoad()
    if foreign is not None:
        foreign.start()
    t0 = time.monotonic()
    print(f"  run {duration:g} s ...", file=sys.stderr, flush=True)
    failed = None
    try:
        res = run(RunRequest(controller=a.controller, scenario=a.scenario, rate_hz=a.rate, duration_s=duration,
                             timeout_s=10.0, telemetry=TelemetryOptions(record=str(rrd), report_timeout_s=600.0)),
                  on_start=on_start, on_recorder=on_recorder)
        summary = res.summary
    except RunFailed as exc:
        failed = exc.reason
        summary = exc.summary
    wall = time.monotonic() - t0
    sampler.stop_ev.set()
    other = foreign.stop() if foreign is not None else None
    print(f"  floor {a.floor_s / 2:g} s ...", file=sys.stderr, flush=True)
    windows.append(rtbench.floor_windows(a.floor_s / 2, period_us))
    fl = rtbench.floor_stats(windows, period_us)
    doc = {"scenario": scn.name, "controller": a.controller, "rate_hz": scn.rate_hz, "duration_s": duration,
           "wall_s": wall, "failed": failed, "rss": sampler.report(), "floor": fl, "other_processes": other}
    if summary:
        t, d, tm = summary["timing"], summary["details"], summary.get("telemetry") or {}
        n = t["samples"]
        misses = t["deadline_misses"]
        doc["run"] = {
            "samples": n, "n_steps": d["n_steps"], "outcome": summary.get("outcome"),
            "deadline_misses": misses, "miss_rate": t["miss_rate"], "miss_bursts": d["miss_bursts"],
            "bursts_per_s": d["miss_bursts"] / duration, "misses_per_s": misses / duration,
            "round_trip_us": t["round_trip_us"], "controller_stalled_ms": d["controller_stalled_ms"],
            "controller_stalls": d["controller_stalls"], "plant_slips": d["plant_slips"],
            "plant_slipped_ms": d["plant_slipped_ms"], "safe_state": d["safe_state"],
            "rejected": summary["frames"]["rejected"], "stable": summary["stable"], "diverged": d["diverged"]}
        doc["recording"] = {"complete": tm.get("complete"), "gaps": tm.get("gaps"),
                            "streams": tm.get("streams"),
                            "lost_samples": sum(max(0, (v.get("expected_samples") or 0) - (v.get("received_samples")
                                                                                          or 0))
                                                for v in (tm.get("streams") or {}).values()),
                            "rrd_mb": rrd.stat().st_size / 1e6 if rrd.exists() else None}
        doc["readings"] = {
            "misses_per_s / floor_gaps_per_s": (misses / duration) / fl["controller_core_gaps_per_s"]
            if fl["controller_core_gaps_per_s"] else None,
            "bursts_per_s / floor_gaps_per_s": (d["miss_bursts"] / duration) / fl["controller_core_gaps_per_s"]
            if fl["controller_core_gaps_per_s"] else None,
            "misses / floor_periods_lost": (misses / duration) / fl["controller_core_periods_lost_per_s"]
            if fl["controller_core_periods_lost_per_s"] else None,
            "misses / floor_alone_periods_lost": (misses / duration) / fl["controller_alone_periods_lost_per_s"]
            if fl["controller_alone_periods_lost_per_s"] else None,
        }
    if not a.keep_rrd and rrd.exists():
        rrd.unlink()
    (out / "soak.json").write_text(json.dumps(jsonable(doc), indent=1))
    if a.json:
        print(json.dumps(jsonable(doc), indent=1))
        return 0 if not failed else 3
    print(f"soak {doc['scenario']} {duration:g} s at {scn.rate_hz:g} Hz: wall {wall:.0f} s"
          + (f"; FAILED: {failed}" if failed else ""))
    if "run" in doc:
        r, rec = doc["run"], doc["recording"]
        print(f"  recording: complete={rec['complete']}, gaps={rec['gaps']}, samples lost={rec['lost_samples']}, "
              f"{rec['rrd_mb']:.0f} MB" if rec["rrd_mb"] else f"  recording: {rec}")
        print(f"  run: {r['samples']}/{r['n_steps']} samples, misses {r['deadline_misses']} "
              f"({100 * r['miss_rate']:.3f} %), {r['miss_bursts']} bursts ({r['bursts_per_s']:.2f}/s), "
              f"rtt p50 {r['round_trip_us']['p50']:.1f} us; controller stalled {r['controller_stalled_ms']:.0f} ms "
              f"in {r['controller_stalls']} stalls; plant slipped {r['plant_slipped_ms']:.0f} ms; "
              f"safe state {r['safe_state']['entries']}x ({r['safe_state']['periods']} periods)"
              + ("; DIVERGED (the run ended early)" if r["diverged"] else ""))
        print(f"  floor (controller core): {fl['controller_core_gaps_per_s']:.1f} gaps/s over one period, "
              f"{fl['controller_core_periods_lost_per_s']:.1f} periods lost/s "
              f"({fl['controller_alone_periods_lost_per_s']:.1f} while the plant core ran)")
        print("  readings: " + ", ".join(f"{k} {v:.2f}" for k, v in doc["readings"].items() if v is not None))
    def _s(x):
        return "-" if x is None else f"{x:.2f}"
    print("  RSS [MB] (private in brackets): " + "; ".join(
        f"{k} {v['first_mb']:.0f} -> {v['last_mb']:.0f} ({v['anon_first_mb']:.0f} -> {v['anon_last_mb']:.0f}), slope "
        f"{_s(v['slope_mb_per_min'])} ({_s(v['anon_slope_mb_per_min'])}) MB/min" for k, v in doc["rss"].items()))
    if other:
        print(f"  other processes used {other.get('cores', 0):.2f} cores during the run")
    return 0 if not failed else 3


if __name__ == "__main__":
    sys.exit(main())
