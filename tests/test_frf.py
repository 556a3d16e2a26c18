"""Frequency responses of the plant models (rt_plant.spec, rt_plant.linear, rt_plant.frf).

* the ZOH-discretised model against the exact sampled-data response of the continuous
  model (aliasing sum), for the paper plant and a modal plant, up to 0.4 x sample rate;
* the plain continuous-vs-discrete gap (hold delay + aliasing), reported and bounded loosely;
* the partial-fraction blocks against the direct zpk formula;
* simple vs comprehensive model below 200 Hz; the paper plant's features and the
  magnitudes of paper-notes.md;
* ``hdd-hil frf --json`` keys and ``--plot``.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rt_plant.frf import frf_table
from rt_plant.plant import Plant
from rt_plant.spec import load_plant

ROOT = Path(__file__).resolve().parents[1]
_SCRIPT = Path(sys.executable).parent / "hdd-hil"
HDD_HIL = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "hdd_hil.cli"]


@pytest.fixture(scope="module")
def paper():
    return load_plant("idcarc_paper")


@pytest.fixture(scope="module")
def modal():
    return load_plant("modal_example")


def db(x):
    return 20.0 * np.log10(np.abs(x))


def deg(x):
    return np.degrees(np.angle(x))


# ----------------------------------------------------------------------------- aliasing sum

def sampled_data_response(spec, f_hz, T, K=20000):
    """Exact frequency response of ZOH + G(s) + sampler, from the continuous model only.

    With a zero-order hold in front of G and an ideal sampler behind it,

        G_d(z) = (1 - z^-1) Z{ G(s)/s }.

    The z-transform of a sampled signal whose Laplace transform F(s) has relative degree
    >= 2 (so f(0+) = 0, no f(0+)/2 correction) is F*(s) = (1/T) sum_k F(s + j k w_s). On
    z = e^{j w T}, and because e^{-s_k T} = e^{-j w T} for s_k = j (w + k w_s),

        G_d(e^{j w T}) = sum_k G(s_k) (1 - e^{-s_k T}) / (s_k T).

    s = 0 limit: the ZOH factor (1 - e^{-sT})/(sT) -> 1 (evaluated as -expm1(-x)/x), so it
    is regular; the only singular factor is G itself, whose rigid-body double pole sits at
    s_k = 0, i.e. only at w = 0 with k = 0 -- where both the continuous and the sampled
    responses are infinite. For 0 < w <= w_s/2 no s_k is zero, so every term is finite.

    Convergence: |G(s_k)| ~ |k|^-r (r = relative degree: 3 for the paper plant, 2 for a
    modal plant) and the ZOH factor ~ 1/|k|, so the terms fall like |k|^-(r+1) and the
    tail beyond K like K^-r (<= 1/k^3 summed: tail ~ K^-2). Truncated at |k| <= K.
    """
    ws = 1.0 / T                      # in Hz
    k = np.arange(-K, K + 1, dtype=float)
    out = np.empty(len(f_hz), complex)
    for i, fi in enumerate(np.asarray(f_hz, float)):
        fk = fi + k * ws              # real frequencies; s_k = j 2 pi fk
        x = 2j * np.pi * fk * T       # s_k T
        zoh_factor = -np.expm1(-x) / x
        # sum smallest terms first (large |k| first) for accuracy
        terms = spec.response(fk) * zoh_factor
        order = np.argsort(-np.abs(k))
        out[i] = np.sum(terms[order])
    return out


def _grid(rate):
    """Frequencies up to 0.4 fs: a log grid plus a fine linear grid."""
    f = np.concatenate([np.logspace(1, np.log10(0.4 * rate), 40), np.linspace(50, 0.4 * rate, 60)])
    return np.unique(f)


CASES = [("idcarc_paper", None), ("idcarc_paper", 5_000.0), ("idcarc_paper", 50_000.0),
         ("modal_example", None), ("modal_example", 5_000.0)]


@pytest.mark.parametrize("name,rate", CASES)
def test_discrete_matches_exact_sampled_data_response(name, rate):
    spec = load_plant(name)
    rate = rate or spec.default_rate_hz
    T = 1.0 / rate
    f = _grid(rate)
    gd = Plant(spec, T).discrete_response(f)
    K = 20000 if rate == spec.default_rate_hz else 8000
    ref = sampled_data_response(spec, f, T, K)
    # tail check: the terms K/2 < |k| <= K bound the tail beyond K (it is ~1/3 of them)
    ref_half = sampled_data_response(spec, f, T, K // 2)
    tail = np.max(np.abs(ref - ref_half) / np.abs(ref))
    assert tail < 1e-7, f"aliasing sum not converged: {tail:.3g}"
    err_db = np.max(np.abs(db(gd / ref)))
    err_deg = np.max(np.abs(deg(gd / ref)))
    print(f"\n{name} @ {rate:.1f} Hz: ZOH vs exact sampled-data, up to 0.4 fs: "
          f"max {err_db:.3g} dB, {err_deg:.3g} deg (tail {tail:.2g})")
    assert err_db < 0.1 and err_deg < 1.0
    # the ZOH model is exact: what is left is rounding
    assert err_db < 1e-6 and err_deg < 1e-5


@pytest.mark.parametrize("name", ["idcarc_paper", "modal_example"])
def test_continuous_vs_discrete_gap(name):
    """The plain comparison with G(j w): hold delay (w T/2) and aliasing, reported.

    It cannot meet 0.1 dB / 1 deg up to 0.4 fs (that is why the test above compares with the
    exact sampled-data response); at low frequency it is the half-sample hold delay.
    """
    spec = load_plant(name)
    rate = spec.default_rate_hz
    T = 1.0 / rate
    f = _grid(rate)
    gd = Plant(spec, T).discrete_response(f)
    g = spec.response(f)
    ratio = gd / g
    gap_db, gap_deg = np.max(np.abs(db(ratio))), np.max(np.abs(deg(ratio)))
    hold = np.degrees(np.pi * f * T)              # w T / 2
    resid = deg(ratio * np.exp(1j * np.pi * f * T))  # gap with the hold delay removed
    print(f"\n{name} @ {rate:.1f} Hz: ZOH vs continuous G(jw), up to 0.4 fs: max {gap_db:.3g} dB, "
          f"{gap_deg:.3g} deg (hold delay alone {hold.max():.3g} deg); with the delay removed "
          f"max {np.max(np.abs(resid)):.3g} deg")
    assert gap_deg > 1.0 and gap_db > 0.1         # the naive comparison really fails
    low = f <= 0.1 * rate
    assert np.all(deg(ratio[low]) < 0)            # the hold lags
    # below 0.1 fs the gap is the half-sample hold delay plus a little aliasing
    assert np.max(np.abs(resid[low])) < 0.05
    assert np.max(np.abs(db(ratio[low]))) < 0.25
    assert np.max(np.abs(db(ratio[f <= 0.02 * rate]))) < 0.01


def test_blocks_equal_direct_zpk_formula(paper):
    """Partial fractions vs k prod(s - z)/prod(s - p): 1e-9 relative up to 25 kHz.

    25 kHz is the Nyquist frequency of the fastest servo rate (20 us). Above it the error
    grows slowly: the relative degree 3 of G is carried by the block numerators' n1 summing
    to 0, which they do to rounding (~1e-12 of max |n1|), leaving a tiny spurious 1/s^2.
    """
    def direct(f):
        s = 2j * np.pi * f
        g = np.full(s.shape, paper.gain, complex)
        for z in paper.zeros:
            g *= s - z
        for p in paper.poles:
            g /= s - p
        return g
    f = np.logspace(-1, np.log10(25_000.0), 4000)
    rel = np.abs(paper.response(f) / direct(f) - 1.0)
    f_hi = np.logspace(np.log10(25_000.0), 5, 200)
    rel_hi = np.abs(paper.response(f_hi) / direct(f_hi) - 1.0)
    print(f"\nblocks vs direct zpk: max rel {rel.max():.3g} (0.1 Hz .. 25 kHz), "
          f"{rel_hi.max():.3g} (25 .. 100 kHz)")
    assert rel.max() < 1e-9
    assert rel_hi.max() < 1e-8
    n1 = [b.n1 for b in paper.blocks]
    assert abs(sum(n1)) < 1e-10 * max(abs(v) for v in n1)


def test_modal_blocks_equal_modal_formula(modal):
    f = np.logspace(0, 5, 500)
    s = 2j * np.pi * f
    modes = [(0.0, 0.0, 1.0), (3100.0, 0.02, -0.12), (5200.0, 0.015, 0.2),
             (8800.0, 0.02, -0.35), (13500.0, 0.01, 0.1)]        # as in modal_example.toml
    direct = sum(1.0e6 * kap / (s * s + 2 * z * (2 * np.pi * fr) * s + (2 * np.pi * fr) ** 2)
                 for fr, z, kap in modes)
    assert np.max(np.abs(modal.response(f) / direct - 1.0)) < 1e-12
    assert modal.form == "modal" and len(modal.blocks) == 5


# ----------------------------------------------------------------------------- simple vs comprehensive

def test_simple_and_comprehensive_agree_below_200_hz(paper):
    """Within 0.5 dB below 200 Hz, except at the printed 70 Hz pole/zero pair.

    The identified model has the poles -22 +/- 439j (zeta 0.050) and zeros -20 +/- 440j
    (zeta 0.045). They nearly cancel, but not in damping: at the zero frequency the ratio is
    |num/den| ~ 40 w / 44 w, a dip of 20 log10(40/44) = -0.83 dB (the model's own, measured
    -0.91 dB at 70.7 Hz). Everywhere else below 200 Hz the two agree within 0.5 dB; in the
    60..85 Hz band within 1 dB and at the predicted depth.
    """
    f = np.linspace(1.0, 200.0, 4000)
    rel = db(paper.response(f) / paper.design.response(2j * np.pi * f))
    band = (f > 60) & (f < 85)
    print(f"\nsimple vs comprehensive below 200 Hz: max {np.max(np.abs(rel[~band])):.3f} dB outside "
          f"60-85 Hz, {rel[band].min():.3f} dB at {f[band][np.argmin(rel[band])]:.1f} Hz")
    assert np.max(np.abs(rel[~band])) < 0.5
    assert np.max(np.abs(rel[band])) < 1.0
    assert abs(rel[band].min() - 20 * math.log10(40 / 44)) < 0.15
    # the phases too: the simple model's lag is the rigid body's
    ph = np.abs(deg(paper.response(f) / paper.design.response(2j * np.pi * f)))
    assert np.max(ph[~band]) < 5.0


# ----------------------------------------------------------------------------- paper plant features

def test_paper_plant_has_22khz_mode_and_rhp_zeros(paper):
    modes = {}
    for b in paper.blocks:
        if b.alpha0 > 0:
            wn = math.sqrt(b.alpha0)
            modes[round(wn / 2 / math.pi, -1)] = b.alpha1 / (2 * wn)
    f22 = [f for f in modes if abs(f - 2200) < 30]
    assert len(f22) == 1 and abs(modes[f22[0]] - 0.005) < 0.0005
    assert {round(f / 100) for f in modes} >= {1, 22, 40, 90}
    rhp = [z for z in paper.zeros if z.real > 0]
    assert len(rhp) == 2 and rhp[0] == rhp[1].conjugate()
    assert abs(abs(rhp[0]) / 2 / math.pi - 6939) < 10
    # the blocks (what is stepped) carry those RHP zeros: G / G_minphase is all-pass
    # (|.| = 1) and loses 360 deg of phase across the zero pair
    f = np.logspace(2, 5, 3000)
    s = 2j * np.pi * f
    allpass = np.ones_like(s)
    for z in rhp:
        allpass *= (s - z) / (s + z.conjugate())
    mirror = paper.response(f) / allpass            # minimum-phase counterpart
    direct_min = np.full(s.shape, paper.gain, complex)
    for z in paper.zeros:
        direct_min *= s - (z if z.real <= 0 else -z.conjugate())
    for p in paper.poles:
        direct_min /= s - p
    assert np.max(np.abs(mirror / direct_min - 1)) < 1e-8
    lag = np.degrees(np.unwrap(np.angle(allpass)))
    assert abs(lag[-1] - lag[0] + 360) < 10


# paper-notes.md, "Facts checked against the printed poles and zeros": |G / G_rigid| in dB.
# Tolerance 0.3 dB, or half a unit of the last digit the notes print when that is coarser
# (they give +18, -36, +24 to the whole dB; measured +18.15, -35.72, +24.31).
PAPER_NOTES = [(100, -0.09, 0.3), (1000, 0.5, 0.3), (2200, 8.8, 0.3), (4000, 18.0, 0.5),
               (6900, -36.0, 0.5), (9000, 24.0, 0.5)]


@pytest.mark.parametrize("f_hz,expect_db,tol", PAPER_NOTES)
def test_paper_plant_relative_magnitude(paper, f_hz, expect_db, tol):
    rel = db(paper.response(f_hz) / paper.design.response(2j * np.pi * f_hz))
    assert abs(float(rel) - expect_db) < tol, f"{f_hz} Hz: {float(rel):.3f} dB, notes say {expect_db}"


def test_gain_rule_matches_rigid_body_at_300_hz(paper):
    s = 2j * np.pi * 300.0
    assert abs(abs(paper.response(300.0)) / abs(paper.design.response(s)) - 1) < 1e-12


# ----------------------------------------------------------------------------- frf table and CLI

def test_frf_table_values(paper):
    doc = frf_table(paper, 20_000.0, [100.0, 1000.0, 4000.0])
    assert [p["freq_hz"] for p in doc["points"]] == [100.0, 1000.0, 4000.0]
    g = paper.response([100.0, 1000.0, 4000.0])
    assert np.allclose([p["mag_db"] for p in doc["points"]], db(g), atol=1e-9)
    gd = Plant(paper, 1 / 20_000.0).discrete_response([100.0, 1000.0, 4000.0])
    assert np.allclose([p["discrete_mag_db"] for p in doc["points"]], db(gd), atol=1e-9)


def test_cli_frf_json_keys():
    r = subprocess.run(HDD_HIL + ["frf", "--plant", "idcarc_paper", "--json", "--freq", "100", "2200",
                                  "--rate", "20000"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert {"plant", "sample_rate_hz", "points"} <= set(doc)
    assert doc["plant"] == "idcarc_paper" and doc["sample_rate_hz"] == 20000.0
    keys = {"freq_hz", "mag_db", "phase_deg", "simple_mag_db", "simple_phase_deg",
            "discrete_mag_db", "discrete_phase_deg"}
    assert len(doc["points"]) == 2
    for p in doc["points"]:
        assert keys <= set(p)
        assert all(isinstance(p[k], float) and math.isfinite(p[k]) for k in keys)
    p22 = doc["points"][1]
    assert abs(p22["mag_db"] - p22["simple_mag_db"] - 8.8) < 0.3


def test_cli_frf_plot_writes_png(tmp_path):
    out = tmp_path / "bode.png"
    r = subprocess.run(HDD_HIL + ["frf", "--plant", "modal_example", "--plot", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert "modal_example" in r.stdout


@pytest.mark.parametrize("name", ["idcarc_paper", "modal_example"])
def test_frf_phases_on_one_branch(name):
    """Comprehensive, simple and discrete phases start near each other (no 360 deg offset),
    also for the modal plant whose pure 1/s^2 sits exactly on the +/-180 deg branch cut."""
    spec = load_plant(name)
    doc = frf_table(spec, spec.default_rate_hz)
    p0 = doc["points"][0]
    assert p0["freq_hz"] == 10.0
    assert -190.0 < p0["phase_deg"] < -165.0
    assert abs(p0["phase_deg"] - p0["simple_phase_deg"]) < 15.0
    assert abs(p0["phase_deg"] - p0["discrete_phase_deg"]) < 1.0
    # and the phase along the grid equals the principal angle of G up to whole turns
    f = np.array([p["freq_hz"] for p in doc["points"]])
    turns = (np.array([p["phase_deg"] for p in doc["points"]]) - deg(spec.response(f))) / 360.0
    assert np.max(np.abs(turns - np.round(turns))) < 1e-9
