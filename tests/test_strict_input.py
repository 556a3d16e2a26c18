"""Strict input (issue 13): unknown keys are errors, every file read fails with one line.

Files are real files in tmp_path, made from the shipped ones by one textual edit each;
the command-line cases run ``hdd-hil`` as a process and check exit 2 and one stderr line.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from hdd_core.config import load_toml
from hdd_core.errors import UserError
from rt_controller.gains import GAINS_DIR, load_gains_file as load_gains
from rt_controller.scenario import SCENARIO_DIR, load_scenario
from rt_plant.spec import PLANT_DIR, load_plant

from edge_support import HDD_HIL, edited  # noqa: E402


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
    bad = edited(tmp_path, GAINS_DIR / "paper-500hz.toml", "[dcarc]\n", "[dcarc]\nks = 1.0\n")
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


# ------------------------------------------------------------------ property-based fuzzing
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
_toml_values = st.recursive(
    st.none().map(lambda _: "1") | st.integers(-10**30, 10**30).map(str) | st.floats(allow_nan=True).map(
        lambda f: repr(f).replace("inf", "inf").replace("nan", "nan")) | st.text(max_size=8).map(
        lambda t: '"' + t.replace("\\", "").replace('"', "").replace("\n", "") + '"') | st.booleans().map(
        lambda b: "true" if b else "false"),
    lambda inner: st.lists(inner, max_size=4).map(lambda xs: "[" + ", ".join(xs) + "]"), max_leaves=8)


def _mutations(text: str):
    """Strategies that damage a shipped file: a value replaced, a key renamed, a line dropped,
    random bytes spliced in."""
    lines = text.splitlines()
    assigns = [i for i, ln in enumerate(lines) if "=" in ln and not ln.lstrip().startswith("#")]
    replace_value = st.tuples(st.sampled_from(assigns), _toml_values).map(
        lambda iv: "\n".join(ln if j != iv[0] else ln.split("=", 1)[0] + "= " + iv[1] for j, ln in enumerate(lines)))
    rename_key = st.tuples(st.sampled_from(assigns), st.text("abcxyz_", min_size=1, max_size=6)).map(
        lambda iv: "\n".join(ln if j != iv[0] else iv[1] + ln for j, ln in enumerate(lines)))
    drop_line = st.sampled_from(range(len(lines))).map(lambda i: "\n".join(lines[:i] + lines[i + 1:]))
    return st.one_of(replace_value, rename_key, drop_line)


def _only_user_errors(fn, path) -> None:
    """Only UserErrors; one line per problem (a plant file reports all of them at once),
    each naming the file."""
    try:
        fn(path)
    except UserError as exc:
        lines = str(exc).splitlines()
        assert len(lines) == 1 or all(ln.startswith(str(path) + ": ") for ln in lines), str(exc)


@pytest.mark.parametrize("loader, src", [
    (lambda p: load_scenario(str(p)), SCENARIO_DIR / "runout.toml"),
    (lambda p: load_scenario(str(p)), SCENARIO_DIR / "workload.toml"),
    (load_plant, PLANT_DIR / "idcarc_paper.toml"),
    (load_plant, PLANT_DIR / "modal_example.toml"),
    (load_plant, Path(__file__).parent / "plants" / "pivot7_26k.toml"),
    (load_plant, Path(__file__).parent / "plants" / "tracks_zpk.toml"),
    (lambda p: load_gains(str(p)), GAINS_DIR / "paper-500hz.toml"),
])
@FUZZ
@given(data=st.data())
def test_fuzzed_data_files_raise_only_user_errors(tmp_path: Path, loader, src: Path, data) -> None:
    text = data.draw(_mutations(src.read_text()))
    f = tmp_path / src.name
    f.write_text(text)
    _only_user_errors(loader, f)


@FUZZ
@given(st.binary(max_size=400))
def test_random_bytes_as_a_toml_file_raise_only_user_errors(tmp_path: Path, raw: bytes) -> None:
    f = tmp_path / "x.toml"
    f.write_bytes(raw)
    _only_user_errors(load_plant, f)
    _only_user_errors(lambda p: load_scenario(str(p)), f)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
@FUZZ
@given(st.binary(max_size=600), st.booleans())
def test_fuzzed_bus_logs_raise_only_user_errors(tmp_path: Path, suffix: str, raw: bytes, damage_real: bool) -> None:
    """Random bytes, or a real log of the format with random bytes spliced in."""
    import can

    from bridge import codec
    from bridge.buslog import open_bus_log, read_bus_log
    from hdd_hil.replay import read_servo_stream

    f = tmp_path / f"fuzz{suffix}"
    if damage_real:
        x = codec.ServoCodec()
        with open_bus_log(f) as w:
            for k in range(20):
                w(can.Message(timestamp=1.0 + k * 1e-4, arbitration_id=0x110, is_extended_id=False,
                              data=x.encode_position_sample(k, k * 1e-8)))
        good = f.read_bytes()
        at = len(raw) % max(1, len(good))
        f.write_bytes(good[:at] + raw + good[at + len(raw) // 2:])
    else:
        f.write_bytes(raw)
    _only_user_errors(lambda p: list(read_bus_log(p)), f)
    _only_user_errors(lambda p: read_servo_stream(p, codec.DEFAULT_DATA_ID), f)


@FUZZ
@given(st.binary(min_size=8, max_size=8), st.integers(0, 0x7FF), st.booleans(), st.booleans(), st.booleans())
def test_fuzzed_frames_never_raise_in_the_node_classifier(data: bytes, aid: int, ext: bool, rtr: bool, err: bool):
    import can

    from bridge import rtnode

    m = can.Message(arbitration_id=aid, data=data, is_extended_id=ext, is_remote_frame=rtr, is_error_frame=err,
                    check=False)
    rej = rtnode.new_rejected()
    rtnode.classify(m, rej)
    assert sum(rej) == 1


# ------------------------------------------------------------------ recordings
@pytest.fixture(scope="module")
def some_rrd(tmp_path_factory) -> bytes:
    """A real .rrd (rerun's own writer), not one of this project's runs."""
    code = ("from telemetry.viewer import analytics_off_in_process; analytics_off_in_process(); "
            "import rerun as rr, sys; rr.init('x', spawn=False); rr.save(sys.argv[1]); "
            "[rr.log('a/b', rr.Scalars([float(i)])) for i in range(200)]; rr.disconnect()")
    f = tmp_path_factory.mktemp("rrd") / "other.rrd"
    subprocess.run([sys.executable, "-c", code, str(f)], check=True, timeout=120, capture_output=True)
    return f.read_bytes()


@pytest.mark.parametrize("damage", ["empty", "random", "not ours", "bit-flipped", "truncated"])
def test_review_of_a_bad_recording_is_one_line(tmp_path: Path, some_rrd: bytes, damage: str) -> None:
    import random

    rnd = random.Random(5)
    raw = {"empty": b"", "random": rnd.randbytes(4000), "not ours": some_rrd,
           "truncated": some_rrd[: len(some_rrd) // 2]}.get(damage)
    if raw is None:
        b = bytearray(some_rrd)
        for _ in range(40):
            b[rnd.randrange(8, len(b))] ^= 1 << rnd.randrange(8)
        raw = bytes(b)
    f = tmp_path / "bad.rrd"
    f.write_bytes(raw)
    line = one_line_exit_2(["review", str(f)])
    assert "bad.rrd" in line
