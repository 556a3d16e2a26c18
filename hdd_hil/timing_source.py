"""``--timing-from FILE``: the command timing of a real-time run, fed to an offline run.

The machine's own timing, recorded by ``hdd-hil run``, becomes a
:class:`rt_controller.timing.Schedule` for ``simulate`` (and ``tolerance``), so a controller
is judged exactly and reproducibly under the latency, jitter and misses a real run had:

* ``.rrd`` (``run --record``): the plant's ``timing`` stream, per sample k the tick lateness
  and the round trip (tick -> arrival of command k), so command k arrived ``(lateness +
  round trip) / T`` periods after its tick (never: lost); the plant stream's ``safe_state``
  marks the safe-state periods (0 A). The plant's rules (:func:`rt_controller.timing.
  from_arrivals`) turn the arrivals into what each period applied;
* ``.npz`` (a plant node's ``--records`` file): what each period applied and at which
  arrival fraction, as the plant recorded it (exact: :func:`rt_controller.timing.
  from_plant_records`);
* a bus log (``.log`` ``.blf`` ``.asc``, ``run --bus-log``): the time from PositionSample k
  to CurrentCommand k on the log's clock (the frames checked end to end with the run's
  data ID found from its control frames). The log's times are those of the listener that
  wrote it: kernel receive times on SocketCAN, the launcher's receive times on the
  host-local bus (coarser: a listener at idle priority).

A recording shorter than the offline run leaves the remaining periods at the scenario's
fixed delay (reported as ``padded``); a longer one is cut.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from rt_controller import timing as tm

from hdd_core.errors import UserError
from hdd_core.files import regular_file

from bridge.buslog import SUFFIXES as BUS_LOG_SUFFIXES
from bridge.buslog import is_bus_log


def _fit(sch: tm.Schedule, n: int, delay: float) -> tuple[tm.Schedule, int, int]:
    """Cut or pad (with ``delay``) ``sch`` to ``n`` periods; also how many came from the file."""
    m = sch.n
    if m >= n:
        return tm.Schedule(sch.src[:n].copy(), sch.tau[:n].copy(), sch.source), n, 0
    pad = tm.fixed_delay(n, delay)
    src, tau = pad.src.copy(), pad.tau.copy()
    src[:m], tau[:m] = sch.src, sch.tau
    # the first padded periods: the file's last commands may land in them
    return tm.Schedule(src, tau, sch.source), m, n - m


def arrivals_from_rrd(path: str | Path, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(arrival in periods per sample, safe-state flag per sample) from a recording."""
    a, safe, _T = _rrd_arrivals(path, rate_hz)
    return a, safe


def _rrd_arrivals(path, rate_hz: float) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`arrivals_from_rrd` and the recorded run's period [s]."""
    from telemetry.review import load_recording

    rigs = load_recording(path)
    rd = next(iter(rigs.values()))
    st = rd.streams.get(("plant", "timing"))
    if st is None or "round_trip" not in st.x:
        raise UserError(f"{path}: no plant timing stream in this recording (recorded with an older hdd-hil?)")
    k = np.asarray(st.k, np.int64)
    n = int(k.max()) + 1 if k.size else 0
    T = st.period or 1.0 / rate_hz
    a = np.full(n, math.inf)
    lat = np.nan_to_num(np.asarray(st.x["tick_lateness"], float), nan=0.0)
    rt = np.asarray(st.x["round_trip"], float)
    ok = np.isfinite(rt)
    a[k[ok]] = np.maximum(0.0, (lat[ok] + rt[ok]) / T)
    safe = np.zeros(n, bool)
    ps = rd.streams.get(("plant", "plant"))
    if ps is not None and "safe_state" in ps.x:
        kk = np.asarray(ps.k, np.int64)
        v = np.nan_to_num(np.asarray(ps.x["safe_state"], float)) > 0.5
        safe[kk[(kk < n) & v]] = True
    return a, safe, T


def arrivals_from_bus_log(path: str | Path, rate_hz: float) -> np.ndarray:
    """Arrival (periods after the sample) of every command of a bus log, by sample index."""
    from bridge import codec
    from bridge.buslog import read_bus_log

    from .replay import log_data_id

    frames = list(read_bus_log(path))
    try:
        cdc = codec.ServoCodec(log_data_id(frames))
    except UserError as exc:
        raise UserError(f"{path}: {exc}") from None
    t_pos: dict[int, float] = {}
    t_cmd: dict[int, float] = {}
    last_k = -1
    for m in frames:
        if codec.frame_kind_fault(m):
            continue
        if m.arbitration_id == codec.ID_POSITION_SAMPLE:
            cause, k, _y, _f = cdc.read_position_sample(m, last_k if last_k >= 0 else 0x7FFF)
            if not cause and k > last_k:
                last_k = k
                t_pos[k] = float(m.timestamp)
        elif m.arbitration_id == codec.ID_CURRENT_COMMAND:
            cause, j, *_ = cdc.read_current_command(m, last_k if last_k >= 0 else 0)
            if not cause and j in t_pos and j not in t_cmd:
                t_cmd[j] = float(m.timestamp)
    if not t_pos:
        raise UserError(f"{path}: no PositionSample frames that check in this log")
    n = max(t_pos) + 1
    a = np.full(n, math.inf)
    for j, t in t_cmd.items():
        a[j] = max(0.0, (t - t_pos[j]) * rate_hz)
    return a


def schedule_of(path: str | Path, rate_hz: float) -> tuple[tm.Schedule, str, float]:
    """The timing of the run recorded in ``path`` (module doc): its schedule, the kind of file,
    and the recorded run's period [s] (a bus log: ``1 / rate_hz``, its times are seconds)."""
    p = regular_file(path, "--timing-from")
    suffix = p.suffix.lower()
    if suffix == ".rrd":
        a, safe, T = _rrd_arrivals(p, rate_hz)
        sch = tm.from_arrivals(a, f"{p.name} (telemetry: tick lateness + round trip)")
        sch.src[safe & (sch.src < 0)] = tm.SAFE
        return sch, "rrd", T
    if suffix == ".npz":
        cols, rows, meta = _plant_records(path, p, "applied_seq")
        return tm.from_plant_records(cols, rows, f"{p.name} (plant records)"), "plant records", \
            1.0 / float(meta.get("rate_hz") or rate_hz)
    if is_bus_log(p):
        return tm.from_arrivals(arrivals_from_bus_log(p, rate_hz), f"{p.name} (bus log times)"), "bus log", \
            1.0 / rate_hz
    raise UserError(f"--timing-from {path}: expected a .rrd recording, a plant .npz records file or a bus "
                    f"log ({', '.join(BUS_LOG_SUFFIXES)})")


def delay_of(path: str | Path, rate_hz: float) -> dict:
    """The command delay of the run recorded in ``path``: its switch delays summarised
    (:func:`rt_controller.timing.delay_summary`: the mean is what a loop on that rig is designed
    for), with the file and its kind."""
    sch, kind, T = schedule_of(path, rate_hz)
    try:
        doc = tm.delay_summary(tm.switch_delays(sch), T, sch.n)
    except ValueError as exc:
        raise UserError(f"--timing-from {path}: {exc}") from None
    return {**doc, "path": str(path), "kind": kind}


def load_timing(path: str | Path, scn) -> tuple[tm.Schedule, dict]:
    """The schedule for ``scn`` from ``path`` (module doc) and a JSON-ready description."""
    p = Path(path)
    sch, kind, _T = schedule_of(p, scn.rate_hz)
    fitted, from_file, padded = _fit(sch, scn.n_steps, scn.delay_fraction)
    st = fitted.stats()
    return fitted, {"path": str(p), "kind": kind, "periods_from_file": from_file, "padded": padded, **st}


def _plant_records(path, p: Path, column: str):
    """The plant's records at ``p`` (columns, rows run), or a one-line error naming ``path``."""
    from bridge import rtnode
    try:
        cols, meta = rtnode.load_records(p)
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"--timing-from {path}: not a node records file ({exc})") from None
    if column not in cols:
        raise UserError(f"--timing-from {path}: not the plant's records (no {column} column)")
    return cols, int(meta.get("n_run", len(cols[column]))), meta


def load_arrivals(path: str | Path, scn) -> tuple[np.ndarray, str]:
    """Per-command arrival times (periods after the tick, ``inf``: never), ``scn.n_steps`` of
    them (a shorter file padded with the scenario's delay), for ``tolerance --timing-from``."""
    p = regular_file(path, "--timing-from")
    suffix = p.suffix.lower()
    if suffix == ".rrd":
        a, _safe = arrivals_from_rrd(p, scn.rate_hz)
    elif is_bus_log(p):
        a = arrivals_from_bus_log(p, scn.rate_hz)
    elif suffix == ".npz":
        cols, rows, _meta = _plant_records(path, p, "arrival_ns")
        arr, grid = np.asarray(cols["arrival_ns"][:rows], float), np.asarray(cols["grid_ns"][:rows], float)
        slip = np.cumsum(np.asarray(cols.get("slip_ns", np.zeros(rows))[:rows], float))
        a = np.where(arr >= 0, np.maximum(0.0, (arr - grid - slip) * scn.rate_hz / 1e9), math.inf)
    else:
        raise UserError(f"--timing-from {path}: expected a .rrd recording, a plant .npz records file or a bus "
                        f"log ({', '.join(BUS_LOG_SUFFIXES)})")
    n = scn.n_steps
    out = np.full(n, float(scn.delay_fraction))
    m = min(n, len(a))
    out[:m] = a[:m]
    return out, f"{p.name}: {m} recorded arrivals" + (f", {n - m} padded at {scn.delay_fraction:g} T" if m < n else "")
