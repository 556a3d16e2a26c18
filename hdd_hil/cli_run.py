"""``hdd-hil run``, ``hdd-hil replay`` and the real-time ``demo`` (registered by
:func:`register`; the lead's cli.py calls it from ``build_parser``).

Exit status: 0 done; 2 a user mistake (one line); 3 a node failed, a fault ended the
run, it was interrupted (SIGINT / SIGTERM) or did not finish (the reason on stderr, after
the summary when there is one, and in the summary's ``outcome``).
"""
from __future__ import annotations

import sys
from pathlib import Path

from hdd_core.errors import EXIT_RIG, EXIT_RUN_FAILED, EXIT_USER_ERROR, EXIT_VERDICT, UserError
from hdd_core.limits import bounded_duration as _duration
from hdd_core.limits import bounded_rate as _rate
from hdd_core.limits import bounded_seconds as _seconds
from hdd_core.limits import parse_data_id as _data_id
from hdd_core.limits import parse_seed as _seed
from hdd_core.limits import parse_watchdog as _watchdog
from hdd_core.limits import Range, option, renamed_option

#: a TCP port the user names
PORT = Range(1, 65535, "", "a TCP port", integer=True)


def register(sub) -> None:
    """Add ``run`` and ``replay`` to the ``hdd-hil`` subparsers."""
    from .cli_design import CONTROLLER_HELP
    p = sub.add_parser("run", help="the two-process real-time run over the servo bus, verdict",
                       description="Start the plant and the controller as two processes on the servo bus, "
                                   "start them together, wait, and print one summary (docs/realtime.md).")
    p.add_argument("--controller", required=True,
                   help=CONTROLLER_HELP + ", or external: a controller process of its own on the servo bus "
                        "(--dut-cmd, docs/dut.md)")
    p.add_argument("--dut-cmd", metavar="'CMD ARGS'",
                   help="with --controller external: start the controller under test with this command (its bus, "
                        "rate and data ID in its environment) and stop it at the end; without it the plant waits "
                        "for one already on the bus")
    p.add_argument("--scenario", required=True, help="scenario TOML file or shipped name")
    p.add_argument("--rate", type=_rate, metavar="HZ", help="servo rate (default: the scenario's)")
    p.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime",
                   help="realtime (default): ticks on the clock; lockstep: each command awaited (deterministic)")
    p.add_argument("--bus", default="auto", help="auto | socketcan:vcan0 | udp_multicast[:GROUP[:PORT]] | "
                                                 "INTERFACE:CHANNEL (default auto; on the host-local bus each "
                                                 "run gets a free port of its own unless PORT is named)")
    p.add_argument("--duration", type=_duration, metavar="S", help="run length (default: the scenario's; at most 3600)")
    p.add_argument("--bus-log", metavar="FILE", help="record every frame, in any format python-can writes and reads: .log (candump), "
                        ".asc, .blf, .trc, .csv, .db, .mf4 (needs asammdf), .log.gz/.trc.gz/.csv.gz")
    p.add_argument("--seed", type=_seed, help="plant noise seed (default: the scenario's)")
    p.add_argument("--plant", help="plant file or shipped name (default: the scenario's)")
    from bridge.rtnode import add_timing_args
    add_timing_args(p)
    p.add_argument("--wall-clock", action="store_true",
                   help="a fixed wall-clock grid: stalls of the plant process count as deadline misses too "
                        "(default: the plant's virtual clock pauses while the plant itself lost the CPU)")
    p.add_argument("--timeout", type=_seconds, default=2.0, metavar="S",
                   help="a node gives up when its peer is silent this long (default 2 s)")
    p.add_argument("--watchdog-periods", type=_watchdog, default=100, metavar="N",
                   help="the plant puts the coil in the safe state (0 A) after N periods without a command, "
                        "until commands come back; 'none': never (default 100: 5 ms at 20 kHz)")
    p.add_argument("--data-id", type=_data_id, default=None, metavar="N",
                   help="the run's E2E data ID, 1..65535 (default: a random one per run)")
    p.add_argument("--wire", metavar="SPEC",
                   help="model a physical CAN wire: can:BITRATE or canfd:NOMINAL:DATA; every frame reaches its "
                        "node after its time on the wire plus queueing (docs/realtime.md, 'A physical wire')")
    p.add_argument("--inject-delay", metavar="DIST",
                   help="hold each command back on the controller: fixed:D, uniform:A:B or hist:FILE (us)")
    p.add_argument("--json", action="store_true", help="print the JSON summary")
    from .cli_design import add_design_arguments
    add_design_arguments(p)
    add_telemetry_arguments(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("replay", help="feed a bus log's position stream to a controller offline",
                       description="Read the PositionSample frames of a bus log (any format python-can reads), step the "
                                   "controller on them offline and compare its commands with the logged ones.")
    p.add_argument("file", help="bus log written by `hdd-hil run --bus-log` (or any tool)")
    p.add_argument("--controller", required=True, help=CONTROLLER_HELP)
    p.add_argument("--scenario", required=True, help="the scenario the log was recorded with")
    p.add_argument("--rate", type=_rate, metavar="HZ", help="servo rate (default: the scenario's)")
    p.add_argument("--duration", type=_duration, metavar="S", help="run length (default: the scenario's)")
    p.add_argument("--plant", help="plant file or shipped name (default: the scenario's)")
    p.add_argument("--gains", metavar="FILE", help="gains file overriding the design (as the run used)")
    p.add_argument("--data-id", type=_data_id, default=None, metavar="N",
                   help="the data ID the log's run used (default: found from the log's control frames)")
    p.add_argument("--json", action="store_true", help="print the JSON report")
    p.set_defaults(func=cmd_replay)


def add_telemetry_arguments(p) -> None:
    """``--out FILE.rrd``, ``--serve``, ``--spawn``, ``--telemetry``, ``--rig`` and the zenoh options
    of ``hdd-hil run`` and ``demo`` (docs/telemetry.md)."""
    from telemetry.layout import DEFAULT_RIG
    from telemetry.zenoh_session import MODES

    g = p.add_argument_group("telemetry (docs/telemetry.md; without these no zenoh session is opened)")
    g.add_argument("--out", dest="record", metavar="FILE.rrd",
                   help="start the recorder before the nodes, publish from both, save the recording here and "
                        "report its completeness (an existing file is refused: --overwrite)")
    g.add_argument("--overwrite", action="store_true", help="--out may replace an existing recording")
    renamed_option(g, "--record", "--out", dest="record", metavar="FILE.rrd")
    g.add_argument("--serve", action="store_true",
                   help="with the recorder: a live web viewer on 127.0.0.1 (its address is printed)")
    g.add_argument("--spawn", action="store_true", help="with the recorder: stream to a native rerun viewer")
    g.add_argument("--web-port", type=option(PORT), metavar="PORT", help="port of the --serve web viewer (default: free)")
    g.add_argument("--telemetry", action="store_true",
                   help="publish only (no recorder: run `hdd-hil record` yourself)")
    g.add_argument("--rig", metavar="NAME", help=f"rig name in the key expressions hdd/<rig>/... (default {DEFAULT_RIG})")
    g.add_argument("--zenoh-connect", metavar="ENDPOINT", action="append", default=None,
                   help="every zenoh session (nodes, recorder) connects here (repeatable): a router or peers; "
                        "replaces the loopback default")
    g.add_argument("--zenoh-listen", metavar="ENDPOINT", action="append", default=None,
                   help="the recorder listens here (repeatable; replaces tcp/127.0.0.1:PORT); the nodes connect "
                        "to it")
    g.add_argument("--zenoh-port", metavar="PORT", type=option(PORT), default=None,
                   help="the recorder's port of the loopback defaults (default 7450)")
    g.add_argument("--zenoh-mode", choices=[m for m in MODES if m != "router"], default="peer",
                   help="zenoh mode of the nodes' and the recorder's sessions (default peer; a router is a "
                        "process of its own: python -m telemetry.zenoh_session)")
    g.add_argument("--zenoh-auth", metavar="FILE", default=None,
                   help="zenoh user/password authentication for every session of the run (nodes, sidecars, "
                        "recorder): FILE holds user:password lines, mode 600 (default: none; docs/telemetry.md)")
    g.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="a zenoh configuration file every session of the run starts from (default: $ZENOH_CONFIG "
                        "if set); multicast scouting stays off; its endpoints count as named (docs/telemetry.md)")
    g.add_argument("--telemetry-wait", type=option(Range(0.0, 600.0, "s")), default=2.0, metavar="S",
                   help="each node waits up to S s for the recorder's subscription before READY (default 2)")
    g.add_argument("--telemetry-inline", action="store_true",
                   help="build and send the blocks inside the servo loops (default: one sidecar process per "
                        "node; for comparison)")


def telemetry_options(args):
    """The :class:`~hdd_hil.launcher.TelemetryOptions` of the parsed arguments (None: no telemetry)."""
    from telemetry.layout import DEFAULT_RIG

    from .launcher import TelemetryOptions

    named = bool(args.zenoh_connect or args.zenoh_listen or args.zenoh_port is not None or args.rig is not None
                 or args.telemetry_inline or args.zenoh_auth or args.zenoh_config)
    want = bool(args.record or args.serve or args.spawn or args.telemetry)
    if args.overwrite and not args.record:
        raise UserError("--overwrite names an existing --out FILE.rrd to replace: it needs --out")
    if not want:
        if named or args.web_port is not None:
            raise UserError("--rig, --web-port, --telemetry-inline and the --zenoh-* options need --out FILE.rrd "
                            "(or --serve, --spawn) or --telemetry")
        return None
    if args.web_port is not None and not args.serve:
        raise UserError("--web-port needs --serve")
    if not 0 <= args.telemetry_wait <= 600:
        raise UserError(f"--telemetry-wait {args.telemetry_wait:g}: expected 0 .. 600 s")
    opts = TelemetryOptions(record=args.record, serve=args.serve, spawn=args.spawn, rig=DEFAULT_RIG if args.rig is None else args.rig,
                            connect=list(args.zenoh_connect or []), listen=list(args.zenoh_listen or []),
                            port=args.zenoh_port, mode=args.zenoh_mode, web_port=args.web_port, auth=args.zenoh_auth,
                            config=args.zenoh_config, overwrite=args.overwrite,
                            wait_s=args.telemetry_wait, inline=args.telemetry_inline)
    from .launcher import _validate_telemetry
    _validate_telemetry(opts)           # the recording's path, the zenoh files: before any work
    return opts


def check_specs(args) -> None:
    """``--bus`` (and ``--wire``, ``--inject-delay`` where the command has them) parsed: a
    mistake is one line before any work (they are used only when the processes start)."""
    from bridge.bus import parse_bus_spec

    parse_bus_spec(getattr(args, "bus", None) or "auto")
    if getattr(args, "wire", None):
        from bridge.wire import parse_wire
        parse_wire(args.wire)
    if getattr(args, "inject_delay", None):
        from rt_controller.inject import parse_delay
        parse_delay(args.inject_delay)


def _request(args):
    from hdd_scenario.scenario import load_scenario

    from .cli_design import checked_setup
    from .launcher import RunRequest

    telemetry = telemetry_options(args)
    check_specs(args)                                  # the bus, wire and delay specs: before any work
    if args.bus_log:                                   # every output path before any work
        from bridge.buslog import log_format
        from hdd_core.files import output_file

        log_format(args.bus_log)
        output_file(args.bus_log, "--bus-log", what="bus log")
    scn = load_scenario(args.scenario, plant=args.plant, rate_hz=args.rate, duration_s=args.duration)
    if args.controller.lower() != "external":
        checked_setup(args.controller, scn, args)      # the margins, before any process starts
    return RunRequest(controller=args.controller, scenario=args.scenario, mode=args.mode, rate_hz=args.rate,
                      duration_s=args.duration, bus=args.bus, bus_log=args.bus_log, seed=args.seed,
                      plant=args.plant, rt=args.rt, wait=args.wait, spin_us=args.spin_us,
                      sleep_share=args.sleep_share, timeout_s=args.timeout,
                      wall_clock=args.wall_clock, telemetry=telemetry, data_id=args.data_id,
                      watchdog_periods=args.watchdog_periods, wire=args.wire, inject_delay=args.inject_delay,
                      controller_args=["--gains", args.gains] if args.gains else [],
                      dut_cmd=getattr(args, "dut_cmd", None))


def _run_and_print(req, as_json: bool):
    """Run, print the bus line, the summary (JSON or table); returns (exit status, result)."""
    from hdd_core.output import print_json
    from .launcher import RunFailed, format_table, run

    info = sys.stderr if as_json else sys.stdout

    def on_bus(choice):
        print(f"bus: {choice.reason}", file=info, flush=True)

    def on_recorder(ready):
        t = req.telemetry
        what = f"writing {t.record}" if t.record else "no file"
        print(f"telemetry: recorder ready (pid {ready.get('pid')}), subscribed to {ready.get('selector')}, {what}",
              file=info, flush=True)
        if ready.get("web_url"):
            print(f"telemetry: live web viewer at {ready['web_url']}", file=info, flush=True)

    try:
        result = run(req, on_bus=on_bus, on_recorder=on_recorder)
    except RunFailed as exc:
        if exc.summary is not None:
            print_json(exc.summary) if as_json else print(format_table(exc.summary))
        elif as_json:                  # nothing to merge (no records): still say how it ended
            print_json({"outcome": {"status": "interrupted" if exc.reason.startswith("interrupted") else "failed",
                                    "reason": exc.reason, "fault": None, "exit_status": EXIT_RUN_FAILED}})
        print(f"hdd-hil: run failed: {exc.reason}", file=sys.stderr)
        return EXIT_RUN_FAILED, None
    print_json(result.summary) if as_json else print(format_table(result.summary))
    bus_log_error = (result.summary["details"].get("bus_log") or {}).get("error")
    if bus_log_error:                  # the summary is out; the log could not be written after the run
        sys.stdout.flush()
        print(f"hdd-hil: error: --bus-log {req.bus_log}: {bus_log_error}", file=sys.stderr)
        return EXIT_USER_ERROR, result
    status = exit_status(result.summary)
    if status == EXIT_RIG:
        print(f"hdd-hil: {result.summary['rig']['reason']}", file=sys.stderr)
    return status, result


def exit_status(summary: dict) -> int:
    """The exit status of a completed run: 0 passed; 5 failed after the rig lost real time (a
    rig stall before the failure: the law was not judged, hdd_hil/misses.py); 4 failed its verdict."""
    if summary.get("verdict") == "pass":
        return 0
    return EXIT_RIG if (summary.get("rig") or {}).get("reason") else EXIT_VERDICT


def cmd_run(args) -> int:
    status, _ = _run_and_print(_request(args), args.json)
    return status


def cmd_replay(args) -> int:
    from hdd_core.output import print_json
    from .replay import format_report, replay

    doc = replay(args.file, controller=args.controller, scenario=args.scenario, rate_hz=args.rate,
                 duration_s=args.duration, plant=args.plant, data_id=args.data_id, gains=args.gains)
    print_json(doc) if args.json else print(format_report(doc))
    return 0


DEMO_SCENARIO = "demo"
DEMO_CONTROLLER = "idcarc"


def cmd_demo(args, telemetry=None, delay_fraction: float | None = None) -> int:
    """The README's main job: a realtime two-process run of the 2600-track seek followed by
    track following with runout (scenario ``demo``), IDCARC, the default rate, bus ``auto``;
    prints the summary table and writes ``<out_dir>/demo_run.png``.  ``telemetry``: the
    :func:`telemetry_options` of ``--out FILE.rrd`` etc. (None: no telemetry); ``--mode`` and
    ``--duration`` as ``run``'s; ``delay_fraction``: the delay the loop is designed for (the rig's,
    measured; None: the scenario's)."""
    from .launcher import RunRequest
    from hdd_scenario.scenario import load_scenario

    out = Path(getattr(args, "out_dir", None) or "out")
    gains = getattr(args, "gains", None)
    as_json = bool(getattr(args, "json", False))
    info = sys.stderr if as_json else sys.stdout
    mode = getattr(args, "mode", None) or "realtime"
    req = RunRequest(controller=getattr(args, "controller", None) or DEMO_CONTROLLER, scenario=DEMO_SCENARIO, mode=mode,
                     duration_s=getattr(args, "duration", None),
                     bus=getattr(args, "bus", None) or "auto", rt=getattr(args, "rt", "auto"),
                     wait=getattr(args, "wait", "sleep"), spin_us=getattr(args, "spin_us", None),
                     sleep_share=getattr(args, "sleep_share", None),
                     telemetry=telemetry, controller_args=["--gains", gains] if gains else [],
                     delay_fraction=delay_fraction)
    period_us = 1e6 / load_scenario(DEMO_SCENARIO).rate_hz
    floor = machine_floor(period_us) if mode == "realtime" else None   # the machine's own, just before
    status, result = _run_and_print(req, as_json)
    if result is not None and result.record is not None:
        path = plot_run(result, out / "demo_run.png")
        print(f"plot      {path}", file=info)
    if floor is None:
        return status
    print(f"floor     a busy loop just before the run lost the CPU for longer than a period "
          f"{floor['gaps_per_s']:.0f} times/s, {100 * floor['lost']:.1f} % of the time (this machine's own "
          "floor: read the misses against it)", file=info)
    if status != 0 and floor["lost"] > FLOOR_BUSY:
        print(f"note      this machine is busy: its floor lost {100 * floor['lost']:.1f} % of the time to other work, "
              "so this real-time result measures the machine's load more than the controller; the offline "
              "result above is the controller's. Run again on a quiet machine.", file=info)
    return status


#: a floor that loses more than this share of the time marks the machine as busy (the quiet
#: figure here is 0.1-3 %, docs/platform-facts.md)
FLOOR_BUSY = 0.05


def machine_floor(period_us: float, duration_s: float = 0.5) -> dict:
    """A busy loop of ``duration_s``: how often per second and for what share of the time the
    process lost the CPU for longer than ``period_us`` (:func:`hdd_hil.floor.measure_busy_loop`)."""
    from hdd_core.floor import measure_busy_loop

    r = measure_busy_loop(duration_s, thresholds_us=(period_us,), keep_gaps=True)
    lost_ns = sum(g[1] for g in r.get("gap_list_ns", ()) if g[1] > period_us * 1000)
    return {"gaps_per_s": float(r["gaps_per_s"][next(iter(r["gaps_per_s"]))]),
            "lost": lost_ns / (r["duration_s"] * 1e9), "period_us": period_us}


def plot_run(result, path: str | Path) -> Path:
    """Position vs reference, PES with +/-10 % track-pitch bands, current, and the timing
    histograms of a :class:`hdd_hil.launcher.RunResult`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{path.parent}: cannot create the plot directory: {exc.strerror}") from None
    rec, scn, s = result.record, result.scenario, result.summary
    pitch = scn.plant.track_pitch_m
    t_ms = rec.t * 1e3
    pc = result.plant
    n = rec.n_valid
    fig, ax = plt.subplots(2, 2, figsize=(12, 7.5))
    a = ax[0, 0]
    a.plot(t_ms, rec.y_d / pitch, label="reference y_d", lw=1)
    a.plot(t_ms, rec.y_m / pitch, label="measured y_m", lw=0.8)
    end_ms = scn.trajectory().end_s * 1e3
    if end_ms > 0 and len(t_ms) and t_ms[-1] > 3 * end_ms:
        a.set_xlim(0, 2.5 * end_ms)                      # the seek, and the start of following
    a.set(xlabel="t [ms]", ylabel="position [tracks]", title=f"{s['controller']} on {scn.name}: the seek")
    a.legend(loc="lower right")
    a = ax[0, 1]
    pes_nm = (rec.target - rec.y_m) * 1e9
    a.plot(t_ms, pes_nm, lw=0.6)
    for b in (-0.1, 0.1):
        a.axhline(b * pitch * 1e9, color="r", lw=0.8, ls="--")
    a.set_xlim(end_ms, t_ms[-1] if len(t_ms) else end_ms + 1)
    follow = pes_nm[t_ms >= end_ms]
    lim = max(0.2 * pitch * 1e9, float(np.nanmax(np.abs(follow[len(follow) // 4:]))) * 1.2) if follow.size > 4 \
        else pitch * 1e9
    a.set_ylim(-lim, lim)
    a.set(xlabel="t [ms]", ylabel="PES [nm]", title="PES in track following (dashed: ±10 % of the track pitch)")
    a = ax[1, 0]
    a.plot(t_ms, rec.u * 1e3, lw=0.6)
    miss = pc["miss"][:n].astype(bool)
    if miss.any():
        a.plot(t_ms[miss], rec.u[miss] * 1e3, "rx", ms=4, label="deadline miss (held)")
        a.legend()
    a.set(xlabel="t [ms]", ylabel="current [mA]", title="VCM current as applied")
    a = ax[1, 1]
    tick = pc["tick_ns"][:n]
    arr = pc["arrival_ns"][:n]
    rtt = (arr - tick)[arr >= 0] / 1e3
    late = (tick - pc["grid_ns"][:n]) / 1e3
    period_us = 1e6 / scn.rate_hz
    hi = max(period_us * 1.5, 1.0)
    bins = np.linspace(0, hi, 120)
    shown = ((rtt, "round trip", "-"), (late, "tick lateness", "--")) if s["mode"] == "realtime" else \
        ((rtt, "round trip", "-"),)             # lockstep has no clock: no tick lateness
    for vals, lab, ls in shown:
        if vals.size:
            counts = np.histogram(np.clip(vals, 0, hi), bins=bins)[0].astype(float)
            counts[counts <= 0] = np.nan          # an empty bin is a gap, not a line at zero
            a.stairs(counts, bins, lw=1.3, ls=ls, label=lab)
    a.axvline(period_us, color="k", lw=0.8, ls=":", label=f"period {period_us:.1f} µs")
    a.set_ylim(bottom=0.7)
    from hdd_core.output import readable_log_axis
    readable_log_axis(a)
    tm = s["timing"]
    a.set(xlabel="µs (the last bin: 1.5 periods and more)", ylabel="periods",
          title=f"timing: {tm['deadline_misses']} misses of {tm['samples']} "
                f"({100 * tm['miss_rate']:.2f} %)" if s["mode"] == "realtime" else "timing (lockstep)")
    a.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
