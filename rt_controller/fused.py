"""The fused closed loop: a batch of runs in one compiled loop over time and runs.

One period of run j, exactly as :func:`rt_controller.simulate.run_closed_loop` steps it (its
module doc) and with the very same compiled bodies:

    u = quantize_current(law(y_m, k))                          rt_controller.kernels.law_body
    record y_m[j, k], u[j, k]; diverged |= not |y_m - y_d| <= 10 mm; diverged: u = 0
    y = plant period k (u at the scenario's fraction, or the schedule's)   rt_plant.kernel.plant_run
    y_m = quantize_position(y + RRO + NRRO + sensor noise); diverged: y_m = y_d(k)

with the plant's noise streams drawn in the loop from each run's seed (:mod:`rt_plant.rng`:
numpy's generator bit for bit, so no noise tables), the NRRO filters stepped in the loop
(:func:`rt_plant.kernel.nrro_update`), the reference of every sample computed once for all
runs (:func:`rt_controller.kernels.reference_table`). Runs are independent: ``prange`` over
runs on every core, each run stepping a chunk of periods from its own contiguous state
(the per-run layout of the plant's coefficients, ``[run, row, section, 1]``, and of the law's
state). So run j equals ``simulate`` of ``params.select(j)`` with seed ``seeds[j]`` bit for
bit (tests/test_fused.py), and a run does not depend on the batch it ran in.

What it covers: every law with its command filter, every plant (its input delay at the
fixed fraction), the divergence freeze, a command schedule (:mod:`rt_controller.timing`,
``tolerance``; not with an input delay, as the batch before it). It records what the
verdict, the PES and the indices need (y_m and u, runs-major); the full record of a batch
(estimates, p, mode, runout parts) is the readable path's (``run_closed_loop(...,
full_record=True)``).
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from bridge.codec import CURRENT_LSB_A, INT32_MAX, INT32_MIN, POSITION_LSB_M
from rt_plant import kernel as pk
from rt_plant import rng
from rt_plant.plant import FORCE_NOISE_STREAM, Plant

from . import kernels as lk
from .verdict import RULES

from hdd_core.jit import JIT, njit, prange

#: periods per compiled call (between two progress reports)
CHUNK = 512
#: runs stepped together by one thread (their states stay in L1: about 1 kB a run)
BLOCK = 16
#: periods of noise drawn ahead, stream by stream (a block's normals: BLOCK x streams x SUB)
SUB = 32
#: the constants of the loop, handed in (a compiled global would be frozen into the cache):
#: the bus's LSBs and int32 range, the divergence limit
Q_LSB_P, Q_LSB_C, Q_LO, Q_HI, Q_DIVERGE = range(5)
CONSTANTS = np.array([POSITION_LSB_M, CURRENT_LSB_A, float(INT32_MIN), float(INT32_MAX), RULES.diverge_m])

# numba's cache checks the source file of a cached function only (a documented limitation):
# the loop below compiles in the bodies of these three files, so it is cached only while they
# are the ones it was written against; after an edit of one of them tests/test_fused.py says
# which digest to record here, and until then the loop compiles in every process.
DEPENDS_ON = ("rt_plant/rng.py", "rt_plant/kernel.py", "rt_controller/kernels.py")
DEPENDS_SHA256 = "99b4544c20d4b1995f56c7bff5c6726f0fb5700ef41b2c05d6a1aa021c1d8866"


def sources_digest() -> str:
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for rel in DEPENDS_ON:
        h.update((root / rel).read_bytes())
    return h.hexdigest()


CACHE = sources_digest() == DEPENDS_SHA256


@njit(cache=CACHE, inline="always")
def _quantize(x, lsb, Q):
    """bridge.codec's quantize_position / quantize_current: rint(x / lsb) within int32, x lsb."""
    q = np.rint(x / lsb)
    if q < Q[Q_LO]:
        q = Q[Q_LO]
    elif q > Q[Q_HI]:
        q = Q[Q_HI]
    return q * lsb


@njit(cache=CACHE, parallel=True)
def _loop(k0, k1, P, LS, REF, C, X, W, G, CN, Z, R, seeds, streams, sig_n, sig_f, n_delay, ring,
          src, tau_s, UC, Y, YM, DIV, REC_YM, REC_U, block, Q):
    """Periods k0 .. k1 - 1 of every run, the runs in blocks of ``block`` over the cores
    (:func:`_block`)."""
    runs = LS.shape[0]
    nblocks = (runs + block - 1) // block
    for b in prange(nblocks):
        _block(b * block, min(runs, b * block + block), k0, k1, P, LS, REF, C, X, W, G, CN, Z, R, seeds, streams,
               sig_n, sig_f, n_delay, ring, src, tau_s, UC, Y, YM, DIV, REC_YM, REC_U, Q)


@njit(cache=CACHE, error_model="numpy")
def _block(j0, j1, k0, k1, P, LS, REF, C, X, W, G, CN, Z, R, seeds, streams, sig_n, sig_f, n_delay, ring,
           src, tau_s, UC, Y, YM, DIV, REC_YM, REC_U, Q):
    """Periods k0 .. k1 - 1 of every run (module doc). Per run j: the law's state LS[j], the
    plant's C[j], X[j], W[j] (layout [row, section, 1] / [row, 1]), the NRRO filters' Z[j]
    (2, filters, 1), the noise streams R[j] (rows: sensor, the NRRO filters, force; those
    with ``streams`` >= 0), the true and measured positions Y[j], YM[j], DIV[j] (1: diverged);
    ``ring`` the commands in flight of an input delay of ``n_delay`` periods; ``src``,
    ``tau_s`` a schedule (empty: none) with ``UC`` every command computed so far.

    The runs go in blocks of ``block`` (``prange`` over the blocks), a block's runs stepped
    period by period, stage by stage (draws, law, plant, sample): a run's period is one long
    chain of dependent operations, and the runs of a block are independent chains the CPU
    overlaps."""
    nf = CN.shape[0]
    ns = streams.shape[0]
    s_force = ns - 1
    timed = src.shape[0] > 0
    dt = G[pk.G_DT]
    tau0, tauc0 = G[pk.G_TAU], G[pk.G_TAUC]
    scale = np.ones(ns)                      # the streams' scales: sensor noise, NRRO (unit), force
    scale[0], scale[s_force] = sig_n, sig_f
    NZ = np.zeros((j1 - j0, ns, SUB))        # the block's normals of SUB periods, each stream drawn in a row
    UQ = np.zeros(j1 - j0)                   # this period's commands
    if k0 == 0:                              # seed the runs' streams, measure tick 0
        for j in range(j0, j1):
            for i in range(ns):
                if streams[i] >= 0:
                    rng.seed(R[j], i, seeds[j], np.uint64(streams[i]))
            noise = sig_n * rng.standard_normal(R[j], 0) if streams[0] >= 0 else 0.0
            YM[j] = _quantize(pk.measured(G, 0.0, pk.rro_at(G, 0, 0.0), 0.0, noise), Q[Q_LSB_P], Q)
            Y[j] = 0.0
    for k in range(k0, k1):
        t_sub = (k - k0) % SUB
        if t_sub == 0:                       # the noise of periods k .. k + SUB - 1 (ticks k + 1 ..)
            m = min(SUB, k1 - k)
            for j in range(j0, j1):
                for i in range(ns):
                    if streams[i] >= 0:
                        rng.fill(R[j], i, NZ[j - j0, i, :m], scale[i])
        Rk = REF[k]
        yd = Rk[lk.REF_YD]
        for j in range(j0, j1):              # the law: sample k -> command k
            y_m = YM[j]
            u = _quantize(lk.law_body(P, LS[j], Rk, y_m, k), Q[Q_LSB_C], Q)
            REC_YM[j, k] = y_m
            REC_U[j, k] = u
            if DIV[j] == 0.0 and not (abs(y_m - yd) <= Q[Q_DIVERGE]):   # also NaN
                DIV[j] = 1.0
            UQ[j - j0] = 0.0 if DIV[j] != 0.0 else u     # frozen: no overflow into the others
        t = k * dt
        fe = pk.force_events(G, t)
        for j in range(j0, j1):              # the plant: period k
            Cj, Xj, Wj = C[j], X[j], W[j]
            u = UQ[j - j0]
            f_d = fe
            if streams[s_force] >= 0:
                f_d = f_d + NZ[j - j0, s_force, t_sub]
            if timed:                        # the schedule's command of this period, at its arrival
                UC[j, k] = u
                s = src[k, j]
                if s >= 0:
                    u_in, tau = UC[j, s], tau_s[k, j]
                else:
                    u_in, tau = (0.0 if s == -2 else Wj[pk.U_OLD, 0]), tau0
                if DIV[j] != 0.0:
                    u_in = 0.0
                if tau == tau0:
                    Y[j] = pk.plant_run(Cj, Xj, Wj, G, 0, u_in, tau0, tauc0, False, f_d)
                else:
                    Y[j] = pk.plant_run(Cj, Xj, Wj, G, 0, u_in, tau, 1.0 - tau, True, f_d)
                REC_U[j, k] = Wj[pk.U_OLD, 0]        # the current in force after the switch
            elif n_delay > 0:                # the input delay: command k - n switches now
                mr = ring.shape[1]
                ring[j, (k + n_delay) % mr] = u
                u_in = ring[j, k % mr] if k >= n_delay else Wj[pk.U_OLD, 0]
                Y[j] = pk.plant_run(Cj, Xj, Wj, G, 0, u_in, tau0, tauc0, False, f_d)
            else:
                Y[j] = pk.plant_run(Cj, Xj, Wj, G, 0, u, tau0, tauc0, False, f_d)
        kn = k + 1
        rro = pk.rro_at(G, kn, kn * dt)
        for j in range(j0, j1):              # the sample of tick k + 1
            Zj = Z[j]
            acc = 0.0
            for i in range(nf):
                pk.nrro_update(CN, Zj, i, 0, NZ[j - j0, 1 + i, t_sub])
                acc = pk.nrro_output(CN, Zj, i, 0, acc)
            noise = NZ[j - j0, 0, t_sub] if streams[0] >= 0 else 0.0
            y_m = _quantize(pk.measured(G, Y[j], rro, acc, noise), Q[Q_LSB_P], Q)
            YM[j] = yd if DIV[j] != 0.0 else y_m


class FusedBatch:
    """The fused loop's arrays for a batch of ``params.n_runs`` runs of ``controller`` on
    ``scn`` (the law and filter of ``setup``; ``timing``: a batch Schedule or None)."""

    def __init__(self, scn, controller: str, params, seeds, setup, *, robust: str | None = None, timing=None):
        n = params.n_runs
        self.n, self.steps = n, scn.n_steps
        ref = lk.reference_controller(controller, scn, scn.trajectory(), robust=robust, setup=setup)
        self.name = ref.name
        self.P = lk.parameters(ref)
        S0 = np.zeros(lk.state_size(self.P))
        lk.law_reset(self.P, S0)
        self.LS = np.array(np.broadcast_to(S0, (n, len(S0))))          # a copy (one run: still writable)
        self.REF = np.empty((self.steps, lk.REF_W))
        lk.reference_table(self.P, S0.copy(), 0, self.REF)
        plant = Plant(scn.plant, scn.dt, scn.disturbance, params=params, delay_fraction=scn.delay_fraction,
                      horizon=1, reset=False)
        if timing is not None and plant._fifo is not None:
            raise ValueError("a command schedule on a plant with an input delay is not supported")
        self.C = np.ascontiguousarray(plant._C.transpose(2, 0, 1)[..., None])
        self.X = np.zeros((n, 2, plant.nb, 1))
        self.W = np.ascontiguousarray(plant._W.T[..., None])         # the state rows are zero
        self.G = plant._G.copy()
        self.CN = plant._CN
        nf = len(self.CN)
        self.Z = np.zeros((n, 2, nf, 1))
        dist = scn.disturbance
        self.sig_n, self.sig_f = float(dist.sensor_noise_m), float(dist.force_noise_a)
        # the noise streams' rows: sensor (stream 0), NRRO filter i (1 + i), force (1000); -1: none
        self.streams = np.array([0 if self.sig_n > 0 else -1] + [1 + i for i in range(nf)]
                                + [FORCE_NOISE_STREAM if self.sig_f > 0 else -1], np.int64)
        self.R = np.zeros((n, len(self.streams), 4), np.uint64)
        self.seeds = np.array([int(s) for s in seeds], np.uint64)
        if len(self.seeds) != n:
            raise ValueError(f"{len(self.seeds)} seeds for {n} runs")
        fifo = plant._fifo
        self.n_delay = 0 if fifo is None else fifo.n
        self.ring = np.zeros((n, self.n_delay + 1))
        if timing is not None:
            self.src = np.ascontiguousarray(timing.src, np.int64)
            self.tau_s = np.ascontiguousarray(timing.tau, float)
            self.UC = np.zeros((n, self.steps))
        else:
            self.src, self.tau_s, self.UC = (np.zeros((0, n), np.int64), np.zeros((0, n)), np.zeros((n, 0)))
        self.Y = np.zeros(n)
        self.YM = np.zeros(n)
        self.DIV = np.zeros(n)
        self.y_m = np.empty((n, self.steps))
        self.u = np.empty((n, self.steps))

    def run(self, progress=None, block: int = BLOCK) -> None:
        """Every period, in chunks of :data:`CHUNK` (``progress(k)`` after each)."""
        with _dynamic():
            self._run(progress, block)

    def _run(self, progress, block) -> None:
        for k0 in range(0, self.steps, CHUNK):
            k1 = min(self.steps, k0 + CHUNK)
            _loop(k0, k1, self.P, self.LS, self.REF, self.C, self.X, self.W, self.G, self.CN, self.Z, self.R,
                  self.seeds, self.streams, self.sig_n, self.sig_f, self.n_delay, self.ring, self.src, self.tau_s,
                  self.UC, self.Y, self.YM, self.DIV, self.y_m, self.u, block, CONSTANTS)
            if progress is not None:
                progress(k1 - 1)

    @property
    def diverged(self) -> np.ndarray:
        return self.DIV != 0.0

    @property
    def clamps(self) -> np.ndarray:
        return self.LS[:, lk.S_CLAMPS].astype(np.int64)


def _dynamic():
    """The blocks handed to the threads one at a time (numba's default schedule is static: on a
    machine whose other work takes a core now and then, the thread that lost it would hold up the
    others at every chunk's end)."""
    from hdd_core.jit import parallel_chunksize
    return parallel_chunksize(1)


def supported(scn, timing=None) -> bool:
    """Whether the fused loop runs this batch (else the readable batch path does): not without
    a compiler (NUMBA_DISABLE_JIT: as plain Python it would take hours), not a schedule on a
    plant with an input delay (the readable batch takes neither either)."""
    if not JIT:
        return False
    if timing is not None and scn.plant.input_delay_s:
        return False
    try:
        lk.trajectory_table(scn.trajectory())
    except TypeError:
        return False
    return True


__all__ = ["FusedBatch", "supported", "CHUNK"]
