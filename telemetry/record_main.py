"""The recorder's options and main: ``python -m telemetry`` (the launcher's recorder
process) and ``hdd-hil record`` (which registers these options) both run :func:`cmd_record`."""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

from hdd_core.errors import UserError


def _nonneg_float(text: str) -> float:
    """A time option of the recorder: >= 0 and at most an hour (hdd_core.limits)."""
    from hdd_core.limits import MAX_TIMEOUT_S

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and 0 <= v <= MAX_TIMEOUT_S):
        raise argparse.ArgumentTypeError(f"expected a number within 0 .. {MAX_TIMEOUT_S:g}, got {text!r}")
    return v


def _expect(text: str) -> int:
    """--expect: how many streams the recorder waits for (1 .. 64)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 1 <= v <= 64:
        raise argparse.ArgumentTypeError(f"expected 1 .. 64 streams, got {v}")
    return v


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= v < 65536:
        raise argparse.ArgumentTypeError(f"expected a port 0..65535, got {text!r}")
    return v


# ----------------------------------------------------------------------------- record
def add_record_arguments(p: argparse.ArgumentParser) -> None:
    from telemetry.zenoh_session import add_cli_options

    p.add_argument("--out", metavar="FILE.rrd", help="save the recording to this .rrd file (an existing file is "
                                                     "refused: --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="--out may replace an existing recording")
    p.add_argument("--serve", action="store_true",
                   help="serve a live web viewer on 127.0.0.1 (prints its address)")
    p.add_argument("--web-port", type=_port, default=None, metavar="PORT",
                   help="port of the web viewer (default: a free port)")
    p.add_argument("--grpc-port", type=_port, default=None, metavar="PORT",
                   help="port of the recording's gRPC server on 127.0.0.1 (with --serve; default: free)")
    p.add_argument("--spawn", action="store_true", help="stream to a native rerun viewer (needs a display)")
    p.add_argument("--rig", metavar="NAME", help="record this rig only (hdd/NAME/**; default hdd/**)")
    p.add_argument("--duration", type=_nonneg_float, metavar="S", help="stop after S seconds")
    p.add_argument("--timeout", type=_nonneg_float, default=10.0, metavar="S",
                   help="stop when nothing arrived for S seconds (default 10; 0 = never)")
    p.add_argument("--expect", type=_expect, default=None, metavar="N",
                   help="with end-of-stream markers, wait until N streams have ended (e.g. 4 for one rig)")
    p.add_argument("--linger", type=_nonneg_float, default=0.5, metavar="S",
                   help="after the last end-of-stream marker, wait S seconds for new streams (default 0.5)")
    p.add_argument("--flush-ms", type=_nonneg_float, default=100.0, metavar="MS",
                   help="log to rerun at least every MS milliseconds (default 100)")
    p.add_argument("--recording-id", metavar="ID", help="rerun recording id (default: random)")
    p.add_argument("--report", metavar="FILE.json", help="also write the completeness report here")
    p.add_argument("--ready-file", metavar="PATH", help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true", help="print the completeness report as JSON")
    add_cli_options(p)


def cmd_record(args) -> int:
    from telemetry.recorder import Recorder, format_report, install_signal_handlers
    from telemetry.zenoh_session import open_session, session_kwargs_from_args

    from hdd_core.files import output_file, writing

    if not (args.out or args.serve or args.spawn):
        raise UserError("record: nothing to do: give --out FILE.rrd, --serve or --spawn")
    if args.out:
        output_file(args.out, "--out", suffixes=(".rrd",), overwrite=args.overwrite, what="recording")
    if args.report:
        output_file(args.report, "--report", what="report")
    if args.expect is not None and args.expect < 1:
        raise UserError(f"--expect {args.expect}: expected a number of streams >= 1")
    from telemetry import layout
    if args.rig is not None:
        try:
            layout.check_name("rig", args.rig)
        except ValueError as exc:
            raise UserError(f"--rig: {exc}") from None
    session = open_session(**session_kwargs_from_args(args, role="hub"))
    rec = None
    try:
        rec = Recorder(session, out=args.out, rig=args.rig, serve=args.serve, spawn=args.spawn,
                       web_port=args.web_port, grpc_port=args.grpc_port, flush_s=args.flush_ms / 1000.0,
                       recording_id=args.recording_id)
        install_signal_handlers(rec)

        def ready(r):
            doc = {"pid": os.getpid(), "selector": r.selector, "out": r.out,
                   "web_url": r.web.url if r.web else None, "grpc_url": r.grpc_url}
            if r.web:
                print(f"recorder: live web viewer at {r.web.url}", file=sys.stderr, flush=True)
            print(f"recorder: ready, subscribed to {r.selector}" + (f", writing {r.out}" if r.out else ""),
                  file=sys.stderr, flush=True)
            if args.ready_file:
                tmp = args.ready_file + ".tmp"
                with open(tmp, "w") as f:
                    json.dump(doc, f)
                os.replace(tmp, args.ready_file)

        report = rec.run(duration_s=args.duration or None, timeout_s=args.timeout or None,
                         expect_streams=args.expect, linger_s=args.linger, ready=ready)
    finally:
        if rec is not None:
            rec.close()
        session.close()
    if args.json:
        from hdd_core.output import print_json
        print_json(report)
    else:
        print(format_report(report))
    if args.report:                     # after the report is out: a failed write is one line
        sys.stdout.flush()
        with writing("--report", args.report):
            with open(args.report + ".tmp", "w") as f:
                json.dump(report, f, indent=1)
            os.replace(args.report + ".tmp", args.report)
    return 0
