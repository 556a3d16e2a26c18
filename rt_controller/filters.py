"""Filters on the command: a chain of second-order sections, as every drive's servo has.

Each section is a digital biquad in the form of ``scipy.signal`` (``b0 b1 b2 1 a1 a2``),

    H(z) = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2),

stepped in transposed direct form II (two states per section, no allocation):

    y = b0 x + s1,     s1 <- b1 x - a1 y + s2,     s2 <- b2 x - a2 y.

The chain multiplies the sections: u_out(z) = prod_i H_i(z) u(z). It is generic over its
numeric state like the plant and the controllers (:mod:`hdd_core.ops`): ``x`` a float
(one loop, the real-time controller) or an array of shape (n_runs,) (a batch); the same
:meth:`CommandFilter.step` serves both.

Designs (the design layer, :mod:`rt_controller.design`, chooses the parameters):

* :func:`notch` - a second-order notch of finite depth in the parametric form of
  S. J. Orfanidis (*Introduction to Signal Processing*, 1996, Sec. 11.4; "Digital
  parametric equalizer design with prescribed Nyquist-frequency gain", JAES 1997), with
  reference gain G0 = 1, centre gain G (the depth, linear, 0 <= G < 1) and bandwidth
  Delta w measured at the level G_B^2 = (1 + G^2)/2::

      beta = tan(Delta w / 2),   w0 = 2 pi f0 / fs
      H(z) = [(1 + G beta) - 2 cos(w0) z^-1 + (1 - G beta) z^-2]
             / [(1 + beta) - 2 cos(w0) z^-1 + (1 - beta) z^-2]

  |H| = G exactly at f0, 1 at DC and Nyquist. For G = 0 it is exactly
  ``scipy.signal.iirnotch(f0, Q = f0 / Delta f, fs)`` (tested);
* :func:`doublet` - the inverse of a plant's low-frequency pole/zero doublet (a lightly
  damped mode whose zero pair lies next to it, such as the IDCARC plant's 70 Hz pair):
  zeros at the plant's poles p, p*, poles at its zeros q, q*, mapped by z = e^{sT}
  (matched pole-zero), unit gain at DC. Both pairs are stable, so the cancellation keeps
  the loop internally stable; a mismatch leaves a doublet smaller than the plant's;
* :func:`lowpass` - a second-order Butterworth low-pass, what ``scipy.signal.butter(2, fc,
  fs=fs, output="sos")`` computes (bilinear, pre-warped: a double zero at Nyquist; tested).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hdd_core.ops import ops_for


@dataclass(frozen=True)
class Section:
    """One biquad ``(b0, b1, b2, a1, a2)`` (a0 = 1) and what it is, for reports."""

    b0: float
    b1: float
    b2: float
    a1: float
    a2: float
    kind: str = ""          # "notch" | "lowpass"
    f_hz: float = 0.0       # centre / corner frequency
    width_hz: float = 0.0   # notch bandwidth (at the level (1 + G^2)/2)
    depth_db: float = 0.0   # notch depth (20 log10 G), or 0

    @property
    def sos(self) -> tuple[float, float, float, float, float, float]:
        """The row of ``scipy.signal``'s ``sos`` format."""
        return (self.b0, self.b1, self.b2, 1.0, self.a1, self.a2)

    def response(self, z: np.ndarray) -> np.ndarray:
        """H(z) at the complex points ``z``."""
        zi = 1.0 / np.asarray(z)
        return (self.b0 + zi * (self.b1 + zi * self.b2)) / (1.0 + zi * (self.a1 + zi * self.a2))

    def describe(self) -> str:
        if self.kind == "notch":
            return f"notch {self.f_hz:.0f} Hz, {self.depth_db:.1f} dB, {self.width_hz:.0f} Hz wide"
        if self.kind == "lowpass":
            return f"low-pass {self.f_hz:.0f} Hz (2nd-order Butterworth)"
        if self.kind == "doublet":
            return f"doublet inverse: the plant's {self.f_hz:.1f} Hz poles over its {self.width_hz:.1f} Hz zeros"
        return f"section {self.sos}"

    def as_dict(self) -> dict:
        return {"kind": self.kind, "f_hz": self.f_hz, "width_hz": self.width_hz, "depth_db": self.depth_db,
                "sos": list(self.sos)}


def notch(f0_hz: float, width_hz: float, depth_db: float, fs: float) -> Section:
    """A notch at ``f0_hz`` of ``depth_db`` (<= 0; ``-inf`` for a full notch), ``width_hz``
    wide at the level (1 + G^2)/2 (module doc, Orfanidis's parametric form)."""
    if not 0.0 < f0_hz < 0.5 * fs:
        raise ValueError(f"notch frequency {f0_hz:g} Hz must lie within (0, {0.5 * fs:g}) Hz")
    if not 0.0 < width_hz < 0.5 * fs:
        raise ValueError(f"notch width {width_hz:g} Hz must lie within (0, {0.5 * fs:g}) Hz")
    if depth_db > 0.0:
        raise ValueError(f"notch depth {depth_db:g} dB must be <= 0")
    G = 0.0 if depth_db == -math.inf else 10.0 ** (depth_db / 20.0)
    w0 = 2.0 * math.pi * f0_hz / fs
    beta = math.tan(math.pi * width_hz / fs)                  # tan(Delta w / 2)
    c = -2.0 * math.cos(w0)
    a0 = 1.0 + beta
    return Section(b0=(1.0 + G * beta) / a0, b1=c / a0, b2=(1.0 - G * beta) / a0,
                   a1=c / a0, a2=(1.0 - beta) / a0, kind="notch", f_hz=float(f0_hz),
                   width_hz=float(width_hz), depth_db=float(depth_db))


def doublet(pole: complex, zero: complex, fs: float) -> Section:
    """The inverse of the doublet (``pole``, ``zero``: the upper-half-plane roots, rad/s)."""
    T = 1.0 / fs
    zp, zz = np.exp(complex(pole) * T), np.exp(complex(zero) * T)
    b = np.real(np.poly([zp, np.conj(zp)]))
    a = np.real(np.poly([zz, np.conj(zz)]))
    b = b * (a.sum() / b.sum())                                  # unit DC gain
    return Section(b0=float(b[0]), b1=float(b[1]), b2=float(b[2]), a1=float(a[1]), a2=float(a[2]),
                   kind="doublet", f_hz=abs(complex(pole)) / (2 * math.pi),
                   width_hz=abs(complex(zero)) / (2 * math.pi))


def lowpass(fc_hz: float, fs: float) -> Section:
    """Second-order Butterworth low-pass at ``fc_hz``: the bilinear transform of
    1/(s^2 + sqrt(2) s + 1) pre-warped at fc, K = tan(pi fc/fs),

        H(z) = K^2 (1 + 2 z^-1 + z^-2) / [(1 + sqrt2 K + K^2) + 2 (K^2 - 1) z^-1 + (1 - sqrt2 K + K^2) z^-2]

    (what ``scipy.signal.butter(2, fc, fs=fs)`` computes, tested; written out because the
    design layer builds hundreds of them and scipy.signal costs 1.6 s to import)."""
    if not 0.0 < fc_hz < 0.5 * fs:
        raise ValueError(f"low-pass corner {fc_hz:g} Hz must lie within (0, {0.5 * fs:g}) Hz")
    K = math.tan(math.pi * fc_hz / fs)
    r2 = math.sqrt(2.0)
    a0 = 1.0 + r2 * K + K * K
    b0 = K * K / a0
    return Section(b0=b0, b1=2.0 * b0, b2=b0, a1=2.0 * (K * K - 1.0) / a0, a2=(1.0 - r2 * K + K * K) / a0,
                   kind="lowpass", f_hz=float(fc_hz))


def chain_response(sections, f_hz, fs: float) -> np.ndarray:
    """prod_i H_i(e^{j 2 pi f / fs}) of a chain (1 for an empty chain)."""
    z = np.exp(2j * np.pi * np.asarray(f_hz, float) / fs)
    h = np.ones_like(z)
    for s in sections:
        h = h * s.response(z)
    return h


def dc_group_delay_s(sections, fs: float) -> float:
    """The chain's group delay at low frequency, -d(phase)/d(omega) at 0 [s]."""
    if not sections:
        return 0.0
    f = np.array([1e-4, 2e-4]) * fs
    ph = np.unwrap(np.angle(chain_response(sections, f, fs)))
    return float(-(ph[1] - ph[0]) / (2.0 * math.pi * (f[1] - f[0])))


class CommandFilter:
    """The chain of :class:`Section` applied to the command, ``step(x) -> y``.

    ``n_runs=None``: plain floats (one loop); else state arrays of shape (n_runs,), the
    same code. An empty chain passes ``x`` through.
    """

    def __init__(self, sections=(), n_runs: int | None = None):
        self.sections = tuple(sections)
        self.n_runs = n_runs
        c = ops_for(n_runs).const
        self._coef = tuple((c(s.b0), c(s.b1), c(s.b2), c(s.a1), c(s.a2)) for s in self.sections)
        self.reset()

    def reset(self) -> None:
        z = 0.0 if self.n_runs is None else np.zeros(self.n_runs)
        self.s1 = [z + 0.0 for _ in self.sections]
        self.s2 = [z + 0.0 for _ in self.sections]

    def step(self, x):
        s1, s2 = self.s1, self.s2
        i = 0
        for b0, b1, b2, a1, a2 in self._coef:
            y = b0 * x + s1[i]                  # transposed direct form II
            s1[i] = b1 * x - a1 * y + s2[i]
            s2[i] = b2 * x - a2 * y
            x = y
            i += 1
        return x

    def __bool__(self) -> bool:
        return bool(self.sections)
