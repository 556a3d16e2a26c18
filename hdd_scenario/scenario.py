"""Scenarios as data: TOML files under ``hdd_scenario/scenarios/``.

A scenario names its plant, trajectory, disturbances, duration, sample rate, command
delay and seed. ``load_scenario`` validates the file (errors name file, key, reason)
and returns a :class:`Scenario` that builds the plant spec, the disturbance and the
trajectory for a given sample rate.

Scenarios are written relative to the plant they run on (``--plant`` may name any):

* seeks and holds in tracks (the plant's track pitch); the seek time, when not given, is
  the shortest minimum-jerk seek within ``margin`` of the plant's current limit (with a
  pivot spring, K x the seek length is counted against it);
* force steps as ``amplitude_fraction`` of the plant's current limit (or ``amplitude_a``);
* Coulomb friction: the plant file's own (default), ``coulomb_scale`` x it,
  ``coulomb_fraction`` of the current limit, or ``coulomb`` in A;
* the duration as ``duration_revs`` revolutions of the plant's spindle (or ``duration_s``);
  ``pes_skip_revs`` likewise;
* the rate: ``rate_hz`` (0: the plant's spindle x servo sectors), within 5 kHz .. 100 kHz.

The shipped scenarios keep the numbers they had on idcarc_drive (1.409 A limit, 3623 rpm):
a fraction 3.5486160397445e-4 is the 0.5 mA of Set 2 there exactly (docs/decisions.md D19).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

from hdd_core.config import Table, load_toml
from hdd_core.errors import UserError, where
from hdd_core.limits import MAX_DURATION_S, RATE_RANGE_HZ, Range
from rt_plant.disturbance import Disturbance, ForceEvent
from rt_plant.spec import MAX_CURRENT_A, MAX_STROKE_M, PlantSpec, load_plant

from .trajectory import Hold, SmartSeek, Workload, shortest_duration

SCENARIO_DIR = Path(__file__).parent / "scenarios"
PAPER_SCENARIOS = ("set1", "set2", "set3", "runout", "large-disturbance")

#: The physical range of every number of a scenario file (issue 23), checked where the key
#: is read; relations (a seek within the actuator's stroke, a force step within the run, ...)
#: are checked by :func:`parse_scenario`.
RANGES = {
    "rate_hz": Range(RATE_RANGE_HZ[0], RATE_RANGE_HZ[1], "Hz", "the servo rate; 0 the plant's", zero=True),
    "duration_s": Range(0.0, MAX_DURATION_S, "s"),
    "duration_revs": Range(0.0, 1e6, "revolutions", lo_open=True),
    "delay_fraction": Range(0.0, 1.0, "", "a fraction of the period", hi_open=True),
    "seed": Range(0, 2**32 - 1, "", "a noise seed", integer=True),
    "pes_skip_revs": Range(0, 1_000_000, "revolutions", integer=True),
    "plant_changes.gain_scale": Range(0.01, 100.0, "", "a factor on the plant's gain"),
    "plant_changes.coulomb": Range(0.0, MAX_CURRENT_A, "A"),
    "plant_changes.coulomb_scale": Range(0.0, 1e6, "", "a factor on the plant file's Coulomb friction"),
    "plant_changes.coulomb_fraction": Range(0.0, 1.0, "", "a fraction of the current limit"),
    "trajectory.tracks": Range(0.0, 1e7, "tracks", signed=True),
    "trajectory.seek_time_s": Range(1e-5, 10.0, "s", "0: the shortest the current allows", zero=True),
    "trajectory.margin": Range(0.0, 1.0, "", "a fraction of the current limit", lo_open=True),
    "trajectory.start_s": Range(0.0, MAX_DURATION_S, "s"),
    "trajectory.n_seeks": Range(1, 100_000, "", integer=True),
    "trajectory.max_tracks": Range(1, 10_000_000, "tracks", integer=True),
    "trajectory.dwell_s": Range(0.0, 60.0, "s"),
    "disturbance.force[].t_on_s": Range(0.0, MAX_DURATION_S, "s"),
    "disturbance.force[].t_off_s": Range(0.0, MAX_DURATION_S, "s"),
    "disturbance.force[].amplitude_a": Range(0.0, MAX_CURRENT_A, "A", signed=True),
    "disturbance.force[].amplitude_fraction": Range(0.0, 1.0, "", "a fraction of the current limit", signed=True),
}


def scenario_names() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


@dataclass(frozen=True)
class Scenario:
    name: str
    path: str
    description: str
    plant: PlantSpec
    rate_hz: float
    duration_s: float
    delay_fraction: float
    seed: int
    trajectory_kind: str
    trajectory_table: dict
    disturbance: Disturbance
    pes_skip_revs: int = 0
    #: the plant file as loaded, before [plant_changes] (Set 3's gain, friction): what the
    #: controllers are designed for (a designer does not know the plant's variation)
    nominal_plant: PlantSpec | None = None
    #: where ``delay_fraction`` came from: "" the file's number, "given" an override, or the rig
    #: timing measured on this machine (``delay_fraction = "rig"``: hdd_core.rigtiming)
    delay_source: str = ""

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def n_steps(self) -> int:
        return int(round(self.duration_s * self.rate_hz))

    def trajectory(self):
        """A fresh trajectory object for this scenario (seek, hold or workload)."""
        t = self.trajectory_table
        spec, d = self.nominal_plant, self.nominal_plant.design
        pitch = spec.track_pitch_m
        if self.trajectory_kind == "hold":
            return Hold(t.get("tracks", 0) * pitch, self.duration_s)
        if self.trajectory_kind == "seek":
            dist = t["tracks"] * pitch
            t_f = t.get("seek_time_s", 0.0) or _shortest(dist, d, spec, t.get("margin", 0.8), self.path)
            return SmartSeek(dist, t_f, start_s=t.get("start_s", 0.0))
        # a pivot spring: keep the head within +/- max_tracks of its rest, K max_tracks pitch held
        reach = t["max_tracks"] * pitch
        _shortest(reach, d, spec, t.get("margin", 0.8), self.path)          # the budget check, one line
        return Workload(self.seed, t["n_seeks"], t["max_tracks"], t["dwell_s"], pitch, d.J, d.B,
                        spec.current_limit, margin=t.get("margin", 0.8), A_f=d.K * reach,
                        track_range=(-t["max_tracks"], t["max_tracks"]) if d.K else None)

    def with_plant(self, plant: PlantSpec, nominal: bool = True) -> "Scenario":
        """This scenario on ``plant`` (``nominal``: the controllers are designed for it too)."""
        return replace(self, plant=plant, nominal_plant=plant if nominal else self.nominal_plant)


def _shortest(dist: float, d, spec, margin: float, where: str) -> float:
    """The shortest seek of ``dist`` within ``margin`` of the current limit; with a pivot
    spring the current K |dist| that holds the head at the end is counted against it."""
    hold = d.K * abs(dist)
    if hold >= margin * spec.current_limit:
        raise UserError(f"{where}: a seek of {abs(dist) / spec.track_pitch_m:g} tracks on {spec.name}: holding the head "
                        f"against the pivot spring takes K x {abs(dist):g} m = {hold:g} A, beyond {margin:g} x the "
                        f"current limit {spec.current_limit:g} A; seek fewer tracks")
    return shortest_duration(dist, d.J, d.B, spec.current_limit, margin, A_f=hold)


def resolve_scenario_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or "/" in name_or_path:
        return p
    cand = SCENARIO_DIR / f"{name_or_path}.toml"
    if not os.path.exists(cand):          # os.path: False for a name too long, not OSError
        raise UserError(f"scenario {name_or_path!r}: no such file or shipped scenario "
                        f"(shipped: {', '.join(scenario_names())})")
    return cand


def load_scenario(name_or_path: str, *, plant: str | None = None, rate_hz: float | None = None,
                  duration_s: float | None = None, delay_fraction: float | None = None) -> Scenario:
    """The scenario, with ``plant``, ``rate_hz``, ``duration_s`` and ``delay_fraction`` (a
    fraction of the period, e.g. the rig's measured delay) overriding the file's."""
    path = resolve_scenario_path(name_or_path)
    t = load_toml(path)
    return t.parsed(parse_scenario, plant=plant, rate_hz=rate_hz, duration_s=duration_s, delay_fraction=delay_fraction,
                    ranges=RANGES,
                    known=("plant", "rate_hz", "duration_s", "duration_revs", "delay_fraction"))   # unknown keys refused (overridden ones are known)


def parse_scenario(t: Table, *, plant=None, rate_hz=None, duration_s=None, delay_fraction=None) -> Scenario:
    spec = nominal = load_plant(plant or t.str("plant"))
    i_max = spec.current_limit
    ch = t.table("plant_changes", {})
    gain_scale = ch.float("gain_scale", 1.0, positive=True)
    if gain_scale != 1.0:
        spec = spec.with_gain(gain_scale)
    given = [k for k in ("coulomb", "coulomb_scale", "coulomb_fraction") if ch.has(k)]
    if len(given) > 1:
        raise ch.error(given[1], f"give one of coulomb (A), coulomb_scale (x the plant file's) or "
                                 f"coulomb_fraction (x the current limit), not {' and '.join(given)}")
    coulomb = None
    if ch.has("coulomb"):
        coulomb = ch.float("coulomb", nonnegative=True)
    if ch.has("coulomb_scale"):
        coulomb = spec.friction.coulomb * ch.float("coulomb_scale", nonnegative=True)
    if ch.has("coulomb_fraction"):
        coulomb = i_max * ch.float("coulomb_fraction", nonnegative=True, max=1.0)
    if coulomb is not None:
        if coulomb >= i_max:
            raise ch.error(given[0], f"a Coulomb friction of {coulomb:g} A: at or beyond the current limit {i_max:g} A "
                                     f"of {spec.name} (the head could never move)")
        spec = replace(spec, friction=replace(spec.friction, coulomb=coulomb))
    lo, hi = RATE_RANGE_HZ
    if rate_hz:
        rate, src = float(rate_hz), "--rate"
    elif t.float("rate_hz", 0.0, nonnegative=True, ranged=False):
        rate, src = t.float("rate_hz", ranged=False), f"{t.path}: key 'rate_hz'"
    else:
        rate, src = spec.default_rate_hz, (f"{spec.path}: the plant's default rate (spindle_rpm x servo_sectors "
                                           "/ 60); give --rate")
    if not lo <= rate <= hi:
        raise UserError(f"{src}: rate {rate:g} Hz: the servo rate must be within {lo / 1e3:g} kHz .. "
                        f"{hi / 1e3:g} kHz")
    delay_source = ""
    if delay_fraction is not None:
        delay, delay_source = float(delay_fraction), "given"
        if not 0.0 <= delay < 1.0:
            raise UserError(f"delay fraction {delay:g}: must be within [0, 1) (a fraction of the period)")
    elif t.has("delay_fraction") and t.raw("delay_fraction") == "rig":      # this machine's, measured
        from hdd_core import rigtiming
        delay, doc = rigtiming.delay_fraction(rate, f"{t.path}: key 'delay_fraction'")
        delay_source = (f"rig: {doc['delay_us']:.1f} us measured on this machine"
                        + (f" {doc['measured']}" if doc.get("measured") else "")
                        + (f" ({doc['source']})" if doc.get("source") else ""))
    else:
        delay = t.float("delay_fraction", 0.0, min=0.0)

    tr = t.table("trajectory")
    kind = tr.str("kind", choices=("seek", "hold", "workload"))
    tt: dict = {}
    if kind in ("seek", "hold"):
        tt["tracks"] = tr.float("tracks", 0.0)
        _within_stroke(tr, "tracks", tt["tracks"], spec)
    if kind == "seek":
        if tt["tracks"] == 0:
            raise tr.error("tracks", "a seek needs a non-zero number of tracks")
        tt["seek_time_s"] = tr.float("seek_time_s", 0.0, nonnegative=True)
        tt["margin"] = tr.float("margin", 0.8, positive=True, max=1.0)
        tt["start_s"] = tr.float("start_s", 0.0, nonnegative=True)
    if kind == "workload":
        tt["n_seeks"] = tr.int("n_seeks", min=1)
        tt["max_tracks"] = tr.int("max_tracks", min=1)
        _within_stroke(tr, "max_tracks", tt["max_tracks"], spec)
        tt["dwell_s"] = tr.float("dwell_s", nonnegative=True)
        tt["margin"] = tr.float("margin", 0.8, positive=True, max=1.0)

    d = t.table("disturbance", {})
    events = []
    for ev in (d.tables("force") if d.has("force") and d.raw("force") else []):
        if ev.has("amplitude_a") == ev.has("amplitude_fraction"):
            raise ev.error("amplitude_fraction", "give one of amplitude_fraction (x the plant's current limit) "
                                                 "or amplitude_a (A)")
        amp = ev.float("amplitude_a") if ev.has("amplitude_a") else i_max * ev.float("amplitude_fraction", min=-1.0,
                                                                                     max=1.0)
        if abs(amp) > i_max:
            raise ev.error("amplitude_a", f"{amp:g} A: beyond the current limit {i_max:g} A of {spec.name} (no "
                                          "command could hold against it; amplitude_fraction is relative to it)")
        t_on = ev.float("t_on_s", nonnegative=True)
        t_off = ev.float("t_off_s", math.inf) if ev.has("t_off_s") else math.inf
        if not t_off > t_on:
            raise ev.error("t_off_s", f"{t_off:g} s: the step ends before it starts (t_on_s = {t_on:g} s)")
        events.append(ForceEvent(t_on=t_on, amplitude_a=amp, t_off=t_off))
    dist = Disturbance.from_runout(spec.runout, rro=d.bool("rro", False), nrro=d.bool("nrro", False),
                                   noise=d.bool("sensor_noise", True), force=tuple(events),
                                   force_noise=d.bool("force_noise", False))
    scn = Scenario(
        name=t.str("name", t.path.stem), path=str(t.path), description=t.str("description", ""),
        plant=spec, rate_hz=float(rate), duration_s=0.0, delay_fraction=delay,
        seed=t.int("seed", 0, min=0), trajectory_kind=kind, trajectory_table=tt,
        disturbance=dist, pes_skip_revs=t.int("pes_skip_revs", 0, min=0), nominal_plant=nominal,
        delay_source=delay_source)
    if t.has("duration_s") and t.has("duration_revs"):
        raise t.error("duration_revs", "give either duration_s or duration_revs, not both")
    if duration_s:
        dur = duration_s
    elif t.has("duration_revs"):
        dur = t.float("duration_revs", positive=True, max=1e6) / spec.spindle_hz
        if dur > MAX_DURATION_S:
            raise t.error("duration_revs", f"{dur:g} s of revolutions: at most {MAX_DURATION_S:g} s")
    else:
        dur = t.float("duration_s", nonnegative=True, max=MAX_DURATION_S)
    if dur == 0.0:
        if kind != "workload":
            raise t.error("duration_s", "must be > 0 (0 means 'the workload's own length', workloads only)")
        dur = scn.trajectory().duration_s
    if not duration_s:                  # the file's own length: what it schedules must lie within it
        dkey = "duration_revs" if t.has("duration_revs") else "duration_s"
        for i, ev in enumerate(events):
            if ev.t_on >= dur:
                raise where(t.path, f"disturbance.force[{i}].t_on_s",
                            f"{ev.t_on:g} s: at or after the run's end ({dkey}: {dur:g} s); the step would never act")
        if kind == "seek" and tt["start_s"] >= dur:
            raise tr.error("start_s", f"{tt['start_s']:g} s: at or after the run's end ({dkey}: {dur:g} s)")
        if kind == "hold" and scn.pes_skip_revs / spec.spindle_hz >= dur:
            raise t.error("pes_skip_revs", f"{scn.pes_skip_revs} revolutions ({scn.pes_skip_revs / spec.spindle_hz:g} s):"
                                           f" the whole run ({dkey}: {dur:g} s); no sample would be judged")
    return replace(scn, duration_s=float(dur))


def _within_stroke(t: Table, key: str, tracks: float, spec: PlantSpec) -> None:
    """A seek (or a workload's reach) within the actuator's stroke on ``spec``."""
    reach = abs(tracks) * spec.track_pitch_m
    if reach > MAX_STROKE_M:
        raise t.error(key, f"{tracks:g} tracks of {spec.track_pitch_m:g} m = {reach:g} m: beyond the stroke of any "
                           f"HDD actuator ({MAX_STROKE_M * 1e3:g} mm)")


__all__ = ["Scenario", "load_scenario", "scenario_names", "PAPER_SCENARIOS"]
