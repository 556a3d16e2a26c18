"""Typed reading of TOML data files with errors that name file, key and reason.

Every data file of the project (plants, scenarios, gains) is read through
:class:`Table`, so a missing key, a wrong type or a wrong unit is reported as
``FILE: key 'section.name': reason`` instead of a traceback.
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

from .errors import UserError, where


def load_toml(path: str | Path) -> "Table":
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise UserError(f"{p}: file not found") from None
    except IsADirectoryError:
        raise UserError(f"{p}: is a directory, expected a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{p}: not valid TOML ({exc})") from None
    return Table(data, p, "")


class Table:
    """A TOML table that knows its file and dotted key prefix."""

    def __init__(self, data: dict[str, Any], path: Path, prefix: str):
        self.data, self.path, self.prefix = data, path, prefix

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def error(self, name: str | None, reason: str) -> UserError:
        return where(self.path, self.key(name) if name else (self.prefix or None), reason)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ...) -> Any:
        if name not in self.data:
            if default is ...:
                raise self.error(name, "missing")
            return default
        return self.data[name]

    def table(self, name: str, default: Any = ...) -> "Table":
        v = self.raw(name, default)
        if v is None:
            return None  # type: ignore[return-value]
        if not isinstance(v, dict):
            raise self.error(name, f"expected a table, got {type(v).__name__}")
        return Table(v, self.path, self.key(name))

    def tables(self, name: str, default: Any = ...) -> list["Table"]:
        v = self.raw(name, default)
        if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
            raise self.error(name, "expected an array of tables ([[...]])")
        return [Table(t, self.path, f"{self.key(name)}[{i}]") for i, t in enumerate(v)]

    def str(self, name: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(name, default)
        if not isinstance(v, str):
            raise self.error(name, f"expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.error(name, f"{v!r} is not one of {', '.join(choices)}")
        return v

    def bool(self, name: str, default: Any = ...) -> bool:
        v = self.raw(name, default)
        if not isinstance(v, bool):
            raise self.error(name, f"expected true or false, got {v!r}")
        return v

    def int(self, name: str, default: Any = ..., min: int | None = None) -> int:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(name, f"expected an integer, got {v!r}")
        if min is not None and v < min:
            raise self.error(name, f"must be >= {min}, got {v}")
        return v

    def float(self, name: str, default: Any = ..., *, min: float | None = None,
              max: float | None = None, positive: bool = False,
              nonnegative: bool = False) -> float:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.error(name, f"expected a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.error(name, f"must be finite, got {v}")
        if positive and not v > 0:
            raise self.error(name, f"must be > 0, got {v}")
        if nonnegative and v < 0:
            raise self.error(name, f"must be >= 0, got {v}")
        if min is not None and v < min:
            raise self.error(name, f"must be >= {min}, got {v}")
        if max is not None and v > max:
            raise self.error(name, f"must be <= {max}, got {v}")
        return v

    def floats(self, name: str, default: Any = ..., length: int | None = None) -> list[float]:
        v = self.raw(name, default)
        if not isinstance(v, list):
            raise self.error(name, f"expected an array of numbers, got {v!r}")
        out = []
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
                raise self.error(f"{name}[{i}]", f"expected a finite number, got {x!r}")
            out.append(float(x))
        if length is not None and len(out) != length:
            raise self.error(name, f"expected {length} numbers, got {len(out)}")
        return out

    def unit(self, name: str, allowed: tuple[str, ...], default: Any = ...) -> str:
        v = self.raw(name, default)
        if not isinstance(v, str) or v not in allowed:
            raise self.error(name, f"unit {v!r} not supported; use one of {', '.join(allowed)}")
        return v
