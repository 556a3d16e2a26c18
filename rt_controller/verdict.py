"""The verdict of a run, as a servo engineer gives it: stable, settled, on track - or why not.

A run passes only if every one of these holds (checked in this order; the first that fails
is the ``reason``):

1. **not diverged**: |e| <= ``diverge_m`` (10 mm, about the actuator's stroke) and finite
   at every sample (``diverged_at_s``: the first sample beyond);
2. **no limit cycle at the amplifier limit**: the command does not sit at the limit in
   more than half of the run's last quarter (a loop unstable in the small, bounded only
   by saturation);
3. **settled**: there is track following to judge (a run that ends before its seek does
   is not settled), and in every track-following window (after each seek; after the start-up
   revolutions of a hold) the PES = target - y_m enters the settle band
   (``settle_band`` x track pitch, 10 %) and stays there for ``settle_hold_s`` (1 ms):
   the point from which a drive would write. The settle time is from the seek's start.
   A window that never settles is judged further: growing (item 4) or, over a window of
   at least ``growth_min_s``, an RMS PES beyond the off-track level over its last half (a
   sustained oscillation) is unstable;
4. **not growing**: over the settled samples of the longest window, split into
   ``growth_windows`` equal windows, the RMS of the PES does not grow. Growing means all
   three: the last window's RMS exceeds ``growth_factor`` (2x) the first's, the
   least-squares slope of log RMS amounts to more than ``growth_factor`` across the
   windows, and the RMS rises steadily (Spearman rank correlation with time >=
   ``growth_rank``, 0.8), so that neither stationary noise nor a burst (a disturbance
   step, a beat) is called growth. Judged only over at least ``growth_min_s`` (50 ms,
   three revolutions at 3623 rpm): a shorter window cannot tell a slow transient (a
   70 Hz doublet's tail) from growth, and says so (``growth.judged`` false). Window RMS
   below ``growth_floor`` x the pitch (1 nm) count as that floor: a noiseless hold that
   picks up a little PES later has not grown;
5. **on track**: after settling, |PES| never exceeds ``offtrack`` x the track pitch (50 %:
   the head is over the neighbouring track). Samples beyond ``write_fault`` x the pitch
   (15 %, a drive's write-inhibit level) are counted, not failed.

PES statistics (3 sigma against the 10 % guideline) are computed over the settled
samples only; the settle time is reported on its own.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VerdictRules:
    diverge_m: float = 1e-2
    settle_band: float = 0.10
    settle_hold_s: float = 1e-3
    growth_windows: int = 8
    growth_factor: float = 2.0
    growth_rank: float = 0.8
    growth_min_s: float = 0.05
    growth_floor: float = 1e-3
    offtrack: float = 0.5
    write_fault: float = 0.15
    saturation_share: float = 0.5

    def describe(self) -> dict:
        return {"diverge_m": self.diverge_m, "settle_band_track": self.settle_band,
                "settle_hold_s": self.settle_hold_s, "growth_windows": self.growth_windows,
                "growth_factor": self.growth_factor, "growth_rank": self.growth_rank,
                "growth_min_s": self.growth_min_s, "offtrack_track": self.offtrack,
                "write_fault_track": self.write_fault}


RULES = VerdictRules()


def settle_index(pes: np.ndarray, band: float, hold: int) -> int:
    """First index from which |pes| <= band holds for ``hold`` samples; -1 if never.

    (A run inside the band from its first sample settles at 0. The window must leave room
    for the hold: a window shorter than ``hold`` that is inside the band throughout counts
    as settled at 0.)"""
    inside = np.abs(pes) <= band                     # nan -> False
    n = len(inside)
    if n == 0:
        return -1
    h = min(hold, n)
    c = np.concatenate(([0], np.cumsum(inside)))
    run = c[h:] - c[:-h]                             # inside-count over [i, i + h)
    ok = np.nonzero(run == h)[0]
    return int(ok[0]) if ok.size else -1


def growth_ratio(x: np.ndarray, windows: int, floor: float = 0.0) -> tuple[float, float, float]:
    """(last-window RMS / first-window RMS, fitted growth over the span, Spearman rank
    correlation of the window RMS with time) of ``x``; window RMS below ``floor`` count
    as ``floor`` (a quiet, noiseless stretch is not the start of a growth)."""
    n = len(x) // windows
    if n < 8:
        return math.nan, math.nan, math.nan
    w = np.asarray(x[: n * windows], float).reshape(windows, n)
    rms = np.sqrt(np.mean(w * w, axis=1))
    if not np.all(np.isfinite(rms)):
        return math.inf, math.inf, 1.0
    rms = np.maximum(rms, max(floor, 1e-300))
    lr = np.log(rms)
    t = np.arange(windows, dtype=float)
    slope = float(np.polyfit(t, lr, 1)[0])
    ranks = np.argsort(np.argsort(rms)).astype(float)
    rank = float(np.corrcoef(ranks, t)[0, 1])
    return float(rms[-1] / rms[0]), float(math.exp(slope * (windows - 1))), rank


def _growth_doc(x, dt: float, rules: VerdictRules, pitch: float) -> dict:
    last_first, fitted, rank = growth_ratio(x, rules.growth_windows, rules.growth_floor * pitch)
    return {"last_over_first": last_first, "fitted": fitted, "rank_correlation": rank,
            "judged": len(x) * dt >= rules.growth_min_s}


def _growing(x, dt: float, rules: VerdictRules, pitch: float):
    """(reason, growth doc) when ``x`` grows (module doc, item 4), else None."""
    g = _growth_doc(x, dt, rules, pitch)
    if (g["judged"] and g["last_over_first"] > rules.growth_factor and g["fitted"] > rules.growth_factor
            and g["rank_correlation"] >= rules.growth_rank):
        return (f"growing: the PES envelope grew {g['last_over_first']:.1f}x over the track-following window "
                f"({rules.growth_windows} windows, fitted {g['fitted']:.1f}x)"), g
    return None


def judge(*, e, pes, u, dt: float, i_max: float, pitch: float, windows: list[tuple[int, int]],
          seek_starts: list[float], diverged: bool, n_valid: int, rules: VerdictRules = RULES) -> dict:
    """The verdict document of one run (module doc).

    ``e`` (y_m - y_d), ``pes`` (target - y_m) and ``u`` are the run's samples (1-D);
    ``windows`` the track-following windows as sample index ranges [a, b); ``seek_starts``
    the start time of the seek before each window (for the settle time), or None for a
    window without a seek (a hold). Returns ``verdict`` ("pass" / "fail"), ``stable``,
    ``reason``, ``diverged_at_s``, ``settle_time_s``, ``settled`` (the settled samples as
    index ranges), ``growth``, ``offtrack_samples``, ``write_fault_samples``.
    """
    doc = {"verdict": "pass", "stable": True, "reason": "", "diverged_at_s": math.nan,
           "settle_time_s": math.nan, "settle_times_s": [],
           "growth": {"last_over_first": math.nan, "fitted": math.nan, "rank_correlation": math.nan,
                      "judged": False},
           "offtrack_samples": 0, "write_fault_samples": 0, "settled": [], "rules": rules.describe()}

    def fail(reason: str, unstable: bool) -> dict:
        doc["verdict"] = "fail"
        doc["reason"] = reason
        if unstable:
            doc["stable"] = False
        return doc

    if diverged:
        doc["diverged_at_s"] = float(n_valid * dt)
        return fail(f"diverged: |e| > {rules.diverge_m * 1e3:g} mm or non-finite at t = {n_valid * dt * 1e3:.2f} ms",
                    True)
    u = np.asarray(u, float)
    n = len(u)
    tail = np.abs(u[n - max(1, n // 4):]) >= 0.999 * i_max
    if tail.mean() > rules.saturation_share:
        return fail("limit cycle at the amplifier limit (the command saturated in "
                    f"{100 * tail.mean():.0f} % of the last quarter of the run)", True)
    pes = np.asarray(pes, float)
    hold = max(1, int(round(rules.settle_hold_s / dt)))
    band = rules.settle_band * pitch
    settled = []
    if not any(b > a for a, b in windows):       # nothing to judge is not a pass
        return fail(f"not settled: no track-following sample: the run ended at {n * dt * 1e3:.2f} ms, before the "
                    "seek (or the start-up revolutions of a hold) did", False)
    for (a, b), t_seek in zip(windows, seek_starts):
        if b - a <= 0:
            continue
        i = settle_index(pes[a:b], band, hold)
        if i < 0:
            grew = _growing(pes[a:b], dt, rules, pitch)
            if grew:
                doc["growth"] = grew[1]
                return fail(grew[0] + " (it never settled)", True)
            half = pes[(a + b) // 2:b]
            rms = float(np.sqrt(np.mean(half * half)))
            if (b - a) * dt >= rules.growth_min_s and not rms <= rules.offtrack * pitch:
                return fail(f"oscillating: never settled, the PES is {rms / pitch:.3g} tracks RMS over the last half of "
                            f"the track-following window at {a * dt * 1e3:.1f} ms (a sustained oscillation)", True)
            return fail(f"not settled: |PES| never stayed within {100 * rules.settle_band:g} % of the track "
                        f"pitch for {rules.settle_hold_s * 1e3:g} ms in the track-following window at "
                        f"{a * dt * 1e3:.1f} ms", False)
        if t_seek is not None:
            doc["settle_times_s"].append(float((a + i) * dt - t_seek))
        settled.append((a + i, b))
    doc["settled"] = settled
    if doc["settle_times_s"]:
        doc["settle_time_s"] = doc["settle_times_s"][0]
    if settled:
        a, b = max(settled, key=lambda w: w[1] - w[0])
        grew = _growing(pes[a:b], dt, rules, pitch)
        if grew:
            doc["growth"] = grew[1]
            return fail(grew[0], True)
        doc["growth"] = _growth_doc(pes[a:b], dt, rules, pitch)
        idx = np.concatenate([np.arange(a, b) for a, b in settled])
        ap = np.abs(pes[idx])
        doc["offtrack_samples"] = int(np.count_nonzero(ap > rules.offtrack * pitch))
        doc["write_fault_samples"] = int(np.count_nonzero(ap > rules.write_fault * pitch))
        if doc["offtrack_samples"]:
            worst = float(ap.max())
            return fail(f"off track: |PES| reached {100 * worst / pitch:.0f} % of the track pitch after settling "
                        f"({doc['offtrack_samples']} samples beyond {100 * rules.offtrack:g} %)", False)
    return doc


__all__ = ["VerdictRules", "RULES", "judge", "settle_index", "growth_ratio"]
