"""Closed-loop simulation in one process: the plant and controller objects that the
real-time processes step, wired in lockstep with the bus's quantization.

One period, identical in ``simulate``, in the batched robust run and (over CAN) in the
lockstep two-process run:

    y_m[k] -> quantize_position -> controller.step(y_m, k) -> u[k]
           -> quantize_current -> plant.step(u[k], delay_fraction) -> y_m[k+1]

Errors for the indices are e = y_m - y_d (the position the servo sees minus the
reference; for track following this is -PES). A run diverges when |e| exceeds
``DIVERGE_M`` or anything becomes non-finite; it is then reported as unstable.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field

import numpy as np

from bridge.codec import CURRENT_LSB_A, INT32_MAX, INT32_MIN, POSITION_LSB_M, quantize_current, quantize_position
from hdd_hil.errors import UserError
from rt_plant.plant import Plant, PlantParams

from .arc import ARC, DCARC, IDCARC, adaptive_gains, load_gains
from .indices import pes_statistics, performance_indices, settle_time
from .msc import MSC, msc_gains
from .scenario import Scenario

CONTROLLERS = ("arc", "dcarc", "idcarc", "msc")
DIVERGE_M = 1e-2          # |e| beyond 10 mm (10 000 tracks, ~ the actuator stroke): diverged


def _quantizer(lsb: float):
    # 0-d operands (numpy takes Python floats on a slower path) and one result array
    # written in place: raw = rint(x / lsb), saturated to int32, times lsb
    lsb_, lo, hi = (np.array(float(v)) for v in (lsb, INT32_MIN, INT32_MAX))

    def quantize(x):
        q = np.divide(x, lsb_)
        if q.ndim == 0:                    # a scalar
            return np.minimum(np.maximum(np.rint(q), lo), hi) * lsb_
        np.rint(q, out=q)                  # round half to even, as np.round
        np.maximum(q, lo, out=q)
        np.minimum(q, hi, out=q)
        q *= lsb_
        return q
    return quantize


#: bridge.codec.quantize_position for an array (round half to even, saturate).
quantize_position_array = _quantizer(POSITION_LSB_M)
#: bridge.codec.quantize_current for an array (round half to even, saturate).
quantize_current_array = _quantizer(CURRENT_LSB_A)


def make_controller(name: str, scn: Scenario, trajectory, gains=None, n_runs: int | None = None,
                    robust: str | None = None):
    name = name.lower()
    if name not in CONTROLLERS:
        raise UserError(f"--controller {name!r}: choose one of {', '.join(CONTROLLERS)}")
    table = gains if gains is not None else load_gains()
    spec = scn.plant
    if name == "msc":
        return MSC(msc_gains(table), spec.design, trajectory, scn.dt, spec.current_limit,
                   spec.track_pitch_m, n_runs=n_runs)
    g = adaptive_gains(table, name)
    if robust:
        g = type(g)(**{**g.__dict__, "robust": robust})
    cls = {"arc": ARC, "dcarc": DCARC, "idcarc": IDCARC}[name]
    return cls(g, spec.design, trajectory, scn.dt, spec.current_limit, n_runs=n_runs,
               lead_s=(0.5 + scn.delay_fraction) * scn.dt)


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

    @property
    def e(self) -> np.ndarray:
        """e = y_m - y_d (columns over runs for a batch)."""
        return self.y_m - (self.y_d[:, None] if self.y_m.ndim == 2 else self.y_d)


def run_closed_loop(scn: Scenario, controller: str, *, seed: int | None = None, gains=None,
                    robust: str | None = None, params: PlantParams | None = None,
                    seeds=None, progress=None, full_record: bool = True) -> Record:
    """Simulate ``controller`` on ``scn``; a batch when ``params.n_runs`` is set.

    ``full_record=False`` keeps only what the indices need (y_m, u; the other columns
    are read-only zeros, allocating nothing): the robust run's choice, a third faster
    for 1000 runs.
    """
    n_runs = params.n_runs if params is not None else None
    traj = scn.trajectory()
    plant = Plant(scn.plant, scn.dt, scn.disturbance, params=params, delay_fraction=scn.delay_fraction,
                  horizon=scn.n_steps + 2)
    ctrl = make_controller(controller, scn, traj, gains=gains, n_runs=n_runs, robust=robust)
    seed = scn.seed if seed is None else seed
    n = scn.n_steps
    batch = n_runs is not None
    shape = (n, n_runs) if batch else (n,)
    kept = ("y_m", "u") if not full_record else ("y", "y_m", "u", "p", "mode", "rro", "nrro", "f_d")
    rec = {k: np.zeros(shape) if k in kept else np.broadcast_to(0.0, shape)
           for k in ("y", "y_m", "u", "p", "mode", "rro", "nrro", "f_d")}
    theta_shape = (n, 4, n_runs) if batch else (n, 4)
    theta = np.zeros(theta_shape) if full_record else np.broadcast_to(0.0, theta_shape)
    y_d = np.zeros(n)
    target = np.zeros(n)
    qp = quantize_position_array if batch else quantize_position
    qc = quantize_current_array if batch else quantize_current
    s = plant.reset(seeds if (batch and seeds is not None) else seed)
    y, y_m = s[0], qp(s[1])
    diverged = np.zeros(n_runs, bool) if batch else False
    n_valid = n
    at, target_at = traj.at, traj.target_at
    step_c, step_p = ctrl.step, plant.step
    dt = scn.dt
    diverge_m = np.array(DIVERGE_M) if batch else DIVERGE_M     # 0-d: see hdd_hil.ops.const
    rec_y_m, rec_u = rec["y_m"], rec["u"]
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
                    theta[k] = ctrl.theta_hat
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
            s = step_p(u)
            y, y_m = s[0], qp(s[1])
            if batch and any_diverged:
                y_m = np.where(diverged, yd, y_m)
            if progress is not None and k % 256 == 0:
                progress(k)
    t = np.arange(n) * dt
    sl = slice(0, n_valid)
    return Record(dt=dt, t=t[sl], y=rec["y"][sl], y_m=rec["y_m"][sl], y_d=y_d[sl], target=target[sl],
                  u=rec["u"][sl], theta=theta[sl], p=rec["p"][sl], mode=rec["mode"][sl],
                  rro=rec["rro"][sl], nrro=rec["nrro"][sl], f_d=rec["f_d"][sl], n_valid=n_valid,
                  diverged=diverged, clamps=ctrl.clamps,
                  meta={"controller": ctrl.name, "scenario": scn.name, "seed": seed,
                        "rate_hz": scn.rate_hz, "delay_fraction": scn.delay_fraction,
                        "trajectory_end_s": traj.end_s})


def saturated_oscillation(rec: Record, i_max: float):
    """True (per run) if the command sits at the amplifier limit in more than half of the
    last quarter of the run: a loop that is unstable in the small and only bounded by
    saturation (a bang-bang limit cycle), reported as unstable like a divergence."""
    n = len(rec.u)
    tail = np.abs(rec.u[n - max(1, n // 4):]) >= 0.999 * i_max
    return tail.mean(axis=0) > 0.5


def is_unstable(rec: Record, i_max: float):
    return np.asarray(rec.diverged) | saturated_oscillation(rec, i_max)


def pes_window(scn: Scenario, rec: Record) -> slice:
    """Samples of track following used for the PES statistics."""
    if scn.trajectory_kind == "hold":
        skip = int(round(scn.pes_skip_revs * scn.rate_hz / scn.plant.spindle_hz))
        return slice(skip, None)
    start = int(math.ceil(rec.meta["trajectory_end_s"] / rec.dt))
    if scn.trajectory_kind == "workload":
        start = 0
    return slice(start, None)


def summarize(scn: Scenario, rec: Record) -> dict:
    """The ``simulate --json`` document (docs/cli.md); also the ``run`` indices."""
    limit_cycle = bool(saturated_oscillation(rec, scn.plant.current_limit)) and not bool(rec.diverged)
    stable = not (bool(rec.diverged) or limit_cycle)
    units = {"L2_e": "m", "e_M": "m", "e_F": "m", "L2_u": "A", "L2_du": "A", "c_u": "1",
             "pes": "um and % of track pitch", "settle_time_s": "s (from seek start, within 10 % of track pitch)"}
    doc = {"controller": rec.meta["controller"], "scenario": scn.name, "stable": stable,
           "seed": rec.meta["seed"], "rate_hz": scn.rate_hz, "samples": int(rec.n_valid),
           "clamps": int(rec.clamps)}
    nan_idx = {k: math.nan for k in ("L2_e", "e_M", "e_F", "L2_u", "L2_du", "c_u")}
    nan_pes = {"mean_um": math.nan, "sigma_um": math.nan, "three_sigma_um": math.nan,
               "three_sigma_pct_track": math.nan, "rro_three_sigma_um": math.nan,
               "nrro_three_sigma_um": math.nan, "revolutions": 0}
    if not stable:
        doc.update(indices=nan_idx, pes=nan_pes, settle_time_s=math.nan, units=units,
                   diverged_at_s=float(rec.n_valid * rec.dt) if rec.diverged else math.nan,
                   reason="limit cycle at the amplifier limit" if limit_cycle
                   else "diverged (|e| > 10 mm or non-finite)")
        return doc
    idx = performance_indices(rec.e, rec.u, rec.dt)
    w = pes_window(scn, rec)
    pes = rec.target[w] - rec.y_m[w]
    spr = scn.rate_hz / scn.plant.spindle_hz
    ps = pes_statistics(pes, spr, scn.plant.track_pitch_m) if len(pes) > 1 else nan_pes
    keep = ("mean_um", "sigma_um", "three_sigma_um", "three_sigma_pct_track", "rro_three_sigma_um",
            "nrro_three_sigma_um", "revolutions")
    st = math.nan
    if scn.trajectory_kind == "seek":
        # settle of the seek: from its start until the first force disturbance (if any)
        t_end = min([ev.t_on for ev in scn.disturbance.force] + [math.inf])
        n_end = len(rec.y_m) if not math.isfinite(t_end) else int(t_end / rec.dt)
        st = float(settle_time(rec.y_m[:n_end], rec.target[-1], rec.dt, 0.1 * scn.plant.track_pitch_m,
                               t0=rec.meta.get("seek_start_s", 0.0)))
    doc.update(indices={k: float(idx[k]) for k in nan_idx}, pes={k: ps[k] for k in keep},
               settle_time_s=st, units=units)
    return doc
