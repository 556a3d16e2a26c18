"""Latency, jitter and lost-command tolerance of a controller: one batch, one run per point.

``hdd-hil tolerance`` (docs/tolerance.md). Every point of a curve is one run of a batch
(:func:`rt_controller.simulate.run_closed_loop` on the nominal plant, the same noise seed in
every run), stepped with its own command timing (:mod:`rt_controller.timing`, per-run arrival
fractions in the batched ``Plant.step``):

* ``delay``: every command d periods after its tick (d from a fraction of T to beyond
  instability; beyond one period command k lands in period k + floor(d));
* ``jitter``: arrivals at the scenario's delay plus U(0, J) (J in us; one-sided);
* ``drop``: each command lost with probability p (the plant holds the previous one).

The controller is the one designed for the scenario's delay (its delay compensation still
assumes it: that is what is being tolerated). Each point is judged like ``simulate``
(verdict, 3 sigma PES, e_M, settle). Beside the measured curve the design layer's
prediction (:func:`predicted_delay_limits`): the delay at which the designed loop, evaluated
on the discretised plant with that delay (:class:`rt_controller.design.DiscretePlant`, whole
periods as z^-n), stops meeting the requirements (GM 6 dB, PM 30 deg, |S|max 6 dB) and the
delay at which it goes unstable. For jitter the same limits are read as the jitter at which
the worst-case delay (base + J) reaches them.
"""
from __future__ import annotations

import math

import numpy as np

from rt_plant.plant import PlantParams

from . import timing as tm
from .design import DiscretePlant, Loop
from hdd_scenario.scenario import Scenario
from .simulate import DIVERGE_M, Record, run_closed_loop, summarize

KINDS = ("delay", "jitter", "drop")
UNITS = {"delay": "periods (fraction of T)", "jitter": "us", "drop": "fraction of the commands lost"}


def replicate(params: PlantParams, n: int) -> PlantParams:
    """``n`` copies of one plant as a batch."""
    full = lambda v: np.full(n, float(v))  # noqa: E731
    return PlantParams(alpha0=[full(v) for v in params.alpha0], alpha1=[full(v) for v in params.alpha1],
                       n0=[full(v) for v in params.n0], n1=[full(v) for v in params.n1], rigid=params.rigid,
                       viscous=full(params.viscous), coulomb=full(params.coulomb),
                       stick_velocity=full(params.stick_velocity), hyst_fc=full(params.hyst_fc),
                       hyst_sigma=full(params.hyst_sigma), current_limit=full(params.current_limit), n_runs=n)


def schedules(scn: Scenario, kind: str, values, seed: int, arrivals=None) -> list[tm.Schedule]:
    """One schedule per point. ``arrivals`` (periods after each tick, a recorded run's: ``--timing-from``):
    the points start from them instead of the scenario's fixed delay: a delay point d shifts every
    arrival by d - delay_fraction, a jitter point adds U(0, J), a drop point loses a further share."""
    n = scn.n_steps
    base = scn.delay_fraction
    if kind not in KINDS:
        raise ValueError(f"kind {kind!r}: choose one of {', '.join(KINDS)}")
    if arrivals is None:
        if kind == "delay":
            return [tm.fixed_delay(n, v) for v in values]
        if kind == "jitter":
            return [tm.jitter(n, base, v * 1e-6 * scn.rate_hz, seed) for v in values]
        return [tm.drops(n, base, v, seed) for v in values]
    a0 = np.asarray(arrivals, float)
    out = []
    for v in values:
        if kind == "delay":
            a = np.maximum(0.0, a0 + (v - base))
        elif kind == "jitter":
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x717]))
            a = a0 + v * 1e-6 * scn.rate_hz * rng.random(n)
        else:
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD20]))
            a = np.where(rng.random(n) < v, np.inf, a0)
        out.append(tm.from_arrivals(a, f"recorded timing, {kind} {v:g}"))
    return out


def run_column(rec: Record, j: int) -> Record:
    """Run j of a batch record as a one-run record (cut at its divergence, as simulate cuts)."""
    y_m = rec.y_m[:, j]
    div = bool(np.asarray(rec.diverged)[j])
    n = int(np.argmax(~(np.abs(y_m - rec.y_d) <= DIVERGE_M))) + 1 if div else len(y_m)
    sl = slice(0, n)
    col = lambda a: a[sl, j] if np.ndim(a) == 2 else a[sl]  # noqa: E731
    clamps = np.asarray(rec.clamps)
    return Record(dt=rec.dt, t=rec.t[sl], y=col(rec.y),
                  y_m=y_m[sl], y_d=rec.y_d[sl], target=rec.target[sl], u=rec.u[sl, j],
                  theta=rec.theta[sl, :, j] if rec.theta.ndim == 3 else rec.theta[sl], p=col(rec.p),
                  mode=col(rec.mode), rro=col(rec.rro), nrro=col(rec.nrro), f_d=col(rec.f_d), n_valid=n,
                  diverged=div, clamps=int(clamps[j]) if clamps.ndim else int(clamps), meta=dict(rec.meta))


def loop_with_delay(loop: Loop, delay: float) -> Loop:
    """The designed loop (law and command filter held) on the plant with the command ``delay``
    periods after the tick (any delay >= 0)."""
    p = loop.plant
    n = int(math.floor(delay + 1e-9))
    plant = DiscretePlant(p.alpha0, p.alpha1, p.n0, p.n1, p.dt, delay - n, input_delay_s=p.input_delay_s + n * p.dt)
    return Loop(plant, loop.law, loop.sections)


def _margins_at(loop: Loop, delay: float, req) -> dict:
    m = loop_with_delay(loop, delay).margins()
    return {"gain_margin_db": m.gain_margin_db, "phase_margin_deg": m.phase_margin_deg,
            "sensitivity_peak_db": m.sensitivity_peak_db, "closed_loop_stable": m.closed_loop_stable,
            "meets_requirements": not m.failures(req), "failures": m.failures(req)}


def predicted_delay_limits(loop: Loop, req, start: float, d_max: float = 8.0, step: float = 0.05) -> dict:
    """The smallest delays (periods, from ``start`` up) at which the designed loop stops meeting
    ``req`` and at which it goes unstable: a scan in ``step``, refined by bisection to 1e-3 T;
    None when it holds up to ``d_max``."""
    def first(ok):
        d = start
        if not ok(d):
            return start
        while d < d_max:
            nxt = min(d + step, d_max)
            if not ok(nxt):
                lo, hi = d, nxt
                while hi - lo > 1e-3:
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if ok(mid) else (lo, mid)
                return hi
            d = nxt
        return None

    def meets(d):
        return not loop_with_delay(loop, d).margins().failures(req)

    def stable(d):
        return bool(np.max(np.abs(loop_with_delay(loop, d).closed_loop_poles())) < 1.0)

    return {"requirements_fail_at": first(meets), "unstable_at": first(stable)}


def tolerance(scn: Scenario, controller: str, kind: str, values, *, setup, seed: int | None = None,
              progress=None, arrivals=None, timing_source: str | None = None) -> dict:
    """The tolerance curve (module doc) as a JSON-ready document (``arrivals``: start from a
    recorded run's timing, :func:`schedules`)."""
    values = [float(v) for v in values]
    if not values:
        raise ValueError("no points")
    seed = scn.seed if seed is None else int(seed)
    sch = schedules(scn, kind, values, seed, arrivals)
    n = len(values)
    batch = tm.stack(sch)
    params = replicate(PlantParams.nominal(scn.plant), n)
    rec = run_closed_loop(scn, controller, params=params, seeds=[seed] * n, setup=setup, timing=batch,
                          full_record=False, progress=progress)
    dsg = setup.design
    req = dsg.requirements
    base = scn.delay_fraction
    limits = predicted_delay_limits(dsg.loop, req, base)
    T_us = 1e6 / scn.rate_hz
    pred = {"delay_periods": limits}
    if kind == "jitter":
        pred["jitter_us"] = {k: (None if v is None else (v - base) * T_us) for k, v in limits.items()}
        pred["jitter_us_mean_delay"] = {k: (None if v is None else 2.0 * (v - base) * T_us) for k, v in limits.items()}
        pred["reading"] = ("jitter_us: the J at which the worst-case delay (base + J) reaches the predicted delay limit; "
                           "jitter_us_mean_delay: the J at which the mean delay (base + J/2) does")
    elif kind == "drop":
        pred["reading"] = "the design predicts no limit for lost commands (a held command is not a delay)"
    else:
        pred["reading"] = "the command delay at which the designed loop's margins run out, and where it goes unstable"
    points = []
    for j, (v, s) in enumerate(zip(values, sch)):
        doc = summarize(scn, run_column(rec, j))
        pt = {"value": v, "verdict": doc["verdict"], "reason": doc["reason"], "stable": doc["stable"],
              "three_sigma_um": doc["pes"]["three_sigma_um"],
              "three_sigma_pct_track": doc["pes"]["three_sigma_pct_track"], "e_M": doc["indices"]["e_M"],
              "settle_time_s": doc["settle_time_s"], "timing": s.stats(), "diverged_at_s": doc["diverged_at_s"]}
        if kind == "delay":
            pt["predicted"] = _margins_at(dsg.loop, v, req)
        points.append(pt)
    fails = [p["value"] for p in points if p["verdict"] != "pass"]
    passes = [p["value"] for p in points if p["verdict"] == "pass"]
    first_fail = min(fails) if fails else None
    return {"controller": controller, "scenario": scn.name, "plant": scn.plant.name, "rate_hz": scn.rate_hz,
            "period_us": T_us, "kind": kind, "unit": UNITS[kind], "design_delay_fraction": base, "seed": seed,
            "design": {"crossover_hz": dsg.margins.crossover_hz, "gain_margin_db": dsg.margins.gain_margin_db,
                       "phase_margin_deg": dsg.margins.phase_margin_deg,
                       "sensitivity_peak_db": dsg.margins.sensitivity_peak_db, "source": dsg.source},
            "prediction": pred, "points": points, "first_fail": first_fail, "timing_from": timing_source,
            "last_pass_below_first_fail": max([v for v in passes if first_fail is None or v < first_fail],
                                              default=None)}


def plot(doc: dict, path: str) -> None:
    """The wall chart: 3 sigma PES and e_M against the swept quantity, failed points marked,
    the design's predicted limits as vertical lines."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kind = doc["kind"]
    x = np.array([p["value"] for p in doc["points"]])
    pes = np.array([np.nan if p["three_sigma_pct_track"] is None else p["three_sigma_pct_track"]
                    for p in doc["points"]], float)
    em = np.array([np.nan if p["e_M"] is None else p["e_M"] * 1e6 for p in doc["points"]], float)
    ok = np.array([p["verdict"] == "pass" for p in doc["points"]])
    xlabel = {"delay": "command delay [periods T]", "jitter": "arrival jitter J [µs] (U(0, J) on the design delay)",
              "drop": "lost commands [fraction]"}[kind]
    import matplotlib.transforms as mtr

    rows = 3 if kind == "delay" else 2
    axes_log = []
    fig, axes = plt.subplots(rows, 1, figsize=(8, 3.2 * rows + 0.6), sharex=True)
    for ax, yv, ylab in ((axes[0], pes, "3σ PES [% of track pitch]"), (axes[1], em, "e_M [µm]")):
        ax.plot(x, yv, "-", color="0.6", lw=1)
        ax.plot(x[ok], yv[ok], "o", color="tab:green", label="verdict pass")
        top = mtr.blended_transform_factory(ax.transData, ax.transAxes)
        ax.plot(x[~ok], np.full(np.count_nonzero(~ok), 0.96), "x", color="tab:red", ms=9, transform=top,
                label="verdict fail (drawn at the top)")
        ax.set_ylabel(ylab)
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        axes_log.append(ax)
    if kind == "delay":
        ax = axes[2]
        gm = np.array([p["predicted"]["gain_margin_db"] if p["predicted"]["closed_loop_stable"] else np.nan
                       for p in doc["points"]], float)
        pm = np.array([p["predicted"]["phase_margin_deg"] if p["predicted"]["closed_loop_stable"] else np.nan
                       for p in doc["points"]], float)
        ax.plot(x, pm, "s-", color="tab:blue", ms=4, label="design: PM (30° required)")
        ax.axhline(30.0, color="tab:blue", ls=":", lw=1)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel("predicted PM [°]", color="tab:blue")
        ax.grid(True, alpha=0.3)
        ax2 = ax.twinx()                  # one unit per axis: dB on its own
        ax2.plot(x, gm, "^-", color="tab:brown", ms=4, label="design: GM (6 dB required)")
        ax2.axhline(6.0, color="tab:brown", ls=":", lw=1)
        ax2.set_ylabel("predicted GM [dB]", color="tab:brown")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper right")
    axes[0].axhline(10.0, color="k", ls=":", lw=1, label="10 % guideline")
    pred = doc["prediction"]
    lim = pred.get("jitter_us") if kind == "jitter" else pred["delay_periods"] if kind == "delay" else {}
    styles = {"requirements_fail_at": ("tab:orange", "design: margins run out"),
              "unstable_at": ("tab:purple", "design: closed loop unstable")}
    for key, (c, lab) in styles.items():
        v = (lim or {}).get(key)
        if v is not None:
            for ax in axes:
                ax.axvline(v, color=c, ls="--", lw=1.5,
                           label=(lab + (" (worst-case delay)" if kind == "jitter" else "")) if ax is axes[0] else None)
    if kind == "jitter":
        v = pred["jitter_us_mean_delay"].get("unstable_at")
        if v is not None:
            for ax in axes:
                ax.axvline(v, color="tab:purple", ls=":", lw=1.5,
                           label="design: closed loop unstable (mean delay)" if ax is axes[0] else None)
    if kind == "delay":
        for ax in axes:
            ax.axvline(doc["design_delay_fraction"], color="0.3", ls="-.", lw=1,
                       label="design delay" if ax is axes[0] else None)
    axes[0].legend(fontsize=8, loc="upper left")
    from hdd_core.output import readable_log_axis

    for ax in axes_log:
        readable_log_axis(ax)
    axes[-1].set_xlabel(xlabel)
    axes[0].set_title(f"{doc['controller'].upper()} on {doc['plant']}, {doc['scenario']} at {doc['rate_hz']:.0f} Hz: "
                      f"{kind} tolerance", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
