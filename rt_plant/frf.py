"""Frequency responses of a plant: comprehensive, simple design model, ZOH-discretised.

Used by ``hdd-hil frf``. Phases are unwrapped along the (sorted) frequency grid.
"""
from __future__ import annotations

import numpy as np

from .plant import Plant
from .spec import PlantSpec


def log_grid(f_lo: float, f_hi: float, n: int = 400) -> np.ndarray:
    return np.logspace(np.log10(f_lo), np.log10(f_hi), n)


def _db(g):
    return 20.0 * np.log10(np.abs(g))


def _deg(g):
    ph = np.degrees(np.unwrap(np.angle(g)))
    # anchor the lowest frequency in (-270, 90] deg: a double integrator sits exactly on the
    # +/-180 branch cut and would otherwise read +180, 360 deg away from 1/(J s^2 + B s)
    if ph.size:
        ph -= 360.0 * np.ceil((ph[0] - 90.0) / 360.0)
    return ph


def frf_table(spec: PlantSpec, rate_hz: float, freqs_hz=None) -> dict:
    """The ``hdd-hil frf --json`` document (keys documented in docs/cli.md)."""
    f = np.sort(np.asarray(freqs_hz if freqs_hz is not None else log_grid(10.0, 0.5 * rate_hz), float))
    if np.any(f <= 0):
        raise ValueError("frequencies must be > 0")
    g = spec.response(f)
    gs = spec.design.response(2j * np.pi * f)
    gd = Plant(spec, 1.0 / rate_hz).discrete_response(f)
    pts = []
    for i, fi in enumerate(f):
        pts.append({"freq_hz": float(fi), "mag_db": float(_db(g)[i]), "phase_deg": float(_deg(g)[i]),
                    "simple_mag_db": float(_db(gs)[i]), "simple_phase_deg": float(_deg(gs)[i]),
                    "discrete_mag_db": float(_db(gd)[i]), "discrete_phase_deg": float(_deg(gd)[i])})
    return {"plant": spec.name, "sample_rate_hz": float(rate_hz), "points": pts,
            "units": {"input": "A", "output": "m", "mag": "dB re 1 m/A", "phase": "deg"}}


def features(spec: PlantSpec) -> dict:
    """Resonances and right-half-plane zeros, for the text report."""
    modes = [{"label": b.label, "freq_hz": float(np.sqrt(b.alpha0) / 2 / np.pi),
              "zeta": float(b.alpha1 / (2 * np.sqrt(b.alpha0)))} for b in spec.blocks if b.alpha0 > 0]
    rhp = [z for z in spec.zeros if z.real > 0]
    return {"modes": modes, "rhp_zeros": [(z.real, z.imag) for z in rhp],
            "gain": spec.gain, "form": spec.form}


def bode_plot(doc: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = np.array([p["freq_hz"] for p in doc["points"]])
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for key, style, label in (("", "-", "comprehensive model (10th order)"),
                              ("simple_", "-.", "simple model 1/(J s^2 + B s)"),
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
