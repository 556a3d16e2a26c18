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
from rt_controller.scenario import load_scenario
from rt_controller.simulate import quantize_position_array, run_closed_loop, summarize

GROUP = "239.74.163.2"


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
    assert set(doc["frames"]) == {"pos_sent", "pos_received", "cmd_sent", "cmd_received", "stale", "bad"}
    assert doc["mode"] == "lockstep" and doc["controller"] == "IDCARC" and doc["scenario"] == "set1"


# ------------------------------------------------------------------ realtime: consistent report
def test_realtime_10khz_report_is_consistent() -> None:
    res = run(RunRequest(controller="idcarc", scenario="runout", rate_hz=10_000, duration_s=1.0,
                         bus=bus_spec(), timeout_s=5.0))
    s, d = res.summary, res.summary["details"]
    t, fr = s["timing"], s["frames"]
    pc = res.plant
    n = t["samples"]
    assert s["mode"] == "realtime" and s["rate_hz"] == 10_000
    assert 0 < n <= 10_000
    assert n == 10_000 or d["diverged"]          # only a divergence (a VM stall in a seek) ends it early
    # counts add up
    assert fr["pos_sent"] == n
    assert fr["pos_received"] + d["samples_lost"] <= fr["pos_sent"]
    assert fr["cmd_sent"] == fr["cmd_received"]       # all arrived before the controller's STOPPED heartbeat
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

    res = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", bus=bus_spec()), on_start=inject)
    d = res.summary["details"]
    # plant: unknown + extended + wrong-DLC command; controller: unknown + extended + wrong-DLC sample
    assert d["bad"] == {"plant": 9, "controller": 9}
    assert res.summary["frames"]["bad"] == 18
    # and ignored: the run is still exactly the offline simulation
    scn = load_scenario("set1")
    ref = run_closed_loop(scn, "idcarc")
    assert np.array_equal(res.record.u, ref.u) and np.array_equal(res.record.y_m, ref.y_m)


# ------------------------------------------------------------------ bus log
@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("buslog") / "run.log"
    res = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", bus=bus_spec(),
                         bus_log=str(path)))
    return path, res


def test_bus_log_readable_and_equal_to_records(logged_run) -> None:
    path, res = logged_run
    frames = list(can.LogReader(path))
    assert len(frames) == res.bus_log_frames
    pos = [codec.decode_position_sample(bytes(m.data)) for m in frames
           if m.arbitration_id == codec.ID_POSITION_SAMPLE]
    cmd = [codec.decode_current_command(bytes(m.data)) for m in frames
           if m.arbitration_id == codec.ID_CURRENT_COMMAND]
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
                                   data=codec.encode_position_sample(k, 0.0), is_extended_id=False))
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
def test_plant_timing_model_with_a_scripted_controller(tmp_path) -> None:
    """The plant alone (python -m rt_plant --autostart) against a scripted controller in
    this process, at 5 kHz. Per ten samples: k%10 == 3 unanswered (held); 5 answered only
    after sample 6 arrived, then 6 on time (5 is superseded); 8 answered after sample 9
    arrived and 9 not at all (8 applies late in period 9); 1 answered, then again
    (duplicate) and with seq k-2 (out of order): both stale."""
    import subprocess
    import sys

    from hdd_hil.rtnode import load_records

    spec = bus_spec()
    records = tmp_path / "plant.npz"
    bus, _ = open_bus(spec, node="scripted-controller", receive_ids=None)
    proc = subprocess.Popen([sys.executable, "-m", "rt_plant", "--scenario", "runout", "--rate", "5000",
                             "--duration", "0.2", "--bus", spec, "--autostart", "--records", str(records),
                             "--timeout", "1"], stderr=subprocess.PIPE, text=True)

    def cmd(seq):
        bus.send(can.Message(arbitration_id=codec.ID_CURRENT_COMMAND, is_extended_id=False,
                             data=codec.encode_current_command(seq, 0.0)))

    try:
        deadline = time.monotonic() + 30
        next_hb = 0.0
        started = False
        while time.monotonic() < deadline:
            if not started and time.monotonic() >= next_hb:
                bus.send(can.Message(arbitration_id=codec.ID_HEARTBEAT_CONTROLLER, is_extended_id=False,
                                     data=codec.encode_heartbeat(codec.STATE_READY, 0, 0, 0)))
                next_hb = time.monotonic() + 0.1
            msg = bus.recv(0.001 if not started else 0)
            if msg is None:
                continue
            if msg.arbitration_id == codec.ID_RUN_CONTROL:
                command = codec.decode_run_control(msg.data)[0]
                started = started or command == codec.RUN_START
                if command == codec.RUN_STOP:
                    break
                continue
            if msg.arbitration_id != codec.ID_POSITION_SAMPLE:
                continue
            k = codec.decode_position_sample(msg.data)[0]
            r = k % 10
            if r in (6, 9):
                cmd(k - 1)               # the late answer to sample 5 (8), once sample 6 (9) arrived
            if r in (3, 5, 8, 9):
                continue                 # 3, 9: never answered; 5, 8: answered with the next sample
            cmd(k)
            if r == 1:
                cmd(k)                   # duplicate
                cmd(k - 2)               # out of order
    finally:
        bus.shutdown()
        out = proc.communicate(timeout=30)[1]
    assert proc.returncode == 0, out
    cols, meta = load_records(records)
    n = meta["n_run"]
    assert n == 1000
    app, miss, arrp = cols["applied_seq"][:n], cols["miss"][:n], cols["arrival_period"][:n]
    ks = np.arange(n)
    r = ks % 10
    # never answered: always a miss
    assert np.all(miss[r == 3] == 1)
    assert np.all(miss[r == 9] == 1)
    ok = 0
    for c0 in range(0, n - 10, 10):
        k = ks[c0:c0 + 10]
        good = (app[c0 + 3] == -1 and miss[c0 + 5] == 1 and app[c0 + 5] == -1 and arrp[c0 + 5] == c0 + 6
                and app[c0 + 6] == c0 + 6 and app[c0 + 9] == c0 + 8 and arrp[c0 + 8] == c0 + 9
                and all(app[j] == j for j in k[[0, 1, 2, 4, 6, 7]]))
        ok += good
    cycles = (n - 10) // 10 + 1
    assert ok >= 0.8 * cycles, f"only {ok} of {cycles} cycles as scripted"
    c = meta["counts"]
    assert c["misses"] == c["late_applied"] + c["held"]
    assert c["cmd_received"] == c["on_time"] + c["late_applied"] + c["superseded"] + c["stale"] + c["after_end"]
    assert c["stale"] >= 1.6 * cycles            # two per cycle when on time
    assert c["superseded"] >= 0.8 * cycles and c["late_applied"] >= 0.8 * cycles
