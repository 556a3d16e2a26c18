"""Strict input (issue 13): unknown keys are errors, every file read fails with one line.

Files are real files in tmp_path, made from the shipped ones by one textual edit each;
the command-line cases run ``hdd-hil`` as a process and check exit 2 and one stderr line.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from hdd_hil.config import load_toml
from hdd_hil.errors import UserError
from rt_controller.arc import GAINS_DIR, load_gains
from rt_controller.scenario import SCENARIO_DIR, load_scenario
from rt_plant.spec import PLANT_DIR, load_plant

_SCRIPT = Path(sys.executable).parent / "hdd-hil"
HDD_HIL = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "hdd_hil"]


def edited(tmp_path: Path, src: Path, old: str, new: str, name: str | None = None) -> Path:
    text = src.read_text()
    assert text.count(old) == 1, f"fixture out of date: {old!r}"
    out = tmp_path / (name or src.name)
    out.write_text(text.replace(old, new))
    return out


def one_line_exit_2(args: list[str]) -> str:
    r = subprocess.run(HDD_HIL + args, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("hdd-hil: error: "), r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


# ------------------------------------------------------------------ unknown keys
def test_misspelled_scenario_key_is_an_error(tmp_path: Path) -> None:
    bad = edited(tmp_path, SCENARIO_DIR / "set1.toml", "delay_fraction = 0.2", "delay_fracton = 0.2")
    with pytest.raises(UserError, match=r"set1\.toml: key 'delay_fracton': unknown key"):
        load_scenario(str(bad))


def test_misspelled_nested_scenario_key_is_an_error(tmp_path: Path) -> None:
    bad = edited(tmp_path, SCENARIO_DIR / "set1.toml", "start_s = 0.0", "strat_s = 0.0")
    with pytest.raises(UserError, match=r"key 'trajectory\.strat_s': unknown key"):
        load_scenario(str(bad))


def test_misspelled_plant_key_in_an_array_of_tables_is_an_error(tmp_path: Path) -> None:
    src = PLANT_DIR / "modal_example.toml"
    bad = edited(tmp_path, src, "zeta = 0.015,", "zeta = 0.015, zetta = 0.02,")
    with pytest.raises(UserError, match=r"key 'linear\.modes\[\d+\]\.zetta': unknown key"):
        load_plant(bad)


def test_misspelled_gains_key_is_an_error(tmp_path: Path) -> None:
    bad = edited(tmp_path, GAINS_DIR / "paper.toml", "[dcarc]\n", "[dcarc]\nks = 1.0\n")
    with pytest.raises(UserError, match=r"key 'dcarc\.ks': unknown key"):
        load_gains(str(bad))


def test_an_overridden_key_is_still_known(tmp_path: Path) -> None:
    scn = load_scenario("set1", duration_s=0.001, rate_hz=10_000)
    assert scn.duration_s == 0.001 and scn.rate_hz == 10_000


def test_unknown_key_exits_2_with_one_line(tmp_path: Path) -> None:
    bad = edited(tmp_path, SCENARIO_DIR / "set1.toml", "seed = 1", "sead = 1")
    line = one_line_exit_2(["simulate", "--controller", "arc", "--scenario", str(bad)])
    assert "key 'sead': unknown key" in line


# ------------------------------------------------------------------ unreadable files
@pytest.mark.parametrize("content, reason", [
    (b"name = \"x\"\n\xff\xfe broken = 1\n", "not UTF-8"),
    (b"name = [1, 2\n", "not valid TOML"),
    (b"a = " + b"[" * 5000 + b"]" * 5000 + b"\n", "not valid TOML"),
])
def test_bad_toml_files_are_one_line(tmp_path: Path, content: bytes, reason: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_bytes(content)
    with pytest.raises(UserError, match=reason):
        load_toml(f)
    line = one_line_exit_2(["simulate", "--controller", "arc", "--scenario", str(f)])
    assert reason in line


def test_directory_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="is a directory"):
        load_toml(tmp_path)
    with pytest.raises(UserError, match="file not found"):
        load_toml(tmp_path / "nope.toml")
