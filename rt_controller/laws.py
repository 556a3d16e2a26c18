"""The registry of laws: every name ``--controller`` accepts, built-in or the user's.

One entry per law, one interface (the protocol of :mod:`hdd_core.law`, docs/controllers.md):

* ``entry.setup(scn, gains, crossover_hz)`` -> :class:`rt_controller.gains.Setup`: the law's
  design for the scenario's nominal plant and its margins (the design layer's);
* ``entry.make(scn, trajectory, setup, n_runs, robust)`` -> the object the loops step
  (``step(y_m, k) -> u``, ``p``, ``mode``, ``clamps``, ``theta_hat``, ``name``, ``reset()``);
* ``entry.fused``: whether a batch of it runs in the fused compiled loop (rt_controller.fused);
  ``entry.batch``: whether it steps a batch of runs on arrays at all (robust, tolerance).

The four built-in laws (the paper's ARC, DCARC, IDCARC and the PTOS + MSC baseline) are
:class:`Builtin` entries: designed by rt_controller.design, made compiled
(:class:`rt_controller.kernels.CompiledLaw`, what the real-time node and ``simulate`` step),
a batch in the fused loop. A user's law (``FILE.py:Class``, ``package.module:Class``) is a
:class:`UserEntry`: its own class, wrapped by :class:`hdd_core.law.UserLaw`; its margins
from its ``linear()`` on the discretised plant with delay (else not judged, and said so).
Adding a built-in law: its module, and one :func:`register` line below.
"""
from __future__ import annotations

import math

import numpy as np

from hdd_core.errors import UserError
from hdd_core.law import (DesignModel, LawFailed, LawSetup, UserLaw, canonical, is_user_law, law_name,
                          load_law_class)

from .design import Design, Margins, evaluate, load_rules

REGISTRY: dict = {}


def register(entry) -> None:
    REGISTRY[entry.name] = entry


def names() -> tuple:
    """The built-in laws' names, in registration order."""
    return tuple(REGISTRY)


def choices_text() -> str:
    """For help strings and errors: the built-in names and the user's spelling."""
    return f"{', '.join(names())}, or your own FILE.py:Class / package.module:Class (docs/controllers.md)"


_USER: dict = {}


def resolve(name: str):
    """The entry of ``name``: a built-in law (case-insensitive) or a user's law; a mistake
    (an unknown name, a missing file or class, a wrong signature) is one line."""
    if not isinstance(name, str) or not name:
        raise UserError(f"--controller {name!r}: choose {choices_text()}")
    if is_user_law(name):
        key = canonical(name)
        if key not in _USER:
            _USER[key] = UserEntry(key, load_law_class(name))
        return _USER[key]
    entry = REGISTRY.get(name.lower())
    if entry is None:
        raise UserError(f"--controller {name!r}: choose {choices_text()}")
    return entry


def setup(controller: str, scn, gains=None, crossover_hz=None):
    """The setup (gains, command filter, the design and its margins) of any law ``--controller``
    names, for ``scn``: :class:`rt_controller.gains.Setup`."""
    return resolve(controller).setup(scn, gains, crossover_hz)


# ----------------------------------------------------------------------------- the built-in laws
class Builtin:
    """A law of this package: designed by rt_controller.design, compiled for one loop."""

    fused = True
    batch = True
    user = False

    def __init__(self, name: str, summary: str):
        self.name, self.summary = name, summary

    def setup(self, scn, gains=None, crossover_hz=None):
        from .gains import controller_setup
        return controller_setup(self.name, scn, gains, crossover_hz)

    def make(self, scn, trajectory, setup, n_runs=None, robust=None):
        from .kernels import compiled, reference_controller
        ref = reference_controller(self.name, scn, trajectory, n_runs=n_runs, robust=robust, setup=setup)
        return ref if n_runs is not None else compiled(ref)


register(Builtin("arc", "adaptive robust control, eq. (10) (the paper's ARC)"))
register(Builtin("dcarc", "ARC with the desired-trajectory regressor, eq. (13) (DCARC)"))
register(Builtin("idcarc", "DCARC with the PI estimator, eq. (21) (the paper's IDCARC)"))
register(Builtin("msc", "PTOS seek, switch, PI + lead track following (the mode-switching baseline)"))


# ----------------------------------------------------------------------------- a user's law
class TransferLaw:
    """A law's linear part as the design layer reads it (rt_controller.design.Law's
    interface): u = -C(z) y, C = num(z^-1) / den(z^-1)."""

    def __init__(self, num, den):
        self.num, self.den = np.asarray(num, float), np.asarray(den, float)

    def response(self, z, dt: float) -> np.ndarray:
        zi = 1.0 / np.asarray(z)
        return np.polyval(self.num[::-1], zi) / np.polyval(self.den[::-1], zi)

    def polynomials(self, dt: float):
        return self.num, self.den


def law_setup(scn, trajectory=None, n_runs: int | None = None) -> LawSetup:
    """The :class:`hdd_core.law.LawSetup` of ``scn``: the nominal plant's simple model (what the
    built-in laws are designed from), the amplifier limit, the reference of the trajectory."""
    traj = trajectory or scn.trajectory()
    d = scn.nominal_plant.design
    dt = scn.dt
    at, target_at = traj.at, traj.target_at
    return LawSetup(dt=dt, design=DesignModel(J=float(d.J), B=float(d.B), K=float(d.K or 0.0),
                                              current_limit=float(scn.plant.current_limit), A_f=float(d.A_f)),
                    reference=lambda k: at(k * dt), target=lambda k: target_at(k * dt), rate_hz=scn.rate_hz,
                    delay_fraction=scn.delay_fraction, track_pitch_m=scn.plant.track_pitch_m, n_steps=scn.n_steps,
                    seek_end_s=float(traj.end_s) if scn.trajectory_kind != "hold" else 0.0, scenario=scn.name,
                    plant=scn.nominal_plant, n_runs=n_runs)


class UserEntry:
    """A user's law class (``FILE.py:Class``, ``package.module:Class``)."""

    fused = False
    user = True

    def __init__(self, name: str, cls):
        self.name, self.cls = name, cls
        self.short = law_name(name)
        self.batch = callable(getattr(cls, "step_batch", None))
        self.summary = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else self.short

    def instance(self, setup: LawSetup):
        try:
            return self.cls(setup)
        except Exception as exc:
            from hdd_core.law import describe_exception
            raise LawFailed(f"law {self.short}: {self.short}(setup) raised: {describe_exception(exc)}") from None

    def setup(self, scn, gains=None, crossover_hz=None):
        from .gains import Setup
        if gains is not None:
            raise UserError(f"--gains is for the built-in laws ({', '.join(names())}); {self.short} takes its "
                            "gains from its own file")
        if crossover_hz is not None:
            raise UserError(f"--crossover is for the built-in laws; {self.short} chooses its own")
        obj = self.instance(law_setup(scn))
        return Setup(controller=self.name, gains=None, sections=(), design=self.design(scn, obj), lead_s=0.0)

    def design(self, scn, obj):
        """The margins of ``obj.linear()`` on the scenario's discretised plant with its delay
        (rt_controller.design.evaluate); without one, a design that is not judged."""
        lin = getattr(obj, "linear", None)
        spec = scn.nominal_plant
        if callable(lin):
            try:
                num, den = lin()
                num, den = np.asarray(num, float).ravel(), np.asarray(den, float).ravel()
            except Exception as exc:
                from hdd_core.law import describe_exception
                raise UserError(f"--controller {self.short}: linear() must return (num, den), the coefficients "
                                f"of C(z) in powers of z^-1 (u = -C y): {describe_exception(exc)}") from None
            if not (len(num) and len(den) and np.all(np.isfinite(num)) and np.all(np.isfinite(den))
                    and den[0] != 0.0):
                raise UserError(f"--controller {self.short}: linear() returned (num, den) with an empty, "
                                "non-finite or zero-leading den[0] polynomial")
            return evaluate(spec, self.short, scn.rate_hz, scn.delay_fraction, TransferLaw(num, den), (),
                            source=f"{self.short}.linear() on the discretised plant with delay")
        nan = math.nan
        m = Margins(crossover_hz=nan, crossovers_hz=[], gain_margin_db=nan, gain_margin_hz=nan,
                    lower_gain_margin_db=nan, phase_margin_deg=nan, phase_margin_hz=nan, sensitivity_peak_db=nan,
                    sensitivity_peak_hz=nan, closed_loop_stable=True, max_pole_radius=nan)
        return UnjudgedDesign(controller=self.short, plant=spec.name, rate_hz=scn.rate_hz,
                              delay_fraction=scn.delay_fraction, structure={}, law=None, sections=(), margins=m,
                              requirements=load_rules().req, loop=None,
                              source=f"not judged: {self.short} has no linear() (docs/controllers.md)")

    def make(self, scn, trajectory, setup, n_runs=None, robust=None):
        if robust:
            raise UserError(f"--robust is for the built-in laws; {self.short} has its own robust terms")
        if n_runs is not None:
            if not self.batch:
                raise UserError(f"{self.short} has no step_batch(): it runs one run at a time")
            return UserBatchLaw(self.instance(law_setup(scn, trajectory, n_runs)), self.short,
                                law_setup(scn, trajectory, n_runs))
        st = law_setup(scn, trajectory)
        return UserLaw(self.instance(st), self.short, st)


class UnjudgedDesign(Design):
    """A user's law without a linear part: its margins are not known, so not required."""

    judged = False

    @property
    def failures(self) -> list[str]:
        return []


class UserBatchLaw:
    """A user's law with ``step_batch(y_m, k) -> u`` on arrays of runs, as the batch loop steps it."""

    def __init__(self, obj, name: str, setup: LawSetup):
        self.obj, self.name, self.setup = obj, name, setup
        self.i_max = float(setup.design.current_limit)
        self.n_runs = setup.n_runs
        self.clamps = np.zeros(setup.n_runs, np.int64)
        self.p = np.zeros(setup.n_runs)
        self.mode = 0
        self.theta_hat = np.zeros((4, setup.n_runs))

    def step(self, y, k):
        try:
            u = np.asarray(self.obj.step_batch(y, k), float)
        except Exception as exc:
            from hdd_core.law import describe_exception
            raise LawFailed(f"law {self.name} raised at sample {k} (step_batch): {describe_exception(exc)}") from None
        if u.shape != np.shape(y):
            raise LawFailed(f"law {self.name}: step_batch at sample {k} returned shape {u.shape}, "
                            f"expected {np.shape(y)}")
        bad = ~np.isfinite(u)
        if bad.any():
            raise LawFailed(f"law {self.name} returned a non-finite command at sample {k} "
                            f"(run {int(np.flatnonzero(bad)[0])}, step_batch)")
        over = np.abs(u) > self.i_max
        self.clamps += over
        return np.clip(u, -self.i_max, self.i_max)


__all__ = ["REGISTRY", "register", "names", "resolve", "setup", "choices_text", "Builtin", "UserEntry", "law_setup",
           "TransferLaw"]
