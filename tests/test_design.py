"""The design layer: margins against python-control, notches against scipy.signal, the
predicted PES against simulation, every shipped loop within the requirements, and the
physical drive's scale."""
from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from dataclasses import replace

import numpy as np
import pytest

from rt_controller.design import DiscretePlant, Loop, predict_pes
from rt_controller.filters import CommandFilter, chain_response, lowpass, notch
from rt_controller.gains import controller_setup
from rt_controller.scenario import load_scenario
from rt_controller.simulate import CONTROLLERS, run_closed_loop, summarize
from rt_plant.spec import Friction, Hysteresis, load_plant

PLANTS = ("idcarc_drive", "idcarc_paper")


@pytest.fixture(scope="module")
def setups():
    out = {}
    for plant in PLANTS:
        scn = load_scenario("runout", plant=plant)
        for c in CONTROLLERS:
            out[(plant, c)] = controller_setup(c, scn)
    scn = load_scenario("runout", plant="idcarc_paper")
    out[("idcarc_paper", "idcarc", "paper-500hz")] = controller_setup("idcarc", scn, "paper-500hz")
    out[("idcarc_paper", "dcarc", "paper-500hz")] = controller_setup("dcarc", scn, "paper-500hz")
    return out


# ----------------------------------------------------------------------------- margins vs python-control
def _python_control_margins(loop: Loop):
    """python-control's margins of L(z): its own frequency response of the state-space
    model (control.frd) on a dense grid and its own crossing search. (Its polynomial method
    on this 20th-order discrete loop reports spurious crossings near 0 Hz: the transfer
    function's coefficients lose the loop to rounding; python-control warns of that itself.)"""
    import control

    A, B, C, D = loop.open_loop_statespace()
    sys_ = control.ss(A, B, C, D, loop.dt)
    omega = 2 * np.pi * np.logspace(0, np.log10(0.4999 / loop.dt), 20000)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm, pm, sm, wpc, wgc, wms = control.stability_margins(control.frd(sys_, omega), returnall=True)
    return (np.atleast_1d(gm), np.atleast_1d(pm), np.atleast_1d(wpc) / (2 * np.pi),
            np.atleast_1d(wgc) / (2 * np.pi), np.atleast_1d(sm))


@pytest.mark.parametrize("key", [(p, c) for p in PLANTS for c in CONTROLLERS]
                         + [("idcarc_paper", "idcarc", "paper-500hz"), ("idcarc_paper", "dcarc", "paper-500hz")])
def test_margins_equal_python_control(setups, key):
    """Our margins on the discrete L(z) equal python-control's stability_margins() on the
    same L(z) (its response of the state-space model, its crossing search) within
    0.1 dB / 0.5 deg."""
    dsg = setups[key].design
    m = dsg.margins
    gm, pm, wpc, wgc, sm = _python_control_margins(dsg.loop)
    # the gain margin: python-control lists every phase crossover; ours is the smallest upper one
    up = [20 * np.log10(g) for g in gm if np.isfinite(g) and g > 1]
    assert up, gm
    assert m.gain_margin_db == pytest.approx(min(up), abs=0.1)
    near = [w for g, w in zip(gm, wpc) if np.isfinite(g) and g > 0 and abs(20 * np.log10(g) - m.gain_margin_db) < 0.1]
    assert min(abs(w - m.gain_margin_hz) / w for w in near) < 1e-2     # its spline of the FRD moves flat crossings
    low = [20 * np.log10(g) for g in gm if np.isfinite(g) and 0 < g < 1]
    if low:
        assert m.lower_gain_margin_db == pytest.approx(max(low), abs=0.1)
    # the phase margin: the smallest over the gain crossovers of the angle from -1, python-control's
    # |PM| (its margin() takes "the smallest in the absolute sense"; issue 23: a crossing at +69 deg
    # of the stable paper-500hz IDCARC loop is 111 deg from -1, not a margin of -111 deg)
    pms = [abs(((p + 180) % 360) - 180) for p in pm if np.isfinite(p)]
    assert m.phase_margin_deg == pytest.approx(min(pms), abs=0.5)
    assert m.crossover_hz == pytest.approx(min(wgc), rel=2e-3)
    # the stability margin: min |1 + L| = 1 / |S|max
    assert -20 * np.log10(np.min(sm)) == pytest.approx(m.sensitivity_peak_db, abs=0.1)


# ----------------------------------------------------------------------------- every shipped loop
@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_every_shipped_loop_meets_the_requirements(setups, plant, controller):
    dsg = setups[(plant, controller)].design
    assert dsg.meets_requirements, dsg.failures
    m = dsg.margins
    assert m.gain_margin_db >= 6.0 and m.phase_margin_deg >= 30.0 and m.sensitivity_peak_db <= 6.0
    assert m.closed_loop_stable and m.max_pole_radius < 1.0
    assert 300.0 < m.crossover_hz < 2000.0
    assert any(s.kind == "notch" for s in dsg.sections) and any(s.kind == "lowpass" for s in dsg.sections)


def test_the_old_gains_are_below_the_requirements_and_refused(setups):
    """The gains shipped before the design layer: GM 1.5 dB (IDCARC), as the issue measured."""
    m = setups[("idcarc_paper", "idcarc", "paper-500hz")].design.margins
    assert m.gain_margin_db == pytest.approx(1.5, abs=0.1)
    with pytest.raises(Exception, match="gain margin"):
        setups[("idcarc_paper", "idcarc", "paper-500hz")].check()


@pytest.mark.parametrize("rate", [5000.0, 26400.0, 50000.0])
def test_design_at_other_rates(rate):
    scn = load_scenario("runout", rate_hz=rate)
    for c in ("dcarc", "msc"):
        dsg = controller_setup(c, scn).design
        assert dsg.meets_requirements, (rate, c, dsg.failures)
        doc = summarize(scn, run_closed_loop(scn, c, setup=controller_setup(c, scn)))
        assert doc["verdict"] == "pass", (rate, c, doc["reason"])


def test_closed_loop_poles_agree_with_simulation():
    """A loop the design calls unstable grows in simulation; one it calls stable does not."""
    unstable = controller_setup("dcarc", load_scenario("runout"), gains=None)
    from hdd_core.config import Table
    from pathlib import Path
    k_s = unstable.gains.k_s
    over = Table({"dcarc": {"k_s": 3.0 * k_s}}, Path("x3.toml"), "")
    scn = load_scenario("runout", duration_s=0.2)
    scn = scn.with_plant(replace(scn.plant, friction=Friction(), hysteresis=Hysteresis()), nominal=False)
    st = controller_setup("dcarc", scn, over)
    assert not st.design.margins.closed_loop_stable
    doc = summarize(scn, run_closed_loop(scn, "dcarc", setup=st))
    assert doc["verdict"] == "fail" and not doc["stable"]


# ----------------------------------------------------------------------------- notches vs scipy.signal
def test_full_notch_is_scipy_iirnotch():
    from scipy.signal import iirnotch

    fs, f0, bw = 19926.5, 2200.0, 440.0
    s = notch(f0, bw, -math.inf, fs)
    b, a = iirnotch(f0, f0 / bw, fs)
    np.testing.assert_allclose([s.b0, s.b1, s.b2], b, rtol=1e-12)
    np.testing.assert_allclose([1.0, s.a1, s.a2], a, rtol=1e-12)


@pytest.mark.parametrize("depth_db", [-6.0, -20.0, -40.0])
def test_notch_response_at_centre_and_edges(depth_db):
    from scipy.signal import sosfreqz

    fs, f0, bw = 19926.5, 4000.0, 1000.0
    s = notch(f0, bw, depth_db, fs)
    G = 10 ** (depth_db / 20)
    # the edges w1 < w0 < w2: w2 - w1 = bw, tan(w1/2) tan(w2/2) = tan^2(w0/2) (bilinear geometry)
    t0, db = math.tan(math.pi * f0 / fs) ** 2, 2 * math.pi * bw / fs
    from scipy.optimize import brentq
    w1 = brentq(lambda w: math.tan(w / 2) * math.tan((w + db) / 2) - t0, 1e-6, 2 * math.pi * f0 / fs)
    edges = np.array([w1, w1 + db]) * fs / (2 * math.pi)
    f = np.array([f0, *edges])
    _, h = sosfreqz([s.sos], worN=f, fs=fs)
    ours = chain_response([s], f, fs)
    np.testing.assert_allclose(ours, h, rtol=1e-10)
    assert abs(h[0]) == pytest.approx(G, rel=1e-9)                          # the centre: the depth
    np.testing.assert_allclose(np.abs(h[1:]) ** 2, (1 + G * G) / 2, rtol=1e-6)   # the edges: (1 + G^2)/2
    assert abs(chain_response([s], [1e-3], fs)[0]) == pytest.approx(1.0, abs=1e-9)


def test_stepped_filter_equals_scipy_sosfilt():
    """The chain as the controller steps it (floats, and a batch) is scipy's sosfilt."""
    from scipy.signal import sosfilt

    fs = 19926.5
    secs = [lowpass(5600.0, fs), notch(2200.0, 550.0, -10.0, fs), notch(4000.0, 1000.0, -12.0, fs)]
    x = np.random.default_rng(0).standard_normal(3000)
    ref = sosfilt(np.array([s.sos for s in secs]), x)
    f = CommandFilter(secs)
    y = np.array([f.step(float(v)) for v in x])
    np.testing.assert_allclose(y, ref, rtol=1e-10, atol=1e-12)
    fb = CommandFilter(secs, n_runs=4)
    X = np.stack([x, 2 * x, -x, 0 * x], axis=1)
    Y = np.array([fb.step(X[k]) for k in range(len(x))])
    np.testing.assert_allclose(Y[:, 1], 2 * ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Y[:, 0], y, rtol=0, atol=0)


def test_stepped_notch_attenuates_a_sinusoid_at_its_centre():
    fs, f0 = 19926.5, 2200.0
    s = notch(f0, 550.0, -20.0, fs)
    f = CommandFilter([s])
    k = np.arange(20000)
    y = np.array([f.step(math.sin(2 * math.pi * f0 * kk / fs)) for kk in k])
    amp = np.sqrt(2 * np.mean(y[-5000:] ** 2))
    assert amp == pytest.approx(0.1, rel=2e-3)


# ----------------------------------------------------------------------------- PES prediction
@pytest.mark.parametrize("controller", ["dcarc", "msc"])
def test_predicted_pes_variance_matches_simulation(controller):
    """Nonlinear terms off (no friction, no hysteresis, no saturation reached): the design's
    PES variance from the disturbance spectra equals the simulated one within 10 %."""
    scn0 = load_scenario("runout", duration_s=1.05)
    plant = replace(scn0.plant, friction=Friction(), hysteresis=Hysteresis())
    scn = scn0.with_plant(plant)
    st = controller_setup(controller, scn)
    pred = predict_pes(st.design.loop, plant, scn.disturbance)["variance_m2"]
    var = []
    for seed in range(4):
        rec = run_closed_loop(scn, controller, setup=st, seed=seed)
        pes = (rec.target - rec.y_m)[int(0.05 * scn.rate_hz):]
        var.append(np.var(pes))
    assert np.mean(var) == pytest.approx(pred, rel=0.10)


# ----------------------------------------------------------------------------- the physical drive
def test_physical_drive_scale():
    """D1: 1/J = 1e3 m/s^2 per A; 12 V / 8.516 ohm = 1.409 A; the 2600-track seek in about
    4.2 ms peaks within the supply including the back-EMF (K_T r_c/r_h = 6.5 V per m/s)."""
    spec = load_plant("idcarc_drive")
    assert 1.0 / spec.design.J == pytest.approx(1e3)
    assert spec.current_limit == pytest.approx(12.0 / 8.516, rel=1e-3)
    G300 = abs(spec.response([300.0])[0])
    assert G300 == pytest.approx(1.0 / abs(spec.design.J * (2j * math.pi * 300) ** 2
                                           + spec.design.B * 2j * math.pi * 300), rel=1e-9)
    scn = load_scenario("set1")
    traj = scn.trajectory()
    assert 4.0e-3 < traj.end_s < 4.4e-3
    t = np.linspace(0, traj.end_s, 2000)
    _, v, a = traj.sample(t)
    i = spec.design.J * a + spec.design.B * v
    volts = 8.516 * np.abs(i) + 20.0 * (0.015 / 0.046) * np.abs(v)
    assert volts.max() < 12.0
    assert np.abs(i).max() < spec.current_limit


def test_literal_plant_is_1000x_the_drive():
    a, b = load_plant("idcarc_paper"), load_plant("idcarc_drive")
    assert a.design.J / b.design.J == pytest.approx(1e-3)
    ra, rb = abs(a.response([1000.0])[0]), abs(b.response([1000.0])[0])
    assert ra / rb == pytest.approx(1e3, rel=1e-9)


# ----------------------------------------------------------------------------- CLI
def _cli(*args):
    return subprocess.run([sys.executable, "-m", "hdd_hil", *args], capture_output=True, text=True, timeout=300)


def test_cli_design_json_and_plot(tmp_path):
    png = tmp_path / "d.png"
    r = _cli("design", "--controller", "idcarc", "--json", "--plot", str(png))
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["meets_requirements"] is True and doc["failures"] == []
    assert {"crossover_hz", "gain_margin_db", "phase_margin_deg", "sensitivity_peak_db",
            "closed_loop_stable"} <= doc["margins"].keys()
    assert doc["rro_sensitivity"][0]["harmonic"] == 1 and doc["rro_sensitivity"][0]["S_db"] < -30
    assert doc["predicted_pes"]["three_sigma_pct_track"] < 10
    assert [p["notches"] for p in doc["pi_gain_limit"]] == [True, False]
    assert png.stat().st_size > 20_000


def test_cli_refuses_low_margin_unless_allowed():
    args = ("simulate", "--controller", "idcarc", "--scenario", "runout", "--plant", "idcarc_paper",
            "--gains", "paper-500hz", "--duration", "0.02")
    r = _cli(*args)
    assert r.returncode == 2 and "gain margin 1.47 dB < 6 dB" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    r = _cli(*args, "--allow-low-margin", "--json")
    assert r.returncode in (0, 4), r.stderr
    assert "below the required margins" in r.stderr
    assert json.loads(r.stdout)["design"]["meets_requirements"] is False


def test_cli_design_of_printed_paper_gains_is_unstable():
    r = _cli("design", "--plant", "idcarc_paper", "--controller", "dcarc", "--gains", "paper-printed", "--json")
    assert r.returncode == 4, r.stderr
    doc = json.loads(r.stdout)
    assert doc["margins"]["closed_loop_stable"] is False and doc["predicted_pes"] is None


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_state_space_and_frequency_response_agree(setups, controller):
    """The state-space model (closed-loop poles, python-control) is the same L(z) as the
    block-wise frequency response the margins use."""
    loop = setups[("idcarc_drive", controller)].design.loop
    A, B, C, D = loop.open_loop_statespace()
    f = np.array([5.0, 60.0, 271.0, 700.0, 2200.0, 9000.0])
    z = np.exp(2j * np.pi * f * loop.dt)
    ss = np.array([(C @ np.linalg.solve(zz * np.eye(A.shape[0]) - A, B))[0, 0] for zz in z])
    np.testing.assert_allclose(ss, loop.L(f), rtol=1e-6)


def test_lowpass_is_scipy_butter():
    from scipy.signal import butter

    fs = 19926.5
    for fc in (300.0, 5600.0, 9000.0):
        s = lowpass(fc, fs)
        b0, b1, b2, a0, a1, a2 = butter(2, fc, fs=fs, output="sos")[0]
        np.testing.assert_allclose([s.b0, s.b1, s.b2, s.a1, s.a2], [b0 / a0, b1 / a0, b2 / a0, a1 / a0, a2 / a0],
                                   rtol=1e-12, atol=1e-15)


def test_the_disk_cache_returns_the_same_design(tmp_path, monkeypatch):
    """A design read back from the cache (another process's) is the one the search makes."""
    import rt_controller.design as dz

    monkeypatch.setenv("HDD_HIL_CACHE", str(tmp_path))
    monkeypatch.setattr(dz, "_CACHE", {})
    spec = load_plant("idcarc_drive")
    a = dz.cached_design(spec, "arc", 19926.5, 0.2)
    assert len(list((tmp_path / "designs").glob("*.json"))) == 1
    monkeypatch.setattr(dz, "_CACHE", {})
    b = dz.cached_design(spec, "arc", 19926.5, 0.2)
    assert b is not a and b.params == a.params and b.sections == a.sections and b.law == a.law
    assert b.margins.gain_margin_db == a.margins.gain_margin_db
    (tmp_path / "designs" / next((tmp_path / "designs").glob("*.json")).name).write_text("{torn")
    monkeypatch.setattr(dz, "_CACHE", {})
    c = dz.cached_design(spec, "arc", 19926.5, 0.2)
    assert c.params == a.params


def test_brentq_many_is_scipys_brentq_bit_for_bit():
    """hdd_core.roots.brentq_many (the margins' and the seek time's root finder, many brackets at
    once) returns scipy's brentq root for each bracket, or fails where brentq raises ValueError."""
    from scipy.optimize import brentq

    from hdd_core.roots import brentq_many

    def f(x):
        return math.sin(3.0 * x) + 0.2 * x * math.cos(x) + 0.05 * math.tanh(7.0 * (x - 1.3))

    rng = np.random.default_rng(0)
    a = np.sort(rng.uniform(-20, 20, 400))
    b = a + rng.uniform(0.05, 1.5, 400)
    xtol = 1e-9 * np.maximum(a, 1.0)
    got, ok = brentq_many(lambda x: [f(float(v)) for v in x], a, b, xtol, maxiter=200)
    n_ok = 0
    for i in range(len(a)):
        try:
            want = brentq(f, a[i], b[i], xtol=xtol[i], maxiter=200)
        except ValueError:
            assert not ok[i], i
            continue
        assert ok[i] and got[i] == want, i
        n_ok += 1
    assert 50 < n_ok < len(a)
    assert brentq_many(lambda x: [v - 1.0 for v in x], [1.0], [2.0], [1e-9])[0][0] == 1.0
