"""Hot-loop codec for the servo CAN bus (layout: ``servo_bus.dbc``, docs/servo-bus.md).

Every frame is 8 bytes, little-endian, and end-to-end protected in the manner of
AUTOSAR E2E profile 1: byte 0 is a CRC-8 (SAE J1850 polynomial 0x1D, start value 0,
no final XOR: profile 1's parameters) over the run's 16-bit **data ID**, the frame's
arbitration id, a freshness byte and bytes 1..7; the low nibble of byte 1 is a 4-bit
alive counter.  The data ID and the freshness byte are not sent: a frame protected
with another run's data ID, for another id, or for another 65536-sample epoch of the
same run (a replay after the 16-bit ``seq`` wrapped) fails the check.

:class:`ServoCodec` binds the encoders and decoders to one data ID.  Encoders return
the payload as ``bytes``; the hot-loop readers ``read_*`` take the received frame
(a ``can.Message``: they check that it is a classic 11-bit data frame of 8 bytes --
``len(data)``, not its DLC -- before they read a byte) and return a plain tuple whose
first element is 0 or the reason for rejecting it (:data:`CAUSES`); the ``decode_*``
methods take a payload and raise :class:`FrameError` instead (tools, logs, tests).

Quantisation is shared with the offline simulation: :func:`quantize_position`
and :func:`quantize_current` give exactly the value the far end decodes.
Values beyond a field are clipped to its end and flagged, never wrapped.
NaN raises :class:`ValueError` (there is no sensible raw value for it).

The arithmetic matches cantools bit for bit (raw = round-half-even(value / LSB),
value = raw * LSB), which ``tests/test_codec.py`` checks against the DBC, and the
CRC matches crccheck's, which the same file checks.  The CRC is a table-driven
loop written out here because it is cheaper per frame than any CRC library called
from Python (``benchmarks/codec.py`` measures both).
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
#: Every identifier of the servo bus.
SERVO_IDS = frozenset({ID_RUN_CONTROL, ID_CURRENT_COMMAND, ID_POSITION_SAMPLE, ID_HEARTBEAT_PLANT,
                       ID_HEARTBEAT_CONTROLLER})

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
#: Heartbeat uptime: 24 bits of 1 ms (wraps after 4.66 h).
UPTIME_MODULO_MS = 1 << 24

# Scaled values at or beyond these round outside int32 (round half to even:
# INT32_MAX + 0.5 rounds to 2**31, INT32_MIN - 0.5 rounds to INT32_MIN).
_HI = INT32_MAX + 0.5
_LO = INT32_MIN - 0.5

# --- PositionSample.flags (the high nibble of byte 1) -------------------------
PS_REALTIME = 0x01  #: plant runs in real-time mode
PS_LATE_COMMAND = 0x02  #: command for the last period was late; previous one held
PS_SATURATED = 0x04  #: position clipped at the end of the field
PS_SAFE_STATE = 0x08  #: the plant's watchdog tripped: the coil is in the safe state (0 A)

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
HB_SAFE_STATE = 0x02  #: (plant) the watchdog tripped and the coil is in the safe state

# --- E2E ----------------------------------------------------------------------
#: CRC-8 SAE J1850 generator polynomial (x^8 + x^4 + x^3 + x^2 + 1).
CRC_POLY = 0x1D
#: Data ID of nodes started without one (``--data-id`` / ``HDD_HIL_DATA_ID``); the launcher
#: gives every run a random one.
DEFAULT_DATA_ID = 0x4844
# the data ID's bounds and check live with the other bounds (hdd_core.limits, below the bus)
from hdd_core.limits import DATA_ID_MAX, DATA_ID_MIN, check_data_id  # noqa: E402,F401

#: Reasons a received frame is rejected, by index: ``read_*`` return the index (0: taken).
#: The codec decides ``extended`` .. ``counter``; the nodes ``unknown_id`` (not a servo-bus
#: id), ``sequence`` (an intact frame whose sequence number is outside the accepted window)
#: and ``implausible`` (a command beyond the amplifier limit).
CAUSES = ("ok", "extended", "remote", "error_frame", "fd", "length", "crc", "counter", "unknown_id",
          "sequence", "implausible")
OK, REJ_EXTENDED, REJ_REMOTE, REJ_ERROR_FRAME, REJ_FD, REJ_LENGTH, REJ_CRC, REJ_COUNTER, REJ_UNKNOWN_ID, \
    REJ_SEQUENCE, REJ_IMPLAUSIBLE = range(len(CAUSES))
#: The causes that make a frame ``bad`` (damaged or not ours), as opposed to an intact frame
#: refused for what it says (``sequence``, ``implausible``).
BAD_CAUSES = ("extended", "remote", "error_frame", "fd", "length", "crc", "counter", "unknown_id")


class FrameError(ValueError):
    """A payload that does not check (``cause`` is one of :data:`CAUSES`)."""

    def __init__(self, cause: int, what: str):
        super().__init__(f"{what}: rejected ({CAUSES[cause]})")
        self.cause = CAUSES[cause]


def _crc_table(poly: int) -> tuple[int, ...]:
    out = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        out.append(c)
    return tuple(out)


_T = _crc_table(CRC_POLY)


def crc8(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-8 SAE J1850 as E2E profile 1 uses it (poly 0x1D, start 0, no final XOR) over
    ``data``, continuing from ``crc``."""
    t = _T
    for b in data:
        crc = t[crc ^ b]
    return crc


def heartbeat_id(node: int) -> int:
    """Arbitration id of node ``node``'s heartbeat (``0x700 + node``)."""
    if not 1 <= node <= 0x7F:
        raise ValueError(f"node id {node} outside 1..127")
    return ID_HEARTBEAT_BASE + node


def frame_kind_fault(msg) -> int:
    """0 for a classic 11-bit data frame, else the :data:`CAUSES` index of what it is
    (``msg``: anything with python-can's ``Message`` flags)."""
    if msg.is_extended_id:
        return REJ_EXTENDED
    if msg.is_remote_frame:
        return REJ_REMOTE
    if msg.is_error_frame:
        return REJ_ERROR_FRAME
    if msg.is_fd:
        return REJ_FD
    return OK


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


# --- layouts ---------------------------------------------------------------------
# byte 0 CRC, byte 1 = alive counter (low nibble) | message nibble << 4, then:
_SERVO = struct.Struct("<BBHi")      # PositionSample / CurrentCommand: crc, b1, seq, raw
_RUN = struct.Struct("<BBBBI")       # RunControl: crc, b1 (command << 4), target, reserved, seed
_HEARTBEAT = struct.Struct("<BBBHHB")  # crc, b1 (state << 4), flags, misses, uptime lo16, uptime hi8


def unwrap(seq: int, ref: int) -> int:
    """The sample index nearest ``ref`` whose low 16 bits are ``seq`` (within -32768 .. +32767)."""
    d = (seq - ref) & 0xFFFF
    return ref + d if d < 0x8000 else ref + d - 0x10000


class ServoCodec:
    """Every frame of the servo bus, protected with one run's ``data_id`` (module doc).

    Servo frames (PositionSample, CurrentCommand) take the unwrapped sample index ``k``:
    ``seq`` is ``k mod 2**16``, the alive counter ``k mod 16`` and the freshness byte
    in the CRC the epoch ``(k >> 16) mod 256``.  RunControl and heartbeats carry a
    counter per sender and id (this object's), freshness byte 0.

    Readers (hot loop), returning ``(cause, ...)`` with cause 0 when the frame is taken:

    * ``read_position_sample(msg, last_k) -> (cause, k, y_m, flags)``: ``k`` the sample
      index nearest ``last_k`` with the frame's ``seq`` (the caller judges its sequence);
    * ``read_current_command(msg, k_now) -> (cause, j, u_a, mode, status)``: ``j`` the
      sample the command answers, nearest ``k_now``;
    * ``read_run_control(msg) -> (cause, command, target, seed, counter)``;
    * ``read_heartbeat(msg) -> (cause, state, flags, misses, uptime_ms, counter)``;
    * ``read_*_data(payload, ...)``: the same for the payload of a frame already known to be a
      classic 11-bit data frame of that id (the fast path of :func:`bridge.bus.raw_io`,
      whose flagged id says so): the length, CRC and counter checks, nothing less.

    ``decode_*(payload, ...)`` return the same without the cause and raise
    :class:`FrameError` when it is not 0.
    """

    def __init__(self, data_id: int = DEFAULT_DATA_ID):
        self.data_id = check_data_id(data_id)
        self._counters: dict[int, int] = {}
        self._start: dict[int, int] = {}
        self._build()

    def start_state(self, can_id: int) -> int:
        """CRC state after the implicit prefix (data ID low, high; id low, high)."""
        s = self._start.get(can_id)
        if s is None:
            d = self.data_id
            s = self._start[can_id] = crc8(bytes((d & 0xFF, d >> 8, can_id & 0xFF, (can_id >> 8) & 0xFF)))
        return s

    def crc(self, can_id: int, payload: bytes | bytearray | memoryview, fresh: int = 0) -> int:
        """The CRC byte of ``payload`` (bytes 1..7 are covered) for ``can_id`` and freshness byte ``fresh``."""
        return crc8(memoryview(bytes(payload))[1:8], _T[self.start_state(can_id) ^ (fresh & 0xFF)])

    def _next_counter(self, can_id: int) -> int:
        c = self._counters.get(can_id, -1) + 1 & 0xF
        self._counters[can_id] = c
        return c

    # -------------------------------------------------------------- hot loop
    def _build(self) -> None:
        T = _T
        pack, unpack = _SERVO.pack, _SERVO.unpack
        LSB_P, LSB_C, HI, LO, IMAX, IMIN = POSITION_LSB_M, CURRENT_LSB_A, _HI, _LO, INT32_MAX, INT32_MIN
        st_ps = self.start_state(ID_POSITION_SAMPLE)
        st_cc = self.start_state(ID_CURRENT_COMMAND)
        SAT_P, SAT_C = PS_SATURATED, CC_SATURATED
        R_LEN, R_CRC, R_CNT = REJ_LENGTH, REJ_CRC, REJ_COUNTER
        kind = frame_kind_fault

        def encode_position_sample(k: int, y_m: float, flags: int = 0) -> bytes:
            """PositionSample of sample ``k``; PS_SATURATED is set when ``y_m`` is clipped."""
            x = y_m / LSB_P
            if x >= HI:
                raw = IMAX
                flags |= SAT_P
            elif x < LO:
                raw = IMIN
                flags |= SAT_P
            else:
                raw = round(x)
            b1 = (k & 0xF) | (flags & 0xF) << 4
            seq = k & 0xFFFF
            r = raw & 0xFFFFFFFF
            return pack(T[T[T[T[T[T[T[T[st_ps ^ ((k >> 16) & 0xFF)] ^ b1] ^ (seq & 0xFF)] ^ (seq >> 8)]
                                    ^ (r & 0xFF)] ^ ((r >> 8) & 0xFF)] ^ ((r >> 16) & 0xFF)] ^ (r >> 24)],
                        b1, seq, raw)

        def encode_current_command(k: int, u_a: float, mode: int = MODE_IDLE, status: int = 0) -> bytes:
            """CurrentCommand answering sample ``k``; CC_SATURATED is set when ``u_a`` is clipped."""
            x = u_a / LSB_C
            if x >= HI:
                raw = IMAX
                status |= SAT_C
            elif x < LO:
                raw = IMIN
                status |= SAT_C
            else:
                raw = round(x)
            b1 = (k & 0xF) | (mode & 3) << 4 | (status & 3) << 6
            seq = k & 0xFFFF
            r = raw & 0xFFFFFFFF
            return pack(T[T[T[T[T[T[T[T[st_cc ^ ((k >> 16) & 0xFF)] ^ b1] ^ (seq & 0xFF)] ^ (seq >> 8)]
                                    ^ (r & 0xFF)] ^ ((r >> 8) & 0xFF)] ^ ((r >> 16) & 0xFF)] ^ (r >> 24)],
                        b1, seq, raw)

        def _position(d, last_k: int):
            if len(d) != 8:
                return R_LEN, last_k, 0.0, 0
            crc, b1, seq, raw = unpack(d)
            k = (seq - last_k) & 0xFFFF
            k = last_k + k if k < 0x8000 else last_k + k - 0x10000
            if T[T[T[T[T[T[T[T[st_ps ^ ((k >> 16) & 0xFF)] ^ b1] ^ d[2]] ^ d[3]] ^ d[4]] ^ d[5]] ^ d[6]] ^ d[7]] != crc:
                return R_CRC, k, 0.0, 0
            if (b1 ^ seq) & 0xF:
                return R_CNT, k, 0.0, 0
            return 0, k, raw * LSB_P, b1 >> 4

        def read_position_sample(msg, last_k: int):
            """``(cause, k, y_m, flags)`` of a received PositionSample (class doc)."""
            if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
                return kind(msg), last_k, 0.0, 0
            return _position(msg.data, last_k)

        def _command(d, k_now: int):
            if len(d) != 8:
                return R_LEN, k_now, 0.0, 0, 0
            crc, b1, seq, raw = unpack(d)
            j = (k_now - seq) & 0xFFFF
            j = k_now - j if j < 0x8000 else k_now - j + 0x10000
            if T[T[T[T[T[T[T[T[st_cc ^ ((j >> 16) & 0xFF)] ^ b1] ^ d[2]] ^ d[3]] ^ d[4]] ^ d[5]] ^ d[6]] ^ d[7]] != crc:
                return R_CRC, j, 0.0, 0, 0
            if (b1 ^ seq) & 0xF:
                return R_CNT, j, 0.0, 0, 0
            return 0, j, raw * LSB_C, (b1 >> 4) & 3, b1 >> 6

        def read_current_command(msg, k_now: int):
            """``(cause, j, u_a, mode, status)`` of a received CurrentCommand (class doc)."""
            if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
                return kind(msg), k_now, 0.0, 0, 0
            return _command(msg.data, k_now)

        self.encode_position_sample = encode_position_sample
        self.encode_current_command = encode_current_command
        self.read_position_sample = read_position_sample
        self.read_current_command = read_current_command
        self._position, self._command = _position, _command
        #: the readers of a classic data frame's payload (the fast path: a frame whose flagged
        #: id equals the servo id is a classic 11-bit data frame; bridge.bus.raw_io)
        self.read_position_sample_data = _position
        self.read_current_command_data = _command

    # -------------------------------------------------------------- control frames
    def encode_run_control(self, command: int, seed: int = 0, target: int = TARGET_ALL) -> bytes:
        """RunControl (``target`` 0 = every node); the counter advances per frame."""
        b = bytearray(_RUN.pack(0, self._next_counter(ID_RUN_CONTROL) | (command & 0xF) << 4, target & 0xFF, 0,
                                seed & 0xFFFFFFFF))
        b[0] = self.crc(ID_RUN_CONTROL, b)
        return bytes(b)

    def encode_heartbeat(self, node: int, state: int, flags: int, deadline_misses: int, uptime_ms: int) -> bytes:
        """Heartbeat of node ``node``; ``deadline_misses`` wraps at 2**16, ``uptime_ms`` at 2**24."""
        can_id = heartbeat_id(node)
        up = uptime_ms % UPTIME_MODULO_MS
        b = bytearray(_HEARTBEAT.pack(0, self._next_counter(can_id) | (state & 0xF) << 4, flags & 0xFF,
                                      deadline_misses & 0xFFFF, up & 0xFFFF, up >> 16))
        b[0] = self.crc(can_id, b)
        return bytes(b)

    def _control(self, can_id: int, d) -> int:
        if len(d) != 8:
            return REJ_LENGTH
        if self.crc(can_id, d) != d[0]:
            return REJ_CRC
        return OK

    def read_run_control(self, msg):
        """``(cause, command, target, seed, counter)`` of a received RunControl."""
        cause = frame_kind_fault(msg)
        if cause:
            return cause, RUN_NONE, 0, 0, 0
        return self.read_run_control_data(msg.data)

    def read_run_control_data(self, d):
        """:meth:`read_run_control` of the payload of a classic data frame with id 0x010."""
        cause = self._control(ID_RUN_CONTROL, d)
        if cause:
            return cause, RUN_NONE, 0, 0, 0
        _, b1, target, _, seed = _RUN.unpack(d)
        return OK, b1 >> 4, target, seed, b1 & 0xF

    def read_heartbeat(self, msg):
        """``(cause, state, flags, misses, uptime_ms, counter)`` of a received heartbeat
        (its node from ``msg.arbitration_id``)."""
        cause = frame_kind_fault(msg)
        if cause:
            return cause, STATE_BOOTING, 0, 0, 0, 0
        return self.read_heartbeat_data(msg.arbitration_id, msg.data)

    def read_heartbeat_data(self, can_id: int, d):
        """:meth:`read_heartbeat` of the payload of a classic data frame with id ``can_id``."""
        cause = self._control(can_id, d)
        if cause:
            return cause, STATE_BOOTING, 0, 0, 0, 0
        _, b1, flags, misses, lo, hi = _HEARTBEAT.unpack(d)
        return OK, b1 >> 4, flags, misses, lo | hi << 16, b1 & 0xF

    # -------------------------------------------------------------- payload decoders
    def decode_position_sample(self, payload, last_k: int = -1) -> tuple[int, float, int]:
        """``(k, y_m, flags)``; :class:`FrameError` if it does not check."""
        cause, k, y, flags = self._position(payload, last_k)
        if cause:
            raise FrameError(cause, "PositionSample")
        return k, y, flags

    def decode_current_command(self, payload, k_now: int = 0) -> tuple[int, float, int, int]:
        """``(j, u_a, mode, status)``; :class:`FrameError` if it does not check."""
        cause, j, u, mode, status = self._command(payload, k_now)
        if cause:
            raise FrameError(cause, "CurrentCommand")
        return j, u, mode, status

    def decode_run_control(self, payload) -> tuple[int, int, int, int]:
        """``(command, target, seed, counter)``; :class:`FrameError` if it does not check."""
        cause = self._control(ID_RUN_CONTROL, payload)
        if cause:
            raise FrameError(cause, "RunControl")
        _, b1, target, _, seed = _RUN.unpack(payload)
        return b1 >> 4, target, seed, b1 & 0xF

    def decode_heartbeat(self, payload, node: int) -> tuple[int, int, int, int, int]:
        """``(state, flags, misses, uptime_ms, counter)`` of node ``node``'s heartbeat."""
        cause = self._control(heartbeat_id(node), payload)
        if cause:
            raise FrameError(cause, f"Heartbeat of node {node}")
        _, b1, flags, misses, lo, hi = _HEARTBEAT.unpack(payload)
        return b1 >> 4, flags, misses, lo | hi << 16, b1 & 0xF


def find_data_id(payloads: list[tuple[int, bytes]], candidates=range(DATA_ID_MIN, DATA_ID_MAX + 1)) -> list[int]:
    """The data IDs under which every ``(can_id, payload)`` of control frames (RunControl,
    heartbeats: freshness 0) checks.

    A bus log does not carry its run's data ID.  The CRC is linear in the data ID and every
    frame is 8 bytes, so each frame constrains the same 8 bits of it: one frame leaves 256
    candidates, and every one of them checks every frame of the run alike (any will do to
    read the log).  The data ID guards against mix-ups (another run, a replay, a damaged
    frame); it is no secret from anyone who can read the bus.
    """
    frames = [(cid, bytes(p)) for cid, p in payloads if len(p) == 8]
    out = []
    for d in candidates:
        ok = True
        for cid, p in frames:
            s = crc8(bytes((d & 0xFF, d >> 8, cid & 0xFF, (cid >> 8) & 0xFF, 0)))
            if crc8(memoryview(p)[1:], s) != p[0]:
                ok = False
                break
        if ok:
            out.append(d)
    return out


# ----------------------------------------------------------------------------- arrays (offline, telemetry)
import numpy as np  # noqa: E402  (the arrays' quantizers; the scalar codec above needs none)


def _quantizer(lsb: float):
    # 0-d operands (numpy takes Python floats on a slower path) and one result array
    # written in place: raw = rint(x / lsb), saturated to int32, times lsb
    lsb_, lo, hi = (np.array(float(v)) for v in (lsb, INT32_MIN, INT32_MAX))

    def quantize(x):
        q = np.divide(x, lsb_)
        if q.ndim == 0:                    # a scalar
            return np.minimum(np.maximum(np.rint(q), lo), hi) * lsb_
        np.rint(q, out=q)                  # round half to even, as np.round
        np.maximum(q, lo, out=q)
        np.minimum(q, hi, out=q)
        q *= lsb_
        return q
    return quantize


#: bridge.codec.quantize_position for an array (round half to even, saturate).
quantize_position_array = _quantizer(POSITION_LSB_M)
#: bridge.codec.quantize_current for an array (round half to even, saturate).
quantize_current_array = _quantizer(CURRENT_LSB_A)
