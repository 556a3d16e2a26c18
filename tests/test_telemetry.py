"""telemetry: layout, publisher blocks, zenoh session rules, CLI errors (in-process, quick)."""
from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from hdd_core.errors import UserError
from telemetry import Publisher, layout
from telemetry import zenoh_session as zs


# ------------------------------------------------------------------ layout
def test_header_is_72_bytes_and_payload_aligned():
    assert layout.HEADER_SIZE == 72
    assert layout.HEADER_SIZE % 8 == 0


def test_pack_unpack_round_trip_is_exact():
    data = np.random.default_rng(1).normal(size=(37, 8))
    msg = layout.pack(layout.KIND_DATA, "rig0", "plant", 1, 8, 41, 12345, 5e-5, data)
    h, x = layout.unpack(msg)
    assert (h.kind, h.rig, h.node, h.group_id, h.n_channels, h.seq, h.first, h.period, h.n_samples) == \
        (layout.KIND_DATA, "rig0", "plant", 1, 8, 41, 12345, 5e-5, 37)
    assert np.array_equal(x, data)
    assert msg[:4] == b"HDDT" and msg[4] == layout.VERSION
    # documented offsets
    assert struct.unpack_from("<I", msg, 44)[0] == 41
    assert struct.unpack_from("<q", msg, 48)[0] == 12345
    assert struct.unpack_from("<d", msg, 72 + 8 * 8)[0] == data[1, 0]     # sample-major


def test_unpack_rejects_bad_messages():
    good = layout.pack(layout.KIND_DATA, "r", "n", 1, 2, 0, 0, 1e-4, np.zeros((3, 2)))
    with pytest.raises(layout.LayoutError):
        layout.unpack(b"XXXX" + good[4:])
    with pytest.raises(layout.LayoutError):
        layout.unpack(good[:4] + bytes([99]) + good[5:])
    with pytest.raises(layout.LayoutError):
        layout.unpack(good[:-8])
    with pytest.raises(layout.LayoutError):
        layout.unpack(good[:10])


def test_key_expressions():
    assert layout.key_expr("rig0", "plant", "plant") == "hdd/rig0/plant/plant"
    assert layout.rig_selector() == "hdd/**"
    assert layout.rig_selector("rigB") == "hdd/rigB/**"
    for bad in ("", "a/b", "x" * 17, "sp ace", "*"):
        with pytest.raises(ValueError):
            layout.key_expr(bad, "plant", "plant")


# ------------------------------------------------------------------ publisher
class _FakeZPub:
    def __init__(self, key, sink):
        self.key, self.sink = key, sink

        class _M:
            matching = True
        self.matching_status = _M()

    def put(self, payload):
        self.sink.append((self.key, bytes(payload)))

    def undeclare(self):
        pass


class _FakeSession:
    def __init__(self):
        self.sent = []

    def declare_publisher(self, key, **kw):
        return _FakeZPub(key, self.sent)

    def put(self, key, payload, **kw):          # START / END go out with congestion control BLOCK
        self.sent.append((key, bytes(payload)))


def _decode(sent):
    out = []
    for key, msg in sent:
        h, body = layout.unpack(msg)
        out.append((key, h, body))
    return out


def test_publisher_blocks_seq_and_tail():
    s = _FakeSession()
    pub = Publisher(s, "rig0", "controller", {"controller": None}, block=10, period=5e-5, meta={"controller": "arc"})
    rec = pub.writer("controller").record
    rows = np.arange(25 * 8, dtype=float).reshape(25, 8)
    for k in range(25):
        rec(k, *rows[k])
    assert pub.writer("controller").blocks == 2              # two full blocks sent, 5 samples pending
    pub.close()
    msgs = _decode(s.sent)
    kinds = [h.kind for _, h, _ in msgs]
    assert kinds == [layout.KIND_START, layout.KIND_DATA, layout.KIND_DATA, layout.KIND_DATA, layout.KIND_END]
    data = [(h, x) for _, h, x in msgs if h.kind == layout.KIND_DATA]
    assert [h.seq for h, _ in data] == [0, 1, 2]
    assert [h.first for h, _ in data] == [0, 10, 20]
    assert [h.n_samples for h, _ in data] == [10, 10, 5]
    assert np.array_equal(np.concatenate([x for _, x in data]), rows)
    start = msgs[0][2]
    assert start["channels"] == list(layout.channels_of("controller"))
    assert start["meta"]["controller"] == "arc"
    _, h_end, end = msgs[-1]
    assert end["samples"] == 25 and h_end.seq == 3 and h_end.first == 25
    assert all(k == "hdd/rig0/controller/controller" for k, _, _ in msgs)


def test_publisher_index_jump_starts_new_block():
    s = _FakeSession()
    pub = Publisher(s, "r", "plant", {"timing": None}, block=100, period=1e-4)
    rec = pub.writer("timing").record
    for k in list(range(0, 7)) + list(range(50, 53)):
        rec(k, 0.0, 1.0, 2.0, float(k), 0.0)
    pub.close()
    data = [h for _, h, _ in _decode(s.sent) if h.kind == layout.KIND_DATA]
    assert [(h.first, h.n_samples, h.seq) for h in data] == [(0, 7, 0), (50, 3, 1)]


def test_publisher_drop_and_record_array():
    s = _FakeSession()
    pub = Publisher(s, "r", "plant", {"plant": None}, block=16, period=1e-4)
    w = pub.writer("plant")
    a = np.random.default_rng(2).normal(size=(100, len(layout.channels_of("plant"))))
    w.record_array(0, a[:40])
    w.drop_next_blocks(1)
    w.record_array(40, a[40:])
    pub.close()
    msgs = _decode(s.sent)
    data = [(h, x) for _, h, x in msgs if h.kind == layout.KIND_DATA]
    seqs = [h.seq for h, _ in data]
    assert seqs == [0, 1, 3, 4, 5, 6]                         # block 2 (samples 32..47) built, not sent
    got = np.concatenate([x for _, x in data])
    assert np.array_equal(got, np.concatenate([a[:32], a[48:]]))
    assert msgs[-1][2]["samples"] == 100 and msgs[-1][1].seq == 7


def test_publisher_cost_is_accounted_and_small_without_network():
    pub = Publisher(None, "r", "controller", {"controller": None}, block=100, period=5e-5)
    rec = pub.writer("controller").record
    n = 20000
    for k in range(n):
        rec(k, 0.1, 1.0, 2.0, 3.0, 4.0, 0.5, 1e-9, 3.0)
    st = pub.stats()
    assert st["samples"] == n and st["blocks"] == n // 100
    assert st["cost_ns"] > 0
    # generous bound for a noisy shared VM; the benchmark reports the real figure
    assert st["ns_per_sample"] < 20_000
    assert "per sample" in pub.summary_line()


def test_publisher_rejects_unknown_group_without_channels():
    with pytest.raises(ValueError):
        Publisher(None, "r", "n", {"nonstandard": None}, period=1e-4)
    pub = Publisher(None, "r", "n", {"extra": ["a", "b"]}, period=1e-4)
    assert pub.writer("extra").group_id >= 0x100


# ------------------------------------------------------------------ zenoh rules
def _cfg(c, key):
    return json.loads(c.get_json(key))


@pytest.mark.parametrize("mode,role", [("peer", "node"), ("peer", "hub"), ("router", "hub"), ("client", "node")])
def test_config_never_scouts_by_multicast_and_stays_on_loopback(mode, role):
    c = zs.make_config(mode=mode, role=role)
    assert _cfg(c, "scouting/multicast/enabled") is False
    assert _cfg(c, "mode") == mode
    for ep in _cfg(c, "listen/endpoints") + _cfg(c, "connect/endpoints"):
        assert ep.startswith("tcp/127.0.0.1:"), ep


def test_default_topology_hub_and_node():
    hub, node = zs.make_config(role="hub"), zs.make_config(role="node")
    assert _cfg(hub, "listen/endpoints") == [f"tcp/127.0.0.1:{zs.DEFAULT_PORT}"]
    assert _cfg(hub, "connect/endpoints") == []
    assert _cfg(node, "connect/endpoints") == [f"tcp/127.0.0.1:{zs.DEFAULT_PORT}"]
    assert _cfg(node, "listen/endpoints") == ["tcp/127.0.0.1:0"]


@pytest.mark.parametrize("ep", ["tcp/192.168.1.5:7447", "tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/10.1.2.3:1",
                                "udp/224.0.0.224:7446", "tcp/example.com:7447", "quic/8.8.8.8:7447"])
def test_non_loopback_endpoints_are_refused_unless_allowed(ep):
    with pytest.raises(UserError, match="not on loopback"):
        zs.make_config(connect=[ep])
    with pytest.raises(UserError, match="not on loopback"):
        zs.make_config(listen=[ep])
    c = zs.make_config(connect=[ep], allow_remote=True)          # explicit request
    assert _cfg(c, "connect/endpoints") == [ep]
    assert _cfg(c, "scouting/multicast/enabled") is False


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447", "tcp/127.3.4.5:9",
                                "unixsock-stream//tmp/z.sock"])
def test_loopback_endpoints_are_accepted(ep):
    assert _cfg(zs.make_config(connect=[ep]), "connect/endpoints") == [ep]


def test_cli_options_allow_remote_only_when_named():
    import argparse
    ap = argparse.ArgumentParser()
    zs.add_cli_options(ap)
    assert zs.session_kwargs_from_args(ap.parse_args([]))["allow_remote"] is False
    kw = zs.session_kwargs_from_args(ap.parse_args(["--zenoh-connect", "tcp/192.0.2.1:7447"]), role="hub")
    assert kw["allow_remote"] is True and kw["listen"] == [] and kw["connect"] == ["tcp/192.0.2.1:7447"]
    with pytest.raises(UserError):
        zs.make_config(connect=["bogus"])


def _udp_ports_of_this_process() -> set[int]:
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            t = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if t.startswith("socket:["):
            inodes.add(t[8:-1])
    ports = set()
    for f in ("/proc/self/net/udp", "/proc/self/net/udp6"):
        try:
            lines = open(f).read().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            parts = ln.split()
            if parts[9] in inodes:
                ports.add(int(parts[1].split(":")[1], 16))
    return ports


def test_open_sessions_talk_over_loopback_without_any_udp_socket():
    port = 17000 + os.getpid() % 20000
    hub = zs.open_session(role="hub", port=port)
    node = zs.open_session(role="node", port=port)
    try:
        got = []
        sub = hub.declare_subscriber("hdd/**", lambda s: got.append(bytes(s.payload.to_bytes())))
        p = node.declare_publisher("hdd/r/n/g")
        t0 = time.monotonic()
        while not p.matching_status.matching and time.monotonic() - t0 < 5:
            time.sleep(0.01)
        p.put(b"hello")
        t0 = time.monotonic()
        while not got and time.monotonic() - t0 < 5:
            time.sleep(0.01)
        assert got == [b"hello"]
        # multicast scouting would hold a UDP socket (port 7446); we hold none at all
        assert _udp_ports_of_this_process() == set()
        links = [str(l) for l in hub.info.links()]
        assert links and all("127.0.0.1" in l for l in links)
        sub.undeclare()
    finally:
        node.close()
        hub.close()


def test_hub_port_taken_is_a_user_error():
    port = 17000 + (os.getpid() + 7) % 20000
    hub = zs.open_session(role="hub", port=port)
    try:
        with pytest.raises(UserError, match="cannot open"):
            zs.open_session(role="hub", port=port)
    finally:
        hub.close()


# ------------------------------------------------------------------ CLI user errors
def _cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "hdd_hil.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_record_without_output_is_one_line_error():
    r = _cli("record")
    assert r.returncode == 2
    assert r.stderr.strip().startswith("hdd-hil: error:") and len(r.stderr.strip().splitlines()) == 1


def test_record_rejects_a_bad_rig_name(tmp_path):
    r = _cli("record", "--out", str(tmp_path / "x.rrd"), "--rig", "a/b")
    assert r.returncode == 2 and "rig" in r.stderr


def test_review_missing_file_is_one_line_error(tmp_path):
    r = _cli("review", str(tmp_path / "nope.rrd"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no such recording" in r.stderr


def test_analytics_config_written_and_env_points_at_it(tmp_path, monkeypatch):
    from telemetry import viewer
    monkeypatch.setenv("HDD_HIL_RERUN_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("FORCE_RERUN_ANALYTICS", "1")
    env = viewer.rerun_env()
    assert "FORCE_RERUN_ANALYTICS" not in env
    assert env["XDG_CONFIG_HOME"] == str(tmp_path / "home" / "config")
    cfg = json.loads((tmp_path / "home" / "config" / "rerun" / "analytics.json").read_text())
    assert cfg["analytics_enabled"] is False
    assert viewer.analytics_state(env)["analytics_enabled"] is False
    # what the rerun binary itself reads with that environment
    out = subprocess.run([viewer.rerun_executable(), "analytics", "config"], env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and json.loads(out.stdout)["analytics_enabled"] is False


# ------------------------------------------------------------------ runner hooks
def test_runner_hooks_publish_the_node_records():
    emulator = pytest.importorskip("rt_plant.emulator")
    node = pytest.importorskip("rt_controller.node")
    from rt_controller.simulate import quantize_position_array
    from telemetry.hooks import controller_hook_factory, plant_hook_factory
    from telemetry.synthetic import simulate

    scn, sim, _ = simulate("runout", "idcarc", duration_s=0.02)
    n = sim.n_valid
    pr = emulator.PlantRecords(n)
    pr.y[:], pr.y_m_raw[:], pr.rro[:], pr.nrro[:], pr.f_d[:] = sim.y, sim.y_m, sim.rro, sim.nrro, sim.f_d
    pr.y_d[:], pr.target[:], pr.u[:] = sim.y_d, sim.target, sim.u
    pr.grid_ns[:] = np.arange(n) * 50_000
    pr.tick_ns[:] = pr.grid_ns + 3_000
    pr.arrival_ns[:] = pr.tick_ns + 40_000
    pr.done_ns[:] = pr.tick_ns + 5_000
    pr.miss[[10, 11, 200]] = 1
    cr = node.ControllerRecords(n)
    cr.u[:], cr.p[:], cr.y_m[:], cr.mode[:] = sim.u, sim.p, sim.y_m, sim.mode.astype(np.int64)
    for i in range(4):
        getattr(cr, f"theta{i}")[:] = sim.theta[:, i]
    cr.rx_ns[:] = np.arange(n) * 50_000
    cr.enc_ns[:] = cr.rx_ns + 20_000
    s = _FakeSession()
    hp = plant_hook_factory(rig="rig0", scenario=scn, session=s, block=64, wait_s=0)(pr, {})
    hc = controller_hook_factory(rig="rig0", scenario=scn, session=s, block=64, wait_s=0)(cr, {"controller": "IDCARC",
                                                                                               "clamps": 3})
    for k in range(n):
        hp(k)
        hc(k)
    hp.close()
    hc.close()
    got = {}
    ends = {}
    for key, h, body in _decode(s.sent):
        if h.kind == layout.KIND_DATA:
            got.setdefault(key, []).append(body)
        elif h.kind == layout.KIND_END:
            ends[key] = body
    P = np.concatenate(got["hdd/rig0/plant/plant"])
    assert P.shape == (n, len(layout.channels_of("plant")))
    assert np.array_equal(P[:, 1], quantize_position_array(sim.y_m))
    assert np.array_equal(P[:, 2], sim.target - quantize_position_array(sim.y_m))
    assert np.array_equal(P[:, 8], sim.u)
    T = np.concatenate(got["hdd/rig0/plant/timing"])
    assert np.allclose(T[:, 0], 3e-6) and np.allclose(T[:, 1], 40e-6) and np.allclose(T[:, 2], 5e-6)
    assert T[9, 3] == 0 and T[11, 3] == 2 and T[-1, 3] == 3
    C = np.concatenate(got["hdd/rig0/controller/controller"])
    assert np.array_equal(C[:, 0], sim.u) and np.array_equal(C[:, 3], sim.theta[:, 2])
    assert np.allclose(C[:, 6], sim.y_m - sim.y_d, atol=1e-18)
    assert ends["hdd/rig0/controller/controller"]["meta"]["clamps"] == 3
    assert ends["hdd/rig0/plant/plant"]["samples"] == n
    assert ends["hdd/rig0/controller/controller"]["meta"]["controller"] == "IDCARC"


def test_review_reloads_the_files_the_run_loaded(tmp_path):
    """A run with --plant FILE and a scenario given as a path: the recording's metadata
    carries both files, and the review reloads them, not the shipped scenario's plant."""
    import shutil
    from pathlib import Path

    from telemetry import hooks, review

    scn_file = tmp_path / "mine.toml"
    shutil.copy("hdd_scenario/scenarios/set1.toml", scn_file)
    meta = {"scenario": "set1", "rate_hz": 20_000.0, "duration_s": 0.01,
            **hooks.sources(str(scn_file), "rt_plant/plants/modal_example.toml")}
    assert Path(meta["scenario_source"]).is_absolute() and meta["scenario_source"] == str(scn_file.resolve())
    scn, why = review._scenario(meta)
    assert why is None
    from hdd_scenario.scenario import load_scenario
    want = load_scenario(str(scn_file), plant="rt_plant/plants/modal_example.toml")
    assert scn.plant.name == want.plant.name != load_scenario("set1").plant.name
    assert scn.plant.blocks == want.plant.blocks
    # the plant file gone: a reason, not a silently different plant
    meta["plant_source"] = str(tmp_path / "gone.toml")
    scn, why = review._scenario(meta)
    assert scn is None and "gone.toml" in why


def test_demo_takes_the_run_telemetry_options():
    r = _cli("demo", "--help")
    assert r.returncode == 0 and "--out FILE.rrd" in r.stdout and "--serve" in r.stdout
    # checked before any work (no plant report first)
    r = _cli("demo", "--web-port", "8000")
    assert r.returncode == 2 and r.stderr.startswith("hdd-hil: error:") and "--web-port" in r.stderr
    assert r.stderr.count("\n") == 1 and r.stdout == ""


def test_node_refuses_telemetry_and_a_publisher_together():
    for mod in ("rt_plant", "rt_controller"):
        r = subprocess.run([sys.executable, "-m", mod, "--scenario", "timing", "--telemetry",
                            "--publisher", "telemetry.hooks:node_factory"], capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 2 and r.stderr.strip().endswith("--telemetry and --publisher: choose one"), r.stderr


def test_every_telemetry_payload_carries_the_encoding():
    """Blocks, START/END and events say what they are: application/octet-stream with the
    telemetry format's schema (telemetry.layout.ENCODING), declared on the publishers."""
    port = 17000 + (os.getpid() + 7919) % 20000
    hub = zs.open_session(role="hub", port=port)
    node = zs.open_session(role="node", port=port)
    try:
        got = []
        sub = hub.declare_subscriber("hdd/**", lambda s: got.append((str(s.key_expr), str(s.encoding))))
        pub = Publisher(node, "enc", "controller", {"controller": None}, block=4, period=5e-5, wait_s=5.0)
        rec = pub.writer("controller").record
        for k in range(8):
            rec(k, *([float(k)] * 8))
        pub.event(3, "hello")
        pub.close()
        t0 = time.monotonic()
        while len(got) < 5 and time.monotonic() - t0 < 5:
            time.sleep(0.01)
        kinds = {key.rsplit("/", 1)[1] for key, _ in got}
        assert {"controller", "events"} <= kinds and len(got) >= 5, got
        assert {enc for _, enc in got} == {layout.ENCODING}, got
        assert layout.ENCODING == "application/octet-stream;hdd-hil/telemetry-v1"
        sub.undeclare()
    finally:
        node.close()
        hub.close()


def test_a_zenoh_config_file_is_honoured_but_scouting_stays_off(tmp_path, monkeypatch):
    """--zenoh-config FILE (or $ZENOH_CONFIG): the session starts from the file; its
    endpoints count as named (a node's listener stays its own); multicast scouting, shared
    memory and the admin space stay off whatever the file says."""
    f = tmp_path / "zenoh.json5"
    f.write_text('{ queries_default_timeout: 12345, scouting: { multicast: { enabled: true } },\n'
                 '  connect: { endpoints: ["tcp/192.0.2.7:7447"] }, listen: { endpoints: ["tcp/127.0.0.1:7999"] } }\n')
    monkeypatch.delenv(zs.CONFIG_ENV, raising=False)
    for how in ("option", "env"):
        if how == "env":
            monkeypatch.setenv(zs.CONFIG_ENV, str(f))
        node = zs.make_config(role="node", config_file=str(f) if how == "option" else None)
        assert json.loads(node.get_json("queries_default_timeout")) == 12345
        assert json.loads(node.get_json("scouting/multicast/enabled")) is False
        assert json.loads(node.get_json("transport/shared_memory/enabled")) is False
        assert json.loads(node.get_json("connect/endpoints")) == ["tcp/192.0.2.7:7447"]   # named in the file
        assert json.loads(node.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]       # a node's own
        hub = zs.make_config(role="hub", config_file=str(f) if how == "option" else None)
        assert json.loads(hub.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    # the command line's endpoints win over the file's
    both = zs.make_config(role="node", connect=["tcp/127.0.0.1:7450"], config_file=str(f))
    assert json.loads(both.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7450"]
    monkeypatch.delenv(zs.CONFIG_ENV)
    plain = zs.make_config(role="node")
    assert json.loads(plain.get_json("connect/endpoints")) == [f"tcp/127.0.0.1:{zs.DEFAULT_PORT}"]
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    for p in (bad, tmp_path / "missing.json5"):
        with pytest.raises(UserError) as ei:
            zs.make_config(role="node", config_file=str(p))
        assert str(p) in str(ei.value) and "\n" not in str(ei.value)


def test_run_checks_its_zenoh_config_before_starting(tmp_path, capsys):
    from hdd_hil import cli

    status = cli.main(["run", "--controller", "idcarc", "--scenario", "set1", "--telemetry",
                       "--zenoh-config", str(tmp_path / "missing.json5")])
    err = capsys.readouterr().err
    assert status == 2 and "missing.json5" in err and len(err.strip().splitlines()) == 1, err
