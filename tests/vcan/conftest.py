"""The SocketCAN tests need a real vcan0 (and vcan1 with mtu 72 for CAN FD).

Where the host has vcan0, or this process may create it (root and the vcan
module), they run natively.  Where the kernel has no CAN they are all skipped
here with one reason, and ``tests/test_vcan_vm.py`` runs this directory inside
a throwaway qemu VM (``tools/vcan_vm.py``), which sets ``HDD_HIL_VCAN_VM=1``.
"""
from __future__ import annotations

import os
import socket
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
if str(ROOT / "tools") not in sys.path:
    sys.path.insert(0, str(ROOT / "tools"))

import vcan_vm  # noqa: E402

#: True inside the qemu VM (about 11x slower than the host: be generous with timeouts).
IN_VM = os.environ.get("HDD_HIL_VCAN_VM") == "1"
#: Seconds to wait for a frame that must come (covers emulation hiccups).
FRAME_TIMEOUT_S = 5.0 if IN_VM else 2.0
#: Seconds of silence taken to mean "nothing more is coming" (vcan delivers at send time).
DRAIN_S = 0.5 if IN_VM else 0.2

_state: tuple[bool, str] | None = None


def vcan_state() -> tuple[bool, str]:
    """(usable, how/why): vcan0 present, or made now; computed once per session."""
    global _state
    if _state is None:
        _state = vcan_vm.native_vcan()
    return _state


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    mine = [item for item in items if HERE in Path(str(item.path)).parents]
    if not mine:
        return
    ok, how = vcan_state()
    tr = config.pluginmanager.get_plugin("terminalreporter")
    if ok:
        if tr is not None:
            where = "inside the qemu VM" if IN_VM else "natively"
            tr.write_line(f"tests/vcan: SocketCAN tests run {where}: {how}")
        return
    skip = pytest.mark.skip(
        reason=f"no SocketCAN on this host ({how}); tests/test_vcan_vm.py runs tests/vcan in a qemu VM"
    )
    for item in mine:
        item.add_marker(skip)


def netdev_mtu(name: str) -> int | None:
    try:
        return int((Path("/sys/class/net") / name / "mtu").read_text())
    except (OSError, ValueError):
        return None


@pytest.fixture
def raw_socket() -> Iterator[Callable[..., socket.socket]]:
    """``raw_socket(channel, fd=False)``: a bound AF_CAN raw socket, closed after the test."""
    opened: list[socket.socket] = []

    def make(channel: str = "vcan0", fd: bool = False) -> socket.socket:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        opened.append(s)
        if fd:
            s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
        s.bind((channel,))
        s.settimeout(FRAME_TIMEOUT_S)
        return s

    yield make
    for s in opened:
        s.close()


@pytest.fixture
def open_node() -> Iterator[Callable[..., object]]:
    """``open_node(spec, node=..., **kw)``: bridge.bus.open_bus, shut down after the test."""
    from bridge.bus import open_bus

    opened = []

    def make(spec: str = "socketcan:vcan0", **kwargs):
        bus, choice = open_bus(spec, **kwargs)
        opened.append(bus)
        return bus, choice

    yield make
    for bus in opened:
        bus.shutdown()
