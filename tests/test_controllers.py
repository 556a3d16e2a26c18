"""Controllers, projection, closed loops, the batched robust run and the study's outcome."""
from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hdd_core.config import Table
from rt_controller.arc import ARC, DCARC, IDCARC
from rt_controller.gains import controller_setup
from rt_controller.robust import robust_run, run_seeds
from hdd_scenario.scenario import load_scenario
from rt_controller.simulate import CONTROLLERS, run_closed_loop, summarize
from hdd_scenario.trajectory import SmartSeek
from rt_plant.spec import Block, Friction, Hysteresis


@pytest.fixture(scope="module")
def set1():
    return load_scenario("set1", duration_s=0.03)


def simple_plant(spec):
    """The design model 1/(J s^2 + B s) as a plant: no resonances, no friction."""
    d = spec.design
    return replace(spec, blocks=(Block(0.0, d.B / d.J, 1.0 / d.J, 0.0, "rigid body"),),
                   friction=Friction(), hysteresis=Hysteresis())


# ----------------------------------------------------------------------------- projection
@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(min_value=-1e-2, max_value=1e-2, allow_nan=False), min_size=5, max_size=60),
       st.sampled_from(["arc", "dcarc", "idcarc"]),
       st.floats(min_value=1.0, max_value=1e9))
def test_projection_keeps_estimates_in_bounds(ys, name, gain_boost):
    """Adversarial positions and huge adaptation rates: theta_hat never leaves [min, max]."""
    scn = load_scenario("set1")
    g = controller_setup(name, scn).gains
    g = replace(g, gamma=tuple(x * gain_boost + 1e-12 for x in g.gamma))
    cls = {"arc": ARC, "dcarc": DCARC, "idcarc": IDCARC}[name]
    d = scn.plant.design
    ctrl = cls(g, d, SmartSeek(2.6e-3, 2e-3), scn.dt, scn.plant.current_limit)
    for k, y in enumerate(ys):
        u = ctrl.step(y, k)
        assert abs(u) <= scn.plant.current_limit
        for i in range(4):
            assert d.theta_min[i] <= ctrl.theta_hat[i] <= d.theta_max[i]


def test_projection_stops_motion_out_of_bounds():
    """Eq. (7): an estimate at its bound with an outward push stays exactly at the bound."""
    scn = load_scenario("set1")
    d = scn.plant.design
    g = controller_setup("dcarc", scn).gains
    ctrl = DCARC(g, d, SmartSeek(2.6e-3, 2e-3), scn.dt, scn.plant.current_limit)
    ctrl.theta_hat[3] = d.theta_max[3]
    for k in range(5):                       # y far above y_d -> p > 0 -> Gamma4 * 1 * p > 0 pushes up
        ctrl.step(1e-3, k)
    assert ctrl.theta_hat[3] == d.theta_max[3]


# ----------------------------------------------------------------------------- closed loops
@pytest.mark.parametrize("name", CONTROLLERS)
def test_every_controller_settles_seek_on_simple_model(set1, name):
    scn = set1.with_plant(simple_plant(set1.plant))
    rec = run_closed_loop(scn, name)
    doc = summarize(scn, rec)
    assert doc["stable"]
    # within +/-10 % of the track pitch at the end of the run
    assert abs(rec.y_m[-1] - rec.target[-1]) < 0.1 * scn.plant.track_pitch_m
    if name != "msc":
        assert math.isfinite(doc["settle_time_s"]) and doc["settle_time_s"] < 0.02


@pytest.mark.parametrize("name", CONTROLLERS)
def test_every_controller_stable_on_comprehensive_plant(set1, name):
    scn = load_scenario("set1", duration_s=0.1)
    rec = run_closed_loop(scn, name)
    assert not rec.diverged
    e = np.abs(rec.e)
    # bounded and not growing: the last 10 ms are no worse than the 10 ms after the seek
    n10 = int(0.01 / scn.dt)
    assert e[-n10:].max() <= 2.0 * e[int(0.005 / scn.dt):int(0.005 / scn.dt) + n10].max() + 1e-7


def test_diverging_run_reported_unstable_not_crash():
    """A loop far past its stability limit is reported stable=false (a limit cycle bounded
    only by the amplifier, or a divergence), never a crash or a table of numbers."""
    scn = load_scenario("set1", duration_s=0.02)
    k_s = controller_setup("dcarc", scn).gains.k_s
    table = Table({"dcarc": {"k_s": 16 * k_s}}, Path("k16.toml"), "")   # far past the stability limit
    rec = run_closed_loop(scn, "dcarc", gains=table)
    doc = summarize(scn, rec)
    assert doc["stable"] is False and doc["verdict"] == "fail"
    assert any(w in doc["reason"] for w in ("limit cycle", "diverged", "oscillating", "growing")), doc["reason"]
    assert all(v != v for v in doc["indices"].values())   # NaN, never numbers of a diverged run
    json.dumps(doc, allow_nan=True)


def test_simulate_is_deterministic(set1):
    a = run_closed_loop(set1, "idcarc")
    b = run_closed_loop(set1, "idcarc")
    assert np.array_equal(a.y_m, b.y_m) and np.array_equal(a.u, b.u)
    c = run_closed_loop(set1, "idcarc", seed=99)
    assert not np.array_equal(a.y_m, c.y_m)


def test_clamp_is_counted():
    scn = load_scenario("set1", duration_s=0.005)
    scn = replace(scn, trajectory_table={**scn.trajectory_table, "seek_time_s": 4e-4})  # needs ~90 A
    rec = run_closed_loop(scn, "arc")
    assert rec.clamps > 0
    assert np.abs(rec.u).max() <= scn.plant.current_limit + 1e-12


# ----------------------------------------------------------------------------- batch = single
@pytest.mark.parametrize("name", CONTROLLERS)
def test_batched_robust_run_equals_simulate(name):
    scn = load_scenario("set2", duration_s=0.015)
    n = 6
    rec, params = robust_run(scn, name, n, seed=3)
    from rt_controller.robust import batch_indices
    bi = batch_indices(rec)
    seeds = run_seeds(scn, n)
    for j in (0, 3, 5):
        single = run_closed_loop(scn, name, params=params.select(j), seed=seeds[j])
        assert bool(rec.diverged[j]) == bool(single.diverged)
        np.testing.assert_allclose(rec.y_m[:, j], single.y_m, rtol=1e-9, atol=1e-18)
        doc = summarize(scn, single)
        for k, v in doc["indices"].items():
            assert bi[k][j] == pytest.approx(v, rel=1e-9, abs=1e-18)


def test_robust_plants_differ():
    scn = load_scenario("set2", duration_s=0.005)
    rec, params = robust_run(scn, "idcarc", 5, seed=1)
    assert len(set(np.round(params.alpha0[1], 3))) == 5
    assert np.ptp(rec.y_m[-1]) > 0


# ----------------------------------------------------------------------------- the study, as measured
@pytest.fixture(scope="module")
def study():
    from rt_controller.study import run_study
    docs, _ = run_study(("set1", "set2", "set3", "runout", "large-disturbance"), ("arc", "dcarc", "idcarc"))
    return docs


@pytest.fixture(scope="module")
def study_literal():
    from rt_controller.study import run_study
    docs, _ = run_study(("set1", "runout"), ("arc", "dcarc", "idcarc"), plant="idcarc_paper")
    return docs


def test_study_idcarc_not_orders_of_magnitude_better(study):
    """Paper: IDCARC errors 4-5 orders below ARC (Table II). Measured on the designed loops:
    the same order, IDCARC 10-25 % below ARC in L2[e] (README)."""
    for s in ("set1", "set2", "set3"):
        ratio = study[(s, "idcarc")]["indices"]["L2_e"] / study[(s, "arc")]["indices"]["L2_e"]
        assert 0.5 < ratio < 1.0, (s, ratio)


def test_study_idcarc_is_dcarc_in_track_following(study):
    """With both designed to the same loop, IDCARC's PI estimator is a share of the gain on
    p: IDCARC and DCARC agree within 5 % in every index of the sets (D11)."""
    for s in ("set1", "set2", "set3"):
        for k in ("e_M", "L2_e", "L2_u"):
            a, b = study[(s, "idcarc")]["indices"][k], study[(s, "dcarc")]["indices"][k]
            assert abs(a / b - 1) < 0.05, (s, k, a, b)


def test_study_large_disturbance_stays_stable_but_goes_off_track(study):
    """Paper: ARC becomes unstable for large disturbances. Measured: all three stay stable;
    the 5 mA step (0.5 g on the drive) throws each of them past half a track."""
    for c in ("arc", "dcarc", "idcarc"):
        d = study[("large-disturbance", c)]
        assert d["stable"] and d["verdict"] == "fail" and d["reason"].startswith("off track")


def test_study_runout_pes_within_ten_percent_track(study):
    """Sec. IV.E guideline: 3 sigma PES < 10 % of the track pitch, met by all three."""
    for c in ("arc", "dcarc", "idcarc"):
        p = study[("runout", c)]["pes"]
        assert p["three_sigma_pct_track"] < 10.0 and p["guideline_met"] is True


def test_study_literal_plant_friction_sticks_the_pivot(study_literal):
    """D9: on idcarc_paper A_f = 1e-5 A is 500x the force track following needs: the pivot
    sticks, the PES is the runout itself whatever the controller, and no seek settles."""
    pes = [study_literal[("runout", c)]["pes"]["three_sigma_um"] for c in ("arc", "dcarc", "idcarc")]
    assert max(pes) - min(pes) < 1e-6 * max(pes) and min(pes) > 0.3
    for c in ("arc", "dcarc", "idcarc"):
        assert study_literal[("set1", c)]["reason"].startswith("not settled")


# ----------------------------------------------------------------------------- CLI
def _cli(*args):
    return subprocess.run([sys.executable, "-m", "hdd_hil.cli", *args], capture_output=True, text=True)


def test_cli_simulate_json_keys():
    r = _cli("simulate", "--controller", "idcarc", "--scenario", "set1", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert {"controller", "scenario", "plant", "verdict", "stable", "reason", "diverged_at_s", "indices", "pes",
            "settle_time_s", "units", "design", "checks"} <= doc.keys()
    assert doc["verdict"] == "pass" and doc["design"]["meets_requirements"]
    r = _cli("simulate", "--controller", "idcarc", "--scenario", "set1", "--duration", "0.005", "--json")
    assert r.returncode == 4 and json.loads(r.stdout)["reason"].startswith("not settled")   # cut in the settle
    assert set(doc["indices"]) == {"L2_e", "e_M", "e_F", "L2_u", "L2_du", "c_u"}
    assert {"sigma_um", "three_sigma_um", "three_sigma_pct_track"} <= doc["pes"].keys()


@pytest.mark.parametrize("args,needle", [
    (("simulate", "--controller", "pid", "--scenario", "set1"), "--controller"),
    (("simulate", "--controller", "arc", "--scenario", "nope"), "scenario 'nope'"),
    (("simulate", "--controller", "arc", "--scenario", "set1", "--rate", "1000"), "5 kHz"),
    (("robust", "--controller", "arc", "--runs", "0"), "--runs"),
])
def test_cli_bad_input_one_line(args, needle):
    r = _cli(*args)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and needle in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_cli_robust_json():
    r = _cli("robust", "--controller", "dcarc", "--runs", "20", "--scenario", "set2", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["runs"] == 20 and 0.0 <= doc["fraction_stable"] <= 1.0
    p = doc["indices"]["L2_e"]
    assert p["p5"] <= p["p50"] <= p["p95"] <= p["max"]


def test_cli_compare_writes_report(tmp_path):
    r = _cli("compare", "--out-dir", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert "| e_M | set1 |" in r.stdout
    assert (tmp_path / "compare.md").exists()
    assert len(list(tmp_path.glob("fig*.png"))) >= 5
