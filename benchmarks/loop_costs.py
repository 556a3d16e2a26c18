#!/usr/bin/env python3
"""Where one Python round trip goes: each piece of the servo loop's path, timed alone.

    .venv/bin/python benchmarks/loop_costs.py [--n 20000] [--json]

The pieces, in the order a round trip passes them (plant send -> controller recv, step,
send -> plant recv), each timed in a tight loop in this process (median of 5 batches, ns
per call), next to what the same step costs without python-can (a raw socket with the
8-byte payload, as benchmarks/c_ref does from C):

  poll, nothing there  bus.recv(0) on an empty HostLocalMulticastBus (BusABC.recv ->
                       _recv_internal -> recvfrom raising BlockingIOError) vs raw recvfrom
  receive a frame      bus.recv(0) with one datagram queued (recvfrom, msgpack.unpackb,
                       the dict, time.time(), can.Message(**d)) vs raw recvfrom
  send a frame         bus.send(msg) (pack_message: msgpack.packb of the message's fields,
                       sendto) vs raw sendto of 8 bytes
  codec                encode_current_command / decode_position_sample
  controller step      IDCARC on the ``timing`` scenario (the real object, as the node steps it)
  plant step           the plant emulator's Plant.step with an arrival fraction
  clock                hdd_core.rt.clock_ns (two per poll iteration in the loops)
  fast path            what the loops use since issue 14 (bridge.bus.raw_io): recv_raw() on an
                       empty bus (poll(0), no exception), recv_raw() of one raw datagram (no
                       msgpack, no can.Message), send_raw(id, data); with the payload readers
                       ServoCodec.read_*_data

The sum of one side's pieces is a lower bound of its share of the round trip: the loops
add their own bookkeeping, and on a loaded 2-core machine both processes spin, so any
other thread (the sidecars, zenoh, the kernel's softirq for loopback) takes its CPU from one
of them.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import sys
import time

try:
    import hdd_hil  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import can  # noqa: E402
import msgpack  # noqa: E402
from can.interfaces.udp_multicast.utils import pack_message  # noqa: E402

from bridge import bus as bus_mod  # noqa: E402
from bridge import codec  # noqa: E402
from bridge.bus import HostLocalMulticastBus  # noqa: E402
from hdd_core.rt import clock_ns, pin_to_core  # noqa: E402
from hdd_scenario.scenario import load_scenario  # noqa: E402
from rt_controller.simulate import make_controller  # noqa: E402
from rt_plant.plant import Plant  # noqa: E402

GROUP = "239.74.163.2"


def per_call_ns(fn, n: int, batches: int = 5, setup=None) -> float:
    """Median over batches of the mean ns per call of ``fn()`` (``setup()`` before each call,
    not timed, when given: it is timed separately and subtracted)."""
    out = []
    for _ in range(batches):
        if setup is None:
            t0 = time.perf_counter_ns()
            for _ in range(n):
                fn()
            out.append((time.perf_counter_ns() - t0) / n)
        else:
            total = 0
            for _ in range(n):
                setup()
                t0 = time.perf_counter_ns()
                fn()
                total += time.perf_counter_ns() - t0
            out.append(total / n)
    return statistics.median(out)


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def raw_pair(port: int):
    """A raw receive socket joined like HostLocalMulticastBus's, and a raw sender."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    rx.setsockopt(socket.IPPROTO_IP, 49, 0)
    rx.bind((GROUP, port))
    rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(GROUP) + socket.inet_aton("127.0.0.1"))
    rx.setblocking(False)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    tx.bind(("127.0.0.1", 0))
    return rx, tx


def measure(n: int) -> dict:
    port = _port()
    rx_bus = HostLocalMulticastBus(GROUP, port, node="controller")
    tx_bus = HostLocalMulticastBus(GROUP, port, node="plant")
    rx, tx = raw_pair(_port())
    dest = (GROUP, rx.getsockname()[1])
    cdc = codec.ServoCodec()           # bus v2 (E2E): the codec of one run's data ID
    payload = cdc.encode_position_sample(7, 1e-6, codec.PS_REALTIME)
    msg = can.Message(arbitration_id=codec.ID_POSITION_SAMPLE, data=payload, is_extended_id=False, dlc=8)
    datagram = pack_message(msg)
    out: dict = {"n": n}
    try:
        for _ in range(1000):                      # warm-up
            rx_bus.recv(0)
        out["poll_empty_bus_ns"] = per_call_ns(lambda: rx_bus.recv(0), n)

        def raw_poll():
            try:
                rx.recvfrom(64)
            except BlockingIOError:
                pass
        out["poll_empty_raw_ns"] = per_call_ns(raw_poll, n)
        out["recv_frame_bus_ns"] = per_call_ns(lambda: rx_bus.recv(0), n // 4, setup=lambda: tx_bus.send(msg))
        out["recv_frame_raw_ns"] = per_call_ns(lambda: rx.recvfrom(64), n // 4, setup=lambda: tx.sendto(payload, dest))
        out["msgpack_unpack_ns"] = per_call_ns(lambda: msgpack.unpackb(datagram, raw=False), n)
        d = msgpack.unpackb(datagram, raw=False)
        out["message_init_ns"] = per_call_ns(lambda: can.Message(check=False, **d), n)
        out["send_frame_bus_ns"] = per_call_ns(lambda: tx_bus.send(msg), n // 4)
        while rx_bus.recv(0) is not None:
            pass
        out["pack_message_ns"] = per_call_ns(lambda: pack_message(msg), n)
        out["send_raw_8_bytes_ns"] = per_call_ns(lambda: tx.sendto(payload, dest), n // 4)
        while True:
            try:
                rx.recvfrom(64)
            except BlockingIOError:
                break
        out["datagram_bytes"] = len(datagram)
        if hasattr(rx_bus, "recv_raw"):          # the fast path (absent in a tree from before it)
            recv_raw, send_raw = rx_bus.recv_raw, tx_bus.send_raw
            pid = codec.ID_POSITION_SAMPLE
            while recv_raw() is not None:
                pass
            out["poll_empty_fast_ns"] = per_call_ns(recv_raw, n)
            out["recv_frame_fast_ns"] = per_call_ns(recv_raw, n // 4, setup=lambda: send_raw(pid, payload))
            out["send_frame_fast_ns"] = per_call_ns(lambda: send_raw(pid, payload), n // 4)
            while recv_raw() is not None:
                pass
            out["fast_datagram_bytes"] = 11 + len(payload)
        if hasattr(bus_mod, "fast_io"):            # the timestamped fast path (issue 19)
            frx, ftx = bus_mod.fast_io(rx_bus), bus_mod.fast_io(tx_bus)
            pid = codec.ID_POSITION_SAMPLE
            while frx.recv() is not None:
                pass
            out["poll_empty_ts_ns"] = per_call_ns(frx.recv, n)
            out["recv_frame_ts_ns"] = per_call_ns(frx.recv, n // 4, setup=lambda: ftx.send(pid, payload))
            out["send_frame_ts_ns"] = per_call_ns(lambda: ftx.send(pid, payload), n // 4)
            while frx.recv() is not None:
                pass
            out["own_frames_filtered"] = bool(getattr(rx_bus, "_own_filter", False))
    finally:
        rx_bus.shutdown()
        tx_bus.shutdown()
        rx.close()
        tx.close()
    out.update(waits(n))
    out["encode_command_ns"] = per_call_ns(lambda: cdc.encode_current_command(7, 1e-3, 3, 0), n)
    out["decode_sample_ns"] = per_call_ns(lambda: cdc.decode_position_sample(payload, 6), n)
    if hasattr(cdc, "read_position_sample_data"):
        out["read_sample_data_ns"] = per_call_ns(lambda: cdc.read_position_sample_data(payload, 6), n)
    scn = load_scenario("timing", rate_hz=19_900.0, duration_s=1.0)
    ctrl = make_controller("idcarc", scn, scn.trajectory())
    k = [0]

    def ctrl_step():
        ctrl.step(1e-9 * (k[0] % 7), k[0])
        k[0] += 1
    out["controller_step_ns"] = per_call_ns(ctrl_step, min(n, scn.n_steps // 6))
    plant = Plant(scn.plant, scn.dt, scn.disturbance, delay_fraction=scn.delay_fraction, horizon=6 * n + 10)
    plant.reset(1)
    out["plant_step_ns"] = per_call_ns(lambda: plant.step(1e-4, 0.3), n)
    out["clock_ns"] = per_call_ns(clock_ns, n)
    return out


def waits(n: int) -> dict:
    """What waiting costs here (the loops' --wait sleep): a 10-us sleep's CPU and wall time, the
    lateness of an absolute sleep to a 50-us grid, under SCHED_FIFO when this process may have it,
    and one read of the thread's CPU clock."""
    import hdd_core.rt as rt

    out = {}
    w = rt.Waiter(spin_ns=0, rt=True, hold_fifo=True)
    out["fifo"] = w.rt
    w.enter()
    try:
        m = max(200, n // 20)
        c0, t0 = rt.thread_cpu_ns(), clock_ns()
        for _ in range(m):
            w.sleep_until(clock_ns() + 10_000)
        out["sleep_10us_wall_ns"] = (clock_ns() - t0) / m
        out["sleep_10us_cpu_ns"] = (rt.thread_cpu_ns() - c0) / m
        late = []
        g = clock_ns() + 100_000
        for _ in range(m):
            w.sleep_until(g)
            late.append(clock_ns() - g)
            g += 50_000
            while g < clock_ns():
                g += 50_000
        late.sort()
        out["wake_late_p50_ns"] = late[len(late) // 2]
        out["wake_late_p99_ns"] = late[int(len(late) * 0.99)]
    finally:
        w.leave()
    out["thread_cpu_clock_ns"] = per_call_ns(rt.thread_cpu_ns, max(1000, n // 10))
    return out


def report(r: dict) -> str:
    us = lambda k: r[k] / 1000  # noqa: E731
    plant_send = us("send_frame_bus_ns")
    ctrl_recv = us("recv_frame_bus_ns") + us("decode_sample_ns")
    ctrl_compute = us("controller_step_ns") + us("encode_command_ns")
    ctrl_send = us("send_frame_bus_ns")
    plant_recv = us("recv_frame_bus_ns") + us("decode_sample_ns")
    poll = us("poll_empty_bus_ns") + 2 * us("clock_ns")
    total = plant_send + ctrl_recv + ctrl_compute + ctrl_send + plant_recv + poll
    raw = 2 * us("send_raw_8_bytes_ns") + 2 * us("recv_frame_raw_ns") + us("poll_empty_raw_ns")
    rows = [
        ("poll, nothing there", "poll_empty_bus_ns", "poll_empty_raw_ns"),
        ("receive a frame", "recv_frame_bus_ns", "recv_frame_raw_ns"),
        ("  of which msgpack.unpackb", "msgpack_unpack_ns", None),
        ("  of which can.Message(**d)", "message_init_ns", None),
        ("send a frame", "send_frame_bus_ns", "send_raw_8_bytes_ns"),
        ("  of which pack_message", "pack_message_ns", None),
        ("codec encode (command)", "encode_command_ns", None),
        ("codec decode (sample)", "decode_sample_ns", None),
        ("controller step (IDCARC)", "controller_step_ns", None),
        ("plant step (split period)", "plant_step_ns", None),
        ("clock_ns", "clock_ns", None),
    ]
    lines = [f"{'piece':<30} {'python-can us':>13} {'raw socket us':>13}", "-" * 58]
    for label, k, rk in rows:
        lines.append(f"{label:<30} {us(k):>13.2f} {(us(rk) if rk else float('nan')):>13.2f}".replace("nan", "  -"))
    lines += [
        f"datagram on the bus: {r['datagram_bytes']} bytes (msgpack of the python-can message) vs 8 raw",
        "",
        f"one round trip's path in Python (no stall, no other thread): plant send {plant_send:.1f} + controller "
        f"recv+decode {ctrl_recv:.1f} + step+encode {ctrl_compute:.1f} + send {ctrl_send:.1f} + plant recv+decode "
        f"{plant_recv:.1f} + one poll iteration of detection latency {poll:.1f} = {total:.1f} us "
        f"(the same exchange on raw sockets, 8 bytes, from Python: {raw:.1f} us plus the step)",
    ]
    if "recv_frame_fast_ns" in r:
        rd = us("read_sample_data_ns") if "read_sample_data_ns" in r else us("decode_sample_ns")
        f_total = (2 * us("send_frame_fast_ns") + 2 * (us("recv_frame_fast_ns") + rd) + ctrl_compute
                   + us("poll_empty_fast_ns") + 2 * us("clock_ns"))
        lines += [
            "",
            f"fast path (the loops since issue 14): poll, nothing there {us('poll_empty_fast_ns'):.2f} us; receive a "
            f"frame {us('recv_frame_fast_ns'):.2f} us; send a frame {us('send_frame_fast_ns'):.2f} us; payload read "
            f"{rd:.2f} us; datagram {r['fast_datagram_bytes']} bytes",
            f"one round trip's path on the fast path: {f_total:.1f} us (python-can message path above: {total:.1f} us)",
        ]
    if "recv_frame_ts_ns" in r:
        rd = us("read_sample_data_ns")
        step_c, step_p, enc_c = us("controller_step_ns"), us("plant_step_ns"), us("encode_command_ns")
        sl_cpu = us("sleep_10us_cpu_ns")
        ctrl = us("recv_frame_ts_ns") + rd + step_c + enc_c + us("send_frame_ts_ns")
        plant = us("send_frame_ts_ns") + us("recv_frame_ts_ns") + rd + step_p + enc_c
        lines += [
            "",
            f"the timestamped fast path (issue 19: bridge.bus.fast_io, kernel receive times; own frames "
            f"{'dropped by the kernel' if r.get('own_frames_filtered') else 'read and dropped'}): poll, nothing there "
            f"{us('poll_empty_ts_ns'):.2f} us; receive a frame with its time {us('recv_frame_ts_ns'):.2f} us; send "
            f"{us('send_frame_ts_ns'):.2f} us",
            f"waiting ({'SCHED_FIFO' if r.get('fifo') else 'SCHED_OTHER: FIFO not permitted'}): a 10-us sleep costs "
            f"{us('sleep_10us_wall_ns'):.1f} us of wall time and {sl_cpu:.1f} us of CPU; an absolute sleep to a 50-us "
            f"grid wakes {us('wake_late_p50_ns'):.1f} us late (p50), {us('wake_late_p99_ns'):.1f} us (p99); the "
            f"thread's CPU clock costs {us('thread_cpu_clock_ns'):.2f} us a read",
            f"per period, work alone: controller recv+read+step+encode+send {ctrl:.1f} us, plant send+recv+read+step+"
            f"encode {plant:.1f} us, each plus one sleep's {sl_cpu:.1f} us of CPU: at 19.9 kHz (50.3 us) that is "
            f"{100 * (ctrl + sl_cpu) / 50.25:.0f} % and {100 * (plant + sl_cpu) / 50.25:.0f} % of the period before "
            "any polling (the loops' CPU duty in run --json adds the polling and the records)",
        ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="calls per batch (default 20000)")
    ap.add_argument("--core", type=int, default=1 if (os.cpu_count() or 1) > 1 else 0, help="pin to this core")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    pin_to_core(args.core)
    r = measure(args.n)
    print(json.dumps(r, indent=2) if args.json else report(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
