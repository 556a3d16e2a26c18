"""A modelled CAN wire on the runs (bridge/wirebus.py, ``--wire``), injected latency on the
controller (rt_controller/inject.py, ``--inject-delay``) and the host-local bus's fast path
(bridge.bus.raw_io: raw frames, no can.Message, no exception on an empty poll).

Timing is never asserted against the machine: the wire model runs on a simulated clock here,
the real runs only check what they recorded (the injected delays, the frames, bit identity).
"""
from __future__ import annotations

import socket

import can
import numpy as np
import pytest

from bridge import codec
from bridge.bus import FLAG_EFF, FLAG_FD, FLAG_RTR, FastIO, HostLocalMulticastBus, fast_io, flagged_id, message_of, raw_io
from bridge.wire import parse_wire
from bridge.wirebus import WiredIO
from hdd_core.errors import UserError
from hdd_hil.launcher import RunRequest, run
from rt_controller.inject import parse_delay
from hdd_scenario.scenario import load_scenario
from rt_controller.simulate import run_closed_loop

C = codec.ServoCodec(0x1234)


class FakeClock:
    def __init__(self):
        self.t = 0

    def __call__(self) -> int:
        return self.t


def test_wire_releases_each_frame_after_its_time_and_queues_fifo():
    clock = FakeClock()
    inbox: list = []
    sent: list = []
    w = parse_wire("can:1000000")
    io = WiredIO(FastIO(lambda: inbox.pop(0) if inbox else None, lambda i, d: sent.append((i, d)),
                        lambda t: False, True, None, "test"), w, clock, tx_queue=3)
    p0, p1 = C.encode_position_sample(0, 1e-7), C.encode_position_sample(1, 2e-7)
    t0 = int(round(w.time_s(w.frame(codec.ID_POSITION_SAMPLE, p0)) * 1e9))
    t1 = int(round(w.time_s(w.frame(codec.ID_POSITION_SAMPLE, p1)) * 1e9))
    assert 100_000 < t0 < 140_000                 # 118..127 bits at 1 Mbit/s
    inbox += [(codec.ID_POSITION_SAMPLE, p0, 0), (codec.ID_POSITION_SAMPLE, p1, 0)]   # both arrived at 0
    assert io.recv() is None                      # both on the wire now, neither carried yet
    clock.t = t0 - 1
    assert io.recv() is None
    clock.t = t0
    assert io.recv() == (codec.ID_POSITION_SAMPLE, p0, t0)    # with the end of its wire time as arrival
    assert io.recv() is None                      # the second waited for the first: FIFO
    clock.t = t0 + t1
    assert io.recv() == (codec.ID_POSITION_SAMPLE, p1, t0 + t1)
    # own frames occupy the wire too: a frame received while ours is on it waits for it
    clock.t = 10_000_000
    cmd = C.encode_current_command(1, 0.01)
    io.send(codec.ID_CURRENT_COMMAND, cmd)
    assert sent == [(codec.ID_CURRENT_COMMAND, cmd)]
    tc = int(round(w.time_s(w.frame(codec.ID_CURRENT_COMMAND, cmd)) * 1e9))
    inbox.append((codec.ID_POSITION_SAMPLE, p0, 10_001_000))
    clock.t += 1000
    assert io.recv() is None
    clock.t = 10_000_000 + tc + t0 - 1
    assert io.recv() is None
    clock.t += 1
    assert io.recv() == (codec.ID_POSITION_SAMPLE, p0, 10_000_000 + tc + t0)
    # a full transmit queue drops what is sent (only the sender drops)
    clock.t = 20_000_000
    for _ in range(5):
        io.send(codec.ID_CURRENT_COMMAND, cmd)
    assert len(sent) == 1 + 3 and io.dropped == 2
    assert io.stats()["frames"] == 2 + 1 + 1 + 3
    # CAN FD at 1/8 Mbit/s is faster, an RTR or error frame takes no modelled time
    fd = WiredIO(FastIO(lambda: None, lambda i, d: None, lambda t: False, True, None, "test"),
                 parse_wire("canfd:1000000:8000000"), clock)
    assert 30_000 < fd.wire_ns(codec.ID_POSITION_SAMPLE, p0) < t0 / 2
    assert io.wire_ns(codec.ID_POSITION_SAMPLE | FLAG_RTR, b"") == 0


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_host_local_fast_path_raw_frames_and_both_formats():
    port = _port()
    a = HostLocalMulticastBus("239.74.163.2", port)
    b = HostLocalMulticastBus("239.74.163.2", port)
    old = HostLocalMulticastBus("239.74.163.2", port, wire="msgpack")
    try:
        ra, sa = raw_io(a)
        rb, _ = raw_io(b)
        assert rb() is None and ra() is None            # empty: None, no exception
        sa(0x110, b"\x01" * 8)
        ext = can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"x")
        a.send(ext)
        import time
        deadline = time.monotonic() + 2
        got = []
        while len(got) < 2 and time.monotonic() < deadline:
            f = rb()
            if f is not None:
                got.append(f)
        assert got[0] == (0x110, b"\x01" * 8)
        assert got[1] == (0x1ABCDE | FLAG_EFF, b"x")    # flags in the id: never equal to a servo id
        assert ra() is None                              # its own frames are dropped
        m = old.recv(1.0)                                # python-can's recv decodes the raw datagram
        while m is not None and m.arbitration_id != 0x110:
            m = old.recv(1.0)
        assert m is not None and bytes(m.data) == b"\x01" * 8 and not m.is_extended_id
        old.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=b"\x02" * 8))   # msgpack datagram
        deadline = time.monotonic() + 2
        f = None
        while f is None and time.monotonic() < deadline:
            f = rb()
            if f is not None and f[0] != 0x100:
                f = None
        assert f == (0x100, b"\x02" * 8)
        # message_of / flagged_id round trip, FD too
        fdm = can.Message(arbitration_id=0x123, is_fd=True, data=bytes(12), is_extended_id=False)
        assert flagged_id(fdm) == 0x123 | FLAG_FD
        back = message_of(flagged_id(fdm), fdm.data)
        assert back.is_fd and back.arbitration_id == 0x123 and len(back.data) == 12
    finally:
        for bus in (a, b, old):
            bus.shutdown()


def test_inject_delay_distributions_and_bad_specs(tmp_path):
    d = parse_delay("fixed:25").draw_ns(100, 1)
    assert np.all(d == 25_000)
    u = parse_delay("uniform:10:30").draw_ns(5000, 1)
    assert u.min() >= 10_000 and u.max() <= 30_000 and abs(u.mean() - 20_000) < 500
    assert np.array_equal(u, parse_delay("uniform:10:30").draw_ns(5000, 1))     # seeded
    h = tmp_path / "h.txt"
    h.write_text("# delay_us weight\n5 3\n50 1\n")
    hd = parse_delay(f"hist:{h}").draw_ns(8000, 2)
    assert set(np.unique(hd)) == {5_000, 50_000} and abs(np.mean(hd == 5_000) - 0.75) < 0.03
    for bad in ("fixed", "fixed:-1", "uniform:5", "uniform:9:3", "gauss:1", f"hist:{tmp_path / 'none'}", "fixed:1e9"):
        with pytest.raises(UserError):
            parse_delay(bad)


def _bus() -> str:
    return f"udp_multicast:239.74.163.2:{_port()}"


def test_lockstep_over_a_modelled_wire_is_still_simulate_bit_for_bit():
    res = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", bus=_bus(), wire="can:1000000",
                         duration_s=0.01))
    ref = run_closed_loop(load_scenario("set1", duration_s=0.01), "idcarc")
    assert np.array_equal(res.record.y_m, ref.y_m) and np.array_equal(res.record.u, ref.u)
    w = res.summary["details"]["wire"]
    assert w["plant"]["spec"] == "can:1000000" and w["plant"]["frames"] >= 2 * ref.n_valid
    assert w["plant"]["dropped"] == 0 and w["controller"]["dropped"] == 0
    # every round trip carried two frames on the modelled wire (> 2 x 100 us at 1 Mbit/s)
    pc = res.plant
    n = ref.n_valid
    rtt = (pc["arrival_ns"][:n] - pc["tick_ns"][:n]) / 1e3
    assert np.median(rtt) > 200.0


def test_realtime_with_injected_delay_records_it():
    res = run(RunRequest(controller="idcarc", scenario="timing", rate_hz=5_000, duration_s=0.3, bus=_bus(),
                         inject_delay="fixed:60", timeout_s=5.0))
    inj = res.summary["details"]["inject_delay"]
    assert inj["spec"] == "fixed:60" and inj["injected_us"]["p50"] == pytest.approx(60.0)
    cc = res.controller
    ok = cc["rx_ns"] >= 0
    assert np.all(cc["inject_ns"][ok] == 60_000)
    sent = ok & (cc["tx_ns"] >= 0)
    # each command left at least the injected delay after its sample was received
    assert np.all(cc["tx_ns"][sent] - cc["rx_ns"][sent] >= 60_000)
    with pytest.raises(UserError):
        run(RunRequest(controller="idcarc", scenario="timing", bus=_bus(), inject_delay="uniform:3"))
    with pytest.raises(UserError):
        run(RunRequest(controller="idcarc", scenario="timing", bus=_bus(), wire="can:3000000"))


def test_fast_io_gives_the_kernel_receive_time_not_the_read_time():
    """bridge.bus.fast_io on the host-local bus: every frame comes with the kernel's receive time
    (SO_TIMESTAMPNS, on CLOCK_MONOTONIC): a frame read 30 ms after it arrived still says when it
    arrived. Own frames are dropped by the kernel (a socket filter), not read."""
    import time

    from hdd_core.rt import clock_ns

    port = _port()
    a = HostLocalMulticastBus("239.74.163.2", port)
    b = HostLocalMulticastBus("239.74.163.2", port)
    try:
        fa, fb = fast_io(a), fast_io(b)
        assert fb.kernel_ts and "SO_TIMESTAMPNS" in fb.how
        assert a._own_filter and b._own_filter
        assert fb.recv() is None and not fb.wait(0.001)
        t_send = clock_ns()
        fa.send(0x110, b"\x07" * 8)
        time.sleep(0.03)
        t_read = clock_ns()
        assert fb.wait(0.5)
        f = fb.recv()
        assert f is not None and f[:2] == (0x110, b"\x07" * 8)
        assert t_send <= f[2] < t_read - 20_000_000     # it arrived at once, was read 30 ms later
        assert fa.recv() is None                        # its own frame never reached its socket
        assert b.rx_drops() == 0
    finally:
        a.shutdown()
        b.shutdown()
