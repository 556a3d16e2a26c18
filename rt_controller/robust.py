"""Robust performance verification at scale: many perturbed plants, one batch.

The paper verifies a controller designed on the simple model in closed loop with the
comprehensive model. Here that is done for N plants at once, each the scenario's plant
changed as a *perturbation file* says (TOML under ``rt_controller/perturbations/`` or any
path; format in docs/plant-files.md, "Perturbation files"):

* ``[[range]]`` entries: random plants, each factor drawn uniformly within ``scale``
  (seeded), for ``sections`` "all", "modes" (the sections with a natural frequency), a
  list of section indices or ``{above_hz, below_hz}``, ``correlated`` (one draw for every
  selected section) or independent (one each); ``what``: ``gain`` (the sections' residues
  n0, n1), ``freq`` (the natural frequency, damping ratio kept), ``damping`` (the damping
  ratio) or ``friction`` (the Coulomb level). The default file is the model this module
  hard-coded until issue 12: gain x U(0.8, 1.2), each mode's frequency x U(0.9, 1.1),
  damping x U(0.5, 1.5), friction x U(0, 2); drawn in the same order from the same seed.
* ``[[case]]`` entries: an explicit list of plants, each a list of ``change`` s (the same
  keys with one ``scale``), e.g. every mode 5 % lower, a modal gain's sign flipped.

The N closed loops are stepped *together*: the plant's and the controller's state are
numpy arrays of shape (N,), stepped by the very same ``Plant.step`` and
``controller.step`` that ``simulate`` uses on floats (no batched copy of the math).
Run j of a batch equals ``simulate`` of ``params.select(j)`` with seed ``seeds[j]``.

The report per run (case): the verdict, the margins of the loop on *that* plant
(:func:`rt_controller.design.evaluate` on ``DiscretePlant.from_params(params.select(j))``),
the settled PES and the settle time; and the worst case. Per run it is a row of the
per-run table (:func:`run_table`: columns of a batch, every row depending on its own run
only), and the summary is computed from the table (:func:`summary_from_table`); a sweep in
batches, in one process or on Dask, is hdd_hil.sweep (docs/robust-dask.md).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hdd_core.config import Table, load_toml
from hdd_core.errors import UserError
from hdd_core.limits import Range
from rt_plant.discrete import DiscretePlant
from rt_plant.plant import PlantParams

from .indices import performance_indices
from .scenario import Scenario
from .simulate import DIVERGE_M, Record, following_windows, pes_statistics_of, run_closed_loop
from . import runstats as rs
from .verdict import RULES as VERDICT
from .verdict import judge

PERTURB_DIR = Path(__file__).parent / "perturbations"
DEFAULT_PERTURBATION = "default"
WHATS = ("gain", "freq", "damping", "friction")
#: the range of a perturbation's factor, by what it changes (issue 23); the perturbed plant
#: itself must stay within the plant file's ranges too (:func:`check_perturbed`)
SCALE_RANGES = {"gain": Range(0.01, 100.0, "", "a factor on the residues; -1 flips a sign", signed=True),
                "freq": Range(0.1, 10.0, "", "a factor on the natural frequency"),
                "damping": Range(0.01, 100.0, "", "a factor on the damping ratio"),
                "friction": Range(0.0, 1e3, "", "a factor on the Coulomb friction")}
#: a band's edges ({ above_hz, below_hz })
RANGES = {"range[].sections.above_hz": Range(0.0, 1e6, "Hz"), "range[].sections.below_hz": Range(0.0, 1e6, "Hz"),
          "case[].change[].sections.above_hz": Range(0.0, 1e6, "Hz"),
          "case[].change[].sections.below_hz": Range(0.0, 1e6, "Hz")}
#: margins are computed per run up to this many runs unless asked (``margins=True``)
MARGINS_MAX_RUNS = 200

EXAMPLES = {
    "name": 'name = "my-cases"',
    "description": 'description = "modes -5 %, gain +10 %"',
    "range": '[[range]] what = "freq"',
    "range[].what": 'what = "freq"               # gain, freq, damping or friction',
    "range[].sections": 'sections = "modes"          # "all", "modes", [1, 3] or { above_hz = 3000.0 }',
    "range[].scale": "scale = [0.9, 1.1]           # the factor's uniform range",
    "range[].correlated": "correlated = false          # one factor for every selected section (true) or one each",
    "case": '[[case]] name = "modes -5 %"',
    "case[].name": 'name = "modes -5 %"',
    "case[].change": 'change = [ { what = "freq", sections = "modes", scale = 0.95 } ]',
    "case[].change[].what": 'what = "freq"               # gain, freq, damping or friction',
    "case[].change[].sections": 'sections = "modes"          # "all", "modes", [1, 3] or { above_hz = 3000.0 }',
    "case[].change[].scale": "scale = 0.95                # the factor",
}


# ----------------------------------------------------------------------------- the file
@dataclass(frozen=True)
class Change:
    """One factor on some sections (or on the friction): a fixed ``scale`` (a case) or a
    uniform range ``(lo, hi)`` (a random model)."""

    what: str
    sections: object            # "all", "modes", tuple of indices, or (above_hz, below_hz)
    scale: object               # float, or (lo, hi)
    correlated: bool = True
    key: str = ""               # where it is in the file (for errors)

    def selected(self, spec, path: str) -> list[int]:
        """The section indices this change applies to on ``spec``."""
        blocks = spec.blocks
        freq = [math.sqrt(b.alpha0) / (2 * math.pi) for b in blocks]
        has_f = [b.alpha0 > 0 for b in blocks]
        sel = self.sections
        if self.what == "friction":
            return []
        if sel == "all":
            out = list(range(len(blocks)))
        elif sel == "modes":
            out = [i for i in range(len(blocks)) if has_f[i]]
        elif isinstance(sel, tuple) and sel and sel[0] == "band":
            lo, hi = sel[1], sel[2]
            out = [i for i in range(len(blocks)) if has_f[i] and lo < freq[i] < hi]
        else:
            out = list(sel)
            bad = [i for i in out if not 0 <= i < len(blocks)]
            if bad:
                raise UserError(f"{path}: key '{self.key}.sections': section {bad[0]} does not exist on plant "
                                f"{spec.name} (sections 0 .. {len(blocks) - 1}; `hdd-hil frf --plant` lists them)")
        if self.what in ("freq", "damping"):
            rigid = [i for i in out if not has_f[i]]
            if rigid and not (sel == "all"):
                raise UserError(f"{path}: key '{self.key}.sections': section {rigid[0]} of {spec.name} is the rigid "
                                f"body: it has no {'frequency' if self.what == 'freq' else 'damping'}")
            out = [i for i in out if has_f[i]]
        if not out:                    # a change that changes nothing is a mistake, not a nominal run
            shown = (f"{{ above_hz = {sel[1]:g}, below_hz = {sel[2]:g} }}" if isinstance(sel, tuple) and sel
                     and sel[0] == "band" else repr(sel))
            raise UserError(f"{path}: key '{self.key}.sections': {shown} selects no section of plant {spec.name} "
                            f"that has a {self.what if self.what != 'freq' else 'frequency'} (sections: "
                            + "; ".join(f"[{i}] {b.label}" for i, b in enumerate(blocks)) + ")")
        return out


@dataclass(frozen=True)
class Perturbation:
    """A perturbation file: random ``ranges`` or explicit ``cases`` (name, changes)."""

    name: str
    path: str
    description: str
    ranges: tuple = ()
    cases: tuple = ()           # ((name, (Change, ...)), ...)

    @property
    def kind(self) -> str:
        return "cases" if self.cases else "random"

    def as_dict(self) -> dict:
        def ch(c):
            d = {"what": c.what, "scale": list(c.scale) if isinstance(c.scale, tuple) else c.scale}
            if c.what != "friction":
                s = c.sections
                d["sections"] = ({"above_hz": s[1], "below_hz": s[2]} if isinstance(s, tuple) and s and s[0] == "band"
                                 else list(s) if isinstance(s, tuple) else s)
            if isinstance(c.scale, tuple):
                d["correlated"] = c.correlated
            return d
        out = {"name": self.name, "path": self.path, "kind": self.kind, "description": self.description}
        if self.cases:
            out["cases"] = [{"name": n, "change": [ch(c) for c in cs]} for n, cs in self.cases]
        else:
            out["ranges"] = [ch(c) for c in self.ranges]
        return out


def resolve_perturbation_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or "/" in name_or_path:
        return p
    cand = PERTURB_DIR / f"{name_or_path}.toml"
    if not os.path.exists(cand):
        shipped = ", ".join(sorted(q.stem for q in PERTURB_DIR.glob("*.toml")))
        raise UserError(f"perturbation {name_or_path!r}: no such file or shipped perturbation file (shipped: {shipped})")
    return cand


def load_perturbation(name_or_path: str, expect: str | None = None) -> Perturbation:
    """A perturbation file (module doc), every problem reported at once. ``expect``:
    "random" (``--perturb``) or "cases" (``--cases``)."""
    path = resolve_perturbation_path(name_or_path)
    t = load_toml(path)
    pm = t.parsed_all(_parse, examples=EXAMPLES)
    if expect == "random" and not pm.ranges:
        raise UserError(f"{path}: --perturb takes a file of [[range]] entries (random plants); this one lists "
                        "[[case]] entries: give it with --cases")
    if expect == "cases" and not pm.cases:
        raise UserError(f"{path}: --cases takes a file of [[case]] entries; this one lists [[range]] entries "
                        "(random plants): give it with --perturb")
    return pm


def _change(t: Table, ranged: bool) -> Change:
    what = t.str("what", choices=WHATS)
    sections: object = "all"
    if what == "friction" and t.has("sections"):
        t.raw("sections")
        t.problem("sections", "the friction (the Coulomb level) takes no sections")
    if what != "friction" and t.has("sections"):
        raw = t.raw("sections")
        if isinstance(raw, str):
            if raw not in ("all", "modes"):
                t.problem("sections", f"{raw!r}: expected \"all\", \"modes\", a list of section indices or "
                                      "{ above_hz = F, below_hz = F }")
            sections = raw
        elif isinstance(raw, list):
            if not raw or not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in raw):
                t.problem("sections", f"expected a non-empty list of section indices (integers >= 0), got {raw!r}")
            sections = tuple(i for i in raw if isinstance(i, int))
        elif isinstance(raw, dict):
            band = t.table("sections").with_ranges(RANGES)
            lo = band.float("above_hz", 0.0, nonnegative=True)
            hi = band.float("below_hz", math.inf, positive=True) if band.has("below_hz") else math.inf
            if not lo < hi:
                band.problem("above_hz", f"above_hz {lo:g} must lie below below_hz {hi:g}")
            sections = ("band", lo, hi)
        else:
            t.problem("sections", f"expected \"all\", \"modes\", a list of indices or a table, got {raw!r}")
    elif what != "friction":
        t.raw("sections", "all")
    if ranged:
        sc = t.floats("scale", length=2)
        lo, hi = sc
        if not lo <= hi:
            t.problem("scale", f"expected [lo, hi] with lo <= hi, got {sc}")
        elif what in ("freq", "damping") and not lo > 0:
            t.problem("scale", f"a {what} factor must be > 0, got {lo:g}")
        elif what == "friction" and lo < 0:
            t.problem("scale", f"a friction factor must be >= 0, got {lo:g}")
        elif what == "gain" and lo <= 0 <= hi:
            t.problem("scale", f"[{lo:g}, {hi:g}] spans 0: some plants would have no gain (a sign flip is a "
                               "case of its own: scale = -1)")
        elif t.in_range("scale", lo, SCALE_RANGES[what], shown=f"the low end {lo:g}"):
            t.in_range("scale", hi, SCALE_RANGES[what], shown=f"the high end {hi:g}")
        correlated = t.bool("correlated", what in ("gain", "friction"))
        return Change(what, sections, (lo, hi), correlated, t.prefix)
    sc = t.float("scale")
    if what in ("freq", "damping") and not sc > 0:
        t.problem("scale", f"a {what} factor must be > 0, got {sc:g}")
    elif what == "friction" and sc < 0:
        t.problem("scale", f"a friction factor must be >= 0, got {sc:g}")
    elif what == "gain" and sc == 0:
        t.problem("scale", "a gain factor of 0 removes the sections (a sign flip is -1)")
    elif not t.in_range("scale", sc, SCALE_RANGES[what]):
        sc = SCALE_RANGES[what].clip(sc)
    return Change(what, sections, float(sc), True, t.prefix)


def _parse(t: Table) -> Perturbation:
    name = t.str("name", t.path.stem)
    desc = t.str("description", "")
    has_r, has_c = t.has("range"), t.has("case")
    if has_r == has_c:
        t.problem("range" if not has_r else "case", "a perturbation file lists either [[range]] entries (random "
                                                    "plants) or [[case]] entries (explicit plants), one of the two")
        return Perturbation(name, str(t.path), desc)
    if has_r:
        ranges = tuple(_change(r, True) for r in t.tables("range"))
        return Perturbation(name, str(t.path), desc, ranges=ranges)
    cases = []
    for i, c in enumerate(t.tables("case")):
        changes = tuple(_change(x, False) for x in (c.tables("change") if c.has("change") else []))
        cases.append((c.str("name", f"case {i}"), changes))
    if not cases:
        t.problem("case", "at least one case is needed")
    return Perturbation(name, str(t.path), desc, cases=tuple(cases))


# ----------------------------------------------------------------------------- the plants
def _params(nom: PlantParams, n: int, fg, ff, fd, fc) -> PlantParams:
    """The batch: nominal sections times the factors (per section arrays, or None: nominal).

    w = sqrt(alpha0) ff, zeta = alpha1 / (2 sqrt(alpha0)) fd, alpha0 = w^2, alpha1 = 2 zeta w
    (the natural frequency and the damping ratio scaled), n0, n1 x fg, Coulomb x fc."""
    a0, a1, n0, n1 = [], [], [], []
    for b in range(len(nom.alpha0)):
        if ff[b] is None and fd[b] is None:
            a0.append(np.full(n, nom.alpha0[b]))
            a1.append(np.full(n, nom.alpha1[b]))
        elif ff[b] is None:                       # damping only: alpha0 exact, alpha1 x the factor
            a0.append(np.full(n, nom.alpha0[b]))
            a1.append(np.broadcast_to(nom.alpha1[b] * fd[b], (n,)).astype(float))
        else:
            w = math.sqrt(nom.alpha0[b]) * ff[b]
            zeta = nom.alpha1[b] / (2.0 * math.sqrt(nom.alpha0[b])) * (fd[b] if fd[b] is not None else 1.0)
            a0.append(np.broadcast_to(w * w, (n,)).astype(float))
            a1.append(np.broadcast_to(2.0 * zeta * w, (n,)).astype(float))
        g = fg[b] if fg[b] is not None else 1.0
        n0.append(np.broadcast_to(nom.n0[b] * g, (n,)).astype(float))
        n1.append(np.broadcast_to(nom.n1[b] * g, (n,)).astype(float))
    friction = np.broadcast_to(nom.coulomb * (fc if fc is not None else 1.0), (n,)).astype(float)
    return PlantParams(alpha0=a0, alpha1=a1, n0=n0, n1=n1, rigid=nom.rigid, viscous=np.full(n, nom.viscous),
                       coulomb=friction, stick_velocity=np.full(n, nom.stick_velocity),
                       hyst_fc=np.full(n, nom.hyst_fc), hyst_sigma=np.full(n, nom.hyst_sigma),
                       current_limit=np.full(n, nom.current_limit), n_runs=n)


def _mul(slot, b, v):
    slot[b] = v if slot[b] is None else slot[b] * v


def sample_params(scn: Scenario, n: int, seed: int = 0, model: Perturbation | None = None) -> PlantParams:
    """N plants drawn from the random ``model`` (default: the default file) around the
    scenario's plant. Draw order: the correlated ranges (and the friction) listed before
    the first independent one, in file order; then the independent ones section by section
    (in file order within a section); then the remaining correlated ones."""
    model = model or load_perturbation(DEFAULT_PERTURBATION)
    if not model.ranges:
        raise UserError(f"{model.path}: no [[range]] entries to draw random plants from (a cases file: --cases)")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xB0B]))
    nom = PlantParams.nominal(scn.plant)
    nb = len(nom.alpha0)
    slots = {w: [None] * nb for w in ("gain", "freq", "damping")}
    fc = [None]
    sel = [r.selected(scn.plant, model.path) for r in model.ranges]
    per = [i for i, r in enumerate(model.ranges) if not r.correlated and r.what != "friction"]
    first = per[0] if per else len(model.ranges)

    def draw_global(i):
        r = model.ranges[i]
        v = rng.uniform(*r.scale, n)
        if r.what == "friction":
            fc[0] = v if fc[0] is None else fc[0] * v
        else:
            for b in sel[i]:
                _mul(slots[r.what], b, v)
    for i in range(first):
        if i not in per:
            draw_global(i)
    for b in range(nb):
        for i in per:
            if b in sel[i]:
                _mul(slots[model.ranges[i].what], b, rng.uniform(*model.ranges[i].scale, n))
    for i in range(first, len(model.ranges)):
        if i not in per:
            draw_global(i)
    return _params(nom, n, slots["gain"], slots["freq"], slots["damping"], fc[0])


def case_params(scn: Scenario, model: Perturbation) -> PlantParams:
    """One plant per case of ``model``, in order."""
    nom = PlantParams.nominal(scn.plant)
    nb, n = len(nom.alpha0), len(model.cases)
    slots = {w: [np.ones(n) for _ in range(nb)] for w in ("gain", "freq", "damping")}
    used = {w: [False] * nb for w in slots}
    fc, fc_used = np.ones(n), False
    for j, (_, changes) in enumerate(model.cases):
        for c in changes:
            if c.what == "friction":
                fc[j] *= c.scale
                fc_used = True
                continue
            for b in c.selected(scn.plant, model.path):
                slots[c.what][b][j] *= c.scale
                used[c.what][b] = True
    pick = {w: [slots[w][b] if used[w][b] else None for b in range(nb)] for w in slots}
    return _params(nom, n, pick["gain"], pick["freq"], pick["damping"], fc if fc_used else None)


def run_seeds(scn: Scenario, n: int) -> list[int]:
    return [scn.seed * 100_003 + j for j in range(n)]


def check_perturbed(scn: Scenario, model: Perturbation) -> None:
    """A :class:`UserError` naming the change when a perturbed plant leaves the plant file's
    physical ranges (a mode's damping ratio pushed to 1, where its two poles turn real; a
    mode beyond 200 kHz; the friction at the current limit): every case's plant, or a random
    model's extremes (every factor at the low or at the high end of its range)."""
    from rt_plant.spec import RANGES as PLANT_RANGES, ZETA

    spec = scn.plant
    blocks = spec.blocks
    f_hz = [math.sqrt(b.alpha0) / (2 * math.pi) for b in blocks]
    zeta = [b.alpha1 / (2 * math.sqrt(b.alpha0)) if b.alpha0 > 0 else 0.0 for b in blocks]
    freq_range = PLANT_RANGES["linear.modes[].freq_hz"]

    def judge(changes, pick, what_plants):
        ff, fd = [1.0] * len(blocks), [1.0] * len(blocks)
        last = {}
        fc = 1.0
        for c in changes:
            v = pick(c.scale)
            if c.what == "friction":
                fc *= v
                last["friction"] = c
                continue
            for b in c.selected(spec, model.path):
                if c.what == "freq":
                    ff[b] *= v
                    last[("freq", b)] = c
                elif c.what == "damping":
                    fd[b] *= v
                    last[("damping", b)] = c
        for b in range(len(blocks)):
            if blocks[b].alpha0 <= 0:
                continue
            for kind, val, rng, txt in (("freq", f_hz[b] * ff[b], freq_range, f"{f_hz[b] * ff[b]:g} Hz"),
                                        ("damping", zeta[b] * fd[b], ZETA, f"a damping ratio of {zeta[b] * fd[b]:g}")):
                c = last.get((kind, b))
                if c is not None and not rng.contains(val):
                    raise UserError(f"{model.path}: key '{c.key}.scale': {what_plants} takes section [{b}] "
                                    f"({blocks[b].label}, zeta {zeta[b]:.3g}) to {txt}, outside a plant's physical "
                                    f"range {rng.text()} ({rng.what or 'a mode'}): the perturbed plant would not load")
        c = last.get("friction")
        if c is not None and spec.friction.coulomb * fc >= spec.current_limit:
            raise UserError(f"{model.path}: key '{c.key}.scale': {what_plants} takes the Coulomb friction to "
                            f"{spec.friction.coulomb * fc:g} A, at or beyond the current limit {spec.current_limit:g} A")

    if model.cases:
        for name, changes in model.cases:
            judge(changes, lambda v: v, f"case {name!r}")
    else:
        judge(model.ranges, lambda v: v[0], "the low end of its range")
        judge(model.ranges, lambda v: v[1], "the high end of its range")


def perturbed_params(scn: Scenario, model: Perturbation | None = None, n: int | None = None,
                     seed: int = 0) -> PlantParams:
    """The batch's plants: ``n`` random plants of ``model`` (default file), or every case of
    a cases file (a UserError for a change the plant cannot take, before anything runs)."""
    check_perturbed(scn, model or load_perturbation(DEFAULT_PERTURBATION))
    if model is not None and model.cases:
        return case_params(scn, model)
    if n is None:
        raise UserError("a random perturbation model needs --runs N")
    return sample_params(scn, n, seed, model)


def robust_run(scn: Scenario, controller: str, n: int | None = None, seed: int = 0, progress=None,
               setup=None, model: Perturbation | None = None,
               params: PlantParams | None = None) -> tuple[Record, PlantParams]:
    """The batch: ``n`` random plants of ``model`` (default file), or every case of a cases
    file (``params``: the plants, already made by :func:`perturbed_params`)."""
    params = params if params is not None else perturbed_params(scn, model, n, seed)
    rec = run_closed_loop(scn, controller, params=params, seeds=run_seeds(scn, params.n_runs), progress=progress,
                          full_record=False, setup=setup)
    return rec, params


# ----------------------------------------------------------------------------- the report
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


def batch_figures(scn: Scenario, rec: Record, rules=VERDICT) -> dict:
    """The verdict, settle time, settled PES and indices of every run of a batch as columns,
    computed in one compiled pass over the runs (:mod:`rt_controller.runstats`, the same
    numbers as :func:`run_verdicts`, :func:`rt_controller.simulate.pes_statistics_of` and
    :func:`batch_indices` per run); the rare runs that fail otherwise than by diverging are
    judged by :func:`rt_controller.verdict.judge` itself."""
    YM = np.ascontiguousarray(np.asarray(rec.y_m, float).T)     # runs-major (a fused record's: no copy)
    U = np.ascontiguousarray(np.asarray(rec.u, float).T)
    runs, n = YM.shape
    dt = rec.dt
    wins, starts = following_windows(scn, n, dt)
    W = np.array(wins, np.int64).reshape(-1, 2)
    t_seek = np.array([math.nan if s is None else s for s in starts], float)
    has_seek = np.array([s is not None for s in starts], np.bool_)
    pitch = scn.plant.track_pitch_m
    hold = max(1, int(round(rules.settle_hold_s / dt)))
    n_f = min(n, int(math.floor(1e-3 / dt + 1e-9)) + 1)           # performance_indices' last 1 ms
    ST = np.zeros(runs, np.int64)
    F = np.empty((runs, rs.F_W))
    SETTLED = np.empty((runs, len(W)), np.int64)
    y_d = np.ascontiguousarray(rec.y_d, float)
    target = np.ascontiguousarray(rec.target, float)
    with np.errstate(all="ignore"):
        rs.figures(YM, U, y_d, target, W, t_seek, has_seek, dt, float(scn.plant.current_limit), pitch,
                   rules.diverge_m, rules.settle_band * pitch, hold, rules.saturation_share, rules.growth_windows,
                   rules.growth_floor, rules.growth_factor, rules.growth_min_s, rules.offtrack, n_f, ST, F, SETTLED)
    verdict = np.full(runs, "pass", dtype=object)
    reason = np.full(runs, "", dtype=object)
    stable = np.ones(runs, bool)
    diverged_at = np.full(runs, math.nan)
    settle = F[:, rs.F_SETTLE].copy()
    pes_um = 3.0 * F[:, rs.F_PES_SIGMA] * 1e6                   # indices.pes_statistics: 3 sigma um, % track
    pes_pct = 300.0 * F[:, rs.F_PES_SIGMA] / pitch
    pes_n = np.where(F[:, rs.F_PES_N] >= 2, F[:, rs.F_PES_N], 0).astype(np.int64)
    pes_um[pes_n == 0] = math.nan
    pes_pct[pes_n == 0] = math.nan
    for j in np.flatnonzero(ST == rs.ST_DIVERGED):
        nv = int(F[j, rs.F_NVALID])
        verdict[j], stable[j], diverged_at[j], settle[j] = "fail", False, nv * dt, math.nan
        reason[j] = (f"diverged: |e| > {rules.diverge_m * 1e3:g} mm or non-finite at t = {nv * dt * 1e3:.2f} ms")
    for j in np.flatnonzero(ST == rs.ST_JUDGE):
        ym = YM[j]
        v = judge(e=ym - y_d, pes=target - ym, u=U[j], dt=dt, i_max=scn.plant.current_limit, pitch=pitch, windows=wins,
                  seek_starts=starts, diverged=False, n_valid=n, rules=rules)
        verdict[j], stable[j], reason[j] = v["verdict"], v["stable"], v["reason"]
        diverged_at[j] = v["diverged_at_s"]
        settle[j] = math.nan if v["settle_time_s"] is None else v["settle_time_s"]
        d = pes_statistics_of(scn, target - ym, v["settled"]) if v["stable"] else {}
        pes_um[j], pes_pct[j] = d.get("three_sigma_um", math.nan), d.get("three_sigma_pct_track", math.nan)
        pes_n[j] = d.get("samples", 0)
    met = np.where(stable, pes_pct < 10.0, False)
    for c in (pes_um, pes_pct):
        c[~stable] = math.nan
    pes_n[~stable] = 0
    cols = {"verdict": verdict, "stable": stable, "reason": reason, "diverged_at_s": diverged_at,
            "settle_time_s": settle, "pes_three_sigma_um": pes_um, "pes_three_sigma_pct_track": pes_pct,
            "pes_guideline_met": met, "pes_samples": pes_n}
    for k, c in zip(INDEX_KEYS, (rs.F_L2_E, rs.F_E_M, rs.F_E_F, rs.F_L2_U, rs.F_L2_DU, rs.F_C_U)):
        cols[k] = np.where(stable, F[:, c], math.nan)
    return cols


def batch_indices(rec: Record, unstable=None) -> dict:
    """Per-run indices (arrays over runs); NaN for unstable runs (``unstable``: a bool per
    run; default: the diverged ones)."""
    idx = performance_indices(rec.e, rec.u, rec.dt)
    bad = np.asarray(rec.diverged) if unstable is None else np.asarray(unstable)
    return {k: np.where(bad, np.nan, np.asarray(v, float)) for k, v in idx.items()}


def case_margins(scn: Scenario, setup, params: PlantParams, j: int) -> dict:
    """The margins of the loop that ran (law and command filter of ``setup``) on run j's plant."""
    from .design import Loop

    dp = DiscretePlant.from_params(params.select(j), scn.dt, scn.delay_fraction, scn.plant.input_delay_s)
    m = Loop(dp, setup.design.law, setup.sections).margins()
    req = setup.design.requirements
    return {"crossover_hz": m.crossover_hz, "gain_margin_db": m.gain_margin_db,
            "lower_gain_margin_db": m.lower_gain_margin_db, "phase_margin_deg": m.phase_margin_deg,
            "sensitivity_peak_db": m.sensitivity_peak_db, "closed_loop_stable": m.closed_loop_stable,
            "max_pole_radius": m.max_pole_radius, "meets_requirements": not m.failures(req),
            "failures": m.failures(req), "slack": _slack(m, req)}


def _slack(m, req) -> float:
    """How far inside the requirements (the smallest normalised slack; < 0 outside)."""
    if not m.closed_loop_stable:
        return -math.inf
    vals = [(m.gain_margin_db - req.gain_margin_db) / req.gain_margin_db,
            (m.phase_margin_deg - req.phase_margin_deg) / req.phase_margin_deg,
            (req.sensitivity_peak_db - m.sensitivity_peak_db) / req.sensitivity_peak_db]
    if math.isfinite(m.lower_gain_margin_db):
        vals.append((-m.lower_gain_margin_db - req.gain_margin_db) / req.gain_margin_db)
    vals = [v for v in vals if not math.isnan(v)]
    return float(min(vals)) if vals else -math.inf


def worst_cases(per_run: list[dict]) -> dict:
    """The worst run overall (a failed verdict first, then the least margin slack, then
    the largest PES) and the worst by each figure."""
    if not per_run:
        return {}

    def num(v, bad):
        return bad if v is None or (isinstance(v, float) and math.isnan(v)) else v

    def rank(r):
        m = r.get("margins") or {}
        return (r["verdict"] == "pass", num(m.get("slack"), math.inf),
                -num((r.get("pes") or {}).get("three_sigma_pct_track"), math.inf))
    out = {"overall": min(per_run, key=rank)["run"]}
    by = {
        "gain_margin_db": lambda r: num((r.get("margins") or {}).get("gain_margin_db"), math.inf),
        "phase_margin_deg": lambda r: num((r.get("margins") or {}).get("phase_margin_deg"), math.inf),
        "sensitivity_peak_db": lambda r: -num((r.get("margins") or {}).get("sensitivity_peak_db"), -math.inf),
        "pes_three_sigma_pct": lambda r: -num((r.get("pes") or {}).get("three_sigma_pct_track"), -math.inf),
        "settle_time_s": lambda r: -num(r.get("settle_time_s"), math.inf if r["verdict"] != "pass" else -math.inf),
    }
    for k, f in by.items():
        if k in ("gain_margin_db", "phase_margin_deg", "sensitivity_peak_db") \
                and not any(r.get("margins") for r in per_run):
            continue
        out[k] = min(per_run, key=f)["run"]
    return out


#: the margins' columns of the per-run table (:func:`case_margins`'s keys)
MARGIN_COLUMNS = ("crossover_hz", "gain_margin_db", "lower_gain_margin_db", "phase_margin_deg",
                  "sensitivity_peak_db", "closed_loop_stable", "max_pole_radius", "meets_requirements",
                  "failures", "slack")
#: the PES columns (null for an unstable run) and the JSON keys they come from
PES_COLUMNS = {"pes_three_sigma_um": "three_sigma_um", "pes_three_sigma_pct_track": "three_sigma_pct_track",
               "pes_guideline_met": "guideline_met", "pes_samples": "samples"}
INDEX_KEYS = ("L2_e", "e_M", "e_F", "L2_u", "L2_du", "c_u")


def params_columns(params: PlantParams, nominal: PlantParams | None = None) -> dict:
    """The plant of every run as columns: per section b ``alpha0_b``, ``alpha1_b``, ``n0_b``,
    ``n1_b`` (the exact values stepped: ``PlantParams`` of a row rebuilds the plant) and, for
    a section with a frequency, ``freq_hz_b = sqrt(alpha0_b) / 2 pi`` and
    ``zeta_b = alpha1_b / (2 sqrt(alpha0_b))``; ``coulomb_a`` the friction level."""
    n = params.n_runs
    col = lambda v: np.broadcast_to(np.asarray(v, float), (n,)).copy()  # noqa: E731
    out = {}
    for b in range(len(params.alpha0)):
        a0, a1 = col(params.alpha0[b]), col(params.alpha1[b])
        out[f"alpha0_{b}"], out[f"alpha1_{b}"] = a0, a1
        out[f"n0_{b}"], out[f"n1_{b}"] = col(params.n0[b]), col(params.n1[b])
        if np.all(a0 > 0):
            out[f"freq_hz_{b}"] = np.sqrt(a0) / (2 * math.pi)
            out[f"zeta_{b}"] = a1 / (2.0 * np.sqrt(a0))
    out["coulomb_a"] = col(params.coulomb)
    return out


def row_params(scn: Scenario, table: dict, j: int) -> PlantParams:
    """Row ``j``'s plant (:func:`params_columns`) as a single plant of floats: with the row's
    seed, ``run_closed_loop(scn, c, params=row_params(...), seed=table["seed"][j])`` is that
    run again (``simulate``'s code path)."""
    nom = PlantParams.nominal(scn.plant)
    nb = len(nom.alpha0)
    col = lambda k: float(table[k][j])  # noqa: E731
    return replace(nom, alpha0=[col(f"alpha0_{b}") for b in range(nb)], alpha1=[col(f"alpha1_{b}") for b in range(nb)],
                   n0=[col(f"n0_{b}") for b in range(nb)], n1=[col(f"n1_{b}") for b in range(nb)],
                   coulomb=col("coulomb_a"))


def run_table(scn: Scenario, rec: Record, params: PlantParams | None = None, *, first_run: int = 0,
              seeds=None, setup=None, names=None) -> dict:
    """The per-run table of a batch (runs ``first_run ..``): columns as numpy arrays, one
    row per run: ``run``, ``seed``, ``case`` (a cases file), the plant (:func:`params_columns`),
    ``verdict``, ``stable``, ``reason``, ``diverged_at_s``, ``settle_time_s`` (NaN: none), the
    settled PES (:data:`PES_COLUMNS`, NaN / False / 0 for an unstable run: null in Parquet),
    the indices (NaN for an unstable run) and, with ``setup``, the margins of each run's
    plant (:data:`MARGIN_COLUMNS`, ``failures`` joined by "; "). Every figure of a row
    depends on that run alone (the reductions run along each run's own samples:
    rt_controller.indices), so a row is the same bit for bit whichever batch it ran in."""
    fig = batch_figures(scn, rec)
    n = len(fig["verdict"])
    t = {"run": np.arange(first_run, first_run + n, dtype=np.int64)}
    if seeds is not None:
        t["seed"] = np.asarray(seeds, np.int64)
    if names is not None:
        t["case"] = np.array(list(names), dtype=object)
    if params is not None:
        t.update(params_columns(params))
    t.update(fig)
    if setup is not None and params is not None:
        ms = [case_margins(scn, setup, params, j) for j in range(n)]
        for k in MARGIN_COLUMNS:
            vals = [("; ".join(m[k]) if k == "failures" else m[k]) for m in ms]
            t[k] = np.array(vals, dtype=object if k == "failures" else None)
    return t


def concat_tables(tables: list[dict]) -> dict:
    """Batches' tables as one, rows in run order; every run exactly once (else ValueError)."""
    if not tables:
        return {}
    tables = sorted(tables, key=lambda t: int(t["run"][0]) if len(t["run"]) else -1)
    out = {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}
    runs = out["run"]
    if not np.array_equal(runs, np.arange(len(runs))):
        seen, counts = np.unique(runs, return_counts=True)
        raise ValueError(f"the batches' runs are not 0 .. {len(runs) - 1} once each "
                         f"(duplicated: {seen[counts > 1][:5].tolist()}, {len(runs)} rows)")
    return out


def _row(table: dict, j: int, margins: bool) -> dict:
    g = lambda k: table[k][j].item() if hasattr(table[k][j], "item") else table[k][j]  # noqa: E731
    row = {"run": g("run"), "verdict": g("verdict"), "stable": g("stable"), "reason": g("reason"),
           "diverged_at_s": g("diverged_at_s"), "settle_time_s": g("settle_time_s")}
    if "case" in table:
        row["case"] = g("case")
    row["pes"] = {k: g(c) for c, k in PES_COLUMNS.items()} if row["stable"] else None
    if margins:
        m = {k: g(k) for k in MARGIN_COLUMNS}
        m["failures"] = [f for f in m["failures"].split("; ") if f]
        row["margins"] = m
    return row


def summary_from_table(scn: Scenario, table: dict, *, controller: str, design=None,
                       model: Perturbation | None = None) -> dict:
    """The ``robust --json`` document (docs/cli.md) computed from the per-run table
    (:func:`run_table`): counts, fail reasons, the per-run rows, the worst case, the
    indices' percentiles over the stable runs."""
    n = len(table["run"])
    stable, verdict = table["stable"], table["verdict"]
    passed = verdict == "pass"
    reasons: dict = {}
    for j in np.flatnonzero(~passed):
        key = table["reason"][j].split(":")[0]
        reasons[key] = reasons.get(key, 0) + 1
    pct = {}
    for k in INDEX_KEYS:
        v = table[k]
        good = v[np.isfinite(v)]
        pct[k] = ({f"p{q}": float(np.percentile(good, q)) for q in (5, 50, 95)} | {"max": float(good.max())}
                  if good.size else {f"p{q}": math.nan for q in (5, 50, 95)} | {"max": math.nan})
    margins = "slack" in table
    per_run = [_row(table, j, margins) for j in range(n)]
    return {"controller": controller, "scenario": scn.name, "plant": scn.plant.name, "runs": n,
            "passed_runs": int(passed.sum()), "fail_reasons": reasons, "per_run": per_run,
            "worst": worst_cases(per_run), "design": design,
            "fraction_stable": float(stable.mean()) if n else math.nan, "stable_runs": int(stable.sum()),
            "perturbation": (model or load_perturbation(DEFAULT_PERTURBATION)).as_dict(),
            "margins_per_run": bool(margins), "indices": pct,
            "units": {"L2_e": "m", "e_M": "m", "e_F": "m", "L2_u": "A", "L2_du": "A", "c_u": "1",
                      "pes": "um and % of the track pitch over the settled samples", "settle_time_s": "s"}}


def margins_wanted(n: int, margins: bool | None) -> bool:
    """Margins per run: always (True), never (False), or (None) up to :data:`MARGINS_MAX_RUNS`."""
    return margins if margins is not None else n <= MARGINS_MAX_RUNS


def robust_summary(scn: Scenario, rec: Record, n: int, *, model: Perturbation | None = None, setup=None,
                   params: PlantParams | None = None, margins: bool | None = None) -> dict:
    """The ``robust --json`` document of one batch (``rec``): :func:`summary_from_table` of
    its :func:`run_table`, with the margins of each run's plant (``margins``: always /
    never; None: up to :data:`MARGINS_MAX_RUNS` runs)."""
    do_margins = setup is not None and params is not None and margins_wanted(n, margins)
    names = [c[0] for c in model.cases] if model is not None and model.cases else None
    table = run_table(scn, rec, params, seeds=run_seeds(scn, rec.y_m.shape[1]), names=names,
                      setup=setup if do_margins else None)
    return summary_from_table(scn, table, controller=rec.meta["controller"], design=rec.meta.get("design"),
                              model=model)
