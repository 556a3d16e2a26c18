"""Bring your own drive (issue 12): plants of our own making (tests/plants/, chosen values,
not copies of published benchmark files) load, get designed controllers that meet the
margins and track, and are verified over explicit perturbation cases.

* ``pivot7_26k``: the track-following form (a pivot spring as the first mode, no rigid
  body) with six more modes, a 10 us input delay, at 26.4 kHz, position in um;
* ``modal16_50k``: a rigid body and 15 modes at 50.4 kHz;
* ``tracks_zpk``: the zpk form with the position in tracks, only the required keys and
  its disturbances (no spindle, sectors or [design]).
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hdd_core.errors import UserError
from rt_controller.design import find_doublets
from rt_controller.gains import controller_setup
from rt_controller.robust import load_perturbation, robust_run, robust_summary
from hdd_scenario.scenario import load_scenario
from rt_controller.simulate import CONTROLLERS, run_closed_loop, summarize
from rt_plant.delay import split_delay
from rt_plant.discrete import DiscretePlant, section_zeros
from rt_plant.frf import frf_table
from rt_plant.plant import Plant, PlantParams
from rt_plant.spec import load_plant

ROOT = Path(__file__).resolve().parents[1]
PLANTS = Path(__file__).parent / "plants"
_SCRIPT = Path(sys.executable).parent / "hdd-hil"
HDD_HIL = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "hdd_hil.cli"]
NAMES = ("pivot7_26k", "modal16_50k", "tracks_zpk")
RATES = {"pivot7_26k": 26_400.0, "modal16_50k": 50_400.0, "tracks_zpk": 24_000.0}


def path(name: str) -> Path:
    return PLANTS / f"{name}.toml"


def cli(*args, timeout=600):
    return subprocess.run(HDD_HIL + [str(a) for a in args], cwd=ROOT, text=True, capture_output=True,
                          timeout=timeout)


# ----------------------------------------------------------------------------- loading
def test_the_plants_load_as_written():
    p = load_plant(path("pivot7_26k"))
    assert not p.has_rigid_body and p.pivot_index == 0 and len(p.blocks) == 7
    assert p.input_delay_s == 1e-5 and p.default_rate_hz == 26_400.0
    assert p.design.fitted == ("J", "B", "K") and p.design.K > 0
    m = load_plant(path("modal16_50k"))
    assert m.has_rigid_body and len(m.blocks) == 16 and m.default_rate_hz == 50_400.0
    assert m.design.fitted == ("J", "B") and m.design.K == 0.0
    t = load_plant(path("tracks_zpk"))
    assert t.output_unit == "track" and t.spindle_rpm == 7200.0 and t.default_rate_hz == 24_000.0
    # the default bounds: J, B within a factor of 2, d_n within the current limit
    for s in (p, m, t):
        d = s.design
        assert d.theta_min[0] == pytest.approx(d.J / 2) and d.theta_max[0] == pytest.approx(2 * d.J)
        assert d.theta_min[3] == -s.current_limit and d.theta_max[3] == s.current_limit


def _modal_sum(name: str, f):
    """G(j 2 pi f) e^{-j 2 pi f d} straight from the file's numbers (SI: m/A)."""
    doc = tomllib.loads(path(name).read_text())
    unit = {"m": 1.0, "um": 1e-6}[doc["output_unit"]] / {"A": 1.0, "mA": 1e-3}[doc["input_unit"]]
    s = 2j * np.pi * np.asarray(f, float)
    g = sum(m["kappa"] / (s * s + 2 * m["zeta"] * 2 * np.pi * m["freq_hz"] * s + (2 * np.pi * m["freq_hz"]) ** 2)
            for m in doc["linear"]["modes"])
    return doc["linear"]["gain"] * unit * g * np.exp(-s * doc.get("input_delay_s", 0.0))


@pytest.mark.parametrize("name", ["pivot7_26k", "modal16_50k"])
def test_frf_equals_the_modal_sum_with_the_delay(name):
    spec = load_plant(path(name))
    f = np.array([5.0, 60.0, 100.0, 1000.0, 4200.0, 8100.0, 12000.0, 17200.0, 24000.0])
    doc = frf_table(spec, RATES[name], f)
    direct = _modal_sum(name, f)
    mag = np.array([p["mag_db"] for p in doc["points"]])
    ph = np.array([p["phase_deg"] for p in doc["points"]])
    assert np.max(np.abs(mag - 20 * np.log10(np.abs(direct)))) < 1e-9
    turns = (ph - np.degrees(np.angle(direct))) / 360.0
    assert np.max(np.abs(turns - np.round(turns))) < 1e-9
    # the delay is in it: 10 us is -36 deg at 10 kHz on top of the modes
    if name == "pivot7_26k":
        nodelay = spec.response(f)
        dphi = np.degrees(np.angle(np.exp(-2j * np.pi * f * 1e-5)))
        assert np.allclose(np.degrees(np.angle(direct / nodelay)), dphi, atol=1e-9)


def test_tracks_plant_equals_its_zpk_formula_in_metres():
    spec = load_plant(path("tracks_zpk"))
    doc = tomllib.loads(path("tracks_zpk").read_text())
    f = np.array([30.0, 700.0, 3500.0, 9000.0])
    s = 2j * np.pi * f
    g = doc["linear"]["gain"] * np.ones_like(s)
    for z in doc["linear"]["zeros"]:
        g = g * (s - complex(*z))
    for p in doc["linear"]["poles"]:
        g = g / (s - complex(*p))
    g_si = g * doc["track_pitch_m"] / 1e-3         # tracks/mA -> m/A
    assert np.allclose(spec.response(f), g_si, rtol=1e-10)


@pytest.mark.parametrize("name", NAMES)
def test_frf_phase_does_not_depend_on_the_frequencies_asked(name):
    spec = load_plant(path(name))
    rate = RATES[name]
    alone = frf_table(spec, rate, [9000.0])["points"][0]
    for others in ([100.0, 9000.0], [9000.0, 11000.0], list(np.linspace(20.0, 9000.0, 37))):
        pts = {p["freq_hz"]: p for p in frf_table(spec, rate, others)["points"]}
        for key in ("phase_deg", "discrete_phase_deg", "simple_phase_deg"):
            assert pts[9000.0][key] == alone[key], (key, others)


def sampled_data_response(spec, f_hz, T, K=20000):
    """ZOH + G(s) e^{-s d} + sampler from the continuous model alone (the aliasing sum of
    tests/test_frf.py with the delay): G_d = sum_k G(s_k) e^{-s_k d} (1 - e^{-s_k T})/(s_k T)."""
    k = np.arange(-K, K + 1, dtype=float)
    out = np.empty(len(f_hz), complex)
    for i, fi in enumerate(np.asarray(f_hz, float)):
        fk = fi + k / T
        x = 2j * np.pi * fk * T
        terms = spec.response(fk, with_delay=True) * (-np.expm1(-x) / x)
        order = np.argsort(-np.abs(k))
        out[i] = np.sum(terms[order])
    return out


def test_discrete_model_with_the_delay_equals_the_sampled_data_response():
    spec = load_plant(path("pivot7_26k"))
    T = 1 / 26_400.0
    f = np.array([100.0, 1000.0, 4200.0, 9200.0, 12000.0])
    gd = Plant(spec, T).discrete_response(f)
    ref = sampled_data_response(spec, f, T)
    assert np.max(np.abs(gd / ref - 1.0)) < 2e-4      # the truncated sum's tail (K^-2)


def test_statespace_with_the_delay_equals_its_response():
    spec = load_plant(path("pivot7_26k"))
    for tau in (0.2, 0.9):                          # 0.9 + 10 us x 26.4 kHz = 1.164: a whole period more
        dp = DiscretePlant.from_spec(spec, 26_400.0, tau)
        assert dp.n_delay == int(tau + 0.264)
        A, B, C = dp.statespace()
        for f in (50.0, 1500.0, 9000.0):
            z = np.exp(2j * np.pi * f / 26_400.0)
            ss = (C @ np.linalg.solve(z * np.eye(len(A)) - A, B))[0, 0]
            assert ss == pytest.approx(dp.response_u(np.array([z]))[0], rel=1e-9)


# ----------------------------------------------------------------------------- the input delay
def _run(plant, u, taus=None):
    plant.reset(0)
    return np.array([plant.step(uk, None if taus is None else taus[k])[0] for k, uk in enumerate(u)])


@pytest.mark.parametrize("tau", [0.0, 0.2, 0.8])
def test_input_delay_is_a_shift_by_whole_periods_and_a_fraction(tau):
    """A plant with an input delay d steps exactly like the same plant without it, fed the
    commands n periods later with the arrival fraction f (tau + d/T = n + f)."""
    spec = load_plant(path("pivot7_26k"))
    T = 1 / 26_400.0
    from dataclasses import replace
    nodelay = replace(spec, input_delay_s=0.0)
    u = np.random.default_rng(1).uniform(-0.05, 0.05, 400)
    for d in (1e-5, 5.0e-5):
        n, f = split_delay(tau, d, T)
        y = _run(Plant(replace(spec, input_delay_s=d), T, delay_fraction=tau), u)
        ref = _run(Plant(nodelay, T, delay_fraction=f), np.concatenate([np.zeros(n), u[:len(u) - n]]))
        assert np.array_equal(y, ref), (d, n, f)


def test_input_delay_with_per_step_arrival_times():
    spec = load_plant(path("pivot7_26k"))
    T = 1 / 26_400.0
    from dataclasses import replace
    nodelay = replace(spec, input_delay_s=0.0)
    rng = np.random.default_rng(2)
    u = rng.uniform(-0.05, 0.05, 300)
    taus = rng.uniform(0.0, 0.5, 300)
    d_frac = 1e-5 / T                              # 0.264: every command still lands in its own period
    y = _run(Plant(spec, T, delay_fraction=0.2), u, taus)
    ref = _run(Plant(nodelay, T, delay_fraction=0.2), u, taus + d_frac)
    assert np.allclose(y, ref, rtol=1e-12, atol=1e-18)
    # d = 1.264 T: one period later
    late = replace(spec, input_delay_s=1e-5 + T)
    y = _run(Plant(late, T, delay_fraction=0.2), u, taus)
    ref = _run(Plant(nodelay, T, delay_fraction=0.2), np.concatenate([[0.0], u[:-1]]),
               np.concatenate([[0.0], taus[:-1] + d_frac]))
    assert np.allclose(y, ref, rtol=1e-12, atol=1e-18)


def test_two_commands_in_one_period_the_later_supersedes():
    from rt_plant.delay import CommandDelay
    q = CommandDelay(0.2, 0.5e-4, 1e-4)            # d = 0.5 T
    q.push(0, 1.0, 0.9)                             # lands at 1.4: period 1, f 0.4
    assert q.pop(0) == (None, None)                 # nothing switches in period 0
    q.push(1, 2.0, 0.1)                             # lands at 1.6: period 1 too, later: it wins
    u, f = q.pop(1)
    assert u == 2.0 and f == pytest.approx(0.6)
    q.push(2, 3.0, 0.7)                             # 3.2
    assert q.pop(2) == (None, None)
    q.push(3, 3.0)                                  # held: the same value again, at the fixed 0.7
    assert q.pop(3) == (3.0, pytest.approx(0.2))    # the pending switch keeps its own time


def test_lockstep_run_with_an_input_delay_reproduces_simulate():
    from hdd_hil.launcher import RunRequest, run
    from tests.test_runner import bus_spec

    p = str(path("pivot7_26k"))
    res = run(RunRequest(controller="dcarc", scenario="set1", plant=p, mode="lockstep", bus=bus_spec(),
                         duration_s=0.01))
    ref = run_closed_loop(load_scenario("set1", plant=p, duration_s=0.01), "dcarc")
    assert np.array_equal(res.record.y_m, ref.y_m) and np.array_equal(res.record.u, ref.u)


# ----------------------------------------------------------------------------- the design model
def test_fitted_design_model_is_the_low_frequency_series():
    spec = load_plant(path("pivot7_26k"))
    b0 = spec.blocks[0]
    Kp_kappa = b0.n0                                # the pivot section alone: Kp kappa / (s^2 + 2 zeta w s + w^2)
    w = math.sqrt(b0.alpha0)
    d = spec.design
    # the other modes add their low-frequency compliance: within 0.1 % of the pivot alone
    assert d.J == pytest.approx(1 / Kp_kappa, rel=2e-3)
    assert d.K == pytest.approx(w * w / Kp_kappa, rel=2e-3)
    assert d.B == pytest.approx(b0.alpha1 / Kp_kappa, rel=2e-3)
    s = 2j * np.pi * np.array([0.5, 2.0])
    assert np.allclose(spec.response(s.imag / 2 / np.pi), d.response(s), rtol=1e-3)
    # on the paper's drive the fit lands within 0.2 % of the J, B its file gives
    drive = load_plant("idcarc_drive")
    from rt_plant.spec import fit_design_model
    J, B, K = fit_design_model(drive.blocks)
    assert J == pytest.approx(drive.design.J, rel=2e-3) and B == pytest.approx(drive.design.B, rel=2e-3) and K == 0


def test_numerical_zeros_of_the_sections_find_the_zpk_zeros_and_a_modal_doublet(tmp_path):
    drive = load_plant("idcarc_drive")
    b = drive.blocks
    z = section_zeros([x.alpha0 for x in b], [x.alpha1 for x in b], [x.n0 for x in b], [x.n1 for x in b])
    for q in drive.zeros:
        assert np.min(np.abs(z - q)) < 1e-6 * abs(q)
    # a modal plant with a weakly coupled low mode: a doublet the design layer now sees
    text = path("modal16_50k").read_text().replace(
        "{ freq_hz = 2600.0,  zeta = 0.03,  kappa = -0.04 },  # [1]",
        "{ freq_hz = 70.0,  zeta = 0.05,  kappa = 0.01 },  # [1] a doublet")
    assert text != path("modal16_50k").read_text()
    (tmp_path / "d.toml").write_text(text)
    spec = load_plant(tmp_path / "d.toml")
    pairs = [pq for pq in find_doublets(spec, 0.05) if abs(pq[0]) < 2 * math.pi * 1000.0]
    assert len(pairs) == 1 and abs(abs(pairs[0][0]) - 2 * math.pi * 70.0) < 1.0
    pole, zero = pairs[0]
    G = lambda s: sum(b.response(np.array([s])) for b in spec.blocks)[0]  # noqa: E731
    assert abs(G(zero)) < 1e-9 * abs(G(1.3 * zero))                              # it is a zero of the modal sum
    dsg = controller_setup("dcarc", load_scenario("runout", plant=str(tmp_path / "d.toml"))).design
    assert any(s.kind == "doublet" for s in dsg.sections) and dsg.meets_requirements


# ----------------------------------------------------------------------------- designed loops that track
@pytest.fixture(scope="module")
def runs():
    """Every controller on every test plant: the demo scenario (a 2600-track seek, then track
    following under the plant's runout and noise), at the plant's own rate."""
    out = {}
    for name in NAMES:
        scn = load_scenario("demo", plant=str(path(name)))
        for c in CONTROLLERS:
            st = controller_setup(c, scn)
            out[(name, c)] = (st, summarize(scn, run_closed_loop(scn, c, setup=st)))
    return out


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_each_controller_is_designed_meets_the_margins_and_tracks(runs, name, controller):
    st, doc = runs[(name, controller)]
    m = st.design.margins
    assert st.design.meets_requirements, st.design.failures
    assert m.closed_loop_stable and m.gain_margin_db >= 6 and m.phase_margin_deg >= 30
    assert m.crossover_hz > 500.0                  # a real servo bandwidth, not the search's floor
    assert doc["verdict"] == "pass", doc["reason"]
    assert math.isfinite(doc["settle_time_s"]) and doc["settle_time_s"] < 0.012   # the seek settles
    assert doc["pes"]["three_sigma_pct_track"] < 10.0 and doc["pes"]["guideline_met"]


def test_simulate_cli_on_a_plant_at_its_rate_prints_the_margins_first():
    r = cli("simulate", "--plant", path("modal16_50k"), "--rate", "50400", "--controller", "idcarc",
            "--scenario", "set1")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert "50400.0 Hz" in lines[0] and lines[1].lstrip().startswith("loop") and "GM" in lines[1]


# ----------------------------------------------------------------------------- robust over explicit cases
CASES = PLANTS / "cases_pivot7.toml"


def test_robust_over_an_explicit_case_list_reports_every_case():
    scn = load_scenario("demo", plant=str(path("pivot7_26k")))
    model = load_perturbation(str(CASES), expect="cases")
    st = controller_setup("idcarc", scn)
    rec, params = robust_run(scn, "idcarc", setup=st, model=model)
    doc = robust_summary(scn, rec, params.n_runs, model=model, setup=st, params=params)
    assert doc["runs"] == len(model.cases) == len(doc["per_run"]) >= 6
    names = [r["case"] for r in doc["per_run"]]
    assert names == [c[0] for c in model.cases]
    nominal = doc["per_run"][0]
    assert nominal["margins"]["gain_margin_db"] == pytest.approx(st.design.margins.gain_margin_db, abs=0.05)
    for r in doc["per_run"]:
        assert r["verdict"] in ("pass", "fail") and r["margins"]["closed_loop_stable"] in (True, False)
        assert "three_sigma_pct_track" in (r["pes"] or {"three_sigma_pct_track": None})
    # the cases differ as written: the loop gain +10 % lowers the gain margin by 20 log10(1.1)
    gain = {r["case"]: r["margins"]["gain_margin_db"] for r in doc["per_run"]}
    assert gain["gain +10 %"] == pytest.approx(gain["nominal"] - 20 * math.log10(1.1), abs=0.05)
    # run j is the plant of case j: its margins equal the loop evaluated on that plant
    j = names.index("modes -5 %")
    dp = DiscretePlant.from_params(params.select(j), scn.dt, scn.delay_fraction, scn.plant.input_delay_s)
    assert np.allclose(dp.alpha0[1:], 0.95 ** 2 * np.array([b.alpha0 for b in scn.plant.blocks[1:]]))
    assert doc["passed_runs"] == doc["runs"]        # as measured: every case passes (8 of 8)
    w = doc["worst"]
    assert 0 <= w["overall"] < doc["runs"]
    worst_gm = min(doc["per_run"], key=lambda r: r["margins"]["gain_margin_db"])
    assert w["gain_margin_db"] == worst_gm["run"]


def test_ptos_on_a_pivot_spring_switches_under_the_spring_s_error():
    """PTOS has no integral action: with the spring 10 % off it rests 8 tracks short; the switch
    window covers that (spring_tolerance), so every case switches and settles (D17)."""
    scn = load_scenario("demo", plant=str(path("pivot7_26k")))
    model = load_perturbation(str(CASES), expect="cases")
    st = controller_setup("msc", scn)
    assert st.gains.spring_tolerance == 0.25
    rec, params = robust_run(scn, "msc", setup=st, model=model)
    doc = robust_summary(scn, rec, params.n_runs, model=model, setup=st, params=params, margins=False)
    assert doc["passed_runs"] == doc["runs"], [r["reason"] for r in doc["per_run"]]
    assert "margins" not in doc["per_run"][0] and doc["margins_per_run"] is False
    # on a rigid body the window is the old one
    assert controller_setup("msc", load_scenario("demo")).gains.spring_tolerance == 0.0


def test_robust_cli_cases_json():
    r = cli("robust", "--plant", path("modal16_50k"), "--controller", "dcarc", "--cases", CASES,
            "--scenario", "set1", "--json")
    assert r.returncode in (0, 4), r.stderr
    doc = json.loads(r.stdout)
    assert doc["perturbation"]["kind"] == "cases" and doc["runs"] == len(doc["per_run"])
    assert all("margins" in x and "pes" in x and "settle_time_s" in x for x in doc["per_run"])
    assert "overall" in doc["worst"]


def test_the_default_perturbation_file_draws_what_the_old_bounds_drew():
    """The default file is the model robust.py hard-coded (gain x U(0.8, 1.2) first, then per
    mode its frequency x U(0.9, 1.1) and damping x U(0.5, 1.5), then friction x U(0, 2))."""
    from rt_controller.robust import sample_params
    scn = load_scenario("set2")
    n, seed = 40, 5
    got = sample_params(scn, n, seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xB0B]))
    nom = PlantParams.nominal(scn.plant)
    gain = rng.uniform(0.8, 1.2, n)
    for b in range(len(nom.alpha0)):
        if b == nom.rigid:
            assert np.all(got.alpha0[b] == nom.alpha0[b])
            continue
        w = math.sqrt(nom.alpha0[b]) * rng.uniform(0.9, 1.1, n)
        zeta = nom.alpha1[b] / (2.0 * math.sqrt(nom.alpha0[b])) * rng.uniform(0.5, 1.5, n)
        assert np.array_equal(got.alpha0[b], w * w) and np.array_equal(got.alpha1[b], 2.0 * zeta * w)
        assert np.array_equal(got.n0[b], nom.n0[b] * gain)
    assert np.array_equal(got.coulomb, nom.coulomb * rng.uniform(0.0, 2.0, n))


# ----------------------------------------------------------------------------- scenarios relative to the plant
def test_scenarios_are_relative_to_the_plant():
    drive = load_scenario("set2")
    assert drive.disturbance.force[0].amplitude_a == 5e-4          # the README's number, exactly
    assert load_scenario("large-disturbance").disturbance.force[0].amplitude_a == 5e-3
    assert load_scenario("runout").n_steps == 6930                  # 21 revolutions x 330, as before
    p = str(path("pivot7_26k"))
    s = load_scenario("set2", plant=p)
    assert s.disturbance.force[0].amplitude_a == pytest.approx(3.5486160397445e-4 * 0.3)
    r = load_scenario("runout", plant=p)
    assert r.duration_s == pytest.approx(21 / 120.0) and r.n_steps == 21 * 220
    seek = s.trajectory()
    assert seek.y_f == pytest.approx(2600 * 1e-7)


def test_scenario_friction_as_a_fraction_of_the_current_limit(tmp_path):
    src = (ROOT / "hdd_scenario" / "scenarios" / "runout-friction.toml").read_text()
    text = src.replace("coulomb_scale = 100.0   # x the plant file's [friction].coulomb",
                       "coulomb_fraction = 1.0e-3")
    assert text != src
    (tmp_path / "f.toml").write_text(text)
    s = load_scenario(str(tmp_path / "f.toml"), plant=str(path("modal16_50k")))
    assert s.plant.friction.coulomb == pytest.approx(0.4e-3)
    both = text.replace("coulomb_fraction = 1.0e-3", "coulomb_fraction = 1.0e-3\ncoulomb = 1.0")
    (tmp_path / "g.toml").write_text(both)
    with pytest.raises(UserError, match="give one of coulomb"):
        load_scenario(str(tmp_path / "g.toml"))


def test_the_rate_error_names_its_source(tmp_path):
    # the scenario file's rate_hz
    src = (ROOT / "hdd_scenario" / "scenarios" / "set1.toml").read_text()
    (tmp_path / "s.toml").write_text(src.replace("rate_hz = 0.0 ", "rate_hz = 150000.0 "))
    with pytest.raises(UserError, match=r"s\.toml: key 'rate_hz': rate 150000 Hz"):
        load_scenario(str(tmp_path / "s.toml"))
    # --rate: refused by its parser, naming --rate
    r = cli("simulate", "--controller", "arc", "--scenario", "set1", "--rate", "200000")
    assert r.returncode == 2 and "--rate" in r.stderr and "100 kHz" in r.stderr
    # the plant's own spindle x sectors: refused when the plant file is read, naming its keys
    text = path("modal16_50k").read_text().replace("servo_sectors = 420 ", "servo_sectors = 1000 ")
    (tmp_path / "p.toml").write_text(text)
    with pytest.raises(UserError, match=r"p\.toml: key 'servo_sectors': spindle 7200 rpm x 1000 sectors"):
        load_plant(tmp_path / "p.toml")
    # 100 kHz is within the range
    assert load_scenario("set1", plant=str(path("modal16_50k")), rate_hz=100_000.0).rate_hz == 100_000.0


# ----------------------------------------------------------------------------- friction on a pivot spring
def test_coulomb_friction_on_a_pivot_spring_holds_and_breaks_away():
    from dataclasses import replace
    from rt_plant.spec import Friction
    spec = replace(load_plant(path("pivot7_26k")), input_delay_s=0.0,
                   friction=Friction(coulomb=0.01, stick_velocity=1e-5))
    T = 1 / 26_400.0
    p = Plant(spec, T)
    p.reset(0)
    for _ in range(200):                            # below A_f: stuck at the origin
        y = p.step(0.009)[0]
    assert y == 0.0
    for _ in range(400):                            # above: it moves, towards the spring's balance
        y = p.step(0.05)[0]
    assert y > 0
    # the spring pulls back once the current is gone, unless friction holds it: it stops
    # where |K y| <= A_f, and stays there
    for _ in range(20000):
        y = p.step(0.0)[0]
    y_end = p.step(0.0)[0]
    assert y_end == y and abs(spec.design.K * y) <= 0.01 * 1.01


# ----------------------------------------------------------------------------- bad files: one clear line each
MODAL = path("modal16_50k").read_text()
ZPK = path("tracks_zpk").read_text()


def _edit(text, old, new):
    assert text.count(old) == 1, old
    return text.replace(old, new)


def _drop(text, start):
    lines = text.splitlines(keepends=True)
    hits = [i for i, ln in enumerate(lines) if ln.startswith(start)]
    assert len(hits) == 1, start
    del lines[hits[0]]
    return "".join(lines)


_MODES_21 = "modes = [\n" + "".join(f"  {{ freq_hz = {1000.0 + 900 * i}, zeta = 0.02, kappa = 0.01 }},\n"
                                    for i in range(21)) + "]\n"
BAD = {
    "no_output_unit": (_drop(MODAL, "output_unit"), "output_unit", "missing, expected one of m, mm, um, nm, track"),
    "no_track_pitch": (_drop(MODAL, "track_pitch_m"), "track_pitch_m", "missing, expected a number > 0"),
    "no_linear": (MODAL.split("[linear]")[0] + "[amplifier]\ncurrent_limit = 0.4\n", "linear",
                  "missing, expected a table"),
    "no_amplifier": (_drop(MODAL, "current_limit"), "amplifier.current_limit", "missing"),
    "wrong_unit": (_edit(MODAL, 'output_unit = "m"', 'output_unit = "inch"'), "output_unit",
                   "unit 'inch' not supported"),
    "too_many_modes": (MODAL.split("modes = [")[0] + _MODES_21 + "\n[amplifier]\ncurrent_limit = 0.4\n",
                       "linear.modes", "21 modes: at most 20"),
    "overdamped_mode": (_edit(MODAL, "zeta = 0.03,", "zeta = 1.5,"), "linear.modes[1].zeta", "overdamped"),
    "second_rigid_body": (_edit(MODAL, "{ freq_hz = 2600.0,  zeta = 0.03,", "{ freq_hz = 0.0,  zeta = 0.0,"),
                          "linear.modes[1].freq_hz", "a second rigid-body mode"),
    "overdamped_zpk": (_edit(ZPK, "[0.0, 0.0], [-20.0, 0.0],", "[0.0, 0.0], [-20.0, 0.0], [-50.0, 0.0], [-90.0, 0.0],"),
                       "linear.poles", "overdamped section"),
    "spring_on_rigid_body": (MODAL + "\n[design]\nK = 10.0\n", "design.K", "a pivot spring K > 0 on a plant with a rigid body"),
    "bounds_exclude_J": (MODAL + "\n[design]\ntheta_min = [1.0e-6, 0.0, 0.0, -1.0]\ntheta_max = [1.0e-5, 1.0, 1.0, 1.0]\n",
                         "design.theta_max",
                         "theta0[0]"),
    "gain_rule_without_design": (_edit(ZPK, "gain = 2.2e16 ", 'gain_rule = "match_rigid_body"\nmatch_freq_hz = 300.0\n# '),
                                 "design.J", "match_rigid_body"),
    "negative_delay": (_edit(MODAL, 'output_unit = "m"', 'output_unit = "m"\ninput_delay_s = -1e-5'),
                       "input_delay_s", "must be >= 0"),
    "delay_too_long": (_edit(MODAL, 'output_unit = "m"', 'output_unit = "m"\ninput_delay_s = 0.5'),
                       "input_delay_s", "must be <= 0.001"),
    "rate_beyond_100k": (_edit(MODAL, "servo_sectors = 420 ", "servo_sectors = 1000 "), "servo_sectors",
                         "must be within 5 kHz .. 100 kHz"),
    "misspelled_key": (_edit(MODAL, "[amplifier]\ncurrent_limit", "[amplifier]\ncurent_limit = 0.4\ncurrent_limit"),
                       "amplifier.curent_limit", "did you mean 'current_limit'"),
    "string_for_a_number": (_edit(MODAL, "gain = 8.0e3 ", 'gain = "8e3" '), "linear.gain", "expected a number"),
}


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad_drives")
    out = {}
    for name, (text, _, _) in BAD.items():
        out[name] = d / f"{name}.toml"
        out[name].write_text(text)
    return out


@pytest.mark.parametrize("case", sorted(BAD))
def test_each_kind_of_bad_plant_file_gives_one_clear_line(case, bad_files):
    _, key, reason = BAD[case]
    with pytest.raises(UserError) as ei:
        load_plant(bad_files[case])
    msg = str(ei.value)
    assert "\n" not in msg, msg
    assert msg.startswith(f"{bad_files[case]}: key '{key}': "), msg
    assert reason in msg, msg
    assert "e.g. " in msg or "did you mean" in msg, msg       # what a right line looks like


def test_bad_plant_files_through_the_cli_no_traceback(bad_files):
    procs = {n: subprocess.Popen(HDD_HIL + ["frf", "--plant", str(p)], cwd=ROOT, text=True,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE) for n, p in bad_files.items()}
    for n, p in procs.items():
        out, err = p.communicate(timeout=120)
        assert p.returncode == 2 and out == "" and "Traceback" not in err, (n, err)
        assert len(err.strip().splitlines()) == 1 and err.startswith("hdd-hil: error: "), (n, err)


def test_every_problem_of_a_file_at_once(tmp_path):
    text = _drop(_drop(MODAL, "track_pitch_m"), "current_limit")
    text = _edit(text, "zeta = 0.03,", "zeta = -0.03,")
    text = _edit(text, "[runout]", "[runout]\nsensor_noise = 1e-9")
    (tmp_path / "many.toml").write_text(text)
    with pytest.raises(UserError) as ei:
        load_plant(tmp_path / "many.toml")
    lines = str(ei.value).splitlines()
    keys = ["track_pitch_m", "linear.modes[1].zeta", "amplifier.current_limit", "runout.sensor_noise"]
    assert len(lines) == len(keys), lines
    for k in keys:
        hit = [ln for ln in lines if f": key '{k}': " in ln]
        assert len(hit) == 1 and hit[0].startswith(str(tmp_path / "many.toml")), (k, lines)
    assert "did you mean 'sensor_noise_m'" in str(ei.value)
    r = cli("frf", "--plant", tmp_path / "many.toml")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 4 and "Traceback" not in r.stderr
    assert all(ln.startswith("hdd-hil: error: ") for ln in r.stderr.strip().splitlines())


def test_a_minimal_plant_file_designs_and_runs(tmp_path):
    """Only the units, the linear part and the amplifier limit."""
    (tmp_path / "min.toml").write_text(
        'input_unit = "A"\noutput_unit = "um"\ntrack_pitch_m = 1.0e-7\n'
        '[linear]\nform = "modal"\ngain = 6.0e9\n'
        'modes = [ { freq_hz = 0.0, zeta = 0.0, kappa = 1.0 }, { freq_hz = 5000.0, zeta = 0.02, kappa = -0.2 } ]\n'
        '[amplifier]\ncurrent_limit = 0.3\n')
    scn = load_scenario("set1", plant=str(tmp_path / "min.toml"))
    st = controller_setup("idcarc", scn)
    assert st.design.meets_requirements
    doc = summarize(scn, run_closed_loop(scn, "idcarc", setup=st))
    assert doc["verdict"] == "pass", doc["reason"]


@pytest.mark.parametrize("text, needle", [
    ('[[range]]\nwhat = "speed"\nscale = [0.9, 1.1]\n', "key 'range[0].what': 'speed' is not one of"),
    ('[[range]]\nwhat = "freq"\nscale = [1.1, 0.9]\n', "lo <= hi"),
    ('[[case]]\nname = "x"\nchange = [ { what = "gain", scale = 0.0 } ]\n', "a gain factor of 0"),
    ('name = "x"\n', "either [[range]] entries"),
    ('[[case]]\nname = "x"\nchange = [ { what = "gain", sectons = [1], scale = 1.1 } ]\n',
     "did you mean 'sections'"),
])
def test_bad_perturbation_files_one_line(tmp_path, text, needle):
    (tmp_path / "p.toml").write_text(text)
    with pytest.raises(UserError) as ei:
        load_perturbation(str(tmp_path / "p.toml"))
    assert needle in str(ei.value) and "\n" not in str(ei.value), str(ei.value)


def test_a_case_naming_a_section_the_plant_lacks(tmp_path):
    (tmp_path / "c.toml").write_text('[[case]]\nname = "x"\nchange = [ { what = "gain", sections = [40], scale = -1.0 } ]\n')
    r = cli("robust", "--controller", "dcarc", "--cases", tmp_path / "c.toml", "--scenario", "set1")
    assert r.returncode == 2 and "section 40 does not exist on plant idcarc_drive" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_the_documented_examples_load(tmp_path):
    """docs/plant-files.md: the minimal plant and the complete example are plant files."""
    import re
    blocks = re.findall(r"```toml\n(.*?)```", (ROOT / "docs" / "plant-files.md").read_text(), re.S)
    minimal, full = blocks[0], blocks[1]
    (tmp_path / "min.toml").write_text(minimal)
    (tmp_path / "full.toml").write_text(full)
    m = load_plant(tmp_path / "min.toml")
    assert m.design.fitted == ("J", "B") and m.default_rate_hz == 24_000.0
    f = load_plant(tmp_path / "full.toml")
    assert f.name == "my_drive" and f.input_delay_s == 1e-5 and not f.has_rigid_body and f.design.fitted == ()
    for text in blocks[2:4]:
        (tmp_path / "p.toml").write_text(text)
        load_perturbation(str(tmp_path / "p.toml"))
