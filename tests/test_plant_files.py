"""Plant description files (rt_plant.spec): the shipped files, units, and bad input.

Every kind of bad plant file must give one clear error through ``hdd-hil frf --plant BAD``:
exit status 2, one line on stderr naming the file, the key and the reason, no traceback.
The bad files are made in tmp_path from the shipped ones by one textual edit each (the
edit is asserted to have happened, so a test cannot pass on an unchanged file).
"""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hdd_core.errors import UserError
from rt_plant.plant import PlantParams
from rt_plant.spec import PLANT_DIR, load_plant

ROOT = Path(__file__).resolve().parents[1]
_SCRIPT = Path(sys.executable).parent / "hdd-hil"
HDD_HIL = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "hdd_hil.cli"]

PAPER = (PLANT_DIR / "idcarc_paper.toml").read_text()
MODAL = (PLANT_DIR / "modal_example.toml").read_text()


def edit(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, f"test fixture out of date: {old!r} not found once"
    return text.replace(old, new)


def drop_line(text: str, start: str) -> str:
    lines = text.splitlines(keepends=True)
    hits = [i for i, ln in enumerate(lines) if ln.startswith(start)]
    assert len(hits) == 1, f"test fixture out of date: no single line starting {start!r}"
    del lines[hits[0]]
    return "".join(lines)


# name -> (file text or None for a missing file, key expected in the message, reason regex)
BAD = {
    "missing_key": (drop_line(PAPER, "track_pitch_m"), "track_pitch_m", "missing"),
    "missing_key_in_table": (drop_line(PAPER, "J = "), "design.J", "missing"),
    "wrong_unit": (edit(PAPER, 'output_unit = "m"', 'output_unit = "inch"'), "output_unit",
                   "unit 'inch' not supported"),
    "wrong_input_unit": (edit(PAPER, 'input_unit = "A"', 'input_unit = "V"'), "input_unit",
                         "unit 'V' not supported"),
    "unstable_pole": (edit(PAPER, "[-283.0, 56548.0], [-283.0, -56548.0]",
                           "[283.0, 56548.0], [283.0, -56548.0]"), "linear.poles", "unstable pole 283"),
    "unstable_real_pole": (edit(PAPER, "[-12.0, 0.0]", "[12.0, 0.0]"), "linear.poles", "unstable pole 12"),
    "unpaired_complex_pole": (edit(PAPER, "[-69.0, 13823.0], [-69.0, -13823.0]",
                                   "[-69.0, 13823.0], [-69.0, -13000.0]"), "linear.poles",
                              "no conjugate partner"),
    "nan_value": (edit(PAPER, "spindle_rpm = 3623.0", "spindle_rpm = nan"), "spindle_rpm",
                  "must be finite"),
    "nan_pole": (edit(PAPER, "[-12.0, 0.0]", "[nan, 0.0]"), "linear.poles[1]", "must be finite"),
    "negative_damping_modal": (edit(MODAL, "zeta = 0.015", "zeta = -0.015"), "linear.modes[2].zeta",
                               "negative damping"),
    "negative_damping_nrro": (edit(PAPER, "freq_hz = 200.0,  zeta = 0.7", "freq_hz = 200.0,  zeta = -0.7"),
                              "runout.nrro[0].zeta", "damping"),
    "not_toml": (PAPER + "\nthis is = = not toml\n", None, "not valid TOML"),
    "file_missing": (None, None, "file not found"),
}


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad_plants")
    paths = {}
    for name, (text, _, _) in BAD.items():
        paths[name] = d / f"{name}.toml"
        if text is not None:
            paths[name].write_text(text)
    return paths


@pytest.fixture(scope="module")
def cli_results(bad_files):
    """Run ``hdd-hil frf --plant BAD`` for every case at once (in parallel, for speed)."""
    procs = {name: subprocess.Popen(HDD_HIL + ["frf", "--plant", str(path)], cwd=ROOT, text=True,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for name, path in bad_files.items()}
    out = {}
    for name, p in procs.items():
        stdout, stderr = p.communicate(timeout=120)
        out[name] = (p.returncode, stdout, stderr)
    return out


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_plant_file_cli_error(case, bad_files, cli_results):
    _, key, reason = BAD[case]
    rc, stdout, stderr = cli_results[case]
    assert rc == 2, (rc, stderr)
    assert "Traceback" not in stderr and "Traceback" not in stdout
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    msg = lines[0]
    assert msg.startswith("hdd-hil: error: ")
    assert str(bad_files[case]) in msg
    if key is not None:
        assert f"key '{key}'" in msg, msg
    assert reason in msg, msg
    assert stdout == ""


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_plant_file_user_error(case, bad_files):
    _, key, reason = BAD[case]
    with pytest.raises(UserError) as ei:
        load_plant(bad_files[case])
    msg = str(ei.value)
    assert msg.startswith(f"{bad_files[case]}: ")
    assert "\n" not in msg
    if key is not None:
        assert f": key '{key}': " in msg
    assert reason in msg


# ----------------------------------------------------------------------------- good files

def test_shipped_names_and_paths_load_the_same():
    a = load_plant("idcarc_paper")
    b = load_plant(PLANT_DIR / "idcarc_paper.toml")
    assert a == b
    assert a.name == "idcarc_paper" and a.form == "zpk"
    assert len(a.poles) == 10 and len(a.zeros) == 7
    assert a.track_pitch_m == 1e-6 and a.spindle_rpm == 3623.0
    assert abs(a.default_rate_hz - 3623.0 / 60 * a.servo_sectors) < 1e-9


def test_modal_example_loads_as_rigid_body_plus_resonances():
    m = load_plant("modal_example")
    assert m.form == "modal" and m.gain == 1.0e6
    rigid = [b for b in m.blocks if b.alpha0 == 0.0]
    assert len(rigid) == 1 and rigid[0].alpha1 == 0.0 and rigid[0].n1 == 0.0   # 1/s^2
    assert rigid[0].n0 == 1.0e6
    res = [b for b in m.blocks if b.alpha0 > 0]
    assert len(res) == 4
    for b in res:
        zeta = b.alpha1 / (2 * math.sqrt(b.alpha0))
        assert 0 < zeta < 0.1
    nom = PlantParams.nominal(m)
    assert nom.rigid == m.blocks.index(rigid[0])
    # low frequencies: the rigid body 1/(J s^2) of [design] (B is the viscous friction here)
    f = np.array([10.0, 100.0])
    s = 2j * np.pi * f
    assert np.allclose(m.response(f), 1.0 / (m.design.J * s * s), rtol=0.02)
    assert m.friction.viscous == m.design.B


@pytest.mark.parametrize("in_unit,out_unit,scale", [("A", "m", 1.0), ("mA", "mm", 1.0),
                                                    ("mA", "um", 1e-3), ("A", "mm", 1e-3)])
def test_units_scale_the_gain(tmp_path, in_unit, out_unit, scale):
    for base in (PAPER, MODAL):
        text = edit(edit(base, 'input_unit = "A"', f'input_unit = "{in_unit}"'),
                    'output_unit = "m"', f'output_unit = "{out_unit}"')
        if base is PAPER:   # the paper's gain comes from a rule in SI; give an explicit one
            text = edit(text, 'gain_rule = "match_rigid_body"\nmatch_freq_hz = 300.0',
                        "gain = 1.5e9")
            ref_text = edit(base, 'gain_rule = "match_rigid_body"\nmatch_freq_hz = 300.0', "gain = 1.5e9")
        else:
            ref_text = base
        (tmp_path / "p.toml").write_text(text)
        (tmp_path / "ref.toml").write_text(ref_text)
        p, ref = load_plant(tmp_path / "p.toml"), load_plant(tmp_path / "ref.toml")
        f = np.array([50.0, 2000.0])
        assert np.allclose(p.response(f), scale * ref.response(f), rtol=1e-12)


def test_gain_rule_and_gain_together_is_an_error(tmp_path):
    path = tmp_path / "both.toml"
    path.write_text(edit(PAPER, "match_freq_hz = 300.0", "match_freq_hz = 300.0\ngain = 1.0"))
    with pytest.raises(UserError, match=r"key 'linear.gain': give either gain or gain_rule"):
        load_plant(path)
