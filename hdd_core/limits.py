"""Bounds of the command-line values (argparse types): a value beyond them is one line and
exit 2, before anything is allocated or started (issue 13: ``--duration 1e9`` asked numpy
for 145 TiB, ``--timeout 1e308`` waited forever).  Light: the standard library only (the
foundation layer: it imports nothing of the project above it)."""
from __future__ import annotations

import argparse
import math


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
