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

Generic over its numeric state. The same :meth:`Plant.step` serves one plant (plain
floats in and out, for the real-time loop) and a batch of perturbed plants stepped
together (numpy arrays of shape (n_runs,), for the robust verification and the tolerance
curves). The whole period (the forces, the linear update of every section with the
split-period term, the Dahl update, the measurement) is one compiled function,
:func:`rt_plant.kernel.plant_step` (one plant) and :func:`rt_plant.kernel.plant_step_batch`
(every run), both the same per-run body that the fused closed loop of
:mod:`rt_controller.fused` steps: there is no second copy of the math. State layout
(:mod:`rt_plant.kernel`): ``x1``, ``x2`` are (sections,) arrays for one plant, (sections,
runs) for a batch (views of the kernel's state ``X``); the per-run parameters and scalar
state are the rows of ``W`` (``u_old``, ``F_hys``, ``y``, ``y_r``, ``stuck`` read them).

The arrival fraction ``tau`` of :meth:`Plant.step`: ``None`` (the fixed
``delay_fraction``: H from the table), a float (one plant: H evaluated for it), or for a
batch an array (n_runs,): every run its own arrival fraction, exactly as a single plant
stepped with that run's value.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hdd_core.ops import ARRAY_OPS, FLOAT_OPS

from . import kernel
from .delay import CommandDelay, split_delay
from .disturbance import Disturbance, nrro_filters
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
                 horizon: int = 1 << 20, reset: bool = True):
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
        self._Gam = (G1, G2)
        self._c = [(conv(np.broadcast_to(p.n0[b], self._shape())),
                    conv(np.broadcast_to(p.n1[b], self._shape()))) for b in range(nb)]
        # the kernel's coefficients C[row, section, run] and state X[0|1, section, run]
        # (a single plant: the batch of one)
        runs = 1 if self.n_runs is None else self.n_runs
        col = lambda v: np.asarray(v, float).reshape(nb, runs)  # noqa: E731
        n0s = np.array([np.broadcast_to(v, self._shape()) for v in p.n0], float)
        n1s = np.array([np.broadcast_to(v, self._shape()) for v in p.n1], float)
        self._C = kernel.coefficients(col(a0), col(a1), col(n0s), col(n1s), [col(v) for v in self._P],
                                      [col(v) for v in self._Gam], [col(H1), col(H2)])
        self._X = np.zeros((2, nb, runs))
        rb = p.rigid
        n0r, n1r = self._c[rb]
        # rigid-body velocity y_r' = n0 x2 + n1 x2', x2' = -alpha1 x2 (+ w, not counted);
        # a pivot spring: x2' = -alpha0 x1 - alpha1 x2 + w, its -n1 alpha0 x1 part in rv1
        self._rv = n0r - n1r * conv(np.broadcast_to(p.alpha1[rb], self._shape()))
        a0r = conv(np.broadcast_to(p.alpha0[rb], self._shape()))
        self._spring = bool(np.any(np.asarray(p.alpha0[rb]) != 0.0))
        rv1 = -n1r * a0r
        rv1_on = self._spring and bool(np.any(np.asarray(n1r) != 0.0))
        # Karnopp stick band: at least the velocity change that A_f makes in one period
        # (|n0_r| A_f T), else a plain Sign(v) would reverse v every sample (chatter).
        v_band = np.maximum(p.stick_velocity, np.abs(n0r) * np.asarray(p.coulomb) * self.dt)
        # the per-run rows of the compiled step (kernel.W_ROWS: parameters, then its state)
        W = np.zeros((kernel.W_ROWS, runs))
        for row, v in ((kernel.VISC, p.viscous), (kernel.COUL, p.coulomb), (kernel.VBAND, v_band),
                       (kernel.RV, self._rv), (kernel.RV1, rv1), (kernel.KSPR, a0r), (kernel.HFC, p.hyst_fc),
                       (kernel.HNSIG, -np.asarray(p.hyst_sigma, float)), (kernel.ILIM, p.current_limit)):
            W[row] = np.broadcast_to(np.asarray(v, float), (runs,))
        self._W = W
        # NRRO shaping filters (kernel.nrro_block): their output does not depend on the
        # plant, so it is computed for a horizon of ticks at reset (and on for the next one)
        self._nrro = nrro_filters(self.dist.nrro, self.dt)
        self._CN = np.array(self._nrro, float).reshape(len(self._nrro), 8)
        self._hyst = bool(np.any(np.asarray(p.hyst_fc) > 0))
        if self._hyst and not np.all(np.asarray(p.hyst_fc) > 0):
            raise ValueError("hysteresis f_c must be > 0 for every plant of a batch, or 0 for all")
        self._w_s = 2.0 * math.pi * spec.spindle_hz
        self._rro = [(float(h.harmonic), h.amplitude_m, math.radians(h.phase_deg)) for h in self.dist.rro]
        # With a whole number N of samples per revolution the RRO repeats every N samples:
        # one revolution is tabulated (same formula, phase k mod N), else evaluated per sample.
        spr = 1.0 / (spec.spindle_hz * self.dt)
        self._rro_n = int(round(spr)) if self._rro and abs(spr - round(spr)) < 1e-9 else 0
        self._rro_table = [sum(a * math.sin(h * 2.0 * math.pi * j / self._rro_n + ph) for h, a, ph in self._rro)
                           for j in range(self._rro_n)]
        self._runout = bool(self._rro or self._nrro)      # else rro = nrro = 0 in y_m
        # what every run shares (kernel.G_*): flags, the tick, the RRO and the force events
        ev = [v for e in self.dist.force for v in (e.t_on, e.amplitude_a, e.t_off)]
        harm = [v for h in self._rro for v in h]
        G = np.zeros(kernel.G_HEAD + len(self._rro_table) + len(harm) + len(ev))
        G[kernel.G_DT], G[kernel.G_TAU], G[kernel.G_TAUC] = self.dt, self._tau_fixed, 1.0 - self._tau_fixed
        G[kernel.G_RB], G[kernel.G_SPRING], G[kernel.G_RV1_ON] = rb, self._spring, rv1_on
        G[kernel.G_HYST], G[kernel.G_RUNOUT], G[kernel.G_HORIZON] = self._hyst, self._runout, self.horizon
        o = kernel.G_HEAD
        G[kernel.G_RRO_N], G[kernel.G_RRO_OFF] = self._rro_n, o
        G[o:o + self._rro_n] = self._rro_table
        o += self._rro_n
        G[kernel.G_N_HARM], G[kernel.G_HARM_OFF], G[kernel.G_W_S] = len(self._rro), o, self._w_s
        G[o:o + len(harm)] = harm
        o += len(harm)
        G[kernel.G_N_EV], G[kernel.G_EV_OFF] = len(self.dist.force), o
        G[o:o + len(ev)] = ev
        self._G = G
        if reset:                   # (False: the coefficients alone, for rt_controller.fused, which
            self.reset(0)           # draws the noise itself; step() needs a reset first)

    # ------------------------------------------------------------------ helpers
    def _shape(self):
        return () if self.n_runs is None else (self.n_runs,)

    def _convert(self, v):
        return float(v) if self.n_runs is None else np.array(v, dtype=float)

    def _normals(self, seeds, out, scale: float | None = None) -> None:
        """Normals (times ``scale``) for k = 0 .. horizon-1 into ``out`` (horizon, runs)."""
        if self.n_runs is None:
            v = np.random.default_rng(seeds).standard_normal(self.horizon)
            out[:, 0] = v if scale is None else scale * v
            return
        cols = [np.random.default_rng(s).standard_normal(self.horizon) for s in seeds]
        v = np.stack(cols, axis=1)
        if scale is not None:
            v *= scale
        out[...] = v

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
        runs = 1 if self.n_runs is None else self.n_runs
        nf = len(self._nrro)
        sigma_n = self.dist.sensor_noise_m
        sigma_f = self.dist.force_noise_a
        # the per-tick tables of the compiled step, N[row, tick, run]: the sensor noise, the
        # force noise and the NRRO, those present (a row index of -1 in G: absent)
        rows = [r for r, on in (("sensor", sigma_n > 0), ("force", sigma_f > 0), ("nrro", nf > 0)) if on]
        G = self._G
        for name, g in (("sensor", kernel.G_ROW_SENSOR), ("force", kernel.G_ROW_FORCE), ("nrro", kernel.G_ROW_NRRO)):
            G[g] = rows.index(name) if name in rows else -1
        self._N = N = np.zeros((len(rows), self.horizon, runs))
        # sensor noise n[k] = sigma_n * (unit normal k), m
        if sigma_n > 0:
            self._normals(seeds_of(0), N[rows.index("sensor")], scale=sigma_n)
        # force noise f_n[k] = sigma_f * (unit normal k), A: stream 1000 (independent of
        # the number of NRRO filters)
        if sigma_f > 0:
            self._normals(seeds_of(FORCE_NOISE_STREAM), N[rows.index("force")], scale=sigma_f)
        self.noise_nrro = np.empty((nf, self.horizon, runs))
        for i in range(nf):
            self._normals(seeds_of(1 + i), self.noise_nrro[i])
        self._nrro_Z = np.zeros((2, nf, runs))
        self._nrro_base = 0
        self._tick = 0
        self._refresh_at = self.horizon - 1 if nf else 1 << 62      # the tick whose step needs the next table
        G[kernel.G_NRRO_BASE] = 0
        if nf:
            self._nrro_out = N[rows.index("nrro")]
            kernel.nrro_block(self._CN, self._nrro_Z, self.noise_nrro, 0, self._nrro_out)
        self._X[...] = 0.0
        if self.n_runs is None:      # views of the kernel's state: section b is x1[b]
            self.x1, self.x2 = self._X[0, :, 0], self._X[1, :, 0]
        else:                        # sections stacked: row b is section b, a column per run
            self.x1, self.x2 = self._X[0], self._X[1]
        self._W[kernel.U_OLD:] = 0.0
        if self._fifo is not None:
            self._fifo.reset()
        G[kernel.G_K] = 0
        G[kernel.G_T] = 0.0
        if self.n_runs is None:
            y_m, rro, nrro, noise = kernel.measure_one(N, G, 0.0)
            return 0.0, y_m, rro, nrro, 0.0, noise
        out = np.empty((5, runs))
        rro = kernel.measure_batch(N, G, self._W[kernel.Y], out)
        return out[0], out[1], rro, out[2], out[3], out[4]

    # the tick, the time and the state the compiled step carries (kernel.W rows)
    @property
    def k(self) -> int:
        return int(self._G[kernel.G_K])

    @property
    def t(self) -> float:
        return float(self._G[kernel.G_T])

    def _row(self, row: int):
        return float(self._W[row, 0]) if self.n_runs is None else self._W[row].copy()

    u_old = property(lambda self: self._row(kernel.U_OLD), doc="the command in force [A]")
    F_hys = property(lambda self: self._row(kernel.F_HYS), doc="the pivot hysteresis force [A]")
    y = property(lambda self: self._row(kernel.Y), doc="the true head position [m]")
    y_r = property(lambda self: self._row(kernel.Y_R), doc="the rigid body's position at the last Dahl update")

    @property
    def stuck(self):
        """Whether the pivot stuck in the last period (a bool per run for a batch)."""
        s = self._W[kernel.STUCK] != 0.0
        return bool(s[0]) if self.n_runs is None else s

    def _next_nrro_block(self) -> None:
        """Past the NRRO table: the next horizon of ticks (the filters' state carries on)."""
        self._nrro_base += self.horizon
        self._G[kernel.G_NRRO_BASE] = self._nrro_base
        kernel.nrro_block(self._CN, self._nrro_Z, self.noise_nrro, self._nrro_base, self._nrro_out)
        self._refresh_at = self._nrro_base + self.horizon - 1

    def step(self, u, tau=None):
        """Advance one period; ``u`` arrives at ``tau * dt`` after the tick. See class doc.

        The whole period is one compiled call (:func:`rt_plant.kernel.plant_step`: the
        equations of the module doc); a plant with an input delay files the command in its
        ring first (:mod:`rt_plant.delay`) and steps with the switch of this period."""
        fifo = self._fifo
        k = self._tick              # the tick (a Python int beside the kernel's, read by nothing else)
        if fifo is not None:        # the input delay: the switch of this period, and when
            lim = self.params.current_limit
            fifo.push(k, self._ops.clip(u, -lim, lim), tau)
            u, tau = fifo.pop(k)
            if u is None:           # nothing switches in this period: hold
                u, tau = self.u_old, None
        if k >= self._refresh_at:   # the next sample is past the NRRO table
            self._next_nrro_block()
        self._tick = k + 1
        if self.n_runs is None:
            return kernel.plant_step(self._C, self._X, self._W, self._N, self._G, u, math.nan if tau is None else tau)
        n = self.n_runs
        split = not (tau is None or bool(np.all(tau == self._tau_fixed)))
        arr = _run_array
        out = np.empty((5, n))
        rro = kernel.plant_step_batch(self._C, self._X, self._W, self._N, self._G, arr(u, n),
                                      arr(tau, n) if split else out[0], split, out)
        return out[0], out[1], rro, out[2], out[3], out[4]

    # ------------------------------------------------------------------ analysis
    def discrete_response(self, f_hz) -> np.ndarray:
        """Frequency response of the ZOH-discretised linear part (one plant), with the
        plant's input delay and no command delay (:class:`rt_plant.discrete.DiscretePlant`)."""
        from .discrete import DiscretePlant
        dp = DiscretePlant.from_params(self.params, self.dt, 0.0, self.input_delay_s)
        return dp.response_u(np.exp(2j * np.pi * np.asarray(f_hz, float) * self.dt))
