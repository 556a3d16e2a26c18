"""The wire model (bridge/wire.py) against can-utils' ``canbusload`` on the same traffic.

``canbusload`` (Debian can-utils 2020.11) listens on vcan0, counts the frames it receives
each second and their bits ``can_frame_length()`` computes, in one of three modes:
``-i`` no stuff bits (47 + 8n for an 11-bit frame), the default worst case
(55 + 10n), ``-e`` exact (canframelen.c ``cfl_exact``: the frame's own CRC-15 and its
stuffing over SOF .. CRC).  All three count SOF through the 3-bit IFS, as the model does,
so each is compared with the model's figure of the same kind.  It reads classic frames
only (no CAN FD in 2020.11: its FD length is "not supported yet"), so CAN FD is checked
in tests/test_wire.py against an independent CAN FD frame generator instead.

1. Bits: the servo frames as the codec encodes them (held, random and extreme values,
   heartbeats, run control) sent once each; canbusload's total bits over all its lines
   must equal the model's sum for every mode, exactly (tolerance 0: both count the same
   bits of the same frames; only a lost frame could make them differ, and the frame
   count is checked first).
2. Load at the servo rate: load = bits per second / bit rate, so sending 1/200 of the
   servo rate (99.5 exchanges/s) on a bus said to run at 1/200 of the bit rate
   (``vcan0@5000``) gives the same load as 19.9 kHz at 1 Mbit/s, at a pace this
   emulated VM can keep.  canbusload's per-second figure (its 1-s windows, not aligned
   with the sender's periods) is compared with the model's load at 19.9 kHz on 1 Mbit/s:
   the median of the full windows within 5 % (a window holds 99.5 +- 1 exchanges when
   both keep time, a few more or fewer when the guest stalls the sender or delays
   canbusload's alarm; which ~100 frames a window holds moves the exact stuffing by
   under 1 %).
"""
from __future__ import annotations

import random
import re
import shutil
import statistics
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import can
import pytest

from bridge import codec, wire

from .conftest import IN_VM

CANBUSLOAD = shutil.which("canbusload")
pytestmark = pytest.mark.skipif(CANBUSLOAD is None,
                                reason="canbusload not installed (Debian can-utils; .ci/install-vm.sh installs it)")

LINE = re.compile(r"^\s*(\S+)@(\d+)\s+(\d+)\s+(\d+)\s+(\d+)\s+(\d+)%")
MODES = {"none": ["-i"], "worst": [], "exact": ["-e"]}
READY_S = 10.0 if IN_VM else 4.0


class BusLoad:
    """One canbusload process on vcan0@bitrate: its per-second lines as (frames, bits, payload bits, %)."""

    def __init__(self, bitrate: int, mode: str):
        self.proc = subprocess.Popen([CANBUSLOAD, *MODES[mode], f"vcan0@{bitrate}"], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.windows: list[tuple[int, int, int, int]] = []
        self.other: list[str] = []
        self.seen = threading.Event()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            m = LINE.match(line)
            if m:
                self.windows.append(tuple(int(g) for g in m.groups()[2:]))  # type: ignore[arg-type]
                self.seen.set()
            elif line.strip():
                self.other.append(line.rstrip())

    def frames(self) -> int:
        return sum(w[0] for w in self.windows)

    def bits(self) -> int:
        return sum(w[1] for w in self.windows)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.thread.join(timeout=5)


@contextmanager
def canbusload(bitrate: int) -> Iterator[dict[str, BusLoad]]:
    """canbusload in each mode at once on vcan0, started and printing before the traffic."""
    loads = {mode: BusLoad(bitrate, mode) for mode in MODES}
    try:
        for mode, bl in loads.items():
            assert bl.seen.wait(READY_S), f"canbusload {mode} printed nothing: {bl.other}"
        yield loads
    finally:
        for bl in loads.values():
            bl.stop()


def wait_for(loads: dict[str, BusLoad], n: int, timeout: float) -> None:
    """Until every canbusload has counted ``n`` frames and one more window passed (or timeout)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and any(bl.frames() < n for bl in loads.values()):
        time.sleep(0.1)
    lines = {m: len(bl.windows) for m, bl in loads.items()}
    while time.monotonic() < end and any(len(bl.windows) <= lines[m] for m, bl in loads.items()):
        time.sleep(0.1)          # one more line: nothing was still on its way


def traffic() -> list[tuple[int, bytes]]:
    """Servo frames as the codec encodes them: a hold, random values, the field ends, and
    the other messages of the servo bus."""
    rng = random.Random(14)
    cdc = codec.ServoCodec()
    frames = []
    for k in range(60):
        frames.append((codec.ID_POSITION_SAMPLE, cdc.encode_position_sample(k, 0.0, codec.PS_REALTIME)))
        frames.append((codec.ID_CURRENT_COMMAND, cdc.encode_current_command(k, 0.0, codec.MODE_TRACK_FOLLOW)))
    for k in range(60):
        y = rng.uniform(-1e-3, 1e-3)
        u = rng.uniform(-0.5, 0.5)
        frames.append((codec.ID_POSITION_SAMPLE,
                       cdc.encode_position_sample(rng.randrange(65536), y, rng.randrange(8))))
        frames.append((codec.ID_CURRENT_COMMAND,
                       cdc.encode_current_command(rng.randrange(65536), u, rng.randrange(4), rng.randrange(4))))
    for y in (codec.POSITION_MIN_M, codec.POSITION_MAX_M, 1.0, -1.0, 0.0):
        frames.append((codec.ID_POSITION_SAMPLE, cdc.encode_position_sample(0xFFFF, y, 0xFF)))
    for u in (codec.CURRENT_MIN_A, codec.CURRENT_MAX_A, 10.0):
        frames.append((codec.ID_CURRENT_COMMAND, cdc.encode_current_command(0, u, 0xFF, 0xFF)))
    for node in (codec.NODE_PLANT, codec.NODE_CONTROLLER):
        frames.append((codec.heartbeat_id(node), cdc.encode_heartbeat(node, codec.STATE_RUNNING, 1, 7, 123_456)))
    frames.append((codec.ID_RUN_CONTROL, cdc.encode_run_control(codec.RUN_START, 0xDEADBEEF)))
    frames.append((codec.ID_RUN_CONTROL, cdc.encode_run_control(codec.RUN_STOP)))
    return frames


def send(bus: can.BusABC, can_id: int, payload: bytes) -> None:
    bus.send(can.Message(arbitration_id=can_id, data=payload, is_extended_id=False))


def test_canbusload_counts_the_model_s_bits_exactly(open_node) -> None:
    frames = traffic()
    model = [wire.classic_frame(i, p) for i, p in frames]
    bus, _ = open_node("socketcan:vcan0", node="launcher", receive_ids=None)
    with canbusload(1_000_000) as loads:
        for can_id, payload in frames:
            send(bus, can_id, payload)
            time.sleep(0.002)    # well within canbusload's socket buffer, even emulated
        wait_for(loads, len(frames), timeout=30 if IN_VM else 10)
    counted = {m: (bl.frames(), bl.bits()) for m, bl in loads.items()}
    print(f"\n{len(frames)} frames; canbusload (frames, bits): {counted}; model: none "
          f"{sum(f.unstuffed for f in model)}, worst {sum(wire.worst_bits(len(f.data)) for f in model)}, "
          f"exact {sum(f.total for f in model)}")
    for mode, (n, _) in counted.items():
        assert n == len(frames), f"canbusload {mode} counted {n} of {len(frames)} frames"
    assert counted["none"][1] == sum(f.unstuffed for f in model) == len(frames) * 111
    assert counted["worst"][1] == sum(wire.worst_bits(len(f.data)) for f in model) == len(frames) * 135
    assert counted["exact"][1] == sum(f.total for f in model)
    assert len({f.total for f in model}) > 5      # the exact mode is not a constant here


SCALE = 200
RATE_HZ = 19_900.0
BITRATE = 1_000_000


def test_canbusload_load_at_the_servo_rate_matches_the_model(open_node) -> None:
    rate, bitrate = RATE_HZ / SCALE, BITRATE // SCALE            # 99.5 exchanges/s on "5000 bit/s"
    seconds = 5.5
    n = int(seconds * rate)
    messages = wire.servo_messages()[:2]                          # PositionSample, CurrentCommand
    payloads = [(m.arbitration_id, m.encode(k)) for k in range(n) for m in messages]
    doc = wire.servo_bus_load(wire.parse_wire(f"can:{BITRATE}"), RATE_HZ, samples=n, messages=messages)
    ex = doc["exchange"]
    bus, _ = open_node("socketcan:vcan0", node="launcher", receive_ids=None)
    with canbusload(bitrate) as loads:
        t0 = time.monotonic() + 0.05
        for k in range(n):
            delay = t0 + k / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            for can_id, payload in payloads[2 * k:2 * k + 2]:
                send(bus, can_id, payload)
        wait_for(loads, 2 * n, timeout=30 if IN_VM else 10)
    report = []
    for mode, key in (("exact", "mean"), ("worst", "worst"), ("none", None)):
        bl = loads[mode]
        assert bl.frames() == 2 * n, f"canbusload {mode} counted {bl.frames()} of {2 * n} frames"
        busy = [w for w in bl.windows if w[0]]
        full = busy[1:-1]                                      # the first and last windows are partial
        assert len(full) >= 3, bl.windows
        pct = statistics.median(100 * w[1] / bitrate for w in full)
        if key is None:
            model_pct = 100 * RATE_HZ * 2 * wire.unstuffed_bits(8) / BITRATE
        else:
            model_pct = ex[key]["servo_load_pct"]
        report.append(f"{mode}: canbusload {pct:.1f} % (windows {[w[3] for w in full]} %, frames "
                      f"{[w[0] for w in full]}), model {model_pct:.1f} %")
        assert pct == pytest.approx(model_pct, rel=0.05), report[-1]
    print("\nload at 19.9 kHz on 1 Mbit/s (sent at 1/200 of both): " + "; ".join(report))
    assert ex["mean"]["servo_load_pct"] > 100 and not ex["worst"]["fits"]   # what canbusload shows too
