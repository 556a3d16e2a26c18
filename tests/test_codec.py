"""bridge.codec against cantools' reading of bridge/servo_bus.dbc, field by field, and the
E2E protection (CRC-8 SAE J1850 as AUTOSAR E2E profile 1 computes it) against crccheck."""
from __future__ import annotations

import math
import struct
import subprocess
import sys
from pathlib import Path

import cantools
import pytest
from crccheck.crc import Crc8Base
from hypothesis import given, settings
from hypothesis import strategies as st

import bridge
from bridge import codec as c

DB = cantools.database.load_file(str(bridge.dbc_path()))
PS = DB.get_message_by_name("PositionSample")
CC = DB.get_message_by_name("CurrentCommand")
RC = DB.get_message_by_name("RunControl")
HBP = DB.get_message_by_name("Heartbeat_plant")
HBC = DB.get_message_by_name("Heartbeat_controller")
FAST = settings(max_examples=150, deadline=None)
DATA_ID = 0xA5C3
X = c.ServoCodec(DATA_ID)

u16 = st.integers(0, 0xFFFF)
u8 = st.integers(0, 0xFF)
i32 = st.integers(c.INT32_MIN, c.INT32_MAX)
ks = st.integers(0, 2**24)
positions = st.floats(c.POSITION_MIN_M, c.POSITION_MAX_M)
currents = st.floats(c.CURRENT_MIN_A, c.CURRENT_MAX_A)


class Profile1(Crc8Base):
    """CRC-8/SAE-J1850 with E2E profile 1's parameters (start 0x00, no final XOR), from crccheck."""

    _width, _poly, _initvalue, _reflect_input, _reflect_output, _xor_output = 8, 0x1D, 0x00, False, False, 0x00


def reference_crc(data_id: int, can_id: int, fresh: int, payload: bytes) -> int:
    """The spec (docs/servo-bus.md): CRC over data ID lo, hi, id lo, hi, freshness, bytes 1..7."""
    return Profile1.calc(bytes([data_id & 0xFF, data_id >> 8, can_id & 0xFF, can_id >> 8, fresh]) + payload[1:8])


class Frame:
    def __init__(self, can_id: int, data: bytes, **flags: bool):
        self.arbitration_id, self.data = can_id, bytearray(data)
        self.is_extended_id = flags.get("ext", False)
        self.is_remote_frame = flags.get("rtr", False)
        self.is_error_frame = flags.get("err", False)
        self.is_fd = flags.get("fd", False)


def _dec(msg: cantools.database.Message, payload: bytes) -> dict:
    return msg.decode(payload, decode_choices=False, scaling=True)


def _ps_signals(k: int, y: float, flags: int, crc: int) -> dict:
    return {
        "crc": crc,
        "counter": k & 0xF,
        "realtime": flags & 1,
        "late_command": flags >> 1 & 1,
        "position_saturated": flags >> 2 & 1,
        "safe_state": flags >> 3 & 1,
        "seq": k & 0xFFFF,
        "position": y,
    }


def _cc_signals(k: int, u: float, mode: int, status: int, crc: int) -> dict:
    return {"crc": crc, "counter": k & 0xF, "seq": k & 0xFFFF, "current": u, "mode": mode,
            "current_clamped": status & 1, "field_saturated": status >> 1 & 1}


# --- constants -------------------------------------------------------------------
def test_ids_and_dlcs_match_dbc() -> None:
    expect = {
        "RunControl": (c.ID_RUN_CONTROL, c.DLC_RUN_CONTROL),
        "CurrentCommand": (c.ID_CURRENT_COMMAND, c.DLC_CURRENT_COMMAND),
        "PositionSample": (c.ID_POSITION_SAMPLE, c.DLC_POSITION_SAMPLE),
        "Heartbeat_plant": (c.ID_HEARTBEAT_PLANT, c.DLC_HEARTBEAT),
        "Heartbeat_controller": (c.ID_HEARTBEAT_CONTROLLER, c.DLC_HEARTBEAT),
    }
    assert {m.name: (m.frame_id, m.length) for m in DB.messages} == expect
    assert all(not m.is_extended_frame and not m.is_fd and m.frame_id <= 0x7FF for m in DB.messages)
    assert c.heartbeat_id(c.NODE_PLANT) == c.ID_HEARTBEAT_PLANT == 0x701
    assert c.heartbeat_id(c.NODE_CONTROLLER) == c.ID_HEARTBEAT_CONTROLLER == 0x702


def test_priority_follows_criticality() -> None:
    assert c.ID_RUN_CONTROL < c.ID_CURRENT_COMMAND < c.ID_POSITION_SAMPLE < c.ID_HEARTBEAT_PLANT


def test_scaling_and_layout_match_dbc() -> None:
    pos, cur = PS.get_signal_by_name("position"), CC.get_signal_by_name("current")
    assert pos.scale == c.POSITION_LSB_M and pos.offset == 0 and pos.unit == "m"
    assert cur.scale == c.CURRENT_LSB_A and cur.offset == 0 and cur.unit == "A"
    assert (pos.minimum, pos.maximum) == (c.POSITION_MIN_M, c.POSITION_MAX_M)
    assert (cur.minimum, cur.maximum) == (c.CURRENT_MIN_A, c.CURRENT_MAX_A)
    assert math.isclose(c.POSITION_LSB_M, 1e-6 / 65536, rel_tol=0, abs_tol=0)
    for msg in DB.messages:
        assert all(s.byte_order == "little_endian" for s in msg.signals)
    assert (pos.start, pos.length, pos.is_signed) == (32, 32, True)
    assert (cur.start, cur.length, cur.is_signed) == (32, 32, True)
    for msg in DB.messages:            # the E2E header: CRC in byte 0, the alive counter in byte 1's low nibble
        crc, ctr = msg.get_signal_by_name("crc"), msg.get_signal_by_name("counter")
        assert (crc.start, crc.length, ctr.start, ctr.length) == (0, 8, 8, 4), msg.name
    assert HBP.get_signal_by_name("uptime").scale == 0.001


def test_every_signal_is_documented_in_dbc() -> None:
    for msg in DB.messages:
        assert msg.comment, msg.name
        for sig in msg.signals:
            assert sig.comment, f"{msg.name}.{sig.name}"


def test_codec_import_loads_no_dbc_or_can() -> None:
    code = "import sys, bridge.codec; bad = {'cantools', 'can'} & set(sys.modules); assert not bad, bad"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


# --- the CRC -----------------------------------------------------------------------------
def test_crc_is_sae_j1850_as_e2e_profile_1() -> None:
    assert c.crc8(b"123456789") == Profile1.calc(b"123456789") == 0x37   # start 0, no final XOR
    assert c.crc8(b"") == 0 and c.CRC_POLY == 0x1D


@FAST
@given(st.binary(max_size=32), u8)
def test_crc8_matches_crccheck(data: bytes, start: int) -> None:
    assert c.crc8(data, start) == Profile1.calc(data, initvalue=start)


@FAST
@given(st.integers(1, 0xFFFF), ks, positions, st.integers(0, 15))
def test_servo_frame_crc_follows_the_spec(data_id: int, k: int, y: float, flags: int) -> None:
    x = c.ServoCodec(data_id)
    p = x.encode_position_sample(k, y, flags)
    assert p[0] == reference_crc(data_id, c.ID_POSITION_SAMPLE, (k >> 16) & 0xFF, p)
    q = x.encode_current_command(k, y * 10, flags & 3, flags >> 2)
    assert q[0] == reference_crc(data_id, c.ID_CURRENT_COMMAND, (k >> 16) & 0xFF, q)


def test_control_frame_crc_and_counter() -> None:
    r = [X.encode_run_control(c.RUN_STOP, 9, 2) for _ in range(17)]
    assert [b[1] & 0xF for b in r] == [i % 16 for i in range(17)]      # the alive counter, per sender
    assert all(b[0] == reference_crc(DATA_ID, c.ID_RUN_CONTROL, 0, b) for b in r)
    h = X.encode_heartbeat(c.NODE_PLANT, c.STATE_RUNNING, c.HB_SAFE_STATE, 3, 77)
    assert h[0] == reference_crc(DATA_ID, c.ID_HEARTBEAT_PLANT, 0, h)


# --- what the check rejects ----------------------------------------------------------------
def test_another_data_id_is_rejected_like_a_random_frame() -> None:
    """Each frame constrains 8 bits of the data ID: 255 of 256 others fail, every frame alike."""
    p = X.encode_position_sample(5, 1e-6, 1)
    passed = [d for d in range(1, 0x10000) if c.ServoCodec(d).read_position_sample(Frame(0x110, p), 4)[0] == 0]
    assert DATA_ID in passed and len(passed) == 256
    other = next(d for d in range(1, 0x10000) if d not in passed)
    y = c.ServoCodec(other)
    frames = [Frame(0x110, X.encode_position_sample(k, k * 1e-7, 1)) for k in range(200)]
    assert all(y.read_position_sample(f, k - 1)[0] == c.REJ_CRC for k, f in enumerate(frames))


@pytest.mark.parametrize("epochs_back", [1, 2, 17, 128, 255])
def test_a_replay_from_an_earlier_epoch_never_passes(epochs_back: int) -> None:
    """The same seq 2**16 * n samples earlier: the freshness byte differs within 8 bits, an
    error burst a CRC-8 always detects -- for every payload, not just most."""
    now = 300 * 65536 + 1234
    old = now - epochs_back * 65536
    for y in (0.0, 1e-6, -3.3e-3, c.POSITION_MAX_M):
        p = X.encode_position_sample(old, y, 1)
        assert X.read_position_sample(Frame(0x110, p), now - 1)[0] == c.REJ_CRC
        q = X.encode_current_command(old, y, 3, 0)
        assert X.read_current_command(Frame(0x100, q), now)[0] == c.REJ_CRC
    assert X.read_position_sample(Frame(0x110, X.encode_position_sample(now, 1e-6, 1)), now - 1)[0] == 0


def test_a_frame_for_another_id_fails() -> None:
    q = X.encode_current_command(7, 1e-3, 3, 0)
    assert X.read_position_sample(Frame(0x110, q), 6)[0] == c.REJ_CRC


@pytest.mark.parametrize("flags, cause", [({"rtr": True}, c.REJ_REMOTE), ({"err": True}, c.REJ_ERROR_FRAME),
                                          ({"ext": True}, c.REJ_EXTENDED), ({"fd": True}, c.REJ_FD)])
def test_frame_kinds_are_rejected_before_a_byte_is_read(flags: dict, cause: int) -> None:
    good = X.encode_position_sample(1, 0.0, 0)
    for data in (good, b"", b"\x01\x02\x03"):
        assert X.read_position_sample(Frame(0x110, data, **flags), 0)[0] == cause
        assert X.read_current_command(Frame(0x100, data, **flags), 0)[0] == cause
        assert X.read_run_control(Frame(0x010, data, **flags))[0] == cause
        assert X.read_heartbeat(Frame(0x701, data, **flags))[0] == cause


@pytest.mark.parametrize("n", [0, 1, 3, 7, 9, 64])
def test_length_is_len_data_not_dlc(n: int) -> None:
    data = bytes(range(n))
    for read, cid in ((lambda f: X.read_position_sample(f, 0), 0x110), (lambda f: X.read_current_command(f, 0), 0x100),
                      (X.read_run_control, 0x010), (X.read_heartbeat, 0x702)):
        assert read(Frame(cid, data))[0] == c.REJ_LENGTH
    with pytest.raises(c.FrameError, match="length"):
        X.decode_position_sample(data)


@FAST
@given(st.binary(min_size=0, max_size=16), st.integers(-2**20, 2**20))
def test_readers_never_raise_on_random_payloads(data: bytes, ref: int) -> None:
    """Fuzz: any payload gives a cause or a decoded frame, never an exception."""
    for cid in (0x110, 0x100, 0x010, 0x701, 0x702):
        f = Frame(cid, data)
        r = (X.read_position_sample(f, ref), X.read_current_command(f, ref), X.read_run_control(f),
             X.read_heartbeat(f))
        for out in r:
            assert out[0] in range(len(c.CAUSES))
            if out[0] == 0:
                assert len(data) == 8


def test_random_payloads_pass_the_crc_about_once_in_256() -> None:
    import random

    rnd = random.Random(13)
    n = 40_000
    ok = sum(X.read_position_sample(Frame(0x110, rnd.randbytes(8)), 100)[0] == 0 for _ in range(n))
    assert 0 < ok < 3 * n / 256 / 16       # CRC 1/256, and the counter must match seq (1/16)


# --- PositionSample ------------------------------------------------------------------
@FAST
@given(ks, positions, st.integers(0, 15))
def test_position_sample_matches_cantools(k: int, y: float, flags: int) -> None:
    payload = X.encode_position_sample(k, y, flags)
    assert len(payload) == c.DLC_POSITION_SAMPLE
    assert payload == PS.encode(_ps_signals(k, y, flags, payload[0]))
    got = X.decode_position_sample(payload, k - 1)
    ref = _dec(PS, payload)
    assert got == (k, ref["position"], flags | (c.PS_SATURATED if ref["position_saturated"] else 0))
    assert (ref["seq"], ref["counter"]) == (k & 0xFFFF, k & 0xF)
    assert got[1] == c.quantize_position(y)
    assert abs(got[1] - y) <= c.POSITION_LSB_M / 2


@FAST
@given(i32)
def test_position_raw_round_trip(raw: int) -> None:
    y = c.raw_to_position(raw)
    assert c.position_to_raw(y) == (raw, False)
    p = X.encode_position_sample(0, y)
    assert X.decode_position_sample(p)[1] == y == _dec(PS, p)["position"]


@pytest.mark.parametrize(
    ("y", "raw", "sat"),
    [
        (c.POSITION_MAX_M, c.INT32_MAX, False),
        (c.POSITION_MIN_M, c.INT32_MIN, False),
        (0.0, 0, False),
        (-0.0, 0, False),
        (0.5 * c.POSITION_LSB_M, 0, False),  # tie: half to even, as cantools
        (1.5 * c.POSITION_LSB_M, 2, False),
        ((c.INT32_MAX + 0.25) * c.POSITION_LSB_M, c.INT32_MAX, False),
        ((c.INT32_MAX + 0.75) * c.POSITION_LSB_M, c.INT32_MAX, True),
        (c.POSITION_MAX_M + c.POSITION_LSB_M, c.INT32_MAX, True),
        (c.POSITION_MIN_M - c.POSITION_LSB_M, c.INT32_MIN, True),
        (1.0, c.INT32_MAX, True),
        (-1.0, c.INT32_MIN, True),
        (math.inf, c.INT32_MAX, True),
        (-math.inf, c.INT32_MIN, True),
    ],
)
def test_position_range_ends_and_saturation(y: float, raw: int, sat: bool) -> None:
    assert c.position_to_raw(y) == (raw, sat)
    payload = X.encode_position_sample(7, y, c.PS_REALTIME)
    k, y_back, flags = X.decode_position_sample(payload, 6)
    assert struct.unpack_from("<i", payload, 4)[0] == raw
    assert flags == c.PS_REALTIME | (c.PS_SATURATED if sat else 0)
    assert y_back == c.quantize_position(y) == raw * c.POSITION_LSB_M
    ref = _dec(PS, payload)
    assert ref["position_saturated"] == int(sat) and ref["realtime"] == 1
    if not sat:  # within half an LSB of an end cantools' range check is too strict
        assert payload == PS.encode(_ps_signals(7, y, c.PS_REALTIME, payload[0]), strict=False)


@FAST
@given(st.floats(allow_nan=False).filter(lambda y: abs(y) > c.POSITION_MAX_M + c.POSITION_LSB_M))
def test_position_beyond_range_clips_never_wraps(y: float) -> None:
    payload = X.encode_position_sample(1, y)
    _, y_back, flags = X.decode_position_sample(payload, 0)
    assert flags & c.PS_SATURATED
    assert y_back == (c.POSITION_MAX_M if y > 0 else c.POSITION_MIN_M)
    clipped = c.POSITION_MAX_M if y > 0 else c.POSITION_MIN_M
    assert payload == PS.encode(_ps_signals(1, clipped, c.PS_SATURATED, payload[0]))
    assert c.quantize_position(y) == clipped


def test_position_nan_raises() -> None:
    with pytest.raises(ValueError):
        X.encode_position_sample(0, math.nan)
    with pytest.raises(ValueError):
        c.quantize_position(math.nan)


def test_seq_wraps_and_is_unwrapped_near_the_reference() -> None:
    k = 0x10005
    p = X.encode_position_sample(k, 0.0)
    assert _dec(PS, p)["seq"] == 5 and X.decode_position_sample(p, k - 1)[0] == k
    assert X.decode_position_sample(p, k - 30_000)[0] == k
    assert c.unwrap(5, 0x10004) == 0x10005 and c.unwrap(0xFFFF, 0x10001) == 0xFFFF
    q = X.encode_current_command(0xFFFF, 0.0)
    assert _dec(CC, q)["seq"] == 0xFFFF and X.decode_current_command(q, 0x10000)[0] == 0xFFFF


# --- CurrentCommand ---------------------------------------------------------------------
@FAST
@given(ks, currents, st.integers(0, 3), st.integers(0, 1))
def test_current_command_matches_cantools(k: int, u: float, mode: int, status: int) -> None:
    payload = X.encode_current_command(k, u, mode, status)
    assert len(payload) == c.DLC_CURRENT_COMMAND
    assert payload == CC.encode(_cc_signals(k, u, mode, status, payload[0]))
    ref = _dec(CC, payload)
    assert X.decode_current_command(payload, k) == (k, ref["current"], ref["mode"], status)
    assert ref["current"] == c.quantize_current(u)
    assert abs(ref["current"] - u) <= c.CURRENT_LSB_A / 2


@pytest.mark.parametrize(
    ("u", "raw", "sat"),
    [
        (c.CURRENT_MAX_A, c.INT32_MAX, False),
        (c.CURRENT_MIN_A, c.INT32_MIN, False),
        (2.1, 2_100_000_000, False),
        (-2.1, -2_100_000_000, False),
        (2.5e-9, 2, False),  # tie to even
        (c.CURRENT_MAX_A + 1e-9, c.INT32_MAX, True),
        (c.CURRENT_MIN_A - 1e-9, c.INT32_MIN, True),
        (5.0, c.INT32_MAX, True),
        (-5.0, c.INT32_MIN, True),
        (math.inf, c.INT32_MAX, True),
    ],
)
def test_current_range_ends_and_saturation(u: float, raw: int, sat: bool) -> None:
    assert c.current_to_raw(u) == (raw, sat)
    payload = X.encode_current_command(3, u, c.MODE_TRACK_FOLLOW, c.CC_CLAMPED)
    k, u_back, mode, status = X.decode_current_command(payload, 3)
    assert (k, mode) == (3, c.MODE_TRACK_FOLLOW)
    assert status == c.CC_CLAMPED | (c.CC_SATURATED if sat else 0)
    assert u_back == c.quantize_current(u) == c.raw_to_current(raw)
    ref = _dec(CC, payload)
    assert (ref["current_clamped"], ref["field_saturated"]) == (1, int(sat))
    assert payload == CC.encode(_cc_signals(3, c.raw_to_current(raw), c.MODE_TRACK_FOLLOW, status, payload[0]))


def test_current_nan_raises() -> None:
    with pytest.raises(ValueError):
        X.encode_current_command(0, math.nan)


# --- RunControl and Heartbeat ------------------------------------------------------------
@FAST
@given(st.integers(0, 3), u8, st.integers(0, 2**32 - 1))
def test_run_control_matches_cantools(command: int, target: int, seed: int) -> None:
    payload = X.encode_run_control(command, seed, target)
    ref = _dec(RC, payload)
    assert payload == RC.encode(ref)
    assert (ref["command"], ref["target"], ref["seed"], ref["crc"]) == (command, target, seed, payload[0])
    assert X.decode_run_control(payload) == (command, target, seed, ref["counter"])


@FAST
@given(st.integers(0, 4), st.integers(0, 3), st.integers(0, 2**20), st.integers(0, 2**33))
def test_heartbeat_matches_cantools(state: int, flags: int, misses: int, uptime_ms: int) -> None:
    for node, msg in ((c.NODE_PLANT, HBP), (c.NODE_CONTROLLER, HBC)):
        payload = X.encode_heartbeat(node, state, flags, misses, uptime_ms)
        ref = _dec(msg, payload)
        assert (ref["state"], ref["realtime"], ref["safe_state"], ref["deadline_misses"]) == (
            state, flags & 1, flags >> 1, misses % 2**16)
        assert round(ref["uptime"] * 1000) == uptime_ms % 2**24
        st_, fl, mi, up, ctr = X.decode_heartbeat(payload, node)
        assert (st_, fl, mi, up, ctr) == (state, flags, misses % 2**16, uptime_ms % 2**24, ref["counter"])
        with pytest.raises(c.FrameError, match="crc"):       # the other node's id: another CRC
            X.decode_heartbeat(payload, 3 - node)


def test_heartbeat_node_range() -> None:
    with pytest.raises(ValueError):
        c.heartbeat_id(0)
    with pytest.raises(ValueError):
        c.heartbeat_id(128)


def test_data_id_range() -> None:
    for bad in (0, -1, 0x10000, 1.5, True, "7"):
        with pytest.raises(ValueError):
            c.ServoCodec(bad)
    assert c.ServoCodec(0xFFFF).data_id == 0xFFFF


def test_find_data_id_from_a_few_control_frames() -> None:
    frames = [(c.ID_RUN_CONTROL, X.encode_run_control(c.RUN_START, 3)),
              (c.ID_HEARTBEAT_PLANT, X.encode_heartbeat(c.NODE_PLANT, c.STATE_READY, 0, 0, 5))]
    found = c.find_data_id(frames)
    assert DATA_ID in found and len(found) == 256
    p = X.encode_position_sample(99, 1e-6, 1)
    for d in found[:3] + found[-3:]:        # any of them reads the run's frames alike
        assert c.ServoCodec(d).decode_position_sample(p, 98) == X.decode_position_sample(p, 98)


def test_dbc_says_the_bus_type_cycle_times_and_flag_values():
    """BusType, GenMsgCycleTime (heartbeats: the nodes' period; servo frames: 0, their
    period is the run's rate, below a millisecond) and a value table for every flag bit."""
    from bridge.rtnode import HEARTBEAT_PERIOD_S

    assert DB.dbc.attributes["BusType"].value == "CAN"
    by_name = {m.name: m for m in DB.messages}
    for hb in ("Heartbeat_plant", "Heartbeat_controller"):
        assert by_name[hb].cycle_time == round(HEARTBEAT_PERIOD_S * 1000)
        assert by_name[hb].send_type == "Cyclic"
    assert by_name["PositionSample"].send_type == "Cyclic" and not by_name["PositionSample"].cycle_time
    assert by_name["CurrentCommand"].send_type == "OnRequest"
    assert by_name["RunControl"].send_type == "OnEvent"
    flags = [(m.name, s) for m in DB.messages for s in m.signals if s.length == 1]
    assert len(flags) >= 10
    for name, sig in flags:
        assert sig.choices is not None and set(sig.choices) == {0, 1}, (name, sig.name)
