"""The C reference pair of benchmarks/c_vs_python.py builds and runs its exchange.

No timing is asserted here (that is the benchmark's job): only that the pair compiles with
the system compiler, exchanges every sample over the host-local multicast bus, and that
its records and counters add up the way the emulator's do.
"""
from __future__ import annotations

import importlib.util
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc) on this machine")


def _bench():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        spec = importlib.util.spec_from_file_location("c_vs_python", ROOT / "benchmarks" / "c_vs_python.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("mode", [None, "spin", "sleep"])
def test_c_pair_builds_runs_and_its_counts_add_up(tmp_path, mode) -> None:
    bench = _bench()
    binary, built = bench.build_c(tmp_path)
    assert binary is not None and binary.is_file(), built
    rec = tmp_path / "rec"
    rate, duration = 2000.0, 0.5
    extra = [] if mode is None else ["0", "1" if (os.cpu_count() or 1) > 1 else "0", mode]
    r = subprocess.run([str(binary), bench.GROUP, str(_port()), repr(rate), repr(duration), str(rec), *extra],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["mode"] == (mode or "spin")
    assert 0 < doc["plant_cpu_duty"] <= 1.05 and 0 < doc["controller"]["cpu_duty"] <= 1.05
    if mode == "sleep":
        # it sleeps a quarter of every period (and SCHED_FIFO is held where this process may have it)
        assert doc["plant_cpu_duty"] < 0.9 and doc["controller"]["cpu_duty"] < 0.9
        from hdd_core.rt import rt_permission
        assert doc["plant_fifo"] is rt_permission()[0]
    raw = np.fromfile(rec, dtype="<i8")
    n = int(raw[0])
    grid, tick, arr, slip, miss = raw[1:].reshape(5, n)
    assert n == doc["samples"] == 1000
    assert doc["deadline_misses"] == int(miss.sum()) == n - doc["on_time"]
    assert doc["on_time"] + doc["late_applied"] <= doc["commands_received"] <= doc["controller"]["sent"]
    c = doc["controller"]
    assert c["received"] == c["sent"] + c["skipped"] and c["bad"] == 0 and doc["bad"] == 0
    assert c["received"] == n                          # every sample reached the controller
    assert doc["on_time"] > 0 and np.all(np.diff(grid) > 0) and np.all(tick >= grid)
    ok = arr >= 0
    assert np.all(arr[ok] > tick[ok])                  # a command arrives after its sample was sent
    assert np.all(slip >= 0)


def test_c_pair_refuses_bad_arguments(tmp_path) -> None:
    binary, _ = _bench().build_c(tmp_path)
    r = subprocess.run([str(binary), "239.74.163.2", "0", "20000", "1", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=10)
    assert r.returncode == 2 and "bad port" in r.stderr
    r = subprocess.run([str(binary), "239.74.163.2", str(_port()), "2000", "0.1", str(tmp_path / "x"), "0", "0", "nap"],
                       capture_output=True, text=True, timeout=10)
    assert r.returncode == 2 and "spin or sleep" in r.stderr
