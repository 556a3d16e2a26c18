"""The many-machines path: a zenoh router in its own process; the publishers of two rigs
and the recorder all join it with --zenoh-connect; one recording holds both rigs."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from telemetry.recorder import RecorderProcess
from telemetry.review import load_recording, review_file
from telemetry.viewer import free_port

PY = sys.executable


@pytest.fixture
def router():
    port = free_port()
    proc = subprocess.Popen([PY, "-m", "telemetry.zenoh_session", "--listen", f"tcp/127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert line.startswith("router: ready"), proc.stderr.read()
    yield f"tcp/127.0.0.1:{port}", port
    proc.terminate()
    proc.wait(timeout=10)


def test_router_refuses_non_loopback_listen():
    r = subprocess.run([PY, "-m", "telemetry.zenoh_session", "--listen", "tcp/0.0.0.0:7447"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not on loopback" in r.stderr


def test_two_rigs_through_one_router(router, tmp_path):
    endpoint, port = router
    out = tmp_path / "two_rigs.rrd"
    rp = RecorderProcess(out, expect_streams=8, timeout_s=30, zenoh_args=["--zenoh-connect", endpoint],
                         stderr=subprocess.PIPE)
    ready = rp.wait_ready(60)
    assert ready["selector"] == "hdd/**"
    pubs = []
    for rig, ctrl in (("rigA", "idcarc"), ("rigB", "arc")):
        for node in ("plant", "controller"):
            pubs.append(subprocess.Popen(
                [PY, "-m", "telemetry.synthetic", "--node", node, "--rig", rig, "--controller", ctrl,
                 "--scenario", "runout", "--speed", "3", "--zenoh-connect", endpoint],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    results = []
    for p in pubs:
        o, e = p.communicate(timeout=120)
        assert p.returncode == 0, e
        results.append(json.loads(o.strip().splitlines()[-1]))
    report = rp.wait(90)
    n = results[0]["n"]
    assert report["complete"], report
    assert sorted({s["rig"] for s in report["streams"]}) == ["rigA", "rigB"]
    assert len(report["streams"]) == 8
    assert all(s["received_samples"] == s["expected_samples"] == n for s in report["streams"])
    # the recorder joined the router only: it listened on nothing of its own
    rigs = load_recording(out)
    assert sorted(rigs) == ["rigA", "rigB"]
    own = {r["meta"]["controller"].lower(): r["summary"] for r in results}
    for rig, ctrl in (("rigA", "idcarc"), ("rigB", "arc")):
        doc, rd = review_file(out, rig)
        assert doc["rig"] == rig and doc["controller"].lower() == ctrl and doc["complete"] is True
        assert np.array_equal(rd.streams[("plant", "plant")].k, np.arange(n))
        assert doc["indices"]["L2_e"] == pytest.approx(own[ctrl]["indices"]["L2_e"], rel=1e-12)
    # both rigs in one file: review must be told which
    r = subprocess.run([PY, "-m", "hdd_hil.cli", "review", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "rigA, rigB" in r.stderr
