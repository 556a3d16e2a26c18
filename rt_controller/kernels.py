"""The laws at machine speed: ARC / DCARC / IDCARC, PTOS + MSC and the command filter compiled.

The readable implementations are the classes of :mod:`rt_controller.arc`,
:mod:`rt_controller.msc` and :mod:`rt_controller.filters` (the paper's equations cited
beside every line). This module is the same arithmetic, operation for operation, in
numba-compiled functions that the two users step:

* the real-time node and ``simulate`` step :class:`CompiledLaw` (``make_controller``'s
  object): ``step(y_m, k) -> u`` is one compiled call for one sample;
* the fused closed loop of :mod:`rt_controller.fused` steps the same per-run body
  (:func:`law_body`) for every run of a batch, in parallel over runs.

tests/test_kernels.py holds them equal to the classes (1e-12 relative, floats and
batches, every law, the projection and the amplifier limit active).

Layout. One float64 array per law instance: the parameters ``P`` (gains, bounds, the
filter's coefficients, the trajectory's segments; :data:`P_HEAD` named slots, then the
tables at the offsets ``P[P_FOFF]``, ``P[P_TR_OFF]``) and the state ``S`` of one run
(:data:`S_HEAD` named slots, then the filter's two states per section). :class:`CompiledLaw`
keeps ``W = [P | S]`` in one array so that a sample is one call with one array argument.

The reference (the trajectory) is evaluated by :func:`reference` from the segment table
(:func:`trajectory_table`): :class:`rt_controller.trajectory.SmartSeek`, ``Hold`` and
``Workload`` written out with the same operations (Horner forms, the constant-acceleration
continuation, the workload's moving cursor), so it returns the same floats (tested).
Per sample the law needs six values of it (``REF_*``): y_d, y_d' at t_k and y_d, y_d', y_d''
at t_k + lead (the delay compensation, :mod:`rt_controller.arc`), and the target (PTOS).
"""
from __future__ import annotations

import functools
import math

import numpy as np

from hdd_core.jit import JIT, njit

from .arc import ARC, DCARC, IDCARC, MODE_FOLLOW, MODE_SEEK
from .gains import controller_setup
from .msc import MSC
from .trajectory import Hold, SmartSeek, Workload

LAW_ARC, LAW_MSC = 0.0, 1.0
TR_SEEK, TR_HOLD, TR_WORKLOAD = 0.0, 1.0, 2.0

# ---- P: named slots (then the filter's coefficients, then the trajectory's segments)
(P_LAW, P_NSEC, P_FOFF, P_TR_KIND, P_NSEG, P_TR_OFF, P_DT, P_LEAD, P_END_S, P_ILIM, P_K, P_HAS_K,
 # ARC family
 P_K1, P_MKS, P_KPI, P_HAS_KPI, P_DESIRED, P_ROBUST, P_K2, P_EPS, P_DELTA_D, P_THETA_M,
 P_ADAPT, P_GAMMA, P_LO, P_HI, P_TH0) = (*range(22), 22, 26, 30, 34, 38)
# MSC (reusing the ARC family's slots from P_K1 on)
(P_K1_K2, P_K2P, P_Y_L, P_2AA, P_A_K2, P_AMAX, P_AMIN, P_SW_DIST, P_SW_V, P_KS, P_KLIN, P_KINT, P_J, P_B,
 P_SPR_TOL, P_K1P) = range(12, 28)
P_HEAD = 42
# ---- S: one run's state (then s1, s2 of every filter section)
(S_YPREV, S_P, S_E, S_U, S_MODE, S_CLAMPS, S_TH, S_I, S_FOLLOW, S_TARGET, S_SWD, S_CURSOR) = (*range(6), 6, 10, 11,
                                                                                           12, 13, 14)
S_HEAD = 15
# ---- a trajectory segment (SEG_W floats)
(G_KIND, G_START, G_END, G_Y0, G_FINAL, G_VF, G_AF, G_INV_TF, G_C3, G_C4, G_C5, G_V2, G_V3, G_V4, G_A1, G_A2,
 G_A3) = range(17)
SEG_W = 17
# ---- the reference of one sample
REF_YD, REF_YDD, REF_YL, REF_YDL, REF_YDDL, REF_TARGET = range(6)
REF_W = 6


# ----------------------------------------------------------------------------- the reference
def _segment(tr) -> list[float]:
    if isinstance(tr, Hold):
        return [TR_HOLD, tr.start_s, tr.end_s, tr.position_m, tr.position_m] + [0.0] * (SEG_W - 5)
    if isinstance(tr, SmartSeek):
        return [TR_SEEK, tr.start_s, tr.end_s, tr.y0_m, tr.final_position_m, tr.v_f, tr.a_f, tr._inv_tf,
                tr._c3, tr._c4, tr._c5, tr._v2, tr._v3, tr._v4, tr._a1, tr._a2, tr._a3]
    raise TypeError(f"no compiled form of the trajectory {type(tr).__name__}")


def trajectory_table(traj) -> tuple[float, np.ndarray]:
    """(kind, segments[n, SEG_W]) of a SmartSeek, Hold or Workload (else TypeError)."""
    if isinstance(traj, Workload):
        return TR_WORKLOAD, np.array([_segment(s.trajectory) for s in traj.segments], float)
    kind = TR_HOLD if isinstance(traj, Hold) else TR_SEEK
    return kind, np.array([_segment(traj)], float)


@njit(cache=True, inline="always")
def _segment_at(P, o, t):
    """(y_d, y_d', y_d'') of the segment at P[o:]: SmartSeek.at / Hold.at (trajectory.py)."""
    if P[o + G_KIND] == TR_HOLD:
        return P[o + G_Y0], 0.0, 0.0
    if t <= P[o + G_START]:                     # before the seek: rest at y0
        return P[o + G_Y0], 0.0, 0.0
    if t >= P[o + G_END]:                       # from t_f on: constant-acceleration continuation
        dt = t - P[o + G_END]
        a_f = P[o + G_AF]
        return P[o + G_FINAL] + dt * (P[o + G_VF] + 0.5 * a_f * dt), P[o + G_VF] + a_f * dt, a_f
    tau = (t - P[o + G_START]) * P[o + G_INV_TF]   # Horner form of (36), (37), (38)
    return (P[o + G_Y0] + tau * tau * tau * (P[o + G_C3] + tau * (P[o + G_C4] + tau * P[o + G_C5])),
            tau * tau * (P[o + G_V2] + tau * (P[o + G_V3] + tau * P[o + G_V4])),
            tau * (P[o + G_A1] + tau * (P[o + G_A2] + tau * P[o + G_A3])))


@njit(cache=True, inline="always")
def _segment_index(P, S, t):
    """Workload._index: the cursor S[S_CURSOR] moved to the segment containing t."""
    o = int(P[P_TR_OFF])
    last = int(P[P_NSEG]) - 1
    i = int(S[S_CURSOR])
    while i < last and t >= P[o + i * SEG_W + G_END]:
        i += 1
    while i > 0 and t < P[o + i * SEG_W + G_START]:
        i -= 1
    S[S_CURSOR] = i
    return o + i * SEG_W


@njit(cache=True, inline="always")
def traj_at(P, S, t):
    """The trajectory's at(t) (the workload's cursor in S)."""
    if P[P_TR_KIND] == TR_WORKLOAD:
        return _segment_at(P, _segment_index(P, S, t), t)
    return _segment_at(P, int(P[P_TR_OFF]), t)


@njit(cache=True, inline="always")
def traj_target(P, S, t):
    """The trajectory's target_at(t)."""
    if P[P_TR_KIND] == TR_WORKLOAD:
        return P[_segment_index(P, S, t) + G_FINAL]
    o = int(P[P_TR_OFF])
    if P[P_TR_KIND] == TR_HOLD:
        return P[o + G_Y0]
    return P[o + G_FINAL] if t > P[o + G_START] else P[o + G_Y0]


@njit(cache=True, inline="always")
def reference(P, S, k, R):
    """R[REF_*] := the reference of sample k, as ARC.step and MSC.step read it."""
    t = k * P[P_DT]
    y_d, yd_d, _ = traj_at(P, S, t)
    yl_d, ydl_d, ydd_d = traj_at(P, S, t + P[P_LEAD])
    R[REF_YD] = y_d
    R[REF_YDD] = yd_d
    R[REF_YL] = yl_d
    R[REF_YDL] = ydl_d
    R[REF_YDDL] = ydd_d
    R[REF_TARGET] = traj_target(P, S, t)


@njit(cache=True)
def reference_table(P, S, k0, out):
    """out[i] := the reference of sample k0 + i (the fused loop's, shared by every run)."""
    for i in range(out.shape[0]):
        reference(P, S, k0 + i, out[i])


# ----------------------------------------------------------------------------- the laws
@njit(cache=True, inline="always")
def _sign(x):
    return 1.0 if x > 0.0 else -1.0 if x < 0.0 else 0.0        # hdd_core.ops FloatOps.sign


@njit(cache=True, inline="always")
def _clip(x, lo, hi):
    return lo if x < lo else hi if x > hi else x                # hdd_core.ops FloatOps.clip


@njit(cache=True, inline="always")
def command_filter(P, S, x):
    """filters.CommandFilter.step: the biquads in transposed direct form II."""
    o = int(P[P_FOFF])
    for i in range(int(P[P_NSEC])):
        b0, b1, b2, a1, a2 = P[o + 5 * i], P[o + 5 * i + 1], P[o + 5 * i + 2], P[o + 5 * i + 3], P[o + 5 * i + 4]
        s = S_HEAD + 2 * i
        y = b0 * x + S[s]
        S[s] = b1 * x - a1 * y + S[s + 1]
        S[s + 1] = b2 * x - a2 * y
        x = y
    return x


@njit(cache=True, inline="always")
def _amplifier(P, S, u):
    """The command filter, then the amplifier limit (clamps counted)."""
    if P[P_NSEC] > 0:
        u = command_filter(P, S, u)                             # notches and roll-off on u
    ilim = P[P_ILIM]
    if abs(u) > ilim:                                           # u > i_max or u < -i_max
        S[S_CLAMPS] += 1.0
    return _clip(u, -ilim, ilim)


@njit(cache=True, inline="always")
def arc_body(P, S, R, y, k):
    """ARC.step (arc.py: eq. (9)-(15), (21) and the projection (6)-(8)) for one run."""
    T = P[P_DT]
    t = k * T
    k1 = P[P_K1]
    y_d, yd_d = R[REF_YD], R[REF_YDD]                           # y_d, y_d' at the sample
    yl_d, ydl_d, ydd_d = R[REF_YL], R[REF_YDL], R[REF_YDDL]     # where u will act
    e = y - y_d                                                 # e = y - y_d
    x2 = (y - S[S_YPREV]) / T                                   # x2^: backward difference
    de = (e - S[S_E]) / T                                       # e': the same difference of e
    S[S_YPREV] = y
    p = de + k1 * e                                             # p = e' + k1 e
    if P[P_DESIRED] != 0.0:
        phi0, phi1, phi2 = -ydd_d, -ydl_d, -_sign(ydl_d)        # phi_d, eq. (13)
    else:
        x2eq_d = ydd_d - k1 * de                                # x2eq' = y_d'' - k1 e'
        phi0, phi1, phi2 = -x2eq_d, -x2, -_sign(x2)             # phi, eq. (9)
    u_a = 0.0
    kpi = P[P_HAS_KPI] != 0.0
    for i in range(4):
        phi_i = phi0 if i == 0 else phi1 if i == 1 else phi2 if i == 2 else 1.0
        th_i = S[S_TH + i]
        if P[P_ADAPT + i] == 0.0:                               # not adapted (paper: Gamma2 = 0)
            u_a = u_a - phi_i * th_i
            continue
        lo, hi = P[P_LO + i], P[P_HI + i]
        gt = P[P_GAMMA + i] * phi_i * p                         # Gamma tau, tau = phi p (12)/(13)
        if not kpi:                                             # ARC, DCARC: theta_eff = theta_hat
            u_a = u_a - phi_i * th_i                            # u_a = -phi^T theta_hat, (10)/(13)
        else:                                                   # IDCARC: theta_hat + k Proj(Gamma tau)
            if (th_i >= hi and gt > 0.0) or (th_i <= lo and gt < 0.0):
                gt = 0.0                                        # discontinuous projection, eq. (7)
            u_a = u_a - phi_i * (th_i + P[P_KPI] * gt)          # u_a = -phi^T theta_eff, (21)
        S[S_TH + i] = _clip(th_i + T * gt, lo, hi)              # eq. (6) + P1 of (8)
    if P[P_HAS_K] != 0.0:
        u_a = u_a + P[P_K] * yl_d                               # the pivot spring, fed forward
    if P[P_ROBUST] == 0.0:
        u_s = P[P_MKS] * p                                      # u_s = -k_s p (Sec. IV.B)
    else:
        norm_phi = (phi0 * phi0 + phi1 * phi1 + phi2 * phi2 + 1.0) ** 0.5
        h = P[P_THETA_M] * norm_phi + P[P_DELTA_D]              # Remark: h >= |theta_M||phi| + delta_d
        u_s = -(P[P_K2] + h * h / (4.0 * P[P_EPS])) * p         # u_s1 + u_s2
    u = _amplifier(P, S, u_a + u_s)                             # eq. (10), filter, limit
    S[S_P] = p
    S[S_E] = e
    S[S_U] = u
    S[S_MODE] = MODE_SEEK if t < P[P_END_S] else MODE_FOLLOW
    return u


@njit(cache=True, inline="always")
def _msc_window(P, S, target):
    """MSC._window: the switch window for ``target`` (a pivot spring: PTOS's rest offset)."""
    if P[P_HAS_K] != 0.0 and P[P_SPR_TOL] != 0.0:
        rest = P[P_SPR_TOL] * P[P_K] * abs(target) / (P[P_J] * P[P_K1P])
        d = P[P_SW_DIST]
        S[S_SWD] = rest if rest > d else d


@njit(cache=True, inline="always")
def msc_body(P, S, R, y, k):
    """MSC.step (msc.py: Workman's PTOS, the latched switch, PI + lead track following)."""
    T = P[P_DT]
    target = R[REF_TARGET]
    if target != S[S_TARGET]:                                   # a new seek: back to PTOS
        S[S_TARGET] = target
        S[S_FOLLOW] = 0.0
        _msc_window(P, S, target)
    v = (y - S[S_YPREV]) / T                                    # backward-difference velocity
    S[S_YPREV] = y
    e_r = target - y                                            # remaining distance
    mag = abs(e_r)
    y_l = P[P_Y_L]
    lin = P[P_K1_K2] * e_r                                      # (k1/k2) e_r
    nonlin = math.copysign(1.0, e_r) * ((P[P_2AA] * (mag if mag > y_l else y_l)) ** 0.5 - P[P_A_K2])
    f = lin if mag <= y_l else nonlin                           # the PTOS profile f(e_r)
    a_cmd = _clip(P[P_K2P] * (f - v), P[P_AMIN], P[P_AMAX])
    u_seek = P[P_J] * a_cmd + P[P_B] * v
    if P[P_HAS_K] != 0.0:
        u_seek = u_seek + P[P_K] * y                            # the pivot spring's pull
    following = S[S_FOLLOW] != 0.0
    switch = mag < S[S_SWD] and abs(v) < P[P_SW_V] and not following
    u_fb = P[P_KS] * (P[P_KLIN] * e_r - v)                      # k_s (k1 e_r - v)
    I = S[S_I]
    if switch:                                                  # empty at the switch (a spring: K target)
        I = 0.0 if P[P_HAS_K] == 0.0 else P[P_K] * target
    following = following or switch
    u = u_fb + I if following else u_seek
    if following:
        I = I + P[P_KINT] * e_r                                 # I += T k_s k1 k_i e_r
    S[S_I] = I
    S[S_FOLLOW] = 1.0 if following else 0.0
    u = _amplifier(P, S, u)
    S[S_E] = y - R[REF_YD]
    S[S_P] = -e_r
    S[S_U] = u
    S[S_MODE] = MODE_FOLLOW if following else MODE_SEEK
    return u


@njit(cache=True, inline="always")
def law_body(P, S, R, y, k):
    """One sample of the law in P[P_LAW] for the run whose state is S (reference R)."""
    if P[P_LAW] == LAW_MSC:
        return msc_body(P, S, R, y, k)
    return arc_body(P, S, R, y, k)


@njit(cache=True, inline="always")
def law_reset(P, S):
    """The classes' reset(): theta_hat = theta0, y_prev = y_d(0), the rest zero."""
    S[:] = 0.0
    y0, _, _ = traj_at(P, S, 0.0)
    S[S_YPREV] = y0
    S[S_MODE] = MODE_SEEK
    if P[P_LAW] == LAW_MSC:
        S[S_SWD] = P[P_SW_DIST]
        S[S_TARGET] = traj_target(P, S, 0.0)
        _msc_window(P, S, S[S_TARGET])
    else:
        for i in range(4):
            S[S_TH + i] = P[P_TH0 + i]


@njit(cache=True, inline="always")
def _parts(W):
    """(P, S, R) of W = [len(P), len(S) | P | S | R]: parameters, state, the sample's reference."""
    n = int(W[0])
    m = int(W[1])
    return W[2:n + 2], W[n + 2:n + m + 2], W[n + m + 2:]


@njit(cache=True)
def law_step_mc(W, y, k):
    """One sample for :class:`CompiledLaw` (W: :func:`_parts`): (u, mode, clamps), what the
    node's command frame needs."""
    P, S, R = _parts(W)
    reference(P, S, k, R)
    u = law_body(P, S, R, y, k)
    return u, int(S[S_MODE]), int(S[S_CLAMPS])


@njit(cache=True)
def law_step(W, y, k):
    """One sample: u (:func:`law_step_mc` called, not compiled in again: one compile of the law)."""
    return law_step_mc(W, y, k)[0]


@njit(cache=True)
def law_reset_w(W):
    P, S, _ = _parts(W)
    law_reset(P, S)


# ----------------------------------------------------------------------------- building P
def parameters(ctrl) -> np.ndarray:
    """P of a reference controller object (an ARC / DCARC / IDCARC or MSC of floats)."""
    kind, segs = trajectory_table(ctrl.traj)
    P = np.zeros(P_HEAD)
    sections = ctrl.filter.sections
    P[P_NSEC], P[P_FOFF] = len(sections), P_HEAD
    P[P_TR_KIND], P[P_NSEG], P[P_TR_OFF] = kind, len(segs), P_HEAD + 5 * len(sections)
    P[P_DT], P[P_END_S], P[P_ILIM] = ctrl.dt, ctrl.traj.end_s, ctrl.i_max
    K = float(getattr(ctrl.design, "K", 0.0) or 0.0)
    P[P_K], P[P_HAS_K] = K, K != 0.0
    if isinstance(ctrl, MSC):
        g = ctrl.g
        P[P_LAW], P[P_LEAD] = LAW_MSC, 0.0
        P[P_K1_K2], P[P_K2P], P[P_Y_L] = ctrl.k1p / ctrl.k2p, ctrl.k2p, ctrl.y_l
        P[P_2AA], P[P_A_K2] = 2.0 * g.alpha * ctrl.a_max, ctrl.a_max / ctrl.k2p
        P[P_AMAX], P[P_AMIN] = ctrl.a_max, -ctrl.a_max
        P[P_SW_DIST], P[P_SW_V] = ctrl.switch_dist, g.switch_velocity
        P[P_KS], P[P_KLIN], P[P_KINT] = g.k_s, g.k1, ctrl.dt * g.k_s * g.k1 * g.k_i
        P[P_J], P[P_B], P[P_SPR_TOL], P[P_K1P] = ctrl.design.J, ctrl.design.B, g.spring_tolerance, ctrl.k1p
    elif isinstance(ctrl, ARC):
        g = ctrl.g
        P[P_LAW], P[P_LEAD] = LAW_ARC, ctrl.lead_s
        P[P_K1], P[P_MKS], P[P_KPI], P[P_HAS_KPI] = g.k1, -g.k_s, g.k_pi, g.k_pi != 0.0
        P[P_DESIRED] = ctrl.desired_regressor
        P[P_ROBUST] = 0.0 if g.robust == "ks" else 1.0
        P[P_K2], P[P_EPS], P[P_DELTA_D], P[P_THETA_M] = g.k2, g.eps, g.delta_d, ctrl._theta_M
        for i in range(4):
            P[P_ADAPT + i] = g.gamma[i] != 0.0
            P[P_GAMMA + i], P[P_LO + i], P[P_HI + i] = g.gamma[i], ctrl.design.theta_min[i], ctrl.design.theta_max[i]
            P[P_TH0 + i] = g.theta0[i]
    else:
        raise TypeError(f"no compiled form of the controller {type(ctrl).__name__}")
    coef = [v for s in sections for v in (s.b0, s.b1, s.b2, s.a1, s.a2)]
    return np.concatenate([P, np.array(coef, float), segs.reshape(-1)])


def state_size(P: np.ndarray) -> int:
    return S_HEAD + 2 * int(P[P_NSEC])


class CompiledLaw:
    """The controller ``ref`` (a float ARC / DCARC / IDCARC / MSC object) compiled: the same
    ``step(y, k) -> u``, ``reset()`` and read-only telemetry (``p``, ``e``, ``u``, ``mode``,
    ``clamps``, ``theta_hat``: 4 values) as the class, one compiled call a sample.

    ``theta_hat`` is a view of the state (it changes with every step; MSC: its fixed
    nominal model). ``ref`` stays the readable reference and is never stepped here.
    """

    def __init__(self, ref):
        self.ref = ref
        self.name = ref.name
        self.traj, self.dt, self.i_max, self.design, self.g = ref.traj, ref.dt, ref.i_max, ref.design, ref.g
        self.filter = ref.filter
        self.n_runs = None
        P = parameters(ref)
        n, m = len(P), state_size(P)
        self.W = np.zeros(2 + n + m + REF_W)
        self.W[0], self.W[1] = n, m
        self.W[2:2 + n] = P
        self.P = self.W[2:2 + n]
        self.S = self.W[2 + n:2 + n + m]
        self._msc = P[P_LAW] == LAW_MSC
        self._theta = tuple(ref.theta_hat) if self._msc else self.S[S_TH:S_TH + 4]
        self.reset()
        # ``step`` and ``step_mc``: the compiled functions' native entry points bound to W (numba's
        # dispatcher resolves the argument types on every call: 0.1-0.15 us of the ~0.5 here)
        self.step = _bound(law_step, self.W)
        self.step_mc = _bound(law_step_mc, self.W)

    def reset(self) -> None:
        law_reset_w(self.W)

    def step(self, y, k: int):              # replaced by the bound entry point in __init__
        return law_step(self.W, y, k)

    def step_mc(self, y, k: int):
        """``(u, mode, clamps)`` of sample k: ``step`` plus the two values a command frame
        carries, in the same call (the properties cost 0.2 us each from Python)."""
        return law_step_mc(self.W, y, k)

    @property
    def theta_hat(self):
        return self._theta

    # the telemetry the classes keep as attributes, read from the state
    p = property(lambda self: float(self.S[S_P]), doc="p = e' + k1 e (MSC: the remaining distance's negative)")
    e = property(lambda self: float(self.S[S_E]), doc="e = y - y_d")
    u = property(lambda self: float(self.S[S_U]), doc="the last command [A]")
    mode = property(lambda self: int(self.S[S_MODE]), doc="MODE_SEEK / MODE_FOLLOW")
    clamps = property(lambda self: int(self.S[S_CLAMPS]), doc="commands the amplifier limit clamped")
    following = property(lambda self: bool(self.S[S_FOLLOW]), doc="MSC: in track following")


def _bound(fn, W):
    """``fn`` with W bound, called through its compiled entry point (no type dispatch): W is
    always the same float64 array, y a float, k an int. Falls back to the dispatcher if this
    numba has no ``overloads[...].entry_point`` (or runs uncompiled)."""
    state = W.copy()
    fn(W, 0.0, 0)                                      # compile (or load from the cache) once
    try:
        ep = fn.overloads[tuple(fn.typeof_pyval(a) for a in (W, 0.0, 0))].entry_point
    except (AttributeError, KeyError):
        ep = fn
    ep(W, 0.0, 0)                                      # the bound call works...
    W[:] = state                                       # ...and W is as it was
    return functools.partial(ep, W)


def reference_controller(name: str, scn, trajectory, gains=None, n_runs: int | None = None,
                         robust: str | None = None, setup=None):
    """The readable controller object (rt_controller.arc / msc, floats or a batch of arrays)
    that :func:`make_controller` compiles for one loop (rt_controller.kernels)."""
    st = setup or controller_setup(name, scn, gains)
    spec = scn.plant
    if st.controller == "msc":
        return MSC(st.gains, spec.design, trajectory, scn.dt, spec.current_limit, spec.track_pitch_m,
                   n_runs=n_runs, filters=st.sections)
    g = st.gains
    if robust:
        g = type(g)(**{**g.__dict__, "robust": robust})
    cls = {"arc": ARC, "dcarc": DCARC, "idcarc": IDCARC}[st.controller]
    return cls(g, scn.nominal_plant.design, trajectory, scn.dt, spec.current_limit, n_runs=n_runs,
               lead_s=st.lead_s, filters=st.sections)


def compiled(ref):
    """``ref`` compiled (:class:`CompiledLaw`), or ``ref`` itself where there is no compiled
    form (a trajectory other than a seek, hold or workload) or no compiler
    (``NUMBA_DISABLE_JIT``, the SocketCAN tests' VM: the kernels as plain Python on numpy
    scalars take 4x the class's 5 us a step)."""
    if not JIT:
        return ref
    try:
        return CompiledLaw(ref)
    except TypeError:
        return ref


__all__ = ["CompiledLaw", "compiled", "reference_controller", "parameters", "law_body", "law_reset", "reference", "reference_table",
           "trajectory_table", "state_size"]
