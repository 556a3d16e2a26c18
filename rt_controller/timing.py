"""Command timing for offline runs: which command the plant applies in each period, and when.

A :class:`Schedule` says, for every period k (and every run of a batch), the sample whose
command switches the plant's input in that period, ``src[k]``, and the arrival fraction
``tau[k]`` at which it switches (the split-period update of :mod:`rt_plant.linear`):

* ``src[k] = j >= 0``: command j (computed from sample j <= k) switches at ``tau[k] T``
  after tick k: j = k on time, j < k a late command;
* ``src[k] = HOLD`` (-1): no switch, the previous command is held (a miss, a lost command);
* ``src[k] = SAFE`` (-2): the plant's safe state, 0 A (a real-time run's watchdog episode).

``rt_controller.simulate.run_closed_loop(..., timing=schedule)`` steps the plant with it;
without a schedule every period applies its own command at the scenario's fixed
``delay_fraction`` (``simulate``, lockstep).

The schedule is built from per-command arrival times by the rules of the real-time plant
(docs/realtime.md, Timing model; :func:`from_arrivals`): command k arriving ``a_k``
periods after tick k lands in period ``k + floor(a_k)``; in a period, its own command wins
(applied at its arrival), else the newest late command newer than the last one applied
(at its arrival; older ones of the period are superseded), else the input is held. A
lost command never arrives (``a_k = inf``). Or it is read back from a real-time run's
plant records (:func:`from_plant_records`: applied sample, arrival fraction and safe state
per period), so that an offline run repeats the timing the machine gave it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

HOLD = -1
SAFE = -2


@dataclass
class Schedule:
    """``src`` (int64) and ``tau`` (float64), shape (n,) for one run or (n, runs) for a batch."""

    src: np.ndarray
    tau: np.ndarray
    source: str = ""

    @property
    def n(self) -> int:
        return int(self.src.shape[0])

    @property
    def runs(self) -> int | None:
        return None if self.src.ndim == 1 else int(self.src.shape[1])

    def column(self, j: int) -> "Schedule":
        """Run j of a batch as a one-run schedule."""
        return Schedule(self.src[:, j].copy(), self.tau[:, j].copy(), self.source)

    def stats(self) -> dict:
        """Counts of the periods: on time, late applied, held, safe (over every run)."""
        k = np.arange(self.n).reshape((-1,) + (1,) * (self.src.ndim - 1))
        total = self.src.size
        return {"periods": int(total), "on_time": int(np.count_nonzero(self.src == k)),
                "late_applied": int(np.count_nonzero((self.src >= 0) & (self.src < k))),
                "held": int(np.count_nonzero(self.src == HOLD)), "safe": int(np.count_nonzero(self.src == SAFE))}


def stack(schedules: list[Schedule]) -> Schedule:
    """One batch schedule, a column per one-run schedule (all of the same length)."""
    return Schedule(np.stack([s.src for s in schedules], axis=1), np.stack([s.tau for s in schedules], axis=1),
                    "; ".join(dict.fromkeys(s.source for s in schedules)))


def from_arrivals(arrival: np.ndarray, source: str = "") -> Schedule:
    """The plant's rules (module doc) applied to per-command arrival times ``arrival[k]``
    (periods after tick k, >= 0; ``inf``: lost), one run."""
    a = np.asarray(arrival, float)
    n = len(a)
    if np.any(a < 0) or np.any(np.isnan(a)):
        raise ValueError("arrival times must be >= 0 periods after their tick (inf: lost)")
    src = np.full(n, HOLD, np.int64)
    tau = np.zeros(n)
    fin = np.isfinite(a)
    period = np.full(n, -1, np.int64)
    period[fin] = np.arange(n)[fin] + np.floor(a[fin]).astype(np.int64)
    frac = np.where(fin, a - np.floor(np.where(fin, a, 0.0)), 0.0)
    # per period, the commands that land in it (in index order)
    order = np.argsort(np.where(fin & (period < n), period, n), kind="stable")
    last = -1
    i = 0
    for m in range(n):
        best = -1
        while i < n and fin[order[i]] and period[order[i]] == m:
            j = int(order[i])
            if j > last and j > best:       # newest wins; older than the last applied: stale
                best = j
            i += 1
        if best >= 0:
            src[m] = best
            tau[m] = frac[best]
            last = best
    return Schedule(src, tau, source)


def fixed_delay(n: int, delay: float) -> Schedule:
    """Every command ``delay`` periods after its tick (any delay >= 0: beyond one period the
    command of sample k lands in period k + floor(delay))."""
    return from_arrivals(np.full(n, float(delay)), f"delay {delay:g} T")


def jitter(n: int, base: float, jitter_periods: float, seed: int) -> Schedule:
    """Arrivals ``base + U(0, jitter)`` periods after each tick (seeded; a latency jitter is
    one-sided: nothing arrives before the fixed part of the delay)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x717]))
    return from_arrivals(base + jitter_periods * rng.random(n), f"jitter U(0, {jitter_periods:g} T) on {base:g} T")


def drops(n: int, base: float, rate: float, seed: int) -> Schedule:
    """Every command at ``base`` periods, each lost with probability ``rate`` (seeded): a lost
    command leaves the previous one in force."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD20]))
    a = np.full(n, float(base))
    a[rng.random(n) < rate] = math.inf
    return from_arrivals(a, f"drop {rate:g} at {base:g} T")


def from_plant_records(pc: dict, n: int | None = None, source: str = "") -> Schedule:
    """The timing a real-time run's plant applied (its records: ``applied_seq``, ``tau``,
    ``safe`` per period; docs/realtime.md): the periods it held, the late commands it applied
    and where, the arrival fraction of every switch, the safe-state periods."""
    app = np.asarray(pc["applied_seq"], np.int64)
    rows = len(app) if n is None else min(int(n), len(app))
    src = app[:rows].copy()
    tau = np.nan_to_num(np.asarray(pc["tau"], float)[:rows], nan=0.0)
    safe = np.asarray(pc.get("safe", np.zeros(rows)), np.int64)[:rows] != 0
    src[safe & (src < 0)] = SAFE
    src[(src >= 0) & (src > np.arange(rows))] = HOLD     # never: a command from the future
    tau = np.clip(tau, 0.0, np.nextafter(1.0, 0.0))
    return Schedule(src, tau, source or "plant records")


def switch_delays(sch: Schedule, first: int = 0) -> np.ndarray:
    """The delay of every switch of the plant's input, in periods after the tick of the sample
    whose command it applies: ``k - src[k] + tau[k]`` over the periods with a switch (on time
    and late commands; held and safe-state periods have none). One run; ``sch`` holds the
    periods from ``first`` on."""
    src, tau = np.asarray(sch.src), np.asarray(sch.tau, float)
    k = first + np.arange(len(src))
    on = src >= 0
    return (k[on] - src[on]) + np.nan_to_num(tau[on], nan=0.0)


def delay_summary(delays: np.ndarray, period_s: float, periods: int) -> dict:
    """The switch delays of a run (``delays`` in its periods of ``period_s``; ``periods`` run):
    mean, median, p99 and max in us and periods, the switches, the share of periods without one."""
    d = np.asarray(delays, float)
    if d.size == 0:
        raise ValueError("no command was applied: no delay to read")
    us = 1e6 * period_s
    q = np.percentile(d, [50, 99])
    return {"delay_us": float(d.mean() * us), "delay_periods": float(d.mean()), "p50_us": float(q[0] * us),
            "p99_us": float(q[1] * us), "max_us": float(d.max() * us), "switches": int(d.size),
            "periods": int(periods), "held_share": float(1.0 - d.size / periods) if periods else 0.0,
            "rate_hz": 1.0 / period_s}


def design_delay(delay_s: float, rate_hz: float) -> float:
    """A measured delay as the fraction of the period a loop is designed for: rounded to 0.01 T
    (0.5 us at 19.9 kHz, far below what changes a design; the designs are cached by it)."""
    return round(float(delay_s) * float(rate_hz), 2)
