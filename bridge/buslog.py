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

from hdd_core.errors import UserError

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
    A file that is not such a log (garbage, truncated, not UTF-8 text for ``.log``/``.asc``)
    is one :class:`UserError` line, at the call or at the frame where reading fails.
    """
    path = Path(path)
    kwargs = {"relative_timestamp": False} if _suffix(path) == ".asc" else {}
    if path.is_dir():
        raise UserError(f"{path}: is a directory, expected a bus log")
    try:
        reader = can.LogReader(path, **kwargs)
    except OSError as exc:
        raise UserError(f"{path}: cannot read bus log: {exc.strerror or exc}") from None
    except Exception as exc:           # python-can's parsers raise what they meet (header, format)
        raise UserError(f"{path}: not a readable {path.suffix} bus log ({_why(exc)})") from None
    return _frames(path, reader)


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split())[:160]
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _frames(path: Path, reader: can.io.generic.MessageReader) -> Iterator[can.Message]:
    n = 0
    try:
        with reader:
            for msg in reader:
                n += 1
                yield msg
    except UserError:
        raise
    except Exception as exc:           # a damaged line or object: python-can raises ValueError, struct.error,
        # UnicodeDecodeError, BLFParseError, zlib.error, ... depending on the format
        raise UserError(f"{path}: not a readable {path.suffix} bus log after {n} frames ({_why(exc)})") from None
