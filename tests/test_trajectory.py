"""Tests of hdd_scenario.trajectory: the SMART quintic, seek time and workloads."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from hdd_scenario.trajectory import (
    Hold, SmartSeek, Trajectory, Workload, accel_from_current, feedforward_peak,
    shortest_duration,
)

# (D [m], t_f [s], v_f [m/s], a_f [m/s^2], start_s, y0_m)
CASES = [
    (2600e-6, 2.5e-3, 0.0, 0.0, 0.0, 0.0),
    (-1e-6, 3e-4, 0.0, 0.0, 0.0123, 5e-3),
    (1e-3, 1e-3, 0.3, 0.0, 0.0, 0.0),
    (1e-3, 1e-3, 0.0, -200.0, 1e-3, -2e-3),
    (-5e-4, 7e-3, -0.05, 12.0, 0.1, 1e-6),
    (0.0, 1e-3, 0.2, 100.0, 0.0, 0.0),
]


def _scales(D, t_f, v_f, a_f):
    s = abs(D) + abs(v_f) * t_f + abs(a_f) * t_f * t_f
    return s, s / t_f, s / (t_f * t_f)


@pytest.mark.parametrize("D,t_f,v_f,a_f,t0,y0", CASES)
def test_boundary_conditions(D, t_f, v_f, a_f, t0, y0):
    tr = SmartSeek(D, t_f, v_f=v_f, a_f=a_f, start_s=t0, y0_m=y0)
    sy, sv, sa = _scales(D, t_f, v_f, a_f)
    rel = 1e-12
    y, yd, ydd = tr.polynomial(0.0)
    assert abs(y - y0) <= rel * (sy + abs(y0)) and abs(yd) <= rel * sv and abs(ydd) <= rel * sa
    y, yd, ydd = tr.polynomial(1.0)
    assert abs(y - (y0 + D)) <= rel * (sy + abs(y0))
    assert abs(yd - v_f) <= rel * sv
    assert abs(ydd - a_f) <= rel * sa
    # at() at the ends: rest before, the exact end state at end_s
    assert tr.at(t0 - 1.0) == (y0, 0.0, 0.0)
    assert tr.at(t0) == (y0, 0.0, 0.0)
    assert tr.at(tr.end_s) == pytest.approx((y0 + D, v_f, a_f), rel=0, abs=1e-300)
    assert tr.final_position_m == y0 + D and tr.duration_s == t_f
    assert isinstance(tr, Trajectory)


@pytest.mark.parametrize("D,t_f,v_f,a_f,t0,y0", CASES)
def test_after_end_is_constant_acceleration_continuation(D, t_f, v_f, a_f, t0, y0):
    tr = SmartSeek(D, t_f, v_f=v_f, a_f=a_f, start_s=t0, y0_m=y0)
    dt = 0.37 * t_f
    y, yd, ydd = tr.at(tr.end_s + dt)
    assert y == pytest.approx(y0 + D + v_f * dt + 0.5 * a_f * dt * dt, rel=1e-12, abs=1e-18)
    assert yd == pytest.approx(v_f + a_f * dt, rel=1e-12, abs=1e-18)
    assert ydd == a_f
    # continuity of the left limit with the continuation
    sy, sv, sa = _scales(D, t_f, v_f, a_f)
    eps = 1e-9 * t_f
    yl, vl, al = tr.at(tr.end_s - eps)
    yr, vr, ar = tr.at(tr.end_s + eps)
    assert abs(yl - yr) < 1e-6 * sy and abs(vl - vr) < 1e-6 * sv and abs(al - ar) < 1e-6 * sa


@pytest.mark.parametrize("D,t_f,v_f,a_f,t0,y0", CASES)
def test_derivatives_match_central_differences(D, t_f, v_f, a_f, t0, y0):
    tr = SmartSeek(D, t_f, v_f=v_f, a_f=a_f, start_s=t0, y0_m=y0)
    _, sv, sa = _scales(D, t_f, v_f, a_f)
    h = 1e-5 * t_f
    for tau in np.linspace(0.02, 0.98, 25):
        t = t0 + tau * t_f
        yp, vp, _ = tr.at(t + h)
        ym, vm, _ = tr.at(t - h)
        _, v, a = tr.at(t)
        assert abs((yp - ym) / (2 * h) - v) <= 1e-6 * sv
        assert abs((vp - vm) / (2 * h) - a) <= 1e-6 * sa


def test_at_returns_plain_floats_and_sample_matches():
    tr = SmartSeek(1e-3, 2e-3, v_f=0.1, a_f=5.0, start_s=1e-3, y0_m=1e-4)
    out = tr.at(np.float64(2e-3))
    assert isinstance(out, tuple) and len(out) == 3 and all(isinstance(x, float) for x in out)
    ts = np.linspace(-1e-3, 5e-3, 601)
    Y = np.array([tr.at(float(t)) for t in ts])
    S = np.column_stack(tr.sample(ts))
    np.testing.assert_allclose(S, Y, rtol=1e-13, atol=1e-18)


def test_rest_to_rest_peak_acceleration():
    D, t_f = 2.6e-3, 3e-3
    tr = SmartSeek(D, t_f)
    _, _, a = tr.at(tr.start_s + (0.5 - math.sqrt(3) / 6) * t_f)
    assert a == pytest.approx(10 / math.sqrt(3) * D / t_f**2, rel=1e-12)
    assert feedforward_peak(D, t_f, 1.0, 0.0) == pytest.approx(10 / math.sqrt(3) * D / t_f**2, rel=1e-12)
    _, v, _ = tr.at(0.5 * t_f)
    assert v == pytest.approx(1.875 * D / t_f, rel=1e-12)


def _brute_peak(tr: SmartSeek, J, B):
    """Independent peak of |J y'' + B y'| by dense grid + local refinement via at()."""
    def f(t):
        _, v, a = tr.at(t)
        return -abs(J * a + B * v)
    ts = np.linspace(tr.start_s, tr.end_s, 4001)
    k = int(np.argmin([f(t) for t in ts]))
    lo, hi = ts[max(k - 1, 0)], ts[min(k + 1, len(ts) - 1)]
    r = minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": 1e-15 * tr.t_f})
    return max(-r.fun, -f(ts[k]))


@pytest.mark.parametrize("D,J,B,i_max,margin", [
    (2600e-6, 2e-3, 0.05, 0.5, 0.8),
    (1e-6, 2e-3, 0.05, 0.5, 0.8),
    (1e-3, 1e-3, 5.0, 1.0, 0.9),       # viscous dominated
    (5e-4, 1e-3, 0.0, 0.3, 1.0),       # pure inertia: closed form
    (-3e-4, 0.0, 0.5, 0.3, 0.7),       # pure viscous
])
def test_shortest_duration_hits_the_limit(D, J, B, i_max, margin):
    t_f = shortest_duration(D, J, B, i_max, margin=margin)
    lim = margin * i_max
    peak = feedforward_peak(D, t_f, J, B)
    assert peak <= lim * (1 + 1e-15)
    assert peak == pytest.approx(lim, rel=1e-9)
    assert _brute_peak(SmartSeek(D, t_f), J, B) == pytest.approx(lim, rel=1e-9)
    if B == 0.0:
        assert t_f == pytest.approx(math.sqrt(10 / math.sqrt(3) * J * abs(D) / lim), rel=1e-12)
    if J == 0.0:
        assert t_f == pytest.approx(1.875 * B * abs(D) / lim, rel=1e-12)


def test_shortest_duration_monotone_and_with_friction():
    D, J, B = 1e-3, 2e-3, 0.2
    i_maxes = np.geomspace(0.05, 5.0, 15)
    ts = [shortest_duration(D, J, B, i) for i in i_maxes]
    assert all(b < a for a, b in zip(ts, ts[1:]))
    # B only lengthens the seek
    assert shortest_duration(D, J, B, 0.5) > shortest_duration(D, J, 0.0, 0.5)
    # longer seeks take longer
    assert shortest_duration(2 * D, J, B, 0.5) > shortest_duration(D, J, B, 0.5)
    # Coulomb friction uses part of the budget
    t_af = shortest_duration(D, J, B, 0.5, A_f=0.1)
    assert feedforward_peak(D, t_af, J, B, A_f=0.1) == pytest.approx(0.4, rel=1e-9)
    assert shortest_duration(0.0, J, B, 0.5) == 0.0
    with pytest.raises(ValueError):
        shortest_duration(D, J, B, 0.1, margin=1.0, A_f=0.2)


def test_accel_from_current():
    assert accel_from_current(0.3, 2e-3) == pytest.approx(150.0)


WL = dict(n_seeks=20, max_tracks=3000, dwell_s=1e-3, track_pitch_m=1e-6, J=2e-3, B=0.05, i_max=0.5)


def _signature(w: Workload):
    return [(s.kind, s.start_s, s.end_s, s.from_track, s.to_track) for s in w.segments]


def test_workload_reproducible_and_seed_dependent():
    a, b, c = Workload(7, **WL), Workload(7, **WL), Workload(8, **WL)
    assert _signature(a) == _signature(b)
    assert _signature(a) != _signature(c)
    ts = np.linspace(0, a.duration_s, 333)
    assert np.array_equal(np.column_stack(a.sample(ts)), np.column_stack(b.sample(ts)))


def test_workload_structure():
    w = Workload(3, **WL, min_tracks=10, lead_s=2e-4, start_track=100)
    segs = w.segments
    assert segs[0].kind == "dwell" and segs[0].end_s == 2e-4
    kinds = [s.kind for s in segs[1:]]
    assert kinds == ["seek", "dwell"] * WL["n_seeks"]
    assert segs[0].start_s == 0.0 and w.duration_s == segs[-1].end_s == w.end_s
    for p, q in zip(segs, segs[1:]):
        assert q.start_s == p.end_s and q.from_track == p.to_track
    seeks = [s for s in segs if s.kind == "seek"]
    lengths = [abs(s.to_track - s.from_track) for s in seeks]
    assert all(10 <= n <= 3000 for n in lengths)
    assert {np.sign(s.to_track - s.from_track) for s in seeks} == {-1, 1}
    for s in seeks:
        n = abs(s.to_track - s.from_track)
        assert s.trajectory.t_f == shortest_duration(n * 1e-6, 2e-3, 0.05, 0.5)
    for s in segs:
        if s.kind == "dwell":
            assert s.end_s - s.start_s == pytest.approx(2e-4 if s is segs[0] else 1e-3, rel=1e-9)
    assert w.final_track == segs[-1].to_track
    assert w.final_position_m == pytest.approx(w.final_track * 1e-6, rel=1e-12)
    assert len(w.following_windows()) == WL["n_seeks"] + 1
    assert len(w.seek_windows()) == WL["n_seeks"]


def test_workload_continuous_at_joins():
    w = Workload(11, **WL)
    segs = w.segments
    for p, q in zip(segs, segs[1:]):
        # left limit of p at its end equals q at its start (exact polynomial ends)
        left = p.trajectory.polynomial(1.0) if p.kind == "seek" else p.trajectory.at(p.end_s)
        right = q.trajectory.polynomial(0.0) if q.kind == "seek" else q.trajectory.at(q.start_s)
        scale = abs(p.to_track - p.from_track) * 1e-6 + 1e-6
        t_f = max(p.end_s - p.start_s, 1e-6)
        assert abs(left[0] - right[0]) <= 1e-12 * (scale + abs(right[0]))
        assert abs(left[1] - right[1]) <= 1e-12 * scale / t_f
        assert abs(left[2] - right[2]) <= 1e-12 * scale / t_f**2
    # densely sampled position has no jump beyond what the velocity allows
    dt = 1e-6
    ts = np.arange(0.0, w.duration_s, dt)
    y, yd, _ = w.sample(ts)
    assert np.all(np.abs(np.diff(y)) <= np.abs(yd).max() * dt * 1.0001)


def test_workload_sequential_at_matches_sample_and_reset():
    w = Workload(5, **WL)
    ts = np.arange(-1e-4, w.duration_s + 1e-3, 1e-5)
    ref = np.column_stack(w.sample(ts))
    got = np.array([w.at(t) for t in ts.tolist()])
    np.testing.assert_array_equal(got, ref)
    assert w.at(w.duration_s + 1.0) == (w.final_position_m, 0.0, 0.0)
    # time going back still correct; reset returns to the first segment
    got_back = np.array([w.at(t) for t in ts[::-7].tolist()])
    np.testing.assert_array_equal(got_back, ref[::-7])
    w.reset()
    assert w.segment_index(0.0) == 0
    seek = w.segments[0]
    mid = 0.5 * (seek.start_s + seek.end_s)
    assert w.target_track(mid) == seek.to_track and not w.is_following(mid)
    assert w.is_following(seek.end_s + 1e-5)


def test_workload_track_range():
    w = Workload(2, n_seeks=200, max_tracks=50, dwell_s=0.0, track_pitch_m=1e-6,
                 J=2e-3, B=0.05, i_max=0.5, track_range=(0, 100))
    assert all(0 <= s.to_track <= 100 for s in w.segments)
    with pytest.raises(ValueError):
        Workload(2, n_seeks=5, max_tracks=50, dwell_s=0.0, track_pitch_m=1e-6,
                 J=2e-3, B=0.05, i_max=0.5, track_range=(0, 30), start_track=15)


def test_hold():
    h = Hold(3e-6, 1e-3, 2e-3)
    assert h.at(0.0) == (3e-6, 0.0, 0.0) and h.end_s == 3e-3 and h.final_position_m == 3e-6
    assert isinstance(h, Trajectory)


def test_invalid_arguments():
    with pytest.raises(ValueError):
        SmartSeek(1e-3, 0.0)
    with pytest.raises(ValueError):
        SmartSeek(float("nan"), 1e-3)
    with pytest.raises(ValueError):
        shortest_duration(1e-3, 0.0, 0.0, 1.0)
