"""What crosses the servo CAN bus: the frame layout (``servo_bus.dbc``), the
hot-loop codec (:mod:`bridge.codec`), opening the bus (:mod:`bridge.bus`) and
bus logs (:mod:`bridge.buslog`).  See docs/servo-bus.md.

Importing the package imports only the codec; ``bridge.bus`` and
``bridge.buslog`` import python-can when used.
"""
from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from . import codec

__all__ = ["codec", "dbc_path"]


def dbc_path() -> Path:
    """Path of the servo bus DBC shipped with the package."""
    return Path(str(files(__name__).joinpath("servo_bus.dbc")))
