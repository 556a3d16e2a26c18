#!/usr/bin/env python3
"""Per-frame cost of the servo-bus codec in the hot loop, and of the E2E CRC (issue 13).

Prints, for one process on this machine (read the figures side by side, not against
other runs):

* the frame encode and decode as the two loops call them, with E2E protection
  (``bridge.codec.ServoCodec``: struct pack/unpack + CRC-8 + the frame-kind and length
  checks) and without it (the unprotected layout of servo bus version 1, rebuilt here
  exactly as its codec did it: one ``struct`` pack/unpack per frame);
* the CRC-8 alone: the table-driven loop the codec uses (bytes 1..7 of a frame, the data
  ID / id / freshness prefix precomputed), and the libraries that could replace it:
  crccheck (in the lock, via cantools), and crcmod-plus / fastcrc / anycrc when
  installed (a C or Rust extension: each call also pays the slice of bytes 1..7);
* an empty Python call, the floor of any per-frame function call.

Usage: ``.venv/bin/python benchmarks/codec.py [--number N] [--repeat R] [--json]``
(min over R repeats of N calls each; default 200000 x 7).
"""
from __future__ import annotations

import argparse
import json
import struct
import sys
import timeit
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge import codec  # noqa: E402


class Frame:
    """The attributes of a received ``can.Message`` the readers look at (python-can's own
    Message has them as slots too)."""

    __slots__ = ("arbitration_id", "data", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd")

    def __init__(self, arbitration_id: int, data: bytes):
        self.arbitration_id, self.data = arbitration_id, bytearray(data)
        self.is_extended_id = self.is_remote_frame = self.is_error_frame = self.is_fd = False


def _v1():
    """Servo bus version 1 (no E2E), as its codec was: one struct call per frame."""
    pos = struct.Struct("<HiBB")
    cmd = struct.Struct("<HiBB")
    lsb_p, lsb_c, hi, lo = codec.POSITION_LSB_M, codec.CURRENT_LSB_A, codec._HI, codec._LO

    def enc_pos(seq, y_m, flags=0, ctr=0):
        x = y_m / lsb_p
        if x >= hi:
            raw = codec.INT32_MAX
        elif x < lo:
            raw = codec.INT32_MIN
        else:
            raw = round(x)
        return pos.pack(seq & 0xFFFF, raw, flags, ctr if ctr < 255 else 255)

    def dec_pos(payload):
        seq, raw, flags, ctr = pos.unpack(payload)
        return seq, raw * lsb_p, flags, ctr

    def enc_cmd(seq, u_a, mode=0, status=0):
        x = u_a / lsb_c
        if x >= hi:
            raw = codec.INT32_MAX
        elif x < lo:
            raw = codec.INT32_MIN
        else:
            raw = round(x)
        return cmd.pack(seq & 0xFFFF, raw, mode, status)

    def dec_cmd(payload):
        seq, raw, mode, status = cmd.unpack(payload)
        return seq, raw * lsb_c, mode, status

    return enc_pos, dec_pos, enc_cmd, dec_cmd


def _libraries(prefix_state: int, frame: bytes) -> dict:
    """CRC libraries that compute the same CRC (bytes 1..7, continuing from the prefix)."""
    out = {}
    mv = memoryview(frame)
    from crccheck.crc import Crc8Base

    class Profile1(Crc8Base):
        _names = ("CRC-8/SAE-J1850 as E2E profile 1",)
        _width, _poly, _initvalue, _reflect_input, _reflect_output, _xor_output = 8, codec.CRC_POLY, 0, False, \
            False, 0

    assert Profile1.calc(frame[1:], initvalue=prefix_state) == frame[0]
    out["crccheck 1.3 (pure Python, in the lock)"] = (lambda: Profile1.calc(mv[1:], initvalue=prefix_state))
    try:
        import crcmod

        f = crcmod.mkCrcFun(0x100 | codec.CRC_POLY, initCrc=0, rev=False, xorOut=0)
        assert f(frame[1:], prefix_state) == frame[0]
        ext = getattr(getattr(crcmod, "crcmod", crcmod), "_usingExtension", None)
        out[f"crcmod{'-plus' if hasattr(crcmod, '__version__') else ''} (C extension: {ext})"] = \
            (lambda: f(mv[1:], prefix_state))
    except ImportError:
        pass
    try:
        import anycrc

        a = anycrc.CRC(width=8, poly=codec.CRC_POLY, init=prefix_state, refin=False, refout=False, xorout=0)
        assert a.calc(frame[1:]) == frame[0]
        out["anycrc (C, init = prefix state)"] = (lambda: a.calc(mv[1:]))
    except (ImportError, TypeError):
        pass
    try:
        import fastcrc

        # fastcrc's named algorithms fix init/xorout; autosar/sae_j1850 are not profile 1's:
        # timed for the call cost only (a different CRC)
        out["fastcrc crc8.sae_j1850 (Rust; other init, call cost only)"] = \
            (lambda: fastcrc.crc8.sae_j1850(bytes(mv[1:])))
    except ImportError:
        pass
    return out


def measure(number: int, repeat: int) -> dict:
    sc = codec.ServoCodec(0xBEEF)
    enc_p, enc_c = sc.encode_position_sample, sc.encode_current_command
    rd_p, rd_c = sc.read_position_sample, sc.read_current_command
    k = 0x12345
    ps = Frame(codec.ID_POSITION_SAMPLE, enc_p(k, 1.234e-4, codec.PS_REALTIME))
    cc = Frame(codec.ID_CURRENT_COMMAND, enc_c(k, -3.21e-3, codec.MODE_TRACK_FOLLOW, 0))
    assert rd_p(ps, k - 1)[0] == 0 and rd_c(cc, k)[0] == 0
    v1_ep, v1_dp, v1_ec, v1_dc = _v1()
    p1, c1 = v1_ep(k, 1.234e-4, 1, 0), v1_ec(k, -3.21e-3, 3, 0)
    st = codec._T[sc.start_state(codec.ID_POSITION_SAMPLE) ^ ((k >> 16) & 0xFF)]
    payload = bytes(ps.data)
    T = codec._T

    def crc_table(b=ps.data, st=st):
        c = T[st ^ b[1]]
        c = T[c ^ b[2]]
        c = T[c ^ b[3]]
        c = T[c ^ b[4]]
        c = T[c ^ b[5]]
        c = T[c ^ b[6]]
        return T[c ^ b[7]]

    assert crc_table() == payload[0]

    def empty(*a):
        return None

    cases = {
        "empty Python call (floor)": lambda: empty(ps, k),
        "v1 encode PositionSample (no E2E)": lambda: v1_ep(k, 1.234e-4, 1, 0),
        "v1 decode PositionSample (no E2E)": lambda: v1_dp(p1),
        "v1 encode CurrentCommand (no E2E)": lambda: v1_ec(k, -3.21e-3, 3, 0),
        "v1 decode CurrentCommand (no E2E)": lambda: v1_dc(c1),
        "E2E encode PositionSample": lambda: enc_p(k, 1.234e-4, 1),
        "E2E read PositionSample (checks + CRC)": lambda: rd_p(ps, k - 1),
        "E2E encode CurrentCommand": lambda: enc_c(k, -3.21e-3, 3, 0),
        "E2E read CurrentCommand (checks + CRC)": lambda: rd_c(cc, k),
        "CRC-8 table loop, 7 bytes (the codec's)": crc_table,
    }
    cases.update({f"CRC-8 {name}": fn for name, fn in _libraries(st, payload).items()})
    out = {}
    for name, fn in cases.items():
        t = min(timeit.repeat(fn, number=number, repeat=repeat)) / number
        out[name] = t * 1e9
    # the lambda around each case costs one call; report it so the figures can be read net
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--number", type=int, default=200_000)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    res = measure(a.number, a.repeat)
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    floor = res["empty Python call (floor)"]
    print(f"codec cost per call (min of {a.repeat} x {a.number}; each through one lambda, the floor row)")
    print(f"  {'what':58s} {'ns':>7s} {'ns net':>7s}")
    for name, ns in res.items():
        print(f"  {name:58s} {ns:7.0f} {ns - floor:7.0f}")
    v1 = res["v1 decode PositionSample (no E2E)"]
    new = res["E2E read PositionSample (checks + CRC)"]
    print(f"decode PositionSample: {v1:.0f} ns before, {new:.0f} ns with E2E (+{new - v1:.0f} ns)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
