"""The locked install (run.py, requirements.lock): what a fresh machine installs is what was tested."""
from __future__ import annotations

import importlib.metadata as md
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import run  # noqa: E402  (run.py at the repository root)


def _requirement_names(reqs: list[str]) -> set[str]:
    return {run._norm(re.match(r"[A-Za-z0-9][A-Za-z0-9._-]*", r).group(0)) for r in reqs}


def test_every_dependency_and_build_requirement_is_pinned_with_hashes():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    text = run.LOCK.read_text()
    pins = run.lock_pins(text)
    wanted = _requirement_names(project["project"]["dependencies"]
                                + project["project"]["optional-dependencies"]["test"]
                                + project["build-system"]["requires"])
    assert wanted - set(pins) == set(), "pyproject names packages the lock does not pin"
    # every pinned line carries at least one sha256 hash (pip --require-hashes needs them all)
    blocks = re.split(r"\n(?=[A-Za-z0-9])", text.split("\n", 1)[1])
    for block in blocks:
        m = re.match(r"([A-Za-z0-9][A-Za-z0-9._-]*)==", block)
        if m:
            assert "--hash=sha256:" in block, f"{m.group(1)} has no hash in the lock"


def test_this_environment_is_the_lock():
    """Run from .venv (python3 run.py test): every distribution has the locked version, and
    nothing the lock does not name is installed (the project and pip aside)."""
    if Path(sys.prefix).resolve() != run.VENV.resolve():
        pytest.skip(f"not running in {run.VENV} (the locked environment), but in {sys.prefix}")
    pins = run.lock_pins()
    have = {run._norm(d.metadata["Name"]): d.version for d in md.distributions()}
    have.pop("hdd-hil", None)
    wrong = {n: (v, pins.get(n)) for n, v in have.items() if n not in run.KEEP and pins.get(n) != v}
    assert wrong == {}, f"installed vs locked: {wrong}"


def test_stamp_covers_pyproject_and_lock(tmp_path, monkeypatch):
    (tmp_path / "pyproject.toml").write_text("a")
    lock = tmp_path / "requirements.lock"
    lock.write_text("x==1 --hash=sha256:00\n")
    monkeypatch.setattr(run, "ROOT", tmp_path)
    monkeypatch.setattr(run, "LOCK", lock)
    s0 = run._stamp()
    lock.write_text("x==2 --hash=sha256:00\n")
    s1 = run._stamp()
    (tmp_path / "pyproject.toml").write_text("b")
    s2 = run._stamp()
    assert len({s0, s1, s2}) == 3


def test_lock_pins_reads_names_and_versions():
    text = "# header\nFoo_Bar==1.2.3 \\\n    --hash=sha256:ab\n    # via x\nbaz==4.0 ; python_version >= '3'\n"
    assert run.lock_pins(text) == {"foo-bar": "1.2.3", "baz": "4.0"}


def test_version_and_module_entry():
    for cmd in ([sys.executable, "-m", "hdd_hil", "--version"], [sys.executable, "-m", "hdd_hil.cli", "--version"]):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 0, r.stderr
        assert re.match(r"hdd-hil \d+\.\d+\.\d+ \(rerun-sdk \S+, eclipse-zenoh \S+", r.stdout), r.stdout
    r = subprocess.run([sys.executable, "-m", "hdd_hil", "frf", "--plant", "no/such/plant.toml"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
