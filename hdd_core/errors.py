"""User-facing errors: one line naming what and where, never a traceback."""
from __future__ import annotations


class UserError(Exception):
    """A mistake in the user's input (file, option, value).

    The CLI prints ``str(err)`` on one line and exits with status 2.
    Build it with :func:`where` so the message names the file and key.
    """


class UserErrors(UserError):
    """Several mistakes in one file, reported at once: one line per mistake, each naming
    the file and the key (:meth:`hdd_core.config.Table.parsed_all`)."""

    def __init__(self, lines: list[str]):
        self.lines = list(lines)
        super().__init__("\n".join(self.lines))


def where(path: object, key: str | None, reason: str) -> UserError:
    """``UserError("FILE: key 'a.b': reason")``."""
    loc = f"{path}"
    if key:
        loc += f": key '{key}'"
    return UserError(f"{loc}: {reason}")


#: Exit status of every ``hdd-hil`` command (docs/cli.md):
EXIT_OK = 0            #: done, and every run judged passed its verdict
EXIT_USER_ERROR = 2    #: a mistake in a file or an option (one line on stderr)
EXIT_RUN_FAILED = 3    #: a node failed, a fault ended the run, or it did not finish
EXIT_VERDICT = 4       #: the run(s) completed but failed the verdict (unstable, growing, off track)
EXIT_LOW_MARGIN = 2    #: a design below the required margins is refused as a user error
#: a real-time run failed its verdict after the rig itself lost real time (a host stall held the
#: command for many periods): the law was not judged (hdd_hil/misses.py, docs/decisions.md D29)
EXIT_RIG = 5
