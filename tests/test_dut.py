"""A controller under test of its own on the servo bus (``run --controller external``, docs/dut.md):
the C example (examples/c_dut) built with the system compiler and run against the plant."""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from hdd_core.errors import UserError
from hdd_hil.launcher import RunFailed, RunRequest, run
from rt_controller.scenario import load_scenario
from rt_controller.simulate import run_closed_loop, summarize

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(shutil.which("cc") is None or shutil.which("make") is None,
                                reason="no C compiler or make on this machine")


@pytest.fixture(scope="module")
def dut(tmp_path_factory) -> Path:
    """examples/c_dut built with its Makefile, in a copy (the checkout may be read-only)."""
    d = tmp_path_factory.mktemp("c_dut")
    for f in ("dut.c", "Makefile", "coeffs.txt"):
        shutil.copy(ROOT / "examples" / "c_dut" / f, d / f)
    r = subprocess.run(["make", "-C", str(d), "dut"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return d / "dut"


def _bus() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"udp_multicast:239.74.163.2:{s.getsockname()[1]}"


def test_the_c_example_in_lockstep_is_the_design_layers_msc_law(dut) -> None:
    """In lockstep the plant applies each answer at the scenario's fixed delay: the C law (lead +
    integral + notches, coefficients from the MSC design) gives the PES of the MSC object offline."""
    res = run(RunRequest(controller="external", dut_cmd=str(dut), scenario="runout", mode="lockstep", bus=_bus(),
                         duration_s=0.2))
    s = res.summary
    ref = summarize(load_scenario("runout", duration_s=0.2), run_closed_loop(load_scenario("runout", duration_s=0.2),
                                                                             "msc"))
    assert s["verdict"] == "pass" and s["frames"]["cmd_received"] == s["timing"]["samples"]
    assert s["frames"]["bad"] == 0 and sum(s["frames"]["rejected"].values()) == 0
    assert s["pes"]["three_sigma_um"] == pytest.approx(ref["pes"]["three_sigma_um"], rel=0.01)
    assert s["controller"].startswith("external (") and s["details"]["controller"]["status"] == "external"


def test_the_c_example_in_real_time_over_the_host_local_bus(dut) -> None:
    """Real time: every sample answered, every frame checks; the verdict is the plant's. On this
    shared VM a host stall can still lose the run: then it must say so (exit 5's reason), never
    blame the law."""
    res = run(RunRequest(controller="external", dut_cmd=str(dut), scenario="runout", bus=_bus()))
    s = res.summary
    n = s["timing"]["samples"]
    assert n == s["details"]["n_steps"] and s["outcome"]["status"] == "completed"
    assert s["frames"]["cmd_received"] >= n - 2 and s["frames"]["bad"] == 0
    assert s["timing"]["round_trip_us"]["p50"] < 1e6 / s["rate_hz"]      # answered within the period
    if s["verdict"] != "pass":
        assert s["rig"]["reason"] and "the rig could not hold real time" in s["reason"], s["reason"]
        pytest.skip(f"this machine stalled the run: {s['reason']}")
    assert s["rig"]["held_real_time"]


def test_a_controller_already_on_the_bus_is_waited_for(dut) -> None:
    """Without --dut-cmd the plant waits for a controller on the named bus with the run's data ID."""
    bus = _bus()
    env = {**os.environ, "HDD_HIL_BUS": bus, "HDD_HIL_DATA_ID": "4242"}
    proc = subprocess.Popen([str(dut)], env=env, stderr=subprocess.PIPE, text=True)
    try:
        res = run(RunRequest(controller="external", scenario="runout", mode="lockstep", bus=bus, data_id=4242,
                             duration_s=0.05))
        assert res.summary["verdict"] == "pass" and res.summary["frames"]["cmd_received"] == res.summary["timing"]["samples"]
        assert proc.wait(timeout=10) == 0           # it got RunControl STOP and said STOPPED
        assert "samples answered" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_bad_external_controllers_are_one_line(dut, tmp_path) -> None:
    with pytest.raises(UserError, match="is not an executable file or a command on PATH"):
        run(RunRequest(controller="external", dut_cmd="/nonexistent/dut", scenario="runout"))
    with pytest.raises(UserError, match="seeks"):
        run(RunRequest(controller="external", dut_cmd=str(dut), scenario="set1"))
    with pytest.raises(UserError, match="name the bus the controller under test is on"):
        run(RunRequest(controller="external", scenario="runout"))
    with pytest.raises(UserError, match="--dut-cmd needs --controller external"):
        run(RunRequest(controller="idcarc", dut_cmd=str(dut), scenario="runout"))
    # a controller that gives up at once (no bus in its environment it can open): the run fails, naming it
    bad = tmp_path / "bad_dut.sh"
    bad.write_text("#!/bin/sh\necho 'my dut: cannot find my coefficients' >&2\nexit 2\n")
    bad.chmod(0o755)
    with pytest.raises(RunFailed, match="controller exit 2: my dut: cannot find my coefficients"):
        run(RunRequest(controller="external", dut_cmd=str(bad), scenario="runout", bus=_bus(), ready_timeout_s=10))


def test_cli_external_run_json(dut, capsys) -> None:
    from hdd_hil.cli import main

    rc = main(["run", "--controller", "external", "--dut-cmd", str(dut), "--scenario", "runout", "--mode", "lockstep",
               "--duration", "0.05", "--bus", _bus(), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["verdict"] == "pass"
    compute = doc["timing"]["compute_us"]["p50"]
    assert compute is None or compute != compute       # the plant's side alone: no compute time of the controller
