"""``hdd-hil replay FILE``: a recorded position stream fed to a controller offline.

The bus log's PositionSample frames (0x110), in file order, are the stream: the
16-bit sequence number is unwrapped into the sample index k (a frame not newer than
the last one, modulo 2**16, is stale and skipped).  Every frame is checked end to end
as the nodes check it, with the data ID of the run that wrote the log: given
(``data_id``), or found from the log's control frames (:func:`bridge.codec.find_data_id`);
a frame that does not check is counted ``bad`` and skipped.  A fresh controller
(:func:`rt_controller.simulate.make_controller`, as in ``simulate`` and ``run``)
is stepped on each ``(y_m, k)``; its command, quantized as the bus quantizes it
(:func:`bridge.codec.quantize_current`), is compared with the logged CurrentCommand
(0x100) of the same sample.  A log of any run of the same controller on the same
scenario replays exactly (the controller sees the same positions), whatever the
timing of the run was: that checks a logged run, and shows what another controller
would have commanded on the same measurements (open loop: its commands never
reach the plant).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from bridge import codec
from bridge.buslog import read_bus_log
from hdd_core.errors import UserError
from rt_controller.scenario import load_scenario
from rt_controller.simulate import make_controller


def log_data_id(frames: list) -> int:
    """The data ID under which the control frames (RunControl, heartbeats) of ``frames`` check;
    :class:`UserError` when there are none or none checks."""
    control = [(m.arbitration_id, bytes(m.data)) for m in frames
               if not m.is_extended_id and not m.is_remote_frame and not m.is_error_frame
               and m.arbitration_id in (codec.ID_RUN_CONTROL, codec.ID_HEARTBEAT_PLANT, codec.ID_HEARTBEAT_CONTROLLER)
               and len(m.data) == 8][:8]
    if not control:
        raise UserError("no RunControl or heartbeat frame in the log to find its data ID from: pass --data-id")
    found = codec.find_data_id(control)
    if not found:
        raise UserError("the log's control frames check under no data ID (not a log of this bus, or damaged): "
                        "pass --data-id")
    return found[0]


def read_servo_stream(path: str | Path, data_id: int | None = None) -> dict:
    """Positions and commands of a bus log, by unwrapped sample index."""
    pos_k: list[int] = []
    pos_y: list[float] = []
    cmds: dict[int, float] = {}
    stale = other = bad = bad_pos = 0
    last_k = -1
    cmd_seq: list[tuple[int, float]] = []
    frames = list(read_bus_log(path))
    if not any(m.arbitration_id == codec.ID_POSITION_SAMPLE for m in frames):
        raise UserError(f"{path}: no PositionSample frames (id 0x{codec.ID_POSITION_SAMPLE:03X}) in the log")
    try:
        cdc = codec.ServoCodec(data_id if data_id is not None else log_data_id(frames))
    except UserError as exc:
        raise UserError(f"{path}: {exc}") from None
    for msg in frames:
        aid = msg.arbitration_id
        if codec.frame_kind_fault(msg):
            bad += 1
            continue
        if aid == codec.ID_POSITION_SAMPLE:
            # the first frame's k is its seq (a log may start anywhere in epoch 0), then unwrapped
            cause, k, y_m, _flags = cdc.read_position_sample(msg, last_k if last_k >= 0 else 0x7FFF)
            if cause:
                bad += 1
                bad_pos += 1
                continue
            if last_k >= 0 and k <= last_k:
                stale += 1
                continue
            last_k = k
            pos_k.append(k)
            pos_y.append(y_m)
        elif aid == codec.ID_CURRENT_COMMAND:
            cause, j, u, _mode, _status = cdc.read_current_command(msg, last_k if last_k >= 0 else 0)
            if cause:
                bad += 1
                continue
            cmd_seq.append((j, u))
        else:
            other += 1
    # commands by the sample they answer (unwrapped by the codec, checked with its epoch)
    known = set(pos_k)
    dup = 0
    for j, u in cmd_seq:
        if j not in known:
            other += 1
        elif j in cmds:
            dup += 1
        else:
            cmds[j] = u
    return {"k": np.array(pos_k, dtype=np.int64), "y_m": np.array(pos_y), "commands": cmds,
            "stale": stale, "other": other, "bad": bad, "bad_positions": bad_pos, "duplicate_commands": dup,
            "data_id": cdc.data_id}


def replay(path: str | Path, *, controller: str, scenario: str, rate_hz: float | None = None,
           duration_s: float | None = None, plant: str | None = None, data_id: int | None = None,
           gains: str | None = None) -> dict:
    """Replay the log at ``path``; the report (keys in docs/realtime.md)."""
    stream = read_servo_stream(path, data_id)
    ks, ys, cmds = stream["k"], stream["y_m"], stream["commands"]
    if ks.size == 0 and stream["bad_positions"]:
        given = (f"the data ID {data_id} given (--data-id); without it the run's is found from the log's control "
                 "frames" if data_id is not None else f"the data ID {stream['data_id']} of the log's control frames")
        raise UserError(f"{path}: {stream['bad_positions']} PositionSample frames (id "
                        f"0x{codec.ID_POSITION_SAMPLE:03X}), none of which checks under {given}")
    if ks.size == 0:
        raise UserError(f"{path}: no PositionSample frames (id 0x{codec.ID_POSITION_SAMPLE:03X}) in the log")
    scn = load_scenario(scenario, plant=plant, rate_hz=rate_hz, duration_s=duration_s)
    if int(ks[-1]) >= scn.n_steps:
        raise UserError(f"{path}: the log holds samples up to k = {int(ks[-1])}, the scenario {scn.name!r} only "
                        f"{scn.n_steps} at {scn.rate_hz:g} Hz: pass --duration / --rate of the recorded run")
    ctrl = make_controller(controller, scn, scn.trajectory(), gains=gains)
    q = codec.quantize_current
    u_replay = np.empty(ks.size)
    step = ctrl.step
    for i in range(ks.size):
        u_replay[i] = q(step(float(ys[i]), int(ks[i])))
    logged = np.array([cmds.get(int(k), math.nan) for k in ks])
    have = np.isfinite(logged)
    diff = np.abs(u_replay[have] - logged[have])
    mism = np.flatnonzero(u_replay[have] != logged[have])
    return {
        "file": str(path),
        "controller": ctrl.name,
        "scenario": scn.name,
        "rate_hz": scn.rate_hz,
        "samples": int(ks.size),
        "first_k": int(ks[0]),
        "last_k": int(ks[-1]),
        "gaps": int(np.count_nonzero(np.diff(ks) != 1)) if ks.size > 1 else 0,
        "commands_logged": len(cmds),
        "compared": int(np.count_nonzero(have)),
        "equal": int(np.count_nonzero(have)) - int(mism.size),
        "max_abs_diff_a": float(diff.max()) if diff.size else math.nan,
        "rms_diff_a": float(np.sqrt(np.mean(diff ** 2))) if diff.size else math.nan,
        "first_mismatch_k": int(ks[have][mism[0]]) if mism.size else None,
        "missing_commands": int(np.count_nonzero(~have)),
        "stale_positions": stream["stale"],
        "duplicate_commands": stream["duplicate_commands"],
        "bad_frames": stream["bad"],
        "other_frames": stream["other"],
        "clamps": int(ctrl.clamps),
    }


def format_report(doc: dict) -> str:
    same = doc["compared"] and doc["equal"] == doc["compared"]
    lines = [
        f"replay    {doc['file']}: {doc['samples']} position samples (k {doc['first_k']} .. {doc['last_k']}, "
        f"{doc['gaps']} gaps, {doc['stale_positions']} stale) into {doc['controller']} on {doc['scenario']} "
        f"at {doc['rate_hz']:g} Hz",
        f"commands  {doc['compared']} compared with the log: {doc['equal']} equal"
        + (" (the replay reproduces the logged commands exactly)" if same else
           f", max |diff| {doc['max_abs_diff_a']:.4g} A, rms {doc['rms_diff_a']:.4g} A, first mismatch at "
           f"k = {doc['first_mismatch_k']}"),
        f"          {doc['missing_commands']} samples without a logged command; "
        f"{doc['bad_frames']} bad and {doc['other_frames']} other frames skipped",
    ]
    return "\n".join(lines)
