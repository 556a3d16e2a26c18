"""Open the servo bus: one call hides the transport, like ``can.Bus(...)``.

Spec grammar (``--bus``)::

    auto                      vcan0 if usable, else create it (root), else host-local udp_multicast
    socketcan:vcan0           python-can socketcan on that network device
    udp_multicast[:GROUP[:PORT]]   host-local multicast (IPv4 group, TTL 0, loopback only)
    INTERFACE:CHANNEL         any other python-can interface, passed to ``can.Bus``

``auto`` honours python-can's own configuration (``can.util.load_config``: the
``CAN_*`` environment variables and config files) only when the user set
``CAN_INTERFACE`` (or an ``interface`` in ``CAN_CONFIG``): a config file alone,
typically written for a desk adapter, never silently puts the loop on a
physical bus.

The udp_multicast transport is :class:`HostLocalMulticastBus`, python-can's
``udp_multicast`` idea (same default group and port) but stricter: IPv4 only, TTL 0,
group joined on the loopback device and sent through it, so neither a frame nor an IGMP
membership report reaches any wire; it receives only datagrams that arrived on loopback.
Its datagram is the CAN frame itself (an 11-byte header: a marker, the sender's port, the
identifier with SocketCAN-style flags; then the data bytes) instead of python-can's
msgpack dictionary (``wire="msgpack"`` sends those, for a stock python-can listener; both
are received).

The servo loops use the **fast path** every bus offers through :func:`fast_io`, a
:class:`FastIO`: ``recv() -> (flagged_id, data, t_ns) | None`` (never blocks, no
``can.Message``, no exception on an empty poll), ``send(can_id, data)`` and ``wait(timeout_s)``
(block until a frame is queued).  ``t_ns`` is the **kernel's receive time** of the frame on
the project's clock (CLOCK_MONOTONIC ns): SO_TIMESTAMPNS, read with ``recvmsg`` and mapped
from CLOCK_REALTIME through :class:`hdd_core.rt.RealtimeOffset`, so a loop learns when a
frame arrived however late it reads it (docs/decisions.md D28).  :class:`HostLocalMulticastBus`
and python-can's ``socketcan`` bus (its raw CAN socket, read and written directly) have it
natively; any other python-can bus goes through its ``recv(0)``/``send`` and stamps a frame
with its read time (``FastIO.kernel_ts`` False).  ``flagged_id`` is the 11- or 29-bit
identifier with :data:`FLAG_EFF`, :data:`FLAG_RTR`, :data:`FLAG_ERR` and :data:`FLAG_FD`
or-ed in (SocketCAN's own can_id bits, FD by the frame's size), so a classic data frame's
flagged id is its identifier and compares equal to the servo ids; anything else never does.
:func:`raw_io` is the same without the times (``(recv_raw, send_raw)``).
"""
from __future__ import annotations

import errno
import ipaddress
import json
import os
import random
import re
import select
import socket
import struct
import subprocess
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from time import monotonic, time
from typing import Any, Protocol

import can
import msgpack
from can.interfaces.udp_multicast.utils import pack_message

from hdd_core.errors import UserError

from . import codec

DEFAULT_GROUP = "239.74.163.2"
DEFAULT_PORT = 43113  # python-can's udp_multicast default
DEFAULT_VCAN = "vcan0"
RX_BUFFER_BYTES = 4 << 20   #: the host-local bus's receive queue asked for (capped by rmem_max)
#: the environment variable that overrides it (bytes; tests make the queue tiny to lose frames)
RX_BUFFER_ENV = "HDD_HIL_RX_BUFFER"
_ARPHRD_CAN = 280
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)  # Linux; Python does not export it
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)       # Linux: kernel receive time, struct timespec
_TIMESPEC = struct.Struct("@qq")
_LOOPBACK = socket.inet_aton("127.0.0.1")
_NETDEV = re.compile(r"[A-Za-z0-9_.-]{1,15}")
_FORMS = "expected auto, socketcan:vcan0, udp_multicast[:GROUP[:PORT]] or INTERFACE:CHANNEL"

#: What each node listens to when ``open_bus`` is not told (``None``: everything).
DEFAULT_RECEIVE_IDS: dict[str, frozenset[int] | None] = {
    "plant": frozenset({codec.ID_RUN_CONTROL, codec.ID_CURRENT_COMMAND}),
    "controller": frozenset({codec.ID_RUN_CONTROL, codec.ID_POSITION_SAMPLE}),
}
_NODE_DEFAULT: Any = object()


#: flags or-ed into the identifier by the fast path (SocketCAN's can_id bits 31..29; FD is
#: this project's bit 32: SocketCAN tells an FD frame by its size)
FLAG_EFF = 0x80000000
FLAG_RTR = 0x40000000
FLAG_ERR = 0x20000000
FLAG_FD = 1 << 32
ID_MASK = 0x1FFFFFFF

#: the host-local bus's datagram: marker 0xC1 (a byte msgpack never uses), the sender's
#: UDP port (u16, own-frame suppression), the flagged id (u64), little-endian; then the data
RAW_MARKER = 0xC1
_RAW_HDR = struct.Struct("<BHQ")


def flagged_id(msg: can.Message) -> int:
    """The fast path's identifier of a python-can message (module doc)."""
    return (msg.arbitration_id | (FLAG_EFF if msg.is_extended_id else 0) | (FLAG_RTR if msg.is_remote_frame else 0)
            | (FLAG_ERR if msg.is_error_frame else 0) | (FLAG_FD if msg.is_fd else 0))


def message_of(fid: int, data, timestamp: float = 0.0, channel=None) -> can.Message:
    """A python-can message from the fast path's ``(flagged_id, data)``."""
    return can.Message(timestamp=timestamp, arbitration_id=fid & ID_MASK, is_extended_id=bool(fid & FLAG_EFF),
                       is_remote_frame=bool(fid & FLAG_RTR), is_error_frame=bool(fid & FLAG_ERR),
                       is_fd=bool(fid & FLAG_FD), data=bytes(data), dlc=len(data), channel=channel, check=False)


class FastIO:
    """A loop's fast path to a bus (module doc): ``recv`` ``() -> (flagged_id, data, t_ns) |
    None`` (never blocks; ``t_ns`` the kernel's receive time on CLOCK_MONOTONIC, or the read
    time where ``kernel_ts`` is False), ``send`` ``(can_id, data)``, ``wait`` ``(timeout_s) ->
    bool`` (block until a frame is queued; False on timeout), ``offset`` the
    :class:`~hdd_core.rt.RealtimeOffset` the times go through (refresh it outside the
    time-critical part), ``how`` one line."""

    __slots__ = ("recv", "send", "wait", "kernel_ts", "offset", "how")

    def __init__(self, recv, send, wait, kernel_ts: bool, offset, how: str):
        self.recv, self.send, self.wait = recv, send, wait
        self.kernel_ts, self.offset, self.how = kernel_ts, offset, how


def fast_io(bus: can.BusABC, offset=None) -> FastIO:
    """The :class:`FastIO` of ``bus``: its own (:class:`HostLocalMulticastBus`, or anything with
    a ``fast_io(offset)`` method), python-can's socketcan bus through its raw socket, else built
    on ``recv(0)`` / ``send`` with read times."""
    from hdd_core.rt import RealtimeOffset, clock_ns

    offset = offset if offset is not None else RealtimeOffset()
    own = getattr(bus, "fast_io", None)
    if own is not None:
        return own(offset)
    sock = getattr(bus, "socket", None)
    if type(bus).__name__ == "SocketcanBus" and sock is not None:
        return _socketcan_fast_io(bus, sock, offset)
    recv_raw, send_raw = raw_io(bus)
    clock = clock_ns
    held: list = []             # a frame ``wait`` took off the bus, handed out next

    def recv():
        if held:
            m = held.pop()
            return flagged_id(m), m.data, clock()
        f = recv_raw()
        return None if f is None else (f[0], f[1], clock())

    def wait(timeout_s: float) -> bool:
        if held:
            return True
        m = bus.recv(timeout_s)
        if m is None:
            return False
        held.append(m)
        return True

    return FastIO(recv, send_raw, wait, False, offset, f"{type(bus).__name__}: recv(0)/send, frames stamped when read")


#: struct can_frame (16 bytes) and canfd_frame (72): can_id u32, len u8, 3 bytes, data
_CAN_FRAME = struct.Struct("=IB3x8s")
_CANFD_FRAME = struct.Struct("=IB3x64s")
_CAN_MTU, _CANFD_MTU = 16, 72


def _stamp_reader(offset):
    """``stamp(anc) -> ns``: a received frame's time on CLOCK_MONOTONIC from the ancillary data
    of its ``recvmsg`` (the kernel's SO_TIMESTAMPNS, CLOCK_REALTIME, less ``offset.value``); the
    time it was read when the kernel gave none (or the mapping is not yet known)."""
    from hdd_core.rt import clock_ns as clock

    unpack_ts = _TIMESPEC.unpack_from
    SOL, TS = socket.SOL_SOCKET, _SO_TIMESTAMPNS

    def stamp(anc) -> int:
        for level, kind, value in anc:
            if level == SOL and kind == TS:
                sec, nsec = unpack_ts(value)
                t = sec * 1_000_000_000 + nsec - offset.value
                return t if t >= 0 else clock()
        return clock()
    return stamp


def _socketcan_fast_io(bus, sock, offset) -> FastIO:
    """python-can's socketcan bus, read and written on its raw CAN socket: one ``recvmsg`` with
    the kernel's SO_TIMESTAMPNS (python-can switches it on) per frame, one ``send`` per frame."""
    import select as _select

    p = _select.poll()
    p.register(sock.fileno(), _select.POLLIN)
    poll = p.poll
    recvmsg, send_sock = sock.recvmsg, sock.send
    unpack16, unpack72 = _CAN_FRAME.unpack_from, _CANFD_FRAME.unpack_from
    pack16 = _CAN_FRAME.pack
    stamp = _stamp_reader(offset)

    def recv():
        if not poll(0):
            return None
        try:
            frame, anc, _fl, _addr = recvmsg(_CANFD_MTU, 64)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            raise can.CanOperationError(f"socketcan receive failed: {exc}") from exc
        t = stamp(anc)
        if len(frame) == _CAN_MTU:
            cid, n, data = unpack16(frame)
            return cid, data[:n], t
        cid, n, data = unpack72(frame)
        return cid | FLAG_FD, data[:n], t

    def send(can_id: int, data) -> None:
        try:
            send_sock(pack16(can_id, len(data), data))
        except OSError as exc:
            raise can.CanOperationError(f"socketcan send failed: {exc}") from exc

    rlist = [sock.fileno()]
    select_ = _select.select

    def wait(timeout_s: float) -> bool:
        """Block until a frame is queued or ``timeout_s`` (microsecond resolution: select)."""
        return bool(select_(rlist, (), (), timeout_s if timeout_s > 0 else 0)[0])

    return FastIO(recv, send, wait, True, offset, f"socketcan {bus.channel}: raw socket, SO_TIMESTAMPNS")


def raw_io(bus: can.BusABC):
    """``(recv_raw, send_raw)`` of ``bus``: its own fast methods when it has them
    (:class:`HostLocalMulticastBus`), else built on ``recv(0)`` / ``send`` (any python-can bus:
    socketcan; one reused ``can.Message`` for the sends)."""
    if hasattr(bus, "recv_raw") and hasattr(bus, "send_raw"):
        return bus.recv_raw, bus.send_raw
    recv, send = bus.recv, bus.send
    out: dict[int, can.Message] = {}

    def recv_raw():
        m = recv(0)
        if m is None:
            return None
        fid = m.arbitration_id
        if m.is_extended_id or m.is_remote_frame or m.is_error_frame or m.is_fd:
            fid = flagged_id(m)
        return fid, m.data

    def send_raw(can_id: int, data) -> None:
        m = out.get(can_id)
        if m is None:
            m = out[can_id] = can.Message(arbitration_id=can_id, is_extended_id=False, data=bytes(data), dlc=len(data))
        m.data = bytearray(data)
        m.dlc = len(data)
        send(m)

    return recv_raw, send_raw


# --- spec -----------------------------------------------------------------
@dataclass(frozen=True)
class BusSpec:
    """A parsed ``--bus`` value. ``channel`` is ``GROUP:PORT`` for udp_multicast."""

    interface: str
    channel: str | None = None


def _bad(text: str, reason: str) -> UserError:
    return UserError(f"bus spec {text!r}: {reason}")


#: Where a run's own port is drawn from when the user names none (below Linux's ephemeral range).
RUN_PORTS = (20000, 32767)


def port_is_free(group: str, port: int) -> bool:
    """No bus on this host receives on ``(group, port)``: a probe bind to that multicast
    address without SO_REUSEADDR succeeds (it conflicts with a bus's receive socket there and
    with any wildcard socket on the port; it binds no interface, so it listens on nothing)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((group, port))
        return True
    except OSError as exc:
        if exc.errno in (errno.EADDRINUSE, errno.EACCES):
            return False
        raise
    finally:
        s.close()


def free_run_port(group: str = DEFAULT_GROUP, *, rng: random.Random | None = None, tries: int = 200) -> int:
    """A port for one run's host-local bus, drawn at random from :data:`RUN_PORTS` among those
    no socket on this host uses, so that two runs never share a bus by accident."""
    rng = rng or random.SystemRandom()
    lo, hi = RUN_PORTS
    for _ in range(tries):
        port = rng.randint(lo, hi)
        if port_is_free(group, port):
            return port
    raise UserError(f"no free UDP port in {lo}..{hi} for the run's bus after {tries} tries; name one with "
                    f"--bus udp_multicast:{group}:PORT")


def parse_group(text: str, value: str | None) -> tuple[str, int]:
    """``GROUP[:PORT]`` to ``(group, port)``; refuses IPv6, names and non-multicast."""
    if not value:
        return DEFAULT_GROUP, DEFAULT_PORT
    if value.startswith("[") or value.count(":") > 1:
        raise _bad(text, "IPv6 groups are refused: the fallback bus is IPv4 with TTL 0 so no frame leaves this host")
    host, _, port_text = value.partition(":")
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise _bad(text, f"{host!r} is not an IPv4 multicast address (names are not resolved)") from None
    if addr.version != 4 or not addr.is_multicast:
        raise _bad(text, f"{host} is not an IPv4 multicast address (224.0.0.0/4)")
    port = DEFAULT_PORT
    if port_text:
        if not port_text.isdigit() or not 0 < int(port_text) < 65536:
            raise _bad(text, f"port {port_text!r} is not 1..65535")
        port = int(port_text)
    return str(addr), port


def parse_bus_spec(text: str) -> BusSpec:
    """Parse a bus spec (grammar in the module docstring); :class:`UserError` if malformed."""
    spec = text.strip()
    if not spec:
        raise _bad(text, f"empty; {_FORMS}")
    if spec == "auto":
        return BusSpec("auto")
    interface, sep, channel = spec.partition(":")
    if interface == "udp_multicast":
        group, port = parse_group(text, channel)
        named = bool(channel) and ":" in channel
        return BusSpec(interface, f"{group}:{port}" if named else group)
    if interface not in can.VALID_INTERFACES:
        raise _bad(text, f"unknown interface {interface!r}; {_FORMS}")
    if not channel:
        raise _bad(text, f"{interface} needs a channel, e.g. {interface}:CHANNEL")
    if interface == "socketcan" and not _NETDEV.fullmatch(channel):
        raise _bad(text, f"{channel!r} is not a network device name")
    return BusSpec(interface, channel)


# --- probing the host ---------------------------------------------------------
class Probe(Protocol):
    """What ``auto`` asks the host; replace it in tests."""

    def python_can_config(self) -> dict[str, Any] | None:
        """python-can's configuration if the user asked for it (CAN_INTERFACE), else None."""

    def netdev_state(self, name: str) -> str:
        """``"up"``, ``"down"``, ``"absent"`` or ``"not-can"``."""

    def create_vcan(self, name: str) -> str | None:
        """Create (or bring up) vcan ``name``: None on success, else why not."""


class SystemProbe:
    """The real host: /sys/class/net, ``ip``/``modprobe``, the CAN_* environment."""

    def python_can_config(self) -> dict[str, Any] | None:
        try:
            asked = bool(os.environ.get("CAN_INTERFACE")) or "interface" in json.loads(
                os.environ.get("CAN_CONFIG") or "{}"
            )
        except (ValueError, TypeError) as exc:
            raise UserError(f"environment CAN_CONFIG: not a JSON object ({exc})") from None
        if not asked:
            return None
        try:
            return dict(can.util.load_config())
        except (can.CanError, ValueError, TypeError) as exc:
            raise UserError(f"python-can configuration (CAN_INTERFACE/CAN_CONFIG): {exc}") from None

    def netdev_state(self, name: str) -> str:
        dev = Path("/sys/class/net") / name
        try:
            if int((dev / "type").read_text()) != _ARPHRD_CAN:
                return "not-can"
            return "up" if int((dev / "flags").read_text(), 16) & 1 else "down"
        except (OSError, ValueError):
            return "absent"

    def create_vcan(self, name: str) -> str | None:
        if os.geteuid() != 0:
            return "not root, cannot create it"

        def run(*cmd: str) -> subprocess.CompletedProcess[str]:
            return subprocess.run(cmd, capture_output=True, text=True, timeout=10, check=False)

        try:
            if self.netdev_state(name) == "absent":
                try:
                    run("modprobe", "vcan")  # may be built in, or missing: ip link add decides
                except (OSError, subprocess.SubprocessError):
                    pass
                r = run("ip", "link", "add", "dev", name, "type", "vcan")
                if r.returncode:
                    return f"`ip link add dev {name} type vcan` failed: {r.stderr.strip() or r.returncode}"
            r = run("ip", "link", "set", "up", name)
        except (OSError, subprocess.SubprocessError) as exc:
            return f"cannot run ip/modprobe: {exc}"
        if r.returncode:
            return f"`ip link set up {name}` failed: {r.stderr.strip() or r.returncode}"
        return None


# --- choice -----------------------------------------------------------------------
@dataclass(frozen=True)
class BusChoice:
    """The bus chosen: ``interface``, ``channel`` and one line ``reason``.

    ``spec`` reopens exactly this bus (hand it to child processes instead of ``auto``).
    ``options`` are extra ``can.Bus`` keywords taken from python-can's configuration.
    """

    interface: str
    channel: str | None
    reason: str
    options: Mapping[str, Any] = field(default_factory=dict)
    #: ``auto`` found (or made) vcan0 itself: if it will not open, fall back to udp_multicast.
    probed: bool = False

    @property
    def spec(self) -> str:
        return f"{self.interface}:{self.channel}" if self.channel else self.interface


def _multicast_choice(group: str, port: int, why: str) -> BusChoice:
    return BusChoice(
        "udp_multicast", f"{group}:{port}", f"udp_multicast {group}:{port} (IPv4, TTL 0, loopback only): {why}"
    )


def choose_bus(spec: str | BusSpec = "auto", *, probe: Probe | None = None, own_port: bool = False) -> BusChoice:
    """Decide which bus ``spec`` means on this host, without opening it.

    ``own_port`` (the launcher, once per run): a host-local multicast bus whose port the
    user did not name gets a port of its own, at random among the free ones
    (:func:`free_run_port`), instead of the default 43113 that standalone nodes share."""
    if isinstance(spec, str):
        spec = parse_bus_spec(spec)
    if spec.interface == "udp_multicast":
        group, _, port = (spec.channel or "").partition(":")
        if port:
            return _multicast_choice(group, int(port), "given by the bus spec")
        if own_port:
            return _multicast_choice(group, free_run_port(group), "given by the bus spec; this run's own port, "
                                                                  "drawn among the free ones")
        return _multicast_choice(group, DEFAULT_PORT, "given by the bus spec (default port)")
    if spec.interface != "auto":
        return BusChoice(spec.interface, spec.channel, f"{spec.interface}:{spec.channel}: given by the bus spec")
    probe = probe or SystemProbe()
    config = probe.python_can_config()
    if config:
        options = dict(config)
        interface = str(options.pop("interface"))
        channel = options.pop("channel", None)
        why = f"python-can configuration (CAN_INTERFACE={interface})"
        if interface == "udp_multicast":
            hop_limit = options.pop("hop_limit", 0)
            if hop_limit != 0:
                _refuse_hop_limit(hop_limit)
            group, port = parse_group(f"udp_multicast:{channel}", str(channel) if channel else None)
            port = int(options.pop("port", port))
            choice = _multicast_choice(group, port, why)
            return BusChoice(choice.interface, choice.channel, choice.reason, options)
        channel = None if channel is None else str(channel)
        return BusChoice(interface, channel, f"{interface}:{channel}: {why}", options)
    state = probe.netdev_state(DEFAULT_VCAN)
    if state == "up":
        return BusChoice("socketcan", DEFAULT_VCAN, f"socketcan:{DEFAULT_VCAN}: it exists and is up", probed=True)
    port = free_run_port(DEFAULT_GROUP) if own_port else DEFAULT_PORT
    own = "; this run's own port" if own_port else ""
    if state == "not-can":
        return _multicast_choice(DEFAULT_GROUP, port, f"{DEFAULT_VCAN} exists but is not a CAN device{own}")
    why = probe.create_vcan(DEFAULT_VCAN)
    if why is None:
        done = "created it" if state == "absent" else "brought it up"
        return BusChoice("socketcan", DEFAULT_VCAN, f"socketcan:{DEFAULT_VCAN}: {done} (root)", probed=True)
    return _multicast_choice(DEFAULT_GROUP, port, f"no {DEFAULT_VCAN} ({state}; {why}){own}")


def _refuse_hop_limit(hop_limit: object) -> None:
    raise UserError(
        f"udp_multicast hop_limit={hop_limit} refused: the servo bus is host-local (hop_limit 0), "
        "no frame may leave this host"
    )


# --- opening ----------------------------------------------------------------------
def open_bus(
    spec: str | BusSpec = "auto",
    *,
    node: str,
    receive_ids: Iterable[int] | None = _NODE_DEFAULT,
    probe: Probe | None = None,
    own_port: bool = False,
    **options: Any,
) -> tuple[can.BusABC, BusChoice]:
    """Open the servo bus for ``node`` and say which one and why.

    ``receive_ids``: the 11-bit ids to deliver (kernel filters on socketcan, an
    id set on udp_multicast); ``None`` delivers every id; by default the ids
    :data:`DEFAULT_RECEIVE_IDS` lists for ``node`` (every id for other nodes).
    A node never receives its own frames.  ``options`` go to the bus
    constructor.  Raises :class:`UserError` when the bus cannot be opened.
    """
    if receive_ids is _NODE_DEFAULT:
        receive_ids = DEFAULT_RECEIVE_IDS.get(node)
    filters = None
    if receive_ids is not None:
        ids = sorted(set(receive_ids))
        if not ids:
            raise ValueError("receive_ids is empty; pass None to receive every id")
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    choice = choose_bus(spec, probe=probe, own_port=own_port)
    try:
        return _open(choice, node, filters, options), choice
    except (can.CanError, OSError, ValueError, TypeError) as exc:
        failure = f"{choice.spec} could not be opened ({_one_line(exc)})"
        if not choice.probed:
            raise UserError(f"bus {failure}") from None
    fallback = _multicast_choice(DEFAULT_GROUP, free_run_port(DEFAULT_GROUP) if own_port else DEFAULT_PORT, failure)
    try:
        return _open(fallback, node, filters, options), fallback
    except (can.CanError, OSError, ValueError, TypeError) as exc:
        raise UserError(f"bus {fallback.spec} could not be opened ({_one_line(exc)})") from None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    cause = exc.__cause__
    return f"{text}: {' '.join(str(cause).split())}" if cause else text


def _open(choice: BusChoice, node: str, filters: list[Any] | None, options: dict[str, Any]) -> can.BusABC:
    kwargs = {**choice.options, **options}
    if choice.interface == "udp_multicast":
        group, _, port = (choice.channel or "").rpartition(":")
        return HostLocalMulticastBus(group, int(port), can_filters=filters, node=node, **kwargs)
    if choice.interface == "socketcan":
        kwargs.setdefault("receive_own_messages", False)
    return can.Bus(interface=choice.interface, channel=choice.channel, can_filters=filters, **kwargs)


def _rx_buffer_bytes() -> int:
    raw = os.environ.get(RX_BUFFER_ENV)
    if raw is None:
        return RX_BUFFER_BYTES
    try:
        v = int(raw)
        if v <= 0:
            raise ValueError
    except ValueError:
        raise can.CanInitializationError(f"{RX_BUFFER_ENV}={raw!r}: expected a positive number of bytes") from None
    return v


_SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)


def _attach_drop_source_port(sock: socket.socket, port: int) -> bool:
    """A classic BPF socket filter on a UDP socket that drops every datagram from UDP source
    port ``port`` (the filter sees the UDP header at offset 0); True when attached."""
    import ctypes

    prog = struct.pack("=HBBI HBBI HBBI HBBI",
                       0x28, 0, 0, 0,              # ldh [0]        the source port
                       0x15, 0, 1, port,           # jeq #port      ? drop : accept
                       0x06, 0, 0, 0,              # ret #0         drop
                       0x06, 0, 0, 0xFFFFFFFF)     # ret #-1        accept all of it
    buf = ctypes.create_string_buffer(prog)
    fprog = struct.pack("@HL", 4, ctypes.addressof(buf))
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, fprog)
    except OSError:
        return False
    return True


# --- the host-local multicast bus --------------------------------------------------
class HostLocalMulticastBus(can.BusABC):
    """CAN frames as UDP multicast datagrams, confined to this host.

    Receive socket: bound to ``(group, port)``, group joined on loopback,
    ``IP_MULTICAST_ALL`` off, so it takes only datagrams for this group that
    arrived on loopback (no unicast, nothing from the network).  Send socket:
    its own ephemeral port on 127.0.0.1, TTL 0, multicast interface loopback;
    every member on the host, this bus included, gets each frame, and this
    bus drops its own (the sender port in the datagram; a msgpack datagram by its
    source address).

    Datagrams: the raw frame (module doc) or, with ``wire="msgpack"``, python-can's
    ``udp_multicast`` msgpack dictionary (for a stock listener such as ``can.logger -i
    udp_multicast``); both are received. The fast path :meth:`recv_raw` / :meth:`send_raw`
    (module doc) skips ``can.Message`` and never raises on an empty poll (``poll(0)``
    first); ``recv`` and ``send`` are python-can's.

    Exact 11-bit id filters are applied as one set lookup per frame (``recv`` only: the
    fast path delivers every frame, its caller sorts them); other filters fall back to
    python-can's software filtering.
    """

    def __init__(
        self,
        channel: str = DEFAULT_GROUP,
        port: int = DEFAULT_PORT,
        hop_limit: int = 0,
        receive_own_messages: bool = False,
        fd: bool = False,
        can_filters: can.typechecking.CanFilters | None = None,
        node: str = "",
        wire: str = "raw",
        **kwargs: Any,
    ) -> None:
        if hop_limit != 0:
            _refuse_hop_limit(hop_limit)
        if wire not in ("raw", "msgpack"):
            raise ValueError(f"wire {wire!r}: raw or msgpack")
        self._msgpack = wire == "msgpack"
        group, port = parse_group(f"udp_multicast:{channel}", f"{channel}:{port}")
        self._dest = (group, port)
        self._keep_own = bool(receive_own_messages)
        self._fd = bool(fd)
        self._ids: frozenset[int] | None = None
        self._timeout: float | None = -1.0  # forces the first settimeout
        #: Datagrams on the group that were not python-can frames (dropped).
        self.malformed = 0
        self._rx = self._tx = None
        rcvbuf = _rx_buffer_bytes()
        try:
            rx = self._rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            if sys.platform == "linux":
                rx.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
            # a deep receive queue (the kernel caps it at net.core.rmem_max): a node that loses the
            # CPU for a while, or a flood on the bus, must not cost the loop its frames
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            rx.bind((group, port))
            try:            # receive timestamps from the kernel (recv's messages; the fast path ignores them)
                rx.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._kernel_ts = True
            except OSError:
                self._kernel_ts = False
            rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + _LOOPBACK)
            tx = self._tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, _LOOPBACK)
            tx.bind(("127.0.0.1", 0))
            self._own = tx.getsockname()
            if not receive_own_messages:
                # our own frames are dropped by the kernel, not read and thrown away: a socket
                # filter on the UDP source port (our send socket's; ports are unique per host)
                self._own_filter = _attach_drop_source_port(rx, self._own[1])
            else:
                self._own_filter = False
            self._poll = select.poll()
            self._poll.register(rx.fileno(), select.POLLIN)
        except OSError as exc:
            self._close()
            raise can.CanInitializationError(f"udp_multicast {group}:{port} on loopback: {exc}") from exc
        self.channel_info = f"udp_multicast {group}:{port} (loopback, TTL 0){' ' + node if node else ''}"
        # a received frame's channel is one word, as bridge.buslog.channel_name writes it: a
        # candump line of python -m can.logger must stay parseable (cantools decode, issue 23)
        self._rx_channel = f"udp_multicast:{group}:{port}"
        self._port = self._own[1]
        self._hdr: dict[int, bytes] = {}
        super().__init__(channel=f"{group}:{port}", can_filters=can_filters, **kwargs)
        self._build_fast()

    @property
    def hop_limit(self) -> int:
        """The TTL actually set on the send socket (always 0)."""
        assert self._tx is not None
        return self._tx.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        exact = bool(filters) and all(
            f.get("can_mask") == 0x7FF and f.get("extended") is False and f["can_id"] <= 0x7FF for f in filters or ()
        )
        self._ids = frozenset(f["can_id"] for f in filters or ()) if exact else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        sock = self._rx
        assert sock is not None
        if timeout != self._timeout:
            sock.settimeout(timeout)
            self._timeout = timeout
        start = monotonic() if timeout else 0.0
        ids = self._ids
        already_filtered = ids is not None or not self._filters
        while True:
            try:
                data, anc, _flags, addr = sock.recvmsg(4096, 64)
            except (BlockingIOError, TimeoutError):
                return None, False
            except OSError as exc:
                raise can.CanOperationError(f"udp_multicast receive failed: {exc}") from exc
            ts = None
            for level, kind, value in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(value) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(value)
                    ts = sec + nsec * 1e-9
            if data[:1] == b"\xc1":                       # a raw frame (module doc)
                if len(data) >= _RAW_HDR.size and len(data) <= _RAW_HDR.size + 64:
                    _, sender, fid = _RAW_HDR.unpack_from(data)
                    if addr != self._own or self._keep_own:
                        if (ids is None or (fid & ID_MASK in ids and not fid & FLAG_EFF)) and (
                            self._fd or not fid & FLAG_FD
                        ):
                            return (message_of(fid, data[_RAW_HDR.size:], ts or time(), self._rx_channel),
                                    already_filtered)
                else:
                    self.malformed += 1
            elif addr != self._own or self._keep_own:
                try:
                    d = msgpack.unpackb(data, raw=False)
                    if (ids is None or (d["arbitration_id"] in ids and not d["is_extended_id"])) and (
                        self._fd or not d["is_fd"]
                    ):
                        d["timestamp"] = ts or time()
                        return can.Message(check=False, **d), already_filtered
                except (ValueError, TypeError, KeyError, msgpack.UnpackException):
                    self.malformed += 1
            if timeout:  # dropped one: wait on, but only for what is left of the timeout
                left = timeout - (monotonic() - start)
                if left <= 0:
                    return None, False
                sock.settimeout(left)
                self._timeout = left

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` to every member on this host (never blocks: loopback)."""
        if msg.is_fd and not self._fd:
            raise can.CanOperationError("CAN FD frame on a classic (fd=False) bus")
        assert self._tx is not None
        try:
            if self._msgpack:
                self._tx.sendto(pack_message(msg), self._dest)
            else:
                self._tx.sendto(self._header(flagged_id(msg)) + bytes(msg.data), self._dest)
        except OSError as exc:
            raise can.CanOperationError(f"udp_multicast send failed: {exc}") from exc

    def _header(self, fid: int) -> bytes:
        h = self._hdr.get(fid)
        if h is None:
            h = self._hdr[fid] = _RAW_HDR.pack(RAW_MARKER, self._port, fid)
        return h

    def _build_fast(self) -> None:
        """The fast path (class doc) as two closures over the sockets."""
        poll = self._poll.poll
        recv = self._rx.recv
        sendto = self._tx.sendto
        dest = self._dest
        port = self._port
        unpack = _RAW_HDR.unpack_from
        hsize = _RAW_HDR.size
        header = self._header
        hdr = self._hdr
        keep_own = self._keep_own
        own = self._own
        recvfrom = self._rx.recvfrom
        from_msgpack = self._from_msgpack

        def recv_raw():
            """``(flagged_id, data)`` of the next frame, or None when none is queued (never blocks)."""
            while poll(0):
                try:
                    data = recv(4096)
                except (BlockingIOError, InterruptedError):
                    return None
                except OSError as exc:
                    raise can.CanOperationError(f"udp_multicast receive failed: {exc}") from exc
                if data[:1] == b"\xc1" and hsize <= len(data) <= hsize + 64:
                    _, sender, fid = unpack(data)
                    if sender != port or keep_own:
                        return fid, data[hsize:]
                    continue                                   # our own frame
                m = from_msgpack(data)         # a stock sender's (this bus sends raw frames)
                if m is not None:
                    return m
            return None

        def recv_raw_msgpack():
            """As recv_raw, for a bus that sends msgpack: its own frames are told by their source."""
            while poll(0):
                try:
                    data, addr = recvfrom(4096)
                except (BlockingIOError, InterruptedError):
                    return None
                except OSError as exc:
                    raise can.CanOperationError(f"udp_multicast receive failed: {exc}") from exc
                if addr == own and not keep_own:
                    continue
                if data[:1] == b"\xc1" and hsize <= len(data) <= hsize + 64:
                    _, _sender, fid = unpack(data)
                    return fid, data[hsize:]
                m = from_msgpack(data)
                if m is not None:
                    return m
            return None


        def send_raw(can_id: int, data) -> None:
            """Send a classic frame ``can_id`` with ``data`` (bytes) to every member on this host."""
            h = hdr.get(can_id)
            if h is None:
                h = header(can_id)
            try:
                sendto(h + data, dest)
            except OSError as exc:
                raise can.CanOperationError(f"udp_multicast send failed: {exc}") from exc

        self.recv_raw = recv_raw if not self._msgpack else recv_raw_msgpack
        self.send_raw = send_raw if not self._msgpack else self._send_raw_msgpack

    def fast_io(self, offset) -> FastIO:
        """The timestamped fast path (module doc): ``poll(0)``, then one ``recvmsg`` of the raw
        datagram with its SO_TIMESTAMPNS, mapped through ``offset``; a msgpack datagram (a stock
        python-can sender's) is read too.  Own frames are skipped as :meth:`recv_raw` does."""
        poll = self._poll.poll
        recvmsg = self._rx.recvmsg
        unpack = _RAW_HDR.unpack_from
        hsize = _RAW_HDR.size
        port, keep_own, own = self._port, self._keep_own, self._own
        from_msgpack = self._from_msgpack
        stamp = _stamp_reader(offset)
        msgpack_out = self._msgpack
        kernel_ts = self._kernel_ts

        def recv():
            while poll(0):
                try:
                    data, anc, _fl, addr = recvmsg(hsize + 64, 64)
                except (BlockingIOError, InterruptedError):
                    return None
                except OSError as exc:
                    raise can.CanOperationError(f"udp_multicast receive failed: {exc}") from exc
                t = stamp(anc)
                if data[:1] == b"\xc1" and hsize <= len(data):
                    _, sender, fid = unpack(data)
                    if msgpack_out:
                        if addr == own and not keep_own:
                            continue
                    elif sender == port and not keep_own:
                        continue                               # our own frame
                    return fid, data[hsize:], t
                if addr == own and not keep_own:
                    continue
                m = from_msgpack(data)         # a stock sender's
                if m is not None:
                    return m[0], m[1], t
            return None

        rlist = [self._rx.fileno()]
        select_ = select.select

        def wait(timeout_s: float) -> bool:
            """Block until a frame is queued or ``timeout_s`` (microsecond resolution: select)."""
            return bool(select_(rlist, (), (), timeout_s if timeout_s > 0 else 0)[0])

        return FastIO(recv, self.send_raw, wait, kernel_ts, offset,
                      "udp_multicast raw datagrams, SO_TIMESTAMPNS" if kernel_ts else
                      "udp_multicast raw datagrams, stamped when read (no SO_TIMESTAMPNS)")

    def _send_raw_msgpack(self, can_id: int, data) -> None:
        self.send(can.Message(arbitration_id=can_id, is_extended_id=False, data=bytes(data), dlc=len(data)))

    def _from_msgpack(self, data: bytes):
        """A msgpack datagram on the fast path: ``(flagged_id, data)``, or None (malformed: counted)."""
        try:
            d = msgpack.unpackb(data, raw=False)
            m = can.Message(check=False, **d)
        except (ValueError, TypeError, KeyError, msgpack.UnpackException):
            self.malformed += 1
            return None
        return flagged_id(m), m.data

    def fileno(self) -> int:
        return self._rx.fileno() if self._rx is not None else -1

    def rx_drops(self) -> int | None:
        """Datagrams the kernel dropped for this bus's receive socket (its queue was full),
        from ``/proc/net/udp``; None where that is not readable."""
        if self._rx is None or sys.platform != "linux":
            return None
        try:
            inode = str(os.fstat(self._rx.fileno()).st_ino)
            with open("/proc/net/udp", encoding="ascii") as f:
                for line in f:
                    cols = line.split()
                    if len(cols) >= 13 and cols[9] == inode:
                        return int(cols[12])
        except (OSError, ValueError):
            return None
        return None

    def _close(self) -> None:
        for sock in (self._rx, self._tx):
            if sock is not None:
                sock.close()

    def shutdown(self) -> None:
        super().shutdown()
        self._close()
