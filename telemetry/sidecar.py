"""The telemetry sidecar: a node's blocks built and published by another process.

``hook(k)`` of :mod:`telemetry.hooks` (inline) builds every block with numpy and puts it
through zenoh inside the servo loop: on a small VM that is 50 - 300 us every block (the
numpy build) plus 30 - 90 us per put (waking zenoh's threads), i.e. 3 - 5 us per sample
amortised at 20 kHz, and every block call longer than the rest of a period is a late
command.  With the sidecar the loop pays one store per sample:

* the node's ``publisher_factory`` (:func:`sidecar_factory`) moves the node's record
  arrays (``PlantRecords`` / ``ControllerRecords``, every column, contents copied) into
  one shared file mapping (``/dev/shm``) before the loop binds them, and starts
  ``python -m telemetry.sidecar`` on it;
* the sidecar (nice +10, on the cores the two servo processes do not use when there are
  any) opens the zenoh session, builds the same hook the inline mode uses
  (:class:`telemetry.hooks.PlantHook` / :class:`~telemetry.hooks.ControllerHook`) over the
  mapped arrays, waits for the recorder's subscription and says ``ready``;
* ``hook(k)`` in the loop writes ``k + 1`` (samples complete) into the mapping's progress
  word; the sidecar polls it once per block period and publishes every complete block;
* ``hook.close()`` sends the node's final ``meta`` on the sidecar's stdin; the sidecar
  publishes the tail and the END markers, closes its session and answers with its
  figures (``hook.stats()``), which the node saves with its records.

A sample's columns are written by the loop before ``hook(k)`` stores the progress word
(program order; x86 keeps stores in order), so the sidecar never reads a half-written
sample.  The mapping is unlinked as soon as the sidecar has opened it.  If the node
dies, the sidecar sees its stdin close and publishes what was complete.

Protocol on the sidecar's stdout: one JSON line ``{"ready": ...}`` then, at the end,
one JSON line ``{"stats": ...}``; errors on stderr (the node's).
"""
from __future__ import annotations

import json
import mmap
import os
import select
import subprocess
import sys
import tempfile
import time

import numpy as np

from hdd_core.rt import child_env

ALIGN = 64
HEADER_BYTES = 64            # int64 progress (samples complete), reserved
NICE = 10
POLL_S = 0.02                # the sidecar publishes what is complete every 20 ms (or every block, if longer)


# ---------------------------------------------------------------- shared records
def _layout(columns: dict) -> tuple[list, int]:
    spec, off = [], HEADER_BYTES
    for name, a in columns.items():
        a = np.asarray(a)
        spec.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": off})
        off += -(-a.nbytes // ALIGN) * ALIGN
    return spec, max(off, HEADER_BYTES)


def _shm_dir() -> str | None:
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


def share_records(rec) -> tuple[str, list, mmap.mmap, np.ndarray]:
    """Re-home every column of ``rec`` (``rec.columns``) into a new shared file mapping;
    ``setattr(rec, name, view)`` with the contents copied.  Returns (path, spec, mapping,
    progress word array)."""
    cols = rec.columns
    spec, size = _layout(cols)
    fd, path = tempfile.mkstemp(prefix=f"hdd-hil-tel-{os.getpid()}-", suffix=".shm", dir=_shm_dir())
    try:
        os.ftruncate(fd, size)
        mm = mmap.mmap(fd, size)
    finally:
        os.close(fd)
    for s in spec:
        view = np.ndarray(tuple(s["shape"]), dtype=np.dtype(s["dtype"]), buffer=mm, offset=s["offset"])
        view[...] = cols[s["name"]]
        setattr(rec, s["name"], view)
    progress = np.ndarray((1,), dtype=np.int64, buffer=mm, offset=0)
    progress[0] = 0
    return path, spec, mm, progress


class MappedRecords:
    """The sidecar's view of a node's records: one attribute per column."""

    def __init__(self, path: str, spec: list):
        with open(path, "r+b") as f:
            self._mm = mmap.mmap(f.fileno(), 0)
        for s in spec:
            setattr(self, s["name"], np.ndarray(tuple(s["shape"]), dtype=np.dtype(s["dtype"]), buffer=self._mm,
                                                offset=s["offset"]))
        self.progress = np.ndarray((1,), dtype=np.int64, buffer=self._mm, offset=0)
        first = spec[0]["shape"][0] if spec else 0
        self.n = int(first)


# ---------------------------------------------------------------- node side
class SidecarHook:
    """The node's ``publisher`` with a sidecar: ``hook(k)`` is one store (module doc)."""

    __slots__ = ("_progress", "proc", "path", "mm", "info", "node_meta", "_stats", "closed", "__weakref__")

    def __init__(self, progress, proc, path, mm, info, node_meta):
        self._progress = progress
        self.proc, self.path, self.mm, self.info, self.node_meta = proc, path, mm, info, node_meta
        self._stats = None
        self.closed = False

    def __call__(self, k: int) -> None:
        self._progress[0] = k + 1

    def close(self, meta: dict | None = None) -> None:
        """Final meta to the sidecar, wait for its figures (at most 60 s), into ``node_meta``."""
        if self.closed:
            return
        self.closed = True
        m = dict(meta or {})
        for key in ("clamps", "controller"):
            if key in self.node_meta:
                m.setdefault(key, self.node_meta[key])
        stats, why = None, None
        try:
            self.proc.stdin.write((json.dumps({"end": int(self._progress[0]), "meta": m}, default=_plain)
                                   + "\n").encode())
            self.proc.stdin.close()
        except (OSError, ValueError) as exc:
            why = f"sidecar gone ({exc})"
        try:
            line = _read_line(self.proc, 60.0)
            if line:
                stats = json.loads(line).get("stats")
        except (OSError, ValueError) as exc:
            why = f"no figures from the sidecar ({exc})"
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._stats = stats
        doc = {**(stats or {}), **self.info, "status": "closed" if stats else "failed"}
        if why or not stats:
            doc["error"] = why or f"sidecar exit {self.proc.returncode} without figures"
        self.node_meta["telemetry"] = doc

    def stats(self) -> dict:
        return dict(self._stats or {})

    def summary_line(self) -> str:
        s = self._stats or {}
        per = f"{s['ns_per_sample'] / 1000:.2f} us" if s.get("ns_per_sample") is not None else "-"
        return (f"telemetry {s.get('node', '?')} (sidecar): {s.get('samples', 0)} samples in {s.get('blocks', 0)} "
                f"blocks, {per} per row in the sidecar, {s.get('put_errors', 0)} put errors")


def _plain(o):
    if hasattr(o, "item"):
        return o.item()
    return str(o)


def _read_line(proc, timeout_s: float) -> str:
    """One line of the sidecar's stdout within ``timeout_s`` ('' at EOF); TimeoutError."""
    fd = proc.stdout.fileno()
    buf = b""
    deadline = time.monotonic() + timeout_s
    while not buf.endswith(b"\n"):
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"the sidecar said nothing for {timeout_s:g} s")
        r, _, _ = select.select([fd], [], [], left)
        if not r:
            continue
        chunk = os.read(fd, 4096)
        if not chunk:
            break
        buf += chunk
    return buf.decode(errors="replace").strip()


def sidecar_factory(node: str, *, rig: str, scenario_args: dict, session_kwargs: dict | None,
                    block: int | None = None, meta: dict | None = None, wait_s: float = 2.0, cpus=None,
                    nice: int = NICE, start_timeout_s: float = 60.0):
    """``publisher_factory`` that offloads the node's telemetry to a sidecar process
    (module doc).  ``scenario_args``: ``load_scenario`` keywords of the node (``scenario``,
    ``plant``, ``rate_hz``, ``duration_s``); ``cpus``: the sidecar's cores (None: any)."""
    from bridge.rtnode import NodeFailure

    def factory(rec, node_meta):
        t0 = time.monotonic()
        path, spec, mm, progress = share_records(rec)
        session = dict(session_kwargs or {})
        auth = session.pop("auth", None)
        if auth:                         # the file, not the password, on the sidecar's command line
            session["auth_file"] = auth[2]
        cfg = {"node": node, "rig": rig, "scenario": scenario_args, "session": session,
               "block": block, "meta": meta or {}, "wait_s": wait_s, "cpus": sorted(cpus) if cpus else None,
               "nice": nice, "path": path, "spec": spec,
               "node_meta": {k: node_meta[k] for k in ("controller",) if k in node_meta}}
        try:
            proc = subprocess.Popen([sys.executable, "-m", "telemetry.sidecar", json.dumps(cfg, default=_plain)],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None,
                                    env=child_env(PYTHONUNBUFFERED="1"))
            try:
                line = _read_line(proc, start_timeout_s + wait_s)
            except TimeoutError as exc:
                proc.kill()
                proc.wait()
                raise NodeFailure(f"telemetry sidecar: {exc}") from None
            if not line:
                proc.wait()
                raise NodeFailure(f"telemetry sidecar exited ({proc.returncode}) before it was ready")
            ready = json.loads(line).get("ready") or {}
        finally:
            try:
                os.unlink(path)          # the sidecar has it mapped (or failed); nothing left behind
            except OSError:
                pass
        info = {"rig": rig, "offload": "sidecar", "matched": ready.get("matched"), "setup_s": time.monotonic() - t0,
                "sidecar": {"pid": proc.pid, "nice": ready.get("nice"), "cpus": ready.get("cpus")},
                "session": {k: (session_kwargs or {}).get(k) for k in ("mode", "listen", "connect", "port")}}
        node_meta["telemetry"] = {**info, "status": "open"}
        return SidecarHook(progress, proc, path, mm, info, node_meta)
    return factory


# ---------------------------------------------------------------- sidecar process
def main(argv=None) -> int:
    from hdd_core.rt import die_with_parent

    die_with_parent()                   # a sidecar never outlives its node
    # Ctrl-C reaches the whole process group: the node stops on it and closes the hook, the
    # sidecar then publishes the tail and the end markers (issue 23); it must not die first
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    argv = sys.argv[1:] if argv is None else argv
    cfg = json.loads(argv[0])
    if cfg["session"].get("auth_file"):
        from .zenoh_session import read_auth_file

        cfg["session"]["auth"] = read_auth_file(cfg["session"].pop("auth_file"))
    try:
        os.nice(int(cfg.get("nice") or 0))          # before zenoh starts its threads: they inherit it
    except OSError:
        pass
    if cfg.get("cpus"):
        try:
            os.sched_setaffinity(0, set(cfg["cpus"]))
        except OSError:
            pass
    from rt_controller.scenario import load_scenario

    from .hooks import _open, ControllerHook, PlantHook
    from .publisher import default_block

    rec = MappedRecords(cfg["path"], cfg["spec"])
    sa = cfg["scenario"]
    scn = load_scenario(sa["scenario"], plant=sa.get("plant"), rate_hz=sa.get("rate_hz"),
                        duration_s=sa.get("duration_s"))
    if scn.n_steps != rec.n:
        print(f"telemetry sidecar: {scn.n_steps} samples in the scenario, {rec.n} in the records", file=sys.stderr)
        return 3
    cls = PlantHook if cfg["node"] == "plant" else ControllerHook
    session, own = _open(None, cfg["session"])
    hook = cls(rec, dict(cfg.get("node_meta") or {}), session=session, own_session=own, rig=cfg["rig"],
               scenario=scn, block=cfg.get("block") or default_block(scn.rate_hz), meta=cfg.get("meta") or {},
               wait_s=float(cfg.get("wait_s") or 0.0),
               block_when_full=True)       # no loop waits for the sidecar: its blocks are never dropped
    out = sys.stdout
    out.write(json.dumps({"ready": {"matched": hook.pub.matched, "pid": os.getpid(), "nice": os.nice(0),
                                    "cpus": sorted(os.sched_getaffinity(0)), "block": hook.block}}) + "\n")
    out.flush()
    # a few blocks per poll: one numpy build for all of them (the build's fixed cost dominates)
    poll = max(POLL_S, hook.block * scn.dt)
    stdin = sys.stdin.buffer
    end_msg = b""
    pump_cpu = 0.0
    while True:
        r, _, _ = select.select([stdin], [], [], poll)
        c0 = time.thread_time()
        hook.pump(int(rec.progress[0]))
        pump_cpu += time.thread_time() - c0
        if r:
            chunk = os.read(stdin.fileno(), 65536)
            if not chunk:
                break
            end_msg += chunk
            if end_msg.endswith(b"\n"):
                break
    end = {}
    try:
        end = json.loads(end_msg.decode() or "{}")
    except ValueError:
        pass
    n_done = int(end.get("end", rec.progress[0]))
    hook.pump(n_done)
    hook.last = n_done - 1
    hook.close(end.get("meta") or {})
    stats = hook.stats()
    t = os.times()
    stats["cpu_s"] = t.user + t.system          # the whole sidecar, start-up (imports, scenario) included
    stats["pump_cpu_s"] = pump_cpu               # building and putting the blocks during the run
    try:
        out.write(json.dumps({"stats": stats}, default=_plain) + "\n")
        out.flush()
    except (BrokenPipeError, OSError):
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
