"""Hot-loop codec for the servo CAN bus (layout: ``servo_bus.dbc``, docs/servo-bus.md).

Every frame is 8 bytes, little-endian.  Encoders return the payload as
``bytes``; decoders take a payload (``bytes``/``bytearray``/``memoryview``) and
return a plain tuple.  Each call does one ``struct`` pack/unpack on a
precompiled :class:`struct.Struct` and nothing else of note.

Quantisation is shared with the offline simulation: :func:`quantize_position`
and :func:`quantize_current` give exactly the value the far end decodes.
Values beyond a field are clipped to its end and flagged, never wrapped.
NaN raises :class:`ValueError` (there is no sensible raw value for it).

The arithmetic matches cantools bit for bit (raw = round-half-even(value / LSB),
value = raw * LSB), which ``tests/test_codec.py`` checks against the DBC.
"""
from __future__ import annotations

import struct

# --- identifiers (11 bit; lower wins arbitration) -------------------------
ID_RUN_CONTROL = 0x010
ID_CURRENT_COMMAND = 0x100
ID_POSITION_SAMPLE = 0x110
ID_HEARTBEAT_BASE = 0x700

NODE_PLANT = 1
NODE_CONTROLLER = 2
NODE_IDS: dict[str, int] = {"plant": NODE_PLANT, "controller": NODE_CONTROLLER}
ID_HEARTBEAT_PLANT = ID_HEARTBEAT_BASE + NODE_PLANT
ID_HEARTBEAT_CONTROLLER = ID_HEARTBEAT_BASE + NODE_CONTROLLER

# --- data length codes (classic CAN, all frames full) ----------------------
DLC = 8
DLC_RUN_CONTROL = DLC
DLC_CURRENT_COMMAND = DLC
DLC_POSITION_SAMPLE = DLC
DLC_HEARTBEAT = DLC

# --- scaling ---------------------------------------------------------------
#: Position LSB: 1/65536 of the 1 um track pitch, in metres.
POSITION_LSB_M = 1.52587890625e-11
#: Current LSB: 1 nA, in amperes.
CURRENT_LSB_A = 1e-9
INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1
#: Representable ends of the fields, in SI units.
POSITION_MIN_M = INT32_MIN * POSITION_LSB_M
POSITION_MAX_M = INT32_MAX * POSITION_LSB_M
CURRENT_MIN_A = INT32_MIN * CURRENT_LSB_A
CURRENT_MAX_A = INT32_MAX * CURRENT_LSB_A

# Scaled values at or beyond these round outside int32 (round half to even:
# INT32_MAX + 0.5 rounds to 2**31, INT32_MIN - 0.5 rounds to INT32_MIN).
_HI = INT32_MAX + 0.5
_LO = INT32_MIN - 0.5

# --- PositionSample.flags ----------------------------------------------------
PS_REALTIME = 0x01  #: plant runs in real-time mode
PS_LATE_COMMAND = 0x02  #: command for the last period was late; previous one held
PS_SATURATED = 0x04  #: position clipped at the end of the field

# --- CurrentCommand.mode / status -------------------------------------------
MODE_IDLE, MODE_SEEK, MODE_SETTLE, MODE_TRACK_FOLLOW = 0, 1, 2, 3
CC_CLAMPED = 0x01  #: current clamped at the amplifier limit (by the controller)
CC_SATURATED = 0x02  #: current clipped at the end of the field

# --- RunControl.command -----------------------------------------------------
RUN_NONE, RUN_START, RUN_STOP, RUN_RESET = 0, 1, 2, 3
TARGET_ALL = 0

# --- Heartbeat --------------------------------------------------------------
STATE_BOOTING, STATE_READY, STATE_RUNNING, STATE_STOPPED, STATE_FAULT = 0, 1, 2, 3, 4
HB_REALTIME = 0x01  #: node runs with real-time scheduling

_POSITION = struct.Struct("<HiBB")  # seq, position raw, flags, ctr
_COMMAND = struct.Struct("<HiBB")  # seq, current raw, mode, status
_RUN = struct.Struct("<BBHI")  # command, target, scenario, seed
_HEARTBEAT = struct.Struct("<BBHI")  # state, flags, deadline misses, uptime ms


def heartbeat_id(node: int) -> int:
    """Arbitration id of node ``node``'s heartbeat (``0x700 + node``)."""
    if not 1 <= node <= 0x7F:
        raise ValueError(f"node id {node} outside 1..127")
    return ID_HEARTBEAT_BASE + node


# --- raw converters and quantisation ----------------------------------------
def _to_raw(x: float) -> tuple[int, bool]:
    """``x`` in LSB units to (int32 raw, clipped?)."""
    if x >= _HI:
        return INT32_MAX, True
    if x < _LO:
        return INT32_MIN, True
    return round(x), False  # NaN raises ValueError here


def position_to_raw(y_m: float) -> tuple[int, bool]:
    """Position in metres to (raw count, saturated): nearest count, clipped to int32."""
    return _to_raw(y_m / POSITION_LSB_M)


def raw_to_position(raw: int) -> float:
    """Raw count to position in metres."""
    return raw * POSITION_LSB_M


def current_to_raw(u_a: float) -> tuple[int, bool]:
    """Current in amperes to (raw count, saturated): nearest count, clipped to int32."""
    return _to_raw(u_a / CURRENT_LSB_A)


def raw_to_current(raw: int) -> float:
    """Raw count to current in amperes."""
    return raw * CURRENT_LSB_A


def quantize_position(y_m: float) -> float:
    """The position the controller decodes when the plant sends ``y_m``."""
    return _to_raw(y_m / POSITION_LSB_M)[0] * POSITION_LSB_M


def quantize_current(u_a: float) -> float:
    """The current the plant decodes when the controller sends ``u_a``."""
    return _to_raw(u_a / CURRENT_LSB_A)[0] * CURRENT_LSB_A


# --- PositionSample -----------------------------------------------------------
def encode_position_sample(seq: int, y_m: float, flags: int = 0, ctr: int = 0) -> bytes:
    """PositionSample payload. ``seq`` wraps at 2**16, ``ctr`` saturates at 255;
    PS_SATURATED is set when ``y_m`` is clipped."""
    x = y_m / POSITION_LSB_M
    if x >= _HI:
        raw = INT32_MAX
        flags |= PS_SATURATED
    elif x < _LO:
        raw = INT32_MIN
        flags |= PS_SATURATED
    else:
        raw = round(x)
    return _POSITION.pack(seq & 0xFFFF, raw, flags, ctr if ctr < 255 else 255)


def decode_position_sample(payload: bytes | bytearray | memoryview) -> tuple[int, float, int, int]:
    """PositionSample payload to ``(seq, position_m, flags, ctr)``."""
    seq, raw, flags, ctr = _POSITION.unpack(payload)
    return seq, raw * POSITION_LSB_M, flags, ctr


# --- CurrentCommand -----------------------------------------------------------
def encode_current_command(seq: int, u_a: float, mode: int = MODE_IDLE, status: int = 0) -> bytes:
    """CurrentCommand payload. ``seq`` wraps at 2**16; CC_SATURATED is set when
    ``u_a`` is clipped."""
    x = u_a / CURRENT_LSB_A
    if x >= _HI:
        raw = INT32_MAX
        status |= CC_SATURATED
    elif x < _LO:
        raw = INT32_MIN
        status |= CC_SATURATED
    else:
        raw = round(x)
    return _COMMAND.pack(seq & 0xFFFF, raw, mode, status)


def decode_current_command(payload: bytes | bytearray | memoryview) -> tuple[int, float, int, int]:
    """CurrentCommand payload to ``(seq, current_a, mode, status)``."""
    seq, raw, mode, status = _COMMAND.unpack(payload)
    return seq, raw * CURRENT_LSB_A, mode, status


# --- RunControl -----------------------------------------------------------------
def encode_run_control(command: int, scenario: int = 0, seed: int = 0, target: int = TARGET_ALL) -> bytes:
    """RunControl payload (``target`` 0 = every node)."""
    return _RUN.pack(command, target, scenario, seed)


def decode_run_control(payload: bytes | bytearray | memoryview) -> tuple[int, int, int, int]:
    """RunControl payload to ``(command, target, scenario, seed)``."""
    return _RUN.unpack(payload)  # type: ignore[return-value]


# --- Heartbeat --------------------------------------------------------------------
def encode_heartbeat(state: int, flags: int, deadline_misses: int, uptime_ms: int) -> bytes:
    """Heartbeat payload; ``deadline_misses`` wraps at 2**16, ``uptime_ms`` at 2**32."""
    return _HEARTBEAT.pack(state, flags, deadline_misses & 0xFFFF, uptime_ms & 0xFFFFFFFF)


def decode_heartbeat(payload: bytes | bytearray | memoryview) -> tuple[int, int, int, int]:
    """Heartbeat payload to ``(state, flags, deadline_misses, uptime_ms)``."""
    return _HEARTBEAT.unpack(payload)  # type: ignore[return-value]
