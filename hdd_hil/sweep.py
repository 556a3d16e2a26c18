"""The robust sweep in batches: one process (the default) or a Dask cluster (hdd_hil.dask_sweep).

A sweep is a :class:`Sweep` (the scenario with its plant, the controller's setup, the
perturbation model, the number of runs and the sampling seed: a few kB, no numpy state)
and a list of batches ``[lo, hi)`` of run indices. :func:`run_batch` of a batch draws the
sweep's plants (:func:`rt_controller.robust.perturbed_params`: cheap, seeded, the same
on every machine), takes rows ``lo .. hi - 1``, steps them as one batch with run j's
noise seed ``run_seeds[j]`` and returns that batch's per-run table
(:func:`rt_controller.robust.run_table`). Every figure of run j depends on run j alone
(elementwise batch math, per-run noise streams, per-run reductions), so the table does
not depend on how the runs were split: run j of any split, in one process or on a
cluster, is the same bit for bit (tests/test_dask.py), and equals ``simulate`` of that
run's plant (``PlantParams`` from its row) with its seed to 1e-9 (the float and the
array code paths round differently: tests/test_controllers.py).

A batch steps in the fused compiled loop (rt_controller/fused.py: parallel over the
runs on the process's cores; on a Dask worker on one, :func:`run_batch` with ``threads=1``,
the cluster's parallelism being its workers) and its table comes from one compiled pass
(rt_controller/runstats.py). Batches are sized for memory (:func:`batch_runs`): a run's
record takes ``bytes_per_run`` (8 B x steps x 4: y_m and u, and the figures' per-run
temporaries), and a batch is given at most a quarter of a worker's memory, at most
:data:`MAX_BATCH` runs, and at least ``PER_WORKER`` batches per worker so that a lost
worker costs little and the last batch does not leave the others idle.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, replace

import numpy as np

from rt_plant.plant import PlantParams

#: the largest batch (runs); beyond ~1000 runs a step's numpy calls are already amortised
MAX_BATCH = 2000
#: batches per worker (at least), so a lost worker's batch is a small part of the sweep
PER_WORKER = 4
#: the share of a worker's memory one batch may take
MEMORY_SHARE = 0.25


@dataclass(frozen=True)
class Sweep:
    """What every batch task carries (pickled once, a few kB): the loaded scenario (with its
    plant spec), the controller and its setup (the designed loop), the perturbation model,
    the number of runs, the sampling seed and whether to compute each run's margins."""

    scn: object
    controller: str
    setup: object
    model: object
    runs: int
    seed: int = 0
    margins: bool = False

    @property
    def run_steps(self) -> int:
        return self.runs * self.scn.n_steps


def bytes_per_run(scn) -> int:
    """What one run of a batch holds (the record's y_m and u, the figures' temporaries; the
    fused loop draws its noise as it goes): 8 B per step for each of 4 arrays."""
    return 8 * (scn.n_steps + 2) * 4


def batch_runs(sweep: Sweep, workers: int = 1, memory_bytes: int | None = None) -> int:
    """Runs per batch for ``workers`` workers of ``memory_bytes`` each (module doc)."""
    if memory_bytes is None:
        memory_bytes = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
    by_mem = max(1, int(MEMORY_SHARE * memory_bytes // bytes_per_run(sweep.scn)))
    spread = max(1, math.ceil(sweep.runs / (PER_WORKER * max(1, workers)))) if workers > 1 else sweep.runs
    return max(1, min(by_mem, MAX_BATCH, spread))


def batches(n: int, size: int) -> list[tuple[int, int]]:
    """``[lo, hi)`` ranges of ``size`` runs covering ``0 .. n - 1`` (the last one shorter)."""
    return [(lo, min(n, lo + size)) for lo in range(0, n, size)]


def params_slice(params: PlantParams, lo: int, hi: int) -> PlantParams:
    """Runs ``lo .. hi - 1`` of a batch's plants, as a batch (contiguous copies)."""
    def f(v):
        return np.ascontiguousarray(np.asarray(v)[lo:hi]) if np.ndim(v) else v
    return replace(params, alpha0=[f(v) for v in params.alpha0], alpha1=[f(v) for v in params.alpha1],
                   n0=[f(v) for v in params.n0], n1=[f(v) for v in params.n1], viscous=f(params.viscous),
                   coulomb=f(params.coulomb), stick_velocity=f(params.stick_velocity), hyst_fc=f(params.hyst_fc),
                   hyst_sigma=f(params.hyst_sigma), current_limit=f(params.current_limit), n_runs=hi - lo)


def sweep_params(sweep: Sweep) -> PlantParams:
    from rt_controller.robust import perturbed_params
    return perturbed_params(sweep.scn, sweep.model, sweep.runs, sweep.seed)


def run_batch(sweep: Sweep, lo: int, hi: int, progress=None, params: PlantParams | None = None,
              threads: int | None = None) -> dict:
    """The per-run table of runs ``lo .. hi - 1`` of ``sweep`` (module doc). ``params``: the
    sweep's plants if already drawn (else drawn here: what a cluster task does); ``threads``:
    the compiled loop's threads (None: every core). The table carries the worker's facts
    (pid, wall and CPU seconds) under the key ``"_meta"``."""
    from rt_controller.robust import run_seeds, run_table
    from rt_controller.simulate import run_closed_loop

    if threads is not None:
        from hdd_core.jit import set_num_threads
        set_num_threads(threads)
    t0, c0 = time.perf_counter(), time.process_time()
    scn = sweep.scn
    p = params_slice(params if params is not None else sweep_params(sweep), lo, hi)
    seeds = run_seeds(scn, sweep.runs)[lo:hi]
    rec = run_closed_loop(scn, sweep.controller, params=p, seeds=seeds, progress=progress, full_record=False,
                          setup=sweep.setup)
    names = [c[0] for c in sweep.model.cases][lo:hi] if sweep.model.cases else None
    table = run_table(scn, rec, p, first_run=lo, seeds=seeds, names=names,
                      setup=sweep.setup if sweep.margins else None)
    table["_meta"] = {"pid": os.getpid(), "seconds": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                      "lo": lo, "hi": hi,
                      "design": rec.meta.get("design"), "controller": rec.meta["controller"]}
    return table


def split_meta(tables: list[dict]) -> tuple[list[dict], list[dict]]:
    """(the tables without their ``_meta``, the metas)."""
    metas = [t.pop("_meta") for t in tables]
    return tables, metas


def sweep_local(sweep: Sweep, size: int, progress=None) -> tuple[dict, dict]:
    """The sweep in this process, batch after batch: (the table, a report). ``progress(runs
    done, run-steps done)`` after every 256 steps of a batch."""
    from rt_controller.robust import concat_tables

    params = sweep_params(sweep)
    t0 = time.perf_counter()
    tables, done = [], 0
    bl = batches(sweep.runs, size)
    for lo, hi in bl:
        cb = None
        if progress is not None:
            def cb(k, lo=lo, hi=hi, base=done):
                progress(len(tables), base * sweep.scn.n_steps + k * (hi - lo))
        tables.append(run_batch(sweep, lo, hi, progress=cb, params=params))
        done += hi - lo
        if progress is not None:
            progress(len(tables), done * sweep.scn.n_steps)
    wall = time.perf_counter() - t0
    tables, metas = split_meta(tables)
    report = {"backend": "local", "workers": 1, "batches": len(bl), "batch_runs": size, "wall_s": wall,
              "run_steps": sweep.run_steps, "run_steps_per_s": sweep.run_steps / wall if wall > 0 else math.nan,
              "design": metas[0]["design"] if metas else None,
              "controller": metas[0]["controller"] if metas else sweep.controller}
    return concat_tables(tables), report


def write_parquet(table: dict, path) -> None:
    """The per-run table as Parquet (pyarrow): the PES columns null for an unstable run."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from rt_controller.robust import PES_COLUMNS

    unstable = ~np.asarray(table["stable"], bool)
    cols = {}
    for k, v in table.items():
        mask = unstable if k in PES_COLUMNS else None
        if v.dtype == object:
            cols[k] = pa.array(list(v), type=pa.string(), mask=mask)
        else:
            cols[k] = pa.array(v, mask=mask)
    pq.write_table(pa.table(cols), str(path))
