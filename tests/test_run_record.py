"""``hdd-hil run --record``: the two-process runner with its telemetry (docs/telemetry.md).

Plant and controller publish through zenoh (each through its sidecar process, reading the
node's records from shared memory), the launcher's recorder process writes the .rrd, and
the recording is read back with rerun's own API (telemetry.review).  Every run has its
own bus port and its own zenoh port, so concurrent test sessions never hear each other;
everything stays on loopback.  Timing values are never asserted (shared VM).
"""
from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from hdd_hil import cli
from hdd_hil.launcher import RunFailed, RunRequest, TelemetryOptions, run
from rt_controller.scenario import load_scenario
from rt_controller.simulate import run_closed_loop
from telemetry import layout
from telemetry.recorder import RecorderProcess
from telemetry.review import INDEX_KEYS, PES_KEYS, load_recording, review_file

STREAMS = ["controller/controller", "controller/timing", "plant/plant", "plant/timing"]
N_SIGNALS = sum(len(layout.GROUPS[g][1]) for g in ("plant", "controller")) + 2 * len(layout.GROUPS["timing"][1])


from edge_support import free_port as _free_port  # noqa: E402
from edge_support import own_bus as _bus  # noqa: E402


def _zport() -> str:
    return str(_free_port(socket.SOCK_STREAM))


def _run_cli(argv, capsys) -> tuple[int, dict | str, str]:
    status = cli.main(argv)
    out = capsys.readouterr()
    if "--json" in argv:
        return status, json.loads(out.out), out.err
    return status, out.out, out.err


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:      # a zombie of ours is not alive
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


# ------------------------------------------------------------------ lockstep: the recording == the run
@pytest.fixture(scope="module")
def lockstep_recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run_record")
    rrd = tmp / "lockstep.rrd"
    # the CLI path, as a user types it (a subprocess: its stdout is the JSON document)
    r = subprocess.run([sys.executable, "-m", "hdd_hil.cli", "run", "--controller", "idcarc", "--scenario", "runout",
                        "--mode", "lockstep", "--duration", "0.1", "--bus", _bus(), "--out", str(rrd),
                        "--zenoh-port", _zport(), "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout), rrd, r.stderr


def test_lockstep_record_holds_every_sample_of_every_signal(lockstep_recorded):
    summary, rrd, err = lockstep_recorded
    n = summary["timing"]["samples"]
    scn = load_scenario("runout", duration_s=0.1)
    assert n == scn.n_steps > 1000 and summary["stable"] is True
    assert "recorder ready" in err and str(rrd) in err
    tm = summary["telemetry"]
    assert tm["recording"] == str(rrd) and rrd.stat().st_size > 10_000
    assert tm["complete"] is True and tm["gaps"] == 0 and tm["put_errors"] == 0
    assert sorted(tm["streams"]) == STREAMS
    assert all(s["received_samples"] == s["expected_samples"] == n and s["lost_blocks"] == 0
               for s in tm["streams"].values()), tm["streams"]
    assert len(tm["samples"]) == N_SIGNALS
    assert all(v == {"received": n, "expected": n} for v in tm["samples"].values())
    # read back with rerun's API: every sample index, every channel, no nulls
    rd = load_recording(rrd)["rig0"]
    assert sorted(f"{a}/{b}" for a, b in rd.streams) == STREAMS
    for (node, group), sd in rd.streams.items():
        assert np.array_equal(sd.k, np.arange(n)), (node, group)
        for ch in layout.channels_of(group):
            assert sd.valid[ch].all(), (node, group, ch)
    # lockstep reproduces simulate bit for bit, so the recorded signals are simulate's
    ref = run_closed_loop(scn, "idcarc")
    plant, ctrl = rd.streams[("plant", "plant")].x, rd.streams[("controller", "controller")].x
    assert np.array_equal(plant["measured_position"], ref.y_m[:n])
    assert np.array_equal(plant["applied_current"], ref.u[:n])
    assert np.array_equal(plant["true_position"], ref.y[:n])
    assert np.array_equal(ctrl["theta_hat_0"], ref.theta[:n, 0])
    # the recorder wrote no gap into the recording
    assert not [t for _, _, t in rd.events if t.startswith("GAP")]


def test_lockstep_indices_from_the_recording_equal_the_run_summary(lockstep_recorded):
    summary, rrd, _ = lockstep_recorded
    doc, _ = review_file(rrd)
    assert doc["analysis"].startswith("simulate.summarize with scenario 'runout'")
    assert doc["complete"] is True and doc["gaps"] == []
    assert doc["controller"] == summary["controller"] == "IDCARC"
    assert doc["stable"] is summary["stable"] is True
    assert doc["samples_analysed"] == summary["timing"]["samples"]
    for k in INDEX_KEYS:
        assert math.isfinite(summary["indices"][k])
        assert doc["indices"][k] == pytest.approx(summary["indices"][k], rel=1e-9, abs=0), k
    for k in PES_KEYS:
        a, b = doc["pes"][k], summary["pes"][k]
        if isinstance(b, (int, float)) and not isinstance(b, bool):
            assert a == pytest.approx(b, rel=1e-9, abs=0, nan_ok=True), k
        else:
            assert a == b, k
    # the review's per-signal counts are the run summary's
    assert {k: v for k, v in doc["samples"].items()} == summary["telemetry"]["samples"]


def test_lockstep_record_telemetry_cost_is_reported(lockstep_recorded):
    summary, _, _ = lockstep_recorded
    tm = summary["telemetry"]
    assert tm["offload"] == "sidecar" and tm["rig"] == "rig0"
    for node in ("plant", "controller"):
        v = tm["ns_per_sample"][node]
        assert v is not None and 0 < v < 1e9, (node, v)
        c = tm["call_us"][node]
        assert 0 < c["p50"] <= c["p99"] <= c["p999"] <= c["max"]
        st = tm["nodes"][node]
        assert st["status"] == "closed" and st["matched"] is True and st["node"] == node
        assert st["samples"] == 2 * summary["timing"]["samples"]       # two groups per node
        assert tm["sidecar_cpu_s"][node] is not None
    assert tm["blocks"] == sum(s["received_blocks"] for s in tm["streams"].values()) > 0
    # the loop measured every hook call: publish_us covers every sample
    pu = summary["details"]["publish_us"]
    assert all(pu[n]["p50"] > 0 for n in ("plant", "controller"))


# ------------------------------------------------------------------ realtime, table output
def test_realtime_record_completes_and_shows_the_cost(tmp_path, capsys):
    rrd = tmp_path / "rt.rrd"
    status, out, err = _run_cli(["run", "--controller", "idcarc", "--scenario", "timing", "--duration", "0.3",
                                 "--bus", _bus(), "--out", str(rrd), "--zenoh-port", _zport(),
                                 "--rig", "bench-1", "--timeout", "5"], capsys)
    assert status == 0, err
    assert "telemetry rig bench-1:" in out and "per sample in the loop" in out
    assert f"recording {rrd}: complete, 0 gap(s)" in out
    rd = load_recording(rrd)
    assert list(rd) == ["bench-1"]
    n = load_scenario("timing", duration_s=0.3).n_steps
    for (node, group), sd in rd["bench-1"].streams.items():
        assert len(sd.k) == n and np.array_equal(sd.k, np.arange(n)), (node, group)


def test_realtime_record_json_summary(tmp_path, capsys):
    rrd = tmp_path / "rt.rrd"
    status, doc, err = _run_cli(["run", "--controller", "idcarc", "--scenario", "timing", "--duration", "0.3",
                                 "--bus", _bus(), "--out", str(rrd), "--zenoh-port", _zport(), "--timeout", "5",
                                 "--json"], capsys)
    assert status == 0, err
    n = doc["timing"]["samples"]
    assert doc["mode"] == "realtime" and n == load_scenario("timing", duration_s=0.3).n_steps
    tm = doc["telemetry"]
    assert tm["complete"] is True and tm["gaps"] == 0
    assert all(v == {"received": n, "expected": n} for v in tm["samples"].values()) and len(tm["samples"]) == N_SIGNALS
    for node in ("plant", "controller"):
        assert tm["ns_per_sample"][node] > 0
    assert tm["target_ns_per_sample"] == 2000.0
    assert tm["recorder"]["reason"] == "end of stream" and tm["recorder"]["bad_messages"] == 0


# ------------------------------------------------------------------ without --record: no telemetry at all
def test_run_without_record_opens_no_zenoh_session():
    res = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", bus=_bus(), duration_s=0.005))
    assert "telemetry" not in res.summary
    assert "telemetry" not in res.plant_meta and "telemetry" not in res.controller_meta
    assert not res.plant["pub_ns"].any() and not res.controller["pub_ns"].any()   # no hook was installed
    assert res.recorder_report is None and res.recorder_ready is None
    assert math.isnan(res.summary["details"]["publish_us"]["plant"]["p50"])


def test_node_without_telemetry_never_imports_zenoh():
    # the node mains' option parsing and setup import the telemetry package, not zenoh
    code = ("import sys; from rt_plant.__main__ import main; from rt_controller.__main__ import main as m2; "
            "import telemetry.hooks; assert 'zenoh' not in sys.modules and 'rerun' not in sys.modules; print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


# ------------------------------------------------------------------ --telemetry: publish, record elsewhere
def test_telemetry_only_publishes_to_a_separate_recorder(tmp_path):
    port = _zport()
    rrd = tmp_path / "separate.rrd"
    rp = RecorderProcess(rrd, expect_streams=4, timeout_s=60, zenoh_args=["--zenoh-port", port],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        rp.wait_ready(60)
        res = run(RunRequest(controller="arc", scenario="set1", mode="lockstep", bus=_bus(), duration_s=0.01,
                             telemetry=TelemetryOptions(port=int(port))))
        report = rp.wait(60)
    finally:
        rp.stop()
    tm = res.summary["telemetry"]
    assert tm["recording"] is None and tm["complete"] is None and tm["recorder"] is None
    assert tm["nodes"]["plant"]["matched"] is True and tm["nodes"]["controller"]["matched"] is True
    n = res.summary["timing"]["samples"]
    assert report["complete"] and [s["received_samples"] for s in report["streams"]] == [n] * 4
    doc, _ = review_file(rrd)
    assert doc["controller"] == "ARC"
    for k in INDEX_KEYS:
        assert doc["indices"][k] == pytest.approx(res.summary["indices"][k], rel=1e-9, abs=0), k


# ------------------------------------------------------------------ failures
def test_a_dying_controller_stops_the_recorder_too(tmp_path):
    rrd = tmp_path / "dies.rrd"
    seen = {}

    def kill_controller(nodes, _choice):
        nodes["controller"].proc.kill()

    def on_recorder(ready):
        seen.update(ready)

    with pytest.raises(RunFailed) as exc:
        run(RunRequest(controller="idcarc", scenario="timing", duration_s=5.0, bus=_bus(), timeout_s=0.5,
                       telemetry=TelemetryOptions(record=str(rrd), port=int(_zport()))),
            on_start=kill_controller, on_recorder=on_recorder)
    assert "controller" in exc.value.reason
    assert seen.get("pid") and not _pid_alive(seen["pid"])         # the recorder is gone
    assert rrd.exists()
    tm = (exc.value.summary or {}).get("telemetry")
    assert tm is not None and tm["recorder"] is not None          # its report made it into the summary


@pytest.mark.parametrize("argv, message", [
    (["--zenoh-listen", "tcp/127.0.0.1:7460", "--telemetry"], "--zenoh-listen"),
    (["--web-port", "8000", "--out", "x.rrd"], "--web-port needs --serve"),
    (["--rig", "rigA"], "need --out FILE.rrd"),
    (["--out", "/nonexistent-dir/x.rrd"], "does not exist"),
    (["--out", "x.txt"], ".rrd"),
    (["--telemetry", "--rig", "bad/rig"], "--rig"),
])
def test_telemetry_usage_errors(argv, message, capsys):
    status = cli.main(["run", "--controller", "idcarc", "--scenario", "set1", "--bus", _bus(), *argv])
    err = capsys.readouterr().err
    assert status == 2 and message in err, err


# ------------------------------------------------------------------ the many-machines path, through a router
def test_record_through_a_router(tmp_path):
    port = _zport()
    router = subprocess.Popen([sys.executable, "-m", "telemetry.zenoh_session", "--listen", f"tcp/127.0.0.1:{port}"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert router.stdout.readline().startswith("router: ready"), router.stderr.read()
        rrd = tmp_path / "routed.rrd"
        res = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", bus=_bus(), duration_s=0.01,
                             telemetry=TelemetryOptions(record=str(rrd), rig="routed",
                                                        connect=[f"tcp/127.0.0.1:{port}"])))
    finally:
        router.terminate()
        router.wait(timeout=10)
    tm = res.summary["telemetry"]
    n = res.summary["timing"]["samples"]
    assert tm["complete"] is True and sorted(tm["streams"]) == STREAMS
    assert all(v == {"received": n, "expected": n} for v in tm["samples"].values())
    for node in ("plant", "controller"):
        assert tm["nodes"][node]["session"]["connect"] == [f"tcp/127.0.0.1:{port}"]
    assert list(load_recording(rrd)) == ["routed"]
