#!/usr/bin/env python3
"""Closed-loop simulation speed, and the limit it runs against.

    python benchmarks/closed_loop.py [--runs 1000] [--repeats 3] [--robust-runs 4000]
                                     [--base DIR] [--skip-robust] [--json]

* single: plant + controller (+ quantization, recording) steps per second of
  ``run_closed_loop`` on set2 (target >= 100 000 steps/s);
* batch: the fused closed loop (rt_controller/fused.py) over N perturbed plants of
  ``runout``, the loop alone, and with the per-run figures (verdict, PES, indices:
  rt_controller/runstats.py), run-steps per second = N x steps / wall time; the one-off
  set-up (plants, ZOH of every section of every plant, the law's tables) apart;
* robust end to end: ``hdd-hil robust --controller C --runs 4000 --scenario runout --json``
  as a user runs it (a new process: start-up, design, sweep, table, report), for IDCARC and
  MSC (PTOS), every run passing (target >= 25 M run-steps/s); with ``--base DIR`` the same
  command of the tree in DIR (e.g. ``git worktree add /tmp/wt-base c23e4c8``) side by side,
  alternating, in the same session;
* the limit: the floating-point operations and bytes of one run-step of the fused loop
  (counted from the plant's sections, the command filter's sections and the NRRO filters:
  :func:`operations`), the machine's measured FMA peak (a numba loop of independent FMAs
  on both cores: vectorised, and with numba's vectorizers off, in a subprocess) and the
  fraction of it the batch reaches (target: within 5x of the peak for its operation
  count). Where a target is missed the output says by how much and why.

Medians of ``--repeats`` repeats, measured side by side in one run.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

TARGET_SINGLE = 100_000
TARGET_ROBUST = 25e6
TARGET_PEAK_FACTOR = 5.0


# ----------------------------------------------------------------------------- the peak
PEAK_SRC = r'''
import json, sys, time
import numpy as np
from numba import njit, prange, get_num_threads

@njit(fastmath=True, parallel=True)
def fma(n, x, y):
    """Independent FMA chains, 64 per thread (16 AVX2 vectors): 2 flops each per iteration."""
    T = get_num_threads()
    out = np.zeros(T)
    for t in prange(T):
        acc = np.full(64, 1.0 + t)
        for it in range(n):
            for i in range(64):
                acc[i] = acc[i] * x + y
        out[t] = acc.sum()
    return out.sum()

fma(10, 0.999999, 1e-7)
n = int(sys.argv[1])
best = 1e9
for _ in range(5):
    t0 = time.perf_counter()
    fma(n, 0.999999, 1e-7)
    best = min(best, time.perf_counter() - t0)
print(json.dumps({"gflops": 2.0 * 64 * n * get_num_threads() / best / 1e9, "threads": get_num_threads()}))
'''


def fma_peak(n: int = 2_000_000) -> dict:
    """The measured FMA peak of this machine (GFLOP/s, every core): vectorised (the machine's
    SIMD peak) and scalar (numba's loop and SLP vectorizers off), each in a fresh process."""
    out = {}
    for kind, env in (("simd", {}), ("scalar", {"NUMBA_LOOP_VECTORIZE": "0", "NUMBA_SLP_VECTORIZE": "0"})):
        r = subprocess.run([sys.executable, "-c", PEAK_SRC, str(n if kind == "simd" else n // 4)],
                           capture_output=True, text=True, env={**os.environ, **env, "NUMBA_CACHE_DIR": "/tmp/hdd-hil-peak"},
                           check=True)
        out[kind] = json.loads(r.stdout)
    return out


# ----------------------------------------------------------------------------- counting
def operations(scn, controller: str, setup) -> dict:
    """Floating-point operations and memory bytes of one run-step of the fused loop, counted
    from the code (rt_plant/kernel.py, rt_controller/kernels.py, rt_controller/fused.py):

    * plant: per section the exact ZOH update with the split-period term, 2 x (4 mul + 3 add),
      and its output, 2 mul + 2 add: 18; the forces, Karnopp friction and the input: ~16;
      the Dahl update: 7 and one exp;
    * law: the ARC family ~14 + 8 per adapted channel (the projection's compares not counted)
      and 2 divisions; PTOS/MSC ~28, 1 sqrt, 1 division; the command filter 9 per section;
      the amplifier clip 2;
    * quantizers: 2 x (1 division, rint, 1 mul); the measurement 3 adds;
    * NRRO: per filter its update 2 x (3 mul + 2 add) and output 4: 14;
    * noise: 1 mul per stream; a normal is ~25 integer operations (PCG64's 128-bit step,
      XSL-RR, the ziggurat's fast path) and ~3 flops, counted apart (``normals``).

    Bytes: what leaves the core per run-step (the records y_m and u: 16 B) and what the
    run-step reads from the first-level cache (coefficients and state)."""
    nb = len(scn.plant.blocks)
    nsec = len(setup.sections)
    nf = len(scn.disturbance.nrro)
    hyst = scn.plant.hysteresis.model == "dahl"
    if controller == "msc":
        law = 28
        divs = 1
    else:
        law = 14 + 8 * sum(1 for g in setup.gains.gamma if g != 0.0)
        divs = 2
    streams = (scn.disturbance.sensor_noise_m > 0) + nf + (scn.disturbance.force_noise_a > 0)
    flops = {"plant_sections": 18 * nb, "plant_forces": 16 + (7 if hyst else 0), "law": law,
             "command_filter": 9 * nsec + 2, "quantizers": 4, "measurement": 3, "nrro": 14 * nf,
             "noise_scaling": streams}
    total = sum(flops.values())
    l1_bytes = 8 * (10 * nb + 2 * 2 * nb + 14 + 45 + 5 * nsec + 2 * 2 * nsec + 10 * nf + 4 * 4 * streams)
    return {"flops": flops, "flops_total": total, "divisions": divs + 2, "exp": int(hyst), "normals": streams,
            "integer_ops_per_normal": 25, "bytes_out": 16, "bytes_l1": l1_bytes,
            "sections": nb, "filter_sections": nsec, "nrro_filters": nf}


# ----------------------------------------------------------------------------- measurements
def bench_single(repeats: int) -> dict:
    from rt_controller.scenario import load_scenario
    from rt_controller.simulate import run_closed_loop

    scn = load_scenario("set2", duration_s=0.05)
    out = {}
    for c in ("arc", "dcarc", "idcarc", "msc"):
        run_closed_loop(scn, c)
        rates = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            run_closed_loop(scn, c)
            rates.append(scn.n_steps / (time.perf_counter() - t0))
        out[c] = statistics.median(rates)
    return out


def bench_batch(runs: int, repeats: int) -> dict:
    from rt_controller.fused import FusedBatch
    from rt_controller.gains import controller_setup
    from rt_controller.robust import batch_figures, run_seeds, sample_params
    from rt_controller.scenario import load_scenario
    from rt_controller.simulate import run_closed_loop

    scn = load_scenario("runout")
    out = {"scenario": scn.name, "steps": scn.n_steps, "runs": runs}
    for c in ("arc", "idcarc", "msc"):
        st = controller_setup(c, scn)
        params = sample_params(scn, runs)
        seeds = run_seeds(scn, runs)
        run_closed_loop(scn, c, params=params, seeds=seeds, full_record=False, setup=st)     # compile / load
        setups, loops, figs = [], [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fb = FusedBatch(scn, c, params, seeds, st)
            t1 = time.perf_counter()
            fb.run()
            t2 = time.perf_counter()
            rec = run_closed_loop(scn, c, params=params, seeds=seeds, full_record=False, setup=st)
            t3 = time.perf_counter()
            batch_figures(scn, rec)
            t4 = time.perf_counter()
            setups.append(t1 - t0)
            loops.append(t2 - t1)
            figs.append(t4 - t3)
        rs = runs * scn.n_steps
        out[c] = {"setup_s": statistics.median(setups), "loop_s": statistics.median(loops),
                  "figures_s": statistics.median(figs), "loop_run_steps_per_s": rs / statistics.median(loops),
                  "with_figures_run_steps_per_s": rs / (statistics.median(loops) + statistics.median(figs)),
                  "ops": operations(scn, c, st)}
    return out


def robust_cmd(tree: Path, controller: str, runs: int) -> dict:
    """``hdd-hil robust`` of ``tree`` in a new process: wall time, its own sweep figure, passes."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "hdd_hil", "robust", "--controller", controller, "--runs", str(runs),
                        "--scenario", "runout", "--json"], capture_output=True, text=True, env=env, cwd=str(tree))
    wall = time.perf_counter() - t0
    if r.returncode not in (0, 4):
        raise RuntimeError(f"{tree}: robust {controller} exited {r.returncode}: {r.stderr.strip()[-400:]}")
    doc = json.loads(r.stdout)
    return {"wall_s": wall, "run_steps": doc["sweep"]["run_steps"],
            "end_to_end_run_steps_per_s": doc["sweep"]["run_steps"] / wall,
            "sweep_s": doc["sweep"]["wall_s"], "sweep_run_steps_per_s": doc["sweep"]["run_steps_per_s"],
            "passed": doc["passed_runs"], "runs": doc["runs"]}


def bench_robust(runs: int, repeats: int, base: Path | None) -> dict:
    trees = {"this tree": ROOT} | ({"base": base} if base else {})
    out = {}
    for c in ("idcarc", "msc"):
        res = {name: [] for name in trees}
        for name, tree in trees.items():             # once each first: compile or load the caches
            robust_cmd(tree, c, min(runs, 200))
        for _ in range(repeats):
            for name, tree in trees.items():
                res[name].append(robust_cmd(tree, c, runs))
        out[c] = {}
        for name, rows in res.items():
            med = sorted(rows, key=lambda r: r["wall_s"])[len(rows) // 2]
            out[c][name] = {**med, "walls_s": [r["wall_s"] for r in rows]}
    return out


# ----------------------------------------------------------------------------- the report
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000, help="runs of the batch measurements")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--robust-runs", type=int, default=4000)
    ap.add_argument("--base", type=Path, help="a tree to time `hdd-hil robust` of side by side")
    ap.add_argument("--skip-robust", action="store_true")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    out = {"peak": fma_peak(), "single": bench_single(a.repeats), "batch": bench_batch(a.runs, a.repeats)}
    if not a.skip_robust:
        out["robust"] = bench_robust(a.robust_runs, a.repeats, a.base)
    peak = out["peak"]
    out["limit"] = {}
    for c in ("arc", "idcarc", "msc"):
        b = out["batch"][c]
        ops = b["ops"]
        gflops = ops["flops_total"] * b["loop_run_steps_per_s"] / 1e9
        out["limit"][c] = {"gflops": gflops, "fraction_of_simd_peak": gflops / peak["simd"]["gflops"],
                           "fraction_of_scalar_peak": gflops / peak["scalar"]["gflops"],
                           "l1_gb_per_s": ops["bytes_l1"] * b["loop_run_steps_per_s"] / 1e9,
                           "out_gb_per_s": ops["bytes_out"] * b["loop_run_steps_per_s"] / 1e9}
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    print("closed-loop speed (medians of %d; targets in brackets)" % a.repeats)
    for c, r in out["single"].items():
        print(f"  single  {c:7s} {r:12,.0f} steps/s      [>= {TARGET_SINGLE:,}]")
    bt = out["batch"]
    print(f"\nfused batch, {bt['runs']} perturbed plants x {bt['steps']} steps of {bt['scenario']} "
          f"({os.cpu_count()} cores)")
    for c in ("arc", "idcarc", "msc"):
        r = bt[c]
        print(f"  {c:7s} loop {r['loop_run_steps_per_s'] / 1e6:6.1f} M run-steps/s, with the per-run figures "
              f"{r['with_figures_run_steps_per_s'] / 1e6:6.1f} M (figures {r['figures_s'] * 1e3:.0f} ms), "
              f"set-up {r['setup_s'] * 1e3:.0f} ms")
    if "robust" in out:
        print(f"\nhdd-hil robust --runs {a.robust_runs} --scenario runout, end to end (a new process), "
              f"[>= {TARGET_ROBUST / 1e6:.0f} M run-steps/s]")
        for c, by in out["robust"].items():
            for name, r in by.items():
                miss = "" if r["end_to_end_run_steps_per_s"] >= TARGET_ROBUST else \
                    f"  MISSES by {TARGET_ROBUST / r['end_to_end_run_steps_per_s']:.1f}x"
                print(f"  {c:7s} {name:10s} {r['wall_s']:6.2f} s = {r['end_to_end_run_steps_per_s'] / 1e6:5.1f} M "
                      f"run-steps/s end to end (sweep {r['sweep_s']:.2f} s = {r['sweep_run_steps_per_s'] / 1e6:.1f} M), "
                      f"{r['passed']}/{r['runs']} pass{miss}")
    print(f"\nthe limit: measured FMA peak {peak['simd']['gflops']:.1f} GFLOP/s vectorised, "
          f"{peak['scalar']['gflops']:.1f} GFLOP/s scalar ({peak['simd']['threads']} threads)")
    for c in ("arc", "idcarc", "msc"):
        ops, lim = bt[c]["ops"], out["limit"][c]
        print(f"  {c:7s} {ops['flops_total']} flops + {ops['normals']} normals (~{ops['integer_ops_per_normal']} "
              f"integer ops each), {ops['divisions']} divisions, {ops['exp']} exp per run-step; "
              f"{ops['bytes_out']} B out, ~{ops['bytes_l1']} B from L1")
        print(f"          {lim['gflops']:.2f} GFLOP/s = {100 * lim['fraction_of_simd_peak']:.1f} % of the vectorised "
              f"peak ({1 / lim['fraction_of_simd_peak']:.0f}x below), {100 * lim['fraction_of_scalar_peak']:.1f} % of "
              f"the scalar ({1 / lim['fraction_of_scalar_peak']:.1f}x below) [within {TARGET_PEAK_FACTOR:.0f}x]; "
              f"L1 {lim['l1_gb_per_s']:.0f} GB/s, out {lim['out_gb_per_s']:.2f} GB/s")
    print("  why: a run-step is one chain of dependent operations (law -> quantizer -> plant -> quantizer ->\n"
          "  law) with 4 divisions and the noise draws in it; the runs are independent but each is scalar\n"
          "  code with data-dependent branches (friction, projection, the ziggurat), so the CPU overlaps\n"
          "  a few runs at most and no SIMD lane is used; six exact numpy normals (PCG64 + ziggurat) cost\n"
          "  about a third of the run-step. Bit-for-bit equality with simulate rules out reassociation\n"
          "  and reciprocal multiplies for the divisions (docs/decisions.md D30).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
