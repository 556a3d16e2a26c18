"""bridge.codec against cantools' reading of bridge/servo_bus.dbc, field by field."""
from __future__ import annotations

import math
import struct
import subprocess
import sys
from pathlib import Path

import cantools
import pytest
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

u16 = st.integers(0, 0xFFFF)
u8 = st.integers(0, 0xFF)
i32 = st.integers(c.INT32_MIN, c.INT32_MAX)
positions = st.floats(c.POSITION_MIN_M, c.POSITION_MAX_M)
currents = st.floats(c.CURRENT_MIN_A, c.CURRENT_MAX_A)


def _dec(msg: cantools.database.Message, payload: bytes) -> dict:
    return msg.decode(payload, decode_choices=False, scaling=True)


def _ps_signals(seq: int, y: float, flags: int, ctr: int) -> dict:
    return {
        "seq": seq,
        "position": y,
        "realtime": flags & 1,
        "late_command": flags >> 1 & 1,
        "position_saturated": flags >> 2 & 1,
        "ctr": ctr,
    }


def _cc_signals(seq: int, u: float, mode: int, status: int) -> dict:
    return {"seq": seq, "current": u, "mode": mode, "current_clamped": status & 1, "field_saturated": status >> 1 & 1}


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
    assert (pos.start, pos.length, pos.is_signed) == (16, 32, True)
    assert (cur.start, cur.length, cur.is_signed) == (16, 32, True)
    assert HBP.get_signal_by_name("uptime").scale == 0.001


def test_every_signal_is_documented_in_dbc() -> None:
    for msg in DB.messages:
        assert msg.comment, msg.name
        for sig in msg.signals:
            assert sig.comment, f"{msg.name}.{sig.name}"


def test_codec_import_loads_no_dbc_or_can() -> None:
    code = "import sys, bridge.codec; bad = {'cantools', 'can'} & set(sys.modules); assert not bad, bad"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


# --- PositionSample ------------------------------------------------------------------
@FAST
@given(u16, positions, st.integers(0, 3), u8)
def test_position_sample_matches_cantools(seq: int, y: float, flags: int, ctr: int) -> None:
    payload = c.encode_position_sample(seq, y, flags, ctr)
    assert len(payload) == c.DLC_POSITION_SAMPLE
    assert payload == PS.encode(_ps_signals(seq, y, flags, ctr))
    got = c.decode_position_sample(payload)
    ref = _dec(PS, payload)
    assert got == (ref["seq"], ref["position"], flags, ref["ctr"])
    assert got[1] == c.quantize_position(y)
    assert abs(got[1] - y) <= c.POSITION_LSB_M / 2


@FAST
@given(i32)
def test_position_raw_round_trip(raw: int) -> None:
    y = c.raw_to_position(raw)
    assert c.position_to_raw(y) == (raw, False)
    assert c.decode_position_sample(c.encode_position_sample(0, y))[1] == y == _dec(PS, PS.encode(_ps_signals(0, y, 0, 0)))["position"]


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
    payload = c.encode_position_sample(7, y, c.PS_REALTIME)
    seq, y_back, flags, _ = c.decode_position_sample(payload)
    assert struct.unpack_from("<i", payload, 2)[0] == raw
    assert flags == c.PS_REALTIME | (c.PS_SATURATED if sat else 0)
    assert y_back == c.quantize_position(y) == raw * c.POSITION_LSB_M
    ref = _dec(PS, payload)
    assert ref["position_saturated"] == int(sat) and ref["realtime"] == 1
    if not sat:  # within half an LSB of an end cantools' range check is too strict
        assert payload == PS.encode(_ps_signals(7, y, c.PS_REALTIME, 0), strict=False)


@FAST
@given(st.floats(allow_nan=False).filter(lambda y: abs(y) > c.POSITION_MAX_M + c.POSITION_LSB_M))
def test_position_beyond_range_clips_never_wraps(y: float) -> None:
    payload = c.encode_position_sample(1, y)
    _, y_back, flags, _ = c.decode_position_sample(payload)
    assert flags & c.PS_SATURATED
    assert y_back == (c.POSITION_MAX_M if y > 0 else c.POSITION_MIN_M)
    clipped = c.POSITION_MAX_M if y > 0 else c.POSITION_MIN_M
    assert payload == PS.encode(_ps_signals(1, clipped, c.PS_SATURATED, 0))
    assert c.quantize_position(y) == clipped


def test_position_nan_raises() -> None:
    with pytest.raises(ValueError):
        c.encode_position_sample(0, math.nan)
    with pytest.raises(ValueError):
        c.quantize_position(math.nan)


def test_seq_wraps_ctr_saturates() -> None:
    seq, _, _, ctr = c.decode_position_sample(c.encode_position_sample(0x10005, 0.0, 0, 300))
    assert (seq, ctr) == (5, 255)
    assert c.decode_current_command(c.encode_current_command(-1, 0.0))[0] == 0xFFFF


# --- CurrentCommand ---------------------------------------------------------------------
@FAST
@given(u16, currents, st.integers(0, 3), st.integers(0, 1))
def test_current_command_matches_cantools(seq: int, u: float, mode: int, status: int) -> None:
    payload = c.encode_current_command(seq, u, mode, status)
    assert len(payload) == c.DLC_CURRENT_COMMAND
    assert payload == CC.encode(_cc_signals(seq, u, mode, status))
    ref = _dec(CC, payload)
    assert c.decode_current_command(payload) == (ref["seq"], ref["current"], ref["mode"], status)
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
    payload = c.encode_current_command(3, u, c.MODE_TRACK_FOLLOW, c.CC_CLAMPED)
    seq, u_back, mode, status = c.decode_current_command(payload)
    assert (seq, mode) == (3, c.MODE_TRACK_FOLLOW)
    assert status == c.CC_CLAMPED | (c.CC_SATURATED if sat else 0)
    assert u_back == c.quantize_current(u) == c.raw_to_current(raw)
    ref = _dec(CC, payload)
    assert (ref["current_clamped"], ref["field_saturated"]) == (1, int(sat))
    assert payload == CC.encode(_cc_signals(3, c.raw_to_current(raw), c.MODE_TRACK_FOLLOW, status))


def test_current_nan_raises() -> None:
    with pytest.raises(ValueError):
        c.encode_current_command(0, math.nan)


# --- RunControl and Heartbeat ------------------------------------------------------------
@FAST
@given(st.integers(0, 3), u8, u16, st.integers(0, 2**32 - 1))
def test_run_control_matches_cantools(command: int, target: int, scenario: int, seed: int) -> None:
    payload = c.encode_run_control(command, scenario, seed, target)
    assert payload == RC.encode({"command": command, "target": target, "scenario": scenario, "seed": seed})
    ref = _dec(RC, payload)
    assert c.decode_run_control(payload) == (ref["command"], ref["target"], ref["scenario"], ref["seed"])


@FAST
@given(st.integers(0, 4), st.integers(0, 1), st.integers(0, 2**20), st.integers(0, 2**33))
def test_heartbeat_matches_cantools(state: int, flags: int, misses: int, uptime_ms: int) -> None:
    payload = c.encode_heartbeat(state, flags, misses, uptime_ms)
    for msg in (HBP, HBC):
        ref = _dec(msg, payload)
        assert (ref["state"], ref["realtime"], ref["deadline_misses"]) == (state, flags, misses % 2**16)
        assert round(ref["uptime"] * 1000) == uptime_ms % 2**32
    assert c.decode_heartbeat(payload) == (state, flags, misses % 2**16, uptime_ms % 2**32)


def test_heartbeat_node_range() -> None:
    with pytest.raises(ValueError):
        c.heartbeat_id(0)
    with pytest.raises(ValueError):
        c.heartbeat_id(128)
