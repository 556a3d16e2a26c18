"""The fault probes of issue 13, each injected for real: a third process or thread on the
run's own bus, kill / stop / signals to the real node and launcher processes, real files.

Lockstep runs are deterministic, so "the fault had no effect" is asserted as "the run is
still bit for bit the offline simulation".  Realtime runs on this shared VM assert only
what timing cannot change (counts, states, what was applied), never a time.
"""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from bridge import codec
from bridge.bus import open_bus
from hdd_hil.launcher import RunFailed, RunRequest, run
from hdd_scenario.scenario import load_scenario
from rt_controller.simulate import run_closed_loop

_SCRIPT = Path(sys.executable).parent / "hdd-hil"
HDD_HIL = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "hdd_hil"]


def same_as_simulate(res, scenario: str = "set1", controller: str = "idcarc", **kw) -> None:
    scn = load_scenario(scenario, **kw)
    ref = run_closed_loop(scn, controller)
    assert res.record.n_valid == ref.n_valid == scn.n_steps
    assert np.array_equal(res.record.u, ref.u) and np.array_equal(res.record.y_m, ref.y_m)
    assert np.array_equal(res.record.y, ref.y)


class Injector(threading.Thread):
    """A third party on the run's bus: ``step(bus, seen)`` is called for every frame it hears
    (``seen`` None when nothing came for 5 ms) until stopped; opened once the bus is chosen,
    before the nodes start, so it also acts before START."""

    def __init__(self, step, node: str = "intruder"):
        super().__init__(daemon=True)
        self.step, self.node = step, node
        self.stop_ev = threading.Event()
        self.bus = None
        self.sent = 0
        self.error: BaseException | None = None

    def on_bus(self, choice) -> None:
        self.bus, _ = open_bus(choice.spec, node=self.node, receive_ids=None)
        self.start()

    def send(self, **kw) -> None:
        kw.setdefault("is_extended_id", False)
        self.bus.send(can.Message(check=False, **kw))
        self.sent += 1

    def run(self) -> None:
        try:
            while not self.stop_ev.is_set():
                self.step(self, self.bus.recv(0.005))
        except BaseException as exc:     # noqa: BLE001 - reported by finish()
            self.error = exc

    def finish(self) -> None:
        self.stop_ev.set()
        if self.is_alive():
            self.join(5)
        if self.bus is not None:
            self.bus.shutdown()
        assert self.error is None, repr(self.error)


def run_with(injector: Injector, req: RunRequest, **kw):
    try:
        return run(req, on_bus=injector.on_bus, **kw)
    finally:
        injector.finish()


def rejected(res_or_summary, node: str) -> dict:
    s = getattr(res_or_summary, "summary", res_or_summary)
    return s["details"]["rejected"][node]


# ------------------------------------------------------------------ RTR and short frames
def test_rtr_and_short_frames_are_counted_never_fatal() -> None:
    """One RTR frame and one frame of DLC 8 with 3 data bytes on 0x100, 0x110, 0x010 and the
    heartbeat ids, before START (the launcher reads heartbeats then) and during the run."""
    ids = (codec.ID_CURRENT_COMMAND, codec.ID_POSITION_SAMPLE, codec.ID_RUN_CONTROL, codec.ID_HEARTBEAT_PLANT,
           codec.ID_HEARTBEAT_CONTROLLER)
    rounds, samples, ready = [0], [0], [0]
    t_last = [0.0]

    def step(inj: Injector, m) -> None:
        if m is not None:
            samples[0] += m.arbitration_id == codec.ID_POSITION_SAMPLE
            ready[0] += m.arbitration_id in (codec.ID_HEARTBEAT_PLANT, codec.ID_HEARTBEAT_CONTROLLER)
        now = time.monotonic()
        if samples[0] < 1500 and ready[0] and now - t_last[0] > 0.003:   # from the nodes' READY to mid-run
            t_last[0] = now
            for aid in ids:
                inj.send(arbitration_id=aid, is_remote_frame=True, dlc=8)
                inj.send(arbitration_id=aid, data=bytes(3), dlc=8)
            rounds[0] += 1

    inj = Injector(step)
    res = run_with(inj, RunRequest(controller="idcarc", scenario="set1", mode="lockstep", duration_s=0.1))
    assert rounds[0] > 20
    for node in ("plant", "controller"):
        r = rejected(res, node)
        assert r["remote"] > 0 and r["length"] > 0, r
    same_as_simulate(res, duration_s=0.1)
    assert res.summary["outcome"]["status"] == "completed"


# ------------------------------------------------------------------ random payloads with the run's ids
def test_random_payloads_with_the_runs_ids_change_nothing() -> None:
    rnd = random.Random(1313)

    def step(inj: Injector, _seen) -> None:
        for _ in range(20):
            inj.send(arbitration_id=rnd.choice((0x100, 0x110, 0x010, 0x701, 0x702)), data=rnd.randbytes(8))
        time.sleep(0.002)

    inj = Injector(step)
    res = run_with(inj, RunRequest(controller="idcarc", scenario="set1", mode="lockstep", duration_s=0.1))
    assert inj.sent > 2000
    r_p, r_c = rejected(res, "plant"), rejected(res, "controller")
    assert r_p["crc"] > 0 and r_c["crc"] > 0
    d = res.summary["details"]
    assert d["samples_lost"] == 0 and d["controller_resyncs"] == 0
    same_as_simulate(res, duration_s=0.1)


_FLOOD = """
import socket, struct, sys, time
group, port = sys.argv[1], int(sys.argv[2])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
s.bind(("127.0.0.1", 0))
d = struct.pack("<BHQ", 0xC1, s.getsockname()[1], 0x7A0) + bytes(8)   # an id nobody consumes
t_end = time.monotonic() + 30
while time.monotonic() < t_end:
    for _ in range(BURST):
        s.sendto(d, (group, port))
    time.sleep(0.002)
"""


def test_lockstep_survives_lost_frames(monkeypatch) -> None:
    """A receive queue of a few datagrams on every node, bursts of frames on the bus from
    another process (the kernel drops thousands of datagrams), and the controller stopped
    (SIGSTOP) for 150 ms twice, so that samples go unanswered. Lockstep sends an
    unanswered sample again and the controller answers a repeated sample with the command it
    already sent (it does not step again): the run completes, still bit for bit the offline
    simulation, every repeat answered. (Before: a sample or command lost on a full queue
    ended the run after --timeout: the flood test failed CI that way.)"""
    from bridge.bus import RX_BUFFER_ENV
    monkeypatch.setenv(RX_BUFFER_ENV, "2048")           # the kernel's floor: a few datagrams
    procs = []

    def on_bus(choice) -> None:
        group, port = choice.channel.split(":")
        procs.append(subprocess.Popen([sys.executable, "-c", _FLOOD.replace("BURST", "300"), group, port]))

    def on_start(nodes, choice) -> None:
        pid = nodes["controller"].proc.pid

        def pauses():
            for _ in range(2):
                try:
                    os.kill(pid, signal.SIGSTOP)
                    time.sleep(0.15)
                    os.kill(pid, signal.SIGCONT)
                except ProcessLookupError:
                    return
                time.sleep(0.05)
        threading.Thread(target=pauses, daemon=True).start()

    try:
        res = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", duration_s=0.5),
                  on_bus=on_bus, on_start=on_start)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    d, fr = res.summary["details"], res.summary["frames"]
    drops = d["bus_rx_drops"]
    assert drops["plant"] + drops["controller"] > 0, drops
    r = d["lockstep_resent"]
    assert r["samples"] > 0 and r["answers"] > 0, r      # the stops left samples unanswered
    assert fr["pos_received"] <= fr["pos_sent"] + r["samples"], fr
    same_as_simulate(res, duration_s=0.5)


# ------------------------------------------------------------------ replays after the seq wrapped
def test_frames_replayed_after_the_wrap_never_pass() -> None:
    """Capture the run's own frames of epoch 0, re-send them once the 16-bit seq has wrapped, a
    little ahead of the live sample (where a seq-only check accepted them), and duplicate live
    frames at once: the CRC's epoch rejects the first, the sequence check the second."""
    captured: dict[tuple[int, int], bytes] = {}
    state = {"wrapped": False, "last": -1, "replayed": 0, "dups": 0}

    def step(inj: Injector, m) -> None:
        if m is None or m.arbitration_id not in (0x100, 0x110) or len(m.data) != 8:
            return
        seq = int.from_bytes(bytes(m.data[2:4]), "little")
        if m.arbitration_id == 0x110:
            if seq < state["last"] - 30000:
                state["wrapped"] = True
            state["last"] = seq
        if not state["wrapped"]:
            if seq < 4000:
                captured[(m.arbitration_id, seq)] = bytes(m.data)
            if seq % 97 == 0 and state["dups"] < 50:          # duplicates of live frames
                inj.send(arbitration_id=m.arbitration_id, data=bytes(m.data))
                state["dups"] += 1
        elif m.arbitration_id == 0x110 and 1000 <= seq < 3000 and seq % 10 == 0:
            for ahead in (1, 2, 3):
                for aid in (0x110, 0x100):
                    old = captured.get((aid, seq + ahead))
                    if old is not None:
                        inj.send(arbitration_id=aid, data=old)
                        state["replayed"] += 1

    inj = Injector(step)
    # 5 kHz for 14 s: 70 000 samples, past the wrap at 65 536, in lockstep (a few seconds)
    res = run_with(inj, RunRequest(controller="idcarc", scenario="timing", mode="lockstep", rate_hz=5000,
                                   duration_s=14.0, timeout_s=10.0))
    assert state["wrapped"] and state["replayed"] > 50 and state["dups"] > 10
    r_p, r_c = rejected(res, "plant"), rejected(res, "controller")
    assert r_p["crc"] + r_c["crc"] >= state["replayed"] * 0.9      # (a few may arrive when already stale)
    d = res.summary["details"]
    assert d["samples_lost"] == 0 and d["controller_resyncs"] == 0
    same_as_simulate(res, scenario="timing", rate_hz=5000, duration_s=14.0)


# ------------------------------------------------------------------ forged commands
def _forging(data_id: int, current: float, sample_seen):
    """Answer every PositionSample at once with a command of ``current`` for its sample,
    protected with ``data_id`` (the run's: a forger who knows it; another: one who does not)."""
    fake = codec.ServoCodec(data_id)
    last = [-1]

    def step(inj: Injector, m) -> None:
        if m is None or m.arbitration_id != 0x110 or len(m.data) != 8:
            return
        k = codec.unwrap(int.from_bytes(bytes(m.data[2:4]), "little"), last[0])
        last[0] = k
        sample_seen.append(k)
        inj.send(arbitration_id=0x100, data=fake.encode_current_command(k, current, 3, 0))
    return step


def test_int32_currents_with_the_right_data_id_never_reach_the_plant() -> None:
    """Even a forger who knows the data ID: INT32 max/min currents (2.147 A) are refused as
    implausible (beyond the 20 mA amplifier), counted, never applied nor recorded."""
    seen: list[int] = []
    big, small = _forging(0x3A5C, codec.CURRENT_MAX_A, seen), _forging(0x3A5C, codec.CURRENT_MIN_A, [])
    res = run_with(Injector(lambda i, m: (big(i, m), small(i, m))),
                   RunRequest(controller="idcarc", scenario="set1", mode="lockstep", duration_s=0.1,
                              data_id=0x3A5C))
    assert len(seen) > 100
    r = rejected(res, "plant")
    assert r["implausible"] > 100, r
    limit = res.plant_meta["current_limit_a"]
    assert np.all(np.abs(res.plant["u"][: res.record.n_valid]) <= limit + codec.CURRENT_LSB_A)
    same_as_simulate(res, duration_s=0.1)


def test_forged_plausible_commands_without_the_data_id_are_rejected() -> None:
    seen: list[int] = []
    res = run_with(Injector(_forging(codec.DEFAULT_DATA_ID, 5e-3, seen)),
                   RunRequest(controller="idcarc", scenario="set1", mode="lockstep", duration_s=0.1,
                              data_id=0x3A5C))
    assert len(seen) > 100
    r = rejected(res, "plant")
    assert r["crc"] >= len(seen) * 0.9, r
    same_as_simulate(res, duration_s=0.1)


def test_forged_commands_with_the_data_id_do_reach_the_plant() -> None:
    """The control: the same forgery with the run's data ID is applied (E2E is a safety
    mechanism against mix-ups, not a secret; docs/servo-bus.md), so the tests above can fail.
    The controller's own commands are held back 2 ms (--inject-delay) so that the forger, who
    answers at once, is first: without it a controller under SCHED_FIFO answered every sample
    before the forger and the run was the offline one (a race the control must not depend on)."""
    seen: list[int] = []
    res = run_with(Injector(_forging(0x3A5C, 5e-3, seen)),
                   RunRequest(controller="idcarc", scenario="set1", mode="lockstep", duration_s=0.05,
                              data_id=0x3A5C, inject_delay="fixed:2000"))
    assert len(seen) > 100
    scn = load_scenario("set1", duration_s=0.05)
    ref = run_closed_loop(scn, "idcarc")
    assert not np.array_equal(res.record.u, ref.u)
    held = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", duration_s=0.05,
                          data_id=0x3A5C, inject_delay="fixed:2000"))
    assert np.array_equal(held.record.u, ref.u)         # the hold alone changes nothing: the forgery does


# ------------------------------------------------------------------ RunControl STOP from someone else
@pytest.mark.parametrize("knows_data_id", [False, True])
def test_run_control_stop_needs_the_runs_data_id(knows_data_id: bool) -> None:
    fake = codec.ServoCodec(0x7E57 if knows_data_id else 0x1111)
    sent = [0]

    def step(inj: Injector, m) -> None:
        if m is not None and m.arbitration_id == 0x110 and int.from_bytes(bytes(m.data[2:4]), "little") > 200 \
                and sent[0] < 20:
            inj.send(arbitration_id=0x010, data=fake.encode_run_control(codec.RUN_STOP))
            sent[0] += 1

    req = RunRequest(controller="idcarc", scenario="set1", mode="lockstep", duration_s=0.1, data_id=0x7E57)
    if knows_data_id:
        with pytest.raises(RunFailed) as exc:
            run_with(Injector(step), req)
        assert "stopped by RunControl STOP" in exc.value.reason
        return
    res = run_with(Injector(step), req)
    assert sent[0] == 20
    assert rejected(res, "plant")["crc"] >= 20 and rejected(res, "controller")["crc"] >= 20
    same_as_simulate(res, duration_s=0.1)


# ------------------------------------------------------------------ a flood of an unrelated id
def test_a_flood_of_an_unrelated_id_is_counted_and_changes_nothing() -> None:
    def step(inj: Injector, _seen) -> None:
        for _ in range(100):
            inj.send(arbitration_id=0x555, data=b"\x55" * 8)
        time.sleep(0.001)

    inj = Injector(step)
    res = run_with(inj, RunRequest(controller="idcarc", scenario="set1", mode="lockstep", duration_s=0.1))
    assert inj.sent > 5000
    assert rejected(res, "plant")["unknown_id"] > 1000 and rejected(res, "controller")["unknown_id"] > 1000
    same_as_simulate(res, duration_s=0.1)


# ------------------------------------------------------------------ two runs at once
def test_two_runs_at_once_get_their_own_bus() -> None:
    out: dict[int, object] = {}

    def one(i: int) -> None:
        try:
            out[i] = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", duration_s=0.1,
                                    bus="udp_multicast"))
        except BaseException as exc:     # noqa: BLE001
            out[i] = exc

    threads = [threading.Thread(target=one, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    a, b = out[0], out[1]
    assert not isinstance(a, BaseException) and not isinstance(b, BaseException), (a, b)
    assert a.bus.channel != b.bus.channel                     # each its own port
    for res in (a, b):
        fr, resent = res.summary["frames"], res.summary["details"]["lockstep_resent"]
        # a loaded machine answers a sample late, lockstep sends it again and the repeated answer
        # is stale: never more stale commands than samples sent again, none bad or rejected
        assert fr["bad"] == 0 and sum(fr["rejected"].values()) == 0, fr
        assert fr["stale"] <= resent["samples"], (fr, resent)
        same_as_simulate(res, duration_s=0.1)


# ------------------------------------------------------------------ a killed or stopped controller
def _signal_controller_after(delay_s: float, sig: int, resume_after_s: float | None = None):
    def on_start(nodes, choice):
        pid = nodes["controller"].proc.pid

        def go():
            try:
                os.kill(pid, sig)
                if resume_after_s is not None:
                    time.sleep(resume_after_s)
                    os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:        # the run ended before (reported by the test)
                pass
        threading.Timer(delay_s, go).start()
    return on_start


def test_killed_controller_puts_the_plant_in_its_safe_state() -> None:
    with pytest.raises(RunFailed) as exc:
        run(RunRequest(controller="idcarc", scenario="timing", rate_hz=10_000, duration_s=30.0, timeout_s=0.5,
                       watchdog_periods=20), on_start=_signal_controller_after(0.5, signal.SIGKILL))
    s = exc.value.summary
    assert s is not None and "controller killed by SIGKILL" in exc.value.reason
    assert s["outcome"]["status"] == "failed" and s["outcome"]["exit_status"] == 3
    assert "no command from the controller" in s["outcome"]["reason"]
    ss = s["details"]["safe_state"]
    assert ss["entries"] >= 1 and ss["at_end"] and ss["periods"] > 0


def test_killed_controller_records_show_zero_current_after_the_watchdog(tmp_path) -> None:
    """The current held after the controller's last command is that command for the first 19
    periods, then 0 A (watchdog 20).  A hold with sensor noise: the commands are small but
    never 0, and the head stays put however starved the machine is."""
    from hdd_scenario.scenario import SCENARIO_DIR

    scen = tmp_path / "hold-noise.toml"
    scen.write_text((SCENARIO_DIR / "timing.toml").read_text().replace("sensor_noise = false", "sensor_noise = true"))
    try:
        summary = run(RunRequest(controller="idcarc", scenario=str(scen), rate_hz=10_000, duration_s=30.0,
                                 timeout_s=0.5, watchdog_periods=20),
                      on_start=_signal_controller_after(0.3, signal.SIGKILL), keep_dir=tmp_path / "rec").summary
        reason = ""
    except RunFailed as exc:
        summary, reason = exc.summary, exc.reason
    if summary is not None and summary["details"]["diverged"]:     # not the watchdog's doing: say so
        pytest.skip("the loop diverged before the kill: this machine starved both processes (misses "
                    f"{100 * summary['timing']['miss_rate']:.0f} %)")
    assert "no command from the controller" in reason, reason
    from bridge.rtnode import load_records

    pc, pm = load_records(tmp_path / "rec" / "plant.npz")
    n = pm["n_run"]
    app, u, safe = pc["applied_seq"][:n], pc["u"][:n], pc["safe"][:n]
    applied = np.flatnonzero(app >= 0)
    if not applied.size:
        pytest.skip("no command was applied before the kill: this machine starved the controller")
    last = int(applied[-1])                              # the last period a command was applied
    held = u[last + 1:]
    assert held.size > 20 and u[last] != 0.0
    assert np.all(held[:19] == u[last])                  # held for 19 periods ...
    assert np.all(held[19:] == 0.0)                      # ... 0 A from the 20th period without a command
    assert safe[last + 20:].all() and not safe[last]       # (earlier VM stalls may have tripped it too)


def test_stopped_controller_safe_state_then_resync() -> None:
    """SIGSTOP 200 ms: the plant goes to its safe state, then resynchronises when commands
    come back, and the run completes."""
    res = run(RunRequest(controller="idcarc", scenario="timing", rate_hz=10_000, duration_s=3.0, timeout_s=5.0),
              on_start=_signal_controller_after(0.5, signal.SIGSTOP, resume_after_s=0.2))
    s = res.summary
    assert s["timing"]["samples"] == s["details"]["n_steps"] and s["outcome"]["status"] == "completed"
    ss = s["details"]["safe_state"]
    assert ss["entries"] >= 1 and ss["periods"] >= 1000
    pc = res.plant
    n = s["timing"]["samples"]
    safe = pc["safe"][:n].astype(bool)
    assert np.all(pc["u"][:n][safe] == 0.0)
    # the SIGSTOP's episode: the longest run of safe periods; commands are applied again after it
    edges = np.flatnonzero(np.diff(np.concatenate(([0], safe.astype(np.int8), [0]))))
    starts, ends = edges[::2], edges[1::2]
    i = int(np.argmax(ends - starts))
    assert ends[i] - starts[i] >= 1000
    assert np.any(pc["applied_seq"][ends[i]:n] >= 0)     # resynchronised


# ------------------------------------------------------------------ a killed plant
def test_killed_plant_the_controller_still_reports() -> None:
    def on_start(nodes, choice):
        threading.Timer(0.5, nodes["plant"].proc.kill).start()

    with pytest.raises(RunFailed) as exc:
        run(RunRequest(controller="idcarc", scenario="timing", rate_hz=10_000, duration_s=30.0, timeout_s=0.5),
            on_start=on_start)
    s = exc.value.summary
    assert s is not None, exc.value.reason
    assert "plant killed by SIGKILL" in exc.value.reason
    assert s["frames"]["pos_received"] > 100 and s["frames"]["cmd_sent"] > 100
    assert s["details"]["plant"]["status"] == "no records"
    assert s["outcome"]["status"] == "failed"


# ------------------------------------------------------------------ signals to the launcher
def _launch(tmp_path: Path, *args: str) -> subprocess.Popen:
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    return subprocess.Popen(HDD_HIL + ["run", "--controller", "idcarc", "--scenario", "timing", "--json", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _ours(tmp_path: Path) -> list[int]:
    """Processes whose command line names ``tmp_path`` (the nodes: their --records)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if str(tmp_path) in (d / "cmdline").read_bytes().decode(errors="replace"):
                    out.append(int(d.name))
            except OSError:
                pass
    return out


def _wait_running(p: subprocess.Popen, tmp_path: Path, timeout_s: float = 60.0, settle_s: float = 4.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and len(_ours(tmp_path)) < 2:
        assert p.poll() is None, p.communicate()
        time.sleep(0.05)
    time.sleep(settle_s)       # past READY and START (warm-up: several seconds here, more when loaded)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_to_the_launcher_stops_the_run_and_reports(tmp_path: Path, sig: int) -> None:
    for attempt, settle in enumerate((4.0, 10.0, 20.0)):
        work = tmp_path / f"tmp{attempt}"
        work.mkdir()
        p = _launch(work, "--duration", "60")
        _wait_running(p, work, settle_s=settle)
        p.send_signal(sig)
        out, err = p.communicate(timeout=60)
        assert p.returncode == 3, err
        doc = json.loads(out)
        oc = doc["outcome"]
        if "before the start" not in oc["reason"]:
            break              # a loaded machine: the nodes were still warming up; wait longer
    assert "before the start" not in oc["reason"], oc
    assert oc["status"] == "interrupted" and signal.Signals(sig).name in oc["reason"], oc
    assert "RunControl STOP" in oc["reason"]
    assert doc["details"]["plant"]["stopped_by"] == "RunControl"
    assert 0 < doc["timing"]["samples"] < doc["details"]["n_steps"]
    assert list(work.iterdir()) == []                     # the run's temporary files are gone
    assert _ours(work) == []                              # and so are its processes
    assert "Traceback" not in err


def test_children_die_with_a_killed_launcher(tmp_path: Path) -> None:
    work = tmp_path / "tmp"
    work.mkdir()
    p = _launch(work, "--duration", "60")
    _wait_running(p, work)
    children = _ours(work)
    assert len(children) >= 2
    p.kill()
    p.communicate(timeout=30)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _ours(work):
        time.sleep(0.05)
    assert _ours(work) == [], "nodes outlived their launcher"


# ------------------------------------------------------------------ telemetry
def _zenoh_files(pid: int) -> list[str]:
    out = []
    for where in (f"/proc/{pid}/maps",):
        try:
            out += [ln for ln in Path(where).read_text().splitlines() if ".zenoh" in ln and "/dev/shm" in ln]
        except OSError:
            pass
    return out


def _family(pids: list[int]) -> list[int]:
    """``pids`` and their descendants (the sidecars)."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    fam, grew = set(pids), True
    while grew:
        grew = False
        for c, pp in parent.items():
            if pp in fam and c not in fam:
                fam.add(c)
                grew = True
    return sorted(fam)


def test_a_recorded_run_uses_no_zenoh_shared_memory(tmp_path: Path) -> None:
    maps: list[str] = []
    pids: list[int] = []

    def on_start(nodes, choice):
        time.sleep(0.05)         # called once the plant sent its first sample: every session is open
        fam = _family([n.proc.pid for n in nodes.values()] + [os.getpid()])
        pids.extend(fam)
        for pid in fam:
            maps.extend(_zenoh_files(pid))

    from hdd_hil.launcher import TelemetryOptions

    port = 20000 + os.getpid() % 10000
    res = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", duration_s=0.2,
                         telemetry=TelemetryOptions(record=str(tmp_path / "r.rrd"), port=port)), on_start=on_start)
    assert res.summary["telemetry"]["complete"]
    assert len(pids) >= 4 and maps == []


def test_telemetry_with_authentication_refuses_an_anonymous_session(tmp_path: Path) -> None:
    """--zenoh-auth: a session without the pair can neither read the run's telemetry from the
    hub nor inject a rig into its recording."""
    import zenoh

    from hdd_hil.launcher import TelemetryOptions
    from telemetry import layout
    from telemetry.zenoh_session import make_config

    auth = tmp_path / "auth.txt"
    auth.write_text("rig:s3cret-for-the-test\n")
    auth.chmod(0o600)
    port = 20000 + (os.getpid() + 7) % 10000
    got: list = []
    state = {}

    def on_start(nodes, choice):
        listener = zenoh.open(make_config(role="node", port=port))    # the defaults, no credentials
        state["sub"] = listener.declare_subscriber("hdd/**", lambda smp: got.append(str(smp.key_expr)))
        s = zenoh.open(make_config(role="node", port=port))
        state["s"], state["l"] = s, listener
        time.sleep(0.5)
        chans = layout.channels_of("plant")
        start = layout.pack(layout.KIND_START, "authrig", "plant", layout.GROUP_IDS["plant"], len(chans), 0, 0,
                            1e-4, payload=json.dumps({"group": "plant", "channels": list(chans)}).encode())
        data = layout.pack(layout.KIND_DATA, "authrig", "plant", layout.GROUP_IDS["plant"], len(chans), 0, 10**9,
                           1e-4, data=np.zeros((10, len(chans))))
        for key in ("hdd/intruder/plant/plant", "hdd/authrig/plant/plant"):   # a fake rig, and into the real one
            s.put(key, start)
            s.put(key, data)

    res = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", duration_s=0.2,
                         telemetry=TelemetryOptions(record=str(tmp_path / "r.rrd"), port=port, auth=str(auth),
                                                    rig="authrig")), on_start=on_start)
    time.sleep(0.3)
    state["s"].close()
    state["l"].close()
    tm = res.summary["telemetry"]
    assert tm["complete"]
    assert not [k for k in got if "/controller/" in k]      # the anonymous subscriber heard nothing of the run
    report = res.recorder_report
    assert {st["rig"] for st in report["streams"]} == {"authrig"}   # and injected nothing
    assert all(st["expected_samples"] == st["received_samples"] == res.summary["timing"]["samples"]
               for st in report["streams"]), report["streams"]


def test_an_auth_file_readable_by_others_is_refused(tmp_path: Path) -> None:
    from hdd_core.errors import UserError
    from telemetry.zenoh_session import read_auth_file

    f = tmp_path / "auth.txt"
    f.write_text("a:b\n")
    f.chmod(0o644)
    with pytest.raises(UserError, match="readable by other users"):
        read_auth_file(str(f))


# ------------------------------------------------------------------ a stall named, and exit 5
def test_a_stopped_controller_is_named_as_the_cause_of_its_hold() -> None:
    """SIGSTOP the controller for 100 ms: the samples wait in its socket (their kernel receive
    times against its reads), so the hold they cause is the controller's, not the law's."""
    res = run(RunRequest(controller="idcarc", scenario="timing", rate_hz=10_000, duration_s=2.0, timeout_s=5.0),
              on_start=_signal_controller_after(0.5, signal.SIGSTOP, resume_after_s=0.1))
    ms = res.summary["details"]["misses"]
    longest = ms["longest"]
    assert longest["periods"] >= 500, ms                       # 100 ms at 10 kHz, minus the run's own slack
    assert longest["cause"] == "controller", longest
    assert ms["counts"]["controller"] >= longest["periods"]
    assert res.summary["rig"]["held_real_time"]                # it passed: a hold, but no failed verdict
    from hdd_hil.misses import describe_hold
    assert "the controller was woken late or not running" in describe_hold(longest, 10_000)


def test_a_verdict_lost_to_a_rig_stall_exits_5_and_says_so() -> None:
    """The controller stopped for 300 ms in track following: the plant's watchdog cuts the current, the
    head drifts off the track; the verdict fails and the reason names the stall (exit 5, not 4)."""
    from hdd_hil.cli_run import exit_status

    res = run(RunRequest(controller="idcarc", scenario="demo", duration_s=1.5, timeout_s=5.0),
              on_start=_signal_controller_after(0.2, signal.SIGSTOP, resume_after_s=0.3))
    s = res.summary
    assert s["verdict"] == "fail", "300 ms at 0 A in track following should have lost the track"
    assert s["rig"]["held_real_time"] is False
    assert s["reason"].startswith("the rig could not hold real time: the controller was woken late or not running")
    assert "the law was not judged" in s["reason"]
    assert exit_status(s) == 5
    s2 = dict(s, rig={"held_real_time": True, "reason": None})
    assert exit_status(s2) == 4 and exit_status(dict(s, verdict="pass")) == 0
