"""The skeleton of a servo node: what the plant emulator and the controller share.

python-can's ``BusABC`` is the model: the base class owns the frame of the thing (here the
whole life of a node process, from the bus opened to the records saved) and a node fills
in its part.  :class:`ServoNode.run` is that frame::

    open the bus, pin, make the waiter    (bridge.rtnode.open_node)
    the telemetry publisher               (opts.publisher_factory)
    warm-up, then _before_start()         (first calls are slow; the plant resets here)
    in gc_frozen():
        READY heartbeats until START      (bridge.rtnode.wait_for_start)
        _run_loop(): SCHED_FIFO held, memory locked, the CPU duty measured around _loop()
        _after_loop(reason)               (the plant drains and says STOPPED; the controller
                                           says STOPPED or FAULT)
    whatever happened: signals quiet, the publisher closed, the records saved, FAULT on
    the bus when it failed, the bus shut down, one status line

A node implements ``_loop(first) -> reason | None`` (the servo loop itself: recv, step and
send stay written out inline there, the hot loop is not a call chain), ``_warm_up()``, and
may override ``_before_start``, ``_after_loop``, ``_end_meta`` and ``_done_line``.
:meth:`ServoNode.loop_failed` is the loops' shared exception tail, :meth:`ServoNode.beat`
their heartbeat payload.  :class:`Records` is the shared form of their per-sample columns.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from hdd_core.rt import clock_ns, gc_frozen, lock_memory, thread_cpu_ns

from . import codec, rtnode
from .rtnode import NodeFailure, filled, say


class Records:
    """Per-sample columns of a node, preallocated (every page touched), index k.

    A subclass names its columns: ``INT_COLUMNS`` (int64; -1 = never happened unless listed in
    ``ZERO_COLUMNS``, which start at 0), ``FLOAT_COLUMNS`` (float64, NaN), ``FLAG_COLUMNS``
    (uint8, 0)."""

    INT_COLUMNS: tuple[str, ...] = ()
    FLOAT_COLUMNS: tuple[str, ...] = ()
    FLAG_COLUMNS: tuple[str, ...] = ()
    ZERO_COLUMNS: tuple[str, ...] = ()

    @classmethod
    def fill_values(cls) -> dict:
        """What a row the node never reached holds, per column."""
        return {**{c: 0 if c in cls.ZERO_COLUMNS else -1 for c in cls.INT_COLUMNS},
                **{c: math.nan for c in cls.FLOAT_COLUMNS}, **{c: 0 for c in cls.FLAG_COLUMNS}}

    def __init__(self, n: int):
        self.n = n
        for name in self.INT_COLUMNS:
            setattr(self, name, filled(n, np.int64, 0 if name in self.ZERO_COLUMNS else -1))
        for name in self.FLOAT_COLUMNS:
            setattr(self, name, filled(n, np.float64, math.nan))
        for name in self.FLAG_COLUMNS:
            setattr(self, name, filled(n, np.uint8, 0))

    @property
    def columns(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in self.INT_COLUMNS + self.FLOAT_COLUMNS + self.FLAG_COLUMNS}


class ServoNode(ABC):
    """The run template of a node process (module doc).  Subclasses set :attr:`NODE`,
    :attr:`NODE_ID`, :attr:`CONSUMES`, build ``self.rec``, ``self.counts`` and ``self.meta``
    and call ``super().__init__(opts)`` first."""

    NODE = ""
    NODE_ID = 0
    CONSUMES: frozenset[int] = frozenset()

    def __init__(self, opts: rtnode.NodeOptions):
        self.opts = opts
        self.t_boot = clock_ns()
        self.rej = rtnode.new_rejected()
        self.codec = codec.ServoCodec(opts.data_id)
        self.bus = None
        self.publisher = None
        self.waiter = None
        self.counts: dict = {}
        self.meta: dict = {}

    # ------------------------------------------------------------------ the frame
    def run(self) -> int:
        """Run the node (module doc); returns the exit status (0, or 3 with ``meta["reason"]``)."""
        o = self.opts
        status = rtnode.EXIT_FAILED
        try:
            self.bus, choice, self.waiter = rtnode.open_node(self.NODE, o, self.meta)
            say(self.NODE, f"{choice.spec}; {self.meta['core']}; {self.meta['rt']}; {self._start_line()}")
            if o.publisher_factory is not None:
                self.publisher = o.publisher_factory(self.rec, self.meta)
            self._warm_up()
            self._before_start()
            w = self.waiter
            if w.rt and w.hold_fifo and self._holds_fifo():
                # before READY: mlockall faults in every mapped page (tens of ms with numba and
                # numpy loaded), which after START would keep the loop from its first samples
                self.meta["memory"] = lock_memory()
            with gc_frozen():
                first = rtnode.wait_for_start(self.bus, self.NODE, self.NODE_ID, cdc=self.codec, rt=self.waiter.rt,
                                              t_boot_ns=self.t_boot, timeout_s=o.ready_timeout_s, counts=self.counts,
                                              rej=self.rej, consumes=self.CONSUMES,
                                              autostart_peer=self._autostart_peer(), seed=self._seed())
                self.meta["status"] = "running"
                reason = self._run_loop(first)
                self._after_loop(reason)
            if reason:
                raise NodeFailure(reason)
            self.meta["status"] = "done"
            status = rtnode.EXIT_OK
        except (NodeFailure, rtnode.Interrupted) as exc:
            self.meta["status"] = "failed"
            self.meta["reason"] = str(exc)
        finally:
            rtnode.quiet_signals()           # a signal now would cut the records short
            self._before_save()
            try:
                if self.publisher is not None:
                    rtnode.close_publisher(self.publisher, {"rejected": rtnode.rejected_dict(self.rej),
                                                            "status": self.meta["status"],
                                                            "reason": self.meta["reason"], **self._end_meta()})
            finally:
                self.counts["bus_rx_drops"] = rtnode.bus_rx_drops(self.bus)
                self.counts["bad"] = rtnode.bad_count(self.rej)
                self.counts["rejected"] = rtnode.rejected_dict(self.rej)
                self._save()
                if self.bus is not None:
                    if status != rtnode.EXIT_OK:
                        rtnode.send_fault(self.bus, self.codec, self.NODE_ID, False, self._misses(), self.t_boot)
                    self.bus.shutdown()
        say(self.NODE, self._done_line() if status == rtnode.EXIT_OK else f"error: {self.meta['reason']}")
        return status

    def _run_loop(self, first):
        """``_loop(first)`` under the loop's policy: SCHED_FIFO held from here to the end of the
        loop (when granted; memory locked first), its CPU duty measured (thread CPU time over
        the loop's wall time: ``meta["cpu_duty"]``; a loop that never sleeps would be throttled)."""
        w = self.waiter
        if w.rt and w.hold_fifo and self._holds_fifo():
            w.enter()
        c0, t0 = thread_cpu_ns(), clock_ns()
        try:
            return self._loop(first)
        finally:
            c1, t1 = thread_cpu_ns(), clock_ns()
            w.leave()
            self.meta["cpu_duty"] = (c1 - c0) / (t1 - t0) if t1 > t0 else None
            self.meta["loop_cpu_s"] = (c1 - c0) / 1e9

    def _save(self) -> None:
        if self.opts.records:
            self.meta["counts"] = dict(self.counts)
            rtnode.save_records(self.opts.records, self.rec.columns, self.meta, rows=self._rows())

    # ------------------------------------------------------------------ shared by the loops
    def loop_failed(self, exc: BaseException, k: int, prep: str = "at") -> str:
        """The reason a loop ended on an exception at sample ``k``: SIGINT / SIGTERM
        (``stopped_by`` noted), or a value the codec cannot encode (non-finite)."""
        if isinstance(exc, rtnode.Interrupted):
            self.meta["stopped_by"] = str(exc).split()[-1]
            return f"{exc} {prep} sample {k}"
        return f"sample {k}: {exc}"

    def beat(self, state: int, misses: int = 0, safe_state: bool = False) -> bytes:
        """This node's heartbeat payload (its id: ``codec.heartbeat_id(NODE_ID)``)."""
        return rtnode.heartbeat_frame(self.codec, self.NODE_ID, state, self.waiter.rt, misses, self.t_boot,
                                      safe_state).data

    # ------------------------------------------------------------------ what a node fills in
    @abstractmethod
    def _loop(self, first) -> str | None:
        """The node's servo loop from ``first`` (what ``rtnode.wait_for_start`` returned: the
        first frame after START, if any) to its end: the reason it ended early, or None when it
        ran its course (recv, step and send inline)."""

    @abstractmethod
    def _warm_up(self) -> None:
        """Run the loop's paths once before the start on scratch objects (first calls are slow)."""

    def _before_start(self) -> None:
        pass

    def _holds_fifo(self) -> bool:
        """Whether this loop may hold SCHED_FIFO (it sleeps most of each period)."""
        return True

    def _after_loop(self, reason: str | None) -> None:
        pass

    def _before_save(self) -> None:
        pass

    def _end_meta(self) -> dict:
        return {}

    def _autostart_peer(self) -> int | None:
        return None

    def _seed(self) -> int:
        return 0

    def _misses(self) -> int:
        return 0

    def _rows(self) -> int:
        return 0

    def _start_line(self) -> str:
        return ""

    def _done_line(self) -> str:
        return "done"
