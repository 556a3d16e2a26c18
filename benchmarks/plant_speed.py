#!/usr/bin/env python3
"""Plant stepping speed, in the form the real-time emulator uses.

    .venv/bin/python benchmarks/plant_speed.py [--steps 100000] [--repeats 7]
                                               [--batch 1000] [--batch-steps 2000] [--json]

Measures (time.perf_counter, median of --repeats runs, each after a reset):

* single plant, full paper model: linear part (10th order, exact ZOH with the split-period
  term) + Coulomb friction with stiction + Dahl pivot hysteresis + amplifier limit + RRO
  + NRRO (two shaping filters) + sensor noise + a force disturbance step; one
  ``plant.step(u)`` call per period as the emulator loop makes it:
    - ``fixed_tau``:    the arrival fraction fixed at construction (delay_fraction = 0.3);
    - ``variable_tau``: a new arrival fraction every step, ``plant.step(u, tau_k)``;
* a batch of --batch perturbed plants (+/-20 % gain, perturbed modes, friction and
  hysteresis) stepped together on numpy arrays: plant-steps per second.

Targets (issue 2): <= 5 us a step (>= 200 000 steps/s), 3 us the aim. The per-step
figures include the Python loop that calls ``step`` (the ``loop_overhead_us`` figure is that
loop with a no-op call, for reference). This is a shared VM: read the figures against
``benchmarks/floor.py``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

try:
    import rt_plant  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from rt_plant.disturbance import Disturbance, ForceEvent  # noqa: E402
from rt_plant.plant import Plant, PlantParams  # noqa: E402
from rt_plant.spec import load_plant  # noqa: E402

TARGET_US = 5.0
AIM_US = 3.0


def _commands(n: int, seed: int = 0) -> list[float]:
    """A track-following-like command: a few mA of slow motion plus small noise, so the
    friction switches between sticking and sliding."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)
    u = 2e-3 * np.sin(2 * np.pi * t / 2000.0) + 2e-5 * rng.standard_normal(n)
    u[n // 2: n // 2 + n // 10] = 5e-6 * np.sign(rng.standard_normal(n // 10))   # stuck stretch
    return [float(v) for v in u]


def _median_time(fn, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        times.append(fn())
    return statistics.median(times), times


def bench_single(spec, dt, dist, steps: int, repeats: int, variable: bool) -> dict:
    plant = Plant(spec, dt, dist, delay_fraction=0.3, horizon=steps + 2)
    u = _commands(steps)
    taus = [float(v) for v in np.random.default_rng(1).uniform(0.05, 0.95, steps)]

    def once() -> float:
        plant.reset(1)
        step = plant.step
        if variable:
            t0 = time.perf_counter()
            for uk, tk in zip(u, taus):
                step(uk, tk)
            return time.perf_counter() - t0
        t0 = time.perf_counter()
        for uk in u:
            step(uk)
        return time.perf_counter() - t0

    med, times = _median_time(once, repeats)
    us = med / steps * 1e6
    return {"us_per_step": us, "steps_per_s": steps / med, "steps": steps, "repeats": repeats,
            "min_us_per_step": min(times) / steps * 1e6, "max_us_per_step": max(times) / steps * 1e6,
            "meets_target": us <= TARGET_US, "meets_aim": us <= AIM_US}


def loop_overhead(steps: int, repeats: int) -> float:
    u = _commands(steps)
    taus = [0.5] * steps

    def noop(a, b=None):
        return None

    def once() -> float:
        t0 = time.perf_counter()
        for uk, tk in zip(u, taus):
            noop(uk, tk)
        return time.perf_counter() - t0

    return _median_time(once, repeats)[0] / steps * 1e6


def perturbed_params(spec, n: int, seed: int = 0) -> PlantParams:
    rng = np.random.default_rng(seed)
    nom = PlantParams.nominal(spec)
    g = rng.uniform(0.8, 1.2, n)                    # Set 3: +/-20 % gain
    pert = lambda v, rel: float(v) * rng.uniform(1 - rel, 1 + rel, n)  # noqa: E731
    full = lambda v: np.full(n, float(v))            # noqa: E731
    return PlantParams(alpha0=[pert(v, 0.05) for v in nom.alpha0],
                       alpha1=[pert(v, 0.2) for v in nom.alpha1],
                       n0=[v * g for v in nom.n0], n1=[v * g for v in nom.n1], rigid=nom.rigid,
                       viscous=full(nom.viscous), coulomb=pert(nom.coulomb, 0.3),
                       stick_velocity=full(nom.stick_velocity),
                       hyst_fc=pert(nom.hyst_fc, 0.3), hyst_sigma=pert(nom.hyst_sigma, 0.3),
                       current_limit=full(nom.current_limit), n_runs=n)


def bench_batch(spec, dt, dist, n: int, steps: int, repeats: int) -> dict:
    params = perturbed_params(spec, n)
    t0 = time.perf_counter()
    plant = Plant(spec, dt, dist, params=params, delay_fraction=0.3, horizon=steps + 2)
    build_s = time.perf_counter() - t0
    u1 = np.array(_commands(steps))
    gains = np.random.default_rng(2).uniform(0.9, 1.1, n)
    u = [u1[k] * gains for k in range(steps)]        # a different command per plant
    seeds = list(range(n))

    def once() -> float:
        plant.reset(seeds)
        step = plant.step
        t0 = time.perf_counter()
        for uk in u:
            step(uk)
        return time.perf_counter() - t0

    med, times = _median_time(once, repeats)
    return {"n_plants": n, "steps": steps, "repeats": repeats, "plant_steps_per_s": n * steps / med,
            "us_per_batch_step": med / steps * 1e6, "us_per_plant_step": med / steps / n * 1e6,
            "build_s": build_s}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", default="idcarc_paper", help="plant file or shipped name")
    ap.add_argument("--rate", type=float, default=None, help="servo rate, Hz (default: the plant's)")
    ap.add_argument("--steps", type=int, default=100_000, help="steps per single-plant repeat")
    ap.add_argument("--repeats", type=int, default=7, help="repeats (the median is reported)")
    ap.add_argument("--batch", type=int, default=1000, help="plants in the batch")
    ap.add_argument("--batch-steps", type=int, default=2000, help="steps per batch repeat")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    args = ap.parse_args(argv)

    spec = load_plant(args.plant)
    rate = args.rate or spec.default_rate_hz
    dt = 1.0 / rate
    dist = Disturbance.from_runout(spec.runout, force=(ForceEvent(0.01, 5e-4),))
    res = {
        "plant": spec.name, "sample_rate_hz": rate,
        "model": {"linear_order": 2 * len(spec.blocks), "coulomb_a": spec.friction.coulomb,
                  "hysteresis": spec.hysteresis.model, "rro_harmonics": len(dist.rro),
                  "nrro_filters": len(dist.nrro), "sensor_noise_m": dist.sensor_noise_m,
                  "force_events": len(dist.force)},
        "target_us_per_step": TARGET_US, "aim_us_per_step": AIM_US,
        "fixed_tau": bench_single(spec, dt, dist, args.steps, args.repeats, variable=False),
        "variable_tau": bench_single(spec, dt, dist, args.steps, args.repeats, variable=True),
        "loop_overhead_us": loop_overhead(args.steps, args.repeats),
        "batch": bench_batch(spec, dt, dist, args.batch, args.batch_steps, max(3, args.repeats // 2)),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "numpy": np.__version__},
    }
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"plant {spec.name!r} at {rate:.1f} Hz: order {res['model']['linear_order']} linear part + "
          f"Coulomb friction + {spec.hysteresis.model} hysteresis + {len(dist.rro)} RRO harmonics + "
          f"{len(dist.nrro)} NRRO filters + sensor noise + force step")
    print(f"  target <= {TARGET_US:g} us/step (>= {1e6 / TARGET_US:,.0f} steps/s), aim {AIM_US:g} us/step")
    for key, label in (("fixed_tau", "fixed tau (delay_fraction 0.3)"),
                       ("variable_tau", "variable tau per step")):
        r = res[key]
        verdict = "meets aim" if r["meets_aim"] else "meets target" if r["meets_target"] else "MISSES target"
        print(f"  single, {label:31s}: {r['us_per_step']:6.2f} us/step  {r['steps_per_s']:>10,.0f} steps/s"
              f"  (median of {r['repeats']} x {r['steps']} steps; min {r['min_us_per_step']:.2f}, "
              f"max {r['max_us_per_step']:.2f})  -> {verdict}")
    print(f"  (the calling loop alone: {res['loop_overhead_us']:.2f} us/step)")
    b = res["batch"]
    print(f"  batch of {b['n_plants']} perturbed plants: {b['plant_steps_per_s']:>12,.0f} plant-steps/s "
          f"({b['us_per_batch_step']:.1f} us per batch step, {b['us_per_plant_step'] * 1e3:.1f} ns per "
          f"plant-step; median of {b['repeats']} x {b['steps']} steps)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
