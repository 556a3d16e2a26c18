"""The servo bus on real SocketCAN (vcan0, and vcan1 with mtu 72 for CAN FD).

Skipped as a whole where the host has no vcan (see conftest.py); there
``tests/test_vcan_vm.py`` runs this file inside a qemu VM whose kernel has it.
Everything a frame carries is checked against the kernel's own view, a raw
``AF_CAN`` socket (``struct can_frame`` / ``struct canfd_frame``), not against
python-can's idea of it.
"""
from __future__ import annotations

import importlib.util
import math
import socket
import struct
import time

import can
import pytest

from bridge import codec, dbc_path
from bridge.bus import DEFAULT_RECEIVE_IDS, choose_bus

from .conftest import DRAIN_S, FRAME_TIMEOUT_S, IN_VM, netdev_mtu

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame: can_id, len, pad/res0/len8_dlc, data[8]
CANFD_FRAME = struct.Struct("=IBBBB64s")  # struct canfd_frame: can_id, len, flags, res0, res1, data[64]
CANFD_BRS = 0x01

# (id, payload, decoder, decoded) for every message of the servo bus, including the range ends.
LSB_P, LSB_C = codec.POSITION_LSB_M, codec.CURRENT_LSB_A
X = codec.ServoCodec(0x1234)
SERVO_FRAMES = [
    (codec.ID_POSITION_SAMPLE, X.encode_position_sample(0x1_0005, codec.POSITION_MAX_M, codec.PS_REALTIME),
     lambda d: X.decode_position_sample(d, 0x1_0004), (0x1_0005, codec.POSITION_MAX_M, codec.PS_REALTIME)),
    (codec.ID_POSITION_SAMPLE, X.encode_position_sample(0xFFFF, codec.POSITION_MIN_M, codec.PS_SAFE_STATE),
     lambda d: X.decode_position_sample(d, 0xFFFE), (0xFFFF, codec.POSITION_MIN_M, codec.PS_SAFE_STATE)),
    (codec.ID_POSITION_SAMPLE, X.encode_position_sample(7, 1.0, codec.PS_LATE_COMMAND),
     lambda d: X.decode_position_sample(d, 6), (7, codec.POSITION_MAX_M, codec.PS_LATE_COMMAND | codec.PS_SATURATED)),
    (codec.ID_POSITION_SAMPLE, X.encode_position_sample(42, -123_456 * LSB_P),
     lambda d: X.decode_position_sample(d, 41), (42, -123_456 * LSB_P, 0)),
    (codec.ID_CURRENT_COMMAND, X.encode_current_command(42, -0.123456789, codec.MODE_SEEK, codec.CC_CLAMPED),
     lambda d: X.decode_current_command(d, 42), (42, -123_456_789 * LSB_C, codec.MODE_SEEK, codec.CC_CLAMPED)),
    (codec.ID_CURRENT_COMMAND, X.encode_current_command(1, math.inf, codec.MODE_TRACK_FOLLOW),
     lambda d: X.decode_current_command(d, 1), (1, codec.CURRENT_MAX_A, codec.MODE_TRACK_FOLLOW, codec.CC_SATURATED)),
    (codec.ID_CURRENT_COMMAND, X.encode_current_command(2, codec.CURRENT_MIN_A),
     lambda d: X.decode_current_command(d, 2), (2, codec.CURRENT_MIN_A, codec.MODE_IDLE, 0)),
    (codec.ID_RUN_CONTROL, X.encode_run_control(codec.RUN_START, 0xDEADBEEF, codec.NODE_PLANT),
     lambda d: X.decode_run_control(d)[:3], (codec.RUN_START, codec.NODE_PLANT, 0xDEADBEEF)),
    (codec.ID_HEARTBEAT_PLANT, X.encode_heartbeat(codec.NODE_PLANT, codec.STATE_RUNNING, codec.HB_REALTIME, 65537,
                                                  2**24 + 9),
     lambda d: X.decode_heartbeat(d, codec.NODE_PLANT)[:4], (codec.STATE_RUNNING, codec.HB_REALTIME, 1, 9)),
    (codec.ID_HEARTBEAT_CONTROLLER, X.encode_heartbeat(codec.NODE_CONTROLLER, codec.STATE_FAULT, 0, 0, 123),
     lambda d: X.decode_heartbeat(d, codec.NODE_CONTROLLER)[:4], (codec.STATE_FAULT, 0, 0, 123)),
]


def raw_recv(sock: socket.socket) -> tuple[int, int, bytes]:
    """One classic frame from a raw socket: (can_id with flags, len, data[:len])."""
    frame = sock.recv(CAN_FRAME.size)
    assert len(frame) == CAN_FRAME.size, f"not a classic can_frame ({len(frame)} bytes)"
    can_id, length, data = CAN_FRAME.unpack(frame)
    return can_id, length, data[:length]


def raw_send(sock: socket.socket, can_id: int, data: bytes) -> None:
    sock.send(CAN_FRAME.pack(can_id, len(data), data.ljust(8, b"\0")))


def drain(bus: can.BusABC, wait: float = DRAIN_S) -> list[can.Message]:
    """Every frame the bus delivers until ``wait`` seconds pass with none."""
    got = []
    while (msg := bus.recv(timeout=wait)) is not None:
        got.append(msg)
    return got


def kernel_filters(bus: can.BusABC) -> list[tuple[int, int]]:
    """The CAN_RAW_FILTER list the kernel holds for this python-can socketcan bus."""
    raw = bus.socket.getsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, 8 * 64)
    words = struct.unpack(f"={len(raw) // 4}I", raw)
    return list(zip(words[::2], words[1::2]))


# --- auto -----------------------------------------------------------------------------------
def test_auto_picks_socketcan_vcan0(monkeypatch: pytest.MonkeyPatch, open_node) -> None:
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CONFIG", raising=False)
    choice = choose_bus("auto")
    assert (choice.interface, choice.channel, choice.spec) == ("socketcan", "vcan0", "socketcan:vcan0")
    assert choice.reason.startswith("socketcan:vcan0: "), choice.reason
    bus, opened = open_node("auto", node="controller")
    assert opened.spec == "socketcan:vcan0", opened.reason
    assert isinstance(bus, can.interfaces.socketcan.SocketcanBus)
    assert bus.channel == "vcan0"
    print(f"auto -> {opened.reason}")


# --- bit-exact frames --------------------------------------------------------------------------
def test_codec_frames_are_bit_exact_on_a_raw_socket(raw_socket, open_node) -> None:
    raw = raw_socket("vcan0")
    bus, _ = open_node("socketcan:vcan0", node="launcher", receive_ids=None)
    for can_id, payload, decode, decoded in SERVO_FRAMES:
        assert len(payload) == codec.DLC
        bus.send(can.Message(arbitration_id=can_id, data=payload, is_extended_id=False))
        got_id, length, data = raw_recv(raw)
        assert got_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG) == 0, hex(got_id)
        assert (got_id, length, data) == (can_id, codec.DLC, payload)
        assert decode(data) == decoded


def test_raw_socket_frames_are_decoded_by_the_codec(raw_socket, open_node) -> None:
    raw = raw_socket("vcan0")
    plant, _ = open_node("socketcan:vcan0", node="plant")
    ctrl, _ = open_node("socketcan:vcan0", node="controller")
    # laid out by hand (little-endian), the CRC computed by crccheck-free reference code here,
    # not by the codec under test
    def crc(can_id: int, fresh: int, body: bytes) -> int:
        c = 0
        for b in bytes([0x34, 0x12, can_id & 0xFF, can_id >> 8, fresh]) + body:
            c ^= b
            for _ in range(8):
                c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        return c

    body = bytes([0x4 | 0x50]) + (0x1234).to_bytes(2, "little") + (-123_456).to_bytes(4, "little", signed=True)
    pos = bytes([crc(codec.ID_POSITION_SAMPLE, 0, body)]) + body
    body = bytes([0xE | 3 << 4 | 1 << 6]) + (0xFFFE).to_bytes(2, "little") + (2_000_000_000).to_bytes(4, "little",
                                                                                                   signed=True)
    cmd = bytes([crc(codec.ID_CURRENT_COMMAND, 0, body)]) + body
    body = bytes([codec.RUN_STOP << 4, 0, 0]) + (0xCAFEF00D).to_bytes(4, "little")
    run = bytes([crc(codec.ID_RUN_CONTROL, 0, body)]) + body
    raw_send(raw, codec.ID_POSITION_SAMPLE, pos)
    raw_send(raw, codec.ID_CURRENT_COMMAND, cmd)
    raw_send(raw, codec.ID_RUN_CONTROL, run)

    def one(bus: can.BusABC, can_id: int) -> can.Message:
        msg = bus.recv(timeout=FRAME_TIMEOUT_S)
        assert msg is not None, f"no frame {can_id:#x}"
        assert (msg.arbitration_id, msg.dlc, msg.is_extended_id, msg.is_fd, msg.is_remote_frame) == (
            can_id, 8, False, False, False)
        assert msg.channel == "vcan0"
        return msg

    assert X.read_position_sample(one(ctrl, codec.ID_POSITION_SAMPLE), 0x1233) == (
        0, 0x1234, -123_456 * LSB_P, codec.PS_REALTIME | codec.PS_SATURATED)
    assert X.read_run_control(one(ctrl, codec.ID_RUN_CONTROL))[:4] == (0, codec.RUN_STOP, 0, 0xCAFEF00D)
    assert X.read_current_command(one(plant, codec.ID_CURRENT_COMMAND), 0xFFFE) == (
        0, 0xFFFE, 2_000_000_000 * LSB_C, codec.MODE_TRACK_FOLLOW, codec.CC_CLAMPED)
    assert X.read_run_control(one(plant, codec.ID_RUN_CONTROL))[:4] == (0, codec.RUN_STOP, 0, 0xCAFEF00D)


# --- kernel filters ------------------------------------------------------------------------------
def test_kernel_filters_deliver_only_the_ids_asked_for(raw_socket, open_node) -> None:
    raw = raw_socket("vcan0")
    asked = {
        "plant": DEFAULT_RECEIVE_IDS["plant"],
        "controller": DEFAULT_RECEIVE_IDS["controller"],
        "monitor": frozenset({codec.ID_HEARTBEAT_PLANT, codec.ID_HEARTBEAT_CONTROLLER}),
    }
    buses = {
        "plant": open_node("socketcan:vcan0", node="plant")[0],
        "controller": open_node("socketcan:vcan0", node="controller")[0],
        "monitor": open_node("socketcan:vcan0", node="monitor", receive_ids=asked["monitor"])[0],
    }
    for name, bus in buses.items():  # the filters live in the kernel, one exact 11-bit match each
        held = kernel_filters(bus)
        assert sorted(can_id for can_id, _ in held) == sorted(asked[name]), name
        assert {mask for _, mask in held} == {CAN_EFF_FLAG | 0x7FF}, name
    standard = [codec.ID_RUN_CONTROL, codec.ID_CURRENT_COMMAND, codec.ID_POSITION_SAMPLE,
                codec.ID_HEARTBEAT_PLANT, codec.ID_HEARTBEAT_CONTROLLER, 0x000, 0x123, 0x111, 0x7FF]
    for i, can_id in enumerate(standard):
        raw_send(raw, can_id, bytes([i]) * 8)
    # the same ids as 29-bit frames must not match the 11-bit filters
    for can_id in (codec.ID_CURRENT_COMMAND, codec.ID_POSITION_SAMPLE, codec.ID_RUN_CONTROL):
        raw_send(raw, can_id | CAN_EFF_FLAG, b"\xee" * 8)
    for name, bus in buses.items():
        got = drain(bus)
        assert all(not m.is_extended_id for m in got), name
        ids = [m.arbitration_id for m in got]
        assert sorted(ids) == sorted(asked[name]), f"{name} got {[hex(i) for i in ids]}"
        for m in got:
            assert bytes(m.data) == bytes([standard.index(m.arbitration_id)]) * 8


def test_a_node_never_receives_its_own_frames(open_node) -> None:
    a, _ = open_node("socketcan:vcan0", node="controller")
    b, _ = open_node("socketcan:vcan0", node="controller")
    a.send(can.Message(arbitration_id=codec.ID_POSITION_SAMPLE, data=X.encode_position_sample(1, 0.0),
                       is_extended_id=False))
    assert [m.arbitration_id for m in drain(b)] == [codec.ID_POSITION_SAMPLE]
    assert drain(a) == []


def test_the_fast_path_reads_socketcan_with_the_kernels_receive_time(open_node) -> None:
    """bridge.bus.fast_io on python-can's socketcan bus reads its raw socket itself: every frame with
    the kernel's receive time (SO_TIMESTAMPNS on CLOCK_MONOTONIC), not the time it was read; and
    its send reaches a stock python-can reader bit for bit."""
    from bridge.bus import fast_io
    from hdd_core.rt import clock_ns

    a, _ = open_node("socketcan:vcan0", node="plant")          # its kernel filters: commands, RunControl
    b, _ = open_node("socketcan:vcan0", node="controller")     # samples, RunControl
    fa, fb = fast_io(a), fast_io(b)
    assert fb.kernel_ts and "SO_TIMESTAMPNS" in fb.how and "socketcan vcan0" in fb.how
    assert fb.recv() is None
    payload = X.encode_position_sample(9, 1e-7)
    t_send = clock_ns()
    fa.send(codec.ID_POSITION_SAMPLE, payload)
    time.sleep(0.3)                         # the guest is slow: read it long after it arrived
    t_read = clock_ns()
    assert fb.wait(FRAME_TIMEOUT_S)
    fid, data, t = fb.recv()
    assert (fid, bytes(data)) == (codec.ID_POSITION_SAMPLE, payload)
    assert t_send <= t < t_read - 200_000_000, (t_send, t, t_read)
    assert fa.recv() is None                 # its own frame is not looped back to it
    fb.send(codec.ID_CURRENT_COMMAND, X.encode_current_command(9, 0.001))
    got = [m for m in drain(a) if m.arbitration_id == codec.ID_CURRENT_COMMAND]
    assert len(got) == 1 and bytes(got[0].data) == X.encode_current_command(9, 0.001) and not got[0].is_extended_id


# --- CAN FD ------------------------------------------------------------------------------------------
def _fd_ready() -> None:
    mtu = netdev_mtu("vcan1")
    if mtu != 72:
        pytest.skip(f"vcan1 {'absent' if mtu is None else f'has mtu {mtu}'}: CAN FD needs a vcan with mtu 72")


def test_the_dbc_is_classic_can() -> None:
    """servo_bus.dbc defines no CAN FD message today; if one is added, the FD test below
    sends it over vcan1 (and this test must be updated)."""
    cantools = pytest.importorskip("cantools")
    db = cantools.database.load_file(dbc_path())
    assert [m.name for m in db.messages if m.is_fd] == []
    assert {m.length for m in db.messages} == {8}


def test_dbc_fd_messages_cross_vcan1(raw_socket, open_node) -> None:
    cantools = pytest.importorskip("cantools")
    db = cantools.database.load_file(dbc_path())
    fd_messages = [m for m in db.messages if m.is_fd]
    if not fd_messages:
        pytest.skip("servo_bus.dbc defines no CAN FD message (all classic, 8 bytes); FD is checked raw on vcan1")
    _fd_ready()
    raw = raw_socket("vcan1", fd=True)
    bus, _ = open_node("socketcan:vcan1", node="monitor", receive_ids=None, fd=True)
    for m in fd_messages:
        values = {s.name: (s.minimum if s.minimum is not None else 0) for s in m.signals}
        data = m.encode(values)
        bus.send(can.Message(arbitration_id=m.frame_id, data=data, is_fd=True, bitrate_switch=True,
                             is_extended_id=m.is_extended_frame))
        frame = raw.recv(CANFD_FRAME.size)
        can_id, length, _flags, _, _, payload = CANFD_FRAME.unpack(frame)
        assert (can_id & 0x1FFFFFFF, payload[:length]) == (m.frame_id, data)
        assert m.decode(payload[:length]) == m.decode(data)


def test_an_fd_frame_crosses_vcan1_raw(raw_socket, open_node) -> None:
    _fd_ready()
    raw = raw_socket("vcan1", fd=True)
    bus, choice = open_node("socketcan:vcan1", node="monitor", receive_ids=None, fd=True)
    assert choice.spec == "socketcan:vcan1"
    payload = bytes(range(64))
    bus.send(can.Message(arbitration_id=0x123, data=payload, is_fd=True, bitrate_switch=True, is_extended_id=False))
    frame = raw.recv(CANFD_FRAME.size)
    assert len(frame) == CANFD_FRAME.size, "the kernel did not deliver a canfd_frame"
    can_id, length, flags, _, _, data = CANFD_FRAME.unpack(frame)
    assert (can_id, length, data) == (0x123, 64, payload)
    assert flags & CANFD_BRS
    # and the other way: a raw FD frame of 48 bytes (a valid FD length), read by python-can
    sent = bytes(range(100, 148))
    raw.send(CANFD_FRAME.pack(0x456, len(sent), CANFD_BRS, 0, 0, sent.ljust(64, b"\0")))
    msg = bus.recv(timeout=FRAME_TIMEOUT_S)
    assert msg is not None
    assert (msg.arbitration_id, msg.is_fd, msg.bitrate_switch, msg.dlc, bytes(msg.data)) == (
        0x456, True, True, 48, sent)


def test_classic_vcan0_refuses_fd_frames(raw_socket) -> None:
    mtu = netdev_mtu("vcan0")
    if mtu != 16:
        pytest.skip(f"vcan0 has mtu {mtu} (FD-capable) on this host; the VM's vcan0 is classic (mtu 16)")
    raw = raw_socket("vcan0", fd=True)
    with pytest.raises(OSError):
        raw.send(CANFD_FRAME.pack(0x123, 64, 0, 0, 0, bytes(64)))


# --- a lockstep two-process run over vcan0 ---------------------------------------------------------
RUN = {"controller": "idcarc", "scenario": "set1", "rate_hz": 20_000.0, "duration_s": 0.1}  # 2000 samples


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory: pytest.TempPathFactory):
    """One lockstep two-process run over socketcan:vcan0 with a bus log, through
    ``hdd_hil.launcher.run`` (what ``hdd-hil run --mode lockstep --bus socketcan:vcan0
    --bus-log FILE`` calls); shared by the tests below."""
    if importlib.util.find_spec("hdd_hil.launcher") is None:
        pytest.skip("hdd_hil.launcher is not built yet (issue 4): no two-process run over vcan0 to test")
    from hdd_hil import launcher

    log = tmp_path_factory.mktemp("lockstep") / "bus.log"
    req = launcher.RunRequest(controller=RUN["controller"], scenario=RUN["scenario"], mode="lockstep",
                              rate_hz=RUN["rate_hz"], duration_s=RUN["duration_s"], bus="socketcan:vcan0",
                              bus_log=str(log), timeout_s=10.0 if IN_VM else 2.0,
                              # the guest runs Python ~11x slower (and slower still on a busy host):
                              # node start-up (imports, the controller's design) takes tens of seconds
                              ready_timeout_s=150.0 if IN_VM else 60.0)
    start = time.monotonic()
    result = launcher.run(req)
    print(f"lockstep run over {result.bus.spec}: {result.summary['timing']['samples']} samples "
          f"in {time.monotonic() - start:.1f} s")
    return result, log


@pytest.fixture(scope="module")
def simulated():
    from hdd_scenario.scenario import load_scenario
    from rt_controller.simulate import run_closed_loop, summarize

    scn = load_scenario(RUN["scenario"], rate_hz=RUN["rate_hz"], duration_s=RUN["duration_s"])
    rec = run_closed_loop(scn, RUN["controller"])
    return scn, rec, summarize(scn, rec)


def _same(a, b) -> bool:
    """Equal, with NaN equal to itself."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    nan = lambda v: v is None or (isinstance(v, float) and math.isnan(v))  # noqa: E731
    return (nan(a) and nan(b)) or a == b


def test_lockstep_over_vcan0_reproduces_simulate(lockstep_run, simulated) -> None:
    import numpy as np

    result, _ = lockstep_run
    scn, rec, sim = simulated
    doc = result.summary
    assert scn.n_steps == 2000
    assert result.bus.spec == "socketcan:vcan0", result.bus.reason
    assert (doc["bus"]["interface"], doc["bus"]["channel"]) == ("socketcan", "vcan0"), doc["bus"]
    assert doc["mode"] == "lockstep"
    assert doc["timing"]["samples"] == scn.n_steps
    run = result.record
    assert run is not None and run.n_valid == rec.n_valid == scn.n_steps
    # the same sequences, sample for sample (after the bus's quantization, which simulate applies too)
    for name in ("y", "y_m", "u", "y_d", "target", "p", "mode", "theta"):
        a, b = np.asarray(getattr(run, name)), np.asarray(getattr(rec, name))
        assert a.shape == b.shape and np.array_equal(a, b), (
            f"{name}: first difference at sample {int(np.argmax(a != b)) if a.shape == b.shape else '?'}")
    assert doc["stable"] == sim["stable"] is True
    for k, v in sim["indices"].items():
        assert _same(doc["indices"][k], v), f"index {k}: run {doc['indices'][k]!r} != simulate {v!r}"
    for k, v in sim["pes"].items():
        assert _same(doc["pes"][k], v), f"pes {k}: run {doc['pes'][k]!r} != simulate {v!r}"
    f = doc["frames"]
    # every frame arrived, once; a sample the plant sent again for want of an answer (a slow
    # guest: docs/realtime.md, lockstep) is answered again: counted, never lost
    r = doc["details"]["lockstep_resent"]
    assert r["answers"] == r["samples"], r
    assert f["pos_sent"] == scn.n_steps, f
    assert f["pos_received"] == f["cmd_sent"] == f["cmd_received"] == scn.n_steps + r["samples"], f
    assert f["stale"] <= r["samples"] and f["bad"] == 0, f


def test_bus_log_reads_back_and_decodes_with_the_dbc(lockstep_run) -> None:
    cantools = pytest.importorskip("cantools")
    result, log = lockstep_run
    n = result.summary["timing"]["samples"]
    db = cantools.database.load_file(dbc_path())
    frames = list(can.LogReader(log))  # python-can's own reader, not bridge.buslog
    assert result.bus_log_frames == len(frames) > 0
    known = {m.frame_id for m in db.messages}
    assert {m.arbitration_id for m in frames} <= known, "frames the DBC does not define"
    decoded = [(m.arbitration_id, db.decode_message(m.arbitration_id, m.data, decode_choices=False))
               for m in frames]  # every frame decodes with the DBC
    pos = [d for i, d in decoded if i == codec.ID_POSITION_SAMPLE]
    cmd = [d for i, d in decoded if i == codec.ID_CURRENT_COMMAND]
    f = result.summary["frames"]
    again = result.summary["details"]["lockstep_resent"]["samples"]     # resent samples, answered again
    assert (len(pos), len(cmd)) == (f["pos_sent"] + again, f["cmd_sent"]) == (n + again, n + again)

    def once(seqs):   # a repeated sample (and its repeated answer) follows its first copy
        return [q for i, q in enumerate(seqs) if i == 0 or q != seqs[i - 1]]

    assert once([d["seq"] for d in pos]) == [k & 0xFFFF for k in range(n)]
    assert sorted(set(d["seq"] for d in cmd)) == sorted(k & 0xFFFF for k in range(n))

    def first(frames):   # each sample's first frame (a repeat carries the same payload)
        seen, out = set(), []
        for d in frames:
            if d["seq"] not in seen:
                seen.add(d["seq"])
                out.append(d)
        return out

    pos, cmd = first(pos), first(cmd)
    # the run's own records: what the controller saw and what the plant applied
    assert [d["position"] for d in pos] == [float(v) for v in result.record.y_m]
    assert [d["current"] for d in cmd] == [codec.quantize_current(float(v)) for v in result.controller["u"][:n]]
    assert [d["current"] for d in cmd] == [float(v) for v in result.record.u]
    assert {d["late_command"] for d in pos} == {0}  # lockstep: never late
    # stepped, not paced by the clock (sample 0 is built before the mode is known: not checked)
    assert {d["realtime"] for d in pos[1:]} == {0}
    beats = [d for i, d in decoded if i in (codec.ID_HEARTBEAT_PLANT, codec.ID_HEARTBEAT_CONTROLLER)]
    assert beats and {d["state"] for d in beats} <= {codec.STATE_READY, codec.STATE_RUNNING, codec.STATE_STOPPED}


# --- frames a careless or hostile tool puts on vcan0 (can-utils cansend) ----------------------------
def test_cansend_rtr_and_short_frames_during_a_lockstep_run() -> None:
    """``cansend`` of RTR frames and of 3-byte frames on 0x110, 0x100 and 0x010 while a lockstep
    run is on vcan0: both nodes count them (remote, length) and the run is still exactly the
    offline simulation."""
    import shutil
    import subprocess
    import threading

    import numpy as np

    if shutil.which("cansend") is None:
        pytest.skip("cansend (Debian can-utils) not installed; .ci/install-vm.sh installs it")
    from hdd_hil import launcher
    from hdd_scenario.scenario import load_scenario
    from rt_controller.simulate import run_closed_loop

    frames = ["110#R", "100#R", "010#R", "110#010203", "100#010203", "010#010203"]
    done = []

    def inject():
        for f in frames:
            r = subprocess.run(["cansend", "vcan0", f], capture_output=True, text=True, timeout=60)
            done.append((f, r.returncode, r.stderr.strip()))

    threads = []

    def on_start(nodes, choice):
        t = threading.Thread(target=inject, daemon=True)
        t.start()
        threads.append(t)

    req = launcher.RunRequest(controller="idcarc", scenario="set1", mode="lockstep", rate_hz=20_000.0,
                              duration_s=0.15, bus="socketcan:vcan0", timeout_s=10.0 if IN_VM else 2.0)
    res = launcher.run(req, on_start=on_start)
    for t in threads:
        t.join(60)
    assert [d[1] for d in done] == [0] * len(frames), done
    rej = res.summary["details"]["rejected"]
    for node in ("plant", "controller"):
        assert rej[node]["remote"] >= 2 and rej[node]["length"] >= 2, rej
    scn = load_scenario("set1", rate_hz=20_000.0, duration_s=0.15)
    ref = run_closed_loop(scn, "idcarc")
    assert np.array_equal(res.record.u, ref.u) and np.array_equal(res.record.y_m, ref.y_m)
