"""HIL tests of a law of your own with the servo_rig fixture (README, "Test your own controller").

    pytest examples/test_my_law.py --junitxml=report.xml
    pytest examples/test_my_law.py -m "not realtime"        # offline and lockstep only

The fixture comes with hdd-hil (its pytest plugin); the law is examples/pid_notch.py.
"""
from pathlib import Path

import pytest

LAW = f"{Path(__file__).with_name('pid_notch.py')}:PidNotch"


def test_follows_the_track_under_runout(servo_rig):
    r = servo_rig.simulate(controller=LAW, scenario="runout")
    assert r.verdict == "pass"
    assert r.pes["three_sigma_pct_track"] < 10.0                 # the 10 % guideline
    assert r.json["design"]["gain_margin_db"] >= 6.0             # its margins, on the discretised plant
    assert r.json["design"]["phase_margin_deg"] >= 30.0


def test_seeks_and_settles(servo_rig):
    r = servo_rig.simulate(controller=LAW, scenario="set1")
    assert r.verdict == "pass"
    assert r.json["settle_time_s"] < 0.02


def test_over_the_servo_bus_in_lockstep(servo_rig):
    r = servo_rig.run(controller=LAW, scenario="runout", mode="lockstep", duration=0.2)
    assert r.verdict == "pass"
    assert r.json["frames"]["bad"] == 0


@pytest.mark.realtime
def test_in_real_time(servo_rig):
    r = servo_rig.run(controller=LAW, scenario="runout", mode="realtime")
    if r.rig_lost:                                               # the machine, not the law, lost the run
        pytest.skip(r.reason)
    assert r.verdict == "pass"
    assert r.timing["compute_us"]["p99"] < 50.0                  # the law answers within the period
