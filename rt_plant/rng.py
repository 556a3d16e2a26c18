"""The plant's noise streams, drawn inside compiled code: numpy's own generator, bit for bit.

Every noise stream of a run (sensor noise, force noise, each NRRO filter's white noise) is
``numpy.random.default_rng(numpy.random.SeedSequence([seed, stream])).standard_normal()``
(:meth:`rt_plant.plant.Plant.reset`). The fused closed loop (:mod:`rt_controller.fused`)
draws the same numbers one period at a time inside its compiled loop, on every core,
instead of tabulating 6 x steps normals per run before the run (a third of the old batch's
time and most of its memory). So the three pieces numpy chains are written out here:

* **SeedSequence** (numpy ``bit_generator.pyx``, O'Neill's seed_seq design): the entropy
  [seed, stream] as 32-bit words, mixed into a pool of 4 words with ``hashmix`` / ``mix``
  (constants INIT_A, MULT_A, MIX_MULT_L, MIX_MULT_R), then ``generate_state(4, uint64)``
  (INIT_B, MULT_B) gives the generator's seed;
* **PCG64** (numpy ``pcg64.h``, the XSL-RR 128/64 generator): state' = state x M + inc mod
  2^128, output rotr64(hi ^ lo, hi >> 58), seeded as ``pcg_setseq_128_srandom_r``;
* **the ziggurat** of ``random_standard_normal`` (numpy ``distributions.c``; 256 boxes; the
  tables are numba's copy of numpy's, ``numba.np.random._constants``).

A stream's state is four uint64 (state hi, lo, increment hi, lo) in a row of a uint64
array. :func:`normals` fills an array from (seed, stream) for the tests, which hold every
piece equal to numpy's (tests/test_fused.py).
"""
from __future__ import annotations

import numpy as np

from hdd_core.jit import mulhi_intrinsic, njit, ziggurat_tables

ki_double, wi_double, fi_double, ziggurat_nor_r, ziggurat_nor_inv_r = ziggurat_tables()

U32 = np.uint64(0xFFFFFFFF)
_INIT_A, _MULT_A = np.uint64(0x43B0D7E5), np.uint64(0x931E8875)
_INIT_B, _MULT_B = np.uint64(0x8B51F9DD), np.uint64(0x58F38DED)
_MIX_L, _MIX_R = np.uint64(0xCA01F9DD), np.uint64(0x4973F715)
_XSHIFT = np.uint64(16)
_M_HI, _M_LO = np.uint64(2549297995355413924), np.uint64(4865540595714422341)   # PCG's 128-bit multiplier
_S32, _S63, _S58, _S11, _ONE, _MASK6 = (np.uint64(32), np.uint64(63), np.uint64(58), np.uint64(11), np.uint64(1),
                                        np.uint64(63))
_KI = ki_double.astype(np.uint64)
_WI = wi_double.astype(np.float64)
_FI = fi_double.astype(np.float64)
_TWO53_INV = 1.0 / 9007199254740992.0


@njit(cache=True, inline="always")
def _hashmix(value, h):
    """(hashmix(value), the hash constant after it), 32-bit arithmetic in uint64."""
    value = (value ^ h) & U32
    h = (h * _MULT_A) & U32
    value = (value * h) & U32
    value ^= value >> _XSHIFT
    return value, h


@njit(cache=True, inline="always")
def _mix(x, y):
    r = ((_MIX_L * x) - (_MIX_R * y)) & U32
    r ^= r >> _XSHIFT
    return r


#: the high 64 bits of the 128-bit product of two uint64 (one ``mul`` on x86-64 when compiled)
_mulhi = mulhi_intrinsic()


@njit(cache=True, inline="always")
def _next(hi, lo, ihi, ilo):
    """PCG64: (state', the next 64 bits): state' = state x M + inc (mod 2^128), then XSL-RR
    rotr64(hi ^ lo, hi >> 58) of state' (pcg64_next64). The state is passed, not stored, so that
    a loop of draws keeps it in registers."""
    nhi = _mulhi(lo, _M_LO) + lo * _M_HI + hi * _M_LO
    nlo = lo * _M_LO
    slo = nlo + ilo
    carry = np.uint64(1) if slo < nlo else np.uint64(0)
    hi = nhi + ihi + carry
    x = hi ^ slo
    rot = hi >> _S58
    return hi, slo, (x >> rot) | (x << ((np.uint64(64) - rot) & _MASK6))


@njit(cache=True, inline="always")
def _double(hi, lo, ihi, ilo):
    """(state', next_double): the top 53 bits over 2^53 (< 2^53: exact as int64)."""
    hi, lo, r = _next(hi, lo, ihi, ilo)
    return hi, lo, np.float64(np.int64(r >> _S11)) * _TWO53_INV


@njit(cache=True, inline="always")
def _normal(hi, lo, ihi, ilo):
    """(state', x): numpy's random_standard_normal, the ziggurat."""
    while True:
        hi, lo, r = _next(hi, lo, ihi, ilo)
        idx = r & np.uint64(0xFF)
        r >>= np.uint64(8)
        sign = r & _ONE
        rabs = (r >> _ONE) & np.uint64(0x000FFFFFFFFFFFFF)
        # x = +/- rabs wi[idx] (rabs < 2^52: exact as int64); the sign as a factor of -1 or 1,
        # an exact negation without a branch on a random bit (a mispredicted branch per normal)
        x = np.float64(np.int64(rabs)) * _WI[idx] * (1.0 - 2.0 * np.float64(np.int64(sign)))
        if rabs < _KI[idx]:
            return hi, lo, x
        if idx == 0:
            while True:
                hi, lo, d = _double(hi, lo, ihi, ilo)
                xx = -ziggurat_nor_inv_r * np.log1p(-d)
                hi, lo, d = _double(hi, lo, ihi, ilo)
                yy = -np.log1p(-d)
                if yy + yy > xx * xx:
                    if (rabs >> np.uint64(8)) & _ONE:
                        return hi, lo, -(ziggurat_nor_r + xx)
                    return hi, lo, ziggurat_nor_r + xx
        else:
            ii = np.int64(idx)
            hi, lo, d = _double(hi, lo, ihi, ilo)
            if (_FI[ii - 1] - _FI[ii]) * d + _FI[ii] < np.exp(-0.5 * x * x):
                return hi, lo, x


@njit(cache=True, inline="always")
def _step(R, i):
    """PCG64's state' = state x M + inc of the stream in row i (its output unused)."""
    R[i, 0], R[i, 1], _ = _next(R[i, 0], R[i, 1], R[i, 2], R[i, 3])


@njit(cache=True, inline="always")
def standard_normal(R, i):
    """numpy's random_standard_normal (the ziggurat) on the stream in row i."""
    hi, lo, x = _normal(R[i, 0], R[i, 1], R[i, 2], R[i, 3])
    R[i, 0] = hi
    R[i, 1] = lo
    return x


@njit(cache=True, inline="always")
def fill(R, i, out, scale):
    """out[:] = the next len(out) normals of the stream in row i, times ``scale`` (one stream's
    draws in a row: its state stays in registers)."""
    hi, lo, ihi, ilo = R[i, 0], R[i, 1], R[i, 2], R[i, 3]
    for t in range(out.shape[0]):
        hi, lo, x = _normal(hi, lo, ihi, ilo)
        out[t] = scale * x
    R[i, 0] = hi
    R[i, 1] = lo


@njit(cache=True, inline="always")
def seed(R, i, s, stream):
    """Row i of R := the PCG64 of ``SeedSequence([s, stream])`` (s, stream >= 0, uint64)."""
    # the entropy as 32-bit words: s (one word, two above 2^32), then the stream (one word)
    ent = np.zeros(4, np.uint64)
    n = 0
    ent[n] = s & U32
    n += 1
    if s >> _S32:
        ent[n] = s >> _S32
        n += 1
    ent[n] = stream & U32
    n += 1
    # mix_entropy into a pool of 4
    pool = np.zeros(4, np.uint64)
    h = _INIT_A
    for k in range(4):
        pool[k], h = _hashmix(ent[k] if k < n else np.uint64(0), h)
    for src in range(4):
        for dst in range(4):
            if src != dst:
                v, h = _hashmix(pool[src], h)
                pool[dst] = _mix(pool[dst], v)
    # generate_state(4, uint64): 8 words, read as 4 little-endian uint64
    h = _INIT_B
    w = np.zeros(8, np.uint64)
    for k in range(8):
        v = pool[k % 4]
        v = (v ^ h) & U32
        h = (h * _MULT_B) & U32
        v = (v * h) & U32
        v ^= v >> _XSHIFT
        w[k] = v
    s_hi, s_lo = w[0] | (w[1] << _S32), w[2] | (w[3] << _S32)      # initstate = (val[0] << 64) | val[1]
    q_hi, q_lo = w[4] | (w[5] << _S32), w[6] | (w[7] << _S32)      # initseq
    # pcg_setseq_128_srandom_r
    R[i, 0] = np.uint64(0)
    R[i, 1] = np.uint64(0)
    R[i, 2] = (q_hi << _ONE) | (q_lo >> _S63)
    R[i, 3] = (q_lo << _ONE) | _ONE
    _step(R, i)
    lo = R[i, 1] + s_lo
    carry = np.uint64(1) if lo < s_lo else np.uint64(0)
    R[i, 0] = R[i, 0] + s_hi + carry
    R[i, 1] = lo
    _step(R, i)


@njit(cache=True)
def normals(s, stream, out):
    """out[:] = the first len(out) normals of ``default_rng(SeedSequence([s, stream]))``."""
    R = np.zeros((1, 4), np.uint64)
    seed(R, 0, np.uint64(s), np.uint64(stream))
    fill(R, 0, out, 1.0)


@njit(cache=True)
def state_of(s, stream):
    """The PCG64 (state, inc) of ``SeedSequence([s, stream])`` as four uint64 (for the tests)."""
    R = np.zeros((1, 4), np.uint64)
    seed(R, 0, np.uint64(s), np.uint64(stream))
    return R[0].copy()
