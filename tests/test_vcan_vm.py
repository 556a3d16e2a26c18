"""The SocketCAN tests (tests/vcan) on a host whose kernel has no CAN: inside a qemu VM.

Paths, in order:

- the host has vcan0 (or this process may create it): tests/vcan run natively in
  the same session; this test only says so and passes;
- no vcan, but a VM can be had (qemu-system-x86, linux-image-amd64, busybox-static;
  installed by .ci/install-vm.sh, which this test runs itself when root unless
  HDD_HIL_VM_NO_INSTALL=1): boot the VM (tools/vcan_vm.py), run
  ``python -m pytest tests/vcan`` in it, and require the guest's pytest to pass;
- neither: skip, with one reason.

On failure the guest's console log is kept and its path printed.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "tools") not in sys.path:
    sys.path.insert(0, str(ROOT / "tools"))

import vcan_vm  # noqa: E402


def test_socketcan_tests_pass_natively_or_in_the_vm(request: pytest.FixtureRequest) -> None:
    capman = request.config.pluginmanager.getplugin("capturemanager")

    def say(line: str) -> None:  # shown in the normal run too, not only with -s
        with capman.global_and_fixture_disabled():
            print(f"\n{line}", end="", flush=True)

    native, how = vcan_vm.native_vcan()
    if native:
        say(f"vcan: native path ({how}): tests/vcan run natively in this session, no VM")
        return
    try_install = os.geteuid() == 0 and os.environ.get("HDD_HIL_VM_NO_INSTALL") != "1"
    ok, what = vcan_vm.availability(try_install=try_install, log=say)
    if not ok:
        pytest.skip(f"no SocketCAN: no vcan on this host ({how}) and {what}")
    say(f"vcan: VM path (no vcan on this host: {how}); booting kernel {what} under qemu TCG ...")
    result = vcan_vm.run_in_vm(
        vcan_vm.pytest_argv(sys.executable, "tests/vcan", extra=["--durations=5"]),
        cwd=ROOT,
        echo=lambda line: print(f"[vm] {line}"),  # captured; shown on failure, or live with -s
    )
    say(f"vcan: {result.describe()}")
    say(f"vcan: guest pytest: {result.summary} (exit {result.status})"
        + (f"\nvcan: guest console log kept: {result.console_log}" if not result.ok else "") + "\n")
    assert result.ok, (
        f"guest pytest failed: {result.summary!r} (exit {result.status}"
        f"{', ' + result.error if result.error else ''}); console log: {result.console_log}"
    )
    assert result.summary and " passed" in result.summary, f"guest ran no test: {result.summary!r}"
    assert " failed" not in result.summary and " error" not in result.summary, result.summary
    vcan_vm.discard_log(result)
