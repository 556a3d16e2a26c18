#!/usr/bin/env python3
"""The robust sweep on Dask: run-steps per second in one process, on 1 and 2 workers.

    python benchmarks/robust_dask.py [--runs 10000] [--scenario set2] [--duration 0.1]
                                     [--batch 1000] [--controller idcarc] [--json]

All in one run, side by side, on the same sweep (``--runs`` random plants of the default
perturbation file, no margins: ``robust`` computes them only up to 200 runs):

* floor: what this machine gives a trivially parallel job *now*: the same small batch in
  one process, then in two processes at once (no Dask), as a speed-up (2.0 on two idle
  cores; a shared VM with other work on it gives less). The Dask figures are to be read
  against it.
* single: ``hdd_hil.sweep.sweep_local`` (the default ``robust`` path), batches of ``--batch``;
* dask-1, dask-2: ``sweep_dask`` on a LocalCluster of 1 and 2 worker processes (warmed up
  first: imports and the numba cache load are paid once per worker, not per sweep);
* the overhead per task: (wall x workers - the workers' busy time) / batches of the sweep,
  and the round trip of an empty task (200 of them, one at a time);
* CPU seconds (``time.process_time``) of the single process, of every batch on the workers
  and of the client with the LocalCluster's scheduler: the speed-up they predict on idle
  cores (other work changes CPU seconds less than wall time, but not nothing: measured here,
  the same 1000-run batch took 0.9 to 1.9 s of its thread's CPU from one run to the next
  on a loaded machine, in a worker or not);
* the tables of the three are compared bit for bit;
* the extrapolation: a 16-core node and 10 such nodes by the Dask sweep's run-steps per
  CPU-second (an upper bound: every core the worker's, memory bandwidth enough), with the
  scheduler's measured task rate as the limit;
* the 2-worker speed-up over the floor job's: how much of what the machine gave two
  processes at that moment the Dask sweep reached.

Run-steps = runs x steps of the scenario; the rate includes the per-run verdict, PES and
indices (the per-run table), which is per-run Python work (about 1.3 ms a run here) and
parallelises with the batches like the stepping. ``os.getloadavg()`` before and after says
whether other work shared the machine.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def _make(scenario, duration, controller, runs):
    from hdd_hil.sweep import Sweep
    from rt_controller.gains import controller_setup
    from rt_controller.robust import load_perturbation
    from hdd_scenario.scenario import load_scenario

    scn = load_scenario(scenario, duration_s=duration)
    return Sweep(scn, controller, controller_setup(controller, scn, None), load_perturbation("default"), runs, 0)


def _floor_job(args):
    """One process's share of the floor job: a small sweep, its wall time."""
    from hdd_hil.sweep import sweep_local
    sw = _make(*args)
    sweep_local(sw, sw.runs)                        # warm (imports, numba cache)
    t0 = time.perf_counter()
    sweep_local(sw, sw.runs)
    return time.perf_counter() - t0


def floor(scenario, controller) -> dict:
    job = (scenario, 0.05, controller, 300)
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as p:
        one = p.map(_floor_job, [job])[0]
    with ctx.Pool(2) as p:
        t0 = time.perf_counter()
        two = p.map(_floor_job, [job, job])
        both = max(two)
    return {"job": "300 runs x 996 steps (set2 0.05 s), run_table included", "one_process_s": one,
            "two_processes_s": two, "speedup_2": 2 * one / both}


def same(a, b) -> bool:
    return a.keys() == b.keys() and all(
        (list(a[k]) == list(b[k])) if a[k].dtype == object else np.array_equal(a[k], b[k], equal_nan=True)
        for k in a)


def _noop(x):
    return x


def _warm(sweep):
    """On a worker: imports, the numba cache load, a first small batch."""
    from hdd_hil.sweep import run_batch
    run_batch(sweep, 0, sweep.runs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10_000)
    ap.add_argument("--scenario", default="set2")
    ap.add_argument("--duration", type=float, default=0.1, help="scenario length, s (default 0.1: 1993 steps)")
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--controller", default="idcarc")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    import distributed

    from hdd_hil.dask_sweep import local_cluster, sweep_dask
    from hdd_hil.sweep import sweep_local

    say = (lambda *x: None) if a.json else (lambda *x: print(*x, flush=True))
    out = {"load_before": os.getloadavg(), "cores": os.cpu_count(), "runs": a.runs, "batch": a.batch}
    sw = _make(a.scenario, a.duration, a.controller, a.runs)
    out.update(scenario=sw.scn.name, steps=sw.scn.n_steps, run_steps=sw.run_steps)
    say(f"sweep: {a.runs} plants x {sw.scn.n_steps} steps ({sw.scn.name}, {a.duration} s) = "
        f"{sw.run_steps / 1e6:.1f} M run-steps, {a.controller}, batches of {a.batch}; load {out['load_before']}")
    out["floor"] = floor(a.scenario, a.controller)
    say(f"floor: the same job in 2 processes at once runs {out['floor']['speedup_2']:.2f}x one process "
        f"({out['floor']['one_process_s']:.2f} s vs {max(out['floor']['two_processes_s']):.2f} s)")
    sweep_local(_make(a.scenario, a.duration, a.controller, 20), 20)      # warm this process
    c0 = time.process_time()
    local, rep = sweep_local(sw, a.batch)
    out["single"] = {k: rep[k] for k in ("wall_s", "run_steps_per_s", "batches")}
    out["single"]["cpu_s"] = time.process_time() - c0
    say(f"single process : {rep['run_steps_per_s'] / 1e6:6.2f} M run-steps/s ({rep['wall_s']:.1f} s wall, "
        f"{out['single']['cpu_s']:.1f} s CPU: {sw.run_steps / out['single']['cpu_s'] / 1e6:.2f} M run-steps per CPU-s)")
    tables = {}
    for w in (1, 2):
        with local_cluster(w) as c, distributed.Client(c) as client:
            client.wait_for_workers(w)
            warm = _make(a.scenario, a.duration, a.controller, 4 * w)
            client.run(_warm, warm)                                        # imports + numba on every worker
            t0 = time.perf_counter()
            for i in range(200):
                client.submit(_noop, i, pure=False).result()
            rt = (time.perf_counter() - t0) / 200
            t0 = time.perf_counter()
            distributed.wait([client.submit(_noop, i, pure=False) for i in range(2000)])
            sched_rate = 2000 / (time.perf_counter() - t0)
            c0 = time.process_time()
            table, rep = sweep_dask(client, sw, a.batch)
            client_cpu = time.process_time() - c0             # the client and (LocalCluster) the scheduler
        tables[w] = table
        out[f"dask_{w}"] = {k: rep[k] for k in ("wall_s", "run_steps_per_s", "batches", "worker_busy_s",
                                                  "worker_cpu_s", "overhead_per_task_s", "workers_lost")}
        out[f"dask_{w}"].update(empty_task_round_trip_s=rt, scheduler_tasks_per_s=sched_rate,
                                client_scheduler_cpu_s=client_cpu)
        say(f"dask, {w} worker{'s' if w > 1 else ' '}: {rep['run_steps_per_s'] / 1e6:6.2f} M run-steps/s "
            f"({rep['wall_s']:.1f} s; overhead {rep['overhead_per_task_s'] * 1e3:.0f} ms/task of "
            f"{rep['worker_busy_s'] / rep['batches']:.2f} s; empty task round trip {rt * 1e3:.1f} ms, "
            f"{sched_rate:.0f} tasks/s); CPU: workers {rep['worker_cpu_s']:.1f} s, client + scheduler "
            f"{client_cpu:.1f} s")
    out["bit_for_bit"] = bool(same(local, tables[1]) and same(local, tables[2]))
    s1, d1, d2 = (out["single"]["run_steps_per_s"], out["dask_1"]["run_steps_per_s"],
                  out["dask_2"]["run_steps_per_s"])
    eff = d2 / (2 * d1)
    task_s = out["dask_2"]["worker_busy_s"] / out["dask_2"]["batches"]
    sched = min(out["dask_1"]["scheduler_tasks_per_s"], out["dask_2"]["scheduler_tasks_per_s"])
    # on idle cores the wall time would be the CPU time spread over the workers: the 2-worker
    # speed-up the CPU seconds predict (the work of the workers and of the client/scheduler
    # shared by 2 cores); other work changes it less than wall time, but on a shared VM it
    # also slows each instruction (caches, the other hyperthread), so it is not immune
    cpu_2 = out["dask_2"]["worker_cpu_s"] + out["dask_2"]["client_scheduler_cpu_s"]
    cpu_pred = out["single"]["cpu_s"] / (cpu_2 / 2)
    per_core = sw.run_steps / cpu_2           # run-steps per CPU-second of the Dask sweep
    out["scaling"] = {"speedup_2_vs_single": d2 / s1, "speedup_2_vs_dask_1": d2 / d1, "efficiency_2": eff,
                      "speedup_2_over_floor": (d2 / s1) / out["floor"]["speedup_2"],
                      "speedup_2_predicted_from_cpu": cpu_pred,
                      "dask_cpu_overhead": cpu_2 / out["single"]["cpu_s"] - 1,
                      "target_1_8_met": d2 / s1 >= 1.8,
                      "run_steps_per_cpu_s_dask": per_core,
                      "node_16_cores_run_steps_per_s": 16 * per_core,
                      "nodes_10_x_16_run_steps_per_s": 160 * per_core,
                      "tasks_per_s_needed_160_workers": 160 / task_s, "scheduler_tasks_per_s": sched}
    out["load_after"] = os.getloadavg()
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    sc = out["scaling"]
    say(f"tables bit for bit (single = dask-1 = dask-2): {out['bit_for_bit']}")
    say(f"2 workers: {sc['speedup_2_vs_single']:.2f}x the single process (target 1.8x: "
        f"{'met' if sc['target_1_8_met'] else 'NOT met'}), {sc['speedup_2_vs_dask_1']:.2f}x 1 worker; "
        f"the floor job (2 plain processes) got {out['floor']['speedup_2']:.2f}x at the time: Dask reached "
        f"{100 * sc['speedup_2_over_floor']:.0f} % of what the machine gave")
    say(f"from CPU seconds (less affected by other work than wall time, not immune to it): Dask spends "
        f"{100 * sc['dask_cpu_overhead']:.1f} % more CPU than one process; on 2 idle cores 2 workers would give "
        f"{cpu_pred:.2f}x")
    say(f"by that CPU cost ({per_core / 1e6:.2f} M run-steps per CPU-second), if every core is the worker's: a "
        f"16-core node ~{sc['node_16_cores_run_steps_per_s'] / 1e6:.0f} M run-steps/s, 10 such nodes "
        f"~{sc['nodes_10_x_16_run_steps_per_s'] / 1e6:.0f} M run-steps/s (160 workers with batches of "
        f"{a.batch} need {sc['tasks_per_s_needed_160_workers']:.0f} tasks/s of a scheduler measured at {sched:.0f} "
        f"tasks/s)")
    say(f"load average before {out['load_before']}, after {out['load_after']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
