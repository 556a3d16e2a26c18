"""JSON output shared by every command and process that prints a document (``--json``):
non-finite floats become ``null`` (strict JSON), numpy scalars plain Python numbers."""
from __future__ import annotations

import json
import math


def jsonable(o):
    """``o`` made JSON-safe: non-finite floats -> None, numpy scalars -> Python."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if hasattr(o, "item") and callable(o.item):
        return jsonable(o.item())
    return o


def print_json(doc) -> None:
    print(json.dumps(jsonable(doc), indent=2, allow_nan=False))


def readable_log_axis(ax, which: str = "y") -> None:
    """A log-scale matplotlib axis a reader can read: ticks as plain numbers (1, 10, 100,
    1,000; 0.5, 2, 5 between decades when a decade or less is shown), no 10^k notation.
    matplotlib is imported by the caller; nothing here imports it at module level."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axis = ax.yaxis if which == "y" else ax.xaxis
    (ax.set_yscale if which == "y" else ax.set_xscale)("log")

    def fmt(v, _pos=None):
        if v <= 0:
            return ""
        return f"{v:,.0f}" if v >= 1 else f"{v:.3g}"

    lo, hi = (ax.get_ylim() if which == "y" else ax.get_xlim())
    axis.set_major_locator(LogLocator(base=10))
    axis.set_major_formatter(FuncFormatter(fmt))
    if lo > 0 and hi / lo < 30:          # a decade or so: label 2 and 5 too
        axis.set_minor_locator(LogLocator(base=10, subs=(2.0, 5.0)))
        axis.set_minor_formatter(FuncFormatter(fmt))
    else:
        axis.set_minor_formatter(NullFormatter())
