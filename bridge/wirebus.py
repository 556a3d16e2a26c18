"""A physical CAN wire on the runs (``--wire can:BITRATE | canfd:NOMINAL:DATA``).

The host-local bus and vcan deliver a frame the moment it is sent; a real CAN bus carries
one frame at a time, each for its own time on the wire (:mod:`bridge.wire`: the frame's
bits, stuffing from its actual bits, at the wire's bit rates). :class:`WiredIO` wraps a
node's fast path (:func:`bridge.bus.fast_io`) so that every frame reaches the node's loop
only when the modelled wire has carried it:

* the node keeps the wire's timeline: every frame it sends and every frame it receives
  occupies the wire for its time, from the moment it was sent (a received frame: the
  moment the host bus delivered it, a few microseconds after the send) or, if the wire was
  busy then, from the end of the frame before it (FIFO queueing behind frames already on
  the wire, as a CAN controller waits for the bus to be idle);
* a received frame is released to the loop at the end of its time on the wire; a frame
  that arrives while another waits is released after it;
* the queue is bounded: a frame a node sends while ``tx_queue`` frames (default 10,
  SocketCAN's ``txqueuelen`` of a CAN device) are still waiting for or on the wire in its
  model is not sent (counted ``dropped``; a real ``send`` would fail with ENOBUFS), so an
  exchange that does not fit the period loses frames instead of building an unbounded
  backlog. Only the sender drops: what reaches a receiver is queued and carried.

Both nodes see every frame of the bus (their own and the peer's), so both keep the same
timeline up to the host bus's own delivery latency. Not modelled: arbitration between two
frames that become ready in the same instant (in the ping-pong exchange the servo frames
never do; ``hdd-hil busload`` gives that wait), error frames and retransmissions.

A frame's wire time is computed from its bits when it is sent or received (about 20 us of
Python per frame here, off the sending path: after the send, and for a received frame
while it is on the modelled wire anyway).
"""
from __future__ import annotations

from collections import deque

from .bus import FLAG_EFF, FLAG_ERR, FLAG_FD, FLAG_RTR, ID_MASK
from .wire import Wire


class WiredIO:
    """A node's :class:`bridge.bus.FastIO` through a modelled wire (module doc): :meth:`fast_io`
    is the loop's view (``recv`` returns each frame at the end of its modelled time on the wire,
    with that end as its arrival time)."""

    def __init__(self, io, wire: Wire, clock, tx_queue: int = 10):
        self.wire = wire
        self.tx_queue = int(tx_queue)
        self._ends: deque = deque()     # end times of the frames waiting for or on the wire
        self.dropped = 0
        self._io = io
        self._recv, self._send, self._clock = io.recv, io.send, clock
        self.free_ns = 0            # when the modelled wire is next idle
        self.pending: deque = deque()
        self.frames = 0
        self.busy_ns = 0            # total time frames occupied the wire
        self.max_wait_ns = 0        # longest a frame waited for the wire to be idle

    def fast_io(self):
        from .bus import FastIO

        io = self._io
        return FastIO(self.recv, self.send, self.wait, io.kernel_ts, io.offset, f"{io.how}, through a modelled "
                                                                              f"{self.wire.spec} wire")

    def wire_ns(self, fid: int, data) -> int:
        """Time on the wire of the frame, ns (0 for what no CAN wire carries: error frames, an
        FD frame on a classic wire, a payload too long)."""
        if fid & (FLAG_ERR | FLAG_RTR):
            return 0
        if bool(fid & FLAG_FD) and not self.wire.fd:
            return 0
        try:
            return int(round(self.wire.time_s(self.wire.frame(fid & ID_MASK, bytes(data),
                                                              extended=bool(fid & FLAG_EFF))) * 1e9))
        except (ValueError, TypeError):
            return 0

    def _full(self, t: int) -> bool:
        ends = self._ends
        while ends and ends[0] <= t:
            ends.popleft()
        return len(ends) >= self.tx_queue

    def _occupy(self, t: int, w: int) -> int:
        ends = self._ends
        while ends and ends[0] <= t:
            ends.popleft()
        start = t if t > self.free_ns else self.free_ns
        if start - t > self.max_wait_ns:
            self.max_wait_ns = start - t
        self.free_ns = start + w
        ends.append(self.free_ns)
        self.frames += 1
        self.busy_ns += w
        return self.free_ns

    def send(self, can_id: int, data) -> None:
        t = self._clock()
        if self._full(t):                       # the transmit queue is full: not sent
            self.dropped += 1
            return
        self._send(can_id, data)
        self._occupy(t, self.wire_ns(can_id, data))      # after the send: off its path

    def recv(self):
        """The next frame the wire has carried: ``(flagged_id, data, t_end)``, ``t_end`` the end
        of its time on the modelled wire (its arrival at this node), or None."""
        recv, pend = self._recv, self.pending
        while True:
            f = recv()
            if f is None:
                break
            # it occupies the wire from its arrival on the host bus (the kernel's receive time)
            pend.append((self._occupy(f[2], self.wire_ns(f[0], f[1])), f))
        if pend and self._clock() >= pend[0][0]:
            end, f = pend.popleft()
            return f[0], f[1], end
        return None

    def wait(self, timeout_s: float) -> bool:
        """True at once while frames are on the modelled wire (the loop polls them out), else
        the bus's own wait."""
        return bool(self.pending) or self._io.wait(timeout_s)

    def stats(self, wall_ns: int | None = None) -> dict:
        return {"wire": self.wire.spec, "frames": self.frames, "dropped": self.dropped, "tx_queue": self.tx_queue,
                "busy_ms": self.busy_ns / 1e6,
                "load": (self.busy_ns / wall_ns) if wall_ns else None, "max_queue_wait_us": self.max_wait_ns / 1e3,
                "still_on_wire": len(self.pending)}
