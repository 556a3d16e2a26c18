"""The controller protocol: what a law is to the rig, built-in or the user's (docs/controllers.md).

A law is a class; the rig makes one object per run with a :class:`LawSetup` and steps it:

    class MyLaw:
        def __init__(self, setup): ...                  # setup.dt [s], setup.design.J/B/K/current_limit,
                                                        # setup.reference(k) -> (y_d, v_d, a_d) [m, m/s, m/s^2]
        def step(self, y_m: float, k: int) -> float: ...   # measured position of sample k [m] -> command [A]

Optional: ``reset()`` (back to the state of a fresh object), ``telemetry() -> {name: float}``
(read after the command of a sample went out), ``linear() -> (num, den)`` (its track-following
part, u = -C(z) y_m, C = num(z^-1) / den(z^-1): the design layer's margins on the discretised
plant with delay), ``step_batch(y_m, k) -> u`` on arrays of runs (``robust``; built with
``LawSetup.n_runs``).

This module is below both processes (hdd_core): it names the protocol, loads a law given as
``FILE.py:Class`` or ``package.module:Class`` (a mistake: one line, :class:`UserError`, exit 2)
and wraps the user's object (:class:`UserLaw`) so the rig's loops see one interface: the
command clamped to the amplifier limit (counted), and a law that raises or returns a
non-finite command ends the run with :class:`LawFailed` (one line naming the law and the
sample; the rig stops the run in order, exit 3). It imports nothing of rt_controller or rt_plant.
"""
from __future__ import annotations

import importlib
import importlib.util
import inspect
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .errors import UserError

MODE_SEEK, MODE_FOLLOW = 1, 3          # the command frame's mode values (rt_controller.arc's)


@dataclass(frozen=True)
class DesignModel:
    """The plant's simple model (the plant file's [design]) and the amplifier limit."""

    J: float                 # A s^2/m: current per acceleration
    B: float                 # A s/m: current per velocity
    K: float                 # A/m: the pivot spring's current per displacement (0: a rigid body)
    current_limit: float     # A
    A_f: float = 0.0         # A: Coulomb friction of the model


@dataclass
class LawSetup:
    """What a law is built with (docs/controllers.md)."""

    dt: float                                # the sample period [s]
    design: DesignModel
    reference: Callable                      # k -> (y_d [m], v_d [m/s], a_d [m/s^2]) at t = k dt
    target: Callable                         # k -> the target track's position [m]
    rate_hz: float
    delay_fraction: float                    # the command acts tau T after its sample
    track_pitch_m: float
    n_steps: int                             # samples of the run
    seek_end_s: float                        # when the reference comes to rest (0: a hold)
    scenario: str = ""
    plant: object = None                     # the nominal plant (rt_plant.spec.PlantSpec), for the design layer
    n_runs: int | None = None                # a batch (step_batch on arrays of n_runs), else None
    extra: dict = field(default_factory=dict)


class LawFailed(Exception):
    """A law raised or returned a non-finite command: the run ends (exit 3), one line."""


# ----------------------------------------------------------------------------- loading a user's law
def is_user_law(name: str) -> bool:
    """``FILE.py:Class`` or ``package.module:Class`` (a built-in law's name has no colon)."""
    return isinstance(name, str) and ":" in name


def canonical(name: str) -> str:
    """The spelling a child process can load from any directory (FILE made absolute)."""
    if not is_user_law(name):
        return name
    mod, _, cls = name.rpartition(":")
    if mod.endswith(".py") or "/" in mod:
        return f"{Path(mod).resolve()}:{cls}"
    return name


def import_root(name: str) -> str | None:
    """For ``package.module:Class``, already loaded: the directory it was imported from (the
    ``sys.path`` entry), so that a child process finds it too; else None."""
    if not is_user_law(name):
        return None
    mod_name = name.rpartition(":")[0]
    if mod_name.endswith(".py") or "/" in mod_name:
        return None
    module = sys.modules.get(mod_name)
    f = getattr(module, "__file__", None)
    if not f:
        return None
    p = Path(f).resolve().parent
    if Path(f).name == "__init__.py":
        p = p.parent
    return str(p.parents[mod_name.count(".") - 1]) if mod_name.count(".") else str(p)


def load_law_class(name: str) -> type:
    """The class named by ``FILE.py:Class`` or ``package.module:Class``; checked for the
    protocol (a ``step(y_m, k)`` and an ``__init__(setup)``). Every mistake: one line."""
    what = f"--controller {name!r}"
    mod_name, _, cls_name = name.rpartition(":")
    if not mod_name or not cls_name.isidentifier():
        raise UserError(f"{what}: expected FILE.py:Class or package.module:Class (a built-in law's name has no ':')")
    if mod_name.endswith(".py") or "/" in mod_name:
        path = Path(mod_name)
        if not path.is_file():
            raise UserError(f"{what}: no such file {str(path)!r}")
        key = f"hdd_hil_user_law_{abs(hash(str(path.resolve())))}"
        module = sys.modules.get(key)
        if module is None:
            spec = importlib.util.spec_from_file_location(key, path)
            if spec is None or spec.loader is None:
                raise UserError(f"{what}: {str(path)!r} cannot be loaded as a Python module")
            module = importlib.util.module_from_spec(spec)
            try:
                spec.loader.exec_module(module)
            except SyntaxError as exc:
                raise UserError(f"{what}: {exc.filename}:{exc.lineno}: syntax error: {exc.msg}") from None
            except Exception as exc:       # the user's module failed to import: one line, where
                raise UserError(f"{what}: importing {str(path)!r} failed: {describe_exception(exc)}") from None
            sys.modules[key] = module
    else:
        try:
            module = importlib.import_module(mod_name)
        except ModuleNotFoundError as exc:
            raise UserError(f"{what}: no module {exc.name!r} (is the package on PYTHONPATH?)") from None
        except SyntaxError as exc:
            raise UserError(f"{what}: {exc.filename}:{exc.lineno}: syntax error: {exc.msg}") from None
        except Exception as exc:
            raise UserError(f"{what}: importing {mod_name!r} failed: {describe_exception(exc)}") from None
    cls = getattr(module, cls_name, None)
    if cls is None:
        names = sorted(n for n, v in vars(module).items() if inspect.isclass(v) and callable(getattr(v, "step", None))
                       and v.__module__ == module.__name__)
        raise UserError(f"{what}: {mod_name} has no class {cls_name!r}"
                        + (f" (classes with a step(): {', '.join(names)})" if names else ""))
    check_protocol(cls, what)
    return cls


def check_protocol(cls, what: str) -> None:
    """``cls(setup)`` and ``obj.step(y_m, k)`` must be callable as the protocol calls them."""
    if not inspect.isclass(cls):
        raise UserError(f"{what}: {cls!r} is not a class")
    step = getattr(cls, "step", None)
    if not callable(step):
        raise UserError(f"{what}: class {cls.__name__} has no step(self, y_m, k) method")
    try:
        inspect.signature(cls).bind(None)
    except TypeError:
        raise UserError(f"{what}: {cls.__name__}.__init__ must take one argument, the setup: "
                        f"__init__(self, setup) (has {inspect.signature(cls)})") from None
    except ValueError:
        pass                                # no signature to read (a builtin): tried when made
    try:
        inspect.signature(step).bind(None, 0.0, 0)
    except TypeError:
        raise UserError(f"{what}: {cls.__name__}.step must be step(self, y_m, k) (has "
                        f"{inspect.signature(step)})") from None
    except ValueError:
        pass


def describe_exception(exc: BaseException) -> str:
    """``Type: message (file:line)`` of the innermost frame of a user's exception."""
    tb = exc.__traceback__
    loc = ""
    while tb is not None:
        loc = f" ({tb.tb_frame.f_code.co_filename}:{tb.tb_lineno})"
        tb = tb.tb_next
    msg = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}" + (f": {msg}" if msg else "") + loc


def law_name(name: str) -> str:
    """The short name of a user's law in reports: its class (``pid_notch.py:PidNotch`` -> PidNotch)."""
    return name.rpartition(":")[2] if is_user_law(name) else name


# ----------------------------------------------------------------------------- the rig's view of a user's law
class UserLaw:
    """A user's law object as the rig's loops step it: ``step(y_m, k) -> u`` (the command
    clamped to +-current_limit, clamps counted; a raise or a non-finite command:
    :class:`LawFailed`), ``mode`` (seek while the reference moves), ``p`` (e = y_m - y_d),
    ``theta_hat`` (the first four telemetry values, or zeros), ``telemetry_names``."""

    def __init__(self, obj, name: str, setup: LawSetup):
        self.obj, self.name, self.setup = obj, name, setup
        self.i_max = float(setup.design.current_limit)
        self.clamps = 0
        self.n_runs = None
        self._k = -1
        self._y = 0.0
        self._step = obj.step
        self._seek_end_k = setup.seek_end_s / setup.dt
        tel = getattr(obj, "telemetry", None)
        self._telemetry = tel if callable(tel) else None
        self.telemetry_names: tuple = ()
        self._theta = [0.0, 0.0, 0.0, 0.0]
        if self._telemetry is not None:
            doc = self._read_telemetry(-1)
            self.telemetry_names = tuple(doc)[:4]

    def step(self, y, k):
        try:
            u = self._step(y, k)
            u = float(u)
        except Exception as exc:
            raise LawFailed(f"law {self.name} raised at sample {k}: {describe_exception(exc)}") from None
        if not math.isfinite(u):            # also NaN: not (u == u)
            raise LawFailed(f"law {self.name} returned a non-finite command ({u!r}) at sample {k}")
        self._k = k
        self._y = y
        i_max = self.i_max
        if u > i_max:
            self.clamps += 1
            return i_max
        if u < -i_max:
            self.clamps += 1
            return -i_max
        return u

    def step_mc(self, y, k):
        """``(u, mode, clamps)`` of sample k: what the command frame carries, in one call."""
        u = self.step(y, k)
        return u, (MODE_SEEK if k < self._seek_end_k else MODE_FOLLOW), self.clamps

    def reset(self) -> None:
        r = getattr(self.obj, "reset", None)
        if callable(r):
            r()
        self.clamps, self._k = 0, -1

    @property
    def mode(self) -> int:
        return MODE_SEEK if self._k < self._seek_end_k else MODE_FOLLOW

    @property
    def p(self) -> float:
        return self._y - self.setup.reference(self._k)[0] if self._k >= 0 else 0.0

    e = p

    @property
    def theta_hat(self):
        if self._telemetry is not None and self._k >= 0:
            doc = self._read_telemetry(self._k)
            th = self._theta
            for i, key in enumerate(self.telemetry_names):
                th[i] = doc.get(key, math.nan)
        return self._theta

    def _read_telemetry(self, k: int) -> dict:
        try:
            doc = self._telemetry()
            out = {str(key): float(v) for key, v in dict(doc).items()}
        except Exception as exc:
            raise LawFailed(f"law {self.name}: telemetry() after sample {k}: {describe_exception(exc)} "
                            "(expected a dict of names to floats)") from None
        return out


__all__ = ["DesignModel", "LawSetup", "LawFailed", "UserLaw", "is_user_law", "load_law_class", "check_protocol",
           "canonical", "import_root", "law_name", "describe_exception", "MODE_SEEK", "MODE_FOLLOW"]
