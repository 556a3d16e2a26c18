"""Telemetry hooks for the two-process runner (``rt_plant.emulator``, ``rt_controller.node``).

Both nodes take ``publisher_factory(rec, meta) -> hook``; the node calls
``hook(k)`` once per period **after** the period's command was sent/applied and
sample ``k`` is complete in ``rec`` (their "TELEMETRY HOOK" line, cost recorded
in ``rec.pub_ns``), and ``hook.close()`` at the end.  These hooks make that call
almost free: ``hook(k)`` only compares ``k`` with the end of the current block;
every ``block`` samples it builds the block from the node's preallocated record
arrays with numpy (vectorised: quantisation, PES, lateness, cumulative misses)
and hands it to :class:`telemetry.Publisher` (one zenoh message per group).

Usage (in the node's main, where the scenario and the zenoh options are known)::

    from telemetry.hooks import plant_hook_factory, controller_hook_factory
    opts.publisher_factory = plant_hook_factory(rig="rig0", scenario=scn,
                                                session_kwargs=session_kwargs_from_args(args))
    # controller:
    opts.publisher_factory = controller_hook_factory(rig="rig0", scenario=scn, controller="idcarc",
                                                     session_kwargs=session_kwargs_from_args(args))

After the run, ``hook.stats()`` (also ``hook.summary_line()``) gives the
telemetry figures for the run summary; the per-call cost inside the loop is the
node's own ``pub_ns`` column.
"""
from __future__ import annotations

import abc
import math
from pathlib import Path

import numpy as np

from . import layout
from .publisher import Publisher, default_block


def _meta(scn, extra: dict | None) -> dict:
    m = {"scenario": scn.name, "rate_hz": scn.rate_hz, "duration_s": scn.duration_s, "plant": scn.plant.name,
         "track_pitch_m": scn.plant.track_pitch_m, "samples_per_rev": scn.rate_hz / scn.plant.spindle_hz,
         "seed": scn.seed}
    m.update(extra or {})
    return m


class _BlockHook(abc.ABC):
    """``hook(k)``: O(1); every ``block`` samples ``_emit(k0, k1)`` publishes samples k0..k1-1.

    Abstract: :class:`PlantHook` and :class:`ControllerHook` say how a block is built."""

    def __init__(self, session, own_session: bool, pub: Publisher):
        self.session, self._own, self.pub = session, own_session, pub
        self.block = pub.block
        self.k0 = 0                  # first sample not yet published
        self.next_end = self.block
        self.last = -1
        self.closed = False

    def __call__(self, k: int) -> None:
        self.last = k
        if k + 1 >= self.next_end:
            self._emit(self.k0, k + 1)
            self.k0 = k + 1
            self.next_end = k + 1 + self.block

    def pump(self, upto: int) -> None:
        """Publish every complete block of the samples below ``upto`` (the sidecar's poll,
        :mod:`telemetry.sidecar`; not mixed with ``hook(k)``): one vectorised build for all
        of them, then one message per block and group."""
        k1 = self.k0 + (upto - self.k0) // self.block * self.block
        if k1 > self.k0:
            self._emit(self.k0, k1)
            self.k0 = k1
        if upto - 1 > self.last:
            self.last = upto - 1

    @abc.abstractmethod
    def _emit(self, k0: int, k1: int) -> None:
        """Build samples k0..k1-1 from the node's records and publish them."""

    def close(self, meta: dict | None = None) -> None:
        if self.closed:
            return
        self.closed = True
        if self.last + 1 > self.k0:
            self._emit(self.k0, self.last + 1)
            self.k0 = self.last + 1
        self.pub.close(meta)
        if self._own and self.session is not None:
            from .zenoh_session import close_session
            close_session(self.session)      # let zenoh send the last blocks and the end markers

    def stats(self) -> dict:
        return self.pub.stats()

    def summary_line(self) -> str:
        return self.pub.summary_line()


def _open(session, session_kwargs):
    if session is not None:
        return session, False
    from .zenoh_session import open_session
    return open_session(**(session_kwargs or {})), True


class PlantHook(_BlockHook):
    """Publishes ``plant`` and ``timing`` from ``rt_plant.emulator.PlantRecords``."""

    def __init__(self, rec, node_meta: dict, *, session, own_session, rig, scenario, block, meta, wait_s,
                 block_when_full: bool = False):
        self.rec = rec
        pub = Publisher(session, rig, "plant", {"plant": None, "timing": None}, block=block,
                        period=scenario.dt, meta=_meta(scenario, meta), wait_s=wait_s, block_when_full=block_when_full)
        super().__init__(session, own_session, pub)
        self.w_plant, self.w_timing = pub.writer("plant"), pub.writer("timing")
        self.misses = 0.0
        self._out_p = np.empty((self.block, self.w_plant.n_channels))
        self._out_t = np.empty((self.block, self.w_timing.n_channels))

    def _emit(self, k0: int, k1: int) -> None:
        from rt_controller.simulate import quantize_position_array

        r, n, s = self.rec, k1 - k0, slice(k0, k1)
        P = self._out_p[:n] if n <= self.block else np.empty((n, self.w_plant.n_channels))
        y_m = quantize_position_array(r.y_m_raw[s])
        P[:, 0] = r.y[s]
        P[:, 1] = y_m
        P[:, 2] = r.target[s] - y_m
        P[:, 3] = r.rro[s]
        P[:, 4] = r.nrro[s]
        P[:, 5] = r.f_d[s]
        P[:, 6] = r.y_d[s]
        P[:, 7] = r.target[s]
        P[:, 8] = r.u[s]
        P[:, 9] = r.safe[s]
        self.w_plant.record_array(k0, P)
        T = self._out_t[:n] if n <= self.block else np.empty((n, self.w_timing.n_channels))
        tick, grid, arr, done = r.tick_ns[s], r.grid_ns[s], r.arrival_ns[s], r.done_ns[s]
        T[:, 0] = np.where((tick >= 0) & (grid >= 0), (tick - grid) * 1e-9, math.nan)
        T[:, 1] = np.where((arr >= 0) & (tick >= 0), (arr - tick) * 1e-9, math.nan)
        T[:, 2] = np.where((done >= 0) & (tick >= 0), (done - tick) * 1e-9, math.nan)
        T[:, 3] = self.misses + np.cumsum(np.asarray(r.miss[s]) > 0)
        self.misses = float(T[n - 1, 3])
        T[:, 4] = r.rejected[s]
        self.w_timing.record_array(k0, T)


class ControllerHook(_BlockHook):
    """Publishes ``controller`` and ``timing`` from ``rt_controller.node.ControllerRecords``.

    ``e`` is the received position minus the reference (precomputed from the
    scenario's trajectory at construction).  Timing: ``compute_time`` = encode -
    receive; ``tick_lateness``, ``round_trip`` and ``deadline_misses`` are the
    plant's to measure (NaN here)."""

    def __init__(self, rec, node_meta: dict, *, session, own_session, rig, scenario, block, meta, wait_s,
                 block_when_full: bool = False):
        self.rec = rec
        m = dict(meta or {})
        if node_meta.get("controller"):
            m.setdefault("controller", node_meta["controller"])
        pub = Publisher(session, rig, "controller", {"controller": None, "timing": None}, block=block,
                        period=scenario.dt, meta=_meta(scenario, m), wait_s=wait_s, block_when_full=block_when_full)
        super().__init__(session, own_session, pub)
        self.w_ctrl, self.w_timing = pub.writer("controller"), pub.writer("timing")
        traj, dt, n = scenario.trajectory(), scenario.dt, rec.n
        self.y_d = np.array([traj.at(k * dt)[0] for k in range(n)])
        self.node_meta = node_meta
        self.rejected = 0.0

    def _emit(self, k0: int, k1: int) -> None:
        r, n, s = self.rec, k1 - k0, slice(k0, k1)
        C = np.empty((n, self.w_ctrl.n_channels))
        C[:, 0] = r.u[s]
        C[:, 1] = r.theta0[s]
        C[:, 2] = r.theta1[s]
        C[:, 3] = r.theta2[s]
        C[:, 4] = r.theta3[s]
        C[:, 5] = r.p[s]
        C[:, 6] = r.y_m[s] - self.y_d[s]
        C[:, 7] = np.where(r.mode[s] >= 0, r.mode[s], math.nan)
        self.w_ctrl.record_array(k0, C)
        T = np.full((n, self.w_timing.n_channels), math.nan)
        rx, enc = r.rx_ns[s], r.enc_ns[s]
        T[:, 2] = np.where((rx >= 0) & (enc >= 0), (enc - rx) * 1e-9, math.nan)
        T[:, 4] = np.maximum.accumulate(np.maximum(r.rejected[s], self.rejected))   # unseen rows: 0
        self.rejected = float(T[n - 1, 4]) if n else self.rejected
        self.w_timing.record_array(k0, T)

    def close(self, meta: dict | None = None) -> None:
        m = dict(meta or {})
        if "clamps" in self.node_meta:
            m.setdefault("clamps", self.node_meta["clamps"])
        super().close(m)


def _factory(cls, *, rig, scenario, session=None, session_kwargs=None, block=None, meta=None, wait_s=2.0):
    layout.check_name("rig", rig)

    def factory(rec, node_meta):
        sess, own = _open(session, session_kwargs)
        return cls(rec, node_meta, session=sess, own_session=own, rig=rig, scenario=scenario,
                   block=block or default_block(scenario.rate_hz), meta=meta, wait_s=wait_s)
    return factory


def plant_hook_factory(*, rig: str, scenario, session=None, session_kwargs: dict | None = None,
                       block: int | None = None, meta: dict | None = None, wait_s: float = 2.0):
    """``publisher_factory`` for ``rt_plant.emulator`` (see module doc).  ``session``: an
    open zenoh session, or ``None`` to open one with ``session_kwargs`` (closed by the hook)."""
    return _factory(PlantHook, rig=rig, scenario=scenario, session=session, session_kwargs=session_kwargs,
                    block=block, meta=meta, wait_s=wait_s)


def controller_hook_factory(*, rig: str, scenario, controller: str | None = None, session=None,
                            session_kwargs: dict | None = None, block: int | None = None,
                            meta: dict | None = None, wait_s: float = 2.0):
    """``publisher_factory`` for ``rt_controller.node`` (see module doc)."""
    m = dict(meta or {})
    if controller:
        m["controller"] = controller
    return _factory(ControllerHook, rig=rig, scenario=scenario, session=session, session_kwargs=session_kwargs,
                    block=block, meta=m, wait_s=wait_s)


# ---------------------------------------------------------------- the node mains' --telemetry
class _Affinity:
    """Temporarily widen the calling thread's CPU affinity (the threads zenoh starts while
    the session opens inherit it; the servo loop's own thread gets its pinning back)."""

    def __init__(self, cpus):
        self.cpus, self.saved = cpus, None

    def __enter__(self):
        import os
        if self.cpus:
            try:
                self.saved = os.sched_getaffinity(0)
                os.sched_setaffinity(0, self.cpus)
            except (OSError, AttributeError):
                self.saved = None
        return self

    def __exit__(self, *exc):
        import os
        if self.saved is not None:
            os.sched_setaffinity(0, self.saved)


def node_factory(node: str, *, rig: str, scenario, session_kwargs: dict | None, controller: str | None = None,
                 block: int | None = None, meta: dict | None = None, wait_s: float = 2.0, cpus=None):
    """The ``publisher_factory`` the node mains install with ``--telemetry``: the hook of
    :func:`plant_hook_factory` / :func:`controller_hook_factory` (session opened from
    ``session_kwargs`` with the calling thread's affinity widened to ``cpus``), whose
    ``close()`` also stores ``hook.stats()`` plus ``rig``, ``matched`` (a subscriber was
    there before the start) and ``setup_s`` in the node's ``meta["telemetry"]``, which
    the node saves with its records (the launcher's run summary reads it)."""
    import time

    if node == "plant":
        base = plant_hook_factory(rig=rig, scenario=scenario, session_kwargs=session_kwargs, block=block,
                                  meta=meta, wait_s=wait_s)
    elif node == "controller":
        base = controller_hook_factory(rig=rig, scenario=scenario, controller=controller,
                                       session_kwargs=session_kwargs, block=block, meta=meta, wait_s=wait_s)
    else:
        raise ValueError(f"node {node!r}: plant or controller")

    def factory(rec, node_meta):
        t0 = time.monotonic()
        with _Affinity(cpus):
            hook = base(rec, node_meta)
        info = {"rig": rig, "matched": hook.pub.matched, "setup_s": time.monotonic() - t0,
                "session": {k: session_kwargs.get(k) for k in ("mode", "listen", "connect", "port")}
                if session_kwargs else None}
        node_meta["telemetry"] = {**info, "status": "open"}
        inner_close = hook.close

        def close(meta: dict | None = None) -> None:
            inner_close(meta)
            node_meta["telemetry"] = {**hook.stats(), **info, "status": "closed"}

        hook.close = close
        return hook
    return factory


def sources(scenario: str, plant: str | None) -> dict:
    """``scenario_source`` / ``plant_source`` for the recording's metadata: absolute paths
    of the TOML files the run loaded, so that ``hdd-hil review`` reloads exactly them
    (a scenario's name alone is wrong after ``--plant FILE`` or for a scenario given as a
    relative path)."""
    from rt_controller.scenario import resolve_scenario_path
    from rt_plant.spec import resolve_plant_path

    m = {"scenario_source": str(Path(resolve_scenario_path(scenario)).resolve())}
    if plant:
        m["plant_source"] = str(Path(resolve_plant_path(plant)).resolve())
    return m
