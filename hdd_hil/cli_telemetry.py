"""``hdd-hil record`` and ``hdd-hil review`` (telemetry; docs/telemetry.md)."""
from __future__ import annotations

from hdd_core.limits import renamed_option
from telemetry.record_main import add_record_arguments, cmd_record  # noqa: F401 (python -m telemetry runs the same)


# ----------------------------------------------------------------------------- review
def cmd_review(args) -> int:
    from telemetry.review import review_main

    return review_main(args)


def register(subparsers) -> None:
    """Add ``record`` and ``review`` to the ``hdd-hil`` subcommands."""
    p = subparsers.add_parser(
        "record", help="record telemetry (zenoh hdd/**) into rerun: .rrd, live view",
        description="Subscribe to the telemetry of the plant and controller processes and log it to rerun "
                    "(servo_time and sample timelines). Detects lost blocks (gaps) and prints received vs "
                    "expected samples per stream. Servers bind 127.0.0.1; rerun analytics are off.")
    add_record_arguments(p)
    p.set_defaults(func=cmd_record)

    p = subparsers.add_parser(
        "review", help="indices, PES and timing recomputed from a recording (report)",
        description="Read a .rrd recording back with rerun's own API, recompute the performance indices, PES "
                    "statistics and timing histograms, and write a report (markdown + PNG).")
    p.add_argument("file", metavar="FILE.rrd", help="the recording")
    p.add_argument("--vs", metavar="OTHER.rrd", help="a second recording, side by side (e.g. ARC vs IDCARC)")
    p.add_argument("--rig", metavar="NAME", help="the rig to review when the recording holds several")
    p.add_argument("--json", action="store_true", help="print the JSON document (keys as in simulate, "
                                                       "plus samples and gaps)")
    p.add_argument("--out-dir", metavar="DIR", help="write report.md and PNG plots into DIR")
    renamed_option(p, "--out", "--out-dir", dest="out_dir", metavar="DIR")
    p.set_defaults(func=cmd_review)
