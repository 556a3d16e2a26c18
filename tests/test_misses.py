"""hdd_hil.misses: every deadline miss attributed from the two nodes' records (synthetic records,
exact; the real-time runs that exercise it are in tests/test_faults.py)."""
from __future__ import annotations

import numpy as np

from hdd_hil.misses import CAUSES, STALL_PERIODS, attribute, describe_hold, rig_failure

RATE = 10_000.0
T = 100_000                        # ns


def _records(n: int = 200):
    """An exchange on time in every period: tick 2 us late, the sample at the controller 5 us after,
    read 3 us later, 10 us of compute, the command at the plant 6 us after it was encoded."""
    k = np.arange(n, dtype=np.int64)
    grid = k * T
    tick = grid + 2_000
    rxk = tick + 5_000
    rx = rxk + 3_000
    enc = rx + 10_000
    tx = enc + 4_000
    arr = enc + 6_000
    pc = {"grid_ns": grid, "tick_ns": tick, "arrival_ns": arr, "miss": np.zeros(n, np.uint8)}
    cc = {"rx_kernel_ns": rxk, "rx_ns": rx, "enc_ns": enc, "tx_ns": tx}
    return pc, cc


def _late(pc, k, by):
    pc["arrival_ns"][k] = pc["grid_ns"][k] + T + by
    pc["miss"][k] = 1


def test_each_miss_goes_to_the_segment_that_took_the_time():
    pc, cc = _records()
    # 20..39: the controller stopped, every sample read 2 ms after it arrived, only the last one answered
    for k in range(20, 40):
        cc["rx_ns"][k] = cc["rx_kernel_ns"][k] + 2_000_000
        cc["enc_ns"][k] = cc["rx_ns"][k] + 10_000
        cc["tx_ns"][k] = -1 if k < 39 else cc["enc_ns"][k] + 4_000
        pc["arrival_ns"][k] = -1 if k < 39 else cc["enc_ns"][k] + 6_000
        pc["miss"][k] = 1
    cc["enc_ns"][60] += 95_000                      # 60: the law took 105 us (its budget is 84 us)
    _late(pc, 60, 9_000)
    pc["tick_ns"][80] += 99_000                     # 80: the plant reached its tick 101 us late
    _late(pc, 80, 1_000)
    cc["rx_kernel_ns"][100] = cc["rx_ns"][100] = cc["enc_ns"][100] = cc["tx_ns"][100] = -1   # never delivered
    pc["arrival_ns"][100] = -1
    pc["miss"][100] = 1
    pc["arrival_ns"][120] += 97_000                 # 120: the command took 103 us on its way back
    pc["miss"][120] = 1
    m = attribute(pc, cc, 200, RATE)
    assert m["counts"] == {"law": 1, "controller": 20, "plant": 1, "bus": 2}
    assert m["holds"] == 5 and m["law_budget_us"] == 84.0
    assert m["longest"] == m["longest_rig"] and m["longest"]["start"] == 20 and m["longest"]["periods"] == 20
    assert m["longest"]["cause"] == "controller"
    by_start = {h["start"]: h["cause"] for h in m["list"]}
    assert by_start == {20: "controller", 60: "law", 80: "plant", 100: "bus", 120: "bus"}
    assert m["rig_stalls"] == 1 and STALL_PERIODS <= 20
    assert set(m["counts"]) == set(CAUSES)
    assert describe_hold(m["longest"], RATE).startswith("the controller was woken late or not running: 20 periods held "
                                                        "(2.00 ms) from t = 0.002 s")


def test_a_step_that_took_many_periods_is_the_controller_not_running_and_a_hold_takes_most_of_its_causes():
    pc, cc = _records()
    pc["tick_ns"][50] += 99_500                     # 50: an isolated plant miss just before the stall ...
    _late(pc, 50, 500)
    cc["enc_ns"][51] = cc["rx_ns"][51] + 3_000_000  # ... 51: "compute" of 3 ms: the process was stopped
    for k in range(51, 80):
        pc["arrival_ns"][k] = -1
        cc["tx_ns"][k] = -1 if k > 51 else cc["enc_ns"][k] + 4_000
        if k > 51:
            cc["rx_ns"][k] = cc["rx_kernel_ns"][k] + 3_000_000
            cc["enc_ns"][k] = cc["rx_ns"][k] + 10_000
        pc["miss"][k] = 1
    m = attribute(pc, cc, 200, RATE)
    assert m["longest"]["start"] == 50 and m["longest"]["periods"] == 30
    assert m["longest"]["cause"] == "controller"     # most of its periods', not its first one's
    assert m["counts"]["law"] == 0 and m["counts"]["plant"] == 1


def test_rig_failure_needs_a_failed_verdict_and_a_long_rig_hold():
    pc, cc = _records()
    for k in range(10, 10 + STALL_PERIODS):
        pc["tick_ns"][k] += 150_000
        _late(pc, k, 50_000)
    m = attribute(pc, cc, 200, RATE)
    assert m["longest_rig"]["cause"] == "plant" and m["longest_rig"]["periods"] == STALL_PERIODS
    assert rig_failure({"verdict": "pass"}, m, RATE) is None
    why = rig_failure({"verdict": "fail", "reason": "off track: ..."}, m, RATE)
    assert why.startswith("the rig could not hold real time: the plant reached its tick late: 10 periods held")
    assert "(off track: ...)" in why
    short = attribute(*_records(), 200, RATE)
    assert rig_failure({"verdict": "fail", "reason": "x"}, short, RATE) is None     # no hold at all
