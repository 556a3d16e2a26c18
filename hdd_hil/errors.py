"""User-facing errors: one line naming what and where, never a traceback."""
from __future__ import annotations


class UserError(Exception):
    """A mistake in the user's input (file, option, value).

    The CLI prints ``str(err)`` on one line and exits with status 2.
    Build it with :func:`where` so the message names the file and key.
    """


def where(path: object, key: str | None, reason: str) -> UserError:
    """``UserError("FILE: key 'a.b': reason")``."""
    loc = f"{path}"
    if key:
        loc += f": key '{key}'"
    return UserError(f"{loc}: {reason}")
