"""scipy.optimize.brentq written out: the same roots, for many brackets at once, without
importing scipy.optimize (half a second of every command's start).

:func:`brentq_many` follows scipy's brentq (``scipy/optimize/Zeros/brentq.c``, Charles
Harris's, and the Python wrapper's NaN check) operation for operation on every bracket;
tests/test_design.py holds the roots equal to scipy's, bit for bit.
"""
from __future__ import annotations

import math

import numpy as np


def brentq_many(fun, a, b, xtol, rtol: float = 4.0 * np.finfo(float).eps, maxiter: int = 100):
    """scipy.optimize.brentq on many brackets [a_i, b_i] at once: (roots, ok). ``fun(x)``
    evaluates the function at an array of points, elementwise; it is called with the current
    iterate of every bracket still searching, so one call serves them all (L(f) at one point
    costs numpy's overhead of ~40 small-array operations; at twenty points, about the same).

    Every bracket follows scipy's brentq (optimize/Zeros/brentq.c and the wrapper's NaN check)
    operation for operation, so each root is the one brentq returns (tested); ``ok`` is False
    where brentq raises ValueError (no sign change, a NaN); RuntimeError where it does (no
    convergence in ``maxiter``)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = len(a)
    xtol = np.broadcast_to(np.asarray(xtol, float), (n,))
    roots, ok = np.zeros(n), np.ones(n, bool)
    if n == 0:
        return roots, ok
    fa = np.asarray(fun(a), float)
    fb = np.asarray(fun(b), float)
    st = []                     # per bracket: [xpre, xcur, xblk, fpre, fcur, fblk, spre, scur]
    active = []
    for i in range(n):
        xpre, xcur, fpre, fcur = float(a[i]), float(b[i]), float(fa[i]), float(fb[i])
        if math.isnan(fpre) or math.isnan(fcur) or fpre * fcur > 0:
            ok[i] = False
        elif fpre == 0:
            roots[i] = xpre
        elif fcur == 0:
            roots[i] = xcur
        else:
            st.append([xpre, xcur, 0.0, fpre, fcur, 0.0, 0.0, 0.0])
            active.append(i)
    for _ in range(maxiter):
        if not active:
            return roots, ok
        nxt, nst = [], []
        for i, s in zip(active, st):
            xpre, xcur, xblk, fpre, fcur, fblk, spre, scur = s
            if fpre != 0 and fcur != 0 and (math.copysign(1.0, fpre) != math.copysign(1.0, fcur)):
                xblk, fblk = xpre, fpre
                spre = scur = xcur - xpre
            if abs(fblk) < abs(fcur):
                xpre, xcur, xblk = xcur, xblk, xcur
                fpre, fcur, fblk = fcur, fblk, fcur
            delta = (xtol[i] + rtol * abs(xcur)) / 2
            sbis = (xblk - xcur) / 2
            if fcur == 0 or abs(sbis) < delta:
                roots[i] = xcur
                continue
            if abs(spre) > delta and abs(fcur) < abs(fpre):
                if xpre == xblk:                                        # interpolate
                    stry = -fcur * (xcur - xpre) / (fcur - fpre)
                else:                                                   # extrapolate
                    dpre = (fpre - fcur) / (xpre - xcur)
                    dblk = (fblk - fcur) / (xblk - xcur)
                    stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
                if 2 * abs(stry) < min(abs(spre), 3 * abs(sbis) - delta):
                    spre, scur = scur, stry                             # good short step
                else:
                    spre = scur = sbis                                  # bisect
            else:
                spre = scur = sbis                                      # bisect
            xpre, fpre = xcur, fcur
            xcur = xcur + scur if abs(scur) > delta else xcur + (delta if sbis > 0 else -delta)
            nxt.append(i)
            nst.append([xpre, xcur, xblk, fpre, 0.0, fblk, spre, scur])
        if nxt:
            fx = np.asarray(fun(np.array([s[1] for s in nst])), float)
            keep_i, keep_s = [], []
            for i, s, v in zip(nxt, nst, fx):
                if math.isnan(v):
                    ok[i] = False
                    continue
                s[4] = float(v)
                keep_i.append(i)
                keep_s.append(s)
            nxt, nst = keep_i, keep_s
        active, st = nxt, nst
    if active:
        raise RuntimeError(f"brentq: failed to converge after {maxiter} iterations")
    return roots, ok


__all__ = ["brentq_many"]
