"""Command timing offline (rt_controller/timing.py), the tolerance curves (rt_controller/tolerance.py,
``hdd-hil tolerance``) and the design's delay beyond one period (DiscretePlant with z^-n).

* the plant's timing rules from arrival times: on time, late, superseded, stale, lost;
* a run with the schedule of the scenario's own delay equals ``simulate`` bit for bit, one run
  and a batch; run j of a batch with per-run timing equals the single run with its timing;
* DiscretePlant with whole periods of delay: z^-n exactly, its state space agrees;
* the delay sweep passes below and fails above the delay at which the design predicts instability.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rt_controller import timing as tm
from rt_controller.design import DiscretePlant, Loop
from rt_controller.gains import controller_setup
from hdd_scenario.scenario import load_scenario
from rt_controller.simulate import run_closed_loop, summarize
from rt_controller.tolerance import loop_with_delay, replicate, run_column, tolerance
from rt_plant.plant import PlantParams


def test_arrival_rules_of_the_plant():
    inf = math.inf
    # 0: on time at 0.3; 1: late by 1.5 (lands in period 2 at 0.5); 2: on time at 0.9 in period 2
    # (its own command wins over the late one); 3: lost; 4: lands in 5 at 0.2 together with 5's own
    # at 0.7 (own wins); 6: 2.1 late -> period 8; 7: 0.4 late... lands in 7 (own); 8: own at 0.6 in 8 wins
    a = np.array([0.3, 1.5, 0.9, inf, 1.2, 0.7, 2.1, 0.4, 0.6, 1.0])
    s = tm.from_arrivals(a)
    assert list(s.src) == [0, -1, 2, -1, -1, 5, -1, 7, 8, -1]
    assert s.tau[0] == pytest.approx(0.3) and s.tau[2] == pytest.approx(0.9) and s.tau[8] == pytest.approx(0.6)
    # a late command newer than the last applied is applied at its arrival, the newest of a period wins
    s = tm.from_arrivals(np.array([1.3, 1.6, 5.0, 0.5]))
    # period 1: commands 0 (0.3) and 1? no: 1 lands in 2 at 0.6; period 2: command 1; period 3: own
    assert list(s.src) == [-1, 0, 1, 3]
    assert s.tau[1] == pytest.approx(0.3) and s.tau[2] == pytest.approx(0.6)
    # stale: an older command landing after a newer one was applied is ignored
    s = tm.from_arrivals(np.array([2.5, 0.1, 0.2]))
    assert list(s.src) == [-1, 1, 2]
    # a fixed delay beyond one period: command k in period k + n at the fraction
    s = tm.fixed_delay(10, 2.25)
    assert list(s.src) == [-1, -1] + list(range(8)) and np.allclose(s.tau[2:], 0.25)
    with pytest.raises(ValueError):
        tm.from_arrivals(np.array([-0.1]))
    st = tm.drops(2000, 0.2, 0.1, seed=3).stats()
    assert 150 < st["held"] < 250 and st["on_time"] + st["held"] == 2000


@pytest.fixture(scope="module")
def set1():
    scn = load_scenario("set1", duration_s=0.012)
    return scn, controller_setup("idcarc", scn, None)


def test_schedule_of_the_scenario_delay_equals_simulate_bit_for_bit(set1):
    scn, st = set1
    plain = run_closed_loop(scn, "idcarc", setup=st)
    timed = run_closed_loop(scn, "idcarc", setup=st, timing=tm.fixed_delay(scn.n_steps, scn.delay_fraction))
    assert np.array_equal(plain.y_m, timed.y_m) and np.array_equal(plain.u, timed.u)
    # a batch of identical runs with it, and run 1 of a batch whose runs differ in timing
    n = 3
    sch = tm.stack([tm.fixed_delay(scn.n_steps, scn.delay_fraction), tm.jitter(scn.n_steps, 0.2, 0.7, 5),
                    tm.drops(scn.n_steps, 0.2, 0.2, 5)])
    rec = run_closed_loop(scn, "idcarc", setup=st, params=replicate(PlantParams.nominal(scn.plant), n),
                          seeds=[scn.seed] * n, timing=sch)
    assert np.array_equal(rec.y_m[:, 0], plain.y_m) and np.array_equal(rec.u[:, 0], plain.u)
    for j in (1, 2):
        single = run_closed_loop(scn, "idcarc", setup=st, timing=sch.column(j))
        assert np.max(np.abs(rec.y_m[:, j] - single.y_m)) <= 1e-12 * np.max(np.abs(single.y_m))
        assert np.max(np.abs(rec.u[:, j] - single.u)) <= 1e-9 * np.max(np.abs(single.u))
        assert np.max(np.abs(single.y_m - plain.y_m)) > 1e-9            # the timing mattered
        doc_b, doc_s = summarize(scn, run_column(rec, j)), summarize(scn, single)
        assert doc_b["verdict"] == doc_s["verdict"]
        assert doc_b["indices"]["e_M"] == pytest.approx(doc_s["indices"]["e_M"], rel=1e-9)


def test_held_periods_hold_the_command(set1):
    scn, st = set1
    sch = tm.drops(scn.n_steps, 0.2, 0.3, 1)
    rec = run_closed_loop(scn, "idcarc", setup=st, timing=sch)
    held = np.nonzero(sch.src[1:len(rec.u)] == tm.HOLD)[0] + 1
    assert len(held) > 20
    assert np.array_equal(rec.u[held], rec.u[held - 1])          # the current in force stays


def test_discrete_plant_whole_periods_of_delay(set1):
    scn, st = set1
    p = st.design.loop.plant
    z = np.exp(2j * np.pi * np.array([50.0, 700.0, 3000.0, 9000.0]) / scn.rate_hz)
    for d in (0.2, 1.2, 2.7):
        n = int(d)
        q = DiscretePlant(p.alpha0, p.alpha1, p.n0, p.n1, p.dt, d - n, input_delay_s=n * p.dt)
        base = DiscretePlant(p.alpha0, p.alpha1, p.n0, p.n1, p.dt, d - n)
        assert q.n_delay == n and q.f == pytest.approx(d - n)
        assert np.allclose(q.response_u(z), base.response_u(z) * z ** -n, rtol=1e-12)
        A, B, C = q.statespace()
        ss = np.array([(C @ np.linalg.solve(zz * np.eye(len(A)) - A, B))[0, 0] for zz in z])
        assert np.allclose(ss, q.response_u(z), rtol=1e-8)
        assert np.allclose(loop_with_delay(st.design.loop, d).plant.response_u(z), q.response_u(z), rtol=1e-12)
    # a longer delay costs phase margin
    pm = [loop_with_delay(st.design.loop, d).margins().phase_margin_deg for d in (0.2, 1.0, 2.0)]
    assert pm[0] > pm[1] > pm[2]
    assert isinstance(st.design.loop, Loop)


def test_delay_curve_fails_beyond_the_predicted_instability():
    scn = load_scenario("runout", duration_s=0.12)
    st = controller_setup("dcarc", scn, None)
    doc = tolerance(scn, "dcarc", "delay", [0.2, 1.0, 5.0], setup=st)
    lim = doc["prediction"]["delay_periods"]
    assert 1.0 < lim["unstable_at"] < 5.0
    v = [p["verdict"] for p in doc["points"]]
    assert v[0] == "pass" and v[1] == "pass" and v[2] == "fail", v
    assert doc["points"][0]["three_sigma_pct_track"] < doc["points"][1]["three_sigma_pct_track"]
    assert doc["points"][1]["predicted"]["phase_margin_deg"] < doc["points"][0]["predicted"]["phase_margin_deg"]
    assert doc["first_fail"] == 5.0 and doc["last_pass_below_first_fail"] == 1.0


def _cli(capsys, *argv):
    from hdd_hil.cli import main
    try:
        rc = main(list(argv))
    except SystemExit as exc:          # argparse's usage errors (one line, exit 2)
        rc = exc.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_tolerance_json_plot_and_bad_input(capsys, tmp_path):
    png = tmp_path / "tol.png"
    rc, out, _ = _cli(capsys, "tolerance", "--controller", "msc", "--scenario", "runout", "--duration", "0.05",
                      "--jitter-us", "0,40", "--json", "--plot", str(png))
    assert rc == 0
    doc = json.loads(out)
    assert doc["kind"] == "jitter" and [p["value"] for p in doc["points"]] == [0.0, 40.0]
    assert doc["prediction"]["jitter_us"]["unstable_at"] > 0
    assert png.stat().st_size > 10_000
    for bad in (["--delay", "3:1:0.1"], ["--delay", "x"], ["--drop", "1.5"], ["--jitter-us", ""]):
        rc, out, err = _cli(capsys, "tolerance", "--controller", "msc", "--scenario", "runout", *bad)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (bad, err)


# ------------------------------------------------------------------ --timing-from: a real run's timing offline
def _bus() -> str:
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"udp_multicast:239.74.163.2:{s.getsockname()[1]}"


def test_a_realtime_run_replayed_offline_from_its_records_is_exact(tmp_path, capsys):
    """The plant's records of a real-time run (what each period applied, at which arrival
    fraction) fed to simulate reproduce that run: the same positions, the same currents."""
    from hdd_hil.launcher import RunRequest, run
    from hdd_hil.timing_source import load_arrivals, load_timing

    log = tmp_path / "run.log"
    res = run(RunRequest(controller="idcarc", scenario="runout", duration_s=0.06, bus=_bus(), timeout_s=5.0,
                         bus_log=str(log)), keep_dir=tmp_path / "rec")
    scn = load_scenario("runout", duration_s=0.06)
    d = res.summary["details"]
    if d["samples_lost"] or d["controller_resyncs"] or res.record is None:
        pytest.skip(f"the real-time run lost samples on this machine ({d['samples_lost']} lost, "
                    f"{d['controller_resyncs']} resyncs): the controller did not step every sample")
    sch, doc = load_timing(tmp_path / "rec" / "plant.npz", scn)
    n = res.record.n_valid          # a run that diverged (this machine's stalls) stops there, offline too
    assert doc["periods_from_file"] == n and doc["on_time"] + doc["late_applied"] + doc["held"] + doc["safe"] \
        == scn.n_steps
    off = run_closed_loop(scn, "idcarc", timing=sch)
    assert off.n_valid == n
    assert np.array_equal(off.y_m, res.record.y_m)
    last = n if n == scn.n_steps else n - 1     # a diverged run's last sample had no period applied
    assert np.array_equal(off.u[:last], res.record.u[:last])
    # the bus log gives the arrivals on the listener's clock: every command it logged, in order
    a, what = load_arrivals(log, scn)
    fin = np.isfinite(a[:n])
    assert "recorded arrivals" in what and fin.sum() > 20 and np.all(a[:n][fin] >= 0)   # skipped commands: inf
    # kernel receive times: the logged command of an on-time period came within its period
    on = (res.plant["applied_seq"][:n] == np.arange(n)) & fin
    assert np.median(a[:n][on]) < 1.0
    sch_log, _ = load_timing(log, scn)
    assert sch_log.stats()["periods"] == scn.n_steps
    # the CLI: simulate --timing-from, tolerance --timing-from
    from hdd_hil.cli import main
    rc = main(["simulate", "--controller", "idcarc", "--scenario", "runout", "--duration", "0.06",
               "--timing-from", str(tmp_path / "rec" / "plant.npz"), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc in (0, 4) and doc["timing"]["kind"] == "plant records"
    assert doc["verdict"] == summarize(scn, off)["verdict"]
    rc = main(["tolerance", "--controller", "idcarc", "--scenario", "runout", "--duration", "0.06",
               "--timing-from", str(tmp_path / "rec" / "plant.npz"), "--delay", "0.2:1.2:1", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and "recorded arrivals" in doc["timing_from"] and len(doc["points"]) == 2
    with pytest.raises(SystemExit):
        main(["simulate", "--controller", "idcarc", "--scenario", "runout", "--timing-from"])
    assert main(["simulate", "--controller", "idcarc", "--scenario", "runout",
                 "--timing-from", str(tmp_path / "nothing.rrd")]) == 2
