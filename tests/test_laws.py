"""A law of the user's own (docs/controllers.md): the registry, examples/pid_notch.py and its
margins, the law in simulate and in the two-process run, bad laws in one line."""
from __future__ import annotations

import json
import socket
import textwrap
from pathlib import Path

import numpy as np
import pytest

from hdd_core.errors import UserError
from hdd_core.law import DesignModel, LawFailed, LawSetup
from hdd_hil.cli import main
from rt_controller import laws
from rt_controller.laws import setup as controller_setup
from hdd_scenario.scenario import load_scenario
from rt_controller.simulate import run_closed_loop, summarize

ROOT = Path(__file__).resolve().parents[1]
PID = f"{ROOT / 'examples' / 'pid_notch.py'}:PidNotch"


def _bus() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"udp_multicast:239.74.163.2:{s.getsockname()[1]}"


def _law_file(tmp_path: Path, body: str, name: str = "law.py") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(body))
    return p


GOOD = """
    class Hold:
        '''u = -kp e - kd de/dt: a PD that holds a track (no linear part).'''
        def __init__(self, setup):
            self.setup, self.e0 = setup, 0.0
        def step(self, y_m, k):
            e = y_m - self.setup.reference(k)[0]
            u = -8.8e3 * e - 4.0 * (e - self.e0) / self.setup.dt
            self.e0 = e
            return u
"""


def test_the_builtin_laws_are_registered_and_named_in_every_help() -> None:
    from hdd_hil.cli_design import CONTROLLER_HELP

    assert laws.names() == ("arc", "dcarc", "idcarc", "msc")
    for name in laws.names():
        assert name in CONTROLLER_HELP
        assert laws.resolve(name.upper()) is laws.REGISTRY[name]
    assert "FILE.py:Class" in CONTROLLER_HELP


def test_pid_notch_meets_the_margins_on_the_discretised_plant_with_delay() -> None:
    scn = load_scenario("runout")
    st = controller_setup(PID, scn)
    m = st.design.margins
    assert scn.plant.name == "idcarc_drive" and st.design.loop is not None
    assert m.closed_loop_stable and m.gain_margin_db >= 6.0 and m.phase_margin_deg >= 30.0, m
    assert m.sensitivity_peak_db <= 6.0 and not st.check()
    assert "linear()" in st.design.source
    # the same loop as the MSC design's track following (the law examples/c_dut runs in C)
    msc = controller_setup("msc", scn).design.margins
    assert m.gain_margin_db == pytest.approx(msc.gain_margin_db, abs=0.05)
    assert m.phase_margin_deg == pytest.approx(msc.phase_margin_deg, abs=0.2)


def test_pid_notch_steps_exactly_its_linear_part() -> None:
    """linear() is what step() computes: the impulse response of num/den against step() with
    the reference at rest and no feedforward (J = B = K = 0)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("pid_notch_t", ROOT / "examples" / "pid_notch.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    scn = load_scenario("runout")
    st = laws.law_setup(scn)
    st0 = LawSetup(**{**st.__dict__, "design": DesignModel(0.0, 0.0, 0.0, 1e9), "reference": lambda k: (0.0, 0.0, 0.0)})
    law = mod.PidNotch(st0)
    n = 400
    y = np.zeros(n)
    y[0] = 1e-6
    u = np.array([law.step(float(y[k]), k) for k in range(n)])
    num, den = law.linear()
    from scipy.signal import lfilter
    ref = -lfilter(num, den, y)
    assert np.max(np.abs(u - ref)) <= 1e-9 * np.max(np.abs(ref))
    assert np.max(np.abs(ref)) > 0.01                  # not a trivially zero comparison


def test_pid_notch_offline_runout_passes_with_its_pes() -> None:
    scn = load_scenario("runout")
    doc = summarize(scn, run_closed_loop(scn, PID))
    assert doc["verdict"] == "pass" and doc["controller"] == "PidNotch"
    assert doc["pes"]["three_sigma_pct_track"] < 10.0
    assert doc["design"]["meets_requirements"] and doc["design"]["gain_margin_db"] >= 6.0


def test_pid_notch_seeks_set1() -> None:
    scn = load_scenario("set1")
    doc = summarize(scn, run_closed_loop(scn, PID))
    assert doc["verdict"] == "pass", doc["reason"]


def test_user_law_telemetry_is_recorded_like_the_estimates() -> None:
    scn = load_scenario("runout", duration_s=0.02)
    rec = run_closed_loop(scn, PID)
    # e_nm, integral_a, u_ff_a in theta[:, 0..2]; e_nm is the error the law saw (y_m - y_d)
    assert np.allclose(rec.theta[:, 0], (rec.y_m - rec.y_d) * 1e9, rtol=1e-9, atol=1e-6)
    assert np.any(rec.theta[:, 1] != 0.0)


def test_a_law_of_a_package_module_and_one_without_linear_part(tmp_path, monkeypatch, capsys) -> None:
    pkg = tmp_path / "mylaws"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    _law_file(pkg, GOOD, "pd.py")
    monkeypatch.syspath_prepend(str(tmp_path))
    rc = main(["simulate", "--controller", "mylaws.pd:Hold", "--scenario", "runout", "--duration", "0.05", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["verdict"] == "pass" and doc["controller"] == "Hold"
    assert doc["design"]["source"].startswith("not judged")


BAD = {
    "raises": ("""
        class Bad:
            def __init__(self, setup): pass
            def step(self, y_m, k):
                if k == 37:
                    raise RuntimeError("my filter blew up")
                return 0.0
        """, 3, "law Bad raised at sample 37: RuntimeError: my filter blew up"),
    "nan": ("""
        class Bad:
            def __init__(self, setup): pass
            def step(self, y_m, k):
                return float("nan") if k == 12 else 0.0
        """, 3, "law Bad returned a non-finite command (nan) at sample 12"),
    "signature": ("""
        class Bad:
            def __init__(self, setup): pass
            def step(self, y_m): return 0.0
        """, 2, "Bad.step must be step(self, y_m, k)"),
    "init": ("""
        class Bad:
            def __init__(self): pass
            def step(self, y_m, k): return 0.0
        """, 2, "Bad.__init__ must take one argument, the setup"),
    "syntax": ("class Bad(:\n", 2, "syntax error"),
    "noclass": ("class Other:\n    def step(self, y_m, k): return 0.0\n", 2, "has no class 'Bad'"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_laws_are_one_line_in_simulate(case, tmp_path, capsys) -> None:
    body, status, msg = BAD[case]
    f = _law_file(tmp_path, body)
    rc = main(["simulate", "--controller", f"{f}:Bad", "--scenario", "runout", "--duration", "0.05"])
    err = capsys.readouterr().err
    assert rc == status, err
    assert msg in err and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err


def test_missing_file_and_unknown_name(capsys) -> None:
    for ctrl, msg in (("/nonexistent/law.py:Law", "no such file"), ("pidd", "choose arc, dcarc, idcarc, msc"),
                      ("no_such_pkg.mod:Law", "no module 'no_such_pkg'"), ("law.py:", "expected FILE.py:Class")):
        rc = main(["simulate", "--controller", ctrl, "--scenario", "runout"])
        err = capsys.readouterr().err
        assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1, (ctrl, err)


def test_gains_are_for_the_builtin_laws() -> None:
    with pytest.raises(UserError, match="--gains is for the built-in laws"):
        controller_setup(PID, load_scenario("runout"), "paper-printed")


def test_a_law_below_the_margins_is_refused(tmp_path, capsys) -> None:
    f = _law_file(tmp_path, """
        class Weak:
            def __init__(self, setup): self.T = setup.dt
            def step(self, y_m, k): return -3e5 * y_m
            def linear(self): return [3e5], [1.0]
        """)
    rc = main(["simulate", "--controller", f"{f}:Weak", "--scenario", "runout", "--duration", "0.05"])
    err = capsys.readouterr().err
    assert rc == 2 and "Weak on idcarc_drive" in err and "--allow-low-margin" in err


def test_pid_notch_in_lockstep_is_the_offline_run() -> None:
    from hdd_hil.launcher import RunRequest, run

    scn = load_scenario("runout", duration_s=0.1)
    ref = summarize(scn, run_closed_loop(scn, PID))
    s = run(RunRequest(controller=PID, scenario="runout", mode="lockstep", bus=_bus(), duration_s=0.1)).summary
    assert s["verdict"] == "pass" and s["controller"] == "PidNotch"
    assert s["pes"]["three_sigma_um"] == pytest.approx(ref["pes"]["three_sigma_um"], rel=1e-6)
    assert s["details"]["controller"]["telemetry_names"] == ["e_nm", "integral_a", "u_ff_a"]


def test_a_law_that_raises_ends_the_two_process_run_in_order(tmp_path, capsys) -> None:
    f = _law_file(tmp_path, BAD["raises"][0].replace("k == 37", "k == 400"))
    rc = main(["run", "--controller", f"{f}:Bad", "--scenario", "runout", "--mode", "lockstep", "--duration", "0.1",
               "--bus", _bus(), "--json"])
    cap = capsys.readouterr()
    assert rc == 3, cap.err
    assert "law Bad raised at sample 400: RuntimeError: my filter blew up" in cap.err
    assert "Traceback" not in cap.err
    doc = json.loads(cap.out)
    assert doc["outcome"]["status"] == "failed"
    assert "law Bad raised at sample 400" in (doc["details"]["controller"]["fault"] or "")


def test_law_failed_is_not_a_user_error() -> None:
    assert not issubclass(LawFailed, UserError)        # exit 3, not 2


def test_a_batch_of_pid_notch_is_its_runs_one_at_a_time(tmp_path) -> None:
    """step_batch (the law on arrays) against the same law run after run (the path of a law
    without step_batch): the same PES per run."""
    from rt_controller.robust import load_perturbation, perturbed_params, run_seeds
    from rt_controller.simulate import _run_one_at_a_time

    scn = load_scenario("runout", duration_s=0.05)
    params = perturbed_params(scn, load_perturbation("default"), 3, 0)
    seeds = run_seeds(scn, 3)
    st = controller_setup(PID, scn)
    batch = run_closed_loop(scn, PID, params=params, seeds=seeds, full_record=False, setup=st)
    one = _run_one_at_a_time(scn, PID, params, seeds, st, None, None, scn.seed, False)
    assert one.meta["one_at_a_time"] and "one_at_a_time" not in batch.meta
    assert np.all(np.isfinite(batch.u)) and np.any(batch.u[:, 0] != batch.u[:, 1])    # three different plants
    np.testing.assert_allclose(batch.y_m, one.y_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(batch.u, one.u, rtol=1e-6, atol=1e-9)


def test_robust_tolerance_and_demo_take_a_users_law(tmp_path, capsys) -> None:
    f = _law_file(tmp_path, GOOD)
    rc = main(["robust", "--controller", f"{f}:Hold", "--scenario", "runout", "--runs", "2", "--json"])
    cap = capsys.readouterr()
    doc = json.loads(cap.out)
    assert doc["runs"] == 2 and len(doc["per_run"]) == 2          # this PD is not robust: some perturbed plants fail
    assert rc == (0 if doc["passed_runs"] == 2 else 4)
    assert all(r["verdict"] == "pass" or r["reason"] for r in doc["per_run"])
    assert "Hold has no step_batch(): robust runs it one run at a time" in cap.err
    rc = main(["tolerance", "--controller", PID, "--scenario", "runout", "--delay", "0:1:1", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and [p["verdict"] for p in doc["points"]] == ["pass", "pass"]
    rc = main(["demo", "--controller", PID, "--mode", "lockstep", "--duration", "0.05", "--out-dir", str(tmp_path),
               "--bus", _bus(), "--json"])
    cap = capsys.readouterr()
    doc = json.loads(cap.out)
    assert doc["controller"] == "PidNotch" and "== the loop: PidNotch on idcarc_drive ==" in cap.err


def test_a_package_law_runs_in_the_controller_process(tmp_path, monkeypatch) -> None:
    """package.module:Class found on this process's sys.path only: the controller process finds it too."""
    from hdd_hil.launcher import RunRequest, run

    pkg = tmp_path / "mylaws2"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    _law_file(pkg, GOOD, "pd.py")
    monkeypatch.syspath_prepend(str(tmp_path))
    s = run(RunRequest(controller="mylaws2.pd:Hold", scenario="runout", mode="lockstep", bus=_bus(),
                       duration_s=0.05)).summary
    assert s["verdict"] == "pass" and s["controller"] == "Hold"


def test_pid_notch_in_real_time() -> None:
    """Real time over the host-local bus: every sample answered within the period. On this
    shared VM a host stall can still lose the run: then it must say so (exit 5's reason)."""
    from hdd_hil.launcher import RunRequest, run

    s = run(RunRequest(controller=PID, scenario="runout", bus=_bus())).summary
    assert s["controller"] == "PidNotch" and s["outcome"]["status"] == "completed"
    assert s["timing"]["compute_us"]["p50"] < 1e6 / s["rate_hz"]
    if s["verdict"] != "pass":
        assert s["rig"]["reason"] and "the rig could not hold real time" in s["reason"], s["reason"]
        pytest.skip(f"this machine stalled the run: {s['reason']}")
    # offline 7.41 %; in real time 8.3-10.8 % measured here, with the machine's load (a command
    # held a period or two by a late wake-up): the loop must stay well inside the track
    assert s["pes"]["three_sigma_pct_track"] < 15.0


def test_a_law_that_raises_in_real_time_ends_the_run_with_the_plant_safe(tmp_path, capsys) -> None:
    f = _law_file(tmp_path, BAD["raises"][0].replace("k == 37", "k == 2000"))
    rc = main(["run", "--controller", f"{f}:Bad", "--scenario", "runout", "--bus", _bus(), "--json"])
    cap = capsys.readouterr()
    assert rc == 3, cap.err
    assert "law Bad raised at sample 2000: RuntimeError: my filter blew up" in cap.err and "Traceback" not in cap.err
    doc = json.loads(cap.out)
    assert doc["outcome"]["status"] == "failed"
    assert "the controller reported FAULT" in (doc["details"]["plant"]["reason"] or doc["outcome"]["reason"])
    assert doc["frames"]["cmd_received"] <= 2001          # nothing after the failing sample


def test_pid_notchs_measured_loop_agrees_with_its_linear_part(capsys) -> None:
    """hdd-hil measure (issue 22) excites the loop the law closes and estimates L from the plant's
    records: the margins measured agree with those of linear() within measure's tolerances."""
    rc = main(["measure", "--controller", PID, "--mode", "offline", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["agreement"]["within_tolerance"], doc["agreement"]
    assert doc["measured"]["gain_margin_db"] >= 6.0 and doc["measured"]["phase_margin_deg"] >= 30.0


def test_a_law_without_linear_part_is_measured_at_a_given_level(tmp_path, capsys) -> None:
    f = _law_file(tmp_path, GOOD)
    rc = main(["measure", "--controller", f"{f}:Hold", "--mode", "offline", "--json"])
    err = capsys.readouterr().err
    assert rc == 2 and "has no linear()" in err and "--amplitude" in err
    rc = main(["measure", "--controller", f"{f}:Hold", "--mode", "offline", "--amplitude", "0.02", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert doc["predicted"] is None and doc["agreement"] is None          # nothing to predict it from
    assert 100.0 < doc["measured"]["crossover_hz"] < 5000.0 and np.isfinite(doc["measured"]["gain_margin_db"])
