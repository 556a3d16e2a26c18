"""The paper's comparison study: every controller on every scenario, on both plants.

``hdd-hil compare`` runs ARC, DCARC, IDCARC and MSC, each designed for the plant by the
design layer, on set1, set2, set3, runout, large-disturbance and runout-friction, on the
physically scaled drive (idcarc_drive, the default) and on the paper-literal plant
(idcarc_paper), and writes markdown tables laid out like the paper's Table II with the
paper's printed figures beside ours, the loops' margins, the verdicts, the PES against
the 10 % guideline, the limit of IDCARC's PI gain, and PNG plots like Figs. 6-11.
Everything reported is measured in this run.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hdd_scenario.scenario import load_scenario
from .simulate import CONTROLLERS, Record, run_closed_loop, summarize

STUDY_SCENARIOS = ("set1", "set2", "set3", "runout", "large-disturbance", "runout-friction")
STUDY_PLANTS = ("idcarc_drive", "idcarc_paper")
#: IDCARC PI ratios k Gamma4 / k_s tried in simulation, k_s held at the design's
PI_RATIOS = (0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0)

#: Table II of the paper as printed: {index: (scale, {set: (ARC, DCARC, IDCARC)})}.
#: Units are not printed; the paper's model is in mm and mA (docs/decisions.md D7).
PAPER_TABLE_II = {
    "e_M": (1e-4, {"set1": (1.48, 1.82, 7.47e-4), "set2": (1.82, 1.48, 7.47e-4), "set3": (1.76, 2.78, 9.34e-4)}),
    "e_F": (1e-6, {"set1": (0.26, 1.21, 2.04e-4), "set2": (8.9, 8.45, 5.25e-3), "set3": (7.83, 22.0, 5.19e-3)}),
    "L2_e": (1e-4, {"set1": (6.5, 7.48, 3.2e-3), "set2": (8.11, 6.71, 3.83e-3), "set3": (7.78, 13.0, 4.51e-3)}),
    "L2_u": (1e-2, {"set1": (0.49, 0.66, 0.44), "set2": (0.68, 0.50, 0.45), "set3": (0.64, 1.10, 0.56)}),
    "L2_du": (1e-4, {"set1": (1.05, 0.75, 0.77), "set2": (0.84, 1.10, 0.93), "set3": (1.39, 1.36, 1.09)}),
    "c_u": (1e-2, {"set1": (2.15, 1.14, 1.74), "set2": (1.25, 2.2, 2.08), "set3": (2.17, 1.24, 1.98)}),
}
#: Sec. IV.E: 3 sigma PES in um (DCARC: "more than 0.1 um").
PAPER_PES_3SIGMA_UM = {"ARC": 0.0335, "DCARC": ">0.1", "IDCARC": 1.4238e-5}


def run_study(scenarios=STUDY_SCENARIOS, controllers=CONTROLLERS, progress=None, plant: str | None = None):
    """Run every (scenario, controller) on ``plant`` (None: each scenario's own); returns
    ({(scn, ctrl): summary}, {(scn, ctrl): (Scenario, Record)})."""
    docs, recs = {}, {}
    for sname in scenarios:
        scn = load_scenario(sname, plant=plant)
        for c in controllers:
            rec = run_closed_loop(scn, c)
            docs[(sname, c)] = summarize(scn, rec)
            recs[(sname, c)] = (scn, rec)
            if progress:
                progress(sname, c, docs[(sname, c)])
    return docs, recs


def margins_markdown(plants=STUDY_PLANTS, controllers=CONTROLLERS, scenario: str = "runout") -> str:
    """The designed loops: controller x plant (crossover, GM, PM, |S|max, filters)."""
    from .gains import controller_setup

    lines = ["| plant | controller | crossover [Hz] | GM [dB] | PM [deg] | \\|S\\|max [dB] | \\|S\\| at 1x RRO [dB] "
             "| command filter |", "|---|---|---|---|---|---|---|---|"]
    for p in plants:
        scn = load_scenario(scenario, plant=p)
        for c in controllers:
            d = controller_setup(c, scn).design
            m = d.margins
            s1 = d.rro_sensitivity(scn.plant.spindle_hz)[0]["S_db"]
            filt = "; ".join(sec.describe() for sec in d.sections)
            lines.append(f"| {p} | {c.upper()} | {m.crossover_hz:.0f} | {m.gain_margin_db:.2f} | {m.phase_margin_deg:.1f} | "
                         f"{m.sensitivity_peak_db:.2f} | {s1:.1f} | {filt} |")
    return "\n".join(lines)


def pi_limit_study(plant: str = "idcarc_drive", scenario: str = "runout", ratios=PI_RATIOS) -> dict:
    """IDCARC's PI ratio rho = k Gamma4 / k_s with k_s held at the design's, with and without
    the notches: the design's linear limits and the verdict of a simulated run per rho."""
    from dataclasses import replace

    from .design import evaluate, law_from_gains, pi_gain_limit
    from .gains import controller_setup

    scn = load_scenario(scenario, plant=plant)
    base = controller_setup("idcarc", scn)
    g = base.gains
    out = {"plant": plant, "scenario": scenario, "rho_design": g.k_pi * g.gamma[3] / g.k_s, "rows": []}
    for notches in (True, False):
        lim = pi_gain_limit(base.design, notches=notches)
        secs = tuple(s for s in base.sections if notches or s.kind != "notch")
        sims = []
        for rho in ratios:
            gr = replace(g, k_pi=rho * g.k_s / g.gamma[3])
            dsg = evaluate(scn.nominal_plant, "idcarc", scn.rate_hz, scn.delay_fraction,
                           law_from_gains("idcarc", gr, scn.nominal_plant.design), secs, plant=base.design.loop.plant)
            st = replace(base, gains=gr, sections=secs, design=dsg)
            doc = summarize(scn, run_closed_loop(scn, "idcarc", setup=st))
            sims.append({"rho": rho, "verdict": doc["verdict"], "stable": doc["stable"], "reason": doc["reason"],
                         "pes_pct": doc["pes"].get("three_sigma_pct_track", math.nan),
                         "gm_db": dsg.margins.gain_margin_db, "linear_stable": dsg.margins.closed_loop_stable})
        passed = [r["rho"] for r in sims if r["verdict"] == "pass"]
        out["rows"].append({"notches": notches, "linear": lim, "simulated": sims,
                            "rho_simulated_pass_max": max(passed) if passed else math.nan})
    return out


def pi_limit_markdown(study: dict) -> str:
    lines = [f"IDCARC on {study['plant']}, scenario {study['scenario']}; k_s held at the design's, "
             f"the design's rho = k Gamma4 / k_s = {study['rho_design']:.3g}.", "",
             "| chain | rho: requirements hold up to (linear) | rho: closed loop stable up to (linear) | "
             "rho: simulated runs pass up to | simulated: rho (linear loop, verdict) |", "|---|---|---|---|---|"]
    for r in study["rows"]:
        lim = r["linear"]
        def sim_txt(x):
            loop = f"GM {x['gm_db']:.1f} dB" if x["linear_stable"] else "unstable"
            return f"{x['rho']:g} ({loop}, {'pass' if x['verdict'] == 'pass' else 'FAIL'})"
        sims = ", ".join(sim_txt(x) for x in r["simulated"])
        def lim_txt(v):
            return f"fail already at {study['rho_design']:.3g}" if v != v else _fmt(v)
        lines.append(f"| {'with' if r['notches'] else 'without'} the notches | {lim_txt(lim['rho_requirements'])} | "
                     f"{lim_txt(lim['rho_stable'])} | {_fmt(r['rho_simulated_pass_max'])} | {sims} |")
    return "\n".join(lines)


def _fmt(v, missing: str = "unstable") -> str:
    if isinstance(v, str):
        return v
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return missing
    return f"{v:.3g}"


def table_ii_markdown(docs: dict) -> str:
    """Our Table II (SI units: m, A) beside the paper's printed figures."""
    lines = ["| index | set | ARC (ours) | DCARC (ours) | IDCARC (ours) | MSC (ours) | ARC (paper) | DCARC (paper) | IDCARC (paper) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for idx, (scale, sets) in PAPER_TABLE_II.items():
        for s in ("set1", "set2", "set3"):
            ours = [docs.get((s, c), {}).get("indices", {}).get(idx, math.nan) if docs.get((s, c), {}).get("stable")
                    else math.nan for c in ("arc", "dcarc", "idcarc", "msc")]
            paper = [v * scale for v in sets[s]]
            lines.append(f"| {idx} | {s} | " + " | ".join(_fmt(v) for v in ours) + " | "
                         + " | ".join(_fmt(v) for v in paper) + " |")
    return "\n".join(lines)


def scenario_table_markdown(docs: dict, scenarios) -> str:
    lines = ["| scenario | controller | verdict | e_M [µm] | e_F [nm] | L2[e] [µm] | L2[u] [mA] | c_u "
             "| 3σ PES [% of track] | settle [ms] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for s in scenarios:
        for c in CONTROLLERS:
            d = docs.get((s, c))
            if not d:
                continue
            i, p = d["indices"], d["pes"]
            st = d.get("settle_time_s", math.nan)
            verdict = "pass" if d["verdict"] == "pass" else "FAIL: " + d["reason"].split(":")[0]
            lines.append(f"| {s} | {d['controller']} | {verdict} | {_fmt(1e6 * i['e_M'])} | {_fmt(1e9 * i['e_F'])} | "
                         f"{_fmt(1e6 * i['L2_e'])} | {_fmt(1e3 * i['L2_u'])} | {_fmt(i['c_u'])} | "
                         f"{_fmt(p.get('three_sigma_pct_track', math.nan), '-')} | "
                         f"{_fmt(st * 1e3) if st is not None and math.isfinite(st) else '-'} |")
    return "\n".join(lines)


def pes_markdown(docs: dict) -> str:
    lines = ["| controller | 3σ PES, runout [µm] | % of track pitch | 10 % guideline | RRO 3σ [µm] | NRRO 3σ [µm] "
             "| paper [µm] |", "|---|---|---|---|---|---|---|"]
    for c in CONTROLLERS:
        d = docs.get(("runout", c))
        if not d:
            continue
        p = d["pes"]
        met = p.get("guideline_met")
        lines.append(f"| {d['controller']} | {_fmt(p['three_sigma_um'])} | {_fmt(p['three_sigma_pct_track'])} | "
                     f"{'met' if met else 'NOT met' if met is not None else '-'} | "
                     f"{_fmt(p['rro_three_sigma_um'])} | {_fmt(p['nrro_three_sigma_um'])} | "
                     f"{_fmt(PAPER_PES_3SIGMA_UM.get(d['controller'], '-'))} |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- plots
def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


#: the estimates in the field's units, one current unit (mA) for the whole family:
#: (label, scale from the SI value)
_THETA = (("Ĵ [mA·s²/m]", 1e3), ("B̂ [mA·s/m]", 1e3), ("Â_f [mA]", 1e3), ("d̂_n [mA]", 1e3))


def plot_record(scn, rec: Record, path: str, title: str | None = None) -> None:
    """Five panels of one run: position vs reference [tracks], error [µm], current [mA], the
    estimates of J and B relative to their design values, the force-like estimates [mA]."""
    plt = _plt()
    fig, ax = plt.subplots(5, 1, figsize=(9, 11.5), sharex=True)
    t = rec.t * 1e3
    ax[0].plot(t, rec.y_m / scn.plant.track_pitch_m, label="measured y_m")
    ax[0].plot(t, rec.y_d / scn.plant.track_pitch_m, "--", label="reference y_d")
    ax[0].set_ylabel("position [tracks]")
    ax[0].legend(fontsize=8)
    ax[1].plot(t, rec.e * 1e6)
    for sgn in (1, -1):
        ax[1].axhline(sgn * 0.1 * scn.plant.track_pitch_m * 1e6, color="gray", lw=0.6, ls=":",
                      label="±10 % of the track pitch" if sgn > 0 else None)
    ax[1].set_ylabel("e = y_m − y_d [µm]")
    ax[1].legend(fontsize=8)
    ax[2].plot(t, rec.u * 1e3)
    ax[2].set_ylabel("u [mA]")
    for i, (lab, ls) in enumerate((("Ĵ / Ĵ(0)", "-"), ("B̂ / B̂(0)", "--"))):
        ref = float(rec.theta[0, i]) or 1.0          # the initial estimates: the design's values
        ax[3].plot(t, rec.theta[:, i] / ref, ls=ls, label=lab)
    ax[3].set_ylabel("relative to the start")
    ax[3].legend(fontsize=8, ncol=2)
    for i in (2, 3):
        ax[4].plot(t, rec.theta[:, i] * 1e3, ls="-" if i == 2 else "--", label=_THETA[i][0].split(" [")[0])
    ax[4].set_ylabel("force-like estimates [mA]")
    ax[4].legend(fontsize=8, ncol=2)
    ax[4].set_xlabel("time [ms]")
    ax[0].set_title(title or f"{rec.meta['controller']} on {scn.name}" + (" (diverged)" if rec.diverged else ""))
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


_STYLES = [("-", 1.4, 0.9), ("--", 1.0, 1.0), (":", 1.2, 1.0), ("-.", 1.0, 0.9)]


def _overlay(recs, sname, ctrls, key, ylabel, scale, path, title, tracks=False, window_s=None, band=False,
             t_from_s=None, diff=True):
    """The curves of several controllers on one axis and, below (``diff``), each one's
    difference from the first: curves that lie on top of each other stay readable."""
    plt = _plt()
    have = [c for c in ctrls if (sname, c) in recs]
    two = diff and len(have) > 1
    fig, axes = plt.subplots(2 if two else 1, 1, figsize=(9, 6.5 if two else 4.5), sharex=True, squeeze=False,
                             gridspec_kw={"height_ratios": [2, 1]} if two else None)
    ax = axes[0, 0]
    base = None
    for j, c in enumerate(ctrls):
        if (sname, c) not in recs:
            continue
        scn, rec = recs[(sname, c)]
        v = getattr(rec, key)
        if tracks:
            v = v / scn.plant.track_pitch_m
        ls, lw, alpha = _STYLES[j % len(_STYLES)]
        sel = np.ones(rec.t.size, dtype=bool) if window_s is None else (rec.t >= rec.t[-1] - window_s)
        if t_from_s is not None:
            sel &= rec.t >= t_from_s
        name = rec.meta["controller"] + (" (diverged)" if rec.diverged else "")
        ax.plot(rec.t[sel] * 1e3, v[sel] * scale, ls=ls, lw=lw, alpha=alpha, color=f"C{j}", label=name)
        if two:
            if base is None:
                base = (rec.meta["controller"], v * scale)
            elif base[1].shape == v.shape:
                axes[1, 0].plot(rec.t[sel] * 1e3, (v * scale - base[1])[sel], ls=ls, lw=lw, color=f"C{j}",
                                label=f"{name} − {base[0]}")
        if band and j == 0:
            for sgn in (1, -1):
                ax.axhline(sgn * 0.1 * scn.plant.track_pitch_m * scale, color="gray", lw=0.7, ls=":")
    axes[-1, 0].set_xlabel("time [ms]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    for a in axes[:, 0]:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    if two:
        axes[1, 0].set_ylabel("difference" + (" [" + ylabel.rsplit("[", 1)[1] if "[" in ylabel else ""))
        axes[1, 0].axhline(0.0, color="0.6", lw=0.6)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _stacked(recs, sname, ctrls, key, ylabel, scale, path, title, window_s=None, band=False):
    """One panel per controller on the same scale, then their difference (fig. 11: the
    runout responses of ARC and IDCARC are within a few nm of each other)."""
    plt = _plt()
    have = [c for c in ctrls if (sname, c) in recs]
    fig, axes = plt.subplots(len(have) + 1, 1, figsize=(9, 2.3 * (len(have) + 1) + 0.6), sharex=True)
    vals = []
    for j, c in enumerate(have):
        scn, rec = recs[(sname, c)]
        sel = slice(None) if window_s is None else (rec.t >= rec.t[-1] - window_s)
        v = getattr(rec, key) * scale
        vals.append((rec.meta["controller"], rec.t[sel] * 1e3, v[sel]))
        axes[j].plot(rec.t[sel] * 1e3, v[sel], lw=0.9, color=f"C{j}", label=rec.meta["controller"])
        if band:
            for sgn in (1, -1):
                axes[j].axhline(sgn * 0.1 * scn.plant.track_pitch_m * scale, color="gray", lw=0.7, ls=":",
                                label="±10 % of the track pitch" if sgn > 0 else None)
        axes[j].set_ylabel(ylabel)
    lim = max(abs(x) for a in axes[:-1] for x in a.get_ylim())
    for a in axes[:-1]:
        a.set_ylim(-lim, lim)
    if len(vals) > 1 and vals[0][2].shape == vals[1][2].shape:
        d = vals[1][2] - vals[0][2]
        axes[-1].plot(vals[1][1], d, lw=0.8, color="k", label=f"{vals[1][0]} − {vals[0][0]}")
        axes[-1].axhline(0.0, color="0.6", lw=0.6)
        if not np.any(d):
            axes[-1].text(0.5, 0.5, "identical: the difference is 0 at every sample", ha="center", va="center",
                          transform=axes[-1].transAxes, fontsize=10)
    axes[-1].set_ylabel("difference" + (" [" + ylabel.rsplit("[", 1)[1] if "[" in ylabel else ""))
    axes[-1].set_xlabel("time [ms]")
    axes[0].set_title(title)
    for a in axes:
        a.grid(alpha=0.3)
        a.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _estimates(recs, sname, c, path, title):
    plt = _plt()
    scn, rec = recs[(sname, c)]
    fig, ax = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    lo, hi = scn.plant.design.theta_min, scn.plant.design.theta_max
    for i, (lab, sc) in enumerate(_THETA):
        ax[i].plot(rec.t * 1e3, rec.theta[:, i] * sc, lw=1, label="estimate")
        ax[i].axhline(lo[i] * sc, color="gray", ls=":", lw=0.7, label="projection bounds")
        ax[i].axhline(hi[i] * sc, color="gray", ls=":", lw=0.7)
        ax[i].set_ylabel(lab, fontsize=9)
        ax[i].grid(alpha=0.3)
    ax[0].legend(fontsize=8, loc="right")
    ax[-1].set_xlabel("time [ms]")
    ax[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def study_plots(recs: dict, out: Path) -> list[str]:
    """Figures like the paper's Figs. 6-11; returns the file names written."""
    out.mkdir(parents=True, exist_ok=True)
    files = []
    adaptive = ("arc", "dcarc", "idcarc")

    def add(name):
        files.append(name)
        return str(out / name)

    if any(("set2", c) in recs for c in adaptive):
        _overlay(recs, "set2", adaptive, "e", "e = y_m − y_d [µm]", 1e6, add("fig6_tracking_error_set2.png"),
                 "Tracking error, Set 2 (cf. Fig. 6)")
        _overlay(recs, "set2", adaptive, "u", "u [mA]", 1e3, add("fig7_control_effort_set2.png"),
                 "Control effort, Set 2 (cf. Fig. 7)")
    if ("set2", "arc") in recs:
        _estimates(recs, "set2", "arc", add("fig8_estimates_arc_set2.png"), "Parameter estimates of ARC, Set 2 (cf. Fig. 8)")
    if ("set2", "idcarc") in recs:
        _estimates(recs, "set2", "idcarc", add("fig9_estimates_idcarc_set2.png"),
                   "Parameter estimates of IDCARC, Set 2 (cf. Fig. 9)")
    if ("set1", "idcarc") in recs:
        _overlay(recs, "set1", ("idcarc", "msc"), "y_m", "position [tracks]", 1.0, add("fig10_seek_idcarc_vs_ptos.png"),
                 "2600-track seek and following: IDCARC vs PTOS/MSC (cf. Fig. 10)", tracks=True)
    if ("runout", "arc") in recs:
        scn_r = recs[("runout", "arc")][0]
        _stacked(recs, "runout", ("arc", "idcarc"), "e", "e [nm]", 1e9, add("fig11_runout_arc_vs_idcarc.png"),
                 "Runout response, ARC and IDCARC, the last 2 revolutions (cf. Fig. 11)",
                 window_s=2.0 / scn_r.plant.spindle_hz, band=True)
    if any(("large-disturbance", c) in recs for c in adaptive):
        _overlay(recs, "large-disturbance", adaptive + ("msc",), "e", "e = y_m − y_d [µm]", 1e6, add("large_disturbance_error.png"),
                 "Large disturbance: the step force at 10 ms (10x Set 2's), from 9 ms",
                 t_from_s=9e-3, diff=False)
    return files


def write_report(by_plant: dict, files: dict, out: Path, scenarios, margins_md: str = "",
                 pi_md: str = "") -> Path:
    """compare.md: per plant Table II, every scenario, PES; the loops' margins; the PI limit."""
    md = ["# hdd-hil compare: the paper's study as measured", "",
          "All figures below were measured by `hdd-hil compare` in this run. Table II columns are in SI "
          "units (m, A) beside the paper's printed numbers (which carry no units); the other tables say their units.",
          "", "## The loops (designed for each plant; margins on the ZOH plant with the 0.2 T command delay)", "",
          margins_md, ""]
    for plant, docs in by_plant.items():
        md += [f"## Plant {plant}", "", "### Table II layout (ours in m and A beside the paper's printed values)", "",
               table_ii_markdown(docs), "", "### Every scenario", "", scenario_table_markdown(docs, scenarios), "",
               "### 3σ PES under runout (Sec. IV.E)", "", pes_markdown(docs), ""]
        if files.get(plant):
            md += ["### Plots", ""] + [f"![{f}]({f})" for f in files[plant]] + [""]
    if pi_md:
        md += ["## The limit of IDCARC's PI gain", "", pi_md, ""]
    path = out / "compare.md"
    path.write_text("\n".join(md) + "\n")
    return path
