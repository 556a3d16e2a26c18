"""Bad input at the edges (issue 23): what the fuzz (tests/test_edges_fuzz.py) cannot show by
itself: the issue's own examples, misleading answers fixed, the numba cache of another user,
Ctrl-C to the whole process group while recording, a review under a 4 GB address-space
limit, leftovers in the temporary directory.
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hdd_core.errors import UserError
from rt_plant.spec import PLANT_DIR
from hdd_scenario.scenario import SCENARIO_DIR

from edge_support import HDD_HIL, _bus_log, cli, edited, free_port, own_bus, refused

TESTS = Path(__file__).resolve().parent


# ----------------------------------------------------------------------------- the examples
PIVOT7 = TESTS / "plants" / "pivot7_26k.toml"
DRIVE = PLANT_DIR / "idcarc_drive.toml"


@pytest.mark.parametrize("src, old, new, key", [
    (PIVOT7, "gain = 5.0e9", "gain = 1e308", "linear.gain"),
    (DRIVE, "current_limit = 1.409", "current_limit = 1e308", "amplifier.current_limit"),
    (DRIVE, "track_pitch_m = 1.0e-6", "track_pitch_m = 1e308", "track_pitch_m"),
    (PIVOT7, "freq_hz = 4200.0", "freq_hz = 1e308", "linear.modes[1].freq_hz"),
    (PIVOT7, "kappa = -0.30", "kappa = 1e300", "linear.modes[1].kappa"),
    (TESTS / "plants" / "tracks_zpk.toml", "gain = 2.2e16", "gain = 1e308", "linear.gain"),
    # a conjugate pair: one line for each of its two poles
    (DRIVE, "[-283.0, 56548.0], [-283.0, -56548.0]", "[-283.0, 5.6548e300], [-283.0, -5.6548e300]", "linear.poles[2]"),
])
@pytest.mark.parametrize("cmd", [["frf"], ["design", "--controller", "arc"],
                                 ["simulate", "--controller", "arc", "--scenario", "set1"]])
def test_absurd_but_finite_plant_numbers_are_refused_where_read(tmp_path, src, old, new, key, cmd) -> None:
    f = edited(tmp_path, src, old, new)
    refused(cmd + ["--plant", f], f"key '{key}'", lines=2 if "poles" in key else 1)


def test_all_residues_zero_is_refused(tmp_path) -> None:
    text = PIVOT7.read_text()
    for k in ("1.0 }", "-0.30 }", "0.25 }", "-0.45 }", "0.30 }", "-0.15 }", "0.60 }"):
        text = text.replace(f"kappa = {k}", "kappa = 0.0 }", 1)
    f = tmp_path / "zero.toml"
    f.write_text(text)
    refused(["frf", "--plant", f], "residue is zero")


def test_a_perturbation_that_pushes_a_damping_to_one_is_refused_by_its_loader(tmp_path) -> None:
    f = tmp_path / "damp.toml"
    f.write_text('[[range]]\nwhat = "damping"\nsections = "modes"\nscale = [0.5, 30.0]\n')
    refused(["robust", "--controller", "arc", "--perturb", f, "--runs", "2"], "key 'range[0].scale'",
            "damping ratio")
    f.write_text('[[case]]\nname = "x"\nchange = [ { what = "damping", sections = [2], scale = 30.0 } ]\n')
    refused(["robust", "--controller", "arc", "--cases", f], "key 'case[0].change[0].scale'", "case 'x'")


def test_a_perturbation_selector_that_selects_nothing_is_refused(tmp_path) -> None:
    f = tmp_path / "none.toml"
    f.write_text('[[case]]\nname = "x"\nchange = [ { what = "freq", sections = { above_hz = 90000.0 }, scale = 0.9 } ]\n')
    refused(["robust", "--controller", "arc", "--cases", f], "selects no section")


def test_idcarc_k_huge_is_refused_by_the_gains_loader(tmp_path) -> None:
    from rt_controller.gains import GAINS_DIR

    f = edited(tmp_path, GAINS_DIR / "paper-printed.toml", "k = 1000.0 ", "k = 1e300 ")
    refused(["design", "--controller", "idcarc", "--gains", f], "key 'idcarc.k'")


def test_one_wrong_length_key_is_one_line(tmp_path) -> None:
    f = edited(tmp_path, DRIVE, "theta_min = [0.5e-3, 0.6e-2, 0.0,    -1.409]", "theta_min = [0.5e-3, 0.6e-2, 0.0]")
    refused(["frf", "--plant", f], "key 'design.theta_min'", "expected 4 numbers")


# ----------------------------------------------------------------------------- misleading answers
def test_a_seek_beyond_the_stroke_is_refused(tmp_path) -> None:
    f = edited(tmp_path, SCENARIO_DIR / "demo.toml", "tracks = 2600 ", "tracks = 1e12 ")
    refused(["simulate", "--controller", "arc", "--scenario", f], "key 'trajectory.tracks'")


def test_a_run_that_ends_before_its_seek_is_not_a_pass() -> None:
    rc, out, err, _ = cli(["simulate", "--controller", "arc", "--scenario", "demo", "--duration", "0.003", "--json"])
    doc = json.loads(out)
    assert rc == 4 and doc["verdict"] == "fail" and doc["reason"].startswith("not settled: no track-following"), doc


def test_a_force_step_after_the_run_is_refused(tmp_path) -> None:
    f = edited(tmp_path, SCENARIO_DIR / "large-disturbance.toml", "t_on_s = 0.010", "t_on_s = 0.5")
    refused(["simulate", "--controller", "arc", "--scenario", f], "key 'disturbance.force[0].t_on_s'", "run's end")


def test_replay_with_the_wrong_data_id_says_the_frames_fail_the_check(tmp_path) -> None:
    log = tmp_path / "x.log"
    _bus_log(log, data_id=7, n=30)
    refused(["replay", log, "--controller", "arc", "--scenario", "set1", "--data-id", "8"],
            "30 PositionSample frames", "none of which checks under the data ID 8")


def test_zenoh_config_from_the_environment_is_checked_before_the_run(tmp_path, monkeypatch) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'nonsense' }")
    monkeypatch.setenv("ZENOH_CONFIG", str(bad))
    refused(["run", "--controller", "arc", "--scenario", "set1", "--out", tmp_path / "r.rrd"], "zenoh config")


def test_a_recording_is_not_overwritten_without_a_word(tmp_path) -> None:
    old = tmp_path / "old.rrd"
    old.write_bytes(b"RRF2 a recording")
    refused(["run", "--controller", "arc", "--scenario", "set1", "--out", old], "exists", "--overwrite")
    refused(["record", "--out", old], "exists")
    assert old.read_bytes() == b"RRF2 a recording"


def test_robust_labels_c_u_as_a_ratio() -> None:
    from hdd_hil.cli import _INDEX_UNITS

    assert _INDEX_UNITS["c_u"] == (1.0, "")


def test_the_phase_margin_is_the_angle_from_minus_one_at_every_crossover() -> None:
    """A stable loop whose resonance crosses |L| = 1 near +1 (phase +4 deg): that crossing is
    176 deg from -1, so the PM is the real crossover's 35 deg (it was reported as -176 deg)."""
    from rt_controller.design import Loop

    class Synthetic(Loop):
        def __init__(self):
            self.dt, self.fs, self.sections = 1 / 20_000, 20_000.0, ()

        def grid(self, n=3000):
            return np.logspace(1, np.log10(9_000), n)

        def L(self, f):
            f = np.asarray(f, float)
            low = (300.0 / f) ** 1.5 * np.exp(-1j * np.radians(145.0))
            bump = 3.0 * np.exp(-((f - 5000.0) / 150.0) ** 2) * np.exp(1j * np.radians(4.0))
            return low + bump

        def closed_loop_poles(self):
            return np.array([0.5])

    m = Synthetic().margins()
    assert len(m.crossovers_hz) == 3
    assert m.phase_margin_deg == pytest.approx(35.0, abs=0.5) and m.phase_margin_hz == pytest.approx(300, rel=0.02)

    from hdd_hil.cli_design import margins_line

    class D:
        margins = m
    assert "PM 35.0 deg at 300 Hz (crossover 1 of 3; the angle from -1)" in margins_line(D)


def test_compare_help_has_a_description() -> None:
    rc, out, _, _ = cli(["compare", "--help"])
    assert rc == 0 and "comparison study on both plants" in out


def test_candump_lines_of_the_host_local_bus_parse(tmp_path) -> None:
    """What python -m can.logger writes for `-i hostlocal_multicast`: each frame's channel is
    one word, so cantools' candump reader parses every line (it could parse none)."""
    import can
    import cantools

    from bridge import codec
    from bridge.bus import HostLocalMulticastBus, free_run_port

    port = free_run_port()
    rx = HostLocalMulticastBus(channel="239.74.163.2", port=port)
    tx = HostLocalMulticastBus(channel="239.74.163.2", port=port)
    try:
        x = codec.ServoCodec()
        for k in range(5):
            tx.send(can.Message(arbitration_id=codec.ID_POSITION_SAMPLE, is_extended_id=False,
                                data=x.encode_position_sample(k, k * 1e-9)))
        got = [m for m in (rx.recv(2.0) for _ in range(5)) if m is not None]
    finally:
        rx.shutdown()
        tx.shutdown()
    assert len(got) == 5 and got[0].channel == f"udp_multicast:239.74.163.2:{port}"
    log = tmp_path / "x.log"
    with can.Logger(str(log)) as w:              # what python -m can.logger does with each frame
        for m in got:
            w(m)
    with open(log) as f:
        parsed = [p for p in cantools.logreader.Parser(f) if p is not None]
    assert len(parsed) == 5 and all(p.frame_id == codec.ID_POSITION_SAMPLE for p in parsed)


def test_a_bus_log_that_cannot_be_written_after_the_run_keeps_the_summary(tmp_path, monkeypatch) -> None:
    """The disk fills during the run: the summary is printed, then one line, exit 2 (the
    bus log was written after the run and its OSError was a traceback that lost the run)."""
    from hdd_hil import launcher

    real, calls = launcher.open_bus_log, []

    def full_disk(path, channel=None):
        calls.append(path)
        w = real(path, channel=channel)
        if len(calls) > 1:                       # the second open: the log of the run, after it
            w.on_message_received = lambda m: (_ for _ in ()).throw(OSError(28, "No space left on device"))
        return w
    monkeypatch.setattr(launcher, "open_bus_log", full_disk)
    rc, out, err, _ = cli(["run", "--controller", "arc", "--scenario", "set1", "--mode", "lockstep", "--duration",
                           "0.02", "--bus", own_bus(), "--bus-log", tmp_path / "b.log", "--json"], limit_s=180)
    doc = json.loads(out)
    assert rc == 2 and doc["verdict"] in ("pass", "fail") and doc["details"]["bus_log"]["error"], (rc, err)
    lines = [ln for ln in err.splitlines() if ln.startswith("hdd-hil")]
    assert lines == [f"hdd-hil: error: --bus-log {tmp_path / 'b.log'}: cannot write: No space left on device"], err


# ----------------------------------------------------------------------------- hangs
def test_a_fifo_is_refused_without_reading_it(tmp_path) -> None:
    fifo = tmp_path / "p.toml"
    os.mkfifo(fifo)
    refused(["frf", "--plant", fifo], "FIFO")
    refused(["simulate", "--controller", "arc", "--scenario", fifo], "FIFO")


def test_a_bounded_wait_says_what_it_waited_for() -> None:
    code = ("import time\nfrom hdd_core.waits import bounded\n"
            "with bounded('rerun server on 127.0.0.1', 0.5):\n    time.sleep(60)\n")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert time.monotonic() - t0 < 30
    assert r.returncode == 3 and r.stderr.strip() == "hdd-hil: error: rerun server on 127.0.0.1: no answer within 0.5 s"


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A short lockstep run recorded (the CLI, as a user runs it)."""
    rrd = tmp_path_factory.mktemp("edges_rrd") / "run.rrd"
    r = subprocess.run(HDD_HIL + ["run", "--controller", "idcarc", "--scenario", "set1", "--mode", "lockstep",
                                  "--duration", "0.05", "--bus", own_bus(), "--out", str(rrd),
                                  "--zenoh-port", str(free_port(socket.SOCK_STREAM)),
                                  "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return rrd


def test_review_under_a_4_gb_address_space_limit(recording) -> None:
    """It hung silently (rerun's in-process server started no thread): now it reads."""
    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))
    t0 = time.monotonic()
    r = subprocess.run(HDD_HIL + ["review", str(recording), "--json"], capture_output=True, text=True, timeout=300,
                       preexec_fn=limit)
    assert time.monotonic() - t0 < 200
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["verdict"] == "pass"


def test_a_recording_cut_short_is_incomplete_not_failed(recording, tmp_path) -> None:
    half = tmp_path / "half.rrd"
    raw = recording.read_bytes()
    # half of it: the samples fill the first ~70 % of a short run's file (the derived data and
    # the recorder's report follow), so a cut at two thirds sometimes lost no sample at all
    half.write_bytes(raw[: len(raw) // 2])
    rc, out, err, _ = cli(["review", half, "--json"], limit_s=120)
    doc = json.loads(out)
    assert rc == 3 and doc["verdict"] == "incomplete" and doc["truncated"], (rc, doc.get("reason"), err)
    assert doc["reason"].startswith("truncated") and any(g["source"] == "truncated" for g in doc["gaps"])


@pytest.mark.parametrize("what", ["dir", "fifo", "/dev/zero", "empty", "binary", "missing"])
def test_review_and_replay_of_the_wrong_kind_of_file(tmp_path, what) -> None:
    for suffix in (".rrd", ".log", ".blf"):
        f = tmp_path / f"{what}{suffix}"
        if what == "dir":
            f.mkdir()
        elif what == "fifo":
            os.mkfifo(f)
        elif what in ("empty", "binary"):
            f.write_bytes(b"" if what == "empty" else bytes(range(256)) * 8)
        if what.startswith("/"):
            f = Path(what)
        refused(["review", f] if suffix == ".rrd" else ["replay", f, "--controller", "arc", "--scenario", "set1"])


@pytest.mark.parametrize("opts, says", [
    (["--rig", "a/b"], "no rig 'a/b'"), (["--rig", "nope"], "no rig 'nope'"), (["--vs", "/dev/zero"], "character device"),
    (["--out-dir", "/proc/x"], "not writable"),
])
def test_review_options(recording, opts, says) -> None:
    refused(["review", recording] + opts, says)


# ----------------------------------------------------------------------------- another user, another place
@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("setpriv"), reason="needs root and setpriv to be another user")
def test_another_user_of_a_read_only_checkout_runs_a_plant(tmp_path) -> None:
    """nobody, no home: numba can write neither the checkout's __pycache__ nor ~/.cache; the
    kernels' cache goes to $TMPDIR/hdd-hil-numba-<uid> (it died in `cannot cache function`)."""
    import stat
    import tempfile

    from conftest import SYSTEM_TMP

    # the checkout itself must be reachable by another user (a clone inside `mktemp -d`, mode
    # 700, is not: then nobody cannot even start its python, whatever the project does)
    exe = Path(HDD_HIL[0])
    closed = [d for d in [exe.parent, *exe.parent.parents] if not d.stat().st_mode & stat.S_IXOTH]
    if closed:
        pytest.skip(f"the checkout is not reachable by another user: {closed[-1]} is mode "
                    f"{closed[-1].stat().st_mode & 0o777:o} (clone it where other users can read)")
    tmp = Path(tempfile.mkdtemp(prefix="hdd-hil-nobody-", dir=SYSTEM_TMP))   # pytest's own are root's alone
    try:
        tmp.chmod(0o777)
        env = {"PATH": "/usr/bin:/bin", "HOME": "/nonexistent", "TMPDIR": str(tmp), "LANG": "C.UTF-8"}
        r = subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"] + HDD_HIL
                           + ["simulate", "--controller", "arc", "--scenario", "set1", "--duration", "0.005", "--json"],
                           capture_output=True, text=True, timeout=600, env=env)
        assert r.returncode in (0, 4) and "Traceback" not in r.stderr, r.stderr[-3000:]
        cache = tmp / "hdd-hil-numba-65534"
        assert cache.is_dir() and (cache.stat().st_mode & 0o777) == 0o700
        assert list(cache.rglob("*.nbi")), list(cache.rglob("*"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def test_no_writable_numba_cache_says_which_directory(monkeypatch) -> None:
    from hdd_core import jit

    monkeypatch.setattr(jit, "fallback_cache_dir", lambda: "/proc/hdd-hil-numba-test")
    with pytest.raises(UserError, match=r"/proc/hdd-hil-numba-test .*NUMBA_CACHE_DIR"):
        jit._use_fallback(str(PLANT_DIR.parent / "kernel.py"))


# ----------------------------------------------------------------------------- interrupted recordings
def _ctrl_c_run(tmp_path: Path, settle_s: float):
    rrd = tmp_path / f"ctrl-c-{settle_s:g}.rrd"
    p = subprocess.Popen(HDD_HIL + ["run", "--controller", "idcarc", "--scenario", "timing", "--duration", "60",
                                    "--out", str(rrd), "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 120
    line = ""
    while "recorder ready" not in line and time.monotonic() < deadline:      # then the nodes start
        line = p.stderr.readline()
        assert line or p.poll() is None, p.communicate()
    time.sleep(settle_s)
    os.killpg(p.pid, signal.SIGINT)              # as a terminal's Ctrl-C: the launcher, nodes, sidecars, recorder
    out, err = p.communicate(timeout=120)
    return p.returncode, json.loads(out), err, rrd


def test_ctrl_c_to_the_process_group_keeps_every_recorded_sample(tmp_path) -> None:
    for settle in (6.0, 15.0):
        rc, doc, err, rrd = _ctrl_c_run(tmp_path, settle)
        if "before the start" not in doc["outcome"]["reason"] and doc["timing"]["samples"] > 0:
            break                                # a loaded machine: the nodes were still warming up
    assert rc == 3 and doc["outcome"]["status"] == "interrupted" and "SIGINT" in doc["outcome"]["reason"], doc["outcome"]
    tm = doc["telemetry"]
    assert tm["complete"] is True and tm["gaps"] == 0, (tm["complete"], tm["gaps"], tm["recorder"], tm["streams"])
    for key, st in tm["streams"].items():
        assert st["received_samples"] == st["expected_samples"] > 0, (key, st)
    from telemetry.review import load_recording

    rd = load_recording(rrd)["rig0"]
    n = doc["timing"]["samples"]
    assert len(rd.streams[("plant", "plant")].k) == n


# ----------------------------------------------------------------------------- leftovers
def test_recorder_process_removes_its_temporary_directory(tmp_path) -> None:
    from telemetry.recorder import RecorderProcess
    rp = RecorderProcess(str(tmp_path / "r.rrd"), timeout_s=0.5,
                         zenoh_args=["--zenoh-port", str(free_port(socket.SOCK_STREAM))],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    tmp = Path(rp._tmp)
    assert tmp.is_dir()
    rp.wait_ready(60)
    rp.wait(60)
    assert rp.report() is not None and not tmp.exists()


def test_a_local_dask_cluster_leaves_no_scratch_space(tmp_path) -> None:
    pytest.importorskip("distributed")
    import tempfile

    from hdd_hil.dask_sweep import local_cluster

    before = set(os.listdir(tempfile.gettempdir()))
    with local_cluster(1) as c:
        scratch = Path(c.workers[next(iter(c.workers))].local_directory).parent
        assert scratch.exists()
    assert not scratch.exists() and set(os.listdir(tempfile.gettempdir())) <= before


def test_nothing_left_in_the_temporary_directory(session_tmp) -> None:
    """Run last (tests/conftest.py): whatever the suite's code left in its TMPDIR."""
    time.sleep(0.5)                              # the last children's own clean-up
    left = sorted(os.listdir(session_tmp))
    assert not left, f"left in the temporary directory {session_tmp}: {left}"
