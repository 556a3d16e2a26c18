"""The plant's linear update as one compiled kernel, for one plant and for a batch.

Per second-order section b and run j (:mod:`rt_plant.linear` has the derivation), with the
input w held over the period and the switch du = u_new - u_old at tau T after the tick,

    x1' = P11 x1 + P12 x2 + G1 w + H1 du
    x2' = P21 x1 + P22 x2 + G2 w + H2 du,          y = sum_b n0 x1' + n1 x2'

and H = Gamma((1 - tau) T): taken from the table (a fixed tau) or evaluated in closed form
from the section's poles when the arrival fraction changes from step to step (the
real-time plant; every run of a batch its own), exactly :class:`rt_plant.linear.SplitGamma`:

* resonant, poles sigma +/- j omega, q = e^{(sigma + j omega) s}:
  H1 = (1 - Re q + Im q sigma/omega) / alpha0,   H2 = Im q / omega;
* rigid body 1/(s (s + a)): H2 = (1 - e^{-a s})/a, H1 = (s - H2)/a (s and s^2/2 at a = 0).

Before the update the rigid-body section's velocity state is multiplied by ``on`` (0 while
the pivot sticks, :mod:`rt_plant.plant`). The kernel returns y, the rigid-body section's
output y_r = n0 x1 + n1 x2 and its velocity state x2 after the update (the plant's friction
and hysteresis read them; a float of each, so the Python around it stays on plain floats).

There is one body, :func:`_run`, for run j of the state; :func:`step_one` calls it for a
single plant (the real-time loop, ``simulate``) and :func:`step_batch` for every run of a
batch (the robust run, ``tolerance``): one implementation of the math, compiled by numba
(``cache=True``: compiled once per machine, then loaded from ``__pycache__``, or where
:mod:`hdd_core.jit` finds a writable place). Layout:
``C[row, b, j]`` the coefficients (rows below), ``X[0 | 1, b, j]`` the state; a single
plant is the batch of one (j = 0).
"""
from __future__ import annotations

import math

import numpy as np

# the project's numba (hdd_core.jit): NUMBA_DISABLE_JIT runs the plain Python without importing
# numba; the compile cache finds a writable place (a read-only checkout of another user too)
from hdd_core.jit import njit

# rows of the coefficient array C[row, section, run]
P11, P12, P21, P22, G1, G2, H1, H2, N0, N1, RIGID, SIGMA, OMEGA, INV_A0, S_OVER_W, INV_W = range(16)
ROWS = 16


@njit(cache=True, inline="always")
def _gamma(C, b, j, s):
    """(H1, H2) = Gamma(s) of section b, run j, in closed form (module doc)."""
    if C[RIGID, b, j] != 0.0:
        a = C[SIGMA, b, j]              # the rigid body's viscous pole at -a
        if a > 0.0:
            h2 = -math.expm1(-a * s) / a
            return (s - h2) / a, h2
        return 0.5 * s * s, s           # double integrator
    e = math.exp(C[SIGMA, b, j] * s)
    ws = C[OMEGA, b, j] * s
    qi = e * math.sin(ws)
    return (1.0 - e * math.cos(ws) + qi * C[S_OVER_W, b, j]) * C[INV_A0, b, j], qi * C[INV_W, b, j]


@njit(cache=True, inline="always")
def _run(C, X, j, w, du, on, rb, s, split):
    """Run j: the stuck reset, every section's update, the outputs (module doc)."""
    X[1, rb, j] *= on
    y = 0.0
    for b in range(C.shape[1]):
        if split:
            h1, h2 = _gamma(C, b, j, s)
        else:
            h1 = C[H1, b, j]
            h2 = C[H2, b, j]
        x1 = X[0, b, j]
        x2 = X[1, b, j]
        a1 = C[P11, b, j] * x1 + C[P12, b, j] * x2 + C[G1, b, j] * w + h1 * du
        a2 = C[P21, b, j] * x1 + C[P22, b, j] * x2 + C[G2, b, j] * w + h2 * du
        X[0, b, j] = a1
        X[1, b, j] = a2
        y = y + (C[N0, b, j] * a1 + C[N1, b, j] * a2)
    return y, C[N0, rb, j] * X[0, rb, j] + C[N1, rb, j] * X[1, rb, j], X[1, rb, j]


@njit(cache=True)
def gamma_split(C, s, j, g1, g2):
    """Gamma(s) of every section of run j into g1[b], g2[b] (:class:`rt_plant.linear.SplitGamma`)."""
    for b in range(C.shape[1]):
        g1[b], g2[b] = _gamma(C, b, j, s)


@njit(cache=True)
def step_one(C, X, w, du, on, rb, s, split):
    """One plant (j = 0): returns (y, y_r, x2_r). ``s`` = (1 - tau) T when ``split``."""
    return _run(C, X, 0, w, du, on, rb, s, split)


@njit(cache=True)
def step_batch(C, X, w, du, on, rb, s, split, y, y_r):
    """Every run j of a batch: w, du, on, s arrays over the runs (``s`` unused unless
    ``split``); writes y[j] and y_r[j]."""
    for j in range(C.shape[2]):
        y[j], y_r[j], _ = _run(C, X, j, w[j], du[j], on[j], rb, s[j], split)


def coefficients(alpha0, alpha1, n0, n1, P, G, H) -> np.ndarray:
    """The coefficient array C[row, section, run] (rows: module constants) from the sections'
    parameters (arrays (sections, runs)), their ZOH (P = (P11, P12, P21, P22), G = (G1, G2))
    and the fixed-tau split term H = (H1, H2)."""
    a0, a1 = np.asarray(alpha0, float), np.asarray(alpha1, float)
    shape = a0.shape
    C = np.zeros((ROWS,) + shape)
    for row, v in zip((P11, P12, P21, P22, G1, G2, H1, H2, N0, N1), tuple(P) + tuple(G) + tuple(H) + (n0, n1)):
        C[row] = np.broadcast_to(np.asarray(v, float), shape)
    rigid = a0 == 0.0
    disc = a1 * a1 - 4.0 * a0
    if np.any(~rigid & (disc >= 0)):
        raise ValueError("the plant kernel: a section with real poles away from the origin is not supported "
                         "(the plant loader rejects them)")
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = -a1 / 2.0
        omega = np.sqrt(np.where(rigid, 1.0, -disc)) / 2.0
        C[RIGID] = rigid
        C[SIGMA] = np.where(rigid, a1, sigma)
        C[OMEGA] = np.where(rigid, 0.0, omega)
        C[INV_A0] = np.where(rigid, 0.0, 1.0 / np.where(rigid, 1.0, a0))
        C[S_OVER_W] = np.where(rigid, 0.0, sigma / omega)
        C[INV_W] = np.where(rigid, 0.0, 1.0 / omega)
    return C


def warm() -> None:
    """Compile (or load from the cache) both entry points with the types the plant uses:
    the nodes call this in their warm-up, before READY, so that no compile lands in a loop."""
    C = coefficients(np.array([[0.0], [4e8]]), np.array([[0.0], [1e3]]), np.ones((2, 1)), np.zeros((2, 1)),
                     [np.ones((2, 1))] * 4, [np.ones((2, 1))] * 2, [np.ones((2, 1))] * 2)
    X = np.zeros((2, 2, 1))
    for split in (False, True):
        step_one(C, X, 0.0, 0.0, 1.0, 0, 1e-5, split)
        one = np.ones(1)
        step_batch(C, X, one, one, one, 0, one, split, np.empty(1), np.empty(1))
    gamma_split(C, 1e-5, 0, np.empty(2), np.empty(2))
    nrro_block(np.ones((1, 8)), np.zeros((2, 1, 1)), np.zeros((1, 4, 1)), 0, np.empty((4, 1)))


@njit(cache=True)
def nrro_block(CN, Z, noise, base, out):
    """The NRRO shaping filters (second-order sections driven by their own held white noise,
    independent of the plant's state), for the ticks base .. base + H - 1 of every run.

    ``CN[i]`` = (P11, P12, P21, P22, G1, G2, c1, c2) of filter i (:func:`rt_plant.disturbance.
    nrro_filters`), ``Z[0|1, i, j]`` its state at tick ``base - 1`` (zero at ``base = 0``),
    ``noise[i, k, j]`` the unit normals of period k (H of them, index k mod H), ``out[t, j]`` the
    NRRO at tick base + t: sum_i c1 z1 + c2 z2 after the update by noise[base + t - 1] (none at
    tick 0). Z is left at tick base + H - 1, so the next block continues the same sequence."""
    nf = CN.shape[0]
    H = out.shape[0]
    for j in range(out.shape[1]):
        for t in range(H):
            k = base + t
            acc = 0.0
            for i in range(nf):
                a = Z[0, i, j]
                c = Z[1, i, j]
                if k > 0:
                    n = noise[i, (k - 1) % H, j]
                    a, c = CN[i, 0] * a + CN[i, 1] * c + CN[i, 4] * n, CN[i, 2] * a + CN[i, 3] * c + CN[i, 5] * n
                    Z[0, i, j] = a
                    Z[1, i, j] = c
                acc = acc + CN[i, 6] * a + CN[i, 7] * c
            out[t, j] = acc
