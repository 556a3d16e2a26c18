"""The C example controller (examples/c_dut, docs/dut.md) on real SocketCAN: built with the system
compiler and run, in lockstep, against the plant over socketcan:vcan0 (in the qemu VM where the
host has no CAN; tests/test_vcan_vm.py)."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from .conftest import IN_VM

ROOT = Path(__file__).resolve().parents[2]


def test_the_c_example_controller_over_vcan0(tmp_path) -> None:
    if shutil.which("cc") is None or shutil.which("make") is None:
        pytest.skip("no C compiler or make here")
    from hdd_hil.launcher import RunRequest, run

    for f in ("dut.c", "Makefile", "coeffs.txt"):
        shutil.copy(ROOT / "examples" / "c_dut" / f, tmp_path / f)
    r = subprocess.run(["make", "-C", str(tmp_path), "dut"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = run(RunRequest(controller="external", dut_cmd=str(tmp_path / "dut"), scenario="runout", mode="lockstep",
                         bus="socketcan:vcan0", duration_s=0.02, timeout_s=10.0 if IN_VM else 2.0,
                         ready_timeout_s=150.0 if IN_VM else 60.0))
    s = res.summary
    assert s["bus"]["interface"] == "socketcan" and s["bus"]["channel"] == "vcan0"
    assert s["verdict"] == "pass", s["reason"]
    assert s["frames"]["cmd_received"] >= s["timing"]["samples"] and s["frames"]["bad"] == 0
    assert sum(s["frames"]["rejected"].values()) == 0
