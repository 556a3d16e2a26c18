"""The fused closed loop (rt_controller/fused.py): every run of a batch bit for bit the
single run ``simulate`` steps; the noise streams drawn in compiled code equal numpy's; the
compiled per-run figures (rt_controller/runstats.py) equal the readable verdict, PES and
indices."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rt_controller import timing as tm
from rt_controller.fused import FusedBatch, supported
from rt_controller.gains import controller_setup
from rt_controller.indices import performance_indices
from rt_controller.robust import batch_figures, run_seeds, run_verdicts, sample_params
from rt_controller.scenario import load_scenario
from rt_controller.simulate import CONTROLLERS, pes_statistics_of, run_closed_loop
from rt_controller.tolerance import replicate
from rt_plant import rng
from rt_plant.plant import PlantParams
from rt_controller import runstats as rs


@pytest.mark.parametrize("seed,stream", [(0, 0), (1, 1), (700021, 1000), (2**32 + 5, 3), (2**40 + 123, 0),
                                         (123456789, 2)])
def test_compiled_noise_streams_are_numpys(seed, stream):
    st = np.random.PCG64(np.random.SeedSequence([seed, stream])).state["state"]
    want = [st["state"] >> 64, st["state"] & (2**64 - 1), st["inc"] >> 64, st["inc"] & (2**64 - 1)]
    assert [int(v) for v in rng.state_of(seed, stream)] == want
    a = np.random.default_rng(np.random.SeedSequence([seed, stream])).standard_normal(100_000)
    b = np.empty(100_000)
    rng.normals(seed, stream, b)
    assert np.array_equal(a, b)


def with_diverging_run(params: PlantParams, j: int) -> PlantParams:
    """Run j's plant with its sign flipped (positive feedback: it diverges)."""
    n0 = [np.array(v, float) for v in params.n0]
    n1 = [np.array(v, float) for v in params.n1]
    for v in n0 + n1:
        v[j] = -v[j]
    return PlantParams(**{**params.__dict__, "n0": n0, "n1": n1})


def assert_runs_are_simulate(scn, name, rec, params, seeds, timing=None):
    for j in range(params.n_runs):
        single = run_closed_loop(scn, name, params=params.select(j), seed=seeds[j],
                                 timing=None if timing is None else timing.column(j))
        nv = single.n_valid
        assert bool(rec.diverged[j]) == bool(single.diverged), j
        assert np.array_equal(rec.y_m[:nv, j], single.y_m), j
        assert np.array_equal(rec.u[:nv, j], single.u), j
        if not single.diverged:         # a diverged batch run keeps stepping (frozen): its count goes on
            assert int(rec.clamps[j]) == int(single.clamps), j


@pytest.mark.parametrize("name", CONTROLLERS)
@pytest.mark.parametrize("scenario,plant", [("set2", None), ("runout", None), ("large-disturbance", None),
                                            ("demo", "tests/plants/pivot7_26k.toml"), ("workload", None)])
def test_fused_batch_runs_are_simulate_bit_for_bit(name, scenario, plant):
    kw = {"plant": plant} if plant else {}
    scn = load_scenario(scenario, duration_s=0.03, **kw)
    n = 4
    params = sample_params(scn, n, seed=2)
    if scenario == "set2":
        params = with_diverging_run(params, 1)
    seeds = run_seeds(scn, n)
    rec = run_closed_loop(scn, name, params=params, seeds=seeds, full_record=False)
    assert rec.meta.get("fused")
    if scenario == "set2":
        assert rec.diverged[1] and not rec.diverged[0]
    assert_runs_are_simulate(scn, name, rec, params, seeds)
    ref = run_closed_loop(scn, name, params=params, seeds=seeds, full_record=False, fused_loop=False)
    assert np.array_equal(ref.y_m, rec.y_m) and np.array_equal(ref.u, rec.u)


@pytest.mark.parametrize("kind", ["delay", "jitter", "drop"])
def test_fused_batch_with_a_schedule_is_simulate_bit_for_bit(kind):
    scn = load_scenario("set1", duration_s=0.02)
    n = scn.n_steps
    sch = {"delay": [tm.fixed_delay(n, d) for d in (0.2, 0.7, 1.4)],
           "jitter": [tm.jitter(n, 0.2, j, 5) for j in (0.1, 0.6, 1.5)],
           "drop": [tm.drops(n, 0.2, p, 5) for p in (0.0, 0.1, 0.4)]}[kind]
    batch = tm.stack(sch)
    params = replicate(PlantParams.nominal(scn.plant), len(sch))
    seeds = [scn.seed] * len(sch)
    rec = run_closed_loop(scn, "idcarc", params=params, seeds=seeds, timing=batch, full_record=False)
    assert rec.meta.get("fused")
    assert_runs_are_simulate(scn, "idcarc", rec, params, seeds, timing=batch)


def test_a_run_does_not_depend_on_its_batch():
    scn = load_scenario("runout", duration_s=0.02)
    st = controller_setup("msc", scn)
    params = sample_params(scn, 37, seed=4)
    seeds = run_seeds(scn, 37)
    whole = FusedBatch(scn, "msc", params, seeds, st)
    whole.run()
    from hdd_hil.sweep import params_slice
    part = FusedBatch(scn, "msc", params_slice(params, 20, 37), seeds[20:], st)
    part.run()
    assert np.array_equal(whole.y_m[20:], part.y_m) and np.array_equal(whole.u[20:], part.u)


def test_supported():
    scn = load_scenario("set1")
    assert supported(scn) and supported(scn, tm.fixed_delay(scn.n_steps, 0.2))
    assert not supported(load_scenario("demo", plant="tests/plants/pivot7_26k.toml"), tm.fixed_delay(10, 0.2))


# ----------------------------------------------------------------------------- the figures
@pytest.mark.parametrize("length", list(range(0, 40)) + [127, 128, 129, 255, 256, 257, 1000, 1023, 4097, 6930, 100003,
                                                          20001])
def test_pairwise_sums_are_numpys(length):
    x = np.random.default_rng(length).normal(0, 1, length) * 10.0 ** np.random.default_rng(1).integers(-8, 8, length)
    assert rs.add_reduce(x) == np.add.reduce(x) if length else rs.add_reduce(x) == 0.0
    if length:
        m, s = rs.mean_std(x)
        assert m == np.mean(x) and s == np.std(x) and rs.rms(x) == np.sqrt(np.mean(x * x))
        assert np.array_equal(np.mean(np.stack([x, 2 * x]), axis=1), [np.mean(x), np.mean(2 * x)])


def readable_figures(scn, rec):
    """The per-run table's figures the readable way: judge, pes_statistics_of, indices per run."""
    verdicts = run_verdicts(scn, rec)
    out = {"verdict": [], "stable": [], "reason": [], "diverged_at_s": [], "settle_time_s": [],
           "pes_three_sigma_um": [], "pes_three_sigma_pct_track": [], "pes_guideline_met": [], "pes_samples": []}
    for j, v in enumerate(verdicts):
        for k in ("verdict", "stable", "reason", "diverged_at_s", "settle_time_s"):
            out[k].append(math.nan if v[k] is None else v[k])
        d = pes_statistics_of(scn, rec.target - rec.y_m[:, j], v["settled"]) if v["stable"] else {}
        out["pes_three_sigma_um"].append(d.get("three_sigma_um", math.nan))
        out["pes_three_sigma_pct_track"].append(d.get("three_sigma_pct_track", math.nan))
        out["pes_guideline_met"].append(bool(d.get("guideline_met", False)))
        out["pes_samples"].append(d.get("samples", 0))
    stable = np.array(out["stable"], bool)
    idx = performance_indices(rec.e, rec.u, rec.dt)
    for k, v in idx.items():
        out[k] = np.where(stable, v, math.nan)
    return out


@pytest.mark.parametrize("scenario,plant,name", [("runout", None, "idcarc"), ("set2", None, "msc"),
                                                 ("workload", None, "arc"), ("set3", "idcarc_paper", "dcarc"),
                                                 ("demo", "tests/plants/modal16_50k.toml", "idcarc")])
def test_compiled_figures_equal_the_readable_ones(scenario, plant, name):
    kw = {"plant": plant} if plant else {}
    scn = load_scenario(scenario, duration_s=0.06, **kw)
    params = sample_params(scn, 6, seed=1)
    if scenario == "set2":
        params = with_diverging_run(params, 2)
    rec = run_closed_loop(scn, name, params=params, seeds=run_seeds(scn, 6), full_record=False)
    got = batch_figures(scn, rec)
    want = readable_figures(scn, rec)
    for k, v in want.items():
        a, b = np.asarray(got[k]), np.asarray(v, dtype=np.asarray(got[k]).dtype)
        if a.dtype.kind == "f":
            assert np.array_equal(a, b, equal_nan=True), (k, a, b)
        else:
            assert list(a) == list(b), (k, a, b)
    if scenario == "set3":
        assert set(got["verdict"]) == {"fail"}       # the literal plant never settles: judged the readable way
    if scenario == "set2":
        assert got["reason"][2].startswith("diverged")


def test_the_fused_loops_cache_knows_its_sources():
    """numba checks a cached function's own file only: fused.py records the digest of the
    files whose bodies its loop compiles in, so that an edit of one of them recompiles it."""
    from rt_controller import fused
    assert fused.sources_digest() == fused.DEPENDS_SHA256, (
        f"rt_plant/rng.py, rt_plant/kernel.py or rt_controller/kernels.py changed: set DEPENDS_SHA256 in "
        f"rt_controller/fused.py to {fused.sources_digest()!r} (until then the fused loop is not cached)")
    assert fused.CACHE


def test_a_batch_of_one_run():
    """One run: the state arrays are still the loop's own (a broadcast of one row is no copy)."""
    scn = load_scenario("set1", duration_s=0.01)
    params = sample_params(scn, 1, seed=3)
    rec = run_closed_loop(scn, "idcarc", params=params, seeds=[7], full_record=False)
    assert rec.meta.get("fused")
    assert_runs_are_simulate(scn, "idcarc", rec, params, [7])
