"""Numeric operations for math written once, generic over its numeric state.

The plant and the controllers step either plain Python floats (one loop, fast, for the
real-time processes) or numpy arrays of shape (n_runs,) (a batch of closed loops
stepped together). Arithmetic operators work on both; the few functions that differ
come from one of these two namespaces, chosen once at construction::

    ops = FLOAT_OPS if n_runs is None else ARRAY_OPS

``const(v)`` is a constant operand of the math (a gain, a bound, a time step): a float
for the float path, a read-only 0-d float64 array for a batch. The values are the same;
numpy merely takes a Python float operand on a slower path (about twice the cost of an
operation on 1000 elements), which the batch pays for every constant in every step.

``sum_rows`` is for state a batch stacks into 2-D (parts, n_runs) arrays where the
float path loops over the parts and sums as it goes: on arrays it adds the rows (the
parts), on a float it is the identity.
"""
from __future__ import annotations

import math

import numpy as np


def _clip_float(x, lo, hi):
    return lo if x < lo else hi if x > hi else x


def _sign_float(x):
    return 1.0 if x > 0.0 else -1.0 if x < 0.0 else 0.0


def _where_float(c, a, b):
    return a if c else b


def _not_float(c):
    return not c


def _sum_rows_float(x):
    return x


def _const_array(v):
    c = np.array(float(v))
    c.flags.writeable = False
    return c


class FloatOps:
    """Scalar operations on Python floats (fast path for one loop)."""

    clip = staticmethod(_clip_float)
    copysign = staticmethod(math.copysign)
    exp = staticmethod(math.exp)
    sign = staticmethod(_sign_float)
    where = staticmethod(_where_float)
    isfinite = staticmethod(math.isfinite)
    logical_not = staticmethod(_not_float)
    sum_rows = staticmethod(_sum_rows_float)
    const = staticmethod(float)


def _clip_array(x, lo, hi):
    # two ufuncs: np.clip's Python-level wrapper costs ~5 us per call
    return np.minimum(np.maximum(x, lo), hi)


def _sum_rows_array(x):
    # rows added one after the other, x[0] + x[1] + ..., as a float loop adds them (numpy
    # reduces a C-ordered array's leading axis row by row, no pairwise summation)
    return np.add.reduce(x, axis=0)


class ArrayOps:
    """The same operations on numpy arrays (a batch)."""

    clip = staticmethod(_clip_array)
    copysign = staticmethod(np.copysign)
    exp = staticmethod(np.exp)
    sign = staticmethod(np.sign)
    where = staticmethod(np.where)
    isfinite = staticmethod(np.isfinite)
    logical_not = staticmethod(np.logical_not)
    sum_rows = staticmethod(_sum_rows_array)
    const = staticmethod(_const_array)


FLOAT_OPS = FloatOps()
ARRAY_OPS = ArrayOps()


def ops_for(n_runs: int | None):
    return FLOAT_OPS if n_runs is None else ARRAY_OPS
