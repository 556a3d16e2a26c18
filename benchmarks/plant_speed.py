#!/usr/bin/env python3
"""Plant stepping speed, in the form the real-time emulator uses.

    .venv/bin/python benchmarks/plant_speed.py [--steps 100000] [--repeats 7]
                                               [--batch 1000] [--batch-steps 2000]
                                               [--modes 5,10,16,20] [--json]

Measures (time.perf_counter, median of --repeats runs, each after a reset):

* single plant, full paper model: linear part (10th order, exact ZOH with the split-period
  term) + Coulomb friction with stiction + Dahl pivot hysteresis + amplifier limit + RRO
  + NRRO (two shaping filters) + sensor noise + a force disturbance step; one
  ``plant.step(u)`` call per period as the emulator loop makes it:
    - ``fixed_tau``:    the arrival fraction fixed at construction (delay_fraction = 0.3);
    - ``variable_tau``: a new arrival fraction every step, ``plant.step(u, tau_k)``;
* a batch of --batch perturbed plants (+/-20 % gain, perturbed modes, friction and
  hysteresis) stepped together on numpy arrays: plant-steps per second, with the fixed
  arrival fraction and with every run its own per step (``Plant.step(u, tau_array)``);
* modal plants of N resonant modes plus the rigid body (``--modes``, built here: modes
  spread log-uniformly over 1.5 .. 22 kHz, damping 0.5-3 %, alternating-sign residues),
  with the paper plant's friction, hysteresis and disturbances: fixed and per-step tau;
* the linear update alone, for the 16-mode plant, three ways (``alternatives``): the
  Python loop over sections that ``Plant.step`` ran before the kernel (reproduced here),
  one numpy matrix update (block-diagonal Phi, Gamma, H(tau) from numpy's vectorised
  closed form), and the numba kernel ``Plant.step`` uses (:mod:`rt_plant.kernel`).

Targets (issue 2): <= 5 us a step (>= 200 000 steps/s), 3 us the aim; issue 12: a 16-mode
plant in <= 3 us with a per-step arrival time. The per-step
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

import cmath  # noqa: E402
import dataclasses  # noqa: E402
import math  # noqa: E402

import numpy as np  # noqa: E402

from rt_plant.disturbance import Disturbance, ForceEvent  # noqa: E402
from rt_plant.plant import Plant, PlantParams  # noqa: E402
from rt_plant.spec import Block, load_plant  # noqa: E402

TARGET_US = 5.0
AIM_US = 3.0
MODES_TARGET_US = 3.0      # issue 12: 16 modes, per-step arrival time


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


def modal_plant(base, n_modes: int, seed: int = 0):
    """``base`` with its linear part replaced by a rigid body 1/(J s^2 + B s) (its design's J,
    B) plus ``n_modes`` resonances log-uniform over 1.5 .. 22 kHz (damping 0.5..3 %, residues of
    alternating sign, 2..20 % of the rigid body's at each mode)."""
    rng = np.random.default_rng([seed, n_modes])
    J, B = base.design.J, base.design.B
    blocks = [Block(alpha0=0.0, alpha1=B / J, n0=1.0 / J, n1=0.0, label="rigid")]
    for i, f in enumerate(np.geomspace(1500.0, 22000.0, n_modes)):
        w = 2 * math.pi * f
        zeta = rng.uniform(0.005, 0.03)
        kappa = (-1) ** i * rng.uniform(0.02, 0.2)
        blocks.append(Block(alpha0=w * w, alpha1=2 * zeta * w, n0=kappa / J, n1=0.0, label=f"mode {f:.0f} Hz"))
    return dataclasses.replace(base, blocks=tuple(blocks), name=f"{base.name}+{n_modes} modes", form="modal")


def bench_modes(base, dt, dist, modes: list[int], steps: int, repeats: int) -> list[dict]:
    out = []
    for m in modes:
        spec = modal_plant(base, m)
        out.append({"modes": m, "sections": len(spec.blocks), "linear_order": 2 * len(spec.blocks),
                    "fixed_tau": bench_single(spec, dt, dist, steps, repeats, variable=False),
                    "variable_tau": bench_single(spec, dt, dist, steps, repeats, variable=True)})
    return out


def bench_alternatives(spec, dt, steps: int, repeats: int) -> dict:
    """The linear update alone (every section, split-period term at a per-step tau, y), three
    ways, us per step. Each returns its final y, checked against the others."""
    a0 = np.array([b.alpha0 for b in spec.blocks])
    a1 = np.array([b.alpha1 for b in spec.blocks])
    n0 = np.array([b.n0 for b in spec.blocks])
    n1 = np.array([b.n1 for b in spec.blocks])
    nb = len(a0)
    from rt_plant.linear import zoh
    P11, P12, P21, P22, G1, G2 = zoh(a0, a1, dt)
    u = _commands(steps)
    taus = [float(v) for v in np.random.default_rng(1).uniform(0.05, 0.95, steps)]
    res = {}

    # 1. the Python loop over sections with cmath closed-form H (Plant.step before the kernel)
    sections = [(float(P11[b]), float(P12[b]), float(P21[b]), float(P22[b]), float(G1[b]), float(G2[b]),
                 float(n0[b]), float(n1[b]), b) for b in range(nb)]
    res_poles, rig = [], []
    for i, (x0, x1) in enumerate(zip(a0, a1)):
        if x0 == 0.0:
            rig.append((i, float(x1)))
        else:
            sg, om = -x1 / 2.0, math.sqrt(4.0 * x0 - x1 * x1) / 2.0
            res_poles.append((i, complex(sg, om), 1.0 / x0, sg / om, 1.0 / om))

    def python_loop() -> tuple[float, float]:
        x1, x2 = [0.0] * nb, [0.0] * nb
        h1, h2 = [0.0] * nb, [0.0] * nb
        u_old = 0.0
        cexp = cmath.exp
        y = 0.0
        t0 = time.perf_counter()
        for uk, tau in zip(u, taus):
            s_ = (1.0 - tau) * dt
            for i, lam, c1, c2, c3 in res_poles:
                q = cexp(lam * s_)
                qi = q.imag
                h1[i] = (1.0 - q.real + qi * c2) * c1
                h2[i] = qi * c3
            for i, a in rig:
                h = -math.expm1(-a * s_) / a
                h2[i] = h
                h1[i] = (s_ - h) / a
            w, du = u_old, uk - u_old
            y = 0.0
            for p11, p12, p21, p22, g1, g2, c0, c1_, b in sections:
                a, c = x1[b], x2[b]
                a, c = p11 * a + p12 * c + g1 * w + h1[b] * du, p21 * a + p22 * c + g2 * w + h2[b] * du
                x1[b] = a
                x2[b] = c
                y = y + (c0 * a + c1_ * c)
            u_old = uk
        return time.perf_counter() - t0, y

    # 2. numpy: the sections as arrays, one vectorised update per step, H in closed form with
    #    numpy's ufuncs on every section at once (the rigid body's entry replaced after)
    rig_i = int(np.nonzero(a0 == 0.0)[0][0])
    res_m = a0 != 0.0
    sg = np.where(res_m, -a1 / 2.0, 0.0)
    om = np.sqrt(np.where(res_m, 4.0 * a0 - a1 * a1, 1.0)) / 2.0
    inv_a0 = np.where(res_m, 1.0 / np.where(res_m, a0, 1.0), 0.0)
    s_w, inv_w = sg / om, 1.0 / om
    a_r = float(a1[rig_i])

    def numpy_update() -> tuple[float, float]:
        x1, x2 = np.zeros(nb), np.zeros(nb)
        u_old = 0.0
        y = 0.0
        exp, cos, sin = np.exp, np.cos, np.sin
        t0 = time.perf_counter()
        for uk, tau in zip(u, taus):
            s_ = (1.0 - tau) * dt
            e = exp(sg * s_)
            ws = om * s_
            qi = e * sin(ws)
            H1 = (1.0 - e * cos(ws) + qi * s_w) * inv_a0
            H2 = qi * inv_w
            h = -math.expm1(-a_r * s_) / a_r
            H1[rig_i], H2[rig_i] = (s_ - h) / a_r, h
            w, du = u_old, uk - u_old
            x1, x2 = P11 * x1 + P12 * x2 + G1 * w + H1 * du, P21 * x1 + P22 * x2 + G2 * w + H2 * du
            y = float(n0 @ x1 + n1 @ x2)
            u_old = uk
        return time.perf_counter() - t0, y

    # 3. the numba kernel of Plant.step (absent in a tree from before it)
    try:
        from rt_plant import kernel
    except ImportError:
        kernel = None
    col = lambda v: np.asarray(v, float).reshape(nb, 1)  # noqa: E731
    C = None if kernel is None else kernel.coefficients(col(a0), col(a1), col(n0), col(n1), [col(v) for v in (P11, P12, P21, P22)],
                            [col(G1), col(G2)], [col(G1), col(G2)])
    step_one = None if kernel is None else kernel.step_one

    def numba_kernel() -> tuple[float, float]:
        X = np.zeros((2, nb, 1))
        u_old = 0.0
        y = 0.0
        t0 = time.perf_counter()
        for uk, tau in zip(u, taus):
            y = step_one(C, X, u_old, uk - u_old, 1.0, 0, (1.0 - tau) * dt, True)[0]
            u_old = uk
        return time.perf_counter() - t0, y

    ys = {}
    ways = (("python_loop", python_loop), ("numpy_vectorised", numpy_update)) + (
        (("numba_kernel", numba_kernel),) if kernel is not None else ())
    for name, fn in ways:
        fn()
        times, y = [], 0.0
        for _ in range(repeats):
            t, y = fn()
            times.append(t)
        ys[name] = y
        res[name] = {"us_per_step": statistics.median(times) / steps * 1e6, "min_us_per_step": min(times) / steps * 1e6}
    ref = ys["python_loop"]
    res["agree_rel"] = max(abs(v - ref) for v in ys.values()) / (abs(ref) + 1e-300)
    res["sections"] = nb
    return res


def bench_batch(spec, dt, dist, n: int, steps: int, repeats: int, per_run_tau: bool = False) -> dict:
    params = perturbed_params(spec, n)
    t0 = time.perf_counter()
    plant = Plant(spec, dt, dist, params=params, delay_fraction=0.3, horizon=steps + 2)
    build_s = time.perf_counter() - t0
    u1 = np.array(_commands(steps))
    gains = np.random.default_rng(2).uniform(0.9, 1.1, n)
    u = [u1[k] * gains for k in range(steps)]        # a different command per plant
    seeds = list(range(n))
    rng = np.random.default_rng(3)
    taus = [rng.uniform(0.05, 0.95, n) for _ in range(steps)] if per_run_tau else None

    def once() -> float:
        plant.reset(seeds)
        step = plant.step
        t0 = time.perf_counter()
        if taus is None:
            for uk in u:
                step(uk)
        else:
            for uk, tk in zip(u, taus):
                step(uk, tk)
        return time.perf_counter() - t0

    med, times = _median_time(once, repeats)
    return {"n_plants": n, "steps": steps, "repeats": repeats, "plant_steps_per_s": n * steps / med,
            "us_per_batch_step": med / steps * 1e6, "us_per_plant_step": med / steps / n * 1e6,
            "build_s": build_s}


def _try(fn):
    """A figure the code under test may not support (an older tree: a batch without per-run tau)."""
    try:
        return fn()
    except (ValueError, TypeError) as exc:
        return {"error": str(exc)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", default="idcarc_paper", help="plant file or shipped name")
    ap.add_argument("--rate", type=float, default=None, help="servo rate, Hz (default: the plant's)")
    ap.add_argument("--steps", type=int, default=100_000, help="steps per single-plant repeat")
    ap.add_argument("--repeats", type=int, default=7, help="repeats (the median is reported)")
    ap.add_argument("--batch", type=int, default=1000, help="plants in the batch")
    ap.add_argument("--batch-steps", type=int, default=2000, help="steps per batch repeat")
    ap.add_argument("--modes", default="5,10,16,20", help="resonant modes of the modal plants (comma list; '' none)")
    ap.add_argument("--mode-steps", type=int, default=50_000, help="steps per modal-plant repeat")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    args = ap.parse_args(argv)
    modes = [int(v) for v in args.modes.split(",") if v.strip()]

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
        "batch_per_run_tau": _try(lambda: bench_batch(spec, dt, dist, args.batch, args.batch_steps,
                                                      max(3, args.repeats // 2), per_run_tau=True)),
        "modes": bench_modes(spec, dt, dist, modes, args.mode_steps, max(3, args.repeats // 2)),
        "modes_target_us": MODES_TARGET_US,
        "alternatives": bench_alternatives(modal_plant(spec, 16), dt, args.mode_steps // 2, max(3, args.repeats // 2))
        if 16 in modes or not modes else None,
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
    b = res["batch_per_run_tau"]
    if "error" in b:
        print(f"  batch with a per-run tau per step: not supported here ({b['error']})")
    else:
        print(f"  the same, every run its own tau per step: {b['plant_steps_per_s']:>12,.0f} plant-steps/s "
              f"({b['us_per_batch_step']:.1f} us per batch step)")
    if res["modes"]:
        print(f"  modal plants (rigid body + N modes, the same nonlinear parts and disturbances); issue 12: "
              f"16 modes <= {MODES_TARGET_US:g} us with a per-step tau")
        print("    modes  sections   fixed tau us/step (min)   per-step tau us/step (min)")
        for r in res["modes"]:
            f, v = r["fixed_tau"], r["variable_tau"]
            mark = "" if r["modes"] != 16 else ("  <= target" if v["us_per_step"] <= MODES_TARGET_US else "  MISSES target")
            print(f"    {r['modes']:5d}  {r['sections']:8d}   {f['us_per_step']:8.2f} ({f['min_us_per_step']:.2f})"
                  f"          {v['us_per_step']:8.2f} ({v['min_us_per_step']:.2f}){mark}")
    alt = res.get("alternatives")
    if alt:
        print(f"  the linear update alone, 16 modes ({alt['sections']} sections, per-step tau), us/step median (min):")
        for name in ("python_loop", "numpy_vectorised", "numba_kernel"):
            if name not in alt:
                continue
            print(f"    {name:17s} {alt[name]['us_per_step']:6.2f} ({alt[name]['min_us_per_step']:.2f})")
        print(f"    (the three agree to {alt['agree_rel']:.1e} relative)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
