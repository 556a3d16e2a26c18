"""The ``hdd-hil`` command line: one entry point, one subcommand per job.

Each subcommand has ``--help``; those that print results take ``--json`` (keys
documented in docs/cli.md and kept stable). A user mistake prints one line
``hdd-hil: error: ...`` and exits with status 2, never a traceback.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from .errors import UserError


def _jsonable(o):
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if hasattr(o, "item") and callable(o.item):
        return _jsonable(o.item())
    return o


def print_json(doc) -> None:
    print(json.dumps(_jsonable(doc), indent=2, allow_nan=False))


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


# ----------------------------------------------------------------------------- frf
def cmd_frf(args) -> int:
    from rt_plant.frf import bode_plot, features, frf_table
    from rt_plant.spec import load_plant

    spec = load_plant(args.plant)
    rate = args.rate or spec.default_rate_hz
    if not 5_000 <= rate <= 50_000:
        raise UserError(f"--rate {rate:g}: the servo rate must be within 5 kHz .. 50 kHz")
    doc = frf_table(spec, rate, args.freq)
    if args.plot:
        bode_plot(frf_table(spec, rate, None) if args.freq else doc, args.plot)
    if args.json:
        print_json(doc)
        return 0
    feat = features(spec)
    print(f"plant {spec.name!r} ({spec.path}): {spec.description}")
    print(f"  linear form {feat['form']}, gain {feat['gain']:.6g} (SI: m/A), sample rate {rate:.1f} Hz "
          f"(spindle {spec.spindle_hz:.2f} Hz x {spec.servo_sectors} sectors by default)")
    print("  sections: " + "; ".join(f"{m['label']} (zeta {m['zeta']:.3f})" for m in feat["modes"]))
    if feat["rhp_zeros"]:
        print("  right-half-plane zeros (non-minimum phase): "
              + ", ".join(f"{re:g}{im:+g}j rad/s" for re, im in feat["rhp_zeros"]))
    d = spec.design
    print(f"  simple model: J = {d.J:g} A s^2/m, B = {d.B:g} A s/m, A_f = {d.A_f:g} A; "
          f"current limit {spec.current_limit:g} A")
    pts = doc["points"]
    if not args.freq:
        marks = [100, 300, 1000, 2200, 4000, 6900, 9000]
        pts = [min(doc["points"], key=lambda p, m=m: abs(p["freq_hz"] - m)) for m in marks
               if m < 0.5 * rate]
    print(f"  {'f [Hz]':>9} {'|G| dB':>9} {'arg G':>8} {'simple dB':>10} {'G/simple dB':>12} "
          f"{'ZOH dB':>8} {'ZOH arg':>8}")
    for p in pts:
        print(f"  {p['freq_hz']:9.1f} {p['mag_db']:9.2f} {p['phase_deg']:8.1f} {p['simple_mag_db']:10.2f} "
              f"{p['mag_db'] - p['simple_mag_db']:12.2f} {p['discrete_mag_db']:8.2f} {p['discrete_phase_deg']:8.1f}")
    if args.plot:
        print(f"  Bode plot written to {args.plot}")
    return 0


def cmd_demo(args) -> int:
    from pathlib import Path

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ns = argparse.Namespace(plant="idcarc_paper", rate=None, freq=None, json=False,
                            plot=str(out / "bode_idcarc_paper.png"))
    return cmd_frf(ns)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hdd-hil", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("frf", help="frequency response of a plant file (Bode report)",
                       description="Magnitude and phase of the comprehensive model, the simple design "
                                   "model and the ZOH-discretised model.")
    p.add_argument("--plant", default="idcarc_paper", help="plant TOML file or shipped name (default idcarc_paper)")
    p.add_argument("--freq", type=positive_float, nargs="+", metavar="HZ", help="frequencies (default: log grid)")
    p.add_argument("--rate", type=positive_float, metavar="HZ", help="servo sample rate (default: plant's)")
    p.add_argument("--json", action="store_true", help="print the JSON document")
    p.add_argument("--plot", metavar="PNG", help="write a Bode diagram like the paper's Fig. 2")
    p.set_defaults(func=cmd_frf)

    p = sub.add_parser("demo", help="the main job: report on the paper plant (README)")
    p.add_argument("--out", default="out", help="directory for plots (default out/)")
    p.set_defaults(func=cmd_demo)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"hdd-hil: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0
    except KeyboardInterrupt:
        print("hdd-hil: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
