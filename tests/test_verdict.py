"""The verdict: growth, off-track, settling and divergence are failures; noise and bursts are not."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hdd_scenario.verdict import RULES, judge, settle_index

PITCH, DT = 1e-6, 1 / 19926.5
REPO = Path(__file__).resolve().parents[1]


def _judge(pes, **kw):
    n = len(pes)
    args = dict(e=-pes, pes=pes, u=np.zeros(n), dt=DT, i_max=1.0, pitch=PITCH, windows=[(0, n)],
                seek_starts=[None], diverged=False, n_valid=n)
    args.update(kw)
    return judge(**args)


def test_settle_index():
    x = np.array([5, 0.2, 0.1, 0.1, 3, 0.1, 0.1, 0.1, 0.1])
    assert settle_index(x, 0.5, 3) == 1            # 3 samples in a row within the band: settled
    assert settle_index(x, 0.5, 4) == 5
    assert settle_index(x, 0.5, 1) == 1
    assert settle_index(np.full(4, 9.0), 0.5, 2) == -1
    assert settle_index(np.array([0.1, 0.1]), 0.5, 20) == 0


def test_stationary_noise_passes():
    pes = 0.03 * PITCH * np.random.default_rng(1).standard_normal(8000)
    v = _judge(pes)
    assert v["verdict"] == "pass" and v["stable"] and v["growth"]["judged"]
    assert v["offtrack_samples"] == 0


def test_exponential_growth_is_unstable():
    k = np.arange(8000)
    pes = 0.02 * PITCH * np.exp(k * DT / 0.1) * np.sin(2 * np.pi * 2200 * k * DT)   # a 2.2 kHz mode, tau 0.1 s
    v = _judge(pes)
    assert v["verdict"] == "fail" and not v["stable"] and v["reason"].startswith("growing")


def test_a_burst_is_not_growth():
    rng = np.random.default_rng(2)
    k = np.arange(8000)
    pes = 0.02 * PITCH * rng.standard_normal(8000)
    pes[4000:] += 0.2 * PITCH * np.exp(-(k[4000:] - 4000) * DT / 0.01)        # a step, recovered
    v = _judge(pes)
    assert v["stable"] and v["verdict"] == "pass"


def test_short_windows_do_not_judge_growth():
    k = np.arange(400)
    pes = 0.01 * PITCH * np.exp(k * DT / 0.004)
    pes = np.minimum(pes, 0.09 * PITCH)
    v = _judge(pes)
    assert v["growth"]["judged"] is False and v["verdict"] == "pass"


def test_off_track_fails_and_write_faults_are_counted():
    pes = 0.01 * PITCH * np.random.default_rng(3).standard_normal(4000)
    pes[2000] = 0.6 * PITCH
    pes[3000:3010] = 0.2 * PITCH
    v = _judge(pes)
    assert v["verdict"] == "fail" and v["stable"] and v["reason"].startswith("off track")
    assert v["offtrack_samples"] == 1 and v["write_fault_samples"] == 11


def test_not_settled_and_sustained_oscillation():
    k = np.arange(4000)
    v = _judge(0.3 * PITCH * np.sign(np.sin(2 * np.pi * 1000 * k * DT)))
    assert v["verdict"] == "fail" and v["stable"] and v["reason"].startswith("not settled")
    v = _judge(3.0 * PITCH * np.sin(2 * np.pi * 70 * k * DT))
    assert not v["stable"] and v["reason"].startswith("oscillating")


def test_settle_time_from_the_seek_start():
    pes = np.concatenate([np.full(100, 5 * PITCH), np.zeros(3000)])
    v = _judge(pes, seek_starts=[0.0])
    assert v["settle_time_s"] == pytest.approx(100 * DT)


def test_divergence_and_limit_cycle():
    v = _judge(np.zeros(100), diverged=True, n_valid=50)
    assert not v["stable"] and v["diverged_at_s"] == pytest.approx(50 * DT)
    u = np.ones(1000)
    v = _judge(np.zeros(1000), u=u)
    assert not v["stable"] and "limit cycle" in v["reason"]


# ----------------------------------------------------------------------------- the growing runs of issue 11
NOFRIC = """name = "runout-nofriction"
description = "runout without Coulomb friction (the scenario the issue found judged stable while growing)"
plant = "idcarc_paper"
rate_hz = 0.0
duration_s = 0.3478
delay_fraction = 0.2
seed = 1
pes_skip_revs = 1
[trajectory]
kind = "hold"
tracks = 0
[plant_changes]
gain_scale = 1.0
coulomb = 0.0
[disturbance]
force = []
rro = true
nrro = true
sensor_noise = true
force_noise = true
"""


def _bus() -> str:
    """The host-local bus on a port of its own (as the runner tests use)."""
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"udp_multicast:239.74.163.2:{s.getsockname()[1]}"


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "hdd_hil", *args], capture_output=True, text=True, timeout=600,
                          cwd=REPO)


def test_the_growing_50khz_run_is_unstable_and_exits_4(tmp_path):
    """Issue 11: `simulate --rate 50000 --scenario runout` with the old IDCARC gains reported
    stable: true at 3 sigma PES 546 um. Now it fails, unstable, exit 4."""
    scn = tmp_path / "runout-nofriction.toml"
    scn.write_text(NOFRIC)
    r = _cli("simulate", "--controller", "idcarc", "--scenario", str(scn), "--rate", "50000",
             "--gains", "paper-500hz", "--allow-low-margin", "--json")
    assert r.returncode == 4, r.stderr
    doc = json.loads(r.stdout)
    assert doc["verdict"] == "fail" and doc["stable"] is False and doc["reason"]
    assert all(v is None for v in doc["indices"].values())
    # the same scenario with the designed loop passes
    r = _cli("simulate", "--controller", "idcarc", "--scenario", str(scn), "--rate", "50000", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["verdict"] == "pass"


def test_a_diverging_two_process_run_exits_non_zero(tmp_path):
    """Issue 11: a real-time run that diverged exited 0. A lockstep run over the bus of the
    unstable 50 kHz loop exits 4 with the reason in its JSON."""
    scn = tmp_path / "runout-nofriction.toml"
    scn.write_text(NOFRIC)
    r = _cli("run", "--controller", "idcarc", "--scenario", str(scn), "--rate", "50000", "--mode", "lockstep",
             "--duration", "0.1", "--bus", _bus(), "--gains", "paper-500hz", "--allow-low-margin", "--json")
    assert r.returncode == 4, r.stderr
    doc = json.loads(r.stdout)
    assert doc["verdict"] == "fail" and doc["stable"] is False and doc["reason"]


def test_rules_are_reported():
    assert RULES.describe()["offtrack_track"] == 0.5 and math.isclose(RULES.settle_hold_s, 1e-3)
