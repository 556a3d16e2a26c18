"""The telemetry wire format: one zenoh message per signal group per block.

Key expressions
---------------
``hdd/<rig>/<node>/<group>``, e.g. ``hdd/rig0/plant/plant``,
``hdd/rig0/controller/controller``, ``hdd/rig0/controller/timing``.  ``<rig>``
names one plant + controller pair (several rigs may share one zenoh network),
``<node>`` the publishing process, ``<group>`` a signal group: a fixed list of
float64 channels sampled together once per servo period.  A recorder
subscribes to ``hdd/**`` (every rig) or ``hdd/<rig>/**``.

Rig, node and group names are 1..16 bytes of ``[A-Za-z0-9_-]`` (they are key
expression chunks and header fields).

Message layout, version 1
-------------------------
All fields little-endian, no padding; the header is 72 bytes, so the float64
payload that follows is 8-byte aligned.

====== ==== ============= =====================================================
offset size type          field
====== ==== ============= =====================================================
0      4    4 bytes       magic ``b"HDDT"``
4      1    uint8         layout version (1)
5      1    uint8         kind: 0 DATA, 1 START, 2 END, 3 EVENT
6      2    uint16        flags (0; reserved)
8      16   bytes         rig, UTF-8, NUL padded
24     16   bytes         node, UTF-8, NUL padded
40     2    uint16        signal group id (:data:`GROUP_IDS`; 0x100+ for others)
42     2    uint16        n_channels
44     4    uint32        block sequence number (per stream, 0, 1, 2 ...; wraps)
48     8    int64         first sample index (servo period number ``k``)
56     8    float64       period [s]
64     4    uint32        n_samples in this block
68     4    uint32        reserved (0)
72     ...                payload
====== ==== ============= =====================================================

Payload by kind:

* **DATA**: ``n_samples x n_channels`` float64, **sample-major** (row ``i`` holds
  every channel of sample ``first + i``, channels in the stream's order).  The
  producer writes one whole row per sample with one ``struct.pack_into`` call,
  the cheapest write from Python; the consumer reads columns with
  ``np.frombuffer(...).reshape(n, c)[:, j]``.  Samples in a block have
  consecutive indices ``first .. first + n - 1`` at ``t = k * period``.
  Block sequence numbers count DATA blocks only: a missing number is a lost
  block (a *gap*).
* **START** (sent once when the stream opens, ``block_seq`` = 0, ``n_samples`` =
  0): UTF-8 JSON ``{"group", "channels": [...], "units": [...], "meta": {...}}``.
  ``meta`` carries the run description (see :mod:`telemetry.publisher`).
* **END** (end-of-stream marker; ``block_seq`` = number of DATA blocks sent,
  ``first_sample`` = next sample index, ``n_samples`` = 0): UTF-8 JSON
  ``{"samples": total samples sent, "blocks": DATA blocks sent, "put_errors": n}``.
* **EVENT** (``first_sample`` = sample index of the event): UTF-8 JSON
  ``{"level": "INFO"|"WARN"|"ERROR", "text": "..."}`` (faults, mode names ...).

Signal groups
-------------
:data:`GROUPS` lists the project's groups with their channels and SI units.  A
publisher may add groups of its own (ids 0x100 and up); the START message
carries the channel names so a recorder needs no table.
"""
from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass

import numpy as np

#: the rig name of every node, recorder and run that is not given --rig
DEFAULT_RIG = "rig0"

MAGIC = b"HDDT"
VERSION = 1
#: the zenoh Encoding every telemetry payload carries (declared on the publishers: no cost
#: per put): binary, this module's format and version as the schema
ENCODING = f"application/octet-stream;hdd-hil/telemetry-v{VERSION}"


def zenoh_encoding():
    """:data:`ENCODING` as a ``zenoh.Encoding`` (zenoh imported here, not at module level)."""
    import zenoh
    return zenoh.Encoding(ENCODING)
HEADER = struct.Struct("<4sBBH16s16sHHIqdII")
HEADER_SIZE = HEADER.size          # 72
assert HEADER_SIZE == 72

KIND_DATA, KIND_START, KIND_END, KIND_EVENT = 0, 1, 2, 3
KIND_NAMES = {KIND_DATA: "DATA", KIND_START: "START", KIND_END: "END", KIND_EVENT: "EVENT"}

KEY_PREFIX = "hdd"
NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,16}$")

#: The project's signal groups: name -> (id, ((channel, unit), ...)).
GROUPS: dict[str, tuple[int, tuple[tuple[str, str], ...]]] = {
    "plant": (1, (
        ("true_position", "m"),       # y: head position (true)
        ("measured_position", "m"),   # y_m: as sent on the bus (quantized, noisy)
        ("pes", "m"),                 # target - y_m: position error signal
        ("rro", "m"),                 # repeatable runout (added to the measurement)
        ("nrro", "m"),                # non-repeatable runout
        ("disturbance", "A"),         # force disturbance f_d, in current units
        ("reference", "m"),           # y_d: reference trajectory
        ("target", "m"),              # target track position
        ("applied_current", "A"),     # the command in force in period k, as the plant applied it
        ("safe_state", "1"),          # 1 while the plant's watchdog holds the coil at 0 A
    )),
    "controller": (2, (
        ("current", "A"),             # command sent (clamped, quantized)
        ("theta_hat_0", "1"),         # adaptive estimates theta^ (controller's units)
        ("theta_hat_1", "1"),
        ("theta_hat_2", "1"),
        ("theta_hat_3", "1"),
        ("p", "1"),                   # the controller's p (sliding variable)
        ("e", "m"),                   # tracking error as the controller sees it
        ("mode", "1"),                # 0 idle, 1 seek, 2 settle, 3 track-follow
    )),
    "timing": (3, (
        ("tick_lateness", "s"),       # wake-up after the period's deadline
        ("round_trip", "s"),          # sample sent -> command received (plant side)
        ("compute_time", "s"),        # controller step time
        ("deadline_misses", "1"),     # cumulative missed deadlines of this node
        ("rejected_frames", "1"),     # cumulative frames this node rejected (E2E, length, kind, ...)
    )),
}
GROUP_IDS = {name: gid for name, (gid, _) in GROUPS.items()}
MODE_NAMES = {0: "idle", 1: "seek", 2: "settle", 3: "track-follow"}


def channels_of(group: str) -> tuple[str, ...]:
    return tuple(c for c, _ in GROUPS[group][1])


def units_of(group: str) -> tuple[str, ...]:
    return tuple(u for _, u in GROUPS[group][1])


def check_name(what: str, name: str) -> str:
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise ValueError(f"{what} {name!r}: 1..16 characters of A-Z a-z 0-9 _ -")
    return name


def key_expr(rig: str, node: str, group: str) -> str:
    """``hdd/<rig>/<node>/<group>``."""
    return f"{KEY_PREFIX}/{check_name('rig', rig)}/{check_name('node', node)}/{check_name('group', group)}"


def rig_selector(rig: str | None = None) -> str:
    """Subscription key expression: ``hdd/**`` or ``hdd/<rig>/**``."""
    return f"{KEY_PREFIX}/**" if rig is None else f"{KEY_PREFIX}/{check_name('rig', rig)}/**"


@dataclass(frozen=True)
class Header:
    kind: int
    rig: str
    node: str
    group_id: int
    n_channels: int
    seq: int
    first: int
    period: float
    n_samples: int
    flags: int = 0

    @property
    def kind_name(self) -> str:
        return KIND_NAMES.get(self.kind, f"kind{self.kind}")


class LayoutError(ValueError):
    """A message that is not a telemetry block of a known version."""


def pack_header_into(buf, offset: int, kind: int, rig: bytes, node: bytes, group_id: int, n_channels: int,
                     seq: int, first: int, period: float, n_samples: int) -> None:
    HEADER.pack_into(buf, offset, MAGIC, VERSION, kind, 0, rig, node, group_id, n_channels,
                     seq & 0xFFFFFFFF, first, period, n_samples, 0)


def pack(kind: int, rig: str, node: str, group_id: int, n_channels: int, seq: int, first: int,
         period: float, data: np.ndarray | None = None, payload: bytes = b"") -> bytes:
    """One message (allocates; the hot path uses :class:`telemetry.publisher.GroupWriter`).

    ``data``: DATA payload, shape ``(n_samples, n_channels)`` float64."""
    n = 0
    body = payload
    if kind == KIND_DATA:
        a = np.ascontiguousarray(data, dtype="<f8")
        if a.ndim != 2 or a.shape[1] != n_channels:
            raise ValueError(f"data must be (n_samples, {n_channels}), got {a.shape}")
        n, body = a.shape[0], a.tobytes()
    out = bytearray(HEADER_SIZE + len(body))
    pack_header_into(out, 0, kind, rig.encode(), node.encode(), group_id, n_channels, seq, first, period, n)
    out[HEADER_SIZE:] = body
    return bytes(out)


def unpack_header(msg) -> Header:
    if len(msg) < HEADER_SIZE:
        raise LayoutError(f"message of {len(msg)} bytes is shorter than the {HEADER_SIZE}-byte header")
    magic, ver, kind, flags, rig, node, gid, nch, seq, first, period, n, _ = HEADER.unpack_from(msg, 0)
    if magic != MAGIC:
        raise LayoutError(f"bad magic {magic!r}")
    if ver != VERSION:
        raise LayoutError(f"layout version {ver} (this reader knows {VERSION})")
    h = Header(kind, rig.rstrip(b"\0").decode(), node.rstrip(b"\0").decode(), gid, nch, seq, first, period, n, flags)
    if kind == KIND_DATA and len(msg) != HEADER_SIZE + 8 * n * nch:
        raise LayoutError(f"DATA block of {n} x {nch} needs {HEADER_SIZE + 8 * n * nch} bytes, got {len(msg)}")
    return h


def unpack(msg) -> tuple[Header, np.ndarray | dict]:
    """``(header, data)``: DATA gives a read-only ``(n_samples, n_channels)`` float64
    view on ``msg`` (no copy); the other kinds give their JSON document."""
    h = unpack_header(msg)
    if h.kind == KIND_DATA:
        a = np.frombuffer(msg, dtype="<f8", count=h.n_samples * h.n_channels, offset=HEADER_SIZE)
        return h, a.reshape(h.n_samples, h.n_channels)
    body = bytes(msg[HEADER_SIZE:])
    try:
        doc = json.loads(body.decode("utf-8")) if body else {}
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LayoutError(f"{h.kind_name} payload is not UTF-8 JSON: {exc}") from None
    return h, doc
