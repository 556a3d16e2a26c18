"""``python -m telemetry [options]``: the recorder process (same as ``hdd-hil record``)."""
from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    from hdd_core.errors import UserError
    from hdd_core.rt import die_with_parent

    from .record_main import add_record_arguments, cmd_record

    die_with_parent()                   # started by a launcher: never outlive it (SIGTERM: flush, close)

    ap = argparse.ArgumentParser(prog="python -m telemetry",
                                 description="The telemetry recorder: zenoh hdd/** -> rerun (hdd-hil record).")
    add_record_arguments(ap)
    args = ap.parse_args(argv)
    try:
        return cmd_record(args)
    except UserError as exc:
        print(f"hdd-hil: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
