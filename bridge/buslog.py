"""Bus logs in the formats other CAN tools read, through python-can's own writers.

Suffix decides: ``.log`` candump (can-utils ``candump -l``), ``.blf`` Vector
binary logging, ``.asc`` Vector ASCII.  Use the writer as a listener
(``writer(msg)``, or hand it to ``can.Notifier``) and close it (``with``) when done.
"""
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import can
from can.io.generic import MessageWriter

from hdd_hil.errors import UserError

_WRITERS: dict[str, type[MessageWriter]] = {
    ".log": can.CanutilsLogWriter,
    ".blf": can.BLFWriter,
    ".asc": can.ASCWriter,
}
SUFFIXES = tuple(_WRITERS)


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in _WRITERS:
        raise UserError(f"{path}: unknown bus log suffix {path.suffix or '(none)'!r}; use one of {', '.join(SUFFIXES)}")
    return suffix


def open_bus_log(path: str | Path) -> MessageWriter:
    """A python-can writer for ``path``, chosen by its suffix; :class:`UserError` otherwise."""
    path = Path(path)
    writer = _WRITERS[_suffix(path)]
    try:
        return writer(path)
    except OSError as exc:
        raise UserError(f"{path}: cannot write bus log: {exc.strerror or exc}") from None


def read_bus_log(path: str | Path) -> Iterator[can.Message]:
    """The frames of the bus log ``path`` (via ``can.LogReader``), in file order.

    The suffix and the file are checked at the call, not at the first frame.
    ``.asc`` timestamps are absolute, as written; the format keeps the start
    time to 1 ms only (frames relative to it to 1 us).
    """
    path = Path(path)
    kwargs = {"relative_timestamp": False} if _suffix(path) == ".asc" else {}
    try:
        reader = can.LogReader(path, **kwargs)
    except OSError as exc:
        raise UserError(f"{path}: cannot read bus log: {exc.strerror or exc}") from None
    return _frames(reader)


def _frames(reader: can.io.generic.MessageReader) -> Iterator[can.Message]:
    with reader:
        yield from reader
