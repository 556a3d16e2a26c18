"""The compiled laws (rt_controller/kernels.py) held equal to the readable classes (arc.py,
msc.py, filters.py): every law, floats and batches, with the projection and the amplifier
limit active; the compiled reference equal to the trajectory objects."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rt_controller import kernels as lk
from rt_controller.arc import ARC, DCARC, IDCARC
from rt_controller.gains import controller_setup
from rt_controller.msc import MSC
from rt_controller.scenario import load_scenario
from rt_controller.kernels import reference_controller
from rt_controller.simulate import CONTROLLERS, make_controller, run_closed_loop
from rt_controller.trajectory import Hold, SmartSeek, Workload

REL = 1e-12

SCENARIOS = [("set1", None), ("workload", None), ("demo", "tests/plants/pivot7_26k.toml"), ("set3", "idcarc_paper")]


def close(a, b, what):
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = np.maximum(np.abs(b), 1e-300)
    bad = ~((a == b) | (np.abs(a - b) <= REL * scale))
    assert not bad.any(), f"{what}: {a[bad][:3]} vs {b[bad][:3]}"


def positions(scn, name, seed=0):
    """A closed loop's measured positions, then an adversarial tail (jumps of a few tracks to
    tens of microns) that drives the estimates into their bounds and the command into the limit."""
    y = run_closed_loop(scn, name, seed=seed).y_m
    rng = np.random.default_rng(seed)
    tail = y[-1] + np.cumsum(rng.normal(0.0, 3e-6, 400)) + rng.choice([0.0, 5e-4], 400, p=[0.9, 0.1])
    return np.concatenate([y, tail])


def step_both(ref, comp, ys):
    out = {k: ([], []) for k in ("u", "p", "e", "mode", "clamps", "theta")}
    for k, y in enumerate(ys):
        y = float(y)
        for i, c in enumerate((ref, comp)):
            out["u"][i].append(c.step(y, k))
            out["p"][i].append(c.p)
            out["e"][i].append(c.e)
            out["mode"][i].append(int(np.asarray(c.mode)))
            out["clamps"][i].append(int(c.clamps))
            out["theta"][i].append([float(v) for v in c.theta_hat])
    return out


@pytest.mark.parametrize("name", CONTROLLERS)
@pytest.mark.parametrize("scenario,plant", SCENARIOS)
def test_compiled_law_equals_the_class(name, scenario, plant):
    kw = {"plant": plant} if plant else {}
    scn = load_scenario(scenario, duration_s=0.02, **kw)
    st = controller_setup(name, scn)
    ref = reference_controller(name, scn, scn.trajectory(), setup=st)
    comp = make_controller(name, scn, scn.trajectory(), setup=st)
    assert isinstance(comp, lk.CompiledLaw) and type(ref) in (ARC, DCARC, IDCARC, MSC)
    out = step_both(ref, comp, positions(scn, name))
    for k, (a, b) in out.items():
        close(b, a, f"{name} {scenario} {k}")
    assert out["clamps"][0][-1] > 0, "the amplifier limit was never reached"


@pytest.mark.parametrize("name", ["arc", "dcarc", "idcarc"])
def test_projection_active_compiled_equals_the_class(name):
    """Huge adaptation rates: every estimate runs into a bound (the projection and the clip
    act), and the compiled law still equals the class step for step."""
    scn = load_scenario("set1", duration_s=0.01)
    st = controller_setup(name, scn)
    g = replace(st.gains, gamma=tuple(x * 1e6 + 1e-12 for x in st.gains.gamma))
    st = replace(st, gains=g)
    ref = reference_controller(name, scn, scn.trajectory(), setup=st)
    comp = make_controller(name, scn, scn.trajectory(), setup=st)
    out = step_both(ref, comp, positions(scn, name))
    for k, (a, b) in out.items():
        close(b, a, f"{name} {k}")
    th = np.array(out["theta"][0])
    d = scn.nominal_plant.design
    at_bound = [(np.any(th[:, i] == d.theta_min[i]) or np.any(th[:, i] == d.theta_max[i])) for i in range(4)
                if g.gamma[i] > 1e-9]
    assert all(at_bound), at_bound
    assert out["clamps"][0][-1] > 0


def test_smooth_robust_term_compiled_equals_the_class():
    scn = load_scenario("set1", duration_s=0.01)
    ref = reference_controller("idcarc", scn, scn.trajectory(), robust="smooth")
    comp = make_controller("idcarc", scn, scn.trajectory(), robust="smooth")
    out = step_both(ref, comp, positions(scn, "idcarc"))
    for k, (a, b) in out.items():
        close(b, a, f"smooth {k}")


@pytest.mark.parametrize("name", CONTROLLERS)
def test_compiled_law_per_run_equals_the_batch_class(name):
    """The readable class on arrays (a batch of 5 runs, each its own positions) against the
    compiled law run by run."""
    scn = load_scenario("set2", duration_s=0.01)
    st = controller_setup(name, scn)
    runs = 5
    ys = np.stack([positions(scn, name, seed=s) for s in range(runs)], axis=1)
    batch = reference_controller(name, scn, scn.trajectory(), n_runs=runs, setup=st)
    comps = [make_controller(name, scn, scn.trajectory(), setup=st) for _ in range(runs)]
    for k in range(ys.shape[0]):
        ub = batch.step(ys[k].copy(), k)
        uc = [c.step(float(ys[k, j]), k) for j, c in enumerate(comps)]
        close(uc, ub, f"{name} u at {k}")
        close([c.p for c in comps], batch.p, f"{name} p at {k}")
        if name != "msc":
            for i in range(4):
                close([c.theta_hat[i] for c in comps], batch.theta_hat[i], f"{name} theta{i} at {k}")
    assert np.array_equal([c.clamps for c in comps], batch.clamps) and np.max(batch.clamps) > 0


def test_step_mc_is_step_with_mode_and_clamps():
    scn = load_scenario("set1", duration_s=0.01)
    a = make_controller("idcarc", scn, scn.trajectory())
    b = make_controller("idcarc", scn, scn.trajectory())
    for k, y in enumerate(positions(scn, "idcarc")[:300]):
        u = a.step(float(y), k)
        assert b.step_mc(float(y), k) == (u, a.mode, a.clamps)
    a.reset()
    assert a.clamps == 0 and list(a.theta_hat) == list(controller_setup("idcarc", scn).gains.theta0)


@pytest.mark.parametrize("traj", [
    SmartSeek(2.6e-3, 4.2e-3),
    SmartSeek(-1e-4, 1e-3, v_f=0.1, a_f=5.0, start_s=2e-3, y0_m=3e-5),
    Hold(1.5e-6, 0.01),
    Workload(3, 6, 400, 2e-3, 1e-6, 1e-3, 1.25e-2, 1.409, lead_s=1e-3),
])
def test_compiled_reference_equals_the_trajectory(traj):
    scn = load_scenario("set1", duration_s=0.01)
    ref = reference_controller("idcarc", scn, traj)
    P = lk.parameters(ref)
    S = np.zeros(lk.state_size(P))
    n = int(round((traj.end_s + 3e-3) / scn.dt))
    out = np.empty((n, lk.REF_W))
    lk.reference_table(P, S, 0, out)
    lead = ref.lead_s
    for k in range(n):
        t = k * scn.dt
        want = traj.at(t)[:2] + traj.at(t + lead) + (traj.target_at(t),)
        assert tuple(out[k]) == want, k
