"""Performance indices of the IDCARC paper (Sec. IV.A) and PES statistics (Sec. IV.E).

Units: position / error in metres, time in seconds, current in amperes (the PES
statistics report micrometres and percent of the track pitch, as their key names say).

Array convention: every function accepts a 1-D array over time (one run) or a 2-D
array of shape ``(n_samples, n_runs)`` (many runs on one time base) and runs the same
code on both; for 1-D input the results are plain floats, for 2-D input arrays of shape
``(n_runs,)``.  Sample ``j`` (0-based) is at time ``t_j = j*dt``.  Non-finite samples
propagate (a diverged run gives nan / inf indices, never an exception).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["performance_indices", "pes_statistics", "settle_time", "diverged", "l2"]


def _as_2d(x, name: str) -> tuple[np.ndarray, bool]:
    a = np.asarray(x, dtype=float)
    if a.ndim == 1:
        return a[:, None], True
    if a.ndim == 2:
        return a, False
    raise ValueError(f"{name} must be 1-D (n_samples,) or 2-D (n_samples, n_runs), got shape {a.shape}")


def _runs_major(x, name: str) -> tuple[np.ndarray, bool]:
    """(n_runs, n_samples) C-contiguous copy, so every reduction runs along the
    contiguous last axis exactly as for a 1-D array (2-D results equal the column-wise
    1-D results bit for bit)."""
    a, one = _as_2d(x, name)
    return np.ascontiguousarray(a.T), one


def _out(v: np.ndarray, one: bool):
    return float(v[0]) if one else v


def l2(x, axis: int = 0):
    """``sqrt(mean(x^2))`` along ``axis``: the paper's L2[x] with the rectangle rule."""
    a = np.asarray(x, dtype=float)
    return np.sqrt(np.mean(a * a, axis=axis))


def performance_indices(e, u, dt: float, last_s: float = 1e-3) -> dict:
    """The six indices of Sec. IV.A for tracking error ``e`` [m] and control ``u`` [A].

    * ``L2_e = sqrt(1/T_f int_0^T_f |e|^2 dt)`` and ``L2_u`` likewise: the integral by
      the rectangle rule over the N samples, ``T_f = N dt``, i.e. the root of the
      sample mean of x^2 (independent of ``dt``).
    * ``e_M = max |e|`` over the record.
    * ``e_F = max |e|`` over ``T_f - last_s <= t <= T_f`` (paper: the last 1 ms), with
      ``T_f = t_{N-1}`` the last sample time and the interval closed as printed, i.e.
      the last ``floor(last_s/dt) + 1`` samples (all, if the record is shorter).
    * ``L2_du = sqrt(1/N sum_j (u_j - u_{j-1})^2)``: the root mean square of the
      ``N = n_samples - 1`` successive differences of the record (the paper's N counts
      differences); nan for a single sample.
    * ``c_u = L2_du / L2_u``, the chattering; defined as nan when ``L2_u == 0`` (a zero
      input has no relative chattering).

    ``e`` and ``u`` must have the same shape, 1-D or 2-D ``(n_samples, n_runs)``.
    Returns a dict with keys ``L2_e, e_M, e_F, L2_u, L2_du, c_u``.
    """
    E, one = _runs_major(e, "e")
    U, one_u = _runs_major(u, "u")
    if E.shape != U.shape or one != one_u:
        raise ValueError(f"e and u must have the same shape, got {np.shape(e)} and {np.shape(u)}")
    n = E.shape[1]
    if n == 0:
        raise ValueError("empty record")
    dt, last_s = float(dt), float(last_s)
    if not (dt > 0.0 and math.isfinite(dt)):
        raise ValueError(f"dt must be > 0, got {dt}")
    if not last_s >= 0.0:
        raise ValueError(f"last_s must be >= 0, got {last_s}")
    # Samples with t_j >= t_{N-1} - last_s; the 1e-9 guards last_s/dt = 9.9999999...
    n_f = min(n, int(math.floor(last_s / dt + 1e-9)) + 1)
    absE = np.abs(E)
    L2_e = l2(E, axis=1)
    L2_u = l2(U, axis=1)
    if n >= 2:
        L2_du = l2(np.diff(U, axis=1), axis=1)
    else:
        L2_du = np.full(U.shape[0], np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        c_u = np.where(L2_u == 0.0, np.nan, L2_du / np.where(L2_u == 0.0, 1.0, L2_u))
    return {
        "L2_e": _out(L2_e, one),
        "e_M": _out(np.max(absE, axis=1), one),
        "e_F": _out(np.max(absE[:, n - n_f:], axis=1), one),
        "L2_u": _out(L2_u, one),
        "L2_du": _out(L2_du, one),
        "c_u": _out(c_u, one),
    }


def pes_statistics(pes, samples_per_rev: float, track_pitch_m: float) -> dict:
    """PES statistics of Sec. IV.E with an RRO / NRRO split by synchronous averaging.

    ``pes`` is the position error [m] during track following, sampled uniformly,
    ``samples_per_rev`` servo samples per spindle revolution (e.g. ``fs * 60 / rpm``;
    may be non-integer) and ``track_pitch_m`` the track pitch [m].

    * ``mean_um``, ``sigma_um`` (population standard deviation, ddof = 0),
      ``three_sigma_um`` and ``three_sigma_pct_track = 100 * 3 sigma / track pitch``
      (the paper's guideline is < 10 %) are over the whole record.
    * RRO / NRRO use only the whole revolutions at the start of the record,
      ``revolutions = floor(n_samples / samples_per_rev)``, i.e. the samples with
      ``j < revolutions * samples_per_rev``.  Each sample is binned by its rotational
      phase ``frac(j / samples_per_rev)`` into ``M = round(samples_per_rev)`` bins
      (bin ``floor(M * frac)``; for an integer samples_per_rev bin ``j mod M``).  The
      RRO is the per-bin mean over the revolutions (it includes the DC mean), repeated
      over the record; the NRRO is ``pes - RRO``.  ``rro_three_sigma_um`` and
      ``nrro_three_sigma_um`` are 3 times their standard deviations over those samples,
      so ``sigma_rro^2 + sigma_nrro^2`` equals the variance of those samples exactly.
      With R revolutions the RRO estimate still carries about 1/R of the NRRO variance
      (no bias correction is applied, as in a plain synchronous average).  With fewer
      than one whole revolution these four values are nan.

    Also returned: ``rro_sigma_um``, ``nrro_sigma_um``, ``bins``.  1-D input gives floats
    (``revolutions``, ``bins`` ints); 2-D ``(n_samples, n_runs)`` gives per-run arrays.
    """
    P, one = _runs_major(pes, "pes")
    spr = float(samples_per_rev)
    pitch = float(track_pitch_m)
    if not (spr >= 1.0 and math.isfinite(spr)):
        raise ValueError(f"samples_per_rev must be >= 1, got {samples_per_rev}")
    if not pitch > 0.0:
        raise ValueError(f"track_pitch_m must be > 0, got {track_pitch_m}")
    runs, n = P.shape
    if n == 0:
        raise ValueError("empty record")
    mean = np.mean(P, axis=1)
    sigma = np.std(P, axis=1)
    m_bins = int(round(spr))
    revs = int(math.floor(n / spr + 1e-12))
    if revs >= 1:
        j = np.arange(n, dtype=float)
        nu = int(np.count_nonzero(j < revs * spr - 1e-9))
        if spr.is_integer():
            bins = np.arange(nu) % m_bins
        else:
            phase = np.mod(j[:nu] / spr, 1.0)
            bins = np.minimum((phase * m_bins).astype(np.int64), m_bins - 1)
        X = P[:, :nu]
        counts = np.bincount(bins, minlength=m_bins).astype(float)
        rro_bins = np.empty((runs, m_bins))
        for r in range(runs):
            with np.errstate(invalid="ignore", divide="ignore"):
                # empty bins (possible only for a phase bin narrower than a sample) are
                # nan here but never indexed below
                rro_bins[r] = np.bincount(bins, weights=X[r], minlength=m_bins) / counts
        rro = np.ascontiguousarray(rro_bins[:, bins])
        nrro = X - rro
        rro_sigma = np.std(rro, axis=1)
        nrro_sigma = np.std(nrro, axis=1)
    else:
        rro_sigma = np.full(runs, np.nan)
        nrro_sigma = np.full(runs, np.nan)
    um = 1e6
    out = {
        "mean_um": _out(mean * um, one),
        "sigma_um": _out(sigma * um, one),
        "three_sigma_um": _out(3.0 * sigma * um, one),
        "three_sigma_pct_track": _out(300.0 * sigma / pitch, one),
        "rro_three_sigma_um": _out(3.0 * rro_sigma * um, one),
        "nrro_three_sigma_um": _out(3.0 * nrro_sigma * um, one),
        "rro_sigma_um": _out(rro_sigma * um, one),
        "nrro_sigma_um": _out(nrro_sigma * um, one),
        "revolutions": revs if one else np.full(runs, revs),
        "bins": m_bins if one else np.full(runs, m_bins),
    }
    return out


def settle_time(y, target, dt: float, tol, t0: float = 0.0, interpolate: bool = True):
    """Time [s] from ``t0`` until ``|y - target|`` stays within ``tol`` to the end.

    ``y`` is 1-D or 2-D ``(n_samples, n_runs)`` sampled at ``t_j = j dt``; ``target``
    and ``tol`` broadcast against it (scalars, per-run ``(n_runs,)``, or time series).
    Only samples with ``t_j >= t0`` (the seek start) are considered.  The settle
    instant is the first sample of the final stretch inside the band (``|y - target|
    <= tol``; non-finite samples count as outside).  With ``interpolate`` (default) it
    is refined by linear interpolation of ``|y - target|`` between the last sample
    outside and the first inside, giving sub-sample resolution; the result is then
    between those two sample times.  0.0 if the run is inside the band from ``t0`` on;
    nan if the last sample is outside (it never settles) or there is no sample at or
    after ``t0``.
    """
    Y, one = _as_2d(y, "y")
    dt, t0 = float(dt), float(t0)
    if not dt > 0.0:
        raise ValueError(f"dt must be > 0, got {dt}")
    tgt = np.asarray(target, dtype=float)
    tl = np.asarray(tol, dtype=float)
    if one:  # 1-D time series of target / tol -> column
        tgt = tgt[:, None] if tgt.ndim == 1 else tgt
        tl = tl[:, None] if tl.ndim == 1 else tl
    n, runs = Y.shape
    err = np.abs(Y - tgt)
    tol_b = np.broadcast_to(tl, err.shape)
    k0 = max(0, int(math.ceil(t0 / dt - 1e-9)))
    res = np.full(runs, np.nan)
    if k0 >= n:
        return _out(res, one)
    inside = err[k0:] <= tol_b[k0:]           # nan -> False (outside)
    m = inside.shape[0]
    # index (relative to k0) of the last outside sample, -1 if none
    rev_first_out = np.argmax(~inside[::-1], axis=0)
    any_out = np.any(~inside, axis=0)
    last_out = np.where(any_out, m - 1 - rev_first_out, -1)
    for r in range(runs):
        lo = int(last_out[r])
        if lo == m - 1:
            continue                            # never settles
        if lo < 0:
            res[r] = 0.0
            continue
        ka, kb = k0 + lo, k0 + lo + 1
        tk = kb * dt
        if interpolate:
            ea, eb, tb = err[ka, r], err[kb, r], tol_b[ka, r]
            if math.isfinite(ea) and ea > eb:
                frac = min(1.0, max(0.0, (ea - tb) / (ea - eb)))
                tk = (ka + frac) * dt
        res[r] = max(0.0, tk - t0)
    return _out(res, one)


def diverged(x, limit: float, axis: int | None = None):
    """True if any sample is non-finite or ``|x| > limit``.

    ``axis=None``: one bool over the whole array; ``axis=0`` on a 2-D
    ``(n_samples, n_runs)`` array: one bool per run (numpy array).
    """
    a = np.asarray(x, dtype=float)
    bad = ~(np.abs(a) <= float(limit))         # nan / inf / too large
    r = np.any(bad, axis=axis)
    return bool(r) if axis is None else r
