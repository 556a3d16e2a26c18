"""The machine's own timing floor, to be measured in the same run as any
real-time figure (docs/platform-facts.md: this shared 2-core VM is
descheduled for 20 us hundreds of times a second and for over 100 ms now and
then; a real-time figure means nothing without that floor next to it).

* :func:`measure_busy_loop` - a loop that only reads the clock: how often and
  how long the process loses the CPU.
* :func:`measure_sleep_wakeup` - :class:`hdd_core.rt.Waiter` lateness on a
  fixed period grid.
* :func:`measure_fifo_switch` - what the SCHED_FIFO <-> SCHED_OTHER switch of
  an ``rt`` waiter costs.
* :func:`run_cyclictest` - Debian's ``cyclictest`` (package rt-tests), when
  installed: the C floor for a sleeping SCHED_FIFO thread.

All times are CLOCK_MONOTONIC (``hdd_core.rt.clock_ns``).  Every loop records
ints into preallocated buffers and runs inside :func:`hdd_core.rt.gc_frozen`;
statistics are computed afterwards.  Results are plain dicts of numbers (JSON
ready); durations in seconds, times in microseconds unless a key says so.
"""
from __future__ import annotations

import math
import os
import shutil
import subprocess
import tempfile
from array import array

import numpy as np

from .errors import UserError
from .rt import Waiter, clock_ns, gc_frozen, sched_other, summarize_us, try_sched_fifo

#: samples of iteration time kept by the busy loop (ring buffer, power of 2)
_ITER_SAMPLES = 1 << 20


def _zeros_q(n: int) -> array:
    return array("q", bytes(8 * n))


def measure_busy_loop(duration_s: float, thresholds_us=(20, 50, 100, 1000),
                      period_us: float | None = None, keep_gaps: bool = False) -> dict:
    """Spin reading the clock for ``duration_s``; report the gaps.

    A gap is the time between two consecutive clock reads.  Returns::

        {"duration_s", "iterations",
         "gaps_per_s": {"20": rate, ...},      # gaps longer than each threshold
         "gaps": {"20": count, ...},
         "period_us", "gaps_per_s_over_period", "gaps_over_period",  # if period_us
         "max_gap_us", "worst_gaps_us": [5 largest],
         "iteration_us": {"p50", "p99", "p999", "max", "n"},  # last 2**20 iterations
         "dropped",                            # long gaps not stored (buffer full)
         "gap_list_ns": [[end, length], ...]}  # if keep_gaps: every stored gap, in order

    With ``keep_gaps`` every gap longer than the smallest threshold (or
    ``period_us``) is returned with the clock value at its end, so that gaps
    measured at the same time in other processes can be matched against it.

    Counts are exact unless ``dropped`` > 0 (then they are lower bounds).
    ``iteration_us`` is the loop's own iteration time, measurement included
    (about 0.1-0.3 us here): the resolution of the gap figures.
    """
    if duration_s <= 0:
        raise UserError(f"duration {duration_s}: must be > 0 s")
    thresholds = sorted(float(t) for t in thresholds_us)
    if not thresholds or thresholds[0] <= 0:
        raise UserError(f"thresholds_us {thresholds_us!r}: need positive thresholds")
    limits = thresholds + ([float(period_us)] if period_us else [])
    record_ns = int(min(limits) * 1000)
    cap = int(max(100_000, duration_s * 200_000))
    big = _zeros_q(cap)
    big_end = _zeros_q(cap)
    ring = _zeros_q(_ITER_SAMPLES)
    mask = _ITER_SAMPLES - 1
    dur_ns = int(duration_s * 1e9)
    clock = clock_ns
    with gc_frozen():
        i = k = dropped = 0
        prev = clock()
        start = prev
        end = start + dur_ns
        now = prev
        while now < end:
            now = clock()
            g = now - prev
            prev = now
            ring[i & mask] = g
            i += 1
            if g > record_ns:
                if k < cap:
                    big[k] = g
                    big_end[k] = now
                    k += 1
                else:
                    dropped += 1
        stop = now
    elapsed = (stop - start) * 1e-9
    gaps = np.frombuffer(big, dtype=np.int64, count=k) if k else np.zeros(0, np.int64)
    n_ring = min(i, _ITER_SAMPLES)
    iters = np.frombuffer(ring, dtype=np.int64, count=n_ring)
    res = {
        "duration_s": elapsed,
        "iterations": i,
        "gaps_per_s": {},
        "gaps": {},
    }
    for t in thresholds:
        c = int(np.count_nonzero(gaps > t * 1000))
        res["gaps"][_key(t)] = c
        res["gaps_per_s"][_key(t)] = c / elapsed
    if period_us:
        c = int(np.count_nonzero(gaps > period_us * 1000))
        res["period_us"] = float(period_us)
        res["gaps_over_period"] = c
        res["gaps_per_s_over_period"] = c / elapsed
    res["max_gap_us"] = float(iters.max() if gaps.size == 0 else max(gaps.max(), iters.max())) / 1000
    res["worst_gaps_us"] = [float(x) / 1000 for x in np.sort(gaps)[::-1][:5]]
    res["iteration_us"] = summarize_us(iters, unit="ns")
    res["dropped"] = dropped
    if keep_gaps:
        res["gap_list_ns"] = [[int(big_end[j]), int(big[j])] for j in range(k)]
    return res


def alone_ns(gaps, others) -> np.ndarray:
    """For each gap ``[end, length]`` of ``gaps``, the part of it [ns] not covered by any
    gap of ``others`` (lists as ``gap_list_ns`` of :func:`measure_busy_loop`).

    Two busy loops measured at the same time on the two cores: a gap seen by both at
    once is the whole machine stopped (the VM descheduled); the rest of a gap is time
    one core alone lost.
    """
    g = np.asarray(gaps, dtype=np.int64).reshape(-1, 2)
    o = np.asarray(others, dtype=np.int64).reshape(-1, 2)
    out = g[:, 1].astype(np.int64).copy()
    if not len(g) or not len(o):
        return out
    o_end = o[:, 0]
    o_start = o_end - o[:, 1]
    order = np.argsort(o_start)
    o_start, o_end = o_start[order], o_end[order]
    for i, (end, length) in enumerate(g):
        start = end - length
        # others that may overlap [start, end]: start before end, end after start
        j1 = int(np.searchsorted(o_start, end, side="left"))
        s_, e_ = o_start[:j1], o_end[:j1]
        m = e_ > start
        if not m.any():
            continue
        lo = np.maximum(s_[m], start)
        hi = np.minimum(e_[m], end)
        # union of the clipped intervals (they may overlap one another)
        idx = np.argsort(lo)
        lo, hi = lo[idx], hi[idx]
        covered, cur_lo, cur_hi = 0, int(lo[0]), int(hi[0])
        for a, b in zip(lo[1:], hi[1:]):
            if a > cur_hi:
                covered += cur_hi - cur_lo
                cur_lo, cur_hi = int(a), int(b)
            else:
                cur_hi = max(cur_hi, int(b))
        covered += cur_hi - cur_lo
        out[i] = length - covered
    return out


def _key(t: float) -> str:
    return str(int(t)) if float(t).is_integer() else str(t)


def measure_sleep_wakeup(duration_s: float, period_us: float, spin_us: float = 0.0,
                         rt: bool = False, priority: int = 80) -> dict:
    """:class:`Waiter` lateness on a fixed grid of deadlines ``period_us`` apart.

    Deadlines are ``t0 + k * period``.  As in cyclictest, a deadline that has
    already passed when the waiter returns is skipped (counted in
    ``skipped``), so one long stall gives one late sample, not a burst of
    catch-up samples.  Lateness = clock value returned - deadline.  Returns::

        {"duration_s", "period_us", "spin_us", "rt", "rt_message", "wakeups",
         "lateness_us": {"p50", "p99", "p999", "max", "n"},
         "late_over_period", "skipped", "skipped_fraction"}

    ``late_over_period`` counts wake-ups later than one whole period (a
    missed cycle for a loop at that period).
    """
    if duration_s <= 0 or period_us <= 0:
        raise UserError(f"duration {duration_s} s, period {period_us} us: both must be > 0")
    period_ns = int(period_us * 1000)
    n_max = int(duration_s * 1e9 / period_ns) + 2
    late = _zeros_q(n_max)
    waiter = Waiter(spin_ns=int(spin_us * 1000), rt=rt, priority=priority)
    clock = clock_ns
    with gc_frozen():
        start = clock() + period_ns
        end = start + int(duration_s * 1e9)
        deadline = start
        n = skipped = 0
        while deadline < end:
            now = waiter.wait_until(deadline)
            late[n] = now - deadline
            n += 1
            deadline += period_ns
            while deadline <= now:
                deadline += period_ns
                skipped += 1
        stop = clock()
    lat = np.frombuffer(late, dtype=np.int64, count=n)
    cycles = n + skipped
    return {
        "duration_s": (stop - start) * 1e-9,
        "period_us": float(period_us),
        "spin_us": float(spin_us),
        "rt": waiter.rt,
        "rt_message": waiter.rt_message,
        "wakeups": n,
        "lateness_us": summarize_us(lat, unit="ns"),
        "late_over_period": int(np.count_nonzero(lat > period_ns)),
        "skipped": skipped,
        "skipped_fraction": skipped / cycles if cycles else 0.0,
    }


def measure_fifo_switch(n: int = 2000, priority: int = 80) -> dict:
    """Cost of the SCHED_OTHER -> SCHED_FIFO -> SCHED_OTHER pair of an rt waiter.

    Returns ``{"ok", "message", "to_fifo_us": {...}, "to_other_us": {...},
    "pair_us": {...}}`` (summaries as :func:`summarize_us`); when SCHED_FIFO
    is refused, ``ok`` is False and no figures are given.
    """
    ok, msg = try_sched_fifo(priority)
    if not ok:
        return {"ok": False, "message": msg}
    sched_other()
    fifo, other = os.sched_param(priority), os.sched_param(0)
    a, b = _zeros_q(n), _zeros_q(n)
    clock = clock_ns
    setsched = os.sched_setscheduler
    FIFO, OTHER = os.SCHED_FIFO, os.SCHED_OTHER
    with gc_frozen():
        for i in range(n):
            t0 = clock()
            setsched(0, FIFO, fifo)
            t1 = clock()
            setsched(0, OTHER, other)
            t2 = clock()
            a[i] = t1 - t0
            b[i] = t2 - t1
    x, y = np.frombuffer(a, np.int64), np.frombuffer(b, np.int64)
    return {"ok": True, "message": msg, "n": n,
            "to_fifo_us": summarize_us(x), "to_other_us": summarize_us(y),
            "pair_us": summarize_us(x + y)}


# ---------------------------------------------------------------- cyclictest


def cyclictest_path() -> str | None:
    return shutil.which("cyclictest")


def run_cyclictest(duration_s: float, interval_us: int, priority: int = 80,
                   core: int | None = None, hist_max_us: int = 100_000,
                   timeout_s: float | None = None) -> dict | None:
    """Run Debian's ``cyclictest`` (rt-tests) and parse its histogram.

    Returns None when ``cyclictest`` is not on PATH.  Otherwise::

        {"ok": True, "cmd", "cycles", "min_us", "avg_us", "max_us",
         "p50_us", "p99_us", "p999_us", "overflows", "hist_max_us"}

    or ``{"ok": False, "cmd", "error"}`` when it fails (e.g. no privilege
    for SCHED_FIFO / mlockall).  Percentiles come from its 1-us histogram
    (bucket b holds latencies in [b, b+1) us; a percentile is the first
    bucket where the cumulative count reaches q * cycles); one that falls
    beyond ``hist_max_us`` is reported as ``inf``.  The duration is rounded
    up to whole seconds (cyclictest's unit).
    """
    exe = cyclictest_path()
    if exe is None:
        return None
    secs = max(1, math.ceil(duration_s))
    with tempfile.TemporaryDirectory(prefix="hdd-hil-cyclictest-") as tmp:
        hist = os.path.join(tmp, "hist.txt")
        cmd = [exe, "-q", "-m", f"-p{int(priority)}", "-i", str(int(interval_us)),
               "-D", str(secs), "-h", str(int(hist_max_us)), f"--histfile={hist}"]
        if core is not None:
            cmd += ["-a", str(int(core))]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True,
                                  timeout=timeout_s if timeout_s else secs + 30)
        except subprocess.TimeoutExpired:
            return {"ok": False, "cmd": " ".join(cmd), "error": "timed out"}
        text = ""
        if os.path.exists(hist):
            with open(hist) as f:
                text = f.read()
        if proc.returncode != 0 or not text:
            err = (proc.stderr.strip() or proc.stdout.strip() or "no histogram written")
            return {"ok": False, "cmd": " ".join(cmd),
                    "error": f"exit {proc.returncode}: {err.splitlines()[-1] if err else ''}"}
    res = parse_cyclictest_histogram(text)
    res.update(ok=True, cmd=" ".join(cmd), hist_max_us=int(hist_max_us))
    return res


def parse_cyclictest_histogram(text: str) -> dict:
    """Parse a cyclictest ``-h`` histogram (single thread) and its summary."""
    buckets: list[tuple[int, int]] = []
    summary: dict[str, str] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        if line.startswith("#"):
            body = line[1:].strip()
            if ":" in body:
                k, _, v = body.partition(":")
                summary[k.strip().lower()] = v.strip()
            continue
        parts = line.split()
        if len(parts) >= 2 and parts[0].isdigit() and parts[1].isdigit():
            buckets.append((int(parts[0]), int(parts[1])))

    def num(key: str) -> float:
        v = summary.get(key, "").split()
        try:
            return float(v[0])
        except (IndexError, ValueError):
            return math.nan

    counts = np.array([c for _, c in buckets], dtype=np.int64)
    lat = np.array([b for b, _ in buckets], dtype=np.int64)
    in_hist = int(counts.sum())
    # "# Total:" counts only the samples inside the histogram; the overflows
    # (latencies >= the -h limit) come on top of it.
    ovf = num("histogram overflows")
    overflows = 0 if math.isnan(ovf) else int(ovf)
    cycles = in_hist + overflows
    res = {"cycles": cycles, "min_us": num("min latencies"), "avg_us": num("avg latencies"),
           "max_us": num("max latencies"), "overflows": overflows}
    cum = np.cumsum(counts)
    for name, q in (("p50_us", 0.5), ("p99_us", 0.99), ("p999_us", 0.999)):
        if cycles == 0:
            res[name] = math.nan
            continue
        idx = int(np.searchsorted(cum, q * cycles, side="left"))
        res[name] = float(lat[idx]) if idx < lat.size else math.inf
    return res
