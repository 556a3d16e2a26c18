"""The gains a controller runs with: designed for the plant, overridden by a gains file.

Every controller's gains come from the design layer (:mod:`rt_controller.design`) for the
scenario's nominal plant, rate and command delay. A gains file (``--gains FILE`` or a
shipped name under ``rt_controller/gains/``: ``paper-printed``, ``paper-500hz``) overrides
any of them key by key, in the sections of the design's own output:

    [adaptive] k1, k_s, gamma, theta0, velocity, robust, k2, eps, delta_d
    [dcarc]    k_s
    [idcarc]   k_s, k
    [msc]      alpha, accel_fraction, w_n, k_s, k1, k_i, switch_tracks, switch_velocity, spring_tolerance
    [filters]  designed = false (no command filter), or
               lowpass_hz = HZ and [[filters.notch]] f_hz, width_hz, depth_db (replace the chain)

The margins (:meth:`Setup.check`) are those of what actually runs: the design's when
nothing is overridden, else the overridden law and chain evaluated on the same plant.
"""
from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass
from pathlib import Path

from hdd_core.config import Table, load_toml
from hdd_core.errors import UserError
from hdd_core.limits import Range
from rt_plant.spec import RANGES as PLANT_RANGES

from .arc import adaptive_gains
from .design import Design, cached_design, evaluate, law_from_gains
from .filters import Section, dc_group_delay_s, lowpass, notch
from .msc import msc_gains

GAINS_DIR = Path(__file__).parent / "gains"
CONTROLLERS = ("arc", "dcarc", "idcarc", "msc")


def gains_names() -> list[str]:
    return sorted(p.stem for p in GAINS_DIR.glob("*.toml"))


#: the keys a gains file may set, per section (module doc); anything else is a misspelling
KEYS = {"adaptive": {"k1", "k_s", "gamma", "theta0", "velocity", "robust", "k2", "eps", "delta_d"},
        "dcarc": {"k_s"}, "idcarc": {"k_s", "k"},
        "msc": {"alpha", "accel_fraction", "w_n", "k_s", "k1", "k_i", "switch_tracks", "switch_velocity",
                "spring_tolerance"},
        "filters": {"designed", "lowpass_hz", "notch"}}
NOTCH_KEYS = {"f_hz", "width_hz", "depth_db"}

#: the gains that are arrays (of 4: theta = [J, B, A_f, d_n]); every other gain is a number
ARRAYS = ("adaptive.gamma", "adaptive.theta0")
_POS = dict(lo_open=True)
#: The physical range of every number a gains file may give (issue 23), checked where the
#: file is read (:func:`load_gains_file`): generous (about 1e3 beyond any designed or printed
#: loop of the shipped and test plants), so that no absurd value reaches the design layer.
RANGES = {
    "adaptive.k1": Range(0.0, 1e7, "1/s", **_POS),
    "adaptive.k_s": Range(0.0, 1e6, "A/(m/s)", **_POS),
    "adaptive.gamma": Range(0.0, 1e12, "", "an adaptation rate"),
    "adaptive.theta0": PLANT_RANGES["design.theta_min"],
    "adaptive.k2": Range(0.0, 1e6),
    "adaptive.eps": Range(0.0, 1e6, "", **_POS),
    "adaptive.delta_d": Range(0.0, 50.0, "A"),
    "dcarc.k_s": Range(0.0, 1e6, "A/(m/s)", **_POS),
    "idcarc.k_s": Range(0.0, 1e6, "A/(m/s)", **_POS),
    "idcarc.k": Range(0.0, 1e6, "s"),
    "msc.alpha": Range(0.0, 1.0, "", **_POS, hi_open=True),
    "msc.accel_fraction": Range(0.0, 1.0, "", "a fraction of the current limit", **_POS),
    "msc.w_n": Range(1.0, 1e6, "rad/s", "the linear region's natural frequency"),
    "msc.k_s": Range(0.0, 1e6, "A/(m/s)", **_POS),
    "msc.k1": Range(0.0, 1e7, "1/s", **_POS),
    "msc.k_i": Range(0.0, 1e7, "1/s"),
    "msc.switch_tracks": Range(0.0, 1e6, "tracks", **_POS),
    "msc.switch_velocity": Range(0.0, 1e3, "m/s", **_POS),
    "msc.spring_tolerance": Range(0.0, 1.0),
    "filters.lowpass_hz": Range(1.0, 1e6, "Hz", "0: none", zero=True),
    "filters.notch[].f_hz": Range(1.0, 1e6, "Hz"),
    "filters.notch[].width_hz": Range(0.0, 1e6, "Hz", **_POS),
    "filters.notch[].depth_db": Range(-200.0, 0.0, "dB"),
}


def load_gains_file(name_or_path: str) -> Table:
    """A gains file, its sections and keys checked (an unknown one is an error naming it)."""
    p = Path(name_or_path)
    if p.suffix != ".toml" and "/" not in name_or_path:
        cand = GAINS_DIR / f"{name_or_path}.toml"
        if not os.path.exists(cand):
            raise UserError(f"--gains {name_or_path!r}: no such file or shipped gains set "
                            f"(shipped: {', '.join(gains_names())})")
        p = cand
    t = load_toml(p)
    for sec, body in t.data.items():
        if sec not in KEYS:
            raise t.error(sec, f"unknown section; a gains file has {', '.join(f'[{k}]' for k in KEYS)}")
        if not isinstance(body, dict):
            raise t.error(sec, "expected a table")
        for key in body:
            if key not in KEYS[sec]:
                raise t.error(f"{sec}.{key}", f"unknown key: misspelled, or not a gain of [{sec}] "
                                              f"({', '.join(sorted(KEYS[sec]))})")
    if t.has("filters") and t.table("filters").has("notch"):
        for n in t.table("filters").tables("notch"):
            for key in n.data:
                if key not in NOTCH_KEYS:
                    raise n.error(key, f"unknown key: a notch has {', '.join(sorted(NOTCH_KEYS))}")
    t.with_ranges(RANGES)               # the notches' numbers are read (and ranged) by _filters
    for sec, body in t.data.items():    # every number here: its type, finiteness and range
        for key in body:
            if f"{sec}.{key}" in RANGES:
                tbl = t.table(sec)
                tbl.floats(key, length=4) if f"{sec}.{key}" in ARRAYS else tbl.float(key)
    return t


@dataclass
class Setup:
    """A controller's gains object, its command filter and the design judged on the plant."""

    controller: str
    gains: object            # AdaptiveGains | MscGains
    sections: tuple
    design: Design
    lead_s: float            # model-compensation lead: (1/2 + tau) T + the chain's group delay

    def check(self, allow_low_margin: bool = False, what: str = "") -> list[str]:
        """The requirement failures; raise a one-line UserError for them unless allowed."""
        fails = self.design.failures
        if fails and not allow_low_margin:
            d = self.design
            raise UserError(f"{what or d.controller} on {d.plant} at {d.rate_hz:g} Hz ({d.source}): "
                            + "; ".join(fails) + " (required: GM >= "
                            f"{d.requirements.gain_margin_db:g} dB, PM >= {d.requirements.phase_margin_deg:g} deg, "
                            f"|S|max <= {d.requirements.sensitivity_peak_db:g} dB; --allow-low-margin runs it anyway)")
        return fails


def _merge(params: dict, over: Table) -> dict:
    out = copy.deepcopy(params)
    for sec, body in over.data.items():
        if sec == "filters":
            continue
        if not isinstance(body, dict):
            raise over.error(sec, "expected a table ([adaptive], [dcarc], [idcarc], [msc] or [filters])")
        out.setdefault(sec, {}).update(body)
    return out


def _filters(over: Table | None, designed: tuple, fs: float) -> tuple:
    if over is None or not over.has("filters"):
        return designed
    f = over.table("filters")
    if not f.bool("designed", True):
        return ()
    if not (f.has("lowpass_hz") or f.has("notch")):
        return designed
    out: list[Section] = []
    lp = f.float("lowpass_hz", 0.0, nonnegative=True)
    try:
        if lp:
            out.append(lowpass(lp, fs))
        for n in (f.tables("notch") if f.has("notch") else []):
            out.append(notch(n.float("f_hz", positive=True), n.float("width_hz", positive=True),
                             n.float("depth_db", max=0.0) if n.has("depth_db") else -math.inf, fs))
    except ValueError as exc:
        raise f.error(None, str(exc)) from None
    return tuple(out)


def controller_setup(controller: str, scn, gains: str | Table | None = None,
                     crossover_hz: float | None = None) -> Setup:
    """Design ``controller`` for ``scn`` (its nominal plant, rate and delay) and apply the
    gains file's overrides (module doc)."""
    name = controller.lower()
    if name not in CONTROLLERS:
        raise UserError(f"--controller {controller!r}: choose one of {', '.join(CONTROLLERS)}")
    spec = scn.nominal_plant
    dsg = cached_design(spec, name, scn.rate_hz, scn.delay_fraction, crossover_hz)
    over = load_gains_file(gains) if isinstance(gains, str) else gains
    params = dsg.params if over is None else _merge(dsg.params, over)
    table = Table(params, over.path if over is not None else Path("<design>"), "")
    g = msc_gains(table) if name == "msc" else adaptive_gains(table, name)
    if name != "msc":
        d = spec.design
        for i, v in enumerate(g.theta0):
            if not d.theta_min[i] <= v <= d.theta_max[i]:
                src = f"{over.path}: key 'adaptive.theta0'" if over is not None and "theta0" in \
                    over.data.get("adaptive", {}) else "the design's theta0"
                raise UserError(f"{src}: theta0[{i}] = {v:g} lies outside the bounds of plant {spec.name} "
                                f"[{d.theta_min[i]:g}, {d.theta_max[i]:g}] ({spec.path}: [design] theta_min, "
                                "theta_max; docs/decisions.md D2)")
    sections = _filters(over, dsg.sections, scn.rate_hz)
    if over is not None:
        src = f"designed, overridden by {over.path.name}"
        dsg = evaluate(spec, name, scn.rate_hz, scn.delay_fraction, law_from_gains(name, g, spec.design), sections,
                       plant=dsg.loop.plant, source=src, params=params, structure=dsg.structure)
    lead_s = (0.5 + scn.delay_fraction) / scn.rate_hz + dc_group_delay_s(sections, scn.rate_hz)
    return Setup(controller=name, gains=g, sections=tuple(sections), design=dsg, lead_s=lead_s)


__all__ = ["Setup", "controller_setup", "load_gains_file", "gains_names", "CONTROLLERS"]
