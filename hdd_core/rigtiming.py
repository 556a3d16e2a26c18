"""This machine's rig timing: the command delay its two-process loop was last measured to have.

A real-time run applies each command at its arrival; the mean of those arrivals (the delay
of every switch of the plant's input after the tick of its sample) is the delay a loop on
this rig should be designed for (docs/measure.md). ``hdd-hil calibrate`` and ``hdd-hil demo``
measure it and keep it here (``rig-timing.json`` in the project's cache); a scenario that
says ``delay_fraction = "rig"`` reads it, converted to its own rate (the delay is a time:
the round trip of the bus and the two loops)."""
from __future__ import annotations

import json
import os
from pathlib import Path

from .cache import cache_dir
from .errors import UserError

FILE = "rig-timing.json"


def path() -> Path | None:
    d = cache_dir("rig")
    return None if d is None else d / FILE


def save(doc: dict) -> Path | None:
    """Keep ``doc`` (at least ``delay_us``) as this machine's rig timing; its path, or None
    when there is no writable cache."""
    p = path()
    if p is None:
        return None
    tmp = p.with_name(f".{FILE}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(doc, indent=2))
        os.replace(tmp, p)
    except OSError:
        return None
    return p


def load() -> dict | None:
    """The last rig timing measured here, or None."""
    p = path()
    try:
        doc = json.loads(p.read_text()) if p is not None else None
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and isinstance(doc.get("delay_us"), (int, float)) else None


def delay_fraction(rate_hz: float, where: str) -> tuple[float, dict]:
    """The rig's delay as a fraction of the period at ``rate_hz`` (rounded to 0.01), and the
    record; :class:`UserError` naming ``where`` when none was measured or it is a period or more."""
    doc = load()
    if doc is None:
        raise UserError(f"{where}: delay_fraction = \"rig\", but no rig timing was measured on this machine: "
                        "run `hdd-hil calibrate` (or `hdd-hil demo`) first, or give a number")
    frac = round(float(doc["delay_us"]) * 1e-6 * float(rate_hz), 2)
    if not 0.0 <= frac < 1.0:
        raise UserError(f"{where}: the rig's delay {doc['delay_us']:.1f} us is {frac:g} periods at {rate_hz:g} Hz: "
                        "a design needs it below one period")
    return frac, doc
