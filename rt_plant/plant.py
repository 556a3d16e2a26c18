"""The plant stepping object, shared by the offline simulation and the real-time emulator.

Mathematics (eq. (1) of the paper, the linear part replaced by the identified model):

    w(t)   = u(t) + F_d(t) - F_hys(t) - B_v y'(t) - F_c(t)        [A, current-equivalent]
    y      = G(s) w,      G(s) = sum_b (n1_b s + n0_b)/(s^2 + alpha1_b s + alpha0_b)
    y_m    = y + RRO + NRRO + n                                      [m]

* the linear part is stepped with the exact ZOH update of :mod:`rt_plant.linear`, with
  the split-period term H(tau) (u_new - u_old) for a command arriving tau*T after the
  tick (exact for an input that switches at tau);
* F_d = the scenario's force events + the plant's white force noise (one sample per
  period, held over it; stream ``FORCE_NOISE_STREAM``);
* the forces F_d, F_hys, B_v y', F_c are evaluated at the tick and held over the period
  (first-order hold of the nonlinear terms, error O(T) in the force, documented);
* Coulomb friction F_c = A_f Sign(y') with a Karnopp stick band: while the rigid-body
  velocity is inside +/- v_band = max(``stick_velocity``, |n0_r| A_f T) (the velocity
  change friction itself makes in one period) and the period-averaged applied force
  |u_avg + F_d - F_hys| <= A_f, the pivot sticks: the input is zero over the period and
  the rigid-body velocity state is reset to zero. This is why friction does not chatter
  at rest (a plain Sign(y') would flip every sample around y' = 0). Outside the band
  F_c = A_f sign(y'), inside it but breaking away F_c = A_f sign(applied force);
* pivot hysteresis: Dahl model of order 1, dF/dx = sigma (1 - F/f_c sgn(dx)), integrated
  exactly over each period's (monotone) rigid-body displacement dx:
  F <- s f_c + (F - s f_c) exp(-sigma |dx| / f_c), s = sgn(dx);
* the amplifier saturates the command at +/- ``current_limit`` (counted by the caller);
* the plant's input delay d (``input_delay_s`` of the plant file): command k switches the
  input n periods later at the fraction f, tau + d/T = n + f (:mod:`rt_plant.delay`: a
  ring of the commands in flight at the top of :meth:`Plant.step`, before the linear
  update, which then sees the switch of this period as (u_old, u_new, f));
* the friction's section (``rigid``) is the rigid body or, on a plant without one, the
  pivot spring (the lowest mode): there the stick test includes the spring's force
  -alpha0 x1 (current-equivalent) and a stuck pivot gets the input alpha0 x1 that holds
  it (x1'' = 0), which is 0 for a rigid body (docs/decisions.md D17).

Generic over its numeric state. The same :meth:`Plant.step` runs on plain floats (one
plant, for the real-time loop) and on numpy arrays of shape (n_runs,) (a batch of
perturbed plants stepped together, for the robust verification): the numeric
operations come from ``self._ops`` (:mod:`hdd_hil.ops`); there is no
second, batched copy of the math. Data layout: a single plant keeps one float per
section (lists ``x1``, ``x2``) and loops over its sections; a batch stacks the sections
into (sections, runs) arrays, so the same loop body runs once on all of them and
``ops.sum_rows`` adds the sections' outputs (in the order the float loop adds them).
"""
from __future__ import annotations

import math
from array import array
from dataclasses import dataclass

import numpy as np

from hdd_hil.ops import ARRAY_OPS, FLOAT_OPS

from .delay import CommandDelay, split_delay
from .disturbance import Disturbance, force_at, nrro_filters
from .linear import SplitGamma, gamma, zoh
from .spec import PlantSpec, pivot_index


FORCE_NOISE_STREAM = 1000   #: SeedSequence([seed, 1000]): the force-noise stream


@dataclass
class PlantParams:
    """Numeric parameters of one plant (floats) or of a batch (arrays of shape (n,)).

    Per block b: alpha0[b], alpha1[b], n0[b], n1[b]; friction, hysteresis and the
    amplifier limit. ``rigid`` is the index of the block the friction acts on: the rigid
    body (pole at 0) or, without one, the pivot spring (the lowest mode).
    """

    alpha0: list
    alpha1: list
    n0: list
    n1: list
    rigid: int
    viscous: object
    coulomb: object
    stick_velocity: object
    hyst_fc: object
    hyst_sigma: object
    current_limit: object
    n_runs: int | None = None

    @classmethod
    def nominal(cls, spec: PlantSpec) -> "PlantParams":
        h = spec.hysteresis
        return cls(alpha0=[b.alpha0 for b in spec.blocks], alpha1=[b.alpha1 for b in spec.blocks],
                   n0=[b.n0 for b in spec.blocks], n1=[b.n1 for b in spec.blocks], rigid=pivot_index(spec.blocks),
                   viscous=spec.friction.viscous, coulomb=spec.friction.coulomb,
                   stick_velocity=spec.friction.stick_velocity,
                   hyst_fc=h.f_c if h.model == "dahl" else 0.0,
                   hyst_sigma=h.sigma if h.model == "dahl" else 0.0,
                   current_limit=spec.current_limit)

    def select(self, j: int) -> "PlantParams":
        """Run ``j`` of a batch as a single plant of plain floats."""
        if self.n_runs is None:
            return self
        f = lambda v: float(np.asarray(v)[j]) if np.ndim(v) else float(v)  # noqa: E731
        return PlantParams(alpha0=[f(v) for v in self.alpha0], alpha1=[f(v) for v in self.alpha1],
                           n0=[f(v) for v in self.n0], n1=[f(v) for v in self.n1], rigid=self.rigid,
                           viscous=f(self.viscous), coulomb=f(self.coulomb),
                           stick_velocity=f(self.stick_velocity), hyst_fc=f(self.hyst_fc),
                           hyst_sigma=f(self.hyst_sigma), current_limit=f(self.current_limit),
                           n_runs=None)


class Plant:
    """One plant (floats) or a batch of plants (arrays), stepped at period ``dt``.

    ``reset(seed)`` -> the sample at k = 0; ``step(u, tau)`` advances one period with the
    command ``u`` arriving ``tau * dt`` after the tick (``tau=None``: the fixed
    ``delay_fraction`` given at construction) and returns the sample at k + 1:
    ``(y, y_m, rro, nrro, f_d, noise)`` — true head position, measured position and the
    parts of the measurement (m), and the force disturbance (A).
    """

    def __init__(self, spec: PlantSpec, dt: float, disturbance: Disturbance | None = None, *,
                 params: PlantParams | None = None, delay_fraction: float = 0.0,
                 horizon: int = 1 << 20):
        if not 0.0 <= delay_fraction < 1.0:
            raise ValueError(f"delay_fraction must be in [0, 1), got {delay_fraction}")
        self.spec, self.dt = spec, float(dt)
        self.dist = disturbance or Disturbance()
        self.params = params or PlantParams.nominal(spec)
        self.n_runs = self.params.n_runs
        self._ops = FLOAT_OPS if self.n_runs is None else ARRAY_OPS
        self.horizon = int(horizon)
        self.delay_fraction = float(delay_fraction)
        p = self.params
        nb = len(p.alpha0)
        self.nb = nb
        a0 = np.array([np.broadcast_to(v, self._shape()) for v in p.alpha0], float)
        a1 = np.array([np.broadcast_to(v, self._shape()) for v in p.alpha1], float)
        P11, P12, P21, P22, G1, G2 = zoh(a0, a1, self.dt)
        # the input delay: command k switches in period k + n at f (f = delay_fraction without it)
        self.input_delay_s = float(spec.input_delay_s)
        self._fifo = CommandDelay(self.delay_fraction, self.input_delay_s, self.dt) if self.input_delay_s else None
        _, self._tau_fixed = split_delay(self.delay_fraction, self.input_delay_s, self.dt)
        H1, H2 = gamma(a0, a1, (1.0 - self._tau_fixed) * self.dt)
        conv = self._convert
        self._coef = [tuple(conv(M[b]) for M in (P11, P12, P21, P22, G1, G2)) for b in range(nb)]
        self._P = (P11, P12, P21, P22)
        self._G = (G1, G2)
        self._c = [(conv(np.broadcast_to(p.n0[b], self._shape())),
                    conv(np.broadcast_to(p.n1[b], self._shape()))) for b in range(nb)]
        if self.n_runs is None:
            # per section, for the loop in step(): Phi, Gamma, the output row (n0, n1) and
            # the section's index into the state x1, x2 and the split-period terms h1, h2
            self._sections = [self._coef[b] + self._c[b] + (b,) for b in range(nb)]
            self.h1 = [float(H1[b]) for b in range(nb)]
            self.h2 = [float(H2[b]) for b in range(nb)]
            self._h1_fixed, self._h2_fixed = list(self.h1), list(self.h2)
        else:
            # a batch: every section at once, (sections, runs) arrays; index: all rows
            n0s = np.array([c[0] for c in self._c])
            n1s = np.array([c[1] for c in self._c])
            self._sections = [(P11, P12, P21, P22, G1, G2, n0s, n1s, slice(None))]
            self.h1, self.h2 = H1, H2          # fixed: a batch steps at delay_fraction only
        self._h_stale = False   # True while h1, h2 hold a per-step tau's H, not the fixed one
        # constant operands of step() (ops.const: 0-d arrays for a batch, see hdd_hil.ops)
        c = self._ops.const
        self._tau = (c(self._tau_fixed), c(1.0 - self._tau_fixed))
        self._zero, self._one = c(0.0), c(1.0)
        self._ilim_neg = -p.current_limit
        self._neg_sigma = -p.hyst_sigma
        rb = p.rigid
        n0r, n1r = self._c[rb]
        # rigid-body velocity y_r' = n0 x2 + n1 x2', x2' = -alpha1 x2 (+ w, not counted);
        # a pivot spring: x2' = -alpha0 x1 - alpha1 x2 + w, its -n1 alpha0 x1 part in _rv1
        self._rv = n0r - n1r * conv(np.broadcast_to(p.alpha1[rb], self._shape()))
        a0r = conv(np.broadcast_to(p.alpha0[rb], self._shape()))
        self._spring = bool(np.any(np.asarray(p.alpha0[rb]) != 0.0))
        self._k_spring = a0r                       # alpha0 of the pivot: its force is -alpha0 x1
        self._rv1 = -n1r * a0r
        self._rv1_on = self._spring and bool(np.any(np.asarray(n1r) != 0.0))
        # Karnopp stick band: at least the velocity change that A_f makes in one period
        # (|n0_r| A_f T), else a plain Sign(v) would reverse v every sample (chatter).
        self._v_band = np.maximum(p.stick_velocity, np.abs(n0r) * np.asarray(p.coulomb) * self.dt)
        self._v_band = float(self._v_band) if self.n_runs is None else np.broadcast_to(self._v_band, self._shape()).copy()
        self._split = SplitGamma([float(v) for v in p.alpha0], [float(v) for v in p.alpha1]) \
            if self.n_runs is None else None
        self._nrro = [tuple(c(v) for v in f) for f in nrro_filters(self.dist.nrro, self.dt)]
        self._force = self.dist.force
        self._nrro_c = [(f[6], f[7]) for f in self._nrro]
        self._hyst = bool(np.any(np.asarray(p.hyst_fc) > 0))
        if self._hyst and not np.all(np.asarray(p.hyst_fc) > 0):
            raise ValueError("hysteresis f_c must be > 0 for every plant of a batch, or 0 for all")
        self._w_s = 2.0 * math.pi * spec.spindle_hz
        self._rro = [(float(h.harmonic), h.amplitude_m, math.radians(h.phase_deg)) for h in self.dist.rro]
        # With a whole number N of samples per revolution the RRO repeats every N samples:
        # one revolution is tabulated (same formula, phase k mod N), else evaluated per sample.
        spr = 1.0 / (spec.spindle_hz * self.dt)
        self._rro_n = int(round(spr)) if self._rro and abs(spr - round(spr)) < 1e-9 else 0
        self._rro_table = array("d", [sum(a * math.sin(h * 2.0 * math.pi * j / self._rro_n + ph)
                                          for h, a, ph in self._rro) for j in range(self._rro_n)]) \
            if self._rro_n else None
        self._runout = bool(self._rro or self._nrro)      # else rro = nrro = 0 in y_m
        self.reset(0)

    # ------------------------------------------------------------------ helpers
    def _shape(self):
        return () if self.n_runs is None else (self.n_runs,)

    def _convert(self, v):
        return float(v) if self.n_runs is None else np.array(v, dtype=float)

    def _zeros(self):
        return 0.0 if self.n_runs is None else np.zeros(self.n_runs)

    def _normals(self, seeds, scale: float | None = None) -> object:
        """Normals (times ``scale``) for k = 0 .. horizon-1: an ``array('d')`` or a
        (horizon, n) array."""
        if self.n_runs is None:
            v = np.random.default_rng(seeds).standard_normal(self.horizon)
            return array("d", v if scale is None else scale * v)
        cols = [np.random.default_rng(s).standard_normal(self.horizon) for s in seeds]
        v = np.stack(cols, axis=1)
        if scale is not None:
            v *= scale
        return v

    # ------------------------------------------------------------------ public
    def reset(self, seed=0):
        """Zero state, fresh noise streams from ``seed`` (one seed, or one per run).

        The noise of stream i (0: sensor, 1..: NRRO filters) comes from
        ``numpy.random.SeedSequence([seed, i])``, so run j of a batch seeded with
        ``seeds[j]`` sees exactly the noise of a single plant seeded with ``seeds[j]``.
        """
        if self.n_runs is None:
            seeds_of = lambda i: np.random.SeedSequence([int(seed), i])  # noqa: E731
        else:
            seeds = list(seed) if np.ndim(seed) else [int(seed) + j for j in range(self.n_runs)]
            if len(seeds) != self.n_runs:
                raise ValueError(f"{len(seeds)} seeds for {self.n_runs} runs")
            seeds_of = lambda i: [np.random.SeedSequence([int(s), i]) for s in seeds]  # noqa: E731
        sigma_n = self.dist.sensor_noise_m
        # sensor noise n[k] = sigma_n * (unit normal k), m
        self.noise_sensor = None if sigma_n <= 0 else \
            self._normals(seeds_of(0), scale=sigma_n)
        # force noise f_n[k] = sigma_f * (unit normal k), A: stream 1000 (independent of
        # the number of NRRO filters)
        sigma_f = self.dist.force_noise_a
        self.noise_force = None if sigma_f <= 0 else self._normals(seeds_of(FORCE_NOISE_STREAM), scale=sigma_f)
        self.noise_nrro = [self._normals(seeds_of(1 + i)) for i in range(len(self._nrro))]
        z = self._zeros
        if self.n_runs is None:
            self.x1 = [0.0] * self.nb
            self.x2 = [0.0] * self.nb
        else:                    # sections stacked: row b is section b (x1[b] as for floats)
            self.x1 = np.zeros((self.nb, self.n_runs))
            self.x2 = np.zeros((self.nb, self.n_runs))
        self.z1 = [z() for _ in self._nrro]
        self.z2 = [z() for _ in self._nrro]
        self.u_old = z()
        if self._fifo is not None:
            self._fifo.reset()
        self.F_hys = z()
        self.y = z()
        self.y_r = z()
        self.stuck = False if self.n_runs is None else np.zeros(self.n_runs, bool)
        self.k = 0
        self.t = 0.0
        return self._measure(z())

    def _measure(self, f_d):
        """The measurement at the current tick: (y, y_m, rro, nrro, f_d, noise)."""
        t, k = self.t, self.k % self.horizon
        if self._rro_table is not None:
            rro = self._rro_table[self.k % self._rro_n]
        else:
            rro = 0.0
            for h, a, ph in self._rro:
                rro += a * math.sin(h * self._w_s * t + ph)
        nrro = 0.0
        z1, z2 = self.z1, self.z2
        i = 0
        for c1, c2 in self._nrro_c:
            nrro = nrro + c1 * z1[i] + c2 * z2[i]
            i += 1
        noise = self.noise_sensor[k] if self.noise_sensor is not None else 0.0
        y = self.y
        if self._runout:
            return y, y + rro + nrro + noise, rro, nrro, f_d, noise
        return y, y + noise, rro, nrro, f_d, noise          # rro = nrro = 0: the same y_m

    def step(self, u, tau=None):
        """Advance one period; ``u`` arrives at ``tau * dt`` after the tick. See class doc."""
        ops = self._ops
        p = self.params
        dt = self.dt
        fifo = self._fifo
        if fifo is not None:        # the input delay: the switch of this period, and when
            fifo.push(self.k, ops.clip(u, self._ilim_neg, p.current_limit), tau)
            u, tau = fifo.pop(self.k)
            if u is None:           # nothing switches in this period: hold
                u, tau = self.u_old, None
        if tau is None or tau == self._tau_fixed:
            if self._h_stale:   # an earlier per-step tau overwrote H: back to H(delay_fraction)
                self.h1[:], self.h2[:] = self._h1_fixed, self._h2_fixed
                self._h_stale = False
            tau, tau_c = self._tau                                  # tau, 1 - tau
        else:
            if self._split is None:
                raise ValueError("a per-step arrival fraction needs a single plant; "
                                 "a batch uses its fixed delay_fraction")
            self._split.eval((1.0 - tau) * dt, self.h1, self.h2)
            self._h_stale = True
            tau_c = 1.0 - tau
        u_new = ops.clip(u, self._ilim_neg, p.current_limit)
        u_old = self.u_old
        f_d = force_at(self._force, self.t) if self._force else 0.0
        if self.noise_force is not None:
            f_d = f_d + self.noise_force[self.k % self.horizon]
        rb = p.rigid
        x1, x2 = self.x1, self.x2
        # forces at the tick, held over the period; v = rigid-body velocity
        v = self._rv * x2[rb]
        if self._rv1_on:
            v = v + self._rv1 * x1[rb]
        F_hys = self.F_hys
        F_v = p.viscous * v
        applied = u_old * tau + u_new * tau_c + f_d - F_hys - F_v
        A_f = p.coulomb
        slow = abs(v) < self._v_band
        if self._spring:            # a pivot spring: its force -alpha0 x1 acts on the pivot too
            hold = self._k_spring * x1[rb]
            net = applied - hold
            stuck = slow & (abs(net) <= A_f)                        # Karnopp: pivot sticks
            F_c = A_f * ops.copysign(self._one, ops.where(slow, net, v))
            on = self._one - stuck
            w = (u_old + f_d - F_hys - F_v - F_c) * on + hold * stuck   # stuck: the input that holds it
        else:
            stuck = slow & (abs(applied) <= A_f)                    # Karnopp: pivot sticks
            F_c = A_f * ops.copysign(self._one, ops.where(slow, applied, v))   # A_f Sign(y'), eq. (1)
            on = self._one - stuck
            w = (u_old + f_d - F_hys - F_v - F_c) * on              # eq. (1) input, A
        du = (u_new - u_old) * on
        x2[rb] *= on                                                # stuck: no rigid-body velocity
        self.stuck = stuck
        # exact ZOH update of every section with the split-period term (linear.py);
        # y = sum of the sections' outputs n0 x1 + n1 x2 (a batch: all sections at once)
        y = self._zero
        h1, h2 = self.h1, self.h2
        for P11, P12, P21, P22, G1, G2, n0, n1, b in self._sections:
            a, c = x1[b], x2[b]
            a, c = P11 * a + P12 * c + G1 * w + h1[b] * du, P21 * a + P22 * c + G2 * w + h2[b] * du
            x1[b] = a
            x2[b] = c
            y = y + (n0 * a + n1 * c)
        y = ops.sum_rows(y)
        if self._hyst:   # Dahl model, exact over this period's rigid-body displacement dx
            n0, n1 = self._c[rb]
            y_r = n0 * x1[rb] + n1 * x2[rb]
            fc = p.hyst_fc
            dx = y_r - self.y_r
            # F <- s f_c + (F - s f_c) exp(-sigma |dx| / f_c), s = sgn(dx)
            s_fc = ops.copysign(fc, dx)
            self.F_hys = s_fc + (F_hys - s_fc) * ops.exp(self._neg_sigma * abs(dx) / fc)
            self.y_r = y_r
        self.y = y
        # NRRO shaping filters, driven by this period's held noise sample
        if self._nrro:
            k = self.k % self.horizon
            z1, z2 = self.z1, self.z2
            i = 0
            for P11, P12, P21, P22, G1, G2, _, _ in self._nrro:
                n = self.noise_nrro[i][k]
                a, c = z1[i], z2[i]
                z1[i] = P11 * a + P12 * c + G1 * n
                z2[i] = P21 * a + P22 * c + G2 * n
                i += 1
        self.u_old = u_new
        self.k += 1
        self.t = self.k * dt
        return self._measure(f_d)

    # ------------------------------------------------------------------ analysis
    def discrete_response(self, f_hz) -> np.ndarray:
        """Frequency response of the ZOH-discretised linear part (one plant), with the
        plant's input delay and no command delay (:class:`rt_plant.discrete.DiscretePlant`)."""
        from .discrete import DiscretePlant
        dp = DiscretePlant.from_params(self.params, self.dt, 0.0, self.input_delay_s)
        return dp.response_u(np.exp(2j * np.pi * np.asarray(f_hz, float) * self.dt))
