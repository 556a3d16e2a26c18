"""A running loop measured from the plant's side, and the design layer's prediction beside it.

``hdd-hil measure`` (docs/measure.md). The plant adds a periodic excitation d to the current
it applies (:mod:`rt_plant.excitation`: u_p = u_c + d); from what the plant records per
period — d, the controller's command in force u_c as the plant received it, the position —
the loop is estimated at the excitation's lines, synchronously averaged over the periods
after the first (its transient) [#]_:

    D_p, U_p, U_c = DFT of period p of d, u_c + d, u_c at the lines (D_p: the same every period)
    S = mean U_p / D,    T = -mean U_c / D,    L = -mean U_c / mean U_p   (= T / S)
    coherence of x with d: gamma^2 = |mean_p X_p|^2 / mean_p |X_p|^2

(S = 1 / (1 + L), T = L / (1 + L) with L = F C G_d and u_c = -C y, the design layer's signs.)
Nothing of the controller is read: a controller process of any kind can be measured.

**The prediction** is the designed loop's L(z) = F C G_d at the same lines, with the plant
at the delay the run had: the scenario's fixed delay fraction offline and in lockstep; in real
time each command switches the input at its own arrival, so G_d varies from period to period,
and the averaged spectra converge to the loop of the *mean* plant (the arrival of period k is
independent of the signals: E[H(tau_k) u[k]] = E[H] E[u[k]]), i.e. the average of G_d(delay)
over the run's distribution of switch delays (:func:`predicted_L`). Its margins are read off the
same lines the same way as the measured ones (:func:`margins_of`), so the two compare like for
like; ``design`` is the design layer's own margins at the mean delay (its dense grid, its
closed-loop poles).

.. [#] The textbook estimator for periodic excitation (Pintelon & Schoukens, *System
   Identification: A Frequency Domain Approach*, ch. 2): averaging the spectra over periods
   removes the noise that is not synchronous with d; the runout that is (the spindle's
   harmonics) lies on bins the excitation leaves free (:func:`rt_plant.excitation.lines`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from rt_plant.excitation import Excitation

from . import timing as tm
from .design import Loop, predict_pes, response_margins
from .tolerance import loop_with_delay
from hdd_scenario.verdict import RULES as VERDICT

#: the figures a measurement and its prediction both carry (``measure --json``)
FIGURES = ("crossover_hz", "gain_margin_db", "phase_margin_deg", "sensitivity_peak_db")
#: agreement asked of a measurement with its prediction (issue 22): crossover relative, the rest
#: absolute; |S|max has no target and is reported beside them
TOLERANCES = {"lockstep": {"crossover_hz": 0.03, "gain_margin_db": 0.5, "phase_margin_deg": 2.0},
              "offline": {"crossover_hz": 0.03, "gain_margin_db": 0.5, "phase_margin_deg": 2.0},
              "realtime": {"crossover_hz": 0.10, "gain_margin_db": 1.5, "phase_margin_deg": 8.0}}
#: lines below this coherence (of u_c or of u_p with d) are left out of the measured margins
MIN_COHERENCE = 0.5
#: the width of the bins of switch delays the prediction averages over [periods]
DELAY_BIN = 0.01

# the measurement plan (:func:`plan`): what a drive engineer sets on the analyser
#: one period of the excitation lasts about this long (a whole number of revolutions: ~10 Hz lines)
PERIOD_S = 0.1
#: periods averaged (after one period of transient): 4 s at 19.9 kHz; the figures' scatter goes as
#: 1/sqrt(periods) (docs/measure.md: the jackknife spread is printed beside them)
PERIODS = 40
#: log-spaced lines from LOWEST_HZ to the last bin below Nyquist
LINES = 40
LOWEST_HZ = 20.0
#: the level: the predicted 3 sigma PES during the measurement (the plant's own disturbances and
#: the excitation's) is the write-inhibit level, 15 % of the pitch: the head stays within the
#: track's write window, the track is held. The excitation's share is never less than half of it.
PES_LIMIT = VERDICT.write_fault
#: the excitation's peak is kept below this share of the amplifier limit (the plant is linear there)
PEAK_SHARE = 0.25


@dataclass
class Estimate:
    """L, S, T (complex) at the excitation's lines, with coherences and the periods averaged."""

    f_hz: np.ndarray
    L: np.ndarray
    S: np.ndarray
    T: np.ndarray
    coherence_p: np.ndarray      # of u_p with d
    coherence_c: np.ndarray      # of u_c with d
    periods: int
    first: int                   # the first sample analysed
    Uc: np.ndarray | None = None     # (periods, lines): the command's spectrum per period
    D: np.ndarray | None = None      # d's (the same every period)
    total: int = 0                   # the analysable periods (``periods`` of them averaged)
    kept: np.ndarray | None = None   # (total,) which were averaged

    @property
    def used(self) -> np.ndarray:
        """The lines the margins are read from: both u_c and u_p cohere with d (at least
        MIN_COHERENCE). Far below crossover |S| is tens of dB down, u_p = S d drowns in the
        command's noise and L = -U_c / U_p is not measurable there."""
        return (self.coherence_c >= MIN_COHERENCE) & (self.coherence_p >= MIN_COHERENCE)

    def leave_one_out(self):
        """(L, S) with each period left out in turn (the jackknife's replicates), one row each."""
        P = self.periods
        uc = (self.Uc.sum(axis=0)[None, :] - self.Uc) / (P - 1)
        up = uc + self.D.mean(axis=0)[None, :]
        return -uc / up, up / self.D.mean(axis=0)[None, :]


def analysed_periods(exc: Excitation, n: int) -> tuple[int, int]:
    """(first sample, whole periods) analysed in a run of n samples: the first period of the
    excitation is its transient and is dropped."""
    first = exc.start + exc.period
    return first, max(0, (int(n) - first) // exc.period)


def estimate(exc: Excitation, d: np.ndarray, u_c: np.ndarray, rate_hz: float, keep=None) -> Estimate:
    """The loop from d and u_c (module doc); ``keep``: which of the analysable periods are
    averaged (None: all; :func:`rejected_periods`). ``ValueError`` with fewer than two."""
    d, u_c = np.asarray(d, float), np.asarray(u_c, float)
    n = min(len(d), len(u_c))
    first, total = analysed_periods(exc, n)
    keep = np.ones(total, bool) if keep is None else np.asarray(keep, bool)[:total]
    P = int(keep.sum())
    if P < 2:
        raise ValueError(f"{n} samples hold {P} analysable period(s) of the excitation ({total - P} rejected); "
                         "at least 2 are needed")
    N, m = exc.period, exc.lines
    sl = slice(first, first + total * N)

    def lines(x):
        return np.fft.rfft(x[sl].reshape(total, N)[keep], axis=1)[:, m]
    D, Uc = lines(d), lines(u_c)
    Up = Uc + D
    D0 = D.mean(axis=0)
    up, uc = Up.mean(axis=0), Uc.mean(axis=0)

    def coherence(X, mean):
        return np.abs(mean) ** 2 / np.maximum(np.mean(np.abs(X) ** 2, axis=0), 1e-300)
    return Estimate(f_hz=m * rate_hz / N, L=-uc / up, S=up / D0, T=-uc / D0, coherence_p=coherence(Up, up),
                    coherence_c=coherence(Uc, uc), periods=P, first=first, Uc=Uc, D=D, total=total, kept=keep)


#: this many periods in a row without a command applied is a stall of the rig (the loop open for
#: 0.25 ms at 19.9 kHz); single late or held periods are the real-time loop's own and stay in
STALL_PERIODS = 5


def held_runs(held: np.ndarray, length: int) -> np.ndarray:
    """The samples in runs of at least ``length`` consecutive True of ``held``."""
    h = np.asarray(held, bool)
    out = np.zeros(h.size, bool)
    if not h.any():
        return out
    edges = np.diff(np.concatenate(([0], h.astype(np.int8), [0])))
    for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
        if b - a >= length:
            out[a:b] = True
    return out


def rejected_periods(exc: Excitation, n: int, bad: np.ndarray) -> np.ndarray:
    """Which analysable periods to average: a period with a bad sample (``bad``: a stall of the
    rig, :data:`STALL_PERIODS`, or |PES| beyond the off-track level) is rejected with
    the period after it (the loop's recovery), as an analyser rejects an overloaded record."""
    first, total = analysed_periods(exc, n)
    b = np.asarray(bad, bool)[first:first + total * exc.period].reshape(total, exc.period).any(axis=1)
    rej = b.copy()
    rej[1:] |= b[:-1]
    return ~rej


def delay_histogram(delays: np.ndarray, width: float = DELAY_BIN) -> tuple[np.ndarray, np.ndarray]:
    """(bin centres, weights summing to 1) of the switch delays."""
    delays = np.asarray(delays, float)
    if delays.size == 0:
        raise ValueError("no switch of the plant's input recorded")
    b = np.floor(delays / width).astype(np.int64)
    uniq, counts = np.unique(b, return_counts=True)
    return (uniq + 0.5) * width, counts / counts.sum()


def predicted_L(loop: Loop, f_hz: np.ndarray, delays=None, weights=None) -> np.ndarray:
    """The designed loop's L at ``f_hz`` with the plant at ``delays`` [periods], averaged with
    ``weights`` (module doc; None: the loop's own delay)."""
    if delays is None:
        return loop.L(f_hz)
    z = loop.z(f_hz)
    G = sum(w * loop_with_delay(loop, float(dl)).plant.response_u(z) for dl, w in zip(delays, weights))
    return loop.controller(f_hz) * G


def margins_of(f_hz: np.ndarray, L: np.ndarray, S: np.ndarray) -> dict:
    """The four figures (:data:`FIGURES`) of a loop known at the lines ``f_hz``: crossings
    interpolated between lines (:func:`rt_controller.design.response_margins`), |S|max the
    largest |S| at a line; also where, and the lower gain margin."""
    if f_hz.size < 2:
        nan = math.nan
        return {k: nan for k in FIGURES} | {"gain_margin_hz": nan, "phase_margin_hz": nan,
                                           "sensitivity_peak_hz": nan, "lower_gain_margin_db": -math.inf}
    m = response_margins(f_hz, L)
    j = int(np.argmax(np.abs(S)))
    return {"crossover_hz": m.crossover_hz, "gain_margin_db": m.gain_margin_db, "phase_margin_deg": m.phase_margin_deg,
            "sensitivity_peak_db": float(20 * np.log10(np.abs(S[j]))), "gain_margin_hz": m.gain_margin_hz,
            "phase_margin_hz": m.phase_margin_hz, "sensitivity_peak_hz": float(f_hz[j]),
            "lower_gain_margin_db": m.lower_gain_margin_db}


def agreement(measured: dict, predicted: dict, mode: str) -> dict:
    """Measured minus predicted per figure, against the tolerance of ``mode``
    (:data:`TOLERANCES`; the crossover as a ratio)."""
    tol = TOLERANCES[mode]
    out, ok_all = {}, True
    for key in FIGURES:
        a, b = measured.get(key), predicted.get(key)
        fin = a is not None and b is not None and math.isfinite(a) and math.isfinite(b)
        diff = (a / b - 1.0 if key == "crossover_hz" else a - b) if fin else math.nan
        t = tol.get(key)
        ok = None if t is None else bool(fin and abs(diff) <= t)
        if ok is False:
            ok_all = False
        out[key] = {"difference": diff, "tolerance": t, "within": ok}
    out["within_tolerance"] = ok_all
    out["mode"] = mode
    return out


def excitation_pes_m(loop: Loop, exc: Excitation, rate_hz: float) -> float:
    """The 1-sigma position error d alone causes in the designed loop [m]: y = G_d S d, each DFT
    bin of one period of amplitude a_i contributing a_i^2 / 2 |G_d S|^2 (a multisine's energy is on
    its lines, a sweep's on every bin of its band)."""
    x = exc.one_period()
    X = np.fft.rfft(x)
    m = np.arange(1, X.size)             # every bin: a sweep has energy between the lines too
    m = m[np.abs(X[m]) > 1e-9 * np.abs(X).max()]
    a = 2.0 * np.abs(X[m]) / exc.period
    f = m * rate_hz / exc.period
    GS = loop.plant.response_u(loop.z(f)) * loop.S(f)
    return float(math.sqrt(np.sum(0.5 * a * a * np.abs(GS) ** 2)))


def jackknife(est: Estimate, used: np.ndarray) -> dict:
    """The standard error of each figure (:data:`FIGURES`) from the periods' scatter: the
    jackknife over the periods, sqrt((P - 1) / P sum (x_j - mean x)^2); the crossover's as a
    ratio (as :func:`agreement` compares it)."""
    Ls, Ss = est.leave_one_out()
    f = est.f_hz[used]
    reps = [margins_of(f, L[used], S[used]) for L, S in zip(Ls, Ss)]
    P = est.periods
    out = {}
    for key in FIGURES:
        x = np.array([r[key] for r in reps], float)
        x = x[np.isfinite(x)]
        sd = float(math.sqrt((P - 1) / P * np.sum((x - x.mean()) ** 2))) if x.size == P else math.nan
        out[key] = sd / x.mean() if key == "crossover_hz" and x.size == P else sd    # the crossover: relative
    return out


# ----------------------------------------------------------------------------- the plan
def noise_corner_hz(scn) -> float:
    """Where the plant's input-referred noise turns from the force noise (flat) to the sensor
    noise seen through the plant (sigma_n / |G|, rising as f^2 on a rigid body): |G(f)| =
    sigma_n / sigma_f on the design model 1 / (J s^2 + B s + K). The excitation's amplitude
    follows that shape (:class:`rt_plant.excitation.Excitation` ``tilt``, ``corner``), so every
    line reaches about the same coherence. nan: no sensor noise (flat), 0: no force noise."""
    dist, d = scn.disturbance, scn.nominal_plant.design
    sn, sf = dist.sensor_noise_m, dist.force_noise_a
    if sn <= 0:
        return math.nan
    if sf <= 0:
        return 0.0
    f = np.geomspace(1.0, 0.5 * scn.rate_hz, 4000)
    w = 2 * np.pi * f
    G = 1.0 / np.abs(d.K - d.J * w * w + 1j * d.B * w)
    below = np.nonzero(G <= sn / sf)[0]
    return float(f[below[0]]) if below.size else 0.5 * scn.rate_hz


def plan(scn, loop: Loop | None, kind: str = "multisine", rms: float | None = None, periods: int = PERIODS) -> dict:
    """The excitation for measuring ``loop`` in ``scn`` (the plant's rate, spindle, noise) and what
    it predicts: ``{"excitation", "n_steps", "pes": {...}, "level": how it was chosen}``.

    One period is a whole number of revolutions (about :data:`PERIOD_S`), ``LINES`` log-spaced
    lines from :data:`LOWEST_HZ` to the last bin below Nyquist avoid the spindle's harmonics, the
    amplitude rises as f^2 above the noise corner (:func:`noise_corner_hz`), one period of
    settling before it starts and one of transient after. ``rms`` None: the level that puts the
    predicted 3 sigma PES at :data:`PES_LIMIT` of the pitch (module doc), never a peak above
    :data:`PEAK_SHARE` of the amplifier limit."""
    spec, rate = scn.nominal_plant, scn.rate_hz
    spr = rate / spec.spindle_hz                       # samples per revolution
    revs = max(1, round(PERIOD_S * spec.spindle_hz))
    N = int(round(revs * spr))
    fc = noise_corner_hz(scn)
    tilt, corner = (0.0, 0.0) if math.isnan(fc) else (2.0, fc * N / rate)
    lo = max(1, int(round(LOWEST_HZ * N / rate)))
    exc = Excitation(kind, 1e-3, N, N, lo, (N - 1) // 2, LINES, N / spr, tilt, corner)
    if loop is None:            # no design to predict from: the level given, nothing predicted
        if rms is None:
            raise ValueError("plan: a level (rms) is needed without a loop")
        base = per_ma = math.nan
    else:
        base = predict_pes(loop, spec, scn.disturbance)["three_sigma_pct_track"]
        per_ma = 300 * excitation_pes_m(loop, exc, rate) / spec.track_pitch_m     # 3 sigma %, 1 mA rms
    lim = 100 * PES_LIMIT
    share = math.sqrt(max(lim * lim - base * base, 0.25 * lim * lim))
    how = "given"
    if rms is None:
        rms, how = 1e-3 * share / per_ma, f"the predicted 3σ PES at {lim:g} % of the pitch (the write-inhibit level)"
        peak = float(np.max(np.abs(replace(exc, rms=rms).one_period())))
        if peak > PEAK_SHARE * spec.current_limit:
            rms *= PEAK_SHARE * spec.current_limit / peak
            how = f"a peak of {PEAK_SHARE:g} x the amplifier limit"
    exc = replace(exc, rms=float(rms))
    exc_pct = per_ma * rms / 1e-3
    return {"excitation": exc, "n_steps": exc.start + (periods + 1) * N, "level": how,
            "noise_corner_hz": fc, "peak_a": float(np.max(np.abs(exc.one_period()))),
            "pes_predicted": {"plant_three_sigma_pct": base, "excitation_three_sigma_pct": exc_pct,
                              "three_sigma_pct": math.hypot(base, exc_pct)}}


# ----------------------------------------------------------------------------- the analysis
def analyse(exc: Excitation, *, d, u_c, y_m, target, loop: Loop | None, scn, mode: str, src=None, tau=None) -> dict:
    """The measurement (module doc) of one run from the plant's records: ``d`` (excitation), ``u_c``
    (the command in force), ``y_m``, ``target``; in real time ``src``, ``tau`` (what each period
    applied, and when: the delays the prediction is for). ``loop``: the designed loop the
    prediction is made from (None: the measurement alone). A JSON-ready document."""
    rate, pitch = scn.rate_hz, scn.plant.track_pitch_m
    n = min(len(d), len(u_c), len(y_m))
    err = np.abs(np.asarray(target)[:n] - np.asarray(y_m)[:n])
    bad = ~(err <= VERDICT.offtrack * pitch)
    if src is not None:         # a stall: the plant's input held (or the safe state) STALL_PERIODS in a row
        bad |= held_runs(np.asarray(src)[:n] < 0, STALL_PERIODS)
    keep = rejected_periods(exc, n, bad)
    est = estimate(exc, d[:n], u_c[:n], rate, keep)
    win = slice(est.first, est.first + est.total * exc.period)
    pes = (np.asarray(target) - np.asarray(y_m))[win]
    pes_doc = {"three_sigma_pct": float(300 * np.std(pes) / pitch), "max_pct": float(100 * np.max(np.abs(pes)) / pitch),
               "beyond_write_inhibit_share": float(np.mean(np.abs(pes) > VERDICT.write_fault * pitch)),
               "offtrack_samples": int(np.count_nonzero(np.abs(pes) > VERDICT.offtrack * pitch)),
               "samples": int(pes.size)}
    pes_doc["held"] = pes_doc["offtrack_samples"] == 0
    if mode == "realtime":       # the switch delays of the periods averaged
        idx = (est.first + np.flatnonzero(np.repeat(est.kept, exc.period)))
        sch = tm.Schedule(np.asarray(src)[idx], np.asarray(tau, float)[idx])
        delays = (idx[sch.src >= 0] - sch.src[sch.src >= 0]) + np.nan_to_num(sch.tau[sch.src >= 0], nan=0.0)
        delay = tm.delay_summary(delays, 1.0 / rate, idx.size)
        centres, weights = delay_histogram(delays)
        mean = delay["delay_periods"]
    else:
        delay = {"delay_periods": scn.delay_fraction, "delay_us": 1e6 * scn.delay_fraction / rate,
                 "fixed": True}
        centres = weights = None
        mean = scn.delay_fraction
    used = est.used
    measured = margins_of(est.f_hz[used], est.L[used], est.S[used])
    spread = jackknife(est, used) if used.sum() >= 2 else {k: math.nan for k in FIGURES}
    if loop is not None:
        Lp = predicted_L(loop, est.f_hz, centres, weights)
        Sp, Tp = 1.0 / (1.0 + Lp), Lp / (1.0 + Lp)
        predicted = margins_of(est.f_hz[used], Lp[used], Sp[used])
        dm = loop_with_delay(loop, mean).margins()
        design = {"crossover_hz": dm.crossover_hz, "gain_margin_db": dm.gain_margin_db,
                  "phase_margin_deg": dm.phase_margin_deg, "sensitivity_peak_db": dm.sensitivity_peak_db,
                  "closed_loop_stable": dm.closed_loop_stable, "delay_periods": mean}
        agree = agreement(measured, predicted, mode)
    else:                       # a controller with no design to predict it (an external one without --predict)
        Lp = Sp = Tp = np.full(est.f_hz.size, np.nan + 0j)
        predicted = design = agree = None
    spread_doc = {k: spread[k] for k in FIGURES}
    if agree is not None:
        for k in FIGURES:
            agree[k]["measurement_std"] = spread[k]

    def db(x):
        return float(20 * np.log10(np.abs(x)))

    def deg(x):
        return float(np.degrees(np.angle(x)))
    points = [{"freq_hz": float(f), "used": bool(u), "coherence": float(cc), "coherence_u_p": float(cp),
               "L_mag_db": db(L), "L_phase_deg": deg(L), "S_mag_db": db(S), "T_mag_db": db(T)}
              | ({"predicted_L_mag_db": db(lp), "predicted_L_phase_deg": deg(lp), "predicted_S_mag_db": db(sp),
                  "predicted_T_mag_db": db(tp)} if loop is not None else {})
              for f, u, cc, cp, L, S, T, lp, sp, tp in zip(est.f_hz, used, est.coherence_c, est.coherence_p, est.L,
                                                           est.S, est.T, Lp, Sp, Tp)]
    return {"mode": mode, "excitation": {"spec": exc.spec(), "description": exc.describe(), "kind": exc.kind,
                                         "rms_a": exc.rms, "lines": int(exc.lines.size), "period_samples": exc.period,
                                         "periods_averaged": est.periods, "periods_rejected": est.total - est.periods,
                                         "first_sample": est.first},
            "pes": pes_doc, "delay": delay, "measured": measured, "predicted": predicted, "design": design,
            "agreement": agree, "measurement_std": spread_doc, "lines_used": int(used.sum()), "points": points,
            "_estimate": est, "_predicted_L": Lp, "_delays": (centres, weights)}
