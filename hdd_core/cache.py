"""Where the project keeps what it may compute again: ``$HDD_HIL_CACHE``, else
``${XDG_CACHE_HOME:-~/.cache}/hdd-hil``, else the temp dir's ``hdd-hil`` — the first whose
subdirectory can be created and written (the design cache, this machine's rig timing)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def cache_dir(sub: str) -> Path | None:
    """``<base>/<sub>``, created and writable, or None when no base is."""
    for base in (os.environ.get("HDD_HIL_CACHE"),
                 os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "hdd-hil"),
                 os.path.join(tempfile.gettempdir(), "hdd-hil")):
        if not base:
            continue
        d = Path(base) / sub
        try:
            d.mkdir(parents=True, exist_ok=True)
            probe = d / f".probe-{os.getpid()}"
            probe.write_text("")
            probe.unlink()
            return d
        except OSError:
            continue
    return None
