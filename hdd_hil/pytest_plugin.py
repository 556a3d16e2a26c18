"""pytest for HIL tests: the ``servo_rig`` fixture and the ``realtime`` marker (README, "Test
your own controller"; examples/test_my_law.py).

Installed with the project (entry point ``pytest11``: ``hdd_hil``), so any pytest in the
environment has it::

    def test_my_law_follows_the_track(servo_rig):
        r = servo_rig.simulate(controller="my_law.py:MyLaw", scenario="runout")
        assert r.verdict == "pass"
        assert r.pes["three_sigma_pct_track"] < 8.0

    @pytest.mark.realtime
    def test_my_law_in_real_time(servo_rig):
        r = servo_rig.run(controller="my_law.py:MyLaw", scenario="runout", mode="realtime")
        assert r.verdict == "pass", r.report

``servo_rig.simulate`` and ``servo_rig.run`` are the ``hdd-hil simulate`` / ``hdd-hil run``
commands with ``--json``, in this process (the same code, the same document): the result's
``.json`` is the CLI's JSON document, ``.verdict`` "pass" or "fail", ``.pes`` its PES block,
``.timing`` its timing block (``run``; ``simulate``: None), ``.exit_status`` the command's
exit status, ``.report`` the text the command prints. A mistake in the arguments (exit 2)
raises :class:`ServoRigError` with the command's one line; a law that raises or a run that
fails (exit 3) is a result with verdict "fail" and the reason.

A test that fails shows the report of every run it made (a section "servo_rig report"), in
the terminal and in ``--junitxml`` (the report's system-out). ``servo_rig.run(mode="realtime")``
asks for the ``realtime`` marker, so that ``-m "not realtime"`` leaves out exactly the tests
that need a quiet machine; ``--servo-no-realtime`` skips them.

This module imports pytest only; the rig is imported when a test first uses the fixture.
"""
from __future__ import annotations

import contextlib
import io
import json
from dataclasses import dataclass

import pytest

MARKER = "realtime"


class ServoRigError(Exception):
    """The command refused its arguments (exit 2): the one line it printed."""


@dataclass
class ServoResult:
    """One command's result (module doc)."""

    command: str
    argv: list
    exit_status: int
    json: dict
    report: str
    stderr: str

    @property
    def verdict(self) -> str:
        return "pass" if self.json.get("verdict") == "pass" and self.exit_status == 0 else "fail"

    @property
    def pes(self) -> dict:
        return self.json.get("pes") or {}

    @property
    def timing(self) -> dict | None:
        return self.json.get("timing")

    @property
    def reason(self) -> str:
        return self.json.get("reason") or (self.json.get("outcome") or {}).get("reason") or ""

    @property
    def rig_lost(self) -> bool:
        """A real-time run that failed after the rig itself could not hold real time (exit 5)."""
        return self.exit_status == 5

    def __repr__(self) -> str:
        return f"<ServoResult {self.command} {self.verdict}: {self.reason or 'passed'}>"


def _argv(command: str, controller: str, scenario: str, plant, options: dict) -> list:
    argv = [command, "--controller", str(controller), "--scenario", str(scenario), "--json"]
    if plant is not None:
        argv += ["--plant", str(plant)]
    for key, value in options.items():
        if value is None or value is False:
            continue
        flag = "--" + key.replace("_", "-")
        argv += [flag] if value is True else [flag, str(value)]
    return argv


def _report(command: str, doc: dict, stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    if "controller" not in doc:                  # no document: how it ended
        return "\n".join(lines) or "(no output)"
    from hdd_hil.launcher import format_table, indices_text, pes_text, verdict_text
    if command == "run":
        return "\n".join(lines + [format_table(doc)])
    d = doc.get("design") or {}
    out = lines + [f"{doc['controller']} on {doc['scenario']} (plant {doc['plant']}), {doc['rate_hz']:.1f} Hz, "
                   f"{doc['samples']} samples, seed {doc['seed']}",
                   f"  loop      GM {d.get('gain_margin_db', float('nan')):.2f} dB, PM "
                   f"{d.get('phase_margin_deg', float('nan')):.1f} deg ({d.get('source', '')})",
                   f"  verdict   {verdict_text(doc)}"]
    if doc.get("stable"):
        out.append(f"  indices   {indices_text(doc['indices'])}   clamps {doc['clamps']}")
        if (doc.get("pes") or {}).get("samples"):
            out.append(f"  PES       {pes_text(doc['pes'])}")
    return "\n".join(out)


class ServoRig:
    """The ``servo_rig`` fixture's object (module doc)."""

    def __init__(self, node=None):
        self._node = node
        self.results: list[ServoResult] = []

    def _call(self, command: str, argv: list) -> ServoResult:
        from hdd_hil.cli import main

        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            status = int(main(argv))
        text, errs = out.getvalue(), err.getvalue()
        if status == 2 and not text.strip():
            raise ServoRigError("; ".join(line for line in errs.splitlines() if line.strip())
                                or f"hdd-hil {' '.join(argv)}: exit 2")
        try:
            doc = json.loads(text) if text.strip() else {}
        except ValueError:
            doc = {}
        report = _report(command, doc, errs)
        if not doc:                              # no document (a law failed in simulate): how it ended
            reason = " ".join(line for line in errs.splitlines() if line.strip())
            doc = {"verdict": None, "outcome": {"status": "failed", "reason": reason, "exit_status": status}}
        res = ServoResult(command=command, argv=argv, exit_status=status, json=doc, report=report, stderr=errs)
        self.results.append(res)
        return res

    def simulate(self, controller: str, scenario: str, plant: str | None = None, **options) -> ServoResult:
        """``hdd-hil simulate --json`` (options: rate, duration, seed, gains, allow_low_margin, ...)."""
        return self._call("simulate", _argv("simulate", controller, scenario, plant, options))

    def run(self, controller: str, scenario: str, mode: str = "lockstep", plant: str | None = None,
            **options) -> ServoResult:
        """``hdd-hil run --json`` (mode: lockstep, the default here, or realtime; options: duration,
        bus, rate, seed, gains, wire, inject_delay, out, ...). Real time needs the ``realtime`` marker."""
        if mode == "realtime" and self._node is not None and self._node.get_closest_marker(MARKER) is None:
            raise ServoRigError(f"servo_rig.run(mode='realtime') in {self._node.nodeid}: mark the test "
                                f"@pytest.mark.{MARKER} (so that -m 'not {MARKER}' leaves it out)")
        return self._call("run", _argv("run", controller, scenario, plant, {"mode": mode, **options}))


@pytest.fixture
def servo_rig(request) -> ServoRig:
    """The rig: ``servo_rig.simulate(...)``, ``servo_rig.run(...)`` (hdd_hil.pytest_plugin)."""
    rig = ServoRig(request.node)
    request.node._servo_rig = rig
    return rig


def pytest_addoption(parser) -> None:
    group = parser.getgroup("hdd-hil")
    group.addoption("--servo-no-realtime", action="store_true",
                    help=f"skip the tests marked {MARKER} (hdd-hil's real-time runs)")


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", f"{MARKER}: runs the hdd-hil rig in real time (two processes on the clock; "
                                       "wants a quiet machine)")


def pytest_runtest_setup(item) -> None:
    if item.get_closest_marker(MARKER) is not None and item.config.getoption("--servo-no-realtime"):
        pytest.skip(f"a {MARKER} test (--servo-no-realtime)")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    rig = getattr(item, "_servo_rig", None)
    if rig is not None and rig.results and rep.failed and rep.when == "call":
        text = "\n\n".join(f"$ hdd-hil {' '.join(r.argv)}   (exit {r.exit_status})\n{r.report}" for r in rig.results)
        if hasattr(rep.longrepr, "addsection"):   # in the failure's text: the terminal and --junitxml's <failure>
            rep.longrepr.addsection("servo_rig report", text)
        else:
            rep.sections.append(("servo_rig report", text))
