"""Robust performance verification at scale: many perturbed plants, one batch.

The paper verifies a controller designed on the simple model in closed loop with the
comprehensive model. Here that is done for N plants at once, sampled within their
bounds (seeded):

    plant gain        x U(0.8, 1.2)        (all sections' residues n0, n1)
    resonance freq    x U(0.9, 1.1)        (each resonant section independently)
    resonance damping x U(0.5, 1.5)
    Coulomb friction  x U(0, 2)

The N closed loops are stepped *together*: the plant's and the controller's state are
numpy arrays of shape (N,), stepped by the very same ``Plant.step`` and
``controller.step`` that ``simulate`` uses on floats (no batched copy of the math).
Run j of a batch equals ``simulate`` of ``params.select(j)`` with seed ``seeds[j]``.
"""
from __future__ import annotations

import math

import numpy as np

from rt_plant.plant import PlantParams

from .indices import performance_indices
from .scenario import Scenario
from .simulate import DIVERGE_M, Record, following_windows, run_closed_loop
from .verdict import judge

BOUNDS = {"gain": (0.8, 1.2), "freq": (0.9, 1.1), "damping": (0.5, 1.5), "friction": (0.0, 2.0)}


def sample_params(scn: Scenario, n: int, seed: int = 0) -> PlantParams:
    """N plants sampled within :data:`BOUNDS` around the scenario's plant."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xB0B]))
    nom = PlantParams.nominal(scn.plant)
    gain = rng.uniform(*BOUNDS["gain"], n)
    a0, a1, n0, n1 = [], [], [], []
    for b in range(len(nom.alpha0)):
        if b == nom.rigid:
            a0.append(np.full(n, nom.alpha0[b]))
            a1.append(np.full(n, nom.alpha1[b]))
        else:
            w = math.sqrt(nom.alpha0[b]) * rng.uniform(*BOUNDS["freq"], n)
            zeta = nom.alpha1[b] / (2.0 * math.sqrt(nom.alpha0[b])) * rng.uniform(*BOUNDS["damping"], n)
            a0.append(w * w)
            a1.append(2.0 * zeta * w)
        n0.append(nom.n0[b] * gain)
        n1.append(nom.n1[b] * gain)
    friction = nom.coulomb * rng.uniform(*BOUNDS["friction"], n)
    return PlantParams(alpha0=a0, alpha1=a1, n0=n0, n1=n1, rigid=nom.rigid, viscous=np.full(n, nom.viscous),
                       coulomb=friction, stick_velocity=np.full(n, nom.stick_velocity),
                       hyst_fc=np.full(n, nom.hyst_fc), hyst_sigma=np.full(n, nom.hyst_sigma),
                       current_limit=np.full(n, nom.current_limit), n_runs=n)


def run_seeds(scn: Scenario, n: int) -> list[int]:
    return [scn.seed * 100_003 + j for j in range(n)]


def robust_run(scn: Scenario, controller: str, n: int, seed: int = 0, progress=None,
               setup=None) -> tuple[Record, PlantParams]:
    params = sample_params(scn, n, seed)
    rec = run_closed_loop(scn, controller, params=params, seeds=run_seeds(scn, n), progress=progress,
                          full_record=False, setup=setup)
    return rec, params


def run_verdicts(scn: Scenario, rec: Record) -> list[dict]:
    """The verdict (rt_controller.verdict) of every run of a batch."""
    wins, starts = following_windows(scn, rec.y_m.shape[0], rec.dt)
    out = []
    for j in range(rec.y_m.shape[1]):
        y_m = rec.y_m[:, j]
        out.append(judge(e=y_m - rec.y_d, pes=rec.target - y_m, u=rec.u[:, j], dt=rec.dt,
                         i_max=scn.plant.current_limit, pitch=scn.plant.track_pitch_m, windows=wins,
                         seek_starts=starts, diverged=bool(np.asarray(rec.diverged)[j]),
                         n_valid=int(np.argmax(~(np.abs(y_m - rec.y_d) <= DIVERGE_M))) + 1
                         if np.asarray(rec.diverged)[j] else len(y_m)))
    return out


def batch_indices(rec: Record, unstable=None) -> dict:
    """Per-run indices (arrays over runs); NaN for unstable runs (``unstable``: a bool per
    run; default: the diverged ones)."""
    idx = performance_indices(rec.e, rec.u, rec.dt)
    bad = np.asarray(rec.diverged) if unstable is None else np.asarray(unstable)
    return {k: np.where(bad, np.nan, np.asarray(v, float)) for k, v in idx.items()}


def robust_summary(scn: Scenario, rec: Record, n: int) -> dict:
    verdicts = run_verdicts(scn, rec)
    stable = np.array([v["stable"] for v in verdicts])
    passed = np.array([v["verdict"] == "pass" for v in verdicts])
    idx = batch_indices(rec, ~stable)
    reasons: dict = {}
    for v in verdicts:
        if v["verdict"] != "pass":
            key = v["reason"].split(":")[0]
            reasons[key] = reasons.get(key, 0) + 1
    pct = {}
    for k, v in idx.items():
        good = v[np.isfinite(v)]
        pct[k] = ({f"p{q}": float(np.percentile(good, q)) for q in (5, 50, 95)} | {"max": float(good.max())}
                  if good.size else {f"p{q}": math.nan for q in (5, 50, 95)} | {"max": math.nan})
    return {"controller": rec.meta["controller"], "scenario": scn.name, "plant": scn.plant.name, "runs": n,
            "passed_runs": int(passed.sum()), "fail_reasons": reasons,
            "per_run": [{"run": j, "verdict": v["verdict"], "stable": v["stable"], "reason": v["reason"],
                         "diverged_at_s": v["diverged_at_s"], "settle_time_s": v["settle_time_s"]}
                        for j, v in enumerate(verdicts)],
            "design": rec.meta.get("design"),
            "fraction_stable": float(stable.mean()), "stable_runs": int(stable.sum()),
            "bounds": {k: list(v) for k, v in BOUNDS.items()}, "indices": pct,
            "units": {"L2_e": "m", "e_M": "m", "e_F": "m", "L2_u": "A", "L2_du": "A", "c_u": "1"}}
