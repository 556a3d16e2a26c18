"""Reference trajectories for the servo loop: the SMART minimum-jerk seek and workloads.

Units everywhere: position in metres, time in seconds, current in amperes.  The
simple-model parameters are the paper's theta = [J, B, ...] of eq. (3) in these units:
``J`` in A s^2/m (current per unit acceleration) and ``B`` in A s/m (current per unit
velocity), so the feedforward current of a reference is ``J*y_d'' + B*y_d'``.

The SMART seek (IDCARC paper, Appendix I)
-----------------------------------------
Eq. (36) gives the minimum-jerk quintic (the solution of (35) for a double
integrator) in sample units::

    y(k) = (6 y_f - 3 v_f k_f + a_f/2 k_f^2) (k/k_f)^5
         + (-15 y_f + 7 v_f k_f - a_f k_f^2) (k/k_f)^4
         + (10 y_f - 4 v_f k_f + a_f/2 k_f^2) (k/k_f)^3

with ``y(0) = y'(0) = y''(0) = 0`` and ``y(k_f) = y_f, y'(k_f) = v_f,
y''(k_f) = a_f`` (v_f per sample, a_f per sample^2).  With ``t = k T_s`` and
``t_f = k_f T_s`` the same polynomial, written in ``tau = t/t_f = k/k_f`` with
``k_f -> t_f``, ``v_f`` in m/s and ``a_f`` in m/s^2, is the continuous-time
trajectory used here (:class:`SmartSeek`).  Eq. (37) is its first derivative
``dy/dk`` (here ``dy/dt = (dy/dtau)/t_f``) and the bracket of eq. (38) is its second
derivative ``d^2y/dk^2`` (here ``d^2y/dt^2 = (d^2y/dtau^2)/t_f^2``); the prefactor of
(38), ``I_b k_y / (K_T T_s^2)`` (the paper writes the torque constant K_T as "k_f"),
turns the acceleration in tracks/sample^2 into the pure-inertia current, i.e.
``i = J y''`` in our units.  Eq. (39), ``a_f = i_f K_T T_s^2 / (I_b k_y)``, converts an
end current ``i_f`` into the end acceleration; in our units that is ``a_f = i_f / J``
(:func:`accel_from_current`).  All three of y_d, y_d', y_d'' are evaluated
analytically (Horner form), never by differencing samples.

The trajectory protocol
-----------------------
Every trajectory here (:class:`SmartSeek`, :class:`Hold`, :class:`Workload`) has

* ``at(t) -> (y_d, yd_d, ydd_d)``: three plain floats, position [m], velocity [m/s],
  acceleration [m/s^2] at absolute time ``t`` [s]; cheap, called every sample;
* ``sample(t_array) -> (y, yd, ydd)``: the same, vectorised (offline use);
* ``duration_s``: length of the motion [s]; ``end_s``: absolute time at which it ends
  (a runner runs from 0 to ``end_s``; equal to ``duration_s`` when it starts at 0);
* ``final_position_m``: the position after ``end_s``;
* ``reset()``: forget any evaluation state (a no-op except for :class:`Workload`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "TRACK_PITCH_M", "DEFAULT_MARGIN", "Trajectory", "SmartSeek", "Hold", "Segment",
    "Workload", "accel_from_current", "feedforward_peak", "shortest_duration",
]

#: Default track pitch (Table I: 1 um).
TRACK_PITCH_M = 1e-6

#: Default fraction of i_max the seek feedforward may use; the rest is headroom for the
#: feedback part (disturbances, model error), so that the SMART reference "prevents
#: saturation" (Appendix I) in closed loop and not only in open loop.
DEFAULT_MARGIN = 0.8

# Rest-to-rest quintic in tau: y/y_f = 10 tau^3 - 15 tau^4 + 6 tau^5.
#   g1(tau) = d(y/y_f)/dtau      = 30 tau^2 - 60 tau^3 + 30 tau^4, max 30/16 at tau = 1/2
#   g2(tau) = d^2(y/y_f)/dtau^2  = 60 tau - 180 tau^2 + 120 tau^3,
#             max |g2| = 10/sqrt(3) at tau = 1/2 -+ sqrt(3)/6
_G1_MAX = 30.0 / 16.0
_G2_MAX = 10.0 / math.sqrt(3.0)


@runtime_checkable
class Trajectory(Protocol):
    """What the servo loop needs from a reference (see the module docstring)."""

    duration_s: float
    end_s: float
    final_position_m: float

    def at(self, t: float) -> tuple[float, float, float]: ...

    def reset(self) -> None: ...


def _finite(name: str, x: float) -> float:
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x}")
    return x


def accel_from_current(i_f: float, J: float) -> float:
    """End acceleration [m/s^2] for an end current ``i_f`` [A]: eq. (39) in SI units.

    Eq. (39), ``a_f = i_f K_T T_s^2 / (I_b k_y)``, is in tracks/sample^2; with the
    simple-model inertia ``J = I_b k_y / (K_T L_track)`` [A s^2/m] it is ``i_f / J``.
    """
    return float(i_f) / float(J)


class SmartSeek:
    """Minimum-jerk ("SMART") quintic of Appendix I eq. (36), in continuous time.

    Parameters
    ----------
    distance_m : signed displacement ``y_f`` [m] (the paper's end position relative to
        the start; negative seeks inwards).
    duration_s : seek time ``t_f`` [s] (the paper's ``k_f T_s``), > 0.
    v_f, a_f : end velocity [m/s] and end acceleration [m/s^2]; 0 for rest-to-rest.
        Use :func:`accel_from_current` to get ``a_f`` from an end current (eq. (39)).
    start_s : absolute time at which the seek starts [s].
    y0_m : position at the start [m]; the trajectory is ``y0_m + y(t - start_s)``.

    Outside the seek interval
    -------------------------
    * before ``start_s``: at rest at ``y0_m`` (y_d' = y_d'' = 0), matching the boundary
      conditions ``y(0) = y'(0) = y''(0) = 0``;
    * from ``end_s = start_s + t_f`` on: constant-acceleration continuation of the end
      state, ``y = y_end + v_f dt + a_f/2 dt^2, y' = v_f + a_f dt, y'' = a_f`` with
      ``dt = t - end_s``.  This is the only continuation that keeps y, y', y'' mutually
      consistent (y'' is the derivative of y') and continuous at ``t_f``; for
      ``v_f = a_f = 0`` it is the constant ``y_end``.  A caller that wants anything
      else after a non-rest end (e.g. a following segment) switches trajectory at
      ``end_s``, as :class:`Workload` does.
    """

    __slots__ = ("y_f", "t_f", "v_f", "a_f", "start_s", "end_s", "duration_s", "y0_m",
                 "final_position_m", "_inv_tf", "_c3", "_c4", "_c5", "_v2", "_v3", "_v4",
                 "_a1", "_a2", "_a3")

    def __init__(self, distance_m: float, duration_s: float, v_f: float = 0.0,
                 a_f: float = 0.0, start_s: float = 0.0, y0_m: float = 0.0):
        y_f = _finite("distance_m", distance_m)
        t_f = _finite("duration_s", duration_s)
        if not t_f > 0.0:
            raise ValueError(f"duration_s must be > 0, got {t_f}")
        v_f = _finite("v_f", v_f)
        a_f = _finite("a_f", a_f)
        self.y_f, self.t_f, self.v_f, self.a_f = y_f, t_f, v_f, a_f
        self.start_s = _finite("start_s", start_s)
        self.y0_m = _finite("y0_m", y0_m)
        self.duration_s = t_f
        self.end_s = self.start_s + t_f
        self.final_position_m = self.y0_m + y_f
        self._inv_tf = 1.0 / t_f
        # Eq. (36), coefficients of (k/k_f)^5, ^4, ^3 with k_f -> t_f, tau = t/t_f.
        c5 = 6.0 * y_f - 3.0 * v_f * t_f + 0.5 * a_f * t_f * t_f
        c4 = -15.0 * y_f + 7.0 * v_f * t_f - a_f * t_f * t_f
        c3 = 10.0 * y_f - 4.0 * v_f * t_f + 0.5 * a_f * t_f * t_f
        self._c3, self._c4, self._c5 = c3, c4, c5
        # Eq. (37): y' = (5 c5 tau^4 + 4 c4 tau^3 + 3 c3 tau^2) / t_f,
        # i.e. (30 y_f/t_f - 15 v_f + 5/2 a_f t_f) tau^4 + ... as printed.
        self._v4, self._v3, self._v2 = 5.0 * c5 / t_f, 4.0 * c4 / t_f, 3.0 * c3 / t_f
        # Eq. (38) bracket: y'' = (20 c5 tau^3 + 12 c4 tau^2 + 6 c3 tau) / t_f^2,
        # i.e. (120 y_f/t_f^2 - 60 v_f/t_f + 10 a_f) tau^3 + ... as printed.
        tf2 = t_f * t_f
        self._a3, self._a2, self._a1 = 20.0 * c5 / tf2, 12.0 * c4 / tf2, 6.0 * c3 / tf2

    def __repr__(self) -> str:
        return (f"SmartSeek(distance_m={self.y_f!r}, duration_s={self.t_f!r}, v_f={self.v_f!r}, "
                f"a_f={self.a_f!r}, start_s={self.start_s!r}, y0_m={self.y0_m!r})")

    def reset(self) -> None:
        """No evaluation state; present for the trajectory protocol."""

    def polynomial(self, tau: float) -> tuple[float, float, float]:
        """The raw quintic (36) and its derivatives (37), (38) at ``tau = (t-start)/t_f``.

        Returns ``(y0 + y, y', y'')`` in m, m/s, m/s^2 for any real ``tau`` (no clamping
        to [0, 1]); :meth:`at` is this inside the seek and the documented rest /
        continuation outside it.
        """
        tau = float(tau)
        return (self.y0_m + tau * tau * tau * (self._c3 + tau * (self._c4 + tau * self._c5)),
                tau * tau * (self._v2 + tau * (self._v3 + tau * self._v4)),
                tau * (self._a1 + tau * (self._a2 + tau * self._a3)))

    def at(self, t: float) -> tuple[float, float, float]:
        """``(y_d, y_d', y_d'')`` at absolute time ``t`` [s]; plain floats, no numpy."""
        if t <= self.start_s:                # before the seek: rest at y0
            return (self.y0_m, 0.0, 0.0)
        if t >= self.end_s:                  # from t_f on: constant-acceleration continuation
            dt = t - self.end_s
            a_f = self.a_f
            return (self.final_position_m + dt * (self.v_f + 0.5 * a_f * dt),
                    self.v_f + a_f * dt, a_f)
        # Horner form of (36), (37), (38), tau = (t - start)/t_f in (0, 1).
        tau = (t - self.start_s) * self._inv_tf
        return (self.y0_m + tau * tau * tau * (self._c3 + tau * (self._c4 + tau * self._c5)),
                tau * tau * (self._v2 + tau * (self._v3 + tau * self._v4)),
                tau * (self._a1 + tau * (self._a2 + tau * self._a3)))

    def target_at(self, t: float) -> float:
        """Target position [m] of the seek in progress at ``t`` (for a mode-switching servo)."""
        return self.final_position_m if t > self.start_s else self.y0_m

    def sample(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised :meth:`at` over an array of times (same values, offline use)."""
        t = np.asarray(t, dtype=float)
        tau = (t - self.start_s) * self._inv_tf
        inside = (t > self.start_s) & (t < self.end_s)
        after = t >= self.end_s
        ti = np.where(inside, tau, 0.0)
        y = np.full(t.shape, self.y0_m)
        yd = np.zeros(t.shape)
        ydd = np.zeros(t.shape)
        y = np.where(inside, self.y0_m + ti * ti * ti * (self._c3 + ti * (self._c4 + ti * self._c5)), y)
        yd = np.where(inside, ti * ti * (self._v2 + ti * (self._v3 + ti * self._v4)), yd)
        ydd = np.where(inside, ti * (self._a1 + ti * (self._a2 + ti * self._a3)), ydd)
        dt = np.where(after, t - self.end_s, 0.0)
        y = np.where(after, self.final_position_m + dt * (self.v_f + 0.5 * self.a_f * dt), y)
        yd = np.where(after, self.v_f + self.a_f * dt, yd)
        ydd = np.where(after, self.a_f, ydd)
        return y, yd, ydd


class Hold:
    """Constant reference (track following): ``(position_m, 0, 0)`` at all times."""

    __slots__ = ("position_m", "start_s", "duration_s", "end_s", "final_position_m", "_out")

    def __init__(self, position_m: float, duration_s: float = 0.0, start_s: float = 0.0):
        self.position_m = _finite("position_m", position_m)
        self.duration_s = _finite("duration_s", duration_s)
        if self.duration_s < 0.0:
            raise ValueError(f"duration_s must be >= 0, got {self.duration_s}")
        self.start_s = _finite("start_s", start_s)
        self.end_s = self.start_s + self.duration_s
        self.final_position_m = self.position_m
        self._out = (self.position_m, 0.0, 0.0)

    def __repr__(self) -> str:
        return f"Hold(position_m={self.position_m!r}, duration_s={self.duration_s!r}, start_s={self.start_s!r})"

    def reset(self) -> None:
        """No evaluation state; present for the trajectory protocol."""

    def at(self, t: float) -> tuple[float, float, float]:
        return self._out

    def target_at(self, t: float) -> float:
        return self.position_m

    def sample(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        return np.full(t.shape, self.position_m), np.zeros(t.shape), np.zeros(t.shape)


# --------------------------------------------------------------------------- seek time

def _peak_P(J: float, Bt: float) -> float:
    """max over tau in [0, 1] of P(tau) = J g2(tau) + B t_f g1(tau)  (Bt = B t_f).

    P is a quartic; its maximum is at an end point or a real root of P' in [0, 1].
    """
    # P(tau) = 30 Bt tau^4 + (120 J - 60 Bt) tau^3 + (30 Bt - 180 J) tau^2 + 60 J tau
    p = (30.0 * Bt, 120.0 * J - 60.0 * Bt, 30.0 * Bt - 180.0 * J, 60.0 * J, 0.0)
    dp = (120.0 * Bt, 3.0 * (120.0 * J - 60.0 * Bt), 2.0 * (30.0 * Bt - 180.0 * J), 60.0 * J)

    def P(x: float) -> float:
        return (((p[0] * x + p[1]) * x + p[2]) * x + p[3]) * x

    def dP(x: float) -> float:
        return ((dp[0] * x + dp[1]) * x + dp[2]) * x + dp[3]

    def ddP(x: float) -> float:
        return (3.0 * dp[0] * x + 2.0 * dp[1]) * x + dp[2]

    cands = [0.0, 1.0]
    c = np.asarray(dp, dtype=float)
    nz = np.flatnonzero(c)
    if nz.size and nz[0] < 3:
        for r in np.roots(c[nz[0]:]):
            if abs(r.imag) <= 1e-9 and -1e-9 <= r.real <= 1.0 + 1e-9:
                x = min(1.0, max(0.0, float(r.real)))
                for _ in range(3):           # polish the eigenvalue root with Newton
                    d2 = ddP(x)
                    if d2 == 0.0:
                        break
                    x = min(1.0, max(0.0, x - dP(x) / d2))
                cands.append(x)
    return max(P(x) for x in cands)


def feedforward_peak(distance_m: float, duration_s: float, J: float, B: float,
                     A_f: float = 0.0) -> float:
    """Peak |J y_d'' + B y_d' + A_f Sign(y_d')| [A] of a rest-to-rest SMART seek.

    Exact (up to rounding): the feedforward is ``|D|/t_f^2 P(tau) + A_f`` inside the
    seek with the quartic ``P = J g2 + B t_f g1``; its extrema are found from the roots
    of ``P'``.  The maximum is in the acceleration half (for every deceleration instant
    the mirrored acceleration instant has a larger magnitude), so the Coulomb term adds
    ``A_f`` to the peak.  ``A_f`` defaults to 0 (the brief's ``J y'' + B y'``).
    """
    D = abs(_finite("distance_m", distance_m))
    t_f = _finite("duration_s", duration_s)
    if not t_f > 0.0:
        raise ValueError(f"duration_s must be > 0, got {t_f}")
    if D == 0.0:
        return 0.0
    return D / (t_f * t_f) * _peak_P(float(J), float(B) * t_f) + float(A_f)


def shortest_duration(distance_m: float, J: float, B: float, i_max: float,
                      margin: float = DEFAULT_MARGIN, A_f: float = 0.0) -> float:
    """Shortest rest-to-rest SMART seek time [s] whose feedforward stays within margin*i_max.

    Solves ``feedforward_peak(distance_m, t_f, J, B, A_f) = margin * i_max`` for t_f.
    For B = A_f = 0 this is ``t_f = sqrt(10/sqrt(3) J |D| / (margin i_max))`` (peak
    |y''| = 10/sqrt(3) D/t_f^2); with B > 0 it is found numerically (Brent's method on
    a bracket from the two one-term bounds; the peak is strictly decreasing in t_f).
    The result is nudged up by at most a few ulp so the peak never exceeds the limit.
    Returns 0.0 for a zero distance.
    """
    D = abs(_finite("distance_m", distance_m))
    J, B, A_f = float(J), float(B), float(A_f)
    if not (J >= 0.0 and B >= 0.0 and (J > 0.0 or B > 0.0)):
        raise ValueError(f"need J >= 0, B >= 0, not both 0; got J={J}, B={B}")
    if not A_f >= 0.0:
        raise ValueError(f"A_f must be >= 0, got {A_f}")
    target = float(margin) * float(i_max)
    if not (math.isfinite(target) and target > A_f):
        raise ValueError(f"margin*i_max = {target} must exceed A_f = {A_f} and be finite")
    if D == 0.0:
        return 0.0
    lim = target - A_f                       # what the J, B part may use
    Jp, Bp = _G2_MAX * J * D, _G1_MAX * B * D
    # peak >= max(Jp/t^2, Bp/t) (each term alone at its own peak instant) -> lower bound;
    # peak <= Jp/t^2 + Bp/t -> upper bound.
    lo = max(math.sqrt(Jp / lim), Bp / lim)
    hi = (Bp + math.sqrt(Bp * Bp + 4.0 * lim * Jp)) / (2.0 * lim)

    def f(t: float) -> float:
        return D / (t * t) * _peak_P(J, B * t) - lim

    if hi <= lo or f(lo) <= 0.0:
        t = lo if f(lo) <= 0.0 else hi
    elif f(hi) >= 0.0:
        t = hi
    else:
        from hdd_core.roots import brentq_many       # scipy's brentq, without importing scipy.optimize
        r, ok = brentq_many(lambda x: [f(float(v)) for v in x], [lo], [hi], [1e-300],
                            rtol=4.0 * np.finfo(float).eps, maxiter=200)
        if not ok[0]:
            raise ValueError("f(a) and f(b) must have different signs")
        t = float(r[0])
    for _ in range(16):
        if f(t) <= 0.0:
            break
        t = math.nextafter(t, math.inf)
    return t


# --------------------------------------------------------------------------- workload

@dataclass(frozen=True)
class Segment:
    """One piece of a :class:`Workload`: a seek or a track-following dwell.

    ``from_track``/``to_track`` are track numbers (equal for a dwell); times in s.
    """

    kind: str                  # "seek" or "dwell"
    start_s: float
    end_s: float
    from_track: int
    to_track: int
    trajectory: SmartSeek | Hold


class Workload:
    """Random seeks, each followed by a track-following dwell; reproducible per seed.

    Parameters
    ----------
    seed : seed of the ``numpy.random.Generator`` (``default_rng(seed)``).
    n_seeks : number of seeks.
    max_tracks : largest seek length in tracks; lengths are uniform integers in
        ``[min_tracks, max_tracks]``, directions +-1 with equal probability.
    dwell_s : track-following time after each seek [s].
    track_pitch_m : track pitch [m] (Table I: :data:`TRACK_PITCH_M` = 1e-6).
    J, B, i_max : simple-model inertia [A s^2/m], viscous coefficient [A s/m] and the
        current limit [A]; each seek takes :func:`shortest_duration` for its length.
    min_tracks : smallest seek length (>= 1).
    margin, A_f : passed to :func:`shortest_duration`.
    start_track : the track at t = 0 (position ``start_track * track_pitch_m``).
    lead_s : an initial dwell on ``start_track`` before the first seek [s].
    track_range : optional ``(lo, hi)`` inclusive track limits; a seek that would leave
        them goes the other way instead (the draws are the same, so a workload with and
        without limits differs only in those directions).

    Segments start at t = 0 and are contiguous; every seek starts and ends at rest, and
    its start position is the previous segment's end position exactly (the same float),
    so the reference is continuous in y, y', y'' at every join.  After ``end_s`` the
    reference stays on the last track; before 0 it is at the start track.

    ``at(t)`` is O(1) per sample in a loop whose time increases: it keeps the index of
    the current segment and moves it forward (or backward, if time goes back) one
    segment at a time; ``reset()`` returns it to the first segment.
    """

    def __init__(self, seed: int, n_seeks: int, max_tracks: int, dwell_s: float,
                 track_pitch_m: float, J: float, B: float, i_max: float, *,
                 min_tracks: int = 1, margin: float = DEFAULT_MARGIN, A_f: float = 0.0,
                 start_track: int = 0, lead_s: float = 0.0,
                 track_range: tuple[int, int] | None = None):
        n_seeks, max_tracks, min_tracks = int(n_seeks), int(max_tracks), int(min_tracks)
        if n_seeks < 1:
            raise ValueError(f"n_seeks must be >= 1, got {n_seeks}")
        if not 1 <= min_tracks <= max_tracks:
            raise ValueError(f"need 1 <= min_tracks <= max_tracks, got {min_tracks}, {max_tracks}")
        dwell_s, lead_s = _finite("dwell_s", dwell_s), _finite("lead_s", lead_s)
        if dwell_s < 0.0 or lead_s < 0.0:
            raise ValueError("dwell_s and lead_s must be >= 0")
        pitch = _finite("track_pitch_m", track_pitch_m)
        if not pitch > 0.0:
            raise ValueError(f"track_pitch_m must be > 0, got {pitch}")
        if track_range is not None:
            lo_t, hi_t = int(track_range[0]), int(track_range[1])
            if not lo_t <= int(start_track) <= hi_t:
                raise ValueError(f"start_track {start_track} outside track_range {track_range}")
        self.seed, self.n_seeks, self.track_pitch_m = seed, n_seeks, pitch
        rng = np.random.default_rng(seed)
        lengths = rng.integers(min_tracks, max_tracks + 1, size=n_seeks)
        signs = rng.integers(0, 2, size=n_seeks) * 2 - 1

        durations: dict[int, float] = {}
        segs: list[Segment] = []
        t = 0.0
        track = int(start_track)
        y = track * pitch
        if lead_s > 0.0:
            segs.append(Segment("dwell", 0.0, lead_s, track, track, Hold(y, lead_s, 0.0)))
            t = lead_s
        for n, s in zip(lengths.tolist(), signs.tolist()):
            to = track + s * n
            if track_range is not None and not lo_t <= to <= hi_t:
                to = track - s * n
                if not lo_t <= to <= hi_t:
                    raise ValueError(f"track_range {track_range} too narrow for a {n}-track seek "
                                     f"from track {track}")
            if n not in durations:
                durations[n] = shortest_duration(n * pitch, J, B, i_max, margin, A_f)
            t_f = durations[n]
            seek = SmartSeek((to - track) * pitch, t_f, start_s=t, y0_m=y)
            segs.append(Segment("seek", t, seek.end_s, track, to, seek))
            t, y, track = seek.end_s, seek.final_position_m, to
            hold = Hold(y, dwell_s, t)
            segs.append(Segment("dwell", t, hold.end_s, track, track, hold))
            t = hold.end_s
        self.segments: tuple[Segment, ...] = tuple(segs)
        self.start_track = int(start_track)
        self.final_track = track
        self.final_position_m = y
        self.duration_s = t
        self.end_s = t
        self._starts = [sg.start_s for sg in segs]
        self._ends = [sg.end_s for sg in segs]
        self._at = [sg.trajectory.at for sg in segs]
        self._to = [sg.to_track for sg in segs]
        self._last = len(segs) - 1
        self._i = 0

    def __repr__(self) -> str:
        return (f"Workload(seed={self.seed!r}, n_seeks={self.n_seeks}, "
                f"segments={len(self.segments)}, duration_s={self.duration_s!r})")

    def reset(self) -> None:
        """Return the segment index to the first segment."""
        self._i = 0

    def _index(self, t: float) -> int:
        i = self._i
        ends, starts = self._ends, self._starts
        while i < self._last and t >= ends[i]:
            i += 1
        while i > 0 and t < starts[i]:
            i -= 1
        self._i = i
        return i

    def at(self, t: float) -> tuple[float, float, float]:
        """``(y_d, y_d', y_d'')`` at time ``t`` [s]; O(1) amortised for increasing t."""
        return self._at[self._index(t)](t)

    def segment_index(self, t: float) -> int:
        """Index into :attr:`segments` of the segment containing ``t`` (moves the cursor)."""
        return self._index(t)

    def target_track(self, t: float) -> int:
        """Track the head is on (dwell) or heading to (seek) at time ``t``."""
        return self._to[self._index(t)]

    def target_at(self, t: float) -> float:
        """Target position [m] of the segment containing ``t``."""
        return self.segments[self._index(t)].trajectory.final_position_m

    def is_following(self, t: float) -> bool:
        """True while in a track-following dwell."""
        return self.segments[self._index(t)].kind == "dwell"

    def following_windows(self) -> list[tuple[float, float]]:
        """``(start_s, end_s)`` of every dwell, e.g. for PES statistics."""
        return [(sg.start_s, sg.end_s) for sg in self.segments if sg.kind == "dwell"]

    def seek_windows(self) -> list[tuple[float, float]]:
        """``(start_s, end_s)`` of every seek."""
        return [(sg.start_s, sg.end_s) for sg in self.segments if sg.kind == "seek"]

    def sample(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised :meth:`at` over an array of times (does not move the cursor)."""
        t = np.asarray(t, dtype=float)
        idx = np.searchsorted(np.asarray(self._ends), t, side="right")
        idx = np.minimum(idx, self._last)
        y, yd, ydd = np.empty(t.shape), np.empty(t.shape), np.empty(t.shape)
        for i in np.unique(idx):
            m = idx == i
            y[m], yd[m], ydd[m] = self.segments[int(i)].trajectory.sample(t[m])
        return y, yd, ydd
