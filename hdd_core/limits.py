"""Bounds of the command-line values (argparse types): a value beyond them is one line and
exit 2, before anything is allocated or started (issue 13: ``--duration 1e9`` asked numpy
for 145 TiB, ``--timeout 1e308`` waited forever); and :class:`Range`, the physical range
of every number a data file gives (issue 23), which :class:`hdd_core.config.Table` checks
where it reads the key.  Light: the standard library only (the foundation layer: it
imports nothing of the project above it)."""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Range:
    """The physical range of a number a file or an option gives (issue 23): every number has
    one, checked where it is read (:class:`hdd_core.config.Table` looks a key's range up in
    the ``ranges`` table its loader hands it; options use :func:`option`), the key or the
    option named, exit 2.

    ``lo .. hi`` inclusive (``lo_open``: ``lo`` itself excluded, ``hi_open`` likewise);
    ``signed``: the magnitude is ranged, either sign allowed; ``zero``: 0 is allowed besides
    the range (a mode frequency of 0 is the rigid body); ``integer``: a whole number;
    ``unit`` and ``what`` (a few words: what the range is) go into the message."""

    lo: float
    hi: float
    unit: str = ""
    what: str = ""
    lo_open: bool = False
    hi_open: bool = False
    signed: bool = False
    zero: bool = False
    integer: bool = False

    def text(self) -> str:
        u = f" {self.unit}" if self.unit else ""
        lo = f"{'> ' if self.lo_open else ''}{self.lo:g}"
        hi = f"{'< ' if self.hi_open else ''}{self.hi:g}"
        mag = "|x| " if self.signed else ""
        return f"{mag}{lo} .. {hi}{u}" + (" or 0" if self.zero else "")

    def contains(self, v: float) -> bool:
        if isinstance(v, float) and not math.isfinite(v):
            return False
        if self.integer and v != int(v):
            return False
        if v == 0 and self.zero:
            return True
        x = abs(v) if self.signed else v
        above = x > self.lo if self.lo_open else x >= self.lo
        below = x < self.hi if self.hi_open else x <= self.hi
        return above and below

    def problem(self, v: float, shown: str | None = None, word: str = "the physical range") -> str | None:
        """None when ``v`` is within the range, else the reason (``shown``: how the value is
        printed, when not as ``v`` in the range's unit)."""
        if self.contains(v):
            return None
        u = f" {self.unit}" if self.unit else ""
        val = shown if shown is not None else f"{_num(v)}{u}"
        return f"{val} is outside {word} {self.text()}" + (f" ({self.what})" if self.what else "")

    def clip(self, v: float) -> float:
        """The nearest value within the range (the stand-in of a collecting parse)."""
        v = _num_float(v)
        if not math.isfinite(v):
            return self.lo if self.lo > 0 or not self.zero else 0.0
        s = -1.0 if self.signed and v < 0 else 1.0
        x = min(max(abs(v) if self.signed else v, self.lo), self.hi)
        if self.lo_open and x <= self.lo:
            x = self.lo * 1.5 if self.lo > 0 else (self.lo + self.hi) / 2
        if self.hi_open and x >= self.hi:
            x = (self.lo + self.hi) / 2
        return s * x


def _num_float(v) -> float:
    try:
        return float(v)
    except OverflowError:                  # a TOML integer beyond any float
        return math.inf if v > 0 else -math.inf


def _num(v) -> str:
    """A number as a message shows it (``1e+308``, ``12``; an integer too large for a float
    by its digit count)."""
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v) if abs(v) < 10**15 else f"an integer of {len(str(abs(v)))} digits"
    return f"{v:g}"


def option(rng: Range, name: str = ""):
    """An argparse ``type`` for a number option within ``rng`` (one line and exit 2 beyond it)."""
    def parse(text: str):
        try:
            v = int(text) if rng.integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'an integer' if rng.integer else 'a number'}, got {text!r}") from None
        p = rng.problem(v, shown=text + (f" {rng.unit}" if rng.unit else ""), word="the range")
        if p:
            raise argparse.ArgumentTypeError(p)
        return v
    parse.__name__ = name or "number"
    return parse


#: The E2E data ID's range (bridge.codec's frames carry it in their CRC).
DATA_ID_MIN, DATA_ID_MAX = 1, 0xFFFF

#: Bounds of the options every run takes (one line and exit 2 beyond them).
MAX_DURATION_S = 3600.0          # an hour of samples: 72 M periods at 20 kHz, ~12 GB of records
MIN_DURATION_S = 1e-3
MAX_TIMEOUT_S = 3600.0
RATE_RANGE_HZ = (5_000.0, 100_000.0)   # the servo rate of any command (issue 12: 5 .. 100 kHz)


def check_data_id(data_id: object) -> int:
    """``data_id`` as an int in 1..65535, else :class:`ValueError`."""
    if isinstance(data_id, bool) or not isinstance(data_id, int) or not DATA_ID_MIN <= data_id <= DATA_ID_MAX:
        raise ValueError(f"data ID {data_id!r}: expected an integer {DATA_ID_MIN}..{DATA_ID_MAX}")
    return data_id


def positive_float(text: str) -> float:
    """An option that must be a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def bounded_duration(text: str) -> float:
    v = _number(text)
    if not MIN_DURATION_S <= v <= MAX_DURATION_S:
        raise argparse.ArgumentTypeError(f"{text}: expected {MIN_DURATION_S:g} .. {MAX_DURATION_S:g} s")
    return v


def bounded_seconds(text: str) -> float:
    v = _number(text)
    if not 0 < v <= MAX_TIMEOUT_S:
        raise argparse.ArgumentTypeError(f"{text}: expected > 0 and <= {MAX_TIMEOUT_S:g} s")
    return v


def bounded_rate(text: str) -> float:
    v = _number(text)
    lo, hi = RATE_RANGE_HZ
    if not lo <= v <= hi:
        raise argparse.ArgumentTypeError(f"{text} Hz: the servo rate must be within {lo / 1e3:g} kHz .. {hi / 1e3:g} kHz")
    return v


def bounded_us(text: str) -> float:
    v = _number(text)
    if not 0 <= v <= 1e6:
        raise argparse.ArgumentTypeError(f"{text}: expected 0 .. 1e6 us")
    return v


def parse_seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 0 <= v < 2**32:
        raise argparse.ArgumentTypeError(f"expected 0 .. 2**32-1, got {v}")
    return v


MAX_RUNS = 100_000
MAX_FREQ_HZ = 1e7


def bounded_runs(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 1 <= v <= MAX_RUNS:
        raise argparse.ArgumentTypeError(f"{text}: expected 1 .. {MAX_RUNS} runs")
    return v


def bounded_freq(text: str) -> float:
    v = _number(text)
    if not 0 < v <= MAX_FREQ_HZ:
        raise argparse.ArgumentTypeError(f"{text}: expected a frequency > 0 and <= {MAX_FREQ_HZ:g} Hz")
    return v


class _Renamed(argparse.Action):
    """An option's old spelling: still accepted (into the new option's ``dest``), hidden from
    ``--help``, and it says the new spelling on stderr once."""

    def __init__(self, option_strings, dest, new: str = "", **kw):
        kw["help"] = argparse.SUPPRESS
        super().__init__(option_strings, dest, **kw)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None):
        import sys
        print(f"{parser.prog}: note: {option_string} is now {self.new}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def renamed_option(p, old: str, new: str, dest: str, metavar: str | None = None) -> None:
    """Accept ``old`` as a hidden, still working spelling of ``new`` (stored into ``dest``)."""
    p.add_argument(old, dest=dest, action=_Renamed, new=new, metavar=metavar, default=argparse.SUPPRESS)


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line (``PROG: error: ...``) and exit 2,
    like every other mistake of the command line; ``--help`` still prints the usage."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def parse_data_id(text: str) -> int:
    try:
        return check_data_id(int(text, 0))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc) if "data ID" in str(exc) else f"expected an integer, got {text!r}") \
            from None


def parse_watchdog(text: str) -> int | None:
    if text.lower() in ("none", "off", "never"):
        return None
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of periods or 'none', got {text!r}") from None
    if not 1 <= v <= 10_000_000:
        raise argparse.ArgumentTypeError(f"expected 1 .. 10000000 periods, got {v}")
    return v
