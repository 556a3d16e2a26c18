"""The plant stepping object, shared by the offline simulation and the real-time emulator.

Mathematics (eq. (1) of the paper, the linear part replaced by the identified model):

    w(t)   = u(t) + F_d(t) - F_hys(t) - B_v y'(t) - F_c(t)        [A, current-equivalent]
    y      = G(s) w,      G(s) = sum_b (n1_b s + n0_b)/(s^2 + alpha1_b s + alpha0_b)
    y_m    = y + RRO + NRRO + n                                      [m]

* the linear part is stepped with the exact ZOH update of :mod:`rt_plant.linear`, with
  the split-period term H(tau) (u_new - u_old) for a command arriving tau*T after the
  tick (exact for an input that switches at tau);
* runout: RRO (spindle harmonics, tabulated over a revolution), NRRO (second-order
  shaping filters of held white noise, :func:`rt_plant.kernel.nrro_block`: they do not
  depend on the plant, so a horizon of ticks is filtered at reset) and sensor noise enter
  the measurement only;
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
perturbed plants stepped together, for the robust verification and the tolerance
curves): the numeric operations come from ``self._ops`` (:mod:`hdd_core.ops`); there is no
second, batched copy of the math. The linear update (every section, the split-period
term, the outputs) is one compiled kernel, :mod:`rt_plant.kernel`, whose per-run body
serves the single plant (run 0 of a batch of one) and every run of a batch. State layout:
``x1``, ``x2`` are (sections,) arrays for one plant, (sections, runs) for a batch (views
of the kernel's state ``X``).

The arrival fraction ``tau`` of :meth:`Plant.step`: ``None`` (the fixed
``delay_fraction``: H from the table), a float (one plant: H evaluated for it), or for a
batch an array (n_runs,): every run its own arrival fraction, exactly as a single plant
stepped with that run's value.
"""
from __future__ import annotations

import math
from array import array
from dataclasses import dataclass

import numpy as np

from hdd_core.ops import ARRAY_OPS, FLOAT_OPS

from . import kernel
from .delay import CommandDelay, split_delay
from .disturbance import Disturbance, force_at, nrro_filters
from .linear import gamma, zoh
from .spec import PlantSpec, pivot_index


def _run_array(x, n: int) -> np.ndarray:
    """``x`` as the kernel takes a per-run operand: a contiguous float array of n (as it is
    already, most steps: no copy, no broadcast_to, which cost as much as the kernel itself)."""
    if type(x) is np.ndarray and x.shape == (n,) and x.dtype == np.float64 and x.flags.c_contiguous:
        return x
    return np.ascontiguousarray(np.broadcast_to(x, (n,)), dtype=float)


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
        self._P = (P11, P12, P21, P22)
        self._G = (G1, G2)
        self._c = [(conv(np.broadcast_to(p.n0[b], self._shape())),
                    conv(np.broadcast_to(p.n1[b], self._shape()))) for b in range(nb)]
        # the kernel's coefficients C[row, section, run] and state X[0|1, section, run]
        # (a single plant: the batch of one)
        runs = 1 if self.n_runs is None else self.n_runs
        col = lambda v: np.asarray(v, float).reshape(nb, runs)  # noqa: E731
        n0s = np.array([np.broadcast_to(v, self._shape()) for v in p.n0], float)
        n1s = np.array([np.broadcast_to(v, self._shape()) for v in p.n1], float)
        self._C = kernel.coefficients(col(a0), col(a1), col(n0s), col(n1s), [col(v) for v in self._P],
                                      [col(v) for v in self._G], [col(H1), col(H2)])
        self._X = np.zeros((2, nb, runs))
        # constant operands of step() (ops.const: 0-d arrays for a batch, see hdd_core.ops)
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
        # NRRO shaping filters (kernel.nrro_block): their output does not depend on the
        # plant, so it is computed for a horizon of ticks at reset (and on for the next one)
        self._nrro = nrro_filters(self.dist.nrro, self.dt)
        self._CN = np.array(self._nrro, float).reshape(len(self._nrro), 8)
        self._force = self.dist.force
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
        runs = 1 if self.n_runs is None else self.n_runs
        nf = len(self._nrro)
        self.noise_nrro = np.empty((nf, self.horizon, runs))
        for i in range(nf):
            self.noise_nrro[i] = np.asarray(self._normals(seeds_of(1 + i))).reshape(self.horizon, runs)
        self._nrro_Z = np.zeros((2, nf, runs))
        self._nrro_base = 0
        self._nrro_out = np.zeros((self.horizon if nf else 0, runs))
        if nf:
            kernel.nrro_block(self._CN, self._nrro_Z, self.noise_nrro, 0, self._nrro_out)
        # one plant: a memoryview reads plain floats out of the table
        self._nrro_tab = memoryview(self._nrro_out.reshape(-1)) if self.n_runs is None else self._nrro_out
        z = self._zeros
        self._X[...] = 0.0
        if self.n_runs is None:      # views of the kernel's state: section b is x1[b]
            self.x1, self.x2 = self._X[0, :, 0], self._X[1, :, 0]
        else:                        # sections stacked: row b is section b, a column per run
            self.x1, self.x2 = self._X[0], self._X[1]
        self._x2r = z()              # the rigid-body section's velocity state (the kernel's x2_r)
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
        if self._nrro:
            i = self.k - self._nrro_base
            if i >= self.horizon:           # past the table: the next horizon of ticks
                self._nrro_base += self.horizon
                kernel.nrro_block(self._CN, self._nrro_Z, self.noise_nrro, self._nrro_base, self._nrro_out)
                i -= self.horizon
            nrro = self._nrro_tab[i]
            if self.n_runs is not None:
                nrro = nrro.copy()          # the table is reused for the next horizon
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
        if tau is None or (tau == self._tau_fixed if self.n_runs is None
                           else bool(np.all(tau == self._tau_fixed))):
            tau, tau_c = self._tau                                  # tau, 1 - tau
            split, s_h = False, self._zero                          # H(delay_fraction): the table's
        else:                   # H((1 - tau) T) for this step's arrival (per run in a batch)
            if self.n_runs is not None:
                tau = np.broadcast_to(np.asarray(tau, float), (self.n_runs,))
            tau_c = 1.0 - tau
            split, s_h = True, tau_c * dt
        u_new = ops.clip(u, self._ilim_neg, p.current_limit)
        u_old = self.u_old
        f_d = force_at(self._force, self.t) if self._force else 0.0
        if self.noise_force is not None:
            f_d = f_d + self.noise_force[self.k % self.horizon]
        rb = p.rigid
        # forces at the tick, held over the period; v = rigid-body velocity
        x1 = self.x1
        v = self._rv * self._x2r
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
        self.stuck = stuck
        # exact ZOH update of every section with the split-period term (kernel.py, after
        # the stuck reset x2_r *= on); y = the sum of the sections' outputs n0 x1 + n1 x2,
        # y_r the rigid-body section's
        if self.n_runs is None:
            y, y_r, self._x2r = kernel.step_one(self._C, self._X, w, du, on, rb, s_h, split)
        else:
            n = self.n_runs
            y, y_r = np.empty(n), np.empty(n)
            arr = _run_array
            kernel.step_batch(self._C, self._X, arr(w, n), arr(du, n), arr(on, n), rb,
                              arr(s_h, n) if split else y, split, y, y_r)
            self._x2r = self._X[1, rb]
        if self._hyst:   # Dahl model, exact over this period's rigid-body displacement dx
            fc = p.hyst_fc
            dx = y_r - self.y_r
            # F <- s f_c + (F - s f_c) exp(-sigma |dx| / f_c), s = sgn(dx)
            s_fc = ops.copysign(fc, dx)
            self.F_hys = s_fc + (F_hys - s_fc) * ops.exp(self._neg_sigma * abs(dx) / fc)
            self.y_r = y_r
        self.y = y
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
