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

from .scenario import load_scenario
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


def plot_record(scn, rec: Record, path: str, title: str | None = None) -> None:
    """Four panels of one run: position vs reference, error, current, estimates."""
    plt = _plt()
    fig, ax = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    t = rec.t * 1e3
    ax[0].plot(t, rec.y_m / scn.plant.track_pitch_m, label="measured y")
    ax[0].plot(t, rec.y_d / scn.plant.track_pitch_m, "--", label="reference y_d")
    ax[0].set_ylabel("position [tracks]")
    ax[0].legend(fontsize=8)
    ax[1].plot(t, rec.e * 1e6)
    ax[1].axhline(0.1 * scn.plant.track_pitch_m * 1e6, color="gray", lw=0.5)
    ax[1].axhline(-0.1 * scn.plant.track_pitch_m * 1e6, color="gray", lw=0.5)
    ax[1].set_ylabel("e = y - y_d [um]")
    ax[2].plot(t, rec.u * 1e3)
    ax[2].set_ylabel("u [mA]")
    for i, lab in enumerate(("J^ [uA s^2/m]", "B^ [uA s/m]", "A_f^ [uA]", "d_n^ [uA]")):
        ax[3].plot(t, rec.theta[:, i] * 1e6, label=lab)
    ax[3].set_ylabel("theta^ (x 1e6)")
    ax[3].legend(fontsize=7, ncol=4)
    ax[3].set_xlabel("time [ms]")
    ax[0].set_title(title or f"{rec.meta['controller']} on {scn.name}" + (" (diverged)" if rec.diverged else ""))
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _overlay(recs, sname, ctrls, key, ylabel, scale, path, title, tracks=False, window_s=None, band=False):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 4.5))
    styles = [("-", 1.4, 0.9), ("--", 1.0, 1.0), (":", 1.2, 1.0), ("-.", 1.0, 0.9)]   # overlapping curves stay visible
    for j, c in enumerate(ctrls):
        if (sname, c) not in recs:
            continue
        scn, rec = recs[(sname, c)]
        v = getattr(rec, key)
        if tracks:
            v = v / scn.plant.track_pitch_m
        ls, lw, alpha = styles[j % len(styles)]
        sel = slice(None) if window_s is None else (rec.t >= rec.t[-1] - window_s)
        ax.plot(rec.t[sel] * 1e3, v[sel] * scale, ls=ls, lw=lw, alpha=alpha,
                label=rec.meta["controller"] + (" (diverged)" if rec.diverged else ""))
        if band and j == 0:
            for sgn in (1, -1):
                ax.axhline(sgn * 0.1 * scn.plant.track_pitch_m * scale, color="gray", lw=0.7, ls=":")
    ax.set_xlabel("time [ms]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _estimates(recs, sname, c, path, title):
    plt = _plt()
    scn, rec = recs[(sname, c)]
    fig, ax = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    lo, hi = scn.plant.design.theta_min, scn.plant.design.theta_max
    for i, lab in enumerate(("theta1 = J [A s^2/m]", "theta2 = B [A s/m]", "theta3 = A_f [A]", "theta4 = d_n [A]")):
        ax[i].plot(rec.t * 1e3, rec.theta[:, i], lw=1)
        ax[i].axhline(lo[i], color="gray", ls=":", lw=0.7)
        ax[i].axhline(hi[i], color="gray", ls=":", lw=0.7)
        ax[i].set_ylabel(lab, fontsize=8)
        ax[i].grid(alpha=0.3)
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
        _overlay(recs, "set2", adaptive, "e", "e = y_m - y_d [µm]", 1e6, add("fig6_tracking_error_set2.png"),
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
        _overlay(recs, "runout", ("arc", "idcarc"), "e", "e = y_m - y_d [µm]", 1e6, add("fig11_runout_arc_vs_idcarc.png"),
                 "Runout response, ARC vs IDCARC, the last 2 revolutions (cf. Fig. 11; dotted: ±10 % of the pitch)",
                 window_s=2.0 / scn_r.plant.spindle_hz, band=True)
    if any(("large-disturbance", c) in recs for c in adaptive):
        _overlay(recs, "large-disturbance", adaptive + ("msc",), "e", "e = y_m - y_d [µm]", 1e6, add("large_disturbance_error.png"),
                 "Large disturbance (a 5 mA step force at 10 ms)")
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
