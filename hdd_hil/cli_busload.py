"""``hdd-hil busload``: does the servo exchange fit a real CAN bus at the servo rate?

Registered by :func:`register` (one line in cli.py's ``build_parser``).  The model is
:mod:`bridge.wire`; the frames are the codec's (docs/servo-bus.md, "On a real wire").

Exit status: 0 the exchange fits the period in the worst case; 4 it does not (the
figures are printed either way); 2 a user mistake.
"""
from __future__ import annotations

import argparse

from hdd_core.errors import EXIT_VERDICT, UserError


def _positive(text: str) -> float:
    from hdd_core.limits import positive_float

    return positive_float(text)


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 1 <= v <= 1_000_000:
        raise argparse.ArgumentTypeError(f"expected 1 .. 1000000, got {v}")
    return v


def register(sub) -> None:
    """Add ``busload`` to the ``hdd-hil`` subparsers."""
    p = sub.add_parser("busload", help="bits, wire time and load of the servo frames on a real CAN bus",
                       description="The servo frames as the codec encodes them, on a classic CAN or CAN FD "
                                   "wire: each frame's bits (bit stuffing from its actual bits) and time, the "
                                   "bus load at the servo rate, the arbitration wait when the two servo frames "
                                   "contend, and whether the exchange fits the period (docs/servo-bus.md). "
                                   "Exit 0 when it fits in the worst case, 4 when it does not.")
    p.add_argument("--rate", type=_positive, required=True, metavar="HZ", help="servo rate (samples per second)")
    p.add_argument("--wire", required=True, metavar="SPEC",
                   help="can:BITRATE (classic, e.g. can:1000000) or canfd:NOMINAL:DATA (e.g. canfd:1000000:8000000)")
    from hdd_core.limits import Range, option

    p.add_argument("--f-clock", type=option(Range(1_000_000, 1_000_000_000, "Hz", "a CAN controller's clock",
                                                  integer=True)), metavar="HZ",
                   help="CAN controller clock for python-can's bit timing (default: the first of 80, 40, 20, "
                        "16, 24, 8 MHz that has one); the frame times do not depend on it")
    p.add_argument("--samples", type=_count, metavar="N",
                   help="servo periods whose frames are modelled bit by bit (default: one second's worth)")
    p.add_argument("--json", action="store_true", help="print the JSON document (docs/cli.md)")
    p.set_defaults(func=cmd_busload)


def busload_doc(rate_hz: float, wire_spec: str, *, f_clock: int | None = None, samples: int | None = None) -> dict:
    """The ``busload --json`` document."""
    from bridge.wire import parse_wire, servo_bus_load

    from bridge.rtnode import HEARTBEAT_PERIOD_S

    if not 1 <= rate_hz <= 1e6:
        raise UserError(f"--rate {rate_hz:g}: expected a servo rate within 1 Hz .. 1 MHz")
    wire = parse_wire(wire_spec, f_clock=f_clock)
    doc = servo_bus_load(wire, rate_hz, samples=samples, heartbeat_hz=1.0 / HEARTBEAT_PERIOD_S)
    ex = doc["exchange"]
    doc["fits"] = bool(ex["worst"]["fits"])
    doc["verdict"] = verdict(doc)
    return doc


def verdict(doc: dict) -> str:
    """One plain sentence: does the exchange fit the period."""
    ex = doc["exchange"]
    w, m = ex["worst"], ex["max"]
    period = ex["period_us"]
    rate = ex["rate_hz"]
    if w["fits"]:
        return (f"FITS: the exchange with the arbitration wait takes at most {w['budget_us']:.1f} us of the "
                f"{period:.2f} us period ({100 * w['budget_periods']:.0f} %, worst case); the bus carries up to "
                f"{w['max_rate_hz']:.0f} Hz this way")
    what = ("two frames alone" if not w["fits_without_wait"] else "with the arbitration wait")
    also = ("" if not m["fits"] else
            f" (the modelled frames' own stuffing, {m['budget_us']:.1f} us, would fit; any content may not)")
    return (f"DOES NOT FIT: at {rate:g} Hz the exchange needs {w['budget_us']:.1f} us worst case "
            f"({w['budget_periods']:.2f} periods of {period:.2f} us; {what} already exceed it){also}; "
            f"the fastest servo rate this wire carries is {w['max_rate_hz']:.0f} Hz "
            f"({w['max_rate_without_wait_hz']:.0f} Hz if the two frames never contend)")


def format_text(doc: dict) -> str:
    ex = doc["exchange"]
    lines = [f"wire: {doc['wire']['description']}",
             f"servo rate {ex['rate_hz']:g} Hz, period {ex['period_us']:.2f} us; frames modelled bit by bit: "
             f"{doc['traffic']['source']}", ""]
    head = (f"{'frame':<21} {'id':>5} {'bytes':>5} {'per s':>7} | {'bits: no stuff':>14} {'exact min-max':>13} "
            f"{'worst':>5} | {'wire us: exact max':>18} {'worst':>6} | {'load % worst':>12}")
    lines += [head, "-" * len(head)]
    for f in doc["frames"]:
        b, t, ld = f["bits"], f["time_us"], f["load_pct"]
        nbytes = f"{f['bytes']}" if f["bytes"] == f["wire_bytes"] else f"{f['bytes']}>{f['wire_bytes']}"
        rate = f"{f['rate_hz']:g}" if f["rate_hz"] else "-"
        nostuff = f"{b['unstuffed']}" + (f"+{b['fixed_stuff']}F" if b["fixed_stuff"] else "")
        lines.append(f"{f['name']:<21} {f['id']:#5x} {nbytes:>5} {rate:>7} | {nostuff:>14} "
                     f"{b['min']:>6}-{b['max']:<6} {b['worst']:>5} | {t['max']:>18.2f} {t['worst']:>6.2f} | "
                     f"{ld['worst']:>12.2f}")
    a = ex["arbitration"]
    w, m, mean = ex["worst"], ex["max"], ex["mean"]
    lines += [
        "bits include the 3-bit interframe space; no stuff: without any stuff bit (+nF: CAN FD's fixed stuff "
        "bits); exact: with the stuff bits each modelled frame needs (its own bits and CRC); worst: the most any "
        "content can need; bytes a>b: the codec's a bytes sent in a CAN FD frame of b",
        "",
        f"bus load at {ex['rate_hz']:g} Hz (servo frames + heartbeats): {mean['load_pct']:.1f} % for the modelled "
        f"frames on average, {w['load_pct']:.1f} % worst case"
        + ("  -> over 100 %: the bus cannot carry this traffic at all" if mean["load_pct"] > 100 else ""),
        f"arbitration: when both servo frames contend (a late command meets the next sample), {a['winner']} "
        f"({a['winner_id']:#x}) wins and {a['loser']} ({a['loser_id']:#x}) waits for its frame and IFS: "
        f"{m['wait_us']:.2f} us ({w['wait_us']:.2f} worst case)",
        f"period budget = both frames + that wait: {m['exchange_us']:.2f} + {m['wait_us']:.2f} = "
        f"{m['budget_us']:.2f} us for the modelled frames, {w['exchange_us']:.2f} + {w['wait_us']:.2f} = "
        f"{w['budget_us']:.2f} us worst case, against a period of {ex['period_us']:.2f} us",
    ]
    if "blocking" in ex:
        lines.append(f"(a lower-priority frame already on the wire, e.g. {ex['blocking']['name']}, can block "
                     f"either frame for up to {ex['blocking']['worst_us']:.2f} us more: CAN does not pre-empt)")
    lines += ["", doc["verdict"]]
    return "\n".join(lines)


def cmd_busload(args) -> int:
    from hdd_core.output import print_json

    doc = busload_doc(args.rate, args.wire, f_clock=args.f_clock, samples=args.samples)
    print_json(doc) if args.json else print(format_text(doc))
    return 0 if doc["fits"] else EXIT_VERDICT
