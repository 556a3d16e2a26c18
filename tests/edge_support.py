"""Shared by the tests of bad input (tests/test_edges.py, tests/test_edges_fuzz.py,
tests/test_strict_input.py, tests/test_run_record.py): the CLI in this process under an
alarm, the one-line-exit-2 check, a file with one edit, a bus log, places of every wrong
kind, free loopback ports."""
from __future__ import annotations

import contextlib
import io
import re
import signal
import socket
import sys
import time
from pathlib import Path

from hdd_hil.cli import main

#: a call that has not returned by then hangs (the alarm fails it)
LIMIT_S = 30.0
_SCRIPT = Path(sys.executable).parent / "hdd-hil"
#: the command as a user runs it (a process of its own)
HDD_HIL = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "hdd_hil"]


def edited(tmp_path: Path, src: Path, old: str, new: str, name: str | None = None) -> Path:
    """``src`` with one textual edit (``old`` must occur once), written into ``tmp_path``."""
    text = src.read_text()
    assert text.count(old) == 1, f"fixture out of date: {old!r}"
    out = tmp_path / (name or src.name)
    out.write_text(text.replace(old, new))
    return out


class Hung(Exception):
    """The call did not return within the alarm."""


@contextlib.contextmanager
def _alarm(seconds: float):
    def ring(signum, frame):
        raise Hung(f"no answer within {seconds:g} s")
    old = signal.signal(signal.SIGALRM, ring)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def cli(argv, limit_s: float = LIMIT_S) -> tuple[int, str, str, float]:
    """``hdd-hil ARGV`` in this process: (exit status, stdout, stderr, seconds)."""
    out, err = io.StringIO(), io.StringIO()
    t0 = time.monotonic()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), _alarm(limit_s):
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as exc:              # argparse: --help 0, a usage error 2
            rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    return rc, out.getvalue(), err.getvalue(), time.monotonic() - t0


_ERROR_LINE = re.compile(r"^hdd-hil( [a-z]+)?: error: \S")


def refused(argv, *must: str, lines: int | None = 1) -> list[str]:
    """Exit 2, ``lines`` error lines (None: any number, each a located error), no traceback,
    in bounded time; ``must`` appear in the (first) line."""
    rc, out, err, dt = cli(argv)
    got = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err and "Traceback" not in out, err[-3000:]
    assert rc == 2, (argv, rc, err[-2000:])
    assert got and all(_ERROR_LINE.match(ln) for ln in got), (argv, err)
    if lines is not None:
        assert len(got) == lines, (argv, err)
    assert dt < LIMIT_S
    for m in must:
        assert m in got[0], (m, got[0])
    return got


def _bus_log(path: Path, data_id: int, n: int = 50) -> None:
    import can

    from bridge import codec
    from bridge.buslog import open_bus_log

    x = codec.ServoCodec(data_id)
    with open_bus_log(path) as w:
        for k in range(n):
            w(can.Message(timestamp=1.0 + k * 5e-5, arbitration_id=codec.ID_POSITION_SAMPLE, is_extended_id=False,
                          data=x.encode_position_sample(k, k * 1e-9)))


WRONG_KINDS = ("fifo", "adir", "binary", "empty", "missing", "under_file", "long", "/dev/zero", "/dev/null")


def wrong_kind(places: dict, name: str) -> str:
    return name if name.startswith("/") else str(places[name])




def free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def own_bus() -> str:
    """A host-local bus of this test's own (a free port)."""
    return f"udp_multicast:239.74.163.2:{free_port()}"
