"""Frequency responses of a plant: comprehensive, simple design model, ZOH-discretised.

Used by ``hdd-hil frf``. The comprehensive and discretised responses include the plant's
input delay (e^{-s d}; z^-n and the fractional part in the discrete model). Phases are
unwrapped along a fixed dense grid (:func:`unwrapped_phase_deg`), so that the phase at a
frequency does not depend on which other frequencies were asked.
"""
from __future__ import annotations

import math

import numpy as np

from .plant import Plant
from .spec import PlantSpec


def log_grid(f_lo: float, f_hi: float, n: int = 400) -> np.ndarray:
    return np.logspace(np.log10(f_lo), np.log10(f_hi), n)


def _db(g):
    return 20.0 * np.log10(np.abs(g))


#: the fixed unwrapping grid: POINTS_PER_DECADE log-spaced points from F_ANCHOR_HZ up, and
#: dense points across every lightly damped mode (its own and its folded frequency)
F_ANCHOR_HZ = 0.01
POINTS_PER_DECADE = 1000


def _deg(g):
    ph = np.degrees(np.unwrap(np.angle(g)))
    # anchor the lowest frequency in (-270, 90] deg: a double integrator sits exactly on the
    # +/-180 branch cut and would otherwise read +180, 360 deg away from 1/(J s^2 + B s)
    if ph.size:
        ph -= 360.0 * np.ceil((ph[0] - 90.0) / 360.0)
    return ph


def unwrap_grid(spec: PlantSpec, f_top: float, rate_hz: float | None = None) -> np.ndarray:
    """The unwrapping grid up to ``f_top``: the points of a fixed sequence (the log grid
    from F_ANCHOR_HZ, the modes' dense points), so that the grid below a frequency is the
    same whatever ``f_top`` is."""
    top = math.log10(max(f_top, F_ANCHOR_HZ) / F_ANCHOR_HZ)
    g = [F_ANCHOR_HZ * 10.0 ** (np.arange(0, math.floor(top * POINTS_PER_DECADE) + 2) / POINTS_PER_DECADE)]
    modes = []
    for b in spec.blocks:
        if b.alpha0 > 0 and b.alpha1 * b.alpha1 < 4 * b.alpha0:
            fm = math.sqrt(b.alpha0) / (2 * math.pi)
            zeta = b.alpha1 / (2 * math.sqrt(b.alpha0))
            modes.append((fm, zeta))
            if rate_hz:
                fa = abs(fm - round(fm / rate_hz) * rate_hz)
                if fa > 0:
                    modes.append((fa, zeta))
    for fm, zeta in modes:
        g.append(fm * (1.0 + np.linspace(-30, 30, 241) * max(zeta, 1e-4)))
    f = np.unique(np.concatenate(g))
    return f[(f > 0) & (f <= f_top * (1.0 + 1e-12))]


def unwrapped_phase_deg(response, f_hz, grid) -> np.ndarray:
    """Phase [deg] of ``response(f)`` at ``f_hz``, unwrapped along ``grid`` (anchored at its
    lowest point in (-270, 90]) and carried from the grid point next to each frequency by
    the wrapped difference: the same answer at a frequency whatever else is asked."""
    f_hz = np.asarray(f_hz, float)
    g = response(grid)
    ph_grid = _deg(g)
    j = np.clip(np.searchsorted(grid, f_hz, side="right") - 1, 0, len(grid) - 1)
    h = response(f_hz)
    return ph_grid[j] + np.degrees(np.angle(h / g[j]))


def frf_table(spec: PlantSpec, rate_hz: float, freqs_hz=None) -> dict:
    """The ``hdd-hil frf --json`` document (keys documented in docs/cli.md)."""
    f = np.sort(np.asarray(freqs_hz if freqs_hz is not None else log_grid(10.0, 0.5 * rate_hz), float))
    if np.any(f <= 0):
        raise ValueError("frequencies must be > 0")
    plant = Plant(spec, 1.0 / rate_hz)
    grid = unwrap_grid(spec, float(f.max()) if f.size else 1.0, rate_hz)
    responses = {"": lambda x: spec.response(x, with_delay=True),
                 "simple_": lambda x: spec.design.response(2j * np.pi * np.asarray(x, float)),
                 "discrete_": plant.discrete_response}
    cols = {}
    for key, fun in responses.items():
        cols[key] = (_db(fun(f)), unwrapped_phase_deg(fun, f, grid))
    pts = []
    for i, fi in enumerate(f):
        p = {"freq_hz": float(fi)}
        for key, (mag, ph) in cols.items():
            p[f"{key}mag_db"] = float(mag[i])
            p[f"{key}phase_deg"] = float(ph[i])
        pts.append(p)
    return {"plant": spec.name, "sample_rate_hz": float(rate_hz), "input_delay_s": spec.input_delay_s,
            "points": pts, "units": {"input": "A", "output": "m", "mag": "dB re 1 m/A", "phase": "deg"}}


def features(spec: PlantSpec) -> dict:
    """Resonances and right-half-plane zeros, for the text report."""
    modes = [{"index": i, "label": b.label, "freq_hz": float(np.sqrt(b.alpha0) / 2 / np.pi),
              "zeta": float(b.alpha1 / (2 * np.sqrt(b.alpha0)))} for i, b in enumerate(spec.blocks) if b.alpha0 > 0]
    rhp = [z for z in spec.zeros if z.real > 0]
    return {"modes": modes, "rhp_zeros": [(z.real, z.imag) for z in rhp],
            "gain": spec.gain, "form": spec.form,
            "pivot": "rigid body" if spec.has_rigid_body else "pivot spring"}


def bode_plot(doc: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = np.array([p["freq_hz"] for p in doc["points"]])
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for key, style, label in (("", "-", "comprehensive model"),
                              ("simple_", "-.", "simple model 1/(J s^2 + B s + K)"),
                              ("discrete_", ":", f"ZOH-discretised at {doc['sample_rate_hz']:.0f} Hz")):
        a1.semilogx(f, [p[f"{key}mag_db"] for p in doc["points"]], style, label=label)
        a2.semilogx(f, [p[f"{key}phase_deg"] for p in doc["points"]], style, label=label)
    a1.set_ylabel("magnitude [dB re 1 m/A]")
    a2.set_ylabel("phase [deg]")
    a2.set_xlabel("frequency [Hz]")
    a1.set_title(f"Bode diagram: plant '{doc['plant']}' (cf. paper Fig. 2)")
    a1.grid(True, which="both", alpha=0.3)
    a2.grid(True, which="both", alpha=0.3)
    a1.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
