"""Plumbing shared by the two real-time node processes (``python -m rt_plant``,
``python -m rt_controller``): command-line options, the start handshake,
heartbeats, frame classification and the per-sample record files.

Nothing here runs inside a servo loop; the loops live in
:mod:`rt_plant.emulator` and :mod:`rt_controller.node`.  See docs/realtime.md.

Handshake (over the servo bus itself)::

    plant, controller:  Heartbeat READY every 0.1 s, listening
    launcher:           sees READY from both -> RunControl START (target 0 = all)
                        (or the plant itself with --autostart, once the controller is READY)
    plant:              t0 = START + 20 ms; PositionSample 0 at t0, 1 at t0 + T, ...
    plant, at the end:  RunControl STOP, drains the bus until the controller's STOPPED
                        heartbeat, Heartbeat STOPPED, writes its records, exits
    controller:         on STOP: Heartbeat STOPPED, writes its records, exits

A controller that misses START starts on the first PositionSample instead.

Every frame is checked end to end with the run's data ID (:class:`bridge.codec.ServoCodec`;
``--data-id``, or ``HDD_HIL_DATA_ID`` in the environment, which is how the launcher hands
it over: unlike a command line, another user cannot read it with ``ps``).  A frame that
does not check is counted by cause (``counts["rejected"]``) and never acted on; a
RunControl STOP from anyone without the data ID does nothing.

Exit status of a node: 0 done, 2 usage error, 3 the run failed (the reason is the
last line on stderr and ``meta["reason"]`` in the records file).  SIGTERM and SIGINT end
the loop like a fault (:class:`Interrupted`): the records written so far are saved.
A node dies with its launcher (``PR_SET_PDEATHSIG``, :func:`hdd_core.rt.die_with_parent`).
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from bridge import codec
from bridge.bus import FLAG_EFF, FLAG_ERR, FLAG_FD, FLAG_RTR, open_bus
from hdd_core.errors import UserError
# the option bounds, re-exported for the node mains and the launcher
from hdd_core.limits import Range, option
from hdd_core.limits import (MAX_DURATION_S, MAX_TIMEOUT_S, MIN_DURATION_S, RATE_RANGE_HZ,  # noqa: F401
                            bounded_duration, bounded_rate, bounded_seconds, bounded_us, parse_data_id,
                            parse_seed, parse_watchdog)
from hdd_core.rt import Waiter, clock_ns, die_with_parent, pin_to_core

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_FAILED = 3

#: Delay from the START frame to the plant's first tick: lets the controller,
#: which got the same frame, enter its loop first.
START_LEAD_NS = 20_000_000
HEARTBEAT_PERIOD_S = 0.1

#: Every identifier of the servo bus (bridge/servo_bus.dbc).
KNOWN_IDS = codec.SERVO_IDS
#: Where the launcher puts the run's data ID for its nodes.
DATA_ID_ENV = "HDD_HIL_DATA_ID"


class NodeFailure(Exception):
    """The run cannot go on (timeout, STOP before start, ...): exit 3 with this reason."""


class Interrupted(Exception):
    """SIGTERM / SIGINT arrived (raised from the handler :func:`on_signals` installs)."""


_signals = {"raise": True, "seen": ""}


def on_signals() -> None:
    """SIGTERM and SIGINT raise :class:`Interrupted` in the main thread, once: the loops end
    like on a fault and the node saves what it has; after :func:`quiet_signals` (the loop is
    over, the records are being written) they are only noted."""
    def handler(signum, _frame):
        name = signal.Signals(signum).name
        _signals["seen"] = _signals["seen"] or name
        if _signals["raise"]:
            _signals["raise"] = False
            raise Interrupted(f"interrupted by {name}")
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, handler)


def quiet_signals() -> None:
    """From now on SIGTERM / SIGINT do not interrupt (see :func:`on_signals`)."""
    _signals["raise"] = False


def new_rejected() -> list[int]:
    """Per-cause counters of rejected frames, indexed like :data:`bridge.codec.CAUSES`."""
    return [0] * len(codec.CAUSES)


def rejected_dict(rej: list[int]) -> dict[str, int]:
    return {name: int(n) for name, n in zip(codec.CAUSES[1:], rej[1:])}


def bad_count(rej: list[int]) -> int:
    """Frames that were damaged or not ours (:data:`bridge.codec.BAD_CAUSES`)."""
    return sum(rej[codec.CAUSES.index(c)] for c in codec.BAD_CAUSES)


# ----------------------------------------------------------------------- options
def parse_core(text: str) -> int | None:
    if text.lower() in ("none", "no", "-"):
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a core number or 'none', got {text!r}") from None


def env_data_id() -> int:
    """The data ID from :data:`DATA_ID_ENV`, else the default; :class:`UserError` if malformed."""
    text = os.environ.get(DATA_ID_ENV)
    if not text:
        return codec.DEFAULT_DATA_ID
    try:
        return codec.check_data_id(int(text, 0))
    except ValueError:
        raise UserError(f"environment {DATA_ID_ENV}={text!r}: expected an integer 1..65535") from None


def default_core(node: str) -> int | None:
    """Plant on core 0, controller on core 1, when there are two cores; else unpinned."""
    if (os.cpu_count() or 1) < 2:
        return None
    return 0 if node == "plant" else 1


def add_common_args(ap: argparse.ArgumentParser, node: str) -> None:
    ap.add_argument("--scenario", required=True, help="scenario TOML file or shipped name")
    ap.add_argument("--plant", help="plant file or shipped name (default: the scenario's)")
    ap.add_argument("--rate", type=bounded_rate, metavar="HZ", help="servo rate (default: the scenario's)")
    ap.add_argument("--duration", type=bounded_duration, metavar="S", help="run length (default: the scenario's)")
    ap.add_argument("--seed", type=parse_seed, help="plant noise seed (default: the scenario's)")
    ap.add_argument("--delay-fraction", type=_delay_fraction, metavar="X",
                    help="the command delay the scenario's loop is designed for, a fraction of the period "
                         "(default: the scenario's; the launcher hands the rig's measured one to both nodes)")
    ap.add_argument("--bus", default="auto", help="bus spec (default auto; see docs/servo-bus.md)")
    ap.add_argument("--data-id", type=parse_data_id, default=None, metavar="N",
                    help=f"the run's E2E data ID, 1..65535 (default: ${DATA_ID_ENV}, else "
                         f"{codec.DEFAULT_DATA_ID}; the launcher gives each run its own)")
    ap.add_argument("--core", type=parse_core, default=default_core(node),
                    help=f"CPU core to pin to, or 'none' (default {default_core(node)})")
    add_timing_args(ap)
    ap.add_argument("--timeout", type=bounded_seconds, default=2.0, metavar="S",
                    help="give up when the peer is silent this long (default 2 s)")
    ap.add_argument("--ready-timeout", type=bounded_seconds, default=60.0, metavar="S",
                    help="give up when no START comes within this (default 60 s)")
    ap.add_argument("--records", metavar="NPZ", help="write the per-sample records here")
    ap.add_argument("--wire", metavar="SPEC", help="model a physical CAN wire: can:BITRATE or canfd:NOMINAL:DATA "
                                                   "(frames reach the loop after their wire time and queueing; "
                                                   "bridge/wirebus.py)")
    ap.add_argument("--publisher", metavar="MODULE:FACTORY",
                    help="telemetry publisher factory, called as FACTORY(records, meta) -> "
                         "callable(k) (with an optional close()); see docs/realtime.md")


#: how a loop waits (docs/realtime.md, "Waiting"; D28): ``sleep`` (the default: sleep to just
#: before each expected event, poll for the rest, SCHED_FIFO held), ``spin`` (the old way:
#: poll the whole period at SCHED_OTHER)
WAIT_MODES = ("sleep", "spin")
#: the polling window before each expected event, per wait mode (us); ``spin``: longer than any
#: servo period, so the loop never sleeps
DEFAULT_SPIN_US = {"sleep": 20.0, "spin": 200.0}


#: the share of every period a sleeping loop sleeps after its send (D28: chosen by measurement)
DEFAULT_SLEEP_SHARE = 0.25


#: --sleep-share: the share of every period a loop sleeps right after its send
_share = option(Range(0.0, 0.9, "", "a share of the period"), "share")
#: a fraction of the period (a delay, an arrival): 0 .. < 1
_delay_fraction = option(Range(0.0, 1.0, "", "a fraction of the period", hi_open=True), "fraction")


def add_timing_args(ap: argparse.ArgumentParser) -> None:
    """``--rt`` / ``--no-rt``, ``--wait``, ``--spin-us``: the nodes' and ``hdd-hil run``'s."""
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--rt", dest="rt", action="store_const", const="on", default="auto",
                   help="ask for SCHED_FIFO for the loops (the default already does where it is permitted: root, "
                        "CAP_SYS_NICE or RLIMIT_RTPRIO; a warning when refused)")
    g.add_argument("--no-rt", dest="rt", action="store_const", const="off",
                   help="keep the loops at SCHED_OTHER (normal priority)")
    ap.add_argument("--wait", choices=WAIT_MODES, default="sleep",
                    help="how the loops wait: sleep (default: sleep to just before each expected frame or tick, "
                         "then poll, under SCHED_FIFO) or spin (poll the whole period at normal priority)")
    ap.add_argument("--sleep-share", type=_share, default=None, metavar="F",
                    help=f"with --wait sleep: the share of every period each loop sleeps right after its send "
                         f"(default {DEFAULT_SLEEP_SHARE:g}; a loop under SCHED_FIFO must leave the core now and then)")
    ap.add_argument("--spin-us", type=bounded_us, default=None, metavar="US",
                    help="poll (do not sleep) this long before each expected event (default "
                         f"{DEFAULT_SPIN_US['sleep']:g} us with --wait sleep; with --wait spin "
                         f"{DEFAULT_SPIN_US['spin']:g} us: every wait spins)")


@dataclass
class NodeOptions:
    """What both node processes take (the plant and controller options add their own)."""

    scenario: str
    plant: str | None = None
    rate_hz: float | None = None
    duration_s: float | None = None
    #: the scenario's delay_fraction overridden (the rig's measured delay); None: the scenario's
    delay_fraction: float | None = None
    bus: str = "auto"
    core: int | None = None
    #: the loops' real-time policy (hdd_core.rt.RT_POLICIES): auto (SCHED_FIFO where permitted), on, off
    rt: str = "auto"
    #: how the loops wait (:data:`WAIT_MODES`)
    wait: str = "sleep"
    #: the polling window before each expected event, us (None: :data:`DEFAULT_SPIN_US` of the mode)
    spin_us: float | None = None
    #: the share of every period a sleeping loop sleeps after its send (None: :data:`DEFAULT_SLEEP_SHARE`)
    sleep_share: float | None = None
    timeout_s: float = 2.0
    ready_timeout_s: float = 60.0
    records: str | None = None
    publisher_factory: object = None
    data_id: int = codec.DEFAULT_DATA_ID
    #: a modelled CAN wire (bridge.wirebus), e.g. "can:1000000"; None: the bus as it is
    wire: str | None = None


def common_options(args: argparse.Namespace) -> dict[str, Any]:
    """The :class:`NodeOptions` fields from the arguments of :func:`add_common_args`."""
    return dict(scenario=args.scenario, plant=args.plant, rate_hz=args.rate, duration_s=args.duration,
                delay_fraction=args.delay_fraction, bus=args.bus, core=args.core, rt=args.rt, wait=args.wait, spin_us=args.spin_us,
                sleep_share=args.sleep_share,
                timeout_s=args.timeout,
                ready_timeout_s=args.ready_timeout, records=args.records,
                publisher_factory=load_publisher(args.publisher),
                data_id=args.data_id if args.data_id is not None else env_data_id(), wire=args.wire)


def run_main(node: str, body: Callable[[], int]) -> int:
    """A node main's error handling: a user mistake or a node failure is one line and an
    exit status, never a traceback.  Arms :func:`die_with_parent` and :func:`on_signals` first."""
    die_with_parent()
    on_signals()
    try:
        return body()
    except (UserError, NodeFailure, Interrupted) as exc:
        say(node, f"error: {exc}")
        return EXIT_USAGE if isinstance(exc, UserError) else EXIT_FAILED
    except KeyboardInterrupt:
        say(node, "interrupted")
        return EXIT_FAILED


def load_publisher(spec: str | None) -> Callable | None:
    """``MODULE:FACTORY`` to the factory callable (None when not asked)."""
    if not spec:
        return None
    mod, _, name = spec.partition(":")
    if not mod or not name:
        raise UserError(f"--publisher {spec!r}: expected MODULE:FACTORY")
    try:
        return getattr(importlib.import_module(mod), name)
    except (ImportError, AttributeError) as exc:
        raise UserError(f"--publisher {spec!r}: {exc}") from None


def close_publisher(pub, meta: dict) -> None:
    """``pub.close(meta)`` (the project's hooks put ``meta`` in their end-of-stream markers), or
    ``pub.close()`` for a publisher whose close takes nothing; nothing without a close."""
    close = getattr(pub, "close", None)
    if close is None:
        return
    import inspect

    try:
        takes = bool(inspect.signature(close).parameters)
    except (TypeError, ValueError):
        takes = False
    close(meta) if takes else close()


def say(node: str, text: str) -> None:
    """One status line on stderr (never called inside a loop)."""
    print(f"{node}: {text}", file=sys.stderr, flush=True)


def enlarge_receive_buffer(bus: can.BusABC, nbytes: int = 4 << 20) -> str:
    """Best effort: a receive buffer of ``nbytes`` on the bus's socket, so that a
    node descheduled for a few ms does not lose frames (the default, ~200 kB, holds
    ~150 frames on udp_multicast).  Returns what was done."""
    import socket

    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, can.CanError):
        return "receive buffer: not a socket bus"
    if fd is None or fd < 0:
        return "receive buffer: not a socket bus"
    sock = socket.socket(fileno=os.dup(fd))
    try:
        try:
            sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), nbytes)
        except OSError:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
        return f"receive buffer {sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) // 1024} kB"
    except OSError as exc:
        return f"receive buffer unchanged ({exc.strerror})"
    finally:
        sock.close()


# ----------------------------------------------------------------------- frames
def spin_ns_of(opts: NodeOptions) -> int:
    """The polling window of ``opts`` in ns (its ``spin_us``, else the wait mode's default)."""
    us = opts.spin_us if opts.spin_us is not None else DEFAULT_SPIN_US[opts.wait]
    return int(us * 1000)


def open_node(node: str, opts: NodeOptions, meta: dict[str, Any]):
    """What both processes do before their loop: pin to ``opts.core``, open the bus
    (unfiltered: junk is counted), enlarge its receive buffer, make the
    :class:`~hdd_core.rt.Waiter` of the node's real-time policy (``opts.rt``: SCHED_FIFO
    where permitted by default, held through the loop with ``--wait sleep``; a warning when
    asked for and refused).  Records each step in ``meta``; returns ``(bus, choice, waiter)``."""
    from hdd_core.rt import resolve_rt

    if opts.wait not in WAIT_MODES:
        raise UserError(f"--wait {opts.wait!r}: expected one of {', '.join(WAIT_MODES)}")
    meta["core"] = pin_to_core(opts.core)
    bus, choice = open_bus(opts.bus, node=node, receive_ids=None)
    meta["bus"] = {"interface": choice.interface, "channel": choice.channel, "reason": choice.reason}
    meta["rcvbuf"] = enlarge_receive_buffer(bus)
    try_fifo, why = resolve_rt(opts.rt)
    share = DEFAULT_SLEEP_SHARE if opts.sleep_share is None else opts.sleep_share
    waiter = Waiter(spin_ns=spin_ns_of(opts), rt=try_fifo, hold_fifo=opts.wait == "sleep", sleep_share=share)
    if waiter.rt:
        meta["rt"] = f"{waiter.rt_message}, {'held through the loop' if waiter.hold_fifo else 'while sleeping'} ({why})"
    elif try_fifo:
        meta["rt"] = waiter.rt_message          # permitted, but the system refused it
    else:
        meta["rt"] = why
    meta["rt_policy"] = opts.rt
    meta["wait"] = {"mode": opts.wait, "spin_us": spin_ns_of(opts) / 1000, "fifo": waiter.rt,
                    "sleep_share": share if opts.wait == "sleep" else None}
    if opts.rt == "on" and not waiter.rt:
        say(node, f"warning: --rt refused: {meta['rt']}")
    return bus, choice, waiter


def bus_rx_drops(bus) -> int | None:
    """Frames the kernel dropped for ``bus``'s receive queue (host-local bus), else None."""
    f = getattr(bus, "rx_drops", None)
    return f() if f is not None else None


def fast_io(bus: can.BusABC, opts: NodeOptions, clock, meta: dict[str, Any]):
    """The loop's :class:`bridge.bus.FastIO` (``recv() -> (flagged_id, data, t_ns)``, ``send``,
    ``wait``), through a modelled CAN wire when ``opts.wire`` names one; and the
    :class:`bridge.wirebus.WiredIO` (else None).  ``clock`` stamps the frames of a bus with no
    kernel receive times."""
    from bridge.bus import FastIO, fast_io as bus_fast_io
    io = bus_fast_io(bus)
    meta["receive_times"] = io.how
    if not io.kernel_ts and clock is not clock_ns:          # a simulated clock (tests): stamp with it
        recv0 = io.recv

        def recv():
            f = recv0()
            return None if f is None else (f[0], f[1], clock())
        io = FastIO(recv, io.send, io.wait, False, io.offset, io.how)
    if not opts.wire:
        return io, None
    from bridge.wire import parse_wire
    from bridge.wirebus import WiredIO
    wired = WiredIO(io, parse_wire(opts.wire), clock)
    meta["wire"] = {"spec": wired.wire.spec, "description": wired.wire.describe()}
    return wired.fast_io(), wired


def frame(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, dlc=len(data))


def heartbeat_frame(cdc: codec.ServoCodec, node_id: int, state: int, rt: bool, misses: int, t_boot_ns: int,
                    safe_state: bool = False) -> can.Message:
    up_ms = (time.monotonic_ns() - t_boot_ns) // 1_000_000
    flags = (codec.HB_REALTIME if rt else 0) | (codec.HB_SAFE_STATE if safe_state else 0)
    return frame(codec.heartbeat_id(node_id), cdc.encode_heartbeat(node_id, state, flags, misses, up_ms))


def send_fault(bus: can.BusABC, cdc: codec.ServoCodec, node_id: int, rt: bool, misses: int, t_boot_ns: int,
               safe_state: bool = False) -> None:
    """Two FAULT heartbeats back to back (consecutive alive counters): the peer acts on a
    FAULT only when two in a row check (:class:`PeerBeat`), so one random frame that passes the
    CRC by chance (1 in 4096 with the state nibble) cannot end a run.  Never raises."""
    for _ in range(2):
        try:
            bus.send(heartbeat_frame(cdc, node_id, codec.STATE_FAULT, rt, misses, t_boot_ns, safe_state))
        except can.CanError:
            pass


def send_stop(bus: can.BusABC, cdc: codec.ServoCodec) -> None:
    """RunControl STOP twice back to back (consecutive counters): a node still waiting for
    its START acts only on two in a row (:func:`wait_for_start`); a running one on the first."""
    for _ in range(2):
        bus.send(run_control_frame(cdc, codec.RUN_STOP))


class PeerBeat:
    """The peer's heartbeats as one receiver sees them: ``feed(state, counter)`` is True when
    this is the second FAULT in a row with consecutive alive counters (:func:`send_fault`)."""

    __slots__ = ("last", "faults")

    def __init__(self):
        self.last = -1
        self.faults = 0

    def feed(self, state: int, counter: int) -> bool:
        follows = self.last >= 0 and counter == (self.last + 1) & 0xF
        self.last = counter
        if state != codec.STATE_FAULT:
            self.faults = 0
            return False
        self.faults = self.faults + 1 if (follows and self.faults) else 1
        return self.faults >= 2


#: what :class:`ControlFrames` made of a frame: nothing to do, a frame refused (counted in
#: ``rej``), RunControl STOP for this node, the peer's FAULT (two heartbeats in a row)
NOTHING, REJECTED, STOP, PEER_FAULT = 0, 1, 2, 3


class ControlFrames:
    """Every frame of a running loop that is not its own servo frame, read one way for every
    loop (the plant's two, the controller's): RunControl, the peer's heartbeats, and anything
    else (a servo-bus frame for someone else is ``counts["other"]``, a frame that is not one
    counted in ``rej`` by cause). ``frames(aid, data)`` returns :data:`NOTHING`,
    :data:`REJECTED`, :data:`STOP` or :data:`PEER_FAULT`. Off the servo path: the loops call
    it only for the frames their own readers did not take."""

    __slots__ = ("cdc", "node_id", "peer_id", "peer", "rej", "counts")

    def __init__(self, cdc: codec.ServoCodec, node_id: int, peer_heartbeat_id: int, rej: list[int],
                 counts: dict[str, int]):
        self.cdc, self.node_id, self.peer_id = cdc, node_id, peer_heartbeat_id
        self.peer = PeerBeat()
        self.rej, self.counts = rej, counts

    def __call__(self, aid: int, data) -> int:
        if aid == codec.ID_RUN_CONTROL:
            cause, cmd, target, _seed, _ctr = self.cdc.read_run_control_data(data)
            if cause:
                self.rej[cause] += 1
                return REJECTED
            if target != codec.TARGET_ALL and target != self.node_id:
                self.counts["other"] += 1
            elif cmd == codec.RUN_STOP:
                return STOP
            elif cmd != codec.RUN_START:       # START again (the launcher repeats it): nothing
                self.counts["other"] += 1
            return NOTHING
        if aid == self.peer_id:
            cause, state, _fl, _mi, _up, ctr = self.cdc.read_heartbeat_data(aid, data)
            if cause:
                self.rej[cause] += 1
                return REJECTED
            if self.peer.feed(state, ctr):
                return PEER_FAULT
            self.counts["other"] += 1
            return NOTHING
        cause = is_foreign_raw(aid)
        if cause:
            self.rej[cause] += 1
            return REJECTED
        self.counts["other"] += 1
        return NOTHING


def run_control_frame(cdc: codec.ServoCodec, command: int, seed: int = 0,
                      target: int = codec.TARGET_ALL) -> can.Message:
    return frame(codec.ID_RUN_CONTROL, cdc.encode_run_control(command, seed & 0xFFFFFFFF, target))


def classify(msg: can.Message, rej: list[int]) -> None:
    """Count a frame no reader of this node took: a frame that is not a servo-bus data frame
    (an unknown or 29-bit id, remote, error or FD frame) in ``rej`` by cause; a servo frame
    meant for someone else is not counted here (the caller counts ``other``)."""
    cause = codec.frame_kind_fault(msg)
    if not cause and msg.arbitration_id not in KNOWN_IDS:
        cause = codec.REJ_UNKNOWN_ID
    rej[cause] += 1


def is_foreign(msg: can.Message) -> int:
    """0 for a classic data frame with a servo-bus id, else the cause to count."""
    cause = codec.frame_kind_fault(msg)
    if not cause and msg.arbitration_id not in KNOWN_IDS:
        return codec.REJ_UNKNOWN_ID
    return cause


def is_foreign_raw(fid: int) -> int:
    """:func:`is_foreign` of the fast path's flagged id (:func:`bridge.bus.raw_io`)."""
    if fid & FLAG_EFF:
        return codec.REJ_EXTENDED
    if fid & FLAG_RTR:
        return codec.REJ_REMOTE
    if fid & FLAG_ERR:
        return codec.REJ_ERROR_FRAME
    if fid & FLAG_FD:
        return codec.REJ_FD
    return 0 if fid in KNOWN_IDS else codec.REJ_UNKNOWN_ID


def wait_for_start(bus: can.BusABC, node: str, node_id: int, *, cdc: codec.ServoCodec, rt: bool, t_boot_ns: int,
                   timeout_s: float, counts: dict[str, int], rej: list[int], consumes: frozenset[int],
                   autostart_peer: int | None = None, seed: int = 0) -> can.Message | None:
    """Send READY heartbeats until RunControl START (for ``node_id`` or all, checked with the
    run's data ID) arrives.

    Returns None, or (controller) the first PositionSample when it comes before START.
    ``autostart_peer``: send START ourselves once that node's READY heartbeat is seen.
    Raises :class:`NodeFailure` on STOP or when ``timeout_s`` passes.  Frames that do not
    check are counted in ``rej``; servo frames of another run in ``counts["stale"]``.
    """
    deadline = time.monotonic() + timeout_s
    next_hb = 0.0
    stop_ctr = -1                        # the counter of a STOP just seen (see below)
    peer_hb = codec.heartbeat_id(autostart_peer) if autostart_peer else -1
    while True:
        now = time.monotonic()
        if now >= next_hb:
            bus.send(heartbeat_frame(cdc, node_id, codec.STATE_READY, rt, 0, t_boot_ns))
            next_hb = now + HEARTBEAT_PERIOD_S
        if now > deadline:
            raise NodeFailure(f"no RunControl START within {timeout_s:g} s (is the launcher or the peer running "
                              f"on the same bus, with the same data ID?)")
        msg = bus.recv(0.01)
        if msg is None:
            continue
        cause = is_foreign(msg)
        if cause:
            rej[cause] += 1
            continue
        aid = msg.arbitration_id
        if aid == codec.ID_RUN_CONTROL:
            cause, cmd, target, _seed, ctr = cdc.read_run_control(msg)
            if cause:
                rej[cause] += 1
            elif target not in (codec.TARGET_ALL, node_id):
                counts["other"] += 1
            elif cmd == codec.RUN_START:
                return None
            elif cmd == codec.RUN_STOP:
                # before the start only an abort stops a node: two STOPs back to back (consecutive
                # counters, :func:`send_stop`), so a random frame that passes the E2E check by
                # chance (1 in ~520 000) cannot end a run that has not begun
                if stop_ctr >= 0 and ctr == (stop_ctr + 1) & 0xF:
                    raise NodeFailure("RunControl STOP before the start")
                stop_ctr = ctr
            else:
                counts["other"] += 1
        elif aid == peer_hb:
            cause, state, *_ = cdc.read_heartbeat(msg)
            if cause:
                rej[cause] += 1
            elif state == codec.STATE_READY:
                bus.send(run_control_frame(cdc, codec.RUN_START, seed))
                return None
            else:
                counts["other"] += 1
        elif aid == codec.ID_POSITION_SAMPLE and node == "controller":
            if cdc.read_position_sample(msg, -1)[0] == 0:
                return msg
            counts["stale"] += 1        # a sample that does not check from the start: another run's
        elif aid in consumes:
            counts["stale"] += 1        # a servo frame of an earlier run
        else:
            counts["other"] += 1


# ----------------------------------------------------------------------- records
def filled(n: int, dtype, value) -> np.ndarray:
    """A preallocated array with every page touched (no page faults in the loop)."""
    a = np.empty(n, dtype=dtype)
    a.fill(value)
    return a


def save_records(path: str | Path, columns: dict[str, np.ndarray], meta: dict[str, Any],
                 rows: int | None = None) -> None:
    """Write the columns (only their first ``rows`` rows, when given: what the run reached,
    so an interrupted hour-long run is not written whole) and ``meta`` (``meta["rows"]``)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    if rows is not None:
        rows = max(0, int(rows))
        columns = {k: v[:rows] for k, v in columns.items()}
        meta = {**meta, "rows": rows}
    np.savez(tmp, __meta__=np.array(json.dumps(meta, default=_json_default)), **columns)
    os.replace(tmp, path)


def pad_columns(columns: dict[str, np.ndarray], n: int, fills: dict[str, Any]) -> dict[str, np.ndarray]:
    """Columns of at least ``n`` rows: shorter ones extended with their ``fills`` value (what a
    row the node never reached holds: -1, NaN or 0)."""
    out = {}
    for k, v in columns.items():
        if len(v) >= n:
            out[k] = v
            continue
        a = np.empty(n, dtype=v.dtype)
        a[:len(v)] = v
        a[len(v):] = fills.get(k, -1)
        out[k] = a
    return out


def load_records(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    with np.load(path) as z:
        meta = json.loads(str(z["__meta__"]))
        cols = {k: z[k] for k in z.files if k != "__meta__"}
    return cols, meta


def _json_default(o):
    if hasattr(o, "item"):
        return o.item()
    raise TypeError(f"not JSON: {type(o).__name__}")
