"""Every wait on a server is bounded and says what it waited for (issue 23).

:func:`bounded` guards a call into a server that may never answer (rerun's in-process
recording server, which waits forever for threads it could not start under an
address-space limit): a watchdog thread, started before the call, prints one line
naming what was waited for and how long, and ends the process with
:data:`hdd_core.errors.EXIT_RUN_FAILED` if the call has not returned by then.  The call
cannot be interrupted from Python (it blocks in native code), so the process ends
(``os._exit``); a call that returns in time costs one idle thread.

``HDD_HIL_WAIT_SCALE`` (a number, default 1) scales every bound (a slow machine, or a
test that wants a short one).
"""
from __future__ import annotations

import contextlib
import os
import sys
import threading

from .errors import EXIT_RUN_FAILED, UserError

SCALE_ENV = "HDD_HIL_WAIT_SCALE"


def scaled(timeout_s: float) -> float:
    """``timeout_s`` times ``$HDD_HIL_WAIT_SCALE`` (ignored unless a positive number)."""
    try:
        k = float(os.environ.get(SCALE_ENV, "1"))
    except ValueError:
        k = 1.0
    return timeout_s * k if k > 0 and k == k and k != float("inf") else timeout_s


@contextlib.contextmanager
def bounded(what: str, timeout_s: float, status: int = EXIT_RUN_FAILED):
    """The block must finish within ``timeout_s`` (scaled, :func:`scaled`); else one line
    ``hdd-hil: error: WHAT: no answer within T s`` and the process ends with ``status``."""
    limit = scaled(timeout_s)
    done = threading.Event()

    def watch() -> None:
        if done.wait(limit):
            return
        try:
            sys.stdout.flush()
        except Exception:                 # a broken pipe: the line on stderr still counts
            pass
        os.write(2, f"hdd-hil: error: {what}: no answer within {limit:g} s\n".encode(errors="replace"))
        os._exit(status)

    watchdog = threading.Thread(target=watch, name="bounded-wait", daemon=True)
    try:
        watchdog.start()
    except RuntimeError as exc:           # no thread can start: neither could the server's
        raise UserError(f"{what}: cannot start a thread ({exc}): an address-space or process limit "
                        "(ulimit -v, ulimit -u) too small for it") from None
    try:
        yield
    finally:
        done.set()
