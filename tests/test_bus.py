"""bridge.bus (spec, choice, host-local multicast) and bridge.buslog."""
from __future__ import annotations

import importlib.util
import multiprocessing as mp
import socket
from pathlib import Path
from typing import Any

import can
import pytest

from bridge import codec
from bridge.bus import (
    DEFAULT_GROUP,
    DEFAULT_PORT,
    BusSpec,
    HostLocalMulticastBus,
    SystemProbe,
    choose_bus,
    open_bus,
    parse_bus_spec,
)
from bridge.buslog import open_bus_log, read_bus_log
from hdd_core.errors import UserError

C = codec.ServoCodec()    # the default data ID

HAVE_VCAN = Path("/sys/class/net/vcan0").exists()


def free_port() -> int:
    """A UDP port nobody on this host uses now, so parallel runs do not hear each other."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class FakeProbe:
    def __init__(self, state: str = "absent", create: str | None = "not root", config: dict | None = None):
        self.state, self.create, self.config = state, create, config
        self.created: list[str] = []

    def python_can_config(self) -> dict[str, Any] | None:
        return None if self.config is None else dict(self.config)

    def netdev_state(self, name: str) -> str:
        return self.state

    def create_vcan(self, name: str) -> str | None:
        self.created.append(name)
        return self.create


# --- parse_bus_spec ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "spec"),
    [
        ("auto", BusSpec("auto")),
        (" auto ", BusSpec("auto")),
        ("socketcan:vcan0", BusSpec("socketcan", "vcan0")),
        ("socketcan:can1", BusSpec("socketcan", "can1")),
        ("udp_multicast", BusSpec("udp_multicast", DEFAULT_GROUP)),          # port: chosen by choose_bus
        ("udp_multicast:239.1.2.3", BusSpec("udp_multicast", "239.1.2.3")),
        ("udp_multicast:239.1.2.3:5000", BusSpec("udp_multicast", "239.1.2.3:5000")),
        ("virtual:servo", BusSpec("virtual", "servo")),
        ("pcan:PCAN_USBBUS1", BusSpec("pcan", "PCAN_USBBUS1")),
    ],
)
def test_parse_bus_spec_good(text: str, spec: BusSpec) -> None:
    assert parse_bus_spec(text) == spec


def test_a_run_gets_its_own_free_port_unless_one_is_named() -> None:
    """Standalone nodes share the default port; the launcher (own_port) draws a free one per
    run, never one a socket on this host holds, and keeps a port the user named."""
    assert choose_bus("udp_multicast").channel == f"{DEFAULT_GROUP}:{DEFAULT_PORT}"
    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    held.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    held.bind((DEFAULT_GROUP, 0))                      # as a bus's receive socket binds
    try:
        from bridge.bus import port_is_free

        assert not port_is_free(DEFAULT_GROUP, held.getsockname()[1])
        ports = {int(choose_bus("udp_multicast", own_port=True).channel.rsplit(":", 1)[1]) for _ in range(20)}
        assert len(ports) > 1 and DEFAULT_PORT not in ports and held.getsockname()[1] not in ports
        assert all(20000 <= q <= 32767 for q in ports)
    finally:
        held.close()
    assert choose_bus("udp_multicast:239.1.2.3:5000", own_port=True).channel == "239.1.2.3:5000"


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("", "empty"),
        ("   ", "empty"),
        ("nosuchbus:x", "unknown interface"),
        ("Auto", "unknown interface"),
        ("socketcan", "needs a channel"),
        ("socketcan:", "needs a channel"),
        ("socketcan:much_too_long_name0", "network device"),
        ("udp_multicast:ff15::1", "IPv6"),
        ("udp_multicast:[ff15::1]:43113", "IPv6"),
        ("udp_multicast:10.1.2.3", "not an IPv4 multicast"),
        ("udp_multicast:my.host", "names are not resolved"),
        ("udp_multicast:239.1.2.3:0", "1..65535"),
        ("udp_multicast:239.1.2.3:70000", "1..65535"),
        ("udp_multicast:239.1.2.3:x", "1..65535"),
    ],
)
def test_parse_bus_spec_bad(text: str, why: str) -> None:
    with pytest.raises(UserError) as err:
        parse_bus_spec(text)
    msg = str(err.value)
    assert why in msg and repr(text) in msg and "\n" not in msg


# --- choice with a faked probe ------------------------------------------------------------
def test_auto_uses_vcan0_when_up() -> None:
    probe = FakeProbe(state="up")
    choice = choose_bus("auto", probe=probe)
    assert (choice.interface, choice.channel, choice.probed) == ("socketcan", "vcan0", True)
    assert probe.created == [] and "exists" in choice.reason


def test_auto_creates_vcan0_when_allowed() -> None:
    probe = FakeProbe(state="absent", create=None)
    choice = choose_bus("auto", probe=probe)
    assert (choice.interface, choice.channel) == ("socketcan", "vcan0")
    assert probe.created == ["vcan0"] and "created" in choice.reason


def test_auto_brings_vcan0_up() -> None:
    choice = choose_bus("auto", probe=FakeProbe(state="down", create=None))
    assert choice.spec == "socketcan:vcan0" and "brought it up" in choice.reason


def test_auto_falls_back_to_host_local_multicast() -> None:
    probe = FakeProbe(state="absent", create="Error: Unknown device type.")
    bus, choice = open_bus("auto", node="plant", probe=probe)
    try:
        assert (choice.interface, choice.channel) == ("udp_multicast", f"{DEFAULT_GROUP}:{DEFAULT_PORT}")
        assert "Unknown device type" in choice.reason and "TTL 0" in choice.reason and "\n" not in choice.reason
        assert isinstance(bus, HostLocalMulticastBus)
        assert bus.hop_limit == 0
        assert bus._tx.family == socket.AF_INET and bus._rx.family == socket.AF_INET
        assert bus._tx.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF) == 0x0100007F  # 127.0.0.1
        assert bus._ids == {codec.ID_RUN_CONTROL, codec.ID_CURRENT_COMMAND}  # plant default
    finally:
        bus.shutdown()


def test_auto_not_a_can_device_is_not_touched() -> None:
    probe = FakeProbe(state="not-can", create=None)
    assert choose_bus("auto", probe=probe).interface == "udp_multicast" and probe.created == []


@pytest.mark.skipif(HAVE_VCAN, reason="a real vcan0 would open")
def test_auto_falls_back_when_vcan0_will_not_open() -> None:
    bus, choice = open_bus("auto", node="controller", probe=FakeProbe(state="up"), receive_ids=None)
    try:
        assert choice.interface == "udp_multicast" and "socketcan:vcan0 could not be opened" in choice.reason
    finally:
        bus.shutdown()


@pytest.mark.skipif(HAVE_VCAN, reason="a real vcan0 would open")
def test_explicit_socketcan_failure_is_a_user_error() -> None:
    with pytest.raises(UserError, match="socketcan:vcan0 could not be opened"):
        open_bus("socketcan:vcan0", node="plant")


def test_python_can_config_is_honoured_by_auto() -> None:
    probe = FakeProbe(state="up", config={"interface": "virtual", "channel": "cfgtest", "bitrate": 500000})
    bus, choice = open_bus("auto", node="plant", probe=probe)
    try:
        assert (choice.interface, choice.channel) == ("virtual", "cfgtest")
        assert "CAN_INTERFACE=virtual" in choice.reason and choice.options == {"bitrate": 500000}
        assert bus.channel_info.endswith("cfgtest")
    finally:
        bus.shutdown()


@pytest.mark.parametrize(
    ("config", "why"),
    [
        ({"interface": "udp_multicast", "channel": None, "hop_limit": 1}, "hop_limit=1 refused"),
        ({"interface": "udp_multicast", "channel": "ff15::1"}, "IPv6"),
    ],
)
def test_python_can_config_cannot_widen_multicast(config: dict, why: str) -> None:
    with pytest.raises(UserError, match=why):
        choose_bus("auto", probe=FakeProbe(config=config))


def test_python_can_config_multicast_defaults_to_ipv4_group() -> None:
    choice = choose_bus("auto", probe=FakeProbe(config={"interface": "udp_multicast", "channel": None, "hop_limit": 0}))
    assert choice.channel == f"{DEFAULT_GROUP}:{DEFAULT_PORT}"


def test_system_probe_reads_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CONFIG", raising=False)
    assert SystemProbe().python_can_config() is None
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "envtest")
    config = SystemProbe().python_can_config()
    assert config is not None and (config["interface"], config["channel"]) == ("virtual", "envtest")
    monkeypatch.setenv("CAN_INTERFACE", "nosuchbus")
    with pytest.raises(UserError, match="nosuchbus"):
        SystemProbe().python_can_config()


def test_nonzero_hop_limit_refused() -> None:
    with pytest.raises(UserError, match="hop_limit=1 refused"):
        HostLocalMulticastBus(DEFAULT_GROUP, free_port(), hop_limit=1)
    with pytest.raises(UserError, match="hop_limit=2 refused"):
        open_bus(f"udp_multicast:{DEFAULT_GROUP}:{free_port()}", node="plant", hop_limit=2)


# --- a real host-local exchange between two processes --------------------------------------
def _controller(spec: str, ready: Any, out: Any) -> None:
    bus, _ = open_bus(spec, node="controller")  # default: RunControl + PositionSample only
    try:
        ready.set()
        msg = bus.recv(5.0)  # the plant's heartbeat, sent first, must be filtered out
        assert msg is not None, "no PositionSample"
        seq, y, flags = C.decode_position_sample(msg.data)
        data = C.encode_current_command(seq, -y * 1e4, codec.MODE_TRACK_FOLLOW)
        bus.send(can.Message(arbitration_id=codec.ID_CURRENT_COMMAND, data=data, is_extended_id=False))
        out.put(("got", msg.arbitration_id, seq, y, flags))
        out.put(("after", bus.recv(0.3)))  # its own command must not come back
    finally:
        bus.shutdown()


def test_two_processes_exchange_and_never_hear_themselves() -> None:
    spec = f"udp_multicast:{DEFAULT_GROUP}:{free_port()}"
    plant, choice = open_bus(spec, node="plant", receive_ids=None)  # every id: own frames would show
    ctx = mp.get_context("spawn")
    ready, out = ctx.Event(), ctx.Queue()
    child = ctx.Process(target=_controller, args=(spec, ready, out), daemon=True)
    child.start()
    try:
        assert ready.wait(20), "controller did not start"
        y = 1234 * codec.POSITION_LSB_M
        hb = C.encode_heartbeat(codec.NODE_PLANT, codec.STATE_RUNNING, 0, 0, 10)
        plant.send(can.Message(arbitration_id=codec.ID_HEARTBEAT_PLANT, data=hb, is_extended_id=False))
        ps = C.encode_position_sample(42, y, codec.PS_REALTIME)
        plant.send(can.Message(arbitration_id=codec.ID_POSITION_SAMPLE, data=ps, is_extended_id=False))
        reply = plant.recv(5.0)
        assert reply is not None and reply.arbitration_id == codec.ID_CURRENT_COMMAND
        seq, u, mode, status = C.decode_current_command(reply.data, 42)
        assert (seq, mode, status) == (42, codec.MODE_TRACK_FOLLOW, 0)
        assert u == codec.quantize_current(-y * 1e4)
        assert out.get(timeout=5) == ("got", codec.ID_POSITION_SAMPLE, 42, y, codec.PS_REALTIME)
        assert out.get(timeout=5) == ("after", None)
        assert plant.recv(0.2) is None  # neither its heartbeat nor its sample came back
        child.join(5)
        assert child.exitcode == 0
    finally:
        plant.shutdown()
        if child.is_alive():
            child.kill()


def test_receive_own_messages_on_request_and_filters() -> None:
    port = free_port()
    with HostLocalMulticastBus(DEFAULT_GROUP, port, receive_own_messages=True) as bus:
        bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        back = bus.recv(1.0)
        assert back is not None and (back.arbitration_id, bytes(back.data)) == (0x123, b"\x01")
        # a mask filter goes through python-can's software filtering
        bus.set_filters([{"can_id": 0x100, "can_mask": 0x700}])
        assert bus._ids is None
        bus.send(can.Message(arbitration_id=0x200, is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x1AB, is_extended_id=False))
        got = bus.recv(1.0)
        assert got is not None and got.arbitration_id == 0x1AB


def test_foreign_datagrams_are_dropped() -> None:
    port = free_port()
    with HostLocalMulticastBus(DEFAULT_GROUP, port) as bus:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
            s.sendto(b"not msgpack \xc1", (DEFAULT_GROUP, port))
            s.sendto(b"unicast", ("127.0.0.1", port))
        assert bus.recv(0.3) is None
        assert bus.malformed == 1  # the unicast one never reached the group socket


# --- bus logs ------------------------------------------------------------------------------
FRAMES = [
    can.Message(timestamp=1_700_000_000.5 + i * 1e-4, arbitration_id=aid, data=data, is_extended_id=False)
    for i, (aid, data) in enumerate(
        [
            (codec.ID_POSITION_SAMPLE, C.encode_position_sample(1, 1e-6, codec.PS_REALTIME)),
            (codec.ID_CURRENT_COMMAND, C.encode_current_command(1, -0.25, codec.MODE_SEEK)),
            (codec.ID_RUN_CONTROL, C.encode_run_control(codec.RUN_STOP)),
            (codec.ID_HEARTBEAT_CONTROLLER, C.encode_heartbeat(codec.NODE_CONTROLLER, codec.STATE_RUNNING, 1, 3, 1234)),
        ]
    )
]


@pytest.mark.parametrize("suffix", [".log", ".blf", ".asc", ".trc", ".csv", ".db", ".log.gz", ".trc.gz", ".csv.gz"])
def test_bus_log_round_trip(tmp_path: Path, suffix: str) -> None:
    """Every format python-can writes and reads (``can.Logger`` / ``can.LogReader``)."""
    path = tmp_path / f"bus{suffix}"
    with open_bus_log(path, channel="udp_multicast:239.74.163.2:43113") as writer:
        for frame in FRAMES:
            writer(frame)
    back = list(read_bus_log(path))
    assert [(m.arbitration_id, m.is_extended_id, m.dlc, bytes(m.data)) for m in back] == [
        (m.arbitration_id, m.is_extended_id, m.dlc, bytes(m.data)) for m in FRAMES
    ]
    t0 = FRAMES[0].timestamp
    for got, sent in zip(back, FRAMES):
        assert got.timestamp - back[0].timestamp == pytest.approx(sent.timestamp - t0, abs=2e-6)
    # .asc keeps the start time to 1 ms only (format header); the others to 1 us
    assert back[0].timestamp == pytest.approx(t0, abs=1e-3 if suffix == ".asc" else 2e-6)


def test_bus_log_channel_is_the_bus_in_candump_logs(tmp_path: Path) -> None:
    from bridge.buslog import channel_name

    assert channel_name("socketcan", "vcan0") == "vcan0"
    name = channel_name("udp_multicast", "239.74.163.2:43113")
    assert name == "udp_multicast:239.74.163.2:43113"
    for suffix in (".log", ".log.gz"):
        path = tmp_path / f"bus{suffix}"
        with open_bus_log(path, channel=name) as writer:
            for frame in FRAMES:
                writer(frame)
        assert {m.channel for m in read_bus_log(path)} == {name}
    if importlib.util.find_spec("asammdf") is None:       # python-can's .mf4 needs it: one line, not a traceback
        with pytest.raises(UserError, match="mf4"):
            open_bus_log(tmp_path / "bus.mf4")


def test_bus_log_unknown_suffix(tmp_path: Path) -> None:
    for name in ("bus.xyz", "bus", "bus.txt", "bus.blf.gz"):
        with pytest.raises(UserError, match="unknown bus log suffix"):
            open_bus_log(tmp_path / name)
        with pytest.raises(UserError, match="unknown bus log suffix"):
            list(read_bus_log(tmp_path / name))
    with pytest.raises(UserError, match="cannot read"):
        list(read_bus_log(tmp_path / "missing.log"))
