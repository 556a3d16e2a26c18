"""Tests of rt_controller.indices on synthetic signals with known values."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rt_controller.indices import diverged, performance_indices, pes_statistics, settle_time

KEYS = ("L2_e", "e_M", "e_F", "L2_u", "L2_du", "c_u")


def test_sinusoid_l2_and_peak():
    dt, f, A = 1e-5, 500.0, 3e-7
    t = np.arange(2000) * dt                    # exactly 10 periods
    e = A * np.sin(2 * np.pi * f * t)
    u = 0.2 * np.cos(2 * np.pi * f * t)
    r = performance_indices(e, u, dt)
    assert set(r) == set(KEYS)
    assert r["L2_e"] == pytest.approx(A / math.sqrt(2), rel=1e-12)
    assert r["L2_u"] == pytest.approx(0.2 / math.sqrt(2), rel=1e-12)
    assert r["e_M"] == pytest.approx(A, rel=1e-6)
    # du of a cosine: amplitude 2 sin(pi f dt) * 0.2, rms /sqrt2
    assert r["L2_du"] == pytest.approx(2 * math.sin(math.pi * f * dt) * 0.2 / math.sqrt(2), rel=1e-3)
    assert all(isinstance(r[k], float) for k in KEYS)


def test_constant_and_ramp_and_zero():
    dt = 1e-4
    n = 500
    r = performance_indices(np.full(n, -2e-6), np.full(n, 0.3), dt)
    assert r["c_u"] == 0.0 and r["L2_du"] == 0.0
    assert r["L2_u"] == pytest.approx(0.3, rel=1e-15)
    assert r["L2_e"] == pytest.approx(2e-6, rel=1e-15) and r["e_M"] == 2e-6 and r["e_F"] == 2e-6
    slope = 40.0                                # A/s
    u = slope * np.arange(n) * dt
    r = performance_indices(np.zeros(n), u, dt)
    assert r["L2_du"] == pytest.approx(slope * dt, rel=1e-12)
    assert r["c_u"] == pytest.approx(slope * dt / math.sqrt(np.mean(u * u)), rel=1e-12)
    assert r["L2_e"] == 0.0
    r = performance_indices(np.zeros(n), np.zeros(n), dt)
    assert math.isnan(r["c_u"]) and r["L2_du"] == 0.0
    r = performance_indices(np.ones(1), np.ones(1), dt)
    assert math.isnan(r["L2_du"]) and math.isnan(r["c_u"])


def test_e_F_is_the_last_millisecond():
    dt = 1e-4                                   # last 1 ms: t >= t_99 - 1e-3 = t_89 -> 11 samples
    n = 100
    e = np.full(n, 1e-9)
    e[89] = -5e-7                               # inside the closed window
    e[88] = 9e-7                                # just outside it
    r = performance_indices(e, np.ones(n), dt)
    assert r["e_F"] == 5e-7 and r["e_M"] == 9e-7
    e[89] = 1e-9
    r = performance_indices(e, np.ones(n), dt)
    assert r["e_F"] == 1e-9
    assert performance_indices(e, np.ones(n), dt, last_s=1.1e-3)["e_F"] == 9e-7
    # a record shorter than the window: all of it
    assert performance_indices(np.array([7e-7, 0, 0, 0, 0]), np.ones(5), dt)["e_F"] == 7e-7


def test_2d_equals_columnwise():
    rng = np.random.default_rng(0)
    n, runs, dt = 777, 5, 5e-5
    E = rng.normal(size=(n, runs)) * np.array([1e-8, 1e-7, 1e-6, 0.0, 3e-9])
    U = rng.normal(size=(n, runs)).cumsum(axis=0) * 1e-3
    U[:, 3] = 0.0
    R = performance_indices(E, U, dt)
    for k in KEYS:
        assert R[k].shape == (runs,)
        col = np.array([performance_indices(E[:, j], U[:, j], dt)[k] for j in range(runs)])
        np.testing.assert_array_equal(R[k], col)
    assert math.isnan(R["c_u"][3])


def test_indices_reject_shape_mismatch_and_propagate_nan():
    with pytest.raises(ValueError):
        performance_indices(np.zeros(10), np.zeros(11), 1e-4)
    with pytest.raises(ValueError):
        performance_indices(np.zeros((10, 2)), np.zeros(10), 1e-4)
    e = np.zeros(10)
    e[3] = np.nan
    assert math.isnan(performance_indices(e, np.ones(10), 1e-4)["L2_e"])


# ---------------------------------------------------------------------------- PES

PITCH = 1e-6


def _rro_signal(n, spr, amps=(2e-8, 1e-8, 5e-9)):
    j = np.arange(n)
    ph = 2 * np.pi * j / spr
    return sum(a * np.sin((h + 1) * ph + 0.3 * h) for h, a in enumerate(amps)) + 1e-9


def test_pes_synchronous_signal_is_all_rro():
    spr, revs = 100, 40
    x = _rro_signal(spr * revs, spr)
    s = pes_statistics(x, spr, PITCH)
    assert s["revolutions"] == revs and s["bins"] == spr
    assert s["rro_three_sigma_um"] == pytest.approx(s["three_sigma_um"], rel=1e-9)
    assert s["nrro_three_sigma_um"] < 1e-9 * s["three_sigma_um"]
    assert s["mean_um"] == pytest.approx(1e-3, rel=1e-6)


def test_pes_synchronous_signal_non_integer_samples_per_rev():
    spr = 165.6                                 # e.g. 10 kHz servo at 3623 rpm
    n = int(spr * 60) + 37                      # 60 whole revolutions plus a partial one
    x = _rro_signal(n, spr)
    s = pes_statistics(x, spr, PITCH)
    assert s["revolutions"] == 60 and s["bins"] == 166
    # binning by phase leaves only the within-bin spread (< 1 bin of phase) as NRRO
    assert s["nrro_three_sigma_um"] < 0.05 * s["rro_three_sigma_um"]
    assert s["rro_three_sigma_um"] == pytest.approx(s["three_sigma_um"], rel=0.01)


def test_pes_white_noise_is_mostly_nrro_and_3sigma_of_gaussian():
    rng = np.random.default_rng(1)
    spr, revs, sigma = 200, 100, 1e-8
    x = rng.normal(0.0, sigma, size=spr * revs)
    s = pes_statistics(x, spr, PITCH)
    assert s["three_sigma_um"] == pytest.approx(3 * sigma * 1e6, rel=0.03)
    assert s["three_sigma_pct_track"] == pytest.approx(100 * 3 * sigma / PITCH, rel=0.03)
    assert s["sigma_um"] == pytest.approx(sigma * 1e6, rel=0.03)
    assert abs(s["mean_um"]) < 3 * sigma * 1e6 / math.sqrt(x.size) * 3
    # the synchronous average keeps about 1/revs of the noise variance
    assert s["nrro_three_sigma_um"] > 0.98 * s["three_sigma_um"]
    assert s["rro_three_sigma_um"] < 0.2 * s["three_sigma_um"]
    # variance splits exactly over whole revolutions
    assert s["rro_sigma_um"] ** 2 + s["nrro_sigma_um"] ** 2 == pytest.approx(s["sigma_um"] ** 2, rel=1e-10)


def test_pes_mixed_and_2d():
    rng = np.random.default_rng(2)
    spr, revs = 50, 80
    n = spr * revs
    rro = _rro_signal(n, spr)
    X = np.column_stack([rro + rng.normal(0, 1e-9, n), rng.normal(0, 5e-9, n), rro])
    S = pes_statistics(X, spr, PITCH)
    for k in ("mean_um", "sigma_um", "three_sigma_um", "three_sigma_pct_track",
              "rro_three_sigma_um", "nrro_three_sigma_um"):
        assert S[k].shape == (3,)
        col = [pes_statistics(X[:, j], spr, PITCH)[k] for j in range(3)]
        np.testing.assert_array_equal(S[k], col)
    assert S["nrro_three_sigma_um"][0] == pytest.approx(3e-3, rel=0.05)
    assert list(S["revolutions"]) == [revs] * 3


def test_pes_short_record():
    s = pes_statistics(np.ones(10) * 1e-9, 100.0, PITCH)
    assert s["revolutions"] == 0 and math.isnan(s["rro_three_sigma_um"])
    assert s["three_sigma_um"] == pytest.approx(0.0, abs=1e-15)


# ---------------------------------------------------------------------------- settle

def test_settle_time_of_exponential():
    dt, tau, A, tol, t0 = 1e-5, 1e-3, 2.6e-3, 1e-7, 2e-3
    t = np.arange(1500) * dt
    target = 5e-3
    y = np.where(t < t0, 0.0, target - A * np.exp(-(t - t0) / tau))
    exact = tau * math.log(A / tol)             # about 10.2 ms after t0
    got = settle_time(y, target, dt, tol, t0=t0)
    assert got == pytest.approx(exact, abs=0.01 * dt)
    coarse = settle_time(y, target, dt, tol, t0=t0, interpolate=False)
    assert exact <= coarse + 1e-15 and coarse - exact <= dt + 1e-15
    # without t0 the same instant, measured from 0
    assert settle_time(y, target, dt, tol) == pytest.approx(exact + t0, abs=0.01 * dt)


def test_settle_time_cases_and_2d():
    dt = 1e-4
    t = np.arange(400) * dt
    decay = np.exp(-t / 5e-3) * np.cos(2 * np.pi * 300 * t)
    Y = np.column_stack([decay, np.ones_like(t), np.full_like(t, 1e-3), decay * 2])
    tol = 1e-2
    R = settle_time(Y, 0.0, dt, tol)
    assert R.shape == (4,)
    assert math.isnan(R[1])                     # never settles
    assert R[2] == 0.0                          # inside from the start
    for j in (0, 3):
        assert R[j] == pytest.approx(settle_time(Y[:, j], 0.0, dt, tol), abs=0)
        inside = np.abs(Y[:, j]) <= tol
        k = int(np.flatnonzero(~inside)[-1])
        assert k * dt <= R[j] <= (k + 1) * dt
        assert np.all(inside[k + 1:])
    assert R[3] > R[0]
    # per-run targets and non-finite samples
    y = np.zeros(50)
    y[40] = np.nan
    assert settle_time(y, 0.0, dt, 1.0) == pytest.approx(41 * dt, abs=1e-15)
    R2 = settle_time(np.column_stack([np.ones(50), 2 * np.ones(50)]), np.array([1.0, 0.0]), dt, 0.5)
    assert R2[0] == 0.0 and math.isnan(R2[1])


def test_diverged():
    assert not diverged(np.array([0.0, -1.0, 1.0]), 1.0)
    assert diverged(np.array([0.0, 1.5]), 1.0)
    assert diverged(np.array([0.0, np.nan]), 1.0)
    assert diverged(np.array([np.inf]), 1e300)
    X = np.array([[0.0, 0.0, 0.0], [0.0, 2.0, np.nan]])
    np.testing.assert_array_equal(diverged(X, 1.0, axis=0), [False, True, True])
    assert diverged(X, 1.0) is True
