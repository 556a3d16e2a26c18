"""The known excitation of a loop measurement: what the plant adds to the current it applies.

A drive engineer measures a running loop by injecting a signal d at the plant input
(docs/measure.md):

    u_p[k] = u_c[k] + d[k]        u_c: the controller's command in force in period k,
                                   u_p: the current the plant applies

and reading the responses, with the project's u_c = -C y and L = F C G_d:

    S = u_p / d,    T = -u_c / d,    L = -u_c / u_p.

d is periodic (``period`` N samples, from sample ``start`` on, zero before), so that its
spectrum is exactly a set of DFT lines m f_s / N and every period of the response can be
averaged with the others.  Two kinds, one line set (:func:`lines`):

* ``multisine``: a sum of cosines at the lines, equal amplitudes, Schroeder's phases
  phi_i = -pi i (i - 1) / n_lines improved by clipping iterations (a low crest factor);
* ``sweep``: a logarithmic chirp from the lowest line to the highest once per period (a
  periodic sweep: every line of the band is excited, the low ones longer).

Both are scaled to ``rms`` amperes over a period. The amplitude may rise with frequency,
(m / ``corner``)^``tilt`` above the bin ``corner`` (flat below): a loop's command noise from
the sensor is -(T / G) n, so the coherence a line reaches goes as a^2 |G|^2, which falls as
f^-4 above crossover on a rigid body; ``tilt`` = 2 keeps the lines above the crossover
measurable (each adds about the same position error: |G S| a is flat there).  The lines are log-spaced DFT bins from
``lo`` to ``hi`` that avoid the spindle's harmonics (every ``sync`` bins: N is a whole number
of revolutions when the plant's sectors allow it, so the repeatable runout falls on bins no
line uses and averaging cannot remove it from none).

A spec string carries all of it, the same in the measuring command and the plant process
(``python -m rt_plant --excite SPEC``), e.g.
``multisine:rms=0.0008:period=1980:start=1980:lo=2:hi=989:count=160:sync=6``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hdd_core.errors import UserError

KINDS = ("multisine", "sweep")
#: clipping iterations on the multisine's phases after Schroeder's (Van der Ouderaa et al. 1988):
#: log-spaced lines leave Schroeder's crest factor (peak / rms) at about 4; these, clipping at 0.7 of
#: the peak, bring it to 2.2 (the shipped 113 lines)
CREST_ITERATIONS = 100
_KEYS = {"rms": float, "period": int, "start": int, "lo": int, "hi": int, "count": int, "sync": float,
         "tilt": float, "corner": float}
_OPTIONAL = ("sync", "tilt", "corner")


def lines(period: int, lo: int, hi: int, count: int, sync: float = 0.0) -> np.ndarray:
    """``count`` DFT bins log-spaced over [lo, hi] (fewer where the low end is denser than
    the bins), none within one bin of a multiple of ``sync`` (0: no bin avoided), sorted."""
    cand = np.arange(max(1, lo), min(hi, period // 2 - 1 if period % 2 == 0 else period // 2) + 1)
    if sync > 0:
        near = np.abs(cand / sync - np.round(cand / sync)) * sync      # bins to the nearest harmonic
        cand = cand[near >= 1.0 - 1e-9]
    if cand.size == 0:
        return cand
    targets = np.geomspace(cand[0], cand[-1], max(1, count))
    idx = np.searchsorted(cand, targets)
    idx = np.clip(idx, 0, cand.size - 1)
    left = np.clip(idx - 1, 0, cand.size - 1)
    pick = np.where(np.abs(cand[left] - targets) <= np.abs(cand[idx] - targets), left, idx)
    return np.unique(cand[pick])


@dataclass(frozen=True)
class Excitation:
    """A periodic excitation (module doc); ``signal(n)`` is d[0..n-1]."""

    kind: str
    rms: float
    period: int
    start: int
    lo: int
    hi: int
    count: int
    sync: float = 0.0
    tilt: float = 0.0
    corner: float = 0.0

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"excitation kind {self.kind!r}: choose one of {', '.join(KINDS)}")
        if not (math.isfinite(self.rms) and self.rms >= 0):
            raise ValueError(f"excitation rms {self.rms!r}: expected a finite current >= 0 A")
        if not 8 <= self.period <= 10_000_000:
            raise ValueError(f"excitation period {self.period}: expected 8 .. 10000000 samples")
        if self.start < 0:
            raise ValueError(f"excitation start {self.start}: expected >= 0")
        if not 1 <= self.lo < self.hi < self.period / 2:
            raise ValueError(f"excitation lines {self.lo}..{self.hi}: expected 1 <= lo < hi < period / 2 "
                             f"= {self.period / 2:g}")
        if not 1 <= self.count <= self.period // 2:
            raise ValueError(f"excitation count {self.count}: expected 1 .. {self.period // 2}")
        if not (math.isfinite(self.sync) and self.sync >= 0):
            raise ValueError(f"excitation sync {self.sync!r}: expected >= 0 bins")
        if not (math.isfinite(self.tilt) and 0 <= self.tilt <= 4):
            raise ValueError(f"excitation tilt {self.tilt!r}: expected 0 .. 4")
        if not (math.isfinite(self.corner) and self.corner >= 0):
            raise ValueError(f"excitation corner {self.corner!r}: expected >= 0 bins")

    @property
    def lines(self) -> np.ndarray:
        return lines(self.period, self.lo, self.hi, self.count, self.sync)

    def spec(self) -> str:
        """The spec string (module doc) that :func:`parse` reads back to this excitation."""
        return (f"{self.kind}:rms={self.rms!r}:period={self.period}:start={self.start}:lo={self.lo}:hi={self.hi}"
                f":count={self.count}:sync={self.sync!r}:tilt={self.tilt!r}:corner={self.corner!r}")

    def weight(self, m) -> np.ndarray:
        """The relative amplitude at bin m: 1 up to ``corner``, (m / corner)^tilt above it."""
        m = np.asarray(m, float)
        return np.maximum(1.0, m / self.corner) ** self.tilt if self.tilt and self.corner else np.ones_like(m)

    def one_period(self) -> np.ndarray:
        """d over one period, n = 0 .. N-1, scaled to ``rms`` A."""
        N = self.period
        n = np.arange(N)
        m = self.lines
        if self.kind == "multisine":
            i = np.arange(1, m.size + 1)
            phi = -np.pi * i * (i - 1) / m.size                    # Schroeder
            w = self.weight(m)
            x = (w * np.cos(2 * np.pi * np.outer(n, m) / N + phi)).sum(axis=1)
            for _ in range(CREST_ITERATIONS):      # clip the peaks, keep the lines' amplitudes, new phases
                c = 0.7 * np.abs(x).max()
                X = np.fft.rfft(np.clip(x, -c, c))
                Y = np.zeros_like(X)
                Y[m] = w * X[m] / np.abs(X[m])
                x = np.fft.irfft(Y, N) * (N / 2)
        else:
            r = m[-1] / m[0]
            cycles = m[0] * (r ** (n / N) - 1.0) / math.log(r)      # instantaneous frequency m0 r^(n/N) / N
            x = np.sin(2 * np.pi * cycles) * self.weight(m[0] * r ** (n / N))
        rms = float(np.sqrt(np.mean(x * x)))
        return x * (self.rms / rms) if rms > 0 else x

    def signal(self, n: int) -> np.ndarray:
        """d[0..n-1]: zero before ``start``, then the period repeated."""
        d = np.zeros(int(n))
        if n > self.start:
            x = self.one_period()
            k = np.arange(self.start, n)
            d[self.start:] = x[(k - self.start) % self.period]
        return d

    def periods_in(self, n: int) -> int:
        """Whole periods of the excitation within n samples."""
        return max(0, (int(n) - self.start) // self.period)

    def describe(self) -> str:
        m = self.lines
        return (f"{self.kind}, {1e3 * self.rms:.3g} mA rms, {m.size} lines from bin {m[0]} to {m[-1]} of a "
                f"{self.period}-sample period, from sample {self.start}")


def parse(spec: str) -> Excitation:
    """An :class:`Excitation` from its spec string (module doc); :class:`UserError`, one line, otherwise."""
    kind, _, rest = str(spec).partition(":")
    vals: dict = {}
    for part in (p for p in rest.split(":") if p):
        key, eq, text = part.partition("=")
        if not eq or key not in _KEYS:
            raise UserError(f"--excite {spec!r}: {part!r}: expected KEY=VALUE with KEY one of {', '.join(_KEYS)}")
        try:
            vals[key] = _KEYS[key](text)
        except ValueError:
            raise UserError(f"--excite {spec!r}: {key}={text!r} is not a number") from None
    missing = [k for k in _KEYS if k not in vals and k not in _OPTIONAL]
    if missing:
        raise UserError(f"--excite {spec!r}: missing {', '.join(missing)}")
    try:
        return Excitation(kind=kind, **vals)
    except ValueError as exc:
        raise UserError(f"--excite {spec!r}: {exc}") from None
