"""hdd_core.rt and hdd_core.floor: behaviour only, no timing-value assertions
(the machine is a noisy shared VM)."""
from __future__ import annotations

import gc
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from hdd_core import floor, rt
from hdd_core.errors import UserError


@pytest.fixture
def restore_affinity():
    saved = os.sched_getaffinity(0)
    yield
    os.sched_setaffinity(0, saved)


@pytest.fixture
def restore_sched():
    yield
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        rt.sched_other()


# ---------------------------------------------------------------- Waiter


@pytest.mark.parametrize("spin_ns", [0, 20_000, 200_000])
def test_waiter_never_returns_before_deadline(spin_ns):
    w = rt.Waiter(spin_ns=spin_ns)
    now = rt.clock_ns()
    deadlines = [now + 30_000 * (k + 1) for k in range(200)]
    got = [w.wait_until(d) for d in deadlines]
    for d, r in zip(deadlines, got):
        assert r >= d
    assert all(b >= a for a, b in zip(got, got[1:]))  # one monotonic clock


def test_waiter_rt_never_returns_before_deadline(restore_sched):
    w = rt.Waiter(spin_ns=10_000, rt=True)
    assert isinstance(w.rt_message, str) and w.rt_message
    base = rt.clock_ns()
    for k in range(100):
        d = base + 60_000 * (k + 1)
        assert w.wait_until(d) >= d
        assert os.sched_getscheduler(0) == os.SCHED_OTHER  # never left at FIFO


def test_waiter_past_deadline_returns_at_once_and_counts():
    w = rt.Waiter(spin_ns=0)
    d = rt.clock_ns() - 1_000_000
    assert w.wait_until(d) >= d
    assert w.late_on_entry == 1


def test_waiter_rejects_negative_spin():
    with pytest.raises(UserError):
        rt.Waiter(spin_ns=-1)


def test_clock_is_monotonic():
    assert time.get_clock_info("monotonic").implementation.startswith("clock_gettime(CLOCK_MONOTONIC")
    assert rt.clock_ns is time.monotonic_ns


# ---------------------------------------------------------------- scheduling


def test_try_sched_fifo_and_back(restore_sched):
    ok, msg = rt.try_sched_fifo(10)
    assert isinstance(msg, str) and msg
    if ok:
        assert os.sched_getscheduler(0) == os.SCHED_FIFO
    rt.sched_other()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_try_sched_fifo_bad_priority():
    with pytest.raises(UserError, match="priority"):
        rt.try_sched_fifo(1000)


def test_fifo_switch_measurement(restore_sched):
    r = floor.measure_fifo_switch(n=50)
    assert isinstance(r["ok"], bool)
    if r["ok"]:
        assert r["pair_us"]["n"] == 50
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


# ---------------------------------------------------------------- gc


@pytest.mark.parametrize("enabled", [True, False])
def test_gc_frozen_restores_state(enabled):
    was = gc.isenabled()
    try:
        gc.enable() if enabled else gc.disable()
        freeze0 = gc.get_freeze_count()
        with rt.gc_frozen():
            assert not gc.isenabled()
            assert gc.get_freeze_count() > 0
        assert gc.isenabled() == enabled
        assert gc.get_freeze_count() == freeze0
    finally:
        gc.enable() if was else gc.disable()


def test_gc_frozen_restores_on_exception():
    assert gc.isenabled()
    with pytest.raises(RuntimeError):
        with rt.gc_frozen():
            raise RuntimeError("boom")
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


# ---------------------------------------------------------------- statistics


def test_summarize_us_known_data():
    vals_us = np.arange(1, 1001, dtype=float)  # 1..1000 us
    s = rt.summarize_us(vals_us * 1000)  # given in ns
    assert s["n"] == 1000
    assert s["max"] == pytest.approx(1000.0)
    assert s["p50"] == pytest.approx(500.5)        # linear interpolation
    assert s["p99"] == pytest.approx(990.01)
    assert s["p999"] == pytest.approx(999.001)
    s2 = rt.summarize_us(vals_us, unit="us")
    for k in ("p50", "p99", "p999", "max"):
        assert s2[k] == pytest.approx(s[k])


def test_summarize_us_ignores_nan_and_handles_empty():
    s = rt.summarize_us([1000.0, float("nan"), 3000.0])
    assert s["n"] == 2 and s["p50"] == pytest.approx(2.0) and s["max"] == pytest.approx(3.0)
    e = rt.summarize_us([float("nan")])
    assert e["n"] == 0 and math.isnan(e["p50"]) and math.isnan(e["max"])
    with pytest.raises(UserError):
        rt.summarize_us([1.0], unit="furlong")


def test_percentiles_recorder():
    p = rt.Percentiles(4)
    for v in (1000, 2000, 3000, 4000, 5000):
        p.record(v)
    assert p.n == 4 and p.dropped == 1
    s = p.summarize_us()
    assert s["max"] == pytest.approx(4.0) and s["p50"] == pytest.approx(2.5)


# ---------------------------------------------------------------- affinity


def test_pin_to_valid_core(restore_affinity):
    core = min(os.sched_getaffinity(0))
    msg = rt.pin_to_core(core)
    assert isinstance(msg, str)
    if (os.cpu_count() or 1) > 1:
        assert os.sched_getaffinity(0) == {core}
        assert str(core) in msg


def test_pin_to_none_is_noop(restore_affinity):
    before = os.sched_getaffinity(0)
    assert "not pinned" in rt.pin_to_core(None)
    assert os.sched_getaffinity(0) == before


def test_pin_to_invalid_core_is_clear_error(restore_affinity):
    if (os.cpu_count() or 1) <= 1:
        pytest.skip("one core: pinning is a no-op")
    before = os.sched_getaffinity(0)
    with pytest.raises(UserError, match=r"core 4096: no such core"):
        rt.pin_to_core(4096)
    with pytest.raises(UserError, match="core -1"):
        rt.pin_to_core(-1)
    assert os.sched_getaffinity(0) == before


# ---------------------------------------------------------------- memory


def test_lock_memory_in_subprocess():
    # mlockall(MCL_FUTURE) would stay on the test process: do it elsewhere
    code = "from hdd_core import rt; m = rt.lock_memory(); print(m); print(rt.unlock_memory())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=30, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert out.returncode == 0, out.stderr
    assert "memory" in out.stdout


# ---------------------------------------------------------------- floor


def test_busy_loop_counts_are_consistent():
    r = floor.measure_busy_loop(0.3, thresholds_us=(1, 20, 50, 100, 1000), period_us=50)
    counts = [r["gaps"][k] for k in ("1", "20", "50", "100", "1000")]
    assert all(a >= b for a, b in zip(counts, counts[1:]))
    assert all(c >= 0 for c in counts)
    assert r["gaps_over_period"] == r["gaps"]["50"]
    assert r["iterations"] > 0 and r["duration_s"] >= 0.3
    assert r["max_gap_us"] >= r["iteration_us"]["p99"] >= r["iteration_us"]["p50"] > 0
    if r["worst_gaps_us"]:
        assert r["max_gap_us"] == pytest.approx(max(r["worst_gaps_us"]))
    rates = list(r["gaps_per_s"].values())
    assert all(a >= b for a, b in zip(rates, rates[1:]))


def test_busy_loop_keeps_its_gaps():
    r = floor.measure_busy_loop(0.2, thresholds_us=(1, 50), keep_gaps=True)
    gl = np.asarray(r["gap_list_ns"]).reshape(-1, 2)
    if r["dropped"] == 0:
        assert len(gl) == r["gaps"]["1"]
    assert np.all(gl[:, 1] > 1000) and np.all(np.diff(gl[:, 0]) > 0)
    assert np.count_nonzero(gl[:, 1] > 50_000) == r["gaps"]["50"]


def test_alone_ns_subtracts_the_other_cores_gaps():
    # gaps as [end, length]: [0,10], [20,40], [100,110] against others [5,25], [30,35], [90,200]
    gaps = [[10, 10], [40, 20], [110, 10]]
    others = [[25, 20], [35, 5], [200, 110]]
    assert floor.alone_ns(gaps, others).tolist() == [5, 10, 0]
    assert floor.alone_ns(gaps, []).tolist() == [10, 20, 10]
    assert floor.alone_ns([], others).tolist() == []


def test_busy_loop_rejects_bad_args():
    with pytest.raises(UserError):
        floor.measure_busy_loop(0)
    with pytest.raises(UserError):
        floor.measure_busy_loop(0.1, thresholds_us=(0,))


def test_sleep_wakeup_shape():
    r = floor.measure_sleep_wakeup(0.2, 500, spin_us=50)
    L = r["lateness_us"]
    assert r["wakeups"] == L["n"] > 0
    assert L["p50"] >= 0  # never early
    assert 0 <= r["late_over_period"] <= r["wakeups"]
    assert 0.0 <= r["skipped_fraction"] < 1.0


HIST = """# Histogram
000000 000000
000001 000010
000002 000080
000003 000009
# Total: 000000099
# Min Latencies: 00001
# Avg Latencies: 00002
# Max Latencies: 00950
# Histogram Overflows: 00001
# Histogram Overflow at cycle number:
# Thread 0: 00042
"""


def test_parse_cyclictest_histogram():
    r = floor.parse_cyclictest_histogram(HIST)
    assert r["cycles"] == 100 and r["overflows"] == 1
    assert (r["min_us"], r["avg_us"], r["max_us"]) == (1.0, 2.0, 950.0)
    assert r["p50_us"] == 2.0 and r["p99_us"] == 3.0
    assert math.isinf(r["p999_us"])  # in the overflow


def test_run_cyclictest_absent_or_parsed(monkeypatch):
    monkeypatch.setattr(floor.shutil, "which", lambda name: None)
    assert floor.run_cyclictest(1, 100) is None


@pytest.mark.skipif(floor.cyclictest_path() is None, reason="cyclictest (rt-tests) not installed")
def test_run_cyclictest_real():
    r = floor.run_cyclictest(1, 1000, hist_max_us=10_000)
    assert r is not None and isinstance(r["ok"], bool)
    if r["ok"]:
        assert r["cycles"] > 0 and r["overflows"] >= 0
        assert r["min_us"] <= r["max_us"]
    else:
        assert r["error"]


def test_machine_floor_of_the_demo_adds_up() -> None:
    """The demo's floor line: the lost share is the sum of the gaps longer than the period
    over the duration, within [0, 1], and a period longer than the loop ever stalls loses
    nothing."""
    from hdd_hil.cli_run import machine_floor

    f = machine_floor(50.0, duration_s=0.2)
    assert 0.0 <= f["lost"] <= 1.0 and f["gaps_per_s"] >= 0.0 and f["period_us"] == 50.0
    g = machine_floor(10e6, duration_s=0.2)          # a 10 s "period": no gap is that long
    assert g["lost"] == 0.0 and g["gaps_per_s"] == 0.0


# ---------------------------------------------------------------- the loops' real-time policy


def test_rt_policy_follows_permission(monkeypatch):
    """auto: SCHED_FIFO where permitted (root, CAP_SYS_NICE or RLIMIT_RTPRIO); off: never; a
    user with none of them runs at SCHED_OTHER and is told why."""
    import resource

    assert rt.resolve_rt("off") == (False, "SCHED_OTHER (--no-rt)")
    monkeypatch.setattr(rt.os, "geteuid", lambda: 1000)
    monkeypatch.setattr(rt, "_cap_sys_nice", lambda: False)
    monkeypatch.setattr(resource, "getrlimit", lambda what: (0, 0))
    ok, why = rt.rt_permission()
    assert not ok and "RLIMIT_RTPRIO 0" in why and "not root" in why
    try_fifo, why = rt.resolve_rt("auto")
    assert not try_fifo and why.startswith("SCHED_OTHER: SCHED_FIFO not permitted")
    assert rt.resolve_rt("on")[0] is False               # asked for, not permitted: refused, said
    monkeypatch.setattr(resource, "getrlimit", lambda what: (95, 95))
    assert rt.rt_permission() == (True, "RLIMIT_RTPRIO 95")
    monkeypatch.setattr(rt, "_cap_sys_nice", lambda: True)
    assert rt.rt_permission() == (True, "CAP_SYS_NICE")
    with pytest.raises(UserError, match="real-time policy"):
        rt.resolve_rt("always")


def test_open_node_without_permission_runs_at_normal_priority_and_says_so(monkeypatch, tmp_path):
    """The node's policy through bridge.rtnode.open_node: refused SCHED_FIFO leaves the waiter at
    SCHED_OTHER (it never holds FIFO) and the node's meta says why, for the run's report."""
    from bridge import rtnode

    monkeypatch.setattr(rt, "rt_permission", lambda priority=80: (False, "not root, no CAP_SYS_NICE"))
    meta: dict = {}
    port = 20000 + os.getpid() % 10000
    opts = rtnode.NodeOptions(scenario="timing", bus=f"udp_multicast:239.74.163.2:{port}", core=None)
    bus, _choice, waiter = rtnode.open_node("plant", opts, meta)
    try:
        assert not waiter.rt and waiter.hold_fifo
        assert meta["rt"].startswith("SCHED_OTHER: SCHED_FIFO not permitted (not root")
        assert meta["wait"] == {"mode": "sleep", "spin_us": 20.0, "fifo": False, "sleep_share": 0.25}
        waiter.enter()                                  # nothing to hold
        assert os.sched_getscheduler(0) == os.SCHED_OTHER and not waiter.held
    finally:
        bus.shutdown()


def test_waiter_holds_fifo_only_between_enter_and_leave(restore_sched):
    w = rt.Waiter(spin_ns=5_000, rt=True, hold_fifo=True)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER            # not before enter()
    if not w.rt:
        pytest.skip(f"SCHED_FIFO refused here: {w.rt_message}")
    w.enter()
    try:
        assert os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_FIFO
        base = rt.clock_ns()
        for k in range(50):
            d = base + 40_000 * (k + 1)
            assert w.wait_until(d) >= d
        w.sleep_until(rt.clock_ns() + 30_000)
        # a child forked under it does not inherit SCHED_FIFO (SCHED_RESET_ON_FORK)
        r = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                           capture_output=True, text=True, timeout=30)
        assert r.stdout.strip() == str(os.SCHED_OTHER)
    finally:
        w.leave()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER and not w.held
    assert w.idle_ns(50_000) == (12_500, 5_000)
    assert rt.Waiter(hold_fifo=False).idle_ns(50_000)[1] == 0
    with pytest.raises(UserError, match="sleep share"):
        rt.Waiter(sleep_share=1.5)


def test_realtime_offset_maps_kernel_times_onto_the_monotonic_clock():
    off = rt.RealtimeOffset()
    m = rt.clock_ns()
    r = time.clock_gettime_ns(time.CLOCK_REALTIME)
    assert abs((r - off.value) - m) < 1_000_000            # within a millisecond of each other
    off.refresh()
    assert off.steps == 0
    off.value -= 10_000_000                                  # as if the wall clock had been set
    off.refresh()
    assert off.steps == 1
