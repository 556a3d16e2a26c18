"""The files a command reads and writes, checked at the edge (issue 23).

* Only regular files are read as files (:func:`open_regular`, :func:`regular_file`): a
  FIFO, a device or a socket given where a file is expected is one line, never a read that
  blocks forever (a FIFO as ``--plant``) or never ends (``/dev/zero`` as a bus log).
* Every output path is checked before any work (:func:`output_file`, :func:`output_dir`):
  its directory exists (or can be made) and takes a new file, the path is not a directory
  or a FIFO, a plot has a suffix matplotlib writes; a recording is not overwritten unless
  asked.  A write that still fails after the work (a full disk) is one line too
  (:func:`writing`), and the commands print their result before it.

Light: the standard library only (the foundation layer).
"""
from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from pathlib import Path

from .errors import UserError

#: what matplotlib's savefig writes (by the file name's suffix)
PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".svgz", ".jpg", ".jpeg", ".tif", ".tiff", ".webp", ".eps", ".ps", ".pgf")


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def _label(path, what: str | None) -> str:
    return f"{what} {path}" if what else f"{path}"


def regular_file(path, what: str | None = None) -> Path:
    """``path`` if it names an existing regular file (symbolic links followed), else a
    one-line :class:`UserError` (``what``: how the command calls it, e.g. ``--timing-from``)."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise UserError(f"{_label(path, what)}: cannot read: file not found") from None
    except OSError as exc:
        raise UserError(f"{_label(path, what)}: cannot read: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise UserError(f"{_label(path, what)}: is {_kind(st.st_mode)}, expected a regular file")
    return p


def open_regular(path, what: str | None = None):
    """``path`` opened for reading in binary, refusing anything but a regular file without
    blocking on it (a FIFO is opened non-blocking, seen for what it is and closed); errors
    are one line."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise UserError(f"{_label(path, what)}: cannot read: file not found") from None
    except IsADirectoryError:
        raise UserError(f"{_label(path, what)}: is a directory, expected a regular file") from None
    except OSError as exc:
        raise UserError(f"{_label(path, what)}: cannot read: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise UserError(f"{_label(path, what)}: is {_kind(st.st_mode)}, expected a regular file")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def _writable_dir(d: Path, label: str) -> None:
    """``d``, an existing directory, takes a new file (tried: a probe file made and removed)."""
    try:
        with tempfile.NamedTemporaryFile(dir=d, prefix=".hdd-hil-probe-"):
            pass
    except OSError as exc:
        raise UserError(f"{label}: directory {d} is not writable ({exc.strerror or exc})") from None


def output_file(path, option: str, *, suffixes: tuple[str, ...] | None = None, overwrite: bool = True,
                what: str = "file") -> Path:
    """``path`` checked as the output file of ``option`` before any work (module doc):
    the directory exists and is writable, the path is not a directory, a FIFO or a device,
    its suffix is one of ``suffixes``; an existing file only with ``overwrite``."""
    p = Path(path).expanduser()
    label = f"{option} {path}"
    if suffixes and p.suffix.lower() not in suffixes:
        raise UserError(f"{label}: not a {what} name: name a FILE{suffixes[0]}"
                        + (f" (or {', '.join(suffixes[1:4])}, ...)" if len(suffixes) > 1 else ""))
    try:
        st = os.stat(p)
    except FileNotFoundError:
        st = None
    except NotADirectoryError:
        raise UserError(f"{label}: a part of the path is a file, not a directory") from None
    except OSError as exc:
        raise UserError(f"{label}: {exc.strerror or exc}") from None
    if st is not None:
        if not stat.S_ISREG(st.st_mode):
            raise UserError(f"{label}: is {_kind(st.st_mode)}, expected a {what} to write")
        if not overwrite:
            raise UserError(f"{label}: exists; a {what} is not overwritten (another name, or --overwrite)")
        if not os.access(p, os.W_OK):
            raise UserError(f"{label}: exists and is not writable")
    d = p.parent
    if not d.is_dir():
        raise UserError(f"{label}: " + (f"{d} is not a directory" if d.exists() else f"directory {d} does not exist"))
    _writable_dir(d, label)
    return p


def output_dir(path, option: str) -> Path:
    """``path`` checked as the output directory of ``option`` before any work: an existing
    writable directory, or one that can be made (its nearest existing parent is a writable
    directory; no part of it is a file)."""
    p = Path(path).expanduser()
    label = f"{option} {path}"
    probe = p
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise UserError(f"{label}: " + ("is a file, expected a directory" if probe == p
                                        else f"{probe} is a file, not a directory"))
    _writable_dir(probe, label)
    return p


def plot_option(args) -> None:
    """``--plot FILE`` of a command's arguments, checked before any work (a suffix matplotlib
    writes, a writable place)."""
    if getattr(args, "plot", None):
        output_file(args.plot, "--plot", suffixes=PLOT_SUFFIXES, what="plot")


def write_plot(args, plot, *a) -> None:
    """``plot(*a, args.plot)`` once the result is printed: a failed write is one line."""
    import sys

    sys.stdout.flush()
    with writing("--plot", args.plot):
        plot(*a, args.plot)


@contextlib.contextmanager
def writing(option: str, path):
    """A write of ``option``'s output after the work: an :class:`OSError` (a full disk, the
    directory removed meanwhile) becomes one line naming the option and the path."""
    try:
        yield
    except OSError as exc:
        raise UserError(f"{option} {path}: cannot write: {exc.strerror or exc}") from None
