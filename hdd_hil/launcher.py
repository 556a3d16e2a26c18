"""The launcher of the two-process run: ``hdd-hil run`` (docs/realtime.md).

It chooses the bus once (``auto`` and friends, :func:`bridge.bus.open_bus`), starts
the plant (``python -m rt_plant``) and the controller (``python -m rt_controller``)
as separate OS processes on that bus (``BusChoice.spec``), waits for both READY
heartbeats, sends RunControl START, waits for both to finish, reads their record
files and merges them into one summary (:func:`summarize_run`).

With ``bus_log`` it also listens to the bus for the whole run and writes every frame
it saw with python-can's writers (:mod:`bridge.buslog`): candump ``.log``, ``.blf``
or ``.asc``.  The listener is a thread at SCHED_IDLE: it runs only when a core has
nothing else to do, so it does not take CPU from the two servo processes (on two
cores they spin on both); the frames wait in a socket receive buffer sized for the
whole run (as root; capped at 512 MB) and are read when the cores are free, at the
latest after the run.  Frames the buffer could not hold are counted
(``details.bus_log.missing``: servo frames sent but not logged).
"""
from __future__ import annotations

import math
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from bridge import codec
from bridge.bus import BusChoice, open_bus
from bridge.buslog import channel_name, open_bus_log
from bridge import rtnode
from hdd_core.errors import UserError
from hdd_core.law import canonical, import_root
from hdd_core.rt import child_env, summarize_us

from .misses import describe_hold
from hdd_scenario.scenario import Scenario, load_scenario
from rt_controller.simulate import Record, quantize_position_array, summarize
from telemetry import layout

MODES = ("realtime", "lockstep")
#: the recorder's signal streams of one rig: plant/plant, plant/timing, controller/controller, controller/timing
RIG_STREAMS = 4
#: the launcher's recorder: niceness, and how often it logs to rerun (each flush costs a few ms
#: of CPU per stream, taken from the servo cores on a two-core machine): 1 s when nobody
#: watches, 250 ms for a live viewer
RECORDER_NICE = 10
RECORDER_FLUSH_MS = 1000
RECORDER_FLUSH_MS_LIVE = 250


class RunFailed(Exception):
    """A node failed (or did not finish); ``summary`` holds what could be merged, if anything."""

    def __init__(self, reason: str, summary: dict | None = None):
        super().__init__(reason)
        self.reason = reason
        self.summary = summary


@dataclass
class TelemetryOptions:
    """Telemetry of a run (docs/telemetry.md): both nodes publish through zenoh; with
    ``record``, ``serve`` or ``spawn`` the launcher also runs the recorder process
    (``python -m telemetry``), started and ready before the nodes, and waits for its
    completeness report after them.

    Zenoh endpoints: ``connect`` goes to every session (the nodes and the recorder: a
    router, or peers on other machines); ``listen`` is the recorder's (it is the hub the
    nodes connect to; the nodes then connect to these endpoints, wildcard hosts replaced
    by 127.0.0.1, unless ``connect`` is given) and needs a recorder.  ``port``: the hub
    port of the loopback defaults."""

    record: str | None = None
    serve: bool = False
    spawn: bool = False
    rig: str = layout.DEFAULT_RIG
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    port: int | None = None
    mode: str = "peer"
    #: zenoh user/password dictionary file for every session of the run (None: no authentication)
    auth: str | None = None
    #: zenoh configuration file every session of the run starts from (None: $ZENOH_CONFIG, if set)
    config: str | None = None
    web_port: int | None = None
    #: each node waits up to this long for the recorder's subscription before READY
    wait_s: float = 2.0
    block: int | None = None
    #: build and publish the blocks inside the servo loops (default: a sidecar process per
    #: node reads the records from shared memory; telemetry/sidecar.py)
    inline: bool = False
    #: how long to wait for the recorder's end-of-stream report after the nodes exit
    report_timeout_s: float = 60.0
    #: ``record`` may name an existing recording (else that is refused: ``--overwrite``)
    overwrite: bool = False

    @property
    def recorder(self) -> bool:
        return bool(self.record or self.serve or self.spawn)


@dataclass
class RunRequest:
    controller: str
    scenario: str
    mode: str = "realtime"
    rate_hz: float | None = None
    duration_s: float | None = None
    bus: str = "auto"
    bus_log: str | None = None
    seed: int | None = None
    plant: str | None = None
    #: the command delay the scenario's loop is designed for (a fraction of the period, e.g. the rig's
    #: measured one), handed to both nodes; None: the scenario's (a "rig" scenario's resolved once here)
    delay_fraction: float | None = None
    #: the loops' real-time policy: auto (SCHED_FIFO where permitted, the default), on (--rt), off (--no-rt)
    rt: str = "auto"
    timeout_s: float = 2.0
    #: how the loops wait: sleep (the default) or spin (bridge.rtnode.WAIT_MODES)
    wait: str = "sleep"
    #: the loops' polling window before each expected event, us (None: the wait mode's default)
    spin_us: float | None = None
    #: the share of every period a sleeping loop sleeps after its send (None: the default)
    sleep_share: float | None = None
    ready_timeout_s: float = 60.0
    #: a fixed wall-clock grid: the plant's own stalls count as misses too (no slip)
    wall_clock: bool = False
    plant_core: int | None = field(default_factory=lambda: rtnode.default_core("plant"))
    controller_core: int | None = field(default_factory=lambda: rtnode.default_core("controller"))
    #: the run's E2E data ID (None: a random one, this run's own)
    data_id: int | None = None
    #: the plant's watchdog: periods without a command before the safe state (None: never)
    watchdog_periods: int | None = 100
    #: a modelled CAN wire for both nodes (bridge/wirebus.py): "can:1000000", "canfd:1000000:8000000"
    wire: str | None = None
    #: injected latency on the controller (rt_controller/inject.py): "fixed:20", "uniform:0:40", "hist:FILE"
    inject_delay: str | None = None
    #: extra command-line arguments for each node (e.g. telemetry options)
    plant_args: list[str] = field(default_factory=list)
    controller_args: list[str] = field(default_factory=list)
    #: None: no telemetry at all (no zenoh session anywhere)
    telemetry: TelemetryOptions | None = None
    #: ``controller="external"``: the command that starts the controller under test (its bus, rate,
    #: data ID and scenario in its environment, docs/dut.md); None: wait for one already on the bus
    dut_cmd: str | None = None


@dataclass
class RunResult:
    summary: dict
    scenario: Scenario
    record: Record | None
    plant: dict[str, np.ndarray]
    plant_meta: dict
    controller: dict[str, np.ndarray]
    controller_meta: dict
    bus: BusChoice
    bus_log_frames: int | None = None
    #: the recorder's completeness report (``--record``), its ready document
    recorder_report: dict | None = None
    recorder_ready: dict | None = None


@dataclass
class _Node:
    name: str
    proc: subprocess.Popen
    records: Path
    stderr: Path
    #: an external controller the launcher had to signal to stop (not a failure: the run was over)
    stopped_by: str | None = None

    def last_line(self) -> str:
        try:
            lines = [ln for ln in self.stderr.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        return lines[-1] if lines else ""

    def describe_exit(self) -> str:
        rc = self.proc.returncode
        if rc is None:
            return "still running"
        if rc < 0:
            try:
                how = f"killed by {signal.Signals(-rc).name}"
            except ValueError:
                how = f"killed by signal {-rc}"
        else:
            how = f"exit {rc}"
        line = self.last_line()
        return f"{how}" + (f": {line}" if line else "")


def _validate(req: RunRequest) -> Scenario:
    if req.mode not in MODES:
        raise UserError(f"--mode {req.mode!r}: choose one of {', '.join(MODES)}")
    if not is_external(req):
        from rt_controller.laws import resolve
        resolve(req.controller)              # a built-in or a user's law; else one line (exit 2)
    if req.dut_cmd is not None and not is_external(req):
        raise UserError("--dut-cmd needs --controller external")
    if is_external(req):
        if req.inject_delay:
            raise UserError("--inject-delay needs a controller the rig runs (not --controller external)")
        if req.dut_cmd is not None:
            import shlex
            try:
                argv = shlex.split(req.dut_cmd)
            except ValueError as exc:
                raise UserError(f"--dut-cmd {req.dut_cmd!r}: {exc}") from None
            if not argv:
                raise UserError("--dut-cmd is empty")
            if shutil.which(argv[0]) is None:
                raise UserError(f"--dut-cmd: {argv[0]!r} is not an executable file or a command on PATH")
    if req.duration_s is not None and not rtnode.MIN_DURATION_S <= req.duration_s <= rtnode.MAX_DURATION_S:
        raise UserError(f"--duration {req.duration_s:g}: expected {rtnode.MIN_DURATION_S:g} .. "
                        f"{rtnode.MAX_DURATION_S:g} s")
    if not 0 < req.timeout_s <= rtnode.MAX_TIMEOUT_S:
        raise UserError(f"--timeout {req.timeout_s:g}: expected > 0 and <= {rtnode.MAX_TIMEOUT_S:g} s")
    if req.seed is not None and not 0 <= req.seed < 2**32:
        raise UserError(f"--seed {req.seed}: expected 0 .. 2**32-1")
    if req.data_id is not None:
        try:
            codec.check_data_id(req.data_id)
        except ValueError as exc:
            raise UserError(f"--data-id: {exc}") from None
    if req.watchdog_periods is not None and not 1 <= req.watchdog_periods <= 10_000_000:
        raise UserError(f"--watchdog-periods {req.watchdog_periods}: expected 1 .. 10000000 or none")
    if req.telemetry is not None:
        _validate_telemetry(req.telemetry)
    if req.wire:
        from bridge.wire import parse_wire
        parse_wire(req.wire)                 # UserError, one line, before anything starts
    if req.inject_delay:
        from rt_controller.inject import parse_delay
        parse_delay(req.inject_delay)
    scn = load_scenario(req.scenario, plant=req.plant, rate_hz=req.rate_hz, duration_s=req.duration_s,
                        delay_fraction=req.delay_fraction)
    if scn.delay_source.startswith("rig") and req.delay_fraction is None:
        req.delay_fraction = scn.delay_fraction      # both nodes use the one read here
    if not scn.duration_s <= rtnode.MAX_DURATION_S:
        raise UserError(f"{scn.path}: duration {scn.duration_s:g} s: a run lasts at most {rtnode.MAX_DURATION_S:g} s")
    if is_external(req) and req.dut_cmd is None:
        from bridge.bus import parse_bus_spec
        spec = parse_bus_spec(req.bus)
        if spec.interface == "auto" or (spec.interface == "udp_multicast" and ":" not in (spec.channel or "")):
            raise UserError("--controller external without --dut-cmd: name the bus the controller under test is on "
                            "(--bus socketcan:can0, or udp_multicast:GROUP:PORT), and give it the run's --data-id")
    if is_external(req) and scn.trajectory_kind != "hold":
        raise UserError(f"--controller external: scenario {scn.name!r} seeks ({scn.trajectory_kind}); the servo bus "
                        "carries no reference, so a controller on it follows the scenario's track: use a hold "
                        "scenario (runout, timing, large-disturbance, ...; docs/dut.md)")
    return scn


#: ``--controller external``: the controller under test is a process of its own on the servo bus
EXTERNAL = "external"


def is_external(req: RunRequest) -> bool:
    return req.controller.lower() == EXTERNAL


def dut_env(choice: BusChoice, scn: Scenario, data_id: int) -> dict[str, str]:
    """What an external controller finds in its environment (docs/dut.md)."""
    return {"HDD_HIL_BUS": choice.spec, "HDD_HIL_RATE_HZ": repr(scn.rate_hz), rtnode.DATA_ID_ENV: str(data_id),
            "HDD_HIL_SCENARIO": scn.name, "HDD_HIL_TRACK_PITCH_M": repr(scn.plant.track_pitch_m),
            "HDD_HIL_CURRENT_LIMIT_A": repr(float(scn.plant.current_limit))}


def _validate_telemetry(t: TelemetryOptions) -> None:
    from telemetry import layout
    from telemetry.zenoh_session import MODES as ZMODES, check_endpoints

    try:
        layout.check_name("rig", t.rig)
    except ValueError as exc:
        raise UserError(f"--rig: {exc}") from None
    if t.mode not in ZMODES or t.mode == "router":
        raise UserError(f"--zenoh-mode {t.mode!r}: choose peer or client (a router is a process of its own: "
                        "python -m telemetry.zenoh_session)")
    if t.port is not None and not 0 < t.port < 65536:
        raise UserError(f"--zenoh-port {t.port}: expected 1..65535")
    if t.auth:
        from telemetry.zenoh_session import read_auth_file

        read_auth_file(t.auth)                        # readable, 0600, user:password (UserError otherwise)
    config = t.config or os.environ.get("ZENOH_CONFIG")   # the nodes and the recorder read the variable too
    if config:
        from telemetry.zenoh_session import load_config_file

        load_config_file(config, t.mode)              # a mistake in it is one line before anything starts
    check_endpoints(t.connect, True, "connect")       # syntax; named by the user, so remote is allowed
    check_endpoints(t.listen, True, "listen")
    if t.listen and not t.recorder:
        raise UserError("--zenoh-listen names the recorder's endpoints: it needs --out FILE.rrd (or --serve / "
                        "--spawn); without a recorder the nodes only connect (--zenoh-connect)")
    if t.record:
        from hdd_core.files import output_file

        output_file(t.record, "--out", suffixes=(".rrd",), overwrite=t.overwrite, what="recording")


def _wildcard_to_loopback(endpoint: str) -> str:
    """``tcp/0.0.0.0:7447`` -> ``tcp/127.0.0.1:7447`` (where the nodes reach a recorder that
    listens on every interface)."""
    proto, _, rest = endpoint.partition("/")
    for wild, local in (("0.0.0.0", "127.0.0.1"), ("[::]", "[::1]")):
        if rest.startswith(wild + ":"):
            return f"{proto}/{local}{rest[len(wild):]}"
    return endpoint


def _zenoh_args(t: TelemetryOptions, who: str) -> list[str]:
    """The zenoh options for the recorder (``who="recorder"``) or a node."""
    args = ["--zenoh-mode", t.mode]
    if t.port is not None:
        args += ["--zenoh-port", str(t.port)]
    if t.auth:
        args += ["--zenoh-auth", str(Path(t.auth).resolve())]
    if t.config:
        args += ["--zenoh-config", str(Path(t.config).resolve())]
    connect = list(t.connect)
    if who == "recorder":
        for ep in t.listen:
            args += ["--zenoh-listen", ep]
    elif not connect and t.listen:
        connect = [_wildcard_to_loopback(ep) for ep in t.listen]
    for ep in connect:
        args += ["--zenoh-connect", ep]
    return args


def _telemetry_node_args(t: TelemetryOptions) -> list[str]:
    args = ["--telemetry", "--rig", t.rig, "--telemetry-wait", repr(float(t.wait_s))]
    if t.block:
        args += ["--telemetry-block", str(t.block)]
    if t.inline:
        args.append("--telemetry-inline")
    return args + _zenoh_args(t, "node")


def _start_recorder(t: TelemetryOptions, work: Path, timeout_s: float, servo_cores=(), streams: int = RIG_STREAMS):
    """The recorder process, subscribed (its ready document) before the nodes start."""
    from telemetry.recorder import RecorderProcess

    out = open(work / "recorder.stdout", "wb")
    err = open(work / "recorder.stderr", "wb")
    try:
        rp = RecorderProcess(str(Path(t.record).expanduser()) if t.record else None, serve=t.serve, spawn=t.spawn,
                             rig=t.rig, expect_streams=streams, timeout_s=timeout_s, web_port=t.web_port,
                             zenoh_args=_zenoh_args(t, "recorder"), workdir=str(work), stdout=out, stderr=err,
                             env=child_env(),
                             extra_args=["--flush-ms", str(RECORDER_FLUSH_MS_LIVE if (t.serve or t.spawn)
                                                           else RECORDER_FLUSH_MS)])
    finally:
        out.close()
        err.close()
    # below the servo processes, and off their cores when there are others: it yields to
    # them, buffering (set at once: the threads it starts later inherit both)
    try:
        os.setpriority(os.PRIO_PROCESS, rp.proc.pid, RECORDER_NICE)
    except (OSError, AttributeError):
        pass
    try:
        spare = os.sched_getaffinity(0) - {c for c in servo_cores if c is not None}
        if spare and spare != os.sched_getaffinity(0):
            os.sched_setaffinity(rp.proc.pid, spare)
    except (OSError, AttributeError):
        pass
    try:
        ready = rp.wait_ready(60.0)
    except RuntimeError as exc:
        rp.stop(5.0)
        lines = [ln for ln in (work / "recorder.stderr").read_text(errors="replace").splitlines() if ln.strip()]
        raise RunFailed(f"telemetry recorder: {exc}" + (f": {lines[-1]}" if lines else "")) from None
    return rp, ready


def _node_args(req: RunRequest, spec: str, records: Path, core: int | None) -> list[str]:
    args = ["--scenario", req.scenario, "--bus", spec, "--records", str(records),
            "--core", "none" if core is None else str(core), "--mode", req.mode,
            "--timeout", repr(req.timeout_s), "--wait", req.wait,
            "--ready-timeout", repr(req.ready_timeout_s)]
    if req.spin_us is not None:
        args += ["--spin-us", repr(req.spin_us)]
    if req.sleep_share is not None:
        args += ["--sleep-share", repr(req.sleep_share)]
    if req.plant:
        args += ["--plant", req.plant]
    if req.rate_hz:
        args += ["--rate", repr(req.rate_hz)]
    if req.duration_s:
        args += ["--duration", repr(req.duration_s)]
    if req.delay_fraction is not None:
        args += ["--delay-fraction", repr(req.delay_fraction)]
    if req.rt is True or req.rt == "on":
        args.append("--rt")
    elif req.rt is False or req.rt == "off":
        args.append("--no-rt")
    if req.wire:
        args += ["--wire", req.wire]
    if req.telemetry is not None:
        args += _telemetry_node_args(req.telemetry)
    return args


class Interrupted(Exception):
    """SIGINT / SIGTERM reached the launcher during a run (raised by its handler)."""


class _Signals:
    """While a run is on (``armed``), SIGINT and SIGTERM raise :class:`Interrupted` in the
    launcher's main thread; once the nodes are done (``disarm()``) they are only noted
    (``late``): the records are being merged and the summary is printed a moment later."""

    def __init__(self):
        self.armed = True
        self.late: str | None = None

    def handler(self, signum, _frame):
        name = signal.Signals(signum).name
        if self.armed:
            self.armed = False           # a second signal while stopping the nodes does not cut that short
            raise Interrupted(name)
        self.late = name

    def disarm(self) -> None:
        self.armed = False


_NO_SIGNALS = _Signals()


@contextmanager
def _signals_interrupt():
    """:class:`_Signals` installed for SIGINT and SIGTERM in the main thread (elsewhere they are
    left alone); the previous handlers come back afterwards."""
    sigs = _Signals()
    if threading.current_thread() is not threading.main_thread():
        yield sigs
        return
    saved = {sig: signal.signal(sig, sigs.handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield sigs
    finally:
        for sig, h in saved.items():
            signal.signal(sig, h)


def _stop_nodes(bus, cdc, nodes: dict[str, "_Node"], grace_s: float = 5.0) -> str:
    """RunControl STOP (the documented way to end a run), then SIGTERM, then SIGKILL to any
    node still running; returns what it took."""
    how = []
    if bus is not None:
        try:
            rtnode.send_stop(bus, cdc)
            how.append("RunControl STOP")
        except can.CanError:
            pass
    deadline = time.monotonic() + grace_s
    while any(n.proc.poll() is None for n in nodes.values()) and time.monotonic() < deadline:
        time.sleep(0.01)
    for sig, wait_s in ((signal.SIGTERM, 2.0), (signal.SIGKILL, 1.0)):
        left = [n for n in nodes.values() if n.proc.poll() is None]
        if not left:
            break
        for n in left:
            n.proc.send_signal(sig)
        how.append(f"{sig.name} to {', '.join(n.name for n in left)}")
        deadline = time.monotonic() + wait_s
        while any(n.proc.poll() is None for n in left) and time.monotonic() < deadline:
            time.sleep(0.01)
    return ", then ".join(how)


def new_data_id() -> int:
    """A run's E2E data ID, at random (1..65535)."""
    return secrets.randbelow(codec.DATA_ID_MAX) + 1


def run(req: RunRequest, *, on_bus: Callable[[BusChoice], None] | None = None,
        on_start: Callable[[dict[str, _Node], BusChoice], None] | None = None,
        on_recorder: Callable[[dict], None] | None = None,
        keep_dir: str | Path | None = None) -> RunResult:
    """Run both nodes and merge their records; :class:`RunFailed` when a node fails, a fault
    ended the run or it was interrupted (then ``RunFailed.summary`` holds what was merged).

    ``on_bus(choice)`` is called once the bus is chosen (the CLI prints the line);
    ``on_recorder(ready)`` once the telemetry recorder is subscribed, before the nodes
    start (``ready["web_url"]`` with ``serve``); ``on_start(nodes, choice)`` right after
    START was sent (tests use it to kill a node or to put junk on the bus).
    ``keep_dir``: keep the record files there (else a temporary directory, always removed).

    Each run gets its own data ID (:func:`new_data_id`; ``req.data_id`` to name one), handed
    to the nodes in their environment, and, on the host-local bus, its own port unless the
    bus spec names one.  SIGINT / SIGTERM: RunControl STOP, the nodes save their records,
    the partial summary is merged and raised with the reason (:class:`RunFailed`).
    """
    scn = _validate(req)
    writer = open_bus_log(req.bus_log) if req.bus_log else None   # fail on a bad suffix before starting
    if writer is not None:
        writer.stop()
    data_id = req.data_id if req.data_id is not None else (
        codec.DEFAULT_DATA_ID if is_external(req) and req.dut_cmd is None else new_data_id())
    cdc = codec.ServoCodec(data_id)
    with _signals_interrupt() as sigs:
        try:
            return _run(req, scn, cdc, sigs, on_bus, on_start, on_recorder, keep_dir)
        except Interrupted as exc:      # before the nodes were there: nothing to merge
            raise RunFailed(f"interrupted by {exc} before the run started") from None


def _run(req, scn, cdc, sigs, on_bus, on_start, on_recorder, keep_dir) -> RunResult:
    bus, choice = open_bus(req.bus, node="launcher", receive_ids=None, own_port=True)
    if on_bus is not None:
        on_bus(choice)
    work = Path(keep_dir) if keep_dir else Path(tempfile.mkdtemp(prefix="hdd-hil-run-"))
    try:
        return _run_in(req, scn, cdc, sigs, bus, choice, work, on_start, on_recorder)
    finally:
        if not keep_dir:
            shutil.rmtree(work, ignore_errors=True)


def _run_in(req, scn, cdc, sigs, bus, choice, work: Path, on_start, on_recorder) -> RunResult:
    work.mkdir(parents=True, exist_ok=True)
    frames: list[can.Message] | None = [] if req.bus_log else None
    nodes: dict[str, _Node] = {}
    tel = req.telemetry
    recorder = ready = report = None
    interrupted = None
    started = False
    t_start = time.monotonic()
    env = child_env(PYTHONUNBUFFERED="1", **{rtnode.DATA_ID_ENV: str(cdc.data_id)})
    root = import_root(req.controller)       # a user's package.module:Class: where this process found it
    if root is not None:
        env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    try:
        if tel is not None and tel.recorder:
            # idle timeout: covers the nodes' start-up; the launcher stops it itself after the run
            recorder, ready = _start_recorder(tel, work, req.ready_timeout_s + 30.0 + tel.wait_s,
                                              (req.plant_core, req.controller_core),
                                              streams=RIG_STREAMS // 2 if is_external(req) else RIG_STREAMS)
            if on_recorder is not None:
                on_recorder(ready)
        if frames is not None:   # room for every frame of the run (~1 kB each on udp_multicast)
            rtnode.enlarge_receive_buffer(bus, int(min(512 << 20, max(8 << 20, 1536 * (2 * scn.n_steps + 1000)))))
        external = is_external(req)
        for name, module, core, extra in (
                ("controller", "rt_controller", req.controller_core,
                 ["--controller", canonical(req.controller)] + list(req.controller_args)
                 + (["--inject-delay", req.inject_delay] if req.inject_delay else [])),
                ("plant", "rt_plant", req.plant_core,
                 (["--seed", str(req.seed)] if req.seed is not None else [])
                 + (["--wall-clock"] if req.wall_clock else [])
                 + ["--watchdog-periods", "none" if req.watchdog_periods is None else str(req.watchdog_periods)]
                 + list(req.plant_args))):
            records = work / f"{name}.npz"
            stderr = work / f"{name}.stderr"
            if name == "controller" and external:
                if req.dut_cmd is None:      # one already on the bus (a board on a CAN adapter): wait for it
                    continue
                import shlex
                cmd = shlex.split(req.dut_cmd)
                denv = {**env, **dut_env(choice, scn, cdc.data_id)}
            else:
                cmd = [sys.executable, "-m", module] + _node_args(req, choice.spec, records, core) + extra
                denv = env
            with open(stderr, "wb") as err:
                try:
                    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=err, stderr=err, env=denv)
                except OSError as exc:
                    raise RunFailed(f"--dut-cmd {req.dut_cmd!r} could not be started: {exc.strerror}") from None
            nodes[name] = _Node(name, proc, records, stderr)
        _await_ready(bus, cdc, nodes, req.ready_timeout_s, frames)
        seed = scn.seed if req.seed is None else req.seed
        _start(bus, cdc, nodes, seed, frames)
        started = True
        if on_start is not None:
            on_start(nodes, choice)
        limit = 30.0 + 3.0 * scn.duration_s + req.timeout_s * 3 + (scn.n_steps * 2e-3 if req.mode == "lockstep" else 0)
        listener = None
        if frames is not None:
            listener = _Listener(bus, frames)
            listener.start()
        try:
            if is_external(req):
                # the run is the plant's: when it is done the controller under test is asked to stop
                _await_exit({"plant": nodes["plant"]}, limit)
                dut = {k: v for k, v in nodes.items() if k == "controller"}
                if dut:
                    how = _stop_nodes(bus, cdc, dut, grace_s=2.0)
                    nodes["controller"].stopped_by = how if "SIG" in how else None
            else:
                _await_exit(nodes, limit)
        finally:
            if listener is not None:
                listener.finish()
    except Interrupted as exc:
        interrupted = f"interrupted by {exc}" + ("" if started else " before the start")
        # running nodes save their records after STOP; ones not yet READY have nothing to save
        how = _stop_nodes(bus, cdc, nodes, grace_s=5.0 if started else 0.3)
        interrupted += f" ({how})" if how else ""
        sigs.disarm()
    except BaseException:
        for node in nodes.values():
            if node.proc.poll() is None:
                node.proc.kill()
                node.proc.wait()
        if recorder is not None:
            recorder.stop(10.0)          # closes the .rrd with what it got
        raise
    finally:
        sigs.disarm()                    # the nodes are done: from here on a signal only waits for the summary
        bus.shutdown()
    wall = time.monotonic() - t_start
    if recorder is not None:
        report = _finish_recorder(recorder, nodes, tel, quick=interrupted is not None)
    n_logged = bus_log_error = None
    if req.bus_log and frames is not None:
        try:                             # a failed write (a full disk) must not lose the run's summary
            with open_bus_log(req.bus_log, channel=channel_name(choice.interface, choice.channel)) as w:
                for m in frames:
                    m.channel = None     # the writer's: the bus this run used
                    w(m)
        except (OSError, UserError) as exc:
            bus_log_error = f"cannot write: {getattr(exc, 'strerror', None) or exc}"
        n_logged = len(frames)
    failures = [f"{n.name} {n.describe_exit()}" for n in nodes.values()
                if n.proc.returncode != 0 and not (n.name == "controller" and is_external(req)
                                                   and getattr(n, "stopped_by", None))]
    if interrupted:
        failures.insert(0, interrupted)
    loaded = {}
    for name, node in nodes.items():
        if node.records.exists():
            try:
                loaded[name] = rtnode.load_records(node.records)
            except (OSError, ValueError, KeyError) as exc:
                failures.append(f"{name} records unreadable ({exc})")
    if recorder is not None and report is None:
        failures.append("telemetry recorder: no report (" + _recorder_exit(recorder, work) + ")")
    summary = None
    result = None
    from rt_controller.node import ControllerRecords
    from rt_plant.emulator import PlantRecords

    if "plant" in loaded and "controller" not in loaded:    # the controller died: merge what the plant saw
        if is_external(req):                                 # its records are the plant's alone
            dut = nodes.get("controller")
            loaded["controller"] = ({k: v[:0] for k, v in ControllerRecords(0).columns.items()},
                                    {"status": "external", "reason": "", "counts": {},
                                     "controller": f"external ({req.dut_cmd or 'already on the bus'})",
                                     "end": dut.describe_exit() if dut is not None else "not started by the rig"})
        else:
            loaded["controller"] = ({k: v[:0] for k, v in ControllerRecords(0).columns.items()},
                                    {"status": "no records", "reason": nodes["controller"].describe_exit(),
                                     "controller": req.controller.upper(), "counts": {}})
    if "controller" in loaded and "plant" not in loaded:    # the plant died: what the controller saw
        loaded["plant"] = ({k: v[:0] for k, v in PlantRecords(0).columns.items()},
                           {"status": "no records", "reason": nodes["plant"].describe_exit(), "mode": req.mode,
                            "seed": scn.seed if req.seed is None else req.seed, "n_run": 0, "n_valid": 0,
                            "n_steps": scn.n_steps, "diverged": False, "counts": {}})
    if "plant" in loaded and "controller" in loaded:
        (pc, pm), (cc, cm) = loaded["plant"], loaded["controller"]
        rows = max(len(next(iter(pc.values()), ())), len(next(iter(cc.values()), ())))
        pc = rtnode.pad_columns(pc, rows, PlantRecords.fill_values())       # the nodes write only the rows
        cc = rtnode.pad_columns(cc, rows, ControllerRecords.fill_values())  # they reached
        summary, record = summarize_run(scn, req, choice, pc, pm, cc, cm)
        summary["details"]["wall_s"] = wall
        summary["details"]["data_id_source"] = "given" if req.data_id is not None else "random, this run's own"
        if n_logged is not None:
            logged_pos = sum(1 for m in frames if m.arbitration_id == codec.ID_POSITION_SAMPLE)
            logged_cmd = sum(1 for m in frames if m.arbitration_id == codec.ID_CURRENT_COMMAND)
            fr = summary["frames"]
            missing = max(0, fr["pos_sent"] - logged_pos) + max(0, fr["cmd_sent"] - logged_cmd)
            summary["details"]["bus_log"] = {"path": str(req.bus_log), "frames": n_logged, "missing": missing,
                                             "error": bus_log_error}
        if tel is not None:
            summary["telemetry"] = summarize_telemetry(tel, pc, pm, cc, cm, report, ready)
        result = RunResult(summary, scn, record, pc, pm, cc, cm, choice, n_logged, report, ready)
    if failures:
        reason = "; ".join(failures)
        if summary is not None:
            summary["outcome"] = outcome(summary, reason, interrupted)
        raise RunFailed(reason, summary)
    if result is None:
        raise RunFailed("no records from " + " and ".join(n for n in ("plant", "controller") if n not in loaded))
    summary["outcome"] = outcome(summary, None, None)
    return result


def outcome(summary: dict, reason: str | None, interrupted: str | None) -> dict:
    """The ``outcome`` of a run summary: ``status`` ``completed`` (exit 0), ``failed`` (a node
    failed or a fault ended the run: exit 3) or ``interrupted`` (SIGINT / SIGTERM: exit 3),
    the ``reason`` and the ``fault`` a node reported (or None), and ``exit_status``."""
    d = summary.get("details", {})
    faults = [v for v in (d.get("plant", {}).get("fault"), d.get("controller", {}).get("fault")) if v]
    status = "completed" if reason is None else ("interrupted" if interrupted else "failed")
    return {"status": status, "reason": reason, "fault": "; ".join(faults) or None,
            "exit_status": 0 if reason is None else 3}


def _finish_recorder(rp, nodes: dict[str, _Node], tel: TelemetryOptions, quick: bool = False) -> dict | None:
    """The recorder's report: it stops by itself once the four streams sent their end
    markers; when a node failed (no end marker will come) it is stopped after a short grace
    (``quick``, an interrupted run: a shorter one)."""
    if not quick and all(n.proc.returncode == 0 for n in nodes.values()):
        return rp.wait(tel.report_timeout_s)
    try:
        rp.proc.wait(timeout=0.3 if quick else 2.0)
    except subprocess.TimeoutExpired:
        pass
    return rp.stop(5.0 if quick else 20.0)


def _recorder_exit(rp, work: Path) -> str:
    rc = rp.proc.returncode
    try:
        lines = [ln for ln in (work / "recorder.stderr").read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        lines = []
    return f"exit {rc}" + (f": {lines[-1]}" if lines else "")


def _await_ready(bus: can.BusABC, cdc: codec.ServoCodec, nodes: dict[str, _Node], timeout_s: float,
                 frames: list[can.Message] | None) -> None:
    """Until both the plant and the controller say READY (a controller the rig did not start, too:
    ``--controller external`` without ``--dut-cmd``), or one of the processes the rig started exits."""
    want = {codec.ID_HEARTBEAT_PLANT: "plant", codec.ID_HEARTBEAT_CONTROLLER: "controller"}
    seen: set[str] = set()
    last_seq, steps = -1, 0          # another run's plant: PositionSample seqs counting up, one by one
    deadline = time.monotonic() + timeout_s
    while seen != set(want.values()):
        for node in nodes.values():
            if node.proc.poll() is not None:
                raise RunFailed(f"{node.name} {node.describe_exit()} before the start")
        if time.monotonic() > deadline:
            missing = ", ".join(sorted(set(want.values()) - seen))
            hint = ("; is the controller under test on this bus, with this run's data ID (docs/dut.md)?"
                    if "controller" in missing and "controller" not in nodes else "")
            raise RunFailed(f"no READY heartbeat from {missing} within {timeout_s:g} s{hint}")
        msg = bus.recv(0.05)
        if msg is None:
            continue
        if frames is not None:
            frames.append(msg)
        if msg.arbitration_id == codec.ID_POSITION_SAMPLE and not codec.frame_kind_fault(msg) and len(msg.data) == 8:
            seq = int.from_bytes(bytes(msg.data[2:4]), "little")
            steps = steps + 1 if seq == (last_seq + 1) & 0xFFFF else 0
            last_seq = seq
            if steps >= 5:           # junk or a stray frame is counted by the nodes; a live plant is refused
                raise RunFailed("the bus is in use by another run (its plant's PositionSamples before the start); "
                                "choose another --bus, e.g. udp_multicast:239.74.163.2:PORT")
        name = want.get(msg.arbitration_id)
        if name:
            cause, state, *_ = cdc.read_heartbeat(msg)
            if not cause and state == codec.STATE_READY:
                seen.add(name)


#: START again when a node still says READY this long after the last START (a frame lost)
START_REPEAT_S = 0.03


def _start(bus: can.BusABC, cdc: codec.ServoCodec, nodes: dict[str, _Node], seed: int,
           frames: list[can.Message] | None, timeout_s: float = 2.0) -> None:
    """Send RunControl START until the plant is seen to have started (a PositionSample of
    this run, or a heartbeat other than READY); the controller starts on START or on the
    plant's first sample, whichever it hears first. A plant still sending READY after
    :data:`START_REPEAT_S` missed the START (a frame lost on a full receive queue): START
    again (a running node ignores it). Returns at the first sign of the plant (this process
    must not compete for the CPU with the two servo loops), or after ``timeout_s``; the
    nodes' own timeouts judge the rest."""
    bus.send(rtnode.run_control_frame(cdc, codec.RUN_START, seed))
    t_sent = time.monotonic()
    deadline = t_sent + timeout_s
    while time.monotonic() < deadline:
        if any(n.proc.poll() is not None for n in nodes.values()):
            return
        msg = bus.recv(0.005)
        if msg is None:
            continue
        if frames is not None:
            frames.append(msg)
        aid = msg.arbitration_id
        if aid == codec.ID_POSITION_SAMPLE:
            if cdc.read_position_sample(msg, 0)[0] == 0:
                return
        elif aid == codec.ID_HEARTBEAT_PLANT:
            cause, state, *_ = cdc.read_heartbeat(msg)
            if cause:
                continue
            if state != codec.STATE_READY:
                return
            if time.monotonic() - t_sent > START_REPEAT_S:
                bus.send(rtnode.run_control_frame(cdc, codec.RUN_START, seed))
                t_sent = time.monotonic()


def _await_exit(nodes: dict[str, _Node], limit_s: float) -> None:
    deadline = time.monotonic() + limit_s
    while any(n.proc.poll() is None for n in nodes.values()):
        if time.monotonic() > deadline:
            for n in nodes.values():
                if n.proc.poll() is None:
                    n.proc.kill()
                    n.proc.wait()
            raise RunFailed(f"the run did not finish within {limit_s:.0f} s; both nodes killed")
        time.sleep(0.05)


class _Listener(threading.Thread):
    """Reads every frame into ``frames`` at SCHED_IDLE (see the module docstring)."""

    def __init__(self, bus: can.BusABC, frames: list[can.Message]):
        super().__init__(name="bus-log", daemon=True)
        self.bus, self.frames = bus, frames
        self.stop = threading.Event()
        self.policy = "SCHED_OTHER"

    def run(self) -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))   # this thread only
            self.policy = "SCHED_IDLE"
        except (OSError, AttributeError):
            pass
        recv, append = self.bus.recv, self.frames.append
        while not self.stop.is_set():
            m = recv(0.05)
            if m is not None:
                append(m)
        while (m := recv(0.05)) is not None:      # the rest, now that the nodes are done
            append(m)

    def finish(self) -> None:
        self.stop.set()
        self.join()


# ----------------------------------------------------------------------- merging
def _us(values: np.ndarray) -> dict[str, float]:
    s = summarize_us(values, unit="ns")
    return {k: s[k] for k in ("p50", "p99", "p999", "max")}


def build_record(scn: Scenario, pc: dict, pm: dict, cc: dict, cm: dict) -> Record:
    """A :class:`rt_controller.simulate.Record` of the two-process run (samples 0 .. n_valid-1)."""
    n = int(pm["n_valid"])
    sl = slice(0, n)
    theta = np.stack([cc[f"theta{i}"][sl] for i in range(4)], axis=1)
    return Record(dt=scn.dt, t=np.arange(n) * scn.dt, y=pc["y"][sl], y_m=quantize_position_array(pc["y_m_raw"][sl]),
                  y_d=pc["y_d"][sl], target=pc["target"][sl], u=pc["u"][sl], theta=theta, p=cc["p"][sl],
                  mode=cc["mode"][sl].astype(float), rro=pc["rro"][sl], nrro=pc["nrro"][sl], f_d=pc["f_d"][sl],
                  n_valid=n, diverged=bool(pm["diverged"]), clamps=int(cm.get("clamps", 0)),
                  meta={"controller": cm.get("controller", "?"), "scenario": scn.name, "seed": pm["seed"],
                        "rate_hz": scn.rate_hz, "delay_fraction": scn.delay_fraction,
                        "trajectory_end_s": scn.trajectory().end_s})


def _inject_summary(cm: dict, cc: dict, rx_ok) -> dict | None:
    """``details.inject_delay``: the distribution asked for and the delays injected (us)."""
    inj = cm.get("inject_delay")
    if not inj:
        return None
    d = cc.get("inject_ns", np.zeros(0))[rx_ok] if "inject_ns" in cc else np.zeros(0)
    return {**inj, "injected_us": _us(d.astype(float))}


def _bursts(miss: np.ndarray) -> int:
    """Number of maximal runs of consecutive deadline misses."""
    if miss.size == 0:
        return 0
    m = miss.astype(np.int8)
    return int(np.count_nonzero(np.diff(np.concatenate(([0], m))) == 1))


def summarize_run(scn: Scenario, req: RunRequest, choice: BusChoice, pc: dict, pm: dict, cc: dict,
                  cm: dict) -> tuple[dict, Record | None]:
    """The ``hdd-hil run --json`` document (docs/realtime.md) and the merged Record."""
    n = int(pm.get("n_run", 0))
    record = build_record(scn, pc, pm, cc, cm) if int(pm.get("n_valid", 0)) >= 2 else None
    if record is not None:
        sim = summarize(scn, record)
    else:
        sim = {"verdict": "fail", "stable": False, "reason": "fewer than two samples recorded",
               "diverged_at_s": math.nan,
               "indices": {k: math.nan for k in ("L2_e", "e_M", "e_F", "L2_u", "L2_du", "c_u")},
               "pes": {}, "settle_time_s": math.nan}
    pcnt, ccnt = pm.get("counts", {}), cm.get("counts", {})
    sl = slice(0, n)
    tick, grid, arr = pc["tick_ns"][sl], pc["grid_ns"][sl], pc["arrival_ns"][sl]
    miss = pc["miss"][sl]
    realtime = pm.get("mode") == "realtime"
    ok = arr >= 0
    rx_ok = cc["rx_ns"] >= 0
    misses = int(np.count_nonzero(miss))
    timing = {
        "samples": n,
        "deadline_misses": misses if realtime else 0,
        "miss_rate": (misses / n if n else math.nan) if realtime else 0.0,
        "tick_lateness_us": _us((tick - grid).astype(float)) if realtime else _us(np.zeros(0)),
        "round_trip_us": _us((arr - tick)[ok].astype(float)),
        "compute_us": _us((cc["enc_ns"] - cc["rx_ns"])[rx_ok].astype(float)),
    }
    frames = {
        "pos_sent": int(pcnt.get("pos_sent", 0)),
        "pos_received": int(ccnt.get("pos_received", 0)),
        "cmd_sent": int(ccnt.get("cmd_sent", 0)),
        "cmd_received": int(pcnt.get("cmd_received", 0)),
        "stale": int(pcnt.get("stale", 0)) + int(ccnt.get("stale", 0)),
        "bad": int(pcnt.get("bad", 0)) + int(ccnt.get("bad", 0)),
        "rejected": _rejected_total(pcnt, ccnt),
    }
    on_time = (pc["applied_seq"][sl] == np.arange(n))
    tau = pc["tau"][sl]
    tau = tau[np.isfinite(tau)]
    details = {
        "n_steps": int(pm.get("n_steps", scn.n_steps)),
        "late_applied": int(pcnt.get("late_applied", 0)),
        "superseded": int(pcnt.get("superseded", 0)),
        "held_periods": int(pcnt.get("held", 0)),
        "longest_hold_periods": int(pcnt.get("max_consecutive_held", 0)),
        "miss_bursts": _bursts(miss) if realtime else 0,
        "loop_wall_s": ((pm["t_end_ns"] - pm["t0_ns"]) / 1e9 if pm.get("t_end_ns") and pm.get("t0_ns") else None),
        "controller_stalls": int(ccnt.get("stalls", 0)),
        "controller_stalled_ms": float(ccnt.get("stalled_us", 0.0)) / 1000,
        "plant_slips": int(pcnt.get("slips", 0)),
        "plant_slipped_ms": float(pcnt.get("slipped_us", 0.0)) / 1000,
        "slip_threshold_us": pm.get("slip_us"),
        "commands_after_end": int(pcnt.get("after_end", 0)),
        "samples_lost": int(ccnt.get("lost", 0)),
        "stale": {"plant": int(pcnt.get("stale", 0)), "controller": int(ccnt.get("stale", 0))},
        "bad": {"plant": int(pcnt.get("bad", 0)), "controller": int(ccnt.get("bad", 0))},
        "rejected": {"plant": dict(pcnt.get("rejected", {})), "controller": dict(ccnt.get("rejected", {}))},
        "safe_state": {"watchdog_periods": pm.get("watchdog_periods"),
                       "entries": int(pcnt.get("safe_entries", 0)), "periods": int(pcnt.get("safe_periods", 0)),
                       "at_end": bool(pm.get("safe_at_end", False)),
                       "samples_seen_by_controller": int(ccnt.get("safe_samples", 0))},
        "controller_resyncs": int(ccnt.get("resyncs", 0)),
        # lockstep: samples the plant sent again for want of an answer, and the repeated
        # samples the controller answered again (a frame lost on the host bus)
        # datagrams the kernel dropped for each node's full receive queue (host-local bus only)
        "bus_rx_drops": {"plant": pcnt.get("bus_rx_drops"), "controller": ccnt.get("bus_rx_drops")},
        "lockstep_resent": {"samples": int(pcnt.get("resent", 0)), "answers": int(ccnt.get("reanswered", 0))},
        "other_frames": int(pcnt.get("other", 0)) + int(ccnt.get("other", 0)),
        "arrival_fraction": ({"p1": float(np.percentile(tau, 1)), "p50": float(np.percentile(tau, 50)),
                              "p99": float(np.percentile(tau, 99))} if realtime and tau.size else None),
        "plant_send_us": _us((pc["sent_ns"][sl] - tick).astype(float)),
        "plant_step_us": _us((pc["done_ns"][sl] - arr)[on_time].astype(float)),
        "controller_send_us": _us((cc["tx_ns"] - cc["enc_ns"])[rx_ok & (cc["tx_ns"] >= 0)].astype(float)),
        "commands_skipped": int(ccnt.get("skipped", 0)),
        "publish_us": {"plant": _us(pc["pub_ns"][sl][pc["pub_ns"][sl] > 0].astype(float)),
                       "controller": _us(cc["pub_ns"][cc["pub_ns"] > 0].astype(float))},
        "settle_time_s": sim.get("settle_time_s", math.nan),
        "diverged": bool(pm.get("diverged", False)),
        "wire": ({"plant": pm.get("wire"), "controller": cm.get("wire")} if pm.get("wire") or cm.get("wire") else None),
        "inject_delay": _inject_summary(cm, cc, rx_ok),
        "plant": {k: pm.get(k) for k in ("status", "reason", "fault", "stopped_by", "core", "rt", "rcvbuf", "wait",
                                         "cpu_duty", "receive_times", "memory")},
        "controller": {k: cm.get(k) for k in ("status", "reason", "fault", "core", "rt", "rcvbuf", "end", "wait",
                                              "cpu_duty", "receive_times", "memory", "telemetry_names")},
    }
    if realtime and n:
        from .misses import attribute, rig_failure

        details["misses"] = attribute(pc, cc, n, scn.rate_hz)
        details["cpu_duty"] = {"plant": pm.get("cpu_duty"), "controller": cm.get("cpu_duty")}
    doc = {
        "bus": {"interface": choice.interface, "channel": choice.channel, "reason": choice.reason},
        "mode": pm.get("mode", req.mode),
        "rate_hz": scn.rate_hz,
        "controller": cm.get("controller", req.controller),
        "scenario": scn.name,
        "stable": bool(sim["stable"]) and n == int(pm.get("n_steps", scn.n_steps)),
        "verdict": sim["verdict"] if n == int(pm.get("n_steps", scn.n_steps)) else "fail",
        "reason": sim["reason"] or ("" if n == int(pm.get("n_steps", scn.n_steps))
                                    else f"the run ended after {n} of {int(pm.get('n_steps', scn.n_steps))} samples"),
        "diverged_at_s": sim.get("diverged_at_s", math.nan),
        "settle_time_s": sim.get("settle_time_s", math.nan),
        "indices": sim["indices"],
        "pes": sim["pes"],
        "timing": timing,
        "frames": frames,
        "details": details,
    }
    if realtime and n:
        rig = rig_failure(doc, details["misses"], scn.rate_hz)
        doc["rig"] = {"held_real_time": rig is None, "reason": rig}
        if rig:
            doc["reason"] = rig
    return doc, record


def _rejected_total(pcnt: dict, ccnt: dict) -> dict[str, int]:
    """Rejected frames of both nodes by cause (:data:`bridge.codec.CAUSES`), every cause listed."""
    out = {name: 0 for name in codec.CAUSES[1:]}
    for cnt in (pcnt, ccnt):
        for name, v in (cnt.get("rejected") or {}).items():
            out[name] = out.get(name, 0) + int(v)
    return out


def _loop_cost(pub_ns: np.ndarray, mask: np.ndarray) -> tuple[float | None, dict]:
    """Mean cost of ``hook(k)`` per servo sample [ns] as the loop measured it (``pub_ns``,
    the calls that built and sent a block included) and the per-call percentiles [us]."""
    v = pub_ns[mask].astype(float)
    if not v.size:
        return None, _us(np.zeros(0))
    return float(v.mean()), _us(v)


def summarize_telemetry(tel: TelemetryOptions, pc: dict, pm: dict, cc: dict, cm: dict, report: dict | None,
                        ready: dict | None) -> dict:
    """The ``"telemetry"`` part of the run summary (docs/telemetry.md).

    ``ns_per_sample``: per node, the loop's own measurement of the telemetry hook per
    servo sample (``pub_ns``, amortised over the run: the one call in a block's worth that
    builds and sends the block included, with ``offload="inline"``); ``call_us``: its
    per-call percentiles; ``offload``: ``sidecar`` (the default: a process per node builds
    and sends the blocks, :mod:`telemetry.sidecar`; ``sidecar_cpu_s`` the CPU it spent on
    them during the run) or ``inline``; ``nodes``: each node's publisher figures
    (``hook.stats()``: ``ns_per_sample`` there is per published group row, packing and
    puts only, wherever they ran).  With a recorder: ``complete``,
    ``gaps``, ``streams`` (blocks and samples per stream) and ``samples``
    (``{"<node>/<group>/<channel>": {"received", "expected"}}``, as ``hdd-hil review``)."""
    n = int(pm.get("n_run", 0))
    plant_mask = np.zeros(len(pc["pub_ns"]), dtype=bool)
    plant_mask[:n] = True
    ctrl_mask = cc["rx_ns"] >= 0
    nodes = {"plant": pm.get("telemetry"), "controller": cm.get("telemetry")}
    per, call = {}, {}
    for name, col, mask in (("plant", pc["pub_ns"], plant_mask), ("controller", cc["pub_ns"], ctrl_mask)):
        per[name], call[name] = _loop_cost(col, mask)
    stats = [v for v in nodes.values() if isinstance(v, dict)]
    doc = {
        "rig": tel.rig,
        "offload": "inline" if tel.inline else "sidecar",
        "ns_per_sample": per,
        "call_us": call,
        "target_ns_per_sample": 2000.0,
        "sidecar_cpu_s": ({name: (v or {}).get("pump_cpu_s") for name, v in nodes.items()}
                          if not tel.inline else None),
        "blocks": sum(int(v.get("blocks") or 0) for v in stats),
        "put_errors": sum(int(v.get("put_errors") or 0) for v in stats),
        "nodes": nodes,
        "recording": str(tel.record) if tel.record else None,
        "web_url": (ready or {}).get("web_url"),
        "recorder": None,
        "complete": None,
        "gaps": None,
        "streams": {},
        "samples": {},
    }
    if report is not None:
        from telemetry import layout

        doc["recorder"] = {k: report.get(k) for k in ("reason", "elapsed_s", "messages", "bad_messages",
                                                       "sink_errors")}
        streams = [st for st in report.get("streams", []) if st.get("rig") == tel.rig]
        doc["gaps"] = sum(len(st.get("gaps", [])) for st in streams)
        want = {("plant", "plant"), ("plant", "timing"), ("controller", "controller"), ("controller", "timing")}
        if cm.get("status") == "external":       # the controller under test publishes nothing of the rig's
            want = {w for w in want if w[0] == "plant"}
        seen = {(st["node"], st["group"]) for st in streams}
        doc["complete"] = bool(streams) and want <= seen and all(st.get("complete") for st in streams)
        for st in streams:
            doc["streams"][f"{st['node']}/{st['group']}"] = {
                k: st.get(k) for k in ("received_samples", "expected_samples", "received_blocks", "expected_blocks",
                                       "lost_blocks", "gaps", "complete")}
            chans = st.get("channels") or (layout.channels_of(st["group"]) if st["group"] in layout.GROUPS else ())
            for ch in chans:
                doc["samples"][f"{st['node']}/{st['group']}/{ch}"] = {"received": st.get("received_samples"),
                                                                      "expected": st.get("expected_samples")}
        for node, group in sorted(want - seen):
            doc["streams"][f"{node}/{group}"] = {"received_samples": 0, "expected_samples": None,
                                                 "complete": False}
    return doc


# ----------------------------------------------------------------------- table
def _f(x: Any, fmt: str = "{:.1f}") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return fmt.format(x)


def verdict_text(doc: dict) -> str:
    """``PASS`` or ``FAIL: reason`` (hdd_scenario.verdict)."""
    return "PASS" if doc.get("verdict") == "pass" else f"FAIL: {doc.get('reason') or 'not stable'}"


def indices_text(idx: dict) -> str:
    """The six indices of Sec. IV.A in the field's units: the errors in µm, the currents in mA."""
    def v(k, scale, unit):
        x = idx.get(k)
        return f"{_f(x * scale if x is not None else None, '{:.4g}')} {unit}".rstrip()
    return (f"L2[e] {v('L2_e', 1e6, 'µm')}   e_M {v('e_M', 1e6, 'µm')}   e_F {v('e_F', 1e6, 'µm')}   "
            f"L2[u] {v('L2_u', 1e3, 'mA')}   L2[Δu] {v('L2_du', 1e3, 'mA')}   c_u {v('c_u', 1.0, '')}")


def pes_text(pes: dict) -> str:
    """3 sigma PES against the 10 % guideline, with the RRO / NRRO split when there is one."""
    if not pes.get("samples"):
        return "no settled track-following samples (see the verdict)"
    pct = pes.get("three_sigma_pct_track")
    met = pes.get("guideline_met")
    s = (f"3σ {_f(1e3 * pes['three_sigma_um'] if pes.get('three_sigma_um') is not None else None, '{:.1f}')} nm "
         f"= {_f(pct, '{:.2f}')} % of the track pitch ("
         + ("meets" if met else "FAILS" if met is not None else "?") + " the 10 % guideline), "
         f"over {pes.get('samples', 0)} settled samples")
    if pes.get("rro_three_sigma_um") is not None and math.isfinite(pes.get("rro_three_sigma_um") or math.nan):
        s += (f"; RRO 3σ {1e3 * pes['rro_three_sigma_um']:.1f} nm, NRRO 3σ {1e3 * pes['nrro_three_sigma_um']:.1f} nm"
              f" over {pes.get('revolutions', 0)} revolutions")
    elif pes.get("rro_note"):
        s += f"; {pes['rro_note']}"
    return s


def format_table(doc: dict) -> str:
    """The readable summary of :func:`summarize_run`'s document."""
    t, fr, d = doc["timing"], doc["frames"], doc["details"]
    idx, pes = doc["indices"], doc["pes"]
    lines = [
        f"run       {doc['mode']}: {doc['controller']} on {doc['scenario']} at {doc['rate_hz']:g} Hz, "
        f"{t['samples']} of {d['n_steps']} samples: " + verdict_text(doc),
        "indices   " + indices_text(idx),
    ]
    if pes:
        lines.append("PES       " + pes_text(pes))
    st = doc.get("settle_time_s")
    if st is not None and math.isfinite(st):
        lines.append(f"settle    {st * 1e3:.2f} ms from the seek's start to |PES| within 10 % of the track pitch for 1 ms")
    lines.append(f"timing    {'[µs]':<14}{'p50':>9}{'p99':>9}{'p99.9':>9}{'max':>10}")
    for label, key in (("tick lateness", "tick_lateness_us"), ("round trip", "round_trip_us"),
                       ("compute", "compute_us")):
        s = t[key]
        lines.append(f"          {label:<14}{_f(s['p50']):>9}{_f(s['p99']):>9}{_f(s['p999']):>9}{_f(s['max']):>10}")
    if doc["mode"] == "realtime":
        lines.append(f"deadlines {t['deadline_misses']} missed of {t['samples']} ({_f(100 * t['miss_rate'], '{:.3f}')} %) "
                     f"in {d['miss_bursts']} bursts; {d['late_applied']} late commands applied, "
                     f"{d['superseded']} superseded; longest hold {d['longest_hold_periods']} periods")
        ms = d.get("misses")
        if ms and t["deadline_misses"]:
            lines.append("          causes: " + ", ".join(f"{v} {k}" for k, v in ms["counts"].items() if v)
                         + (f"; longest hold: {describe_hold(ms['longest'], doc['rate_hz'])}" if ms.get("longest") else ""))
        duty = d.get("cpu_duty") or {}
        if any(v is not None for v in duty.values()):
            lines.append("          loop CPU duty " + ", ".join(f"{k} {_f(100 * v, '{:.0f}')} %" for k, v in duty.items()
                                                         if v is not None)
                         + f"; {d.get('plant', {}).get('rt') or '?'}")
        if d.get("plant_slips"):
            lines.append(f"          the plant itself lost the CPU {d['plant_slips']} times "
                         f"({_f(d['plant_slipped_ms'], '{:.1f}')} ms): its clock paused (--wall-clock to count "
                         "these as misses)")
    else:
        lines.append("deadlines none in lockstep (each command awaited, applied at the fixed delay fraction)")
    lines.append(f"frames    position {fr['pos_sent']} sent / {fr['pos_received']} received, command "
                 f"{fr['cmd_sent']} sent / {fr['cmd_received']} received, {fr['stale']} stale, {fr['bad']} bad")
    rej = {k: v for k, v in (fr.get("rejected") or {}).items() if v}
    if rej:
        lines.append("rejected  " + ", ".join(f"{v} {k}" for k, v in rej.items()) + " (never acted on)")
    ss = d.get("safe_state") or {}
    if ss.get("entries"):
        lines.append(f"safe      the plant's watchdog tripped {ss['entries']} times ({ss['periods']} periods at 0 A, "
                     f"after {ss['watchdog_periods']} periods without a command)"
                     + ("; still in the safe state at the end" if ss.get("at_end") else ""))
    oc = doc.get("outcome")
    if oc and oc.get("status") != "completed":
        lines.append(f"outcome   {oc['status'].upper()} (exit {oc['exit_status']}): {oc['reason']}")
    if doc.get("telemetry"):
        lines += _telemetry_lines(doc["telemetry"])
    if d.get("wire"):
        w = d["wire"].get("plant") or d["wire"].get("controller") or {}
        lines.append(f"wire      {w.get('description', w.get('spec'))}: {w.get('frames', 0)} frames on the plant's "
                     f"model of it, longest queue wait {_f(w.get('max_queue_wait_us'))} µs")
    if d.get("inject_delay"):
        ij = d["inject_delay"]
        lines.append(f"injected  {ij['description']} before each command (p50 {_f(ij['injected_us']['p50'])} µs, "
                     f"max {_f(ij['injected_us']['max'])} µs)")
    if d.get("bus_log"):
        bl = d["bus_log"]
        if bl.get("error"):
            lines.append(f"bus log   {bl['frames']} frames NOT written to {bl['path']}: {bl['error']}")
        else:
            lines.append(f"bus log   {bl['frames']} frames written to {bl['path']}"
                         + (f"; {bl['missing']} servo frames MISSING (the receive buffer overflowed)"
                            if bl["missing"] else ""))
    return "\n".join(lines)


def _telemetry_lines(tm: dict) -> list[str]:
    per, call = tm["ns_per_sample"], tm["call_us"]

    def node(name: str) -> str:
        v = per.get(name)
        c = call.get(name) or {}
        return (f"{name} {_f(v / 1000 if v is not None else None, '{:.2f}')} µs"
                f" (p99 {_f(c.get('p99'))}, max {_f(c.get('max'))})")
    side = tm.get("sidecar_cpu_s") or {}
    how = ("blocks built and sent inside the loops" if tm.get("offload") == "inline" else
           "blocks built and sent by the sidecars: "
           + ", ".join(f"{k} {_f(v, '{:.2f}')} s CPU" for k, v in side.items()))
    lines = [f"telemetry rig {tm['rig']}: {node('plant')}, {node('controller')} per sample in the loop "
             f"(target <= {tm['target_ns_per_sample'] / 1000:g} µs amortised)",
             f"          {tm['blocks']} blocks, {tm['put_errors']} put errors; {how}"]
    if tm.get("recorder") is not None:
        what = tm["recording"] or "(no file)"
        state = "complete" if tm["complete"] else "NOT complete"
        lines.append(f"recording {what}: {state}, {tm['gaps']} gap(s); received/expected "
                     + ", ".join(f"{k} {v.get('received_samples')}/{_f(v.get('expected_samples'), '{}')}"
                                 for k, v in sorted(tm["streams"].items())))
    if tm.get("web_url"):
        lines.append(f"viewer    {tm['web_url']} (served while the recorder ran; a page opened then keeps "
                     "what it got" + (f"; afterwards: rerun {tm['recording']}" if tm.get("recording") else "") + ")")
    return lines
