"""``hdd-hil measure``: a running loop measured the way a drive engineer measures it, through
the rig (docs/measure.md), and ``hdd-hil calibrate``: this rig's command delay measured and
kept for the loops designed on it.

``measure`` runs the ``measure`` scenario (track following under the plant's runout and
noise) offline, in lockstep or in real time; the plant adds a known excitation to the current
it applies (``python -m rt_plant --excite SPEC``) and records it with the command it received
and the position. The loop is estimated from those plant-side records alone
(:mod:`rt_controller.loopmeasure`), so any controller process the launcher can start is
measured the same way; the design layer's prediction for the delay the run had stands beside
it. The controller is taken as ``run`` takes it (``--controller``, ``--gains``).

Exit status: 0 measured (the track held); 2 a mistake in an option; 3 the run failed; 4 the
track was not held during the measurement (a sample beyond the off-track level); 5 likewise
after the rig itself could not hold real time.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

from hdd_core.errors import EXIT_RIG, EXIT_RUN_FAILED, EXIT_VERDICT, UserError

MODES = ("realtime", "lockstep", "offline")
SCENARIO = "measure"


def _seconds(text: str) -> float:
    import argparse
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not 0 < v <= 600:
        raise argparse.ArgumentTypeError(f"{text}: expected > 0 and <= 600 s")
    return v


#: a lockstep node waits this long for its peer by default (no deadline there; a stall is harmless)
LOCKSTEP_TIMEOUT_S = 20.0


def register(sub) -> None:
    from hdd_core.limits import Range, bounded_rate, option, parse_seed
    from bridge.rtnode import add_timing_args
    from .cli_design import CONTROLLER_HELP

    from .cli_design import add_delay_arguments, add_design_arguments

    p = sub.add_parser("measure", help="the loop measured through the rig: L, S, T, margins vs the design's",
                       description="Measure a controller's loop as it runs (docs/measure.md): the plant adds a known "
                                   "excitation to the current it applies; L, S and T are estimated from the plant's "
                                   "records up to Nyquist, with the measured crossover, GM, PM and |S|max beside the "
                                   "design layer's prediction for the delay the run measured.")
    p.add_argument("--controller", required=True,
                   help="the controller, as run takes it: " + CONTROLLER_HELP + ", or external: a controller process "
                        "of its own on the servo bus (--dut-cmd, docs/dut.md)")
    p.add_argument("--dut-cmd", metavar="'CMD ARGS'",
                   help="with --controller external: start the controller under test with this command (as run)")
    p.add_argument("--predict", metavar="LAW",
                   help="the design whose prediction stands beside the measurement (default: the controller's own; "
                        "an external controller has none unless named, e.g. msc for examples/c_dut)")
    p.add_argument("--plant", help="plant file or shipped name (default: the scenario's, idcarc_drive)")
    p.add_argument("--mode", choices=MODES, default="realtime",
                   help="realtime (default): the two-process loop on the clock; lockstep: each command awaited "
                        "(= offline bit for bit); offline: one process")
    p.add_argument("--excite", choices=("multisine", "sweep"), default="multisine",
                   help="the excitation: a multisine (default) or a periodic logarithmic sweep, on the same lines")
    p.add_argument("--amplitude", type=option(Range(0.0, 10.0, "A", "an rms current", lo_open=True)), metavar="A",
                   help="its rms current in A (default: the level at which the predicted 3σ PES during the "
                        "measurement is 15 %% of the track pitch, the write-inhibit level)")
    p.add_argument("--periods", type=option(Range(2, 10_000, "", "periods of the excitation", integer=True)), metavar="N",
                   help="periods of the excitation averaged (default 40: about 4 s at 19.9 kHz)")
    p.add_argument("--rate", type=bounded_rate, metavar="HZ", help="servo rate (default: the plant's)")
    p.add_argument("--seed", type=parse_seed, help="plant noise seed (default: the scenario's)")
    p.add_argument("--bus", default="auto", help="bus, as for run (default auto)")
    p.add_argument("--timeout", type=_seconds, default=None, metavar="S",
                   help="a node gives up when its peer is silent this long (default: 2 s in real time, 20 s in "
                        "lockstep, where a loaded machine may stall a process for seconds without harm)")
    add_timing_args(p)
    add_delay_arguments(p)
    add_design_arguments(p)
    p.add_argument("--json", action="store_true", help="print the JSON document (measured and predicted figures, "
                                                       "the frequency points)")
    p.add_argument("--plot", metavar="PNG", help="write measured against predicted Bode, |S| and |T|, and Nyquist")
    p.set_defaults(func=cmd_measure)

    p = sub.add_parser("calibrate", help="this rig's command delay, measured and kept for delay_fraction = \"rig\"",
                       description="A short real-time run (the timing scenario) that measures when the commands "
                                   "reach the plant on this machine and keeps the mean delay for the scenarios that say "
                                   "delay_fraction = \"rig\" (docs/measure.md).")
    p.add_argument("--controller", default="idcarc", help="the controller of the run (default idcarc): " + CONTROLLER_HELP)
    p.add_argument("--rate", type=bounded_rate, metavar="HZ", help="servo rate (default: the plant's)")
    p.add_argument("--duration", type=option(Range(0.05, 60.0, "s", "a calibration run")), default=0.5, metavar="S",
                   help="run length (default 0.5 s)")
    p.add_argument("--bus", default="auto", help="bus, as for run (default auto)")
    add_timing_args(p)
    p.add_argument("--json", action="store_true", help="print the JSON document")
    p.set_defaults(func=cmd_calibrate)


# ----------------------------------------------------------------------------- calibrate
def calibrate(*, controller: str = "idcarc", rate_hz: float | None = None, duration_s: float = 0.5, bus: str = "auto",
              rt: str = "auto", wait: str = "sleep", spin_us=None, sleep_share=None, save: bool = True,
              on_bus=None) -> dict:
    """A real-time run of the ``timing`` scenario: the mean delay of its commands (the delay of
    every switch of the plant's input after its sample's tick), kept for ``delay_fraction =
    "rig"`` (:mod:`hdd_core.rigtiming`) unless ``save`` is false."""
    import datetime

    import numpy as np

    from hdd_core import rigtiming
    from rt_controller import timing as tm

    from .launcher import RunFailed, RunRequest, run

    if not 0.05 <= duration_s <= 60:
        raise UserError(f"--duration {duration_s:g}: a calibration runs 0.05 .. 60 s")
    from rt_controller.laws import setup as controller_setup
    from hdd_scenario.scenario import load_scenario

    controller_setup(controller, load_scenario("timing", rate_hz=rate_hz))   # a bad controller: before the run
    req = RunRequest(controller=controller, scenario="timing", mode="realtime", rate_hz=rate_hz, duration_s=duration_s,
                     bus=bus, rt=rt, wait=wait, spin_us=spin_us, sleep_share=sleep_share)
    try:
        res = run(req, on_bus=on_bus)
    except RunFailed as exc:
        raise RunFailed(f"the calibration run failed: {exc.reason}", exc.summary) from None
    pc, n = res.plant, int(res.plant_meta.get("n_run", 0))
    sch = tm.from_plant_records({k: np.asarray(v)[:n] for k, v in pc.items()}, n)
    doc = tm.delay_summary(tm.switch_delays(sch), 1.0 / res.scenario.rate_hz, n)
    s = res.summary
    doc.update(delay_fraction=tm.design_delay(doc["delay_us"] * 1e-6, res.scenario.rate_hz),
               misses=s["timing"]["deadline_misses"], miss_rate=s["timing"]["miss_rate"],
               round_trip_us=s["timing"]["round_trip_us"], bus=res.bus.spec, duration_s=duration_s,
               measured=datetime.datetime.now().isoformat(timespec="seconds"), source="hdd-hil calibrate",
               rt=(s["details"].get("plant") or {}).get("rt"))
    doc["saved_to"] = str(rigtiming.save(doc)) if save else None
    return doc


def calibration_text(doc: dict) -> str:
    return (f"the commands reached the plant {doc['delay_us']:.1f} µs after the tick on average "
            f"({doc['delay_fraction']:g} T at {doc['rate_hz']:.1f} Hz; median {doc['p50_us']:.1f} µs, p99 "
            f"{doc['p99_us']:.1f} µs, {doc['misses']} of {doc['periods']} periods missed) in a "
            f"{doc['duration_s']:g} s real-time run on {doc['bus']}")


def cmd_calibrate(args) -> int:
    from hdd_core.output import print_json

    from .launcher import RunFailed

    from .cli_run import check_specs

    check_specs(args)
    info = sys.stderr if args.json else sys.stdout
    try:
        doc = calibrate(controller=args.controller, rate_hz=args.rate, duration_s=args.duration, bus=args.bus,
                        rt=args.rt, wait=args.wait, spin_us=args.spin_us, sleep_share=args.sleep_share,
                        on_bus=lambda c: print(f"bus: {c.reason}", file=info, flush=True))
    except RunFailed as exc:
        print(f"hdd-hil: {exc.reason}", file=sys.stderr)
        return EXIT_RUN_FAILED
    if args.json:
        print_json(doc)
        return 0
    print("rig       " + calibration_text(doc))
    print(f"kept      {doc['saved_to']}: scenarios with delay_fraction = \"rig\" are designed for it"
          if doc["saved_to"] else "kept      nowhere: no writable cache directory ($HDD_HIL_CACHE)")
    return 0


# ----------------------------------------------------------------------------- measure
def measure(*, controller: str, mode: str = "realtime", plant: str | None = None, kind: str = "multisine",
            amplitude: float | None = None, periods: int | None = None, rate_hz: float | None = None,
            seed: int | None = None, bus: str = "auto", gains: str | None = None, allow_low_margin: bool = False,
            delay_fraction: float | None = None, rt: str = "auto", wait: str = "sleep", spin_us=None,
            sleep_share=None, dut_cmd: str | None = None, predict: str | None = None,
            timeout_s: float | None = None, on_bus=None,
            warn=sys.stderr) -> tuple[dict, object]:
    """Measure ``controller``'s loop (module doc): the JSON-ready document and the analysis
    (with its ``_estimate`` for a plot). ``delay_fraction``: the delay the loop is designed for
    (None: the scenario's). ``predict``: the law whose design is the prediction (None: the
    controller's own; an external controller then has none and needs ``amplitude``)."""
    import numpy as np

    from types import SimpleNamespace

    from rt_controller import loopmeasure as lm
    from hdd_scenario.scenario import load_scenario
    from rt_controller.simulate import run_closed_loop

    from .cli_design import checked_setup
    from .launcher import RunRequest, run

    from .launcher import EXTERNAL

    if mode not in MODES:
        raise UserError(f"--mode {mode!r}: choose one of {', '.join(MODES)}")
    external = controller.lower() == EXTERNAL
    if external and mode == "offline":
        raise UserError("--controller external --mode offline: an external controller runs on the bus "
                        "(--mode realtime or lockstep)")
    if dut_cmd is not None and not external:
        raise UserError("--dut-cmd needs --controller external")
    scn0 = load_scenario(SCENARIO, plant=plant, rate_hz=rate_hz, delay_fraction=delay_fraction)
    law = predict or (None if external else controller)
    st = None
    if law is not None:
        st = checked_setup(law, scn0, SimpleNamespace(gains=gains, allow_low_margin=allow_low_margin), out=warn)
    elif amplitude is None:
        raise UserError("--controller external without --predict LAW: no design to choose the excitation's level "
                        "from; give --amplitude A (or --predict, e.g. msc for examples/c_dut)")
    if st is not None and st.design.loop is None and amplitude is None:     # a user's law without linear()
        raise UserError(f"--controller {law}: the law has no linear(), so no design to choose the excitation's "
                        "level from; give --amplitude A")
    pl = lm.plan(scn0, st.design.loop if st is not None else None, kind, amplitude, periods or lm.PERIODS)
    exc = pl["excitation"]
    if pl["peak_a"] > scn0.plant.current_limit:
        raise UserError(f"--amplitude {exc.rms:g}: its peak {pl['peak_a']:g} A exceeds the amplifier limit "
                        f"{scn0.plant.current_limit:g} A")
    duration = pl["n_steps"] / scn0.rate_hz
    scn = load_scenario(SCENARIO, plant=plant, rate_hz=rate_hz, duration_s=duration, delay_fraction=delay_fraction)
    assert scn.n_steps == pl["n_steps"], (scn.n_steps, pl["n_steps"])
    run_doc = None
    if mode == "offline":
        rec = run_closed_loop(scn, law, seed=seed, setup=st, excitation=exc.signal(scn.n_steps))
        cols = dict(d=rec.excitation, u_c=rec.u, y_m=rec.y_m, target=rec.target)
        n_run, rig = rec.n_valid, None
        run_doc = {"samples": int(rec.n_valid), "bus": None}
    else:
        req = RunRequest(controller=controller, scenario=SCENARIO, mode=mode, rate_hz=rate_hz, duration_s=duration,
                         bus=bus, seed=seed, plant=plant, rt=rt, wait=wait, spin_us=spin_us, sleep_share=sleep_share,
                         delay_fraction=delay_fraction, plant_args=["--excite", exc.spec()],
                         controller_args=["--gains", gains] if gains and not external else [], dut_cmd=dut_cmd,
                         timeout_s=timeout_s or (LOCKSTEP_TIMEOUT_S if mode == "lockstep" else 2.0))
        res = run(req, on_bus=on_bus)
        pc, n_run = res.plant, int(res.plant_meta.get("n_run", 0))
        if res.record is None or n_run < scn.n_steps:
            from .launcher import RunFailed
            raise RunFailed(f"the measurement run ended after {n_run} of {scn.n_steps} samples: "
                            f"{res.summary.get('reason')}", res.summary)
        rec = res.record
        cols = dict(d=pc["excitation"][:n_run], u_c=pc["u"][:n_run], y_m=rec.y_m, target=rec.target,
                    src=pc["applied_seq"][:n_run], tau=pc["tau"][:n_run])
        s = res.summary
        rig = (s.get("rig") or {}).get("reason")
        exc_meta = res.plant_meta.get("excitation") or {}
        run_doc = {"samples": n_run, "bus": res.bus.spec, "verdict": s["verdict"], "timing": s["timing"],
                   "misses": (s["details"].get("misses") or {}).get("counts"), "rig": s.get("rig"),
                   "excitation_steps": exc_meta.get("steps"), "plant_rt": (s["details"].get("plant") or {}).get("rt")}
        if not np.array_equal(cols["d"], exc.signal(n_run)):      # the bookkeeping: what the plant added
            raise UserError("the plant's recorded excitation differs from the one asked for (a plant of another "
                            "version?)")
    try:
        doc = lm.analyse(exc, loop=st.design.loop if st is not None else None, scn=scn, mode=mode, **cols)
    except ValueError as exc_:
        from .launcher import RunFailed
        raise RunFailed(f"nothing to measure: {exc_}" + (f" ({rig})" if rig else ""), None) from None
    doc.update(controller=(f"external ({dut_cmd or 'already on the bus'})" if external else st.controller),
               prediction_from=None if st is None else st.controller, plant=scn.plant.name, rate_hz=scn.rate_hz,
               designed_for=None if st is None else
               {"delay_fraction": scn.delay_fraction, "delay_us": 1e6 * scn.delay_fraction / scn.rate_hz,
                "margins": {k: getattr(st.design.margins, k) for k in lm.FIGURES}},
               plan={"level": pl["level"], "noise_corner_hz": pl["noise_corner_hz"], "peak_a": pl["peak_a"],
                     "pes_predicted": pl["pes_predicted"], "duration_s": duration},
               run=run_doc, rig_reason=rig)
    return doc, st


def public(doc: dict) -> dict:
    """The document without the analysis' internals (``_`` keys)."""
    return {k: v for k, v in doc.items() if not k.startswith("_")}


def _fig(key: str, v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return {"crossover_hz": f"{v:.0f} Hz", "gain_margin_db": f"{v:.2f} dB", "phase_margin_deg": f"{v:.1f}°",
            "sensitivity_peak_db": f"{v:.2f} dB"}[key]


def _diff(key: str, v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return {"crossover_hz": f"{100 * v:+.1f} %", "gain_margin_db": f"{v:+.2f} dB", "phase_margin_deg": f"{v:+.1f}°",
            "sensitivity_peak_db": f"{v:+.2f} dB"}[key]


NAMES = {"crossover_hz": "crossover", "gain_margin_db": "GM", "phase_margin_deg": "PM", "sensitivity_peak_db": "|S|max"}


def format_measurement(doc: dict) -> str:
    """The readable report of :func:`measure`'s document."""
    from rt_controller.loopmeasure import FIGURES

    ex, pes, dl, pp = doc["excitation"], doc["pes"], doc["delay"], doc["plan"]["pes_predicted"]
    dsg = doc["designed_for"]
    name = doc["controller"] if doc["controller"].startswith("external") else doc["controller"].upper()
    lines = [f"measure   {name} on {doc['plant']} at {doc['rate_hz']:.1f} Hz, {doc['mode']}; "
             + ("no design to predict it from (--predict LAW)" if dsg is None else
                f"the prediction: the {doc['prediction_from'].upper()} loop designed for {dsg['delay_fraction']:g} T "
                f"({dsg['delay_us']:.1f} µs)"),
             f"excite    {ex['description']}; {ex['periods_averaged']} periods averaged"
             + (f" ({ex['periods_rejected']} rejected: a stall of the rig, 5 periods or more without a command, or "
                "the head off track in them or the period before)" if ex.get("periods_rejected") else "") + "; peak "
             f"{1e3 * doc['plan']['peak_a']:.1f} mA; level: {doc['plan']['level']}",
             f"PES       during the measurement 3σ {pes['three_sigma_pct']:.2f} % of the track pitch "
             + ("" if not math.isfinite(pp['three_sigma_pct']) else
                f"(predicted {pp['three_sigma_pct']:.1f} %: the plant's {pp['plant_three_sigma_pct']:.1f} %, the "
                f"excitation's {pp['excitation_three_sigma_pct']:.1f} %)")
             + f", max {pes['max_pct']:.1f} %, "
             f"{100 * pes['beyond_write_inhibit_share']:.2f} % of the samples beyond the 15 % write-inhibit level: "
             + ("the track was held" if pes["held"] else f"the track was NOT held ({pes['offtrack_samples']} samples "
                                                        "beyond the off-track level)")]
    if dl.get("fixed"):
        lines.append(f"delay     fixed at {dl['delay_periods']:g} T ({dl['delay_us']:.1f} µs): the prediction is "
                     "the loop as designed")
    else:
        lines.append(f"delay     the commands switched the input {dl['delay_us']:.1f} µs after their tick on average "
                     f"({dl['delay_periods']:.3f} T; median {dl['p50_us']:.1f} µs, p99 {dl['p99_us']:.1f} µs, "
                     f"{100 * dl['held_share']:.2f} % of the periods held): the prediction is the loop with the "
                     "plant averaged over these delays")
    ag = doc["agreement"]
    if ag is None:
        sd = doc["measurement_std"]
        lines.append(f"          {'':10}{'measured':>11}{'±1σ':>9}")
        for k in FIGURES:
            v = sd[k]
            sd_s = "-" if v is None or not math.isfinite(v) else (f"{100 * v:.1f} %" if k == "crossover_hz"
                                                                 else f"{v:.2f}")
            lines.append(f"          {NAMES[k]:10}{_fig(k, doc['measured'][k]):>11}{sd_s:>9}")
    else:
        lines.append(f"          {'':10}{'measured':>11}{'predicted':>11}{'difference':>12}{'±1σ':>9}{'tolerance':>11}")
    for k in (FIGURES if ag is not None else ()):
        a = ag[k]
        tol = a["tolerance"]
        tol_s = "-" if tol is None else (f"{100 * tol:g} %" if k == "crossover_hz" else
                                         f"{tol:g} dB" if k == "gain_margin_db" else f"{tol:g}°")
        sd = a["measurement_std"]
        sd_s = "-" if sd is None or not math.isfinite(sd) else (f"{100 * sd:.1f} %" if k == "crossover_hz" else
                                                               f"{sd:.2f}")
        verdict = "" if a["within"] is None else ("  within" if a["within"] else "  OUTSIDE")
        lines.append(f"          {NAMES[k]:10}{_fig(k, doc['measured'][k]):>11}{_fig(k, doc['predicted'][k]):>11}"
                     f"{_diff(k, a['difference']):>12}{sd_s:>9}{tol_s:>11}{verdict}")
    d = doc["design"] or {}
    if d:
        lines.append(f"design    at {d['delay_periods']:.3f} T (the design layer's own grid): crossover "
                 f"{_fig('crossover_hz', d['crossover_hz'])}, GM {_fig('gain_margin_db', d['gain_margin_db'])}, PM "
                 f"{_fig('phase_margin_deg', d['phase_margin_deg'])}, |S|max "
                     f"{_fig('sensitivity_peak_db', d['sensitivity_peak_db'])}")
    used = [p["freq_hz"] for p in doc["points"] if p["used"]]
    lines.append(f"lines     {doc['lines_used']} of {ex['lines']} used"
                 + (f", {used[0]:.0f} Hz .. {used[-1]:.0f} Hz" if used else "")
                 + " (both the command and the applied current cohere with d, >= 0.5); the predicted figures are "
                   "read off the same lines")
    if ag is not None:
        lines.append("agreement " + ("within the " if ag["within_tolerance"] else "NOT within the ")
                     + f"{ag['mode']} tolerances (crossover, GM, PM)")
    r = doc.get("run") or {}
    if r.get("timing"):
        t = r["timing"]
        lines.append(f"run       {r['samples']} samples on {r['bus']}, {t['deadline_misses']} deadline misses "
                     f"({100 * t['miss_rate']:.2f} %), round trip p50 {t['round_trip_us']['p50']:.1f} µs")
    if doc.get("rig_reason"):
        lines.append(f"rig       {doc['rig_reason']}")
    return "\n".join(lines)


def cmd_measure(args) -> int:
    from hdd_core.output import print_json
    from hdd_scenario.scenario import load_scenario

    from .cli_design import delay_from_args, delay_text
    from .launcher import RunFailed

    from hdd_core.files import plot_option, write_plot

    from .cli_run import check_specs

    plot_option(args)               # the plot's path and the bus spec before any work
    check_specs(args)
    info = sys.stderr if args.json else sys.stdout
    rate = load_scenario(SCENARIO, plant=args.plant, rate_hz=args.rate).rate_hz
    delay, measured = delay_from_args(args, rate, None)
    if measured is not None:
        print("design    " + delay_text(measured, delay, rate), file=info)
    try:
        doc, st = measure(controller=args.controller, mode=args.mode, plant=args.plant, kind=args.excite,
                          amplitude=args.amplitude, periods=args.periods, rate_hz=args.rate, seed=args.seed,
                          bus=args.bus, gains=args.gains, allow_low_margin=args.allow_low_margin,
                          delay_fraction=delay, rt=args.rt, wait=args.wait, spin_us=args.spin_us,
                          sleep_share=args.sleep_share, dut_cmd=args.dut_cmd, predict=args.predict, timeout_s=args.timeout,
                          on_bus=lambda c: print(f"bus: {c.reason}", file=info, flush=True))
    except RunFailed as exc:
        print(f"hdd-hil: run failed: {exc.reason}", file=sys.stderr)
        return EXIT_RUN_FAILED
    if args.json:
        print_json(public(doc))
    else:
        print(format_measurement(doc))
    if args.plot:
        write_plot(args, plot_measurement, doc, st.design.loop if st is not None else None)
        if not args.json:
            print(f"plot      {args.plot}")
    if doc["pes"]["held"]:
        return 0
    return EXIT_RIG if doc.get("rig_reason") else EXIT_VERDICT


def plot_measurement(doc: dict, loop, path) -> Path:
    """Measured (dots) against predicted (lines): |L| and arg L, |S| and |T|, Nyquist of L near -1."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from rt_controller.loopmeasure import predicted_L

    est, (centres, weights) = doc["_estimate"], doc["_delays"]
    if loop is not None:
        f = loop.grid(1500)
        Lp = predicted_L(loop, f, centres, weights)
    else:                       # nothing predicted: the measured points alone
        f = est.f_hz
        Lp = np.full(f.size, np.nan + 0j)
    Sp = 1 / (1 + Lp)
    u = est.used
    fm, Lm = est.f_hz, est.L
    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    title = (f"{doc['controller'].upper()} on {doc['plant']}, {doc['mode']}: measured (dots) vs predicted (line)")
    a = ax[0, 0]
    a.semilogx(f, 20 * np.log10(np.abs(Lp)), lw=1, label="predicted")
    a.semilogx(fm[u], 20 * np.log10(np.abs(Lm[u])), "o", ms=4, label="measured")
    a.semilogx(fm[~u], 20 * np.log10(np.abs(Lm[~u])), "x", ms=4, color="0.6", label="not used: coherence < 0.5")
    a.axhline(0, color="k", lw=0.6)
    a.set(ylabel="|L| [dB]", title=title, ylim=(-60, 60))
    a.legend(loc="upper right", fontsize=8)
    a.grid(True, which="both", alpha=0.3)
    a = ax[1, 0]
    phm = np.degrees(np.angle(Lm))
    if loop is not None:
        php = np.degrees(np.unwrap(np.angle(Lp)))
        php -= 360 * np.round((php[0] + 180) / 360)
        phm = phm + 360 * np.round((np.interp(fm, f, php) - phm) / 360)     # the branch of the prediction's unwrap
    else:
        php = np.full(f.size, np.nan)
        phm = np.degrees(np.unwrap(np.angle(Lm)))
        phm -= 360 * np.round((phm[0] + 180) / 360)
    a.semilogx(f, php, lw=1)
    a.semilogx(fm[u], phm[u], "o", ms=4)
    a.axhline(-180, color="k", lw=0.6)
    a.set(xlabel="frequency [Hz]", ylabel="arg L [deg]", ylim=(-720, 90))
    a.grid(True, which="both", alpha=0.3)
    a = ax[0, 1]
    a.plot(Lp.real, Lp.imag, lw=1, label="predicted")
    a.plot(Lm[u].real, Lm[u].imag, "o", ms=4, label="measured")
    th = np.linspace(0, 2 * np.pi, 400)
    r = 10 ** (-6 / 20)
    a.plot(-1 + r * np.cos(th), r * np.sin(th), "r--", lw=0.8, label="|S| = 6 dB")
    a.plot([-1], [0], "r+", ms=10)
    a.set(xlim=(-3, 1.5), ylim=(-2.5, 2.5), xlabel="Re L", ylabel="Im L", title="Nyquist (near -1)", aspect="equal")
    a.legend(loc="lower right", fontsize=8)
    a.grid(True, alpha=0.3)
    a = ax[1, 1]
    a.semilogx(f, 20 * np.log10(np.abs(Sp)), lw=1, label="|S| predicted")
    a.semilogx(f, 20 * np.log10(np.abs(Lp * Sp)), lw=1, label="|T| predicted")
    a.semilogx(fm[u], 20 * np.log10(np.abs(est.S[u])), "o", ms=4, label="|S| measured")
    a.semilogx(fm[u], 20 * np.log10(np.abs(est.T[u])), "s", ms=3, label="|T| measured")
    a.axhline(6, color="r", lw=0.6, ls="--")
    m, pr = doc["measured"], doc["predicted"]
    a.set(xlabel="frequency [Hz]", ylabel="[dB]", ylim=(-60, 15),
          title=f"measured: fc {m['crossover_hz']:.0f} Hz, GM {m['gain_margin_db']:.2f} dB, PM "
                f"{m['phase_margin_deg']:.1f}°, |S|max {m['sensitivity_peak_db']:.2f} dB\n"
                + ("no prediction" if pr is None else
                   f"predicted: fc {pr['crossover_hz']:.0f} Hz, GM {pr['gain_margin_db']:.2f} dB, PM "
                   f"{pr['phase_margin_deg']:.1f}°, |S|max {pr['sensitivity_peak_db']:.2f} dB"))
    a.legend(loc="lower right", fontsize=8)
    a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
