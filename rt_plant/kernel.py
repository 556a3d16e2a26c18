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

The whole period of :meth:`rt_plant.plant.Plant.step` (the forces, the friction and
hysteresis, this update, the measurement) is compiled too, as the per-run body
:func:`_plant_run` / :func:`_measure` with the entry points :func:`plant_step` (one plant)
and :func:`plant_step_batch` (every run of a batch); the fused closed loop
(:mod:`rt_controller.fused`) steps the same body.
"""
from __future__ import annotations

import math

import numpy as np

# the project's numba (hdd_core.jit): NUMBA_DISABLE_JIT runs the plain Python without importing
# numba; the compile cache finds a writable place (a read-only checkout of another user too)
from hdd_core.jit import JIT, njit  # noqa: F401  (JIT: whether numba compiles, for the batch paths)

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
                if k > 0:
                    nrro_update(CN, Z, i, j, noise[i, (k - 1) % H, j])
                acc = nrro_output(CN, Z, i, j, acc)
            out[t, j] = acc


@njit(cache=True, inline="always")
def nrro_update(CN, Z, i, j, n):
    """NRRO filter i of run j, one period of its held white noise n: z <- P z + G n."""
    a = Z[0, i, j]
    c = Z[1, i, j]
    Z[0, i, j] = CN[i, 0] * a + CN[i, 1] * c + CN[i, 4] * n
    Z[1, i, j] = CN[i, 2] * a + CN[i, 3] * c + CN[i, 5] * n


@njit(cache=True, inline="always")
def nrro_output(CN, Z, i, j, acc):
    """acc + the output c1 z1 + c2 z2 of NRRO filter i (the NRRO is the filters' sum)."""
    return acc + CN[i, 6] * Z[0, i, j] + CN[i, 7] * Z[1, i, j]


# ----------------------------------------------------------------------------- the whole step
# :meth:`rt_plant.plant.Plant.step` compiled: the forces at the tick (force events and noise,
# hysteresis, viscous and Coulomb friction with the Karnopp stick band, a pivot spring's
# hold), the linear update (:func:`_run`), the Dahl update and the measurement of the next
# tick. The equations are :mod:`rt_plant.plant`'s (its module doc); this is their one
# implementation, for one plant, a batch and the fused closed loop of
# :mod:`rt_controller.fused`.
#
# Per-run rows of W[row, run] (parameters, then the state the step carries):
VISC, COUL, VBAND, RV, RV1, KSPR, HFC, HNSIG, ILIM, U_OLD, F_HYS, Y, Y_R, STUCK = range(14)
W_ROWS = 14
# G[...]: what every run shares (flags 0.0 / 1.0, the tick, tables at the offsets given)
(G_DT, G_TAU, G_TAUC, G_RB, G_SPRING, G_RV1_ON, G_HYST, G_RUNOUT, G_K, G_T, G_HORIZON, G_NRRO_BASE,
 G_ROW_SENSOR, G_ROW_FORCE, G_ROW_NRRO, G_RRO_N, G_RRO_OFF, G_N_HARM, G_HARM_OFF, G_W_S, G_N_EV,
 G_EV_OFF) = range(22)
G_HEAD = 22


@njit(cache=True, inline="always")
def _force_at(G, t):
    """The force events' sum at t (rt_plant.disturbance.force_at): rows (t_on, amplitude, t_off)."""
    d = 0.0
    o = int(G[G_EV_OFF])
    for i in range(int(G[G_N_EV])):
        if G[o + 3 * i] <= t < G[o + 3 * i + 2]:
            d += G[o + 3 * i + 1]
    return d


@njit(cache=True, inline="always")
def rro_at(G, k, t):
    """The RRO at tick k (time t): the tabulated revolution, or the harmonics' sum."""
    n = int(G[G_RRO_N])
    if n > 0:
        return G[int(G[G_RRO_OFF]) + k % n]
    rro = 0.0
    o = int(G[G_HARM_OFF])
    w_s = G[G_W_S]
    for i in range(int(G[G_N_HARM])):
        rro += G[o + 3 * i + 1] * math.sin(G[o + 3 * i] * w_s * t + G[o + 3 * i + 2])
    return rro


@njit(cache=True, inline="always")
def plant_run(C, X, W, G, j, u, tau, tau_c, split, f_d):
    """Run j's period: ``u`` (clipped to the amplifier limit here) switching at ``tau``
    (``tau_c`` = 1 - tau; ``split``: H from the poles at (1 - tau) T, else the table's), the
    force disturbance ``f_d`` held over it. Returns the true position after the period."""
    dt = G[G_DT]
    rb = int(G[G_RB])
    ilim = W[ILIM, j]
    u_new = -ilim if u < -ilim else ilim if u > ilim else u
    u_old = W[U_OLD, j]
    x1r = X[0, rb, j]
    v = W[RV, j] * X[1, rb, j]                                  # the rigid-body velocity
    if G[G_RV1_ON] != 0.0:
        v = v + W[RV1, j] * x1r
    F_hys = W[F_HYS, j]
    F_v = W[VISC, j] * v
    applied = u_old * tau + u_new * tau_c + f_d - F_hys - F_v
    A_f = W[COUL, j]
    slow = abs(v) < W[VBAND, j]
    if G[G_SPRING] != 0.0:      # a pivot spring: its force -alpha0 x1 acts on the pivot too
        hold = W[KSPR, j] * x1r
        net = applied - hold
        stuck = slow and abs(net) <= A_f                        # Karnopp: the pivot sticks
        F_c = A_f * math.copysign(1.0, net if slow else v)
        on = 0.0 if stuck else 1.0
        w = (u_old + f_d - F_hys - F_v - F_c) * on + hold * (1.0 if stuck else 0.0)
    else:
        stuck = slow and abs(applied) <= A_f                    # Karnopp: the pivot sticks
        F_c = A_f * math.copysign(1.0, applied if slow else v)  # A_f Sign(y'), eq. (1)
        on = 0.0 if stuck else 1.0
        w = (u_old + f_d - F_hys - F_v - F_c) * on              # eq. (1) input, A
    du = (u_new - u_old) * on
    y, y_r, _ = _run(C, X, j, w, du, on, rb, tau_c * dt, split)
    if G[G_HYST] != 0.0:        # Dahl model, exact over this period's rigid-body displacement
        fc = W[HFC, j]
        dx = y_r - W[Y_R, j]
        s_fc = math.copysign(fc, dx)
        W[F_HYS, j] = s_fc + (F_hys - s_fc) * math.exp(W[HNSIG, j] * abs(dx) / fc)
        W[Y_R, j] = y_r
    W[STUCK, j] = 1.0 if stuck else 0.0
    W[Y, j] = y
    W[U_OLD, j] = u_new
    return y


@njit(cache=True, inline="always")
def measured(G, y, rro, nrro, noise):
    """y_m = y + RRO + NRRO + sensor noise (rro = nrro = 0 without runout: y + noise)."""
    if G[G_RUNOUT] != 0.0:
        return y + rro + nrro + noise
    return y + noise


@njit(cache=True, inline="always")
def _measure(N, G, j, k, t, y):
    """(y_m, rro, nrro, noise) at tick k (time t) for the true position y (the NRRO from its
    table, row ``G_ROW_NRRO``, from tick G_NRRO_BASE; the noise from row ``G_ROW_SENSOR``)."""
    rro = rro_at(G, k, t)
    nrro = 0.0
    r = int(G[G_ROW_NRRO])
    if r >= 0:
        nrro = N[r, k - int(G[G_NRRO_BASE]), j]
    noise = 0.0
    r = int(G[G_ROW_SENSOR])
    if r >= 0:
        noise = N[r, k % int(G[G_HORIZON]), j]
    return measured(G, y, rro, nrro, noise), rro, nrro, noise


@njit(cache=True, inline="always")
def force_events(G, t):
    """The force events' part of F_d at the tick t (0 without events)."""
    return _force_at(G, t) if G[G_N_EV] > 0 else 0.0


@njit(cache=True, inline="always")
def _force(N, G, j, k, t):
    """F_d over period k: the force events at its tick plus the force noise of the period."""
    f_d = force_events(G, t)
    r = int(G[G_ROW_FORCE])
    if r >= 0:
        f_d = f_d + N[r, k % int(G[G_HORIZON]), j]
    return f_d


@njit(cache=True)
def plant_step(C, X, W, N, G, u, tau):
    """One plant (run 0): the period of tick G[G_K] with the command ``u`` arriving at
    ``tau`` (NaN: the fixed fraction, H from the table); advances the tick and returns the
    sample of the next one, (y, y_m, rro, nrro, f_d, noise)."""
    k = int(G[G_K])
    t = G[G_T]
    f_d = _force(N, G, 0, k, t)
    if tau != tau or tau == G[G_TAU]:
        y = plant_run(C, X, W, G, 0, u, G[G_TAU], G[G_TAUC], False, f_d)
    else:
        y = plant_run(C, X, W, G, 0, u, tau, 1.0 - tau, True, f_d)
    k += 1
    t = k * G[G_DT]
    G[G_K] = k
    G[G_T] = t
    y_m, rro, nrro, noise = _measure(N, G, 0, k, t, y)
    return y, y_m, rro, nrro, f_d, noise


@njit(cache=True)
def plant_step_batch(C, X, W, N, G, u, tau, split, out):
    """Every run j of a batch: ``u[j]`` at ``tau[j]`` (``split`` False: every run at the fixed
    fraction, ``tau`` unused); writes out[0..4, j] = y, y_m, nrro, f_d, noise of the next tick
    and returns its RRO (the same for every run)."""
    k = int(G[G_K])
    t = G[G_T]
    k1 = k + 1
    t1 = k1 * G[G_DT]
    rro = 0.0
    for j in range(X.shape[2]):
        f_d = _force(N, G, j, k, t)
        if split:
            y = plant_run(C, X, W, G, j, u[j], tau[j], 1.0 - tau[j], True, f_d)
        else:
            y = plant_run(C, X, W, G, j, u[j], G[G_TAU], G[G_TAUC], False, f_d)
        y_m, rro, nrro, noise = _measure(N, G, j, k1, t1, y)
        out[0, j] = y
        out[1, j] = y_m
        out[2, j] = nrro
        out[3, j] = f_d
        out[4, j] = noise
    G[G_K] = k1
    G[G_T] = t1
    return rro


@njit(cache=True)
def measure_one(N, G, y):
    """The sample (y_m, rro, nrro, noise) of one plant at tick G[G_K] for the position y."""
    k = int(G[G_K])
    return _measure(N, G, 0, k, G[G_T], y)


@njit(cache=True)
def measure_batch(N, G, y, out):
    """The sample of every run at tick G[G_K]: out[0..4, j] = y, y_m, nrro, f_d (0), noise;
    returns the RRO."""
    k = int(G[G_K])
    rro = 0.0
    for j in range(out.shape[1]):
        y_m, rro, nrro, noise = _measure(N, G, j, k, G[G_T], y[j])
        out[0, j] = y[j]
        out[1, j] = y_m
        out[2, j] = nrro
        out[3, j] = 0.0
        out[4, j] = noise
    if out.shape[1] == 0:
        rro = rro_at(G, k, G[G_T])
    return rro
