"""The two-process runner: plant and controller as separate OS processes over the
host-local bus (udp_multicast, TTL 0), started by hdd_hil.launcher.

Every run uses its own multicast port, so runs of concurrent test sessions never hear
each other.  Timing values are never asserted (the machine is a shared VM): only
that the report is consistent.
"""
from __future__ import annotations

import json
import math
import socket
import threading
import time

import can
import numpy as np
import pytest

from bridge import codec
from bridge.bus import open_bus
from hdd_hil import cli
from hdd_hil.launcher import RunFailed, RunRequest, run
from hdd_scenario.scenario import load_scenario
from rt_controller.simulate import quantize_position_array, run_closed_loop, summarize

GROUP = "239.74.163.2"
C = codec.ServoCodec()    # the default data ID (the nodes built in these tests have it)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def bus_spec() -> str:
    return f"udp_multicast:{GROUP}:{free_port()}"


def _ordered(s: dict) -> bool:
    return s["p50"] <= s["p99"] <= s["p999"] <= s["max"]


# ------------------------------------------------------------------ lockstep == simulate
@pytest.mark.parametrize("controller", ["idcarc", "msc"])
def test_lockstep_reproduces_simulate_exactly(controller: str) -> None:
    res = run(RunRequest(controller=controller, scenario="set1", mode="lockstep", bus=bus_spec()))
    scn = load_scenario("set1")
    ref = run_closed_loop(scn, controller)
    rec = res.record
    assert rec.n_valid == ref.n_valid == scn.n_steps
    # bit for bit: the same quantized positions the controller saw, the same commands applied
    assert np.array_equal(rec.y_m, ref.y_m)
    assert np.array_equal(rec.u, ref.u)
    assert np.array_equal(rec.y, ref.y)
    # what the controller process itself received is what the plant sent
    assert np.array_equal(res.controller["y_m"][: rec.n_valid], ref.y_m)
    # the same indices, exactly (same arrays, same function)
    assert res.summary["indices"] == summarize(scn, ref)["indices"]
    assert res.summary["stable"] is True
    fr = res.summary["frames"]
    assert fr["pos_sent"] == fr["pos_received"] == fr["cmd_sent"] == fr["cmd_received"] == scn.n_steps
    assert fr["stale"] == 0 and fr["bad"] == 0


def test_run_json_keys_via_cli(capsys) -> None:
    status = cli.main(["run", "--controller", "idcarc", "--scenario", "set1", "--mode", "lockstep",
                       "--bus", bus_spec(), "--json"])
    assert status == 0
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert "udp_multicast" in out.err                    # the one bus line goes to stderr with --json
    for key in ("bus", "mode", "rate_hz", "controller", "scenario", "stable", "indices", "pes", "timing", "frames"):
        assert key in doc
    assert set(doc["bus"]) == {"interface", "channel", "reason"}
    assert set(doc["indices"]) == {"L2_e", "e_M", "e_F", "L2_u", "L2_du", "c_u"}
    t = doc["timing"]
    assert set(t) == {"samples", "deadline_misses", "miss_rate", "tick_lateness_us", "round_trip_us", "compute_us"}
    for k in ("tick_lateness_us", "round_trip_us", "compute_us"):
        assert set(t[k]) == {"p50", "p99", "p999", "max"}
    assert set(doc["frames"]) == {"pos_sent", "pos_received", "cmd_sent", "cmd_received", "stale", "bad", "rejected"}
    assert doc["mode"] == "lockstep" and doc["controller"] == "IDCARC" and doc["scenario"] == "set1"


# ------------------------------------------------------------------ realtime: consistent report
def test_realtime_10khz_report_is_consistent() -> None:
    # scenario timing: a hold without disturbances (the command stays 0), so that a long stall
    # of the machine cannot make the head run away and end the run early
    res = run(RunRequest(controller="idcarc", scenario="timing", rate_hz=10_000, duration_s=1.0,
                         bus=bus_spec(), timeout_s=5.0))
    s, d = res.summary, res.summary["details"]
    t, fr = s["timing"], s["frames"]
    pc = res.plant
    n = t["samples"]
    assert s["mode"] == "realtime" and s["rate_hz"] == 10_000
    assert n == 10_000 and not d["diverged"] and s["stable"]
    # counts add up
    assert fr["pos_sent"] == n
    assert fr["pos_received"] + d["samples_lost"] <= fr["pos_sent"]
    assert fr["cmd_sent"] == fr["cmd_received"]       # all arrived before the controller's STOPPED heartbeat
    ccnt = res.controller_meta["counts"]
    assert fr["cmd_sent"] == fr["pos_received"] - ccnt["stale"] - d["commands_skipped"]
    on_time = n - t["deadline_misses"]
    assert t["deadline_misses"] == d["late_applied"] + d["held_periods"]
    pcnt = res.plant_meta["counts"]
    assert fr["cmd_received"] == (pcnt["on_time"] + pcnt["late_applied"] + pcnt["superseded"] + pcnt["stale"]
                                  + pcnt["after_end"])
    assert pcnt["on_time"] == on_time
    assert int(pc["miss"][:n].sum()) == t["deadline_misses"]
    assert t["miss_rate"] == pytest.approx(t["deadline_misses"] / n)
    # every period applied either its own command, a late one, or held
    app = pc["applied_seq"][:n]
    assert np.all((app == np.arange(n)) | (app < np.arange(n)))
    # arrival fractions of on-time commands are inside their period
    tau = pc["tau"][:n][app == np.arange(n)]
    assert np.all((tau >= 0) & (tau < 1))
    # percentiles ordered
    for key in ("tick_lateness_us", "round_trip_us", "compute_us"):
        assert _ordered(t[key]), key
    assert t["round_trip_us"]["p50"] > 0 and t["compute_us"]["p50"] > 0


# ------------------------------------------------------------------ a dying controller
def _kill_controller_after(delay_s: float):
    def on_start(nodes, choice):
        threading.Timer(delay_s, nodes["controller"].proc.kill).start()
    return on_start


def test_dead_controller_does_not_hang_lockstep_plant() -> None:
    t0 = time.monotonic()
    with pytest.raises(RunFailed) as exc:
        run(RunRequest(controller="idcarc", scenario="runout", mode="lockstep", duration_s=30.0,
                       bus=bus_spec(), timeout_s=0.5), on_start=_kill_controller_after(0.3))
    reason = exc.value.reason
    assert "controller killed by SIGKILL" in reason
    assert "plant exit 3" in reason and "no command for sample" in reason
    assert time.monotonic() - t0 < 20


def test_dead_controller_does_not_hang_realtime_plant() -> None:
    t0 = time.monotonic()
    with pytest.raises(RunFailed) as exc:
        run(RunRequest(controller="idcarc", scenario="runout", rate_hz=10_000, duration_s=30.0,
                       bus=bus_spec(), timeout_s=0.5), on_start=_kill_controller_after(0.3))
    reason = exc.value.reason
    assert "controller killed by SIGKILL" in reason
    # the plant ends on its own: by the silence timeout, or earlier because the head,
    # left open loop, ran away (divergence stops a run as in simulate)
    summary = exc.value.summary
    assert summary is not None
    assert summary["details"]["diverged"] or "no command from the controller" in reason
    assert summary["timing"]["samples"] < 300_000
    assert time.monotonic() - t0 < 20


# ------------------------------------------------------------------ junk on the bus
def test_junk_frames_counted_and_ignored() -> None:
    def inject(nodes, choice):
        bus, _ = open_bus(choice.spec, node="injector", receive_ids=None)
        try:
            for _ in range(3):
                bus.send(can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False))      # unknown id
                bus.send(can.Message(arbitration_id=codec.ID_CURRENT_COMMAND, data=bytes(4),
                                     is_extended_id=False))                                               # wrong DLC
                bus.send(can.Message(arbitration_id=codec.ID_POSITION_SAMPLE, data=bytes(4),
                                     is_extended_id=False))                                               # wrong DLC
                bus.send(can.Message(arbitration_id=codec.ID_CURRENT_COMMAND, data=bytes(8),
                                     is_extended_id=True))                                                # 29-bit id
        finally:
            bus.shutdown()

    # 0.1 s (1993 samples) so the run outlasts the injection even on a loaded machine
    res = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", bus=bus_spec(),
                         duration_s=0.1), on_start=inject)
    d = res.summary["details"]
    # plant: unknown + extended + wrong-DLC command; controller: unknown + extended + wrong-DLC sample
    assert d["bad"] == {"plant": 9, "controller": 9}
    assert res.summary["frames"]["bad"] == 18
    # and ignored: the run is still exactly the offline simulation
    scn = load_scenario("set1", duration_s=0.1)
    ref = run_closed_loop(scn, "idcarc")
    assert np.array_equal(res.record.u, ref.u) and np.array_equal(res.record.y_m, ref.y_m)


# ------------------------------------------------------------------ bus log
@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("buslog") / "run.log"
    res = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", bus=bus_spec(),
                         bus_log=str(path)))
    return path, res


def test_bus_log_names_the_bus_the_run_used(logged_run) -> None:
    """The candump log's channel column is the run's bus (python-can's default says vcan0
    whatever the bus was)."""
    from bridge.buslog import channel_name

    path, res = logged_run
    bus = res.summary["bus"]
    want = channel_name(bus["interface"], bus["channel"])
    chans = {m.channel for m in can.LogReader(path)}
    assert chans == {want}
    assert bus["interface"] != "socketcan" or want == bus["channel"]
    assert bus["interface"] == "socketcan" or "vcan0" not in want


def test_bus_log_readable_and_equal_to_records(logged_run) -> None:
    path, res = logged_run
    frames = list(can.LogReader(path))
    assert len(frames) == res.bus_log_frames
    from hdd_hil.replay import log_data_id

    cdc = codec.ServoCodec(log_data_id(frames))

    def first(aid):   # a sample sent again for want of an answer (lockstep) repeats itself and its answer
        seen, out = set(), []
        for m in frames:
            if m.arbitration_id == aid and bytes(m.data[2:4]) not in seen:
                seen.add(bytes(m.data[2:4]))
                out.append(m)
        return out

    again = res.summary["details"]["lockstep_resent"]
    assert sum(m.arbitration_id == codec.ID_POSITION_SAMPLE for m in frames) == \
        res.summary["frames"]["pos_sent"] + again["samples"]
    pos = [cdc.decode_position_sample(bytes(m.data), k - 1) for k, m in enumerate(first(codec.ID_POSITION_SAMPLE))]
    cmd = [cdc.decode_current_command(bytes(m.data), k) for k, m in enumerate(first(codec.ID_CURRENT_COMMAND))]
    n = res.summary["timing"]["samples"]
    assert [p[0] for p in pos] == list(range(n))
    assert [c[0] for c in cmd] == list(range(n))
    assert np.array_equal(np.array([p[1] for p in pos]), quantize_position_array(res.plant["y_m_raw"][:n]))
    assert np.array_equal(np.array([c[1] for c in cmd]), res.plant["u"][:n])
    ids = {m.arbitration_id for m in frames}
    assert {codec.ID_RUN_CONTROL, codec.ID_HEARTBEAT_PLANT, codec.ID_HEARTBEAT_CONTROLLER} <= ids
    stamps = [m.timestamp for m in frames]
    assert stamps == sorted(stamps) and math.isfinite(stamps[0])


# ------------------------------------------------------------------ a bus already in use
def test_a_bus_in_use_by_another_run_is_refused() -> None:
    spec = bus_spec()
    other, _ = open_bus(spec, node="other-plant", receive_ids=None)
    stop = threading.Event()

    def chatter():
        k = 0
        while not stop.is_set():
            other.send(can.Message(arbitration_id=codec.ID_POSITION_SAMPLE,
                                   data=codec.ServoCodec(0x2222).encode_position_sample(k, 0.0),
                                   is_extended_id=False))      # another run: another data ID
            k += 1
            time.sleep(0.005)

    th = threading.Thread(target=chatter, daemon=True)
    th.start()
    try:
        with pytest.raises(RunFailed, match="in use by another run"):
            run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", bus=spec))
    finally:
        stop.set()
        th.join()
        other.shutdown()


# ------------------------------------------------------------------ the plant's timing model
class SimWorld:
    """Simulated time for the plant's realtime loop: a clock that advances 1 us per read,
    a waiter that jumps to the deadline, and a bus on which a scripted controller answers
    each PositionSample k with ``script(k) -> [(delay_us, seq), ...]``."""

    def __init__(self, script, stalls=None):
        import heapq

        self.heapq = heapq
        self.now = 0
        self.script = script
        self.stalls = dict(stalls or {})      # sample k -> us the plant loses right after sending it
        self.pending_stall = 0
        self.queue: list = []
        self.order = 0
        self.rt, self.rt_message, self.late_on_entry = False, "simulated", 0
        self.spin_ns, self.hold_fifo = 20_000, True
        self.last_k = -1

    def clock(self) -> int:
        self.now += 1000 + self.pending_stall
        self.pending_stall = 0
        return self.now

    def wait_until(self, deadline: int) -> int:
        self.now = max(self.now, deadline)
        return self.now

    def sleep_until(self, t: int) -> None:
        self.now = max(self.now, t)

    def idle_ns(self, period_ns: float) -> tuple[int, int]:
        return int(0.25 * period_ns), int(0.1 * period_ns)

    def pacer(self, period_ns: float):
        from hdd_core.rt import Waiter
        return Waiter.pacer(self, period_ns)       # the waiter's own sleep debt, on simulated time

    def recv(self, timeout=None):
        if self.queue and self.queue[0][0] <= self.now:
            return self.heapq.heappop(self.queue)[2]
        return None

    def fast_io(self, offset):
        """The bus's fast path with receive times: each frame when its time has come, with that
        time (what the kernel's receive timestamp gives the real loop)."""
        from bridge.bus import FastIO

        def recv():
            if self.queue and self.queue[0][0] <= self.now:
                t, _, m = self.heapq.heappop(self.queue)
                return m.arbitration_id, bytes(m.data), t
            return None

        def send(can_id, data):
            self.send(can.Message(arbitration_id=can_id, is_extended_id=False, data=bytes(data)))

        return FastIO(recv, send, lambda timeout_s: bool(self.queue), True, offset, "simulated")

    def send(self, msg) -> None:
        if msg.arbitration_id != codec.ID_POSITION_SAMPLE:
            return
        k = C.decode_position_sample(bytes(msg.data), self.last_k)[0]
        self.last_k = k
        self.pending_stall = self.stalls.get(k, 0) * 1000
        for delay_us, seq in self.script(k):
            self.order += 1
            frame = can.Message(arbitration_id=codec.ID_CURRENT_COMMAND, is_extended_id=False,
                                data=C.encode_current_command(seq, 1e-6 * (seq % 7)))
            self.heapq.heappush(self.queue, (self.now + self.pending_stall + int(delay_us * 1000), self.order, frame))


def _scripted(k: int):
    """At 10 kHz (T = 100 us), per ten samples: 3 and 9 never answered; 5 answered 110 us
    late (in period 6, before 6's own answer); 8 answered 150 us late (in period 9);
    1 answered, then a duplicate and an out-of-order seq k-2; the others after 20 us."""
    r = k % 10
    if r in (3, 9):
        return []
    if r == 5:
        return [(110, k)]
    if r == 8:
        return [(150, k)]
    if r == 1:
        return [(20, k), (25, k), (30, k - 2)]
    return [(20, k)]


def _sim_plant(script, stalls=None, wall_clock=False, duration_s=0.01, timeout_s=2.0):
    from rt_plant.emulator import PlantEmulator, PlantOptions

    emu = PlantEmulator(PlantOptions(scenario="runout", rate_hz=10_000, duration_s=duration_s, timeout_s=timeout_s,
                                     slip_us=math.inf if wall_clock else None))
    world = SimWorld(script, stalls)
    emu.bus, emu.waiter, emu.clock = world, world, world.clock
    reason = emu._loop_realtime()
    return emu, reason


def test_plant_timing_model_in_simulated_time() -> None:
    emu, reason = _sim_plant(_scripted)
    assert reason is None
    rec, c = emu.rec, emu.counts
    n = emu.meta["n_run"]
    assert n == 100
    k = np.arange(n)
    r = k % 10
    app, miss, arrp, tau = rec.applied_seq, rec.miss, rec.arrival_period, rec.tau
    normal = np.isin(r, (0, 1, 2, 4, 6, 7))
    # on time: applied in its own period at its arrival fraction: the arrival time the bus gives (the
    # kernel's receive time: 20 us after the send), not when the sleeping plant read it
    assert np.all(app[normal] == k[normal]) and np.all(miss[normal] == 0)
    assert np.all((tau[normal] >= 0.2) & (tau[normal] < 0.22))
    assert np.all(rec.read_ns[k[normal]] - rec.arrival_ns[k[normal]] >= 0)
    # never answered: held
    assert np.all(app[r == 3] == -1) and np.all(miss[r == 3] == 1)
    # 5: late, arrives in period 6 before 6's answer, superseded by it
    assert np.all(app[r == 5] == -1) and np.all(miss[r == 5] == 1) and np.all(arrp[r == 5] == k[r == 5] + 1)
    # 8: late, applied in period 9 from its arrival (50 us into it), 9 itself never answered
    assert np.all(app[r == 9] == k[r == 9] - 1) and np.all(miss[r == 9] == 1)
    assert np.all((tau[r == 9] >= 0.5) & (tau[r == 9] < 0.52)) and np.all(arrp[r == 8] == k[r == 8] + 1)
    # the current in force follows what was applied (the script sends 1e-6 * (seq % 7) A)
    held_from = {int(j): (emu.rec.u[j - 1] if j else 0.0) for j in k[app == -1]}
    for j in k:
        want = held_from[int(j)] if app[j] == -1 else codec.quantize_current(1e-6 * (app[j] % 7))
        assert rec.u[j] == pytest.approx(want, abs=0), j
    cycles = n // 10
    assert c["misses"] == 4 * cycles and c["late_applied"] == cycles and c["held"] == 3 * cycles
    assert c["superseded"] == cycles and c["stale"] == 2 * cycles
    assert c["on_time"] == 6 * cycles
    assert c["slips"] == 0


def test_plant_stall_slips_its_clock_instead_of_missing() -> None:
    always = lambda k: [(20, k)]  # noqa: E731
    emu, reason = _sim_plant(always, stalls={42: 500})
    assert reason is None
    rec, c = emu.rec, emu.counts
    assert c["misses"] == 0 and c["slips"] == 1
    assert rec.slip_ns[42] >= 500_000 and rec.slip_ns.sum() == rec.slip_ns[42]
    assert rec.applied_seq[42] == 42
    # with a fixed wall-clock grid the same stall costs the periods it covered
    emu, reason = _sim_plant(always, stalls={42: 500}, wall_clock=True)
    assert reason is None
    assert emu.counts["slips"] == 0 and emu.counts["misses"] >= 4
    assert emu.rec.miss[42] == 1


def test_plant_gives_up_on_a_silent_controller() -> None:
    emu, reason = _sim_plant(lambda k: [(20, k)] if k < 30 else [], duration_s=0.1, timeout_s=0.002)
    assert reason is not None and "no command from the controller for 20 periods" in reason
    assert emu.meta["n_run"] == 50


# ------------------------------------------------------------------ the controller's catch-up
class BacklogBus:
    """Simulated time for the controller's loop: a clock that advances 1 us per read and a
    bus that hands out frames once their time has come; sends are kept."""

    def __init__(self, frames):
        self.now = 0
        self.frames = sorted(frames, key=lambda tf: tf[0])
        self.sent: list[tuple[int, int]] = []
        self.arrived: dict[int, int] = {}      # id(frame) -> its arrival (kernel) time, when not its read time

    def clock(self) -> int:
        self.now += 1000
        return self.now

    def recv(self, timeout=None):
        if self.frames and self.frames[0][0] <= self.now:
            return self.frames.pop(0)[1]
        return None

    def send(self, msg) -> None:
        if msg.arbitration_id == codec.ID_CURRENT_COMMAND:
            self.sent.append((self.now, C.decode_current_command(bytes(msg.data), len(self.sent))[0]))

    def fast_io(self, offset):
        """Frames with their arrival times (what the kernel's receive timestamp gives the loop)."""
        from bridge.bus import FastIO

        def recv():
            if self.frames and self.frames[0][0] <= self.now:
                t, m = self.frames.pop(0)
                return m.arbitration_id, bytes(m.data), self.arrived.get(id(m), t)
            return None

        def send(can_id, data):
            self.send(can.Message(arbitration_id=can_id, is_extended_id=False, data=bytes(data)))

        return FastIO(recv, send, lambda timeout_s: bool(self.frames), True, offset, "simulated")


def test_controller_steps_a_backlog_but_sends_only_the_newest(monkeypatch) -> None:
    """Samples 0-4 on time; 5-14 all queued at once, a quarter period after tick 14 (the
    controller was away for ten
    periods); 15-19 on time.  Every sample is stepped (the estimator sees each, as
    offline); of the backlog only the newest command, 14's, is sent."""
    import rt_controller.node as node_mod
    from hdd_core.rt import Waiter
    from rt_controller.simulate import make_controller

    T = 100_000   # 10 kHz
    scn = load_scenario("timing", rate_hz=10_000, duration_s=0.01)
    y = [1e-7 * ((7 * k) % 11 - 5) for k in range(20)]
    at = [k * T for k in range(5)] + [14 * T + T // 4] * 10 + [k * T for k in range(15, 20)]
    frames = [(t, rtnode_frame(codec.ID_POSITION_SAMPLE, C.encode_position_sample(k, y[k])))
              for k, t in enumerate(at)]
    frames.append((21 * T, rtnode_frame(codec.ID_RUN_CONTROL, C.encode_run_control(codec.RUN_STOP))))
    bus = BacklogBus(frames)
    for k in range(5, 15):           # they arrived on time; the controller was away until 14.25 T
        bus.arrived[id(frames[k][1])] = k * T
    monkeypatch.setattr(node_mod, "clock_ns", bus.clock)
    node = node_mod.ControllerNode(node_mod.ControllerOptions(scenario="timing", rate_hz=10_000, duration_s=0.01,
                                                              controller="idcarc"))
    node.bus, node.sleeper = bus, Waiter(spin_ns=0)
    assert node._loop(None) is None
    sent = [seq for _, seq in bus.sent]
    assert sent == [0, 1, 2, 3, 4, 14, 15, 16, 17, 18, 19]
    c = node.counts
    assert c["skipped"] == 9 and c["cmd_sent"] == 11 and c["pos_received"] == 20
    rec = node.rec
    assert np.all(rec.rx_ns[:20] > 0)
    assert np.all(rec.tx_ns[5:14] == -1) and np.all(rec.tx_ns[[*range(5), *range(14, 20)]] > 0)
    # the commands computed are those of the same controller stepped offline on the same samples
    ref = make_controller("idcarc", scn, scn.trajectory())
    y_q = [C.decode_position_sample(C.encode_position_sample(k, y[k]), k - 1)[1] for k in range(20)]
    assert np.array_equal(rec.u[:20], [ref.step(y_q[k], k) for k in range(20)])


def rtnode_frame(arbitration_id: int, data: bytes) -> can.Message:
    from bridge.rtnode import frame

    return frame(arbitration_id, data)
