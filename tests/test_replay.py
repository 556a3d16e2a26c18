"""hdd-hil replay: a bus log's position stream fed to a controller offline."""
from __future__ import annotations

import json
import socket

import can
import pytest

from bridge import codec
from bridge.buslog import open_bus_log
from hdd_hil import cli
from hdd_core.errors import UserError
from hdd_hil.launcher import RunRequest, run
from hdd_hil.replay import read_servo_stream, replay

C = codec.ServoCodec()    # the default data ID


def _bus() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"udp_multicast:239.74.163.2:{s.getsockname()[1]}"


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "set1.blf"
    res = run(RunRequest(controller="idcarc", scenario="set1", mode="lockstep", bus=_bus(), bus_log=str(path)))
    return path, res


def test_replay_reproduces_the_logged_commands(run_log) -> None:
    path, res = run_log
    doc = replay(path, controller="idcarc", scenario="set1")
    n = res.summary["timing"]["samples"]
    assert doc["samples"] == n and doc["gaps"] == 0
    assert doc["compared"] == n and doc["equal"] == n
    assert doc["max_abs_diff_a"] == 0.0 and doc["first_mismatch_k"] is None
    assert doc["clamps"] == res.controller_meta["clamps"]


def test_replay_of_another_controller_differs(run_log) -> None:
    path, _ = run_log
    doc = replay(path, controller="arc", scenario="set1")
    assert doc["compared"] == doc["samples"]
    assert doc["equal"] < doc["compared"] and doc["max_abs_diff_a"] > 0
    assert doc["first_mismatch_k"] is not None


def test_replay_cli_json(run_log, capsys) -> None:
    path, _ = run_log
    assert cli.main(["replay", str(path), "--controller", "idcarc", "--scenario", "set1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["equal"] == doc["compared"] > 0


def test_replay_handles_wrap_stale_and_junk(tmp_path) -> None:
    """A hand-made log: sequence numbers wrapping at 2**16, a duplicate, junk frames."""
    path = tmp_path / "hand.log"
    ks = list(range(65530, 65540))
    with open_bus_log(path) as w:
        t = 1000.0
        for k in ks:
            w(can.Message(timestamp=t, arbitration_id=codec.ID_POSITION_SAMPLE,
                          data=C.encode_position_sample(k, 1e-9 * (k - 65530)), is_extended_id=False))
            w(can.Message(timestamp=t + 1e-5, arbitration_id=codec.ID_CURRENT_COMMAND,
                          data=C.encode_current_command(k, 1e-3), is_extended_id=False))
            t += 5e-5
        w(can.Message(timestamp=t, arbitration_id=codec.ID_POSITION_SAMPLE,          # duplicate: stale
                      data=C.encode_position_sample(ks[-1], 0.0), is_extended_id=False))
        w(can.Message(timestamp=t, arbitration_id=0x555, data=bytes(8), is_extended_id=False))
        w(can.Message(timestamp=t, arbitration_id=codec.ID_POSITION_SAMPLE, data=bytes(3), is_extended_id=False))
    s = read_servo_stream(path, codec.DEFAULT_DATA_ID)
    assert list(s["k"]) == ks                        # k = the first seq, then unwrapped across 2**16
    assert s["stale"] == 1 and s["bad"] == 1 and s["other"] == 1
    assert sorted(s["commands"]) == ks


def test_replay_refuses_a_log_without_positions(tmp_path) -> None:
    path = tmp_path / "empty.log"
    with open_bus_log(path) as w:
        w(can.Message(timestamp=1.0, arbitration_id=0x123, data=bytes(8), is_extended_id=False))
    with pytest.raises(UserError, match="no PositionSample"):
        replay(path, controller="idcarc", scenario="set1")
