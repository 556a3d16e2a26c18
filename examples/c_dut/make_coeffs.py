#!/usr/bin/env python3
"""Write the C example controller's coefficients (coeffs.txt) from the design layer.

    python examples/c_dut/make_coeffs.py [--plant idcarc_drive] [--rate HZ] [--out coeffs.txt]

The law is the track-following part of the MSC design (rt_controller/design.py): a PID with
its lead zero, u = -(k_s (D + k1) + k_s k1 k_i I) y, followed by the designed command filter
(a low-pass, the inverse of the 70 Hz doublet, two notches), exactly as `hdd-hil design
--controller msc` reports it for the plant at the rate, with the scenario's 0.2 T delay.  The
file states the margins the design layer computed for it on the discretised plant.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", default="idcarc_drive")
    ap.add_argument("--rate", type=float, default=None, help="servo rate, Hz (default: the plant's)")
    ap.add_argument("--out", default=str(HERE / "coeffs.txt"))
    args = ap.parse_args(argv)
    from rt_controller.design import cached_design
    from rt_controller.scenario import load_scenario

    scn = load_scenario("runout", plant=args.plant, rate_hz=args.rate)
    d = cached_design(scn.plant, "msc", scn.rate_hz, scn.delay_fraction)
    m = d.margins
    num, den = d.law.polynomials(1.0 / scn.rate_hz)
    lines = [
        "# hdd-hil example controller under test (examples/c_dut): lead + integral + notches, the",
        f"# track-following law of the MSC design for {scn.plant.name} at {scn.rate_hz:g} Hz, "
        f"{scn.delay_fraction:g} T delay (rt_controller/design.py),",
        f"# margins on the discretised plant: crossover {m.crossover_hz:.0f} Hz, GM {m.gain_margin_db:.2f} dB, "
        f"PM {m.phase_margin_deg:.1f} deg, |S|max {m.sensitivity_peak_db:.2f} dB.",
        "# Written by examples/c_dut/make_coeffs.py; u = -F(z) C(z) y_m in A, y_m in m, coefficients in z^-1.",
        f"rate_hz {scn.rate_hz!r}",
        f"current_limit_a {float(scn.plant.current_limit)!r}",
        "law " + " ".join(repr(float(x)) for x in num) + " / " + " ".join(repr(float(x)) for x in den),
    ]
    for s in d.sections:
        lines.append("biquad " + " ".join(repr(float(x)) for x in (s.b0, s.b1, s.b2, s.a1, s.a2))
                     + f"   # {s.describe() if hasattr(s, 'describe') else s.kind}")
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}: {len(d.sections)} sections, GM {m.gain_margin_db:.2f} dB, PM {m.phase_margin_deg:.1f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
