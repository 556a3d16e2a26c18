"""Mode-switching control (MSC): PTOS seek, then linear track following (Sec. IV.B).

The paper's printed PTOS profile is garbled (paper-notes.md item 4); this is the
standard proximate time-optimal servo of Workman (Franklin, Powell & Workman, "Digital
Control of Dynamic Systems", 3rd ed., Sec. 14.4). With the remaining distance
e_r = target - y, the head velocity v and the acceleration limit a_max:

    a_cmd = sat_{a_max}( k2 (f(e_r) - v) )
    f(e)  = (k1/k2) e                                   |e| <= y_l = a_max / k1
    f(e)  = sgn(e) (sqrt(2 alpha a_max |e|) - a_max/k2)  |e| >  y_l
    k1 = w_n^2,   k2 = sqrt(2 k1 / alpha)                (f continuous and C^1 at y_l)

with 0 < alpha < 1 the acceleration discount that makes the profile followable
despite back-EMF and the un-modelled dynamics. The current is u = J a_cmd + B v (the
simple model (3) with its nominal J, B), plus K y on a plant with a pivot spring (its
design model 1/(J s^2 + B s + K): without it PTOS comes to rest where the spring's pull
balances the profile, K D / (J w_n^2) short of the target; docs/decisions.md D17).

Switching rule (documented choice): from seek to track following once the head is
within ``switch_tracks`` of the target and slower than ``switch_velocity``; latched
until the target changes. With a pivot spring the window is at least
``spring_tolerance`` K |target| / (J w_n^2): where PTOS, which has no integral action,
comes to rest when its fed-forward spring is off by that fraction (docs/decisions.md D17). Track following is the PI + lead of the ARC family's
feedback at the same 500 Hz crossover,

    u = k_s (k1 e_r - v) + I,     I[k+1] = I[k] + T k_s k1 k_i e_r,

with the integrator starting empty at the switch (a bumpless preset to the last PTOS
command would leave the deceleration current in the integrator, a slow tail), or, with a
pivot spring, at K x the target: the current that holds the head there. The
velocity is the same backward difference as the ARC family uses. Generic over floats
and arrays (the batch); mode is per run.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hdd_core.config import Table
from hdd_core.ops import ops_for

from .arc import MODE_FOLLOW, MODE_SEEK
from .filters import CommandFilter


@dataclass(frozen=True)
class MscGains:
    alpha: float
    accel_fraction: float
    w_n: float
    k_s: float
    k1: float
    k_i: float
    switch_tracks: float
    switch_velocity: float
    spring_tolerance: float = 0.0     # a pivot spring: the window covers PTOS's rest offset (module doc)


def msc_gains(t: Table) -> MscGains:
    m = t.table("msc")
    alpha = m.float("alpha", positive=True)
    if alpha >= 1:
        raise m.error("alpha", f"PTOS needs 0 < alpha < 1, got {alpha:g}")
    return MscGains(alpha=alpha, accel_fraction=m.float("accel_fraction", positive=True, max=1.0),
                    w_n=m.float("w_n", positive=True), k_s=m.float("k_s", positive=True),
                    k1=m.float("k1", positive=True), k_i=m.float("k_i", nonnegative=True),
                    switch_tracks=m.float("switch_tracks", positive=True),
                    switch_velocity=m.float("switch_velocity", positive=True),
                    spring_tolerance=m.float("spring_tolerance", 0.0, nonnegative=True, max=1.0))


class MSC:
    """PTOS seek + PI track following with a latched switch. ``step(y, k) -> u``."""

    name = "MSC"

    def __init__(self, gains: MscGains, design, trajectory, dt: float, i_max: float,
                 track_pitch_m: float, n_runs: int | None = None, filters=()):
        self.g, self.design, self.traj, self.dt, self.i_max = gains, design, trajectory, dt, i_max
        self.n_runs = n_runs
        self._ops = ops_for(n_runs)
        self.filter = CommandFilter(filters, n_runs)          # notches, roll-off on u
        self.a_max = gains.accel_fraction * i_max / design.J
        self.k1p = gains.w_n ** 2                              # PTOS linear-zone gains
        self.k2p = math.sqrt(2.0 * self.k1p / gains.alpha)
        self.y_l = self.a_max / self.k1p                       # linear-zone half width
        self.switch_dist = gains.switch_tracks * track_pitch_m
        self.theta_hat = (design.J, design.B, 0.0, 0.0)       # fixed nominal model (telemetry)
        # constant operands of step() (ops.const: 0-d arrays for a batch, see hdd_core.ops)
        c = self._ops.const
        self._T, self._J, self._B, self._one, self._zero = c(dt), c(design.J), c(design.B), c(1.0), c(0.0)
        self._K = c(getattr(design, "K", 0.0)) if getattr(design, "K", 0.0) else None   # pivot spring
        self._k1_k2, self._k2p, self._y_l = c(self.k1p / self.k2p), c(self.k2p), c(self.y_l)
        self._2alpha_a, self._a_k2 = c(2.0 * gains.alpha * self.a_max), c(self.a_max / self.k2p)
        self._a_max, self._a_min = c(self.a_max), c(-self.a_max)
        self._switch_dist, self._switch_v = c(self.switch_dist), c(gains.switch_velocity)
        self._k_s, self._k1 = c(gains.k_s), c(gains.k1)
        self._k_int = c(dt * gains.k_s * gains.k1 * gains.k_i)            # T k_s k1 k_i
        self._ilim, self._ilim_neg = c(i_max), c(-i_max)
        self.reset()

    def reset(self) -> None:
        z = 0.0 if self.n_runs is None else np.zeros(self.n_runs)
        self.y_prev = z + self.traj.at(0.0)[0]
        self.I = z
        self.following = False if self.n_runs is None else np.zeros(self.n_runs, bool)
        self.target = self.traj.target_at(0.0)
        self._window(self.target)
        self.p = z
        self.e = z
        self.u = z
        self.mode = MODE_SEEK
        self.clamps = 0 if self.n_runs is None else np.zeros(self.n_runs, int)
        self.filter.reset()

    def _window(self, target: float) -> None:
        """The switch window for ``target``: ``switch_tracks``, or with a pivot spring at least
        PTOS's rest offset under ``spring_tolerance`` of K (module doc)."""
        if self._K is not None and self.g.spring_tolerance:
            rest = self.g.spring_tolerance * self.design.K * abs(target) / (self.design.J * self.k1p)
            self._switch_dist = self._ops.const(max(self.switch_dist, rest))

    def step(self, y, k: int):
        ops, dt = self._ops, self.dt
        t = k * dt
        target = self.traj.target_at(t)
        if target != self.target:                              # a new seek: back to PTOS
            self.target = target
            self.following = self.following & False             # every run back to PTOS (bool or array)
            self._window(target)
        v = (y - self.y_prev) / self._T                        # backward-difference velocity
        self.y_prev = y
        e_r = target - y                                       # remaining distance
        # PTOS velocity profile f(e_r) and seek law
        mag = abs(e_r)
        y_l = self._y_l
        lin = self._k1_k2 * e_r                                # (k1/k2) e_r
        nonlin = ops.copysign(self._one, e_r) * ((self._2alpha_a * ops.where(mag > y_l, mag, y_l)) ** 0.5
                                                 - self._a_k2)  # sgn(e) (sqrt(2 alpha a_max |e|) - a_max/k2)
        f = ops.where(mag <= y_l, lin, nonlin)
        a_cmd = ops.clip(self._k2p * (f - v), self._a_min, self._a_max)
        u_seek = self._J * a_cmd + self._B * v
        if self._K is not None:
            u_seek = u_seek + self._K * y                        # the pivot spring's pull
        # linear track following (PI + lead on e_r), bumpless at the switch
        switch = (mag < self._switch_dist) & (abs(v) < self._switch_v) & ops.logical_not(self.following)
        u_fb = self._k_s * (self._k1 * e_r - v)
        self.I = ops.where(switch, self._zero if self._K is None else self._K * target, self.I)   # empty at the switch
        #                                                        (a pivot spring: K x target, its holding current)
        self.following = self.following | switch
        u = ops.where(self.following, u_fb + self.I, u_seek)
        self.I = ops.where(self.following, self.I + self._k_int * e_r, self.I)   # I += T k_s k1 k_i e_r
        if self.filter:
            u = self.filter.step(u)                             # notches and roll-off on u
        self.clamps += abs(u) > self._ilim                      # u > i_max or u < -i_max
        u = ops.clip(u, self._ilim_neg, self._ilim)
        y_d = self.traj.at(t)[0]
        self.e = y - y_d
        self.p = -e_r
        self.u = u
        self.mode = ops.where(self.following, MODE_FOLLOW, MODE_SEEK)
        return u
