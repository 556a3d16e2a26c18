"""Plant description files: TOML -> a validated, typed :class:`PlantSpec`.

The format is documented, with a complete example, in ``docs/plant-files.md``. A plant
file describes

* the units (required): ``input_unit`` (A, mA), ``output_unit`` (m, mm, um, nm or
  ``track``) and ``track_pitch_m`` (the unit of ``track``, and what the PES is judged
  against);
* the linear part (required), in one of two forms

  - ``zpk``:   G(s) = k * prod(s - z_j) / prod(s - p_i), with ``k`` given or fixed by
    ``gain_rule = "match_rigid_body"`` (|G| equals 1/(J s^2 + B s) of ``[design]`` at
    ``match_freq_hz``);
  - ``modal``: G(s) = Kp * sum_i kappa_i / (s^2 + 2 zeta_i w_i s + w_i^2), where a mode
    with ``freq_hz = 0`` and ``zeta = 0`` is the rigid body 1/s^2 (the form of the HDD
    benchmark literature);

  either with a rigid body (a pole at the origin) or without one, the first mode then
  being the pivot spring (a low-frequency mode: the track-following form of a benchmark
  plant); at most :data:`MAX_SECTIONS` second-order sections (modes);
* the amplifier's current limit (required);
* optional: a pure input delay ``input_delay_s`` (the command acts that much later, on
  top of the scenario's command delay); the spindle speed and servo sectors (the default
  rate); the nonlinear terms (viscous and Coulomb friction, Dahl pivot hysteresis) as
  current-equivalent forces at the plant input [A]; the runout and noise;
* the design model (J, B, the spring K, A_f, d_n) with the projection bounds, optional:
  what is missing is fitted from the low-frequency response (:func:`fit_design_model`:
  1/G(s) = K + B s + J s^2 + O(s^3) at s -> 0), and the bounds default to
  :data:`BOUND_FACTOR` around it (J, B from 1/2 to 2x, A_f 0 to 2x, d_n within the
  current limit: docs/decisions.md D2, D16).

Both linear forms are turned into the same internal *block* form, a parallel sum of
second-order sections

    G(s) = sum_b (n1_b s + n0_b) / (s^2 + alpha1_b s + alpha0_b),

which is what :mod:`rt_plant.linear` discretises and steps. The file is read collecting
(:meth:`hdd_core.config.Table.parsed_all`): every missing or wrong key and every unknown
one is reported at once, one line each naming the file, the key, what is expected and an
example line (:data:`EXAMPLES`); no plant file gives a traceback.
"""
from __future__ import annotations

import cmath
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from hdd_core.config import Table, load_toml
from hdd_core.errors import UserError
from hdd_core.limits import RATE_RANGE_HZ, Range

PLANT_DIR = Path(__file__).parent / "plants"
#: the plant every command takes without --plant (the shipped scenarios name it too): the
#: paper's identified model as a physically scaled drive (docs/decisions.md D1)
DEFAULT_PLANT = "idcarc_drive"

_IN_UNITS = {"A": 1.0, "mA": 1e-3}
_OUT_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "nm": 1e-9, "track": None}   # track: x track_pitch_m

#: at most this many second-order sections (modes, rigid body or pivot spring included)
MAX_SECTIONS = 20
#: defaults when a plant file does not give them (7200 rpm, the commonest spindle speed)
DEFAULT_SPINDLE_RPM = 7200.0
DEFAULT_SERVO_SECTORS = 200            # 24 kHz at 7200 rpm
#: the adaptive bounds' default margin around the design model (D2, D16): J and B within
#: [x / BOUND_FACTOR, x * BOUND_FACTOR], A_f within [0, BOUND_FACTOR A_f], d_n within
#: +/- the current limit (no larger disturbance can be compensated)
BOUND_FACTOR = 2.0
MAX_INPUT_DELAY_S = 1e-3
#: the highest natural frequency of a section: twice the fastest servo rate (a slider mode
#: far above any Nyquist frequency still folds into the band)
MAX_MODE_HZ = 2e5
#: the longest seek or workload reach: the stroke of a 3.5-inch drive's actuator (about 30 mm)
MAX_STROKE_M = 0.03
#: the damping ratio of a resonant section (zpk or modal): a resonance with Q of 5000 at
#: least, an underdamped pair at most (at zeta -> 1 the pair turns into two real poles)
ZETA = Range(1e-4, 0.95, "", "a resonance's damping ratio")
#: the modal gain Kp, checked in SI whatever the file's units (the zpk form's leading
#: coefficient has no physical range of its own: its linear part's inertia is checked)
MODAL_GAIN = Range(1.0, 1e12, "m/(A s^2)", "the modal gain Kp in SI", signed=True)
#: current-equivalent forces and levels are within this (no HDD amplifier gives more)
MAX_CURRENT_A = 50.0
#: the design model's inertia J = current per acceleration: 1/J from 1 to 1e9 m/s^2 per A
J_RANGE = Range(1e-9, 1.0, "A s^2/m", "1/J from 1 to 1e9 m/s^2 per A")

#: The physical range of every number of a plant file (issue 23): checked where the key is
#: read (hdd_core.config.Table), one line naming it; an absurd but finite value (a current
#: limit of 1e308 A) never reaches the numerics. Relations between keys (friction within
#: the current limit, ...) are checked by :func:`parse_plant`.
RANGES = {
    "track_pitch_m": Range(1e-9, 1e-4, "m", "a track pitch of 1 nm .. 100 um"),
    "spindle_rpm": Range(300.0, 30_000.0, "rpm", "a disk spindle"),
    "servo_sectors": Range(1, 10_000, "", "servo sectors per revolution", integer=True),
    "input_delay_s": Range(0.0, MAX_INPUT_DELAY_S, "s"),
    "linear.modes[].freq_hz": Range(1.0, MAX_MODE_HZ, "Hz", "a mode; 0 for the rigid body", zero=True),
    "linear.modes[].zeta": Range(ZETA.lo, ZETA.hi, "", "a mode's damping ratio", zero=True),
    "linear.modes[].kappa": Range(0.0, 1e4, "", "a modal residue relative to the gain", signed=True),
    "linear.match_freq_hz": Range(1.0, 1e5, "Hz"),
    "amplifier.current_limit": Range(1e-3, MAX_CURRENT_A, "A", "an HDD actuator's amplifier"),
    "friction.viscous": Range(0.0, 1e4, "A/(m/s)"),
    "friction.coulomb": Range(0.0, MAX_CURRENT_A, "A"),
    "friction.stick_velocity": Range(1e-9, 1.0, "m/s"),
    "hysteresis.f_c": Range(0.0, MAX_CURRENT_A, "A"),
    "hysteresis.sigma": Range(0.0, 1e9, "A/m"),
    "design.J": J_RANGE,
    "design.B": Range(0.0, 1e4, "A s/m"),
    "design.K": Range(0.0, 1e7, "A/m", "a pivot spring"),
    "design.A_f": Range(0.0, MAX_CURRENT_A, "A"),
    "design.d_n": Range(0.0, MAX_CURRENT_A, "A", signed=True),
    "design.theta_min": (Range(0.0, J_RANGE.hi, "A s^2/m"), Range(0.0, 1e4, "A s/m"), Range(0.0, MAX_CURRENT_A, "A"),
                         Range(0.0, MAX_CURRENT_A, "A", signed=True)),
    "design.theta_max": (Range(0.0, J_RANGE.hi, "A s^2/m"), Range(0.0, 1e4, "A s/m"), Range(0.0, MAX_CURRENT_A, "A"),
                         Range(0.0, MAX_CURRENT_A, "A", signed=True)),
    "runout.rro[].harmonic": Range(1, 1000, "", "a harmonic of the spindle", integer=True),
    "runout.rro[].amplitude_m": Range(0.0, 1e-4, "m"),
    "runout.rro[].phase_deg": Range(0.0, 360.0, "deg", signed=True),
    "runout.nrro[].freq_hz": Range(0.1, 1e5, "Hz"),
    "runout.nrro[].zeta": Range(0.0, 10.0, "", "a shaping filter's damping ratio"),
    "runout.nrro[].sigma_m": Range(0.0, 1e-4, "m"),
    "runout.sensor_noise_m": Range(0.0, 1e-4, "m"),
    "runout.force_noise_a": Range(0.0, MAX_CURRENT_A, "A"),
}

#: An example line for every key (shown with its problem; its value stands in for a
#: missing or wrong one while the rest of the file is checked). Array entries as ``[]``.
EXAMPLES = {
    "name": 'name = "my_drive"',
    "description": 'description = "2.5-inch drive, 7 modes, identified 2026"',
    "input_unit": 'input_unit = "A"            # A or mA',
    "output_unit": 'output_unit = "m"           # m, mm, um, nm or track',
    "track_pitch_m": "track_pitch_m = 1.0e-7      # m (254 kTPI)",
    "spindle_rpm": "spindle_rpm = 7200.0",
    "servo_sectors": "servo_sectors = 220         # 7200 rpm x 220 = 26.4 kHz",
    "input_delay_s": "input_delay_s = 1.0e-5      # s, a pure delay on the command",
    "linear": '[linear] form = "modal"',
    "linear.form": 'form = "modal"              # in [linear]: modal or zpk',
    "linear.gain": "gain = 3.0e7                # in [linear]: Kp, output unit / (input unit s^2)",
    "linear.modes": "modes = [ { freq_hz = 0.0, zeta = 0.0, kappa = 1.0 }, "
                    "{ freq_hz = 4000.0, zeta = 0.02, kappa = -0.3 } ]   # in [linear]",
    "linear.modes[].freq_hz": "freq_hz = 4000.0           # in each entry of linear.modes; 0 for the rigid body",
    "linear.modes[].zeta": "zeta = 0.02                 # in each entry of linear.modes; 0 < zeta < 1 (0 for the rigid body)",
    "linear.modes[].kappa": "kappa = -0.3                # in each entry of linear.modes (residue, x gain)",
    "linear.poles": "poles = [[0.0, 0.0], [-12.0, 0.0], [-283.0, 56548.0], [-283.0, -56548.0]]   # in [linear], rad/s",
    "linear.zeros": "zeros = [[-80.0, 13940.0], [-80.0, -13940.0]]   # in [linear], rad/s",
    "linear.gain_rule": 'gain_rule = "match_rigid_body"   # in [linear] (needs [design] J and B)',
    "linear.match_freq_hz": "match_freq_hz = 300.0       # in [linear]",
    "amplifier": "[amplifier] current_limit = 1.2",
    "amplifier.current_limit": "current_limit = 1.2         # in [amplifier], A",
    "friction.viscous": "viscous = 0.0               # in [friction], A/(m/s)",
    "friction.coulomb": "coulomb = 1.0e-4            # in [friction], A",
    "friction.stick_velocity": "stick_velocity = 1.0e-6      # in [friction], m/s",
    "hysteresis.model": 'model = "dahl"              # in [hysteresis]: dahl or none',
    "hysteresis.f_c": "f_c = 1.0e-4                # in [hysteresis], A",
    "hysteresis.sigma": "sigma = 500.0               # in [hysteresis], A/m",
    "design.J": "J = 1.0e-3                  # in [design], A s^2/m (omit: fitted)",
    "design.B": "B = 1.2e-2                  # in [design], A s/m (omit: fitted)",
    "design.K": "K = 0.0                     # in [design], A/m, the pivot spring (omit: fitted)",
    "design.A_f": "A_f = 1.0e-4                # in [design], A (omit: [friction].coulomb)",
    "design.d_n": "d_n = 0.0                   # in [design], A",
    "design.theta_min": "theta_min = [0.5e-3, 0.6e-2, 0.0, -1.2]   # in [design] (omit: the default margin)",
    "design.theta_max": "theta_max = [2.0e-3, 2.4e-2, 2.0e-4, 1.2]  # in [design] (omit: the default margin)",
    "runout.rro": "rro = [ { harmonic = 1, amplitude_m = 1.5e-8, phase_deg = 0.0 } ]   # in [runout]",
    "runout.rro[].harmonic": "harmonic = 1                # in each entry of runout.rro",
    "runout.rro[].amplitude_m": "amplitude_m = 1.5e-8        # in each entry of runout.rro, m",
    "runout.rro[].phase_deg": "phase_deg = 0.0             # in each entry of runout.rro",
    "runout.nrro": 'nrro = [ { kind = "lowpass", freq_hz = 200.0, zeta = 0.7, sigma_m = 2.0e-9 } ]   # in [runout]',
    "runout.nrro[].kind": 'kind = "lowpass"            # in each entry of runout.nrro: lowpass or bandpass',
    "runout.nrro[].freq_hz": "freq_hz = 200.0             # in each entry of runout.nrro",
    "runout.nrro[].zeta": "zeta = 0.7                  # in each entry of runout.nrro",
    "runout.nrro[].sigma_m": "sigma_m = 2.0e-9            # in each entry of runout.nrro, m",
    "runout.sensor_noise_m": "sensor_noise_m = 1.5e-9      # in [runout], m 1-sigma",
    "runout.force_noise_a": "force_noise_a = 1.0e-4       # in [runout], A per sample 1-sigma",
}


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


def pivot_index(blocks) -> int:
    """Index of the rigid-body section (alpha0 = 0), else of the lowest mode (the pivot
    spring of a plant without a rigid body)."""
    rigid = [i for i, b in enumerate(blocks) if b.alpha0 == 0.0]
    if rigid:
        return rigid[0]
    return min(range(len(blocks)), key=lambda i: blocks[i].alpha0)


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
    """Simple model (2)-(3): theta = [J, B, A_f, d_n] and the bounds (4), and the pivot
    spring K of a plant without a rigid body (0 with one).

    The spring is not a parameter of the adaptive law: in the ARC family's model
    theta1 x2' = u - theta2 x2 - theta3 Sign(x2) + theta4 + d~ the spring force -K y is
    part of the lumped disturbance theta4 (docs/decisions.md D17); K enters the design
    model 1/(J s^2 + B s + K) (the Bode report, the seek's current budget)."""

    J: float
    B: float
    A_f: float
    d_n: float
    theta_min: tuple[float, float, float, float]
    theta_max: tuple[float, float, float, float]
    K: float = 0.0
    fitted: tuple[str, ...] = ()        # the keys fitted from the plant's low-frequency response

    @property
    def theta(self) -> tuple[float, float, float, float]:
        return (self.J, self.B, self.A_f, self.d_n)

    def response(self, s: np.ndarray) -> np.ndarray:
        """Simple model 1/(J s^2 + B s + K) (the rigid body 1/(J s^2 + B s) when K = 0)."""
        return 1.0 / (self.J * s * s + self.B * s + self.K)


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
    input_delay_s: float = 0.0         #: a pure delay on the command [s]
    output_unit: str = "m"             #: as the file gives the linear part (the interfaces are SI)
    extras: dict = field(default_factory=dict, compare=False)

    @property
    def pivot_index(self) -> int:
        """The section the friction and hysteresis act on: the rigid body (a pole at the
        origin) or, without one, the lowest mode (the pivot spring)."""
        return pivot_index(self.blocks)

    @property
    def has_rigid_body(self) -> bool:
        return any(b.alpha0 == 0.0 for b in self.blocks)

    @property
    def spindle_hz(self) -> float:
        return self.spindle_rpm / 60.0

    @property
    def default_rate_hz(self) -> float:
        """Servo sample rate = spindle frequency x servo sectors per revolution."""
        return self.spindle_hz * self.servo_sectors

    def response(self, f_hz, with_delay: bool = False) -> np.ndarray:
        """Continuous frequency response G(j 2 pi f) of the comprehensive linear part
        (``with_delay``: times e^{-s d} of the input delay)."""
        s = 2j * np.pi * np.asarray(f_hz, dtype=float)
        g = sum(b.response(s) for b in self.blocks)
        return g * np.exp(-s * self.input_delay_s) if with_delay and self.input_delay_s else g

    def with_gain(self, scale: float) -> "PlantSpec":
        """The same plant with its linear gain multiplied by ``scale`` (Set 3)."""
        blocks = tuple(replace(b, n0=b.n0 * scale, n1=b.n1 * scale) for b in self.blocks)
        return replace(self, blocks=blocks, gain=self.gain * scale)


# ----------------------------------------------------------------------------- loading

def resolve_plant_path(name_or_path: str | Path) -> Path:
    """A path as given, or the name of a shipped plant (``idcarc_paper``)."""
    p = Path(name_or_path)
    if os.path.exists(p) or p.suffix == ".toml" or "/" in str(name_or_path):
        return p
    return PLANT_DIR / f"{name_or_path}.toml"


def load_plant(name_or_path: str | Path) -> PlantSpec:
    """The plant file, every problem reported at once (module doc); a :class:`UserError`
    for anything wrong with it, never another exception."""
    path = resolve_plant_path(name_or_path)
    t = load_toml(path)
    try:
        return t.parsed_all(parse_plant, examples=EXAMPLES, ranges=RANGES)
    except UserError:
        raise
    except Exception as exc:       # a net under the checks above: a plant file never gives a traceback
        if isinstance(exc, MemoryError):
            raise
        raise UserError(f"{path}: cannot use this plant ({type(exc).__name__}: {exc}); "
                        "see docs/plant-files.md") from None


def _complex_list(t: Table, key: str) -> list[complex]:
    raw = t.raw(key, [] if key == "zeros" else ..., expect="an array of [re, im] pairs (rad/s)")
    if not isinstance(raw, list):
        t.problem(key, "expected an array of [re, im] pairs (rad/s)")
        return []
    out = []
    for i, item in enumerate(raw):
        if (not isinstance(item, list) or len(item) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in item)):
            t.problem(f"{key}[{i}]", f"expected [re, im] in rad/s, got {item!r}")
            continue
        try:
            re, im = float(item[0]), float(item[1])
        except OverflowError:                      # an integer beyond any float
            re = im = math.inf
        if not (math.isfinite(re) and math.isfinite(im)):
            t.problem(f"{key}[{i}]", f"must be finite, got {item!r}")
            continue
        if not t.in_range(f"{key}[{i}]", abs(complex(re, im)), ROOT_RANGES[key],
                          shown=f"|{re:g}{im:+g}j| = {abs(complex(re, im)):g} rad/s"):
            continue
        out.append(complex(re, im))
    return out


#: the magnitude of a zpk root: a pole is a section's natural frequency (at most
#: MAX_MODE_HZ), a zero may lie further out (idcarc_drive's at 108 kHz)
ROOT_RANGES = {"poles": Range(0.0, 2 * math.pi * MAX_MODE_HZ, "rad/s", "a pole up to 200 kHz"),
               "zeros": Range(0.0, 1e8, "rad/s", "a zero up to 16 MHz")}


def _check_conjugates(t: Table, key: str, roots: list[complex]) -> None:
    pending = [r for r in roots if r.imag != 0.0]
    lone = []
    while pending:
        r = pending.pop(0)
        mate = next((q for q in pending if q == r.conjugate()), None)
        if mate is None:
            lone.append(r)
        else:
            pending.remove(mate)
    if lone:
        r = lone[0]
        t.problem(key, f"complex root{'s' if len(lone) > 1 else ''} "
                       f"{', '.join(f'{q.real:g}{q.imag:+g}j' for q in lone)} "
                       f"{'have' if len(lone) > 1 else 'has'} no conjugate partner "
                       f"(list both {r.real:g}{r.imag:+g}j and {r.real:g}{-r.imag:+g}j)")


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


def fit_design_model(blocks, viscous: float = 0.0) -> tuple[float, float, float]:
    """(J, B, K) of the design model 1/(J s^2 + B s + K) from the plant's low-frequency
    response: the series of 1/G(s) at s -> 0 to second order, over every section (the
    modes' low-frequency compliance included).

    With m poles at the origin (m = 2: a double integrator, 1: a rigid body 1/(s (s + a)),
    0: a pivot spring), P(s) = s^m G(s) = p0 + p1 s + p2 s^2 + ... is regular at 0 and
    1/G = s^m (q0 + q1 s + q2 s^2 + ...), q = the series of 1/P:
    m = 0: K = q0, B = q1, J = q2;  m = 1: K = 0, B = q0, J = q1;  m = 2: K = B = 0, J = q0.
    A section (n1 s + n0)/(s^2 + a1 s + a0), a0 != 0, has the series c0 = n0/a0,
    c1 = (n1 - a1 c0)/a0, c2 = -(a1 c1 + c0)/a0; the rigid body's s^m multiple is exact.
    The plant's viscous friction (a force -B_v y' at the input) adds to B.
    Raises ValueError when the series gives no positive J (or a negative spring)."""
    rigid = [b for b in blocks if b.alpha0 == 0.0]
    m = 0 if not rigid else (2 if rigid[0].alpha1 == 0.0 else 1)
    p = [0.0, 0.0, 0.0, 0.0]                     # P(s) to s^3

    def series(n0, n1, a0, a1, k=4):
        c = [n0 / a0]
        c.append((n1 - a1 * c[0]) / a0)
        while len(c) < k:
            c.append(-(a1 * c[-1] + c[-2]) / a0)
        return c
    for b in blocks:
        if b.alpha0 != 0.0:
            c = [0.0] * m + series(b.n0, b.n1, b.alpha0, b.alpha1)    # s^m x the section
        elif m == 2:
            c = [b.n0, b.n1, 0.0, 0.0]                                 # s^2 (n1 s + n0)/s^2
        else:
            c = series(b.n0, b.n1, b.alpha1, 1.0)                      # s (n1 s + n0)/(s (s + a))
        for i in range(4):
            p[i] += c[i]
    if p[0] == 0.0 or not all(math.isfinite(v) for v in p):
        raise ValueError("the low-frequency response has no finite leading term")
    q0 = 1.0 / p[0]
    q1 = -p[1] * q0 * q0
    q2 = (p[1] * p[1] / p[0] - p[2]) * q0 * q0
    K, B, J = ((q0, q1, q2) if m == 0 else (0.0, q0, q1) if m == 1 else (0.0, 0.0, q0))
    if m == 2:
        B = 0.0
    B += viscous
    if not (J > 0.0 and math.isfinite(J)):
        raise ValueError(f"the fitted inertia J = {J:g} is not positive (check the gain's sign)")
    if K < 0.0:
        raise ValueError(f"the fitted spring K = {K:g} is negative")
    return float(J), float(max(B, 0.0)), float(K)


def _modal_blocks(lin: Table, unit_gain: float):
    file_gain = lin.float("gain")
    Kp = file_gain * unit_gain
    if Kp == 0:
        lin.problem("gain", "must be non-zero")
    elif not lin.in_range("gain", Kp, MODAL_GAIN, shown=f"{file_gain:g} in the file's units = {Kp:g} m/(A s^2) in SI"):
        Kp = math.copysign(1e6, Kp)                # a stand-in: the rest of the file is checked on
    modes = lin.tables("modes")
    if not modes and lin.has("modes"):
        lin.problem("modes", "at least one mode is needed")
    if len(modes) > MAX_SECTIONS:
        lin.problem("modes", f"{len(modes)} modes: at most {MAX_SECTIONS} are supported")
    blocks = []
    n_rigid = 0
    for m in modes:
        f = m.float("freq_hz", nonnegative=True)
        z = m.float("zeta", ranged=False)
        kappa = m.float("kappa")
        if m.was_bad("freq_hz") or m.was_bad("zeta"):
            pass                          # reported; the stand-ins would only contradict each other
        elif z < 0 and f > 0:
            m.problem("zeta", f"negative damping {z:g}: the mode would be unstable")
        elif f > 0 and z == 0:
            m.problem("zeta", "undamped resonance: a mode with freq_hz > 0 needs zeta > 0")
        elif f > 0 and z >= 1:
            m.problem("zeta", f"zeta = {z:g}: an overdamped mode (two real poles) is not supported; 0 < zeta < 1")
        elif f > 0 and not m.in_range("zeta", z):
            z = ZETA.clip(z)
        elif f == 0 and z != 0:
            m.problem("zeta", "the rigid-body mode (freq_hz = 0) takes zeta = 0 (a viscous pole: [friction] viscous)")
        if f == 0:
            n_rigid += 1
            if n_rigid > 1:
                m.problem("freq_hz", "a second rigid-body mode (freq_hz = 0): a plant has at most one")
        w = 2 * math.pi * f
        blocks.append(Block(alpha0=w * w, alpha1=2 * z * w, n0=Kp * kappa, n1=0.0,
                            label="rigid body" if f == 0 else f"mode {f:.0f} Hz"))
    return blocks, Kp


def _zpk_blocks(lin: Table, unit_gain: float, design_jb, design: Table):
    """The zpk form's sections, or None when a problem was found (recorded). Every key is
    read before anything is checked, so that a problem cannot hide another."""
    n_before = lin.problem_count()
    poles = _complex_list(lin, "poles")
    zeros = _complex_list(lin, "zeros")
    items_bad = lin.problem_count() > n_before            # an entry itself: nothing to check the rest on
    has_gain, has_rule = lin.has("gain"), lin.has("gain_rule")
    gain = lin.float("gain") * unit_gain if has_gain or not has_rule else None
    if has_rule:
        lin.str("gain_rule", choices=("match_rigid_body",))
        f_match = lin.float("match_freq_hz", positive=True)
    if has_gain and has_rule:
        lin.problem("gain", "give either gain or gain_rule, not both")
    if gain == 0:
        lin.problem("gain", "must be non-zero")
    if items_bad:
        return None, poles, zeros, 1.0
    if not poles:
        lin.problem("poles", "at least one pole is needed")
    _check_conjugates(lin, "poles", poles)
    _check_conjugates(lin, "zeros", zeros)
    for p in poles:                    # one line per pair (the upper pole names it)
        if p.imag < 0 and p.conjugate() in poles:
            continue
        pair = f"{p.real:g}{p.imag:+g}j" + (f" (and {p.real:g}{-p.imag:+g}j)" if p.imag else "")
        if p.real > 0:
            lin.problem("poles", f"unstable pole {pair}: only the rigid-body "
                                 "poles may lie on the imaginary axis, none in the right half plane")
        if p.real == 0 and p.imag != 0:
            lin.problem("poles", f"undamped resonance {pair}: a mode needs damping > 0")
        elif p.real < 0 and p.imag != 0:
            lin.in_range("poles", -p.real / abs(p), ZETA, shown=f"pole {pair}: damping ratio {-p.real / abs(p):g}")
    n_origin = sum(1 for p in poles if p == 0)
    if n_origin > 2:
        lin.problem("poles", f"{n_origin} poles at the origin; at most 2 (a double integrator)")
    reals = [p.real for p in poles if p.imag == 0]
    if len(reals) % 2:
        lin.problem("poles", f"{len(reals)} real poles: real poles pair into second-order sections, "
                             "so their number must be even")
    away = sorted((r for r in reals if r != 0.0), key=abs)
    extra = away[1:] if n_origin == 1 else away
    if extra and not len(reals) % 2:
        lin.problem("poles", f"real poles {', '.join(f'{r:g}' for r in extra)} away from the origin: a pair of "
                             "them is an overdamped section, which is not supported (only the rigid body's "
                             "[0, a] pair is); give complex pairs")
    if len(set(p for p in poles if p != 0)) != len([p for p in poles if p != 0]):
        lin.problem("poles", "repeated pole away from the origin is not supported")
    if poles and len(poles) - len(zeros) < 2:
        lin.problem("zeros", f"{len(zeros)} zeros for {len(poles)} poles: an actuator model "
                             "needs relative degree >= 2 (position from force)")
    if len(poles) > 2 * MAX_SECTIONS:
        lin.problem("poles", f"{len(poles)} poles: at most {2 * MAX_SECTIONS} ({MAX_SECTIONS} sections)")
    if gain is None:
        if design_jb is None or not design.has("B"):
            lack = [k for k in ("J", "B") if not design.has(k)]
            design.problem(lack[0], f"missing, expected {' and '.join(f'{k} > 0' if k == 'J' else f'{k} >= 0' for k in lack)}"
                                    ": [linear] gain_rule = \"match_rigid_body\" scales the gain to 1/(J s^2 + B s) "
                                    "of [design] (or give the gain)")
            return None, poles, zeros, 1.0
    if lin.problem_count() > n_before:
        return None, poles, zeros, 1.0
    if gain is None:
        J, B = design_jb
        s = 2j * math.pi * f_match
        gain = float(abs(1.0 / (J * s * s + B * s)) / _zpk_gain_at(poles, zeros, f_match))
    return zpk_to_blocks(poles, zeros, gain), poles, zeros, gain


def parse_plant(t: Table) -> PlantSpec:
    """A plant file (module doc; docs/plant-files.md). Problems are recorded, not raised,
    while the file is read collecting (``Table.parsed_all``)."""
    name = t.str("name", t.path.stem)
    description = t.str("description", "")
    in_unit = t.unit("input_unit", tuple(_IN_UNITS))
    out_unit = t.unit("output_unit", tuple(_OUT_UNITS))
    pitch = t.float("track_pitch_m", positive=True)
    in_scale = _IN_UNITS[in_unit]
    out_scale = _OUT_UNITS[out_unit] if out_unit != "track" else pitch
    unit_gain = out_scale / in_scale  # file gain [out/in] -> SI [m/A]
    spindle_rpm = t.float("spindle_rpm", DEFAULT_SPINDLE_RPM, positive=True)
    sectors = t.int("servo_sectors", DEFAULT_SERVO_SECTORS, min=1)
    rate = spindle_rpm / 60.0 * sectors
    lo, hi = RATE_RANGE_HZ
    if not lo <= rate <= hi:
        t.problem("servo_sectors", f"spindle {spindle_rpm:g} rpm x {sectors} sectors = {rate:g} Hz: the servo rate "
                                   f"must be within {lo / 1e3:g} kHz .. {hi / 1e3:g} kHz")
    delay = t.float("input_delay_s", 0.0, nonnegative=True, max=MAX_INPUT_DELAY_S)

    # [design]: what it gives explicitly (the zpk gain rule may need J, B)
    d = t.table("design", {})
    given = {k: d.float(k, positive=(k == "J"), nonnegative=(k != "J")) for k in ("J", "B", "K") if d.has(k)}

    lin = t.table("linear")
    n_before = t.problem_count()
    form = lin.str("form", choices=("zpk", "modal"))
    poles: list[complex] = []
    zeros: list[complex] = []
    gain = 1.0
    blocks = None
    if form == "zpk":
        jb = (given["J"], given.get("B", 0.0)) if "J" in given else None
        blocks, poles, zeros, gain = _zpk_blocks(lin, unit_gain, jb, d)
    else:
        blocks, gain = _modal_blocks(lin, unit_gain)
    if t.problem_count() > n_before or not blocks:
        blocks = None
    elif len(blocks) > MAX_SECTIONS:
        lin.problem(None, f"{len(blocks)} second-order sections: at most {MAX_SECTIONS} are supported")
        blocks = None
    elif not any(b.n0 or b.n1 for b in blocks):
        lin.problem("modes" if form == "modal" else "gain",
                    "every section's residue is zero: the plant has no gain (no current moves the head)")
        blocks = None
    elif not all(math.isfinite(v) for b in blocks for v in (b.n0, b.n1, b.alpha0, b.alpha1)):
        lin.problem("gain", "the linear part is not finite in SI units: the gain is too large")
        blocks = None
    else:
        try:
            J_lin = fit_design_model(blocks)[0]
        except ValueError:
            J_lin = None                       # judged with [design] below
        if J_lin is not None and not J_RANGE.contains(J_lin):
            lin.problem("gain", f"the linear part's inertia from its low-frequency response is J = {J_lin:g} "
                                f"A s^2/m, outside the physical range {J_RANGE.text()} ({J_RANGE.what}): check "
                                "the gain, the residues and the units (input_unit, output_unit)")
            blocks = None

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
        hy.problem("f_c", "the Dahl model needs f_c > 0 and sigma > 0 (or model = \"none\")")
    amp = t.table("amplifier")
    current_limit = amp.float("current_limit", positive=True)
    for tbl, key, v in ((fr, "coulomb", friction.coulomb), (hy, "f_c", hysteresis.f_c)):
        if v >= current_limit:
            tbl.problem(key, f"{v:g} A: at or beyond the amplifier's current limit {current_limit:g} A (the head "
                             "could never move)")
    runout = parse_runout(t.table("runout", {}))
    if runout.force_noise_a > current_limit:
        t.table("runout", {}).problem("force_noise_a", f"{runout.force_noise_a:g} A per sample: beyond the "
                                                        f"amplifier's current limit {current_limit:g} A")

    design = _design_model(d, given, blocks, friction, current_limit)
    return PlantSpec(
        name=name, path=str(t.path), description=description,
        blocks=tuple(blocks or ()), track_pitch_m=pitch, spindle_rpm=spindle_rpm, servo_sectors=sectors,
        friction=friction, hysteresis=hysteresis, current_limit=current_limit,
        design=design, runout=runout, form=form, poles=tuple(poles), zeros=tuple(zeros),
        gain=gain, input_delay_s=delay, output_unit=out_unit)


def _design_model(d: Table, given: dict, blocks, friction: Friction, current_limit: float) -> Design:
    """[design] as given, the rest fitted (:func:`fit_design_model`) and defaulted (module doc)."""
    rigid = bool(blocks) and any(b.alpha0 == 0.0 for b in blocks)
    fitted = tuple(k for k in ("J", "B", "K") if k not in given and not (k == "K" and rigid))
    vals = dict(given)
    if rigid:
        vals.setdefault("K", 0.0)
    if fitted and blocks:
        try:
            J, B, K = fit_design_model(blocks, friction.viscous)
            vals = {"J": J, "B": B, "K": K} | given
            for k, v in (("J", J), ("B", B), ("K", K)):
                if k in fitted and not RANGES[f"design.{k}"].contains(v):
                    d.problem(None, f"the design model fitted from the linear part has {k} = {v:g} "
                                    f"{RANGES[f'design.{k}'].unit}, outside the physical range "
                                    f"{RANGES[f'design.{k}'].text()}: check [linear] gain and the units "
                                    f"(input_unit, output_unit), or give [design] {k}")
                    vals = dict(given)
                    break
        except ValueError as exc:
            d.problem(None, f"no design model can be fitted from the linear part ({exc}): give [design] J, B "
                            "(and K, the pivot spring, for a plant without a rigid body)")
    if blocks and "K" in given and given["K"] > 0 and any(b.alpha0 == 0.0 for b in blocks):
        d.problem("K", "a pivot spring K > 0 on a plant with a rigid body (a pole at the origin): "
                       "K is the design model of a plant without one")
    J, B, K = vals.get("J", 1.0), vals.get("B", 0.0), vals.get("K", 0.0)
    A_f = d.float("A_f", friction.coulomb, nonnegative=True)
    d_n = d.float("d_n", 0.0)
    if abs(d_n) > current_limit:
        d.problem("d_n", f"{d_n:g} A: beyond the amplifier's current limit {current_limit:g} A")
    f = BOUND_FACTOR
    dflt_min = [J / f, B / f, 0.0, -current_limit]
    dflt_max = [J * f, B * f, f * A_f, current_limit]
    theta_min = d.floats("theta_min", dflt_min, length=4)
    theta_max = d.floats("theta_max", dflt_max, length=4)
    if d.was_bad("theta_min") or d.was_bad("theta_max"):      # reported; nothing to check the rest on
        theta_min, theta_max = dflt_min, dflt_max
    for i, (lo, hi) in enumerate(zip(theta_min, theta_max)):
        if not lo <= hi:
            d.problem("theta_min", f"theta_min[{i}] = {lo:g} exceeds theta_max[{i}] = {hi:g}")
    if not theta_min[0] > 0:
        d.problem("theta_min", "theta_min[0] (J) must be > 0: the projection must keep J^ positive")
    for i, (v, what) in enumerate(((J, "J"), (B, "B"), (0.0, "A_f^(0) = 0"), (0.0, "d_n^(0) = 0"))):
        if what in ("J", "B") and (what not in vals or d.was_bad(what)) or theta_min[i] > theta_max[i]:
            continue                                   # not known, wrong (reported), or the bounds wrong already
        if not theta_min[i] <= v <= theta_max[i]:
            src = "fitted" if what in fitted else "given"
            d.problem("theta_min" if v < theta_min[i] else "theta_max",
                      f"the initial estimate theta0[{i}] = {v:g} ({what}, {src}) lies outside "
                      f"[{theta_min[i]:g}, {theta_max[i]:g}]: the bounds must contain it")
    return Design(J=J, B=B, A_f=A_f, d_n=d_n, theta_min=tuple(theta_min), theta_max=tuple(theta_max),  # type: ignore[arg-type]
                  K=K, fitted=fitted)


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
        zeta = c.float("zeta", 0.7, ranged=False)
        if zeta <= 0:
            c.problem("zeta", f"negative or zero damping {zeta:g}: the shaping filter must be stable")
            zeta = 0.7
        elif not c.in_range("zeta", zeta):
            zeta = 0.7
        nrro.append(NrroComponent(kind=kind, freq_hz=c.float("freq_hz", positive=True), zeta=zeta,
                                  sigma_m=c.float("sigma_m", nonnegative=True)))
    return Runout(rro=tuple(rro), nrro=tuple(nrro),
                  sensor_noise_m=r.float("sensor_noise_m", 0.0, nonnegative=True),
                  force_noise_a=r.float("force_noise_a", 0.0, nonnegative=True))
