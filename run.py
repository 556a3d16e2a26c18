#!/usr/bin/env python3
"""One-step set-up and entry for a fresh machine with only python3.

    python3 run.py demo      # the main job (see README)
    python3 run.py test      # the whole test suite
    python3 run.py hdd-hil ARGS...   # any hdd-hil subcommand inside the venv

It creates ``.venv`` next to this file when missing and (re)installs the
project from ``pyproject.toml`` (editable, with the test extras) whenever that
file changed since the last install. It is idempotent: a second call with an
unchanged pyproject.toml installs nothing.
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
STAMP = VENV / ".hdd-hil-installed"
PY = VENV / "bin" / "python"


def _say(msg: str) -> None:
    print(f"[run.py] {msg}", flush=True)


def ensure_venv() -> None:
    if sys.version_info < (3, 11):
        sys.exit(f"run.py: Python >= 3.11 is needed, this is {sys.version.split()[0]}")
    if not PY.exists():
        _say(f"creating virtual environment {VENV}")
        venv.EnvBuilder(with_pip=True, clear=False).create(VENV)
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if STAMP.exists() and STAMP.read_text().strip() == digest:
        return
    _say("installing the project and its dependencies from pyproject.toml (first run takes a few minutes)")
    pip = [str(PY), "-m", "pip", "--disable-pip-version-check"]
    subprocess.run(pip + ["install", "-q", "--upgrade", "pip"], check=True)
    subprocess.run(pip + ["install", "-q", "-e", f"{ROOT}[test]"], check=True)
    STAMP.write_text(digest + "\n")
    _say("environment ready")


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    what, rest = argv[0], argv[1:]
    ensure_venv()
    env = dict(os.environ)
    if what == "test":
        # Debian packages for the browser, timing and vcan-VM tests (root only; idempotent)
        subprocess.run(["sh", str(ROOT / "tools" / "system-deps.sh")], cwd=ROOT)
        cmd = [str(PY), "-m", "pytest", *rest]
    elif what == "demo":
        cmd = [str(VENV / "bin" / "hdd-hil"), "demo", *rest]
    elif what == "hdd-hil":
        cmd = [str(VENV / "bin" / "hdd-hil"), *rest]
    else:
        print(f"run.py: unknown command {what!r}; use demo, test or hdd-hil", file=sys.stderr)
        return 2
    return subprocess.run(cmd, cwd=ROOT, env=env).returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
