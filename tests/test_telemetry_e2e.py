"""telemetry end to end: publisher processes -> zenoh -> recorder process -> .rrd -> review.

Every process is a real OS process on loopback (no multicast); the recordings are
read back with rerun's own API (rr.server.Server on 127.0.0.1)."""
from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from telemetry import layout
from telemetry.recorder import RecorderProcess
from telemetry.review import INDEX_KEYS, PES_KEYS, load_recording, review_file
from telemetry.synthetic import node_arrays, simulate
from telemetry.viewer import free_port

PY = sys.executable
SCENARIO = "runout"          # 21 revolutions, 6930 samples at the plant's 19.9 kHz
SPEED = "3"                  # x real time


def _synthetic(node, port=None, connect=None, rig="rig0", controller="idcarc", extra=()):
    cmd = [PY, "-m", "telemetry.synthetic", "--node", node, "--rig", rig, "--scenario", SCENARIO,
           "--controller", controller, "--speed", SPEED, *extra]
    cmd += ["--zenoh-connect", connect] if connect else ["--zenoh-port", str(port)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc, timeout=120):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def _record(tmp_path, name, nodes, *, controller="idcarc", expect=4, extra=None):
    port = free_port()
    out = tmp_path / f"{name}.rrd"
    rp = RecorderProcess(out, expect_streams=expect, timeout_s=30, zenoh_args=["--zenoh-port", str(port)],
                         stderr=subprocess.PIPE)
    rp.wait_ready(60)
    procs = [_synthetic(n, port, controller=controller, extra=(extra or {}).get(n, ())) for n in nodes]
    results = [_finish(p) for p in procs]
    report = rp.wait(90)
    assert rp.proc.returncode == 0
    return out, report, results


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("telemetry")
    t0 = time.monotonic()
    idcarc = _record(tmp, "idcarc", ["plant", "controller"], controller="idcarc")
    arc = _record(tmp, "arc", ["both"], controller="arc")
    print(f"recordings made in {time.monotonic() - t0:.1f} s")
    return {"idcarc": idcarc, "arc": arc}


def test_two_node_run_is_recorded_completely(runs):
    out, report, results = runs["idcarc"]
    n = results[0]["n"]
    assert n > 5000
    assert report["complete"] and report["gaps"] == 0 and report["reason"] == "end of stream", json.dumps(report)[:3000]
    keys = sorted(s["key"] for s in report["streams"])
    assert keys == ["hdd/rig0/controller/controller", "hdd/rig0/controller/timing",
                    "hdd/rig0/plant/plant", "hdd/rig0/plant/timing"]
    for s in report["streams"]:
        assert s["received_samples"] == s["expected_samples"] == n, s
    # every sample of every signal is in the recording, bit for bit
    rd = load_recording(out)["rig0"]
    scn, rec, _ = simulate(SCENARIO, "idcarc")
    for node in ("plant", "controller"):
        arrays = node_arrays(scn, rec, node)
        for group, a in arrays.items():
            sd = rd.streams[(node, group)]
            assert np.array_equal(sd.k, np.arange(n))
            for j, ch in enumerate(layout.channels_of(group)):
                assert sd.valid[ch].all(), (node, group, ch)
                assert np.array_equal(sd.x[ch], a[:, j]), (node, group, ch)


def test_indices_from_the_recording_equal_the_processes_own(runs):
    out, report, results = runs["idcarc"]
    own = results[0]["summary"]                   # what the publishing process computed (simulate.summarize)
    doc, _ = review_file(out)
    assert doc["analysis"].startswith("simulate.summarize")
    assert doc["controller"] == own["controller"] and doc["scenario"] == own["scenario"]
    assert doc["stable"] is own["stable"] is True
    for k in INDEX_KEYS:
        assert doc["indices"][k] == pytest.approx(own["indices"][k], rel=1e-12, abs=0), k
    for k in PES_KEYS:
        a, b = doc["pes"][k], own["pes"][k]
        if isinstance(b, (int, float)) and not isinstance(b, bool):
            assert a == pytest.approx(b, rel=1e-12, abs=0, nan_ok=True), k
        else:
            assert a == b, k
    n = results[0]["n"]
    assert doc["samples_analysed"] == n
    assert all(v["received"] == v["expected"] == n for v in doc["samples"].values())
    assert len(doc["samples"]) == sum(len(layout.GROUPS[g][1]) for g in ("plant", "controller")) + 2 * len(layout.GROUPS["timing"][1])
    assert doc["gaps"] == [] and doc["complete"] is True
    assert set(doc["timing"]) == {"plant", "controller"}
    assert doc["timing"]["plant"]["round_trip"]["n"] == n


def test_dropped_blocks_are_reported_as_gaps(tmp_path):
    # plant: lose DATA block 3 of "plant" and block 5 of "timing"; controller: lose its last block
    out, report, results = _record(tmp_path, "gaps", ["plant", "controller"], extra={
        "plant": ["--drop", "plant:3", "--drop", "timing:5"], "controller": ["--drop", "controller:69"]})
    n = results[0]["n"]
    blk = results[0]["publishers"]["plant"]["block"]
    assert n == 6930 and blk == 100              # block 69 is the last (30 samples)
    by_key = {s["key"]: s for s in report["streams"]}
    assert not report["complete"] and report["gaps"] == 3
    g = by_key["hdd/rig0/plant/plant"]["gaps"]
    assert len(g) == 1 and g[0]["missing_blocks"] == 1 and g[0]["from_sample"] == 3 * blk \
        and g[0]["to_sample"] == 4 * blk and g[0]["missing_samples"] == blk
    assert by_key["hdd/rig0/plant/plant"]["received_samples"] == n - blk
    assert by_key["hdd/rig0/plant/plant"]["expected_samples"] == n
    g = by_key["hdd/rig0/plant/timing"]["gaps"]
    assert len(g) == 1 and g[0]["from_sample"] == 5 * blk
    g = by_key["hdd/rig0/controller/controller"]["gaps"]
    assert len(g) == 1 and g[0]["at_end"] and g[0]["from_sample"] == 69 * blk and g[0]["missing_samples"] == 30
    assert by_key["hdd/rig0/controller/timing"]["complete"]
    # written into the recording: text log events and the recorder's document
    rd = load_recording(out)["rig0"]
    gap_events = [t for _, lv, t in rd.events if t.startswith("GAP")]
    assert len(gap_events) == 3 and all(lv == "WARN" for _, lv, t in rd.events if t.startswith("GAP"))
    doc, _ = review_file(out)
    assert sorted((x["stream"], x["from_sample"]) for x in doc["gaps"]) == \
        [("controller/controller", 6900), ("plant/plant", 300), ("plant/timing", 500)]
    assert doc["samples"]["plant/plant/pes"] == {"received": n - blk, "expected": n}
    assert doc["complete"] is False


REVIEW_KEYS = {"controller", "scenario", "plant", "verdict", "stable", "reason", "diverged_at_s", "checks", "seed",
               "rate_hz", "clamps", "indices", "pes", "settle_time_s",
               "units", "samples", "samples_analysed", "gaps", "timing", "events", "analysis", "recording", "rig",
               "complete", "truncated"}


def test_review_json_keys_are_stable(runs):
    out = runs["idcarc"][0]
    r = subprocess.run([PY, "-m", "hdd_hil.cli", "review", str(out), "--json"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert set(doc) == REVIEW_KEYS
    assert set(doc["indices"]) == set(INDEX_KEYS)
    assert set(doc["pes"]) == set(PES_KEYS)
    assert set(doc["samples"]["plant/plant/pes"]) == {"received", "expected"}
    assert set(doc["timing"]["controller"]["compute_time"]) >= {"n", "p50_us", "p99_us", "max_us", "hist"}


def test_review_vs_side_by_side(runs, tmp_path):
    a, b = runs["idcarc"][0], runs["arc"][0]
    rep = tmp_path / "rep"
    r = subprocess.run([PY, "-m", "hdd_hil.cli", "review", str(a), "--vs", str(b), "--json", "--out-dir", str(rep)],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert set(doc) == {"a", "b", "b_minus_a"}
    assert doc["a"]["controller"].lower() == "idcarc" and doc["b"]["controller"].lower() == "arc"
    assert set(doc["a"]) == set(doc["b"]) == REVIEW_KEYS
    own_arc = runs["arc"][2][0]["summary"]
    assert doc["b"]["indices"]["L2_e"] == pytest.approx(own_arc["indices"]["L2_e"], rel=1e-12)
    d = doc["b_minus_a"]["indices"]["L2_e"]
    assert d == pytest.approx(doc["b"]["indices"]["L2_e"] - doc["a"]["indices"]["L2_e"])
    md = (rep / "report.md").read_text()
    assert "idcarc" in md.lower() and "| arc /" in md.lower() and "| L2[e] | µm |" in md and "verdict" in md
    for png in ("pes_vs.png", "timing_vs.png"):
        from matplotlib.image import imread
        img = imread(rep / png)
        assert img.shape[0] > 300 and img[..., :3].std() > 0.05, png


def test_review_markdown_and_png(runs, tmp_path):
    r = subprocess.run([PY, "-m", "hdd_hil.cli", "review", str(runs["arc"][0]), "--out-dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "# Recording review" in r.stdout and (tmp_path / "report.md").exists()
    assert (tmp_path / "pes.png").stat().st_size > 10_000 and (tmp_path / "timing.png").stat().st_size > 10_000
