"""Bad input at the edges (issue 23), fuzzed: every file loader and every subcommand's options
get out-of-range, non-finite, huge, wrong-type and wrong-kind values, and every one must
end in exit 2 with one line ``hdd-hil[ CMD]: error: ...``, no traceback, in bounded time.

The CLI runs in this process (``hdd_hil.cli.main``: no interpreter start per example), under
an alarm that turns a hang (a FIFO read, a server that never answers) into a failure.  A
hostile value is never a valid one by accident: each strategy draws only values the
option's or the key's range refuses.  Output paths: every command that writes refuses a bad
place before any work (the work itself is replaced by a trap), and a write that fails after
the work prints the result first, then one line.
"""
from __future__ import annotations

import argparse
import errno
import json
import math
import os
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_support import WRONG_KINDS, _bus_log, cli, refused, wrong_kind
from hdd_core.limits import Range
from hdd_hil.cli import build_parser
from rt_controller import gains as gains_mod
from rt_controller import robust as robust_mod
from hdd_scenario import scenario as scenario_mod
from rt_controller.gains import GAINS_DIR
from rt_controller.robust import PERTURB_DIR
from hdd_scenario.scenario import SCENARIO_DIR
from rt_plant import spec as spec_mod
from rt_plant.spec import PLANT_DIR

TESTS = Path(__file__).resolve().parent
#: derandomized (the same examples on every run: CI cannot turn red by luck) and bounded
FUZZ = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
PER_OPTION = settings(FUZZ, max_examples=12)


# ----------------------------------------------------------------------------- places
@pytest.fixture(scope="module")
def places(tmp_path_factory) -> dict:
    """Files of every wrong kind, and a few right ones."""
    d = tmp_path_factory.mktemp("edges")
    fifo = d / "fifo.toml"
    os.mkfifo(fifo)
    (d / "adir").mkdir()
    afile = d / "afile"
    afile.write_text("x")
    binary = d / "binary.toml"
    binary.write_bytes(bytes(range(256)) * 4)
    empty = d / "empty.toml"
    empty.write_bytes(b"")
    log = d / "run.log"
    _bus_log(log, data_id=7)
    hist = {}
    for name, text in (("nan", "nan\n"), ("huge", "1e308\n"), ("negative", "-5\n"), ("weight", "10 -1\n"),
                       ("zero_weights", "10 0\n20 0\n"), ("words", "ten\n"), ("columns", "1 2 3\n")):
        hist[name] = d / f"hist_{name}.txt"
        hist[name].write_text(text)
    return {"dir": d, "fifo": fifo, "adir": d / "adir", "afile": afile, "binary": binary, "empty": empty,
            "missing": d / "missing.toml", "under_file": afile / "x.toml", "log": log,
            "plant": PLANT_DIR / "idcarc_drive.toml", "scenario": SCENARIO_DIR / "set1.toml",
            "gains": GAINS_DIR / "paper-printed.toml", "cases": PERTURB_DIR / "cases-example.toml",
            "long": d / ("x" * 300 + ".toml"), "hist": hist}


# ----------------------------------------------------------------------------- hostile values
def _out_of_range(r: Range) -> st.SearchStrategy:
    """Numbers ``r`` refuses (beyond either end, inside the gap below a zero-or-range, a
    fraction where a whole number is wanted)."""
    hi = r.hi * 10 + 1 if r.hi > 0 else r.hi + 1
    cands = [hi, -hi if r.signed or r.lo >= 0 else None, 1e300]
    if r.lo > 0:
        cands.append(r.lo / 10 if r.zero or not r.signed else -r.lo / 10)
        if not r.zero and not r.signed:
            cands.append(0.0)
    elif r.lo == 0 and not r.signed:
        cands.append(-1.0)
    if r.lo_open:
        cands.append(r.lo)
    if r.hi_open:
        cands.append(r.hi)
    if r.integer:
        cands.append((r.lo + r.hi) / 2 + 0.5 if r.hi - r.lo > 1 else r.lo + 0.5)
    return st.sampled_from([c for c in cands if c is not None and not r.contains(c)])


NON_FINITE = st.sampled_from([math.inf, -math.inf, math.nan])
HUGE = st.sampled_from([1e300, -1e300, 10**400, -(10**400), 1.7976931348623157e308])
WRONG_TYPE = st.sampled_from(["text", "", True, [1.0, 2.0], {"a": 1.0}, []])


def hostile_number(r: Range | None) -> st.SearchStrategy:
    base = [NON_FINITE, WRONG_TYPE]
    if r is not None:
        base.append(_out_of_range(r))
        base.append(HUGE.filter(lambda v: not r.contains(v)))
    else:
        base.append(HUGE)
    return st.one_of(*base)


# ----------------------------------------------------------------------------- data files
def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {_toml(x)}" for k, x in v.items()) + "}"


def dump_toml(d: dict) -> str:
    """A TOML document of ``d``: every top-level key inline (valid TOML, as tomllib reads it)."""
    return "\n".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in d.items()) + "\n"


def numbers_of(d, path=()):
    """Every number of a TOML document (and every array of numbers as a whole), with its path."""
    if isinstance(d, dict):
        for k, v in d.items():
            yield from numbers_of(v, path + (k,))
    elif isinstance(d, list):
        if d and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in d):
            yield path, d
        for i, v in enumerate(d):
            yield from numbers_of(v, path + (i,))
    elif isinstance(d, (int, float)) and not isinstance(d, bool):
        yield path, d


def dotted(path) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else ("." if i else "") + p for i, p in enumerate(path))


def range_for(ranges: dict, path) -> Range | None:
    """The key's range in its loader's table (array entries as ``[]``, element ranges of an
    array of numbers by index)."""
    keys = [p for p in path]
    idx = None
    if keys and isinstance(keys[-1], int):
        idx = keys.pop()
    pattern = "".join(f"[]" if isinstance(p, int) else ("." if i else "") + p for i, p in enumerate(keys))
    r = ranges.get(pattern)
    if isinstance(r, tuple):
        return r[min(idx, len(r) - 1)] if idx is not None else None
    return r if idx is None else (r if isinstance(r, Range) else None)


def set_at(d, path, value):
    for p in path[:-1]:
        d = d[p]
    d[path[-1]] = value


#: the loaders, each with a command that reads the file and stops at its first mistake
LOADERS = {
    "plant": (spec_mod.RANGES, lambda f: ["frf", "--plant", f],
              [PLANT_DIR / "idcarc_drive.toml", PLANT_DIR / "idcarc_paper.toml", PLANT_DIR / "modal_example.toml",
               TESTS / "plants" / "pivot7_26k.toml", TESTS / "plants" / "tracks_zpk.toml"]),
    "scenario": (scenario_mod.RANGES, lambda f: ["simulate", "--controller", "arc", "--scenario", f],
                 [SCENARIO_DIR / f"{n}.toml" for n in ("set1", "large-disturbance", "runout", "workload", "demo")]),
    "gains": (gains_mod.RANGES, lambda f: ["design", "--controller", "idcarc", "--plant", "idcarc_paper", "--gains", f],
              [GAINS_DIR / "paper-printed.toml", GAINS_DIR / "paper-500hz.toml"]),
    "perturbation": (robust_mod.RANGES, None, [PERTURB_DIR / "default.toml", PERTURB_DIR / "cases-example.toml",
                                               TESTS / "plants" / "cases_pivot7.toml"]),
}


def _loader_argv(kind: str, src: Path, f: Path) -> list:
    if kind == "perturbation":
        cases = "case" in tomllib.loads(src.read_text())
        extra = ["--plant", str(TESTS / "plants" / "pivot7_26k.toml")] if "pivot7" in src.name else []
        return ["robust", "--controller", "arc", "--cases" if cases else "--perturb", f, *extra] + (
            [] if cases else ["--runs", "1"])
    return LOADERS[kind][1](f)


def test_every_loader_has_numbers_to_fuzz():
    for kind, (_, _, files) in LOADERS.items():
        for src in files:
            assert list(numbers_of(tomllib.loads(src.read_text()))), (kind, src)


@pytest.mark.parametrize("kind", sorted(LOADERS))
@FUZZ
@given(data=st.data())
def test_a_hostile_number_in_a_data_file_is_one_line(tmp_path: Path, kind: str, data) -> None:
    """One number of a shipped (or test) file replaced by a hostile value: one line naming the
    key (a plant file reports every problem at once: here there is one)."""
    ranges, _, files = LOADERS[kind]
    src = data.draw(st.sampled_from(files), label="file")
    doc = tomllib.loads(src.read_text())
    path, value = data.draw(st.sampled_from(list(numbers_of(doc))), label="key")
    rng = range_for(ranges, path)
    if isinstance(value, list):               # an array of numbers: a wrong length or kind
        bad = data.draw(st.sampled_from([value[:-1] or [1.0, 2.0, 3.0], value + [1.0], 3.0, "x"]), label="value")
    else:
        bad = data.draw(hostile_number(rng), label="value")
    set_at(doc, path, bad)
    f = tmp_path / src.name
    f.write_text(dump_toml(doc))
    leaf = [p for p in path if isinstance(p, str)][-1]
    line = refused(_loader_argv(kind, src, f), str(f))[0]
    assert leaf in line or dotted(path).split("[")[0] in line, (dotted(path), bad, line)


@pytest.mark.parametrize("kind", sorted(LOADERS))
@pytest.mark.parametrize("what", WRONG_KINDS)
def test_a_file_of_the_wrong_kind_is_refused(places, kind: str, what: str) -> None:
    """A FIFO, a directory, a device, binary junk, nothing: one located line each (a plant
    file lists every missing key, one line each), never a blocked read."""
    if kind == "gains" and what == "empty":
        pytest.skip("an empty gains file is a valid one: it overrides nothing")
    src = LOADERS[kind][2][0]
    refused(_loader_argv(kind, src, wrong_kind(places, what)), lines=None)


# a file of another kind where one is expected: the keys do not fit (every problem, located)
@pytest.mark.parametrize("argv", [
    ["frf", "--plant", SCENARIO_DIR / "set1.toml"],
    ["simulate", "--controller", "arc", "--scenario", PLANT_DIR / "idcarc_drive.toml"],
    ["design", "--controller", "arc", "--gains", SCENARIO_DIR / "set1.toml"],
    ["robust", "--controller", "arc", "--cases", PERTURB_DIR / "default.toml"],
    ["robust", "--controller", "arc", "--perturb", GAINS_DIR / "paper-printed.toml"],
])
def test_a_file_of_another_kind_is_refused(argv) -> None:
    refused(argv, lines=None)


# ----------------------------------------------------------------------------- every option
#: base arguments that make each command otherwise valid
BASE = {
    "frf": [], "design": ["--controller", "arc"], "simulate": ["--controller", "arc", "--scenario", "set1"],
    "tolerance": ["--controller", "arc", "--scenario", "set1"], "compare": [], "robust": ["--controller", "arc"],
    "run": ["--controller", "arc", "--scenario", "set1"], "busload": ["--rate", "20000", "--wire", "can:1000000"],
    "record": [], "demo": [], "replay": None, "review": None,
    "measure": ["--controller", "arc", "--mode", "offline"], "calibrate": [],
}
TOLERANCE_KIND = ["--drop", "0"]          # the one required choice of tolerance (unless fuzzed)
R = Range
#: every option that takes a value: how it is fuzzed
NUM = "num"
OPTIONS = {
    "--rate": (NUM, R(5e3, 1e5)), "--duration": (NUM, R(1e-3, 3600.0)), "--seed": (NUM, R(0, 2**32 - 1, integer=True)),
    "--freq": (NUM, R(0.0, 1e7, lo_open=True)), "--delay-fraction": (NUM, R(0.0, 1.0, hi_open=True)),
    "--crossover": (NUM, R(0.0, 1e7, lo_open=True)), "--runs": (NUM, R(1, 100_000, integer=True)),
    "--batch": (NUM, R(1, 100_000, integer=True)), "--timeout": (NUM, R(0.0, 3600.0, lo_open=True)),
    "--watchdog-periods": (NUM, R(1, 10_000_000, integer=True)), "--data-id": (NUM, R(1, 65535, integer=True)),
    "--web-port": (NUM, R(1, 65535, integer=True)), "--zenoh-port": (NUM, R(1, 65535, integer=True)),
    "--telemetry-wait": (NUM, R(0.0, 600.0)), "--samples": (NUM, R(1, 1_000_000, integer=True)),
    "--f-clock": (NUM, R(1, 10**9, integer=True)), "--grpc-port": (NUM, R(0, 65535, integer=True)),
    "--linger": (NUM, R(0.0, 3600.0)), "--flush-ms": (NUM, R(0.0, 3600.0)), "--expect": (NUM, R(1, 64, integer=True)),
    "--jitter-us": ("list", R(0.0, 1e5)), "--drop": ("list", R(0.0, 1.0)), "--delay": ("range", None),
    "--plant": ("in", None), "--scenario": ("in", None), "--gains": ("in", None), "--perturb": ("in", None),
    "--cases": ("in", None), "--timing-from": ("in", None), "--zenoh-auth": ("in", None),
    "--zenoh-config": ("in", None), "--vs": ("in", None),
    "--plot": ("out", None), "--out-dir": ("outdir", None), "--out": ("out", None), "--bus-log": ("out", None),
    "--report": ("out", None), "--record": ("out", None),
    "--controller": ("text", ["", "pid", "ARC ", "x" * 5000]),
    "--bus": ("text", ["", " ", "udp_multicast:10.0.0.1", "udp_multicast:239.1.1.1:99999", "udp_multicast:[ff02::1]",
                       "udp_multicast:239.1.1.1:x", "nope:chan", "socketcan", "socketcan:a/b", "socketcan:" + "x" * 40]),
    "--wire": ("text", ["", "can", "can:0", "can:-1", "can:1e999", "canfd:1000000", "canfd:1:2:3", "lin:19200",
                        "can:nan"]),
    "--inject-delay": ("text", ["", "fixed", "fixed:-1", "fixed:1e308", "fixed:nan", "uniform:5:1", "uniform:1",
                                "hist:", "hist:/dev/zero", "gauss:1:2"]),
    "--dask": ("text", ["", "local:0", "local:1e9", "local:-1", "tcp://", "tcp://h", "udp://127.0.0.1:1", "local"]),
    "--rig": ("text", ["", "a/b", "x" * 17, "*", "rig 0", "é"]),
    "--zenoh-connect": ("text", ["", "tcp", "tcp/", "nonsense", "tcp/:7447"]),
    "--zenoh-listen": ("text", ["", "tcp", "tcp/", "nonsense"]),
    "--mode": ("text", ["", "fast", "REALTIME"]), "--robust": ("text", ["", "none"]),
    "--zenoh-mode": ("text", ["", "router", "broker"]),
    "--wait": ("text", ["", "busy", "SLEEP"]), "--sleep-share": (NUM, R(0.0, 0.9)), "--spin-us": (NUM, R(0.0, 1e6)),
    "--dut-cmd": ("text", ["", "'unclosed", "/nonexistent/dut"]),
    "--recording-id": ("skip", None), "--ready-file": ("skip", None),
    "--delay-us": (NUM, R(0.0, 1e5)), "--amplitude": (NUM, R(0.0, 10.0, lo_open=True)),
    "--periods": (NUM, R(2, 10_000, integer=True)), "--excite": ("text", ["", "chirp", "MULTISINE"]),
    "--predict": ("text", ["", "pid", "x" * 5000]),
}
#: the same option name, another meaning in one command
PER_COMMAND = {("busload", "--rate"): (NUM, R(1.0, 1e6)), ("record", "--duration"): (NUM, R(0.0, 3600.0)),
               ("record", "--timeout"): (NUM, R(0.0, 3600.0)), ("record", "--web-port"): (NUM, R(0, 65535, integer=True)),
               ("record", "--rig"): ("text", ["", "a/b", "x" * 17, "*"]),
               ("record", "--zenoh-mode"): ("text", ["", "broker", "Peer"]),
               ("measure", "--timeout"): (NUM, R(0.0, 600.0, lo_open=True)),
               ("calibrate", "--duration"): (NUM, R(0.05, 60.0))}
#: options of run and demo whose mistakes are judged only with telemetry on
NEEDS = {"--zenoh-auth": ["--telemetry"], "--zenoh-config": ["--telemetry"], "--zenoh-connect": ["--telemetry"],
         "--zenoh-listen": ["--out", "{dir}/l.rrd"], "--rig": ["--telemetry"]}
FLAGS = (argparse._StoreTrueAction, argparse._StoreConstAction, argparse._HelpAction, argparse.BooleanOptionalAction)


def subcommand_options() -> list[tuple[str, str]]:
    ap = build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    out = []
    for name, p in sub.choices.items():
        for a in p._actions:
            if a.option_strings and not isinstance(a, FLAGS) and a.help != argparse.SUPPRESS:
                out.append((name, a.option_strings[0]))
    return sorted(set(out))


def test_every_option_of_every_subcommand_is_fuzzed():
    missing = [(c, o) for c, o in subcommand_options() if o not in OPTIONS and (c, o) not in PER_COMMAND]
    assert not missing, missing
    assert set(BASE) == {c for c, _ in subcommand_options()} | {"replay", "review", "compare"}


def _base(cmd: str, places: dict, recording: Path | None = None) -> list:
    if cmd == "replay":
        return [places["log"], "--controller", "arc", "--scenario", "set1"]
    if cmd == "review":
        return [recording]
    return list(BASE[cmd])


def _hostile_text(kind: str, spec, cmd: str, opt: str, places: dict) -> st.SearchStrategy:
    d = places["dir"]
    if kind == NUM:
        r = spec
        as_text = st.one_of(_out_of_range(r).map(lambda v: repr(float(v)) if isinstance(v, float) else str(v)),
                            st.sampled_from(["nan", "inf", "-inf", "1e999", "9" * 400, "-" + "9" * 400, "abc", "",
                                             "1,5", " ", "1e", "--"]))
        if r.integer:
            as_text = st.one_of(as_text, st.sampled_from(["1.5", "1e3", "2.0"]))
        return as_text
    if kind == "list":
        lo, hi = spec.lo, spec.hi
        return st.sampled_from(["", ",", "a,b", f"{hi * 10 + 1}", f"0,{hi * 2 + 1}", f"{lo - 1}", "nan", "inf",
                                ",".join(["0"] * 401), "1e999"])
    if kind == "range":
        return st.sampled_from(["", "1:2", "a:b:c", "0:51:1", "2:1:0.1", "0:1:0", "0:1:-1", "nan:1:0.1",
                                "0:inf:1", "0:50:0.001", "1:2:3:4"])
    if kind == "in":                          # (an empty gains file is a valid one: it overrides nothing)
        return st.sampled_from([wrong_kind(places, w) for w in WRONG_KINDS if not (opt == "--gains" and w == "empty")])
    if kind == "out":
        if opt == "--plot":
            bad = [d / "p.xyz", d / "p", places["adir"], places["fifo"], places["under_file"].with_suffix(".png"),
                   d / "nodir" / "p.png", Path("/proc/x.png")]
        elif opt in ("--out", "--record") and cmd == "robust":
            bad = [d / "t.csv", places["adir"], d / "nodir" / "t.parquet", Path("/proc/t.parquet")]
        elif opt in ("--out", "--record"):
            bad = [d / "r.txt", places["adir"], d / "nodir" / "r.rrd", Path("/proc/r.rrd"), places["existing_rrd"]]
        elif opt == "--bus-log":
            bad = [d / "b.foo", d / "b", places["adir"], d / "nodir" / "b.log", Path("/proc/b.log")]
        else:
            bad = [places["adir"], places["fifo"], d / "nodir" / "r.json", Path("/proc/r.json")]
        return st.sampled_from([str(b) for b in bad])
    if opt == "--inject-delay":              # and a histogram file of every wrong kind and number
        return st.one_of(st.sampled_from(spec), st.sampled_from(
            [f"hist:{wrong_kind(places, w)}" for w in WRONG_KINDS] + [f"hist:{f}" for f in places["hist"].values()]))
    if kind == "outdir":
        return st.sampled_from([str(places["afile"]), str(places["under_file"]), str(places["fifo"]), "/proc/x"])
    return st.sampled_from(spec)


def _fuzzed_options() -> list[tuple[str, str]]:
    return [(c, o) for c, o in subcommand_options()
            if (PER_COMMAND.get((c, o)) or OPTIONS[o])[0] != "skip" and c not in ("review",)]


@pytest.fixture(scope="module")
def places_more(places, tmp_path_factory) -> dict:
    d = places["dir"]
    existing = d / "existing.rrd"
    existing.write_bytes(b"RRF2")
    return {**places, "existing_rrd": existing}


@pytest.mark.parametrize("cmd, opt", _fuzzed_options())
@PER_OPTION
@given(data=st.data())
def test_a_hostile_option_value_is_one_line(places_more, cmd, opt, data) -> None:
    """Every subcommand, every option, values it refuses: exit 2, one line, before any work."""
    kind, spec = PER_COMMAND.get((cmd, opt)) or OPTIONS[opt]
    value = data.draw(_hostile_text(kind, spec, cmd, opt, places_more), label="value")
    argv = [cmd] + _base(cmd, places_more)
    if cmd == "tolerance" and opt not in ("--delay", "--jitter-us", "--drop"):
        argv += TOLERANCE_KIND
    if cmd in ("run", "demo"):
        argv += [a.format(dir=places_more["dir"]) for a in NEEDS.get(opt, [])]
    if cmd == "record" and opt not in ("--out", "--report") and "--out" not in argv and "--serve" not in argv:
        argv += ["--out", str(places_more["dir"] / "rec.rrd")]
    refused(argv + [opt, value], lines=None if kind == "in" else 1)   # a plant file says every problem


# ----------------------------------------------------------------------------- output paths, before the work
class WorkStarted(Exception):
    """A command began its work although an output path was wrong."""


def _trap(monkeypatch, *targets: str) -> None:
    def trap(*a, **k):
        raise WorkStarted("the work started before the output path was checked")
    for t in targets:
        mod, _, name = t.rpartition(".")
        monkeypatch.setattr(__import__(mod, fromlist=[name]), name, trap)


#: every command that writes, with a bad place for each of its outputs, and what its work is
WRITERS = [
    (["frf", "--plot", "{nodir}/p.png"], ["rt_plant.frf.frf_table"]),
    (["design", "--controller", "arc", "--plot", "{afile}/p.png"], ["rt_controller.gains.controller_setup"]),
    (["simulate", "--controller", "arc", "--scenario", "set1", "--plot", "{adir}"],
     ["rt_controller.simulate.run_closed_loop"]),
    (["tolerance", "--controller", "arc", "--scenario", "set1", "--drop", "0", "--plot", "/proc/t.png"],
     ["rt_controller.tolerance.tolerance"]),
    (["compare", "--out-dir", "{afile}"], ["rt_controller.study.run_study"]),
    (["robust", "--controller", "arc", "--runs", "2", "--out", "{nodir}/t.parquet"],
     ["hdd_hil.sweep.sweep_local", "rt_controller.robust.load_perturbation"]),
    (["review", "{rrd}", "--out-dir", "{afile}"], ["telemetry.review.review_file"]),
    (["demo", "--out-dir", "{afile}"], ["hdd_scenario.scenario.load_scenario"]),
    (["demo", "--out", "{nodir}/d.rrd"], ["hdd_scenario.scenario.load_scenario"]),
    (["run", "--controller", "arc", "--scenario", "set1", "--out", "{existing_rrd}"],
     ["hdd_scenario.scenario.load_scenario"]),
    (["run", "--controller", "arc", "--scenario", "set1", "--bus-log", "{adir}/x.log/y.log"],
     ["hdd_scenario.scenario.load_scenario"]),
    (["measure", "--controller", "arc", "--plot", "{nodir}/m.png"], ["hdd_hil.cli_measure.measure"]),
    (["record", "--out", "{nodir}/r.rrd"], ["telemetry.zenoh_session.open_session"]),
    (["record", "--out", "{dir}/ok.rrd", "--report", "{adir}"], ["telemetry.zenoh_session.open_session"]),
]


@pytest.mark.parametrize("argv, work", WRITERS, ids=lambda v: " ".join(v[:3]) if isinstance(v, list) and v
                         and isinstance(v[0], str) and not v[0].startswith("rt_") else None)
def test_a_bad_output_path_is_refused_before_any_work(places_more, monkeypatch, argv, work) -> None:
    _trap(monkeypatch, *work)
    fmt = {k: str(v) for k, v in places_more.items()} | {"nodir": str(places_more["dir"] / "nodir"), "rrd": "x.rrd"}
    refused([a.format(**fmt) for a in argv])


def test_every_command_that_writes_is_covered():
    writers = {a[0][0] for a in WRITERS}
    outputs = {c for c, o in subcommand_options() if (PER_COMMAND.get((c, o)) or OPTIONS[o])[0] in ("out", "outdir")}
    assert outputs <= writers | {"review"}, outputs - writers


# ----------------------------------------------------------------------------- a write that fails after the work
def _disk_full(*a, **k):
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.parametrize("argv, writer, result", [
    (["frf", "--plot", "{dir}/b.png"], "rt_plant.frf.bode_plot", "|G| dB"),
    (["frf", "--json", "--plot", "{dir}/b.png"], "rt_plant.frf.bode_plot", '"points"'),
    (["design", "--controller", "arc", "--plot", "{dir}/d.png"], "hdd_hil.cli_design.plot_design", "requirements"),
    (["simulate", "--controller", "arc", "--scenario", "set1", "--duration", "0.01", "--plot", "{dir}/s.png"],
     "rt_controller.study.plot_record", "verdict"),
    (["robust", "--controller", "arc", "--scenario", "set2", "--runs", "2", "--out", "{dir}/t.parquet"],
     "hdd_hil.sweep.write_parquet", "runs pass the verdict"),
])
def test_a_write_that_fails_after_the_work_prints_the_result_first(places, monkeypatch, argv, writer, result):
    mod, _, name = writer.rpartition(".")
    monkeypatch.setattr(__import__(mod, fromlist=[name]), name, _disk_full)
    rc, out, err, _ = cli([a.format(dir=places["dir"]) for a in argv], limit_s=120)
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.startswith("hdd-hil")]   # not the progress bar
    assert rc == 2 and result in out, (rc, out[-500:], err)
    assert len(lines) == 1 and "No space left on device" in lines[0] and "Traceback" not in err, err
