"""Strict reading of a gains file (``rt_controller/gains/*.toml``): every section present
is parsed once when the file is loaded, so a wrong value is reported at once and a key
that no parser asks for (a misspelling) is an error naming it
(:meth:`hdd_hil.config.Table.reject_unknown`), not silently ignored.

A gains file may hold only the sections its controllers need: ``[adaptive]`` (ARC) with
``[dcarc]`` / ``[idcarc]`` on top of it, and ``[msc]``.
"""
from __future__ import annotations

from hdd_hil.config import Table


def checked(t: Table) -> Table:
    """``t`` after parsing every section it has and refusing unknown keys."""
    from .arc import adaptive_gains
    from .msc import msc_gains

    if t.has("adaptive"):
        adaptive_gains(t, "arc")
        for name in ("dcarc", "idcarc"):
            if t.has(name):
                adaptive_gains(t, name)
    if t.has("msc"):
        msc_gains(t)
    t.reject_unknown()
    return t
