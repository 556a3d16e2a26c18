"""The command line as a new user meets it: ``hdd-hil --help`` names every subcommand with a
one-line description, every subcommand's ``--help`` works, and the old spellings of the
output options still work (with a note naming the new one)."""
from __future__ import annotations

import re
import subprocess
import sys

import pytest

from hdd_hil.cli import build_parser

SUBCOMMANDS = ("frf", "design", "simulate", "tolerance", "compare", "robust", "run", "replay", "busload",
               "record", "review", "demo", "measure", "calibrate")


def _subparsers():
    ap = build_parser()
    action = next(a for a in ap._actions if a.__class__.__name__ == "_SubParsersAction")
    return action


def test_the_parser_has_exactly_the_documented_subcommands():
    assert set(_subparsers().choices) == set(SUBCOMMANDS)


def test_top_level_help_lists_every_subcommand_with_a_description():
    r = subprocess.run([sys.executable, "-m", "hdd_hil", "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    for cmd in SUBCOMMANDS:
        m = re.search(rf"^\s+{cmd}\s+(\S.*)$", r.stdout, re.M)
        assert m, f"{cmd} not listed with a description in:\n{r.stdout}"
        assert len(m.group(1).split()) >= 3, f"{cmd}: description too short: {m.group(1)!r}"


@pytest.mark.parametrize("cmd", SUBCOMMANDS)
def test_every_subcommand_help_exits_0(cmd):
    r = subprocess.run([sys.executable, "-m", "hdd_hil", cmd, "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"usage: hdd-hil {cmd}")
    assert not r.stderr


def test_one_spelling_for_output_files_and_directories():
    sp = _subparsers().choices

    def options(cmd):
        return {s for a in sp[cmd]._actions if a.help != "==SUPPRESS==" for s in a.option_strings}

    for cmd in ("run", "demo", "record"):
        assert "--out" in options(cmd), cmd            # a file: the recording
    for cmd in ("compare", "review", "demo"):
        assert "--out-dir" in options(cmd), cmd        # a directory: report and plots
    for cmd in SUBCOMMANDS:
        assert "--record" not in options(cmd), cmd
    assert {"--mode", "--duration"} <= options("demo")


@pytest.mark.parametrize("argv, dest, value, note", [
    (["run", "--controller", "arc", "--scenario", "set1", "--record", "x.rrd"], "record", "x.rrd", "--record is now --out"),
    (["review", "a.rrd", "--out", "rep"], "out_dir", "rep", "--out is now --out-dir"),
    (["compare", "--out", "rep"], "out_dir", "rep", "--out is now --out-dir"),
])
def test_old_spellings_still_work_and_say_the_new_one(argv, dest, value, note, capsys):
    args = build_parser().parse_args(argv)
    assert getattr(args, dest) == value
    assert note in capsys.readouterr().err


def test_new_spellings_parse_into_the_same_places(capsys):
    ap = build_parser()
    assert ap.parse_args(["run", "--controller", "arc", "--scenario", "set1", "--out", "x.rrd"]).record == "x.rrd"
    a = ap.parse_args(["demo", "--out", "d.rrd", "--out-dir", "plots", "--mode", "lockstep", "--duration", "0.05"])
    assert (a.record, a.out_dir, a.mode, a.duration) == ("d.rrd", "plots", "lockstep", 0.05)
    assert ap.parse_args(["demo"]).out_dir == "out"
    assert ap.parse_args(["review", "a.rrd"]).out_dir is None
    assert not capsys.readouterr().err


def test_the_same_default_plant_everywhere():
    from hdd_scenario.scenario import load_scenario
    from rt_plant.spec import DEFAULT_PLANT

    ap = build_parser()
    assert ap.parse_args(["frf"]).plant == DEFAULT_PLANT
    assert ap.parse_args(["design", "--controller", "arc"]).plant == DEFAULT_PLANT
    for name in ("set1", "set2", "set3", "runout", "demo", "large-disturbance", "runout-friction", "workload"):
        assert load_scenario(name).nominal_plant.name == DEFAULT_PLANT, name


def test_demo_json_is_one_document_and_takes_mode_and_duration(tmp_path):
    """``demo --json``: the run's document alone on stdout (the report on stderr), in the
    mode and for the duration asked."""
    import json

    r = subprocess.run([sys.executable, "-m", "hdd_hil", "demo", "--mode", "lockstep", "--duration", "0.03",
                        "--out-dir", str(tmp_path), "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode in (0, 4), r.stderr
    doc = json.loads(r.stdout)
    assert doc["mode"] == "lockstep" and doc["controller"].lower() == "idcarc" and doc["scenario"] == "demo"
    assert doc["timing"]["samples"] == round(0.03 * doc["rate_hz"])
    assert "== the plant ==" in r.stderr and (tmp_path / "demo_run.png").exists()
