"""The ``hdd-hil`` command line: one entry point, one subcommand per job.

Each subcommand has ``--help``; those that print results take ``--json`` (keys
documented in docs/cli.md and kept stable). A user mistake prints one line
``hdd-hil: error: ...`` and exits with status 2, never a traceback.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import sys

from hdd_core.errors import EXIT_OK, EXIT_RUN_FAILED, EXIT_VERDICT, UserError
from hdd_core.law import LawFailed
from hdd_core.files import output_dir, output_file, plot_option, write_plot, writing
from hdd_core.output import jsonable, print_json  # noqa: F401 (the commands' JSON)
from hdd_core.limits import (OneLineParser, bounded_duration, bounded_freq, bounded_rate, bounded_runs,  # noqa: F401
                             parse_seed, positive_float, renamed_option)


# ----------------------------------------------------------------------------- frf
def cmd_frf(args) -> int:
    from rt_plant.frf import bode_plot, features, frf_table
    from rt_plant.spec import load_plant

    plot_option(args)
    spec = load_plant(args.plant)
    rate = args.rate or spec.default_rate_hz       # --rate is bounded by its parser, the plant's by the loader
    doc = frf_table(spec, rate, args.freq)

    def plot():                                    # after the result is out: a failed write loses nothing
        with writing("--plot", args.plot):
            bode_plot(frf_table(spec, rate, None) if args.freq else doc, args.plot)
    if args.json:
        print_json(doc)
        if args.plot:
            plot()
        return 0
    feat = features(spec)
    print(f"plant {spec.name!r} ({spec.path}): {spec.description}")
    print(f"  linear form {feat['form']}, gain {feat['gain']:.6g} (SI: m/A), {len(spec.blocks)} sections, "
          f"first: {feat['pivot']}; input delay {spec.input_delay_s * 1e6:g} us; sample rate {rate:.1f} Hz "
          f"(spindle {spec.spindle_hz:.2f} Hz x {spec.servo_sectors} sectors by default)")
    zetas = {m["index"]: m["zeta"] for m in feat["modes"]}
    print("  sections (the indices a perturbation file selects): " + "; ".join(
        f"[{i}] {b.label}" + (f" (zeta {zetas[i]:.3f})" if i in zetas else "") for i, b in enumerate(spec.blocks)))
    if feat["rhp_zeros"]:
        print("  right-half-plane zeros (non-minimum phase): "
              + ", ".join(f"{re:g}{im:+g}j rad/s" for re, im in feat["rhp_zeros"]))
    d = spec.design
    fitted = f" (fitted from the low-frequency response: {', '.join(d.fitted)})" if d.fitted else ""
    print(f"  simple model: J = {d.J:g} A s^2/m, B = {d.B:g} A s/m" + (f", K = {d.K:g} A/m" if d.K else "")
          + f", A_f = {d.A_f:g} A{fitted}; current limit {spec.current_limit:g} A; track pitch "
          f"{spec.track_pitch_m * 1e9:g} nm")
    pts = doc["points"]
    if not args.freq:
        marks = [100, 300, 1000, 2200, 4000, 6900, 9000]
        pts = [min(doc["points"], key=lambda p, m=m: abs(p["freq_hz"] - m)) for m in marks
               if m < 0.5 * rate]
    print(f"  {'f [Hz]':>9} {'|G| dB':>9} {'arg G':>8} {'simple dB':>10} {'G/simple dB':>12} "
          f"{'ZOH dB':>8} {'ZOH arg':>8}")
    for p in pts:
        print(f"  {p['freq_hz']:9.1f} {p['mag_db']:9.2f} {p['phase_deg']:8.1f} {p['simple_mag_db']:10.2f} "
              f"{p['mag_db'] - p['simple_mag_db']:12.2f} {p['discrete_mag_db']:8.2f} {p['discrete_phase_deg']:8.1f}")
    if args.plot:
        sys.stdout.flush()
        plot()
        print(f"  Bode plot written to {args.plot}")
    return 0



# ----------------------------------------------------------------------------- simulate
def _scenario(args):
    from .cli_design import scenario_from_args
    return scenario_from_args(args)


def cmd_simulate(args) -> int:
    from rt_controller.simulate import run_closed_loop, summarize
    from rt_controller.study import plot_record

    from .cli_design import checked_setup, margins_line

    plot_option(args)
    scn = _scenario(args)
    st = checked_setup(args.controller, scn, args)
    timing = timing_doc = None
    if getattr(args, "timing_from", None):
        from .timing_source import load_timing
        timing, timing_doc = load_timing(args.timing_from, scn)
    rec = run_closed_loop(scn, args.controller, seed=args.seed, robust=args.robust, setup=st, timing=timing)
    doc = summarize(scn, rec)
    if timing_doc is not None:
        doc["timing"] = timing_doc
    status = EXIT_OK if doc["verdict"] == "pass" else EXIT_VERDICT
    if args.json:
        print_json(doc)
        if args.plot:
            write_plot(args, plot_record, scn, rec)
        return status
    from .launcher import indices_text, pes_text, verdict_text

    i, p = doc["indices"], doc["pes"]
    print(f"{doc['controller']} on {scn.name} ({scn.description}); plant {scn.plant.name}, "
          f"{scn.rate_hz:.1f} Hz, {doc['samples']} samples, seed {doc['seed']}")
    print(f"  loop      {margins_line(st.design)} ({st.design.source})")
    if timing_doc is not None:
        print(f"  timing    from {timing_doc['path']} ({timing_doc['kind']}): {timing_doc['periods_from_file']} periods"
              + (f" (+{timing_doc['padded']} at the fixed {scn.delay_fraction:g} T)" if timing_doc["padded"] else "")
              + f"; {timing_doc['on_time']} on time, {timing_doc['late_applied']} late applied, "
              f"{timing_doc['held']} held, {timing_doc['safe']} in the safe state")
    print(f"  verdict   {verdict_text(doc)}")
    if doc["stable"]:
        print(f"  indices   {indices_text(i)}   clamps {doc['clamps']}")
        if p.get("samples"):
            print(f"  PES       {pes_text(p)}")
        if scn.trajectory_kind == "seek":
            stt = doc["settle_time_s"]
            print("  settle    " + (f"{stt * 1e3:.2f} ms from the seek's start (|PES| within 10 % of the track "
                                    "pitch for 1 ms)" if math.isfinite(stt) else "not settled"))
    if args.plot:
        write_plot(args, plot_record, scn, rec)
        print(f"  plot written to {args.plot}")
    return status


def cmd_compare(args) -> int:
    from pathlib import Path

    from rt_controller.study import (STUDY_PLANTS, STUDY_SCENARIOS, margins_markdown, pes_markdown, pi_limit_markdown,
                                     pi_limit_study, run_study, scenario_table_markdown, study_plots,
                                     table_ii_markdown, write_report)

    def progress(s, c, d):
        if not args.json:
            print(f"  {s:18s} {d['controller']:7s} {d['verdict']}", file=sys.stderr)

    if args.out_dir:
        output_dir(args.out_dir, "--out-dir")          # before the study: a bad place loses nothing
    by_plant, files, recs_all = {}, {}, {}
    for plant in STUDY_PLANTS:
        if not args.json:
            print(f"plant {plant}:", file=sys.stderr)
        by_plant[plant], recs_all[plant] = run_study(STUDY_SCENARIOS, progress=progress, plant=plant)
    margins_md = margins_markdown()
    pi = pi_limit_study()
    pi_md = pi_limit_markdown(pi)

    def write_out():                                  # after the tables are out (a failed write: one line)
        sys.stdout.flush()
        out = Path(args.out_dir)
        with writing("--out-dir", args.out_dir):
            for plant in STUDY_PLANTS:
                sub = out if plant == STUDY_PLANTS[0] else out / plant
                names = study_plots(recs_all[plant], sub)
                files[plant] = [str((sub / n).relative_to(out)) for n in names]
            return write_report(by_plant, files, out, STUDY_SCENARIOS, margins_md, pi_md)
    if args.json:
        print_json({"runs": [d | {"plant": p} for p, docs in by_plant.items() for d in docs.values()],
                    "pi_gain_limit": pi})
        if args.out_dir:
            write_out()
        return 0
    print("## The loops\n")
    print(margins_md)
    for plant, docs in by_plant.items():
        print(f"\n## Plant {plant}: Table II layout (ours in SI units beside the paper's printed values)\n")
        print(table_ii_markdown(docs))
        print(f"\n## Plant {plant}: every scenario\n")
        print(scenario_table_markdown(docs, STUDY_SCENARIOS))
        print(f"\n## Plant {plant}: 3 sigma PES under runout\n")
        print(pes_markdown(docs))
    print("\n## The limit of IDCARC's PI gain\n")
    print(pi_md)
    if args.out_dir:
        report = write_out()
        print(f"\nreport {report} and {sum(len(v) for v in files.values())} plots in {args.out_dir}")
    return 0


def cmd_robust(args) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from rt_controller.robust import (DEFAULT_PERTURBATION, load_perturbation, margins_wanted, perturbed_params,
                                      summary_from_table)

    from .cli_design import checked_setup, margins_line, say_one_at_a_time
    from .sweep import Sweep, batch_runs, sweep_local, write_parquet

    if args.perturb and args.cases:
        raise UserError("give --perturb FILE (random plants) or --cases FILE (explicit plants), not both")
    if args.out:
        output_file(args.out, "--out", suffixes=(".parquet",), what="Parquet table")
    if args.dask:
        from .dask_sweep import client_for, parse_scheduler, require_distributed, sweep_dask
        parse_scheduler(args.dask)                  # a bad address: one line, before any work
        distributed = require_distributed()         # not installed: one line
    model = (load_perturbation(args.cases, expect="cases") if args.cases
             else load_perturbation(args.perturb or DEFAULT_PERTURBATION, expect="random"))
    scn = _scenario(args)
    runs = len(model.cases) if model.cases else (args.runs or 1000)
    if args.cases and args.runs:
        raise UserError(f"--runs {args.runs}: a cases file runs each of its {runs} cases once; drop --runs")
    st = checked_setup(args.controller, scn, args)
    say_one_at_a_time(args.controller, "robust")
    perturbed_params(scn, model, runs, args.seed)       # a bad change: one line, before the bar
    sweep = Sweep(scn, args.controller, st, model, runs, args.seed,
                  margins=margins_wanted(runs, True if args.margins else None))
    bar = tqdm(total=sweep.run_steps, unit="run-step", unit_scale=True, desc=f"{args.controller} x {runs} plants",
               disable=args.json, file=sys.stderr)

    def progress(done_batches, steps):
        bar.update(steps - bar.n)
        bar.set_postfix_str(f"{done_batches} batches done", refresh=False)

    if args.dask:
        with client_for(args.dask) as client:
            try:
                table, report = sweep_dask(client, sweep, args.batch, progress=progress)
            except (distributed.client.FutureCancelledError, distributed.scheduler.KilledWorker) as e:
                bar.close()
                print(f"hdd-hil: error: the sweep failed on the cluster ({type(e).__name__}: {e})", file=sys.stderr)
                return EXIT_RUN_FAILED
    else:
        table, report = sweep_local(sweep, args.batch or batch_runs(sweep), progress=progress)
    bar.close()
    doc = summary_from_table(scn, table, controller=report["controller"], design=report.pop("design"), model=model)
    report.pop("controller")
    doc["sweep"] = report
    doc["table"] = args.out
    status = EXIT_OK if doc["passed_runs"] == doc["runs"] else EXIT_VERDICT

    def write_table():                               # after the summary is out (a failed write: one line)
        sys.stdout.flush()
        with writing("--out", args.out):
            write_parquet(table, args.out)
    if args.json:
        print_json(doc)
        if args.out:
            write_table()
        return status
    print(f"{doc['controller']} on {scn.name} (plant {scn.plant.name}), nominal loop: {margins_line(st.design)}")
    print(f"  perturbation {model.name} ({model.path}): {model.description}")
    sw = doc["sweep"]
    where = "this process" if sw["backend"] == "local" else f"Dask {sw['scheduler']}, {sw['workers']} workers"
    print(f"  sweep: {sw['batches']} batches of <= {sw['batch_runs']} runs in {where}: {sw['wall_s']:.2f} s, "
          f"{sw['run_steps_per_s'] / 1e6:.2f} M run-steps/s"
          + (f"; {sw['workers_lost']} workers lost, {sw['batches_rerun_lost_worker']} batches run again on "
             f"another worker, {sw['batches_retried_after_error']} retried after an error"
             if sw["backend"] == "dask" else ""))
    print(f"  {doc['passed_runs']}/{doc['runs']} runs pass the verdict, {doc['stable_runs']} stable "
          f"({100 * doc['fraction_stable']:.1f} %)")
    for reason, count in doc["fail_reasons"].items():
        print(f"  {count:6d} x {reason}")
    rows = doc["per_run"]
    if model.cases or len(rows) <= 50:
        print(f"  {'run':>4s} {'case':28s} {'verdict':8s} {'GM dB':>6s} {'PM °':>6s} {'|S| dB':>6s} "
              f"{'3σ PES %':>8s} {'settle ms':>9s}  reason")
        for r in rows:
            m = r.get("margins") or {}
            pes = (r.get("pes") or {}).get("three_sigma_pct_track")
            stt = r["settle_time_s"]
            print(f"  {r['run']:4d} {r.get('case', ''):28.28s} {r['verdict']:8s} {_f(m.get('gain_margin_db'), 6, 2)} "
                  f"{_f(m.get('phase_margin_deg'), 6, 1)} {_f(m.get('sensitivity_peak_db'), 6, 2)} {_f(pes, 8, 2)} "
                  f"{_f(stt * 1e3 if stt is not None else None, 9, 2)}  {'' if r['verdict'] == 'pass' else r['reason']}")
    w = doc["worst"]
    if w:
        r = rows[w["overall"]]
        m = r.get("margins") or {}
        pes = (r.get("pes") or {}).get("three_sigma_pct_track")
        print(f"  worst case: run {r['run']}{' (' + r['case'] + ')' if 'case' in r else ''}, {r['verdict']}"
              + (f", GM {m['gain_margin_db']:.2f} dB, PM {m['phase_margin_deg']:.1f}°, |S|max "
                 f"{m['sensitivity_peak_db']:.2f} dB" if m else "")
              + (f", 3σ PES {pes:.2f} % of the pitch" if pes is not None and math.isfinite(pes) else "")
              + ("" if r["verdict"] == "pass" else f": {r['reason']}"))
        print("  worst by figure: " + ", ".join(f"{_WORST_NAMES.get(k, k)} run {v}" for k, v in w.items()
                                                 if k != "overall"))
    print(f"  {'index':6s} {'unit':4s} {'p5':>9s} {'p50':>9s} {'p95':>9s} {'max':>9s}")
    for k, v in doc["indices"].items():
        scale, unit = _INDEX_UNITS.get(k, (1.0, ""))
        print(f"  {k:6s} {unit:4s} " + " ".join(f"{v[q] * scale:9.4g}" for q in ("p5", "p50", "p95", "max")))
    if args.out:
        write_table()
        print(f"  per-run table ({doc['runs']} rows) written to {args.out}")
    return status


#: the robust report's index table in the field's units (Sec. IV.A: errors in m, currents in A)
_INDEX_UNITS = {"L2_e": (1e6, "µm"), "e_M": (1e6, "µm"), "e_F": (1e6, "µm"),
                "L2_u": (1e3, "mA"), "L2_du": (1e3, "mA"), "c_u": (1.0, "")}   # c_u = L2_du / L2_u: a ratio
#: the worst-case figures as a reader names them
_WORST_NAMES = {"gain_margin_db": "lowest GM", "phase_margin_deg": "lowest PM",
                "sensitivity_peak_db": "highest |S|max", "pes_three_sigma_pct": "highest 3σ PES",
                "settle_time_s": "longest settle"}


def _f(v, width: int, digits: int) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return f"{'-':>{width}s}"
    return f"{v:{width}.{digits}f}"


def cmd_demo(args) -> int:
    """The README's main job: the plant report (Bode plot), then the realtime two-process
    run of IDCARC on the ``demo`` scenario (2600-track seek, then track following with
    runout) over ``--bus`` (default auto)."""
    from pathlib import Path

    from .cli_run import check_specs, telemetry_options
    from .cli_run import cmd_demo as run_demo

    from hdd_scenario.scenario import load_scenario

    from .cli_design import checked_setup
    from .cli_run import DEMO_CONTROLLER, DEMO_SCENARIO

    if args.no_record and args.record:
        raise UserError("--no-record and --out FILE.rrd: choose one")
    out = output_dir(args.out_dir, "--out-dir")
    if not args.no_record and not args.record:      # the demo records by default, into its own directory
        args.record, args.overwrite = str(out / "demo.rrd"), True
    with writing("--out-dir", args.out_dir):
        out.mkdir(parents=True, exist_ok=True)
    telemetry = telemetry_options(args)    # a telemetry usage error before any work
    check_specs(args)
    info = sys.stderr if args.json else sys.stdout
    scn = load_scenario(DEMO_SCENARIO, duration_s=args.duration)
    controller = getattr(args, "controller", None) or DEMO_CONTROLLER
    st = checked_setup(controller, scn, args)          # the gains and the margins: before any work
    if args.mode == "realtime" and args.calibrate:
        delay = _demo_calibration(args, info)
        scn = load_scenario(DEMO_SCENARIO, duration_s=args.duration, delay_fraction=delay)
        st = checked_setup(controller, scn, args)
    else:
        delay = None
    # with --json the run's document is the only thing on stdout; the report goes to stderr
    with contextlib.redirect_stdout(info):
        _demo_preamble(args, scn, st, out, calibrated=delay is not None)
    status = run_demo(args, telemetry, delay_fraction=delay)
    if telemetry is not None and telemetry.record and Path(telemetry.record).is_file():
        print(f"recording {telemetry.record}: open it with\n"
              f"            rerun {telemetry.record}\n"
              f"            hdd-hil review {telemetry.record}", file=info)
    return status


def _demo_calibration(args, info) -> float:
    """The demo's short calibration run: this rig's command delay, the fraction of the period its
    loop is designed for (said in the output)."""
    from .cli_measure import calibrate, calibration_text
    from .launcher import RunFailed

    print("== this rig's timing: a 0.5 s real-time calibration run ==", file=info, flush=True)
    try:
        doc = calibrate(bus=args.bus or "auto", rt=args.rt, wait=args.wait, spin_us=args.spin_us,
                        sleep_share=args.sleep_share)
    except RunFailed as exc:
        raise UserError(f"demo: {exc.reason} (--no-calibrate designs for the scenario's 0.2 T)") from None
    print(f"  rig       {calibration_text(doc)}", file=info)
    print(f"  design    the loop designed for {doc['delay_fraction']:g} T, the delay this rig measured "
          "(--no-calibrate: the scenario's 0.2 T)\n", file=info, flush=True)
    return doc["delay_fraction"]


def _demo_preamble(args, scn, st, out, calibrated: bool = False) -> None:
    """The plant report, the loop and the offline run of ``demo`` (``calibrated``: the loop is
    designed for the delay the rig measured; then the cost of that delay is said beside it:
    the same law designed for the scenario's own delay, offline)."""
    from rt_controller.simulate import run_closed_loop, summarize

    from .cli_design import margins_line
    from .cli_run import DEMO_CONTROLLER
    from .launcher import pes_text, verdict_text

    controller = getattr(args, "controller", None) or DEMO_CONTROLLER

    print("== the plant ==")
    cmd_frf(argparse.Namespace(plant=scn.nominal_plant.name, rate=None, freq=None, json=False,
                               plot=str(out / f"bode_{scn.nominal_plant.name}.png")))
    from hdd_core.law import is_user_law, law_name
    print(f"\n== the loop: {law_name(controller) + ' on' if is_user_law(controller) else controller.upper() + ' designed for'} "
          f"{scn.nominal_plant.name} ==")
    print(f"  {margins_line(st.design)}")
    print("  command filter: " + ("; ".join(s.describe() for s in st.sections) or "none"))
    print(f"\n== offline (one process, the same objects): {scn.description} ==")
    doc = summarize(scn, run_closed_loop(scn, controller, setup=st))
    print(f"  verdict   {verdict_text(doc)}")
    if doc["stable"]:
        print(f"  PES       {pes_text(doc['pes'])}")
        stt = doc["settle_time_s"]
        print("  settle    " + (f"{stt * 1e3:.2f} ms from the seek's start" if math.isfinite(stt) else "not settled"))
    if calibrated and doc["stable"]:
        _demo_delay_cost(args, scn, doc)
    print(f"\n== {args.mode} two-process run over the servo bus ==")


def _demo_delay_cost(args, scn, doc) -> None:
    """What the rig's delay costs the loop: the same law designed for the scenario's own delay
    (0.2 T, what a rig with a C-speed round trip gives), offline, beside the calibrated one."""
    from hdd_scenario.scenario import load_scenario
    from rt_controller.simulate import run_closed_loop, summarize

    from .cli_design import checked_setup
    from .cli_run import DEMO_CONTROLLER, DEMO_SCENARIO

    controller = getattr(args, "controller", None) or DEMO_CONTROLLER
    base = load_scenario(DEMO_SCENARIO, duration_s=args.duration)
    if abs(base.delay_fraction - scn.delay_fraction) < 1e-9:
        return
    ref = summarize(base, run_closed_loop(base, controller, setup=checked_setup(controller, base, args)))
    if not ref["stable"]:
        return
    a, b = doc["pes"]["three_sigma_pct_track"], ref["pes"]["three_sigma_pct_track"]
    print(f"  the delay's cost: designed for {scn.delay_fraction:g} T the loop's 3σ PES is {a:.2f} %; the same law "
          f"designed for {base.delay_fraction:g} T (a rig with a C pair's round trip, --no-calibrate) gives {b:.2f} %"
          + (": this rig's round trip, not the law, puts the loop above the 10 % guideline (README, \"The rig's "
             "timing\")" if a > 10.0 >= b else ""))


def version_text() -> str:
    """``hdd-hil X.Y.Z`` and the versions of the libraries whose APIs it depends on."""
    from importlib.metadata import PackageNotFoundError, version

    def v(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"
    libs = ("rerun-sdk", "eclipse-zenoh", "python-can", "numpy", "scipy")
    return f"hdd-hil {v('hdd-hil')} (" + ", ".join(f"{n} {v(n)}" for n in libs) + ")"


class _VersionAction(argparse.Action):
    def __init__(self, option_strings, dest, **kw):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text())
        parser.exit()


class _CommandListFormatter(argparse.HelpFormatter):
    """``hdd-hil --help``: every subcommand and its description on one line (the help column
    starts after the longest name, ``tolerance``)."""

    def __init__(self, prog):
        super().__init__(prog, max_help_position=16)
        self._action_max_length = 14


def build_parser() -> argparse.ArgumentParser:
    from rt_plant.spec import DEFAULT_PLANT

    from .cli_design import add_design_arguments

    ap = OneLineParser(prog="hdd-hil",         # usage errors: one line, exit 2
                       description="Real-time runner for hard-disk-drive servo controllers: a plant emulator and "
                                   "a controller over a CAN bus, offline studies, telemetry (README.md).",
                       epilog="Every COMMAND has --help; exit status 0 ok, 2 a mistake in a file or an option, "
                              "3 a run failed, 4 a run failed its verdict (docs/cli.md).",
                       formatter_class=_CommandListFormatter)
    ap.add_argument("--version", action=_VersionAction, help="print the version and those of its libraries")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("frf", help="frequency response of a plant file (Bode report)",
                       description="Magnitude and phase of the comprehensive model, the simple design "
                                   "model and the ZOH-discretised model.")
    p.add_argument("--plant", default=DEFAULT_PLANT, help=f"plant TOML file or shipped name (default {DEFAULT_PLANT})")
    p.add_argument("--freq", type=bounded_freq, nargs="+", metavar="HZ", help="frequencies (default: log grid)")
    p.add_argument("--rate", type=bounded_rate, metavar="HZ", help="servo sample rate (default: plant's)")
    p.add_argument("--json", action="store_true", help="print the JSON document")
    p.add_argument("--plot", metavar="PNG", help="write a Bode diagram like the paper's Fig. 2")
    p.set_defaults(func=cmd_frf)

    from .cli_design import CONTROLLER_HELP as ctrl_help
    p = sub.add_parser("simulate", help="one closed-loop run in one process (deterministic)",
                       description="Simulate a controller on a scenario, offline, with the bus's quantization.")
    p.add_argument("--controller", required=True, help=ctrl_help)
    p.add_argument("--scenario", required=True, help="scenario TOML file or shipped name (set1, set2, set3, runout, ...)")
    p.add_argument("--plant", help="plant file or name (default: the scenario's)")
    p.add_argument("--rate", type=bounded_rate, metavar="HZ", help="servo rate (default: the scenario's)")
    p.add_argument("--duration", type=bounded_duration, metavar="S", help="run length (default: the scenario's)")
    p.add_argument("--seed", type=parse_seed, help="noise seed (default: the scenario's)")
    p.add_argument("--robust", choices=("ks", "smooth"), help="robust term: -k_s p or the Remark's h^2/(4 eps) p")
    p.add_argument("--timing-from", metavar="FILE",
                   help="the command timing of a real-time run: its .rrd recording, the plant's .npz records or a "
                        "bus log (docs/realtime.md, 'Replaying a run's timing offline')")
    add_design_arguments(p)
    p.add_argument("--json", action="store_true", help="print the JSON document")
    p.add_argument("--plot", metavar="PNG", help="write a four-panel plot of the run")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("compare", help="the paper's comparison study (Table II, PES, Figs. 6-11)",
                       description="The paper's comparison study on both plants (idcarc_drive, idcarc_paper): every "
                                   "controller on set1, set2, set3, runout, large-disturbance and runout-friction, "
                                   "offline; the loops' margins, Table II beside the paper's printed figures, "
                                   "IDCARC's PI-gain limit and plots like Figs. 6-11.")
    p.add_argument("--json", action="store_true", help="print every run's JSON document")
    p.add_argument("--out-dir", metavar="DIR", help="write compare.md and PNG plots into DIR")
    renamed_option(p, "--out", "--out-dir", dest="out_dir", metavar="DIR")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("robust", help="robust verification: N perturbed plants stepped together",
                       description="Robust verification over perturbed plants stepped together: random plants "
                                   "from a perturbation file's ranges (--perturb, default: the shipped 'default') "
                                   "or an explicit list of cases (--cases); per run the verdict, the margins of "
                                   "its plant, the PES and the settle time, and the worst case.")
    p.add_argument("--controller", required=True, help=ctrl_help)
    p.add_argument("--runs", type=bounded_runs, help="number of random plants (default 1000; at most 100000)")
    p.add_argument("--perturb", metavar="FILE", help="perturbation file of [[range]] entries, or a shipped name "
                                                     "(default: default)")
    p.add_argument("--cases", metavar="FILE", help="perturbation file of [[case]] entries (e.g. cases-example): "
                                                   "one run per case")
    p.add_argument("--margins", action="store_true",
                   help="the margins of every run's plant also beyond 200 runs (slower)")
    p.add_argument("--scenario", default="set2", help="scenario (default set2)")
    p.add_argument("--plant", help="plant file or name (default: the scenario's)")
    p.add_argument("--seed", type=parse_seed, default=0, help="seed of the plant sampling (default 0)")
    p.add_argument("--dask", metavar="SCHEDULER",
                   help="run the batches on a Dask cluster: a scheduler address (tcp://127.0.0.1:8786) or local:N "
                        "(a LocalCluster of N workers on 127.0.0.1, started and stopped here); needs the dask extra "
                        "(docs/robust-dask.md)")
    p.add_argument("--batch", type=bounded_runs, metavar="N",
                   help="runs per batch (default: sized for a worker's memory, >= 4 batches per worker)")
    p.add_argument("--out", metavar="FILE.parquet", help="write the per-run table (case, plant, verdict, indices, "
                                                         "PES, margins) as Parquet")
    add_design_arguments(p)
    p.add_argument("--json", action="store_true", help="print the JSON document")
    p.set_defaults(func=cmd_robust)

    p = sub.add_parser("demo", help="the main job: plant, loop, offline run, then the real-time run",
                       description="The README's main job on the drive: the plant report (Bode plot), the margins "
                                   "of the IDCARC loop designed for it, the demo scenario offline, then the plant "
                                   "and the controller as two real-time processes over the servo bus.")
    p.add_argument("--out-dir", default="out", metavar="DIR", help="directory for the plots (default out/)")
    p.add_argument("--controller", default=None, help=ctrl_help + " (default idcarc)")
    p.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime",
                   help="realtime (default): ticks on the clock; lockstep: each command awaited (deterministic)")
    p.add_argument("--duration", type=bounded_duration, metavar="S",
                   help="run length (default: the scenario's; at most 3600)")
    add_design_arguments(p)
    p.add_argument("--bus", default="auto", help="bus: auto | socketcan:vcan0 | udp_multicast:GROUP[:PORT] | IF:CH")
    from bridge.rtnode import add_timing_args
    add_timing_args(p)
    p.add_argument("--json", action="store_true", help="print the run's JSON summary")
    p.add_argument("--no-record", action="store_true",
                   help="record nothing (default: the run is recorded to DIR/demo.rrd of --out-dir, replaced "
                        "each time; --out FILE.rrd records elsewhere)")
    p.add_argument("--no-calibrate", dest="calibrate", action="store_false",
                   help="design the loop for the scenario's delay 0.2 T (default in real time: for the delay a "
                        "0.5 s calibration run measures on this rig first)")
    cli_run = __import__("hdd_hil.cli_run", fromlist=["register"])
    cli_run.add_telemetry_arguments(p)         # demo --out FILE.rrd [--serve], as run
    p.set_defaults(func=cmd_demo)
    cli_run.register(sub)  # run, replay (hdd_hil/cli_run.py)
    __import__("hdd_hil.cli_design", fromlist=["register"]).register(sub)  # design
    __import__("hdd_hil.cli_telemetry", fromlist=["register"]).register(sub)  # record, review (telemetry)
    __import__("hdd_hil.cli_busload", fromlist=["register"]).register(sub)  # busload (bridge.wire)
    __import__("hdd_hil.cli_tolerance", fromlist=["register"]).register(sub)  # tolerance
    __import__("hdd_hil.cli_measure", fromlist=["register"]).register(sub)  # measure, calibrate
    return ap


def _empty_values(ap, args) -> None:
    """An option (or argument) given as an empty string is a mistake, not "not given": one
    line (``--dask ''`` ran a local sweep of 1000 plants, ``--gains ''`` the design's gains)."""
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    for a in sub.choices[args.command]._actions:
        v = getattr(args, a.dest, None)
        if v == "" or (isinstance(v, list) and "" in v):
            name = a.option_strings[0] if a.option_strings else a.metavar or a.dest
            raise UserError(f"{name}: an empty value; give one, or leave the option out")


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help()
        return 2
    try:
        _empty_values(ap, args)
        return int(args.func(args) or 0)
    except UserError as exc:
        for line in str(exc).splitlines() or [""]:      # several mistakes of a file: one line each
            print(f"hdd-hil: error: {line}", file=sys.stderr)
        return 2
    except LawFailed as exc:                            # a user's law raised or returned non-finite
        print(f"hdd-hil: run failed: {exc}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except BrokenPipeError:
        return 0
    except KeyboardInterrupt:
        print("hdd-hil: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
