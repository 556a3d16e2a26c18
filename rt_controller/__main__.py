"""``python -m rt_controller``: the controller process (logic in :mod:`rt_controller.node`)."""
from __future__ import annotations

import argparse
import os
import sys

from bridge import rtnode


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rt_controller",
                                 description="Controller node of the two-process run.")
    rtnode.add_common_args(ap, "controller")
    ap.add_argument("--controller", default="idcarc", help="a built-in law (arc, dcarc, idcarc, msc; default idcarc) or FILE.py:Class / package.module:Class")
    ap.add_argument("--gains", help="gains file or shipped set overriding the design (rt_controller/gains.py)")
    ap.add_argument("--inject-delay", metavar="DIST",
                    help="hold each command back before sending it: fixed:D, uniform:A:B or hist:FILE (us; "
                         "rt_controller/inject.py)")
    ap.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime",
                    help="accepted for symmetry with the plant; the controller behaves the same in both")
    from telemetry.node_options import add_node_options

    add_node_options(ap)
    args = ap.parse_args(argv)
    allowed = os.sched_getaffinity(0)           # before the node pins itself (zenoh's threads go elsewhere)

    def body() -> int:
        from rt_controller.node import ControllerNode, ControllerOptions
        from telemetry.node_options import factory_from_args, telemetry_requested

        opts = ControllerOptions(**rtnode.common_options(args), controller=args.controller, gains=args.gains,
                                 inject_delay=args.inject_delay, mode=args.mode)
        node = ControllerNode(opts)
        if telemetry_requested(args):
            # the controller's name as the node reports it (meta "controller", e.g. IDCARC)
            opts.publisher_factory = factory_from_args(args, "controller", node.scn, allowed_cpus=allowed)
        return node.run()

    return rtnode.run_main("controller", body)


if __name__ == "__main__":
    sys.exit(main())
