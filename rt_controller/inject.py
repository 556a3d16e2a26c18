"""Injected latency on the controller node (``--inject-delay DIST``).

The controller holds each command back for a drawn delay before it sends it: from the
moment its sample was received, it spins until ``t_rx + d_k``, then sends (docs/realtime.md,
"Injected latency"). So the real two-process loop runs with a controlled extra latency on
top of its own, and the plant measures the arrival as always. The delays are drawn before
the run (seeded, one per sample, preallocated): the loop only reads ``d[k]``.

DIST (microseconds):

* ``fixed:D``            every command D us late;
* ``uniform:A:B``        U(A, B) us;
* ``hist:FILE``          drawn from a recorded histogram: FILE holds one delay in us per line
                         (samples, drawn with replacement) or two columns ``delay_us weight``
                         (a histogram; ``#`` starts a comment).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hdd_core.errors import UserError

MAX_DELAY_US = 1e5


@dataclass(frozen=True)
class DelayDist:
    spec: str
    kind: str
    a: float = 0.0
    b: float = 0.0
    values_us: tuple = ()
    weights: tuple = ()

    def draw_ns(self, n: int, seed: int) -> np.ndarray:
        """``n`` delays in ns (int64), seeded."""
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x1DE1]))
        if self.kind == "fixed":
            us = np.full(n, self.a)
        elif self.kind == "uniform":
            us = rng.uniform(self.a, self.b, n)
        else:
            v = np.asarray(self.values_us, float)
            w = np.asarray(self.weights, float)
            us = rng.choice(v, size=n, p=w / w.sum()) if len(v) else np.zeros(n)
        return np.round(us * 1e3).astype(np.int64)

    def describe(self) -> str:
        if self.kind == "fixed":
            return f"{self.a:g} us"
        if self.kind == "uniform":
            return f"U({self.a:g}, {self.b:g}) us"
        v, w = np.asarray(self.values_us), np.asarray(self.weights)
        mean = float((v * w).sum() / w.sum()) if len(v) else 0.0
        return f"histogram of {len(v)} values ({self.spec[5:]}), mean {mean:.1f} us, max {v.max():.1f} us"


def _us(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise UserError(f"--inject-delay {what}: expected a number of microseconds, got {text!r}") from None
    if not (math.isfinite(v) and 0 <= v <= MAX_DELAY_US):
        raise UserError(f"--inject-delay {what}: {text} us, expected 0 .. {MAX_DELAY_US:g} us")
    return v


def parse_delay(text: str) -> DelayDist:
    """A :class:`DelayDist` from DIST (module doc); :class:`UserError` naming what is wrong."""
    kind, _, rest = text.partition(":")
    if kind == "fixed" and rest:
        return DelayDist(text, "fixed", _us(rest, text))
    if kind == "uniform":
        parts = rest.split(":")
        if len(parts) == 2:
            a, b = _us(parts[0], text), _us(parts[1], text)
            if a > b:
                raise UserError(f"--inject-delay {text}: A must not exceed B")
            return DelayDist(text, "uniform", a, b)
    if kind == "hist" and rest:
        from hdd_core.files import open_regular

        path = Path(rest)
        try:
            with open_regular(path, "--inject-delay hist:") as f:
                lines = f.read(4 << 20).decode("utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise UserError(f"--inject-delay {text}: cannot read {path} ({exc.__class__.__name__})") from None
        vals, wts = [], []
        for i, line in enumerate(lines, 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            cols = line.replace(",", " ").split()
            if len(cols) not in (1, 2):
                raise UserError(f"{path}:{i}: expected 'delay_us' or 'delay_us weight', got {line!r}")
            vals.append(_us(cols[0], f"{path}:{i}"))
            try:
                w = float(cols[1]) if len(cols) == 2 else 1.0
            except ValueError:
                raise UserError(f"{path}:{i}: weight {cols[1]!r} is not a number") from None
            if not (math.isfinite(w) and w >= 0):
                raise UserError(f"{path}:{i}: weight {cols[1]!r} must be >= 0")
            wts.append(w)
        if not vals or sum(wts) <= 0:
            raise UserError(f"{path}: no delays (or only zero weights)")
        return DelayDist(text, "hist", values_us=tuple(vals), weights=tuple(wts))
    raise UserError(f"--inject-delay {text!r}: expected fixed:D, uniform:A:B or hist:FILE (microseconds)")
