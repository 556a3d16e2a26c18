"""The pytest plugin (hdd_hil/pytest_plugin.py): servo_rig in a pytest of its own, as a user runs it
(a subprocess: the entry point, --junitxml, the report of a failing test, the realtime marker)."""
from __future__ import annotations

import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PID = f"{ROOT / 'examples' / 'pid_notch.py'}:PidNotch"


def _pytest(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", *args],
                          cwd=tmp_path, capture_output=True, text=True, timeout=600)


def test_the_plugin_is_an_installed_entry_point() -> None:
    from importlib.metadata import entry_points

    eps = {e.name: e.value for e in entry_points(group="pytest11")}
    assert eps.get("hdd_hil") == "hdd_hil.pytest_plugin"


def test_servo_rig_under_junitxml_passes_and_fails_with_the_report(tmp_path) -> None:
    (tmp_path / "test_user.py").write_text(textwrap.dedent(f"""
        import pytest

        def test_pid_passes(servo_rig):
            r = servo_rig.simulate(controller={PID!r}, scenario="runout", duration=0.1)
            assert r.verdict == "pass" and r.pes["three_sigma_pct_track"] < 10
            assert r.json["controller"] == "PidNotch" and r.timing is None and r.exit_status == 0

        def test_too_strict(servo_rig):
            r = servo_rig.simulate(controller={PID!r}, scenario="runout", duration=0.1)
            assert r.pes["three_sigma_pct_track"] < 0.01

        def test_lockstep_run(servo_rig):
            r = servo_rig.run(controller={PID!r}, scenario="runout", mode="lockstep", duration=0.05)
            assert r.verdict == "pass" and r.timing["samples"] == r.json["details"]["n_steps"]

        def test_realtime_needs_the_marker(servo_rig):
            with pytest.raises(Exception, match="mark the test @pytest.mark.realtime"):
                servo_rig.run(controller={PID!r}, scenario="runout", mode="realtime")

        @pytest.mark.realtime
        def test_marked(servo_rig):
            raise AssertionError("--servo-no-realtime skips me")
        """))
    junit = tmp_path / "report.xml"
    r = _pytest(tmp_path, "test_user.py", f"--junitxml={junit}", "--servo-no-realtime")
    assert r.returncode == 1, r.stdout + r.stderr          # one failure: test_too_strict
    assert "1 failed, 3 passed, 1 skipped" in r.stdout, r.stdout
    assert "servo_rig report" in r.stdout and "PidNotch on runout" in r.stdout and "3σ" in r.stdout, r.stdout
    cases = {c.get("name"): c for c in ET.parse(junit).getroot().iter("testcase")}
    assert set(cases) == {"test_pid_passes", "test_too_strict", "test_lockstep_run", "test_realtime_needs_the_marker",
                          "test_marked"}
    fail = cases["test_too_strict"].find("failure")
    assert fail is not None and "servo_rig report" in fail.text and "verdict   PASS" in fail.text
    assert cases["test_pid_passes"].find("failure") is None
    assert cases["test_marked"].find("skipped") is not None


def test_a_bad_law_in_servo_rig_is_one_line(tmp_path) -> None:
    from hdd_hil.pytest_plugin import ServoRig, ServoRigError

    law = tmp_path / "law.py"
    law.write_text("class L:\n    def __init__(self, setup): pass\n    def step(self, y_m, k):\n"
                   "        return float('inf') if k == 5 else 0.0\n")
    rig = ServoRig()
    r = rig.simulate(controller=f"{law}:L", scenario="runout", duration=0.01)
    assert r.verdict == "fail" and r.exit_status == 3
    assert "law L returned a non-finite command (inf) at sample 5" in r.reason
    with pytest.raises(ServoRigError, match="no such file"):
        rig.simulate(controller=f"{tmp_path}/nope.py:L", scenario="runout")


def test_the_example_tests_pass(tmp_path) -> None:
    r = _pytest(tmp_path, str(ROOT / "examples" / "test_my_law.py"), "-m", "not realtime",
                f"--junitxml={tmp_path / 'r.xml'}")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "3 passed, 1 deselected" in r.stdout, r.stdout
