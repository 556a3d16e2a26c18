"""The design layer: every shipped loop is designed, and its margins known, before it runs.

From a plant file, the servo rate f_s = 1/T and the command delay tau T, this module

1. discretises the plant's linear part exactly as the simulation steps it
   (:class:`rt_plant.discrete.DiscretePlant`): a command u[k] computed from the sample y[k]
   acts from t_k + tau T + d (d: the plant's input delay), tau + d/T = n + f, so per
   second-order section b (Phi, Gamma = Gamma(T), H = Gamma((1-f)T))

       x_b[k+1] = Phi_b x_b[k] + H_b u[k-n] + (Gamma_b - H_b) u[k-n-1],    y = sum_b c_b x_b
       G_d(z)   = z^-n sum_b c_b (zI - Phi_b)^-1 (H_b + (Gamma_b - H_b) z^-1);

2. writes each controller's track-following law as a linear discrete transfer function
   u = -C(z) y (target 0, the reference at rest), with D(z) = (1 - z^-1)/T the backward
   difference the controllers use for e' and x2, and I(z) = T z^-1 / (1 - z^-1) the
   forward-Euler accumulation of the adaptation law (6) (theta_hat[k+1] = theta_hat[k] +
   T Gamma tau[k], theta_hat[k] used at k):

   * DCARC (13): in track following phi_d = [0, 0, 0, 1]: only the d_n channel adapts,
     u = -theta4_hat - k_s p, theta4_hat = Gamma4 I p, p = (D + k1) y:
         C = [k_s + Gamma4 I] (D + k1)
   * IDCARC (21), PI-estimator reading (docs/decisions.md D3): theta_eff = theta_hat +
     k Proj(Gamma phi_d p) adds k Gamma4 to the gain on p:
         C = [k_s + k Gamma4 + Gamma4 I] (D + k1)
   * ARC (10): phi = [-x2eq', -x2, -Sign(x2), 1] with x2eq' = -k1 e' in track following:
     u_a = -k1 theta1_hat e' + theta2_hat x2 + theta3_hat Sign(x2) - theta4_hat. The
     products of small signals in the adaptation of theta1..3 are dropped (second order),
     the Sign term is a bounded chatter of amplitude theta3_hat (not a linear term):
         C = [k_s + Gamma4 I] (D + k1) + (k1 theta1_hat - theta2_hat) D
   * MSC track following (msc.py): u = k_s (k1 e_r - v) + I_s, I_s += T k_s k1 k_i e_r:
         C = k_s (D + k1) + k_s k1 k_i I

   and every law is followed by the command filter F(z) (:mod:`rt_controller.filters`),
   so the loop is L(z) = F(z) C(z) G_d(z) and the sensitivity S = 1/(1 + L);
   F holds the roll-off, the notches and, for a plant with a low-frequency pole/zero
   doublet well below crossover (the IDCARC plant's 70 Hz pair), the doublet's inverse:
   without it the seek leaves a 300 nm, 70 Hz tail that decays over ~50 ms;

3. chooses the gains for a crossover f_c (or the highest the margins allow): k1 = w_c/r_d
   (the PD zero of p), the integral corner w_i = w_c/r_i (Gamma4 = k_s w_i), a 2nd-order
   low-pass at r_lp f_c, and the scale k_s that puts |L(j w_c)| = 1, searched over the
   ratios of ``design.toml``; the plant's modes that limit the margin get notches
   (gain stabilisation: above ``gain_stabilise_above`` x f_c every mode's peak of |L| must
   lie below ``limit_db``); then

4. judges the result on the discretised plant with its delay: gain margin (and the
   lower one, when the loop is conditionally stable), phase margin, |S|max, |S| at the
   RRO harmonics, and closed-loop stability from the eigenvalues of the closed loop's
   state-space model (so margins can never be read off a loop that is unstable anyway).

The same :class:`Loop` predicts the track-following PES variance from the disturbance
spectra (:func:`predict_pes`): y_m = S (RRO + NRRO + n) + S G_f f, integrated over the
unit circle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from hdd_core.roots import brentq_many

from hdd_core.config import Table, load_toml
from hdd_core.errors import UserError
from rt_plant.discrete import DiscretePlant, section_zeros

from .filters import Section, chain_response, doublet, lowpass, notch

DESIGN_FILE = Path(__file__).parent / "design.toml"
FAMILY = {"arc": "arc", "dcarc": "dcarc", "idcarc": "idcarc", "msc": "msc"}


# ----------------------------------------------------------------------------- the plant
# DiscretePlant (rt_plant/discrete.py): the sections' exact ZOH with the command delay and
# the plant's input delay, the same model the plant steps.


# ----------------------------------------------------------------------------- the law
@dataclass(frozen=True)
class Law:
    """A track-following law u = -C(z) y, parametrised as in the module doc.

    C = [kp + gi I] (D + k1) + kd D           (ARC family; kd = k1 theta1 - theta2 for ARC)
    C = k_s (D + k1) + k_s k1 k_i I           (MSC: kp = k_s, gi = k_s k_i, same form with
                                               the integral on y instead of on p)
    ``integral_on_p``: the ARC family integrates p = (D + k1) y, MSC integrates y.
    """

    kp: float                 # gain on p (k_s, or k_s + k Gamma4 for IDCARC)
    gi: float                 # integral gain (Gamma4, or k_s k1 k_i for MSC)
    k1: float                 # PD zero [1/s]
    kd: float = 0.0           # extra derivative gain (ARC's k1 theta1 - theta2)
    integral_on_p: bool = True

    def response(self, z, dt: float) -> np.ndarray:
        zi = 1.0 / np.asarray(z)
        D = (1.0 - zi) / dt
        I = dt * zi / (1.0 - zi)
        pd = D + self.k1
        if self.integral_on_p:
            return (self.kp + self.gi * I) * pd + self.kd * D
        return self.kp * pd + self.gi * I + self.kd * D

    def polynomials(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(num, den) of C in powers of z^-1 (den = 1 - z^-1)."""
        T = dt
        pd = np.array([1.0 / T + self.k1, -1.0 / T])                    # D + k1
        one_m = np.array([1.0, -1.0])                                     # 1 - z^-1
        Dn = np.array([1.0 / T, -1.0 / T])                                # D
        if self.integral_on_p:
            a = np.polymul(self.kp * one_m + np.array([0.0, self.gi * T]), pd)
        else:
            a = _add(np.polymul(self.kp * pd, one_m), np.array([0.0, self.gi * T]))
        num = _add(a, self.kd * np.polymul(Dn, one_m))
        return np.asarray(num, float), one_m


def _add(a, b) -> np.ndarray:
    """a + b for coefficient arrays in ascending powers of z^-1 (np.polyadd aligns the
    highest powers, the wrong end for these)."""
    n = max(len(a), len(b))
    return np.pad(np.asarray(a, float), (0, n - len(a))) + np.pad(np.asarray(b, float), (0, n - len(b)))


def _tf_statespace(num: np.ndarray, den: np.ndarray):
    """(A, B, C, D) of num(z^-1)/den(z^-1) (den[0] != 0), controllable canonical form."""
    num, den = np.asarray(num, float), np.asarray(den, float)
    n = max(len(num), len(den)) - 1
    num = np.concatenate([num, np.zeros(n + 1 - len(num))]) / den[0]
    den = np.concatenate([den, np.zeros(n + 1 - len(den))]) / den[0]
    D = np.array([[num[0]]])
    if n == 0:
        return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), D
    A = np.zeros((n, n))
    A[0, :] = -den[1:]
    A[1:, :-1] = np.eye(n - 1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    C = (num[1:] - num[0] * den[1:])[None, :]
    return A, B, C, D


# ----------------------------------------------------------------------------- the loop
@dataclass(frozen=True)
class Requirements:
    gain_margin_db: float = 6.0
    phase_margin_deg: float = 30.0
    sensitivity_peak_db: float = 6.0


@dataclass
class Margins:
    crossover_hz: float
    crossovers_hz: list
    gain_margin_db: float           # upper (gain increase) margin; inf when no phase crossover
    gain_margin_hz: float
    lower_gain_margin_db: float     # gain reduction margin (< 0 dB) of a conditionally stable loop, or -inf
    phase_margin_deg: float
    phase_margin_hz: float
    sensitivity_peak_db: float
    sensitivity_peak_hz: float
    closed_loop_stable: bool
    max_pole_radius: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)

    def failures(self, req: Requirements) -> list[str]:
        out = []
        if not self.closed_loop_stable:
            out.append(f"closed loop unstable (pole radius {self.max_pole_radius:.4f})")
        if not self.gain_margin_db >= req.gain_margin_db:
            out.append(f"gain margin {self.gain_margin_db:.2f} dB < {req.gain_margin_db:g} dB")
        if not self.lower_gain_margin_db <= -req.gain_margin_db:
            out.append(f"lower gain margin {self.lower_gain_margin_db:.2f} dB > -{req.gain_margin_db:g} dB")
        if not self.phase_margin_deg >= req.phase_margin_deg:
            out.append(f"phase margin {self.phase_margin_deg:.1f} deg < {req.phase_margin_deg:g} deg")
        if not self.sensitivity_peak_db <= req.sensitivity_peak_db:
            out.append(f"|S|max {self.sensitivity_peak_db:.2f} dB > {req.sensitivity_peak_db:g} dB")
        return out


class Loop:
    """L(z) = F(z) C(z) G_d(z): the law, the command filter and the discretised plant."""

    def __init__(self, plant: DiscretePlant, law: Law, sections=()):
        self.plant, self.law, self.sections = plant, law, tuple(sections)
        self.dt = plant.dt
        self.fs = 1.0 / plant.dt

    def z(self, f_hz):
        return np.exp(2j * np.pi * np.asarray(f_hz, float) * self.dt)

    def controller(self, f_hz) -> np.ndarray:
        """F(z) C(z) at the frequencies."""
        return self.law.response(self.z(f_hz), self.dt) * chain_response(self.sections, f_hz, self.fs)

    def L(self, f_hz) -> np.ndarray:
        return self.controller(f_hz) * self.plant.response_u(self.z(f_hz))

    def S(self, f_hz) -> np.ndarray:
        return 1.0 / (1.0 + self.L(f_hz))

    def with_(self, law=None, sections=None) -> "Loop":
        return Loop(self.plant, law or self.law, self.sections if sections is None else sections)

    # -------------------------------------------------- state space (stability, python-control)
    def controller_polynomials(self):
        num, den = self.law.polynomials(self.dt)
        for s in self.sections:
            num = np.polymul(num, [s.b0, s.b1, s.b2])
            den = np.polymul(den, [1.0, s.a1, s.a2])
        return num, den

    def open_loop_statespace(self):
        """(A, B, C, D) of L = F C G_d in series (input: the error -y fed back, output y)."""
        Ap, Bp, Cp = self.plant.statespace()
        Ac, Bc, Cc, Dc = _tf_statespace(*self.controller_polynomials())
        nc, n_p = Ac.shape[0], Ap.shape[0]
        A = np.zeros((n_p + nc, n_p + nc))
        A[:n_p, :n_p] = Ap
        A[:n_p, n_p:] = Bp @ Cc
        A[n_p:, n_p:] = Ac
        B = np.vstack([Bp @ Dc, Bc])
        C = np.hstack([Cp, np.zeros((1, nc))])
        return A, B, C, np.zeros((1, 1))

    def closed_loop_poles(self) -> np.ndarray:
        A, B, C, _ = self.open_loop_statespace()
        return np.linalg.eigvals(A - B @ C)

    # -------------------------------------------------- margins
    def grid(self, n: int = 3000) -> np.ndarray:
        fs = self.fs
        f = list(np.logspace(0, np.log10(0.4999 * fs), n))
        for fm, zeta in self.plant.modes():
            f.extend(fm * (1.0 + np.linspace(-30, 30, 121) * max(zeta, 1e-4)))
            f.extend(fm * np.linspace(0.85, 1.15, 61))
        for s in self.sections:
            if s.kind == "notch":
                f.extend(s.f_hz + np.linspace(-1.5, 1.5, 61) * s.width_hz)
        f = np.array(f)
        return np.unique(f[(f > 0) & (f < 0.5 * fs)])

    def margins(self, grid=None) -> Margins:
        f = self.grid() if grid is None else grid
        L = self.L(f)
        mag = np.abs(L)

        def refine(fun, a, b):
            """Each crossing [a_i, b_i] refined by scipy's brentq (xtol 1e-9 max(a, 1)), all at
            once (:func:`brentq_many`), the midpoint where brentq raises ValueError."""
            a, b = np.asarray(a, float), np.asarray(b, float)
            x, ok = brentq_many(fun, a, b, 1e-9 * np.maximum(a, 1.0), maxiter=200)
            return [float(v) if k else 0.5 * (p + q) for v, k, p, q in zip(x, ok, a, b)]

        # gain crossovers |L| = 1
        lm = np.log(mag)
        cross = np.nonzero(np.sign(lm[:-1]) != np.sign(lm[1:]))[0]
        gcs = refine(lambda x: [math.log(abs(v)) for v in self.L(x)], f[cross], f[cross + 1])
        pms = []
        for Lc in self.L(np.array(gcs, float)) if gcs else ():
            # the angle from -1 of L on the unit circle (python-control's |PM|): a resonance that
            # crosses near +1 is 176 deg away from -1, not a margin of -176 deg (issue 23)
            pms.append(180.0 - abs(math.degrees(np.angle(Lc))))
        # phase crossovers: L crosses the negative real axis
        im = L.imag
        pcs = []
        cross = np.nonzero((np.sign(im[:-1]) != np.sign(im[1:])) & (L.real[:-1] + L.real[1:] < 0))[0]
        fps = refine(lambda x: self.L(x).imag, f[cross], f[cross + 1])
        for fp, Lp in zip(fps, self.L(np.array(fps, float)) if fps else ()):
            if Lp.real < 0:
                pcs.append((fp, -20.0 * math.log10(abs(Lp))))
        upper = [(g, fp) for fp, g in pcs if g > 0]
        lower = [(g, fp) for fp, g in pcs if g <= 0]
        gm, gm_f = min(upper) if upper else (math.inf, math.nan)
        lgm = max(lower)[0] if lower else -math.inf
        if pms:
            j = int(np.argmin(pms))
            pm, pm_f = pms[j], gcs[j]
        else:
            pm, pm_f = math.nan, math.nan
        S = 1.0 / np.abs(1.0 + L)
        j = int(np.argmax(S))
        poles = self.closed_loop_poles()
        r = float(np.max(np.abs(poles)))
        return Margins(crossover_hz=float(gcs[0]) if gcs else math.nan, crossovers_hz=[float(x) for x in gcs],
                       gain_margin_db=float(gm), gain_margin_hz=float(gm_f), lower_gain_margin_db=float(lgm),
                       phase_margin_deg=float(pm), phase_margin_hz=float(pm_f),
                       sensitivity_peak_db=float(20 * math.log10(S[j])), sensitivity_peak_hz=float(f[j]),
                       closed_loop_stable=bool(r < 1.0), max_pole_radius=r)


# ----------------------------------------------------------------------------- rules (design.toml)
@dataclass(frozen=True)
class Rules:
    req: Requirements
    pd_zero_ratios: tuple
    integral_ratios: tuple
    lowpass_ratios: tuple
    lowpass_max_fraction: float
    gs_above: float
    gs_limit_db: float
    notch_width_fraction: float
    notch_band: float
    notch_min_depth_db: float
    notch_max_depth_db: float
    max_notches: int
    crossover_min_hz: float
    crossover_max_fraction: float
    gamma3_over_gamma4: float
    gamma1_rate: float
    seek_margin: float
    idcarc_pi_ratio: float
    ptos_wn_ratio: float
    ptos_alpha: float
    ptos_accel_fraction: float
    switch_tracks: float
    spring_tolerance: float = 0.0
    doublet_compensate: bool = True
    doublet_separation: float = 0.05
    doublet_below: float = 0.5


def find_doublets(spec, separation: float) -> list[tuple[complex, complex]]:
    """The plant's doublets: (pole, zero) upper-half-plane pairs within ``separation``
    (relative distance |q - p| / |p|), the zero in the left half plane. The poles are the
    sections'; the zeros those the zpk form lists, or, for a modal plant, the zeros of the
    modal sum found numerically (:func:`rt_plant.discrete.section_zeros`)."""
    blocks = spec.blocks
    poles = [b.lam[0] if b.lam[0].imag > 0 else b.lam[1] for b in blocks
             if b.alpha0 > 0 and b.alpha1 * b.alpha1 < 4 * b.alpha0]
    if spec.form == "zpk":
        zeros = [z for z in spec.zeros if z.imag > 0]
    else:
        zz = section_zeros([b.alpha0 for b in blocks], [b.alpha1 for b in blocks], [b.n0 for b in blocks],
                           [b.n1 for b in blocks])
        zeros = [complex(z) for z in zz if z.imag > 0]
    out = []
    for p in poles:
        if not zeros:
            break
        q = min(zeros, key=lambda z: abs(z - p))
        if abs(q - p) <= separation * abs(p) and q.real < 0:
            out.append((p, q))
    return out


def load_rules(path: Path | None = None) -> Rules:
    t = load_toml(path or DESIGN_FILE)
    r, s, n, a, m, x = (t.table(k) for k in ("requirements", "structure", "notch", "adaptive", "msc", "search"))
    return Rules(
        req=Requirements(r.float("gain_margin_db", positive=True), r.float("phase_margin_deg", positive=True),
                         r.float("sensitivity_peak_db", positive=True)),
        pd_zero_ratios=tuple(s.floats("pd_zero_ratios")), integral_ratios=tuple(s.floats("integral_ratios")),
        lowpass_ratios=tuple(s.floats("lowpass_ratios")),
        lowpass_max_fraction=s.float("lowpass_max_fraction", positive=True, max=0.5),
        gs_above=n.float("gain_stabilise_above", positive=True), gs_limit_db=n.float("limit_db", max=0.0),
        notch_width_fraction=n.float("width_fraction", positive=True, max=1.0),
        notch_band=n.float("band", nonnegative=True, max=0.5),
        notch_min_depth_db=n.float("min_depth_db", max=0.0), notch_max_depth_db=n.float("max_depth_db", max=0.0),
        max_notches=n.int("max_notches", min=0),
        crossover_min_hz=x.float("crossover_min_hz", positive=True),
        crossover_max_fraction=x.float("crossover_max_fraction", positive=True, max=0.5),
        gamma3_over_gamma4=a.float("gamma3_over_gamma4", nonnegative=True),
        gamma1_rate=a.float("gamma1_rate", nonnegative=True), seek_margin=a.float("seek_margin", positive=True, max=1.0),
        idcarc_pi_ratio=a.float("idcarc_pi_ratio", nonnegative=True),
        ptos_wn_ratio=m.float("ptos_wn_ratio", positive=True), ptos_alpha=m.float("alpha", positive=True, max=0.999),
        ptos_accel_fraction=m.float("accel_fraction", positive=True, max=1.0),
        switch_tracks=m.float("switch_tracks", positive=True),
        spring_tolerance=m.float("spring_tolerance", nonnegative=True, max=1.0),
        doublet_compensate=t.table("doublet").bool("compensate"),
        doublet_separation=t.table("doublet").float("separation", positive=True, max=0.5),
        doublet_below=t.table("doublet").float("below_crossover", positive=True, max=1.0))


# ----------------------------------------------------------------------------- the design
@dataclass
class Design:
    """What the design layer chose for one controller on one plant at one rate."""

    controller: str
    plant: str
    rate_hz: float
    delay_fraction: float
    structure: dict             # r_d, r_i, r_lp, crossover target
    law: Law
    sections: tuple
    margins: Margins
    requirements: Requirements
    loop: Loop
    source: str = "designed"
    params: dict = field(default_factory=dict)      # the controller's gains (the gains-file keys)

    @property
    def failures(self) -> list[str]:
        return self.margins.failures(self.requirements)

    @property
    def meets_requirements(self) -> bool:
        return not self.failures

    def rro_sensitivity(self, spindle_hz: float, harmonics=range(1, 11)) -> list[dict]:
        f = np.array([h * spindle_hz for h in harmonics if h * spindle_hz < 0.5 * self.rate_hz])
        S = np.abs(self.loop.S(f))
        return [{"harmonic": int(round(fi / spindle_hz)), "f_hz": float(fi), "S_db": float(20 * np.log10(s))}
                for fi, s in zip(f, S)]

    def as_dict(self, spindle_hz: float | None = None) -> dict:
        d = {"controller": self.controller, "plant": self.plant, "rate_hz": self.rate_hz,
             "delay_fraction": self.delay_fraction, "source": self.source, "gains": self.params,
             "structure": self.structure, "filters": [s.as_dict() for s in self.sections],
             "margins": self.margins.as_dict(),
             "requirements": dict(self.requirements.__dict__), "meets_requirements": self.meets_requirements,
             "failures": self.failures}
        if spindle_hz:
            d["rro_sensitivity"] = self.rro_sensitivity(spindle_hz)
        return d


def _law(controller: str, kp: float, k1: float, w_i: float, rho: float, theta1: float, theta2: float) -> Law:
    """The law for a scale ``kp`` (= k_s) and the structure (module doc)."""
    if controller == "msc":
        return Law(kp=kp, gi=kp * k1 * w_i, k1=k1, integral_on_p=False)
    kd = (k1 * theta1 - theta2) if controller == "arc" else 0.0
    return Law(kp=kp * (1.0 + rho), gi=kp * w_i, k1=k1, kd=kd)


class _Search:
    """The plant's response on one frequency grid, reused by every candidate of a design
    (candidates differ in the law and the chain only)."""

    def __init__(self, plant: DiscretePlant, controller: str, rules: Rules, theta: tuple, rho: float,
                 f_rro: float, doublets=()):
        self.plant, self.controller, self.rules, self.theta, self.rho = plant, controller, rules, theta, rho
        self.fs = 1.0 / plant.dt
        self.base = Loop(plant, Law(1.0, 0.0, 0.0))
        self.f = self.base.grid()
        self.zg = self.base.z(self.f)
        self.G = plant.response_u(self.zg)
        self._g_at: dict = {}
        zi = 1.0 / self.zg
        self.D = (1.0 - zi) / plant.dt                  # the laws' operators on the grid, once
        self.I = plant.dt * zi / (1.0 - zi)
        self._sec: dict = {}                             # section -> its response on the grid
        self.f_rro = f_rro
        self.doublets = tuple(doublets) if rules.doublet_compensate else ()
        self.modes = sorted(plant.modes())
        self._band = {fm: (self.f >= fm * (1 - rules.notch_band)) & (self.f <= fm * (1 + rules.notch_band))
                      for fm, _ in self.modes}

    def law_of(self, kp, k1, w_i):
        return _law(self.controller, kp, k1, w_i, self.rho, self.theta[0], self.theta[1])

    def scale(self, k1, w_i, sections, f_c) -> float:
        """k_s with |L(j w_c)| = 1, in closed form: L = k_s A + B (B: ARC's fixed kd term)."""
        fc = np.array([f_c])
        z = self.base.z(fc)
        Gp = self._g_at.get(f_c)
        if Gp is None:                  # the plant at f_c: the same for every structure tried there
            Gp = self._g_at[f_c] = self.plant.response_u(z)
        G = Gp * chain_response(sections, fc, self.fs)
        B = self.law_of(0.0, k1, w_i).response(z, self.plant.dt)[0] * G[0]
        A = self.law_of(1.0, k1, w_i).response(z, self.plant.dt)[0] * G[0] - B
        a, b, c = abs(A) ** 2, 2 * (A * B.conjugate()).real, abs(B) ** 2 - 1.0
        disc = b * b - 4 * a * c
        if a == 0 or disc < 0:
            return math.nan
        kp = (-b + math.sqrt(disc)) / (2 * a)
        return kp if kp > 0 else math.nan

    def chain(self, sections) -> np.ndarray:
        h = np.ones_like(self.zg)
        for s in sections:
            r = self._sec.get(s)
            if r is None:
                r = self._sec[s] = s.response(self.zg)
            h = h * r
        return h

    def loop_L(self, law, sections) -> np.ndarray:
        D, I = self.D, self.I
        pd = D + law.k1
        c = (law.kp + law.gi * I) * pd if law.integral_on_p else law.kp * pd + law.gi * I
        if law.kd:
            c = c + law.kd * D
        return c * self.chain(sections) * self.G

    def candidate(self, f_c, r_d, r_i, r_lp):
        rules, fs = self.rules, self.fs
        w_c = 2 * math.pi * f_c
        k1, w_i = w_c / r_d, w_c / r_i
        f_lp = min(r_lp * f_c, rules.lowpass_max_fraction * fs)
        sections = [lowpass(f_lp, fs)] + [doublet(p, q, fs) for p, q in self.doublets
                                          if abs(p) < rules.doublet_below * w_c]
        for _ in range(rules.max_notches + 1):
            kp = self.scale(k1, w_i, sections, f_c)
            if not math.isfinite(kp):
                return None
            law = self.law_of(kp, k1, w_i)
            L = self.loop_L(law, sections)
            new = self._gain_stabilise(L, f_c, sections)
            if new == sections:
                break
            sections = new
        structure = {"crossover_target_hz": f_c, "pd_zero_ratio": r_d, "integral_ratio": r_i,
                     "lowpass_hz": f_lp, "k1": k1, "integral_corner_rad_s": w_i}
        loop = Loop(self.plant, law, sections)
        m = _grid_margins(loop, self.f, L, self.rules.req)
        return loop, structure, kp, m

    def _gain_stabilise(self, L, f_c, sections) -> list:
        """Notches for the modes whose |L| peak above ``gs_above`` f_c exceeds ``limit_db``:
        the chain with one notch per limiting mode added, or deepened if it has one."""
        rules, fs = self.rules, self.fs
        out = list(sections)
        for fm, _zeta in self.modes:
            if fm <= rules.gs_above * f_c:
                continue
            band = self._band[fm]
            if not band.any():
                continue
            excess = float(20 * np.log10(np.max(np.abs(L[band])))) - rules.gs_limit_db
            if excess <= 0:
                continue
            idx = next((i for i, s in enumerate(out) if s.kind == "notch" and abs(s.f_hz - fm) < 1e-6 * fm), None)
            if idx is None and sum(s.kind == "notch" for s in out) >= rules.max_notches:
                continue
            old = out[idx].depth_db if idx is not None else 0.0
            depth = max(rules.notch_max_depth_db, min(rules.notch_min_depth_db, old - excess - 3.0))
            if idx is not None and depth >= old - 0.05:
                continue                                 # as deep as it may get
            width = min(rules.notch_width_fraction * fm, 1.8 * min(fm, 0.5 * fs - fm))
            sec = notch(fm, width, depth, fs)
            if idx is None:
                out.append(sec)
            else:
                out[idx] = sec
        return out

    def rro_rejection_db(self, loop) -> float:
        return float(20 * np.log10(abs(loop.S(np.array([self.f_rro]))[0])))

    def best_at(self, f_c):
        """The passing structure with the best rejection at the first RRO harmonic, else
        the one closest to passing: (score, loop, structure, kp, margins)."""
        best = None
        for r_d in self.rules.pd_zero_ratios:
            for r_i in self.rules.integral_ratios:
                for r_lp in self.rules.lowpass_ratios:
                    c = self.candidate(f_c, r_d, r_i, r_lp)
                    if c is None:
                        continue
                    sc = _score(c[3], self.rules.req)
                    key = (sc >= 0, -self.rro_rejection_db(c[0]) if sc >= 0 else sc)
                    if best is None or key > best[0]:
                        best = (key, c)
        return None if best is None else (best[0][0],) + best[1]

    def highest_passing(self, r_d, r_i, r_lp, f_lo, f_hi):
        """Bisection (in log f) for the highest crossover at which this structure passes."""
        def passes(f):
            c = self.candidate(f, r_d, r_i, r_lp)
            return c if c is not None and _score(c[3], self.rules.req) >= 0 else None
        c_lo = passes(f_lo)
        if c_lo is None:
            # the lowest crossover fails (a pivot spring near it: the loop's crossover below or
            # on the spring mode): scan down from the top for a passing crossover to bisect from
            f, above = f_hi, None
            while f > f_lo:
                c_lo = passes(f)
                if c_lo is not None:
                    break
                above, f = f, f * 0.7
            if c_lo is None:
                return None
            if above is None:
                return f, c_lo
            f_lo, f_hi = f, above
        c_hi = passes(f_hi)
        if c_hi is not None:
            return f_hi, c_hi
        lo, hi, best = f_lo, f_hi, c_lo
        for _ in range(9):
            mid = math.sqrt(lo * hi)
            c = passes(mid)
            if c is not None:
                lo, best = mid, c
            else:
                hi = mid
        return lo, best


def _grid_margins(loop: Loop, f: np.ndarray, L: np.ndarray, req: Requirements | None = None) -> Margins:
    """Margins from L on a grid, crossings interpolated linearly (the search's quick form;
    :meth:`Loop.margins` refines the final design's crossings exactly). With ``req``, a
    loop that fails them on the margins alone is not checked for closed-loop stability
    (``max_pole_radius`` nan: it is ranked by its margins)."""
    mag = np.abs(L)
    lm = np.log(mag)
    i = np.nonzero(np.sign(lm[:-1]) != np.sign(lm[1:]))[0]
    pms, gcs = [], []
    for j in i:
        t = lm[j] / (lm[j] - lm[j + 1])
        ph = np.angle(L[j]) + t * np.angle(L[j + 1] / L[j])
        d = math.degrees(ph)
        d = (d + 180.0) % 360.0 - 180.0
        pms.append(180.0 + d if d <= 0 else d - 180.0)
        gcs.append(f[j] + t * (f[j + 1] - f[j]))
    im = L.imag
    jj = np.nonzero((np.sign(im[:-1]) != np.sign(im[1:])) & (L.real[:-1] + L.real[1:] < 0))[0]
    up, low = [], []
    for j in jj:
        t = im[j] / (im[j] - im[j + 1])
        re = L.real[j] + t * (L.real[j + 1] - L.real[j])
        if re < 0:
            g = -20 * math.log10(-re)
            (up if g > 0 else low).append((g, f[j] + t * (f[j + 1] - f[j])))
    gm, gm_f = min(up) if up else (math.inf, math.nan)
    lgm = max(low)[0] if low else -math.inf
    j = int(np.argmin(pms)) if pms else None
    S = 1.0 / np.abs(1.0 + L)
    k = int(np.argmax(S))
    m = Margins(crossover_hz=float(gcs[0]) if gcs else math.nan, crossovers_hz=[float(x) for x in gcs],
                gain_margin_db=float(gm), gain_margin_hz=float(gm_f), lower_gain_margin_db=float(lgm),
                phase_margin_deg=float(pms[j]) if j is not None else math.nan,
                phase_margin_hz=float(gcs[j]) if j is not None else math.nan,
                sensitivity_peak_db=float(20 * math.log10(S[k])), sensitivity_peak_hz=float(f[k]),
                closed_loop_stable=True, max_pole_radius=math.nan)
    if loop is None or (req is not None and _score(m, req) < 0):
        return m            # fails the requirements anyway: the poles (1/3 of the cost) are not needed
    r = float(np.max(np.abs(loop.closed_loop_poles())))
    m.closed_loop_stable, m.max_pole_radius = bool(r < 1.0), r
    return m


def response_margins(f: np.ndarray, L: np.ndarray) -> Margins:
    """The margins of a loop known only at the frequencies ``f`` (a measured one): crossings
    interpolated between them as :func:`_grid_margins` does; no closed-loop poles
    (``closed_loop_stable`` None)."""
    m = _grid_margins(None, f, L)
    m.closed_loop_stable = None
    return m


def _score(m: Margins, req: Requirements) -> float:
    """How far inside the requirements (the smallest normalised slack; < 0: outside)."""
    if not m.closed_loop_stable:
        return -1e9
    return min((m.gain_margin_db - req.gain_margin_db) / req.gain_margin_db,
               (-m.lower_gain_margin_db - req.gain_margin_db) / req.gain_margin_db,
               (m.phase_margin_deg - req.phase_margin_deg) / req.phase_margin_deg,
               (req.sensitivity_peak_db - m.sensitivity_peak_db) / req.sensitivity_peak_db)


def design(spec, controller: str, rate_hz: float, delay_fraction: float, *, crossover_hz: float | None = None,
           rules: Rules | None = None, plant: DiscretePlant | None = None) -> Design:
    """Design ``controller`` for ``spec`` at ``rate_hz`` with the command delay (module doc).

    The objective: the best rejection at the first RRO harmonic (|S| at the spindle
    frequency) among the structures that meet the requirements, each at the highest
    crossover at which it meets them (``crossover_hz``: at that crossover only)."""
    controller = controller.lower()
    if controller not in FAMILY:
        raise UserError(f"--controller {controller!r}: choose one of {', '.join(FAMILY)}")
    rules = rules or load_rules()
    plant = plant or DiscretePlant.from_spec(spec, rate_hz, delay_fraction)
    d = spec.design
    rho = rules.idcarc_pi_ratio if controller == "idcarc" else 0.0
    srch = _Search(plant, controller, rules, (d.J, d.B), rho, min(spec.spindle_hz, 0.25 * rate_hz),
                   find_doublets(spec, rules.doublet_separation))
    f_max = rules.crossover_max_fraction * rate_hz
    if crossover_hz is not None:
        if not rules.crossover_min_hz <= crossover_hz <= f_max:
            raise UserError(f"--crossover {crossover_hz:g} Hz: choose within {rules.crossover_min_hz:g} .. "
                            f"{f_max:.0f} Hz at {rate_hz:g} Hz ({rules.crossover_max_fraction:g} of the rate)")
        best = srch.best_at(crossover_hz)
    else:
        best = None
        for r_d in rules.pd_zero_ratios:
            for r_i in rules.integral_ratios:
                for r_lp in rules.lowpass_ratios:
                    hp = srch.highest_passing(r_d, r_i, r_lp, rules.crossover_min_hz, f_max)
                    if hp is None:
                        continue
                    key = -srch.rro_rejection_db(hp[1][0])
                    if best is None or key > best[0]:
                        best = (key, hp[1])
        best = (True,) + best[1] if best is not None else srch.best_at(rules.crossover_min_hz)
    if best is None:
        raise UserError(f"plant {spec.name!r}: no {controller} design reaches a crossover at {rate_hz:g} Hz "
                        "(the loop gain cannot be placed; check the plant's gain and units)")
    _, loop, structure, kp, _m = best
    params = design_params(controller, spec, loop.law, structure, kp, rho, rules, rate_hz)
    return Design(controller=controller, plant=spec.name, rate_hz=float(rate_hz), delay_fraction=float(delay_fraction),
                  structure=structure, law=loop.law, sections=tuple(loop.sections), margins=loop.margins(),
                  requirements=rules.req, loop=loop, params=params)


def design_params(controller: str, spec, law: Law, structure: dict, kp: float, rho: float, rules: Rules,
                  rate_hz: float) -> dict:
    """The gains-file keys of the design (``[adaptive]``, ``[idcarc]``, ``[msc]``)."""
    d = spec.design
    k1, w_i = structure["k1"], structure["integral_corner_rad_s"]
    if controller == "msc":
        w_n = rules.ptos_wn_ratio * 2 * math.pi * structure["crossover_target_hz"]
        return {"msc": {"alpha": rules.ptos_alpha, "accel_fraction": rules.ptos_accel_fraction, "w_n": w_n,
                        "k_s": kp, "k1": k1, "k_i": w_i, "switch_tracks": rules.switch_tracks,
                        "switch_velocity": rules.switch_tracks * spec.track_pitch_m * w_n,
                        "spring_tolerance": rules.spring_tolerance if d.K else 0.0}}
    g4 = kp * w_i
    phi1 = 0.717 * rules.seek_margin * spec.current_limit / d.J        # rms of y_d'' of a quintic seek
    g1 = rules.gamma1_rate * g4 / (phi1 * phi1)
    out = {"adaptive": {"k1": k1, "k_s": kp, "gamma": [g1, 0.0, rules.gamma3_over_gamma4 * g4, g4],
                        "theta0": [d.J, d.B, 0.0, 0.0]}}
    if controller == "idcarc":
        out["idcarc"] = {"k_s": kp, "k": rho * kp / g4}
    if controller == "dcarc":
        out["dcarc"] = {"k_s": kp}
    return out


# ----------------------------------------------------------------------------- a given set of gains
def law_from_gains(controller: str, gains, design_model) -> Law:
    """The linear law of an explicit gain set (AdaptiveGains or MscGains)."""
    if controller == "msc":
        return Law(kp=gains.k_s, gi=gains.k_s * gains.k1 * gains.k_i, k1=gains.k1, integral_on_p=False)
    g4 = gains.gamma[3]
    kd = (gains.k1 * gains.theta0[0] - gains.theta0[1]) if controller == "arc" else 0.0
    return Law(kp=gains.k_s + gains.k_pi * g4, gi=g4, k1=gains.k1, kd=kd)


def evaluate(spec, controller: str, rate_hz: float, delay_fraction: float, law: Law, sections,
             rules: Rules | None = None, plant: DiscretePlant | None = None, source: str = "",
             params: dict | None = None, structure: dict | None = None) -> Design:
    """Margins of a given law and chain (the gains-file path, and perturbed plants)."""
    rules = rules or load_rules()
    plant = plant or DiscretePlant.from_spec(spec, rate_hz, delay_fraction)
    loop = Loop(plant, law, sections)
    return Design(controller=controller, plant=spec.name, rate_hz=float(rate_hz),
                  delay_fraction=float(delay_fraction), structure=structure or {}, law=law,
                  sections=tuple(sections), margins=loop.margins(), requirements=rules.req, loop=loop,
                  source=source, params=params or {})


def pi_gain_limit(dsg: Design, *, notches: bool = True, rho_max: float = 1000.0) -> dict:
    """How far IDCARC's PI ratio rho = k Gamma4 / k_s can go from the design's, with k_s,
    Gamma4 and the chain held (``notches=False``: the notches removed, the rest of the
    chain kept): the largest rho at which the requirements still hold and the largest at
    which the closed loop is still stable (bisection upwards from the design's rho).
    nan when the design's own rho already fails."""
    g = dsg.params.get("idcarc", {})
    g4 = dsg.params.get("adaptive", {}).get("gamma", [0, 0, 0, 0])[3]
    k_s = g.get("k_s", dsg.law.kp)
    rho0 = g.get("k", 0.0) * g4 / k_s if k_s else 0.0
    law = dsg.law
    secs = tuple(s for s in dsg.sections if notches or s.kind != "notch")
    base = dsg.loop.with_(sections=secs)

    def m_of(rho):
        return base.with_(law=replace(law, kp=k_s * (1.0 + rho))).margins()

    def limit(ok):
        lo, hi = rho0, rho_max
        if not ok(m_of(lo)):
            return math.nan
        if ok(m_of(hi)):
            return math.inf
        for _ in range(40):
            mid = math.sqrt(max(lo, 1e-6) * hi) if hi > 10 * max(lo, 1e-6) else 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(m_of(mid)) else (lo, mid)
            if hi - lo < 1e-3 * max(hi, 1e-3):
                break
        return lo
    req = dsg.requirements
    return {"notches": notches, "rho_design": rho0, "rho_requirements": limit(lambda m: not m.failures(req)),
            "rho_stable": limit(lambda m: m.closed_loop_stable)}


# ----------------------------------------------------------------------------- PES prediction
def predict_pes(loop: Loop, spec, disturbance, n: int = 1 << 17) -> dict:
    """Track-following PES variance of the linear loop from the disturbance spectra [m^2].

    y_m = S (RRO + NRRO + n_s) + S G_f f_n, PES = -y_m (the target at 0). Stationary
    variances: RRO harmonics a_h^2/2 |S(h w_spindle)|^2; NRRO shaping filter N_i (unit
    white input, :func:`rt_plant.disturbance.nrro_filters`), sensor noise sigma_n^2 and
    force noise sigma_f^2 (held over the period, through Gamma(T)) integrated over the
    unit circle: var = (1/2 pi) int |S X|^2 d(theta), evaluated on n uniform points.
    """
    from rt_plant.disturbance import nrro_filters

    fs = loop.fs
    k = np.arange(n // 2 + 1)
    f = k * fs / n
    f[0] = 1e-9 * fs                                   # S(1) = 0: integrators in the loop
    z = loop.z(f)
    S = loop.S(f)
    w = np.full(f.shape, 2.0)
    w[0] = w[-1] = 1.0                                  # the full circle from the half

    def circ_mean(x2):
        return float(np.sum(w * x2) / n)

    parts = {}
    rro = 0.0
    for h in disturbance.rro:
        fh = h.harmonic * spec.spindle_hz
        if fh < 0.5 * fs:
            rro += 0.5 * h.amplitude_m ** 2 * float(np.abs(loop.S(np.array([fh]))[0]) ** 2)
    parts["rro"] = rro
    nr = 0.0
    for P11, P12, P21, P22, G1, G2, c1, c2 in nrro_filters(disturbance.nrro, loop.dt):
        a, b, c, d = z - P11, -P12, -P21, z - P22
        det = a * d - b * c
        N = (c1 * (d * G1 - b * G2) + c2 * (-c * G1 + a * G2)) / det
        nr += circ_mean(np.abs(S * N) ** 2)
    parts["nrro"] = nr
    parts["sensor_noise"] = disturbance.sensor_noise_m ** 2 * circ_mean(np.abs(S) ** 2)
    sf = getattr(disturbance, "force_noise_a", 0.0)
    parts["force_noise"] = sf * sf * circ_mean(np.abs(S * loop.plant.response_f(z)) ** 2) if sf else 0.0
    var = sum(parts.values())
    return {"variance_m2": var, "sigma_m": math.sqrt(var), "three_sigma_m": 3 * math.sqrt(var),
            "three_sigma_pct_track": 300 * math.sqrt(var) / spec.track_pitch_m,
            "parts_m2": parts}


# ----------------------------------------------------------------------------- cache
_CACHE: dict = {}


def _cache_dir() -> Path | None:
    """``designs/`` of the project's cache (:func:`hdd_core.cache.cache_dir`)."""
    from hdd_core.cache import cache_dir
    return cache_dir("designs")


def _key(spec, controller: str, rate_hz: float, delay_fraction: float, crossover_hz) -> str:
    """A digest of everything a design depends on: the plant, the arguments, the rules
    file and the code of the design layer itself."""
    import hashlib

    h = hashlib.sha256()
    for part in (repr(replace(spec, path="", extras={})), controller, repr(float(rate_hz)), repr(float(delay_fraction)),
                 repr(crossover_hz), DESIGN_FILE.read_text(), Path(__file__).read_text(),
                 (Path(__file__).parent / "filters.py").read_text(),
                 *((Path(__file__).parents[1] / "rt_plant" / f).read_text()
                   for f in ("linear.py", "discrete.py", "delay.py"))):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:32]


def _to_json(d: Design) -> dict:
    return {"law": dict(d.law.__dict__), "structure": d.structure, "params": d.params,
            "sections": [dict(s.__dict__) for s in d.sections]}


def _from_json(doc: dict, spec, controller, rate_hz, delay_fraction) -> Design:
    law = Law(**doc["law"])
    sections = tuple(Section(**s) for s in doc["sections"])
    return evaluate(spec, controller, rate_hz, delay_fraction, law, sections, source="designed",
                    params=doc["params"], structure=doc["structure"])


def cached_design(spec, controller: str, rate_hz: float, delay_fraction: float, crossover_hz=None) -> Design:
    """:func:`design`, memoised in this process and on disk (:func:`_cache_dir`): a design
    depends only on the plant, the arguments, ``design.toml`` and this code (the key), so
    the controller process, ``simulate`` and the tests share one search per plant."""
    import json
    import os

    key = _key(spec, controller.lower(), rate_hz, delay_fraction, crossover_hz)
    if key in _CACHE:
        return _CACHE[key]
    d = _cache_dir()
    path = d / f"{key}.json" if d is not None else None
    dsg = None
    if path is not None and path.exists():
        try:
            dsg = _from_json(json.loads(path.read_text()), spec, controller.lower(), rate_hz, delay_fraction)
        except (OSError, ValueError, TypeError, KeyError):
            dsg = None                                     # a stale or torn file: design again
    if dsg is None:
        dsg = design(spec, controller, rate_hz, delay_fraction, crossover_hz=crossover_hz)
        if path is not None:
            tmp = path.with_name(f".{key}.{os.getpid()}.tmp")
            try:
                tmp.write_text(json.dumps(_to_json(dsg)))
                os.replace(tmp, path)
            except OSError:
                pass
    _CACHE[key] = dsg
    return dsg


__all__ = ["DiscretePlant", "find_doublets", "Law", "Loop", "Margins", "Requirements", "Design", "design", "cached_design",
           "evaluate", "law_from_gains", "predict_pes", "pi_gain_limit", "load_rules", "response_margins", "Table"]
