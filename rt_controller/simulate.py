"""Closed-loop simulation in one process: the plant and controller objects that the
real-time processes step, wired in lockstep with the bus's quantization.

One period, identical in ``simulate``, in the batched robust run and (over CAN) in the
lockstep two-process run:

    y_m[k] -> quantize_position -> controller.step(y_m, k) -> u[k]
           -> quantize_current -> plant.step(u[k], delay_fraction) -> y_m[k+1]

With an excitation (``excitation``: d[k], one run; a loop measurement, docs/measure.md) the
plant applies u[k] + d[k] in period k, as the real-time plant does with ``--excite``; ``u``
in the record stays the controller's command, ``excitation`` holds d.

With a command timing (``timing``: a :class:`rt_controller.timing.Schedule`) the plant
applies in period k the command the schedule names (its own, a late one, none: held, or
the safe state's 0 A) at the schedule's arrival fraction, per run of a batch
(``hdd-hil tolerance``, ``simulate --timing-from``); ``u`` in the record is then the
current in force after the period's switch, as the real-time plant records it.

Errors for the indices are e = y_m - y_d (the position the servo sees minus the
reference; for track following this is -PES). A run diverges when |e| exceeds
``DIVERGE_M`` or anything becomes non-finite; it is then reported as unstable.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field

import numpy as np

from bridge.codec import (quantize_current, quantize_current_array, quantize_position,  # noqa: F401
                          quantize_position_array)
from hdd_core.errors import UserError
from rt_plant.plant import Plant, PlantParams

from .laws import setup as controller_setup
from .indices import pes_statistics, performance_indices
from . import fused, laws
from .kernels import REF_YD
from hdd_scenario.scenario import Scenario
from hdd_scenario.verdict import RULES as VERDICT
from hdd_scenario.verdict import judge

CONTROLLERS = laws.names()     # the built-in laws (rt_controller.laws: also a user's FILE.py:Class)
DIVERGE_M = VERDICT.diverge_m   # |e| beyond 10 mm (10 000 tracks, ~ the actuator stroke): diverged
MIN_RRO_REVS = 4                # whole settled revolutions needed to split RRO from NRRO


def make_controller(name: str, scn: Scenario, trajectory, gains=None, n_runs: int | None = None,
                    robust: str | None = None, setup=None):
    """The controller ``name`` for ``scn`` (any law of :mod:`rt_controller.laws`), with the
    setup of :func:`rt_controller.laws.setup` (designed for the scenario's nominal
    plant; ``gains``: a gains file's overrides). ``setup``: an already made setup.

    A built-in law, one loop (``n_runs`` None): compiled (:class:`rt_controller.kernels.CompiledLaw`,
    what the real-time node and ``simulate`` step); a batch: the readable class on arrays. A
    user's law: its object behind :class:`hdd_core.law.UserLaw`."""
    return laws.resolve(name).make(scn, trajectory, setup or controller_setup(name, scn, gains), n_runs=n_runs,
                                   robust=robust)


def design_summary(dsg) -> dict:
    """The margins of the loop a run used, for its JSON (``design``)."""
    m = dsg.margins
    return {"source": dsg.source, "crossover_hz": m.crossover_hz, "gain_margin_db": m.gain_margin_db,
            "phase_margin_deg": m.phase_margin_deg, "sensitivity_peak_db": m.sensitivity_peak_db,
            "closed_loop_stable": m.closed_loop_stable, "meets_requirements": dsg.meets_requirements,
            "failures": dsg.failures, "filters": [sec.describe() for sec in dsg.sections]}


@dataclass
class Record:
    """Per-sample record of a closed-loop run (columns over runs for a batch)."""

    dt: float
    t: np.ndarray
    y: np.ndarray          # true head position [m]
    y_m: np.ndarray        # measured (quantized) position [m]
    y_d: np.ndarray        # reference [m]
    target: np.ndarray     # target track position [m]
    u: np.ndarray          # command as applied (clamped, quantized) [A]
    theta: np.ndarray      # (n, 4[, runs]) estimates
    p: np.ndarray
    mode: np.ndarray
    rro: np.ndarray
    nrro: np.ndarray
    f_d: np.ndarray
    n_valid: int
    diverged: object       # bool or (runs,) bool
    clamps: object
    meta: dict = field(default_factory=dict)
    excitation: np.ndarray | None = None   # d added to u at the plant input (a loop measurement) [A]

    @property
    def e(self) -> np.ndarray:
        """e = y_m - y_d (columns over runs for a batch)."""
        return self.y_m - (self.y_d[:, None] if self.y_m.ndim == 2 else self.y_d)


def run_closed_loop(scn: Scenario, controller: str, *, seed: int | None = None, gains=None,
                    robust: str | None = None, params: PlantParams | None = None,
                    seeds=None, progress=None, full_record: bool = True, setup=None, timing=None,
                    fused_loop: bool = True, excitation=None) -> Record:
    """Simulate ``controller`` on ``scn``; a batch when ``params.n_runs`` is set.

    ``full_record=False`` keeps only what the indices need (y_m, u; the other columns
    are read-only zeros, allocating nothing): the robust run's choice. Such a batch runs in
    the fused compiled loop (:mod:`rt_controller.fused`: every run bit for bit this loop's
    single run of its plant and seed) unless ``fused_loop=False`` (the readable batch: the
    classes of rt_controller.arc / msc on arrays, the batched ``Plant.step``). ``timing``: a
    :class:`rt_controller.timing.Schedule` of the commands (module doc), of the batch's
    shape, at least as long as the run. ``excitation``: d[k] added to the current the plant
    applies (one run, at least as long as the run).
    """
    n_runs = params.n_runs if params is not None else None
    if n_runs is not None and not laws.resolve(controller).batch:
        return _run_one_at_a_time(scn, controller, params, seeds, setup or controller_setup(controller, scn, gains),
                                  timing, progress, scn.seed if seed is None else seed, full_record)
    if (n_runs is not None and not full_record and fused_loop and laws.resolve(controller).fused
            and fused.supported(scn, timing)):
        return _run_fused(scn, controller, params, seeds, robust, setup or controller_setup(controller, scn, gains),
                          timing, progress, scn.seed if seed is None else seed)
    traj = scn.trajectory()
    plant = Plant(scn.plant, scn.dt, scn.disturbance, params=params, delay_fraction=scn.delay_fraction,
                  horizon=scn.n_steps + 2)
    setup = setup or controller_setup(controller, scn, gains)
    ctrl = make_controller(controller, scn, traj, n_runs=n_runs, robust=robust, setup=setup)
    seed = scn.seed if seed is None else seed
    n = scn.n_steps
    batch = n_runs is not None
    shape = (n, n_runs) if batch else (n,)
    kept = ("y_m", "u") if not full_record else ("y", "y_m", "u", "p", "mode", "rro", "nrro", "f_d")
    # one loop records into lists (a list item is set in a third of the time of an array's)
    new = (lambda: np.zeros(shape)) if batch else (lambda: [0.0] * n)  # noqa: E731
    rec = {k: new() if k in kept else np.broadcast_to(0.0, shape)
           for k in ("y", "y_m", "u", "p", "mode", "rro", "nrro", "f_d")}
    theta_shape = (n, 4, n_runs) if batch else (n, 4)
    theta = (np.zeros(theta_shape) if batch else [None] * n) if full_record else np.broadcast_to(0.0, theta_shape)
    y_d = np.zeros(n) if batch else [0.0] * n
    target = np.zeros(n) if batch else [0.0] * n
    qp = quantize_position_array if batch else quantize_position
    qc = quantize_current_array if batch else quantize_current
    s = plant.reset(seeds if (batch and seeds is not None) else seed)
    y, y_m = s[0], qp(s[1])
    diverged = np.zeros(n_runs, bool) if batch else False
    n_valid = n
    at, target_at = traj.at, traj.target_at
    step_c, step_p = ctrl.step, plant.step
    dt = scn.dt
    diverge_m = np.array(DIVERGE_M) if batch else DIVERGE_M     # 0-d: see hdd_core.ops.const
    rec_y_m, rec_u = rec["y_m"], rec["u"]
    d = None
    if excitation is not None:
        if batch or len(excitation) < n:
            raise ValueError(f"excitation: one run of at least {n} samples")
        d = [float(v) for v in excitation[:n]]   # floats, as the plant process adds them
    if timing is not None:
        if timing.n < n or timing.runs != n_runs:
            raise UserError(f"command timing ({timing.source}): {timing.n} periods x {timing.runs or 1} runs, "
                            f"the run needs {n} x {n_runs or 1}")
        t_src, t_tau = timing.src, timing.tau
        u_cmd = np.zeros((n, n_runs) if batch else n)           # every command computed so far
        cols = np.arange(n_runs) if batch else None
        zero_u = np.zeros(n_runs) if batch else 0.0
        delay0 = scn.delay_fraction     # a held or safe period switches (to 0 A) at the fixed fraction
        u_in_force = 0.0
    # a batch keeps stepping runs that diverged (frozen below): silence their overflows
    with np.errstate(all="ignore") if batch else contextlib.nullcontext():
        for k in range(n):
            u = qc(step_c(y_m, k))
            yd = at(k * dt)[0]
            y_d[k] = yd
            target[k] = target_at(k * dt)
            rec_y_m[k] = y_m
            rec_u[k] = u
            if full_record:
                rec["y"][k] = y
                rec["p"][k] = ctrl.p
                rec["mode"][k] = ctrl.mode
                rec["rro"][k] = s[2]
                rec["nrro"][k] = s[3]
                rec["f_d"][k] = s[4]
                if batch:
                    for i in range(4):
                        theta[k, i] = ctrl.theta_hat[i]
                else:
                    theta[k] = tuple(ctrl.theta_hat)
            if batch:
                diverged |= ~(np.abs(y_m - yd) <= diverge_m)     # as below: also NaN
                any_diverged = diverged.any()
                if any_diverged:
                    # freeze diverged runs at a finite value so they cannot overflow others' math
                    u = np.where(diverged, 0.0, u)
            elif not (abs(y_m - yd) <= diverge_m):
                diverged = True
                n_valid = k + 1
                break
            if timing is None:
                s = step_p(u) if d is None else step_p(u + d[k])
            else:                   # the schedule's command of this period, at its arrival
                u_cmd[k] = u
                j = t_src[k]
                if batch:
                    src = np.maximum(j, 0)
                    u_in = np.where(j >= 0, u_cmd[src, cols], np.where(j == -2, zero_u, plant.u_old))
                    if any_diverged:
                        u_in = np.where(diverged, 0.0, u_in)
                    s = step_p(u_in, np.where(j >= 0, t_tau[k], delay0))
                elif d is None:
                    u_in = u_cmd[j] if j >= 0 else (0.0 if j == -2 else plant.u_old)
                    u_in = float(u_in)
                    s = step_p(u_in, float(t_tau[k]) if j >= 0 else None)
                else:               # the command in force (held: the last one) plus this period's d
                    u_in = float(u_cmd[j]) if j >= 0 else (0.0 if j == -2 else u_in_force)
                    u_in_force = u_in
                    s = step_p(u_in + d[k], float(t_tau[k]) if j >= 0 else None)
                rec_u[k] = plant.u_old if d is None else u_in_force   # the command in force after the switch
            y, y_m = s[0], qp(s[1])
            if batch and any_diverged:
                y_m = np.where(diverged, yd, y_m)
            if progress is not None and k % 256 == 0:
                progress(k)
    t = np.arange(n) * dt
    sl = slice(0, n_valid)
    if not batch:
        rec = {k: np.array(v, float) if isinstance(v, list) else v for k, v in rec.items()}
        y_d, target = np.array(y_d), np.array(target)
        if full_record:
            theta = np.array([row if row is not None else (0.0,) * 4 for row in theta], float).reshape(n, 4)
    return Record(dt=dt, t=t[sl], y=rec["y"][sl], y_m=rec["y_m"][sl], y_d=y_d[sl], target=target[sl],
                  u=rec["u"][sl], theta=theta[sl], p=rec["p"][sl], mode=rec["mode"][sl],
                  rro=rec["rro"][sl], nrro=rec["nrro"][sl], f_d=rec["f_d"][sl], n_valid=n_valid,
                  diverged=diverged, clamps=ctrl.clamps, excitation=None if d is None else np.asarray(d)[sl],
                  meta={"controller": ctrl.name, "scenario": scn.name, "seed": seed,
                        "rate_hz": scn.rate_hz, "delay_fraction": scn.delay_fraction,
                        "trajectory_end_s": traj.end_s, "design": design_summary(setup.design)})


def _run_fused(scn: Scenario, controller: str, params: PlantParams, seeds, robust, setup, timing, progress,
               seed) -> Record:
    """The batch in the fused loop (rt_controller.fused); its Record as the readable path's
    with ``full_record=False`` (y_m and u are (n, runs) views of the runs-major arrays)."""
    n_runs, n = params.n_runs, scn.n_steps
    if timing is not None and (timing.n < n or timing.runs != n_runs):
        raise UserError(f"command timing ({timing.source}): {timing.n} periods x {timing.runs or 1} runs, "
                        f"the run needs {n} x {n_runs}")
    seeds = list(seeds) if seeds is not None else [int(seed) + j for j in range(n_runs)]
    fb = fused.FusedBatch(scn, controller, params, seeds, setup, robust=robust, timing=timing)
    with np.errstate(all="ignore"):
        fb.run(progress)
    zeros = np.broadcast_to(0.0, (n, n_runs))
    traj = scn.trajectory()
    return Record(dt=scn.dt, t=np.arange(n) * scn.dt, y=zeros, y_m=fb.y_m.T, y_d=fb.REF[:, REF_YD].copy(),
                  target=np.array([traj.target_at(k * scn.dt) for k in range(n)]), u=fb.u.T,
                  theta=np.broadcast_to(0.0, (n, 4, n_runs)), p=zeros, mode=zeros, rro=zeros, nrro=zeros,
                  f_d=zeros, n_valid=n, diverged=fb.diverged, clamps=fb.clamps,
                  meta={"controller": fb.name, "scenario": scn.name, "seed": seed, "rate_hz": scn.rate_hz,
                        "delay_fraction": scn.delay_fraction, "trajectory_end_s": traj.end_s,
                        "design": design_summary(setup.design), "fused": True})


def _run_one_at_a_time(scn: Scenario, controller: str, params: PlantParams, seeds, setup, timing, progress,
                       seed, full_record) -> Record:
    """A batch of a law without a batch form (a user's law without ``step_batch``): each run
    alone, as ``simulate`` of ``params.select(j)`` with its seed; the batch's Record of y_m and
    u (a diverged run frozen as the batch freezes it: y_m = y_d, u = 0 from its last sample)."""
    n_runs, n = params.n_runs, scn.n_steps
    seeds = list(seeds) if seeds is not None else [int(seed) + j for j in range(n_runs)]
    y_m, u = np.zeros((n, n_runs)), np.zeros((n, n_runs))
    diverged = np.zeros(n_runs, bool)
    clamps = np.zeros(n_runs, np.int64)
    rec = None
    for j in range(n_runs):
        tj = timing.column(j) if timing is not None else None
        rec = run_closed_loop(scn, controller, seed=int(seeds[j]), params=params.select(j), setup=setup, timing=tj)
        m = int(rec.n_valid)
        y_m[:m, j], u[:m, j] = rec.y_m, rec.u
        y_m[m:, j] = rec.y_d[m - 1] if m else 0.0
        diverged[j], clamps[j] = bool(rec.diverged), int(rec.clamps)
        if progress is not None:
            progress(n * (j + 1) // n_runs)
    traj = scn.trajectory()
    zeros = np.broadcast_to(0.0, (n, n_runs))
    return Record(dt=scn.dt, t=np.arange(n) * scn.dt, y=zeros, y_m=y_m, u=u,
                  y_d=np.array([traj.at(k * scn.dt)[0] for k in range(n)]),
                  target=np.array([traj.target_at(k * scn.dt) for k in range(n)]),
                  theta=np.broadcast_to(0.0, (n, 4, n_runs)), p=zeros, mode=zeros, rro=zeros, nrro=zeros, f_d=zeros,
                  n_valid=n, diverged=diverged, clamps=clamps,
                  meta={**(rec.meta if rec is not None else {}), "one_at_a_time": True})


def saturated_oscillation(rec: Record, i_max: float):
    """True (per run) if the command sits at the amplifier limit in more than half of the
    last quarter of the run: a loop that is unstable in the small and only bounded by
    saturation (a bang-bang limit cycle), reported as unstable like a divergence."""
    n = len(rec.u)
    tail = np.abs(rec.u[n - max(1, n // 4):]) >= 0.999 * i_max
    return tail.mean(axis=0) > VERDICT.saturation_share


def is_unstable(rec: Record, i_max: float):
    return np.asarray(rec.diverged) | saturated_oscillation(rec, i_max)


def following_windows(scn: Scenario, n: int, dt: float, traj=None) -> tuple[list, list]:
    """The track-following windows as sample ranges [a, b), and the start time of the seek
    before each (None for a hold): after the seek of a seek scenario, after the start-up
    revolutions of a hold, every dwell of a workload."""
    traj = traj or scn.trajectory()
    if scn.trajectory_kind == "hold":
        skip = int(round(scn.pes_skip_revs * scn.rate_hz / scn.plant.spindle_hz))
        return [(min(skip, n), n)], [None]
    if scn.trajectory_kind == "seek":
        return [(min(int(math.ceil(traj.end_s / dt - 1e-9)), n), n)], [traj.start_s]
    wins, starts = [], []
    seeks = traj.seek_windows()
    for a_s, b_s in traj.following_windows():
        a, b = min(int(math.ceil(a_s / dt - 1e-9)), n), min(int(math.ceil(b_s / dt - 1e-9)), n)
        before = [s0 for s0, s1 in seeks if s1 <= a_s + 1e-12]
        wins.append((a, b))
        starts.append(before[-1] if before else None)
    return wins, starts


def pes_window(scn: Scenario, rec: Record) -> slice:
    """Samples of track following used for the PES statistics: from the settle instant of
    the (first) track-following window on (the verdict's); the whole window if it never
    settles."""
    v = judge_record(scn, rec)
    if v["settled"]:
        a, b = v["settled"][0]
        return slice(a, b)
    wins, _ = following_windows(scn, len(rec.y_m), rec.dt)
    return slice(*wins[0]) if wins else slice(0, 0)


def judge_record(scn: Scenario, rec: Record, rules=VERDICT) -> dict:
    """The verdict (:mod:`hdd_scenario.verdict`) of one run's record."""
    n = len(rec.y_m)
    wins, starts = following_windows(scn, n, rec.dt)
    return judge(e=rec.e, pes=rec.target - rec.y_m, u=rec.u, dt=rec.dt, i_max=scn.plant.current_limit,
                 pitch=scn.plant.track_pitch_m, windows=wins, seek_starts=starts, diverged=bool(rec.diverged),
                 n_valid=int(rec.n_valid), rules=rules)


NAN_INDICES = {k: math.nan for k in ("L2_e", "e_M", "e_F", "L2_u", "L2_du", "c_u")}
NAN_PES = {"mean_um": math.nan, "sigma_um": math.nan, "three_sigma_um": math.nan,
           "three_sigma_pct_track": math.nan, "guideline_met": None, "rro_three_sigma_um": math.nan,
           "nrro_three_sigma_um": math.nan, "revolutions": 0, "samples": 0, "rro_note": None}
UNITS = {"L2_e": "m", "e_M": "m", "e_F": "m", "L2_u": "A", "L2_du": "A", "c_u": "1",
         "pes": "um and % of track pitch, over the settled track-following samples",
         "settle_time_s": "s, from the seek's start until |PES| stays within 10 % of the track pitch for 1 ms"}


def settled_pes(scn: Scenario, rec: Record, settled: list) -> dict:
    """PES statistics over the settled samples (Sec. IV.E): 3 sigma against 10 % of the
    track pitch; the RRO / NRRO split over the longest settled stretch when it holds at
    least ``MIN_RRO_REVS`` revolutions (else nan: fewer cannot separate them)."""
    return pes_statistics_of(scn, rec.target - rec.y_m, settled)


def pes_statistics_of(scn: Scenario, pes_all: np.ndarray, settled: list) -> dict:
    """:func:`settled_pes` of one run's PES (target - y_m), e.g. a column of a batch."""
    if not settled:
        return dict(NAN_PES)
    idx = np.concatenate([np.arange(a, b) for a, b in settled])
    pes = pes_all[idx]
    if len(pes) < 2:
        return dict(NAN_PES)
    spr = scn.rate_hz / scn.plant.spindle_hz
    pitch = scn.plant.track_pitch_m
    a, b = max(settled, key=lambda w: w[1] - w[0])
    whole = pes_statistics(pes, spr, pitch)
    split = pes_statistics(pes_all[a:b], spr, pitch)
    out = {k: whole[k] for k in ("mean_um", "sigma_um", "three_sigma_um", "three_sigma_pct_track")}
    out["guideline_met"] = bool(whole["three_sigma_pct_track"] < 10.0)
    revs = int(split["revolutions"])
    enough = revs >= MIN_RRO_REVS
    out.update(rro_three_sigma_um=split["rro_three_sigma_um"] if enough else math.nan,
               nrro_three_sigma_um=split["nrro_three_sigma_um"] if enough else math.nan,
               revolutions=revs, samples=int(len(pes)), rro_note=None)
    if not enough:
        out["rro_note"] = (f"RRO/NRRO not split: {revs} whole revolution(s) settled, "
                           f"at least {MIN_RRO_REVS} are needed")
    return out


def summarize(scn: Scenario, rec: Record) -> dict:
    """The ``simulate --json`` document (docs/cli.md); also the ``run`` and ``review`` indices."""
    v = judge_record(scn, rec)
    doc = {"controller": rec.meta["controller"], "scenario": scn.name, "plant": scn.plant.name,
           "verdict": v["verdict"], "stable": v["stable"], "reason": v["reason"],
           "diverged_at_s": v["diverged_at_s"], "seed": rec.meta["seed"], "rate_hz": scn.rate_hz,
           "samples": int(rec.n_valid), "clamps": int(rec.clamps)}
    if "design" in rec.meta:
        doc["design"] = rec.meta["design"]
    if not v["stable"]:
        doc.update(indices=dict(NAN_INDICES), pes=dict(NAN_PES), settle_time_s=math.nan, units=UNITS,
                   checks=_checks(v))
        return doc
    idx = performance_indices(rec.e, rec.u, rec.dt)
    doc.update(indices={k: float(idx[k]) for k in NAN_INDICES}, pes=settled_pes(scn, rec, v["settled"]),
               settle_time_s=v["settle_time_s"], units=UNITS, checks=_checks(v))
    return doc


def _checks(v: dict) -> dict:
    return {"growth": v["growth"], "offtrack_samples": v["offtrack_samples"],
            "write_fault_samples": v["write_fault_samples"], "settle_times_s": v["settle_times_s"],
            "rules": v["rules"]}
