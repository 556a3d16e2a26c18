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

Exit status of a node: 0 done, 2 usage error, 3 the run failed (the reason is the
last line on stderr and ``meta["reason"]`` in the records file).
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from bridge import codec
from bridge.bus import open_bus
from hdd_hil.errors import UserError
from hdd_hil.rt import Waiter, lock_memory, pin_to_core

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_FAILED = 3

#: Delay from the START frame to the plant's first tick: lets the controller,
#: which got the same frame, enter its loop first.
START_LEAD_NS = 20_000_000
HEARTBEAT_PERIOD_S = 0.1

#: Every identifier of the servo bus (bridge/servo_bus.dbc).
KNOWN_IDS = frozenset({codec.ID_RUN_CONTROL, codec.ID_CURRENT_COMMAND, codec.ID_POSITION_SAMPLE,
                       codec.ID_HEARTBEAT_PLANT, codec.ID_HEARTBEAT_CONTROLLER})


class NodeFailure(Exception):
    """The run cannot go on (timeout, STOP before start, ...): exit 3 with this reason."""


# ----------------------------------------------------------------------- options
def parse_core(text: str) -> int | None:
    if text.lower() in ("none", "no", "-"):
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a core number or 'none', got {text!r}") from None


def default_core(node: str) -> int | None:
    """Plant on core 0, controller on core 1, when there are two cores; else unpinned."""
    if (os.cpu_count() or 1) < 2:
        return None
    return 0 if node == "plant" else 1


def add_common_args(ap: argparse.ArgumentParser, node: str) -> None:
    ap.add_argument("--scenario", required=True, help="scenario TOML file or shipped name")
    ap.add_argument("--plant", help="plant file or shipped name (default: the scenario's)")
    ap.add_argument("--rate", type=float, metavar="HZ", help="servo rate (default: the scenario's)")
    ap.add_argument("--duration", type=float, metavar="S", help="run length (default: the scenario's)")
    ap.add_argument("--seed", type=int, help="plant noise seed (default: the scenario's)")
    ap.add_argument("--bus", default="auto", help="bus spec (default auto; see docs/servo-bus.md)")
    ap.add_argument("--core", type=parse_core, default=default_core(node),
                    help=f"CPU core to pin to, or 'none' (default {default_core(node)})")
    ap.add_argument("--rt", action="store_true",
                    help="SCHED_FIFO for the sleeping phase of each wait (warns when refused)")
    ap.add_argument("--spin-us", type=float, default=200.0,
                    help="spin (do not sleep) this close to a deadline (default 200 us: at servo "
                         "rates every wait spins)")
    ap.add_argument("--timeout", type=float, default=2.0, metavar="S",
                    help="give up when the peer is silent this long (default 2 s)")
    ap.add_argument("--ready-timeout", type=float, default=60.0, metavar="S",
                    help="give up when no START comes within this (default 60 s)")
    ap.add_argument("--records", metavar="NPZ", help="write the per-sample records here")
    ap.add_argument("--publisher", metavar="MODULE:FACTORY",
                    help="telemetry publisher factory, called as FACTORY(records, meta) -> "
                         "callable(k) (with an optional close()); see docs/realtime.md")


@dataclass
class NodeOptions:
    """What both node processes take (the plant and controller options add their own)."""

    scenario: str
    plant: str | None = None
    rate_hz: float | None = None
    duration_s: float | None = None
    bus: str = "auto"
    core: int | None = None
    rt: bool = False
    spin_us: float = 200.0
    timeout_s: float = 2.0
    ready_timeout_s: float = 60.0
    records: str | None = None
    publisher_factory: object = None


def common_options(args: argparse.Namespace) -> dict[str, Any]:
    """The :class:`NodeOptions` fields from the arguments of :func:`add_common_args`."""
    return dict(scenario=args.scenario, plant=args.plant, rate_hz=args.rate, duration_s=args.duration,
                bus=args.bus, core=args.core, rt=args.rt, spin_us=args.spin_us, timeout_s=args.timeout,
                ready_timeout_s=args.ready_timeout, records=args.records,
                publisher_factory=load_publisher(args.publisher))


def run_main(node: str, body: Callable[[], int]) -> int:
    """A node main's error handling: a user mistake or a node failure is one line and an
    exit status, never a traceback."""
    try:
        return body()
    except (UserError, NodeFailure) as exc:
        say(node, f"error: {exc}")
        return EXIT_USAGE if isinstance(exc, UserError) else EXIT_FAILED
    except KeyboardInterrupt:
        say(node, "interrupted")
        return 130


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
def open_node(node: str, opts: NodeOptions, meta: dict[str, Any], spin_ns: int):
    """What both processes do before their loop: pin to ``opts.core``, open the bus
    (unfiltered: junk is counted), enlarge its receive buffer, make the
    :class:`~hdd_hil.rt.Waiter` (``--rt``: SCHED_FIFO while sleeping, memory locked; a
    warning when refused).  Records each step in ``meta``; returns ``(bus, choice, waiter)``."""
    meta["core"] = pin_to_core(opts.core)
    bus, choice = open_bus(opts.bus, node=node, receive_ids=None)
    meta["bus"] = {"interface": choice.interface, "channel": choice.channel, "reason": choice.reason}
    meta["rcvbuf"] = enlarge_receive_buffer(bus)
    waiter = Waiter(spin_ns=spin_ns, rt=opts.rt)
    meta["rt"] = waiter.rt_message
    if opts.rt:
        meta["memory"] = lock_memory()
        if not waiter.rt:
            say(node, f"warning: --rt refused: {waiter.rt_message}")
    return bus, choice, waiter


def frame(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, dlc=len(data))


def heartbeat_frame(node_id: int, state: int, rt: bool, misses: int, t_boot_ns: int) -> can.Message:
    up_ms = (time.monotonic_ns() - t_boot_ns) // 1_000_000
    return frame(codec.heartbeat_id(node_id),
                 codec.encode_heartbeat(state, codec.HB_REALTIME if rt else 0, misses, up_ms))


def run_control_frame(command: int, seed: int = 0, target: int = codec.TARGET_ALL) -> can.Message:
    return frame(codec.ID_RUN_CONTROL, codec.encode_run_control(command, 0, seed & 0xFFFFFFFF, target))


def classify(msg: can.Message, consumes: frozenset[int]) -> str:
    """``"bad"`` (an id not on the servo bus, or one this node consumes with the wrong
    DLC) or ``"other"`` (a servo-bus frame meant for someone else)."""
    aid = msg.arbitration_id
    if msg.is_extended_id or aid not in KNOWN_IDS:
        return "bad"
    if aid in consumes and msg.dlc != codec.DLC:
        return "bad"
    return "other"


def wait_for_start(bus: can.BusABC, node: str, node_id: int, *, rt: bool, t_boot_ns: int,
                   timeout_s: float, counts: dict[str, int], consumes: frozenset[int],
                   autostart_peer: int | None = None, seed: int = 0) -> can.Message | None:
    """Send READY heartbeats until RunControl START (for ``node_id`` or all) arrives.

    Returns None, or (controller) the first PositionSample when it comes before START.
    ``autostart_peer``: send START ourselves once that node's READY heartbeat is seen.
    Raises :class:`NodeFailure` on STOP or when ``timeout_s`` passes.
    """
    deadline = time.monotonic() + timeout_s
    next_hb = 0.0
    peer_hb = codec.heartbeat_id(autostart_peer) if autostart_peer else -1
    while True:
        now = time.monotonic()
        if now >= next_hb:
            bus.send(heartbeat_frame(node_id, codec.STATE_READY, rt, 0, t_boot_ns))
            next_hb = now + HEARTBEAT_PERIOD_S
        if now > deadline:
            raise NodeFailure(f"no RunControl START within {timeout_s:g} s (is the launcher or the peer running "
                              f"on the same bus?)")
        msg = bus.recv(0.01)
        if msg is None:
            continue
        aid = msg.arbitration_id
        if msg.is_extended_id or aid not in KNOWN_IDS or (aid in consumes and msg.dlc != codec.DLC):
            counts["bad"] += 1
        elif aid == codec.ID_RUN_CONTROL:
            cmd, target, _scenario, _seed = codec.decode_run_control(msg.data)
            if target not in (codec.TARGET_ALL, node_id):
                counts["other"] += 1
            elif cmd == codec.RUN_START:
                return None
            elif cmd == codec.RUN_STOP:
                raise NodeFailure("RunControl STOP before the start")
            else:
                counts["other"] += 1
        elif aid == peer_hb and msg.dlc == codec.DLC:
            state = codec.decode_heartbeat(msg.data)[0]
            if state == codec.STATE_READY:
                bus.send(run_control_frame(codec.RUN_START, seed))
                return None
            counts["other"] += 1
        elif aid == codec.ID_POSITION_SAMPLE and node == "controller":
            return msg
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


def save_records(path: str | Path, columns: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, __meta__=np.array(json.dumps(meta, default=_json_default)), **columns)
    os.replace(tmp, path)


def load_records(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    with np.load(path) as z:
        meta = json.loads(str(z["__meta__"]))
        cols = {k: z[k] for k in z.files if k != "__meta__"}
    return cols, meta


def _json_default(o):
    if hasattr(o, "item"):
        return o.item()
    raise TypeError(f"not JSON: {type(o).__name__}")
