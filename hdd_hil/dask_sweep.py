"""The robust sweep on a Dask cluster (``hdd-hil robust --dask SCHEDULER``; docs/robust-dask.md).

``SCHEDULER`` is a scheduler's address (``tcp://127.0.0.1:8786``: a cluster someone else
started, whose workers have this project installed) or ``local:N``: a
``distributed.LocalCluster`` of N worker processes (one thread each) that the command
starts and stops, scheduler, nannies and workers bound to 127.0.0.1, no dashboard.

The :class:`hdd_hil.sweep.Sweep` is scattered once to every worker (a few kB); each batch
is one task ``run_batch(sweep, lo, hi)`` whose message is the sweep's key and two
integers; its result is the batch's per-run table. A worker that dies mid-batch is
Dask's business: the scheduler hands its batches to another worker (up to
``distributed.scheduler.allowed-failures`` times, default 3), and a batch that raises is
retried ``retries`` times (``Client.submit(retries=)``). The report says how many batches
ran again and why, read from the scheduler's own task state before the results are
released, and how many workers left during the sweep.
"""
from __future__ import annotations

import contextlib
import copy
import math
import re
import time

from hdd_core.errors import UserError

#: Client.submit(retries=): re-runs of a batch that raised (a lost worker is counted apart)
RETRIES = 2
#: the workers' Dask config for a sweep (LocalCluster; a cluster of your own: the same in its
#: workers' config, e.g. DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False)
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}
LOCAL_RE = re.compile(r"^local:(\d+)$")
ADDR_RE = re.compile(r"^(tcp|tls)://[^\s/:]+:\d+$")


def require_distributed():
    try:
        import distributed
    except ImportError:
        raise UserError("--dask needs the optional dask extra: pip install 'hdd-hil[dask]' "
                        "(python3 run.py installs it from the lock)") from None
    return distributed


def parse_scheduler(text: str) -> tuple[str, object]:
    """``("local", N)`` or ``("address", ADDRESS)``; a UserError for anything else."""
    m = LOCAL_RE.match(text)
    if m:
        n = int(m.group(1))
        if not 1 <= n <= 256:
            raise UserError(f"--dask {text}: local:N takes 1 .. 256 workers")
        return "local", n
    if ADDR_RE.match(text):
        return "address", text
    raise UserError(f"--dask {text!r}: expected a scheduler address such as tcp://127.0.0.1:8786, "
                    "or local:N for a LocalCluster of N workers on this machine")


@contextlib.contextmanager
def local_cluster(n_workers: int, **kw):
    """A LocalCluster of ``n_workers`` worker processes (one thread each, and each task's fused
    loop on one thread: the cluster's cores are its workers), everything on 127.0.0.1, no
    dashboard; a context manager.
    The workers' scratch space (``dask-scratch-space/``) is a temporary directory of this
    cluster's own, removed with it: nothing is left in the temporary directory (issue 23)."""
    import shutil
    import tempfile

    if "local_directory" in kw:                     # the caller's own: the caller's to remove
        with _local_cluster(n_workers, **kw) as cluster:
            yield cluster
        return
    scratch = tempfile.mkdtemp(prefix="hdd-hil-dask-")
    try:
        with _local_cluster(n_workers, local_directory=scratch, **kw) as cluster:
            yield cluster
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _local_cluster(n_workers: int, **kw):
    distributed = require_distributed()
    import dask

    # no multicast, nothing but loopback: the scheduler, nannies and workers listen on
    # 127.0.0.1 (host=), the dashboards are off; the scheduler's HTTP server (health and
    # metrics routes, always started) on a free 127.0.0.1 port rather than 8787. The
    # workers' statistical profiler (a thread sampling the task's stack every 10 ms, for the
    # dashboard) is off: it cost the batch about a quarter more CPU here (WORKER_CONFIG).
    # The nannies hand ``config`` to every worker they start, a restarted one too: a deep copy
    # of this process's config with WORKER_CONFIG set (a Nanny shallow-merges its config over
    # the global one, so a ``dask.config.set`` block would be gone by the first restart).
    with dask.config.set(WORKER_CONFIG):
        worker_config = {"distributed": copy.deepcopy(dask.config.get("distributed"))}
    # the scheduler's scratch space too (it takes dask's temporary-directory, not local_directory)
    tmp = {"temporary-directory": kw["local_directory"]} if kw.get("local_directory") else {}
    with dask.config.set(tmp):
        return distributed.LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                                        host="127.0.0.1", scheduler_port=0, dashboard_address=None,
                                        worker_dashboard_address=None, protocol="tcp://",
                                        scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                                        config=worker_config, **kw)


@contextlib.contextmanager
def client_for(text: str, **kw):
    """A distributed.Client for ``--dask TEXT`` (a LocalCluster started and stopped here for
    ``local:N``)."""
    kind, what = parse_scheduler(text)
    distributed = require_distributed()
    if kind == "local":
        with local_cluster(what, **kw) as cluster, distributed.Client(cluster) as client:
            yield client
        return
    try:
        client = distributed.Client(what, timeout=10)
    except OSError as e:
        raise UserError(f"--dask {what}: no Dask scheduler answers there ({e})") from None
    try:
        yield client
    finally:
        client.close()


def _task_state(keys, dask_scheduler=None):
    """On the scheduler: per key (times marked suspicious: on a worker that died while it
    held the task; erred retries left), and the workers removed so far. These are the
    scheduler's own counters (TaskState.suspicious, .retries; Scheduler._workers_removed_total):
    None where a version of distributed lacks one."""
    out = {}
    for k in keys:
        ts = dask_scheduler.tasks.get(k)
        out[k] = (getattr(ts, "suspicious", None), getattr(ts, "retries", None)) if ts is not None else (None, None)
    return out, _removed(dask_scheduler)


def _removed(dask_scheduler=None):
    return getattr(dask_scheduler, "_workers_removed_total", None)


def memory_per_worker(client) -> int | None:
    """The smallest worker memory limit of the cluster (bytes), None if unlimited / unknown."""
    lim = [w.get("memory_limit") or 0 for w in client.scheduler_info()["workers"].values()]
    lim = [v for v in lim if v > 0]
    return min(lim) if lim else None


def sweep_dask(client, sweep, size: int | None = None, progress=None, on_submitted=None) -> tuple[dict, dict]:
    """The sweep on ``client``'s cluster: (the table, a report). ``size``: runs per batch
    (default :func:`hdd_hil.sweep.batch_runs` for the cluster's workers and memory);
    ``progress(batches done, run-steps done)``; ``on_submitted(futures)``: a hook for tests."""
    distributed = require_distributed()
    from rt_controller.robust import concat_tables

    from .sweep import batch_runs, batches, run_batch, split_meta

    workers = len(client.scheduler_info()["workers"])
    if workers == 0:
        try:
            client.wait_for_workers(1, timeout=30)
        except (TimeoutError, OSError) as exc:        # every wait on a server bounded, saying what it waited for
            raise UserError(f"--dask {client.scheduler.address}: no worker joined the scheduler within 30 s "
                            f"({type(exc).__name__})") from None
        workers = len(client.scheduler_info()["workers"])
    size = size or batch_runs(sweep, workers, memory_per_worker(client))
    bl = batches(sweep.runs, size)
    removed0 = client.run_on_scheduler(_removed)
    t0 = time.perf_counter()
    [sweep_f] = client.scatter([sweep], broadcast=True, hash=False)
    # one compiled-loop thread a task: a worker runs one task a thread, the cluster's cores are its workers
    futs = [client.submit(run_batch, sweep_f, lo, hi, threads=1, retries=RETRIES, pure=False) for lo, hi in bl]
    if on_submitted is not None:
        on_submitted(futs)
    tables, steps = [], 0
    for fut, table in distributed.as_completed(futs, with_results=True):
        tables.append(table)
        steps += (table["_meta"]["hi"] - table["_meta"]["lo"]) * sweep.scn.n_steps
        if progress is not None:
            progress(len(tables), steps)
    wall = time.perf_counter() - t0
    states, removed1 = client.run_on_scheduler(_task_state, [f.key for f in futs])
    tables, metas = split_meta(tables)
    known = all(s is not None and r is not None for s, r in states.values())
    lost = {k: s for k, (s, _) in states.items() if s}
    erred = {k: RETRIES - r for k, (_, r) in states.items() if r is not None and RETRIES - r > 0}
    table = concat_tables(tables)          # every run exactly once, or ValueError
    busy = sum(m["seconds"] for m in metas)
    cpu = sum(m["cpu_s"] for m in metas)
    report = {"backend": "dask", "scheduler": client.scheduler.address, "workers": workers,
              "batches": len(bl), "batch_runs": size, "wall_s": wall, "run_steps": sweep.run_steps,
              "run_steps_per_s": sweep.run_steps / wall if wall > 0 else math.nan,
              "worker_busy_s": busy, "worker_cpu_s": cpu, "overhead_per_task_s": max(0.0, (wall * workers - busy) / len(bl)),
              "workers_lost": int(removed1 - removed0) if None not in (removed0, removed1) else None,
              "batches_rerun_lost_worker": len(lost) if known else None,
              "batches_retried_after_error": len(erred) if known else None,
              "worker_pids": sorted({m["pid"] for m in metas}),
              "design": metas[0]["design"] if metas else None,
              "controller": metas[0]["controller"] if metas else sweep.controller}
    del futs
    return table, report
