"""The paper's comparison study: every controller on every scenario, Table II and plots.

``hdd-hil compare`` runs ARC, DCARC, IDCARC and MSC on set1, set2, set3, runout and
large-disturbance (and runout-friction), and writes a markdown table laid out like the
paper's Table II with the paper's printed figures beside ours, plus PNG plots like
Figs. 6-11. Everything reported is measured in this run.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .scenario import load_scenario
from .simulate import CONTROLLERS, Record, run_closed_loop, summarize

STUDY_SCENARIOS = ("set1", "set2", "set3", "runout", "large-disturbance", "runout-friction")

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


def run_study(scenarios=STUDY_SCENARIOS, controllers=CONTROLLERS, progress=None):
    """Run every (scenario, controller); returns ({(scn, ctrl): summary}, {(scn, ctrl): Record})."""
    docs, recs = {}, {}
    for sname in scenarios:
        scn = load_scenario(sname)
        for c in controllers:
            rec = run_closed_loop(scn, c)
            docs[(sname, c)] = summarize(scn, rec)
            recs[(sname, c)] = (scn, rec)
            if progress:
                progress(sname, c, docs[(sname, c)])
    return docs, recs


def _fmt(v) -> str:
    if isinstance(v, str):
        return v
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "unstable"
    return f"{v:.3g}"


def table_ii_markdown(docs: dict) -> str:
    """Our Table II (SI units: m, A) beside the paper's printed figures."""
    lines = ["| index | set | ARC (ours) | DCARC (ours) | IDCARC (ours) | MSC (ours) | ARC (paper) | DCARC (paper) | IDCARC (paper) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for idx, (scale, sets) in PAPER_TABLE_II.items():
        for s in ("set1", "set2", "set3"):
            ours = [docs.get((s, c), {}).get("indices", {}).get(idx, math.nan) if docs.get((s, c), {}).get("stable") else math.nan
                    for c in ("arc", "dcarc", "idcarc", "msc")]
            paper = [v * scale for v in sets[s]]
            lines.append(f"| {idx} | {s} | " + " | ".join(_fmt(v) for v in ours) + " | "
                         + " | ".join(_fmt(v) for v in paper) + " |")
    return "\n".join(lines)


def scenario_table_markdown(docs: dict, scenarios) -> str:
    lines = ["| scenario | controller | stable | e_M [m] | e_F [m] | L2[e] [m] | L2[u] [A] | c_u | 3 sigma PES [um] | settle [ms] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for s in scenarios:
        for c in CONTROLLERS:
            d = docs.get((s, c))
            if not d:
                continue
            i, p = d["indices"], d["pes"]
            st = d.get("settle_time_s", math.nan)
            lines.append(f"| {s} | {d['controller']} | {'yes' if d['stable'] else 'NO'} | {_fmt(i['e_M'])} | {_fmt(i['e_F'])} | "
                         f"{_fmt(i['L2_e'])} | {_fmt(i['L2_u'])} | {_fmt(i['c_u'])} | {_fmt(p['three_sigma_um'])} | "
                         f"{_fmt(st * 1e3) if math.isfinite(st) else '-'} |")
    return "\n".join(lines)


def pes_markdown(docs: dict) -> str:
    lines = ["| controller | 3 sigma PES, runout (ours) [um] | % of track pitch | RRO 3 sigma [um] | NRRO 3 sigma [um] | paper [um] |",
             "|---|---|---|---|---|---|"]
    for c in CONTROLLERS:
        d = docs.get(("runout", c))
        if not d:
            continue
        p = d["pes"]
        lines.append(f"| {d['controller']} | {_fmt(p['three_sigma_um'])} | {_fmt(p['three_sigma_pct_track'])} | "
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


def _overlay(recs, sname, ctrls, key, ylabel, scale, path, title, tracks=False):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for c in ctrls:
        if (sname, c) not in recs:
            continue
        scn, rec = recs[(sname, c)]
        v = getattr(rec, key)
        if tracks:
            v = v / scn.plant.track_pitch_m
        ax.plot(rec.t * 1e3, v * scale, label=rec.meta["controller"] + (" (diverged)" if rec.diverged else ""), lw=1)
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
        _overlay(recs, "set2", adaptive, "e", "e = y - y_d [um]", 1e6, add("fig6_tracking_error_set2.png"),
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
        _overlay(recs, "runout", ("arc", "idcarc"), "e", "e = y_m - y_d [um]", 1e6, add("fig11_runout_arc_vs_idcarc.png"),
                 "Runout response, ARC vs IDCARC (cf. Fig. 11)")
    if any(("large-disturbance", c) in recs for c in adaptive):
        _overlay(recs, "large-disturbance", adaptive + ("msc",), "e", "e [um]", 1e6, add("large_disturbance_error.png"),
                 "Large disturbance (5 mA step at 10 ms)")
    return files


def write_report(docs: dict, files: list[str], out: Path, scenarios) -> Path:
    md = ["# hdd-hil compare: the paper's study as measured", "",
          "All figures below were measured by `hdd-hil compare` in this run (SI units: m, A).", "",
          "## Table II layout (ours beside the paper's printed values)", "", table_ii_markdown(docs), "",
          "## Every scenario", "", scenario_table_markdown(docs, scenarios), "",
          "## 3 sigma PES under runout (Sec. IV.E)", "", pes_markdown(docs), "",
          "## Plots", ""] + [f"![{f}]({f})" for f in files]
    path = out / "compare.md"
    path.write_text("\n".join(md) + "\n")
    return path
