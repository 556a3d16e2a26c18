"""ARC, DCARC and IDCARC of the IDCARC paper, in discrete time at the servo rate.

Simple model (2)-(3), theta = [J, B, A_f, d_n]:

    theta1 x2' = u - theta2 x2 - theta3 Sign(x2) + theta4 + d~

Common to all three (Sec. III.A), with e = y - y_d and backward differences
x2^ = (y_k - y_{k-1})/T, e'^ = (e_k - e_{k-1})/T (both estimate the velocity at
t_{k-1/2}; differencing e, not comparing x2^ with y_d'(t_k), keeps the half-sample lag
out of e' during a 5 m/s seek):

    p = e' + k1 e                                                (switching function)
    u  = u_a + u_s,          u_s = -k_s p   (or the Remark's -(k2 + h^2/(4 eps)) p)
    theta_hat' = Proj(Gamma tau)                                 (6)-(8)

* ARC, (9)-(12): phi = [-x2eq', -x2, -Sign(x2), 1], x2eq' = y_d'' - k1 e';
  u_a = -phi^T theta_hat, tau = phi p.
* DCARC, (13)-(15): the desired regressor phi_d = [-y_d'', -y_d', -Sign(y_d'), 1];
  u_a = -phi_d^T theta_hat, tau = phi_d p, robust gain k_s1.
* IDCARC, (21), read as in paper-notes.md item 3 ("PI estimator" reading): keep
  theta_hat' = Proj(Gamma phi_d p) and use the effective estimate
  theta_eff = theta_hat + k Proj(Gamma phi_d p) in u_a = -phi_d^T theta_eff (the text below
  (22): theta~ = (theta_hat + k theta_hat') - theta). With k = 0 it is DCARC.

A plant with a pivot spring (no rigid body; its design model 1/(J s^2 + B s + K)): the
spring force -K y is part of the lumped disturbance theta4 (the regressor is unchanged),
and the design model's K is fed forward as u_a += K y_d (at the same lead as the model
compensation): a term of the reference, so the track-following loop (its margins) is
unchanged, and theta4 adapts only to the spring's error (docs/decisions.md D17).

Command filter: u = F(z) (u_a + u_s) before the amplifier limit, F the chain of notches and
roll-off chosen by the design layer (rt_controller/design.py, filters.py).

Delay compensation (the paper's Lemma 1 speaks of the system delay t_d): the command of
sample k acts, under the zero-order hold, over [t_k + tau T, t_k + (1 + tau) T]; the
model-compensation terms use y_d', y_d'' at the midpoint t_k + (1/2 + tau) T. Without it
a 2600-track seek of 1 ms (5 m/s peak, 250 tracks per sample) lags by ~0.7 sample.

Discretisation: theta_hat[k+1] = clip(theta_hat[k] + T Proj(Gamma tau[k]), theta_min,
theta_max) — forward Euler of (6) with the discontinuous projection (7), followed by a
clip so that P1 of (8) holds exactly in discrete time. u[k] uses theta_hat[k]. Since
theta_hat[k] lies within the bounds, Proj only zeroes a rate that drives an estimate
already at a bound outwards, and the clip returns that same bound without it: in the
update, clip(theta_hat + T Proj(x)) = clip(theta_hat + T x) exactly. So Proj(Gamma tau)
is evaluated where it is used on its own, IDCARC's theta_eff (k != 0), and ARC and
DCARC update with the clip alone (the same numbers, fewer operations).

Generic over its numeric state: ``y`` may be a float (one loop) or an array of shape
(n_runs,) (the batched robust verification); the same :meth:`step` serves both.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hdd_core.config import Table
from hdd_core.errors import UserError
from hdd_core.ops import ops_for

from .filters import CommandFilter


MODE_IDLE, MODE_SEEK, MODE_SETTLE, MODE_FOLLOW = 0, 1, 2, 3


@dataclass(frozen=True)
class AdaptiveGains:
    k1: float
    k_s: float
    gamma: tuple[float, float, float, float]
    theta0: tuple[float, float, float, float]
    velocity: str = "difference"
    robust: str = "ks"
    k2: float = 0.0
    eps: float = 1.0
    delta_d: float = 0.0
    k_pi: float = 0.0


def adaptive_gains(t: Table, controller: str) -> AdaptiveGains:
    a = t.table("adaptive")
    g = AdaptiveGains(
        k1=a.float("k1", positive=True), k_s=a.float("k_s", positive=True),
        gamma=tuple(a.floats("gamma", length=4)), theta0=tuple(a.floats("theta0", length=4)),
        velocity=a.str("velocity", "difference", choices=("difference",)),
        robust=a.str("robust", "ks", choices=("ks", "smooth")),
        k2=a.float("k2", 0.0, nonnegative=True), eps=a.float("eps", 1.0, positive=True),
        delta_d=a.float("delta_d", 0.0, nonnegative=True))
    for i, v in enumerate(g.gamma):
        if v < 0:
            raise a.error("gamma", f"gamma[{i}] = {v:g}: adaptation rates must be >= 0")
    if controller in ("dcarc", "idcarc"):
        s = t.table(controller)
        g = AdaptiveGains(**{**g.__dict__, "k_s": s.float("k_s", positive=True)})
        if controller == "idcarc":
            g = AdaptiveGains(**{**g.__dict__, "k_pi": s.float("k", nonnegative=True)})
    return g


class ARC:
    """Adaptive robust control, eq. (9)-(12), with the discontinuous projection (6)-(8).

    ``step(y, k) -> u`` takes the measured head position y [m] at sample k and returns
    the current command [A], clamped to the amplifier limit (clamps are counted in
    ``self.clamps``). Read-only telemetry: ``theta_hat`` (4 values), ``p``, ``e``, ``mode``.
    """

    name = "ARC"
    desired_regressor = False

    def __init__(self, gains: AdaptiveGains, design, trajectory, dt: float, i_max: float,
                 n_runs: int | None = None, lead_s: float | None = None, filters=()):
        self.g, self.design, self.traj, self.dt, self.i_max = gains, design, trajectory, dt, i_max
        # Delay compensation: the command computed at t_k is held over
        # [t_k + tau T, t_k + (1 + tau) T]; the model-compensation terms use the reference
        # at that interval's midpoint, t_k + lead_s, lead_s = (1/2 + tau) T (default tau = 0).
        self.lead_s = 0.5 * dt if lead_s is None else float(lead_s)
        self.n_runs = n_runs
        self._ops = ops_for(n_runs)
        # the command filter (notches, roll-off) between the law and the amplifier limit
        self.filter = CommandFilter(filters, n_runs)
        th0 = gains.theta0
        for i in range(4):
            if not design.theta_min[i] <= th0[i] <= design.theta_max[i]:
                raise UserError(f"gains: theta0[{i}] = {th0[i]:g} lies outside the plant's bounds "
                                f"[{design.theta_min[i]:g}, {design.theta_max[i]:g}] ([design] theta_min, "
                                "theta_max of the plant file; docs/decisions.md D2)")
        # constant operands of step() (ops.const: 0-d arrays for a batch, see hdd_core.ops)
        c = self._ops.const
        # per parameter: (index, adapted, Gamma_i, theta_min_i, theta_max_i)
        self._channels = tuple((i, gains.gamma[i] != 0.0, c(gains.gamma[i]), c(design.theta_min[i]),
                                c(design.theta_max[i])) for i in range(4))
        self._T, self._k1, self._k_pi = c(dt), c(gains.k1), c(gains.k_pi)
        K = getattr(design, "K", 0.0)
        self._K = c(K) if K else None                           # the pivot spring of the design model
        self._zero, self._one = c(0.0), c(1.0)
        self._minus_k_s = c(-gains.k_s)
        self._ilim, self._ilim_neg = c(i_max), c(-i_max)
        # |theta_M| = |theta_max - theta_min| for the Remark's smooth robust term
        self._theta_M = math.sqrt(sum((hi - lo) ** 2 for lo, hi in zip(design.theta_min, design.theta_max)))
        self.reset()

    def reset(self) -> None:
        z = 0.0 if self.n_runs is None else np.zeros(self.n_runs)
        self.theta_hat = [z + v for v in self.g.theta0]
        self.y_prev = z + self.traj.at(0.0)[0]
        self.p = z
        self.e = z                                              # e at k-1 (y(0) = y_d(0))
        self.u = z
        self.mode = MODE_SEEK
        self.clamps = 0 if self.n_runs is None else np.zeros(self.n_runs, int)
        self.filter.reset()

    def step(self, y, k: int):
        ops, g, dt = self._ops, self.g, self.dt
        t = k * dt
        y_d, yd_d, _ = self.traj.at(t)                          # y_d, y_d' at the sample (App. I)
        yl_d, ydl_d, ydd_d = self.traj.at(t + self.lead_s)      # y_d, y_d', y_d'' where u will act
        T, k1, zero = self._T, self._k1, self._zero             # dt, k1, 0 as operands
        e = y - y_d                                             # e = y - y_d
        x2 = (y - self.y_prev) / T                              # x2^: backward difference
        de = (e - self.e) / T                                   # e': the same difference of e
        self.y_prev = y
        p = de + k1 * e                                         # p = e' + k1 e
        if self.desired_regressor:
            phi = (-ydd_d, -ydl_d, -ops.sign(ydl_d), self._one)  # phi_d, eq. (13)
        else:
            x2eq_d = ydd_d - k1 * de                            # x2eq' = y_d'' - k1 e'
            phi = (-x2eq_d, -x2, -ops.sign(x2), self._one)      # phi, eq. (9)
        th = self.theta_hat
        u_a = zero
        k_pi = self._k_pi if g.k_pi else None                   # IDCARC's k (None: k = 0)
        where, clip = ops.where, ops.clip
        for i, adapted, gamma_i, lo, hi in self._channels:
            if not adapted:                                     # not adapted (paper: Gamma2 = 0)
                u_a = u_a - phi[i] * th[i]
                continue
            th_i = th[i]
            gt = gamma_i * phi[i] * p                           # Gamma tau, tau = phi p (12)/(13)
            if k_pi is None:                                    # ARC, DCARC: theta_eff = theta_hat
                u_a = u_a - phi[i] * th_i                       # u_a = -phi^T theta_hat, (10)/(13)
            else:                                               # IDCARC: theta_hat + k Proj(Gamma tau)
                # discontinuous projection, eq. (7): no motion out of the bounds
                gt = where(((th_i >= hi) & (gt > zero)) | ((th_i <= lo) & (gt < zero)), zero, gt)
                u_a = u_a - phi[i] * (th_i + k_pi * gt)         # u_a = -phi^T theta_eff, (21)
            # eq. (6) + P1 of (8); the clip also does Proj's part of the update (module doc)
            th[i] = clip(th_i + T * gt, lo, hi)
        if self._K is not None:
            u_a = u_a + self._K * yl_d                          # the pivot spring, fed forward (module doc)
        if g.robust == "ks":
            u_s = self._minus_k_s * p                           # u_s = -k_s p (Sec. IV.B)
        else:
            norm_phi = (phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2] + 1.0) ** 0.5
            h = self._theta_M * norm_phi + g.delta_d            # Remark: h >= |theta_M||phi| + delta_d
            u_s = -(g.k2 + h * h / (4.0 * g.eps)) * p           # u_s1 + u_s2
        u = u_a + u_s                                           # eq. (10)
        if self.filter:
            u = self.filter.step(u)                             # notches and roll-off on u
        clamped = abs(u) > self._ilim                           # u > i_max or u < -i_max
        self.clamps += clamped
        u = ops.clip(u, self._ilim_neg, self._ilim)
        self.p, self.e, self.u = p, e, u
        self.mode = MODE_SEEK if t < self.traj.end_s else MODE_FOLLOW
        return u


class DCARC(ARC):
    """Desired compensation ARC, eq. (13)-(15): regressor from the trajectory only."""

    name = "DCARC"
    desired_regressor = True


class IDCARC(ARC):
    """Improved DCARC, eq. (21): DCARC with a PI estimator (paper-notes.md item 3).

    Reading implemented ("PI-estimator reading"): theta_hat' = Proj(Gamma phi_d p) as in
    DCARC, and u_a = -phi_d^T (theta_hat + k Proj(Gamma phi_d p)).
    """

    name = "IDCARC"
    desired_regressor = True
