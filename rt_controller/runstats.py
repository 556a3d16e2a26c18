"""The per-run figures of a batch, compiled: the verdict's checks, the settle time, the
settled PES statistics and the indices of every run in one parallel pass over runs.

The readable definitions are :func:`rt_controller.verdict.judge`,
:func:`rt_controller.simulate.pes_statistics_of` and
:func:`rt_controller.indices.performance_indices`; this module computes the same numbers
(bit for bit, tests/test_fused.py) from a batch's runs-major records (``y_m[run, k]``,
``u[run, k]``), about a thousand times faster than calling those per run (1-1.5 ms a run).
To be the same bits, every sum is numpy's own: :func:`pairwise_sum` is numpy's pairwise
summation (``npy_pairwise_sum``, blocks of 128 with eight accumulators), and a mean, a
standard deviation and an RMS are formed as numpy forms them (``_methods._mean``, ``_var``).

A run whose verdict is anything but "pass" or "diverged" (a limit cycle at the amplifier
limit, a window that never settles, a growth candidate, off track: rare, and their reasons
carry figures) is flagged :data:`ST_JUDGE`, and the caller judges it with
:func:`rt_controller.verdict.judge` itself: so the verdict, the reason and the figures of
every run are exactly the readable path's.
"""
from __future__ import annotations

import math

import numpy as np

from hdd_core.jit import njit, prange

ST_PASS, ST_DIVERGED, ST_JUDGE = 0, 1, 2
#: the figures of a run (columns of ``F``)
(F_NVALID, F_SETTLE, F_PES_MEAN, F_PES_SIGMA, F_PES_N, F_L2_E, F_E_M, F_E_F, F_L2_U, F_L2_DU, F_C_U) = range(11)
F_W = 11
_PW_BLOCK = 128


@njit(cache=True)
def _leaf_sum(a, lo, n):
    """numpy's pairwise sum of a block of at most 128: a plain loop below 8, else eight
    accumulators combined as ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7)), then the rest."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    m = n - n % 8
    while i < m:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True)
def pairwise_sum(a, lo, n):
    """numpy's pairwise sum of a[lo:lo + n] (loops_utils.h.src, @TYPE@_pairwise_sum): blocks of
    at most 128 summed by :func:`_leaf_sum`; a longer range is split at n2 = n/2 rounded down to
    a multiple of 8 and the halves' sums added. numpy recurses; this walks the same tree with a
    stack (numba cannot cache a recursive function)."""
    if n <= _PW_BLOCK:
        return _leaf_sum(a, lo, n)
    s_lo = np.empty(64, np.int64)           # the path from the root: each node's range,
    s_n = np.empty(64, np.int64)
    s_left = np.empty(64)                   # its left half's sum once known
    s_done = np.zeros(64, np.bool_)         # whether it is known
    top = 0
    s_lo[0], s_n[0], s_done[0] = lo, n, False
    while True:
        m = s_n[top]
        if m > _PW_BLOCK:                   # descend into the left half
            n2 = m // 2
            n2 -= n2 % 8
            top += 1
            s_lo[top], s_n[top], s_done[top] = s_lo[top - 1], n2, False
            continue
        val = _leaf_sum(a, s_lo[top], m)
        while True:                         # hand val up: a left half waits for its right one
            if top == 0:
                return val
            top -= 1
            if s_done[top]:
                val = s_left[top] + val     # the node's sum: left + right
                continue
            s_left[top], s_done[top] = val, True
            n2 = s_n[top] // 2
            n2 -= n2 % 8
            top += 1
            s_lo[top], s_n[top], s_done[top] = s_lo[top - 1] + n2, s_n[top - 1] - n2, False
            break


@njit(cache=True)
def add_reduce(a):
    """np.add.reduce of a 1-D contiguous array: the pairwise sum of all of it (checked against
    numpy for lengths 1 .. 10^5 in tests/test_fused.py)."""
    return pairwise_sum(a, 0, a.shape[0])


@njit(cache=True)
def mean_std(a):
    """(np.mean(a), np.std(a)) as numpy forms them (ddof 0)."""
    n = a.shape[0]
    m = add_reduce(a) / n
    d = np.empty(n)
    for i in range(n):
        x = a[i] - m
        d[i] = x * x
    return m, math.sqrt(add_reduce(d) / n)


@njit(cache=True)
def rms(a):
    """np.sqrt(np.mean(a * a)) (indices.l2)."""
    n = a.shape[0]
    d = np.empty(n)
    for i in range(n):
        d[i] = a[i] * a[i]
    return math.sqrt(add_reduce(d) / n)


@njit(cache=True)
def _max_abs(a, lo, hi):
    """np.max(np.abs(a[lo:hi])) (NaN if any is NaN)."""
    m = -math.inf
    for i in range(lo, hi):
        v = abs(a[i])
        if v != v:
            return math.nan
        if v > m:
            m = v
    return m


@njit(cache=True)
def _settle_index(pes, a, b, band, hold):
    """verdict.settle_index of pes[a:b]: the first i from which |pes| <= band for hold samples."""
    n = b - a
    if n <= 0:
        return -1
    h = min(hold, n)
    run = 0
    for i in range(n):
        if abs(pes[a + i]) <= band:                 # NaN: outside
            run += 1
            if run >= h:
                return i - h + 1
        else:
            run = 0
    return -1


@njit(cache=True)
def _growth_candidate(pes, a, b, windows, floor, factor):
    """Whether verdict.growth_ratio of pes[a:b] can call it growing: its last / first window
    RMS beyond ``factor`` or a non-finite window (then judge decides with the whole test)."""
    n = (b - a) // windows
    if n < 8:
        return False
    first = last = 0.0
    for r in range(windows):
        v = rms(pes[a + r * n:a + (r + 1) * n])
        if not (abs(v) < math.inf):
            return True
        if r == 0:
            first = v
        last = v
    lo = max(floor, 1e-300)
    first = first if first > lo else lo
    last = last if last > lo else lo
    return last / first > factor


@njit(cache=True, parallel=True)
def figures(YM, U, y_d, target, wins, t_seek, has_seek, dt, i_max, pitch, diverge_m, band, hold, sat_share,
            growth_windows, growth_floor, growth_factor, growth_min_s, offtrack, n_f, ST, F, SETTLED):
    """Every run j: ST[j] (ST_PASS / ST_DIVERGED / ST_JUDGE), F[j, F_*] (n_valid, the settle
    time, the settled PES's mean, sigma and sample count, the six indices) and SETTLED[j, w]
    = the settle index of window w (-1: none). The windows ``wins`` [w] = (a, b) and their
    seeks (``t_seek``, ``has_seek``) are the scenario's (simulate.following_windows)."""
    runs, n = YM.shape
    nw = wins.shape[0]
    for j in prange(runs):
        ym = YM[j]
        u = U[j]
        for c in range(F_W):
            F[j, c] = math.nan
        for w in range(nw):
            SETTLED[j, w] = -1
        # 1. diverged: the first sample beyond (or not finite)
        nv = -1
        for k in range(n):
            if not (abs(ym[k] - y_d[k]) <= diverge_m):
                nv = k + 1
                break
        ST[j] = ST_PASS
        if nv >= 0:
            ST[j] = ST_DIVERGED
            F[j, F_NVALID] = nv
            continue
        F[j, F_NVALID] = n
        # 2. a limit cycle at the amplifier limit: the last quarter at the limit
        t0 = n - max(1, n // 4)
        cnt = 0
        for k in range(t0, n):
            if abs(u[k]) >= 0.999 * i_max:
                cnt += 1
        judge = cnt / (n - t0) > sat_share
        pes = np.empty(n)
        for k in range(n):
            pes[k] = target[k] - ym[k]
        # 3. settled in every window
        first_settle = True
        longest = -1
        la = lb = 0
        if not judge:
            for w in range(nw):
                a, b = wins[w, 0], wins[w, 1]
                if b - a <= 0:
                    continue
                i = _settle_index(pes, a, b, band, hold)
                if i < 0:
                    judge = True
                    break
                SETTLED[j, w] = i
                if has_seek[w] and first_settle:
                    F[j, F_SETTLE] = (a + i) * dt - t_seek[w]
                    first_settle = False
                if b - (a + i) > longest:
                    longest = b - (a + i)
                    la, lb = a + i, b
        # 4. growth over the longest settled window; 5. off track after settling
        m = 0
        if not judge and longest >= 0:
            judged = (lb - la) * dt >= growth_min_s
            if judged and _growth_candidate(pes, la, lb, growth_windows, growth_floor * pitch, growth_factor):
                judge = True
            else:
                for w in range(nw):
                    if SETTLED[j, w] >= 0:
                        m += wins[w, 1] - (wins[w, 0] + SETTLED[j, w])
                sel = np.empty(m)
                q = 0
                for w in range(nw):
                    if SETTLED[j, w] >= 0:
                        for k in range(wins[w, 0] + SETTLED[j, w], wins[w, 1]):
                            sel[q] = pes[k]
                            q += 1
                for k in range(m):
                    if abs(sel[k]) > offtrack * pitch:
                        judge = True
                        break
                if not judge and m >= 2:
                    F[j, F_PES_MEAN], F[j, F_PES_SIGMA] = mean_std(sel)
                F[j, F_PES_N] = m
        if judge:
            ST[j] = ST_JUDGE
        # the indices (performance_indices) of e = y_m - y_d and u
        e = np.empty(n)
        for k in range(n):
            e[k] = ym[k] - y_d[k]
        F[j, F_L2_E] = rms(e)
        F[j, F_E_M] = _max_abs(e, 0, n)
        F[j, F_E_F] = _max_abs(e, n - n_f, n)
        l2u = rms(u)
        F[j, F_L2_U] = l2u
        if n >= 2:
            du = np.empty(n - 1)
            for k in range(n - 1):
                du[k] = u[k + 1] - u[k]
            F[j, F_L2_DU] = rms(du)
        F[j, F_C_U] = math.nan if l2u == 0.0 else F[j, F_L2_DU] / l2u


__all__ = ["figures", "pairwise_sum", "add_reduce", "mean_std", "rms", "ST_PASS", "ST_DIVERGED", "ST_JUDGE"]
