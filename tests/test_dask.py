"""The robust sweep in batches, in one process and on a Dask LocalCluster (issue 15).

* the per-run table does not depend on how the runs were split: batches of 1, 7 or all
  runs in one process, and batches of 5 on a LocalCluster of 2 worker processes, give
  every column bit for bit (NaN where NaN);
* a row's plant and seed rebuild the run: ``run_closed_loop`` of that plant as floats (the
  ``simulate`` path) gives the row's indices to 1e-9;
* a worker killed (SIGKILL) while it runs a batch: its batch runs again elsewhere, every run
  is reported once, the table is still the local one bit for bit, the report says so;
* the scheduler, the nannies and the workers listen on 127.0.0.1 only, and open no UDP
  socket (no multicast);
* the command: ``robust --dask local:2 --out FILE.parquet --json`` is the local JSON, the
  Parquet file is the table the summary was computed from; bad ``--dask`` / ``--out``: one
  line, exit 2.
"""
from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest

distributed = pytest.importorskip("distributed", reason="the dask extra is not installed (the lock has it)")

from hdd_hil import cli                                                    # noqa: E402
from hdd_hil.dask_sweep import local_cluster, sweep_dask                    # noqa: E402
from hdd_hil.sweep import Sweep, sweep_local, write_parquet                 # noqa: E402
from rt_controller.gains import controller_setup                           # noqa: E402
from rt_controller.robust import load_perturbation, row_params             # noqa: E402
from rt_controller.scenario import load_scenario                           # noqa: E402
from rt_controller.simulate import run_closed_loop, summarize              # noqa: E402


def same_tables(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if a[k].dtype == object:
            assert list(a[k]) == list(b[k]), k
        else:
            assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k


@pytest.fixture(scope="module", autouse=True)
def environment_kept():
    """A nanny sets its workers' pre-spawn variables (MALLOC_TRIM_THRESHOLD_, OMP_NUM_THREADS,
    PYTHONHASHSEED, ...) in the process that runs it: put this process's back for the tests
    after these, whose nodes inherit it."""
    saved = dict(os.environ)
    yield
    os.environ.clear()
    os.environ.update(saved)


@pytest.fixture(scope="module")
def cluster():
    with local_cluster(2) as c, distributed.Client(c) as client:
        yield c, client


@pytest.fixture(scope="module")
def sweep():
    scn = load_scenario("set2", duration_s=0.01)
    return Sweep(scn, "idcarc", controller_setup("idcarc", scn, None), load_perturbation("default"), 18, seed=4)


@pytest.fixture(scope="module")
def local_table(sweep):
    return sweep_local(sweep, sweep.runs)[0]             # one batch of every run


def test_split_in_one_process_is_bit_for_bit(sweep, local_table):
    for size in (1, 7):
        table, report = sweep_local(sweep, size)
        assert report["batches"] == -(-sweep.runs // size)
        same_tables(local_table, table)
    assert np.ptp(local_table["L2_e"]) > 0 and np.ptp(local_table["freq_hz_1"]) > 0   # the plants differ


def test_a_row_rebuilds_its_run(sweep, local_table):
    for j in (0, 11):
        rec = run_closed_loop(sweep.scn, "idcarc", params=row_params(sweep.scn, local_table, j),
                              seed=int(local_table["seed"][j]), setup=sweep.setup)
        for k, v in summarize(sweep.scn, rec)["indices"].items():
            assert local_table[k][j] == pytest.approx(v, rel=1e-9, abs=1e-18), k


def test_distributed_equals_local_bit_for_bit(cluster, sweep, local_table):
    _, client = cluster
    table, report = sweep_dask(client, sweep, 5)
    same_tables(local_table, table)
    assert report["batches"] == 4 and report["workers"] == 2
    assert report["workers_lost"] == 0 and report["batches_rerun_lost_worker"] == 0
    assert len(report["worker_pids"]) == 2 and os.getpid() not in report["worker_pids"]   # two other processes


def test_cases_with_margins_distributed_equal_local(cluster):
    _, client = cluster
    scn = load_scenario("set1", duration_s=0.008)
    sw = Sweep(scn, "dcarc", controller_setup("dcarc", scn, None), load_perturbation("cases-example", "cases"),
               len(load_perturbation("cases-example").cases), margins=True)
    local, _ = sweep_local(sw, sw.runs)
    table, _ = sweep_dask(client, sw, 2)
    same_tables(local, table)
    assert list(table["case"]) == [c[0] for c in sw.model.cases]
    assert np.all(np.isfinite(table["gain_margin_db"]))


def test_a_worker_killed_mid_sweep_is_survived(cluster):
    c, client = cluster
    # batches long enough to be caught running: the fused loop steps ~5 M run-steps/s a worker,
    # so a batch of 4 runs of 20 s (1.6 M run-steps) runs ~0.3 s
    scn = load_scenario("set2", duration_s=20.0)
    sw = Sweep(scn, "arc", controller_setup("arc", scn, None), load_perturbation("default"), 40, seed=1)
    local, _ = sweep_local(sw, sw.runs)
    killed = {}

    def kill_one(futs):
        # once a batch has been running for a while, SIGKILL the worker running it
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            busy = [w for w, keys in client.processing().items() if keys]
            if busy:
                break
            time.sleep(0.02)
        time.sleep(0.05)
        busy = [w for w, keys in client.processing().items() if keys]
        addr = busy[0]
        pid = client.run(os.getpid, workers=[addr])[addr]
        killed["pid"], killed["keys"] = pid, client.processing()[addr]
        os.kill(pid, signal.SIGKILL)

    table, report = sweep_dask(client, sw, 4, on_submitted=kill_one)
    assert killed["keys"]
    assert np.array_equal(table["run"], np.arange(sw.runs))          # every run once, in order
    same_tables(local, table)
    assert report["workers_lost"] >= 1
    assert report["batches_rerun_lost_worker"] >= 1
    client.wait_for_workers(2, timeout=60)                           # the nanny restarts it


def _sockets(pids):
    import psutil
    out = []
    for pid in pids:
        try:
            out += [(pid, s) for s in psutil.Process(pid).net_connections(kind="inet")]
        except psutil.NoSuchProcess:
            pass
    return out


def test_scheduler_and_workers_bind_loopback_only():
    import psutil

    me = psutil.Process()
    before = {(s.laddr, s.type) for _, s in _sockets([me.pid])}
    with local_cluster(2) as c, distributed.Client(c) as client:
        client.wait_for_workers(2, timeout=60)
        info = client.scheduler_info()
        assert c.scheduler_address.startswith("tcp://127.0.0.1:")
        for addr, w in info["workers"].items():
            assert addr.startswith("tcp://127.0.0.1:"), addr
            assert w["nanny"].startswith("tcp://127.0.0.1:"), w["nanny"]
        children = [p.pid for p in me.children(recursive=True)]
        assert len(children) >= 4                                    # 2 nannies + 2 workers
        socks = [s for pid, s in _sockets([me.pid] + children)
                 if pid != me.pid or (s.laddr, s.type) not in before]
        listening = [s for s in socks if s.status == psutil.CONN_LISTEN]
        assert len(listening) >= 6                 # scheduler (+ its HTTP server) + 2 nannies + 2 workers
        for s in listening:
            assert s.laddr.ip == "127.0.0.1", s
        import socket
        assert not [s for s in socks if s.type == socket.SOCK_DGRAM], "a UDP socket (multicast?)"
        for s in socks:                                              # every connection stays on the host
            if s.raddr:
                assert s.raddr.ip == "127.0.0.1", s


def test_cli_dask_json_and_parquet(tmp_path, capsys):
    pq = pytest.importorskip("pyarrow.parquet")
    base = ["robust", "--controller", "msc", "--runs", "12", "--scenario", "set1", "--json"]
    assert cli.main(base + ["--batch", "5"]) == 0
    local = json.loads(capsys.readouterr().out)
    out = tmp_path / "runs.parquet"
    assert cli.main(base + ["--dask", "local:2", "--batch", "3", "--out", str(out)]) == 0
    dist = json.loads(capsys.readouterr().out)
    sw_l, sw_d = local.pop("sweep"), dist.pop("sweep")
    assert sw_l["backend"] == "local" and sw_l["batches"] == 3
    assert sw_d["backend"] == "dask" and sw_d["batches"] == 4 and sw_d["workers"] == 2
    assert dist.pop("table") == str(out) and local.pop("table") is None
    assert dist == local
    t = pq.read_table(out).to_pandas()
    assert len(t) == 12 and list(t["run"]) == list(range(12))
    assert int((t["verdict"] == "pass").sum()) == dist["passed_runs"]
    assert np.allclose(t["L2_e"].quantile(0.5), dist["indices"]["L2_e"]["p50"], rtol=1e-12)
    assert [r["pes"]["three_sigma_um"] for r in dist["per_run"]] == list(t["pes_three_sigma_um"])


@pytest.mark.parametrize("extra, msg", [
    (["--dask", "udp://1.2.3.4:1"], "--dask 'udp://1.2.3.4:1': expected a scheduler address"),
    (["--dask", "local:0"], "local:N takes 1 .. 256 workers"),
    (["--out", "x.csv"], "name a FILE.parquet"),
])
def test_cli_bad_dask_or_out_is_one_line(extra, msg, capsys):
    assert cli.main(["robust", "--controller", "arc", "--runs", "2"] + extra) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0], err


def test_write_parquet_nulls_the_pes_of_unstable_runs(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    table = {"run": np.arange(3), "stable": np.array([True, False, True]),
             "verdict": np.array(["pass", "fail", "pass"], dtype=object),
             "pes_three_sigma_um": np.array([1.0, np.nan, 2.0]), "L2_e": np.array([1.0, np.nan, 3.0])}
    write_parquet(table, tmp_path / "t.parquet")
    t = pq.read_table(tmp_path / "t.parquet")
    assert t.column("pes_three_sigma_um").to_pylist() == [1.0, None, 2.0]
    assert t.column("verdict").to_pylist() == ["pass", "fail", "pass"]
    assert t.column("L2_e").null_count == 0                          # an index: NaN, not null



def test_local_workers_run_without_the_profiler(cluster):
    """Every worker, a restarted one too (test_a_worker_killed_mid_sweep ran before), has
    Dask's statistical profiler off."""
    import dask
    _, client = cluster
    client.wait_for_workers(2, timeout=60)
    assert set(client.run(lambda: dask.config.get("distributed.worker.profile.enabled")).values()) == {False}
    cbs = client.run(lambda dask_worker: sorted(k for k in dask_worker.periodic_callbacks if "profile" in k))
    assert len(cbs) == 2 and all(v == [] for v in cbs.values()), cbs
