"""The loop measured through the rig (issue 22, docs/measure.md).

* the excitation's bookkeeping: zero before its start, periodic, its spectrum exactly on its
  lines (none on the spindle's harmonics), the level asked, the spec string read back;
* the estimator on a known linear loop: L, S, T measured back to the analytic response;
* ``hdd-hil measure`` offline and in lockstep: the measurement equals the design layer's
  prediction (crossover within 3 %, GM 0.5 dB, PM 2 deg), the plant's recorded excitation is
  the one asked for, added once per period.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hdd_core.errors import UserError
from rt_controller import loopmeasure as lm
from rt_plant.excitation import Excitation, lines, parse


def _exc(kind="multisine", **kw):
    base = dict(kind=kind, rms=1e-3, period=400, start=150, lo=2, hi=190, count=30, sync=10.0)
    base.update(kw)
    return Excitation(**base)


# ----------------------------------------------------------------------------- bookkeeping
@pytest.mark.parametrize("kind", ["multisine", "sweep"])
def test_signal_zero_before_start_then_periodic_at_rms(kind):
    exc = _exc(kind)
    d = exc.signal(150 + 5 * 400 + 17)
    assert np.all(d[:150] == 0.0)
    one = exc.one_period()
    for p in range(5):
        assert np.array_equal(d[150 + p * 400:150 + (p + 1) * 400], one)
    assert np.array_equal(d[150 + 5 * 400:], one[:17])
    assert math.isclose(float(np.sqrt(np.mean(one ** 2))), 1e-3, rel_tol=1e-12)
    assert exc.periods_in(len(d)) == 5


def test_multisine_spectrum_only_on_its_lines_flat_and_low_crest():
    exc = _exc()
    m = exc.lines
    X = np.abs(np.fft.rfft(exc.one_period()))
    off = np.ones(X.size, bool)
    off[m] = False
    assert X[off].max() < 1e-12 * X[m].max()          # nothing between the lines
    assert np.ptp(X[m]) < 1e-9 * X[m].max()            # equal amplitudes (no tilt)
    x = exc.one_period()
    assert np.abs(x).max() / np.sqrt(np.mean(x * x)) < 3.0     # the crest factor after clipping iterations


def test_tilted_multisine_amplitudes_follow_the_weight():
    exc = _exc(tilt=2.0, corner=20.0)
    m = exc.lines
    X = np.abs(np.fft.rfft(exc.one_period()))[m]
    w = np.maximum(1.0, m / 20.0) ** 2
    assert np.allclose(X / X[0], w / w[0], rtol=1e-9)


def test_lines_log_spaced_and_never_on_a_spindle_harmonic():
    m = lines(1980, 2, 989, 160, sync=6.0)
    assert m.min() >= 2 and m.max() <= 989
    assert np.all(np.diff(m) > 0)
    assert np.all(np.abs(m / 6.0 - np.round(m / 6.0)) * 6.0 >= 1.0 - 1e-9)
    # log spacing: as many lines in the first decade above 10 bins as in the one above 100
    assert abs(np.count_nonzero((m >= 10) & (m < 100)) - np.count_nonzero((m >= 100) & (m < 1000))) < 25


def test_spec_round_trip_and_bad_specs_are_one_line():
    exc = _exc(tilt=2.0, corner=12.5)
    assert parse(exc.spec()) == exc
    for bad in ("multisine:rms=0.001", "chirp:rms=0.001:period=400:start=0:lo=2:hi=100:count=10",
                "multisine:rms=x:period=400:start=0:lo=2:hi=100:count=10",
                "multisine:rms=0.001:period=400:start=0:lo=2:hi=300:count=10",
                "multisine:rms=0.001:period=400:start=0:lo=2:hi=100:count=10:bogus=1"):
        with pytest.raises(UserError) as ei:
            parse(bad)
        assert "\n" not in str(ei.value) and "--excite" in str(ei.value)


# ----------------------------------------------------------------------------- the estimator
def _first_order_loop(exc, n, a=0.95, b=0.1, K=2.0, noise=0.0, seed=0):
    """y[k+1] = a y[k] + b u_p[k], u_c[k] = -K (y[k] + n[k]), u_p = u_c + d: L(z) = K b / (z - a)."""
    rng = np.random.default_rng(seed)
    d = exc.signal(n)
    u_c = np.zeros(n)
    y = 0.0
    for k in range(n):
        u_c[k] = -K * (y + noise * rng.standard_normal())
        y = a * y + b * (u_c[k] + d[k])
    return d, u_c


def _analytic(f_hz, rate, a=0.95, b=0.1, K=2.0):
    z = np.exp(2j * np.pi * f_hz / rate)
    L = K * b / (z - a)
    return L, 1 / (1 + L), L / (1 + L)


@pytest.mark.parametrize("kind", ["multisine", "sweep"])
def test_known_linear_loop_measured_back_to_its_analytic_response(kind):
    rate = 10_000.0
    exc = _exc(kind)
    d, u_c = _first_order_loop(exc, exc.start + 6 * exc.period)
    est = lm.estimate(exc, d, u_c, rate)
    assert est.periods == 5 and est.first == exc.start + exc.period      # the first period dropped
    L, S, T = _analytic(est.f_hz, rate)
    assert np.allclose(est.L, L, rtol=1e-9, atol=0)
    assert np.allclose(est.S, S, rtol=1e-9, atol=0)
    assert np.allclose(est.T, T, rtol=1e-9, atol=0)
    assert np.all(est.coherence_c > 1 - 1e-12) and np.all(est.used)


def test_noisy_loop_averages_to_the_response_and_its_margins():
    rate = 10_000.0
    exc = _exc(rms=0.05, lo=2, hi=199, count=60, sync=0.0)
    d, u_c = _first_order_loop(exc, exc.start + 41 * exc.period, noise=0.002, seed=3)
    est = lm.estimate(exc, d, u_c, rate)
    assert est.periods == 40
    L, S, _T = _analytic(est.f_hz, rate)
    u = est.used
    assert u.sum() > 40
    assert np.all(est.coherence_c < 1.0)            # the noise shows in the coherence
    assert np.median(np.abs(est.L[u] / L[u] - 1)) < 0.03
    mm = lm.margins_of(est.f_hz[u], est.L[u], est.S[u])
    ma = lm.margins_of(est.f_hz[u], L[u], S[u])
    assert abs(mm["crossover_hz"] / ma["crossover_hz"] - 1) < 0.03
    assert abs(mm["phase_margin_deg"] - ma["phase_margin_deg"]) < 2.0
    sd = lm.jackknife(est, u)
    assert 0 < sd["phase_margin_deg"] < 2.0


def test_a_bad_period_is_rejected_with_the_next_and_the_rest_still_exact():
    rate = 10_000.0
    exc = _exc()
    n = exc.start + 8 * exc.period
    d, u_c = _first_order_loop(exc, n)
    bad = np.zeros(n, bool)
    bad[exc.start + 3 * exc.period + 17] = True          # in analysed period 2 (the first period is the transient)
    keep = lm.rejected_periods(exc, n, bad)
    assert keep.tolist() == [True, True, False, False, True, True, True]
    u_c2 = u_c.copy()
    u_c2[exc.start + 3 * exc.period:exc.start + 5 * exc.period] += 0.3       # garbage where rejected
    est = lm.estimate(exc, d, u_c2, rate, keep)
    assert est.periods == 5 and est.total == 7
    L, _S, _T = _analytic(est.f_hz, rate)
    assert np.allclose(est.L, L, rtol=1e-9, atol=0)


def test_estimate_needs_two_periods():
    exc = _exc()
    d, u_c = _first_order_loop(exc, exc.start + 2 * exc.period + 10)
    with pytest.raises(ValueError):
        lm.estimate(exc, d, u_c, 10_000.0)


def test_agreement_against_the_tolerances():
    p = {"crossover_hz": 1000.0, "gain_margin_db": 7.0, "phase_margin_deg": 40.0, "sensitivity_peak_db": 5.0}
    m = {"crossover_hz": 1025.0, "gain_margin_db": 7.4, "phase_margin_deg": 38.5, "sensitivity_peak_db": 5.2}
    a = lm.agreement(m, p, "lockstep")
    assert a["within_tolerance"] and a["sensitivity_peak_db"]["within"] is None
    m["crossover_hz"] = 1040.0
    a = lm.agreement(m, p, "lockstep")
    assert not a["within_tolerance"] and a["crossover_hz"]["within"] is False
    assert lm.agreement(m, p, "realtime")["within_tolerance"]


def test_realtime_prediction_averages_the_plant_over_the_delays():
    from rt_controller.gains import controller_setup
    from hdd_scenario.scenario import load_scenario
    from rt_controller.tolerance import loop_with_delay

    scn = load_scenario("measure")
    loop = controller_setup("idcarc", scn).design.loop
    f = np.array([200.0, 1000.0, 3000.0])
    assert np.allclose(lm.predicted_L(loop, f), loop.L(f))
    one = lm.predicted_L(loop, f, [0.43], [1.0])
    assert np.allclose(one, loop_with_delay(loop, 0.43).L(f))
    two = lm.predicted_L(loop, f, [0.3, 0.5], [0.5, 0.5])
    G = 0.5 * (loop_with_delay(loop, 0.3).plant.response_u(loop.z(f))
               + loop_with_delay(loop, 0.5).plant.response_u(loop.z(f)))
    assert np.allclose(two, loop.controller(f) * G)


# ----------------------------------------------------------------------------- the command
def _figures_within(doc, tol):
    m, p = doc["measured"], doc["predicted"]
    assert abs(m["crossover_hz"] / p["crossover_hz"] - 1) <= tol["crossover_hz"], (m, p)
    assert abs(m["gain_margin_db"] - p["gain_margin_db"]) <= tol["gain_margin_db"], (m, p)
    assert abs(m["phase_margin_deg"] - p["phase_margin_deg"]) <= tol["phase_margin_deg"], (m, p)


@pytest.fixture(scope="module")
def offline_doc():
    from hdd_hil.cli_measure import measure

    doc, _st = measure(controller="idcarc", mode="offline")
    return doc


def test_measure_offline_equals_the_prediction(offline_doc):
    doc = offline_doc
    _figures_within(doc, lm.TOLERANCES["lockstep"])
    assert doc["pes"]["held"] and doc["agreement"]["within_tolerance"]
    assert doc["lines_used"] >= 20 and doc["excitation"]["periods_averaged"] == lm.PERIODS
    # the level: the PES during the measurement is the write-inhibit level the plan aimed at (15 %)
    assert 12.0 < doc["pes"]["three_sigma_pct"] < 16.0
    # the prediction is the designed loop's own margins (fixed delay)
    dsg = doc["designed_for"]["margins"]
    assert abs(doc["predicted"]["phase_margin_deg"] - dsg["phase_margin_deg"]) < 1.0


def test_measure_lockstep_through_the_rig_is_the_offline_measurement(offline_doc, tmp_path):
    """Two processes over the host-local bus, each command awaited: the plant's records give the
    offline run's figures exactly, and the plant added its excitation once per period."""
    import contextlib
    import io

    from hdd_hil.cli import main

    plot = tmp_path / "m.png"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["measure", "--controller", "idcarc", "--mode", "lockstep", "--json", "--plot", str(plot)])
    assert rc == 0
    doc = json.loads(buf.getvalue())
    assert set(doc["measured"]) == set(doc["predicted"]) >= set(lm.FIGURES)
    for k in lm.FIGURES:
        assert doc["measured"][k] == pytest.approx(offline_doc["measured"][k], rel=1e-9, abs=1e-9), k
        assert doc["predicted"][k] == pytest.approx(offline_doc["predicted"][k], rel=1e-12), k
    _figures_within(doc, lm.TOLERANCES["lockstep"])
    assert doc["agreement"]["within_tolerance"] and doc["pes"]["held"]
    assert doc["run"]["excitation_steps"] == doc["run"]["samples"]
    assert len(doc["points"]) == doc["excitation"]["lines"]
    assert plot.stat().st_size > 10_000


def test_bad_measure_options_are_one_line(capsys):
    from hdd_hil.cli import main

    assert main(["measure", "--controller", "idcarc", "--dut-cmd", "x"]) == 2
    assert main(["measure", "--controller", "external", "--mode", "offline"]) == 2
    assert main(["measure", "--controller", "external", "--dut-cmd", "/bin/true"]) == 2   # no --predict, no level
    assert main(["measure", "--controller", "idcarc", "--plot", "/nonexistent/dir/x.png"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all("Traceback" not in e for e in err)


# ----------------------------------------------------------------------------- designed for the rig's delay
def _run_cli(argv):
    import contextlib
    import io

    from hdd_hil.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(argv)
    return rc, buf.getvalue()


def test_design_for_a_delay_in_us():
    rc, out = _run_cli(["design", "--controller", "idcarc", "--delay-us", "21", "--json"])
    doc = json.loads(out)
    assert rc == 0 and doc["delay_fraction"] == 0.42          # 21 us x 19926.5 Hz, to 0.01 T
    assert doc["delay"]["measured"] == {"delay_us": 21.0, "source": "--delay-us"}
    assert _run_cli(["design", "--controller", "idcarc", "--delay-us", "60"])[0] == 2     # beyond a period


def test_design_for_the_delay_a_recorded_run_measured(tmp_path):
    """--timing-from a plant records file: the mean of its switch delays, to 0.01 T."""
    from bridge import rtnode
    from rt_controller import timing as tm

    n = 400
    src = np.arange(n)
    src[50] = -1                                    # one period held: no switch
    tau = np.where(np.arange(n) % 2 == 0, 0.40, 0.46)
    cols = {"applied_seq": src, "tau": tau}
    sch = tm.from_plant_records(cols, n)
    want = tm.switch_delays(sch).mean()
    assert want == pytest.approx(0.43, abs=1e-3)
    path = tmp_path / "plant.npz"
    rtnode.save_records(path, cols, {"n_run": n, "rate_hz": 19926.5})
    rc, out = _run_cli(["design", "--controller", "idcarc", "--timing-from", str(path), "--json"])
    doc = json.loads(out)
    assert rc == 0 and doc["delay_fraction"] == 0.43
    assert doc["delay"]["measured"]["switches"] == n - 1
    assert doc["delay"]["measured"]["held_share"] == pytest.approx(1 / n)


def test_a_scenario_designed_for_the_rig_delay(tmp_path, monkeypatch):
    from hdd_core import rigtiming
    from hdd_scenario.scenario import load_scenario

    monkeypatch.setenv("HDD_HIL_CACHE", str(tmp_path))
    scn_file = tmp_path / "rig.toml"
    text = (Path_of("measure")).read_text().replace("delay_fraction = 0.2 ", 'delay_fraction = "rig" ')
    scn_file.write_text(text)
    with pytest.raises(UserError, match="hdd-hil calibrate"):
        load_scenario(str(scn_file))
    rigtiming.save({"delay_us": 21.0, "measured": "2026-12-18T16:00:00", "source": "test"})
    scn = load_scenario(str(scn_file))
    assert scn.delay_fraction == 0.42 and scn.delay_source.startswith("rig: 21.0 us")
    assert load_scenario(str(scn_file), rate_hz=10_000.0).delay_fraction == 0.21      # a time, at the rate


def Path_of(name):
    from hdd_scenario.scenario import resolve_scenario_path
    return resolve_scenario_path(name)


def test_demo_records_by_default_and_names_the_commands(tmp_path):
    out_dir = tmp_path / "out"
    rc, out = _run_cli(["demo", "--mode", "lockstep", "--duration", "0.05", "--out-dir", str(out_dir)])
    assert rc == 0, out
    rrd = out_dir / "demo.rrd"
    assert rrd.stat().st_size > 10_000
    assert f"rerun {rrd}" in out and f"hdd-hil review {rrd}" in out
    rc, out = _run_cli(["demo", "--mode", "lockstep", "--duration", "0.05", "--out-dir", str(out_dir), "--no-record"])
    assert rc == 0 and "rerun " not in out
