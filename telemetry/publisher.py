"""Batched telemetry publishing from inside a servo loop.

Usage in a process main (plant emulator or controller node)::

    from telemetry import close_session, open_session, Publisher

    session = open_session()                                 # loopback peer, no multicast
    pub = Publisher(session, rig="rig0", node="controller",
                    groups={"controller": None, "timing": None},   # None: the standard channels
                    period=1 / rate_hz, block=100,
                    meta={"controller": "idcarc", "scenario": "runout", ...},
                    wait_s=2.0)                              # wait for the recorder's subscription
    rec_ctrl = pub.writer("controller").record               # bind once, outside the loop
    rec_time = pub.writer("timing").record
    for k in range(n):
        ...                                                  # compute and SEND the command first
        rec_ctrl(k, u, th0, th1, th2, th3, p, e, mode)       # then record (O(1), no allocation)
        rec_time(k, lateness_s, rtt_s, compute_s, misses)
    pub.close()                                              # flush tails + end-of-stream markers
    close_session(session)                                   # (after 0.2 s: let them leave first)
    print(pub.summary_line())                                # cost per sample for the run summary

``record(k, *values)`` writes one row into a preallocated block buffer with one
``struct.pack_into`` call; when the block is full (``block`` samples) it sends
one zenoh message (layout in :mod:`telemetry.layout`).  Sample indices must be
consecutive within a block: when ``k`` is not the previous ``k + 1`` the
partial block is sent first and a new one starts at ``k``.  A zenoh error is
counted (``put_errors``), never raised into the loop; zenoh's congestion
control is DROP, so a slow network loses blocks (the recorder reports them as
gaps) instead of blocking the loop (a sidecar, which no loop waits for, publishes
with BLOCK: ``block_when_full``).

Cost accounting: each ``record`` call adds its own duration (two reads of the
project clock, ``time.monotonic_ns``, included) to ``GroupWriter.ns``, the
send of a full block included, so ``Publisher.cost_ns / Publisher.samples`` is
the amortised cost per recorded sample (per group row) as the loop paid it.
The Python call overhead of ``record`` itself (~0.1 us) is outside that window;
``benchmarks/telemetry_cost.py`` measures both.

``meta`` keys the review understands (all optional): ``controller``, ``scenario``
(shipped name or TOML path), ``seed``, ``rate_hz``, ``duration_s``, ``plant``,
``track_pitch_m``, ``samples_per_rev``, ``indices`` (the run's own ``summarize``
document, for comparison), ``scenario_source`` / ``plant_source`` (absolute paths of
the TOML files the run loaded: the review reloads those, see
``telemetry.hooks.sources``).
"""
from __future__ import annotations

import json
import struct
import time

from . import layout
from .layout import HEADER_SIZE, KIND_DATA, KIND_END, KIND_EVENT, KIND_START

_clock = time.monotonic_ns

__all__ = ["Publisher", "GroupWriter", "default_block"]


def default_block(rate_hz: float, block_ms: float = 5.0) -> int:
    """Samples per block for about ``block_ms`` of data (16 .. 4096)."""
    return int(min(4096, max(16, round(rate_hz * block_ms / 1000.0))))


class GroupWriter:
    """The writer of one signal group (one key expression); see module doc."""

    __slots__ = ("name", "key", "group_id", "channels", "units", "n_channels", "block", "period",
                 "_pub", "_buf", "_pack_row", "_row_bytes", "_i", "_first", "_next", "_seq",
                 "_rig", "_node", "ns", "samples", "blocks", "put_errors", "_measure", "_owner", "_drop", "record")

    def __init__(self, owner: "Publisher", name: str, channels, units, group_id: int, block: int,
                 period: float, zpub, measure: bool):
        self._owner = owner
        self.name = name
        self.key = layout.key_expr(owner.rig, owner.node, name)
        self.group_id = group_id
        self.channels = tuple(channels)
        self.units = tuple(units)
        self.n_channels = len(self.channels)
        self.block = int(block)
        self.period = float(period)
        self._pub = zpub
        self._rig = owner.rig.encode()
        self._node = owner.node.encode()
        self._row_bytes = 8 * self.n_channels
        self._buf = bytearray(HEADER_SIZE + self._row_bytes * self.block)
        self._pack_row = struct.Struct(f"<{self.n_channels}d").pack_into
        self._i = 0
        self._first = 0
        self._next = 0
        self._seq = 0
        self.ns = 0
        self.samples = 0
        self.blocks = 0
        self.put_errors = 0
        self._drop = 0
        self._measure = measure
        #: ``record(k, *values)``: the hot-path call (bound once; see module doc)
        self.record = self._record_measured if measure else self._record_unmeasured

    # ------------------------------------------------------------ hot path
    def _record_measured(self, k: int, *values: float) -> None:
        """:meth:`_record_unmeasured`, timed into ``self.ns``."""
        t0 = _clock()
        self._record_unmeasured(k, *values)
        self.ns += _clock() - t0

    def _record_unmeasured(self, k: int, *values: float) -> None:
        """Record sample ``k`` (one value per channel, in channel order)."""
        i = self._i
        if i == 0:
            self._first = k
        elif k != self._next:
            self._send(i)
            i = 0
            self._first = k
        self._pack_row(self._buf, HEADER_SIZE + i * self._row_bytes, *values)
        self._next = k + 1
        i += 1
        if i == self.block:
            self._send(i)
            i = 0
        self._i = i
        self.samples += 1

    def _send(self, n: int) -> None:
        layout.pack_header_into(self._buf, 0, KIND_DATA, self._rig, self._node, self.group_id, self.n_channels,
                                self._seq, self._first, self.period, n)
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self.blocks += 1
        if self._pub is None:
            return
        if self._drop:
            self._drop -= 1
            return
        try:
            self._pub.put(self._buf if n == self.block else bytes(self._buf[:HEADER_SIZE + n * self._row_bytes]))
        except Exception:                # zenoh.ZError: never into the servo loop
            self.put_errors += 1

    # ------------------------------------------------------------ bulk / control
    def record_array(self, k0: int, data) -> None:
        """Record ``data`` (shape ``(n, n_channels)``) as samples ``k0 .. k0+n-1``
        (offline runs, tests, benchmarks; not for the servo loop)."""
        import numpy as np

        a = np.ascontiguousarray(data, dtype="<f8")
        if a.ndim != 2 or a.shape[1] != self.n_channels:
            raise ValueError(f"{self.name}: data must be (n, {self.n_channels}), got {a.shape}")
        t0 = _clock()
        if self._i and k0 != self._next:
            self._send(self._i)
            self._i = 0
        j = 0
        n = a.shape[0]
        while j < n:
            if self._i == 0:
                self._first = k0 + j
            take = min(self.block - self._i, n - j)
            off = HEADER_SIZE + self._i * self._row_bytes
            self._buf[off:off + take * self._row_bytes] = a[j:j + take].tobytes()
            self._i += take
            j += take
            self._next = k0 + j
            if self._i == self.block:
                self._send(self._i)
                self._i = 0
        self.samples += n
        self.ns += _clock() - t0

    def flush(self) -> None:
        """Send the partial block now (e.g. before a pause)."""
        if self._i:
            self._send(self._i)
            self._i = 0

    def drop_next_blocks(self, n: int = 1) -> None:
        """Build but do not send the next ``n`` blocks, as a lossy network would
        (testing the recorder's gap detection)."""
        self._drop += int(n)

    def _control(self, kind: int, doc: dict, first: int = 0, seq: int = 0) -> None:
        body = json.dumps(doc, allow_nan=False, default=_json_default).encode()
        msg = bytearray(HEADER_SIZE + len(body))
        layout.pack_header_into(msg, 0, kind, self._rig, self._node, self.group_id, self.n_channels, seq,
                                first, self.period, 0)
        msg[HEADER_SIZE:] = body
        session = self._owner.session
        if session is not None:
            try:                         # START / END must not be dropped: blocking is fine here
                import zenoh
                session.put(self.key, msg, congestion_control=zenoh.CongestionControl.BLOCK,
                            encoding=layout.zenoh_encoding())
            except Exception:
                self.put_errors += 1

    def _describe(self) -> dict:
        return {"group": self.name, "channels": list(self.channels), "units": list(self.units),
                "block": self.block, "meta": self._owner.meta}


def _json_default(o):
    if hasattr(o, "item"):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class Publisher:
    """Telemetry of one node of one rig; one :class:`GroupWriter` per signal group.

    ``session``: a zenoh session from :func:`telemetry.open_session` (``None``:
    pack blocks but send nothing, for cost measurements).  ``groups``: ``{name:
    channels}`` where ``channels`` is a list of channel names or ``None`` for a
    standard group of :data:`telemetry.layout.GROUPS`; a list of names is also
    accepted (standard groups).  ``period``: the servo period [s].  ``block``:
    samples per message (default: about 5 ms of samples).  ``wait_s``: wait up
    to this long for a subscriber on every group before sending the START
    messages (0: do not wait).  ``block_when_full``: zenoh's congestion control BLOCK for
    the blocks too (a sidecar, which no servo loop waits for: its burst of blocks at the
    end of a run must not be dropped); the default DROP never blocks the loop that sends.
    """

    def __init__(self, session, rig: str, node: str, groups, block: int | None = None, *,
                 period: float, meta: dict | None = None, wait_s: float = 0.0, measure: bool = True,
                 block_when_full: bool = False):
        self.rig = layout.check_name("rig", rig)
        self.node = layout.check_name("node", node)
        if not (period > 0):
            raise ValueError(f"period must be > 0 s, got {period}")
        self.period = float(period)
        self.block = int(block) if block else default_block(1.0 / self.period)
        if not 1 <= self.block <= 65536:
            raise ValueError(f"block {self.block}: expected 1 .. 65536 samples")
        self.meta = dict(meta or {})
        self.session = session
        if isinstance(groups, (list, tuple)):
            groups = {g: None for g in groups}
        self._writers: dict[str, GroupWriter] = {}
        self._zpubs = []
        extra_id = 0x100
        for name, chans in groups.items():
            layout.check_name("group", name)
            if chans is None:
                if name not in layout.GROUPS:
                    raise ValueError(f"group {name!r} is not a standard group: give its channel names")
                chans, units = layout.channels_of(name), layout.units_of(name)
            else:
                chans = tuple(chans)
                std = dict(layout.GROUPS[name][1]) if name in layout.GROUPS else {}
                units = tuple(std.get(c, "") for c in chans)
            if not chans or len(set(chans)) != len(chans):
                raise ValueError(f"group {name!r}: channel names must be non-empty and unique")
            gid = layout.GROUP_IDS.get(name)
            if gid is None:
                gid, extra_id = extra_id, extra_id + 1
            zp = None
            if session is not None:
                import zenoh
                zp = session.declare_publisher(layout.key_expr(self.rig, self.node, name),
                                               congestion_control=zenoh.CongestionControl.BLOCK
                                               if block_when_full else zenoh.CongestionControl.DROP,
                                               encoding=layout.zenoh_encoding())
                self._zpubs.append(zp)
            self._writers[name] = GroupWriter(self, name, chans, units, gid, self.block, self.period, zp, measure)
        self._events = None
        if session is not None:
            import zenoh
            self._events = session.declare_publisher(layout.key_expr(self.rig, self.node, "events"),
                                                     congestion_control=zenoh.CongestionControl.BLOCK,
                                                     encoding=layout.zenoh_encoding())
        self.matched = self.wait_for_subscribers(wait_s) if wait_s > 0 else None
        self._closed = False
        for w in self._writers.values():
            w._control(KIND_START, w._describe())

    # ------------------------------------------------------------ setup helpers
    def writer(self, group: str) -> GroupWriter:
        return self._writers[group]

    @property
    def writers(self) -> dict[str, GroupWriter]:
        return dict(self._writers)

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Block until every group has a matching subscriber (True) or ``timeout_s`` passes (False)."""
        if self.session is None:
            return False
        deadline = time.monotonic() + float(timeout_s)
        while True:
            if all(z.matching_status.matching for z in self._zpubs):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)

    # ------------------------------------------------------------ events
    def event(self, k: int, text: str, level: str = "INFO") -> None:
        """A discrete event at sample ``k`` (fault, note); sent at once, not batched.
        Not for every sample: it allocates and serialises JSON."""
        body = json.dumps({"level": str(level).upper(), "text": str(text)}).encode()
        msg = bytearray(HEADER_SIZE + len(body))
        layout.pack_header_into(msg, 0, KIND_EVENT, self.rig.encode(), self.node.encode(), 0, 0, 0, int(k),
                                self.period, 0)
        msg[HEADER_SIZE:] = body
        if self._events is not None:
            try:
                self._events.put(msg)
            except Exception:
                pass

    # ------------------------------------------------------------ end
    def flush(self) -> None:
        for w in self._writers.values():
            w.flush()

    def close(self, meta: dict | None = None) -> None:
        """Flush every partial block and send the end-of-stream markers (idempotent).

        ``meta``: extra run description merged into the END message (e.g. the
        run's own indices)."""
        if self._closed:
            return
        self._closed = True
        if meta:
            self.meta.update(meta)
        for w in self._writers.values():
            w.flush()
            doc = w._describe()
            doc.update(samples=w.samples, blocks=w.blocks, put_errors=w.put_errors)
            w._control(KIND_END, doc, first=w._next, seq=w._seq)
        for z in self._zpubs + ([self._events] if self._events is not None else []):
            try:
                z.undeclare()
            except Exception:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------ figures
    @property
    def cost_ns(self) -> int:
        return sum(w.ns for w in self._writers.values())

    @property
    def samples(self) -> int:
        return sum(w.samples for w in self._writers.values())

    def stats(self) -> dict:
        """Figures for the run summary (JSON-able)."""
        n = self.samples
        return {
            "rig": self.rig, "node": self.node, "block": self.block,
            "samples": n, "blocks": sum(w.blocks for w in self._writers.values()),
            "put_errors": sum(w.put_errors for w in self._writers.values()),
            "cost_ns": self.cost_ns,
            "ns_per_sample": (self.cost_ns / n) if n else None,
            "groups": {g: {"samples": w.samples, "blocks": w.blocks, "ns": w.ns,
                           "ns_per_sample": (w.ns / w.samples) if w.samples else None}
                       for g, w in self._writers.items()},
        }

    def summary_line(self) -> str:
        s = self.stats()
        per = f"{s['ns_per_sample'] / 1000:.2f} us" if s["ns_per_sample"] is not None else "-"
        return (f"telemetry {self.node}: {s['samples']} samples in {s['blocks']} blocks "
                f"({', '.join(self._writers)}), {per} per sample in the loop "
                f"(record + publish, amortised), {s['put_errors']} put errors")
