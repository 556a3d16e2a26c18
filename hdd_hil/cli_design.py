"""``hdd-hil design``: the loop of a controller on a plant, designed and judged
(rt_controller/design.py), and the options every running command shares with it
(``--gains``, ``--allow-low-margin``).
"""
from __future__ import annotations

import math
import sys

from hdd_core.errors import UserError


#: every ``--controller`` help: the built-in laws (rt_controller.laws; tests/test_laws.py holds this
#: list to the registry) and a law of the user's own
CONTROLLER_HELP = ("a law: arc, dcarc, idcarc, msc, or your own FILE.py:Class / package.module:Class "
                   "(docs/controllers.md)")


def scenario_from_args(args):
    """The scenario of ``--scenario`` with ``--plant``, ``--rate`` and ``--duration`` applied."""
    from hdd_scenario.scenario import load_scenario
    return load_scenario(args.scenario, plant=getattr(args, "plant", None), rate_hz=getattr(args, "rate", None),
                         duration_s=getattr(args, "duration", None))


def add_design_arguments(p, crossover: bool = False) -> None:
    """``--gains`` and ``--allow-low-margin`` (and ``--crossover`` for ``design``)."""
    p.add_argument("--gains", metavar="FILE", help="gains file or shipped set (paper-printed, paper-500hz) "
                                                   "overriding the design's values (default: the design's)")
    p.add_argument("--allow-low-margin", action="store_true",
                   help="run a loop below the required margins (GM 6 dB, PM 30 deg, |S|max 6 dB) anyway")
    if crossover:
        from hdd_core.limits import bounded_freq
        p.add_argument("--crossover", type=bounded_freq, metavar="HZ",
                       help="target crossover (default: the best the margins allow)")


def add_delay_arguments(p, fraction: bool = False) -> None:
    """The delay a loop is designed for: ``--delay-us D`` or ``--timing-from FILE`` (a real-time
    run's: the mean of its switch delays), and for ``design`` also ``--delay-fraction X``."""
    from hdd_core.limits import Range, option

    g = p.add_mutually_exclusive_group()
    if fraction:
        g.add_argument("--delay-fraction", type=option(Range(0.0, 1.0, "", "a fraction of the period", hi_open=True)),
                       default=None, metavar="X",
                       help="command delay as a fraction of the period (default 0.2, as every scenario)")
    g.add_argument("--delay-us", type=option(Range(0.0, 1e5, "us", "a command delay")), default=None, metavar="D",
                   help="design for a command delay of D us after the tick (e.g. the rig's round trip)")
    g.add_argument("--timing-from", metavar="FILE",
                   help="design for the command delay a real-time run measured: its .rrd recording, the plant's "
                        ".npz records or a bus log (the mean delay of its commands; docs/measure.md)")


def delay_from_args(args, rate_hz: float, default: float | None) -> tuple[float | None, dict | None]:
    """The delay fraction ``--delay-us`` / ``--timing-from`` (/ ``--delay-fraction``) ask for at
    ``rate_hz`` (``default`` when none is given), and what it was read from (None: not measured)."""
    from rt_controller.timing import design_delay

    frac = getattr(args, "delay_fraction", None)
    if frac is not None:
        if not 0.0 <= frac < 1.0:
            raise UserError(f"--delay-fraction {frac:g}: must be within [0, 1)")
        return frac, None
    if getattr(args, "delay_us", None) is not None:
        d = args.delay_us
        frac = design_delay(d * 1e-6, rate_hz)
        if not (d >= 0 and frac < 1.0):
            raise UserError(f"--delay-us {d:g}: expected 0 us up to less than one period ({1e6 / rate_hz:.1f} us "
                            f"at {rate_hz:g} Hz)")
        return frac, {"delay_us": d, "source": "--delay-us"}
    if getattr(args, "timing_from", None):
        from .timing_source import delay_of

        doc = delay_of(args.timing_from, rate_hz)
        frac = design_delay(doc["delay_us"] * 1e-6, rate_hz)
        if frac >= 1.0:
            raise UserError(f"--timing-from {args.timing_from}: its commands arrived {doc['delay_us']:.1f} us after "
                            f"the tick on average, a period or more at {rate_hz:g} Hz: no loop is designed for that")
        return frac, {**doc, "source": "--timing-from"}
    return default, None


def checked_setup(controller: str, scn, args, out=sys.stderr):
    """The controller's setup for ``scn``; refuses (exit 2) a loop below the margins unless
    ``--allow-low-margin``, and says so on ``out`` when it is allowed."""
    from rt_controller.laws import setup as controller_setup

    st = controller_setup(controller, scn, getattr(args, "gains", None))
    fails = st.check(bool(getattr(args, "allow_low_margin", False)))
    if fails:
        print(f"warning: {controller} below the required margins ({'; '.join(fails)}): run anyway "
              "(--allow-low-margin)", file=out)
    return st


def say_one_at_a_time(controller: str, command: str) -> None:
    """A user's law without ``step_batch``: the batch runs it one run at a time; say so."""
    from rt_controller.laws import resolve

    entry = resolve(controller)
    if not entry.batch:
        print(f"note: {entry.short} has no step_batch(): {command} runs it one run at a time "
              "(docs/controllers.md)", file=sys.stderr)


def margins_line(dsg) -> str:
    if not getattr(dsg, "judged", True):     # a user's law without linear(): nothing to judge
        return "margins not known (the law has no linear(); docs/controllers.md)"
    m = dsg.margins
    lgm = f", lower GM {m.lower_gain_margin_db:.1f} dB" if math.isfinite(m.lower_gain_margin_db) else ""
    n = len(m.crossovers_hz or ())
    which = ""
    if n > 1 and math.isfinite(m.phase_margin_hz):      # which gain crossover the PM is the angle from -1 at
        i = min(range(n), key=lambda j: abs(m.crossovers_hz[j] - m.phase_margin_hz))
        which = f" at {m.phase_margin_hz:.0f} Hz (crossover {i + 1} of {n}; the angle from -1)"
    return (f"crossover {m.crossover_hz:.0f} Hz, GM {m.gain_margin_db:.2f} dB at {m.gain_margin_hz:.0f} Hz{lgm}, "
            f"PM {m.phase_margin_deg:.1f} deg{which}, |S|max {m.sensitivity_peak_db:.2f} dB at {m.sensitivity_peak_hz:.0f} Hz, "
            f"closed loop {'stable' if m.closed_loop_stable else 'UNSTABLE'}")


def register(sub) -> None:
    from rt_plant.spec import DEFAULT_PLANT

    p = sub.add_parser("design", help="design a controller's loop for a plant and print its margins",
                       description="Design the track-following loop of a controller for a plant file at a rate "
                                   "(gains, notches, roll-off), judged on the ZOH-discretised plant with the "
                                   "command delay: crossover, gain and phase margins, |S|max, |S| at the RRO "
                                   "harmonics (docs/design.md).")
    p.add_argument("--plant", default=DEFAULT_PLANT, help=f"plant file or shipped name (default {DEFAULT_PLANT})")
    p.add_argument("--controller", required=True, help=CONTROLLER_HELP)
    from hdd_core.limits import bounded_rate
    p.add_argument("--rate", type=bounded_rate, metavar="HZ", help="servo rate (default: the plant's)")
    add_delay_arguments(p, fraction=True)
    add_design_arguments(p, crossover=True)
    p.add_argument("--json", action="store_true", help="print the JSON document")
    p.add_argument("--plot", metavar="PNG", help="write open-loop Bode, Nyquist and sensitivity plots")
    p.set_defaults(func=cmd_design)


def cmd_design(args) -> int:
    from dataclasses import replace

    from rt_controller.design import pi_gain_limit, predict_pes
    from rt_controller.laws import setup as controller_setup
    from hdd_scenario.scenario import load_scenario
    from rt_plant.disturbance import Disturbance

    from hdd_core.output import print_json

    from hdd_core.files import plot_option, write_plot

    plot_option(args)
    scn = load_scenario("runout", plant=args.plant, rate_hz=args.rate)
    delay, measured = delay_from_args(args, scn.rate_hz, 0.2)
    scn = replace(scn, delay_fraction=delay)
    st = controller_setup(args.controller, scn, args.gains, crossover_hz=args.crossover)
    dsg = st.design
    if dsg.loop is None:
        raise UserError(f"--controller {args.controller}: design judges a law's linear part; this law has no "
                        "linear() (docs/controllers.md)")
    spec = scn.nominal_plant
    dist = Disturbance.from_runout(spec.runout, force_noise=True)
    doc = dsg.as_dict(spindle_hz=spec.spindle_hz)
    doc["delay"] = {"fraction": delay, "us": delay * 1e6 / scn.rate_hz, "measured": measured}
    doc["predicted_pes"] = None                 # an unstable loop has no stationary PES
    if dsg.margins.closed_loop_stable:
        pes = predict_pes(dsg.loop, spec, dist)
        doc["predicted_pes"] = {"three_sigma_m": pes["three_sigma_m"],
                                "three_sigma_pct_track": pes["three_sigma_pct_track"],
                                "sigma_parts_m": {k: math.sqrt(v) for k, v in pes["parts_m2"].items()},
                                "disturbance": "the plant file's [runout]: RRO, NRRO, sensor and force noise"}
    if dsg.controller == "idcarc":
        doc["pi_gain_limit"] = [pi_gain_limit(dsg, notches=True), pi_gain_limit(dsg, notches=False)]
    if args.json:
        print_json(doc)
        if args.plot:
            write_plot(args, plot_design, dsg, spec)
    else:
        delay = f" + the plant's input delay {spec.input_delay_s * 1e6:g} us" if spec.input_delay_s else ""
        print(f"{dsg.controller if st.gains is None else dsg.controller.upper()} on {spec.name} ({spec.path}) at {dsg.rate_hz:.1f} Hz, command delay "
              f"{dsg.delay_fraction:g} T{delay}: {dsg.source}")
        if measured is not None:
            print("  delay     " + delay_text(measured, dsg.delay_fraction, scn.rate_hz))
        print("  " + margins_line(dsg))
        print("  requirements (GM >= {0:g} dB, PM >= {1:g} deg, |S|max <= {2:g} dB): ".format(
            dsg.requirements.gain_margin_db, dsg.requirements.phase_margin_deg, dsg.requirements.sensitivity_peak_db)
            + ("met" if dsg.meets_requirements else "NOT met: " + "; ".join(dsg.failures)))
        for sec, vals in dsg.params.items():
            print(f"  [{sec}] " + ", ".join(f"{k} = {_g(v)}" for k, v in vals.items()))
        print("  command filter: " + ("; ".join(s.describe() for s in dsg.sections) or "none"))
        print("  |S| at the RRO harmonics: " + ", ".join(f"{r['harmonic']}x {r['S_db']:.1f} dB"
                                                       for r in doc["rro_sensitivity"][:6]))
        pp = doc["predicted_pes"]
        if pp is None:
            print("  predicted PES: none (the closed loop is unstable)")
        else:
            parts = ", ".join(f"{k} {1e9 * v:.1f} nm" for k, v in pp["sigma_parts_m"].items())
            print(f"  predicted 3σ PES (linear, the plant's disturbances): {1e9 * pp['three_sigma_m']:.1f} nm = "
                  f"{pp['three_sigma_pct_track']:.2f} % of the track pitch (1σ parts: {parts})")
        for lim in doc.get("pi_gain_limit", []):
            req = lim["rho_requirements"]
            req_txt = (f"requirements hold up to {req:.3g}" if req is not None and math.isfinite(req)
                       else f"the requirements fail already at {lim['rho_design']:.3g}")
            print(f"  IDCARC PI ratio k Γ4 / k_s {'with' if lim['notches'] else 'without'} the notches "
                  f"(k_s held; this loop: {lim['rho_design']:.3g}): {req_txt}, "
                  f"the closed loop is stable up to {lim['rho_stable']:.3g}")
        if args.plot:
            write_plot(args, plot_design, dsg, spec)
            print(f"  plot written to {args.plot}")
    return 0 if dsg.meets_requirements else 4


def delay_text(m: dict, fraction: float, rate_hz: float) -> str:
    """One line: the delay a loop is designed for and what it was read from."""
    if m.get("source") == "--delay-us":
        return f"{fraction:g} T = {m['delay_us']:g} us as asked (--delay-us), rounded to 0.01 T"
    return (f"{fraction:g} T: the mean delay of the {m['switches']} commands applied in {m['path']} ({m['kind']}), "
            f"{m['delay_us']:.1f} us after the tick (median {m['p50_us']:.1f} us, p99 {m['p99_us']:.1f} us; "
            f"{100 * m['held_share']:.2f} % of its periods held), rounded to 0.01 T")


def _g(v) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_g(x) for x in v) + "]"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def plot_design(dsg, spec, path: str) -> None:
    """Open-loop Bode, Nyquist (near -1, with the |S| = 6 dB circle) and |S|, |T|."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    loop = dsg.loop
    f = loop.grid(4000)
    L = loop.L(f)
    S = 1 / (1 + L)
    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    a = ax[0, 0]
    a.semilogx(f, 20 * np.log10(np.abs(L)), lw=1)
    a.axhline(0, color="k", lw=0.6)
    a.axhline(-dsg.requirements.gain_margin_db, color="r", lw=0.6, ls="--", label=f"-{dsg.requirements.gain_margin_db:g} dB")
    for s in dsg.sections:
        if s.kind == "notch":
            a.axvline(s.f_hz, color="g", lw=0.6, ls=":")
    a.set(ylabel="|L| [dB]", title=f"{dsg.controller.upper()} on {spec.name} at {dsg.rate_hz:.0f} Hz: open loop L(z)",
          ylim=(-60, 60))
    a.legend(loc="upper right")
    a.grid(True, which="both", alpha=0.3)
    a = ax[1, 0]
    ph = np.degrees(np.unwrap(np.angle(L)))
    ph -= 360 * np.round((ph[0] + 180) / 360)
    a.semilogx(f, ph, lw=1)
    a.axhline(-180, color="k", lw=0.6)
    a.set(xlabel="frequency [Hz]", ylabel="arg L [deg]", ylim=(-720, 90))
    a.grid(True, which="both", alpha=0.3)
    a = ax[0, 1]
    a.plot(L.real, L.imag, lw=1, label="L(e^{jwT})")
    a.plot(L.real, -L.imag, lw=0.5, color="C0", alpha=0.4)
    th = np.linspace(0, 2 * np.pi, 400)
    r = 10 ** (-dsg.requirements.sensitivity_peak_db / 20)
    a.plot(-1 + r * np.cos(th), r * np.sin(th), "r--", lw=0.8, label=f"|S| = {dsg.requirements.sensitivity_peak_db:g} dB")
    a.plot([-1], [0], "r+", ms=10)
    a.set(xlim=(-3, 1.5), ylim=(-2.5, 2.5), xlabel="Re L", ylabel="Im L", title="Nyquist (near -1)", aspect="equal")
    a.legend(loc="lower right")
    a.grid(True, alpha=0.3)
    a = ax[1, 1]
    a.semilogx(f, 20 * np.log10(np.abs(S)), lw=1, label="|S|")
    a.semilogx(f, 20 * np.log10(np.abs(L * S)), lw=0.8, label="|T|")
    a.axhline(dsg.requirements.sensitivity_peak_db, color="r", lw=0.6, ls="--", label=f"{dsg.requirements.sensitivity_peak_db:g} dB")
    rro = dsg.rro_sensitivity(spec.spindle_hz)
    a.plot([r["f_hz"] for r in rro], [r["S_db"] for r in rro], "k.", label="RRO harmonics")
    m = dsg.margins
    a.set(xlabel="frequency [Hz]", ylabel="[dB]", ylim=(-80, 20),
          title=f"fc {m.crossover_hz:.0f} Hz, GM {m.gain_margin_db:.1f} dB, PM {m.phase_margin_deg:.0f} deg, "
                f"|S|max {m.sensitivity_peak_db:.1f} dB")
    a.legend(loc="lower right")
    a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
