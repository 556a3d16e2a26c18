#!/usr/bin/env python3
"""Print this machine's timing floor, all measured in one run.

    .venv/bin/python benchmarks/floor.py [--duration 3] [--period-us 50] [--json]

Measures, one after another, each for --duration seconds:
  * the cost of the SCHED_FIFO <-> SCHED_OTHER switch of an rt Waiter;
  * a busy loop that only reads the clock (gaps per second over thresholds);
  * hdd_core.rt.Waiter lateness at --period-us for every --spin-us value,
    at SCHED_OTHER and (unless --no-rt) sleeping under SCHED_FIFO;
  * Debian's cyclictest at the same interval, when installed.
Read any real-time figure of the project against these, taken side by side.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys

try:
    import hdd_hil  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hdd_core import floor, rt  # noqa: E402
from hdd_core.output import jsonable  # noqa: E402
from hdd_core.errors import UserError  # noqa: E402




def _spins(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"--spin-us {text!r}: expected comma-separated microseconds") from None
    if not vals or any(v < 0 for v in vals):
        raise UserError(f"--spin-us {text!r}: expected values >= 0")
    return vals


def machine_info() -> dict:
    info = {"cpus": os.cpu_count(), "kernel": platform.release(),
            "python": platform.python_version(), "clock": "CLOCK_MONOTONIC"}
    try:
        with open("/proc/sys/kernel/sched_rt_runtime_us") as f:
            info["sched_rt_runtime_us"] = int(f.read())
    except (OSError, ValueError):
        pass
    return info


def run(args) -> dict:
    out: dict = {"machine": machine_info(), "duration_s": args.duration,
                 "period_us": args.period_us}
    out["pin"] = rt.pin_to_core(args.core)
    if args.mlock:
        out["mlock"] = rt.lock_memory()
    out["fifo_switch"] = floor.measure_fifo_switch(priority=args.priority)
    out["busy_loop"] = floor.measure_busy_loop(args.duration, period_us=args.period_us)
    waits = []
    for spin in _spins(args.spin_us):
        modes = [False] if args.no_rt else [False, True]
        for want_rt in modes:
            if want_rt and spin >= args.period_us:
                continue  # never sleeps: FIFO would change nothing
            waits.append(floor.measure_sleep_wakeup(args.duration, args.period_us,
                                                    spin_us=spin, rt=want_rt,
                                                    priority=args.priority))
    out["waiter"] = waits
    if args.no_cyclictest:
        out["cyclictest"] = "skipped"
    else:
        ct = floor.run_cyclictest(args.duration, int(round(args.period_us)),
                                  priority=args.priority, core=args.core)
        out["cyclictest"] = ct if ct is not None else "not installed (Debian package rt-tests)"
    return out


def _f(x, nd=1) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if isinstance(x, float) and math.isinf(x):
        return "overflow"
    return f"{x:.{nd}f}"


def print_text(r: dict) -> None:
    m = r["machine"]
    print(f"timing floor: {m['cpus']} cpus, Linux {m['kernel']}, Python {m['python']}, "
          f"{m['clock']}, sched_rt_runtime_us={m.get('sched_rt_runtime_us', '?')}")
    print(f"{r['pin']}; {r['duration_s']} s per measurement; period {r['period_us']} us")
    if "mlock" in r:
        print(r["mlock"])
    fs = r["fifo_switch"]
    print("\nSCHED_FIFO switch (us)        p50      p99     p999      max")
    if fs["ok"]:
        for k in ("to_fifo_us", "to_other_us", "pair_us"):
            s = fs[k]
            print(f"  {k:<26}{_f(s['p50'], 2):>7}  {_f(s['p99'], 2):>7}  "
                  f"{_f(s['p999'], 2):>7}  {_f(s['max'], 2):>7}")
    else:
        print(f"  {fs['message']}")
    b = r["busy_loop"]
    print(f"\nbusy loop ({b['iterations']} clock reads in {b['duration_s']:.2f} s)")
    print("  gaps/s  " + "  ".join(f">{k:>5} us" for k in b["gaps_per_s"])
          + f"  >{b['period_us']:g} us (period)")
    print("          " + "  ".join(f"{v:>9.1f}" for v in b["gaps_per_s"].values())
          + f"  {b['gaps_per_s_over_period']:>9.1f}")
    it = b["iteration_us"]
    print(f"  max gap {b['max_gap_us']:.1f} us; worst "
          + ", ".join(f"{g:.0f}" for g in b["worst_gaps_us"])
          + f" us; iteration p50 {it['p50']:.3f} us, p99 {it['p99']:.3f} us"
          + (f"; DROPPED {b['dropped']}" if b["dropped"] else ""))
    print(f"\nWaiter lateness at {r['period_us']:g} us period (us)")
    print("  spin_us  sched        wakeups      p50      p99     p999        max"
          "  >period  skipped")
    for w in r["waiter"]:
        L = w["lateness_us"]
        sched = "FIFO-sleep" if w["rt"] else ("OTHER (FIFO refused)" if "refused" in w["rt_message"]
                                              else "OTHER")
        print(f"  {w['spin_us']:>7g}  {sched:<11}{w['wakeups']:>9}  {_f(L['p50'], 2):>7}  "
              f"{_f(L['p99'], 2):>7}  {_f(L['p999']):>7}  {_f(L['max']):>9}  "
              f"{w['late_over_period']:>7}  {100 * w['skipped_fraction']:>6.2f}%")
    ct = r["cyclictest"]
    print(f"\ncyclictest at {round(r['period_us'])} us interval")
    if isinstance(ct, str):
        print(f"  {ct}")
    elif not ct["ok"]:
        print(f"  failed: {ct['error']}\n  ({ct['cmd']})")
    else:
        print(f"  cycles {ct['cycles']}  min {_f(ct['min_us'], 0)}  avg {_f(ct['avg_us'], 0)}  "
              f"p50 {_f(ct['p50_us'], 0)}  p99 {_f(ct['p99_us'], 0)}  "
              f"p99.9 {_f(ct['p999_us'], 0)}  max {_f(ct['max_us'], 0)} us  "
              f"(overflows >= {ct['hist_max_us']} us: {ct['overflows']})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=3.0,
                    help="seconds per measurement (default 3; about 6 measurements)")
    ap.add_argument("--period-us", type=float, default=50.0,
                    help="loop period for the waiter and cyclictest interval (default 50)")
    ap.add_argument("--spin-us", default="0,25,200",
                    help="comma-separated Waiter spin windows in us (default 0,25,200)")
    ap.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority (default 80)")
    ap.add_argument("--core", type=int, default=None, help="pin to this core")
    ap.add_argument("--no-rt", action="store_true", help="skip the SCHED_FIFO waiter runs")
    ap.add_argument("--no-cyclictest", action="store_true", help="do not run cyclictest")
    ap.add_argument("--mlock", action="store_true", help="mlockall first (best effort)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    try:
        if args.duration <= 0 or args.period_us <= 0:
            raise UserError("--duration and --period-us must be > 0")
        r = run(args)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(jsonable(r), indent=2))
    else:
        print_text(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
