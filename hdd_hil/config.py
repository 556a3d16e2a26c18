"""Typed reading of TOML data files with errors that name file, key and reason.

Every data file of the project (plants, scenarios, gains) is read through
:class:`Table`, so a missing key, a wrong type or a wrong unit is reported as
``FILE: key 'section.name': reason`` instead of a traceback.

Strict reading: a :class:`Table` records every key a parser asked for (``raw`` and
everything built on it; ``has`` only looks).  After parsing, the loader calls
:meth:`Table.reject_unknown` (or parses through :meth:`Table.parsed`, which does both):
any key of the file that no parser asked for, at any depth, is an error naming it, so
a misspelled key is never silently ignored.  A file that is not UTF-8 or not TOML,
missing, a directory or unreadable is one line too (:func:`load_toml`).
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

from .errors import UserError, where


#: Data files are small; anything larger is refused before it is read whole.
MAX_FILE_BYTES = 4 << 20


def load_toml(path: str | Path) -> "Table":
    """The TOML file ``path`` as a :class:`Table`; every failure is a one-line :class:`UserError`."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise UserError(f"{p}: file not found") from None
    except IsADirectoryError:
        raise UserError(f"{p}: is a directory, expected a TOML file") from None
    except OSError as exc:
        raise UserError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise UserError(f"{p}: larger than {MAX_FILE_BYTES >> 20} MiB, not a data file of this project")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{p}: not UTF-8 text (byte {exc.start}: {raw[exc.start:exc.start + 1]!r})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{p}: not valid TOML ({exc})") from None
    except RecursionError:
        raise UserError(f"{p}: not valid TOML (nested too deeply)") from None
    return Table(data, p, "")


class Table:
    """A TOML table that knows its file and dotted key prefix, and which keys were asked for."""

    def __init__(self, data: dict[str, Any], path: Path, prefix: str):
        self.data, self.path, self.prefix = data, path, prefix
        self.asked: set[str] = set()
        self.children: dict[str, "Table"] = {}

    def parsed(self, parse, *args: Any, known: tuple[str, ...] = (), **kwargs: Any):
        """``parse(self, *args, **kwargs)``, then :meth:`reject_unknown`; returns what ``parse`` did.

        ``known``: top-level keys that are valid although the parse may not read them (a
        value the caller overrides, e.g. ``duration_s`` when ``--duration`` is given)."""
        result = parse(self, *args, **kwargs)
        self.asked.update(known)
        self.reject_unknown()
        return result

    def unknown(self) -> list[str]:
        """Dotted names of the keys (at any depth) that no parser asked for."""
        out = [self.key(k) for k in self.data if k not in self.asked]
        for child in self.children.values():
            out += child.unknown()
        return out

    def reject_unknown(self) -> None:
        """:class:`UserError` naming the first key no parser asked for (a misspelling, or a
        key that means nothing here), with how many there are."""
        bad = self.unknown()
        if bad:
            more = f" (and {len(bad) - 1} more: {', '.join(bad[1:4])}{', ...' if len(bad) > 4 else ''})" \
                if len(bad) > 1 else ""
            raise where(self.path, bad[0], f"unknown key: misspelled, or not used in this file{more}")

    def _child(self, v: dict[str, Any], prefix: str) -> "Table":
        t = self.children.get(prefix)
        if t is None or t.data is not v:
            t = self.children[prefix] = Table(v, self.path, prefix)
        return t

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def error(self, name: str | None, reason: str) -> UserError:
        return where(self.path, self.key(name) if name else (self.prefix or None), reason)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ...) -> Any:
        self.asked.add(name)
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
        return self._child(v, self.key(name))

    def tables(self, name: str, default: Any = ...) -> list["Table"]:
        v = self.raw(name, default)
        if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
            raise self.error(name, "expected an array of tables ([[...]])")
        return [self._child(t, f"{self.key(name)}[{i}]") for i, t in enumerate(v)]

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
