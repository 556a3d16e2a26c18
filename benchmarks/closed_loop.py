#!/usr/bin/env python3
"""Closed-loop simulation speed: one offline run, and the batched robust run.

    python benchmarks/closed_loop.py [--runs 1000] [--repeats 5] [--json]

* single: plant + controller (+ quantization, recording) steps per second of
  ``run_closed_loop`` on set2 (target >= 100 000 steps/s);
* batch: ``run_closed_loop`` over N perturbed plants stepped together, recording what
  the indices need (as ``hdd-hil robust`` does); run-steps per
  second = N x steps / wall time, with the one-off set-up (plant sampling, ZOH of every
  section of every plant, noise generation) reported apart (target >= 5 000 000 with
  N = 1000).

Medians of ``--repeats`` repeats, measured side by side in one run.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rt_controller.robust import run_seeds, sample_params  # noqa: E402
from rt_controller.scenario import load_scenario  # noqa: E402
from rt_controller.simulate import run_closed_loop  # noqa: E402
from rt_plant.plant import Plant  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scenario", default="set2")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    scn = load_scenario(a.scenario, duration_s=0.05)
    out = {"scenario": scn.name, "steps": scn.n_steps, "runs": a.runs, "single": {}, "batch": {}}
    for c in ("arc", "dcarc", "idcarc", "msc"):
        rates = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            run_closed_loop(scn, c)
            rates.append(scn.n_steps / (time.perf_counter() - t0))
        out["single"][c] = statistics.median(rates)
    for c in ("arc", "idcarc", "msc"):
        setups, rates = [], []
        for _ in range(max(1, a.repeats // 2)):
            t0 = time.perf_counter()
            params = sample_params(scn, a.runs)
            Plant(scn.plant, scn.dt, scn.disturbance, params=params, delay_fraction=scn.delay_fraction,
                  horizon=scn.n_steps + 2).reset(run_seeds(scn, a.runs))
            setup = time.perf_counter() - t0
            t0 = time.perf_counter()
            run_closed_loop(scn, c, params=params, seeds=run_seeds(scn, a.runs), full_record=False)
            total = time.perf_counter() - t0
            setups.append(setup)
            rates.append(a.runs * scn.n_steps / max(total - setup, 1e-9))
        out["batch"][c] = {"run_steps_per_s": statistics.median(rates), "setup_s": statistics.median(setups)}
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"closed-loop speed on {scn.name}, {scn.n_steps} steps, medians of {a.repeats} (targets in brackets)")
    for c, r in out["single"].items():
        print(f"  single  {c:7s} {r:12,.0f} steps/s      [>= 100,000]")
    for c, r in out["batch"].items():
        print(f"  batch   {c:7s} {r['run_steps_per_s']:12,.0f} run-steps/s  [>= 5,000,000]  "
              f"N = {a.runs}, set-up {r['setup_s'] * 1e3:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
