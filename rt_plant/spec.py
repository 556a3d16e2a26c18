"""Plant description files: TOML -> a validated, typed :class:`PlantSpec`.

A plant file describes

* the linear part, in one of two forms

  - ``zpk``:   G(s) = k * prod(s - z_j) / prod(s - p_i), with ``k`` given or fixed by
    ``gain_rule = "match_rigid_body"`` (|G| equals 1/(J s^2 + B s) of ``[design]`` at
    ``match_freq_hz``);
  - ``modal``: G(s) = Kp * sum_i kappa_i / (s^2 + 2 zeta_i w_i s + w_i^2), where a mode
    with ``freq_hz = 0`` and ``zeta = 0`` is the rigid body 1/s^2 (the form of the HDD
    benchmark literature);

* the nonlinear terms (viscous and Coulomb friction, Dahl pivot hysteresis, amplifier
  current limit), all as current-equivalent forces at the plant input [A];
* the simple design model (J, B, A_f, d_n) with the projection bounds;
* the runout and noise defaults (RRO harmonics, NRRO shaping filters, sensor noise).

Both linear forms are turned into the same internal *block* form, a parallel sum of
second-order sections

    G(s) = sum_b (n1_b s + n0_b) / (s^2 + alpha1_b s + alpha0_b),

which is what :mod:`rt_plant.linear` discretises and steps. Every mistake in a file is a
:class:`hdd_hil.errors.UserError` naming the file, the key and the reason.
"""
from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from hdd_hil.config import Table, load_toml

PLANT_DIR = Path(__file__).parent / "plants"

_IN_UNITS = {"A": 1.0, "mA": 1e-3}
_OUT_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6}


@dataclass(frozen=True)
class Block:
    """One second-order section ``(n1 s + n0) / (s^2 + alpha1 s + alpha0)``.

    ``lam`` holds its two poles (rad/s). A rigid body ``1/(s (s + a))`` is the block
    with ``alpha0 = 0``, ``alpha1 = a``; a double integrator has ``alpha0 = alpha1 = 0``.
    """

    alpha0: float
    alpha1: float
    n0: float
    n1: float
    label: str = ""

    @property
    def lam(self) -> tuple[complex, complex]:
        disc = cmath.sqrt(self.alpha1 * self.alpha1 - 4.0 * self.alpha0)
        return ((-self.alpha1 + disc) / 2.0, (-self.alpha1 - disc) / 2.0)

    def response(self, s: np.ndarray) -> np.ndarray:
        return (self.n1 * s + self.n0) / (s * s + self.alpha1 * s + self.alpha0)


@dataclass(frozen=True)
class Friction:
    viscous: float = 0.0          # A/(m/s)
    coulomb: float = 0.0          # A
    stick_velocity: float = 1e-4  # m/s, Karnopp band


@dataclass(frozen=True)
class Hysteresis:
    model: str = "none"           # "dahl" or "none"
    f_c: float = 0.0              # A
    sigma: float = 0.0            # A/m


@dataclass(frozen=True)
class Design:
    """Simple model (2)-(3): theta = [J, B, A_f, d_n] and the bounds (4)."""

    J: float
    B: float
    A_f: float
    d_n: float
    theta_min: tuple[float, float, float, float]
    theta_max: tuple[float, float, float, float]

    @property
    def theta(self) -> tuple[float, float, float, float]:
        return (self.J, self.B, self.A_f, self.d_n)

    def response(self, s: np.ndarray) -> np.ndarray:
        """Rigid-body simple model 1/(J s^2 + B s)."""
        return 1.0 / (self.J * s * s + self.B * s)


@dataclass(frozen=True)
class Harmonic:
    harmonic: int
    amplitude_m: float
    phase_deg: float


@dataclass(frozen=True)
class NrroComponent:
    kind: str          # "lowpass" or "bandpass" (second-order shaping filter)
    freq_hz: float
    zeta: float
    sigma_m: float


@dataclass(frozen=True)
class Runout:
    """The plant's disturbance environment: runout and sensor noise (position, m) and the
    white force noise on the actuator input (current-equivalent, A, per-sample std)."""

    rro: tuple[Harmonic, ...] = ()
    nrro: tuple[NrroComponent, ...] = ()
    sensor_noise_m: float = 0.0
    force_noise_a: float = 0.0


@dataclass(frozen=True)
class PlantSpec:
    name: str
    path: str
    description: str
    blocks: tuple[Block, ...]
    track_pitch_m: float
    spindle_rpm: float
    servo_sectors: int
    friction: Friction
    hysteresis: Hysteresis
    current_limit: float
    design: Design
    runout: Runout
    form: str = "zpk"
    poles: tuple[complex, ...] = ()
    zeros: tuple[complex, ...] = ()
    gain: float = 1.0
    extras: dict = field(default_factory=dict, compare=False)

    @property
    def spindle_hz(self) -> float:
        return self.spindle_rpm / 60.0

    @property
    def default_rate_hz(self) -> float:
        """Servo sample rate = spindle frequency x servo sectors per revolution."""
        return self.spindle_hz * self.servo_sectors

    def response(self, f_hz) -> np.ndarray:
        """Continuous frequency response G(j 2 pi f) of the comprehensive linear part."""
        s = 2j * np.pi * np.asarray(f_hz, dtype=float)
        return sum(b.response(s) for b in self.blocks)

    def with_gain(self, scale: float) -> "PlantSpec":
        """The same plant with its linear gain multiplied by ``scale`` (Set 3)."""
        blocks = tuple(replace(b, n0=b.n0 * scale, n1=b.n1 * scale) for b in self.blocks)
        return replace(self, blocks=blocks, gain=self.gain * scale)


# ----------------------------------------------------------------------------- loading

def resolve_plant_path(name_or_path: str | Path) -> Path:
    """A path as given, or the name of a shipped plant (``idcarc_paper``)."""
    p = Path(name_or_path)
    if p.exists() or p.suffix == ".toml" or "/" in str(name_or_path):
        return p
    return PLANT_DIR / f"{name_or_path}.toml"


def load_plant(name_or_path: str | Path) -> PlantSpec:
    path = resolve_plant_path(name_or_path)
    t = load_toml(path)
    return t.parsed(parse_plant)          # parse, then refuse keys nothing asked for


def _complex_list(t: Table, key: str) -> list[complex]:
    raw = t.raw(key)
    if not isinstance(raw, list):
        raise t.error(key, "expected an array of [re, im] pairs (rad/s)")
    out = []
    for i, item in enumerate(raw):
        if (not isinstance(item, list) or len(item) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in item)):
            raise t.error(f"{key}[{i}]", f"expected [re, im] in rad/s, got {item!r}")
        re, im = float(item[0]), float(item[1])
        if not (math.isfinite(re) and math.isfinite(im)):
            raise t.error(f"{key}[{i}]", f"must be finite, got {item!r}")
        out.append(complex(re, im))
    return out


def _check_conjugates(t: Table, key: str, roots: list[complex]) -> None:
    pending = [r for r in roots if r.imag != 0.0]
    for r in list(pending):
        if r not in pending:
            continue
        pending.remove(r)
        mate = next((q for q in pending if q == r.conjugate()), None)
        if mate is None:
            raise t.error(key, f"complex root {r.real:g}{r.imag:+g}j has no conjugate partner "
                               f"(list both {r.real:g}{r.imag:+g}j and {r.real:g}{-r.imag:+g}j)")
        pending.remove(mate)


def _residue(p: complex, poles: list[complex], zeros: list[complex], k: float) -> complex:
    num = k
    for z in zeros:
        num *= (p - z)
    den = 1.0 + 0j
    skipped = False
    for q in poles:
        if q == p and not skipped:
            skipped = True
            continue
        den *= (p - q)
    return num / den


def zpk_to_blocks(poles: list[complex], zeros: list[complex], k: float) -> list[Block]:
    """Partial fractions of a strictly proper zpk model, paired into second-order blocks.

    Distinct poles use r_i = k prod(p_i - z) / prod_{j != i}(p_i - p_j). A double pole at
    the origin (a double integrator) gets r2 = lim s^2 G and r1 = d/ds (s^2 G) at 0.
    Complex pairs become (n1 s + n0)/(s^2 - 2 Re(p) s + |p|^2) with n1 = 2 Re(r),
    n0 = -2 Re(r conj(p)); real poles are paired in order of magnitude.
    """
    blocks: list[Block] = []
    complex_up = [p for p in poles if p.imag > 0]
    for p in complex_up:
        r = _residue(p, poles, zeros, k)
        n1 = 2.0 * r.real
        n0 = -2.0 * (r * p.conjugate()).real
        w = abs(p)
        blocks.append(Block(alpha0=w * w, alpha1=-2.0 * p.real, n0=float(n0), n1=float(n1),
                            label=f"mode {w / 2 / math.pi:.0f} Hz"))
    real = sorted((p.real for p in poles if p.imag == 0.0), key=abs)
    n_zero = sum(1 for p in real if p == 0.0)
    if n_zero == 2:
        others = [complex(p) for p in poles if p != 0]
        g0 = k
        for z in zeros:
            g0 *= (0.0 - z)
        for q in others:
            g0 /= (0.0 - q)
        dlog = sum(1.0 / (0.0 - z) for z in zeros) - sum(1.0 / (0.0 - q) for q in others)
        r2, r1 = g0, g0 * dlog
        blocks.insert(0, Block(alpha0=0.0, alpha1=0.0, n0=float(r2.real), n1=float(r1.real), label="rigid body"))
        real = [p for p in real if p != 0.0]
    for a, b in zip(real[0::2], real[1::2]):
        ra = _residue(complex(a), poles, zeros, k).real
        rb = _residue(complex(b), poles, zeros, k).real
        blocks.insert(0 if (a == 0.0 or b == 0.0) else len(blocks),
                      Block(alpha0=float(a * b) + 0.0, alpha1=float(-(a + b)), n0=float(-(ra * b + rb * a)), n1=float(ra + rb),
                            label="rigid body" if 0.0 in (a, b) else f"real pair {a:g},{b:g}"))
    return blocks


def _zpk_gain_at(poles, zeros, f_hz) -> float:
    s = 2j * math.pi * f_hz
    g = 1.0 + 0j
    for z in zeros:
        g *= (s - z)
    for p in poles:
        g /= (s - p)
    return abs(g)


def parse_plant(t: Table) -> PlantSpec:
    name = t.str("name", t.path.stem)
    t.unit("input_unit", tuple(_IN_UNITS))
    t.unit("output_unit", tuple(_OUT_UNITS))
    in_scale = _IN_UNITS[t.str("input_unit")]
    out_scale = _OUT_UNITS[t.str("output_unit")]
    unit_gain = out_scale / in_scale  # file gain [out/in] -> SI [m/A]

    d = t.table("design")
    theta_min = d.floats("theta_min", length=4)
    theta_max = d.floats("theta_max", length=4)
    design = Design(J=d.float("J", positive=True), B=d.float("B", nonnegative=True),
                    A_f=d.float("A_f", nonnegative=True), d_n=d.float("d_n", 0.0),
                    theta_min=tuple(theta_min), theta_max=tuple(theta_max))  # type: ignore[arg-type]
    for i, (lo, hi) in enumerate(zip(theta_min, theta_max)):
        if not lo <= hi:
            raise d.error("theta_min", f"theta_min[{i}] = {lo:g} exceeds theta_max[{i}] = {hi:g}")
    if theta_min[0] <= 0:
        raise d.error("theta_min", "theta_min[0] (J) must be > 0: the projection must keep J^ positive")

    lin = t.table("linear")
    form = lin.str("form", choices=("zpk", "modal"))
    poles: list[complex] = []
    zeros: list[complex] = []
    gain = 1.0
    if form == "zpk":
        poles = _complex_list(lin, "poles")
        zeros = _complex_list(lin, "zeros")
        if not poles:
            raise lin.error("poles", "at least one pole is needed")
        _check_conjugates(lin, "poles", poles)
        _check_conjugates(lin, "zeros", zeros)
        for p in poles:
            if p.real > 0:
                raise lin.error("poles", f"unstable pole {p.real:g}{p.imag:+g}j: only the rigid-body "
                                         "poles may lie on the imaginary axis, none in the right half plane")
            if p.real == 0 and p.imag != 0:
                raise lin.error("poles", f"undamped resonance {p.real:g}{p.imag:+g}j: a mode needs damping > 0")
        n_origin = sum(1 for p in poles if p == 0)
        if n_origin > 2:
            raise lin.error("poles", f"{n_origin} poles at the origin; at most 2 (a double integrator)")
        reals = [p for p in poles if p.imag == 0]
        if len(reals) % 2:
            raise lin.error("poles", f"{len(reals)} real poles: this version pairs real poles into "
                                     "second-order sections and needs an even number")
        if len(set(p for p in poles if p != 0)) != len([p for p in poles if p != 0]):
            raise lin.error("poles", "repeated pole away from the origin is not supported")
        if len(poles) - len(zeros) < 2:
            raise lin.error("zeros", f"{len(zeros)} zeros for {len(poles)} poles: an actuator model "
                                     "needs relative degree >= 2 (position from force)")
        if lin.has("gain") and lin.has("gain_rule"):
            raise lin.error("gain", "give either gain or gain_rule, not both")
        if lin.has("gain"):
            gain = lin.float("gain") * unit_gain
            if gain == 0:
                raise lin.error("gain", "must be non-zero")
        else:
            rule = lin.str("gain_rule", choices=("match_rigid_body",))
            f = lin.float("match_freq_hz", positive=True)
            assert rule == "match_rigid_body"
            target = abs(design.response(np.array([2j * math.pi * f]))[0])
            gain = float(target / _zpk_gain_at(poles, zeros, f))
        blocks = zpk_to_blocks(poles, zeros, gain)
    else:
        Kp = lin.float("gain") * unit_gain
        modes = lin.tables("modes")
        if not modes:
            raise lin.error("modes", "at least one mode is needed")
        blocks = []
        for m in modes:
            f = m.float("freq_hz", nonnegative=True)
            z = m.float("zeta")
            if z < 0:
                raise m.error("zeta", f"negative damping {z:g}: the mode would be unstable")
            kappa = m.float("kappa")
            if f > 0 and z == 0:
                raise m.error("zeta", "undamped resonance: a mode with freq_hz > 0 needs zeta > 0")
            if f == 0 and z != 0:
                raise m.error("zeta", "the rigid-body mode (freq_hz = 0) takes zeta = 0")
            w = 2 * math.pi * f
            blocks.append(Block(alpha0=w * w, alpha1=2 * z * w, n0=Kp * kappa, n1=0.0,
                                label="rigid body" if f == 0 else f"mode {f:.0f} Hz"))
        gain = Kp

    fr = t.table("friction", {})
    friction = Friction(viscous=fr.float("viscous", 0.0, nonnegative=True),
                        coulomb=fr.float("coulomb", 0.0, nonnegative=True),
                        stick_velocity=fr.float("stick_velocity", 1e-4, positive=True))
    hy = t.table("hysteresis", {})
    model = hy.str("model", "none", choices=("none", "dahl"))
    hysteresis = Hysteresis(model=model,
                            f_c=hy.float("f_c", 0.0, nonnegative=True),
                            sigma=hy.float("sigma", 0.0, nonnegative=True))
    if model == "dahl" and (hysteresis.f_c == 0 or hysteresis.sigma == 0):
        raise hy.error("f_c", "the Dahl model needs f_c > 0 and sigma > 0 (or model = \"none\")")
    amp = t.table("amplifier")
    current_limit = amp.float("current_limit", positive=True)

    runout = parse_runout(t.table("runout", {}))
    return PlantSpec(
        name=name, path=str(t.path), description=t.str("description", ""),
        blocks=tuple(blocks), track_pitch_m=t.float("track_pitch_m", positive=True),
        spindle_rpm=t.float("spindle_rpm", positive=True),
        servo_sectors=t.int("servo_sectors", min=1),
        friction=friction, hysteresis=hysteresis, current_limit=current_limit,
        design=design, runout=runout, form=form, poles=tuple(poles), zeros=tuple(zeros),
        gain=gain)


def parse_runout(r: Table) -> Runout:
    """``[runout]``: rro harmonics, nrro shaping filters, sensor noise (all in m)."""
    rro = []
    for h in (r.tables("rro") if r.has("rro") else []):
        rro.append(Harmonic(harmonic=h.int("harmonic", min=1),
                            amplitude_m=h.float("amplitude_m", nonnegative=True),
                            phase_deg=h.float("phase_deg", 0.0)))
    nrro = []
    for c in (r.tables("nrro") if r.has("nrro") else []):
        kind = c.str("kind", choices=("lowpass", "bandpass"))
        zeta = c.float("zeta", 0.7)
        if zeta <= 0:
            raise c.error("zeta", f"negative or zero damping {zeta:g}: the shaping filter must be stable")
        nrro.append(NrroComponent(kind=kind, freq_hz=c.float("freq_hz", positive=True), zeta=zeta,
                                  sigma_m=c.float("sigma_m", nonnegative=True)))
    return Runout(rro=tuple(rro), nrro=tuple(nrro),
                  sensor_noise_m=r.float("sensor_noise_m", 0.0, nonnegative=True),
                  force_noise_a=r.float("force_noise_a", 0.0, nonnegative=True))
