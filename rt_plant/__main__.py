"""``python -m rt_plant``: the plant emulator process (logic in :mod:`rt_plant.emulator`)."""
from __future__ import annotations

import argparse
import math
import os
import sys

from bridge import rtnode


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rt_plant",
                                 description="Plant emulator node of the two-process run (the clock master).")
    rtnode.add_common_args(ap, "plant")
    ap.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime",
                    help="realtime: ticks on the clock grid; lockstep: wait for each command (default realtime)")
    ap.add_argument("--autostart", action="store_true",
                    help="send RunControl START itself once the controller is READY (no launcher)")
    ap.add_argument("--slip-us", type=float, metavar="US",
                    help="a gap longer than this in the plant's own loop (it lost the CPU) pauses its virtual "
                         "clock instead of counting against the controller (default: half a period)")
    ap.add_argument("--watchdog-periods", type=rtnode.parse_watchdog, default=100, metavar="N",
                    help="after N consecutive periods without a command, put the coil in the safe state "
                         "(0 A) until commands come back; 'none': never (default 100)")
    ap.add_argument("--wall-clock", action="store_true",
                    help="never slip: a fixed wall-clock grid, every stall of either process counts")
    ap.add_argument("--excite", metavar="SPEC",
                    help="add a known excitation to the current the plant applies (a loop measurement: "
                         "rt_plant/excitation.py, docs/measure.md)")
    from telemetry.node_options import add_node_options

    add_node_options(ap)
    args = ap.parse_args(argv)
    allowed = os.sched_getaffinity(0)           # before the node pins itself (zenoh's threads go elsewhere)

    def body() -> int:
        from rt_plant.emulator import PlantEmulator, PlantOptions
        from telemetry.node_options import factory_from_args, telemetry_requested

        opts = PlantOptions(**rtnode.common_options(args), mode=args.mode, seed=args.seed,
                            autostart=args.autostart, slip_us=math.inf if args.wall_clock else args.slip_us,
                            watchdog_periods=args.watchdog_periods, excite=args.excite)
        emu = PlantEmulator(opts)
        if telemetry_requested(args):
            opts.publisher_factory = factory_from_args(args, "plant", emu.scn, meta={"seed": emu.seed},
                                                       allowed_cpus=allowed)
        return emu.run()

    return rtnode.run_main("plant", body)


if __name__ == "__main__":
    sys.exit(main())
