"""Every deadline miss of a real-time run attributed to the part of the rig (or the law) that
lost the time, from the two nodes' per-sample records (docs/realtime.md, "Misses and their
causes"; docs/decisions.md D29).

The exchange of period k, on one clock (CLOCK_MONOTONIC, both processes on one host)::

    grid_k --plant--> tick_k --bus--> rx_kernel_k --wake--> rx_k --law--> enc_k --reply--> arrival_k
    (the tick)   (the plant's      (the sample at      (the controller    (decode, step,  (send, and the
                  wake, its send)   the controller's    read it)           encode)         bus back to the
                                    socket: kernel)                                        plant: kernel)

Command k is on time when ``arrival_k < grid_{k+1}``.  Each missed period is attributed to the
segment that took longer than it usually does (its largest excess over the segment's median in
the on-time periods), or to where its chain broke; a run of consecutive misses is a **hold**,
attributed to the cause of most of its periods:

* ``law``: the controller's compute (decode, step, encode) took the most time beyond its usual
  (a step that took more than :data:`STOPPED_IN_STEP` times the law's median and two periods is
  the controller not running: the wall clock cannot tell them apart, a servo law does not vary so);
* ``controller``: the controller was woken late, or did not run (the sample waited in its
  socket); also its send;
* ``plant``: the plant reached its tick late (it lost the CPU; with the default slip its clock
  paused, so this is rare);
* ``bus``: delivery, either way, took longer than usual, or a frame never came.

With an external controller (``--controller external``: no records but the plant's) the plant
sees only the round trip: a miss is the ``plant``'s (late for its tick) or the ``controller``'s
(the controller under test and the bus together).

The law's budget (the period minus the medians of the other segments: what the rest of the
exchange leaves it) is reported beside, with the compute percentiles.  Everything but ``law``
is the **rig**: a verdict that fails after a rig hold of
at least :data:`STALL_PERIODS` periods exits 5, "the rig could not hold real time"
(:func:`rig_failure`).
"""
from __future__ import annotations

import math

import numpy as np

#: the causes, in the order a report lists them
CAUSES = ("law", "controller", "plant", "bus")
RIG_CAUSES = ("controller", "plant", "bus")
#: a rig hold this long (periods) before a failed verdict makes it the rig's failure (exit 5):
#: the loops here tolerate isolated misses (half of the commands lost at random still passes,
#: docs/tolerance.md), not a held command for many periods in a row
STALL_PERIODS = 10
#: a "law overrun" this many times the law's median compute, and over two periods, is read as the
#: controller process not running during its step (a host stall), not as the law being slow
STOPPED_IN_STEP = 20
_SEGMENTS = ("plant", "bus_out", "wake", "law", "reply")
_SEGMENT_CAUSE = {"plant": "plant", "bus_out": "bus", "wake": "controller", "law": "law", "reply": "bus"}


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the runs of True in ``mask``."""
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def segments(pc: dict, cc: dict, n: int) -> dict[str, np.ndarray]:
    """The five segments of each period's exchange (ns, float; NaN where a record is missing)."""
    def col(d, name):
        a = np.asarray(d.get(name, np.full(n, -1)), dtype=np.int64)[:n]
        if a.size < n:
            a = np.concatenate([a, np.full(n - a.size, -1, np.int64)])
        return np.where(a >= 0, a.astype(float), math.nan)

    grid, tick, arr = col(pc, "grid_ns"), col(pc, "tick_ns"), col(pc, "arrival_ns")
    rxk, rx, enc, tx = col(cc, "rx_kernel_ns"), col(cc, "rx_ns"), col(cc, "enc_ns"), col(cc, "tx_ns")
    if np.all(np.isnan(rx)):           # no controller records (an external controller): the plant's view
        z = np.zeros(n)
        return {"plant": tick - grid, "bus_out": z, "wake": arr - tick, "law": z, "reply": z}
    if np.all(np.isnan(rxk)):          # records of a controller without kernel times: the read time
        rxk = rx
    # a command computed and never sent (superseded: the controller was behind) has no reply at all
    reply = np.where(np.isnan(tx) & np.isfinite(enc), math.inf, arr - enc)
    return {"plant": tick - grid, "bus_out": rxk - tick, "wake": rx - rxk, "law": enc - rx, "reply": reply}


def attribute(pc: dict, cc: dict, n: int, rate_hz: float) -> dict:
    """The ``details.misses`` document: missed periods per cause, every hold with its cause, the
    longest hold (and the longest one of the rig), the law's budget and the segments' medians."""
    T = 1e9 / rate_hz
    miss = np.asarray(pc.get("miss", np.zeros(n)), dtype=bool)[:n]
    seg = segments(pc, cc, n)
    ok = ~miss
    med = {}
    for name, v in seg.items():
        good = v[ok & np.isfinite(v)]      # (inf: a command never sent)
        med[name] = float(np.median(good)) if good.size else 0.0
    budget = T - sum(m for name, m in med.items() if name != "law")
    idx = np.flatnonzero(miss)
    cause, excess = causes_of(seg, med, idx, T)
    counts = {c: int(np.count_nonzero(cause == i)) for i, c in enumerate(CAUSES)}
    starts, ends = _runs(miss)
    pos = np.searchsorted(idx, starts)
    holds = []
    for a, b, i in zip(starts, ends, pos):
        c = cause[i:i + (b - a)]
        top = int(np.bincount(c, minlength=len(CAUSES)).argmax())     # the hold's cause: most of its periods'
        x = excess[i:i + (b - a)][c == top]
        x = x[np.isfinite(x)]
        holds.append({"start": int(a), "periods": int(b - a), "cause": CAUSES[top],
                      "excess_us": float(x.max()) / 1e3 if x.size else None})
    longest = max(holds, key=lambda h: h["periods"]) if holds else None
    rig = [h for h in holds if h["cause"] in RIG_CAUSES]
    rig_longest = max(rig, key=lambda h: h["periods"]) if rig else None
    return {"counts": counts, "holds": len(holds), "longest": longest, "longest_rig": rig_longest,
            "law_budget_us": budget / 1e3, "medians_us": {k: v / 1e3 for k, v in med.items()},
            "stall_periods": STALL_PERIODS,
            "rig_stalls": sum(1 for h in rig if h["periods"] >= STALL_PERIODS),
            "list": holds[:200], "listed": min(len(holds), 200)}


def causes_of(seg: dict, med: dict, idx: np.ndarray, period_ns: float) -> tuple[np.ndarray, np.ndarray]:
    """The cause of each missed period ``idx`` (indices into :data:`CAUSES`) and its excess (ns, NaN
    where the chain broke): the segment with the largest excess over its median (module doc); a
    chain that broke (the sample never delivered, never read, its command computed and not sent)
    names who broke it; nothing standing out and no command: the bus."""
    v = np.stack([seg[name][idx] for name in _SEGMENTS])                     # (segment, period)
    m = np.array([med[name] for name in _SEGMENTS])[:, None]
    x = np.where(np.isfinite(v), v - m, -np.inf)
    best = np.argmax(x, axis=0)
    ex = x[best, np.arange(idx.size)]
    code = {c: i for i, c in enumerate(CAUSES)}
    cause = np.array([code[_SEGMENT_CAUSE[s]] for s in _SEGMENTS])[best]
    law = v[_SEGMENTS.index("law")]
    stopped = (np.array(_SEGMENTS)[best] == "law") & (law > STOPPED_IN_STEP * max(med["law"], 1.0)) \
        & (law > 2 * period_ns)
    # a step that took twenty times the law's usual time and more than two periods: the process did
    # not run (the wall clock cannot tell the two apart; a servo law does not vary so)
    cause = np.where(stopped, code["controller"], cause)
    reply = v[_SEGMENTS.index("reply")]
    lost = np.isnan(reply) & (ex < period_ns / 2)
    cause = np.where(lost, code["bus"], cause)                               # nothing stood out, no command
    cause = np.where(reply == np.inf, code["controller"], cause)             # computed, never sent: behind
    cause = np.where(np.isnan(v[_SEGMENTS.index("wake")]), code["controller"], cause)   # never read
    cause = np.where(np.isnan(v[_SEGMENTS.index("bus_out")]), code["bus"], cause)       # never delivered
    ex = np.where(np.isfinite(ex), ex, np.nan)
    return cause, ex


def describe_hold(h: dict, rate_hz: float, t0_s: float = 0.0) -> str:
    """One hold in words: "the controller was not running: 92 periods held (4.62 ms) from t = 0.412 s"."""
    what = {"law": "the law overran its budget", "controller": "the controller was woken late or not running",
            "plant": "the plant reached its tick late", "bus": "the bus delivered late or lost a frame"}[h["cause"]]
    return (f"{what}: {h['periods']} periods held ({h['periods'] / rate_hz * 1e3:.2f} ms) from t = "
            f"{t0_s + h['start'] / rate_hz:.3f} s")


def rig_failure(doc: dict, misses: dict | None, rate_hz: float) -> str | None:
    """The reason a failed verdict is the rig's (exit 5), or None: the verdict failed and the run
    had a rig hold of at least :data:`STALL_PERIODS` periods (the longest is named)."""
    if doc.get("verdict") == "pass" or not misses:
        return None
    h = misses.get("longest_rig")
    if not h or h["periods"] < STALL_PERIODS:
        return None
    return (f"the rig could not hold real time: {describe_hold(h, rate_hz)}, then the verdict failed "
            f"({doc.get('reason') or 'not stable'}); the law was not judged")
