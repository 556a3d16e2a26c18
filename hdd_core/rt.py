"""Process-level real-time helpers for the plant and controller process mains.

The style is cyclictest's: the loop itself does the minimum (read the clock,
store an int in a preallocated buffer), every statistic is computed afterwards.

The project's clock
-------------------
Every timestamp of the project is ``CLOCK_MONOTONIC`` in integer nanoseconds,
read with :data:`clock_ns` (= :func:`time.monotonic_ns`).  On Linux
``time.perf_counter_ns`` reads the same clock, but only ``monotonic_ns`` is
*documented* to be ``CLOCK_MONOTONIC``, and cyclictest's default clock is also
``CLOCK_MONOTONIC``, so figures from both are comparable.  One read costs about
50 ns from Python on the development machine.

Scheduling policy (docs/realtime.md, "Waiting"; docs/decisions.md D28)
------------------------------------------------------------------------
The servo loops run **under SCHED_FIFO by default where the system permits it**
(root, CAP_SYS_NICE, or an RLIMIT_RTPRIO at least the loop's priority:
:func:`rt_permission`), and **wait instead of spinning**: each wait sleeps
(``clock_nanosleep`` to an absolute CLOCK_MONOTONIC deadline, through
``time.sleep``) until ``spin_ns`` before the expected event, then polls for the
rest.  Under SCHED_FIFO nothing at normal priority (a CPU hog, the launcher, the
recorder, the telemetry sidecars) can preempt the loop, and because the loop sleeps
most of each period it stays far below ``sched_rt_runtime_us`` (950000 here: a
SCHED_FIFO task that never sleeps is throttled for 50 ms of every second).  Each
loop measures its own CPU duty (:func:`thread_cpu_ns` over the loop's wall time)
and reports it.  ``--no-rt`` keeps the loops at SCHED_OTHER.

The old way, ``Waiter(hold_fifo=False)`` (``--wait spin`` on the nodes): sleep
under SCHED_FIFO, then switch back to SCHED_OTHER and spin on the clock until the
deadline (two ``sched_setscheduler`` calls per wait, about 1.4 us together here).
A loop that spins at SCHED_OTHER is preempted by any CPU hog at nice 0 for a whole
scheduler slice (holds of 70-80 periods at 19.9 kHz, measured 2026-12-18).

Timer slack: a SCHED_OTHER thread's sleeps are rounded up by its timer slack
(50 us by default on Linux).  :class:`Waiter` sets the calling thread's slack
to 1 ns by default (``prctl(PR_SET_TIMERSLACK)``; SCHED_FIFO threads have no
slack anyway).

Kernel receive times are CLOCK_REALTIME (SO_TIMESTAMPNS); :class:`RealtimeOffset`
maps them onto CLOCK_MONOTONIC with an offset read at start and refreshed by the
loops outside their time-critical part.
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import math
import os
import time
from typing import Iterator

import numpy as np

from .errors import UserError

#: The project's clock: CLOCK_MONOTONIC, integer nanoseconds.
clock_ns = time.monotonic_ns

_libc = None


def _get_libc():
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return _libc


# ---------------------------------------------------------------- affinity


def pin_to_core(core: int | None) -> str:
    """Pin the calling process to one CPU core; return a short description.

    ``None`` leaves the affinity alone.  With only one core online nothing is
    done (pinning both processes to the same core would only hurt) and the
    returned text says so.  A core that does not exist, or that this process
    may not use (cgroup cpuset), raises :class:`UserError` naming the cores
    that are allowed.
    """
    if core is None:
        return "not pinned (no core given)"
    ncpu = os.cpu_count() or 1
    allowed = sorted(os.sched_getaffinity(0))
    if not isinstance(core, int) or isinstance(core, bool):
        raise UserError(f"core {core!r}: expected an integer core number")
    if ncpu <= 1:
        return f"not pinned: only one core online (asked for core {core})"
    if core < 0 or core >= ncpu:
        raise UserError(
            f"core {core}: no such core; this machine has cores 0-{ncpu - 1}"
            f" (this process may run on {_cpu_list(allowed)})")
    try:
        os.sched_setaffinity(0, {core})
    except OSError as exc:
        raise UserError(
            f"core {core}: cannot pin to it ({exc.strerror}); this process may run"
            f" on {_cpu_list(allowed)}") from None
    return f"pinned to core {core} of {ncpu}"


def _cpu_list(cores: list[int]) -> str:
    return ",".join(str(c) for c in cores) if cores else "no core"


# ---------------------------------------------------------------- scheduling


def try_sched_fifo(priority: int = 80) -> tuple[bool, str]:
    """Switch the calling thread to SCHED_FIFO at ``priority``.

    Returns ``(True, message)`` on success, ``(False, reason)`` when the
    system refuses (no privilege, no RT budget in this cgroup, ...).  A
    priority outside the system's range raises :class:`UserError`.
    Never busy-wait after this returns True: go back with :func:`sched_other`.
    """
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not isinstance(priority, int) or not lo <= priority <= hi:
        raise UserError(f"SCHED_FIFO priority {priority!r}: expected an integer in {lo}..{hi}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return False, f"SCHED_FIFO {priority} refused: {exc.strerror} (running at SCHED_OTHER)"
    return True, f"SCHED_FIFO {priority}" + _rt_runtime_note()


def sched_other() -> None:
    """Return the calling thread to SCHED_OTHER (always allowed)."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


CAP_SYS_NICE = 23


def _cap_sys_nice() -> bool:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> CAP_SYS_NICE & 1)
    except (OSError, ValueError, IndexError):
        pass
    return False


def rt_permission(priority: int = 80) -> tuple[bool, str]:
    """Whether this process may ask for SCHED_FIFO ``priority``, and why: root,
    CAP_SYS_NICE, or a soft RLIMIT_RTPRIO of at least ``priority``.  Permission is not
    a grant (a cgroup with no RT budget still refuses: :func:`try_sched_fifo` says)."""
    import resource

    if os.geteuid() == 0:
        return True, "root"
    if _cap_sys_nice():
        return True, "CAP_SYS_NICE"
    try:
        soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    except (OSError, ValueError, AttributeError):
        soft = 0
    if soft == resource.RLIM_INFINITY or soft >= priority:
        return True, f"RLIMIT_RTPRIO {'unlimited' if soft == resource.RLIM_INFINITY else soft}"
    return False, (f"not root, no CAP_SYS_NICE, RLIMIT_RTPRIO {soft} < {priority} "
                   "(ulimit -r, or setcap cap_sys_nice+ep on the interpreter)")


#: the loops' real-time policy: ``auto`` (SCHED_FIFO where permitted, the default),
#: ``on`` (``--rt``: asked for; a warning when refused), ``off`` (``--no-rt``)
RT_POLICIES = ("auto", "on", "off")


def resolve_rt(policy: str, priority: int = 80) -> tuple[bool, str]:
    """``(try_fifo, why)`` for a policy of :data:`RT_POLICIES`: whether the loop should ask
    for SCHED_FIFO, and the reason in words (for the node's status line and the JSON)."""
    if policy not in RT_POLICIES:
        raise UserError(f"real-time policy {policy!r}: expected one of {', '.join(RT_POLICIES)}")
    if policy == "off":
        return False, "SCHED_OTHER (--no-rt)"
    ok, why = rt_permission(priority)
    if not ok:
        return False, f"SCHED_OTHER: SCHED_FIFO not permitted ({why})"
    return True, why


def thread_cpu_ns() -> int:
    """CPU time of the calling thread, ns (user + system): a loop's duty is its CPU time
    over its wall time."""
    return time.thread_time_ns()


class RealtimeOffset:
    """CLOCK_REALTIME - CLOCK_MONOTONIC in ns, to map kernel receive times (SO_TIMESTAMPNS:
    CLOCK_REALTIME) onto the project's clock.  ``value`` is read in the loops (one attribute);
    :meth:`refresh` re-reads it (outside the time-critical part: NTP slews CLOCK_REALTIME by up to
    500 ppm) and counts a jump of more than ``step_ns`` (the wall clock was set) in ``steps``."""

    __slots__ = ("value", "steps", "step_ns")

    def __init__(self, step_ns: int = 100_000):
        self.step_ns = int(step_ns)
        self.steps = 0
        self.value = self._read()

    @staticmethod
    def _read() -> int:
        # the monotonic read between two realtime reads: the offset to within half their gap
        a = time.clock_gettime_ns(time.CLOCK_REALTIME)
        m = time.monotonic_ns()
        b = time.clock_gettime_ns(time.CLOCK_REALTIME)
        return (a + b) // 2 - m

    def refresh(self) -> int:
        v = self._read()
        if abs(v - self.value) > self.step_ns:
            self.steps += 1
        self.value = v
        return v


def _rt_runtime_note() -> str:
    try:
        with open("/proc/sys/kernel/sched_rt_runtime_us") as f:
            runtime = int(f.read().strip())
    except (OSError, ValueError):
        return ""
    if runtime < 0:
        return " (no RT throttling)"
    return f" (RT throttling: {runtime} us of every second; never spin under FIFO)"


def set_timer_slack_ns(ns: int) -> bool:
    """Set the calling thread's timer slack (``prctl(PR_SET_TIMERSLACK)``).

    ``ns=0`` restores the thread's default.  Returns False where prctl is
    unavailable.
    """
    PR_SET_TIMERSLACK = 29
    try:
        return _get_libc().prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(int(ns)), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


#: Environment variable a launcher sets to its pid: a child started by it that finds another
#: parent (the launcher died before the child armed :func:`die_with_parent`) exits at once.
PARENT_ENV = "HDD_HIL_PARENT_PID"


def die_with_parent(sig: int = 15) -> bool:
    """Ask the kernel to send ``sig`` (default SIGTERM) to this process when the thread that
    started it exits (``prctl(PR_SET_PDEATHSIG)``): a node, sidecar or recorder never
    outlives its launcher.  Armed only in a child the project started (:data:`PARENT_ENV`
    set, :func:`child_env`); if that parent is already gone, ``sig`` is raised at once.
    Returns False where prctl is unavailable or nothing was armed."""
    PR_SET_PDEATHSIG = 1
    if not os.environ.get(PARENT_ENV):
        return False
    try:
        ok = _get_libc().prctl(PR_SET_PDEATHSIG, ctypes.c_ulong(int(sig)), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False
    want = os.environ.get(PARENT_ENV)
    if ok and want and want.isdigit() and os.getppid() != int(want):
        os.kill(os.getpid(), sig)
    return ok


def child_env(**extra: str) -> dict[str, str]:
    """The environment for a child process this one starts (and that calls
    :func:`die_with_parent`): this environment, :data:`PARENT_ENV` = this pid, ``extra``."""
    return {**os.environ, PARENT_ENV: str(os.getpid()), **extra}


def get_timer_slack_ns() -> int | None:
    PR_GET_TIMERSLACK = 30
    try:
        r = _get_libc().prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    except (OSError, AttributeError):
        return None
    return r if r >= 0 else None


# ---------------------------------------------------------------- waiting


class Waiter:
    """Wait until an absolute CLOCK_MONOTONIC deadline in ns: sleep, then spin.

    ``wait_until(deadline_ns)`` sleeps until ``deadline_ns - spin_ns`` and
    then spins on :data:`clock_ns` until the deadline.  It never returns
    before the deadline and returns the clock value it read last (so
    ``returned - deadline`` is the lateness).  A deadline already within the
    spin window is spun for; one already past returns at once (counted in
    :attr:`late_on_entry`).  ``sleep_until(t)`` only sleeps (no spin), when ``t`` is
    ahead; the loops poll the bus themselves after it.

    ``rt=True`` asks for SCHED_FIFO ``priority`` (checked at construction; when the
    system refuses, the waiter runs without it: :attr:`rt`, :attr:`rt_message`).
    ``hold_fifo=True`` (the loops' default since D28): the thread holds SCHED_FIFO from
    :meth:`enter` to :meth:`leave` and sleeps *and* spins under it, so keep ``spin_ns``
    well below the period (the loop must sleep most of it: RT throttling).
    ``hold_fifo=False`` (``--wait spin``): sleep under SCHED_FIFO, spin at SCHED_OTHER
    (two syscalls per wait, about 1.4 us together here).  With ``spin_ns=0`` it never
    spins.  Both modes enter SCHED_FIFO with SCHED_RESET_ON_FORK: a process forked from
    the loop does not inherit it.

    Make the waiter in the thread that waits (timer slack and policy are per thread).
    The per-call path allocates nothing but ints and one float.
    """

    __slots__ = ("spin_ns", "rt", "rt_message", "priority", "late_on_entry", "hold_fifo", "held",
                 "sleep_share", "_fifo", "_other", "_policy")

    def __init__(self, spin_ns: int = 200_000, rt: bool = False, priority: int = 80,
                 timer_slack_ns: int | None = 1, hold_fifo: bool = False, sleep_share: float = 0.25):
        if spin_ns < 0:
            raise UserError(f"spin_ns {spin_ns}: must be >= 0")
        if not 0.0 <= sleep_share < 1.0:
            raise UserError(f"sleep share {sleep_share!r}: expected 0 <= share < 1")
        self.spin_ns = int(spin_ns)
        self.sleep_share = float(sleep_share)
        self.priority = priority
        self.late_on_entry = 0
        self.hold_fifo = bool(hold_fifo)
        self.held = False
        self._fifo = os.sched_param(priority)
        self._other = os.sched_param(0)
        self._policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        if timer_slack_ns is not None:
            set_timer_slack_ns(timer_slack_ns)
        self.rt = False
        self.rt_message = "SCHED_OTHER (rt not asked)"
        if rt:
            ok, msg = try_sched_fifo(priority)
            if ok:
                sched_other()
            self.rt, self.rt_message = ok, msg

    #: the share of every period a loop holding SCHED_FIFO sleeps whatever else happens: with
    #: sched_rt_runtime_us at 950000 a FIFO task must leave the core 5 % of the time or be
    #: throttled for up to 50 ms at once (measured: holds of 1400 periods at 19.9 kHz)
    MIN_SLEEP_SHARE = 0.1

    def idle_ns(self, period_ns: float) -> tuple[int, int]:
        """``(sleep, at_least)``: how long a loop sleeps in each period of ``period_ns`` when it can (its
        :attr:`sleep_share`), and at least (:attr:`MIN_SLEEP_SHARE`, when it holds SCHED_FIFO); a loop
        that spins (``hold_fifo`` False) sleeps only what its spin window leaves."""
        if not self.hold_fifo:
            return 1 << 62, 0
        return int(self.sleep_share * period_ns), int(self.MIN_SLEEP_SHARE * period_ns)

    def enter(self) -> None:
        """Hold SCHED_FIFO from now on (``hold_fifo`` and ``rt``; else nothing)."""
        if self.rt and self.hold_fifo and not self.held:
            os.sched_setscheduler(0, self._policy, self._fifo)
            self.held = True

    def leave(self) -> None:
        """Back to SCHED_OTHER (after the loop: writing the records must not hold the core)."""
        if self.held:
            os.sched_setscheduler(0, os.SCHED_OTHER, self._other)
            self.held = False

    def sleep_until(self, t_ns: int) -> None:
        """Sleep until ``t_ns`` if it is ahead (under the policy the waiter holds)."""
        left = t_ns - clock_ns()
        if left <= 0:
            return
        if self.rt and not self.held:
            os.sched_setscheduler(0, self._policy, self._fifo)
            try:
                left = t_ns - clock_ns()
                if left > 0:
                    time.sleep(left * 1e-9)
            finally:
                os.sched_setscheduler(0, os.SCHED_OTHER, self._other)
        else:
            # time.sleep uses clock_nanosleep(CLOCK_MONOTONIC) on an absolute deadline on 3.11+
            time.sleep(left * 1e-9)

    def wait_until(self, deadline_ns: int) -> int:
        clock = clock_ns
        now = clock()
        if now >= deadline_ns:
            self.late_on_entry += 1
            return now
        wake = deadline_ns - self.spin_ns
        if now < wake:
            self.sleep_until(wake)
            now = clock()
        while now < deadline_ns:
            now = clock()
        return now


# ---------------------------------------------------------------- gc, memory


@contextlib.contextmanager
def gc_frozen() -> Iterator[None]:
    """Collect, freeze the surviving objects and disable the collector.

    On exit the collector is enabled again if it was, and the objects are
    unfrozen if this context froze them (when an outer freeze was already in
    place it is left for its owner to undo).
    """
    was_enabled = gc.isenabled()
    was_frozen = gc.get_freeze_count() > 0
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        if not was_frozen:
            gc.unfreeze()
        if was_enabled:
            gc.enable()


def lock_memory() -> str:
    """Best effort ``mlockall(MCL_CURRENT | MCL_FUTURE)``; returns what happened."""
    MCL_CURRENT, MCL_FUTURE = 1, 2
    try:
        libc = _get_libc()
    except OSError as exc:
        return f"memory not locked: no libc ({exc})"
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
        return "memory locked (mlockall current+future)"
    err = ctypes.get_errno()
    return f"memory not locked: mlockall failed ({os.strerror(err)})"


def unlock_memory() -> str:
    try:
        ok = _get_libc().munlockall() == 0
    except OSError as exc:
        return f"munlockall unavailable ({exc})"
    return "memory unlocked" if ok else f"munlockall failed ({os.strerror(ctypes.get_errno())})"


# ---------------------------------------------------------------- statistics

_UNIT_TO_US = {"ns": 1e-3, "us": 1.0, "ms": 1e3, "s": 1e6}


def summarize_us(values, unit: str = "ns") -> dict[str, float]:
    """``{"p50", "p99", "p999", "max", "n"}`` of ``values`` in microseconds.

    ``unit`` is the unit of ``values`` ("ns" by default: the project's clock
    unit; "us", "ms", "s" accepted).  NaN entries are ignored (``n`` counts
    the others).  Percentiles use numpy's default "linear" interpolation
    (Hyndman & Fan type 7: the value at rank ``q*(n-1)``, interpolated
    between neighbours).  With no finite value every figure is NaN and n 0.
    """
    try:
        scale = _UNIT_TO_US[unit]
    except KeyError:
        raise UserError(f"unit {unit!r}: expected one of {', '.join(_UNIT_TO_US)}") from None
    a = np.asarray(values, dtype=np.float64).ravel()
    a = a[~np.isnan(a)]
    if a.size == 0:
        nan = math.nan
        return {"p50": nan, "p99": nan, "p999": nan, "max": nan, "n": 0}
    p50, p99, p999 = np.percentile(a, [50.0, 99.0, 99.9])
    return {"p50": float(p50) * scale, "p99": float(p99) * scale,
            "p999": float(p999) * scale, "max": float(a.max()) * scale, "n": int(a.size)}


class Percentiles:
    """A preallocated int64 recorder of nanosecond values, summarized afterwards.

    ``record(v)`` stores one value (no allocation; beyond capacity values are
    counted in :attr:`dropped`, not stored).  ``summarize_us()`` returns
    :func:`summarize_us` of what was stored.
    """

    __slots__ = ("buf", "n", "dropped", "_cap")

    def __init__(self, capacity: int):
        self.buf = np.zeros(int(capacity), dtype=np.int64)
        self._cap = int(capacity)
        self.n = 0
        self.dropped = 0

    def record(self, value_ns: int) -> None:
        n = self.n
        if n < self._cap:
            self.buf[n] = value_ns
            self.n = n + 1
        else:
            self.dropped += 1

    def values(self) -> np.ndarray:
        return self.buf[: self.n]

    def summarize_us(self) -> dict[str, float]:
        return summarize_us(self.values(), unit="ns")
