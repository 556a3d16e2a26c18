"""``hdd-hil tolerance``: how much command delay, arrival jitter and lost commands a controller
tolerates, offline and deterministic (rt_controller/tolerance.py, docs/tolerance.md).

Exit status: 0 the curve was computed (whatever its verdicts: it is a report); 2 a user
mistake.
"""
from __future__ import annotations

import argparse
import math

from hdd_core.errors import EXIT_OK, UserError

MAX_POINTS = 400


def parse_range(text: str) -> list[float]:
    """``A:B:STEP`` (periods, 0 <= A <= B <= 50) -> the points A, A + STEP, ... <= B."""
    parts = text.split(":")
    try:
        a, b, st = (float(v) for v in parts) if len(parts) == 3 else (None, None, None)
    except ValueError:
        a = None
    if a is None or not all(math.isfinite(v) for v in (a, b, st)):
        raise argparse.ArgumentTypeError(f"{text!r}: expected A:B:STEP, three numbers (periods), e.g. 0.2:3:0.2")
    if not (0 <= a <= b <= 50 and st > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected 0 <= A <= B <= 50 periods and STEP > 0")
    n = int(math.floor((b - a) / st + 1e-9)) + 1
    if n > MAX_POINTS:
        raise argparse.ArgumentTypeError(f"{text!r}: {n} points, at most {MAX_POINTS}")
    return [round(a + i * st, 12) for i in range(n)]


def _list(lo: float, hi: float, what: str):
    def parse(text: str) -> list[float]:
        try:
            vals = [float(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected a comma-separated list of numbers") from None
        if not vals or len(vals) > MAX_POINTS:
            raise argparse.ArgumentTypeError(f"{text!r}: expected 1 .. {MAX_POINTS} values")
        bad = [v for v in vals if not (math.isfinite(v) and lo <= v <= hi)]
        if bad:
            raise argparse.ArgumentTypeError(f"{bad[0]:g}: {what} must lie within {lo:g} .. {hi:g}")
        return vals
    return parse


def register(sub) -> None:
    from .cli_design import add_design_arguments
    from hdd_core.limits import bounded_duration, bounded_rate, parse_seed

    p = sub.add_parser("tolerance", help="command delay, jitter and lost-command tolerance (offline)",
                       description="Every point one run of a batch on the nominal plant (same noise): the "
                                   "command delay (periods after the tick, beyond one period too), the jitter of "
                                   "the arrival time (U(0, J) on the design's delay) or the rate of lost commands "
                                   "(the plant holds the previous one); per point the verdict, 3 sigma PES, e_M "
                                   "and settle time, and beside the curve the delay at which the design layer "
                                   "predicts the margins run out (docs/tolerance.md).")
    p.add_argument("--controller", required=True, help="arc, dcarc, idcarc or msc")
    p.add_argument("--scenario", required=True, help="scenario TOML file or shipped name")
    p.add_argument("--plant", help="plant file or name (default: the scenario's)")
    p.add_argument("--rate", type=bounded_rate, metavar="HZ", help="servo rate (default: the scenario's)")
    p.add_argument("--duration", type=bounded_duration, metavar="S", help="run length (default: the scenario's)")
    p.add_argument("--seed", type=parse_seed, help="noise and timing seed (default: the scenario's)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--delay", type=parse_range, metavar="A:B:STEP",
                   help="command delays in periods, e.g. 0.2:3:0.2 (0.2 = the scenarios' design delay)")
    g.add_argument("--jitter-us", type=_list(0.0, 1e5, "jitter"), metavar="LIST",
                   help="arrival jitter J in us (arrivals at the design delay + U(0, J)), e.g. 0,10,20,50")
    g.add_argument("--drop", type=_list(0.0, 1.0, "a drop rate"), metavar="LIST",
                   help="rates of lost commands, e.g. 0,0.01,0.05,0.2")
    p.add_argument("--timing-from", metavar="FILE",
                   help="start every point from a real run's arrival times (.rrd, plant .npz records or a bus log) "
                        "instead of the fixed design delay")
    add_design_arguments(p)
    p.add_argument("--json", action="store_true", help="print the JSON document")
    p.add_argument("--plot", metavar="PNG", help="write the tolerance curve (3 sigma PES and e_M, predicted limits)")
    p.set_defaults(func=cmd_tolerance)


def _f(v, spec) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def cmd_tolerance(args) -> int:
    from rt_controller.tolerance import plot, tolerance

    from hdd_core.output import print_json

    from .cli_design import checked_setup, margins_line
    from .cli_design import scenario_from_args as _scenario

    from hdd_core.files import plot_option, write_plot

    kind, values = (("delay", args.delay) if args.delay is not None else ("jitter", args.jitter_us)
                    if args.jitter_us is not None else ("drop", args.drop))
    plot_option(args)
    scn = _scenario(args)
    if kind == "jitter" and max(values) * 1e-6 * scn.rate_hz > 50:
        raise UserError(f"--jitter-us {max(values):g}: more than 50 periods at {scn.rate_hz:g} Hz")
    st = checked_setup(args.controller, scn, args)
    arrivals = source = None
    if args.timing_from:
        from .timing_source import load_arrivals
        arrivals, source = load_arrivals(args.timing_from, scn)
    doc = tolerance(scn, args.controller, kind, values, setup=st, seed=args.seed, arrivals=arrivals,
                    timing_source=source)
    if args.json:
        print_json(doc)
        if args.plot:
            write_plot(args, plot, doc)
        return EXIT_OK
    unit = {"delay": "T", "jitter": "µs", "drop": ""}[kind]
    print(f"{doc['controller']} on {scn.name}, plant {scn.plant.name}, {scn.rate_hz:.1f} Hz (T = {doc['period_us']:.2f} µs), "
          f"{kind} tolerance, {len(values)} runs in one batch, seed {doc['seed']}")
    print(f"  loop      {margins_line(st.design)} (designed for a delay of {doc['design_delay_fraction']:g} T)")
    if source:
        print(f"  timing    every point starts from {source}")
    lim = doc["prediction"]["delay_periods"]
    print(f"  design    margins run out at a delay of {_f(lim['requirements_fail_at'], '.3f')} T, closed loop "
          f"unstable from {_f(lim['unstable_at'], '.3f')} T" + (
              f" (jitter: {_f(doc['prediction']['jitter_us']['requirements_fail_at'], '.1f')} µs / "
              f"{_f(doc['prediction']['jitter_us']['unstable_at'], '.1f')} µs on the worst-case delay, unstable at "
              f"{_f(doc['prediction']['jitter_us_mean_delay']['unstable_at'], '.1f')} µs on the mean delay)"
              if kind == "jitter" else ""))
    head = f"  {kind + (' [' + unit + ']' if unit else ''):>12} {'verdict':>7} {'3σ PES':>9} {'e_M':>9} {'settle':>9}"
    if kind == "delay":
        head += f" {'GM':>7} {'PM':>7} {'|S|max':>7}"
    head += "  reason"
    print(head)
    units = f"  {'':>12} {'':>7} {'[% pitch]':>9} {'[µm]':>9} {'[ms]':>9}" + (
        f" {'[dB]':>7} {'[°]':>7} {'[dB]':>7}" if kind == "delay" else "")
    print(units)
    for p in doc["points"]:
        line = (f"  {p['value']:12.4g} {p['verdict']:>7} {_f(p['three_sigma_pct_track'], '9.2f'):>9} "
                f"{_f(None if p['e_M'] is None or not math.isfinite(p['e_M']) else p['e_M'] * 1e6, '9.4f'):>9} "
                f"{_f(None if p['settle_time_s'] is None or not math.isfinite(p['settle_time_s']) else p['settle_time_s'] * 1e3, '9.2f'):>9}")
        if kind == "delay":
            m = p["predicted"]
            line += (f" {_f(m['gain_margin_db'], '7.2f'):>7} {_f(m['phase_margin_deg'], '7.1f'):>7} "
                     f"{_f(m['sensitivity_peak_db'], '7.2f'):>7}")
        line += "  " + (p["reason"][:60] if p["reason"] else "")
        print(line)
    ff = doc["first_fail"]
    print(f"  measured  first failing point: {_f(ff, 'g')} {unit}; last pass below it: "
          f"{_f(doc['last_pass_below_first_fail'], 'g')} {unit}")
    if args.plot:
        write_plot(args, plot, doc)
        print(f"  plot written to {args.plot}")
    return EXIT_OK
