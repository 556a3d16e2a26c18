#!/usr/bin/env python3
"""One-step set-up and entry for a fresh machine with only python3.

    python3 run.py demo              # the main job (see README)
    python3 run.py test [ARGS...]    # the whole test suite (what CI runs); ARGS go to pytest
    python3 run.py hdd-hil ARGS...   # any hdd-hil subcommand inside the venv

Maintainer commands (docs/install.md):

    python3 run.py test --latest     # the suite on the newest versions pyproject.toml allows,
                                     # in .venv-latest, and what differs from the lock
    python3 run.py lock [--upgrade]  # re-resolve requirements.lock (uv pip compile, hashes);
                                     # --upgrade takes the newest allowed versions

``.venv`` is installed from ``requirements.lock`` only: every package pinned with its
hashes (``pip --require-hashes``), then the project itself with ``--no-deps`` and
``--no-build-isolation`` (its build backend, setuptools, is in the lock too), and any
package the lock does not name is removed. The install stamp covers pyproject.toml, the
lock and the interpreter: a second call with them unchanged installs nothing, a changed
lock reinstalls.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
LOCK = ROOT / "requirements.lock"
BUILD_IN = ROOT / "tools" / "build-requirements.in"
VENV = ROOT / ".venv"
VENV_LATEST = ROOT / ".venv-latest"
VENV_TOOLS = ROOT / ".venv-tools"
STAMP_NAME = ".hdd-hil-installed"
#: the resolver that writes the lock (a maintainer tool, never used by a normal install)
UV = "uv==0.13.15"
#: the optional extras the lock resolves (all of them: .venv and CI have every extra)
EXTRAS = ("test", "dask")
#: what a venv holds that is not the project's business (pip itself)
KEEP = {"pip"}


def _say(msg: str) -> None:
    print(f"[run.py] {msg}", flush=True)


def _run(cmd: list[str], what: str, **kw) -> None:
    r = subprocess.run(cmd, **kw)
    if r.returncode != 0:
        sys.exit(f"run.py: {what} failed (exit {r.returncode}); see the pip output above")


def _py(env_dir: Path) -> Path:
    return env_dir / "bin" / "python"


def _pip(env_dir: Path) -> list[str]:
    return [str(_py(env_dir)), "-m", "pip", "--disable-pip-version-check", "--no-input"]


def _create(env_dir: Path) -> None:
    if sys.version_info < (3, 11):
        sys.exit(f"run.py: Python >= 3.11 is needed, this is {sys.version.split()[0]}")
    if not _py(env_dir).exists():
        _say(f"creating virtual environment {env_dir}")
        venv.EnvBuilder(with_pip=True, clear=True).create(env_dir)


def lock_pins(text: str | None = None) -> dict[str, str]:
    """``{normalised name: version}`` of every ``name==version`` line of the lock."""
    text = LOCK.read_text() if text is None else text
    return {_norm(m.group(1)): m.group(2)
            for m in re.finditer(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)", text, re.M)}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def installed(env_dir: Path) -> dict[str, str]:
    """``{normalised name: version}`` of the distributions in a venv (the project excluded)."""
    code = ("import importlib.metadata as m, json; "
            "print(json.dumps({d.metadata['Name']: d.version for d in m.distributions()}))")
    out = subprocess.run([str(_py(env_dir)), "-c", code], capture_output=True, text=True, check=True).stdout
    return {_norm(k): v for k, v in json.loads(out).items() if _norm(k) != "hdd-hil"}


def _stamp() -> str:
    h = hashlib.sha256()
    for f in (ROOT / "pyproject.toml", LOCK):
        h.update(f.read_bytes())
    h.update(sys.version.encode())
    return h.hexdigest()


def ensure_venv() -> None:
    """``.venv`` exactly as ``requirements.lock`` says (see the module docstring)."""
    if not LOCK.exists():
        sys.exit(f"run.py: {LOCK.name} is missing; `python3 run.py lock` writes it")
    _create(VENV)
    stamp, digest = VENV / STAMP_NAME, _stamp()
    if stamp.exists() and stamp.read_text().strip() == digest:
        return
    _say(f"installing the locked dependencies from {LOCK.name} (hashes checked; first run takes a few minutes)")
    stamp.unlink(missing_ok=True)
    pip = _pip(VENV)
    _run(pip + ["install", "-q", "--require-hashes", "--no-deps", "-r", str(LOCK)], "installing the lock")
    _run(pip + ["install", "-q", "--no-deps", "--no-build-isolation", "-e", str(ROOT)], "installing the project")
    extra = sorted(set(installed(VENV)) - set(lock_pins()) - KEEP)
    if extra:
        _say(f"removing what the lock does not name: {', '.join(extra)}")
        _run(pip + ["uninstall", "-q", "-y", *extra], "removing unlocked packages")
    _run(pip + ["check"], "pip check of the locked environment", stdout=subprocess.DEVNULL)
    stamp.write_text(digest + "\n")
    _say("environment ready")


def ensure_latest() -> None:
    """``.venv-latest``: the newest versions pyproject.toml allows, resolved today."""
    _create(VENV_LATEST)
    _say(f"installing the newest versions pyproject.toml allows into {VENV_LATEST.name}")
    _run(_pip(VENV_LATEST) + ["install", "-q", "--upgrade", "--upgrade-strategy", "eager",
                              "-r", str(BUILD_IN), "-e", f"{ROOT}[{','.join(EXTRAS)}]"],
         "installing the newest versions")
    (VENV_LATEST / STAMP_NAME).unlink(missing_ok=True)


def drift_report() -> list[str]:
    """Lines naming every package whose newest allowed version differs from the lock."""
    lock, new = lock_pins(), installed(VENV_LATEST)
    lines = []
    for name in sorted(set(lock) | set(new)):
        if name in KEEP:
            continue
        a, b = lock.get(name), new.get(name)
        if a != b:
            lines.append(f"  {name:24} lock {a or '-':>12}  newest {b or '-':>12}")
    return lines


def system_deps() -> None:
    # Debian packages for the browser, timing and vcan-VM tests (root only; idempotent)
    subprocess.run(["sh", str(ROOT / "tools" / "system-deps.sh")], cwd=ROOT)


def cmd_lock(rest: list[str]) -> int:
    """Re-resolve the lock with uv (``--upgrade``: newest allowed; else keep the pins)."""
    _create(VENV_TOOLS)
    uv = VENV_TOOLS / "bin" / "uv"
    if not uv.exists() or UV.split("==")[1] not in subprocess.run([str(uv), "--version"], capture_output=True,
                                                                  text=True).stdout:
        _run(_pip(VENV_TOOLS) + ["install", "-q", UV], f"installing {UV}")
    cmd = [str(VENV_TOOLS / "bin" / "uv"), "pip", "compile", "pyproject.toml", str(BUILD_IN.relative_to(ROOT)),
           *[a for x in EXTRAS for a in ("--extra", x)], "--generate-hashes", "--python-version", "3.11",
           "--python-platform", "x86_64-manylinux_2_28", "--custom-compile-command", "python3 run.py lock",
           "-q", "-o", LOCK.name, *rest]
    _say(" ".join(cmd[1:]))
    return subprocess.run(cmd, cwd=ROOT).returncode


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    what, rest = argv[0], argv[1:]
    if what == "lock":
        return cmd_lock(rest)
    if what == "test" and "--latest" in rest:
        rest = [a for a in rest if a != "--latest"]
        ensure_latest()
        system_deps()
        rc = subprocess.run([str(_py(VENV_LATEST)), "-m", "pytest", *rest], cwd=ROOT).returncode
        diff = drift_report()
        print(f"\n[run.py] test --latest: pytest exit {rc}; "
              + (f"{len(diff)} package(s) differ from {LOCK.name}:" if diff else f"the same versions as {LOCK.name}"))
        print("\n".join(diff))
        if diff:
            print("[run.py] to take them: python3 run.py lock --upgrade, then python3 run.py test, and commit the lock")
        return rc
    if what not in ("test", "demo", "hdd-hil"):
        print(f"run.py: unknown command {what!r}; use demo, test, hdd-hil or lock", file=sys.stderr)
        return 2
    ensure_venv()
    if what == "test":
        system_deps()
        cmd = [str(_py(VENV)), "-m", "pytest", *rest]
    elif what == "demo":
        cmd = [str(VENV / "bin" / "hdd-hil"), "demo", *rest]
    else:
        cmd = [str(VENV / "bin" / "hdd-hil"), *rest]
    return subprocess.run(cmd, cwd=ROOT, env=dict(os.environ)).returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
