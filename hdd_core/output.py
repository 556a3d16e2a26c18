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
