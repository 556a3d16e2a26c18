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

Physical ranges (issue 23): a loader hands the table the range of every numeric key
(``ranges``: dotted key -> :class:`hdd_core.limits.Range`, array entries as ``[]``); the
getters check it where the key is read, so that no absurd but finite number (a current
limit of 1e308 A) reaches the numerics; :meth:`Table.in_range` checks a value derived from
a key (a gain in SI after the file's unit) against the same table.

Every problem at once (:meth:`Table.parsed_all`, plant files): the table *collects* the
problems instead of raising at the first.  A getter whose key is missing or wrong records
``FILE: key 'k': reason (what is expected); e.g. <an example line>`` and returns the
example's value (or the default) as a stand-in, so the parse goes on and finds the rest;
:meth:`Table.problem` records a semantic problem the same way.  At the end every problem,
and every unknown key (with the nearest known key as a suggestion), is raised as one
:class:`hdd_core.errors.UserErrors`: one line per problem.  A check the parser raises
(``raise t.error(...)``) still stops the parse; what was collected before it is reported
with it.
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

from .errors import UserError, UserErrors, where
from .limits import Range


#: Data files are small; anything larger is refused before it is read whole.
MAX_FILE_BYTES = 4 << 20


def load_toml(path: str | Path) -> "Table":
    """The TOML file ``path`` as a :class:`Table`; every failure is a one-line :class:`UserError`."""
    from .files import open_regular

    p = Path(path)
    try:
        with open_regular(p) as f:                  # a FIFO or a device: one line, never a blocked read
            raw = f.read(MAX_FILE_BYTES + 1)
    except UserError as exc:
        if "is a directory" in str(exc):
            raise UserError(f"{p}: is a directory, expected a TOML file") from None
        raise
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

    def __init__(self, data: dict[str, Any], path: Path, prefix: str, collector: "_Collector | None" = None,
                 ranges: "dict[str, Range | tuple[Range, ...]] | None" = None):
        self.data, self.path, self.prefix = data, path, prefix
        self.asked: set[str] = set()
        self.children: dict[str, "Table"] = {}
        self._collector = collector
        self._quiet = False      # a stand-in for a missing table: its own keys are not reported
        #: the physical range of each numeric key (dotted, array entries as ``[]``): checked
        #: where the key is read (:meth:`float`, :meth:`int`, :meth:`floats`, :meth:`in_range`)
        self.ranges = ranges if ranges is not None else {}

    def with_ranges(self, ranges: "dict[str, Range | tuple[Range, ...]]") -> "Table":
        """This table (and its children) checking ``ranges`` from now on; returns itself."""
        self.ranges = ranges
        for child in self.children.values():
            child.with_ranges(ranges)
        return self

    def range_of(self, name: str) -> "Range | tuple[Range, ...] | None":
        """The physical range of key ``name`` here, if its loader gave one."""
        import re
        return self.ranges.get(re.sub(r"\[\d+\]", "[]", self.key(name))) if self.ranges else None

    def in_range(self, name: str | None, v: float, rng: Range | None = None, shown: str | None = None) -> bool:
        """Whether ``v`` (a value derived from key ``name``, e.g. in SI after the file's unit)
        lies within ``rng`` (default: the key's own range); if not, the problem is recorded
        (raised when not collecting) naming the key."""
        rng = rng if rng is not None else self.range_of(name) if name else None
        p = rng.problem(v, shown) if isinstance(rng, Range) else None
        if p:
            self.problem(name, p)
            return False
        return True

    # -------------------------------------------------- every problem at once
    def parsed_all(self, parse, *args: Any, examples: dict[str, str] | None = None,
                   known: tuple[str, ...] = (), ranges: dict | None = None, **kwargs: Any):
        """As :meth:`parsed`, but collecting: every missing or wrong key, every
        :meth:`problem` and every unknown key is reported at once (module doc).
        ``examples``: an example line per dotted key (array indices as ``[]``:
        ``"linear.modes[].zeta"``), shown with its problem; its value stands in for a
        missing or wrong one so that the parse can go on."""
        col = self._collector = _Collector(self.path, examples or {})
        for child in self.children.values():
            child._collector = col
        if ranges is not None:
            self.with_ranges(ranges)
        try:
            result = parse(self, *args, **kwargs)
        except _Abort:
            raise col.error() from None
        except UserError as exc:
            if not any(exc_line.startswith(f"{self.path}: key '{k}'") for k, _ in col.items
                       for exc_line in [str(exc)]):
                col.raised(exc)
            raise col.error() from None
        self.asked.update(known)
        for k in self.unknown():
            col.add(k, "unknown key: misspelled, or not used in this file" + self._suggest(k))
        if col.items:
            raise col.error()
        self._collector = None
        return result

    def _suggest(self, dotted: str) -> str:
        import difflib

        parent, _, leaf = dotted.rpartition(".")
        t = self._find(parent)
        names = sorted(t.asked) if t is not None else []
        near = difflib.get_close_matches(leaf, names, n=1, cutoff=0.6)
        return f"; did you mean '{near[0]}'?" if near else (
            f"; known here: {', '.join(names)}" if names and len(names) <= 12 else "")

    def _find(self, prefix: str) -> "Table | None":
        if self.prefix == prefix:
            return self
        for c in self.children.values():
            if prefix == c.prefix or prefix.startswith(c.prefix + ".") or prefix.startswith(c.prefix + "["):
                hit = c._find(prefix)
                if hit is not None:
                    return hit
        return None

    def was_bad(self, name: str) -> bool:
        """Whether key ``name`` was wrong and a stand-in took its place (collecting): checks
        between it and other keys would only report the stand-in."""
        return self._collector is not None and self.key(name) in self._collector.stood_in

    def problem_count(self) -> int:
        """How many problems were recorded so far (0 when not collecting)."""
        return len(self._collector.items) if self._collector is not None else 0

    @property
    def collecting(self) -> bool:
        return self._collector is not None

    def problem(self, name: str | None, reason: str) -> None:
        """A problem with key ``name``: recorded when collecting, else raised at once. A key
        whose value was wrong already (a stand-in took its place) gets no second line: what
        the parse finds on the stand-in is not the file's."""
        if self._collector is None:
            raise self.error(name, reason)
        key = self.key(name) if name else (self.prefix or "")
        if key in self._collector.stood_in:
            return
        self._collector.add(key, reason)

    def _bad(self, name: str, reason: str, default: Any, stand_in: Any = ...) -> Any:
        """A missing or wrong value of ``name``: raise, or record it and return a stand-in
        (the example's value, else ``stand_in``, else the default; a table's stand-in is
        always ``stand_in``)."""
        if self._collector is None:
            raise self.error(name, reason)
        key = self.key(name)
        ex = self._collector.example_value(key) if not isinstance(stand_in, (dict, list)) else ...
        if ex is ...:
            ex = stand_in if stand_in is not ... else default
        if self._quiet:                           # inside a missing table: reported as the table
            if ex is ...:
                raise _Abort()
            return ex
        if ex is ...:
            raise self.error(name, reason)        # nothing to go on with: stop here
        self._collector.add(key, reason)
        self._collector.stood_in.add(key)
        return ex

    def parsed(self, parse, *args: Any, known: tuple[str, ...] = (), ranges: dict | None = None, **kwargs: Any):
        """``parse(self, *args, **kwargs)``, then :meth:`reject_unknown`; returns what ``parse`` did.

        ``known``: top-level keys that are valid although the parse may not read them (a
        value the caller overrides, e.g. ``duration_s`` when ``--duration`` is given);
        ``ranges``: the physical range of each numeric key (:attr:`ranges`)."""
        if ranges is not None:
            self.with_ranges(ranges)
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
            t = self.children[prefix] = Table(v, self.path, prefix, self._collector, self.ranges)
        return t

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def error(self, name: str | None, reason: str) -> UserError:
        key = self.key(name) if name else (self.prefix or None)
        if self._collector is not None and key:
            reason += self._collector.example_text(key)
        return where(self.path, key, reason)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ..., expect: str = "", stand_in: Any = ...) -> Any:
        self.asked.add(name)
        if name not in self.data:
            if default is ...:
                return self._bad(name, "missing" + (f", expected {expect}" if expect else ""), default, stand_in)
            return default
        return self.data[name]

    def table(self, name: str, default: Any = ...) -> "Table":
        stand = name not in self.data and default is ...
        v = self.raw(name, default, expect="a table", stand_in={})
        if v is None:
            return None  # type: ignore[return-value]
        if not isinstance(v, dict):
            stand = True
            v = self._bad(name, f"expected a table, got {type(v).__name__}", default, {})
            if not isinstance(v, dict):
                v = {}
        t = self._child(v, self.key(name))
        t._quiet = t._quiet or (stand and self._collector is not None) or self._quiet
        return t

    def tables(self, name: str, default: Any = ...) -> list["Table"]:
        v = self.raw(name, default, expect="an array of tables", stand_in=[])
        if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
            v = self._bad(name, "expected an array of tables ([[...]] or [{...}, ...])", default, [])
            if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
                v = []
        return [self._child(t, f"{self.key(name)}[{i}]") for i, t in enumerate(v)]

    def str(self, name: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        one_of = f"one of {', '.join(repr(c) for c in choices)}" if choices else "a string"
        v = self.raw(name, default, expect=one_of, stand_in=choices[0] if choices else "")
        if not isinstance(v, str):
            return self._bad(name, f"expected {one_of}, got {v!r}", default, choices[0] if choices else "")
        if choices is not None and v not in choices:
            return self._bad(name, f"{v!r} is not one of {', '.join(choices)}", default, choices[0])
        return v

    def bool(self, name: str, default: Any = ...) -> bool:
        v = self.raw(name, default, expect="true or false", stand_in=False)
        if not isinstance(v, bool):
            return self._bad(name, f"expected true or false, got {v!r}", default, False)
        return v

    def int(self, name: str, default: Any = ..., min: int | None = None) -> int:
        what = "an integer" + (f" >= {min}" if min is not None else "")
        v = self.raw(name, default, expect=what, stand_in=min if min is not None else 1)
        if isinstance(v, bool) or not isinstance(v, int):
            return self._bad(name, f"expected {what}, got {v!r}", default, min if min is not None else 1)
        if min is not None and v < min:
            return self._bad(name, f"must be >= {min}, got {v}", default, min)
        return self._ranged(name, v, default)

    def float(self, name: str, default: Any = ..., *, min: float | None = None,
              max: float | None = None, positive: bool = False,
              nonnegative: bool = False, ranged: bool = True) -> float:
        """A finite number (and the key's physical range, unless ``ranged=False``: the parser
        checks it itself with :meth:`in_range`, after checks of its own with better words)."""
        cond = [c for c, on in (("> 0", positive), (">= 0", nonnegative),
                                (f">= {min}", min is not None), (f"<= {max}", max is not None)) if on]
        what = "a number" + (" " + " and ".join(cond) if cond else "")
        stand = 1.0 if min is None or min <= 1.0 <= (max if max is not None else math.inf) else float(min)
        if max is not None and stand > max:
            stand = float(max)
        v = self.raw(name, default, expect=what, stand_in=stand)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return self._bad(name, f"expected {what}, got {v!r}", default, stand)
        raw, v = v, _as_float(v)
        if not math.isfinite(v):
            got = f"an integer of {len(str(abs(raw)))} digits" if isinstance(raw, int) else f"{v}"
            return self._bad(name, f"must be finite, got {got}", default, stand)
        if positive and not v > 0:
            return self._bad(name, f"must be > 0, got {v}", default, stand)
        if nonnegative and v < 0:
            return self._bad(name, f"must be >= 0, got {v}", default, stand)
        if min is not None and v < min:
            return self._bad(name, f"must be >= {min}, got {v}", default, stand)
        if max is not None and v > max:
            return self._bad(name, f"must be <= {max}, got {v}", default, stand)
        return self._ranged(name, v, default) if ranged else v

    def _ranged(self, name: str, v, default: Any):
        """``v`` if within the key's physical range (:meth:`range_of`), else the problem."""
        rng = self.range_of(name) if name in self.data else None     # a default is in range
        if isinstance(rng, Range):
            p = rng.problem(v)
            if p:
                clip = rng.clip(v)
                return self._bad(name, p, default, int(round(clip)) if isinstance(v, int) else clip)
        return v

    def floats(self, name: str, default: Any = ..., length: int | None = None) -> list[float]:
        what = f"an array of {length} numbers" if length else "an array of numbers"
        stand = [1.0] * (length or 0)
        v = self.raw(name, default, expect=what, stand_in=stand)
        if not isinstance(v, list):
            return self._bad(name, f"expected {what}, got {v!r}", default, stand)
        out = []
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(_as_float(x)):
                return self._bad(name, f"{name}[{i}]: expected a finite number, got {x!r}", default, stand)
            out.append(float(x))
        if length is not None and len(out) != length:
            return self._bad(name, f"expected {length} numbers, got {len(out)}", default, stand)
        rng = self.range_of(name) if name in self.data else None
        for i, x in enumerate(out):
            r = rng[min(i, len(rng) - 1)] if isinstance(rng, tuple) else rng
            p = r.problem(x) if r is not None else None
            if p:
                return self._bad(name, f"{name}[{i}]: {p}", default, stand)
        return out

    def unit(self, name: str, allowed: tuple[str, ...], default: Any = ...) -> str:
        v = self.raw(name, default, expect=f"one of {', '.join(allowed)}", stand_in=allowed[0])
        if not isinstance(v, str) or v not in allowed:
            return self._bad(name, f"unit {v!r} not supported; use one of {', '.join(allowed)}", default,
                             allowed[0])
        return v


def _as_float(x) -> float:
    """A TOML number as a float (an integer beyond any float: infinite, refused as such)."""
    try:
        return float(x)
    except OverflowError:
        return math.inf if x > 0 else -math.inf


class _Abort(Exception):
    """Inside a stand-in table, a value with nothing to stand in for it: stop the parse
    (the table's own problem is already recorded)."""


class _Collector:
    """The problems of one file being read in collecting mode (:meth:`Table.parsed_all`)."""

    def __init__(self, path: Path, examples: dict[str, str]):
        self.path, self.examples = path, examples
        self.items: list[tuple[str, str]] = []
        self.stood_in: set[str] = set()       # keys whose wrong value a stand-in replaced

    @staticmethod
    def _pattern(key: str) -> str:
        import re
        return re.sub(r"\[\d+\]", "[]", key)

    def example_line(self, key: str) -> str | None:
        return self.examples.get(self._pattern(key))

    def example_text(self, key: str) -> str:
        import re
        line = self.example_line(key)
        return "; e.g. " + re.sub(r"\s{2,}#", "  #", line) if line else ""

    def example_value(self, key: str) -> Any:
        """The value of the example line of ``key`` (``...`` if none, or unparseable)."""
        line = self.example_line(key)
        if not line:
            return ...
        body = line.split("]", 1)[1] if line.startswith("[") else line
        try:
            return next(iter(tomllib.loads(body.strip()).values()))
        except (tomllib.TOMLDecodeError, StopIteration):
            return ...

    def add(self, key: str, reason: str) -> None:
        if (key, reason) not in self.items:
            self.items.append((key, reason))

    def raised(self, exc: UserError) -> None:
        self.items.append(("", str(exc)))

    def error(self) -> UserError:
        lines = []
        for key, reason in self.items:
            if not key and reason.startswith(f"{self.path}"):
                lines.append(reason)               # a raised error, already located
            else:
                lines.append(str(where(self.path, key or None, reason + (self.example_text(key) if key else ""))))
        if len(lines) == 1:
            return UserError(lines[0])
        return UserErrors(lines)
