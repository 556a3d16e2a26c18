"""Bus logs in the formats other CAN tools read, through python-can's own ``can.Logger``
and ``can.LogReader``.

Every format python-can both writes and reads is taken, chosen by the suffix as python-can
chooses it: ``.log`` candump (can-utils ``candump -l``), ``.asc`` Vector ASCII, ``.blf``
Vector binary logging, ``.trc`` PEAK trace, ``.csv``, ``.db`` (SQLite), ``.mf4`` ASAM MDF 4
(python-can needs ``asammdf`` for it, which this project does not install), and any of
the text formats compressed (``.log.gz``, ``.trc.gz``, ``.csv.gz``; not ``.asc.gz``, which
python-can 4.6 reads back with timestamps relative to the first frame).  Use the
writer as a listener (``writer(msg)``, or hand it to ``can.Notifier``) and close it
(``with``) when done.  ``channel`` names the bus the frames crossed: the candump format
writes it on every line (python-can's default there is ``vcan0`` whatever the bus was);
the formats with numbered channels (asc, blf, trc) keep their channel 1.
"""
from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import can
from can.io.generic import MessageWriter

from hdd_core.errors import UserError

#: the formats python-can 4.6 writes *and* reads (``can.Logger`` / ``can.LogReader``)
SUFFIXES = (".log", ".asc", ".blf", ".trc", ".csv", ".db", ".mf4")
#: of them, those python-can writes and reads gzip-compressed (``NAME.log.gz`` ...)
COMPRESSIBLE = (".log", ".trc", ".csv")   # .asc.gz: python-can reads it back with relative times
#: the formats whose frames carry a channel name (the others number channels)
_NAMED_CHANNEL = (".log",)


def log_format(path: str | Path) -> tuple[str, bool]:
    """``(format suffix, compressed)`` of a bus log file name; :class:`UserError` when
    python-can has no reader and writer for it."""
    path = Path(path)
    sfx = [s.lower() for s in path.suffixes]
    gz = bool(sfx) and sfx[-1] == ".gz"
    fmt = (sfx[-2] if len(sfx) >= 2 else "") if gz else (sfx[-1] if sfx else "")
    if fmt not in SUFFIXES or (gz and fmt not in COMPRESSIBLE):
        known = ", ".join(SUFFIXES) + " (" + ", ".join(s + ".gz" for s in COMPRESSIBLE) + " compressed)"
        raise UserError(f"{path}: unknown bus log suffix {''.join(path.suffixes) or '(none)'!r}; use one of {known}")
    return fmt, gz


def is_bus_log(path: str | Path) -> bool:
    """Whether ``path``'s suffix names a bus log format (:func:`log_format`)."""
    try:
        log_format(path)
    except UserError:
        return False
    return True


def channel_name(interface: str, channel: str | None) -> str:
    """The bus as one word for a log's channel column: ``vcan0`` on socketcan, else
    ``INTERFACE:CHANNEL`` (e.g. ``udp_multicast:239.74.163.2:43113``), spaces removed."""
    if interface == "socketcan" and channel:
        name = str(channel)
    else:
        name = f"{interface}:{channel}" if channel else interface
    return re.sub(r"\s+", "_", name.strip()) or "can0"


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split())[:160]
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def open_bus_log(path: str | Path, channel: str | None = None) -> MessageWriter:
    """python-can's writer for ``path`` (``can.Logger``, by its suffix); ``channel`` the
    bus's name for the formats that write one (:func:`channel_name`)."""
    path = Path(path)
    fmt, _gz = log_format(path)
    kwargs = {"channel": channel} if channel and fmt in _NAMED_CHANNEL else {}
    try:
        return can.Logger(path, **kwargs)
    except OSError as exc:
        raise UserError(f"{path}: cannot write bus log: {exc.strerror or exc}") from None
    except (ImportError, NotImplementedError) as exc:     # .mf4 without asammdf
        raise UserError(f"{path}: python-can cannot write {fmt} here ({_why(exc)})") from None


def read_bus_log(path: str | Path) -> Iterator[can.Message]:
    """The frames of the bus log ``path`` (via ``can.LogReader``), in file order.

    The suffix and the file are checked at the call, not at the first frame.
    ``.asc`` timestamps are absolute, as written; the format keeps the start
    time to 1 ms only (frames relative to it to 1 us).
    A file that is not such a log (garbage, truncated, not UTF-8 text for the text formats)
    is one :class:`UserError` line, at the call or at the frame where reading fails.
    """
    path = Path(path)
    fmt, _gz = log_format(path)
    kwargs = {"relative_timestamp": False} if fmt == ".asc" else {}
    from hdd_core.files import regular_file

    regular_file(path)                 # a directory, a FIFO or a device: one line, never a blocked read
    try:
        reader = can.LogReader(path, **kwargs)
    except OSError as exc:
        raise UserError(f"{path}: cannot read bus log: {exc.strerror or exc}") from None
    except Exception as exc:           # python-can's parsers raise what they meet (header, format)
        raise UserError(f"{path}: not a readable {fmt} bus log ({_why(exc)})") from None
    return _frames(path, fmt, reader)


def _frames(path: Path, fmt: str, reader: can.io.generic.MessageReader) -> Iterator[can.Message]:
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
        raise UserError(f"{path}: not a readable {fmt} bus log after {n} frames ({_why(exc)})") from None
